"""Recordings read as far as they go: a file cut at any byte, or damaged mid-file, still gives
everything before the damage (and after it, where its messages go on), with one line that says
what was lost; and the check ``rada verify`` makes of a file.

Rerun's reader refuses a whole file whose last message is cut (``head -c`` of a recording, a
disk that filled, a copy interrupted) and stops at the first payload it cannot decode (bytes
damaged mid-file). So a file is first walked by its framing (``app.vendor.rerun_private.scan``:
the message headers only), and only if that or the decoding finds damage is a copy made without
the cut tail and without each message Rerun cannot decode (found by the count of chunks it
decoded: one chunk per recording message, in file order), read like a file whose writer did not
close it. The data a skipped message held is lost: its time range is that of the chunks beside
it (a batch's chunks are written together), which the readers drop rows in and count
(:class:`Loss`). :func:`verify` tells a complete recording (closed by its writer, every message
decoded) from one cut, damaged, or not closed.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

MAX_SKIPPED = 64
"""Damaged messages skipped at most in one file; beyond, it is read up to the last one."""


@dataclass
class Loss:
    """What reading a file lost (nothing: :attr:`damaged` is False).

    Attributes
    ----------
    file : str
    size : int
        The file's size [bytes].
    cut_at : int or None
        Where the file ends inside a message [bytes] (it was cut), if it does.
    skipped : list of (offset, length)
        Byte ranges not read: messages Rerun could not decode, bytes that hold no message.
    lost : list of (t0, t1)
        The ``sim_time`` ranges [s] those held data of (``None`` ends: unknown).
    read_to : float or None
        The last ``sim_time`` read [s] (what a cut file holds up to).
    whole_to : float or None
        The earliest last ``sim_time`` [s] of the time series not logged on change: up to
        it every series was read (a cut ends them at different rows of its last batch).
    closed : bool
        The writer closed the file (its end marker and footer are there).
    gave_up : bool
        Too many damaged messages (:data:`MAX_SKIPPED`): read up to the last one skipped.
    """

    file: str
    size: int = 0
    cut_at: int | None = None
    skipped: list[tuple[int, int]] = field(default_factory=list)
    lost: list[tuple[float | None, float | None]] = field(default_factory=list)
    read_to: float | None = None
    whole_to: float | None = None
    closed: bool = False
    gave_up: bool = False
    cut_in_end: bool = False

    @property
    def damaged(self) -> bool:
        """Anything lost (a cut, a message or bytes skipped)."""
        return self.cut_at is not None or bool(self.skipped) or self.gave_up

    def covers(self, t) -> "object":
        """Whether each ``sim_time`` in ``t`` (an array) lies in a lost range."""
        import numpy as np
        t = np.asarray(t, dtype=float)
        out = np.zeros(t.shape, dtype=bool)
        for t0, t1 in self.lost:
            lo = -np.inf if t0 is None else t0 - 1e-9
            hi = np.inf if t1 is None else t1 + 1e-9
            out |= (t >= lo) & (t <= hi)
        return out

    def line(self, rows: int | None = None) -> str:
        """One line: what was lost and from when (``rows``: the rows a reader dropped)."""
        name = os.path.basename(self.file)
        parts = []
        if self.skipped:
            n = len(self.skipped)
            where = ", ".join(f"{a:,}" for a, _ in self.skipped[:3]) + (
                ", ..." if n > 3 else "")
            spans = "; ".join(_span(t0, t1) for t0, t1 in _merged(self.lost))
            dropped = f", {rows} rows dropped" if rows else ""
            what = (f"data lost in sim_time {spans}{dropped}" if spans else
                    "no recorded data lost (only the viewer's layout or stream information)")
            parts.append(f"damaged at byte {where}: {n} unreadable "
                         f"{'part' if n == 1 else 'parts'} skipped, {what}")
        if self.gave_up:
            parts.append(f"more than {MAX_SKIPPED} damaged parts: read up to the last one")
        if self.cut_at is not None and self.cut_in_end:
            parts.append(f"cut at byte {self.cut_at:,} of {self.size:,}, inside its end "
                         "marker: every message was read, only its index (footer) is lost")
        elif self.cut_at is not None:
            to = f"sim_time {self.read_to:.2f} s" if self.read_to is not None else "its start"
            if self.whole_to is not None and self.read_to is not None and (
                    self.whole_to < self.read_to - 1e-9):
                to = f"sim_time {self.whole_to:.2f} s (some series to {self.read_to:.2f} s)"
            parts.append(f"cut at byte {self.cut_at:,} of {self.size:,} (it ends inside a "
                         f"message): read to {to}; anything recorded after it is lost")
        rest = self.skipped and self.cut_at is None and not self.gave_up
        return f"{name}: " + "; ".join(parts) + ("; the rest was read" if rest else "")


def _span(t0, t1) -> str:
    a = "its start" if t0 is None else f"{t0:.2f}"
    b = "its end" if t1 is None else f"{t1:.2f} s"
    return f"{a}-{b}"


def _merged(ranges):
    """``ranges`` (``None`` ends: the file's start or end) merged where they overlap."""
    out: list[list] = []
    for t0, t1 in sorted(ranges, key=lambda r: -1e300 if r[0] is None else r[0]):
        if out and (out[-1][1] is None or t0 is None or t0 <= out[-1][1] + 1e-9):
            if out[-1][1] is not None:
                out[-1][1] = None if t1 is None else max(out[-1][1], t1)
        else:
            out.append([t0, t1])
    return [tuple(r) for r in out]


def _time_range(chunk) -> tuple[float, float] | None:
    """The ``sim_time`` range of a chunk [s] (None: static, or not on that timeline)."""
    from app.record.schema import SIM_TIME
    if chunk.is_static or SIM_TIME not in chunk.timeline_names:
        return None
    import pyarrow.compute as pc
    col = chunk.to_record_batch().column(SIM_TIME).cast("int64")
    lo, hi = pc.min(col).as_py(), pc.max(col).as_py()
    return None if lo is None else (lo / 1e9, hi / 1e9)


def _every_row(chunk) -> bool:
    """A chunk of a scalar series logged on every row (not on change: references, batteries)."""
    from app.record.schema import GROUPS, HELD_GROUPS
    path = chunk.entity_path
    if path.startswith("/ref/") or path.rsplit("/", 1)[-1] in {
            n for g, names, _ in GROUPS if g in HELD_GROUPS for n in names}:
        return False
    return "Scalars:scalars" in chunk.to_record_batch().schema.names


def _stream(path: str, entities: set[str] | None = None):
    from rerun.chunk import RrdReader
    stream = RrdReader(path).stream()
    if entities is not None:
        stream = stream.filter(content=sorted(entities))
    return stream


def _decode(path: str, entities: set[str] | None, keep: bool = True
            ) -> tuple[list, Exception | None]:
    """The chunks Rerun decodes from ``path`` (filtered; with ``keep`` False, ``None`` for
    each, only counted), and what stopped it, if anything."""
    chunks = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a file without a footer is fine here
        try:
            for c in _stream(path, entities):
                chunks.append(c if keep else None)
        except Exception as e:  # noqa: BLE001 - rerun raises assorted errors on bad files
            return chunks, e
    return chunks, None


def read_file(path: str, entities: Iterable[str] | None = None) -> tuple[list, Loss]:
    """The chunks of one recording (those of ``entities``, exact paths, if given), salvaged
    if it is damaged, and its :class:`Loss`.

    Raises
    ------
    ValueError
        Not a Rerun recording at all (another kind of file, too short for one, no message).
    """
    wanted = None if entities is None else set(entities)
    framing, loss = _framing(path)
    if not loss.damaged:
        chunks, error = _decode(path, wanted)
        if error is None:
            return chunks, loss
    chunks, loss, _ = _salvage(path, framing, wanted, loss)
    return chunks, loss


def _framing(path: str):
    """The framing of ``path`` (:func:`_scan`) and the :class:`Loss` it alone shows (raises
    ``ValueError`` as :func:`read_file`)."""
    framing = _scan(path)
    loss = Loss(path, size=framing.size, closed=framing.closed, cut_at=framing.cut,
                skipped=[(a, b - a) for a, b in framing.gaps], cut_in_end=framing.cut_in_end)
    _check_messages(path, framing)
    return framing, loss


def _scan(path: str):
    """``rerun_private.scan`` of ``path``, its errors one line naming the file."""
    from app.vendor import rerun_private as rp
    try:
        return rp.scan(path)
    except OSError as e:
        raise ValueError(f"cannot read {path}: {e.strerror or e}") from None
    except ValueError as e:
        raise ValueError(f"{path} is {str(e).replace('not a Rerun', 'not a readable Rerun')}"
                         ) from None


def _check_messages(path: str, framing) -> None:
    if not framing.messages:
        cut = f": it ends at byte {framing.size:,}, inside its first message" if framing.cut \
            else ""
        raise ValueError(f"{path} is not a readable Rerun recording (no complete message{cut})")


def _salvage(path: str, framing, wanted: set[str] | None, loss: Loss
             ) -> tuple[list, Loss, list]:
    """Read a copy of ``path`` without its damage (the module docstring); also returns the
    messages kept (``(offset, kind, length)``).

    The copy is decoded from where the last one stopped (after the chunks already decoded,
    with the stream's store-info messages before them), so each damaged message costs the
    rest of the file once, not the whole of it."""
    from app.vendor import rerun_private as rp
    messages = list(framing.messages)
    is_rec = {off: kind == rp.KIND_ARROW and rp.store_kind(path, off) == rp.STORE_RECORDING
              for off, kind, _ in messages}
    fd, tmp = tempfile.mkstemp(prefix="rada-salvage-", suffix=".rrd")
    os.close(fd)
    chunks: list = []
    skipped_at: list[int] = []  # where in the decoded chunks each skipped recording message was
    skips = 0
    pos = 0  # messages[:pos] are decoded (their chunks are in ``chunks``)

    def head(upto: int) -> list:
        return [m for m in messages[:upto] if m[1] == rp.KIND_STORE_INFO]

    def decodes(msgs: list) -> bool:
        rp.write_messages(path, tmp, msgs)
        return _decode(tmp, None, keep=False)[1] is None

    try:
        while True:
            rp.write_messages(path, tmp, head(pos) + messages[pos:])
            got, error = _decode(tmp, None)
            recording = [i for i in range(pos, len(messages)) if is_rec[messages[i][0]]]
            n = min(len(got), len(recording))
            chunks.extend(got[:n])
            if error is None:
                break
            # The message Rerun stopped at lies after the last chunk it gave and at or before
            # the next recording message: a blueprint or store-info message there is suspected
            # first (dropping it loses no data), then the recording message.
            lo = recording[n - 1] + 1 if n > 0 else pos
            hi = recording[n] if n < len(recording) else len(messages) - 1
            if skips >= MAX_SKIPPED or hi < lo:
                loss.gave_up = skips >= MAX_SKIPPED
                off = messages[lo][0] if lo < len(messages) else framing.data_end
                loss.skipped.append((off, framing.data_end - off))
                if n < len(recording):
                    skipped_at.append(len(chunks))
                messages = messages[:lo]
                break
            window = messages[lo:hi + 1]
            order = [m for m in window if not is_rec[m[0]]] + [m for m in window if is_rec[m[0]]]
            bad = order[-1]
            if len(order) > 1:  # which one: the window alone, without each in turn
                bad = next((m for m in order[:-1]
                            if decodes(head(lo) + [w for w in window if w is not m])), bad)
            loss.skipped.append((bad[0], rp.MESSAGE_HEADER_BYTES + bad[2]))
            skips += 1
            if is_rec[bad[0]]:
                skipped_at.append(len(chunks))
            messages.remove(bad)
            pos = lo
    finally:
        with contextlib.suppress(OSError):
            os.remove(tmp)
    loss.skipped.sort()
    ranges = [_time_range(c) for c in chunks]

    def around(i: int) -> tuple[float | None, float | None]:
        """The times of the nearest chunks on a timeline on either side of the i-th (in the
        chunks read); ``None``: none before it (the start), none after (the end)."""
        before = next((r for r in reversed(ranges[:i]) if r is not None), None)
        after = next((r for r in ranges[i:] if r is not None), None)
        near = [r for r in (before, after) if r is not None]
        return (None if before is None else min(r[0] for r in near),
                None if after is None else max(r[1] for r in near))

    loss.lost += [around(i) for i in skipped_at]
    kept = [off for off, _, _ in messages if is_rec[off]]  # one per chunk read, in order
    for gap, _ in framing.gaps:  # bytes that held no message
        import bisect
        loss.lost.append(around(bisect.bisect_left(kept, gap)))
    times = [r[1] for r in ranges if r is not None]
    loss.read_to = max(times) if times else None
    last: dict[str, float] = {}
    for c, r in zip(chunks, ranges, strict=True):
        if r is not None and _every_row(c):
            last[c.entity_path] = max(last.get(c.entity_path, r[1]), r[1])
    loss.whole_to = min(last.values()) if last else None
    if wanted is not None:
        chunks = [c for c in chunks if c.entity_path in wanted]
    return chunks, loss, messages


def read_files(files: Sequence[str], entities: Iterable[str] | None = None
               ) -> tuple[list, list[Loss]]:
    """:func:`read_file` of each file, the chunks in order, and the losses of those damaged."""
    wanted = None if entities is None else list(entities)
    chunks, losses = [], []
    for f in files:
        c, loss = read_file(f, wanted)
        chunks.extend(c)
        if loss.damaged:
            losses.append(loss)
    return chunks, losses


def salvaged_copy(path: str, folder: str) -> tuple[str, Loss]:
    """``path`` itself if it reads whole, else a copy in ``folder`` of what can be read (for a
    viewer, which reads files itself), and the :class:`Loss`.

    Raises
    ------
    ValueError
        Not a Rerun recording.
    """
    from app.vendor import rerun_private as rp
    framing, loss = _framing(path)
    if not loss.damaged:
        _, error = _decode(path, None, keep=False)
        if error is None:
            return path, loss
    _, loss, kept = _salvage(path, framing, set(), loss)
    out = os.path.join(folder, os.path.basename(path))
    if os.path.abspath(out) == os.path.abspath(path):
        raise ValueError(f"{path}: the salvaged copy would replace the file itself")
    rp.write_messages(path, out, kept)
    return out, loss


@dataclass(frozen=True)
class Verdict:
    """What :func:`verify` found in one file."""

    file: str
    complete: bool
    line: str


def verify(path: str) -> Verdict:
    """Whether ``path`` is a complete recording: closed by its writer (the end marker and a
    footer) and every message decoded; the line ``rada verify`` prints for it. (The format
    holds no checksum: changed bytes that still decode are not seen.)"""
    try:
        chunks, loss = read_file(path)
    except ValueError as e:
        msg = " ".join(str(e).split())
        return Verdict(path, False, f"{path}: NOT A RECORDING: {msg.replace(path + ' ', '')}")
    ranges = [r for r in (_time_range(c) for c in chunks) if r is not None]
    span = (f"sim_time {min(r[0] for r in ranges):.2f}-{max(r[1] for r in ranges):.2f} s"
            if ranges else "no time series")
    size = f"{loss.size / 1e6:.1f} MB"
    if loss.damaged:
        return Verdict(path, False, f"{path}: DAMAGED: {loss.line().split(': ', 1)[1]}")
    if not loss.closed:
        return Verdict(path, False, f"{path}: NOT CLOSED: {len(chunks)} chunks, {span}, "
                                    f"{size}, readable, but without its end marker: its "
                                    "writer was killed (a power cut, a full disk), it was cut "
                                    "exactly between two messages, or its index was not "
                                    "written after a clean close (rada sim and hardware "
                                    "index a file as it closes; one over their size bound, "
                                    "or one still being indexed, has none); the end may be "
                                    "missing")
    return Verdict(path, True, f"{path}: complete: {len(chunks)} chunks, {span}, {size}")
