r"""A controller in the form the robot runs, as bytes: the content of a controller update.

The console sends a design to the robot (``app.link.update`` splits it into chunks) and the
robot checks it before it swaps it in. This module is both ends' view of the bytes, pure:
:func:`encode_blob` writes a runtime controller (the LQG of eq. 6.21, either design, as
``rada design --format cpp`` exports it; or the PID set's gains), :func:`decode_blob` reads
one back, checking everything the robot must before it flies it (:data:`CHECK_REASONS`, in
order), :func:`update_id` names it by its content, and :func:`runtime_controller` builds the
runtime controller that runs exactly those numbers (``step``, ``initial_state``,
``state_space``, ``bumpless_state``, ``mixer``), the same for the robot emulator and the
console's shadow simulation. ``static/c/rada_link.c`` implements the same checks and the same
controllers for the robot in C.

The layout (little-endian, packed; ``docs/telemetry.md`` has the tables): a 40-byte header
(magic ``b"RCTL"``, format 1, kind, mixing, the controller's registry code, the PID set's
discretisation and anti-windup, the sizes, ``Ts``, the mixer's ``u_nom`` and sign offset), then
for a state-space controller one role byte per state (the model state it estimates, the output
it integrates, or the input whose past command it holds: :func:`delay_lines`), zero-padded to 8
bytes, and ``A``, ``B``, ``C``, ``D`` as row-major float64 (``x+ = A x + B [Y_ref; Y]``,
``U = C x + D [Y_ref; Y]``); for the PID set its 20 gains and 5 anti-windup limits.
"""

from __future__ import annotations

import hashlib
import math
import struct
from dataclasses import dataclass

import numpy as np

from controllers import registry
from controllers.mixing import Mixer, Mixing
from controllers.pid import ANTI_WINDUP, DISCRETIZATIONS, LOOPS, LoopGains, PIDGains, PIDSet
from rada_model.names import LIN_STATE_NAMES

N_LIN_STATE = len(LIN_STATE_NAMES)

MAGIC = b"RCTL"
FORMAT = 1
KIND_STATE_SPACE, KIND_PID = 1, 2
KINDS = {KIND_STATE_SPACE: "state-space", KIND_PID: "pid"}
CODES = {c.code: c.name for c in registry.CONTROLLERS if "onboard" in c.roles}
"""The controller codes a blob may carry (``controllers.registry``'s of the ``onboard`` role,
1-3 and 5: what the robot's C library accepts; the telemetry reports it) and the kind each
must be: ``pid`` the PID set, the LQGs state-space."""
DISCRETIZATION_CODES = tuple(DISCRETIZATIONS)  # forward-euler, backward-euler, tustin
ANTI_WINDUP_CODES = ANTI_WINDUP  # none, clamp
N_INPUTS, N_OUTPUTS = 10, 5
"""The robot's controller interface: [Y_ref (5); Y (5)] -> U (5)."""
MAX_STATES = 32
"""The most controller states the robot takes (its static buffers, ``RADA_MAX_STATES``)."""
MAX_ONBOARD_PREVIEW = (MAX_STATES - 13) // 2
"""The longest ``lqg-preview`` the robot holds [periods]: 13 + 2 N states (its LQGs' 13 and the
two wheel commands' delay lines) within :data:`MAX_STATES`."""
PID_STATES = 2 * len(LOOPS)
TS = 0.01
"""The robot's control period [s]: a blob's ``Ts`` must be this one."""
TS_TOLERANCE = 1e-12
ROLE_INTEGRATOR = 16
"""A state's role byte: 0..7 estimates that model state (eq. 6.1's order, ``LinState``),
16 + j integrates output j's tracking error (eq. 6.21), 32 + j (:data:`ROLE_HELD`) holds a past
command of input j of U, 255 anything else."""
ROLE_HELD = 32
"""32 + j: the state holds a past command of input j of U, a state of a delay line
(``lqg-preview``'s wheel commands; :func:`delay_lines` says what one must be)."""
ROLE_OTHER = 255
INTEGRATOR_TOLERANCE = 1e-9
"""How far an integrator's rows of A and B may be from eq. 6.21's exact ones."""
SINGULAR_PIVOT = 1e-9
"""A pivot of C on the integrators below this fraction of its largest entry is singular."""
STABILITY_SQUARINGS = 10
"""The stability test squares the non-integrator block of A this many times (A^1024)."""
BOUNDS = {"A": 1e4, "B": 1e4, "C": 1e9, "D": 1e9, "u_nom": (0.0, 30000.0),
          "sign_offset": (0.0, 65535.0), "gain": (0.0, 1e7), "N": (0.0, 1e4),
          "limit": (0.0, 65535.0)}
