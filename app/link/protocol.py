"""The wire protocol between the robot (or its emulator) and the console: packets and codec.

Two packet types travel as single UDP datagrams with fixed, packed, little-endian layouts
(``docs/telemetry.md`` gives every byte offset):

* **telemetry**, robot -> console, 100 Hz: what the robot measures and commands;
* **command**, console -> robot, every console period: the references and the heartbeat.

Every datagram is a 44-byte header (magic ``b"RADA"``, version, type, auth, sequence number,
the sender's timestamp, its session id, its challenge and the echo of the peer's), a fixed
payload, and a trailer: a CRC32 (``zlib.crc32``, ``auth`` = 0, no key) or the first 16 bytes of
an HMAC-SHA256 of everything before it (``auth`` = 1, a shared key). :func:`decode_frame` trusts
nothing: every failure is a :class:`DecodeError` with a short machine-readable ``reason``. The
session binding (who is the peer, which challenges are current) is ``app.link.auth``'s
:class:`~app.link.auth.Endpoint`. The robot's heartbeat rule is :func:`commanded_refs`. Link
statistics are ``app.link.stats``, sockets ``app.link.sockets``. Field names are the model's,
from :mod:`rada_model.names`; the controller byte is ``controllers.registry``'s code.
"""

from __future__ import annotations

import hmac
import math
import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import NamedTuple

import numpy as np

from controllers import registry
from controllers.sample import Sample
from rada_model.names import (
    BATTERY_NAMES,
    INPUT_NAMES,
    MOTOR_NAMES,
    OUTPUT_NAMES,
    POSITION_NAMES,
    REF_NAMES,
    Output,
)

# ---------------------------------------------------------------------------- constants
MAGIC = b"RADA"
"""The first four bytes of every datagram."""
PROTOCOL_VERSION = 2
"""The only version this module speaks; anything else (version 1 included) is dropped with
reason ``"version"``."""
SEQ_MOD = 2**32
"""Sequence numbers are uint32 and wrap at this modulus."""
SEQ_MAX = SEQ_MOD - 1
U64_MAX = 2**64 - 1
"""Session ids, challenges and echoes are uint64."""
TAG_SIZE = 16
"""Bytes of HMAC-SHA256 kept as the tag (the first 16 of 32)."""
KEY_SIZE = 32
"""Bytes of a key file (``app.link.keys``)."""

ANGLE_LIMIT = 4.0 * math.pi
"""|angle| above this [rad] is a ``"range"`` error (phi, theta, psi and their references)."""
VOLTAGE_MIN, VOLTAGE_MAX = 0.0, 60.0
"""Battery voltages outside [VOLTAGE_MIN, VOLTAGE_MAX] V are a ``"range"`` error."""

TELEMETRY_RATE_HZ = 100.0
"""The robot's telemetry rate."""
HEARTBEAT_DEADLINE_S = 0.3
"""The robot's references are zero at most this long after the last command arrived."""
HEARTBEAT_TIMEOUT_S = 0.25
"""The robot declares the heartbeat lost this long after the last accepted command: with its
10 ms control period the references are zero within :data:`HEARTBEAT_DEADLINE_S`."""
STALE_AFTER_S = 0.1
"""A link with no accepted packet for longer than this is ``stale``."""

DECODE_REASONS = ("truncated", "oversized", "magic", "version", "type", "unexpected_type", "auth",
                  "unauthenticated", "unexpected_tag", "bad_tag", "crc", "nonfinite", "range")
"""Every :attr:`DecodeError.reason`, in the order :func:`decode_frame` checks them
(``"truncated"`` is also the first check, against the header's size)."""
DROP_REASONS = DECODE_REASONS + ("stale_session", "duplicate", "out_of_order", "internal")
"""Every key of :attr:`LinkStats.dropped`: the decode reasons, the session binding's verdict
(``"stale_session"``, :class:`app.link.auth.Endpoint`), the sequencer's verdicts, and
``"internal"`` (a decoder bug, which must never happen; counted rather than allowed to kill the
receiver). The C library (``static/c/rada_link.h``) numbers them -1, -2, ... in this order."""

DROP_HINTS = {
    "bad_tag": "the other end uses another key",
    "unauthenticated": "the other end has no key file",
    "unexpected_tag": "the other end has a key file and this end none",
    "version": "the other end speaks another protocol version",
    "stale_session": "the session handshake has not completed (it needs packets both ways)",
    "unexpected_type": "packets of the other direction arrive on this port",
}
"""What a drop reason usually means, for messages to the operator."""

