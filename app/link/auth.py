"""The session binding and the bounded age of protocol version 3: one :class:`Endpoint` per end.

Each end draws a random nonzero *session id* once (it never changes in a process) and a random
nonzero *challenge*, which it draws again every :data:`~app.link.protocol.CHALLENGE_PERIOD_S`
(0.1 s) on its own clock, remembering when it drew each of its last
:data:`~app.link.protocol.CHALLENGE_MEMORY`. Every datagram carries the sender's session id, its
current challenge and the *echo* of the peer's challenge as the sender last learned it. With a
shared key (the datagram's HMAC tag covers the whole header) a receiver accepts:

* from its current peer session: a packet that echoes one of its challenges drawn at most
  :data:`~app.link.protocol.AGE_BOUND_S` (0.3 s) ago (an older one it remembers is
  ``"stale"``, one it never drew or has forgotten ``"stale_session"``) and is newer than the
  newest accepted (the :class:`~app.link.stats.Sequencer`);
  A packet of the current peer refused for its echo still teaches its challenge if it is the
  newest of that session so far (by sequence number), so two ends that stopped hearing each
  other for longer than the bound find each other again within a round trip;
* from any other session: only a packet that echoes a challenge drawn within the age bound and
  since the last new peer session was accepted. That packet makes a new peer session (a fresh
  sequencer) and the receiver draws a new challenge, so every packet of an earlier peer session
  is refused: a replay across a restart of either end cannot be accepted.

The peer can only echo a challenge after this end drew it, so an accepted packet was sealed at
most 0.3 s before it arrived, however long a man in the middle held it: the bound MAVLink 2's
signing lacks. :attr:`Reception.echo_drawn_at` hands the draw time on (the robot's deadman uses
it). Until an endpoint has accepted any peer session it learns the challenge of every
authenticated packet it refuses as stale (*bootstrap*), so two ends started in either order
find each other. Without a key nothing can be trusted: tagged packets are refused
(``"unexpected_tag"``), there is no echo rule and no bounded age, and a new session id simply
starts a fresh sequencer (a restarted sender). A session id or challenge of 0 is ``"range"``.

The rules are pure logic on datagrams and an injected clock (:meth:`Endpoint.open`,
:meth:`Endpoint.seal`, :meth:`Endpoint.tick` take ``now``); the sockets (``app.link.sockets``)
share one endpoint between an end's receiver and sender. The C library ``static/c/rada_link.c``
implements the same rules for the robot.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from app.link.protocol import (
    AGE_BOUND_S,
    CHALLENGE_MEMORY,
    CHALLENGE_PERIOD_S,
    CONSOLE_TYPES,
    PACKET_TYPE,
    ROBOT_TYPES,
    SEQ_MOD,
    U64_MAX,
    DecodeError,
    Header,
    Packet,
    PacketType,
    check_key,
    decode_frame,
    encode_packet,
)
from app.link.stats import Sequencer, Verdict


def _system_random64() -> int:
    return secrets.randbits(64)


@dataclass(frozen=True, slots=True)
class Reception:
    """An endpoint's verdict on one datagram."""

    reason: str | None
    """``None``: accepted; else the drop reason (one of :data:`~app.link.protocol.DROP_REASONS`)."""
    header: Header | None = None
    """The header, for a datagram that decoded (``None`` for a decode error)."""
    packet: Packet | None = None
    """The packet, if accepted."""
    gap: int = 0
    """Sequence numbers the accepted packet skipped."""
    resync: bool = False
    """The sequencer took the packet as a resync (a jump far ahead)."""
    new_session: bool = False
    """The packet opened a new peer session."""
    echo_drawn_at: float | None = None
    """Keyed and accepted: when this end drew the challenge the packet echoes (this end's
    clock): the packet was sealed after it. ``None`` unkeyed (no bound on its age)."""

    @property
    def accepted(self) -> bool:
        """The packet was accepted."""
        return self.reason is None