"""The bounds an entry must keep (``docs/telemetry.md`` says why each): |A|, |B| entries (per
unit of state and of input; a held state's rows, which compute a command, C's bound), |C|, |D|
entries (PWM per unit), u_nom and the sign offset [PWM],
the PID gains P, I, D, the filter coefficient N [1/s], the anti-windup limits (> 0) [PWM]."""
CHECK_REASONS = ("id", "format", "size", "period", "nonfinite", "bounds", "form", "unstable")
"""Why a blob is refused, in the order the checks are made (the telemetry's ``update_reason``
names, ``app.link.protocol.UPDATE_REASONS``; ``format`` is checked again on the length once
the sizes are known)."""

_HEADER = struct.Struct("<4sBBBBBBHHHddd")
HEADER_SIZE = _HEADER.size  # 40


class BlobError(ValueError):
    """A blob the robot refuses: ``reason`` (one of :data:`CHECK_REASONS`) and a detail."""

    def __init__(self, reason: str, detail: str) -> None:
        if reason not in CHECK_REASONS:
            raise ValueError(f"unknown blob reason {reason!r}")
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def update_id(blob: bytes) -> int:
    """The update id of a blob: the first 8 bytes of its SHA-256 as a big-endian uint64 (so its
    16 hex digits are the digest's first 16)."""
    return int.from_bytes(hashlib.sha256(bytes(blob)).digest()[:8], "big")


def id_hex(uid: int) -> str:
    """An update id as the 16 hex digits it is shown with."""
    return f"{int(uid):016x}"


# ---------------------------------------------------------------------------- decoded form
@dataclass(frozen=True, eq=False)
class ControllerBlob:
    """A decoded, checked blob (:func:`decode_blob`)."""

    kind: int
    code: int
    mixing: Mixing
    Ts: float
    u_nom: float
    sign_offset: float
    n_states: int
    roles: tuple[int, ...] = ()
    A: np.ndarray | None = None
    B: np.ndarray | None = None
    C: np.ndarray | None = None
    D: np.ndarray | None = None
    gains: np.ndarray | None = None
    """(5, 4): P, I, D, N per loop (``LOOPS`` order)."""
    limits: np.ndarray | None = None
    discretization: str = DISCRETIZATION_CODES[0]
    anti_windup: str = ANTI_WINDUP_CODES[0]

    @property
    def name(self) -> str:
        """The registry name of the controller family (``pid``, ``lqg``, ``lqg-split``)."""
        return CODES[self.code]

    @property
    def mixer(self) -> Mixer:
        return Mixer(self.u_nom, self.sign_offset, self.mixing)


# ---------------------------------------------------------------------------- encoding
def roles_of(controller) -> tuple[int, ...]:
    """The role byte of each state of a linear runtime controller (:data:`ROLE_INTEGRATOR`,
    :data:`ROLE_HELD`): from its ``estimate_index``, ``integrator_index``, ``held_index``."""
    n = controller.n_states
    roles = [ROLE_OTHER] * n
    for zi, xi in getattr(controller, "estimate_index", ()):
        roles[zi] = int(xi)
    for zi, yi in getattr(controller, "integrator_index", ()):
        roles[zi] = ROLE_INTEGRATOR + int(yi)
    for zi, j in getattr(controller, "held_index", ()):
        roles[zi] = ROLE_HELD + int(j)
    return tuple(roles)