COMMAND_REF_NAMES = (REF_NAMES[Output.PSI], REF_NAMES[Output.XDOT], REF_NAMES[Output.YDOT])
"""The references a command carries; they are also the :class:`CommandPacket` attribute names."""
_CONTROLLER_CODES = "0 none, " + ", ".join(f"{c.code} {c.name}" for c in registry.CONTROLLERS)


class PacketType(IntEnum):
    """The header's packet type code."""

    TELEMETRY = 1
    COMMAND = 2


class Auth(IntEnum):
    """The header's trailer kind."""

    CRC = 0
    """A uint32 ``zlib.crc32`` of all bytes before it: no key, corruption only."""
    TAG = 1
    """The first :data:`TAG_SIZE` bytes of HMAC-SHA256(key, all bytes before it)."""


class Flag(IntFlag):
    """The telemetry's status bitfield (uint16). Bits 5..15 are reserved: senders write 0,
    receivers keep but ignore them."""

    ARMED = 1 << 0
    """Motors armed."""
    FALLEN = 1 << 1
    """The pendulum fell; motors stopped."""
    HEARTBEAT_LOST = 1 << 2
    """No command within the heartbeat timeout: deadman engaged, references forced to zero."""
    REFS_CLAMPED = 1 << 3
    """The robot clamped the commanded references to its limits."""
    SIMULATED = 1 << 4
    """The sender is an emulator, not the robot."""


# ---------------------------------------------------------------------------- layouts
_TYPE_NAMES = {"4s": "char[4]", "B": "uint8", "H": "uint16", "I": "uint32", "Q": "uint64",
               "f": "float32", "d": "float64", f"{TAG_SIZE}s": f"uint8[{TAG_SIZE}]"}

# (name, struct code, unit, meaning) per field, in wire order.
HEADER_FIELDS: tuple[tuple[str, str, str, str], ...] = (
    ("magic", "4s", "-", 'b"RADA"'),
    ("version", "H", "-", f"protocol version, {PROTOCOL_VERSION}"),
    ("type", "B", "-", "packet type: 1 telemetry, 2 command"),
    ("auth", "B", "-", "trailer: 0 CRC32 (no key), 1 HMAC-SHA256 tag"),
    ("seq", "I", "-", "sequence number, per sender, +1 per datagram, wraps at 2**32"),
    ("timestamp", "d", "s", "sender's clock at sending (robot clock / console clock)"),
    ("session", "Q", "-", "sender's session id: random, nonzero, fixed for the process"),
    ("challenge", "Q", "-", "sender's current challenge: random, nonzero; the peer echoes it"),
    ("echo", "Q", "-", "the peer's challenge the sender last learned (0 before any)"),
)
_OUTPUT_UNITS = {"phi": "rad", "theta": "rad", "psi": "rad", "xdot": "m/s", "ydot": "m/s"}
TELEMETRY_FIELDS: tuple[tuple[str, str, str, str], ...] = HEADER_FIELDS + (
    tuple((n, "d", _OUTPUT_UNITS[n], "measured output y, eq. 6.10") for n in OUTPUT_NAMES)
    + tuple((n, "d", "m", "measured position, earth frame") for n in POSITION_NAMES)
    + tuple((n, "d", "PWM", "controller command U, eq. 6.2") for n in INPUT_NAMES)
    + tuple((n, "f", "PWM", "motor command after mixing, eq. 3.37") for n in MOTOR_NAMES)
    + tuple((r, "d", _OUTPUT_UNITS[o], "reference in force") for r, o in zip(REF_NAMES,
                                                                             OUTPUT_NAMES))
    + tuple((n, "f", "V", "battery voltage") for n in BATTERY_NAMES)
    + (("controller", "B", "-", f"controller in use: {_CONTROLLER_CODES}"),
       ("flags", "H", "-", "status bits: 0 armed, 1 fallen, 2 heartbeat lost, "
                           "3 refs clamped, 4 simulated"),
       ("last_command_seq", "I", "-", "seq of the last command accepted (0 before any)"))
)
COMMAND_FIELDS: tuple[tuple[str, str, str, str], ...] = HEADER_FIELDS + (
    (COMMAND_REF_NAMES[0], "d", "rad", "yaw reference"),
    (COMMAND_REF_NAMES[1], "d", "m/s", "earth-frame x velocity reference"),
    (COMMAND_REF_NAMES[2], "d", "m/s", "earth-frame y velocity reference"),
    ("stop", "B", "-", "1: bring all references to zero and hold; 0: follow the references"),
    ("heartbeat", "I", "-", "commands sent since the driver last engaged the deadman"),
)
CRC_FIELD = ("crc32", "I", "-", "auth = 0: zlib.crc32 of all bytes before it")
TAG_FIELD = ("tag", f"{TAG_SIZE}s", "-",
             f"auth = 1: the first {TAG_SIZE} bytes of HMAC-SHA256(key, all bytes before it)")
