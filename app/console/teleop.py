"""Teleop: the references a driver sets, their limits, the driver role, the deadman, stop on
disconnect, driving by keyboard and gamepad, and the thesis's step-test script, as one pure
component.

A :class:`Teleop` has no thread, no clock and no I/O: :meth:`Teleop.apply` takes a command and
the time it is applied, :meth:`Teleop.tick` advances one controller period and returns the five
references in force. So the rules (the class's docstring) are tested tick by tick with a
made-up clock, and the simulator session and the hardware session each own one, the same.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from app.console import commands as cm
from app.console.drive import Drive, DriveConfig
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
GATE_WHY = {GATE_RELEASED: "the deadman was released", GATE_LOST: "the deadman's heartbeats "
            "were lost", GATE_NOT_HELD: "the deadman was not held", GATE_STALE: "the telemetry "
            "went stale"}
"""A gate as the reason a script was aborted."""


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


@dataclass(frozen=True)
class ScriptStatus:
    """Where the step test (or a scripted run) is: for the console's progress and its truth."""

    state: str = ""
    """'' (none yet), 'waiting' (for the robot to settle, the deadman), 'running', 'done',
    'aborted'."""
    name: str = ""
    """What runs: 'thesis step test on x', 'scripted run excite'."""
    axis: str | None = None
    elapsed_s: float = 0.0
    """Script time played [s]."""
    total_s: float = 0.0
    """The script's length [s]."""
    reason: str = ""
    """Why it was aborted, or what it waits for."""


def script_name(script) -> str:
    if isinstance(script, StepScript):
        return f"thesis step test on {script.axis}"
    return f"scripted run {getattr(script, 'name', '')}".strip()


