"""The wire protocol between the robot (or its emulator) and the console: packets and codec.

Four packet types travel as single UDP datagrams with fixed, packed, little-endian layouts
(``docs/telemetry.md`` gives every byte offset):

* **telemetry**, robot -> console, 100 Hz: what the robot measures and commands, and the state
  of its controller (which one is in force, the last update's fate);
* **command**, console -> robot, every console period: the references and the heartbeat;
* **update**, console -> robot: one chunk of a controller update (``controllers.onboard``'s
  blob), resent until the telemetry acknowledges it;
* **rollback**, console -> robot: back to the previous controller.

Every datagram is a 44-byte header (magic ``b"RADA"``, version, type, auth, sequence number,
the sender's timestamp, its session id, its challenge and the echo of the peer's), a fixed
payload, and a trailer: a CRC32 (``zlib.crc32``, ``auth`` = 0, no key) or the first 16 bytes of
an HMAC-SHA256 of everything before it (``auth`` = 1, a shared key). :func:`decode_frame` trusts
nothing: every failure is a :class:`DecodeError` with a short machine-readable ``reason``. The
session binding and the packets' bounded age are ``app.link.auth``'s
:class:`~app.link.auth.Endpoint`. The robot's heartbeat rule is :func:`commanded_refs`. Link
statistics are ``app.link.stats``, sockets ``app.link.sockets``, the update's chunks
``app.link.update``. Field names are the model's, from :mod:`rada_model.names`; the controller
byte is ``controllers.registry``'s code.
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
PROTOCOL_VERSION = 3
"""The only version this module speaks; anything else (versions 1 and 2 included) is dropped
with reason ``"version"``."""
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
YAW_REF_LIMIT = math.pi
"""Both ends clamp the yaw reference to [-YAW_REF_LIMIT, YAW_REF_LIMIT] [rad]: the console
before it sends, the robot when it applies one (and sets :attr:`Flag.REFS_CLAMPED`)."""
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
CHALLENGE_PERIOD_S = 0.1
"""Each end draws a new challenge this often, on its own clock [s]."""
AGE_BOUND_S = 0.3
"""A keyed end accepts a packet only if it echoes one of its challenges drawn at most this long
ago [s]; an older one is dropped as ``"stale"``."""
CHALLENGE_MEMORY = 128
"""Challenges an end remembers (with their draw times): 12.8 s of them at the 0.1 s period. An
echo of a remembered challenge too old is ``"stale"``, of one never drawn or forgotten
``"stale_session"``."""
HOLD_S = AGE_BOUND_S + 5 / TELEMETRY_RATE_HZ
"""With a key, an accepted command holds the robot's references at most this long after the
robot drew the challenge it echoes [s] (and at most :data:`HEARTBEAT_TIMEOUT_S` after its
arrival): the references are zero at most HOLD_S + one period after the console sealed its last
command, however long the network held it back. It is the age bound and five control periods:
a command accepted at the edge of :data:`AGE_BOUND_S` still holds the references for five
periods (none the age bound lets in is dead on arrival)."""

DECODE_REASONS = ("truncated", "oversized", "magic", "version", "type", "unexpected_type", "auth",
                  "unauthenticated", "unexpected_tag", "bad_tag", "crc", "nonfinite", "range")
"""Every :attr:`DecodeError.reason`, in the order :func:`decode_frame` checks them
(``"truncated"`` is also the first check, against the header's size)."""
DROP_REASONS = DECODE_REASONS + ("stale_session", "duplicate", "out_of_order", "internal",
                                  "stale")
"""Every key of :attr:`LinkStats.dropped`: the decode reasons, the session binding's verdicts
(``"stale_session"``, ``"stale"``: :class:`app.link.auth.Endpoint`), the sequencer's verdicts,
and ``"internal"`` (a decoder bug, which must never happen; counted rather than allowed to kill
the receiver). The C library (``static/c/rada_link.h``) numbers them -1, -2, ... in this order
(``"stale"``, added in version 3, is -18); this is not the order of the checks
(``docs/telemetry.md``): read them by name."""

DROP_HINTS = {
    "bad_tag": "the other end uses another key",
    "unauthenticated": "the other end has no key file",
    "unexpected_tag": "the other end has a key file and this end none",
    "version": "the other end speaks another protocol version",
    "stale_session": "the session handshake has not completed (it needs packets both ways)",
    "unexpected_type": "packets of the other direction arrive on this port",
    "stale": f"packets arrive later than {AGE_BOUND_S:g} s after the challenge they echo was "
             "drawn: held back on the way, or one end stalls",
}
"""What a drop reason usually means, for messages to the operator."""

COMMAND_REF_NAMES = (REF_NAMES[Output.PSI], REF_NAMES[Output.XDOT], REF_NAMES[Output.YDOT])
"""The references a command carries; they are also the :class:`CommandPacket` attribute names."""
_WIRE_CONTROLLERS = tuple(c for c in registry.CONTROLLERS if "onboard" in c.roles)
"""The controllers the robot can report running (its onboard ones: the open-loop cart, a
scenario's alone, never flies on it)."""
_CONTROLLER_CODES = "0 none, " + ", ".join(f"{c.code} {c.name}" for c in _WIRE_CONTROLLERS)


class PacketType(IntEnum):
    """The header's packet type code."""

    TELEMETRY = 1
    COMMAND = 2
    UPDATE = 3
    ROLLBACK = 4


ROBOT_TYPES = (PacketType.TELEMETRY,)
"""What the robot sends (the console accepts)."""
CONSOLE_TYPES = (PacketType.COMMAND, PacketType.UPDATE, PacketType.ROLLBACK)
"""What the console sends (the robot accepts), in one sequence space: one sender stream."""


class UpdateState(IntEnum):
    """The telemetry's ``update_state``: the fate of the last update (or rollback) the robot was
    told of."""

    NONE = 0
    """No update since the robot started."""
    RECEIVING = 1
    """Chunks are arriving (``update_chunks`` says which)."""
    REFUSED = 2
    """Refused (``update_reason`` says why); the running controller is untouched."""
    IN_FORCE = 3
    """Checked and swapped in at a period boundary: ``controller_id`` is its id."""
    ROLLED_BACK = 4
    """The robot returned to the previous controller (``update_reason``: requested or
    watchdog)."""


UPDATE_REASONS = {0: "none", 1: "format", 2: "size", 3: "period", 4: "nonfinite", 5: "bounds",
                  6: "form", 7: "unstable", 8: "id", 9: "fallen", 10: "incomplete",
                  16: "requested", 17: "watchdog", 18: "no_previous", 19: "not_in_force"}
"""The telemetry's ``update_reason`` codes by name (``docs/telemetry.md`` says what each
means): 1..9 the robot's checks of a complete update (``controllers.onboard.CHECK_REASONS``, in
the order they are made, then ``fallen``), 10 a transfer abandoned, 16..19 rollbacks."""
UPDATE_REASON_CODES = {v: k for k, v in UPDATE_REASONS.items()}
UPDATE_CHUNK_SIZE = 1024
"""The payload bytes of every update chunk (the last one zero-padded)."""
UPDATE_MAX_CHUNKS = 16
"""Chunks of one update at most (the telemetry's ``update_chunks`` is a 16-bit bitmap)."""
UPDATE_MAX_BYTES = UPDATE_CHUNK_SIZE * UPDATE_MAX_CHUNKS
"""The largest controller blob [bytes]."""


class Auth(IntEnum):
    """The header's trailer kind."""

    CRC = 0
    """A uint32 ``zlib.crc32`` of all bytes before it: no key, corruption only."""
    TAG = 1
    """The first :data:`TAG_SIZE` bytes of HMAC-SHA256(key, all bytes before it)."""


class Flag(IntFlag):
    """The telemetry's status bitfield (uint16). Bits 6..15 are reserved: senders write 0,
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
    COMMANDED = 1 << 5
    """The robot has accepted a command since it started: ``last_command_seq`` is meaningful
    (without this bit it is 0 and means nothing; a command's seq may be 0)."""


# ---------------------------------------------------------------------------- layouts
_TYPE_NAMES = {"4s": "char[4]", "B": "uint8", "H": "uint16", "I": "uint32", "Q": "uint64",
               "f": "float32", "d": "float64", f"{TAG_SIZE}s": f"uint8[{TAG_SIZE}]",
               f"{UPDATE_CHUNK_SIZE}s": f"uint8[{UPDATE_CHUNK_SIZE}]"}

# (name, struct code, unit, meaning) per field, in wire order.
HEADER_FIELDS: tuple[tuple[str, str, str, str], ...] = (
    ("magic", "4s", "-", 'b"RADA"'),
    ("version", "H", "-", f"protocol version, {PROTOCOL_VERSION}"),
    ("type", "B", "-", "packet type: 1 telemetry, 2 command, 3 update, 4 rollback"),
    ("auth", "B", "-", "trailer: 0 CRC32 (no key), 1 HMAC-SHA256 tag"),
    ("seq", "I", "-", "sequence number, per sender (all its types), +1 per datagram, wraps "
                      "at 2**32"),
    ("timestamp", "d", "s", "sender's clock at sending (robot clock / console clock)"),
    ("session", "Q", "-", "sender's session id: random, nonzero, fixed for the process"),
    ("challenge", "Q", "-", "sender's current challenge: random, nonzero; the peer echoes it"),
    ("echo", "Q", "-", "the peer's challenge the sender last learned (0 before any)"),
)
_OUTPUT_UNITS = {"phi": "rad", "theta": "rad", "psi": "rad", "xdot": "m/s", "ydot": "m/s"}
TELEMETRY_FIELDS: tuple[tuple[str, str, str, str], ...] = HEADER_FIELDS + (
    tuple((n, "d", _OUTPUT_UNITS[n], "measured output, eq. 6.10") for n in OUTPUT_NAMES)
    + tuple((n, "d", "m", "measured position, earth frame") for n in POSITION_NAMES)
    + tuple((n, "d", "PWM", "controller command U, eq. 6.2") for n in INPUT_NAMES)
    + tuple((n, "f", "PWM", "motor command after mixing, eq. 3.37") for n in MOTOR_NAMES)
    + tuple((r, "d", _OUTPUT_UNITS[o], "reference in force")
            for r, o in zip(REF_NAMES, OUTPUT_NAMES, strict=False))
    + tuple((n, "f", "V", "battery voltage") for n in BATTERY_NAMES)
    + (("controller", "B", "-", f"controller in use: {_CONTROLLER_CODES}"),
       ("flags", "H", "-", "status bits: 0 armed, 1 fallen, 2 heartbeat lost, "
                           "3 refs clamped, 4 simulated, 5 commanded"),
       ("last_command_seq", "I", "-", "seq of the last command accepted (with flag commanded)"),
       ("controller_id", "Q", "-", "id of the controller in force (0: the robot's built-in one)"),
       ("swap_time", "d", "s", "robot clock of the first period the controller in force ran"),
       ("update_id", "Q", "-", "id of the last update or rollback request (0: none)"),
       ("update_transfer", "I", "-", "its transfer number (0: none)"),
       ("update_state", "B", "-", "0 none, 1 receiving, 2 refused, 3 in force, 4 rolled back"),
       ("update_reason", "B", "-", "why refused or rolled back (table below; 0 none)"),
       ("update_chunks", "H", "-", "bitmap of the chunks received (bit i: chunk i)"))
)
COMMAND_FIELDS: tuple[tuple[str, str, str, str], ...] = HEADER_FIELDS + (
    (COMMAND_REF_NAMES[0], "d", "rad", "yaw reference"),
    (COMMAND_REF_NAMES[1], "d", "m/s", "earth-frame x velocity reference"),
    (COMMAND_REF_NAMES[2], "d", "m/s", "earth-frame y velocity reference"),
    ("stop", "B", "-", "1: bring all references to zero and hold; 0: follow the references"),
    ("heartbeat", "I", "-", "commands sent since the driver last engaged the deadman"),
)
UPDATE_FIELDS: tuple[tuple[str, str, str, str], ...] = HEADER_FIELDS + (
    ("update_id", "Q", "-", "the update's id: the first 8 bytes of SHA-256 of the blob"),
    ("transfer", "I", "-", "the console's transfer number (nonzero; new for every send)"),
    ("index", "H", "-", "this chunk's index, 0 .. count - 1"),
    ("count", "H", "-", f"the update's chunks, 1 .. {UPDATE_MAX_CHUNKS}"),
    ("total", "I", "-", "the blob's length [bytes]: count = ceil(total / "
                         f"{UPDATE_CHUNK_SIZE})"),
    ("data", f"{UPDATE_CHUNK_SIZE}s", "-", f"blob bytes index * {UPDATE_CHUNK_SIZE} on, "
                                          "zero-padded after the blob's end"),
)
ROLLBACK_FIELDS: tuple[tuple[str, str, str, str], ...] = HEADER_FIELDS + (
    ("from_id", "Q", "-", "the controller in force to leave (a resent request after the "
                          "rollback is ignored)"),
    ("transfer", "I", "-", "the console's transfer number of this request (nonzero)"),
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
_UPDATE = _struct(UPDATE_FIELDS)
_ROLLBACK = _struct(ROLLBACK_FIELDS)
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
_BODY = {PacketType.TELEMETRY: _TELEMETRY, PacketType.COMMAND: _COMMAND,
         PacketType.UPDATE: _UPDATE, PacketType.ROLLBACK: _ROLLBACK}
_FIELDS = {PacketType.TELEMETRY: TELEMETRY_FIELDS, PacketType.COMMAND: COMMAND_FIELDS,
           PacketType.UPDATE: UPDATE_FIELDS, PacketType.ROLLBACK: ROLLBACK_FIELDS}
_TRAILER_SIZE = {Auth.CRC: _CRC.size, Auth.TAG: TAG_SIZE}
_SIZE = {(t, a): _BODY[t].size + _TRAILER_SIZE[a] for t in PacketType for a in Auth}
MAX_PACKET_SIZE = max(_SIZE.values())
"""The largest datagram (an update chunk with a tag)."""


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
_U_PAYLOAD = _span(UPDATE_FIELDS, "update_id", 1).start
_R_PAYLOAD = _span(ROLLBACK_FIELDS, "from_id", 1).start
_CONTROLLER_NAME = {c.code: c.name for c in _WIRE_CONTROLLERS} | {0: registry.NO_CONTROLLER}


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
    """Sequence number of the last command the robot accepted (meaningful with
    :attr:`Flag.COMMANDED`)."""
    seq: int = 0
    """Header sequence number (a :class:`TelemetrySender` sets its own)."""
    timestamp: float = 0.0
    """The robot's clock at sending [s]."""
    version: int = PROTOCOL_VERSION
    controller_id: int = 0
    """The id of the controller in force (``controllers.onboard.update_id`` of its blob; 0: the
    robot's built-in controller, which ``controller`` names)."""
    swap_time: float = 0.0
    """The robot's clock at the first period the controller in force ran [s] (the robot's first
    period for the built-in one)."""
    update_id: int = 0
    """The last update's (or rollback request's) id; 0: none yet."""
    update_transfer: int = 0
    """Its transfer number (the console's); 0: none."""
    update_state: UpdateState = UpdateState.NONE
    """Its fate, :class:`UpdateState`."""
    update_reason: str = "none"
    """Why it was refused or rolled back: a name of :data:`UPDATE_REASONS`."""
    update_chunks: int = 0
    """Bitmap of its chunks the robot holds (bit i: chunk i)."""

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
        if c not in _CONTROLLER_NAME.values():
            raise ValueError(f"controller {c} is not one the robot runs")
        put(self, "controller", c)
        put(self, "flags", Flag(check_uint(self.flags, 16, "flags")))
        put(self, "last_command_seq", check_uint(self.last_command_seq, 32, "last_command_seq"))
        put(self, "seq", check_uint(self.seq, 32, "seq"))
        put(self, "timestamp", float(self.timestamp))
        put(self, "version", check_uint(self.version, 16, "version"))
        put(self, "controller_id", check_uint(self.controller_id, 64, "controller_id"))
        put(self, "swap_time", float(self.swap_time))
        put(self, "update_id", check_uint(self.update_id, 64, "update_id"))
        put(self, "update_transfer", check_uint(self.update_transfer, 32, "update_transfer"))
        put(self, "update_state", UpdateState(self.update_state))
        r = self.update_reason
        if isinstance(r, str):
            if r not in UPDATE_REASON_CODES:
                raise ValueError(f"unknown update reason {r!r}")
        else:
            r = UPDATE_REASONS[int(r)]
        put(self, "update_reason", r)
        put(self, "update_chunks", check_uint(self.update_chunks, 16, "update_chunks"))

    _SCALARS = ("controller", "flags", "last_command_seq", "seq", "timestamp", "version",
                "controller_id", "swap_time", "update_id", "update_transfer", "update_state",
                "update_reason", "update_chunks")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Telemetry):
            return NotImplemented
        return all(np.array_equal(getattr(self, n), getattr(other, n))
                   for n in ("y", "positions", "U", "motors", "refs", "batteries")) and all(
            getattr(self, n) == getattr(other, n) for n in self._SCALARS)

    __hash__ = None  # type: ignore[assignment]

    def as_dict(self) -> dict[str, float]:
        """Every numeric channel by the model's name: phi..ydot, x, y, u_phi..u_y, u1..uw4,
        phi_ref..ydot_ref, V_quad, V_bat."""
        out: dict[str, float] = {}
        for names, vec in ((OUTPUT_NAMES, self.y), (POSITION_NAMES, self.positions),
                           (INPUT_NAMES, self.U), (MOTOR_NAMES, self.motors),
                           (REF_NAMES, self.refs), (BATTERY_NAMES, self.batteries)):
            out.update(zip(names, vec.tolist(), strict=False))
        return out

    def to_sample(self) -> Sample:
        """This packet as a :class:`controllers.sample.Sample` (``t`` is the robot clock)."""
        return Sample(t=self.timestamp, y=self.y, positions=self.positions, U=self.U,
                      motors=self.motors, batteries=self.batteries,
                      status="fallen" if Flag.FALLEN in self.flags else "ok")

    @classmethod
    def from_sample(cls, sample: Sample, refs, controller: int | str = registry.NO_CONTROLLER,
                    flags: Flag | int = Flag(0), last_command_seq: int = 0,
                    **update) -> Telemetry:
        """A packet from a :class:`controllers.sample.Sample` (an emulator's view of itself).

        ``batteries`` of ``None`` become 0 V; ``sample.t`` becomes the timestamp; a status other
        than 'ok' sets :attr:`Flag.FALLEN`; ``update`` are the controller fields
        (``controller_id``, ``swap_time``, ``update_*``).
        """
        bat = sample.batteries if sample.batteries is not None else np.zeros(len(BATTERY_NAMES))
        f = Flag(int(flags)) | (Flag.FALLEN if sample.status != "ok" else Flag(0))
        return cls(y=sample.y, positions=sample.positions, U=sample.U, motors=sample.motors,
                   refs=refs, batteries=bat, controller=controller, flags=f,
                   last_command_seq=last_command_seq, timestamp=sample.t, **update)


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


@dataclass(frozen=True)
class UpdateChunk:
    """One chunk of a controller update, console -> robot (``app.link.update`` splits a blob).

    ``data`` holds the chunk's bytes of the blob, at most :data:`UPDATE_CHUNK_SIZE` (the encoder
    pads it with zeros; the decoder gives the padded bytes back, trimmed at ``total``).
    """

    update_id: int
    """The first 8 bytes of SHA-256 of the whole blob, as a big-endian uint64."""
    transfer: int
    """The console's transfer number (nonzero; a new one for every send, resends keep it)."""
    index: int
    count: int
    total: int
    """The blob's length [bytes]."""
    data: bytes
    seq: int = 0
    timestamp: float = 0.0
    """The console's clock at sending [s]."""
    version: int = PROTOCOL_VERSION

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "update_id", check_uint(self.update_id, 64, "update_id"))
        put(self, "transfer", check_uint(self.transfer, 32, "transfer"))
        put(self, "index", check_uint(self.index, 16, "index"))
        put(self, "count", check_uint(self.count, 16, "count"))
        put(self, "total", check_uint(self.total, 32, "total"))
        data = bytes(self.data)
        if len(data) > UPDATE_CHUNK_SIZE:
            raise ValueError(f"a chunk holds at most {UPDATE_CHUNK_SIZE} bytes, got {len(data)}")
        put(self, "data", data)
        put(self, "seq", check_uint(self.seq, 32, "seq"))
        put(self, "timestamp", float(self.timestamp))
        put(self, "version", check_uint(self.version, 16, "version"))


@dataclass(frozen=True)
class RollbackRequest:
    """Back to the previous controller, console -> robot: acted on only while ``from_id`` is
    the controller in force, so a resent request never rolls back twice."""

    from_id: int
    transfer: int
    seq: int = 0
    timestamp: float = 0.0
    version: int = PROTOCOL_VERSION

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "from_id", check_uint(self.from_id, 64, "from_id"))
        put(self, "transfer", check_uint(self.transfer, 32, "transfer"))
        put(self, "seq", check_uint(self.seq, 32, "seq"))
        put(self, "timestamp", float(self.timestamp))
        put(self, "version", check_uint(self.version, 16, "version"))


