"""Link statistics: sequencing (duplicates, reordering, loss, sender restarts) and health.

:class:`Sequencer` decides about each valid packet's sequence number (an
:class:`app.link.auth.Endpoint` keeps one per peer session); :class:`LinkMonitor` accumulates a
link's counters and gives immutable :class:`LinkStats` snapshots (rates, loss, latency,
staleness, drops by reason) at a time the caller passes in, so the rules are tested by ticks
with an injected clock.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import Enum
from types import MappingProxyType
from typing import NamedTuple

from app.link.protocol import DROP_REASONS, SEQ_MAX, SEQ_MOD, STALE_AFTER_S


# ---------------------------------------------------------------------------- sequencing
class Verdict(str, Enum):
    """What the :class:`Sequencer` decides about a packet."""

    ACCEPT = "accept"
    DUPLICATE = "duplicate"
    OUT_OF_ORDER = "out_of_order"


class Sequencer:
    """Accept / duplicate / out-of-order decisions on uint32 sequence numbers, wrap-around safe.

    A packet is *newer* than the newest accepted one if it is ahead by less than 2**31 modulo
    2**32 (serial-number arithmetic), and is accepted; the numbers it skips count as ``gaps``.
    A packet not newer is dropped: a ``duplicate`` if it was already seen (the newest, or one of
    the ``window`` before it), else ``out_of_order``.

    Sender restarts: a jump ahead by more than ``max_gap`` is accepted as a resync (no gaps
    counted); ``resync_after`` consecutive packets that each lie more than ``window`` behind
    and continue one another are taken as a restarted sender, and the last of them is accepted.
    Protocol version 2 gives a restarted sender a new session id and a fresh sequencer, so its
    :class:`~app.link.auth.Endpoint` turns that backward resync off (``resync_after=None``): a
    replay of old packets of the current session is then always dropped.

    Parameters
    ----------
    window
        How many sequence numbers behind the newest are remembered for duplicate detection.
    resync_after
        Consecutive far-behind packets that make a resync; ``None``: never (far-behind packets
        are always ``out_of_order``).
    max_gap
        Larger forward jumps are resyncs, not loss.
    """

    def __init__(self, window: int = 64, resync_after: int | None = 8,
                 max_gap: int = 65536) -> None:
        if window < 1 or (resync_after is not None and resync_after < 1) or max_gap < 0:
            raise ValueError("window and resync_after must be >= 1, max_gap >= 0")
        self.window = window
        self.resync_after = resync_after
        self.max_gap = max_gap
        self.newest: int | None = None
        """The newest accepted sequence number (``None`` before the first)."""
        self.accepted = 0
        self.duplicates = 0
        self.out_of_order = 0
        self.gaps = 0
        self.resyncs = 0
        self.last_gap = 0
        """Sequence numbers skipped by the last accepted packet."""
        self._seen = 0  # bit i: newest - i was seen
        self._mask = (1 << window) - 1
        self._cand: int | None = None
        self._cand_run = 0

    def check(self, seq: int) -> Verdict:
        """Decide about sequence number ``seq`` and update the counters.

        Raises
        ------
        ValueError
            If ``seq`` is not a uint32.
        """
        if not 0 <= seq <= SEQ_MAX:
            raise ValueError(f"sequence number must be a uint32, got {seq}")
        if self.newest is None:
            return self._accept(seq, 0, resync=False)
        d = (seq - self.newest) % SEQ_MOD
        if d == 0:
            self.duplicates += 1
            return Verdict.DUPLICATE
        if d < SEQ_MOD // 2:
            if d - 1 > self.max_gap:
                return self._accept(seq, 0, resync=True)
            self._seen = ((self._seen << d) | 1) & self._mask if d < self.window else 1
            self.newest = seq
            self.accepted += 1
            self.gaps += d - 1
            self.last_gap = d - 1
            self._cand, self._cand_run = None, 0
            return Verdict.ACCEPT
        back = SEQ_MOD - d
        if back < self.window:
            bit = 1 << back
            if self._seen & bit:
                self.duplicates += 1
                return Verdict.DUPLICATE
            self._seen |= bit
            self.out_of_order += 1
            return Verdict.OUT_OF_ORDER
        # Far behind: a stray old packet, or a restarted sender.
        if self.resync_after is None:
            self.out_of_order += 1
            return Verdict.OUT_OF_ORDER
        if self._cand is not None and 0 < (seq - self._cand) % SEQ_MOD <= self.window:
            self._cand_run += 1
        else:
            self._cand_run = 1
        self._cand = seq
        if self._cand_run >= self.resync_after:
            return self._accept(seq, 0, resync=True)
        self.out_of_order += 1
        return Verdict.OUT_OF_ORDER

    def _accept(self, seq: int, gap: int, resync: bool) -> Verdict:
        self.newest = seq
        self._seen = 1
        self.accepted += 1
        self.gaps += gap
        self.last_gap = gap
        self.resyncs += resync
        self._cand, self._cand_run = None, 0
        return Verdict.ACCEPT


# ---------------------------------------------------------------------------- link statistics
class LinkCounts(NamedTuple):
    """A link's running totals, cheap to take after every packet (the recording logs them)."""

    accepted: int
    """Packets accepted."""
    lost: int
    """Sequence numbers never accepted: lost on the way, or late (the ``gaps``)."""
    dropped: int
    """Datagrams dropped, every reason together."""


