"""The recorder: one session (simulator, robot, shadow, references, motion capture) written to
one Rerun ``.rrd`` file, or to a split set of files in sequence.

One :class:`Recorder` per session writes one explicit ``rr.RecordingStream`` (never the global
one). It is shaped by the session loop it sits under: no logging call waits for the disk or
raises for a write problem. Rows are buffered and written every 2 s of data as one chunk per
signal (:mod:`app.record.batching`, which also confirms each batch on a helper thread), files
are opened, cut and closed by :mod:`app.record.rotation`, and SIGTERM/SIGINT close the file by
:mod:`app.record.signals`. A full disk or a write error stops the recording cleanly: everything
confirmed stays readable (the file is cut back to its last confirmed batch), :attr:`Recorder.status`
says why, and later calls are no-ops. The consoles record without Rerun's footer, whose
manifest Rerun keeps in memory until the file closes (a session has no length bound); each file
closed cleanly gets it afterwards from a process of its own (:mod:`app.record.finish`), so
``rada verify`` finds it complete and review loads it fast. The entity paths, units and
blueprint are :mod:`app.record.schema`'s.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import threading
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import rerun as rr

from app.record.batching import Batching
from app.record.rotation import Rotation
from app.record.schema import (
    GROUP_SIZES,
    MOCAP_NAMES,
    MODES,
    ROBOT_TIME,
    SIM_TIME,
    SOURCES,
    metrics_markdown,
)
from app.record.sets import Split, parse_split
from app.record.signals import install_signal_flush
from app.snapshot import Snapshot
from app.vendor import rerun_private
from controllers.closed_loop import Sample
from rada_model.names import N_STATE, REF_NAMES
from rada_model.parameters import Params

log = logging.getLogger(__name__)

FLUSH_PERIOD_S = 2.0
"""Seconds of data per batch."""
MIN_FREE_MB = 50.0
"""The recording stops cleanly when the disk has less free [MB]."""
FLUSH_TIMEOUT_S = 2.0
"""Bound on the blocking flush that confirms a batch [s]; beyond, it is a write failure."""
CLOSE_TIMEOUT_S = 5.0
"""Bound on closing a file sink [s] (Rerun can block for ever on a dead writer)."""


def _as_row(a: Any, n: int, what: str) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.flags.writeable:  # not a published (frozen) snapshot array: the caller may reuse it
        arr = arr.copy()
    if arr.shape != (n,):
        raise ValueError(f"{what} must have shape ({n},), got {arr.shape}")
    return arr


class Recorder(Rotation, Batching):
    """Writes one session into one ``.rrd`` file, or a set of them. Create with
    :func:`open_recorder`.

    Thread-safe: every public method takes one lock, so the session loop may log from its thread
    while a signal handler in the main thread closes the file. Logging calls do not wait for the
    disk: a batch is sent a few ``send_columns`` per call, and the blocking flush that confirms it
    runs in a helper thread, which also closes a finished part of a set and opens the next one
    (:mod:`app.record.batching`).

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
    finish : bool
        Without a footer: each file closed cleanly is given it afterwards, by a process of its
        own (:mod:`app.record.finish`; :attr:`finishers`).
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
                 recording_name: str | None = None, finish: bool = False) -> None:
        """Use :func:`open_recorder`, which checks the path and opens the first file."""
        self.recording_id = str(uuid.uuid4())
        self.recording_name = recording_name or os.path.basename(path)
        self.mode = mode
        self.params = params
        self.flush_period = float(flush_period)
        self.min_free_bytes = int(min_free_mb * 1e6)
        self.flush_timeout = float(flush_timeout)
        self.close_timeout = float(close_timeout)
        self.footer = bool(footer)
        self.finish = bool(finish) and not self.footer
        self.finishers: list = []  # app.record.finish, one per file closed cleanly
        self.rows_dropped = 0
        self.rows_skipped = 0
        self.failed = False
        self.closed = False
        self.message = ""
        self._lock = threading.Lock()
        self._owner: int | None = None
        self._deferred_signal: tuple[int, Any, Callable[[int, Any], None]] | None = None
        self._buf: dict[str, list[tuple]] = {"sim": [], "real": [], "ref": [], "mocap": []}
        self._logs: list[Callable[[], None]] = []  # rr.log calls, sent within the next batch
        self._t0: float | None = None
        self._last_t: dict[str, float] = {}
        self._controller = ""
        self._last_message = ""
        self._init_rotation(path, split)
        self._init_batching()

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
        if pending is not None:
            signum, frame, then = pending
            self.close()
            then(signum, frame)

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

    def log_design(self, t: float, where: str, name: str, uid: str, data: dict | None,
                   robot_time: float | None = None, label: str = "") -> None:
        """A design taking effect: a ``/design`` text log row (``design in force on WHERE:
        NAME ID LABEL`` and the weights or gains as JSON, ``null`` for the thesis's) and the
        same first line in ``/events``, at ``sim_time = t`` (and ``robot_time`` when given).

        Parameters
        ----------
        where : str
            ``robot``, ``shadow`` or ``sim``.
        uid : str
            The controller's id (16 hex digits, ``controllers.onboard.id_hex``; all zeros: the
            robot's built-in design).
        """
        import json
        with self._locked():
            if not self._accepting():
                return
            head = (f"design in force on {where}: {name} {uid}"
                    + (f" {label}" if label else ""))
            body = json.dumps(data, sort_keys=True)

            def emit() -> None:
                self._rec.set_time(SIM_TIME, duration=t)
                if robot_time is not None:
                    self._rec.set_time(ROBOT_TIME, duration=robot_time)
                self._rec.log("/design", rr.TextLog(f"{head}\n{body}"))
                self._rec.log("/events", rr.TextLog(head))
                if robot_time is not None:
                    self._rec.disable_timeline(ROBOT_TIME)
            self._logs.append(emit)

    def flush(self) -> None:
        """Write everything buffered now and wait until Rerun has written it to the file."""
        with self._locked():
            if self._accepting():
                self._flush_all()

    def close(self) -> None:
        """Flush buffered rows, finish the file (footer) and detach. Idempotent, never raises."""
        with self._locked():
            self._close()

    def close_on_signal(self, signum: int, frame: Any, then: Callable[[int, Any], None]) -> None:
        """Close the file from a signal handler on the main thread, then call ``then(signum,
        frame)`` (:func:`app.record.signals.install_signal_flush`). If the signal interrupted a
        recorder method on this thread, both run as that method returns; otherwise the close
        waits for another thread's call at most :attr:`close_timeout` seconds."""
        if self._owner == threading.get_ident():
            self._deferred_signal = (signum, frame, then)
            return
        if self._lock.acquire(timeout=self.close_timeout):
            try:
                self._close()
            finally:
                self._lock.release()
        then(signum, frame)

    # ------------------------------------------------------------------ buffering
    def _accepting(self) -> bool:
        if self._write_error is not None and not self.failed:
            self._fail(self._write_error, hard=True)
        if self.failed or self.closed:
            self.rows_dropped += 1
            return False
        return True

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
            rerun_private.bound_shutdown(self.close_timeout)

    def _close(self) -> None:
        if self.closed:
            return
        if not self.failed:
            self._flush_all(final=True)
        if not self.failed:
            self._detach(flush_first=True)
            self._good_size = self.size_bytes
            self._finished(self.path, wait=True)
        self.closed = True

    def _finished(self, path: str, wait: bool = False) -> None:
        """``path`` is closed cleanly: give it its footer (``finish``), waiting a little at
        the session's end (:data:`app.record.finish.WAIT_S`)."""
        if not self.finish:
            return
        from app.record import finish
        f = finish.start(path)
        self.finishers.append(f)
        if wait:
            f.wait(finish.WAIT_S)
            for done in self.finishers:  # a part of a split set too, if it failed meanwhile
                if done.failed:
                    log.warning("recorder %s: %s", done.path, done.status)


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
    """The absolute path if a recording can be written there (and the installed Rerun is one
    the recorder was written for), else ``ValueError`` saying why in one line."""
    rerun_private.check()
    return _check_path(path, min_free_mb)