_TRAILER_FIELD = {Auth.CRC: CRC_FIELD, Auth.TAG: TAG_FIELD}


def _struct(fields) -> struct.Struct:
    return struct.Struct("<" + "".join(f[1] for f in fields))


_HEADER = _struct(HEADER_FIELDS)
_TELEMETRY = _struct(TELEMETRY_FIELDS)  # everything but the trailer
_COMMAND = _struct(COMMAND_FIELDS)
_CRC = struct.Struct("<I")
HEADER_SIZE = _HEADER.size
TELEMETRY_SIZE = _TELEMETRY.size + _CRC.size
"""A telemetry datagram with a CRC trailer (``auth`` = 0)."""
TELEMETRY_TAGGED_SIZE = _TELEMETRY.size + TAG_SIZE
"""A telemetry datagram with a tag trailer (``auth`` = 1)."""
COMMAND_SIZE = _COMMAND.size + _CRC.size
"""A command datagram with a CRC trailer (``auth`` = 0)."""
COMMAND_TAGGED_SIZE = _COMMAND.size + TAG_SIZE
"""A command datagram with a tag trailer (``auth`` = 1)."""
_BODY = {PacketType.TELEMETRY: _TELEMETRY, PacketType.COMMAND: _COMMAND}
_FIELDS = {PacketType.TELEMETRY: TELEMETRY_FIELDS, PacketType.COMMAND: COMMAND_FIELDS}
_TRAILER_SIZE = {Auth.CRC: _CRC.size, Auth.TAG: TAG_SIZE}
_SIZE = {(t, a): _BODY[t].size + _TRAILER_SIZE[a] for t in PacketType for a in Auth}


def packet_size(ptype: PacketType, auth: Auth = Auth.CRC) -> int:
    """The one valid length [bytes] of a datagram of this type and trailer."""
    return _SIZE[PacketType(ptype), Auth(auth)]


def packet_fields(ptype: PacketType,
                  auth: Auth = Auth.CRC) -> tuple[tuple[str, str, str, str], ...]:
    """The wire fields of a packet type, trailer included, as (name, struct code, unit,
    meaning)."""
    return _FIELDS[PacketType(ptype)] + (_TRAILER_FIELD[Auth(auth)],)


def field_offsets(ptype: PacketType, auth: Auth = Auth.CRC) -> dict[str, tuple[int, int]]:
    """``{field name: (byte offset, size)}`` of a packet type's datagram, trailer included."""
    out, fmt = {}, "<"
    for name, code, _, _ in packet_fields(ptype, auth):
        out[name] = (struct.calcsize(fmt), struct.calcsize("<" + code))
        fmt += code
    return out


def _rows(fields, offsets) -> list[str]:
    return [f"| {offsets[n][0]} | {offsets[n][1]} | {_TYPE_NAMES[c]} | `{n}` | {u} | {m} |"
            for n, c, u, m in fields]


_TABLE_HEAD = ["| offset | size | type | field | unit | meaning |", "|---:|---:|---|---|---|---|"]


def layout_table(ptype: PacketType) -> str:
    """The Markdown table of a packet type's layout, as ``docs/telemetry.md`` shows it: the
    header, the payload, then both trailers (at the same offset; ``auth`` says which)."""
    crc, tag = field_offsets(ptype, Auth.CRC), field_offsets(ptype, Auth.TAG)
    rows = _TABLE_HEAD + _rows(packet_fields(ptype, Auth.CRC), crc)
    rows += _rows((TAG_FIELD,), tag)
    return "\n".join(rows)


def header_table() -> str:
    """The Markdown table of the header (both types), as ``docs/telemetry.md`` shows it."""
    offsets = field_offsets(PacketType.COMMAND)
    return "\n".join(_TABLE_HEAD + _rows(HEADER_FIELDS, offsets))


def _span(fields, first: str, count: int) -> slice:
    """The slice of unpacked values holding ``count`` fields from ``first``."""
    i = [f[0] for f in fields].index(first)
    return slice(i, i + count)


