"""Shared helpers of the link tests (tests/test_link_*.py, tests/test_c_link.py): valid packets,
datagram surgery, hypothesis strategies, two endpoints exchanging datagrams by hand (:class:`Ends`)
and the deterministic corpus of :func:`link_corpus` (the fuzz mutations as a stream of datagrams
to a robot endpoint), which ``tests/test_c_link.py`` feeds to the C decoder to check that it
agrees with the Python one datagram by datagram.
"""

from __future__ import annotations

import dataclasses
import hmac
import math
import random
import socket
import struct
import threading
import time
import zlib
from pathlib import Path

import pytest
from hypothesis import settings
from hypothesis import strategies as st

from app.link.auth import Endpoint, Reception
from app.link.protocol import (
    AGE_BOUND_S,
    DECODE_REASONS,
    HEADER_SIZE,
    KEY_SIZE,
    MAGIC,
    PROTOCOL_VERSION,
    SEQ_MAX,
    SEQ_MOD,
    TAG_SIZE,
    Auth,
    CommandPacket,
    DecodeError,
    Flag,
    PacketType,
    RollbackRequest,
    Telemetry,
    decode_frame,
    encode_command,
    encode_packet,
    encode_telemetry,
    field_offsets,
    packet_fields,
    packet_size,
)
from app.link.update import split
from controllers import registry

ROOT = Path(__file__).resolve().parent.parent
FAST = settings(max_examples=150, deadline=None)
TAU = 4 * math.pi  # the angle limit
KEY = bytes(range(KEY_SIZE))
OTHER_KEY = bytes(range(1, KEY_SIZE + 1))
TEL, CMD = PacketType.TELEMETRY, PacketType.COMMAND
UPD, ROLL = PacketType.UPDATE, PacketType.ROLLBACK
U64 = 2**64 - 1


# ---------------------------------------------------------------------------- helpers
def make_telemetry(i: int = 0, **kw) -> Telemetry:
    """A valid packet whose float32 fields are exactly representable (exact round trips)."""
    base = dict(y=[0.01 * i, -0.02, 0.5 + i * 1e-3, 0.35, -0.1], positions=[1.25 + i, -2.5],
                U=[10.5, -20.25, 3.0, 100.0 * i, -7.0],
                motors=[15000.0, 15000.5, 14999.25, 16000.0, 6656.0, -6656.0, 0.0, 65535.0],
                refs=[0.0, 0.0, 0.25, 0.35, 0.0], batteries=[11.5, 12.25],
                controller="lqg", flags=Flag.ARMED | Flag.SIMULATED,
                last_command_seq=3 * i, seq=i, timestamp=100.0 + 0.01 * i)
    base.update(kw)
    return Telemetry(**base)


def make_command(i: int = 0, **kw) -> CommandPacket:
    base = dict(psi_ref=0.1 * i, xdot_ref=0.35, ydot_ref=-0.2, stop=False, heartbeat=i, seq=i,
                timestamp=50.0 + 0.05 * i)
    base.update(kw)
    return CommandPacket(**base)


def reseal(data: bytes, key: bytes | None = None) -> bytes:
    """The datagram with its trailer recomputed: a CRC without a key, a tag with one (so a test
    reaches the checks after the trailer)."""
    if key is None:
        body = data[:-4]
        return body + struct.pack("<I", zlib.crc32(body))
    body = data[:-TAG_SIZE]
    return body + hmac.new(key, body, "sha256").digest()[:TAG_SIZE]


def patch(data: bytes, ptype: PacketType, name: str, value, seal: bool = True,
          key: bytes | None = None) -> bytes:
    """The datagram with field ``name`` overwritten with ``value`` (its own wire type)."""
    auth = Auth.TAG if key is not None else Auth.CRC
    code = dict((f[0], f[1]) for f in packet_fields(ptype, auth))[name]
    off, size = field_offsets(ptype, auth)[name]
    out = data[:off] + struct.pack("<" + code, value) + data[off + size:]
    return reseal(out, key) if seal else out


def reason_of(data, key: bytes | None = None, expects: PacketType | None = None) -> str:
    with pytest.raises(DecodeError) as ei:
        decode_frame(data, key, expects)
    assert ei.value.reason in DECODE_REASONS
    return ei.value.reason


