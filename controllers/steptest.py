"""The thesis's step test (chapters 5.5, 6.3, 7.2.1, 7.4) on the full nonlinear simulator.

The velocity reference of one axis steps 0 -> 0.35 m/s at t = 1 s and back to 0 at t = 11 s;
the run ends at t = 20 s; the other references are zero. The controllers run at 100 Hz on the
camera-like measurements (velocities by differencing), with motor dynamics, saturation, dead
zone, the sign offset and C_t = 100 in the plant.

:class:`StepScript` is the one definition of that reference sequence: ``rada scenario`` runs it
here, the console's "Thesis step" buttons (``app.console.teleop``) and scripted runs on the robot
play it period by period. The controllers are those of ``controllers.registry`` (role
``scenario``): ``pid``, ``lqg``, ``lqg-split``, ``lqg-pendulum-openloop`` (the pendulum LQG with the
open-loop wheel command 26880 while the reference is non-zero, chapter 7.2.1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controllers import registry
from controllers.closed_loop import ClosedLoop
from controllers.metrics import step_metrics
from rada_model.names import AXIS_COLUMNS, N_STATE
from rada_model.parameters import Params
from rada_model.simulator import CameraConfig, SimConfig, Simulator

AXES = ("x", "y")
V_STEP = 0.35  # m/s
T_STEP, T_STOP, T_END = 1.0, 11.0, 20.0


@dataclass(frozen=True)
class StepScript:
    """The thesis's step test on one axis, by controller period.

    Attributes
    ----------
    axis : str
        ``'x'`` or ``'y'``.
    dt : float
        The controller period [s].
    """

    axis: str
    dt: float = 0.01

    def __post_init__(self):
        if self.axis not in AXES:
            raise ValueError(f"unknown axis {self.axis!r}; choose x or y")

    @property
    def periods(self) -> int:
        """Periods in the whole test (20 s)."""
        return round(T_END / self.dt)

    @property
    def column(self) -> int:
        """The reference's column (``Output.XDOT`` or ``Output.YDOT``)."""
        return AXIS_COLUMNS[self.axis][0]

    def velocity(self, k: int) -> float:
        """The velocity reference of period ``k`` (0 before the start) [m/s]."""
        return V_STEP if round(T_STEP / self.dt) <= k < round(T_STOP / self.dt) else 0.0

    def done(self, k: int) -> bool:
        """Period ``k`` is past the end of the test."""
        return k >= self.periods

    def references(self) -> np.ndarray:
        """(periods, 5) references of the whole test."""
        refs = np.zeros((self.periods, 5))
        refs[:, self.column] = [self.velocity(k) for k in range(self.periods)]
        return refs

    def metrics(self, t: np.ndarray, y: np.ndarray) -> dict:
        """The step metrics of a run: ``t`` [s] from the test's start, ``y`` (n, 5) outputs."""
        vel, ang = AXIS_COLUMNS[self.axis]
        return step_metrics(t, y[:, vel], y[:, ang], T_STEP, T_STOP, V_STEP)


def thesis_references(axis: str, dt: float = 0.01) -> np.ndarray:
    """(periods, 5) references of the step test on ``axis``."""
    return StepScript(axis, dt).references()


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
                  seed: int = 0, weights: dict | None = None, on_step=None,
                  plant: Params | None = None, batteries=None) -> ScenarioResult:
    """Run the step test and compute its metrics.

    Parameters
    ----------
    controller : str or runtime controller
        A registry name with the ``scenario`` role, or a runtime controller built already.
    axis : str
        ``'x'`` or ``'y'``.
    params : Params
        The design model of the controller (the thesis's Table 4.5).
    config, camera, seed
        The plant's integration, camera and noise seed.
    weights : dict, optional
        LQG weights (``lqg``) or PID gains (``pid``).
    on_step : callable, optional
        ``on_step(sample, refs)`` once per period with the period's
        :class:`controllers.closed_loop.Sample` (how a recorder sees the run).
    plant : Params, optional
        The simulated robot, if it differs from the design model (a profile).
    batteries : array_like, optional
        (periods, 2) true (V_quad, V_bat) of every period (a profile's sagging batteries);
        default the plant's nominal voltages throughout.
    """
    script = StepScript(axis, config.dt)
    if isinstance(controller, str):
        ctrl = registry.build(controller, params, weights, role="scenario")
    else:
        ctrl, controller = controller, controller.name
    loop = ClosedLoop(ctrl, Simulator(plant or params, config, camera, seed))
    refs = script.references()
    n = refs.shape[0]
    bat = None if batteries is None else np.asarray(batteries, dtype=float)
    if bat is not None and bat.shape != (n, 2):
        raise ValueError(f"batteries must be ({n}, 2) for the step test, got {bat.shape}")
    ys, us, ms, ss = (np.zeros((n, 5)), np.zeros((n, 5)), np.zeros((n, 8)),
                      np.zeros((n, N_STATE)))
    k_done = n
    for k in range(n):
        s = loop.step(refs[k], None if bat is None else bat[k])
        ys[k], us[k], ms[k], ss[k] = s.y, s.U, s.motors, s.state
        if on_step is not None:
            on_step(s, refs[k])
        if not loop.ok:
            k_done = k + 1
            break
    t = np.arange(k_done) * config.dt
    return ScenarioResult(controller, axis, t, ys[:k_done], us[:k_done], ms[:k_done],
                          ss[:k_done], refs[:k_done], loop.plant.status,
                          script.metrics(t, ys[:k_done]))