@dataclass(frozen=True)
class LinkStats:
    """An immutable snapshot of a link's health.

    ``received == accepted + sum(dropped.values())`` always holds.
    """

    received: int = 0
    """Datagrams received (garbage included)."""
    accepted: int = 0
    """Valid, in-order packets of the expected type (those passed to the callback)."""
    dropped: Mapping[str, int] = field(
        default_factory=lambda: MappingProxyType(dict.fromkeys(DROP_REASONS, 0)))
    """Dropped datagrams by reason, every key of :data:`DROP_REASONS` present (read-only)."""
    duplicates: int = 0
    out_of_order: int = 0
    gaps: int = 0
    """Sequence numbers never accepted, inferred from forward jumps (lost packets)."""
    resyncs: int = 0
    """Sender restarts detected within a session by sequence number (see :class:`Sequencer`)."""
    sessions: int = 0
    """Peer sessions accepted: 1 after the first packet, +1 per restart of the peer."""
    callback_errors: int = 0
    """Exceptions raised by the ``on_packet`` callback."""
    socket_errors: int = 0
    last_error: str = ""
    """The last callback, socket or internal error, for diagnosis."""
    rate_hz: float = 0.0
    """Accepted packets in the last second."""
    loss: float = 0.0
    """Lost fraction over the last second: gaps / (gaps + accepted)."""
    loss_total: float = 0.0
    """Lost fraction since the start."""
    latency_ms: float = float("nan")
    """Mean *relative* latency over the last second (NaN if no packet): receive time minus the
    sender's timestamp, minus the minimum of that offset over the last ``offset_window`` s. The
    clocks differ, so this is the delay beyond the fastest recent packet, not the absolute one."""
    latency_max_ms: float = float("nan")
    """The largest relative latency over the last second."""
    age_s: float = float("inf")
    """Time since the last accepted packet (inf before the first)."""
    stale: bool = True
    """No accepted packet for more than the stale threshold (0.1 s by default)."""
    last_seq: int | None = None
    """The newest accepted sequence number."""

    @property
    def dropped_total(self) -> int:
        """All dropped datagrams."""
        return sum(self.dropped.values())

    def health_fields(self) -> dict:
        """The link part of :class:`app.snapshot.Health` as keyword arguments."""
        return {"packet_rate": self.rate_hz, "packet_loss": self.loss,
                "latency_ms": self.latency_ms, "stale": self.stale,
                "dropped": self.dropped_total, "lost": self.gaps,
                "dropped_by": self.dropped_by()}

    def dropped_by(self) -> tuple[tuple[str, int], ...]:
        """The reasons that dropped anything, most frequent first, as (reason, count)."""
        return tuple(sorted(((r, n) for r, n in self.dropped.items() if n),
                            key=lambda rn: (-rn[1], DROP_REASONS.index(rn[0]))))

    def to_json(self) -> dict:
        """``{"accepted": N, "dropped": {reason: N, ...}}`` with every reason of
        :data:`DROP_REASONS`, in that order: the format of
        ``rada robot-emulator --stats-json FILE`` (``json.dumps`` it)."""
        return {"accepted": self.accepted,
                "dropped": {r: int(self.dropped[r]) for r in DROP_REASONS}}


