"""The plant: the full model advanced at a fixed step under a 100 Hz zero-order hold, and its
camera.

``Simulator`` advances the nonlinear model (``dynamics.advance``) one controller period per
``step(motor_commands)`` with the commands held, and returns what the camera measures at the
period's end. The controller side of the loop is ``controllers.closed_loop`` (stepped from
Python or compiled, one rollout or a batch), which uses this module's camera and status kernels.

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
from numba import njit

from rada_model import dynamics as dyn
from rada_model import noise as nz
from rada_model.names import N_ACT, N_STATE, Actuator, State
from rada_model.parameters import Params

N_CAM = 5  # camera channels: phi, theta, psi, x, y (positions; velocities are differenced)
STATUS = ("ok", "fallen", "diverged")
OK, FALLEN, DIVERGED = 0, 1, 2


@dataclass(frozen=True)
class SimConfig:
    """How the plant is integrated and when a run counts as fallen."""

    dt: float = 0.01
    """Controller period [s] (100 Hz, chapter 5)."""
    substeps: int = 2
    """Integrator steps per controller period: RK4 at 2 x 5 ms is the step that keeps a step test
    close to a DOP853 reference (one 10 ms step is much worse: the yaw rolling resistance's
    smooth sign is stiff near zero yaw rate); ``bench/sim_speed.py`` measures it."""
    integrator: str = "rk4"
    """``rk4`` (default), ``ssprk43`` (same cost per step, stable at one 10 ms step: the batch's
    setting, ``substeps=1``), ``rk2``, ``euler``."""
    fall_limit: float = math.radians(30.0)
    """|roll| or |pitch| beyond which the mast has fallen [rad]."""

    def describe(self) -> str:
        """The integration in words: ``SSPRK(4,3) at 1 x 10 ms``, ``RK4 at 2 x 5 ms``."""
        name = {"rk4": "RK4", "ssprk43": "SSPRK(4,3)", "rk2": "RK2", "euler": "Euler"}.get(
            self.integrator, self.integrator)
        return f"{name} at {self.substeps} x {1000.0 * self.dt / self.substeps:g} ms"

    def validate(self) -> "SimConfig":
        if not (math.isfinite(self.dt) and self.dt > 0.0):
            raise ValueError(f"dt must be a positive number of seconds, got {self.dt!r}")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {self.substeps!r}")
        dyn.method_code(self.integrator)
        if not (0.0 < self.fall_limit <= math.pi / 2):
            raise ValueError(f"fall_limit must be in (0, pi/2] rad, got {self.fall_limit!r}")
        return self


BATCH_CONFIG = SimConfig(integrator="ssprk43", substeps=1)
"""The batch setting: SSPRK(4,3) at one 10 ms step, half the derivatives of RK4 at 2 x 5 ms and
within 1e-4 rad of a DOP853 reference over the step test (``tests/test_closed_loop.py``); the
console's Monte Carlo and ``rada sweep`` (unless ``--integrator rk4``) integrate with it."""

INTEGRATION = {"ssprk43": BATCH_CONFIG, "rk4": SimConfig()}
"""The integrations a study can ask for by name: the batch's (:data:`BATCH_CONFIG`) and
``rada scenario``'s (RK4 at 2 x 5 ms)."""


