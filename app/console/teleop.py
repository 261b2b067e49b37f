"""Teleop: the references a driver sets, their limits, the driver role, the deadman, stop on
disconnect and the thesis's step-test script, as one pure component.

A :class:`Teleop` has no thread, no clock and no I/O: :meth:`Teleop.apply` takes a command and
the time it is applied, :meth:`Teleop.tick` advances one controller period and returns the five
references in force. So the rules (the class's docstring) are tested tick by tick with a
made-up clock, and the simulator session and the hardware session each own one, the same.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from app.console import commands as cm
from controllers.steptest import StepScript
from rada_model.names import Output

V_MAX = 0.5
"""Teleop velocity limit [m/s]."""
YAW_MAX = math.pi
"""Teleop yaw limit [rad]."""
ACCEL_LIMIT = 1.0
"""Rate limit of the velocity references toward non-zero targets [m/s^2]."""
STOP_DECEL = 2.5
"""Rate limit toward zero velocity targets (Stop, a disconnected driver) [m/s^2]: 0.5 m/s to 0
in 0.2 s."""
YAW_RATE_LIMIT = math.radians(90.0)
"""Rate limit of the yaw reference [rad/s]."""
HOLD_HZ = 20.0
"""The browser's deadman heartbeat rate while "Hold to drive" is held [Hz]."""
HOLD_TIMEOUT_S = 0.95
"""The page's heartbeats missing this long end the hold [s]: above the largest gap between the
heartbeats of a button held without a break on a page rendering its scene in software (so a
continuous hold never stops and starts the robot), below the 1 s of a throttled background tab's
timers (so such a tab never keeps a hold alive). A lost connection is caught sooner, by
``app.console.liveness``. Heartbeat gaps: ``docs/measurements.md``, "The deadman"."""

AXIS_INDEX = {"x": 0, "y": 1, "yaw": 2}
AXIS_LIMIT = {"x": V_MAX, "y": V_MAX, "yaw": YAW_MAX}
AXIS_UNIT = {"x": "m/s", "y": "m/s", "yaw": "rad"}
GATE_RELEASED = "deadman released"
GATE_LOST = "deadman heartbeat lost"
GATE_NOT_HELD = "deadman not held"
GATE_STALE = "link stale"


def clamp_reference(axis: str, value: float) -> tuple[float, str]:
    """The reference clamped to its limit, and a message if it had to be.

    Raises
    ------
    ValueError
        For an unknown axis.
    """
    if axis not in AXIS_INDEX:
        raise ValueError(f"unknown reference axis {axis!r}")
    v = float(value)
    if not math.isfinite(v):
        return 0.0, f"{axis} reference {value!r} is not a number: set to 0"
    lim = AXIS_LIMIT[axis]
    if abs(v) > lim:
        c = math.copysign(lim, v)
        return c, f"{axis} reference {v:.3g} {AXIS_UNIT[axis]} clamped to {c:.3g}"
    return v, ""