class Endpoint:
    """One end of the link: its key, session id and challenges, and the peer it talks to.

    Thread-safe: an end's receiving thread (:meth:`open`) and its sender (:meth:`seal`) share it.

    Parameters
    ----------
    receives
        The direction this end accepts: :attr:`PacketType.COMMAND` at the robot (command,
        update and rollback packets, :data:`~app.link.protocol.CONSOLE_TYPES`),
        :attr:`PacketType.TELEMETRY` at the console; the other direction's types are
        ``"unexpected_type"``.
    key
        The shared key (``app.link.keys.read_key_file``), or ``None`` for the unkeyed link
        (CRC trailers, no authentication).
    random64
        Source of random uint64 values for the session id and the challenges
        (default: :func:`secrets.randbits`); inject one for deterministic tests. Zero draws are
        discarded.
    clock
        This end's clock [s], read when :meth:`open`, :meth:`seal` or :meth:`tick` get no
        ``now`` (default ``time.monotonic``; the tests inject theirs).

    Raises
    ------
    ValueError
        For an empty or non-bytes key, or a ``receives`` that is neither direction.
    """

    def __init__(self, receives: PacketType, key: bytes | None = None, *,
                 random64: Callable[[], int] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.receives = PacketType(receives)
        if self.receives not in (PacketType.COMMAND, PacketType.TELEMETRY):
            raise ValueError("an endpoint receives commands (the robot) or telemetry "
                             "(the console)")
        self.accepts = CONSOLE_TYPES if self.receives is PacketType.COMMAND else ROBOT_TYPES
        """The packet types this end accepts."""
        self._key = check_key(key)
        self._random64 = random64 if random64 is not None else _system_random64
        self._clock = clock
        self._lock = threading.Lock()
        now = float(clock())
        self.my_session = self._draw()
        """This end's session id (fixed)."""
        self._draws = 0
        self._ring: deque[tuple[int, float, int]] = deque(maxlen=CHALLENGE_MEMORY)
        self._when: dict[int, tuple[float, int]] = {}
        self.my_challenge = 0
        """The challenge this end sends now; the peer must echo it (or a recent one)."""
        self._new_draw(now)
        self._min_new_session_draw = 0
        self.peer_session: int | None = None
        """The session id of the accepted peer (``None`` before any)."""
        self.peer_challenge: int | None = None
        """The peer's challenge this end echoes (``None`` before any)."""
        self.sequencer: Sequencer | None = None
        """The current peer session's sequencer."""
        self._peer_newest = 0  # newest seq of the peer session accepted or learned from

    @property
    def key(self) -> bytes | None:
        """The shared key (``None``: unkeyed)."""
        return self._key

    @property
    def drawn_at(self) -> float:
        """When the current challenge was drawn (this end's clock) [s]."""
        return self._ring[-1][1]

    def challenges(self) -> tuple[tuple[int, float], ...]:
        """The remembered challenges and their draw times, oldest first."""
        with self._lock:
            return tuple((c, t) for c, t, _ in self._ring)

    def _draw(self) -> int:
        while True:
            v = int(self._random64())
            if not 0 <= v <= U64_MAX:
                raise ValueError(f"random64 must return a uint64, got {v}")
            if v:
                return v

    def _new_draw(self, now: float) -> None:
        """Draw the next challenge at ``now`` (forgetting the oldest beyond the memory)."""
        c = self._draw()
        self._draws += 1
        if len(self._ring) == self._ring.maxlen:
            old = self._ring[0][0]
            if self._when.get(old, (None, -1))[1] == self._ring[0][2]:
                del self._when[old]
        self._ring.append((c, now, self._draws))
        self._when[c] = (now, self._draws)
        self.my_challenge = c  # what this end sends now; the peer echoes it (or a recent one)

    def _tick(self, now: float) -> None:
        if now - self._ring[-1][1] >= CHALLENGE_PERIOD_S:
            self._new_draw(now)

    def tick(self, now: float | None = None) -> None:
        """Draw a new challenge if the current one is :data:`CHALLENGE_PERIOD_S` old (one
        draw however long since the last; :meth:`open` and :meth:`seal` tick too)."""
        with self._lock:
            self._tick(self._clock() if now is None else float(now))

    # -- sending
    def seal(self, packet: Packet, seq: int | None = None, now: float | None = None) -> bytes:
        """The datagram of ``packet`` (numbered ``seq``, default ``packet.seq``) with this end's
        session id, current challenge (after a :meth:`tick` at ``now``) and echo, and a tag
        (keyed) or a CRC (unkeyed).

        Raises
        ------
        ValueError
            If the packet cannot be encoded, or is not a packet.
        """
        if type(packet) not in PACKET_TYPE:
            raise ValueError(f"cannot seal a {type(packet).__name__}: expected a packet")
        with self._lock:
            self._tick(self._clock() if now is None else float(now))
            binding = {"session": self.my_session, "challenge": self.my_challenge,
                       "echo": self.peer_challenge or 0, "key": self._key}
        return encode_packet(packet, seq, **binding)

    # -- receiving
    def open(self, datagram: bytes | bytearray | memoryview,
             now: float | None = None) -> Reception:
        """Decode, authenticate, check the age of and sequence one datagram at this end's time
        ``now``, and update the session state.

        Never raises for bytes input: a refused datagram is a :class:`Reception` with its
        ``reason``.
        """
        try:
            header, packet = decode_frame(datagram, self._key, self.accepts)
        except DecodeError as e:
            return Reception(e.reason)
        if header.session == 0 or header.challenge == 0:
            return Reception("range", header)  # ids and challenges are nonzero by definition
        with self._lock:
            now = self._clock() if now is None else float(now)
            self._tick(now)
            if self._key is None:
                return self._open_unkeyed(header, packet, now)
            return self._open_keyed(header, packet, now)

    def _new_peer(self, header: Header, packet, drawn_at: float | None, now: float) -> Reception:
        self.peer_session = header.session
        self.sequencer = Sequencer(resync_after=None)
        self.sequencer.check(header.seq)  # the first packet of a sequencer is accepted
        self.peer_challenge = header.challenge
        self._peer_newest = header.seq
        self._new_draw(now)
        self._min_new_session_draw = self._draws  # a later new session echoes this or newer
        return Reception(None, header, packet, new_session=True, echo_drawn_at=drawn_at)

    def _in_session(self, header: Header, packet, drawn_at: float | None) -> Reception:
        sq = self.sequencer
        resyncs = sq.resyncs
        verdict = sq.check(header.seq)
        if verdict is not Verdict.ACCEPT:
            return Reception(verdict.value, header)
        self.peer_challenge = header.challenge
        self._peer_newest = header.seq
        return Reception(None, header, packet, gap=sq.last_gap, resync=sq.resyncs != resyncs,
                         echo_drawn_at=drawn_at)

    def _open_keyed(self, header: Header, packet, now: float) -> Reception:
        drawn = self._when.get(header.echo)
        if self.peer_session is not None and header.session == self.peer_session:
            if drawn is None or now - drawn[0] > AGE_BOUND_S:
                if 0 < (header.seq - self._peer_newest) % SEQ_MOD < SEQ_MOD // 2:
                    self.peer_challenge = header.challenge  # the peer's latest: answer it
                    self._peer_newest = header.seq
                return Reception("stale_session" if drawn is None else "stale", header)
            return self._in_session(header, packet, drawn[0])
        if drawn is None or drawn[1] < self._min_new_session_draw:
            if self.peer_session is None:  # bootstrap: answer whoever is there
                self.peer_challenge = header.challenge
            return Reception("stale_session", header)
        if now - drawn[0] > AGE_BOUND_S:
            if self.peer_session is None:
                self.peer_challenge = header.challenge
            return Reception("stale", header)
        return self._new_peer(header, packet, drawn[0], now)

    def _open_unkeyed(self, header: Header, packet, now: float) -> Reception:
        if header.session != self.peer_session:
            return self._new_peer(header, packet, None, now)
        return self._in_session(header, packet, None)