@dataclass(frozen=True)
class CameraConfig:
    """The camera localisation: noise standard deviations and delay."""

    noise_std: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    """Standard deviation of phi, theta, psi [rad] and x, y [m] samples."""
    delay: int = 0
    """Delay of every sample, in controller periods."""
    velocity_span: int = 1
    """The velocities are differences of positions this many samples apart, over that time
    (1: consecutive samples, eq. 6.10's; more: the smoothed estimate a robot's code may use,
    a candidate mechanism of ``docs/profiles.md``)."""
    loss: float = 0.0
    """Probability that a sample's packet never reaches the controller (``camera_link``)."""
    burst: float | None = None
    """Mean length of a burst of losses [periods] (Gilbert-Elliott), or ``None``: independent."""

    def validate(self) -> "CameraConfig":
        n = np.asarray(self.noise_std, dtype=float)
        if n.shape != (N_CAM,) or not np.all(np.isfinite(n)) or np.any(n < 0):
            raise ValueError("camera noise_std must be five finite non-negative numbers "
                             "(phi, theta, psi [rad], x, y [m])")
        if int(self.delay) != self.delay or self.delay < 0:
            raise ValueError(f"camera delay must be a non-negative integer, got {self.delay!r}")
        if (int(self.velocity_span) != self.velocity_span
                or not 1 <= self.velocity_span <= MAX_VELOCITY_SPAN):
            raise ValueError(f"camera velocity_span must be an integer in 1..{MAX_VELOCITY_SPAN}"
                             f", got {self.velocity_span!r}")
        from rada_model.camera_link import check_link
        check_link(self.loss, self.burst)
        return self


# Typical OptiTrack-like noise for the "sensor noise on" switch and the emulator's reality.
CAMERA_NOISE_TYPICAL = (math.radians(0.05), math.radians(0.05), math.radians(0.05), 2e-4, 2e-4)


# ---------------------------------------------------------------------------- camera
N_MEAS = 7  # camera output: phi, theta, psi, xdot, ydot (the outputs Y), then x, y
MAX_VELOCITY_SPAN = 20
"""The longest position difference a camera's velocities may span [samples]."""
_HIST = 8  # camera state: the delivered positions' ring starts here (x, y pairs)


@njit(cache=True)
def camera_sample(s, noise, cam, buf, m):
    """One 100 Hz camera sample of state ``s`` into ``m`` (phi, theta, psi, xdot, ydot, x, y).

    ``cam`` is ``new_camera_state(dt, span)``: previous x, y, ring index, samples taken, primed
    flag, dt, span, and the ring of the last ``span`` delivered positions. ``buf`` is the
    (delay + 1, 5) ring of raw samples; the sample delivered is the one taken ``delay`` periods
    ago (the first one until the ring is full). Velocities are differences of consecutive
    delivered positions (``span`` 1), or of positions ``span`` samples apart over their time
    (the first ones from the first sample); the first delivered sample has velocity 0.
    """
    d1 = buf.shape[0]
    idx = int(cam[2])
    buf[idx, 0] = s[State.PHI] + noise[0]
    buf[idx, 1] = s[State.THETA] + noise[1]
    buf[idx, 2] = s[State.PSI] + noise[2]
    buf[idx, 3] = s[State.X] + noise[3]
    buf[idx, 4] = s[State.Y] + noise[4]
    cam[3] += 1.0
    cam[2] = (idx + 1) % d1
    out = int(cam[2]) if cam[3] >= d1 else 0
    px, py = buf[out, 3], buf[out, 4]
    m[0], m[1], m[2] = buf[out, 0], buf[out, 1], buf[out, 2]
    span = int(cam[6])
    if cam[4] == 0.0:
        m[3] = 0.0
        m[4] = 0.0
        cam[4] = 1.0
        if span > 1:
            for j in range(span):
                cam[_HIST + 2 * j], cam[_HIST + 2 * j + 1] = px, py
    elif span <= 1:
        m[3] = (px - cam[0]) / cam[5]
        m[4] = (py - cam[1]) / cam[5]
    else:
        j = int(cam[7])
        m[3] = (px - cam[_HIST + 2 * j]) / (span * cam[5])
        m[4] = (py - cam[_HIST + 2 * j + 1]) / (span * cam[5])
    if span > 1:  # the ring of the last span delivered positions, oldest at cam[7]
        j = int(cam[7])
        cam[_HIST + 2 * j], cam[_HIST + 2 * j + 1] = px, py
        cam[7] = (j + 1) % span
    m[5], m[6] = px, py
    cam[0], cam[1] = px, py


@njit(cache=True)
def new_camera_state(dt, span=1):
    """Fresh camera state for controller period ``dt``, velocities over ``span`` samples."""
    out = np.zeros(_HIST + 2 * MAX_VELOCITY_SPAN)
    out[5] = dt
    out[6] = span
    return out