class Teleop:
    """The teleop component.

    Rules:

    * **Targets and references.** A driver sets targets (x, y velocity [m/s, earth frame], yaw
      [rad]); they are clamped to +-:data:`V_MAX` and +-pi (and said so). The references in force
      follow the targets at :data:`ACCEL_LIMIT` (velocities) and :data:`YAW_RATE_LIMIT`, and go to
      zero velocity at :data:`STOP_DECEL`.
    * **Driver role.** The first client that sets a reference (or holds the deadman, or starts a
      step test) drives; the others watch until it releases control or disconnects. Anything from a
      client that has disconnected is ignored.
    * **Stop on disconnect.** The driving client's disconnection, Stop and Release control set the
      velocity targets to zero and hold the current heading.
    * **The deadman** (where required: always with the real robot, optionally in simulation). "Hold
      to drive" sends a heartbeat at :data:`HOLD_HZ` while held and a release event when let go. The
      velocity references apply only while it is held; otherwise they are zero (a step, as the
      thesis's stop test), the heading is held and the targets are kept. It stops being held

      - at once when it is let go (the release event), and
      - when the driver's connection is lost (``commands.ClientLost``, from the console's websocket
        pings: within 0.35 s of the last answer) or closes (``ClientGone``: a closed tab, a killed
        browser), and
      - when the page's heartbeats stop coming for :data:`HOLD_TIMEOUT_S` (a page whose timers are
        throttled in a background tab, a window that lost the pointer).

      After a loss the deadman must be let go and pressed again: a late or throttled heartbeat never
      re-engages it.

      Pressing again ramps the references back toward the targets at :data:`ACCEL_LIMIT`.

      ``gate`` says why the references are gated: ``"deadman released"``, ``"deadman heartbeat
      lost"``, ``"deadman not held"`` or ``"link stale"`` (the hardware session's telemetry).
    * **Step test.** :class:`controllers.steptest.StepScript` played period by period: the
      references of its axis step as the thesis's test does (no rate limit). The simulator session
      starts it from rest; the hardware session waits until the robot has settled (``settled`` of
      :meth:`tick`). Where the deadman is required and ``scripts_need_deadman`` is set (a real
      robot), the script's references are gated like any others.

    Parameters
    ----------
    dt : float
        The controller period [s] (the references' rate limits act per period).
    deadman_required : bool
        Gate the velocity references on the deadman.
    scripts_need_deadman : bool
        A running step test is gated by the deadman too (the real robot); otherwise a script
        runs without it.
    say : callable, optional
        ``say(text)`` for messages to the status line.
    """

    def __init__(self, dt: float = 0.01, deadman_required: bool = False,
                 scripts_need_deadman: bool = False, say: Callable[[str], None] | None = None):
        self.dt = float(dt)
        self.deadman_required = bool(deadman_required)
        self.scripts_need_deadman = bool(scripts_need_deadman)
        self._say = say or (lambda text: None)
        self.target = np.zeros(3)
        """Targets (xdot [m/s], ydot [m/s], yaw [rad])."""
        self.value = np.zeros(3)
        """References in force (xdot, ydot, yaw)."""
        self.revision = 0
        """Counts the changes of the targets that the browser did not make itself (a clamp, a
        refused or nudged reference, Stop, a stop by the session, a script's step): the
        dashboard writes the targets back to its sliders only when this changes, never to echo
        a value a slider sent (that would move a slider back under a user still moving it)."""
        self.driver: int | None = None
        self.gone: set[int] = set()
        self.held = False
        """The deadman is held."""
        self.last_heartbeat = -math.inf
        self.needs_release = False
        """Heartbeats were lost: the deadman must be let go and pressed again."""
        self.max_gap = 0.0
        """The largest gap between two heartbeats of the current (or last) hold [s]."""
        self.gate = ""
        """Why the velocity references are gated now ('' while they apply)."""
        self.script: StepScript | None = None
        self.script_k = 0
        """Periods of the running script played so far."""
        self.script_waiting = False
        """The script waits for the robot to settle before it starts."""
        self.finished: StepScript | None = None
        """The script that ended at the last tick (for the session's metrics), else None."""
        self.script_yaw0 = 0.0
        """The heading when the running script started (its yaw targets are relative)."""

    # ---------------------------------------------------------------- commands
    def apply(self, cmd: cm.Command, now: float) -> bool:
        """Apply a teleop command at time ``now`` [s]; returns whether it took effect.

        Parameters
        ----------
        cmd : Command
            One of ``commands.TELEOP_COMMANDS``.
        now : float
            The console's clock (the deadman's time base, wall-clock seconds).
        """
        before = self.target.copy()
        took = self._apply(cmd, now)
        as_sent = (took and isinstance(cmd, cm.SetReference) and cmd.axis in AXIS_INDEX
                   and self.target[AXIS_INDEX[cmd.axis]] == cmd.value)
        refused = not took and isinstance(cmd, cm.SetReference | cm.NudgeReference)
        if refused or (not as_sent and not np.array_equal(before, self.target)):
            self.revision += 1
        return took

    def _apply(self, cmd: cm.Command, now: float) -> bool:
        cid = cmd.client_id
        if cid is not None and cid in self.gone:
            return False  # a late command from a browser that has disconnected
        if isinstance(cmd, cm.ClientGone):
            if cid is None:
                return False
            self.gone.add(cid)
            if cid == self.driver:
                self.driver = None
                self.held = False
                self._stop(f"driving client {cid} disconnected: stopped")
            return True
        if isinstance(cmd, cm.ClientLost):
            if cid is None or cid != self.driver:
                return False
            if self.held:
                self.held = False
                self.needs_release = True
            self._say(f"connection to the driving client {cid} lost: velocity references to "
                      "zero")
            return True
        if isinstance(cmd, cm.ClientBack):
            if cid is not None and cid == self.driver:
                self._say(f"client {cid} is back: press Hold to drive again")
            return cid == self.driver
        if isinstance(cmd, cm.HoldReleased):
            if cid is not None and cid != self.driver:
                return False
            self.held = False
            self.needs_release = False
            return True
        if isinstance(cmd, cm.ReleaseDriver):
            if cid is None or cid != self.driver:
                return False
            self.driver = None
            self.held = False
            self._stop("driver released control: references to zero")
            return True
        if not self._may_drive(cmd):
            return False
        if isinstance(cmd, cm.Hold):
            if self.needs_release:
                self._say("deadman: heartbeats were lost; let go of Hold to drive and press it "
                          "again")
                return False
            if self.held:
                self.max_gap = max(self.max_gap, now - self.last_heartbeat)
            else:
                self.max_gap = 0.0  # a new press
            self.held = True
            self.last_heartbeat = now
            return True
        if isinstance(cmd, cm.Stop):
            self._stop("stop: velocity references to zero")
            return True
        if isinstance(cmd, cm.SetReference | cm.NudgeReference):
            i = AXIS_INDEX.get(cmd.axis)
            if i is None:
                self._say(f"unknown reference axis {cmd.axis!r}")
                return False
            raw = cmd.value if isinstance(cmd, cm.SetReference) else self.target[i] + cmd.delta
            value, note = clamp_reference(cmd.axis, raw)
            self.target[i] = value
            self._end_script()
            self._say(note)
            return True
        if isinstance(cmd, cm.ThesisStep):
            try:
                script = StepScript(cmd.axis, self.dt)
            except ValueError as e:
                self._say(str(e))
                return False
            self.start_script(script, wait_until_settled=False)
            return True
        return False

    def start_script(self, script, wait_until_settled: bool) -> None:
        """Play ``script`` from the next tick (or from when ``settled`` turns true).

        ``script`` is a :class:`controllers.steptest.StepScript` (its axis's velocity) or any
        script with ``targets(k) -> (xdot, ydot, yaw offset)`` and ``done(k)``
        (``controllers.scripts``; the yaw relative to the heading when it starts)."""
        self.target[:2] = self.value[:2] = 0.0
        self.script, self.script_k, self.script_waiting = script, 0, wait_until_settled
        self.script_yaw0 = float(self.value[2])
        self.finished = None

    # ---------------------------------------------------------------- one period
    def tick(self, now: float, link_ok: bool = True, settled: bool = True) -> np.ndarray:
        """Advance one period at time ``now``; returns the references in force (5,).

        Parameters
        ----------
        now : float
            The console's clock [s] (as for :meth:`apply`).
        link_ok : bool
            False while the robot's telemetry is stale: teleop is disabled, the velocity
            targets go to zero.
        settled : bool
            The robot is at rest (a waiting step test starts once it is).
        """
        self.finished = None
        before = self.target.copy()
        if self.held and now - self.last_heartbeat > HOLD_TIMEOUT_S:
            self.held = False
            self.needs_release = True
            self._say("deadman heartbeat lost: velocity references to zero (let go and press "
                      "again to drive)")
        if not link_ok and (np.any(self.target[:2]) or self.script is not None):
            self._stop("telemetry stale: teleop disabled until packets return")
        self._play_script(settled)
        if not np.array_equal(before, self.target):
            self.revision += 1
        self.gate = self._gate(link_ok)
        target = self.target.copy()
        if self.gate:  # gated: zero velocity at once, heading held
            self.value[:2] = target[:2] = 0.0
            target[2] = self.value[2]
        stopping = not np.any(target[:2])
        lim = np.array([STOP_DECEL if stopping else ACCEL_LIMIT] * 2 + [YAW_RATE_LIMIT]) * self.dt
        if self.script is not None and not self.script_waiting and not self.gate:
            self.value[:2] = target[:2]  # the test's step, as the thesis ran it
        self.value += np.clip(target - self.value, -lim, lim)
        return self.references()

    def references(self) -> np.ndarray:
        """The references in force as the controller's Y_ref (phi, theta, psi, xdot, ydot)."""
        r = np.zeros(5)
        r[Output.XDOT], r[Output.YDOT], r[Output.PSI] = self.value
        return r

    # ---------------------------------------------------------------- internals
    def _gate(self, link_ok: bool) -> str:
        if not link_ok:
            return GATE_STALE
        exempt = self.script is not None and not self.scripts_need_deadman
        if not self.deadman_required or self.held or exempt:
            return ""
        if self.needs_release:
            return GATE_LOST
        return GATE_RELEASED if self.last_heartbeat > -math.inf else GATE_NOT_HELD

    def _play_script(self, settled: bool) -> None:
        script = self.script
        if script is None:
            return
        if self.script_waiting:
            if not settled:
                return
            self.script_waiting = False
            self.script_yaw0 = float(self.value[2])
            what = (f"thesis step test on {script.axis}" if isinstance(script, StepScript)
                    else f"scripted run {getattr(script, 'name', '')}")
            self._say(f"the robot has settled: {what} started")
        if isinstance(script, StepScript):
            self.target[AXIS_INDEX[script.axis]] = script.velocity(self.script_k)
        else:
            xd, yd, yaw = script.targets(self.script_k)
            self.target[:] = (xd, yd, self.script_yaw0 + yaw)
        self.script_k += 1
        if script.done(self.script_k):
            self.finished = script
            self._end_script()

    def _end_script(self) -> None:
        self.script = None
        self.script_waiting = False

    def _may_drive(self, cmd: cm.Command) -> bool:
        """Claim the driver role if free; refuse clients that are not the driver."""
        cid = cmd.client_id
        if cid is None or self.driver == cid:
            return True
        if self.driver is None:
            self.driver = cid
            return True
        self._say(f"client {cid} is watching: client {self.driver} is driving")
        return False

    def _stop(self, why: str) -> None:
        self.target[:2] = 0.0
        self.target[2] = self.value[2]  # stop turning: hold the current heading
        self._end_script()
        self._say(why)
