"""One period of the robot as every source reports it (:class:`Sample`), and the read-only
arrays it holds (:func:`frozen`).

A simulation (``controllers.closed_loop``), the shadow simulation, the robot's telemetry
(``app.link.protocol``), a recording and a log all speak in samples. They live apart from the
closed loop, whose compiled kernels take numba to import, so that what only reads or forwards
samples (the link, the logs, the command line) starts without it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Sample:
    """One source's view of the robot over one period (a simulation, the shadow simulation or
    the robot's telemetry).

    Attributes
    ----------
    t : float
        The period's start [s].
    y : ndarray, shape (5,)
        Measured outputs (phi, theta, psi [rad], xdot, ydot [m/s]), eq. 6.10.
    positions : ndarray, shape (2,)
        Measured x, y [m].
    U : ndarray, shape (5,)
        Commands U (u_phi, u_theta, u_psi, u_x, u_y), eq. 6.2 [PWM].
    motors : ndarray, shape (8,)
        Motor commands after mixing (u1..u4, uw1..uw4), eq. 3.37 [PWM].
    state : ndarray, shape (18,) or None
        The plant's full state (``rada_model.names.State``) for a simulation; ``None`` for the
        real robot, which reports only what it measures.
    batteries : ndarray, shape (2,) or None
        (V_quad, V_bat) [V].
    status : str
        ``'ok'``, ``'fallen'`` or ``'diverged'`` (the robot: ``'ok'`` or ``'fallen'``).
    """

    t: float
    y: np.ndarray
    positions: np.ndarray
    U: np.ndarray
    motors: np.ndarray
    state: np.ndarray | None = None
    batteries: np.ndarray | None = None
    status: str = "ok"


def frozen(a) -> np.ndarray:
    """A read-only float copy (what a published sample holds)."""
    arr = np.array(a, dtype=float)
    arr.setflags(write=False)
    return arr


__all__ = ["Sample", "frozen"]
