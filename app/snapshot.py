"""The immutable snapshot the session loop publishes each controller period.

The session loop is the only writer of the running state; after every period it publishes one
``Snapshot``: the period's :class:`controllers.closed_loop.Sample` of each source, the references,
health and the console's state. The dashboard draws the latest one, the recorder logs every one.
Nothing in a snapshot is mutated after publication (arrays are copies, flagged read-only).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controllers.closed_loop import Sample


@dataclass(frozen=True)
class Health:
    """Loop and link health for the status line."""

    rtf: float = 0.0
    """Achieved real-time factor over the last second."""
    missed: int = 0
    """Controller deadlines missed since start."""
    clients: int = 0
    packet_rate: float = 0.0
    """Accepted telemetry packets in the last second."""
    packet_loss: float = 0.0
    """Fraction of the telemetry lost over the last second."""
    latency_ms: float = 0.0
    stale: bool = False
    dropped: int = 0
    """Telemetry datagrams dropped since the start (every reason)."""
    lost: int = 0
    """Telemetry packets lost since the start (sequence numbers never accepted)."""
    dropped_by: tuple = ()
    """The drop reasons seen, most frequent first, as (reason, count) pairs."""
    mocap: str = ""
    """The motion-capture source's status line (hardware mode with ``--mocap``), '' without."""
    recorder: str = ""
    accepted: int = 0
    """Hardware mode: telemetry packets accepted since the start."""
    logged: int = 0
    """Hardware mode: telemetry packets handed to the recorder since the start."""


@dataclass(frozen=True)
class UpdateStatus:
    """Hardware mode: the latest controller update or rollback the console sent, as the robot's
    telemetry reports it (``app.link.update``)."""

    kind: str
    """``update`` or ``rollback``."""
    update_id: int
    """The update's id (a rollback's: the controller it leaves)."""
    id_hex: str
    """The id as 16 hex digits (the first of the blob's SHA-256)."""
    transfer: int
    label: str
    """What the sender called it ('' if nothing)."""
    state: str
    """``pending``, ``in force``, ``refused``, ``rolled back`` or ``timed out``."""
    reason: str
    """Why refused or rolled back (``app.link.protocol.UPDATE_REASONS``), '' otherwise."""
    chunks_acked: int
    chunks_total: int
    """Chunks the robot acknowledged, of all (0 and 0 for a rollback)."""
    started_at: float
    """Console time of the send [s]."""
    elapsed_s: float
    """From the send to the telemetry that reported the outcome (so far, while pending) [s]."""
    robot_time: float | None
    """The robot's time of the swap (or of the rollback) [s, robot clock]; ``None`` before."""
    message: str
    """One line for the status bar."""


@dataclass(frozen=True)
class Snapshot:
    """Everything the dashboard and recorder need about one controller period."""

    k: int
    t: float
    """The period's start [s] (session time: simulated time, or the robot's run in hardware
    mode)."""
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
    mocap: np.ndarray | None = None
    """The latest motion-capture pose of the rigid body followed (earth-frame x, y, z, phi,
    theta, psi; ``app.mocap.source``), while poses arrive; ``None`` otherwise."""
    targets: np.ndarray | None = None
    """Teleop targets (xdot, ydot [m/s], psi [rad]) the references are moving toward."""
    driver: int | None = None
    """The client id holding the driver role, if any."""
    deadman_required: bool = False
    deadman_held: bool = False
    """The driver holds "Hold to drive"."""
    deadman_max_gap_s: float = 0.0
    """The largest gap between two deadman heartbeats of the current (or last) hold [s]."""
    gate: str = ""
    """Why the velocity references are gated ('deadman released', 'deadman heartbeat lost',
    'deadman not held', 'link stale'), '' while they apply."""
    metrics: dict | None = None
    """Metrics of the last finished thesis step test (controllers.metrics)."""
    metrics_axis: str | None = None
    resets: int = 0
    """Counts resets (the dashboard clears its trail and plots when it changes)."""
    rate: float = 1.0
    noise: bool = False
    ovality: bool = False
    camera_loss: float = 0.0
    """The simulated camera link's packet loss rate (0 .. 1)."""
    design_errors: dict | None = None
    """Reason of the last refused design per controller ('lqg', 'pid'), if any."""
    design_info: dict | None = None
    """Largest |z| and design time per controller."""
    swaps: int = 0
    """Redesigns swapped in so far (sim mode)."""
    last_swap_ms: float = float("nan")
    """Latency of the latest one: from the weight change to the controller running [ms]."""
    plant: str = ""
    """The simulated plant's profile (sim mode; the shadow's in hardware mode)."""
    plants: tuple[str, ...] = ()
    """The plants the console can switch between (sim mode)."""
    targets_rev: int = 0
    """The teleop targets' revision (``Teleop.revision``): it changes when the session changed
    them itself, and only then are they written back to the sliders."""
    update: UpdateStatus | None = None
    """Hardware mode: the latest controller update or rollback sent (``None`` before any)."""
    controller_id: int = 0
    """Hardware mode: the id of the controller in force on the robot (0: its built-in one)."""
    controller_since: float | None = None
    """Hardware mode: the robot's time of the first period that controller ran [s]."""
    refused: str = ""
    """Hardware mode: why the console refused the robot and stopped commanding it (an
    unauthenticated link to a robot that is not simulated), '' otherwise; ``rada hardware``
    then exits 2 with this line."""
    script: object | None = None
    """The step test's (or scripted run's) state: ``app.console.teleop.ScriptStatus`` (waiting,
    running with its progress, done, or aborted and why), ``None`` before any."""
    input_source: str = ""
    """'keyboard' or 'gamepad' while the driver's keys or sticks command the velocities, ''
    otherwise."""
    input_pad: str = ""
    """The name of the driver's gamepad ('' without one)."""
