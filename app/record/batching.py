"""Batching and the confirmer thread of a recording: rows buffered, written as a batch of
``send_columns`` calls (one chunk per signal) spread over the logging calls, and confirmed on
disk by a helper thread, so that the session loop never waits for the disk.

A batch is a generator that yields after every ``send_columns``: each logging call advances it
by a few sends (:data:`STEP_BUDGET_S`, :data:`MIN_STEPS_PER_CALL`); ``flush`` and ``close``
drain it at once. Nothing is sent while the previous batch's blocking flush is being confirmed
(the only way Rerun 0.41 reports that its file writer died), so the file size the confirmer
notes after each flush is a message boundary the file can be cut back to after a write error.
Before every batch the free space is checked against a margin (plus the footer's reserve), so
a filling disk stops the recording cleanly. Signals logged on change (references, batteries:
``app.record.schema.HELD_GROUPS``) keep the first and last row of each run of equal values.
This is a part of :class:`app.record.writer.Recorder`.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import shutil
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pyarrow as pa
import rerun as rr

from app.record.schema import (
    GROUPS,
    HELD_GROUPS,
    MOCAP_NAMES,
    ROBOT_TIME,
    SIM_TIME,
    entity,
    poses,
)
from rada_model.names import REF_NAMES, Output, State

log = logging.getLogger("app.record.writer")  # the recorder's one logger

STEP_BUDGET_S = 0.0004
"""Time a logging call may spend writing the batch in flight [s]."""
MIN_STEPS_PER_CALL = 4
"""Sends per logging call at least."""
MAX_BUFFER_ROWS = 1000
"""Rows of one source buffered at most: beyond, a logging call waits for the disk."""
FOOTER_BASE_BYTES = 1_000_000
FOOTER_BYTES_PER_CHUNK = 64
"""The free-space reserve for a footer written at close: a base, and so much per chunk."""

_SCALARS = rr.Scalars.descriptor_scalars()
_WAIT = object()  # yielded by a batch that waits for the previous one's confirmation


class _ArrowBatch:
    """A ready arrow array as a ``rerun.ComponentBatchLike``."""

    __slots__ = ("array",)

    def __init__(self, array: pa.Array) -> None:
        self.array = array

    def as_arrow_array(self) -> pa.Array:
        return self.array


def _same(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Element-wise equality in which NaN equals NaN (a value held, even if not a number)."""
    return (a == b) | (np.isnan(a) & np.isnan(b))


class Batching:
    """Batches and their confirmation for :class:`app.record.writer.Recorder` (a mixin: its
    state is the recorder's)."""

    def _init_batching(self) -> None:
        self.chunks_sent = 0
        self.rows_logged: dict[str, int] = {"sim": 0, "real": 0, "ref": 0}
        self._batch: Iterator[object] | None = None
        self._blocking = False
        self._inflight_rows = 0
        # Signals logged on change: per entity path the last row seen (t, robot_time, value,
        # whether it was sent), forgotten at the start of each file.
        self._held: dict[str, tuple[float, float | None, float, bool]] = {}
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

    # ------------------------------------------------------------------ batches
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

    # ------------------------------------------------------------------ sending
    def _send_scalars(self, path: str, indexes: list, values: np.ndarray) -> None:
        """``send_columns`` of one scalar per row: the same arrow data ``rr.Scalars.columns``
        makes (a list<float64> column of unit-length rows), built without its per-call overhead,
        which dominated the recorder's cost (``bench/recorder_log.py``)."""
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