# Where the groups sit in the unpacked tuples (derived from the layout, no bare indices).
_H_VERSION = _span(HEADER_FIELDS, "version", 1).start
_H_TYPE = _span(HEADER_FIELDS, "type", 1).start
_H_AUTH = _span(HEADER_FIELDS, "auth", 1).start
_H_SEQ = _span(HEADER_FIELDS, "seq", 1).start
_H_TS = _span(HEADER_FIELDS, "timestamp", 1).start
_H_END = len(HEADER_FIELDS)
_T_FLOATS = slice(_span(TELEMETRY_FIELDS, OUTPUT_NAMES[0], 1).start,
                  _span(TELEMETRY_FIELDS, BATTERY_NAMES[0], len(BATTERY_NAMES)).stop)
_T_CONTROLLER = _span(TELEMETRY_FIELDS, "controller", 1).start


def _rel(sl: slice) -> slice:  # a telemetry slice relative to the float block
    return slice(sl.start - _T_FLOATS.start, sl.stop - _T_FLOATS.start)


_F_Y = _rel(_span(TELEMETRY_FIELDS, OUTPUT_NAMES[0], len(OUTPUT_NAMES)))
_F_POS = _rel(_span(TELEMETRY_FIELDS, POSITION_NAMES[0], len(POSITION_NAMES)))
_F_U = _rel(_span(TELEMETRY_FIELDS, INPUT_NAMES[0], len(INPUT_NAMES)))
_F_MOTORS = _rel(_span(TELEMETRY_FIELDS, MOTOR_NAMES[0], len(MOTOR_NAMES)))
_F_REFS = _rel(_span(TELEMETRY_FIELDS, REF_NAMES[0], len(REF_NAMES)))
_F_BAT = _rel(_span(TELEMETRY_FIELDS, BATTERY_NAMES[0], len(BATTERY_NAMES)))
_ANGLES = (Output.PHI, Output.THETA, Output.PSI)
_F_ANGLES = tuple([_F_Y.start + i for i in _ANGLES] + [_F_REFS.start + i for i in _ANGLES])
_FLOAT_FIELD_NAMES = tuple(f[0] for f in TELEMETRY_FIELDS[_T_FLOATS])
_C_PAYLOAD = _span(COMMAND_FIELDS, COMMAND_REF_NAMES[0], 1).start
_CONTROLLER_NAME = {c.code: c.name for c in registry.CONTROLLERS} | {0: registry.NO_CONTROLLER}


# ---------------------------------------------------------------------------- errors
class DecodeError(ValueError):
    """A datagram that is not a valid packet.

    Parameters
    ----------
    reason
        One of :data:`DECODE_REASONS`, machine-readable.
    detail
        A human-readable explanation.
    """

    def __init__(self, reason: str, detail: str = "") -> None:
        if reason not in DECODE_REASONS:
            raise ValueError(f"unknown decode reason {reason!r}")
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