Packet = Telemetry | CommandPacket | UpdateChunk | RollbackRequest
"""Any packet of the protocol."""
PACKET_TYPE = {Telemetry: PacketType.TELEMETRY, CommandPacket: PacketType.COMMAND,
               UpdateChunk: PacketType.UPDATE, RollbackRequest: PacketType.ROLLBACK}
"""The type code of each packet class."""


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
    packet: Packet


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
            int(t.flags), t.last_command_seq, t.controller_id, t.swap_time, t.update_id,
            t.update_transfer, int(t.update_state), UPDATE_REASON_CODES[t.update_reason],
            t.update_chunks)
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


def encode_update(c: UpdateChunk, seq: int | None = None, *, session: int = 0,
                  challenge: int = 0, echo: int = 0, key: bytes | None = None) -> bytes:
    """The datagram of an update chunk (its data zero-padded to :data:`UPDATE_CHUNK_SIZE`), as
    :func:`encode_telemetry`."""
    key = check_key(key)
    try:
        body = _UPDATE.pack(
            *_head(PacketType.UPDATE, c.version, c.seq if seq is None else seq, c.timestamp,
                   session, challenge, echo, key),
            c.update_id, c.transfer, c.index, c.count, c.total, c.data)
    except (struct.error, OverflowError) as e:
        raise ValueError(f"cannot encode update: {e}") from None
    return _seal(body, key)


