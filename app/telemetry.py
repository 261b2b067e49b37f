"""The UDP wire protocol between the robot (or its emulator) and the console.

Two packet types travel as single UDP datagrams with fixed, packed, little-endian layouts
(``docs/telemetry.md`` gives every byte offset):

* **telemetry**, robot -> console, 100 Hz: what the robot measures and commands;
* **command**, console -> robot, >= 20 Hz while a driver holds the deadman: the references.

Every datagram is a 20-byte header (magic ``b"RADA"``, version, type, sequence number, the
sender's timestamp), a fixed payload, and a CRC32 (``zlib.crc32``) of everything before it.
:func:`decode` trusts nothing: every failure is a :class:`DecodeError` with a short
machine-readable ``reason``.

Receiving is :class:`TelemetryReceiver` (console) and :class:`CommandReceiver` (robot): a
socket, a background thread, a :class:`Sequencer` that drops duplicates and late packets, and
:class:`LinkStats` snapshots of the link's health. Sending is :class:`TelemetrySender` (robot)
and :class:`CommandSender` (console). Field names are the model's, from
:mod:`rada_model.names`.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time
import zlib
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import Enum, IntEnum, IntFlag
from types import MappingProxyType
from typing import Generic, TypeVar

import numpy as np

from rada_model.names import (ACT_NAMES, INPUT_NAMES, MOTOR_NAMES, OUTPUT_NAMES, REF_NAMES,
                              STATE_NAMES, A, S, Yo)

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

POSITION_NAMES = (STATE_NAMES[S.X], STATE_NAMES[S.Y])
BATTERY_NAMES = (ACT_NAMES[A.V_QUAD], ACT_NAMES[A.V_BAT])
COMMAND_REF_NAMES = (REF_NAMES[Yo.PSI], REF_NAMES[Yo.XDOT], REF_NAMES[Yo.YDOT])
"""The references a command carries; they are also the :class:`Command` attribute names."""
CONTROLLER_LABELS = ("none", "pid", "lqg", "lqg-split", "lqg-pendulum-openloop")


class PacketType(IntEnum):
    """The header's packet type code."""

    TELEMETRY = 1
    COMMAND = 2


