"""The recording writer: a session's simulator, robot and references in one ``.rrd`` file.

One :class:`Recorder` per session writes one explicit ``rr.RecordingStream`` (never the global
one) to a file. Samples are buffered and written with ``send_columns`` (one chunk per signal)
every 2 s of data (``FLUSH_PERIOD_S``), not one ``rr.log`` per signal per tick.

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
in flight (a few seconds of data).

The entity paths, units and blueprint are ``app.record.schema``'s.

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
per hour of wall time (1.2 per simulated hour), the same probe.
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
    MODES,
    ROBOT_TIME,
    SIM_TIME,
    SOURCES,
    blueprint,
    entity,
    log_static_scene,
    log_static_styling,
    metrics_markdown,
    params_markdown,
    poses,
    sources_of,
)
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


class Recorder:
    """Writes one session into one ``.rrd`` file. Create with :func:`open_recorder`.

    Thread-safe: every public method takes one lock, so the session loop may log from its thread
    while a signal handler in the main thread closes the file. Logging calls do not wait for the
    disk: a batch is sent a few ``send_columns`` per call, and the blocking flush that confirms it
    runs in a helper thread (see :meth:`_batch_steps`).

    Attributes
    ----------
    path : str
        The file being written.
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
        ``send_columns`` calls so far (each is one chunk in the file).
    footer : bool
        Whether the file gets a footer at close (see :func:`open_recorder`).
    failed : bool
        True once the recording stopped on a write problem (see :attr:`status`).
    closed : bool
        True once the file is finished (or abandoned after a failure).
    message : str
        Why it stopped (empty while healthy).
    """

    def __init__(self, rec: rr.RecordingStream, path: str, mode: str, params: Params, *,
                 flush_period: float = FLUSH_PERIOD_S, min_free_mb: float = MIN_FREE_MB,
                 flush_timeout: float = FLUSH_TIMEOUT_S,
                 close_timeout: float = CLOSE_TIMEOUT_S, footer: bool = True) -> None:
        """Use :func:`open_recorder`, which checks the path and starts the file sink."""
        self._rec = rec
        self.path = path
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
        self._lock = threading.Lock()
        self._owner: int | None = None
        self._deferred_signal: tuple[int, Any] | None = None
        self._on_deferred_signal: Callable[[int, Any], None] | None = None
        self._buf: dict[str, list[tuple]] = {"sim": [], "real": [], "ref": []}
        self._logs: list[Callable[[], None]] = []  # rr.log calls, sent within the next batch
        self._t0: float | None = None
        self._last_t: dict[str, float] = {}
        self._controller = ""
        self._last_message = ""
        self._batch: Iterator[object] | None = None
        self._blocking = False
        self._inflight_rows = 0
        # The confirmer thread: blocking flushes, off the caller's thread.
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
        """Current size of the file [bytes] (0 if it cannot be read)."""
        try:
            return os.path.getsize(self.path)
        except OSError:
            return 0

    @property
    def status(self) -> str:
        """One line for the health bar, e.g. ``recording: 12.3 MB``."""
        size = f"{self.size_bytes / 1e6:.1f} MB"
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
        ``snapshot.shadow`` the shadow simulation (``/sim``). ``snapshot.refs`` goes to ``/ref``.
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
            if self.mode == "hardware":
                self._append("real", t, snapshot.main, snapshot.robot_time)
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
            self._append(source, t, sample, robot_time if source == "real" else None)
            if refs is not None:
                self._append_refs(t, refs)
            self._maybe_flush(t)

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

    def _append(self, source: str, t: float, sample: Sample, robot_time: float | None) -> None:
        self._append_arrays(source, t, robot_time, sample.y, sample.positions, sample.U,
                            sample.motors, sample.state, sample.batteries)

    def _append_arrays(self, source, t, robot_time, y, positions, U, motors, state,
                       batteries) -> None:
        if self._last_t.get(source) == t:
            self.rows_skipped += 1
            return
        row = (t, None if robot_time is None else float(robot_time),
               _as_row(y, GROUP_SIZES["y"], "y"),
               _as_row(positions, 2, "positions"),
               _as_row(U, GROUP_SIZES["U"], "U"),
               _as_row(motors, GROUP_SIZES["motors"], "motors"),
               None if batteries is None else _as_row(batteries, 2, "batteries"),
               None if state is None else _as_row(state, N_STATE, "state"))
        self._buf[source].append(row)  # one append: a signal handler never sees half a row
        self._last_t[source] = t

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
        if due and self._batch is None:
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
        self._t0 = None
        bufs = {k: v for k, v in self._buf.items() if v}
        logs, self._logs = self._logs, []
        self._buf = {"sim": [], "real": [], "ref": []}
        if bufs or logs:
            self._batch = self._batch_steps(bufs, logs)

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

    def _flush_all(self) -> None:
        self._drain()
        self._start_batch()
        self._drain()
        self._wait_confirmed()

    def _batch_steps(self, bufs: dict[str, list[tuple]],
                     logs: list[Callable[[], None]]) -> Iterator[object]:
        """Send one batch, a step at a time, then hand its confirmation to the confirmer.

        Nothing is sent while the previous batch's flush is being confirmed, so the size the
        confirmer records after its flush is a message boundary (the file can be cut back to it).
        """
        self._inflight_rows = sum(len(r) for r in bufs.values())
        while not self._confirm_idle.is_set():
            if self._blocking:
                self._wait_confirmed()
            else:
                yield _WAIT
        if self._write_error is not None:
            self._fail(self._write_error, hard=True)
            return
        try:
            free = self._free_bytes()
        except OSError as exc:
            self._fail(f"cannot check free space: {exc}", hard=False)
            return
        need = self.min_free_bytes
        if self.footer:
            need += FOOTER_BASE_BYTES + FOOTER_BYTES_PER_CHUNK * self.chunks_sent
        if free < need:
            self._fail(f"disk full ({free / 1e6:.0f} MB free, margin {need / 1e6:.0f} MB)",
                       hard=False)
            return
        for emit in logs:
            emit()
        yield
        for source, rows in bufs.items():
            if source == "ref":
                yield from self._send_refs(rows)
            else:
                for part in ([r for r in rows if r[1] is not None],
                             [r for r in rows if r[1] is None]):
                    if part:
                        yield from self._send_part(source, part)
        self._inflight_rows = 0
        self._confirm_idle.clear()
        self._confirm_q.put({source: len(rows) for source, rows in bufs.items()})

    def _confirm_loop(self) -> None:
        """Confirmer thread: a blocking flush per batch, the only way Rerun 0.41 reports that its
        writer thread failed; then count the rows and note the file size."""
        while True:
            counts = self._confirm_q.get()
            if counts is None:
                return
            try:
                if self._write_error is None:
                    self._rec.flush(timeout_sec=self.flush_timeout)
                    size = self.size_bytes
                    with self._stats_lock:
                        for source, n in counts.items():
                            self.rows_logged[source] += n
                        self._good_size = size
            except Exception as exc:  # noqa: BLE001 - reported through status
                self._write_error = f"write error: {exc}"
                log.warning("recorder %s: %s", self.path, self._write_error)
            finally:
                self._confirm_idle.set()

    def _free_bytes(self) -> int:
        return shutil.disk_usage(os.path.dirname(os.path.abspath(self.path))).free

    def _send_scalars(self, path: str, indexes: list, values: np.ndarray) -> None:
        """``send_columns`` of one scalar per row: the same arrow data ``rr.Scalars.columns``
        makes (a list<float64> column of unit-length rows), built without its per-call overhead,
        which dominated the recorder's cost (about 3x)."""
        column = rr.ComponentColumn(_SCALARS, _ArrowBatch(pa.array(values, type=pa.float64())),
                                    offsets=np.arange(values.shape[0] + 1, dtype=np.int32))
        self._rec.send_columns(path, indexes=indexes, columns=[column])
        self.chunks_sent += 1

    def _send_refs(self, rows: list[tuple]) -> Iterator[None]:
        t = np.array([r[0] for r in rows])
        vals = np.stack([r[1] for r in rows]).T.copy()
        idx = [rr.TimeColumn(SIM_TIME, duration=t)]
        for j, name in enumerate(REF_NAMES):
            self._send_scalars(entity("ref", name), idx, vals[j])
            yield

    def _send_part(self, source: str, rows: list[tuple]) -> Iterator[None]:
        """Rows of one source that all have (or all lack) ``robot_time``."""
        t = np.array([r[0] for r in rows])
        has_rt = rows[0][1] is not None
        idx = [rr.TimeColumn(SIM_TIME, duration=t)]
        if has_rt:
            idx.append(rr.TimeColumn(ROBOT_TIME, duration=np.array([r[1] for r in rows])))
        fields = {"y": 2, "positions": 3, "U": 4, "motors": 5, "batteries": 6, "state": 7}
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
                gidx = idx
            else:  # e.g. batteries reported on some ticks only
                gidx = [rr.TimeColumn(SIM_TIME, duration=t[present])]
                if has_rt:
                    gidx.append(rr.TimeColumn(ROBOT_TIME,
                                              duration=np.array([rows[i][1] for i in present])))
            for j, name in enumerate(names):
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
    def _guard(self, fn: Callable[[], None]) -> None:
        """Run a write; any exception marks the recorder failed instead of reaching the caller."""
        try:
            fn()
        except Exception as exc:  # noqa: BLE001 - a recorder must not take the session down
            self._fail(f"write error: {exc}", hard=True)

    def _fail(self, message: str, *, hard: bool) -> None:
        if self.failed:
            return
        self.failed = True
        self.message = message
        self.rows_dropped += sum(len(b) for b in self._buf.values()) + self._inflight_rows
        self._buf = {"sim": [], "real": [], "ref": []}
        self._logs = []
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
        """Disconnect the file sink (writes the footer) without blocking the caller for long."""
        self._confirm_q.put(None)  # the confirmer ends after the batch it is on
        rec = self._rec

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
            self._flush_all()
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
                  footer: bool = True) -> Recorder:
    """Start recording a session to ``path``.

    Parameters
    ----------
    path : str
        The ``.rrd`` file to write (overwritten). Its directory must exist and be writable.
    mode : {'sim', 'scenario', 'hardware'}
        What ``Snapshot.main`` is; hardware recordings have ``/real`` and the shadow ``/sim``.
    params : Params
        Logged once as the static parameter table and used for the 3D geometry.
    flush_period : float
        Seconds of data buffered before a batch is written.
    min_free_mb : float
        Stop recording cleanly when the disk has less than this much free space.
    flush_timeout : float
        Bound on the blocking flush after each batch; exceeding it counts as a write failure.
    close_timeout : float
        Bound on closing the file sink (Rerun can block forever on a dead writer).
    recording_name : str, optional
        Name shown in the viewer's recording list (default: the file name).
    footer : bool
        Write Rerun's footer (a manifest of every chunk) at close. Rerun keeps that manifest in
        memory until then, about 1.3 kB per chunk here (820 MB per hour of sim data); pass
        False for sessions of unbounded length (see "Memory and the footer" above).

    Returns
    -------
    Recorder

    Raises
    ------
    ValueError
        Unknown mode, a path whose directory is missing or not writable, too little free space, or
        a file Rerun cannot create.
    """
    if mode not in MODES:
        raise ValueError(f"unknown recorder mode {mode!r}; choose one of {', '.join(MODES)}")
    p = _check_path(path, min_free_mb)
    rec = rr.RecordingStream(APP_ID, recording_id=uuid.uuid4())
    try:
        rec.save(p, default_blueprint=blueprint(mode), write_footer=footer)
    except Exception as exc:  # rerun raises RuntimeError on a file it cannot write
        raise ValueError(f"cannot record to {path}: {exc}") from exc
    recorder = Recorder(rec, p, mode, params, flush_period=flush_period,
                        min_free_mb=min_free_mb, flush_timeout=flush_timeout,
                        close_timeout=close_timeout, footer=footer)
    with recorder._locked():
        def statics() -> None:
            rec.send_recording_name(recording_name or os.path.basename(p))
            rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            rec.log("/params", rr.TextDocument(params_markdown(params),
                                               media_type=rr.MediaType.MARKDOWN), static=True)
            rec.log("/mode", rr.TextDocument(f"mode: {mode}"), static=True)
            for source in sources_of(mode):
                log_static_scene(rec, source, params)
            log_static_styling(rec, mode)
            rec.flush(timeout_sec=flush_timeout)
        recorder._guard(statics)
        recorder._good_size = recorder.size_bytes
    if recorder.failed:
        raise ValueError(f"cannot record to {path}: {recorder.message}")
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