def _f64(a) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def encode_blob(controller) -> bytes:
    """The blob of a runtime controller: a PID set (``controllers.pid.PIDSet``) or a linear
    controller with integral tracking (the LQGs of ``controllers.registry.build``, or one of
    :func:`runtime_controller`).

    Raises
    ------
    ValueError
        For a controller the robot cannot run from a blob: a feedforward (the open-loop cart),
        another registry name, a period other than :data:`TS`, too many states.
    """
    if getattr(controller, "feedforward", None) is not None:
        raise ValueError(f"{controller.name} has a feedforward on U: not an onboard controller")
    name = getattr(controller, "name", "")
    code = {v: k for k, v in CODES.items()}.get(name)
    if code is None:
        raise ValueError(f"cannot send controller {name!r}: the robot takes "
                         f"{', '.join(CODES.values())}")
    mixer = controller.mixer
    Ts = float(controller.Ts)
    if abs(Ts - TS) > TS_TOLERANCE:
        raise ValueError(f"the controller runs at Ts = {Ts:g} s, the robot at {TS:g} s")
    if isinstance(controller, PIDSet):
        head = _HEADER.pack(MAGIC, FORMAT, KIND_PID, int(mixer.mode), code,
                            DISCRETIZATION_CODES.index(controller.discretization),
                            ANTI_WINDUP_CODES.index(controller.anti_windup), PID_STATES,
                            N_INPUTS, N_OUTPUTS, Ts, mixer.u_nom, mixer.sign_offset)
        gains = np.array([[getattr(getattr(controller.gains, n), k) for k in "PIDN"]
                          for n in LOOPS])
        return head + _f64(gains) + _f64(np.asarray(controller.limits, dtype=float))
    A, B, C, D = (np.asarray(m, dtype=float) for m in controller.state_space())
    n = A.shape[0]
    if getattr(controller, "preview", 0):  # its delay lines: 2 states a period
        check_onboard_preview(controller.preview)
    if not 1 <= n <= MAX_STATES:
        raise ValueError(f"the controller has {n} states; the robot takes 1 .. {MAX_STATES}")
    if B.shape != (n, N_INPUTS) or C.shape != (N_OUTPUTS, n) or D.shape != (N_OUTPUTS,
                                                                          N_INPUTS):
        raise ValueError("the controller is not on the [Y_ref; Y] -> U interface")
    roles = bytes(roles_of(controller))
    head = _HEADER.pack(MAGIC, FORMAT, KIND_STATE_SPACE, int(mixer.mode), code, 0, 0, n,
                        N_INPUTS, N_OUTPUTS, Ts, mixer.u_nom, mixer.sign_offset)
    return head + roles + bytes(-len(roles) % 8) + _f64(A) + _f64(B) + _f64(C) + _f64(D)


def check_onboard_preview(preview: int) -> int:
    """``preview`` if the robot holds ``lqg-preview`` with it (13 + 2 N states: its two LQGs'
    13 and its delay lines, within :data:`MAX_STATES`), else ``ValueError`` in one line naming
    the robot's limit."""
    n = 13 + 2 * int(preview)
    if n > MAX_STATES:
        raise ValueError(f"lqg-preview with a preview of {preview} periods has {n} states; the "
                         f"robot holds at most {MAX_STATES} (RADA_MAX_STATES): --preview "
                         f"0..{MAX_ONBOARD_PREVIEW} on the robot")
    return int(preview)


def blob_for(name: str, params, data: dict | None = None) -> bytes:
    """The blob of registry controller ``name`` designed on ``params`` (LQG weights or PID
    gains ``data``, as ``controllers.registry.build`` takes them)."""
    from controllers import registry
    return encode_blob(registry.build(name, params, data))


def blob_length(kind: int, n_states: int) -> int:
    """The length [bytes] a blob of this kind and size has."""
    if kind == KIND_PID:
        return HEADER_SIZE + 8 * (4 * len(LOOPS) + len(LOOPS))
    roles = n_states + (-n_states % 8)
    return HEADER_SIZE + roles + 8 * (n_states * n_states + n_states * N_INPUTS
                                      + N_OUTPUTS * n_states + N_OUTPUTS * N_INPUTS)


