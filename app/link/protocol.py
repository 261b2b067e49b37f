"""The wire protocol between the robot (or its emulator) and the console: packets and codec.

Two packet types travel as single UDP datagrams with fixed, packed, little-endian layouts
(``docs/telemetry.md`` gives every byte offset):

* **telemetry**, robot -> console, 100 Hz: what the robot measures and commands;
* **command**, console -> robot, every console period: the references and the heartbeat.

Every datagram is a header (magic ``b"RADA"``, version, type, sequence number, the sender's
timestamp), a fixed payload, and a CRC32 (``zlib.crc32``) of everything before it. :func:`decode`
trusts nothing: every failure is a :class:`DecodeError` with a short machine-readable ``reason``.
The robot's heartbeat rule is :func:`commanded_refs`. Link statistics are ``app.link.stats``,
sockets ``app.link.sockets``. Field names are the model's, from :mod:`rada_model.names`; the
controller byte is ``controllers.registry``'s code.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum, IntFlag

import numpy as np

from controllers import registry
from controllers.closed_loop import Sample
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
PROTOCOL_VERSION = 1
"""The only version this module speaks; anything else is dropped with reason ``"version"``."""
SEQ_MOD = 2**32
"""Sequence numbers are uint32 and wrap at this modulus."""
SEQ_MAX = SEQ_MOD - 1

ANGLE_LIMIT = 4.0 * math.pi
"""|angle| above this [rad] is a ``"range"`` error (phi, theta, psi and their references)."""
VOLTAGE_MIN, VOLTAGE_MAX = 0.0, 60.0
"""Battery voltages outside [VOLTAGE_MIN, VOLTAGE_MAX] V are a ``"range"`` error."""

TELEMETRY_RATE_HZ = 100.0
"""The robot's telemetry rate."""
COMMAND_MIN_RATE_HZ = 20.0
"""The console sends commands at least this often while a driver holds the deadman."""
HEARTBEAT_DEADLINE_S = 0.3
"""The robot's references are zero at most this long after the last command arrived."""
HEARTBEAT_TIMEOUT_S = 0.25
"""The robot declares the heartbeat lost this long after the last accepted command: with its
10 ms control period the references are zero within :data:`HEARTBEAT_DEADLINE_S`."""
STALE_AFTER_S = 0.1
"""A link with no accepted packet for longer than this is ``stale``."""

DECODE_REASONS = ("truncated", "oversized", "magic", "version", "type", "crc", "nonfinite",
                  "range")
"""Every :attr:`DecodeError.reason`."""
DROP_REASONS = DECODE_REASONS + ("unexpected_type", "duplicate", "out_of_order", "internal")
"""Every key of :attr:`LinkStats.dropped`: the decode reasons, a valid packet of the other type
(``"unexpected_type"``), the sequencer's verdicts, and ``"internal"`` (a decoder bug, which
must never happen; counted rather than allowed to kill the receiver)."""

COMMAND_REF_NAMES = (REF_NAMES[Output.PSI], REF_NAMES[Output.XDOT], REF_NAMES[Output.YDOT])
"""The references a command carries; they are also the :class:`CommandPacket` attribute names."""
_CONTROLLER_CODES = "0 none, " + ", ".join(f"{c.code} {c.name}" for c in registry.CONTROLLERS)


class PacketType(IntEnum):
    """The header's packet type code."""

    TELEMETRY = 1
    COMMAND = 2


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
_TYPE_NAMES = {"4s": "char[4]", "B": "uint8", "H": "uint16", "I": "uint32", "f": "float32",
               "d": "float64"}