def encode_rollback(r: RollbackRequest, seq: int | None = None, *, session: int = 0,
                    challenge: int = 0, echo: int = 0, key: bytes | None = None) -> bytes:
    """The datagram of a rollback request, as :func:`encode_telemetry`."""
    key = check_key(key)
    try:
        body = _ROLLBACK.pack(
            *_head(PacketType.ROLLBACK, r.version, r.seq if seq is None else seq, r.timestamp,
                   session, challenge, echo, key),
            r.from_id, r.transfer)
    except (struct.error, OverflowError) as e:
        raise ValueError(f"cannot encode rollback: {e}") from None
    return _seal(body, key)


_ENCODERS = {Telemetry: encode_telemetry, CommandPacket: encode_command,
             UpdateChunk: encode_update, RollbackRequest: encode_rollback}


def encode_packet(packet: Packet, seq: int | None = None, **binding) -> bytes:
    """The datagram of any packet (the encoder of its type); ``binding``: ``session``,
    ``challenge``, ``echo``, ``key``.

    Raises
    ------
    ValueError
        For something that is not a packet, or a value a field cannot hold.
    """
    enc = _ENCODERS.get(type(packet))
    if enc is None:
        raise ValueError(f"cannot encode a {type(packet).__name__}: expected a packet")
    return enc(packet, seq, **binding)