# ---------------------------------------------------------------------------- decoding
def _matrix(data: bytes, off: int, rows: int, cols: int) -> tuple[np.ndarray, int]:
    n = rows * cols
    m = np.frombuffer(data, dtype="<f8", count=n, offset=off).astype(float).reshape(rows, cols)
    return m, off + 8 * n


def _check_bound(name: str, values: np.ndarray, lo: float, hi: float) -> None:
    if values.size and (values.min() < lo or values.max() > hi):
        raise BlobError("bounds", f"{name} outside [{lo:g}, {hi:g}]")


def decode_blob(blob: bytes, expected_id: int | None = None) -> ControllerBlob:
    """Read and check a blob as the robot does, in the order of :data:`CHECK_REASONS`: its id
    (if ``expected_id`` is given), its format, its sizes against the robot's, its period, that
    every entry is finite and within :data:`BOUNDS`, eq. 6.21's form (a state-space
    controller's integrators) and the stability of the controller's own dynamics where they
    must be stable (``docs/telemetry.md``).

    Raises
    ------
    BlobError
        With the first failing check's reason.
    """
    data = bytes(blob)
    if expected_id is not None and update_id(data) != expected_id:
        raise BlobError("id", f"the content's SHA-256 starts {id_hex(update_id(data))}, the "
                              f"update says {id_hex(expected_id)}")
    if len(data) < HEADER_SIZE:
        raise BlobError("format", f"{len(data)} bytes, shorter than the {HEADER_SIZE}-byte "
                                  f"header")
    (magic, fmt, kind, mixing, code, disc, aw, n, n_in, n_out, Ts, u_nom,
     offset) = _HEADER.unpack_from(data)
    if magic != MAGIC or fmt != FORMAT:
        raise BlobError("format", f"magic {magic!r} format {fmt}, expected {MAGIC!r} format "
                                  f"{FORMAT}")
    if kind not in KINDS or mixing not in tuple(Mixing) or code not in CODES:
        raise BlobError("format", f"kind {kind}, mixing {mixing} or controller code {code} "
                                  f"unknown")
    if (CODES[code] == "pid") != (kind == KIND_PID):
        raise BlobError("format", f"controller {CODES[code]} cannot be a {KINDS[kind]} blob")
    if disc >= len(DISCRETIZATION_CODES) or aw >= len(ANTI_WINDUP_CODES) or (
            kind == KIND_STATE_SPACE and (disc or aw)):
        raise BlobError("format", f"discretisation {disc} or anti-windup {aw} unknown")
    if n_in != N_INPUTS or n_out != N_OUTPUTS:
        raise BlobError("size", f"{n_in} inputs and {n_out} outputs; the robot's controller "
                                f"takes {N_INPUTS} and gives {N_OUTPUTS}")
    if kind == KIND_PID and n != PID_STATES:
        raise BlobError("size", f"a PID set has {PID_STATES} states, not {n}")
    if kind == KIND_STATE_SPACE and not 1 <= n <= MAX_STATES:
        raise BlobError("size", f"{n} states; the robot takes 1 .. {MAX_STATES}")
    if len(data) != blob_length(kind, n):
        raise BlobError("format", f"{len(data)} bytes; a {KINDS[kind]} blob of {n} states has "
                                  f"{blob_length(kind, n)}")
    if not math.isfinite(Ts) or abs(Ts - TS) > TS_TOLERANCE:
        raise BlobError("period", f"Ts = {Ts!r} s; the robot runs at {TS:g} s")
    head = dict(kind=kind, code=code, mixing=Mixing(mixing), Ts=Ts, u_nom=u_nom,
                sign_offset=offset, n_states=n)
    if kind == KIND_PID:
        return _decode_pid(data, head, disc, aw)
    return _decode_state_space(data, head, n)