# ---------------------------------------------------------------------------- packets
def _vector(value, n: int, name: str) -> np.ndarray:
    """A read-only float64 vector of length ``n`` (no copy if it already is one, unaliased)."""
    if (isinstance(value, np.ndarray) and value.dtype == np.float64 and value.shape == (n,)
            and not value.flags.writeable
            and (value.base is None or not getattr(value.base, "flags", value.flags).writeable)):
        return value
    arr = np.array(value, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have {n} elements, got shape {arr.shape}")
    arr.setflags(write=False)
    return arr


def check_uint(value, bits: int, name: str) -> int:
    """``value`` as an int of ``bits`` unsigned bits, or ``ValueError`` naming it."""
    v = int(value)
    if not 0 <= v < (1 << bits):
        raise ValueError(f"{name} must be a uint{bits} (0..{(1 << bits) - 1}), got {v}")
    return v


@dataclass(frozen=True, eq=False)
class Telemetry:
    """One telemetry packet, robot -> console.

    Vectors are read-only float64 arrays ordered as :mod:`rada_model.names` orders them;
    :meth:`as_dict` names every element. ``motors`` and ``batteries`` travel as float32.
    """

    y: np.ndarray
    """Measured outputs (phi, theta, psi [rad], xdot, ydot [m/s]), ``OUTPUT_NAMES``."""
    positions: np.ndarray
    """Measured (x, y) [m], earth frame."""
    U: np.ndarray
    """Controller commands (u_phi, u_theta, u_psi, u_x, u_y), ``INPUT_NAMES``."""
    motors: np.ndarray
    """Motor commands (u1..u4, uw1..uw4) after mixing, ``MOTOR_NAMES``."""
    refs: np.ndarray
    """References in force (phi_ref, theta_ref, psi_ref, xdot_ref, ydot_ref), ``REF_NAMES``."""
    batteries: np.ndarray
    """(V_quad, V_bat) [V]."""
    controller: str = registry.NO_CONTROLLER
    """The controller in use: its registry name (``controllers.registry``), or its code on
    construction; ``"none"`` is code 0."""
    flags: Flag = Flag(0)
    """Status bits, :class:`Flag`."""
    last_command_seq: int = 0
    """Sequence number of the last command the robot accepted."""
    seq: int = 0
    """Header sequence number (a :class:`TelemetrySender` sets its own)."""
    timestamp: float = 0.0
    """The robot's clock at sending [s]."""
    version: int = PROTOCOL_VERSION

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "y", _vector(self.y, len(OUTPUT_NAMES), "y"))
        put(self, "positions", _vector(self.positions, len(POSITION_NAMES), "positions"))
        put(self, "U", _vector(self.U, len(INPUT_NAMES), "U"))
        put(self, "motors", _vector(self.motors, len(MOTOR_NAMES), "motors"))
        put(self, "refs", _vector(self.refs, len(REF_NAMES), "refs"))
        put(self, "batteries", _vector(self.batteries, len(BATTERY_NAMES), "batteries"))
        c = self.controller
        if isinstance(c, str):
            registry.code_of(c)  # ValueError for an unknown name
        else:
            c = registry.name_of_code(int(c))
        put(self, "controller", c)
        put(self, "flags", Flag(check_uint(self.flags, 16, "flags")))
        put(self, "last_command_seq", check_uint(self.last_command_seq, 32, "last_command_seq"))
        put(self, "seq", check_uint(self.seq, 32, "seq"))
        put(self, "timestamp", float(self.timestamp))
        put(self, "version", check_uint(self.version, 16, "version"))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Telemetry):
            return NotImplemented
        return all(np.array_equal(getattr(self, n), getattr(other, n))
                   for n in ("y", "positions", "U", "motors", "refs", "batteries")) and (
            (self.controller, self.flags, self.last_command_seq, self.seq, self.timestamp,
             self.version)
            == (other.controller, other.flags, other.last_command_seq, other.seq,
                other.timestamp, other.version))

    __hash__ = None  # type: ignore[assignment]

    def as_dict(self) -> dict[str, float]:
        """Every numeric channel by the model's name: phi..ydot, x, y, u_phi..u_y, u1..uw4,
        phi_ref..ydot_ref, V_quad, V_bat."""
        out: dict[str, float] = {}
        for names, vec in ((OUTPUT_NAMES, self.y), (POSITION_NAMES, self.positions),
                           (INPUT_NAMES, self.U), (MOTOR_NAMES, self.motors),
                           (REF_NAMES, self.refs), (BATTERY_NAMES, self.batteries)):
            out.update(zip(names, vec.tolist()))
        return out

    def to_sample(self) -> Sample:
        """This packet as a :class:`controllers.sample.Sample` (``t`` is the robot clock)."""
        return Sample(t=self.timestamp, y=self.y, positions=self.positions, U=self.U,
                      motors=self.motors, batteries=self.batteries,
                      status="fallen" if Flag.FALLEN in self.flags else "ok")

    @classmethod
    def from_sample(cls, sample: Sample, refs, controller: int | str = registry.NO_CONTROLLER,
                    flags: Flag | int = Flag(0), last_command_seq: int = 0) -> Telemetry:
        """A packet from a :class:`controllers.sample.Sample` (an emulator's view of itself).

        ``batteries`` of ``None`` become 0 V; ``sample.t`` becomes the timestamp; a status other
        than 'ok' sets :attr:`Flag.FALLEN`.
        """
        bat = sample.batteries if sample.batteries is not None else np.zeros(len(BATTERY_NAMES))
        f = Flag(int(flags)) | (Flag.FALLEN if sample.status != "ok" else Flag(0))
        return cls(y=sample.y, positions=sample.positions, U=sample.U, motors=sample.motors,
                   refs=refs, batteries=bat, controller=controller, flags=f,
                   last_command_seq=last_command_seq, timestamp=sample.t)