class Teleop:
    """The teleop component.

    Rules:

    * **Targets and references.** A driver sets targets (x, y velocity [m/s, earth frame], yaw
      [rad]); they are clamped to +-:data:`V_MAX` and +-pi (and said so). The references in force
      follow the targets at :data:`ACCEL_LIMIT` (velocities) and :data:`YAW_RATE_LIMIT`, and go to
      zero velocity at :data:`STOP_DECEL`.
    * **Driver role.** The first client that sets a reference (or holds the deadman, drives with its
      keyboard or gamepad, or starts a step test) drives; the others watch until it releases control
      or disconnects. Anything from a client that has disconnected is ignored; a watcher's idle page
      (no key held, its sticks at rest) is not even a request.
    * **Stop on disconnect.** The driving client's disconnection, Stop and Release control set the
      velocity targets to zero and hold the current heading.
    * **Keyboard and gamepad** (``commands.DriveInput``, raw input turned into a command by
      ``app.console.drive``): while keys are held or a stick is out of its dead band, the velocity
      targets are what they ask for and the heading target moves at the heading rate asked for
      (each period, while the references apply; clamped at +-pi); when everything is let go the
      velocity targets return to zero (heading kept). Such input that stops coming for
      :data:`HOLD_TIMEOUT_S` (a page that stalled with a key down) counts as let go.
    * **The deadman** (where required: always with the real robot, optionally in simulation).
      "Hold to drive" sends a heartbeat at :data:`HOLD_HZ` while held and a release event when let
      go; Space or the gamepad's enable button held do the same through the page's input reports
      (one hold, whichever holds it). The velocity references apply only while it is held;
      otherwise they are zero (a step, as the thesis's stop test), the heading is held and the
      targets are kept. It stops being held

      - at once when it is let go (the release event, the key or button reported up), and
      - when the driver's connection is lost (``commands.ClientLost``, from the console's websocket
        pings: within 0.35 s of the last answer) or closes (``ClientGone``: a closed tab, a killed
        browser), and
      - when the page's heartbeats stop coming for :data:`HOLD_TIMEOUT_S` (a page whose timers are
        throttled in a background tab, a window that lost the pointer).

      After a loss the deadman must be let go and pressed again: a late or throttled heartbeat
      never re-engages it.

      Pressing again ramps the references back toward the targets at :data:`ACCEL_LIMIT`.

      ``gate`` says why the references are gated: ``"deadman released"``, ``"deadman heartbeat
      lost"``, ``"deadman not held"`` or ``"link stale"`` (the hardware session's telemetry).
    * **Step test.** :class:`controllers.steptest.StepScript` played period by period: the
      references of its axis step as the thesis's test does (no rate limit). The simulator session
      starts it from rest; the hardware session waits until the robot has settled (``settled`` of
      :meth:`tick`) and, where the script needs the deadman, until it is held. Where the deadman is
      required and ``scripts_need_deadman`` is set (a real robot), the script's references are gated
      like any others, and a gate while it runs aborts it: its figures would not be the test's.
      Whatever ends a script early (a gate, Stop, a reference set by hand, the driver gone) aborts
      it, and :attr:`Teleop.script_status` says so, with the reason; a script that ran to its end is
      ``done``.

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
    drive : DriveConfig, optional
        The keyboard's and gamepad's settings (default ``DriveConfig()``).
    """

    def __init__(self, dt: float = 0.01, deadman_required: bool = False,
                 scripts_need_deadman: bool = False, say: Callable[[str], None] | None = None,
                 drive: DriveConfig | None = None):
        self.dt = float(dt)
        self.deadman_required = bool(deadman_required)
        self.scripts_need_deadman = bool(scripts_need_deadman)
        self._say = say or (lambda text: None)
        self.drive = drive if drive is not None else DriveConfig()
        self.target = np.zeros(3)
        """Targets (xdot [m/s], ydot [m/s], yaw [rad])."""
        self.value = np.zeros(3)
        """References in force (xdot, ydot, yaw)."""
        self.revision = 0
        """Counts the changes of the targets that the browser did not make itself (a clamp, a
        refused or nudged reference, Stop, a stop by the session, a script's step, the keyboard
        or gamepad): the dashboard writes the targets back to its sliders only when this
        changes, never to echo a value a slider sent (that would move a slider back under a
        user still moving it)."""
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
        self.script_status = ScriptStatus()
        """The latest script's state (waiting, running, done or aborted, and why)."""
        self.input = Drive()
        """What the driver's latest keyboard or gamepad report asked for."""
        self.input_active = False
        """The driver's keys or sticks command the velocity targets now."""
        self.input_hold = False
        """The driver's latest report held the deadman (Space, the enable button)."""
        self.last_input = -math.inf
        """When the driver's latest report came (the console's clock)."""
        self.input_pad = ""
        """The name of the driver's gamepad ('' without one)."""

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
        if isinstance(cmd, cm.SetDriveConfig):
            if isinstance(cmd.config, DriveConfig):
                self.drive = cmd.config
                return True
            self._say("teleop settings refused: not a DriveConfig")
            return False
        if isinstance(cmd, cm.ClientGone):
            if cid is None:
                return False
            self.gone.add(cid)
            if cid == self.driver:
                self.driver = None
                self.held = False
                self._stop(f"driving client {cid} disconnected: stopped",
                           "the driving client disconnected")
            return True
        if isinstance(cmd, cm.ClientLost):
            if cid is None or cid != self.driver:
                return False
            if self.held:
                self.held = False
                self.needs_release = True
            if self.input_active:
                self._input_released()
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
            self._stop("driver released control: references to zero",
                       "the driver released control")
            return True
        if isinstance(cmd, cm.DriveInput):
            return self._drive_input(cmd, now)
        if not self.claim(cmd):
            return False
        if isinstance(cmd, cm.Hold):
            return self._heartbeat(now)
        if isinstance(cmd, cm.Stop):
            self._stop("stop: velocity references to zero", "Stop was pressed")
            return True
        if isinstance(cmd, cm.SetReference | cm.NudgeReference):
            i = AXIS_INDEX.get(cmd.axis)
            if i is None:
                self._say(f"unknown reference axis {cmd.axis!r}")
                return False
            raw = cmd.value if isinstance(cmd, cm.SetReference) else self.target[i] + cmd.delta
            value, note = clamp_reference(cmd.axis, raw)
            self.target[i] = value
            self._end_script("a reference was set by hand")
            shown = math.degrees(value) if cmd.axis == "yaw" else value
            self._say(note or f"{cmd.axis} reference {shown:.3g} "
                              f"{'deg' if cmd.axis == 'yaw' else 'm/s'}")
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

    def _heartbeat(self, now: float) -> bool:
        """A deadman heartbeat (the button's, or an input report holding Space or the enable
        button)."""
        if self.needs_release:
            self._say("deadman: heartbeats were lost; let go (Hold to drive, Space or the "
                      "gamepad's enable button) and press again")
            return False
        if self.held:
            self.max_gap = max(self.max_gap, now - self.last_heartbeat)
        else:
            self.max_gap = 0.0  # a new press
        self.held = True
        self.last_heartbeat = now
        return True

    def _drive_input(self, cmd: cm.DriveInput, now: float) -> bool:
        """A page's raw input: the hold, and the velocity and heading rate it asks for."""
        drive = self.drive.command(cmd.keys, cmd.axes, cmd.buttons)
        cid = cmd.client_id
        if cid != self.driver:
            if not (drive.moving or drive.hold):
                return False  # an idle page is no request to drive, nor a disturbance
            if not self.claim(cmd):
                return False
        self.last_input = now
        self.input_pad = cmd.pad
        if drive.hold:
            self._heartbeat(now)
        elif self.input_hold:  # Space or the enable button let go: released at once
            self.held = False
            self.needs_release = False
        self.input_hold = drive.hold
        if drive.moving:
            if not self.input_active:
                self._end_script(f"the {drive.source} drove")
                self._say(f"driving with the {drive.source}"
                          + ("" if not self.deadman_required or drive.hold or self.held
                             else " (hold the deadman: Space, the enable button or Hold "
                                  "to drive)"))
            self.input_active = True
            self.target[0] = max(-V_MAX, min(V_MAX, drive.vx))
            self.target[1] = max(-V_MAX, min(V_MAX, drive.vy))
        elif self.input_active:
            self._input_released(f"{drive.source} let go: velocity references to zero")
        self.input = drive
        return True

    def _input_released(self, why: str = "") -> None:
        """The keys and sticks let go (or their reports lost): velocity targets to zero, the
        heading kept where it was turned to."""
        self.input_active = False
        self.input = Drive(hold=self.input.hold, source=self.input.source)
        self.target[:2] = 0.0
        self._say(why)

    def start_script(self, script, wait_until_settled: bool) -> None:
        """Play ``script`` from the next tick (or from when ``settled`` turns true).

        ``script`` is a :class:`controllers.steptest.StepScript` (its axis's velocity) or any
        script with ``targets(k) -> (xdot, ydot, yaw offset)`` and ``done(k)``
        (``controllers.scripts``; the yaw relative to the heading when it starts)."""
        if self.script is not None:
            self._end_script(f"{script_name(script)} was started")
        self.target[:2] = self.value[:2] = 0.0
        if self.input_active:
            self._input_released()
        self.script, self.script_k, self.script_waiting = script, 0, wait_until_settled
        self.script_yaw0 = float(self.value[2])
        self.finished = None
        self.script_status = ScriptStatus(
            "waiting" if wait_until_settled else "running", script_name(script),
            getattr(script, "axis", None), 0.0, script.periods * self.dt,
            "the robot to settle" if wait_until_settled else "")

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
        if (self.input_active or self.input_hold) and now - self.last_input > HOLD_TIMEOUT_S:
            self.input_hold = False
            if self.input_active:
                self._input_released("keyboard or gamepad reports stopped coming: velocity "
                                     "references to zero")
        if not link_ok and (np.any(self.target[:2]) or self.script is not None):
            self._stop("telemetry stale: teleop disabled until packets return",
                       GATE_WHY[GATE_STALE])
        self._play_script(settled)
        self.gate = self._gate(link_ok)
        if self.gate and self.script is not None and not self.script_waiting:
            self._end_script(GATE_WHY[self.gate])  # its figures would not be the test's
            self.gate = self._gate(link_ok)
        if self.input.rate and not self.gate:  # the heading turned at the rate asked for
            self.target[2] = max(-YAW_MAX, min(YAW_MAX, self.target[2]
                                               + self.input.rate * self.dt))
        if not np.array_equal(before, self.target):
            self.revision += 1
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
            need_hold = self.scripts_need_deadman and self.deadman_required and not self.held
            if not settled or need_hold:
                waits = " and ".join(w for w, on in (("the robot to settle", not settled),
                                                     ("the deadman to be held", need_hold))
                                     if on)
                if self.script_status.reason != waits:
                    self.script_status = ScriptStatus("waiting", script_name(script),
                                                      getattr(script, "axis", None), 0.0,
                                                      script.periods * self.dt, waits)
                return
            self.script_waiting = False
            self.script_yaw0 = float(self.value[2])
            self._say(f"the robot has settled: {script_name(script)} started")
        if isinstance(script, StepScript):
            self.target[AXIS_INDEX[script.axis]] = script.velocity(self.script_k)
        else:
            xd, yd, yaw = script.targets(self.script_k)
            self.target[:] = (xd, yd, self.script_yaw0 + yaw)
        self.script_k += 1
        total = script.periods * self.dt
        if script.done(self.script_k):
            self.finished = script
            self.script = None
            self.script_waiting = False
            self.script_status = ScriptStatus("done", script_name(script),
                                              getattr(script, "axis", None), total, total)
        else:
            self.script_status = ScriptStatus("running", script_name(script),
                                              getattr(script, "axis", None),
                                              self.script_k * self.dt, total)

    def _end_script(self, reason: str = "") -> None:
        """End the script now; one that was under way is aborted, for ``reason``."""
        script = self.script
        self.script = None
        self.script_waiting = False
        if script is not None and reason:
            st = self.script_status
            self.script_status = ScriptStatus("aborted", st.name, st.axis, st.elapsed_s,
                                              st.total_s, reason)
            when = (f" after {st.elapsed_s:.1f} of {st.total_s:.0f} s"
                    if st.state == "running" else " before it started")
            self._say(f"{st.name} aborted{when}: {reason} (no figures)")

    def claim(self, cmd: cm.Command) -> bool:
        """Whether ``cmd``'s client may drive or change the run (``commands.DRIVER_ONLY``):
        the console itself (no client), the driver, or any client while nobody drives (it
        becomes the driver); a watcher is refused and told who drives."""
        cid = cmd.client_id
        if cid is None or self.driver == cid:
            return True
        if self.driver is None:
            self.driver = cid
            return True
        self._say(f"client {cid} is watching: client {self.driver} is driving")
        return False

    def _stop(self, why: str, reason: str = "") -> None:
        self.target[:2] = 0.0
        self.target[2] = self.value[2]  # stop turning: hold the current heading
        if self.input_active:
            self.input_active = False
        self.input = Drive(hold=self.input.hold, source=self.input.source)
        self._say(why)
        self._end_script(reason)  # an aborted script's message (with the reason) comes last