class LinkMonitor:
    """Accumulates a link's counters and produces :class:`LinkStats` snapshots.

    Not thread-safe: the receivers guard it with their lock. Each received datagram is counted
    once: :meth:`drop` (with its reason), :meth:`accept` (sequenced elsewhere, e.g. by an
    :class:`~app.link.auth.Endpoint`: :meth:`record` takes its verdict), or :meth:`packet`
    (sequenced here by :attr:`sequencer`).

    Parameters
    ----------
    clock
        Local monotonic clock [s], used when ``now`` is not given.
    stale_after
        Age beyond which the link is stale [s].
    rate_window
        Window of the packet rate, recent loss and latency [s].
    offset_window
        Window of the minimum clock offset the latency is measured from [s].
    sequencer
        The sequence tracker :meth:`packet` uses (a fresh :class:`Sequencer` by default).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic,
                 stale_after: float = STALE_AFTER_S, rate_window: float = 1.0,
                 offset_window: float = 10.0, sequencer: Sequencer | None = None) -> None:
        self.clock = clock
        self.stale_after = stale_after
        self.rate_window = rate_window
        self.offset_window = offset_window
        self.sequencer = sequencer if sequencer is not None else Sequencer()
        self.received = 0
        self.accepted = 0
        self.gaps = 0
        self.resyncs = 0
        self.sessions = 0
        self.last_seq: int | None = None
        self.dropped = dict.fromkeys(DROP_REASONS, 0)
        self.callback_errors = 0
        self.socket_errors = 0
        self.last_error = ""
        self.last_accept: float | None = None
        self._recent: deque[tuple[float, float, int]] = deque()  # (t, latency s, gap)
        self._offsets: deque[tuple[float, float]] = deque()  # monotone (t, offset): window min

    def drop(self, reason: str) -> None:
        """Count a dropped datagram (a decode reason, ``stale_session``, a sequencer verdict...).

        Raises
        ------
        ValueError
            For a reason not in :data:`DROP_REASONS`.
        """
        if reason not in self.dropped:
            raise ValueError(f"unknown drop reason {reason!r}")
        self.received += 1
        self.dropped[reason] += 1

    def accept(self, seq: int, sender_time: float, now: float | None = None, gap: int = 0,
               resync: bool = False, new_session: bool = False) -> None:
        """Count an accepted packet whose sequence number was judged elsewhere.

        Parameters
        ----------
        seq, sender_time
            Its header's sequence number and timestamp [s].
        now
            Local receive time [s] (the clock's now by default).
        gap
            Sequence numbers it skipped (lost packets).
        resync, new_session
            It was a sequencer resync / the first packet of a new peer session.
        """
        now = self.clock() if now is None else now
        self.received += 1
        self.accepted += 1
        self.gaps += gap
        self.resyncs += resync
        self.sessions += new_session
        self.last_seq = seq
        self.last_accept = now
        offset = now - sender_time
        offs = self._offsets
        while offs and offs[-1][1] >= offset:
            offs.pop()
        offs.append((now, offset))
        while offs[0][0] < now - self.offset_window:
            offs.popleft()
        self._recent.append((now, offset - offs[0][1], gap))
        self._trim(now)

    def record(self, reception, now: float | None = None) -> bool:
        """Count an :class:`app.link.auth.Reception` (an endpoint's verdict on a datagram);
        returns whether it was accepted."""
        if reception.reason is not None:
            self.drop(reception.reason)
            return False
        h = reception.header
        self.accept(h.seq, h.timestamp, now, reception.gap, reception.resync,
                    reception.new_session)
        return True

    def packet(self, seq: int, sender_time: float, now: float | None = None) -> Verdict:
        """Sequence a valid packet with :attr:`sequencer` and count it; returns the verdict
        (only ``ACCEPT`` is used)."""
        sq = self.sequencer
        resyncs = sq.resyncs
        verdict = sq.check(seq)
        if verdict is not Verdict.ACCEPT:
            self.drop(verdict.value)
            return verdict
        self.accept(seq, sender_time, now, sq.last_gap, sq.resyncs != resyncs)
        return verdict

    def counts(self) -> LinkCounts:
        """The running totals now (no windowed figures: cheap)."""
        return LinkCounts(self.accepted, self.gaps, self.received - self.accepted)

    def error(self, kind: str, exc: BaseException) -> None:
        """Count a ``"callback"`` or ``"socket"`` error."""
        if kind == "callback":
            self.callback_errors += 1
        elif kind == "socket":
            self.socket_errors += 1
        else:
            raise ValueError(f"unknown error kind {kind!r}")
        self.last_error = f"{kind}: {type(exc).__name__}: {exc}"

    def _trim(self, now: float) -> None:
        recent = self._recent
        while recent and recent[0][0] <= now - self.rate_window:
            recent.popleft()

    def stats(self, now: float | None = None) -> LinkStats:
        """A snapshot at local time ``now`` (the clock's now by default)."""
        now = self.clock() if now is None else now
        self._trim(now)
        n = len(self._recent)
        gaps_1s = sum(r[2] for r in self._recent)
        lat = [r[1] for r in self._recent]
        age = now - self.last_accept if self.last_accept is not None else math.inf
        acc, gaps = self.accepted, self.gaps
        return LinkStats(
            received=self.received, accepted=acc,
            dropped=MappingProxyType(dict(self.dropped)),
            duplicates=self.dropped["duplicate"], out_of_order=self.dropped["out_of_order"],
            gaps=gaps, resyncs=self.resyncs, sessions=self.sessions,
            callback_errors=self.callback_errors, socket_errors=self.socket_errors,
            last_error=self.last_error, rate_hz=n / self.rate_window,
            loss=gaps_1s / (gaps_1s + n) if gaps_1s + n else 0.0,
            loss_total=gaps / (gaps + acc) if gaps + acc else 0.0,
            latency_ms=1e3 * sum(lat) / n if n else math.nan,
            latency_max_ms=1e3 * max(lat) if n else math.nan,
            age_s=age, stale=age > self.stale_after, last_seq=self.last_seq)