@dataclass(frozen=True)
class CommandPacket:
    """One command packet, console -> robot. The attribute names are ``REF_NAMES``'s."""

    psi_ref: float
    """Yaw reference [rad]."""
    xdot_ref: float
    """Earth-frame x velocity reference [m/s]."""
    ydot_ref: float
    """Earth-frame y velocity reference [m/s]."""
    stop: bool = False
    """Bring all references to zero and hold."""
    heartbeat: int = 0
    """Commands sent since the driver last engaged the deadman (informational)."""
    seq: int = 0
    timestamp: float = 0.0
    """The console's clock at sending [s]."""
    version: int = PROTOCOL_VERSION

    def __post_init__(self) -> None:
        put = object.__setattr__
        for n in COMMAND_REF_NAMES:
            put(self, n, float(getattr(self, n)))
        put(self, "stop", bool(self.stop))
        put(self, "heartbeat", check_uint(self.heartbeat, 32, "heartbeat"))
        put(self, "seq", check_uint(self.seq, 32, "seq"))
        put(self, "timestamp", float(self.timestamp))
        put(self, "version", check_uint(self.version, 16, "version"))

    def as_dict(self) -> dict[str, float]:
        """The three references by the model's names."""
        return {n: getattr(self, n) for n in COMMAND_REF_NAMES}

    def references(self) -> np.ndarray:
        """The full reference vector (``REF_NAMES`` order): phi_ref = theta_ref = 0, all zero
        when ``stop``."""
        r = np.zeros(len(REF_NAMES))
        if not self.stop:
            r[Output.PSI], r[Output.XDOT] = self.psi_ref, self.xdot_ref
            r[Output.YDOT] = self.ydot_ref
        return r


assert tuple(f.name for f in CommandPacket.__dataclass_fields__.values())[:3] == COMMAND_REF_NAMES


# ---------------------------------------------------------------------------- encode / decode
class Header(NamedTuple):
    """A datagram's header fields after the magic (``docs/telemetry.md``)."""

    version: int
    type: PacketType
    auth: Auth
    seq: int
    timestamp: float
    """The sender's clock [s]."""
    session: int
    """The sender's session id (uint64)."""
    challenge: int
    """The sender's current challenge (uint64)."""
    echo: int
    """The receiver's challenge as the sender last learned it (uint64, 0 before any)."""


class Frame(NamedTuple):
    """A decoded datagram: its header and its packet."""

    header: Header
    packet: Telemetry | CommandPacket


def check_key(key) -> bytes | None:
    """``key`` as bytes (``None`` stays ``None``: no key), or ``ValueError`` naming it."""
    if key is None:
        return None
    if not isinstance(key, (bytes, bytearray)) or not key:
        raise ValueError("key must be non-empty bytes (or None for no key)")
    return bytes(key)


def tag_of(key: bytes, body) -> bytes:
    """The :data:`TAG_SIZE`-byte tag of ``body``: HMAC-SHA256(key, body) truncated."""
    return hmac.digest(key, body, "sha256")[:TAG_SIZE]


def _seal(body: bytes, key: bytes | None) -> bytes:
    if key is None:
        return body + _CRC.pack(zlib.crc32(body))
    return body + tag_of(key, body)


def _head(ptype: PacketType, version: int, seq: int, timestamp: float, session: int,
          challenge: int, echo: int, key: bytes | None) -> tuple:
    return (MAGIC, version, ptype, Auth.CRC if key is None else Auth.TAG, seq, timestamp,
            session, challenge, echo)


def encode_telemetry(t: Telemetry, seq: int | None = None, *, session: int = 0,
                     challenge: int = 0, echo: int = 0, key: bytes | None = None) -> bytes:
    """The datagram of a telemetry packet, numbered ``seq`` (default ``t.seq``).

    Parameters
    ----------
    t
        The packet.
    seq
        Header sequence number (default ``t.seq``).
    session, challenge, echo
        The header's session binding (uint64; an :class:`app.link.auth.Endpoint` fills them).
    key
        ``None``: a CRC trailer (:data:`TELEMETRY_SIZE` bytes); bytes: an HMAC tag
        (:data:`TELEMETRY_TAGGED_SIZE` bytes).

    Values are written as they are (NaN included: the receiver drops them); a value a field
    cannot hold (a float32 overflow, a negative session) raises ``ValueError``.
    """
    key = check_key(key)
    try:
        body = _TELEMETRY.pack(
            *_head(PacketType.TELEMETRY, t.version, t.seq if seq is None else seq, t.timestamp,
                   session, challenge, echo, key),
            *t.y.tolist(), *t.positions.tolist(), *t.U.tolist(), *t.motors.tolist(),
            *t.refs.tolist(), *t.batteries.tolist(), registry.code_of(t.controller),
            int(t.flags), t.last_command_seq)
    except (struct.error, OverflowError) as e:
        raise ValueError(f"cannot encode telemetry: {e}") from None
    return _seal(body, key)