def decode_frame(datagram: bytes | bytearray | memoryview, key: bytes | None = None,
                 expects: PacketType | tuple[PacketType, ...] | None = None) -> Frame:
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
        The packet type wanted (or a tuple of them: one direction's, :data:`ROBOT_TYPES`,
        :data:`CONSOLE_TYPES`), or ``None`` for any.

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
    if expects is not None and ptype not in (expects if isinstance(expects, tuple)
                                             else (expects,)):
        wanted = " or ".join(PacketType(t).name.lower()
                             for t in (expects if isinstance(expects, tuple) else (expects,)))
        raise DecodeError("unexpected_type", f"a {PacketType(ptype).name.lower()} packet, "
                                             f"expected {wanted}")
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
    return Frame(header, _DECODERS[ptype](vals))


def decode(datagram: bytes | bytearray | memoryview, key: bytes | None = None) -> Packet:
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
    (code, flags, last_cmd, controller_id, swap_time, update_id, transfer, state, reason,
     chunks) = vals[_T_CONTROLLER:]
    if not math.isfinite(swap_time):
        raise DecodeError("nonfinite", f"swap_time is {swap_time}")
    if code not in _CONTROLLER_NAME:
        raise DecodeError("range", f"unknown controller code {code}")
    if state > max(UpdateState):
        raise DecodeError("range", f"unknown update state {state}")
    if reason not in UPDATE_REASONS:
        raise DecodeError("range", f"unknown update reason {reason}")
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
    put(t, "controller_id", controller_id)
    put(t, "swap_time", swap_time)
    put(t, "update_id", update_id)
    put(t, "update_transfer", transfer)
    put(t, "update_state", UpdateState(state))
    put(t, "update_reason", UPDATE_REASONS[reason])
    put(t, "update_chunks", chunks)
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


