"""The recording writer: a session's simulator, robot and references in one ``.rrd`` file, or in
a set of files in sequence.

One :class:`Recorder` per session writes one explicit ``rr.RecordingStream`` (never the global
one) to a file. Samples are buffered and written with ``send_columns`` (one chunk per signal)
every 2 s of data (``FLUSH_PERIOD_S``), not one ``rr.log`` per signal per tick. The references
and battery voltages are logged on change (``app.record.schema``: the first and last row of
each run of equal values; readers hold each value until the next row).

Cost (``bench/recorder_log.py``, hardware mode: 67 scalars + 6 transforms per tick): logging
calls never wait for the disk. A batch is about 80 ``send_columns`` calls, spread over the
following logging calls, a few per call; the blocking flush that confirms a batch runs in a
helper thread.

Size (``bench/recording_size.py``, MB per hour of data): every chunk carries about 0.9 kB of
schema and metadata besides its rows (36 bytes per scalar row: value, offset, ``sim_time``,
row id), so the batch length sets most of it. Batches of 0.25 s: 1115 MB/h in simulation, 1797
in hardware mode; 0.5 s: 731 (sim); 1 s: 544; 2 s: 449 and 752; 4 s: 402. 2 s costs nothing
that matters: a batch is still spread over the logging calls (the 3D poses of a batch are
computed at once, 0.2 ms per 100 rows), and a SIGKILL or power cut loses at most the batches
in flight (a few seconds of data). Logging the references and batteries on change: 449 -> 401
MB/h in simulation, 752 -> 685 in hardware mode (signals that hold for minutes had a chunk per
batch and a row per period).

The entity paths, units and blueprint are ``app.record.schema``'s.

Splitting
---------
With ``split`` (:func:`open_recorder`; ``--record-split 1h`` or ``500MB`` on the command line,
:mod:`app.record.sets`) the session goes into ``run-0001.rrd``, ``run-0002.rrd``, ... A file
ends at a batch boundary: a duration split cuts at the first row at or past each multiple of
the duration of *recorded time* (the sum of ``sim_time``'s forward steps: at ``--rate 1`` the
wall clock; a pause or a robot restarting its clock adds nothing), so each part holds exactly
that much; a size split ends a file with the batch that starts once the file, grown by twice
its last batch, would pass the limit, so files stay below it (within a few batches of it).
Every row goes into exactly one file: the next file starts with the period after the last one
of the previous file. Each part is complete on its own: the recording name, the static scene,
the parameters, the styling and the blueprint again, the controller in force as its first
event, and the first and last row of every signal logged on change; every part has the same
recording id, so a viewer given the set shows one recording.

The logging calls never wait for a split: the confirmer thread, after confirming a file's last
batch, closes that file (its footer, if any, is written then), and opens the next one when the
next batch asks for it (the batch waits, a few milliseconds, while the session goes on and
rows are buffered). A set replaces what an earlier recording of the same name left (the base
file and its parts), as a single recording overwrites its file.

Every part is written by the same ``RecordingStream`` (pointed at the next file) with the
blueprint from the same blueprint stream: Rerun 0.41 never frees a stream made from Python, and
a new stream plus blueprint per part stayed in memory at 1.35 MB per part (measured); this way
200 parts cost 2 MB (:class:`_Blueprints`).

Memory and the footer
---------------------
Rerun's file sink keeps, for the footer it writes at close, one manifest row per chunk in
memory, padded in every index column of the recording: about 41 bytes plus 17 per component
descriptor (a sim recording's manifest has 57 columns, ``rerun rrd stats``; the static scene and
the series styling bring most of them). Measured: about 1.3 kB of resident memory per chunk
(the vectors' spare capacity included), at 192 chunks per second of sim data; a recorded
``rada sim --rate 4`` session process grew by 2770 MB per hour of wall time, 736 MB per
simulated hour (``bench/leak_probe.py``, slope after the first minute), released only when the
file is closed. With ``footer=False`` (:func:`open_recorder`) Rerun keeps no manifest: 4.8 MB
per hour of wall time (1.2 per simulated hour), the same probe; in hardware mode 1400 -> 5.7
MB/h; over 8 simulated hours split every hour with a browser connected (``bench/soak.py``,
rate 10) 11 MB per hour of wall time, most of it in the first ten minutes.
The consoles record that way, since a session has no length bound. Such a file loads and passes
``rerun rrd verify --check-footers false``; ``rerun rrd optimize FILE -o OUT`` adds the footer
later and compacts the chunks. Scenario runs and ``rada compare`` outputs are short and keep
their footer.

Disk full and write errors
--------------------------
Rerun 0.41 writes the file from a background thread. Measured on this machine (tmpfs of 256 kB
and ``RLIMIT_FSIZE``): when a write fails the thread logs ``Failed to write log stream ...: No
space left on device`` on stderr and dies; ``rec.log``/``send_columns`` keep returning normally;
``rec.flush(timeout_sec=0)`` reports nothing; a blocking ``rec.flush(timeout_sec=T)`` raises
``RuntimeError("File-writer thread shut down prematurely")`` or, racily, ``"Flush timed out"``;
and in the second case ``rec.disconnect()`` and the interpreter's exit hook can then block forever.
The truncated file has no footer, so ``rerun rrd verify`` rejects it. So the recorder:

1. checks the free space (``shutil.disk_usage``) before every batch and stops cleanly below a
   margin (``min_free_mb``, default 50 MB, plus, if it writes a footer, a reserve for it, which
   grows by about 25-40 bytes per chunk written): the stream is flushed and closed normally,
   the file keeps its footer (if any) and verifies. This is the path a slowly filling disk
   takes.
2. as a backstop for a sudden failure, does a *blocking* ``rec.flush(timeout_sec=flush_timeout)``
   after every batch, in a helper thread (typically 0.5 ms), and records the file size each
   time it succeeds; nothing is sent while a flush is being confirmed, so that size is a message
   boundary. If the flush raises, the next logging call marks the recorder failed, disconnects in
   a daemon thread with a bounded wait (if that thread stays blocked, Rerun's at-exit hook is
   swapped for a bounded one so the process can still exit), and truncates the file to the last
   confirmed size: everything confirmed stays readable and ``rerun rrd verify --check-footers
   false`` passes (``rerun rrd optimize`` adds a footer later). Rows counted in
   :attr:`Recorder.rows_logged` are exactly the rows in the kept file.

A split meets a full disk the same way: the next part is opened only if the disk has the margin
free, otherwise (or if Rerun cannot create it) the recorder stops cleanly with ``disk full
(... MB free, margin ... MB) before run-0003.rrd`` and no part is left half-made; a write error
in a part cuts that part back to its last confirmed batch. The parts written before stay as
they were, each a valid recording.

Nothing raises into the caller after :func:`open_recorder` returned: a failure sets
:attr:`Recorder.failed`, :attr:`Recorder.status` (``"recording stopped: disk full (...)"``) and
logs one warning; later calls are no-ops.

Signals
-------
:func:`install_signal_flush` makes SIGTERM and SIGINT (Ctrl-C) flush and close the file before the
process exits, so an interrupted session leaves a file for which ``rerun rrd verify FILE`` exits 0
(``.venv/bin/rerun``); ``tests/test_recorder.py`` checks it with real SIGTERM and SIGINT.
A SIGKILL or power cut loses the footer and the last batch; such a file still loads
(``rerun rrd verify --check-footers false``). A recording opened with ``footer=False`` verifies
with ``--check-footers false`` only, however it ends.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import math
import os
import queue
import shutil
import signal
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr

from app.record.schema import (
    APP_ID,
    GROUP_SIZES,
    GROUPS,
    MOCAP_NAMES,
    HELD_GROUPS,
    MODES,
    ROBOT_TIME,
    SIM_TIME,
    SOURCES,
    blueprint,
    entity,
    log_static_outline,
    log_static_scene,
    log_static_styling,
    metrics_markdown,
    params_markdown,
    poses,
    sources_of,
)
from app.record.sets import Split, parse_split, part_path, parts_of
from app.snapshot import Snapshot
from controllers.closed_loop import Sample
from rada_model.names import N_STATE, REF_NAMES, Output, State
from rada_model.parameters import Params

log = logging.getLogger(__name__)

FLUSH_PERIOD_S = 2.0  # seconds of data per batch (see Size above)
STEP_BUDGET_S = 0.0004  # time a logging call may spend writing the batch in flight
MIN_STEPS_PER_CALL = 4  # sends per logging call at least (a hardware batch is about 80)
MAX_BUFFER_ROWS = 1000
MIN_FREE_MB = 50.0
FLUSH_TIMEOUT_S = 2.0
CLOSE_TIMEOUT_S = 5.0
# The footer (a manifest of every chunk) is written at close: measured about 150 kB plus 25-40
# bytes per chunk; the free-space check reserves this much on top of the margin.
FOOTER_BASE_BYTES = 1_000_000
FOOTER_BYTES_PER_CHUNK = 64


def _as_row(a: Any, n: int, what: str) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.flags.writeable:  # not a published (frozen) snapshot array: the caller may reuse it
        arr = arr.copy()
    if arr.shape != (n,):
        raise ValueError(f"{what} must have shape ({n},), got {arr.shape}")
    return arr


# ---------------------------------------------------------------------------- recorder
_SCALARS = rr.Scalars.descriptor_scalars()
_WAIT = object()  # yielded by a batch that waits for the previous one's confirmation


class _ArrowBatch:
    """A ready arrow array as a ``rerun.ComponentBatchLike``."""

    __slots__ = ("array",)

    def __init__(self, array: pa.Array) -> None:
        self.array = array

    def as_arrow_array(self) -> pa.Array:
        return self.array


class _Blueprints:
    """The default blueprint of a recording, written into each of its files.

    Rerun 0.41 never frees a ``RecordingStream`` made from Python (its lifetime is the Rust
    SDK's; rerun-io/rerun#2116), and ``RecordingStream.save(path, default_blueprint=...)`` makes
    a new blueprint stream at every call: measured 0.63 MB that stays per call, so a part every
    90 s would grow the session by 25 MB an hour. This keeps one blueprint stream and logs the
    blueprint into a new memory sink of it for each file, which is what Rerun's
    ``create_in_memory_blueprint`` does, minus the new stream (no growth, measured over 80
    files). It uses internals of the pinned Rerun (``rerun_bindings.new_blueprint`` and
    ``save``, ``Blueprint._log_to_stream``); without them each file takes the public call, and
    its cost.
    """

    def __init__(self, mode: str) -> None:
        self.mode = mode
        self._stream: rr.RecordingStream | None = None
        self._internal = True

    def save(self, rec: rr.RecordingStream, path: str, footer: bool) -> None:
        """Start writing ``rec`` to ``path`` with the blueprint (raises as ``rec.save``)."""
        if self._internal:
            try:
                import rerun_bindings
                if self._stream is None:
                    self._stream = rr.RecordingStream._from_native(rerun_bindings.new_blueprint(
                        application_id=APP_ID, make_default=False, make_thread_default=False,
                        default_enabled=True))
                memory = self._stream.memory_recording()
                self._stream.set_time("blueprint", sequence=0)
                blueprint(self.mode).to_blueprint()._log_to_stream(self._stream)
                storage = memory.storage
                save = rerun_bindings.save
            except (ImportError, AttributeError, TypeError) as exc:
                log.info("recorder: Rerun's blueprint internals are not there (%s); every file "
                         "makes its own blueprint stream", exc)
                self._internal = False
            else:
                save(path=str(path), default_blueprint=storage, recording=rec.to_native(),
                     write_footer=footer)
                return
        rec.save(path, default_blueprint=blueprint(self.mode), write_footer=footer)


def _same(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Element-wise equality in which NaN equals NaN (a value held, even if not a number)."""
    return (a == b) | (np.isnan(a) & np.isnan(b))


class Recorder:
    """Writes one session into one ``.rrd`` file, or a set of them. Create with
    :func:`open_recorder`.

    Thread-safe: every public method takes one lock, so the session loop may log from its thread
    while a signal handler in the main thread closes the file. Logging calls do not wait for the
    disk: a batch is sent a few ``send_columns`` per call, and the blocking flush that confirms it
    runs in a helper thread, which also closes a finished part of a set and opens the next one
    (see :meth:`_batch_steps`).

    Attributes
    ----------
    path : str
        The file being written (with a split: the current part).
    base_path : str
        The name given to :func:`open_recorder` (with a split, the parts are named after it).
    split : app.record.sets.Split or None
        When the next part starts.
    files : list of str
        Every file written so far, the current one last.
    part : int
        The number of the current file (1 for the first).
    recording_id : str
        The Rerun recording id, the same in every part of a set.
    mode : str
        'sim', 'scenario' or 'hardware'.
    rows_logged : dict[str, int]
        Rows confirmed written per source ('sim', 'real', 'ref'); one row is one tick of a
        source. After :meth:`flush` or :meth:`close` every accepted row is counted (or dropped).
    rows_dropped : int
        Ticks discarded because the recorder had failed or closed (including those buffered or
        in flight when it failed).
    rows_skipped : int
        Rows not logged because their ``sim_time`` repeated the source's previous row (a paused
        session republishing the same instant).
    chunks_sent : int
        ``send_columns`` calls so far (each is one chunk in a file).
    footer : bool
        Whether each file gets a footer at close (see :func:`open_recorder`).
    failed : bool
        True once the recording stopped on a write problem (see :attr:`status`).
    closed : bool
        True once the file is finished (or abandoned after a failure).
    message : str
        Why it stopped (empty while healthy).
    """

    def __init__(self, path: str, mode: str, params: Params, *,
                 flush_period: float = FLUSH_PERIOD_S, min_free_mb: float = MIN_FREE_MB,
                 flush_timeout: float = FLUSH_TIMEOUT_S, close_timeout: float = CLOSE_TIMEOUT_S,
                 footer: bool = True, split: Split | None = None,
                 recording_name: str | None = None) -> None:
        """Use :func:`open_recorder`, which checks the path and opens the first file."""
        self.base_path = path
        self.split = split
        self.path = path if split is None else part_path(path, 1)
        self.files: list[str] = []
        self.part = 0
        self.recording_id = str(uuid.uuid4())
        self.recording_name = recording_name or os.path.basename(path)
        self.mode = mode
        self.params = params
        self.flush_period = float(flush_period)
        self.min_free_bytes = int(min_free_mb * 1e6)
        self.flush_timeout = float(flush_timeout)
        self.close_timeout = float(close_timeout)
        self.footer = bool(footer)
        self.chunks_sent = 0
        self.rows_logged: dict[str, int] = {"sim": 0, "real": 0, "ref": 0}
        self.rows_dropped = 0
        self.rows_skipped = 0
        self.failed = False
        self.closed = False
        self.message = ""
        self._rec: rr.RecordingStream | None = None
        self._rec_open = False
        self._blueprints = _Blueprints(mode)
        self._lock = threading.Lock()
        self._owner: int | None = None
        self._deferred_signal: tuple[int, Any] | None = None
        self._on_deferred_signal: Callable[[int, Any], None] | None = None
        self._buf: dict[str, list[tuple]] = {"sim": [], "real": [], "ref": [], "mocap": []}
        self._logs: list[Callable[[], None]] = []  # rr.log calls, sent within the next batch
        self._t0: float | None = None
        self._last_t: dict[str, float] = {}
        self._controller = ""
        self._last_message = ""
        self._batch: Iterator[object] | None = None
        self._blocking = False
        self._inflight_rows = 0
        # Signals logged on change: per entity path the last row seen (t, robot_time, value,
        # whether it was sent), forgotten at the start of each file.
        self._held: dict[str, tuple[float, float | None, float, bool]] = {}
        # Splitting. The logging side decides which batch is a file's last (a duration cut, or
        # the size rule the confirmer reports); the confirmer closes that file after confirming
        # it, and opens the next one when the next batch asks for it.
        self._clock_t: float | None = None
        self._elapsed = 0.0  # recorded time [s]: the sum of the forward steps of sim_time
        self._next_cut = (math.inf if split is None or split.seconds is None
                          else float(split.seconds))
        self._file_rows = 0  # rows appended since the last cut
        # The rows, rr.log calls and controller of a file that a duration cut ended, not yet
        # handed to a batch.
        self._cut: tuple[dict[str, list[tuple]], list[Callable[[], None]], str] | None = None
        self._part_controller = ""  # the controller in force where the next part starts
        self._parts_cut = 0  # batches started as a file's last
        self._full_part = 0  # a part the size rule says is full
        self._need_next = False  # the current file is finished; the next batch opens the next
        self._new_part = False
        self._roll_error: str | None = None
        self._done_bytes = 0  # size of the finished parts
        # The confirmer thread: blocking flushes, closing and opening parts, off the caller's
        # thread.
        self._good_size = 0  # file size at the last confirmed flush: a message boundary
        self._stats_lock = threading.Lock()
        self._confirm_q: queue.SimpleQueue = queue.SimpleQueue()
        self._confirm_idle = threading.Event()
        self._confirm_idle.set()
        self._write_error: str | None = None
        self._confirmer = threading.Thread(target=self._confirm_loop, daemon=True,
                                           name="rada-recorder-confirm")
        self._confirmer.start()

    # ------------------------------------------------------------------ context / locking
    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        with self._lock:
            self._owner = threading.get_ident()
            try:
                yield
            finally:
                self._owner = None
        pending, self._deferred_signal = self._deferred_signal, None
        if pending is not None and self._on_deferred_signal is not None:
            self._on_deferred_signal(*pending)

    # ------------------------------------------------------------------ status
    @property
    def size_bytes(self) -> int:
        """Current size of the file being written [bytes] (0 if it cannot be read)."""
        try:
            return os.path.getsize(self.path)
        except OSError:
            return 0

    @property
    def total_bytes(self) -> int:
        """Size of every file written so far [bytes]."""
        return self._done_bytes + self.size_bytes

    @property
    def status(self) -> str:
        """One line for the health bar, e.g. ``recording: 12.3 MB`` or, split, ``recording:
        run-0003.rrd 12.3 MB (3 files, 1012.3 MB)``."""
        size = f"{self.size_bytes / 1e6:.1f} MB"
        if self.split is not None:
            size = (f"{os.path.basename(self.path)} {size} ({len(self.files)} "
                    f"file{'s' if len(self.files) != 1 else ''}, "
                    f"{self.total_bytes / 1e6:.1f} MB)")
        if self.failed:
            return f"recording stopped: {self.message} ({size} kept)"
        if self._write_error is not None:
            return f"recording stopped: {self._write_error}"
        if self.closed:
            return f"recording closed: {size}"
        return f"recording: {size}"

    # ------------------------------------------------------------------ logging API
    def log_snapshot(self, snapshot: Snapshot) -> None:
        """Log one published snapshot.

        Mode 'sim'/'scenario': ``snapshot.main`` is the simulator (``/sim``). Mode 'hardware':
        ``snapshot.main`` is the robot (``/real``, with ``robot_time`` when set) and
        ``snapshot.shadow`` the shadow simulation (``/sim``); ``snapshot.health.lost`` and
        ``.dropped`` (the link's totals after that packet) go to ``/real/link/lost`` and
        ``/real/link/dropped``. ``snapshot.refs`` goes to ``/ref``.
        All rows are indexed by ``sim_time = snapshot.t``. Controller changes and new
        ``snapshot.message`` texts go to ``/events``. Write problems never raise (see
        :attr:`status`).

        Parameters
        ----------
        snapshot : Snapshot

        Raises
        ------
        ValueError
            An array of the wrong shape (a caller bug, not a write problem).
        """
        with self._locked():
            if not self._accepting():
                return
            t = float(snapshot.t)
            self._tick_clock(t)
            if self.mode == "hardware":
                h = snapshot.health
                self._append("real", t, snapshot.main, snapshot.robot_time,
                             (h.lost, h.dropped))
                if snapshot.shadow is not None:
                    self._append("sim", t, snapshot.shadow, None)
            else:
                self._append("sim", t, snapshot.main, None)
            self._append_refs(t, snapshot.refs)
            self._events(t, snapshot.controller, snapshot.message)
            self._maybe_flush(t)

    def log_sample(self, source: str, sample: Sample, t: float, refs: Any = None,
                   robot_time: float | None = None) -> None:
        """Log one sample of ``source`` at ``sim_time = t``.

        Parameters
        ----------
        source : {'sim', 'real'}
        sample : Sample
        t : float
            Session time [s].
        refs : array of 5, optional
            References in force, logged to ``/ref``.
        robot_time : float, optional
            The robot's clock [s] (only for 'real').
        """
        if source not in SOURCES:
            raise ValueError(f"unknown source {source!r}; choose 'sim' or 'real'")
        with self._locked():
            if not self._accepting():
                return
            t = float(t)
            self._tick_clock(t)
            self._append(source, t, sample, robot_time if source == "real" else None)
            if refs is not None:
                self._append_refs(t, refs)
            self._maybe_flush(t)

    def log_mocap(self, t: float, robot_time: float, pose: Any) -> None:
        """Log one motion-capture pose on the robot's timelines (hardware mode).

        Parameters
        ----------
        t : float
            Session time [s] (``sim_time``: the robot's run time, as ``/real``).
        robot_time : float
            The robot's clock at the pose [s] (estimated from the latest telemetry).
        pose : array of 6
            Earth-frame x, y, z [m] and the Euler angles phi, theta, psi of ``L_EP`` [rad]
            (``app.mocap.source.pose_in_earth_frame``), logged to ``/mocap/<name>`` and drawn
            as an outline at ``/mocap/robot``.
        """
        with self._locked():
            if not self._accepting():
                return
            self._buf["mocap"].append((float(t), float(robot_time),
                                       _as_row(pose, len(MOCAP_NAMES), "pose")))
            self._maybe_flush(float(t))

    def scenario_hook(self) -> Callable[[Sample, Any], None]:
        """A callback for ``controllers.steptest.run_step_test(on_step=...)``.

        Returns
        -------
        callable
            ``on_step(sample, refs)``, logging the period's sample to ``/sim`` and the references
            to ``/ref`` at ``sim_time = sample.t``.
        """
        def on_step(sample: Sample, refs) -> None:
            self.log_sample("sim", sample, sample.t, refs)
        return on_step

    def log_metrics(self, name: str, metrics: dict) -> None:
        """Log a step test's metrics as a small markdown table at ``/metrics/<name>`` (static).

        Written with the next batch (at the latest by :meth:`flush` or :meth:`close`).

        Parameters
        ----------
        name : str
            E.g. ``"lqg x"``; characters other than letters, digits, ``-_.`` become ``_`` in
            the entity path.
        metrics : dict
            Metric name -> value.
        """
        with self._locked():
            if not self._accepting():
                return
            safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "metrics"
            doc = rr.TextDocument(metrics_markdown(name, metrics),
                                  media_type=rr.MediaType.MARKDOWN)
            self._logs.append(lambda: self._rec.log(f"/metrics/{safe}", doc, static=True))

    def flush(self) -> None:
        """Write everything buffered now and wait until Rerun has written it to the file."""
        with self._locked():
            if self._accepting():
                self._flush_all()

    def close(self) -> None:
        """Flush buffered rows, finish the file (footer) and detach. Idempotent, never raises."""
        with self._locked():
            self._close()

    # ------------------------------------------------------------------ buffering
    def _accepting(self) -> bool:
        if self._write_error is not None and not self.failed:
            self._fail(self._write_error, hard=True)
        if self.failed or self.closed:
            self.rows_dropped += 1
            return False
        return True

    def _tick_clock(self, t: float) -> None:
        """Advance the recorded time to the row at ``t``; at a duration boundary, cut: the rows
        so far end the current file, this one starts the next. Time going back (a reset of the
        robot's clock) or standing (a pause) adds nothing."""
        if self._clock_t is not None and t > self._clock_t:
            self._elapsed += t - self._clock_t
        self._clock_t = t
        if self._elapsed >= self._next_cut - 1e-6:
            while self._next_cut <= self._elapsed + 1e-6:
                self._next_cut += self.split.seconds
            if self._file_rows:
                self._cut_here()

    def _cut_here(self) -> None:
        if self._cut is not None:  # the previous cut is not even started (a split shorter
            self._drain()  # than a batch in flight): send it first
            self._start_batch()
        self._cut = (self._buf, self._logs, self._controller)
        self._buf = {"sim": [], "real": [], "ref": [], "mocap": []}
        self._logs = []
        self._t0 = None
        self._file_rows = 0
        if self._batch is None:
            self._start_batch()

    def _append(self, source: str, t: float, sample: Sample, robot_time: float | None,
                link: tuple[int, int] | None = None) -> None:
        self._append_arrays(source, t, robot_time, sample.y, sample.positions, sample.U,
                            sample.motors, sample.state, sample.batteries, link)

    def _append_arrays(self, source, t, robot_time, y, positions, U, motors, state,
                       batteries, link=None) -> None:
        if self._last_t.get(source) == t:
            self.rows_skipped += 1
            return
        row = (t, None if robot_time is None else float(robot_time),
               _as_row(y, GROUP_SIZES["y"], "y"),
               _as_row(positions, 2, "positions"),
               _as_row(U, GROUP_SIZES["U"], "U"),
               _as_row(motors, GROUP_SIZES["motors"], "motors"),
               None if batteries is None else _as_row(batteries, 2, "batteries"),
               None if state is None else _as_row(state, N_STATE, "state"),
               None if link is None else _as_row(link, GROUP_SIZES["link"], "link"))
        self._buf[source].append(row)  # one append: a signal handler never sees half a row
        self._last_t[source] = t
        self._file_rows += 1

    def _append_refs(self, t: float, refs: Any) -> None:
        if self._last_t.get("ref") == t:
            return
        self._buf["ref"].append((t, _as_row(refs, len(REF_NAMES), "refs")))
        self._last_t["ref"] = t

    def _events(self, t: float, controller: str, message: str) -> None:
        lines = []
        if controller and controller != self._controller:
            lines.append(f"controller: {controller}")
            self._controller = controller
        if message and message != self._last_message:
            lines.append(message)
        self._last_message = message
        if lines:
            def emit() -> None:
                self._rec.set_time(SIM_TIME, duration=t)
                for line in lines:
                    self._rec.log("/events", rr.TextLog(line))
            self._logs.append(emit)

    def _maybe_flush(self, t: float) -> None:
        if self._t0 is None:
            self._t0 = t
        due = t - self._t0 >= self.flush_period - 1e-9 or t < self._t0
        if self._batch is None and (due or self._cut is not None):
            self._start_batch()
        elif max(len(b) for b in self._buf.values()) >= MAX_BUFFER_ROWS:
            self._drain()  # the disk cannot keep up: wait rather than grow without bound
            self._start_batch()
        self._advance(STEP_BUDGET_S, MIN_STEPS_PER_CALL)

    # ------------------------------------------------------------------ writing
    # A batch is written by a generator that yields after every ``send_columns``: each logging
    # call advances it by a few sends (``_advance``), so no single call carries a whole batch
    # (about 80 sends in hardware mode, 3-14 ms in one go on this machine). ``flush``/``close``
    # drain it at once.
    def _start_batch(self) -> None:
        """Hand the rows buffered (a pending cut first) to a new batch; call with none in
        flight."""
        controller = self._controller
        if self._cut is not None:
            bufs, logs, controller = self._cut
            self._cut = None
            last = True
        else:
            self._t0 = None
            bufs, logs = self._buf, self._logs
            self._buf = {"sim": [], "real": [], "ref": [], "mocap": []}
            self._logs = []
            last = self._full_part == self._parts_cut + 1  # the size rule says: the last
            if last:
                self._file_rows = 0
        bufs = {k: v for k, v in bufs.items() if v}
        if bufs or logs or last:
            starts_with = self._part_controller  # if this batch is the first of a part
            if last:
                self._parts_cut += 1
                self._part_controller = controller  # in force where the next part starts
            self._batch = self._batch_steps(bufs, logs, last, starts_with)

    def _advance(self, budget_s: float, min_steps: int) -> None:
        gen = self._batch
        if gen is None:
            return
        end = time.perf_counter() + budget_s
        steps = 0
        try:
            while steps < min_steps or time.perf_counter() < end:
                if next(gen) is _WAIT:  # the previous batch is still being confirmed
                    break
                steps += 1
        except StopIteration:
            if self._batch is gen:
                self._batch = None
        except Exception as exc:  # noqa: BLE001 - a recorder must not take the session down
            self._batch = None
            self._fail(f"write error: {exc}", hard=True)

    def _drain(self) -> None:
        self._blocking = True
        try:
            while self._batch is not None:
                self._advance(math.inf, 1)
        finally:
            self._blocking = False

    def _wait_confirmed(self) -> None:
        """Block until the batch handed to the confirmer is on disk (or failed)."""
        if not self._confirm_idle.wait(self.flush_timeout + self.close_timeout):
            self._write_error = self._write_error or "write error: flush did not return"
        if self._write_error is not None and not self.failed:
            self._fail(self._write_error, hard=True)

    def _flush_all(self, final: bool = False) -> None:
        """Send everything buffered and wait for its confirmation; ``final``: and finish the
        file (its signals logged on change end with their last value)."""
        self._drain()
        while not self.failed and (self._cut is not None or any(self._buf.values())
                                   or self._logs):
            self._start_batch()
            self._drain()
        if final and not self.failed:
            self._wait_confirmed()
            if not self.failed and self._rec_open and not self._need_next:
                self._parts_cut += 1
                self._batch = self._batch_steps({}, [], True, self._part_controller)
                self._drain()
        self._wait_confirmed()

    def _await_confirmer(self) -> Iterator[object]:
        while not self._confirm_idle.is_set() and not self.failed:
            if self._blocking:
                self._wait_confirmed()
            else:
                yield _WAIT

    def _batch_steps(self, bufs: dict[str, list[tuple]], logs: list[Callable[[], None]],
                     last: bool, starts_with: str = "") -> Iterator[object]:
        """Send one batch, a step at a time, then hand its confirmation to the confirmer.

        Nothing is sent while the previous batch's flush is being confirmed, so the size the
        confirmer records after its flush is a message boundary (the file can be cut back to
        it). If the previous batch was its file's last, the confirmer first opens the next part
        (the loop goes on meanwhile, this batch waits). ``last``: the file ends with this batch;
        ``starts_with``: the controller in force where a part this batch begins starts.
        """
        self._inflight_rows = sum(len(r) for r in bufs.values())
        yield from self._await_confirmer()
        if self.failed:
            return
        if self._write_error is not None:
            self._fail(self._write_error, hard=True)
            return
        if self._need_next:
            self._confirm_idle.clear()
            self._confirm_q.put(("open",))
            yield from self._await_confirmer()
            if self.failed:
                return
            if self._roll_error is not None:
                self._fail(self._roll_error, hard=False)
                return
        try:
            free = self._free_bytes()
        except OSError as exc:
            self._fail(f"cannot check free space: {exc}", hard=False)
            return
        need = self.min_free_bytes
        if self.footer:
            need += FOOTER_BASE_BYTES + FOOTER_BYTES_PER_CHUNK * (
                self.chunks_sent - getattr(self, "_file_chunks0", 0))
        if free < need:
            self._fail(f"disk full ({free / 1e6:.0f} MB free, margin {need / 1e6:.0f} MB)",
                       hard=False)
            return
        if self._new_part and bufs:  # a part read alone still says which controller ran
            self._new_part = False
            if starts_with:
                t_first = min(rows[0][0] for rows in bufs.values())
                self._rec.set_time(SIM_TIME, duration=t_first)
                self._rec.log("/events", rr.TextLog(f"controller: {starts_with}"))
        for emit in logs:
            emit()
        yield
        for source, rows in bufs.items():
            if source == "ref":
                yield from self._send_refs(rows, last)
            elif source == "mocap":
                yield from self._send_mocap(rows)
            else:
                for part in ([r for r in rows if r[1] is not None],
                             [r for r in rows if r[1] is None]):
                    if part:
                        yield from self._send_part(source, part, last)
        if last:
            yield from self._send_held_ends()
        self._inflight_rows = 0
        self._confirm_idle.clear()
        self._confirm_q.put(("confirm", {source: len(rows) for source, rows in bufs.items()},
                             last, self.part))

    def _confirm_loop(self) -> None:
        """Confirmer thread: a blocking flush per batch, the only way Rerun 0.41 reports that its
        writer thread failed; then count the rows, note the file size and apply the size rule;
        close a file after its last batch; open the next part when asked."""
        while True:
            job = self._confirm_q.get()
            if job is None:
                return
            try:
                if job[0] == "open":
                    self._open_next()
                elif self._write_error is None:
                    _, counts, last, part = job
                    self._rec.flush(timeout_sec=self.flush_timeout)
                    size = self.size_bytes
                    with self._stats_lock:
                        for source, n in counts.items():
                            self.rows_logged[source] = self.rows_logged.get(source, 0) + n
                        grew, self._good_size = size - self._good_size, size
                    if last:
                        self._finish_file()
                    elif (self.split is not None and self.split.max_bytes is not None
                          and size + 2 * grew > self.split.max_bytes):
                        self._full_part = part  # the next batch started ends this file
            except Exception as exc:  # noqa: BLE001 - reported through status
                self._write_error = f"write error: {exc}"
                log.warning("recorder %s: %s", self.path, self._write_error)
            finally:
                self._confirm_idle.set()

    def _free_bytes(self) -> int:
        return shutil.disk_usage(os.path.dirname(os.path.abspath(self.path))).free

    # ------------------------------------------------------------------ files
    def _open_file(self, path: str) -> None:
        """Point the recording stream at ``path`` and write the static entities and the
        blueprint (raises if the file cannot be written). One stream serves every part: Rerun
        never frees a stream made from Python (see :class:`_Blueprints`)."""
        if self._rec is None:
            self._rec = rr.RecordingStream(APP_ID, recording_id=self.recording_id)
        rec = self._rec
        try:
            self._blueprints.save(rec, path, self.footer)
            rec.send_recording_name(self.recording_name)
            rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            rec.log("/params", rr.TextDocument(params_markdown(self.params),
                                               media_type=rr.MediaType.MARKDOWN), static=True)
            rec.log("/mode", rr.TextDocument(f"mode: {self.mode}"), static=True)
            for source in sources_of(self.mode):
                log_static_scene(rec, source, self.params)
            if self.mode == "hardware":
                log_static_outline(rec, "mocap", self.params)
            log_static_styling(rec, self.mode)
            rec.flush(timeout_sec=self.flush_timeout)
        except BaseException:
            self._close_stream(rec, flush_first=False)
            raise

    def _began(self, path: str) -> None:
        """The stream now writes ``path``, the current file."""
        if self.files and path != self.path:
            self._done_bytes += self.size_bytes
        self._rec_open, self.path = True, path
        self.part += 1
        self.files.append(path)
        self._good_size = self.size_bytes
        self._file_chunks0 = self.chunks_sent  # the footer of this file indexes what follows
        self._held = {}
        self._need_next = False
        self._new_part = self.part > 1

    def _start(self) -> None:
        """Open the first file (in the caller's thread); with a split, what an earlier
        recording of the same name left (the base file, its parts) goes first.

        Raises
        ------
        ValueError
            The file cannot be written.
        """
        try:
            if self.split is not None:
                for old in [self.base_path] * os.path.isfile(self.base_path) + parts_of(
                        self.base_path):
                    os.remove(old)
            self._open_file(self.path)
        except Exception as exc:  # rerun raises RuntimeError on a file it cannot write
            self._confirm_q.put(None)
            self.closed = True
            raise ValueError(f"cannot record to {self.path}: "
                             f"{getattr(exc, 'strerror', None) or exc}") from exc
        self._began(self.path)

    def _open_next(self) -> None:
        """Confirmer thread: open the next part, or say why not in ``_roll_error``."""
        nxt = part_path(self.base_path, self.part + 1)
        try:
            free = self._free_bytes()
            need = self.min_free_bytes + (FOOTER_BASE_BYTES if self.footer else 0)
            if free < need:
                self._roll_error = (f"disk full ({free / 1e6:.0f} MB free, margin "
                                    f"{need / 1e6:.0f} MB) before {os.path.basename(nxt)}")
                return
            self._open_file(nxt)
        except Exception as exc:  # noqa: BLE001 - reported through status
            self._roll_error = f"cannot start {os.path.basename(nxt)}: {exc}"
            with contextlib.suppress(OSError):
                os.remove(nxt)  # nothing of the session is in it yet
            return
        self._began(nxt)

    def _finish_file(self) -> None:
        """Confirmer thread: the current file's last batch is confirmed; close it (its footer,
        if any, is written now)."""
        self._rec_open = False
        self._close_stream(self._rec, flush_first=False)
        self._good_size = self.size_bytes
        self._need_next = True

    # ------------------------------------------------------------------ sending
    def _send_scalars(self, path: str, indexes: list, values: np.ndarray) -> None:
        """``send_columns`` of one scalar per row: the same arrow data ``rr.Scalars.columns``
        makes (a list<float64> column of unit-length rows), built without its per-call overhead,
        which dominated the recorder's cost (about 3x)."""
        column = rr.ComponentColumn(_SCALARS, _ArrowBatch(pa.array(values, type=pa.float64())),
                                    offsets=np.arange(values.shape[0] + 1, dtype=np.int32))
        self._rec.send_columns(path, indexes=indexes, columns=[column])
        self.chunks_sent += 1

    @staticmethod
    def _indexes(t: np.ndarray, rt: np.ndarray | None) -> list:
        idx = [rr.TimeColumn(SIM_TIME, duration=t)]
        if rt is not None:
            idx.append(rr.TimeColumn(ROBOT_TIME, duration=rt))
        return idx

    def _send_held(self, path: str, t: np.ndarray, rt: np.ndarray | None, v: np.ndarray,
                   last: bool) -> None:
        """A signal logged on change: of each run of equal values, its first and its last row
        (so a plot draws a step, not a ramp, and a reader holding each value until the next row
        gets every row's value); a file's first row and, at its end, its last. The batch's last
        row waits for the next batch to tell whether it ends a run."""
        prev = self._held.get(path)
        n = v.shape[0]
        same_prev = np.empty(n, dtype=bool)
        same_prev[1:] = _same(v[1:], v[:-1])
        same_prev[0] = prev is not None and bool(_same(v[:1], np.array([prev[2]]))[0])
        keep = ~same_prev
        keep[:-1] |= ~same_prev[1:]  # the row before a change ends its run
        keep[-1] |= last
        if prev is not None and not prev[3] and not same_prev[0]:
            # the previous batch's last row ended its run: send it now
            if (prev[1] is None) == (rt is None):
                t = np.r_[prev[0], t]
                rt = None if rt is None else np.r_[prev[1], rt]
                v = np.r_[prev[2], v]
                keep = np.r_[True, keep]
            else:
                self._send_scalars(path, self._indexes(np.array([prev[0]]), None if prev[1] is None
                                                       else np.array([prev[1]])),
                                   np.array([prev[2]]))
        self._held[path] = (float(t[-1]), None if rt is None else float(rt[-1]), float(v[-1]),
                            bool(keep[-1]))
        if keep.any():
            self._send_scalars(path, self._indexes(t[keep], None if rt is None else rt[keep]),
                               v[keep])

    def _send_held_ends(self) -> Iterator[None]:
        """A file's end: the last row of each signal logged on change, if not sent yet."""
        for path, (t, rt, v, sent) in list(self._held.items()):
            if not sent:
                self._send_scalars(path, self._indexes(np.array([t]), None if rt is None
                                                       else np.array([rt])), np.array([v]))
                self._held[path] = (t, rt, v, True)
                yield

    def _send_refs(self, rows: list[tuple], last: bool) -> Iterator[None]:
        t = np.array([r[0] for r in rows])
        vals = np.stack([r[1] for r in rows]).T.copy()
        for j, name in enumerate(REF_NAMES):
            self._send_held(entity("ref", name), t, None, vals[j], last)
            yield

    def _send_mocap(self, rows: list[tuple]) -> Iterator[None]:
        """Motion-capture poses: one scalar series per pose value and the outline's pose."""
        idx = [rr.TimeColumn(SIM_TIME, duration=np.array([r[0] for r in rows])),
               rr.TimeColumn(ROBOT_TIME, duration=np.array([r[1] for r in rows]))]
        vals = np.stack([r[2] for r in rows])
        for j, name in enumerate(MOCAP_NAMES):
            self._send_scalars(entity("mocap", name), idx, vals[:, j].copy())
            yield
        angles = vals[:, [MOCAP_NAMES.index(n) for n in ("phi", "theta", "psi")]]
        translation, cart_q, mast_q = poses(angles, vals[:, :2])
        for sub, columns in (("robot", rr.Transform3D.columns(translation=translation)),
                             ("robot/cart", rr.Transform3D.columns(quaternion=cart_q)),
                             ("robot/mast", rr.Transform3D.columns(quaternion=mast_q))):
            self._rec.send_columns(entity("mocap", sub), indexes=idx, columns=columns)
            self.chunks_sent += 1
            yield

    def _send_part(self, source: str, rows: list[tuple], last: bool) -> Iterator[None]:
        """Rows of one source that all have (or all lack) ``robot_time``."""
        t = np.array([r[0] for r in rows])
        has_rt = rows[0][1] is not None
        rt = np.array([r[1] for r in rows]) if has_rt else None
        idx = self._indexes(t, rt)
        fields = {"y": 2, "positions": 3, "U": 4, "motors": 5, "batteries": 6, "state": 7,
                  "link": 8}
        stacked: dict[str, np.ndarray] = {}
        for group, names, _units in GROUPS:
            k = fields[group]
            present = [i for i, r in enumerate(rows) if r[k] is not None]
            if not present:
                continue
            vals = np.stack([rows[i][k] for i in present])
            stacked[group] = vals
            cols = vals.T.copy()  # contiguous per signal
            if len(present) == len(rows):
                gt, grt, gidx = t, rt, idx
            else:  # e.g. batteries reported on some ticks only
                gt, grt = t[present], None if rt is None else rt[present]
                gidx = self._indexes(gt, grt)
            for j, name in enumerate(names):
                if group in HELD_GROUPS:
                    self._send_held(entity(source, name), gt, grt, cols[j], last)
                else:
                    self._send_scalars(entity(source, name), gidx, cols[j])
                yield
        # 3D pose: a simulation from its true state, the robot from its measurements.
        if "state" in stacked and len(stacked["state"]) == len(rows):
            st = stacked["state"]
            angles, xy = st[:, [State.PHI, State.THETA, State.PSI]], st[:, [State.X, State.Y]]
        else:
            angles = stacked["y"][:, [Output.PHI, Output.THETA, Output.PSI]]
            xy = stacked["positions"]
        translation, cart_q, mast_q = poses(angles, xy)
        yield
        for sub, columns in (("robot", rr.Transform3D.columns(translation=translation)),
                             ("robot/cart", rr.Transform3D.columns(quaternion=cart_q)),
                             ("robot/mast", rr.Transform3D.columns(quaternion=mast_q))):
            self._rec.send_columns(entity(source, sub), indexes=idx, columns=columns)
            self.chunks_sent += 1
            yield

    # ------------------------------------------------------------------ stopping
    def _fail(self, message: str, *, hard: bool) -> None:
        if self.failed:
            return
        self.failed = True
        self.message = message
        cut = sum(len(b) for b in self._cut[0].values()) if self._cut is not None else 0
        self.rows_dropped += sum(len(b) for b in self._buf.values()) + self._inflight_rows + cut
        self._buf = {"sim": [], "real": [], "ref": [], "mocap": []}
        self._logs = []
        self._cut = None
        self._batch = None
        self._inflight_rows = 0
        log.warning("recorder %s: recording stopped: %s", self.path, message)
        if hard:
            self._detach(flush_first=False)
            # The writer died mid-message: cut the file back to the last confirmed boundary.
            with self._stats_lock, contextlib.suppress(OSError):
                if self.size_bytes > self._good_size:
                    os.truncate(self.path, self._good_size)
        else:
            self._detach(flush_first=True)  # a clean stop: the footer is written
        self.closed = True

    def _detach(self, *, flush_first: bool) -> None:
        """End the confirmer and close the current file, if open."""
        self._confirm_q.put(None)  # the confirmer ends after the job it is on
        if self._rec is not None and self._rec_open:
            self._rec_open = False
            self._close_stream(self._rec, flush_first=flush_first)

    def _close_stream(self, rec: rr.RecordingStream, *, flush_first: bool) -> None:
        """Disconnect a file sink (writes the footer) without blocking the caller for long."""
        def finish() -> None:
            with contextlib.suppress(Exception):
                if flush_first:
                    rec.flush(timeout_sec=self.flush_timeout)
                rec.disconnect()

        worker = threading.Thread(target=finish, name="rada-recorder-close", daemon=True)
        worker.start()
        worker.join(self.close_timeout)
        if worker.is_alive():
            # Rerun is wedged on a dead writer: its at-exit hook would block the process forever.
            log.warning("recorder %s: rerun did not close the file in %.0f s", self.path,
                        self.close_timeout)
            rr.unregister_shutdown()
            atexit.register(_bounded_rerun_shutdown, self.close_timeout)

    def _close(self) -> None:
        if self.closed:
            return
        if not self.failed:
            self._flush_all(final=True)
        if not self.failed:
            self._detach(flush_first=True)
            self._good_size = self.size_bytes
        self.closed = True


def _bounded_rerun_shutdown(timeout: float) -> None:
    """Rerun's at-exit shutdown, abandoned after ``timeout`` seconds (installed only when Rerun
    is wedged on a dead file writer)."""
    worker = threading.Thread(target=rr.rerun_shutdown, daemon=True)
    worker.start()
    worker.join(timeout)


# ---------------------------------------------------------------------------- opening
def _check_path(path: str, min_free_mb: float) -> str:
    if not isinstance(path, (str, os.PathLike)) or not str(path):
        raise ValueError("recording path must be a non-empty file name")
    p = os.path.abspath(os.fspath(path))
    d = os.path.dirname(p)
    if not os.path.isdir(d):
        raise ValueError(f"cannot record to {path}: directory {d} does not exist")
    if os.path.isdir(p):
        raise ValueError(f"cannot record to {path}: it is a directory")
    if not os.access(d, os.W_OK | os.X_OK):
        raise ValueError(f"cannot record to {path}: directory {d} is not writable")
    if os.path.exists(p) and not os.access(p, os.W_OK):
        raise ValueError(f"cannot record to {path}: the file is not writable")
    free = shutil.disk_usage(d).free
    if free < min_free_mb * 1e6:
        raise ValueError(f"cannot record to {path}: only {free / 1e6:.0f} MB free "
                         f"(need {min_free_mb:.0f} MB)")
    return p


def check_recording_path(path: str, min_free_mb: float = MIN_FREE_MB) -> str:
    """The absolute path if a recording can be written there, else ``ValueError`` saying why."""
    return _check_path(path, min_free_mb)


def open_recorder(path: str, mode: str, params: Params, *, flush_period: float = FLUSH_PERIOD_S,
                  min_free_mb: float = MIN_FREE_MB, flush_timeout: float = FLUSH_TIMEOUT_S,
                  close_timeout: float = CLOSE_TIMEOUT_S, recording_name: str | None = None,
                  footer: bool = True, split: Split | str | None = None) -> Recorder:
    """Start recording a session to ``path`` (or, with ``split``, to the set named after it).

    Parameters
    ----------
    path : str
        The ``.rrd`` file to write (overwritten). Its directory must exist and be writable.
        With ``split`` the files are ``path``'s parts (``run.rrd``: ``run-0001.rrd``, ...; see
        :mod:`app.record.sets`), and ``path`` itself and any parts an earlier recording of
        that name left are removed first, as a single file would be overwritten.
    mode : {'sim', 'scenario', 'hardware'}
        What ``Snapshot.main`` is; hardware recordings have ``/real`` and the shadow ``/sim``.
    params : Params
        Logged once per file as the static parameter table and used for the 3D geometry.
    flush_period : float
        Seconds of data buffered before a batch is written.
    min_free_mb : float
        Stop recording cleanly when the disk has less than this much free space.
    flush_timeout : float
        Bound on the blocking flush after each batch; exceeding it counts as a write failure.
    close_timeout : float
        Bound on closing the file sink (Rerun can block forever on a dead writer).
    recording_name : str, optional
        Name shown in the viewer's recording list (default: the file name given).
    footer : bool
        Write Rerun's footer (a manifest of every chunk) at close. Rerun keeps that manifest in
        memory until then, about 1.3 kB per chunk here; pass False for sessions of unbounded
        length (see "Memory and the footer" above).
    split : Split or str, optional
        Start a new file after this much recorded time or before this size
        (:func:`app.record.sets.parse_split`: ``"1h"``, ``"500MB"``); see "Splitting" above.

    Returns
    -------
    Recorder

    Raises
    ------
    ValueError
        Unknown mode, a path whose directory is missing or not writable, too little free space,
        a bad split, or a file Rerun cannot create.
    """
    if mode not in MODES:
        raise ValueError(f"unknown recorder mode {mode!r}; choose one of {', '.join(MODES)}")
    if isinstance(split, str):
        split = parse_split(split)
    p = _check_path(path, min_free_mb)
    recorder = Recorder(p, mode, params, flush_period=flush_period, min_free_mb=min_free_mb,
                        flush_timeout=flush_timeout, close_timeout=close_timeout, footer=footer,
                        split=split, recording_name=recording_name)
    with recorder._locked():
        recorder._start()
    return recorder


# ---------------------------------------------------------------------------- signals
def install_signal_flush(recorder: Recorder,
                         signals: Sequence[int] = (signal.SIGTERM, signal.SIGINT)
                         ) -> Callable[[], None]:
    """Make SIGTERM and SIGINT close ``recorder`` (flush + footer) before the process exits.

    The handler closes the file and then does what the previous handler would have done: calls
    it if it was a Python function (SIGINT's default raises ``KeyboardInterrupt``), does nothing
    if it was ``SIG_IGN``, and otherwise raises ``SystemExit(128 + signum)``. If the signal
    interrupts a recorder method on the main thread, the close runs as that method returns. The
    resulting file passes ``rerun rrd verify FILE``.

    Must be called from the main thread (Python delivers signals there).

    Parameters
    ----------
    recorder : Recorder
    signals : sequence of int
        The signals to handle.

    Returns
    -------
    callable
        Restores the previous handlers.
    """
    previous = {s: signal.getsignal(s) for s in signals}

    def chain(signum: int, frame: Any) -> None:
        prev = previous.get(signum)
        if callable(prev):
            prev(signum, frame)
        elif prev == signal.SIG_IGN:
            return
        else:
            raise SystemExit(128 + signum)

    def handler(signum: int, frame: Any) -> None:
        if recorder._owner == threading.get_ident():
            # Interrupted inside a recorder method on this thread: finish it first.
            recorder._deferred_signal = (signum, frame)
            return
        if recorder._lock.acquire(timeout=recorder.close_timeout):
            try:
                recorder._close()
            finally:
                recorder._lock.release()
        chain(signum, frame)

    def deferred(signum: int, frame: Any) -> None:
        recorder.close()
        chain(signum, frame)

    recorder._on_deferred_signal = deferred
    for s in signals:
        signal.signal(s, handler)

    def restore() -> None:
        recorder._on_deferred_signal = None
        for s, h in previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)

    return restore