def splitmix64(seed: int):
    """A SplitMix64 generator as a ``random64`` for an :class:`Endpoint`: the same draws as the
    C library's ``rada_link_init_seeded(link, key, len, seed)``."""
    state = seed & U64

    def draw() -> int:
        nonlocal state
        state = (state + 0x9E3779B97F4A7C15) & U64
        z = state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & U64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & U64
        return z ^ (z >> 31)

    return draw


V2_PAYLOAD = {TEL: 183, CMD: 29}
"""The payload bytes of versions 1 and 2 (telemetry ended at ``last_command_seq``)."""


def _old_payload(ptype: PacketType, seq: int) -> tuple[bytes, float]:
    p = make_telemetry(seq) if ptype is TEL else make_command(seq)
    return encode_packet(p)[HEADER_SIZE:HEADER_SIZE + V2_PAYLOAD[ptype]], p.timestamp


def v1_datagram(ptype: PacketType, seq: int = 1) -> bytes:
    """A valid protocol-version-1 datagram (20-byte header, its payload, CRC32)."""
    payload, ts = _old_payload(ptype, seq)
    body = struct.pack("<4sHHId", MAGIC, 1, ptype, seq, ts) + payload
    return body + struct.pack("<I", zlib.crc32(body))


def v2_datagram(ptype: PacketType, key: bytes | None = None, seq: int = 1) -> bytes:
    """A valid protocol-version-2 datagram (the 44-byte header, its payload, a CRC or tag)."""
    payload, ts = _old_payload(ptype, seq)
    body = struct.pack("<4sHBBIdQQQ", MAGIC, 2, ptype, 0 if key is None else 1, seq, ts, 7, 9,
                       0) + payload
    return reseal(body + bytes(4 if key is None else TAG_SIZE), key)


def wire(packet, key: bytes | None = None, session: int = 7, challenge: int = 9,
         echo: int = 0) -> bytes:
    """A packet's datagram with a valid session binding (nonzero session id and challenge,
    which an endpoint requires), unkeyed unless ``key``."""
    return encode_packet(packet, session=session, challenge=challenge, echo=echo, key=key)


def previous_challenge(ep: Endpoint) -> int:
    """The challenge ``ep`` sent before its last redraw (its current one before any)."""
    ring = ep.challenges()
    return ring[-2][0] if len(ring) > 1 else ep.my_challenge


def seq_of(datagram: bytes) -> int:
    return struct.unpack_from("<I", datagram, 8)[0]


def session_of(datagram: bytes) -> int:
    return struct.unpack_from("<Q", datagram, 20)[0]


# ---------------------------------------------------------------------------- strategies
finite = st.floats(allow_nan=False, allow_infinity=False)
angle = st.floats(-TAU, TAU)
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
volt = st.floats(0.0, 60.0, width=32)
uint32 = st.integers(0, SEQ_MAX)
uint64 = st.integers(0, U64)
keys = st.sampled_from([None, KEY])


def vec(elem, n):
    return st.lists(elem, min_size=n, max_size=n)


telemetry_st = st.builds(
    Telemetry,
    y=st.tuples(angle, angle, angle, finite, finite), positions=vec(finite, 2),
    U=vec(finite, 5), motors=vec(f32, 8), refs=st.tuples(angle, angle, angle, finite, finite),
    batteries=vec(volt, 2),
    controller=st.sampled_from((registry.NO_CONTROLLER,) + registry.names("onboard")),  # wire
    flags=st.integers(0, 0xFFFF), last_command_seq=uint32, seq=uint32, timestamp=finite)
command_st = st.builds(CommandPacket, psi_ref=angle, xdot_ref=finite, ydot_ref=finite,
                       stop=st.booleans(), heartbeat=uint32, seq=uint32, timestamp=finite)


def encode_any(packet, key=None, session=0, challenge=0, echo=0) -> bytes:
    enc = encode_telemetry if isinstance(packet, Telemetry) else encode_command
    return enc(packet, session=session, challenge=challenge, echo=echo, key=key)


# (key, datagram): valid datagrams of either type and trailer, any session binding
framed_st = st.builds(lambda k, p, s, c, e: (k, encode_any(p, k, s, c, e)), keys,
                      st.one_of(telemetry_st, command_st), uint64, uint64, uint64)