class Controller(IntEnum):
    """The controller in use, the telemetry's ``controller`` byte."""

    NONE = 0
    PID = 1
    LQG = 2
    LQG_SPLIT = 3
    LQG_PENDULUM_OPENLOOP = 4

    @property
    def label(self) -> str:
        """The console's name of the controller ('pid', 'lqg-split', ...)."""
        return CONTROLLER_LABELS[self.value]

    @classmethod
    def from_label(cls, label: str) -> Controller:
        """The controller called ``label`` (one of :data:`CONTROLLER_LABELS`).

        Raises
        ------
        ValueError
            For an unknown label.
        """
        try:
            return cls(CONTROLLER_LABELS.index(label))
        except ValueError:
            raise ValueError(f"unknown controller {label!r}; choose one of "
                             f"{', '.join(CONTROLLER_LABELS)}") from None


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
    + (("controller", "B", "-", "controller in use: 0 none, 1 pid, 2 lqg, 3 lqg-split, "
                                "4 lqg-pendulum-openloop"),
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
_ANGLES = (Yo.PHI, Yo.THETA, Yo.PSI)
_F_ANGLES = tuple([_F_Y.start + i for i in _ANGLES] + [_F_REFS.start + i for i in _ANGLES])
_FLOAT_FIELD_NAMES = tuple(f[0] for f in TELEMETRY_FIELDS[_T_FLOATS])
_C_TS = _span(COMMAND_FIELDS, "timestamp", 1).start
_H_VERSION = _span(HEADER_FIELDS, "version", 1).start
_H_SEQ = _span(HEADER_FIELDS, "seq", 1).start
_F_TS = _T_TS - _T_FLOATS.start
_CONTROLLERS = tuple(Controller(i) for i in range(len(CONTROLLER_LABELS)))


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


def _uint(value, bits: int, name: str) -> int:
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
    controller: Controller = Controller.NONE
    """The controller in use (a :class:`Controller`, its code or its label on construction)."""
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
        put(self, "controller", Controller.from_label(c) if isinstance(c, str) else Controller(c))
        put(self, "flags", Flag(_uint(self.flags, 16, "flags")))
        put(self, "last_command_seq", _uint(self.last_command_seq, 32, "last_command_seq"))
        put(self, "seq", _uint(self.seq, 32, "seq"))
        put(self, "timestamp", float(self.timestamp))
        put(self, "version", _uint(self.version, 16, "version"))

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

    def to_sample(self):
        """This packet as the snapshot's :class:`app.snapshot.Sample` (``t`` is the robot clock)."""
        from app.snapshot import Sample
        return Sample(t=self.timestamp, y=self.y, positions=self.positions, U=self.U,
                      motors=self.motors, batteries=self.batteries,
                      status="fallen" if Flag.FALLEN in self.flags else "ok")

    @classmethod
    def from_sample(cls, sample, refs, controller: Controller | int | str = Controller.NONE,
                    flags: Flag | int = Flag(0), last_command_seq: int = 0) -> Telemetry:
        """A packet from a :class:`app.snapshot.Sample` (an emulator's view of itself).

        ``batteries`` of ``None`` become 0 V; ``sample.t`` becomes the timestamp; a status other
        than 'ok' sets :attr:`Flag.FALLEN`.
        """
        bat = sample.batteries if sample.batteries is not None else np.zeros(len(BATTERY_NAMES))
        f = Flag(int(flags)) | (Flag.FALLEN if sample.status != "ok" else Flag(0))
        return cls(y=sample.y, positions=sample.positions, U=sample.U, motors=sample.motors,
                   refs=refs, batteries=bat, controller=controller, flags=f,
                   last_command_seq=last_command_seq, timestamp=sample.t)


@dataclass(frozen=True)
class Command:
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
        put(self, "heartbeat", _uint(self.heartbeat, 32, "heartbeat"))
        put(self, "seq", _uint(self.seq, 32, "seq"))
        put(self, "timestamp", float(self.timestamp))
        put(self, "version", _uint(self.version, 16, "version"))

    def as_dict(self) -> dict[str, float]:
        """The three references by the model's names."""
        return {n: getattr(self, n) for n in COMMAND_REF_NAMES}

    def references(self) -> np.ndarray:
        """The full reference vector (``REF_NAMES`` order): phi_ref = theta_ref = 0, all zero
        when ``stop``."""
        r = np.zeros(len(REF_NAMES))
        if not self.stop:
            r[Yo.PSI], r[Yo.XDOT], r[Yo.YDOT] = self.psi_ref, self.xdot_ref, self.ydot_ref
        return r


assert tuple(f.name for f in Command.__dataclass_fields__.values())[:3] == COMMAND_REF_NAMES


# ---------------------------------------------------------------------------- encode / decode
def _seal(body: bytes) -> bytes:
    return body + _CRC.pack(zlib.crc32(body))


def _pack_telemetry(t: Telemetry, seq: int) -> bytes:
    try:
        body = _TELEMETRY.pack(MAGIC, t.version, PacketType.TELEMETRY, seq, t.timestamp,
                               *t.y.tolist(), *t.positions.tolist(), *t.U.tolist(),
                               *t.motors.tolist(), *t.refs.tolist(), *t.batteries.tolist(),
                               int(t.controller), int(t.flags), t.last_command_seq)
    except (struct.error, OverflowError) as e:
        raise ValueError(f"cannot encode telemetry: {e}") from None
    return _seal(body)


def _pack_command(c: Command, seq: int) -> bytes:
    try:
        body = _COMMAND.pack(MAGIC, c.version, PacketType.COMMAND, seq, c.timestamp,
                             c.psi_ref, c.xdot_ref, c.ydot_ref, int(c.stop), c.heartbeat)
    except (struct.error, OverflowError) as e:
        raise ValueError(f"cannot encode command: {e}") from None
    return _seal(body)


def encode_telemetry(t: Telemetry) -> bytes:
    """The datagram of a telemetry packet (:data:`TELEMETRY_SIZE` bytes).

    Values are written as they are (NaN included: the receiver drops them); a value a float32
    field cannot hold raises ``ValueError``.
    """
    return _pack_telemetry(t, t.seq)


def encode_command(c: Command) -> bytes:
    """The datagram of a command packet (:data:`COMMAND_SIZE` bytes)."""
    return _pack_command(c, c.seq)


def decode(datagram: bytes | bytearray | memoryview) -> Telemetry | Command:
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
    if code >= len(CONTROLLER_LABELS):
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
    put(t, "controller", _CONTROLLERS[code])
    put(t, "flags", Flag(flags))
    put(t, "last_command_seq", last_cmd)
    put(t, "seq", vals[_H_SEQ])
    put(t, "timestamp", floats[_F_TS])
    put(t, "version", vals[_H_VERSION])
    return t


def _command_from(vals: tuple) -> Command:
    ts, psi, xd, yd, stop, heartbeat = vals[_C_TS:]
    for name, v in (("timestamp", ts), ("psi_ref", psi), ("xdot_ref", xd), ("ydot_ref", yd)):
        if not math.isfinite(v):
            raise DecodeError("nonfinite", f"{name} is {v}")
    if abs(psi) > ANGLE_LIMIT:
        raise DecodeError("range", f"psi_ref {psi} exceeds {ANGLE_LIMIT:.4f} rad")
    if stop > 1:
        raise DecodeError("range", f"stop flag {stop}, expected 0 or 1")
    return Command(psi_ref=psi, xdot_ref=xd, ydot_ref=yd, stop=bool(stop), heartbeat=heartbeat,
                   seq=vals[_H_SEQ], timestamp=ts, version=vals[_H_VERSION])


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

    Parameters
    ----------
    window
        How many sequence numbers behind the newest are remembered for duplicate detection.
    resync_after
        Consecutive far-behind packets that make a resync.
    max_gap
        Larger forward jumps are resyncs, not loss.
    """

    def __init__(self, window: int = 64, resync_after: int = 8, max_gap: int = 65536) -> None:
        if window < 1 or resync_after < 1 or max_gap < 0:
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
    """Sender restarts detected (see :class:`Sequencer`)."""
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
                "dropped": self.dropped_total}


class LinkMonitor:
    """Accumulates a link's counters and produces :class:`LinkStats` snapshots.

    Not thread-safe: the receivers guard it with their lock.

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
        The sequence tracker (a fresh :class:`Sequencer` by default).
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
        self.dropped = dict.fromkeys(DROP_REASONS, 0)
        self.callback_errors = 0
        self.socket_errors = 0
        self.last_error = ""
        self.last_accept: float | None = None
        self._recent: deque[tuple[float, float, int]] = deque()  # (t, latency s, gap)
        self._offsets: deque[tuple[float, float]] = deque()  # monotone (t, offset): window min

    def drop(self, reason: str) -> None:
        """Count a datagram dropped before sequencing (a decode reason, unexpected type...)."""
        if reason not in self.dropped:
            raise ValueError(f"unknown drop reason {reason!r}")
        self.received += 1
        self.dropped[reason] += 1

    def packet(self, seq: int, sender_time: float, now: float | None = None) -> Verdict:
        """Count a valid packet; returns the sequencer's verdict (only ``ACCEPT`` is used)."""
        now = self.clock() if now is None else now
        self.received += 1
        verdict = self.sequencer.check(seq)
        if verdict is not Verdict.ACCEPT:
            self.dropped[verdict.value] += 1
            return verdict
        self.last_accept = now
        offset = now - sender_time
        offs = self._offsets
        while offs and offs[-1][1] >= offset:
            offs.pop()
        offs.append((now, offset))
        while offs[0][0] < now - self.offset_window:
            offs.popleft()
        self._recent.append((now, offset - offs[0][1], self.sequencer.last_gap))
        self._trim(now)
        return verdict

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
        sq = self.sequencer
        n = len(self._recent)
        gaps_1s = sum(r[2] for r in self._recent)
        lat = [r[1] for r in self._recent]
        age = now - self.last_accept if self.last_accept is not None else math.inf
        return LinkStats(
            received=self.received, accepted=sq.accepted,
            dropped=MappingProxyType(dict(self.dropped)), duplicates=sq.duplicates,
            out_of_order=sq.out_of_order, gaps=sq.gaps, resyncs=sq.resyncs,
            callback_errors=self.callback_errors, socket_errors=self.socket_errors,
            last_error=self.last_error, rate_hz=n / self.rate_window,
            loss=gaps_1s / (gaps_1s + n) if gaps_1s + n else 0.0,
            loss_total=sq.gaps / (sq.gaps + sq.accepted) if sq.gaps + sq.accepted else 0.0,
            latency_ms=1e3 * sum(lat) / n if n else math.nan,
            latency_max_ms=1e3 * max(lat) if n else math.nan,
            age_s=age, stale=age > self.stale_after, last_seq=sq.newest)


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


P = TypeVar("P", Telemetry, Command)


class _Receiver(Generic[P]):
    """A bound UDP socket and a thread that decodes, sequences and dispatches packets."""

    _expects: type = Telemetry

    def __init__(self, port: int = 0, host: str = "127.0.0.1",
                 on_packet: Callable[[P, float], object] | None = None, *,
                 stale_after: float = STALE_AFTER_S, poll_s: float = 0.05,
                 rcvbuf: int = 1 << 20, clock: Callable[[], float] = time.monotonic) -> None:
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
        self._clock = clock
        self._lock = threading.Lock()
        self._monitor = LinkMonitor(clock=clock, stale_after=stale_after)
        self._latest: P | None = None
        self._latest_time: float | None = None
        self._stop = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._run, daemon=True,
                                        name=f"{type(self).__name__}:{self.port}")
        self._thread.start()

    # -- public
    @property
    def stats(self) -> LinkStats:
        """An immutable snapshot of the link's counters, now."""
        with self._lock:
            return self._monitor.stats(self._clock())

    def latest(self) -> tuple[P | None, float | None]:
        """The last accepted packet and its local receive time (``None, None`` before any)."""
        with self._lock:
            return self._latest, self._latest_time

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
        self._sock.close()
        if not own:
            self._thread.join(timeout=1.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- thread
    def _run(self) -> None:
        buf = bytearray(65536)  # larger than any UDP datagram: oversized ones are seen whole
        view = memoryview(buf)
        sock, stop = self._sock, self._stop
        while not stop.is_set():
            try:
                n, _ = sock.recvfrom_into(buf)
            except socket.timeout:
                continue
            except OSError as e:
                if stop.is_set():
                    break
                with self._lock:
                    self._monitor.error("socket", e)
                stop.wait(0.01)
                continue
            self._handle(view[:n], self._clock())

    def _handle(self, data: memoryview, now: float) -> None:
        try:
            pkt = decode(data)
        except DecodeError as e:
            reason = e.reason
        except Exception as e:  # a decoder bug must not kill the thread
            reason = "internal"
            with self._lock:
                self._monitor.last_error = f"internal: {type(e).__name__}: {e}"
        else:
            reason = None if isinstance(pkt, self._expects) else "unexpected_type"
        with self._lock:
            if reason is not None:
                self._monitor.drop(reason)
                return
            if self._monitor.packet(pkt.seq, pkt.timestamp, now) is not Verdict.ACCEPT:
                return
            self._latest, self._latest_time = pkt, now
        if self._on_packet is not None:
            try:
                self._on_packet(pkt, now)
            except BaseException as e:  # the callback must never kill the thread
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
    stale_after
        The stale threshold [s].
    poll_s
        Receive timeout: how often the thread checks for :meth:`close` [s].
    rcvbuf
        Requested socket receive buffer [bytes] (the kernel may cap it).
    clock
        Local monotonic clock [s].
    """

    _expects = Telemetry


class CommandReceiver(_Receiver[Command]):
    """The robot's (or emulator's) end of the command link; like :class:`TelemetryReceiver`.

    :meth:`latest` gives the last accepted command and its local arrival time;
    :meth:`refs_in_force` applies the heartbeat rule.
    """

    _expects = Command

    def refs_in_force(self, now: float | None = None,
                      timeout: float = HEARTBEAT_TIMEOUT_S) -> tuple[np.ndarray, bool]:
        """The (psi_ref, xdot_ref, ydot_ref) to apply now and whether the heartbeat is lost.

        See :func:`commanded_refs`.
        """
        cmd, t = self.latest()
        return commanded_refs(cmd, t, self._clock() if now is None else now, timeout)


def commanded_refs(command: Command | None, received_at: float | None, now: float,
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


class _Sender:
    """An unconnected UDP socket to one address, with the sender's sequence counter.

    Send failures (``OSError``) do not raise: they are counted in :attr:`errors`,
    :attr:`last_error` keeps the last, and ``send`` returns ``None``. The sequence number
    advances anyway (the receiver sees a gap).
    """

    def __init__(self, host: str, port: int, *, first_seq: int = 0) -> None:
        if not isinstance(port, int) or not 1 <= port <= 65535:
            raise ValueError(f"destination port must be an integer 1..65535, got {port!r}")
        family, self._addr = _resolve(host, port, passive=False)
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self._lock = threading.Lock()
        self._seq = _uint(first_seq, 32, "first_seq")
        self.host, self.port = host, port
        self.sent = 0
        self.errors = 0
        self.last_error = ""

    def _take_seq(self) -> int:
        s = self._seq
        self._seq = (s + 1) % SEQ_MOD
        return s

    def _transmit(self, data: bytes) -> bool:
        try:
            self._sock.sendto(data, self._addr)
        except OSError as e:
            self.errors += 1
            self.last_error = f"{type(e).__name__}: {e}"
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        """Close the socket."""
        self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class TelemetrySender(_Sender):
    """The robot's (or emulator's) telemetry sender.

    :meth:`send` numbers packets itself (the packet's ``seq`` is ignored) and keeps its
    ``timestamp`` (the robot's clock).
    """

    def send(self, t: Telemetry) -> int | None:
        """Send one packet; returns the sequence number used, ``None`` if sending failed."""
        with self._lock:
            seq = self._take_seq()
            return seq if self._transmit(_pack_telemetry(t, seq)) else None


class CommandSender(_Sender):
    """The console's command sender: sequence numbers, the console's clock, the heartbeat.

    Parameters
    ----------
    robot_host, robot_port
        The robot's command port.
    clock
        The console clock stamped into each command [s].
    """

    def __init__(self, robot_host: str, robot_port: int, *,
                 clock: Callable[[], float] = time.monotonic, first_seq: int = 0) -> None:
        super().__init__(robot_host, robot_port, first_seq=first_seq)
        self._clock = clock
        self._heartbeat = 0

    def engage(self) -> None:
        """The driver (re-)engaged the deadman: restart the heartbeat counter at 0."""
        with self._lock:
            self._heartbeat = 0

    def send(self, psi_ref: float, xdot_ref: float, ydot_ref: float,
             stop: bool = False) -> Command | None:
        """Send one command; returns it (with its seq and timestamp), ``None`` if sending failed.

        Raises
        ------
        ValueError
            For a non-finite reference or |psi_ref| > 4 pi (the robot would drop it).
        """
        refs = (float(psi_ref), float(xdot_ref), float(ydot_ref))
        for name, v in zip(COMMAND_REF_NAMES, refs):
            if not math.isfinite(v):
                raise ValueError(f"{name} must be finite, got {v}")
        if abs(refs[0]) > ANGLE_LIMIT:
            raise ValueError(f"psi_ref must be within +-{ANGLE_LIMIT:.4f} rad, got {refs[0]}")
        with self._lock:
            cmd = Command(*refs, stop=stop, heartbeat=self._heartbeat, seq=self._take_seq(),
                          timestamp=self._clock())
            self._heartbeat = (self._heartbeat + 1) % SEQ_MOD
            return cmd if self._transmit(_pack_command(cmd, cmd.seq)) else None