def encode_command(c: CommandPacket, seq: int | None = None, *, session: int = 0,
                   challenge: int = 0, echo: int = 0, key: bytes | None = None) -> bytes:
    """The datagram of a command packet, numbered ``seq`` (default ``c.seq``): as
    :func:`encode_telemetry`, :data:`COMMAND_SIZE` or :data:`COMMAND_TAGGED_SIZE` bytes."""
    key = check_key(key)
    try:
        body = _COMMAND.pack(
            *_head(PacketType.COMMAND, c.version, c.seq if seq is None else seq, c.timestamp,
                   session, challenge, echo, key),
            c.psi_ref, c.xdot_ref, c.ydot_ref, int(c.stop), c.heartbeat)
    except (struct.error, OverflowError) as e:
        raise ValueError(f"cannot encode command: {e}") from None
    return _seal(body, key)


def decode_frame(datagram: bytes | bytearray | memoryview, key: bytes | None = None,
                 expects: PacketType | None = None) -> Frame:
    """The header and packet a datagram carries, checked field by field.

    Checks, in order (the first failing one is the reason): length against the header
    (``truncated``), ``magic``, ``version``, ``type``, the expected type if ``expects`` is given
    (``unexpected_type``), the ``auth`` byte, the length against the type and trailer
    (``truncated``/``oversized``); then with a key: a CRC trailer is ``unauthenticated``, a
    wrong tag ``bad_tag`` (compared in constant time); without a key: a tag is
    ``unexpected_tag`` (it cannot be checked), a wrong CRC ``crc``; last the finiteness of every
    float (``nonfinite``) and the ranges (``range``). The session binding and the sequence
    number are :class:`app.link.auth.Endpoint`'s.

    Parameters
    ----------
    datagram
        The received bytes.
    key
        The shared key, or ``None`` for the unkeyed (CRC) link.
    expects
        The only packet type wanted, or ``None`` for either.

    Raises
    ------
    DecodeError
        With ``reason`` one of :data:`DECODE_REASONS`; never another exception for bytes input.
    """
    n = len(datagram)
    if n < HEADER_SIZE:
        raise DecodeError("truncated", f"{n} bytes, shorter than the {HEADER_SIZE}-byte header")
    head = _HEADER.unpack_from(datagram)
    magic, version, ptype, auth = head[0], head[_H_VERSION], head[_H_TYPE], head[_H_AUTH]
    if magic != MAGIC:
        raise DecodeError("magic", f"magic {magic!r}, expected {MAGIC!r}")
    if version != PROTOCOL_VERSION:
        raise DecodeError("version", f"version {version}, this decoder speaks "
                                     f"{PROTOCOL_VERSION}")
    body = _BODY.get(ptype)
    if body is None:
        raise DecodeError("type", f"unknown packet type {ptype}")
    if expects is not None and ptype != expects:
        raise DecodeError("unexpected_type", f"a {PacketType(ptype).name.lower()} packet, "
                                             f"expected {PacketType(expects).name.lower()}")
    if auth not in (Auth.CRC, Auth.TAG):
        raise DecodeError("auth", f"auth byte {auth}, expected 0 (CRC) or 1 (tag)")
    size = _SIZE[ptype, auth]
    if n != size:
        raise DecodeError("truncated" if n < size else "oversized",
                          f"{n} bytes, a {PacketType(ptype).name.lower()} packet with "
                          f"{Auth(auth).name} has {size}")
    signed = memoryview(datagram)[:body.size]
    if key is not None:
        if auth == Auth.CRC:
            raise DecodeError("unauthenticated", "a CRC trailer where a tag is required")
        if not hmac.compare_digest(tag_of(key, signed), memoryview(datagram)[body.size:]):
            raise DecodeError("bad_tag", "HMAC tag mismatch")
    else:
        if auth == Auth.TAG:
            raise DecodeError("unexpected_tag", "a tagged packet, and no key to check it")
        (crc,) = _CRC.unpack_from(datagram, body.size)
        if zlib.crc32(signed) != crc:
            raise DecodeError("crc", "CRC32 mismatch")
    vals = body.unpack_from(datagram)
    header = Header(version, PacketType(ptype), Auth(auth), *vals[_H_SEQ:_H_END])
    if not math.isfinite(header.timestamp):
        raise DecodeError("nonfinite", f"timestamp is {header.timestamp}")
    if ptype == PacketType.TELEMETRY:
        return Frame(header, _telemetry_from(vals))
    return Frame(header, _command_from(vals))


