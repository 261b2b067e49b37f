"""Fixed-step simulation of the full model under a 100 Hz zero-order-hold controller interface.

Two ways to run it, sharing one compiled plant step (``dynamics.advance``) and one camera model:

* ``Simulator``: step by step from Python, one control period per ``step(motor_commands)`` call,
  with any controller in between (the console's session loop, the step tests, the PID set);
* ``rollout`` / ``rollout_batch``: the whole closed loop compiled, for a linear state-space
  controller (``x_c+ = A_c x_c + B_c [r; y]``, ``U = C_c x_c + D_c [r; y]``, eq. 6.21) followed by
  the mixing of eq. 3.37 or 5.1: thousands of times real time, and N rollouts at once on all
  cores for sweeps and Monte Carlo.

The camera model is the thesis's localisation (chapter 2.1): roll, pitch, yaw and the cart's x, y
positions sampled at 100 Hz, optionally with Gaussian noise and a delay of whole samples; the x, y
velocities are differences of consecutive position samples (eq. 6.10's outputs). A fall (|roll| or
|pitch| past ``fall_limit``) stops the run and is reported; a non-finite state is reported as
diverged and never passed on. Everything is seeded and deterministic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from rada_model import dynamics as dyn
from rada_model import noise as nz
from rada_model.names import N_ACT, N_STATE, A, S, U, Yo
from rada_model.parameters import Params

N_CAM = 5  # camera channels: phi, theta, psi, x, y (positions; velocities are differenced)
STATUS = ("ok", "fallen", "diverged")
OK, FALLEN, DIVERGED = 0, 1, 2
MIX_FULL, MIX_PID = 0, 1  # eq. 3.37 with yaw, eq. 5.1


@dataclass(frozen=True)
class SimConfig:
    """How the plant is integrated and when a run counts as fallen."""

    dt: float = 0.01
    """Controller period [s] (100 Hz, chapter 5)."""
    substeps: int = 2
    """Integrator steps per controller period. RK4 at 2 x 5 ms keeps a 20 s closed-loop step
    test within 7e-6 rad of a DOP853 reference at rtol 1e-10 (1 x 10 ms is 600 times worse:
    the yaw rolling resistance's smooth sign is stiff near zero yaw rate), see
    ``bench/sim_speed.py``."""
    integrator: str = "rk4"
    """``rk4`` (default), ``ssprk43`` (same cost per step, stable at one 10 ms step: within
    3e-5 rad at ``substeps=1``, the batch benchmark's setting), ``rk2``, ``euler``."""
    fall_limit: float = math.radians(30.0)
    """|roll| or |pitch| beyond which the mast has fallen [rad]."""

    def validate(self) -> "SimConfig":
        if not (math.isfinite(self.dt) and self.dt > 0.0):
            raise ValueError(f"dt must be a positive number of seconds, got {self.dt!r}")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {self.substeps!r}")
        dyn.method_code(self.integrator)
        if not (0.0 < self.fall_limit <= math.pi / 2):
            raise ValueError(f"fall_limit must be in (0, pi/2] rad, got {self.fall_limit!r}")
        return self


@dataclass(frozen=True)
class CameraConfig:
    """The camera localisation: noise standard deviations and delay."""

    noise_std: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    """Standard deviation of phi, theta, psi [rad] and x, y [m] samples."""
    delay: int = 0
    """Delay of every sample, in controller periods."""

    def validate(self) -> "CameraConfig":
        n = np.asarray(self.noise_std, dtype=float)
        if n.shape != (N_CAM,) or not np.all(np.isfinite(n)) or np.any(n < 0):
            raise ValueError("camera noise_std must be five finite non-negative numbers "
                             "(phi, theta, psi [rad], x, y [m])")
        if int(self.delay) != self.delay or self.delay < 0:
            raise ValueError(f"camera delay must be a non-negative integer, got {self.delay!r}")
        return self


# Typical OptiTrack-like noise for the "sensor noise on" switch and the emulator's reality.
CAMERA_NOISE_TYPICAL = (math.radians(0.05), math.radians(0.05), math.radians(0.05), 2e-4, 2e-4)


# ---------------------------------------------------------------------------- camera
N_MEAS = 7  # camera output: phi, theta, psi, xdot, ydot (the outputs Y), then x, y


@njit(cache=True)
def camera_sample(s, noise, cam, buf, m):
    """One 100 Hz camera sample of state ``s`` into ``m`` (phi, theta, psi, xdot, ydot, x, y).

    ``cam`` is ``new_camera_state(dt)``: previous x, y, ring index, samples taken, primed flag,
    dt. ``buf`` is the (delay + 1, 5) ring of raw samples; the sample delivered is the one taken
    ``delay`` periods ago (the first one until the ring is full). Velocities are differences of
    consecutive delivered positions; the first delivered sample has velocity 0.
    """
    d1 = buf.shape[0]
    idx = int(cam[2])
    buf[idx, 0] = s[S.PHI] + noise[0]
    buf[idx, 1] = s[S.THETA] + noise[1]
    buf[idx, 2] = s[S.PSI] + noise[2]
    buf[idx, 3] = s[S.X] + noise[3]
    buf[idx, 4] = s[S.Y] + noise[4]
    cam[3] += 1.0
    cam[2] = (idx + 1) % d1
    out = int(cam[2]) if cam[3] >= d1 else 0
    px, py = buf[out, 3], buf[out, 4]
    m[0], m[1], m[2] = buf[out, 0], buf[out, 1], buf[out, 2]
    if cam[4] == 0.0:
        m[3] = 0.0
        m[4] = 0.0
        cam[4] = 1.0
    else:
        m[3] = (px - cam[0]) / cam[5]
        m[4] = (py - cam[1]) / cam[5]
    m[5], m[6] = px, py
    cam[0], cam[1] = px, py


@njit(cache=True)
def new_camera_state(dt):
    """Fresh camera state for controller period ``dt``."""
    out = np.zeros(6)
    out[5] = dt
    return out


# ---------------------------------------------------------------------------- checks
@njit(cache=True)
def _status(s, fall_limit):
    for i in range(s.shape[0]):
        if not np.isfinite(s[i]):
            return DIVERGED
    if abs(s[S.PHI]) > fall_limit or abs(s[S.THETA]) > fall_limit:
        return FALLEN
    return OK


# ---------------------------------------------------------------------------- python stepping
@dataclass
class StepReport:
    """What one control period did."""

    t: float
    status: str
    y: np.ndarray
    """Camera measurement at the end of the period (phi, theta, psi, xdot, ydot)."""
    positions: np.ndarray
    """Camera x, y samples [m]."""


@dataclass
class Push:
    """An impulse torque on roll or pitch: ``torque`` [N m] held for ``duration`` [s]."""

    axis: str
    torque: float
    duration: float
    remaining: float = field(init=False)

    def __post_init__(self):
        if self.axis not in ("roll", "pitch"):
            raise ValueError(f"push axis must be 'roll' or 'pitch', got {self.axis!r}")
        if not (math.isfinite(self.torque) and math.isfinite(self.duration)
                and 0.0 < self.duration <= 5.0):
            raise ValueError("push needs a finite torque and a duration in (0, 5] s")
        self.remaining = self.duration


class Simulator:
    """The full model advanced one controller period at a time (the plant side of the loop).

    ``step(motor_commands)`` holds the eight commands (after mixing) for one period and returns
    the camera measurement taken at its end. Battery voltages default to the nominal ones and can
    be set per step (the shadow simulation takes them from telemetry).
    """

    def __init__(self, params: Params, config: SimConfig = SimConfig(),
                 camera: CameraConfig = CameraConfig(), seed: int = 0,
                 state0: np.ndarray | None = None):
        self.params = params.validate()
        self.config = config.validate()
        self.camera = camera.validate()
        self.seed = int(nz.check_seed(seed))
        self._pk = dyn.pack(self.params)
        self._method = dyn.method_code(self.config.integrator)
        self._work = np.zeros((5, N_STATE))
        self.reset(state0)

    def reset(self, state0: np.ndarray | None = None) -> None:
        """Back to ``state0`` (default: upright at rest, propellers at their nominal speed)."""
        s = dyn.equilibrium_state(self.params) if state0 is None else dyn.check_state(state0)
        self.state = s.copy()
        self.t = 0.0
        self.k = 0
        self.status = "ok"
        self.fall_time: float | None = None
        self._rng = nz.stream_state(self.seed)
        self._cam = new_camera_state(self.config.dt)
        self._buf = np.zeros((self.camera.delay + 1, N_CAM))
        self._pushes: list[Push] = []
        self._m = np.zeros(N_MEAS)
        self._sample()

    def set_params(self, params: Params) -> None:
        """Swap the parameters (e.g. ovality on/off) without touching the state."""
        self.params = params.validate()
        self._pk = dyn.pack(self.params)

    def set_camera(self, camera: CameraConfig) -> None:
        """Change the camera's noise (the delay is fixed at construction)."""
        camera = camera.validate()
        if camera.delay != self.camera.delay:
            raise ValueError("the camera delay cannot change while running; reset instead")
        self.camera = camera

    def push(self, axis: str, torque: float, duration: float = 0.1) -> None:
        """Schedule an impulse torque on the mast (``axis`` 'roll' or 'pitch')."""
        self._pushes.append(Push(axis, float(torque), float(duration)))

    def _sample(self) -> None:
        noise = np.zeros(N_CAM)
        self._rng = np.uint64(nz.scaled_normals(self._rng, _std(self.camera), noise))
        camera_sample(self.state, noise, self._cam, self._buf, self._m)

    @property
    def y(self) -> np.ndarray:
        """The latest camera measurement Y (phi, theta, psi, xdot, ydot)."""
        return self._m[:5].copy()

    @property
    def positions(self) -> np.ndarray:
        """The latest camera x, y samples [m]."""
        return self._m[5:7].copy()

    def step(self, motor_commands, V_quad: float | None = None,
             V_bat: float | None = None) -> StepReport:
        """Advance one controller period with the eight motor commands held."""
        if self.status != "ok":
            return StepReport(self.t, self.status, self.y, self.positions)
        cmds = np.asarray(motor_commands, dtype=float)
        if cmds.shape != (8,) or not np.all(np.isfinite(cmds)):
            raise ValueError("motor commands must be eight finite numbers (u1..u4, uw1..uw4)")
        a = np.zeros(N_ACT)
        a[:8] = cmds
        a[A.V_QUAD] = self.params.V_quad if V_quad is None else float(V_quad)
        a[A.V_BAT] = self.params.V_bat if V_bat is None else float(V_bat)
        if not (np.isfinite(a[A.V_QUAD]) and np.isfinite(a[A.V_BAT])
                and a[A.V_QUAD] >= 0 and a[A.V_BAT] >= 0):
            raise ValueError("battery voltages must be finite and non-negative")
        dt = self.config.dt
        for p in self._pushes:
            share = min(p.remaining, dt) / dt  # an impulse shorter than a period is averaged
            a[A.TAU_PHI if p.axis == "roll" else A.TAU_THETA] += p.torque * share
            p.remaining -= dt
        self._pushes = [p for p in self._pushes if p.remaining > 1e-12]
        previous = self.state.copy()
        dyn.advance(self.state, a, self._pk, self.t, dt, self.config.substeps, self._method,
                    self._work)
        self.k += 1
        self.t = self.k * dt
        code = _status(self.state, self.config.fall_limit)
        if code == DIVERGED:
            self.state = previous
        if code != OK:
            self.status = STATUS[code]
            self.fall_time = self.t
        else:
            self._sample()
        return StepReport(self.t, self.status, self.y, self.positions)


# ---------------------------------------------------------------------------- compiled loop
@njit(cache=True)
def _mix_into(Uc, psi, mode, u_nom, offset, rx, ry, a):
    """Eq. 3.37 (mode 0, yaw ``psi``) or eq. 5.1 (mode 1) into a[0:8]."""
    ux = Uc[U.X] + offset * np.sign(rx)
    uy = Uc[U.Y] + offset * np.sign(ry)
    c, s = (np.cos(psi), np.sin(psi)) if mode == MIX_FULL else (1.0, 0.0)
    a[A.U1] = u_nom + Uc[U.THETA]
    a[A.U2] = u_nom - Uc[U.PHI]
    a[A.U3] = u_nom - Uc[U.THETA]
    a[A.U4] = u_nom + Uc[U.PHI]
    a[A.UW1] = -Uc[U.PSI] - c * ux - s * uy
    a[A.UW2] = -Uc[U.PSI] - s * ux + c * uy
    a[A.UW3] = -Uc[U.PSI] + c * ux + s * uy
    a[A.UW4] = -Uc[U.PSI] + s * ux - c * uy


@njit(cache=True)
def _closed_loop(s, pk, MT, xc, refs, uff, mode, u_nom, offset, v_quad, v_bat,
                 dt, nsub, method, noise_std, rng, delay, fall_limit, out_y, out_u, out_s):
    """Run ``refs.shape[0]`` controller periods in place; returns (periods done, status).

    ``MT`` is the controller ``[[A, B], [C, D]]`` transposed (``LinearController.stacked_T``),
    so that one pass over its rows, each a contiguous vector of x_c+ and U coefficients, does
    the whole update (and vectorises). The camera noise (standard deviations ``noise_std``) is
    drawn from the stream state ``rng`` (``rada_model.noise``) as the periods go."""
    n_steps = refs.shape[0]
    nc = xc.shape[0]
    nz_ = MT.shape[0]  # nc + 10 inputs (r, y)
    no = MT.shape[1]  # nc + 5 outputs (x_c+, U)
    z = np.zeros(nz_)
    acc = np.zeros(no)
    work = np.zeros((5, s.shape[0]))
    a = np.zeros(N_ACT)
    a[A.V_QUAD] = v_quad
    a[A.V_BAT] = v_bat
    cam = new_camera_state(dt)
    buf = np.zeros((delay + 1, N_CAM))
    y = np.zeros(N_MEAS)
    Uc = np.zeros(5)
    rec_s = out_s.shape[0] == n_steps
    noise = np.zeros(N_CAM)
    rng = nz.scaled_normals(rng, noise_std, noise)
    camera_sample(s, noise, cam, buf, y)
    for k in range(n_steps):
        # [x_c+; U] = [[A, B], [C, D]] [x_c; r; y] (eq. 6.21), plus the feedforward on U
        for i in range(nc):
            z[i] = xc[i]
        for i in range(5):
            z[nc + i] = refs[k, i]
            z[nc + 5 + i] = y[i]
        for i in range(no):
            acc[i] = 0.0
        for j in range(nz_):
            zj = z[j]
            for i in range(no):
                acc[i] += MT[j, i] * zj
        for i in range(nc):
            xc[i] = acc[i]
        for i in range(5):
            Uc[i] = acc[nc + i] + uff[k, i]
        out_y[k, :] = y[:5]
        out_u[k, :] = Uc
        if rec_s:
            out_s[k, :] = s
        _mix_into(Uc, y[Yo.PSI], mode, u_nom, offset, refs[k, Yo.XDOT], refs[k, Yo.YDOT], a)
        dyn.advance(s, a, pk, k * dt, dt, nsub, method, work)
        code = _status(s, fall_limit)
        if code != OK:
            return k + 1, code
        rng = nz.scaled_normals(rng, noise_std, noise)
        camera_sample(s, noise, cam, buf, y)
    return n_steps, OK


@njit(cache=True, parallel=True)
def _closed_loop_batch(S0, PK, MT, XC0, refs, uff, mode, u_nom, offset, v_quad,
                       v_bat, dt, nsub, method, noise_std, seed, delay, fall_limit, out_y, out_u,
                       done, status):
    n = S0.shape[0]
    dummy = np.zeros((0, S0.shape[1]))
    for r in prange(n):
        xc = XC0[r].copy()
        s = S0[r].copy()
        rng = nz.stream_seed(seed, np.uint64(r))
        k, code = _closed_loop(s, PK[r], MT, xc, refs, uff, mode, u_nom[r], offset,
                               v_quad, v_bat, dt, nsub, method, noise_std, rng, delay,
                               fall_limit, out_y[r], out_u[r], dummy)
        S0[r, :] = s
        done[r] = k
        status[r] = code


@dataclass(frozen=True)
class LinearController:
    """A discrete linear controller ``x+ = A x + B [r; y]``, ``U = C x + D [r; y]`` (eq. 6.21)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    mixing: int = MIX_FULL

    def arrays(self):
        f = lambda m: np.ascontiguousarray(m, dtype=float)  # noqa: E731
        return f(self.A), f(self.B), f(self.C), f(self.D)

    def stacked_T(self) -> np.ndarray:
        """``[[A, B], [C, D]]`` transposed, contiguous: the compiled loop's form."""
        return np.ascontiguousarray(np.block([[self.A, self.B], [self.C, self.D]]).T,
                                    dtype=float)


@dataclass
class Rollout:
    """A closed-loop run: time, camera measurements, commands, states (if recorded), status."""

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    states: np.ndarray | None
    status: str
    periods: int


def _std(camera: CameraConfig) -> np.ndarray:
    return np.asarray(camera.noise_std, dtype=float)


def _check_refs(refs, uff, n_steps):
    refs = np.ascontiguousarray(refs, dtype=float)
    if refs.ndim != 2 or refs.shape[1] != 5 or not np.all(np.isfinite(refs)):
        raise ValueError("references must be a finite (periods, 5) array")
    n_steps = refs.shape[0] if n_steps is None else n_steps
    uff = np.zeros((n_steps, 5)) if uff is None else np.ascontiguousarray(uff, dtype=float)
    if uff.shape != (n_steps, 5) or not np.all(np.isfinite(uff)):
        raise ValueError("feedforward must be a finite (periods, 5) array")
    return refs, uff


def rollout(params: Params, controller: LinearController, refs: np.ndarray,
            uff: np.ndarray | None = None, state0: np.ndarray | None = None,
            xc0: np.ndarray | None = None, config: SimConfig = SimConfig(),
            camera: CameraConfig = CameraConfig(), seed: int = 0,
            record_states: bool = True, stream: int = 0) -> Rollout:
    """One compiled closed-loop run over ``len(refs)`` controller periods.

    The camera noise is stream ``stream`` of ``seed`` (``rada_model.noise``): stream 0 is what a
    ``Simulator`` with that seed draws, stream ``r`` what rollout ``r`` of a batch draws.

    ``refs`` is (periods, 5): the references of (phi, theta, psi, xdot, ydot) per period;
    ``uff`` an optional (periods, 5) feedforward added to U (the open-loop wheel command of
    chapter 7.2.1).
    """
    params, config, camera = params.validate(), config.validate(), camera.validate()
    refs, uff = _check_refs(refs, uff, None)
    n = refs.shape[0]
    s = (dyn.equilibrium_state(params) if state0 is None else dyn.check_state(state0)).copy()
    xc = np.zeros(controller.A.shape[0]) if xc0 is None else np.array(xc0, dtype=float)
    out_y, out_u = np.zeros((n, 5)), np.zeros((n, 5))
    out_s = np.zeros((n if record_states else 0, N_STATE))
    rng = nz.stream_state(seed, stream)
    k, code = _closed_loop(s, dyn.pack(params), controller.stacked_T(), xc, refs, uff,
                           controller.mixing, params.u_nom, params.u_sign_offset, params.V_quad,
                           params.V_bat, config.dt, config.substeps,
                           dyn.method_code(config.integrator), _std(camera), rng, camera.delay,
                           config.fall_limit, out_y, out_u, out_s)
    return Rollout(t=np.arange(k) * config.dt, y=out_y[:k], u=out_u[:k],
                   states=out_s[:k] if record_states else None, status=STATUS[code], periods=k)


@dataclass
class BatchRollout:
    """N closed-loop runs: measurements (N, periods, 5), commands, final states, status."""

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    final_states: np.ndarray
    periods: np.ndarray
    status: list[str]


def rollout_batch(params: list[Params] | Params, controller: LinearController, refs: np.ndarray,
                  states0: np.ndarray | None = None, n: int | None = None,
                  uff: np.ndarray | None = None, config: SimConfig = SimConfig(),
                  camera: CameraConfig = CameraConfig(), seed: int = 0) -> BatchRollout:
    """N compiled closed-loop runs at once, in parallel over the machine's cores.

    ``params`` is one parameter set for all or a list of N (Monte Carlo over parameters);
    ``states0`` an optional (N, 18) array of initial states. Rollout ``r`` draws its camera noise
    from stream ``r`` of ``seed``, inside the compiled loop, so the batch is deterministic
    whatever the thread count and equals ``rollout(..., seed=seed, stream=r)``.
    """
    plist = [params] * (n or 1) if isinstance(params, Params) else list(params)
    if n is not None and len(plist) != n:
        raise ValueError(f"got {len(plist)} parameter sets for {n} rollouts")
    if states0 is not None:
        states0 = np.array(states0, dtype=float)
        if len(plist) == 1 and states0.shape[0] > 1:
            plist = plist * states0.shape[0]
    N = len(plist)
    config, camera = config.validate(), camera.validate()
    refs, uff = _check_refs(refs, uff, None)
    PK = np.stack([dyn.pack(p.validate()) for p in plist])
    S0 = (np.stack([dyn.equilibrium_state(p, pk=pk) for p, pk in zip(plist, PK)])
          if states0 is None else states0)
    if S0.shape != (N, N_STATE) or not np.all(np.isfinite(S0)):
        raise ValueError(f"initial states must be a finite ({N}, {N_STATE}) array")
    n_steps = refs.shape[0]
    out_y = np.zeros((N, n_steps, 5))
    out_u = np.zeros((N, n_steps, 5))
    done = np.zeros(N, dtype=np.int64)
    status = np.zeros(N, dtype=np.int64)
    u_nom = np.array([p.u_nom for p in plist])
    p0 = plist[0]
    _closed_loop_batch(S0, PK, controller.stacked_T(), np.zeros((N, controller.A.shape[0])), refs,
                       uff,
                       controller.mixing, u_nom, p0.u_sign_offset, p0.V_quad, p0.V_bat,
                       config.dt, config.substeps, dyn.method_code(config.integrator),
                       _std(camera), nz.check_seed(seed),
                       camera.delay, config.fall_limit,
                       out_y, out_u, done, status)
    return BatchRollout(t=np.arange(n_steps) * config.dt, y=out_y, u=out_u, final_states=S0,
                        periods=done, status=[STATUS[c] for c in status])


def reference_rollout(params: Params, controller: LinearController, refs: np.ndarray,
                      uff: np.ndarray | None = None, state0: np.ndarray | None = None,
                      config: SimConfig = SimConfig(), camera: CameraConfig = CameraConfig(),
                      seed: int = 0, rtol: float = 1e-10, atol: float = 1e-12,
                      stream: int = 0) -> Rollout:
    """The same closed loop as ``rollout`` with each period integrated by scipy's DOP853 at a
    tight tolerance: the reference the fixed-step integrator is measured against (slow)."""
    from scipy.integrate import solve_ivp
    params, config, camera = params.validate(), config.validate(), camera.validate()
    refs, uff = _check_refs(refs, uff, None)
    Ac, Bc, Cc, Dc = controller.arrays()
    pk = dyn.pack(params)
    n = refs.shape[0]
    s = (dyn.equilibrium_state(params) if state0 is None else dyn.check_state(state0)).copy()
    xc = np.zeros(Ac.shape[0])
    rng = nz.stream_state(seed, stream)
    std = _std(camera)
    noise = np.zeros(N_CAM)
    cam = new_camera_state(config.dt)
    buf = np.zeros((camera.delay + 1, N_CAM))
    m = np.zeros(N_MEAS)
    a = np.zeros(N_ACT)
    a[A.V_QUAD], a[A.V_BAT] = params.V_quad, params.V_bat
    out_y, out_u, out_s = np.zeros((n, 5)), np.zeros((n, 5)), np.zeros((n, N_STATE))
    rng = np.uint64(nz.scaled_normals(rng, std, noise))
    camera_sample(s, noise, cam, buf, m)
    ds = np.empty(N_STATE)

    def f(t, x):
        dyn.deriv(t, x, a, pk, ds)
        return ds.copy()

    for k in range(n):
        v = np.concatenate([refs[k], m[:5]])
        Uc = Cc @ xc + Dc @ v + uff[k]
        xc = Ac @ xc + Bc @ v
        out_y[k], out_u[k], out_s[k] = m[:5], Uc, s
        _mix_into(Uc, m[Yo.PSI], controller.mixing, params.u_nom, params.u_sign_offset,
                  refs[k, Yo.XDOT], refs[k, Yo.YDOT], a)
        sol = solve_ivp(f, (k * config.dt, (k + 1) * config.dt), s, method="DOP853",
                        rtol=rtol, atol=atol)
        s = sol.y[:, -1].copy()
        code = _status(s, config.fall_limit)
        if code != OK:
            return Rollout(np.arange(k + 1) * config.dt, out_y[:k + 1], out_u[:k + 1],
                           out_s[:k + 1], STATUS[code], k + 1)
        rng = np.uint64(nz.scaled_normals(rng, std, noise))
        camera_sample(s, noise, cam, buf, m)
    return Rollout(np.arange(n) * config.dt, out_y, out_u, out_s, "ok", n)
