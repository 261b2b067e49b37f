"""The link's sockets: receivers on a thread that decode, authenticate, sequence and dispatch
packets, and senders that number and seal them.

:class:`TelemetryReceiver` (console) and :class:`CommandReceiver` (robot) bind a UDP socket and
run a daemon thread; :class:`TelemetrySender` (robot) and :class:`CommandSender` (console) send.
An end's receiver and sender share one :class:`~app.link.auth.Endpoint` (its key, session id
and challenges: the sender echoes what the receiver learned); each makes an unkeyed one if none
is given. ``impairment=`` (an :class:`~app.link.impair.Impairment`) passes the datagrams through
a lossy, late :class:`~app.link.impair.DelayLine`.
"""

from __future__ import annotations

import dataclasses
import math
import socket
import threading
import time
from collections.abc import Callable
from typing import Generic, NamedTuple, TypeVar

import numpy as np

from app import runtime
from app.link.auth import Endpoint, Reception
from app.link.impair import DelayLine, Impairment
from app.link.protocol import (
    ANGLE_LIMIT,
    COMMAND_REF_NAMES,
    HEARTBEAT_TIMEOUT_S,
    SEQ_MOD,
    STALE_AFTER_S,
    CommandPacket,
    PacketType,
    RollbackRequest,
    Telemetry,
    UpdateChunk,
    check_uint,
    commanded_refs,
)
from app.link.stats import LinkCounts, LinkMonitor, LinkStats


# ---------------------------------------------------------------------------- sockets
def parse_hostport(text: str, allow_port_zero: bool = False) -> tuple[str, int]:
    """Split ``"HOST:PORT"`` (IPv6 as ``"[::1]:9000"``) without resolving the host.

    Raises
    ------
    ValueError
        With a message naming the problem, for anything else.
    """
    if not isinstance(text, str):
        raise ValueError(f"expected a 'HOST:PORT' string, got {type(text).__name__}")
    s = text.strip()
    example = "e.g. 127.0.0.1:9000 or [::1]:9000"
    if s.startswith("["):
        host, sep, rest = s[1:].partition("]")
        if not sep or not rest.startswith(":"):
            raise ValueError(f"bad address {text!r}: expected [IPV6]:PORT, {example}")
        port_text = rest[1:]
    else:
        host, sep, port_text = s.rpartition(":")
        if not sep:
            raise ValueError(f"bad address {text!r}: expected HOST:PORT, {example}")
        if ":" in host:
            raise ValueError(f"bad address {text!r}: put an IPv6 host in brackets, {example}")
    if not host or any(c.isspace() for c in host):
        raise ValueError(f"bad address {text!r}: empty or blank host, {example}")
    if not port_text.isdigit() or not port_text.isascii():
        raise ValueError(f"bad address {text!r}: port {port_text!r} is not a number, {example}")
    port = int(port_text)
    lo = 0 if allow_port_zero else 1
    if not lo <= port <= 65535:
        raise ValueError(f"bad address {text!r}: port {port} outside {lo}..65535")
    return host, port


def _resolve(host: str, port: int, passive: bool) -> tuple[int, tuple]:
    if not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"port must be an integer 0..65535, got {port!r}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM,
                                   flags=socket.AI_PASSIVE if passive else 0)
    except socket.gaierror as e:
        raise ValueError(f"cannot resolve host {host!r}: {e.strerror}") from None
    family, _, _, _, addr = infos[0]
    return family, addr


P = TypeVar("P", Telemetry, CommandPacket)


class Latest(NamedTuple):
    """The last accepted packet of a receiver's main type (telemetry; a command)."""

    packet: Telemetry | CommandPacket | None
    received_at: float | None
    """Its local arrival time (the receiver's clock)."""
    drawn_at: float | None
    """Keyed: when this end drew the challenge it echoes (``Reception.echo_drawn_at``)."""


def _endpoint(endpoint: Endpoint | None, receives: PacketType, who: str) -> Endpoint:
    if endpoint is None:
        return Endpoint(receives)
    if not isinstance(endpoint, Endpoint):
        raise ValueError(f"endpoint must be an Endpoint, got {type(endpoint).__name__}")
    if endpoint.receives is not receives:
        raise ValueError(f"a {who} needs the endpoint that receives "
                         f"{receives.name.lower()} packets, not {endpoint.receives.name.lower()}")
    return endpoint