# ---------------------------------------------------------------------------- a relay
class Relay:
    """A UDP relay on loopback, a man in the middle: it forwards every datagram that reaches
    :attr:`port` to ``to_port`` and records it (:attr:`seen`, with its arrival time); with
    :meth:`delay` it sends each on that long after it arrived (a delay line: :attr:`released`
    lists them with the time they went on)."""

    def __init__(self, to_port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.02)
        self.port = self.sock.getsockname()[1]
        self.to = ("127.0.0.1", to_port)
        self.seen: list[tuple[float, bytes]] = []
        self.released: list[tuple[float, bytes]] = []
        self._delay: float | None = None
        self._delayed = 0  # datagrams put on the delay line so far
        self._line: list[tuple[float, bytes]] = []
        self._lock = threading.Lock()
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True, name="relay")
        self._thread.start()
        self._pump = threading.Thread(target=self._release_due, daemon=True, name="relay-line")
        self._pump.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data = self.sock.recv(65536)
            except (TimeoutError, OSError):
                continue
            now = time.monotonic()
            with self._lock:
                self.seen.append((now, data))
                if self._delay is not None:
                    self._line.append((now + self._delay, data))
                    self._delayed += 1
                    continue
            self._forward(data)

    def _release_due(self) -> None:
        while not self._stop:
            now = time.monotonic()
            with self._lock:
                due = [x for x in self._line if x[0] <= now]
                self._line = [x for x in self._line if x[0] > now]
            for _, d in due:
                self._forward(d)
                with self._lock:
                    self.released.append((time.monotonic(), d))
            time.sleep(0.001)

    def delay(self, seconds: float | None) -> int:
        """Send every datagram arriving from now on ``seconds`` after it arrived (``None``:
        straight on again; the ones on the line still go when due). Returns how many datagrams
        were put on the delay line before this switch, counted under the same lock as the
        switch: two calls' difference is exactly what was delayed between them, whatever
        arrived while the caller was looking."""
        with self._lock:
            self._delay = seconds
            return self._delayed

    @property
    def delayed(self) -> int:
        """How many datagrams have been put on the delay line so far."""
        with self._lock:
            return self._delayed

    @property
    def pending(self) -> int:
        with self._lock:
            return len(self._line)

    def _forward(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.to)
        except OSError:
            pass  # nobody listening there now

    def datagrams(self) -> list[bytes]:
        with self._lock:
            return [d for _, d in self.seen]

    def close(self) -> None:
        self._stop = True
        self._thread.join(2.0)
        self._pump.join(2.0)
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------- endpoints
class Ends:
    """A robot and a console :class:`Endpoint` exchanging datagrams by hand (no sockets) on one
    made-up clock (:attr:`now`, still unless a test advances it: :meth:`advance`):
    ``tel()`` / ``cmd()`` seal the next datagram, ``to_console`` / ``to_robot`` deliver one and
    return the verdict (``"accept"`` or the drop reason)."""

    def __init__(self, key: bytes | None = KEY, seed: int = 1, robot_key="same",
                 console_key="same") -> None:
        self.rng = random.Random(seed)
        self.now = 1000.0
        self.robot_key = key if robot_key == "same" else robot_key
        self.console_key = key if console_key == "same" else console_key
        self.restart_robot()
        self.restart_console()

    def _random64(self) -> int:
        return self.rng.getrandbits(64)

    def clock(self) -> float:
        return self.now

    def advance(self, dt: float) -> None:
        self.now += dt

    def restart_robot(self) -> None:
        self.robot = Endpoint(CMD, self.robot_key, random64=self._random64, clock=self.clock)
        self.rseq = 0

    def restart_console(self) -> None:
        self.console = Endpoint(TEL, self.console_key, random64=self._random64,
                                clock=self.clock)
        self.cseq = 1

    def tel(self) -> bytes:
        d = self.robot.seal(make_telemetry(self.rseq % 50), self.rseq)
        self.rseq = (self.rseq + 1) % SEQ_MOD
        return d

    def cmd(self) -> bytes:
        d = self.console.seal(make_command(self.cseq % 40, seq=self.cseq))
        self.cseq = (self.cseq + 1) % SEQ_MOD
        return d

    @staticmethod
    def _verdict(rec: Reception) -> str:
        return "accept" if rec.accepted else rec.reason

    def to_console(self, d: bytes) -> str:
        return self._verdict(self.console.open(d))

    def to_robot(self, d: bytes) -> str:
        return self._verdict(self.robot.open(d))

    def bound(self) -> bool:
        """Each end's peer is the other, and each echoes a challenge the other drew within the
        age bound."""
        r, c = self.robot, self.console

        def fresh(ep: Endpoint, challenge) -> bool:
            return any(ch == challenge and self.now - t <= AGE_BOUND_S
                       for ch, t in ep.challenges())

        return ((r.peer_session, c.peer_session) == (c.my_session, r.my_session)
                and fresh(c, r.peer_challenge) and fresh(r, c.peer_challenge))