# (name, struct code, unit, meaning) per field, in wire order.
HEADER_FIELDS: tuple[tuple[str, str, str, str], ...] = (
    ("magic", "4s", "-", 'b"RADA"'),
    ("version", "H", "-", f"protocol version, {PROTOCOL_VERSION}"),
    ("type", "H", "-", "packet type: 1 telemetry, 2 command"),
    ("seq", "I", "-", "sequence number, per sender, +1 per datagram, wraps at 2**32"),
    ("timestamp", "d", "s", "sender's clock at sending (robot clock / console clock)"),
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
CRC_FIELD = ("crc32", "I", "-", "zlib.crc32 of all bytes before it")


def _struct(fields) -> struct.Struct:
    return struct.Struct("<" + "".join(f[1] for f in fields))


_HEADER = _struct(HEADER_FIELDS)
_TELEMETRY = _struct(TELEMETRY_FIELDS)  # everything but the CRC
_COMMAND = _struct(COMMAND_FIELDS)
_CRC = struct.Struct("<I")
HEADER_SIZE = _HEADER.size
TELEMETRY_SIZE = _TELEMETRY.size + _CRC.size
COMMAND_SIZE = _COMMAND.size + _CRC.size
_BODY = {PacketType.TELEMETRY: _TELEMETRY, PacketType.COMMAND: _COMMAND}
_FIELDS = {PacketType.TELEMETRY: TELEMETRY_FIELDS, PacketType.COMMAND: COMMAND_FIELDS}


def packet_fields(ptype: PacketType) -> tuple[tuple[str, str, str, str], ...]:
    """The wire fields of a packet type, CRC included, as (name, struct code, unit, meaning)."""
    return _FIELDS[PacketType(ptype)] + (CRC_FIELD,)


def field_offsets(ptype: PacketType) -> dict[str, tuple[int, int]]:
    """``{field name: (byte offset, size)}`` of a packet type's datagram, CRC included."""
    out, fmt = {}, "<"
    for name, code, _, _ in packet_fields(ptype):
        out[name] = (struct.calcsize(fmt), struct.calcsize("<" + code))
        fmt += code
    return out


def layout_table(ptype: PacketType) -> str:
    """The Markdown table of a packet type's layout, as ``docs/telemetry.md`` shows it."""
    offsets = field_offsets(ptype)
    rows = ["| offset | size | type | field | unit | meaning |",
            "|---:|---:|---|---|---|---|"]
    for name, code, unit, meaning in packet_fields(ptype):
        off, size = offsets[name]
        rows.append(f"| {off} | {size} | {_TYPE_NAMES[code]} | `{name}` | {unit} | {meaning} |")
    return "\n".join(rows)


def _span(fields, first: str, count: int) -> slice:
    """The slice of unpacked values holding ``count`` fields from ``first``."""
    i = [f[0] for f in fields].index(first)
    return slice(i, i + count)


# Where the groups sit in the unpacked telemetry tuple (derived from the layout, no bare indices).
_T_TS = _span(TELEMETRY_FIELDS, "timestamp", 1).start
_T_FLOATS = slice(_T_TS, _span(TELEMETRY_FIELDS, BATTERY_NAMES[0], 2).stop)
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
_C_TS = _span(COMMAND_FIELDS, "timestamp", 1).start
_H_VERSION = _span(HEADER_FIELDS, "version", 1).start
_H_SEQ = _span(HEADER_FIELDS, "seq", 1).start
_F_TS = _T_TS - _T_FLOATS.start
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
        """This packet as a :class:`controllers.closed_loop.Sample` (``t`` is the robot clock)."""
        return Sample(t=self.timestamp, y=self.y, positions=self.positions, U=self.U,
                      motors=self.motors, batteries=self.batteries,
                      status="fallen" if Flag.FALLEN in self.flags else "ok")

    @classmethod
    def from_sample(cls, sample: Sample, refs, controller: int | str = registry.NO_CONTROLLER,
                    flags: Flag | int = Flag(0), last_command_seq: int = 0) -> Telemetry:
        """A packet from a :class:`controllers.closed_loop.Sample` (an emulator's view of itself).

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
            r[Output.PSI], r[Output.XDOT], r[Output.YDOT] = self.psi_ref, self.xdot_ref, self.ydot_ref
        return r


assert tuple(f.name for f in CommandPacket.__dataclass_fields__.values())[:3] == COMMAND_REF_NAMES


# ---------------------------------------------------------------------------- encode / decode
def _seal(body: bytes) -> bytes:
    return body + _CRC.pack(zlib.crc32(body))


def _pack_telemetry(t: Telemetry, seq: int) -> bytes:
    try:
        body = _TELEMETRY.pack(MAGIC, t.version, PacketType.TELEMETRY, seq, t.timestamp,
                               *t.y.tolist(), *t.positions.tolist(), *t.U.tolist(),
                               *t.motors.tolist(), *t.refs.tolist(), *t.batteries.tolist(),
                               registry.code_of(t.controller), int(t.flags), t.last_command_seq)
    except (struct.error, OverflowError) as e:
        raise ValueError(f"cannot encode telemetry: {e}") from None
    return _seal(body)


def _pack_command(c: CommandPacket, seq: int) -> bytes:
    try:
        body = _COMMAND.pack(MAGIC, c.version, PacketType.COMMAND, seq, c.timestamp,
                             c.psi_ref, c.xdot_ref, c.ydot_ref, int(c.stop), c.heartbeat)
    except (struct.error, OverflowError) as e:
        raise ValueError(f"cannot encode command: {e}") from None
    return _seal(body)


def encode_telemetry(t: Telemetry, seq: int | None = None) -> bytes:
    """The datagram of a telemetry packet (:data:`TELEMETRY_SIZE` bytes), numbered ``seq``
    (default ``t.seq``).

    Values are written as they are (NaN included: the receiver drops them); a value a float32
    field cannot hold raises ``ValueError``.
    """
    return _pack_telemetry(t, t.seq if seq is None else seq)


def encode_command(c: CommandPacket, seq: int | None = None) -> bytes:
    """The datagram of a command packet (:data:`COMMAND_SIZE` bytes), numbered ``seq``
    (default ``c.seq``)."""
    return _pack_command(c, c.seq if seq is None else seq)


def decode(datagram: bytes | bytearray | memoryview) -> Telemetry | CommandPacket:
    """The packet a datagram carries, checked field by field.

    Checks, in order: length against the header, magic, version, type, length against the
    type's layout, CRC, finiteness of every float, ranges.

    Raises
    ------
    DecodeError
        With ``reason`` one of :data:`DECODE_REASONS`; never another exception for bytes input.
    """
    n = len(datagram)
    if n < HEADER_SIZE:
        raise DecodeError("truncated", f"{n} bytes, shorter than the {HEADER_SIZE}-byte header")
    magic, version, ptype, _, _ = _HEADER.unpack_from(datagram)
    if magic != MAGIC:
        raise DecodeError("magic", f"magic {magic!r}, expected {MAGIC!r}")
    if version != PROTOCOL_VERSION:
        raise DecodeError("version", f"version {version}, this decoder speaks "
                                     f"{PROTOCOL_VERSION}")
    body = _BODY.get(ptype)
    if body is None:
        raise DecodeError("type", f"unknown packet type {ptype}")
    size = body.size + _CRC.size
    if n != size:
        raise DecodeError("truncated" if n < size else "oversized",
                          f"{n} bytes, a {PacketType(ptype).name.lower()} packet has {size}")
    (crc,) = _CRC.unpack_from(datagram, body.size)
    if zlib.crc32(memoryview(datagram)[:body.size]) != crc:
        raise DecodeError("crc", "CRC32 mismatch")
    vals = body.unpack_from(datagram)
    if ptype == PacketType.TELEMETRY:
        return _telemetry_from(vals)
    return _command_from(vals)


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
    put(t, "timestamp", floats[_F_TS])
    put(t, "version", vals[_H_VERSION])
    return t


def _command_from(vals: tuple) -> CommandPacket:
    ts, psi, xd, yd, stop, heartbeat = vals[_C_TS:]
    for name, v in (("timestamp", ts), ("psi_ref", psi), ("xdot_ref", xd), ("ydot_ref", yd)):
        if not math.isfinite(v):
            raise DecodeError("nonfinite", f"{name} is {v}")
    if abs(psi) > ANGLE_LIMIT:
        raise DecodeError("range", f"psi_ref {psi} exceeds {ANGLE_LIMIT:.4f} rad")
    if stop > 1:
        raise DecodeError("range", f"stop flag {stop}, expected 0 or 1")
    return CommandPacket(psi_ref=psi, xdot_ref=xd, ydot_ref=yd, stop=bool(stop), heartbeat=heartbeat,
                   seq=vals[_H_SEQ], timestamp=ts, version=vals[_H_VERSION])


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
