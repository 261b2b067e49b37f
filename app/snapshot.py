"""The immutable snapshot the session loop publishes each controller period.

The session loop is the only writer of the running state; after every period it publishes one
``Snapshot``. The dashboard draws the latest one, the recorder logs every one. Nothing in a
snapshot is mutated after publication (arrays are copies, flagged read-only).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def frozen(a) -> np.ndarray:
    """A read-only float copy."""
    arr = np.array(a, dtype=float)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Sample:
    """One source's view of the robot at one instant (simulator, shadow simulation or robot).

    ``state`` is the full 18-state of ``rada_model.names.S`` for a simulation, ``None`` for the
    real robot (which reports only what it measures).
    """

    t: float
    y: np.ndarray
    """Measured outputs (phi, theta, psi [rad], xdot, ydot [m/s]), eq. 6.10."""
    positions: np.ndarray
    """Measured x, y [m]."""
    U: np.ndarray
    """Commands U (u_phi, u_theta, u_psi, u_x, u_y), eq. 6.2."""
    motors: np.ndarray
    """Eight motor commands (u1..u4, uw1..uw4) after mixing, eq. 3.37."""
    state: np.ndarray | None = None
    batteries: np.ndarray | None = None
    """(V_quad, V_bat) [V]."""
    status: str = "ok"


@dataclass(frozen=True)
class Health:
    """Loop and link health for the status line."""

    rtf: float = 0.0
    """Achieved real-time factor over the last second."""
    missed: int = 0
    """Controller deadlines missed since start."""
    clients: int = 0
    packet_rate: float = 0.0
    packet_loss: float = 0.0
    latency_ms: float = 0.0
    stale: bool = False
    dropped: int = 0
    recorder: str = ""


@dataclass(frozen=True)
class Snapshot:
    """Everything the dashboard and recorder need about one controller period."""

    k: int
    t: float
    mode: str
    """'sim' or 'hardware'."""
    controller: str
    refs: np.ndarray
    """References in force (phi, theta, psi, xdot, ydot), eq. 6.21's Y_ref."""
    main: Sample
    """The simulator (sim mode) or the real robot (hardware mode)."""
    shadow: Sample | None = None
    """The shadow simulation beside the real robot (hardware mode)."""
    paused: bool = False
    health: Health = field(default_factory=Health)
    design_time_ms: float = float("nan")
    max_pole: float = float("nan")
    message: str = ""
    robot_time: float | None = None
    targets: np.ndarray | None = None
    """Teleop targets (xdot, ydot [m/s], psi [rad]) the references are moving toward."""
    driver: int | None = None
    """The client id holding the driver role, if any."""
    deadman_required: bool = False
    metrics: dict | None = None
    """Metrics of the last finished thesis step test (controllers.metrics)."""
    metrics_axis: str | None = None
    resets: int = 0
    """Counts resets (the dashboard clears its trail and plots when it changes)."""
    rate: float = 1.0
    noise: bool = False
    ovality: bool = False
    design_errors: dict | None = None
    """Reason of the last refused design per controller ('lqg', 'pid'), if any."""
    design_info: dict | None = None
    """Largest |z| and design time per controller."""
    swaps: int = 0
    """Redesigns swapped in so far (sim mode)."""
    last_swap_ms: float = float("nan")
    """Latency of the latest one: from the weight change to the controller running [ms]."""