# ---------------------------------------------------------------------------- checks
@njit(cache=True)
def plant_status(s, fall_limit):
    """``OK``, ``FALLEN`` (|roll| or |pitch| past ``fall_limit``) or ``DIVERGED`` (not finite)."""
    for i in range(s.shape[0]):
        if not np.isfinite(s[i]):
            return DIVERGED
    if abs(s[State.PHI]) > fall_limit or abs(s[State.THETA]) > fall_limit:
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


def compile_kernels(params: Params) -> None:
    """Compile the plant's kernels now (or load them from numba's on-disk cache), so that a
    real-time loop's first period does not (a cold cache compiles them: docs/measurements.md)."""
    Simulator(params).step(np.zeros(8))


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
        self._cam = new_camera_state(self.config.dt, self.camera.velocity_span)
        self._buf = np.zeros((self.camera.delay + 1, N_CAM))
        self._pushes: list[Push] = []
        self._m = np.zeros(N_MEAS)
        self._aux = np.zeros(dyn.N_AUX)
        self._held = np.zeros(N_ACT)
        self._seen = np.zeros(N_STATE)
        self._sample()

    def set_params(self, params: Params) -> None:
        """Swap the parameters (e.g. ovality on/off) without touching the state."""
        self.params = params.validate()
        self._pk = dyn.pack(self.params)

    def set_camera(self, camera: CameraConfig) -> None:
        """Change the camera's noise and link (the delay is fixed at construction)."""
        camera = camera.validate()
        if (camera.delay, camera.velocity_span) != (self.camera.delay,
                                                    self.camera.velocity_span):
            raise ValueError("the camera delay and velocity span cannot change while running; "
                             "reset instead")
        self.camera = camera

    def push(self, axis: str, torque: float, duration: float = 0.1) -> None:
        """Schedule an impulse torque on the mast (``axis`` 'roll' or 'pitch').

        Raises
        ------
        ValueError
            For another axis, or a torque or duration that is not a finite number.
        """
        if axis not in ("roll", "pitch"):
            raise ValueError(f"push axis must be 'roll' or 'pitch', got {axis!r}")
        if not (math.isfinite(float(torque)) and math.isfinite(float(duration))):
            raise ValueError("push torque and duration must be finite numbers")
        self._pushes.append(Push(axis, float(torque), float(duration)))

    def _sample(self) -> None:
        noise = np.zeros(N_CAM)
        self._rng = np.uint64(nz.scaled_normals(self._rng,
                                                np.asarray(self.camera.noise_std, dtype=float),
                                                noise))
        camera_sample(dyn.seen(self.state, self._aux, self._pk, self._seen), noise, self._cam,
                      self._buf, self._m)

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
        a[Actuator.V_QUAD] = self.params.V_quad if V_quad is None else float(V_quad)
        a[Actuator.V_BAT] = self.params.V_bat if V_bat is None else float(V_bat)
        if not (np.isfinite(a[Actuator.V_QUAD]) and np.isfinite(a[Actuator.V_BAT])
                and a[Actuator.V_QUAD] >= 0 and a[Actuator.V_BAT] >= 0):
            raise ValueError("battery voltages must be finite and non-negative")
        dt = self.config.dt
        for p in self._pushes:
            share = min(p.remaining, dt) / dt  # an impulse shorter than a period is averaged
            a[Actuator.TAU_PHI if p.axis == "roll" else Actuator.TAU_THETA] += p.torque * share
            p.remaining -= dt
        self._pushes = [p for p in self._pushes if p.remaining > 1e-12]
        previous = self.state.copy()
        dyn.plant_period(self.state, self._aux, a, self._pk, self.t, dt, self.config.substeps,
                         self._method, self._work, self._held)
        self.k += 1
        self.t = self.k * dt
        code = plant_status(self.state, self.config.fall_limit)
        if code == DIVERGED:
            self.state = previous
        if code != OK:
            self.status = STATUS[code]
            self.fall_time = self.t
        else:
            self._sample()
        return StepReport(self.t, self.status, self.y, self.positions)
