"""The commands a session applies between two periods (the only way anything changes it).

GUI callbacks, hotkeys and the designer thread build these and submit them; the session loop
applies them in order. ``client_id`` is the browser that sent it (``None``: the console itself).
Teleop's commands go to the session's :class:`app.console.teleop.Teleop`; the rest are the
session's own (some exist in simulation only: a hardware session refuses them, saying so).
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Command:
    """Base of every session command."""

    client_id: int | None = None


# ---------------------------------------------------------------------------- teleop
@dataclass(frozen=True)
class SetReference(Command):
    """Teleop target for ``'x'``, ``'y'`` (m/s, earth frame) or ``'yaw'`` (rad)."""

    axis: str = "x"
    value: float = 0.0


@dataclass(frozen=True)
class NudgeReference(Command):
    """Move a teleop target by ``delta`` (the hotkeys)."""

    axis: str = "x"
    delta: float = 0.0


@dataclass(frozen=True)
class Stop(Command):
    """Velocity targets to zero, heading held."""


@dataclass(frozen=True)
class Hold(Command):
    """A deadman heartbeat: the "Hold to drive" button is down (sent at ``HOLD_HZ``)."""


@dataclass(frozen=True)
class HoldReleased(Command):
    """The "Hold to drive" button was let go (pointer up)."""


@dataclass(frozen=True)
class ReleaseDriver(Command):
    """Give up the driver role."""


@dataclass(frozen=True)
class ClientGone(Command):
    """A browser disconnected."""


@dataclass(frozen=True)
class ClientLost(Command):
    """A browser's connection stopped answering (``app.console.liveness``)."""


@dataclass(frozen=True)
class ClientBack(Command):
    """A lost browser's connection answers again."""


@dataclass(frozen=True)
class ThesisStep(Command):
    """Run the thesis's step test on ``axis``."""

    axis: str = "x"


@dataclass(frozen=True)
class DriveInput(Command):
    """A page's raw input (``app.console.inputs``): the keys held (``KeyboardEvent.code``) and
    its gamepad's name, axes and buttons (empty without one). The teleop component turns it
    into references and the hold (``app.console.drive``). A page sends it on every change and,
    while a key or button is held, at ``HOLD_HZ`` (``seq`` counts its reports)."""

    keys: tuple[str, ...] = ()
    pad: str = ""
    axes: tuple[float, ...] = ()
    buttons: tuple[float, ...] = ()
    seq: int = 0


@dataclass(frozen=True)
class SetDriveConfig(Command):
    """The keyboard's and gamepad's settings (``app.console.drive.DriveConfig``)."""

    config: object = None


TELEOP_COMMANDS = (SetReference, NudgeReference, Stop, Hold, HoldReleased, ReleaseDriver,
                   ClientGone, ClientLost, ClientBack, ThesisStep, DriveInput, SetDriveConfig)


# ---------------------------------------------------------------------------- session
@dataclass(frozen=True)
class ClientsChanged(Command):
    """The number of connected browsers (for the status line)."""

    count: int = 0


@dataclass(frozen=True)
class SelectController(Command):
    """Switch to controller ``name`` (bumpless)."""

    name: str = "lqg"


@dataclass(frozen=True)
class RequestDesign(Command):
    """Redesign ``name`` (``lqg`` with a weights mapping, ``pid`` with a gains mapping,
    ``lqg-preview`` with its preview) off the loop: the sliders, their reset buttons, a loaded
    design file, accepted tuned weights. In simulation it changes the run (``DRIVER_ONLY``:
    the driver's, or the first client's, which takes the role); in hardware mode it makes the
    candidate to send: refused from a watcher while a client drives, claiming no role.
    ``requested_at`` (``time.perf_counter()``) starts the swap latency."""

    name: str = "lqg"
    data: object = None
    requested_at: float = 0.0


@dataclass(frozen=True)
class SwapDesign(Command):
    """A finished redesign (from the designer thread)."""

    name: str = "lqg"
    runtime: object = None
    info: dict = field(default_factory=dict)
    requested_at: float = 0.0
    data: object = None
    """The weights or gains it was designed with (``None``: the thesis's)."""


@dataclass(frozen=True)
class DesignAnalysis(Command):
    """The margins and poles of a design swapped in (``controllers.margins.analyse``), computed
    after the swap; ``requested_at`` names the design (its ``SwapDesign``'s)."""

    name: str = "lqg"
    analysis: dict = field(default_factory=dict)
    requested_at: float = 0.0


@dataclass(frozen=True)
class DesignFailed(Command):
    """A refused redesign (the running controller stays)."""

    name: str = "lqg"
    reason: str = ""


@dataclass(frozen=True)
class Pause(Command):
    paused: bool = True


@dataclass(frozen=True)
class Reset(Command):
    """Back to rest (simulation) or restart the shadow simulation at the robot (hardware)."""


@dataclass(frozen=True)
class SetRate(Command):
    """The simulation's real-time factor."""

    rate: float = 1.0


@dataclass(frozen=True)
class PushMast(Command):
    """An impulse torque on the mast (``'pitch'`` or ``'roll'``) [N m]."""

    axis: str = "pitch"
    torque: float = 3.0


@dataclass(frozen=True)
class SetOvality(Command):
    on: bool = False


@dataclass(frozen=True)
class SetNoise(Command):
    on: bool = False


@dataclass(frozen=True)
class SetCameraLoss(Command):
    """The simulated camera link's packet loss rate, in [0, 1) (its burst length stays)."""

    loss: float = 0.0


@dataclass(frozen=True)
class RequireDeadman(Command):
    on: bool = True


@dataclass(frozen=True)
class RunScenario(Command):
    """A scripted run on the robot link (``controllers.scripts``: step-x, step-y, excite)."""

    name: str = "step-x"


@dataclass(frozen=True)
class SelectPlant(Command):
    """The simulated plant: one of the session's profiles by its label (a reset)."""

    name: str = "ideal"


@dataclass(frozen=True)
class SendController(Command):
    """Hardware mode: send a controller to the robot (``blob``: ``controllers.onboard``'s bytes
    of it, e.g. ``encode_blob(registry.build(...))``); ``label`` names it in the messages. Only
    the driver (or the console itself, ``client_id`` None) may send; one transfer at a time."""

    blob: bytes = b""
    label: str = ""
    data: object = None
    """The weights or gains it was designed with, if known (for the recording)."""


@dataclass(frozen=True)
class SendDesign(Command):
    """Hardware mode: send the candidate design of ``name`` (``lqg`` or ``pid``) of revision
    ``rev`` (``Snapshot.design_info``), the one the browser checked; a newer one is not sent.
    As :class:`SendController`: only the driver, one transfer at a time."""

    name: str = "lqg"
    rev: int = 0
    label: str = ""


@dataclass(frozen=True)
class RollbackController(Command):
    """Hardware mode: ask the robot to return to the controller before the one in force."""


SIMULATION_ONLY = (SelectController, SwapDesign, DesignAnalysis, DesignFailed, Pause, SetRate,
                   PushMast,
                   SetOvality, SetNoise, RequireDeadman, SelectPlant, SetCameraLoss)
"""What a hardware session refuses: nothing of the simulation's tuning reaches the robot."""
DRIVER_ONLY = (SelectController, Pause, Reset, SetRate, PushMast, SetOvality, SetNoise,
               SelectPlant, RequireDeadman, SetCameraLoss, RequestDesign)
"""What changes the run in simulation, and so, as in hardware mode, only the driver may send
(a client with no driver in the session claims the role by it); the console itself (no
client) may always."""