def _scalars_checked(u_nom: float, offset: float, arrays: dict[str, np.ndarray]) -> None:
    """The nonfinite check of every number, then the bounds of the mixer's."""
    for name, a in {"u_nom": np.array([u_nom]), "sign_offset": np.array([offset]),
                    **arrays}.items():
        if not np.all(np.isfinite(a)):
            raise BlobError("nonfinite", f"{name} has a NaN or infinite entry")
    for name in ("u_nom", "sign_offset"):
        lo, hi = BOUNDS[name]
        _check_bound(name, np.array([u_nom if name == "u_nom" else offset]), lo, hi)


def _decode_pid(data: bytes, head: dict, disc: int, aw: int) -> ControllerBlob:
    gains, off = _matrix(data, HEADER_SIZE, len(LOOPS), 4)
    limits, _ = _matrix(data, off, 1, len(LOOPS))
    limits = limits[0]
    _scalars_checked(head["u_nom"], head["sign_offset"], {"gains": gains, "limits": limits})
    _check_bound("a PID gain P, I or D", gains[:, :3], *BOUNDS["gain"])
    _check_bound("a PID filter coefficient N", gains[:, 3], *BOUNDS["N"])
    lo, hi = BOUNDS["limit"]
    if limits.min() <= lo or limits.max() > hi:
        raise BlobError("bounds", f"an anti-windup limit outside ({lo:g}, {hi:g}]")
    c = DISCRETIZATIONS[DISCRETIZATION_CODES[disc]]
    for j, loop in enumerate(LOOPS):
        D, N = gains[j, 2], gains[j, 3]
        if D > 0.0 and not N > 0.0:
            raise BlobError("form", f"the {loop} loop has D > 0 and no derivative filter "
                                    f"(N = 0)")
        Tk = head["Ts"] * N / (1.0 + c * N * head["Ts"])
        if not Tk < 2.0:  # the filter's pole 1 - T k inside the unit circle
            raise BlobError("unstable", f"the {loop} loop's derivative filter has its pole at "
                                        f"{1.0 - Tk:.6g}")
    return ControllerBlob(**head, gains=gains, limits=limits,
                          discretization=DISCRETIZATION_CODES[disc],
                          anti_windup=ANTI_WINDUP_CODES[aw])


def _decode_state_space(data: bytes, head: dict, n: int) -> ControllerBlob:
    roles = tuple(data[HEADER_SIZE:HEADER_SIZE + n])
    off = HEADER_SIZE + n + (-n % 8)
    if any(data[HEADER_SIZE + n:off]):
        raise BlobError("format", "nonzero padding after the roles")
    valid = set(range(N_LIN_STATE)) | set(range(ROLE_INTEGRATOR, ROLE_INTEGRATOR + N_OUTPUTS))
    valid |= set(range(ROLE_HELD, ROLE_HELD + N_OUTPUTS))
    if any(r not in valid and r != ROLE_OTHER for r in roles):
        raise BlobError("format", f"an unknown state role in {list(roles)}")
    A, off = _matrix(data, off, n, n)
    B, off = _matrix(data, off, n, N_INPUTS)
    C, off = _matrix(data, off, N_OUTPUTS, n)
    D, off = _matrix(data, off, N_OUTPUTS, N_INPUTS)
    _scalars_checked(head["u_nom"], head["sign_offset"], {"A": A, "B": B, "C": C, "D": D})
    held = np.array([ROLE_HELD <= r < ROLE_HELD + N_OUTPUTS for r in roles], dtype=bool)
    for name, m in (("A", A), ("B", B)):  # a held state's row computes a command: C's units
        _check_bound(f"an entry of {name}", np.abs(m[~held]), 0.0, BOUNDS[name])
        _check_bound(f"an entry of {name} on a held state", np.abs(m[held]), 0.0, BOUNDS["C"])
    for name, m in (("C", C), ("D", D)):
        _check_bound(f"an entry of {name}", np.abs(m), 0.0, BOUNDS[name])
    integ = [i for i, r in enumerate(roles) if ROLE_INTEGRATOR <= r < ROLE_INTEGRATOR + N_OUTPUTS]
    outputs = sorted(roles[i] - ROLE_INTEGRATOR for i in integ)
    if outputs != list(range(N_OUTPUTS)):
        raise BlobError("form", f"eq. 6.21 integrates each of the {N_OUTPUTS} outputs once; "
                                f"the roles integrate {outputs}")
    Ts, tol = head["Ts"], INTEGRATOR_TOLERANCE
    for i in integ:
        j = roles[i] - ROLE_INTEGRATOR
        a_row = np.zeros(n)
        a_row[i] = 1.0
        b_row = np.zeros(N_INPUTS)
        b_row[j], b_row[N_OUTPUTS + j] = Ts, -Ts
        if np.max(np.abs(A[i] - a_row)) > tol or np.max(np.abs(B[i] - b_row)) > tol * Ts:
            raise BlobError("form", f"state {i} is not eq. 6.21's integrator of output {j}: "
                                    f"x_i+ = x_i + Ts (r - y)")
    lines = delay_lines(roles, A, B, C, D)
    if pivots_singular(solve_matrix(A, C, integ, lines)):
        if lines:
            raise BlobError("form", "the bumpless start's solve on the integrators (C's rows, "
                                    "the delay lines' newest rows of A) is singular")
        raise BlobError("form", "C on the integrators is singular: no state gives a bumpless "
                                "start")
    rest = [i for i in range(n) if i not in integ]
    if rest and not power_norm_below_one(A[np.ix_(rest, rest)]):
        raise BlobError("unstable", f"the controller's own dynamics (A without its "
                                    f"integrators, {len(rest)} states) do not decay: "
                                    f"||A^{2 ** STABILITY_SQUARINGS}|| >= 1")
    return ControllerBlob(**head, roles=roles, A=A, B=B, C=C, D=D)


