"""The session binding of protocol version 2: one :class:`Endpoint` per end of the link.

Each end draws a random nonzero *session id* once (it never changes in a process) and a random
nonzero *challenge*. Every datagram carries the sender's session id, its current challenge and
the *echo* of the peer's challenge as the sender last learned it. With a shared key (the
datagram's HMAC tag covers the whole header) a receiver accepts:

* from its current peer session: a packet that echoes its current or previous challenge and is
  newer than the newest accepted (the :class:`~app.link.stats.Sequencer`);
* from any other session: only a packet that echoes its *current* challenge. That packet makes
  a new peer session (a fresh sequencer) and the receiver draws a new challenge, so every packet
  of an earlier peer session, which echoes a challenge that is no longer current, is refused
  (``"stale_session"``): a replay across a restart of either end cannot be accepted.

Until an endpoint has accepted any peer session it learns the challenge of every authenticated
packet it refuses as stale (*bootstrap*), so two ends started in either order find each other.
Without a key nothing can be trusted: tagged packets are refused (``"unexpected_tag"``), there is no
echo rule, and a new session id simply starts a fresh sequencer (a restarted sender).

Pure logic on datagrams, shared by an end's receiver and sender; ``static/c/rada_link.c``
implements the same rules for the robot."""

from __future__ import annotations

import secrets
import threading
from collections.abc import Callable
from dataclasses import dataclass

from app.link.protocol import (
    U64_MAX,
    CommandPacket,
    DecodeError,
    Header,
    PacketType,
    Telemetry,
    check_key,
    decode_frame,
    encode_command,
    encode_telemetry,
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
    packet: Telemetry | CommandPacket | None = None
    """The packet, if accepted."""
    gap: int = 0
    """Sequence numbers the accepted packet skipped."""
    resync: bool = False
    """The sequencer took the packet as a resync (a jump far ahead)."""
    new_session: bool = False
    """The packet opened a new peer session."""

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
        The packet type this end accepts: :attr:`PacketType.COMMAND` at the robot,
        :attr:`PacketType.TELEMETRY` at the console; the other type is
        ``"unexpected_type"``.
    key
        The shared key (``app.link.keys.read_key_file``), or ``None`` for the unkeyed link
        (CRC trailers, no authentication).
    random64
        Source of random uint64 values for the session id and the challenges
        (default: :func:`secrets.randbits`); inject one for deterministic tests. Zero draws are
        discarded.

    Raises
    ------
    ValueError
        For an empty or non-bytes key.
    """

    def __init__(self, receives: PacketType, key: bytes | None = None, *,
                 random64: Callable[[], int] | None = None) -> None:
        self.receives = PacketType(receives)
        self._key = check_key(key)
        self._random64 = random64 if random64 is not None else _system_random64
        self._lock = threading.Lock()
        self.my_session = self._draw()
        """This end's session id (fixed)."""
        self.my_challenge = self._draw()
        """The challenge this end sends now; the peer must echo it."""
        self.prev_challenge = self.my_challenge
        """The challenge before the last redraw, still accepted from the current peer session
        (its packets in flight when it learned the new one)."""
        self.peer_session: int | None = None
        """The session id of the accepted peer (``None`` before any)."""
        self.peer_challenge: int | None = None
        """The peer's challenge this end echoes (``None`` before any)."""
        self.sequencer: Sequencer | None = None
        """The current peer session's sequencer."""

    @property
    def key(self) -> bytes | None:
        """The shared key (``None``: unkeyed)."""
        return self._key

    def _draw(self) -> int:
        while True:
            v = int(self._random64())
            if not 0 <= v <= U64_MAX:
                raise ValueError(f"random64 must return a uint64, got {v}")
            if v:
                return v

    # -- sending
    def _binding(self) -> dict:
        with self._lock:
            return {"session": self.my_session, "challenge": self.my_challenge,
                    "echo": self.peer_challenge or 0, "key": self._key}

    def seal(self, packet: Telemetry | CommandPacket, seq: int | None = None) -> bytes:
        """The datagram of ``packet`` (numbered ``seq``, default ``packet.seq``) with this end's
        session id, current challenge and echo, and a tag (keyed) or a CRC (unkeyed).

        Raises
        ------
        ValueError
            If the packet cannot be encoded, or is not a packet.
        """
        if isinstance(packet, Telemetry):
            return encode_telemetry(packet, seq, **self._binding())
        if isinstance(packet, CommandPacket):
            return encode_command(packet, seq, **self._binding())
        raise ValueError(f"cannot seal a {type(packet).__name__}: expected a packet")

    # -- receiving
    def open(self, datagram: bytes | bytearray | memoryview) -> Reception:
        """Decode, authenticate and sequence one datagram, and update the session state.

        Never raises for bytes input: a refused datagram is a :class:`Reception` with its
        ``reason``.
        """
        try:
            header, packet = decode_frame(datagram, self._key, self.receives)
        except DecodeError as e:
            return Reception(e.reason)
        with self._lock:
            if self._key is None:
                return self._open_unkeyed(header, packet)
            return self._open_keyed(header, packet)

    def _new_peer(self, header: Header, packet) -> Reception:
        self.peer_session = header.session
        self.sequencer = Sequencer(resync_after=None)
        self.sequencer.check(header.seq)  # the first packet of a sequencer is accepted
        self.peer_challenge = header.challenge
        self.prev_challenge, self.my_challenge = self.my_challenge, self._draw()
        return Reception(None, header, packet, new_session=True)

    def _in_session(self, header: Header, packet) -> Reception:
        sq = self.sequencer
        resyncs = sq.resyncs
        verdict = sq.check(header.seq)
        if verdict is not Verdict.ACCEPT:
            return Reception(verdict.value, header)
        self.peer_challenge = header.challenge
        return Reception(None, header, packet, gap=sq.last_gap, resync=sq.resyncs != resyncs)

    def _open_keyed(self, header: Header, packet) -> Reception:
        if self.peer_session is not None and header.session == self.peer_session:
            if header.echo not in (self.my_challenge, self.prev_challenge):
                return Reception("stale_session", header)
            return self._in_session(header, packet)
        if header.echo != self.my_challenge:
            if self.peer_session is None:  # bootstrap: answer whoever is there
                self.peer_challenge = header.challenge
            return Reception("stale_session", header)
        return self._new_peer(header, packet)

    def _open_unkeyed(self, header: Header, packet) -> Reception:
        if header.session != self.peer_session:
            return self._new_peer(header, packet)
        return self._in_session(header, packet)
