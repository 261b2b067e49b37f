"""File rotation of a recording: which batch ends a file, and opening and closing the files of a
split set (``--record-split``; the set's names and values are :mod:`app.record.sets`).

A duration split cuts at the first row at or past each multiple of the duration of *recorded
time* (the sum of ``sim_time``'s forward steps: a pause or a robot restarting its clock adds
nothing), so each part holds exactly that much; a size split ends a file with the batch that
starts once the file, grown by twice its last batch, would pass the limit. Every row goes into
exactly one file. Each part is complete on its own (the recording name, the static scene, the
parameters, the styling, the blueprint, the controller in force as its first event, the first
and last row of every signal logged on change) and has the recording's id, so a viewer given
the set shows one recording. The logging side decides which batch is a file's last; the
confirmer thread (:mod:`app.record.batching`) closes that file after confirming it and opens
the next one when the next batch asks for it, so no logging call waits for a split. One
``RecordingStream`` writes every part (Rerun never frees a stream made from Python:
:mod:`app.vendor.rerun_private`). This is a part of :class:`app.record.writer.Recorder`.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Callable

import rerun as rr

from app.record.batching import FOOTER_BASE_BYTES
from app.record.schema import (
    APP_ID,
    blueprint,
    log_static_outline,
    log_static_scene,
    log_static_styling,
    params_markdown,
    sources_of,
)
from app.record.sets import Split, part_path, parts_of
from app.vendor.rerun_private import BlueprintStore


class Rotation:
    """The files of a :class:`app.record.writer.Recorder` (a mixin: its state is the recorder's).
    """

    def _init_rotation(self, path: str, split: Split | None) -> None:
        self.base_path = path
        self.split = split
        self.path = path if split is None else part_path(path, 1)
        self.files: list[str] = []
        self.part = 0
        self._rec: rr.RecordingStream | None = None
        self._rec_open = False
        self._blueprints = BlueprintStore(lambda: blueprint(self.mode), APP_ID)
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

    # ------------------------------------------------------------------ cuts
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

    # ------------------------------------------------------------------ files
    def _open_file(self, path: str) -> None:
        """Point the recording stream at ``path`` and write the static entities and the
        blueprint (raises if the file cannot be written). One stream serves every part: Rerun
        never frees a stream made from Python (:mod:`app.vendor.rerun_private`)."""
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