def _copied(A: np.ndarray, B: np.ndarray, i: int, roles) -> int | None:
    """The state whose value state ``i`` takes each period (its row of A a unit row on another
    state of its own role, its row of B zero, within :data:`INTEGRATOR_TOLERANCE`), or None."""
    tol = INTEGRATOR_TOLERANCE
    hit = np.flatnonzero(np.abs(A[i] - 1.0) <= tol)
    if not hit.size:
        return None
    k = int(hit[0])
    others = np.abs(np.delete(A[i], k))
    if k == i or roles[k] != roles[i] or (others.size and others.max() > tol) or np.max(
            np.abs(B[i])) > tol:
        return None
    return k


def delay_lines(roles, A: np.ndarray, B: np.ndarray, C: np.ndarray,
                D: np.ndarray) -> dict[int, tuple[int, ...]]:
    """The delay lines of a state-space controller: for each input j of U with held states
    (role ``ROLE_HELD + j``), their states from the newest to the oldest.

    What the robot can tell from the blob alone: every held state of input j but one copies
    another held state of input j each period (its row of A a unit row, its row of B zero:
    :func:`_copied`); the one that does not is the **newest** (the command entering the line,
    computed from the whole state); following the copies from it visits every held state of
    input j once, and the last is the **oldest**, which is what U_j is (C's row j the oldest's
    unit row, D's row j zero). A line of length 1 is its newest state alone.

    Raises
    ------
    BlobError
        ``form``, naming what is not a delay line.
    """
    tol = INTEGRATOR_TOLERANCE
    lines = {}
    for j in range(N_OUTPUTS):
        held = [i for i, r in enumerate(roles) if r == ROLE_HELD + j]
        if not held:
            continue
        source = {i: _copied(A, B, i, roles) for i in held}
        newest = [i for i in held if source[i] is None]
        if len(newest) != 1:
            raise BlobError("form", f"input {j}'s held states {held} are not a delay line: "
                                    f"{len(newest)} of them are not a copy of another")
        chain = [newest[0]]
        while len(chain) < len(held):
            nxt = [i for i in held if source[i] == chain[-1]]
            if len(nxt) != 1:
                raise BlobError("form", f"input {j}'s held states {held} are not a delay "
                                        f"line: {len(nxt)} copy state {chain[-1]}")
            chain.append(nxt[0])
        unit = np.zeros(A.shape[0])
        unit[chain[-1]] = 1.0
        if np.max(np.abs(C[j] - unit)) > tol or np.max(np.abs(D[j])) > tol:
            raise BlobError("form", f"U_{j} is not its delay line's oldest state "
                                    f"{chain[-1]}")
        lines[j] = tuple(chain)
    return lines


