"""Scripted reference sequences: the thesis's step tests and an identification sequence.

``rada hardware --scenario NAME`` plays one on the robot link, headless, and exits when it is
done (``docs/profiles.md``): ``step-x`` and ``step-y`` are the thesis's step test
(:class:`controllers.steptest.StepScript`), ``excite`` is :class:`ExciteScript`, a sequence for
``rada calibrate``. A script gives, per controller period ``k``, the teleop targets; the teleop
component (``app.console.teleop``) plays it: the velocity references step with it (no rate
limit), the yaw reference follows it at the teleop's yaw rate limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers.steptest import StepScript
from rada_model.names import Output

EXCITE_SEGMENTS = (
    # (start [s], xdot [m/s], ydot [m/s], yaw [deg] relative to the heading at the start)
    (0.0, 0.0, 0.0, 0.0),
    (2.0, 0.25, 0.25, 0.0), (6.0, 0.0, 0.0, 0.0), (9.0, -0.25, -0.25, 0.0), (13.0, 0.0, 0.0, 0.0),
    (16.0, 0.25, -0.25, 0.0), (20.0, 0.0, 0.0, 0.0), (23.0, -0.25, 0.25, 0.0),
    (27.0, 0.0, 0.0, 0.0),
    (30.0, 0.0, 0.0, 30.0), (34.0, 0.0, 0.0, 0.0), (38.0, 0.0, 0.0, -30.0), (42.0, 0.0, 0.0, 0.0),
    (46.0, 0.15, 0.15, 0.0), (49.0, 0.0, 0.0, 0.0), (51.0, 0.15, -0.15, 0.0),
    (54.0, 0.0, 0.0, 0.0),
)
"""The identification sequence: 2 s at rest; steps along the four diagonals at 0.25 m/s on each
axis (0.35 m/s, the thesis's step speed, along the diagonal; 4 s moving, 3 s to settle), so that
all four wheels turn at once; yaw steps of +-30 deg (4 s each way); smaller diagonal steps of
0.15 m/s on each axis (a second amplitude separates the friction and dead zone, which do not
grow with the command, from the wheel gain, which does); rest to the end (60 s). Velocities are
zero whenever the heading is off its start, so that the robot-frame PID set's compiled replay
(exact at yaw 0) stays exact.

Why diagonals: driven along one axis, the other axis's two wheels stand with their commands at
the dead zone's edge, where whether a wheel breaks free in a given period depends on the wheel
parameters exactly; a log fit then has the truth in a narrow pit of its cost and lands off it
along the wheel parameters' shared valley (``docs/reality.md``, "Calibration from logs"). Along
a diagonal every wheel turns and none stands at that edge."""
EXCITE_END_S = 60.0


@dataclass(frozen=True)
class ExciteScript:
    """The identification sequence :data:`EXCITE_SEGMENTS`, by controller period.

    Attributes
    ----------
    dt : float
        The controller period [s].
    """

    dt: float = 0.01
    name = "excite"
    axis = None

    @property
    def periods(self) -> int:
        """Periods of the whole sequence (60 s)."""
        return round(EXCITE_END_S / self.dt)

    def targets(self, k: int) -> tuple[float, float, float]:
        """(xdot [m/s], ydot [m/s], yaw offset [rad]) of period ``k``."""
        t = k * self.dt + 1e-9
        seg = EXCITE_SEGMENTS[0]
        for s in EXCITE_SEGMENTS:
            if s[0] <= t:
                seg = s
        return seg[1], seg[2], math.radians(seg[3])

    def done(self, k: int) -> bool:
        """Period ``k`` is past the end of the sequence."""
        return k >= self.periods

    def references(self) -> np.ndarray:
        """(periods, 5) references, the yaw as a step (the teleop rate-limits it)."""
        refs = np.zeros((self.periods, 5))
        for k in range(self.periods):
            xd, yd, yaw = self.targets(k)
            refs[k, Output.XDOT], refs[k, Output.YDOT], refs[k, Output.PSI] = xd, yd, yaw
        return refs


SCENARIOS = ("step-x", "step-y", "excite")
"""The scripted runs of ``rada hardware --scenario``."""


def scenario_script(name: str, dt: float = 0.01) -> StepScript | ExciteScript:
    """The script called ``name`` (one of :data:`SCENARIOS`).

    Raises
    ------
    ValueError
        For an unknown name.
    """
    if name == "excite":
        return ExciteScript(dt)
    if name in ("step-x", "step-y"):
        return StepScript(name[-1], dt)
    raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")