class _Receiver(Generic[P]):
    """A bound UDP socket and a thread that decodes, sequences and dispatches packets."""

    _ptype = PacketType.TELEMETRY
    _main: type = Telemetry

    def __init__(self, port: int = 0, host: str = "127.0.0.1",
                 on_packet: Callable[[P, float], object] | None = None, *,
                 endpoint: Endpoint | None = None, impairment: Impairment | None = None,
                 stale_after: float = STALE_AFTER_S, poll_s: float = 0.05,
                 rcvbuf: int = 1 << 20, clock: Callable[[], float] = time.monotonic,
                 with_counts: bool = False, realtime: bool = False) -> None:
        self.endpoint = _endpoint(endpoint, self._ptype, type(self).__name__)
        """This end's :class:`~app.link.auth.Endpoint` (share it with the end's sender)."""
        family, addr = _resolve(host, port, passive=True)
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            try:
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            except OSError:
                pass  # keep the system's default buffer
            self._sock.bind(addr)
            self._sock.settimeout(poll_s)
        except BaseException:
            self._sock.close()
            raise
        self.host = host
        self.port: int = self._sock.getsockname()[1]
        """The bound port (the one picked when ``port=0``)."""
        self._on_packet = on_packet
        self._with_counts = bool(with_counts)
        self._realtime = bool(realtime)
        self._clock = clock
        self._lock = threading.Lock()
        self._monitor = LinkMonitor(clock=clock, stale_after=stale_after)
        self._latest: P | None = None
        self._latest_time: float | None = None
        self._latest_drawn: float | None = None
        self._stop = threading.Event()
        self._closed = False
        self._delay = (DelayLine(impairment, lambda d: self._handle(memoryview(d), self._clock()),
                                 clock) if impairment is not None else None)
        self._thread = threading.Thread(target=self._run, daemon=True,
                                        name=f"{type(self).__name__}:{self.port}")
        self._thread.start()

    # -- public
    @property
    def stats(self) -> LinkStats:
        """An immutable snapshot of the link's counters, now."""
        with self._lock:
            return self._monitor.stats(self._clock())

    def counts(self) -> LinkCounts:
        """The link's running totals now (accepted, lost, dropped)."""
        with self._lock:
            return self._monitor.counts()

    def latest(self) -> tuple[P | None, float | None]:
        """The last accepted packet of the main type (telemetry; a command) and its local
        receive time (``None, None`` before any)."""
        with self._lock:
            return self._latest, self._latest_time

    def latest_packet(self) -> Latest:
        """:meth:`latest` with the draw time of the challenge it echoed (keyed)."""
        with self._lock:
            return Latest(self._latest, self._latest_time, self._latest_drawn)

    @property
    def thread_id(self) -> int | None:
        """The receiving thread's native id (the kernel's, as ``ps -L`` shows it)."""
        return self._thread.native_id

    @property
    def alive(self) -> bool:
        """The receiving thread is running."""
        return self._thread.is_alive()

    def close(self) -> None:
        """Stop the thread (joins it) and close the socket. Idempotent; callable from the
        callback (the thread then ends after it returns)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        own = threading.current_thread() is self._thread  # close() from inside the callback
        if not own:
            self._thread.join(timeout=2.0)
        if self._delay is not None:
            self._delay.close()
        self._sock.close()
        if not own:
            self._thread.join(timeout=1.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- thread
    def _run(self) -> None:
        if self._realtime:
            runtime.realtime_thread()
        buf = bytearray(65536)  # larger than any UDP datagram: oversized ones are seen whole
        view = memoryview(buf)
        sock, stop, delay = self._sock, self._stop, self._delay
        while not stop.is_set():
            try:
                n, _ = sock.recvfrom_into(buf)
            except TimeoutError:
                continue
            except OSError as e:
                if stop.is_set():
                    break
                with self._lock:
                    self._monitor.error("socket", e)
                stop.wait(0.01)
                continue
            if delay is not None:
                delay.put(bytes(view[:n]))
            else:
                self._handle(view[:n], self._clock())

    def _handle(self, data: memoryview, now: float) -> None:
        try:
            rec = self.endpoint.open(data, now)
        except Exception as e:  # noqa: BLE001 - a decoder bug must not kill the thread
            rec = Reception("internal")
            with self._lock:
                self._monitor.last_error = f"internal: {type(e).__name__}: {e}"
        with self._lock:
            if not self._monitor.record(rec, now):
                return
            pkt = rec.packet
            if isinstance(pkt, self._main):
                self._latest, self._latest_time = pkt, now
                self._latest_drawn = rec.echo_drawn_at
            counts = self._monitor.counts() if self._with_counts else None
        if self._on_packet is not None:
            try:
                if counts is None:
                    self._on_packet(pkt, now)
                else:
                    self._on_packet(pkt, now, counts)
            except BaseException as e:  # noqa: BLE001 - the callback must never kill the thread
                with self._lock:
                    self._monitor.error("callback", e)


class TelemetryReceiver(_Receiver[Telemetry]):
    """The console's end of the telemetry link.

    Binds a UDP socket (loopback by default; ``host="0.0.0.0"`` for the robot's network) and
    runs a daemon thread that receives with a short timeout, decodes, sequences, and calls
    ``on_packet(telemetry, recv_time)`` for accepted telemetry only; everything else is
    counted in :attr:`stats`. ``recv_time`` is the local ``clock`` (``time.monotonic``).
    The callback runs on the receiving thread: keep it short (hand the packet to a queue);
    its exceptions are counted as ``callback_errors``.

    Parameters
    ----------
    port
        UDP port to bind; 0 picks a free one (see :attr:`port`).
    host
        Local address to bind.
    on_packet
        ``on_packet(telemetry, recv_time)``, or ``None``.
    endpoint
        The console's :class:`~app.link.auth.Endpoint` (``receives=PacketType.TELEMETRY``),
        shared with its :class:`CommandSender`; default: an unkeyed one.
    impairment
        Pass received datagrams through this lossy, late network (``on_packet`` then runs on the
        delay line's thread); ``None``: none.
    stale_after
        The stale threshold [s].
    poll_s
        Receive timeout: how often the thread checks for :meth:`close` [s].
    rcvbuf
        Requested socket receive buffer [bytes] (the kernel may cap it).
    clock
        Local monotonic clock [s].
    with_counts
        Call ``on_packet(telemetry, recv_time, counts)`` instead, ``counts`` the link's
        :class:`~app.link.stats.LinkCounts` right after this packet was counted (what a
        recording logs beside it).
    realtime
        Run the receiving thread with :func:`app.runtime.realtime_thread` (a 100 Hz loop's
        receiver: packets taken as they come, whatever else the machine runs).
    """

    _ptype = PacketType.TELEMETRY


class CommandReceiver(_Receiver[CommandPacket]):
    """The robot's (or emulator's) end of the console's stream; like :class:`TelemetryReceiver`.

    It accepts commands, update chunks and rollback requests (one sequence space);
    ``on_packet`` gets each accepted one. :meth:`latest` gives the last accepted command and
    its local arrival time, :meth:`latest_packet` also the draw time of the challenge it
    echoed; :meth:`refs_in_force` applies the heartbeat rule. Its ``endpoint`` is the robot's
    (``receives=PacketType.COMMAND``), shared with its :class:`TelemetrySender`.
    """

    _ptype = PacketType.COMMAND
    _main = CommandPacket

    def refs_in_force(self, now: float | None = None,
                      timeout: float = HEARTBEAT_TIMEOUT_S) -> tuple[np.ndarray, bool]:
        """The (psi_ref, xdot_ref, ydot_ref) to apply now and whether the heartbeat is lost.

        See :func:`commanded_refs` (keyed, with the echoed challenge's draw time).
        """
        cmd, t, drawn = self.latest_packet()
        return commanded_refs(cmd, t, self._clock() if now is None else now, timeout, drawn)


class _Sender:
    """An unconnected UDP socket to one address, with the sender's sequence counter and its
    end's :class:`~app.link.auth.Endpoint` (which seals each datagram).

    Send failures (``OSError``) do not raise: they are counted in :attr:`errors`,
    :attr:`last_error` keeps the last, and ``send`` returns ``None``. The sequence number
    advances anyway (the receiver sees a gap). With ``impairment`` the datagrams go through a
    :class:`~app.link.impair.DelayLine`: ``send`` then returns at once and a datagram the
    impairment loses counts as sent (the network lost it); a later failing ``sendto`` is
    counted in :attr:`errors`.

    Parameters
    ----------
    host, port
        The destination.
    first_seq
        The first sequence number.
    endpoint
        This end's :class:`~app.link.auth.Endpoint`; default: an unkeyed one.
    impairment
        Send through this lossy, late network; ``None``: none.
    """

    _receives = PacketType.COMMAND  # the endpoint of the end that sends this type

    def __init__(self, host: str, port: int, *, first_seq: int = 0,
                 endpoint: Endpoint | None = None,
                 impairment: Impairment | None = None) -> None:
        if not isinstance(port, int) or not 1 <= port <= 65535:
            raise ValueError(f"destination port must be an integer 1..65535, got {port!r}")
        self.endpoint = _endpoint(endpoint, self._receives, type(self).__name__)
        """This end's :class:`~app.link.auth.Endpoint` (shared with the end's receiver)."""
        family, self._addr = _resolve(host, port, passive=False)
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self._lock = threading.Lock()
        self._seq = check_uint(first_seq, 32, "first_seq")
        self.host, self.port = host, port
        self.sent = 0
        self.errors = 0
        self.last_error = ""
        self._delay = (DelayLine(impairment, self._sendto) if impairment is not None
                       else None)

    def _take_seq(self) -> int:
        s = self._seq
        self._seq = (s + 1) % SEQ_MOD
        return s

    def _sendto(self, data: bytes) -> bool:
        try:
            self._sock.sendto(data, self._addr)
        except OSError as e:
            self.errors += 1
            self.last_error = f"{type(e).__name__}: {e}"
            return False
        return True

    def _transmit(self, data: bytes) -> bool:
        if self._delay is not None:
            self._delay.put(data)
        elif not self._sendto(data):
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        """Stop the delay line, if any, and close the socket."""
        if self._delay is not None:
            self._delay.close()
        self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class TelemetrySender(_Sender):
    """The robot's (or emulator's) telemetry sender.

    :meth:`send` numbers packets itself (the packet's ``seq`` is ignored) and keeps its
    ``timestamp`` (the robot's clock). ``endpoint`` is the robot's
    (``receives=PacketType.COMMAND``), shared with its :class:`CommandReceiver`.
    """

    _receives = PacketType.COMMAND

    def send(self, t: Telemetry) -> int | None:
        """Send one packet; returns the sequence number used, ``None`` if sending failed (the
        endpoint's clock decides its challenge)."""
        with self._lock:
            seq = self._take_seq()
            return seq if self._transmit(self.endpoint.seal(t, seq)) else None


class CommandSender(_Sender):
    """The console's sender: commands (:meth:`send`), update chunks and rollback requests
    (:meth:`send_packet`) in one stream (one sequence counter), the console's clock, the
    heartbeat.

    Parameters
    ----------
    robot_host, robot_port
        The robot's command port.
    clock
        The console clock stamped into each command [s].
    first_seq
        The first sequence number.
    endpoint
        The console's :class:`~app.link.auth.Endpoint` (``receives=PacketType.TELEMETRY``),
        shared with its :class:`TelemetryReceiver`; default: an unkeyed one.
    impairment
        Send through this lossy, late network; ``None``: none.
    """

    _receives = PacketType.TELEMETRY

    def __init__(self, robot_host: str, robot_port: int, *,
                 clock: Callable[[], float] = time.monotonic, first_seq: int = 0,
                 endpoint: Endpoint | None = None,
                 impairment: Impairment | None = None) -> None:
        super().__init__(robot_host, robot_port, first_seq=first_seq, endpoint=endpoint,
                         impairment=impairment)
        self._clock = clock
        self._heartbeat = 0

    def engage(self) -> None:
        """The driver (re-)engaged the deadman: restart the heartbeat counter at 0."""
        with self._lock:
            self._heartbeat = 0

    def send(self, psi_ref: float, xdot_ref: float, ydot_ref: float,
             stop: bool = False) -> CommandPacket | None:
        """Send one command; returns it (with its seq and timestamp), ``None`` if sending failed.

        Raises
        ------
        ValueError
            For a non-finite reference or |psi_ref| > 4 pi (the robot would drop it).
        """
        refs = (float(psi_ref), float(xdot_ref), float(ydot_ref))
        for name, v in zip(COMMAND_REF_NAMES, refs, strict=False):
            if not math.isfinite(v):
                raise ValueError(f"{name} must be finite, got {v}")
        if abs(refs[0]) > ANGLE_LIMIT:
            raise ValueError(f"psi_ref must be within +-{ANGLE_LIMIT:.4f} rad, got {refs[0]}")
        with self._lock:
            now = self._clock()
            cmd = CommandPacket(*refs, stop=stop, heartbeat=self._heartbeat, seq=self._take_seq(),
                                timestamp=now)
            self._heartbeat = (self._heartbeat + 1) % SEQ_MOD
            return cmd if self._transmit(self.endpoint.seal(cmd, now=now)) else None

    def send_packet(self, packet: UpdateChunk | RollbackRequest
                    ) -> UpdateChunk | RollbackRequest | None:
        """Send an update chunk or a rollback request, numbered in the commands' stream and
        stamped with the console clock (the packet's own ``seq`` and ``timestamp`` are
        ignored); returns it as sent, ``None`` if sending failed.

        Raises
        ------
        ValueError
            For anything else.
        """
        if not isinstance(packet, (UpdateChunk, RollbackRequest)):
            raise ValueError(f"send_packet sends update chunks and rollback requests, not a "
                             f"{type(packet).__name__}")
        with self._lock:
            now = self._clock()
            pkt = dataclasses.replace(packet, seq=self._take_seq(), timestamp=now)
            return pkt if self._transmit(self.endpoint.seal(pkt, now=now)) else None