def decode(datagram: bytes | bytearray | memoryview,
           key: bytes | None = None) -> Telemetry | CommandPacket:
    """The packet a datagram carries: :func:`decode_frame` without the header.

    Raises
    ------
    DecodeError
        With ``reason`` one of :data:`DECODE_REASONS`.
    """
    return decode_frame(datagram, key).packet


def _telemetry_from(vals: tuple) -> Telemetry:
    floats = vals[_T_FLOATS]
    if not all(map(math.isfinite, floats)):
        bad = next(i for i, v in enumerate(floats) if not math.isfinite(v))
        raise DecodeError("nonfinite", f"{_FLOAT_FIELD_NAMES[bad]} is {floats[bad]}")
    if max(abs(floats[i]) for i in _F_ANGLES) > ANGLE_LIMIT:
        raise DecodeError("range", f"an angle exceeds {ANGLE_LIMIT:.4f} rad")
    bat = floats[_F_BAT]
    if min(bat) < VOLTAGE_MIN or max(bat) > VOLTAGE_MAX:
        raise DecodeError("range", f"battery voltages {list(bat)} outside "
                                   f"[{VOLTAGE_MIN:g}, {VOLTAGE_MAX:g}] V")
    code, flags, last_cmd = vals[_T_CONTROLLER:]
    if code not in _CONTROLLER_NAME:
        raise DecodeError("range", f"unknown controller code {code}")
    f = np.array(floats, dtype=np.float64)
    f.setflags(write=False)
    # Every field is checked above: build the frozen object without re-validating it.
    t = object.__new__(Telemetry)
    put = object.__setattr__
    put(t, "y", f[_F_Y])
    put(t, "positions", f[_F_POS])
    put(t, "U", f[_F_U])
    put(t, "motors", f[_F_MOTORS])
    put(t, "refs", f[_F_REFS])
    put(t, "batteries", f[_F_BAT])
    put(t, "controller", _CONTROLLER_NAME[code])
    put(t, "flags", Flag(flags))
    put(t, "last_command_seq", last_cmd)
    put(t, "seq", vals[_H_SEQ])
    put(t, "timestamp", vals[_H_TS])
    put(t, "version", vals[_H_VERSION])
    return t


def _command_from(vals: tuple) -> CommandPacket:
    psi, xd, yd, stop, heartbeat = vals[_C_PAYLOAD:]
    for name, v in (("psi_ref", psi), ("xdot_ref", xd), ("ydot_ref", yd)):
        if not math.isfinite(v):
            raise DecodeError("nonfinite", f"{name} is {v}")
    if abs(psi) > ANGLE_LIMIT:
        raise DecodeError("range", f"psi_ref {psi} exceeds {ANGLE_LIMIT:.4f} rad")
    if stop > 1:
        raise DecodeError("range", f"stop flag {stop}, expected 0 or 1")
    return CommandPacket(psi_ref=psi, xdot_ref=xd, ydot_ref=yd, stop=bool(stop),
                         heartbeat=heartbeat, seq=vals[_H_SEQ], timestamp=vals[_H_TS],
                         version=vals[_H_VERSION])


# ---------------------------------------------------------------------------- heartbeat rule
def commanded_refs(command: CommandPacket | None, received_at: float | None, now: float,
                   timeout: float = HEARTBEAT_TIMEOUT_S) -> tuple[np.ndarray, bool]:
    """The robot's heartbeat rule: the references to apply, and whether the heartbeat is lost.

    Parameters
    ----------
    command, received_at
        The last accepted command and its local arrival time (``None`` before any).
    now
        Local time, same clock as ``received_at``.
    timeout
        Heartbeat timeout [s].

    Returns
    -------
    refs : ndarray
        (psi_ref, xdot_ref, ydot_ref): the command's, or zeros if ``stop`` or the heartbeat is
        lost.
    lost : bool
        No command, or the last one arrived more than ``timeout`` ago.
    """
    refs = np.zeros(len(COMMAND_REF_NAMES))
    if command is None or received_at is None or now - received_at > timeout:
        return refs, True
    if not command.stop:
        refs[:] = command.psi_ref, command.xdot_ref, command.ydot_ref
    return refs, False