def open_recorder(path: str, mode: str, params: Params, *, flush_period: float = FLUSH_PERIOD_S,
                  min_free_mb: float = MIN_FREE_MB, flush_timeout: float = FLUSH_TIMEOUT_S,
                  close_timeout: float = CLOSE_TIMEOUT_S, recording_name: str | None = None,
                  footer: bool = True, split: Split | str | None = None,
                  finish: bool = False) -> Recorder:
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
        memory until then (``docs/measurements.md``); pass False for sessions of unbounded
        length.
    finish : bool
        Without ``footer``: give each file its footer once it is closed cleanly, in a process
        of its own (:mod:`app.record.finish`), so that review loads it fast and ``rada verify``
        finds it complete.
    split : Split or str, optional
        Start a new file after this much recorded time or before this size
        (:func:`app.record.sets.parse_split`: ``"1h"``, ``"500MB"``; :mod:`app.record.rotation`).

    Returns
    -------
    Recorder

    Raises
    ------
    ValueError
        Unknown mode, a path whose directory is missing or not writable, too little free space,
        a bad split, a file Rerun cannot create, or a Rerun the recorder was not written for
        (``app.vendor.rerun_private``).
    """
    if mode not in MODES:
        raise ValueError(f"unknown recorder mode {mode!r}; choose one of {', '.join(MODES)}")
    if isinstance(split, str):
        split = parse_split(split)
    rerun_private.check()
    p = _check_path(path, min_free_mb)
    recorder = Recorder(p, mode, params, flush_period=flush_period, min_free_mb=min_free_mb,
                        flush_timeout=flush_timeout, close_timeout=close_timeout, footer=footer,
                        split=split, recording_name=recording_name, finish=finish)
    with recorder._locked():
        recorder._start()
    return recorder


__all__ = ["CLOSE_TIMEOUT_S", "FLUSH_PERIOD_S", "FLUSH_TIMEOUT_S", "MIN_FREE_MB", "Recorder",
           "check_recording_path", "install_signal_flush", "open_recorder"]