def solve_matrix(A: np.ndarray, C: np.ndarray, integ, lines) -> np.ndarray:
    """The 5 x 5 matrix of the bumpless start's solve for the integrators (columns: the
    integrators in state order): row j is C's row j, or for an input with a delay line the row
    of A of the line's newest state (:meth:`StateSpaceRuntime.bumpless_state`)."""
    M = C[:, integ].copy()
    for j, chain in lines.items():
        M[j] = A[chain[0], integ]
    return M


def power_norm_below_one(M: np.ndarray, squarings: int = STABILITY_SQUARINGS) -> bool:
    """Whether ``||M^(2^squarings)||_inf < 1`` (by repeated squaring, row sums of |entries|):
    then every eigenvalue of M lies inside the unit circle (the spectral radius is at most any
    induced norm of a power's root). Eigenvalue-free, so the robot's C runs the same test. A
    power that overflows is not below one."""
    P = np.array(M, dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(squarings):
            P = P @ P
            if not np.all(np.isfinite(P)):
                return False
    return bool(np.max(np.sum(np.abs(P), axis=1)) < 1.0)


def pivots_singular(M: np.ndarray) -> bool:
    """Gaussian elimination with partial pivoting on the square ``M``: True if a pivot is
    below :data:`SINGULAR_PIVOT` times M's largest |entry| (or M is not square)."""
    A = np.array(M, dtype=float)
    n = A.shape[0]
    if A.shape != (n, n) or n == 0:
        return True
    scale = np.max(np.abs(A))
    if not scale > 0.0:
        return True
    for k in range(n):
        p = k + int(np.argmax(np.abs(A[k:, k])))
        if abs(A[p, k]) <= SINGULAR_PIVOT * scale:
            return True
        A[[k, p]] = A[[p, k]]
        A[k + 1:] -= np.outer(A[k + 1:, k] / A[k, k], A[k])
    return False


# ---------------------------------------------------------------------------- runtime
@dataclass(frozen=True, eq=False)
class StateSpaceRuntime:
    """A runtime linear controller from a blob: ``x+ = A x + B [r; y]``, ``U = C x + D [r; y]``
    (eq. 6.21), with the state roles that let it start bumplessly. The interface of
    ``controllers.lqg.LinearRuntime`` (``step``, ``initial_state``, ``state_space``,
    ``bumpless_state``, ``mixer``, ``feedforward``, ``estimate_index``)."""

    name: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    roles: tuple[int, ...]
    mixer: Mixer
    Ts: float = TS
    feedforward = None

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    @property
    def estimate_index(self) -> tuple[tuple[int, int], ...]:
        """(state, eq. 6.1 state) of every estimate."""
        return tuple((i, r) for i, r in enumerate(self.roles) if r < N_LIN_STATE)

    @property
    def integrator_index(self) -> tuple[tuple[int, int], ...]:
        """(state, output) of every integrator."""
        return tuple((i, r - ROLE_INTEGRATOR) for i, r in enumerate(self.roles)
                     if ROLE_INTEGRATOR <= r < ROLE_INTEGRATOR + N_OUTPUTS)

    @property
    def held_index(self) -> tuple[tuple[int, int], ...]:
        """(state, input of U) of every held state (a delay line's)."""
        return tuple((i, r - ROLE_HELD) for i, r in enumerate(self.roles)
                     if ROLE_HELD <= r < ROLE_HELD + N_OUTPUTS)

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return self.A, self.B, self.C, self.D

    def initial_state(self) -> np.ndarray:
        return np.zeros(self.n_states)

    def step(self, state: np.ndarray, y_ref, y) -> tuple[np.ndarray, np.ndarray]:
        v = np.concatenate([np.asarray(y_ref, dtype=float), np.asarray(y, dtype=float)])
        return self.A @ state + self.B @ v, self.C @ state + self.D @ v

    def bumpless_state(self, x_hat: np.ndarray, u_now: np.ndarray, y_ref=None,
                       y=None) -> np.ndarray:
        r"""The start state whose first command is ``u_now``, and, with a delay line, whose
        delayed commands continue ``u_now`` (``docs/telemetry.md``, "The swap").

        The estimates are copied from the state estimate ``x_hat`` (eq. 6.1's 8 states), each
        held state of input j is set to ``u_now[j]`` (the line holds the running command),
        other non-integrator states are zero, and the five integrators ``x_i`` are the
        solution of ``M x_i = b`` with v = [y_ref; y] and ``x_o`` the states set so far:

        * for an input j without a delay line, row j is its first command:
          ``C_j,i x_i = u_now[j] - C_j,o x_o - D_j v``;
        * for an input j with one, U_j is the line's oldest state (:func:`delay_lines`), so
          its first command is ``u_now[j]`` whatever x_i is, and row j is instead the command
          that enters the line this period, the next value of its newest state h_j:
          ``A_hj,i x_i = u_now[j] - A_hj,o x_o - B_hj v``. Every state of the line is then
          ``u_now[j]`` after this period too, so the delayed command is ``u_now[j]`` for the
          line's length plus one period: no bump at the swap nor when the first command
          computed after it arrives (the delayed command does not depend on x_i; the entering
          one does, through the regulator).

        ``M`` (:func:`solve_matrix`) is nonsingular (:func:`decode_blob` checks it); without a
        delay line it is C on the integrators."""
        z = np.zeros(self.n_states)
        for zi, xi in self.estimate_index:
            z[zi] = x_hat[xi]
        u_now = np.asarray(u_now, dtype=float)
        for zi, j in self.held_index:
            z[zi] = u_now[j]
        ii = [zi for zi, _ in self.integrator_index]
        v = np.zeros(N_INPUTS)
        if y_ref is not None:
            v[:N_OUTPUTS] = y_ref
        if y is not None:
            v[N_OUTPUTS:] = y
        rhs = u_now - self.C @ z - self.D @ v
        lines = delay_lines(self.roles, self.A, self.B, self.C, self.D) if self.held_index \
            else {}
        for j, chain in lines.items():
            rhs[j] = u_now[j] - self.A[chain[0]] @ z - self.B[chain[0]] @ v
        z[ii] = np.linalg.solve(solve_matrix(self.A, self.C, ii, lines), rhs)
        return z


def runtime_controller(blob: ControllerBlob):
    """The runtime controller of a decoded blob: exactly its numbers (a
    :class:`StateSpaceRuntime`, or a ``controllers.pid.PIDSet``)."""
    if blob.kind == KIND_PID:
        g = blob.gains
        gains = PIDGains(*(LoopGains(*map(float, g[j])) for j in range(len(LOOPS))))
        return PIDSet(gains, Ts=blob.Ts, discretization=blob.discretization,
                      anti_windup=blob.anti_windup, limits=tuple(map(float, blob.limits)),
                      mixer=blob.mixer)
    return StateSpaceRuntime(blob.name, blob.A, blob.B, blob.C, blob.D, blob.roles,
                             blob.mixer, blob.Ts)


def load_blob(blob: bytes, expected_id: int | None = None):
    """:func:`decode_blob` then :func:`runtime_controller`.

    Raises
    ------
    BlobError
        As :func:`decode_blob`.
    """
    return runtime_controller(decode_blob(blob, expected_id))


__all__ = ["BOUNDS", "CHECK_REASONS", "MAX_ONBOARD_PREVIEW", "ROLE_HELD", "BlobError",
           "ControllerBlob", "StateSpaceRuntime", "blob_for", "check_onboard_preview",
           "decode_blob", "delay_lines", "encode_blob", "id_hex", "load_blob",
           "power_norm_below_one", "roles_of", "runtime_controller", "solve_matrix",
           "update_id"]