def _update_from(vals: tuple) -> UpdateChunk:
    update_id, transfer, index, count, total, data = vals[_U_PAYLOAD:]
    if update_id == 0:
        raise DecodeError("range", "update id 0 (the built-in controller's) cannot be sent")
    if transfer == 0:
        raise DecodeError("range", "transfer number 0")
    if not 1 <= count <= UPDATE_MAX_CHUNKS or index >= count:
        raise DecodeError("range", f"chunk {index} of {count} (1 .. {UPDATE_MAX_CHUNKS} "
                                   f"chunks)")
    if not (1 <= total <= UPDATE_MAX_BYTES
            and count == (total + UPDATE_CHUNK_SIZE - 1) // UPDATE_CHUNK_SIZE):
        raise DecodeError("range", f"{total} bytes do not make {count} chunks of "
                                   f"{UPDATE_CHUNK_SIZE}")
    used = min(UPDATE_CHUNK_SIZE, total - index * UPDATE_CHUNK_SIZE)
    if any(data[used:]):
        raise DecodeError("range", "nonzero padding after the blob's end")
    return UpdateChunk(update_id, transfer, index, count, total, data[:used], seq=vals[_H_SEQ],
                       timestamp=vals[_H_TS], version=vals[_H_VERSION])


def _rollback_from(vals: tuple) -> RollbackRequest:
    from_id, transfer = vals[_R_PAYLOAD:]
    if transfer == 0:
        raise DecodeError("range", "transfer number 0")
    return RollbackRequest(from_id, transfer, seq=vals[_H_SEQ], timestamp=vals[_H_TS],
                           version=vals[_H_VERSION])


_DECODERS = {PacketType.TELEMETRY: _telemetry_from, PacketType.COMMAND: _command_from,
             PacketType.UPDATE: _update_from, PacketType.ROLLBACK: _rollback_from}


# ---------------------------------------------------------------------------- heartbeat rule
def commanded_refs(command: CommandPacket | None, received_at: float | None, now: float,
                   timeout: float = HEARTBEAT_TIMEOUT_S, drawn_at: float | None = None,
                   hold: float = HOLD_S) -> tuple[np.ndarray, bool]:
    """The robot's heartbeat rule: the references to apply, and whether the heartbeat is lost.

    Parameters
    ----------
    command, received_at
        The last accepted command and its local arrival time (``None`` before any).
    now
        Local time, same clock as ``received_at``.
    timeout
        Heartbeat timeout after the arrival [s].
    drawn_at
        With a key: when this end drew the challenge the command echoes (its
        :attr:`app.link.auth.Reception.echo_drawn_at`, same clock); the command then holds at
        most ``hold`` after it. ``None`` (unkeyed): only the arrival counts.
    hold
        See ``drawn_at`` [s].

    Returns
    -------
    refs : ndarray
        (psi_ref, xdot_ref, ydot_ref): the command's, or zeros if ``stop`` or the heartbeat is
        lost.
    lost : bool
        No command, it arrived more than ``timeout`` ago, or (keyed) its echoed challenge was
        drawn more than ``hold`` ago.
    """
    refs = np.zeros(len(COMMAND_REF_NAMES))
    if (command is None or received_at is None or now - received_at > timeout
            or (drawn_at is not None and now - drawn_at > hold)):
        return refs, True
    if not command.stop:
        refs[:] = command.psi_ref, command.xdot_ref, command.ydot_ref
    return refs, False