def established(key: bytes | None = KEY, seed: int = 1) -> Ends:
    e = Ends(key, seed)
    e.to_console(e.tel())
    e.to_robot(e.cmd())
    e.to_console(e.tel())
    assert e.bound()
    return e


# ---------------------------------------------------------------------------- the corpus
CORPUS_KEY = bytes(range(0xA0, 0xA0 + KEY_SIZE))
GARBAGE = "garbage"
"""Intent of random bytes: any drop reason."""
HEADER_REASONS = ("magic", "version", "type", "unexpected_type", "auth", "truncated",
                  "oversized")
_OPS = (["good"] * 30 + ["truncate", "extend", "bitflip", "header_flip", "random",
                         "random_header", "sealed_junk", "version", "v1", "auth", "nonfinite",
                         "range", "zero_ids", "bad_type",
                         "wrong_key", "untagged", "telemetry", "replay_recent", "replay_recent",
                         "replay_run", "reorder", "replay_old", "replay_old", "delay",
                         "pause", "chunk", "chunk", "rollback", "bad_chunk"] * 2
        + ["restart_console", "restart_robot", "delay_long"])


def link_corpus(seed: int, key: bytes | None, n: int = 600) -> list[tuple]:
    """A deterministic stream of datagrams to a robot's endpoint, from a console that talks to
    it, with the mutations of the fuzz tests above, replays, reordering, restarts, and datagrams
    held back past the age bound, on the robot's clock (10-20 ms per step, pauses of seconds).

    Entries are ``("init", robot_seed, t)``, a (re)started robot at time ``t`` (an
    ``Endpoint(COMMAND, key, random64=splitmix64(robot_seed))``, the C
    ``rada_link_init_seeded(link, key, 32, robot_seed, t)``); ``("tick", t)``, the robot sealed
    a telemetry packet at ``t`` (its challenge may be redrawn); or ``("dgram", datagram, intent,
    t)``, a datagram arriving at ``t``, with ``intent`` ``None`` (accepted), a drop reason, a
    tuple of the reasons allowed, or :data:`GARBAGE` (any drop). The intents are worked out
    from the mutations and the robot's challenges' draw times, not from a decoder. The console
    learns the robot's challenges from the telemetry of a Python robot that receives the same
    datagrams.
    """
    rng = random.Random(seed)
    keyed = key is not None
    out: list[tuple] = []
    chunks = split(rng.randbytes(3000), 1 + rng.randrange(1000))  # 3 chunks
    s = {"cseq": 0, "rseq": 0, "peer": None, "t": 1000.0}
    history: list[bytes] = []  # accepted commands of the current console session and robot
    old: list[bytes] = []  # accepted commands of replaced sessions
    ends: dict[str, Endpoint] = {}

    def clock() -> float:
        return s["t"]

    def step(dt: float | None = None) -> None:
        s["t"] += rng.uniform(0.002, 0.02) if dt is None else dt

    def feed(d: bytes, intent) -> None:
        out.append(("dgram", d, intent, s["t"]))
        ends["robot"].open(d, s["t"])  # the robot whose telemetry teaches the console
        if intent is None:
            s["peer"] = session_of(d)

    def telemetry() -> None:
        out.append(("tick", s["t"]))
        d = ends["robot"].seal(make_telemetry(s["rseq"] % 50), s["rseq"], now=s["t"])
        ends["console"].open(d, s["t"])
        s["rseq"] = (s["rseq"] + 1) % SEQ_MOD

    def command(**kw) -> CommandPacket:
        c = make_command(s["cseq"] % 40, seq=s["cseq"], **kw)
        s["cseq"] = (s["cseq"] + 1) % SEQ_MOD
        return c

    def binding() -> dict:
        c = ends["console"]
        return dict(session=c.my_session, challenge=c.my_challenge, echo=c.peer_challenge or 0)

    def aged(d: bytes, verdict):
        """``verdict`` for an in-session datagram whose echo is fresh, else what its age
        makes it (keyed)."""
        if not keyed:
            return verdict
        echo = struct.unpack_from("<Q", d, 36)[0]
        drawn = [t for c, t in ends["robot"].challenges() if c == echo]
        if not drawn:
            return "stale_session"
        return "stale" if s["t"] - drawn[-1] > AGE_BOUND_S else verdict

    def good(packet=None) -> bytes:
        d = ends["console"].seal(packet if packet is not None else command(), now=s["t"])
        feed(d, None)
        history.append(d)
        return d

    def numbered(packet):
        """An update chunk or rollback request numbered in the commands' stream."""
        p = dataclasses.replace(packet, seq=s["cseq"], timestamp=50.0 + 0.01 * s["cseq"])
        s["cseq"] = (s["cseq"] + 1) % SEQ_MOD
        return p

    def start_robot() -> None:
        rs = rng.getrandbits(64)
        out.append(("init", rs, s["t"]))
        ends["robot"] = Endpoint(CMD, key, random64=splitmix64(rs), clock=clock)
        s["peer"] = None

    def start_console() -> None:
        ends["console"] = Endpoint(TEL, key, random64=lambda: rng.getrandbits(64), clock=clock)
        s["cseq"] = rng.choice([0, 1, SEQ_MAX - 3, rng.randrange(SEQ_MOD)])

    def console_handshake() -> None:
        if keyed:  # echoes 0 (or nothing current): refused; then it bootstraps
            feed(ends["console"].seal(command()), "stale_session")
            telemetry()
        good()  # echoes the robot's current challenge: a new peer session
        telemetry()

    def pause(seconds: float) -> None:
        """Nothing from the console for ``seconds``; the robot's telemetry every 0.1 s (the
        console refuses it, its echo too old, and learns the robot's challenge from it)."""
        for _ in range(round(seconds / 0.1)):
            step(0.1)
            telemetry()

    start_robot()
    start_console()
    console_handshake()
    for _ in range(n):
        step()
        op = rng.choice(_OPS)
        c = ends["console"]
        if op == "good":
            good()
        elif op == "truncate":
            d = c.seal(command())
            feed(d[:rng.randrange(len(d))], "truncated")
        elif op == "extend":
            feed(c.seal(command()) + rng.randbytes(rng.randint(1, 40)), "oversized")
        elif op == "bitflip":
            d = bytearray(c.seal(command()))
            d[rng.randrange(8, len(d))] ^= 1 << rng.randrange(8)
            feed(bytes(d), "bad_tag" if keyed else "crc")
        elif op == "header_flip":
            d = bytearray(c.seal(command()))
            d[rng.randrange(8)] ^= rng.randint(1, 255)
            feed(bytes(d), HEADER_REASONS)
        elif op == "random":
            feed(rng.randbytes(rng.randrange(120)), GARBAGE)
        elif op == "random_header":
            auth = rng.randrange(2)
            size = packet_size(CMD, Auth(auth))
            d = struct.pack("<4sHBB", MAGIC, PROTOCOL_VERSION, CMD, auth)
            feed(d + rng.randbytes(size - len(d)),
                 ("bad_tag" if auth else "unauthenticated") if keyed else
                 ("unexpected_tag" if auth else "crc"))
        elif op == "sealed_junk":  # a valid, sealed header; random payload; stop byte >= 2
            d = bytearray(c.seal(command()))
            d[44:68] = rng.randbytes(24)
            d[68] = rng.randint(2, 255)
            feed(reseal(bytes(d), key), ("nonfinite", "range"))
        elif op == "version":
            v = rng.choice([0, 1, 2, 4, 0xFFFF])
            d = c.seal(command())
            feed(reseal(d[:4] + struct.pack("<H", v) + d[6:], key), "version")
        elif op == "bad_type":
            d = c.seal(command())
            feed(d[:6] + bytes([rng.randint(5, 255)]) + d[7:], "type")
        elif op == "v1":
            feed(v1_datagram(CMD, rng.randrange(100)), "version")
        elif op == "auth":
            d = c.seal(command())
            feed(d[:7] + bytes([rng.randint(2, 255)]) + d[8:], "auth")
        elif op == "nonfinite":
            name = rng.choice(["timestamp", "psi_ref", "xdot_ref", "ydot_ref"])
            feed(c.seal(command(**{name: rng.choice([math.nan, math.inf, -math.inf])})),
                 "nonfinite")
        elif op == "range":
            if rng.random() < 0.5:
                feed(c.seal(command(psi_ref=rng.choice([13.0, -1e9]))), "range")
            else:
                feed(patch(c.seal(command()), CMD, "stop", rng.randint(2, 255), key=key),
                     "range")
        elif op == "chunk":  # a chunk of a controller update, in the commands' stream
            good(numbered(rng.choice(chunks)))
        elif op == "rollback":
            good(numbered(RollbackRequest(rng.getrandbits(64), rng.randrange(1, SEQ_MOD))))
        elif op == "bad_chunk":  # sealed, but its index lies beyond its count
            d = c.seal(numbered(rng.choice(chunks)))
            feed(patch(d, UPD, "index", 9, key=key), "range")
        elif op == "zero_ids":  # a session id or challenge of 0, sealed: never valid
            b = binding()
            b[rng.choice(["session", "challenge"])] = 0
            feed(encode_command(command(), key=key, **b), "range")
        elif op == "wrong_key":
            feed(encode_command(command(), key=OTHER_KEY if keyed else KEY, **binding()),
                 "bad_tag" if keyed else "unexpected_tag")
        elif op == "untagged":
            if keyed:
                feed(encode_command(command(), **binding()), "unauthenticated")
        elif op == "telemetry":  # the robot's own telemetry reflected to its command port
            out.append(("tick", s["t"]))
            feed(ends["robot"].seal(make_telemetry(1), rng.randrange(SEQ_MOD), now=s["t"]),
                 "unexpected_type")
        elif op == "replay_recent" and history and s["peer"] == c.my_session:
            d = history[-rng.randint(1, min(len(history), 70))]
            back = (seq_of(history[-1]) - seq_of(d)) % SEQ_MOD
            feed(d, aged(d, "duplicate" if back < 64 else "out_of_order"))
        elif op == "replay_run" and len(history) > 80 and s["peer"] == c.my_session:
            i = rng.randrange(len(history) - 80)
            for d in history[i:i + 10]:
                feed(d, aged(d, "out_of_order"))
        elif op == "reorder":
            late, d = c.seal(command()), c.seal(command())
            feed(d, None)
            feed(late, "out_of_order")
            history.append(d)
        elif op == "replay_old" and old:
            d = rng.choice(old)
            if keyed:
                feed(d, "stale_session")
            elif session_of(d) != s["peer"]:  # unkeyed: taken for a new session
                feed(d, None)
                history.clear()
        elif op in ("delay", "delay_long") and s["peer"] == c.my_session:
            # a man in the middle holds the console's next commands back and releases them
            # later: past the age bound they are stale (forgotten after 12.8 s: stale_session)
            held = [c.seal(command()) for _ in range(rng.randint(1, 4))]
            pause(rng.uniform(0.4, 2.0) if op == "delay" else 13.5)
            for d in held:
                feed(d, aged(d, None))
            if not keyed:
                history.extend(held)
        elif op == "pause":  # the console pauses: it finds the robot again at once
            pause(rng.uniform(0.3, 1.5))
        elif op == "restart_console":
            old.extend(history)
            history.clear()
            start_console()
            console_handshake()
        elif op == "restart_robot":
            if keyed:  # unkeyed, the console's session continues: those are in-session replays
                old.extend(history)
            history.clear()
            start_robot()
            if keyed:  # echoes the old robot's challenge: refused, the new robot bootstraps
                feed(ends["console"].seal(command()), "stale_session")
                telemetry()  # echoes the console's challenge: a new session for the console
            good()
            telemetry()
        telemetry()
    return out


def run_corpus(entries: list[tuple], key: bytes | None) -> tuple[list[Reception], Endpoint]:
    """A fresh Python robot's verdicts on a :func:`link_corpus`, and that robot."""
    robot, recs = None, []
    for entry in entries:
        if entry[0] == "init":
            t0 = entry[2]
            robot = Endpoint(CMD, key, random64=splitmix64(entry[1]), clock=lambda t=t0: t)
        elif entry[0] == "tick":
            robot.tick(entry[1])
        else:
            recs.append(robot.open(entry[1], entry[3]))
    return recs, robot
