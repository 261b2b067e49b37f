"""The thesis's step test (chapters 5.5, 6.3, 7.2.1, 7.4) on the full nonlinear simulator.

The velocity reference of one axis steps 0 -> 0.35 m/s at t = 1 s and back to 0 at t = 11 s;
the run ends at t = 20 s; the other references are zero. The controllers run at 100 Hz on the
camera-like measurements (velocities by differencing), with motor dynamics, saturation, dead
zone, the sign offset and C_t = 100 in the plant.

Controllers:

* ``pid``: the PID set of chapter 5 with the mixing of eq. 5.1;
* ``lqg``: the full-system LQG of chapter 6 (eq. 3.37 mixing);
* ``lqg-split``: the pendulum and ground-robot LQGs together (chapter 7.4);
* ``lqg-pendulum-openloop``: the pendulum LQG with the open-loop wheel command 26880 while the
  reference is non-zero (chapter 7.2.1): the wheels of the axis get +-26880 after mixing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controllers import lqg
from controllers.metrics import step_metrics
from controllers.mixing import Mixer
from controllers.pid import PIDSet
from rada_model.names import N_STATE, U, Yo
from rada_model.parameters import Params
from rada_model.simulator import CameraConfig, SimConfig, Simulator

SCENARIO_CONTROLLERS = ("pid", "lqg", "lqg-split", "lqg-pendulum-openloop")
AXES = ("x", "y")
V_STEP = 0.35  # m/s
T_STEP, T_STOP, T_END = 1.0, 11.0, 20.0
OPEN_LOOP_WHEEL = 26880.0  # chapter 7.2.1


def build_controller(name: str, params: Params, weights: dict | None = None,
                     pid_gains=None, anti_windup: str = "none"):
    """The runtime controller ``name`` ('pid', 'lqg', 'lqg-split', 'lqg-pendulum-openloop')."""
    if name == "pid":
        return PIDSet.for_params(params, pid_gains, anti_windup=anti_windup)
    if name == "lqg":
        return lqg.runtime(lqg.design(params, "lqg", weights))
    if name in ("lqg-split", "lqg-pendulum-openloop"):
        pen = lqg.design(params, "lqg-pendulum")
        if name == "lqg-pendulum-openloop":
            return lqg.runtime(pen, name=name)
        return lqg.runtime(pen, lqg.design(params, "lqg-bot"), name=name)
    raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(SCENARIO_CONTROLLERS)}")


def thesis_references(axis: str, dt: float = 0.01) -> np.ndarray:
    """(periods, 5) references of the step test on ``axis``."""
    if axis not in AXES:
        raise ValueError(f"unknown axis {axis!r}; choose x or y")
    t = np.arange(round(T_END / dt)) * dt
    refs = np.zeros((t.size, 5))
    col = Yo.XDOT if axis == "x" else Yo.YDOT
    refs[(t >= T_STEP - 1e-9) & (t < T_STOP - 1e-9), col] = V_STEP
    return refs


def open_loop_feedforward(refs: np.ndarray, params: Params) -> np.ndarray:
    """U feedforward giving each wheel of the moving axis +-26880 after the eq. 3.37 mixing
    (whose sign offset adds ``6656 sign(ref)``)."""
    uff = np.zeros_like(refs)
    for col, ucol in ((Yo.XDOT, U.X), (Yo.YDOT, U.Y)):
        sgn = np.sign(refs[:, col])
        uff[:, ucol] = sgn * (OPEN_LOOP_WHEEL - params.u_sign_offset)
    return uff


@dataclass
class ScenarioResult:
    controller: str
    axis: str
    t: np.ndarray
    y: np.ndarray
    """Camera measurements (phi, theta, psi, xdot, ydot) per period."""
    u: np.ndarray
    """Commands U per period."""
    motors: np.ndarray
    """The eight motor commands per period."""
    states: np.ndarray
    refs: np.ndarray
    status: str
    metrics: dict

    def to_json(self) -> dict:
        return {"controller": self.controller, "axis": self.axis, "status": self.status,
                "metrics": self.metrics}


def run_step_test(controller: str, axis: str, params: Params,
                  config: SimConfig = SimConfig(), camera: CameraConfig = CameraConfig(),
                  seed: int = 0, weights: dict | None = None, on_step=None) -> ScenarioResult:
    """Run the step test and compute its metrics.

    ``on_step(t, y, positions, U, motors, state, refs)``, if given, is called once per period
    with plain arrays (how a recorder sees the run).
    """
    ctrl = build_controller(controller, params, weights)
    refs = thesis_references(axis, config.dt)
    uff = (open_loop_feedforward(refs, params) if controller == "lqg-pendulum-openloop"
           else np.zeros_like(refs))
    mixer = Mixer.for_params(params, ctrl.mixing)
    sim = Simulator(params, config, camera, seed)
    n = refs.shape[0]
    ys, us, ms, ss = (np.zeros((n, 5)), np.zeros((n, 5)), np.zeros((n, 8)),
                      np.zeros((n, N_STATE)))
    z = ctrl.initial_state()
    k_done = n
    for k in range(n):
        y = sim.y
        z, Uc = ctrl.step(z, refs[k], y)
        Uc = Uc + uff[k]
        motors = mixer(Uc, y, refs[k])
        ys[k], us[k], ms[k], ss[k] = y, Uc, motors, sim.state
        if on_step is not None:
            on_step(sim.t, y, sim.positions, Uc, motors, sim.state.copy(), refs[k])
        if sim.step(motors).status != "ok":
            k_done = k + 1
            break
    t = np.arange(k_done) * config.dt
    vel_col, ang_col = (Yo.XDOT, Yo.THETA) if axis == "x" else (Yo.YDOT, Yo.PHI)
    metrics = step_metrics(t, ys[:k_done, vel_col], ys[:k_done, ang_col], T_STEP, T_STOP, V_STEP)
    return ScenarioResult(controller, axis, t, ys[:k_done], us[:k_done], ms[:k_done],
                          ss[:k_done], refs[:k_done], sim.status, metrics)
