"""The hardware session core: the console drives a real robot (or its emulator) over UDP.

Telemetry comes in at 100 Hz (an ``app.link.sockets.TelemetryReceiver`` on its own thread hands
packets over through a deque); each console period :meth:`HardwareCore.step` takes every packet
that arrived, turns it into the robot's sample, advances the shadow simulation (a
:class:`controllers.closed_loop.ClosedLoop` running the robot's controller on the thesis's model)
with the packet's references and battery voltages, logs both (every packet, nothing dropped), and
sends the references of its :class:`app.console.teleop.Teleop` back with a heartbeat.

Safety, where the robot is real:

* the hold-to-drive deadman is always required, the thesis step test included: without a held
  deadman the velocity references sent go to zero (and if the console dies, the robot's own
  heartbeat timeout zeroes them);
* stale telemetry (no packet for 100 ms) is shown and disables teleop until packets return:
  zero-velocity commands (heading held) are sent meanwhile;
* nothing of the simulation's own controls (switching, pause, rate, pushes, noise, the plant)
  reaches the robot: those commands (``commands.SIMULATION_ONLY``) are refused, saying so;
  weights and gains make candidate designs, which reach it only by "Send to robot" (below);
* a scripted run (``rada hardware --scenario``, :class:`app.console.commands.RunScenario`, only
  with ``scripted``) goes ahead without the deadman only while every packet reports
  :attr:`app.link.protocol.Flag.SIMULATED` (the emulator); with a real robot it is gated by the
  deadman like any reference;
* without a key the link is not authenticated: a robot whose telemetry does not report itself
  simulated is refused (:attr:`HardwareCore.refused` says why, commands stop at once and
  ``rada hardware`` exits 2) unless ``unauthenticated`` says the user means it
  (``--unauthenticated``);
* the yaw reference sent is clamped to +-pi (:data:`app.link.protocol.YAW_REF_LIMIT`), as the
  robot clamps what it applies.

Controller updates (:class:`app.console.commands.SendController`, ``RollbackController``): the
core checks the blob as the robot will (``controllers.onboard.decode_blob``), then an
:class:`app.link.update.UpdateSender` resends its unacknowledged chunks every 50 ms in the
commands' stream until the telemetry reports the outcome (or gives up after 5 s); the snapshot's
``update`` says where it stands. When the telemetry reports a new controller in force (its id
and the robot time of its first period), the shadow simulation swaps to the same controller,
bumpless in the same way, at that same period (``ClosedLoop.swap``).

Designs to send (the LQG weights and PID gains folders): a
:class:`app.console.commands.RequestDesign` (not a watcher's) designs on the thesis's model in a
:class:`app.console.designer.Designer` thread (started with the session, linearizing on its own
thread); a design that stabilises the nominal closed loop becomes the *candidate* of its
family (``design_info``, with its blob's id), nothing reaches the robot. The browser flies the
candidate through the Robustness folder's Monte Carlo and only then offers
:class:`app.console.commands.SendDesign`, which sends that candidate (by its revision: a design
changed since it was checked is not sent).
"""

from __future__ import annotations

import math
import secrets
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from app.console import commands as cm
from app.console.teleop import Teleop
from app.link.auth import Endpoint
from app.link.protocol import DROP_HINTS, YAW_REF_LIMIT, Flag, PacketType, Telemetry
from app.link.sockets import CommandSender, TelemetryReceiver
from app.link.stats import LinkCounts
from app.link.update import RollbackSender, UpdateSender
from app.snapshot import Health, Snapshot
from controllers import registry
from controllers.closed_loop import ClosedLoop, Sample, frozen
from controllers.onboard import (
    BlobError,
    decode_blob,
    encode_blob,
    id_hex,
    load_blob,
    update_id,
)
from controllers.steptest import StepScript
from rada_model.dynamics import equilibrium_state
from rada_model.names import Output, State
from rada_model.parameters import Params
from rada_model.simulator import CameraConfig, SimConfig, Simulator

SETTLED_S = 1.0
"""A step test waits until the robot has been at rest this long [s] ..."""
SETTLED_SPEED = 0.02
"""... with |xdot|, |ydot| below this [m/s] (their mean over :data:`SPEED_AVERAGE_S`: the
camera velocity is a difference of positions, 0.028 m/s of noise for 0.2 mm) ..."""
SPEED_AVERAGE_S = 0.25
"""The window of the speed's mean for the settling rule [s]."""
SETTLED_ANGLE = math.radians(0.25)
"""... and |roll|, |pitch| below this [rad]."""
MAX_SHADOW_CATCH_UP = 100
"""Shadow periods run for one packet at most (after a gap in the telemetry)."""
UNAUTHENTICATED_REFUSAL = (
    "the robot does not report itself simulated (telemetry flag SIMULATED) and the link is not "
    "authenticated: give both ends a key (rada keygen FILE, then --key-file FILE) or pass "
    "--unauthenticated to drive it over an open link anyway")
"""Why a console without a key refuses a real robot (``rada hardware`` prints it, exit 2)."""


def waiting_message(dropped_by) -> str:
    """What the console says while no telemetry has been accepted but datagrams arrive: how
    many were refused, why, and what that usually means (``DROP_HINTS``).

    Parameters
    ----------
    dropped_by : sequence of (str, int)
        The drop reasons seen, most frequent first (``LinkStats.dropped_by``).
    """
    total = sum(n for _, n in dropped_by)
    reasons = ", ".join(f"{r} {n}" for r, n in dropped_by[:3])
    top = dropped_by[0][0] if dropped_by else ""
    hint = f": {DROP_HINTS[top]}" if top in DROP_HINTS else ""
    return f"waiting for telemetry: {total} datagrams refused ({reasons}){hint}"


class HardwareCore:
    """The session core of ``rada hardware`` (see the module docstring).

    Parameters
    ----------
    params : Params
        The thesis's model: the shadow simulation's plant and its controllers' design model.
    telemetry_port : int
        UDP port to receive telemetry on (0 picks one: :attr:`telemetry_port`).
    robot : (str, int)
        The robot's command address.
    telemetry_host : str
        Local address to bind.
    recorder : app.record.writer.Recorder, optional
        Gets a snapshot per accepted packet (robot and shadow).
    clock : callable
        The console's clock [s] (the receiver's too).
    key : bytes, optional
        The link's shared key (``app.link.keys.read_key_file``): every command is tagged and
        only authenticated, fresh telemetry is accepted (``docs/telemetry.md``); ``None``: the
        unkeyed link (CRC trailers), which anyone who reaches the ports can use.
    mocap : str or object, optional
        A motion-capture source: a ``TYPE[:HOST]`` spec (an ``app.mocap.source.MocapSource``
        is started on this core's clock) or an object with its ``poll``, ``take``, ``status``,
        ``ok`` and ``close``. Its poses are logged as ``/mocap`` on the robot's timelines and
        drawn as an outline; its status joins the console's.
    mocap_body : str
        The rigid body to follow (with a spec).
    plant : rada_model.profiles.Profile, optional
        The shadow simulation's plant (its parameters and camera); default ``params``.
    scripted : bool
        Accept :class:`app.console.commands.RunScenario` (``rada hardware --scenario``).
    unauthenticated : bool
        Without a key, drive a robot that does not report itself simulated anyway
        (``--unauthenticated``); by default such a robot is refused (:attr:`refused`).
    first_transfer : int, optional
        The first transfer number of the console's updates (default: a random one, so a
        restarted console's transfers never meet the robot's record of an earlier one's).
    """

    mode = "hardware"

    def __init__(self, params: Params, telemetry_port: int, robot: tuple[str, int],
                 telemetry_host: str = "127.0.0.1", recorder=None,
                 clock: Callable[[], float] = time.monotonic, key: bytes | None = None,
                 mocap=None, mocap_body: str = "rada", plant=None, scripted: bool = False,
                 unauthenticated: bool = False, first_transfer: int | None = None,
                 preview: int = 0):
        self.params = params.validate()
        self.preview = int(preview)
        """The preview N of the robot's built-in ``lqg-preview`` (``rada hardware --preview``;
        the telemetry names the controller, not its N): what the shadow flies for it."""
        self.plant = plant
        self.scripted = bool(scripted)
        self.unauthenticated = bool(unauthenticated)
        self.refused = ""
        """Why this console refused the robot (commands stopped for good), '' while it drives
        it: :data:`UNAUTHENTICATED_REFUSAL`."""
        self.update: UpdateSender | RollbackSender | None = None
        """The latest controller update or rollback sent (``None`` before any)."""
        self.blobs: dict[int, bytes] = {}
        """Every controller blob this console sent, by id: what the shadow runs when the robot
        reports one of them in force."""
        self._transfer = (int(first_transfer) if first_transfer is not None
                          else 1 + secrets.randbelow(2**31))
        self._activation: tuple[int, float] | None = None
        self._logged_robot: tuple[int, float] | None = None
        self.shadow_swaps: list[tuple[float, int]] = []
        """(robot time of the shadow's period, id) of every swap the shadow made."""
        self._update_state = ""
        self._yaw_clamped = False  # the yaw reference sent was clamped last period
        self._shadow_refs = np.zeros(5)
        """The references of the shadow's latest period (in force in it until its next)."""
        self.designer = None
        """The designer of candidate designs (:meth:`start_designer`: at the session's start,
        or by the first :meth:`request_design`)."""
        self.design_info: dict[str, dict] = {}
        """The candidate design of each family (``lqg``, ``pid``): ``max_pole``, ``design_ms``,
        ``analysis``, ``data``, ``rev``, ``id_hex`` (and ``error`` after a refused redesign)."""
        self._candidates: dict[str, tuple[int, bytes]] = {}
        """Each family's candidate as (rev, blob)."""
        self.designs: dict[int, dict] = {}
        """What this console knows of each controller id it sent: name, label, data."""
        self.robot_simulated: bool | None = None
        """The latest packet reported :attr:`Flag.SIMULATED` (``None`` before any)."""
        self.scripts_done = 0
        """Scripted runs (or step tests) finished."""
        self.sim_config = SimConfig()
        self.dt = self.sim_config.dt
        self.rate = 1.0
        self.period_s = self.dt
        self.post = lambda command: None
        self.recorder = recorder
        self.message = "waiting for telemetry"
        self.controller_name = "lqg"  # until the robot says which it runs
        # its design once before any telemetry (python-control's import with it): made in the
        # first period instead, it held the first command past the link's age bound
        registry.build(self.controller_name, self.params, role="shadow")
        self.shadow: ClosedLoop | None = None
        self.real: Telemetry | None = None
        self.t0_robot: float | None = None
        self.t = 0.0
        """The robot's run time of the latest packet [s]."""
        self.packets_logged = 0
        """Telemetry packets recorded."""
        self.updates = 0
        """Packets and motion-capture poses taken: the snapshot's ``k``, which the dashboard
        redraws the scene on (``packets_logged`` stays 0 without a recording)."""
        self.resets = 0
        self.metrics: dict | None = None
        self.metrics_axis: str | None = None
        self._script_rows: list[tuple[float, np.ndarray]] = []
        self._settled_packets = 0
        self._speeds: deque = deque(maxlen=round(SPEED_AVERAGE_S / self.dt))
        self.inbox: deque = deque()
        """Accepted telemetry packets not yet taken by a period (filled by the receiver thread)."""
        self.teleop = Teleop(self.dt, deadman_required=True, scripts_need_deadman=True,
                             say=self.say)
        self.endpoint = Endpoint(PacketType.TELEMETRY, key, clock=clock)
        """The console's end of the link, shared by its receiver and sender."""
        self.receiver = TelemetryReceiver(telemetry_port, host=telemetry_host,
                                          on_packet=self._on_packet, clock=clock,
                                          endpoint=self.endpoint, with_counts=True,
                                          realtime=True)
        try:
            self.sender = CommandSender(*robot, first_seq=1, clock=clock,  # 0: 'none yet'
                                        endpoint=self.endpoint)
        except BaseException:
            self.receiver.close()
            raise
        self._clock = clock
        self.real_received_at: float | None = None
        """The local arrival time of :attr:`real`."""
        self.mocap_pose: np.ndarray | None = None
        self.mocap_logged = 0
        """Motion-capture poses logged."""
        self.mocap = None
        if mocap is not None:
            try:
                if isinstance(mocap, str):
                    from app.mocap.source import MocapSource
                    mocap = MocapSource(mocap, mocap_body, clock=clock)
            except BaseException:
                self.receiver.close()
                self.sender.close()
                raise
            self.mocap = mocap

    @property
    def telemetry_port(self) -> int:
        return self.receiver.port

    def say(self, text: str) -> None:
        if text:
            self.message = text

    def request_design(self, name: str, data, requested_at: float | None = None) -> None:
        """Design a candidate to send (nothing reaches the robot): its result comes back as a
        ``SwapDesign`` or ``DesignFailed`` command (module docstring)."""
        if name not in ("lqg", "pid"):
            self.say(f"no {name} designs to send to the robot: lqg or pid")
            return
        self.start_designer()
        self.designer.request(name, data, requested_at)

    def start_designer(self) -> None:
        """Start the designer of candidates (once): it linearizes the model on its own thread,
        so neither the session's start nor the command it is asked by waits for it."""
        if self.designer is None:
            from app.console.designer import Designer
            self.designer = Designer(self.params, lambda command: self.post(command),
                                     background=True)

    def _on_packet(self, telemetry: Telemetry, recv_time: float, counts: LinkCounts) -> None:
        """Receiver thread: hand the packet, its arrival time and the link's totals after it to
        the loop (deque append is thread-safe)."""
        self.inbox.append((telemetry, recv_time, counts))

    # ---------------------------------------------------------------- commands
    def apply(self, cmd: cm.Command, now: float) -> None:
        if isinstance(cmd, cm.RequestDesign):
            # a candidate, not the run: any client while nobody drives (claiming nothing, as
            # sending needs the role taken), else only the driver
            driver = self.teleop.driver
            if cmd.client_id is None or driver is None or cmd.client_id == driver:
                self.request_design(cmd.name, cmd.data, cmd.requested_at)
            else:
                self.teleop.claim(cmd)  # refused: the watcher is told who drives
        elif isinstance(cmd, (cm.SwapDesign, cm.DesignFailed, cm.DesignAnalysis)):
            self._candidate(cmd)
        elif isinstance(cmd, cm.SendDesign):
            self._send_design(cmd, now)
        elif isinstance(cmd, cm.SIMULATION_ONLY):
            if isinstance(cmd, cm.RequireDeadman):
                self.say("the deadman is always required with the real robot")
            else:
                self.say(f"{type(cmd).__name__} is not available with the real robot")
        elif isinstance(cmd, cm.Reset):
            if not self.teleop.apply(cm.Stop(cmd.client_id), now):
                return  # a watcher (teleop says who drives)
            if self.real is not None:
                self._restart_shadow(self.real, "shadow simulation restarted at the robot")
        elif isinstance(cmd, cm.ThesisStep):
            if self.teleop.apply(cmd, now):
                self.teleop.start_script(StepScript(cmd.axis, self.dt), wait_until_settled=True)
                self.metrics = None
                self._script_rows = []
                self.say(f"thesis step test on {cmd.axis}: waiting for the robot to settle; "
                         "hold the deadman for 20 s")
        elif isinstance(cmd, cm.RunScenario):
            self._run_scenario(cmd.name)
        elif isinstance(cmd, cm.SendController):
            self._send_controller(cmd, now)
        elif isinstance(cmd, cm.RollbackController):
            self._rollback(cmd, now)
        elif isinstance(cmd, cm.TELEOP_COMMANDS):
            self.teleop.apply(cmd, now)

    # ---------------------------------------------------------------- controller updates
    def _may_send(self, cmd: cm.Command) -> bool:
        if cmd.client_id is not None and cmd.client_id != self.teleop.driver:
            # the role is taken first (driving, Stop), even by a lone client: a send is no
            # claim to it
            self.say("only the driver may change the robot's controller (drive or press Stop "
                     "to take the role)")
            return False
        if self.refused:
            self.say(f"refused: {self.refused}")
            return False
        if self.update is not None and not self.update.done:
            self.say(f"wait: {self.update.message()}")
            return False
        return True

    def _next_transfer(self) -> int:
        t = self._transfer
        self._transfer = t % (2**32 - 1) + 1  # never 0
        return t

    def _send_controller(self, cmd: cm.SendController, now: float) -> None:
        if not self._may_send(cmd):
            return
        blob = bytes(cmd.blob)
        try:
            decode_blob(blob)  # the robot's own checks, before anything is sent
        except BlobError as e:
            self.say(f"controller not sent, the robot would refuse it: {e}")
            return
        try:
            self.update = UpdateSender(blob, self._next_transfer(), now, cmd.label)
        except ValueError as e:
            self.say(f"controller not sent: {e}")
            return
        self.blobs[update_id(blob)] = blob
        self.designs.setdefault(update_id(blob), {"name": decode_blob(blob).name,
                                                  "label": cmd.label, "data": cmd.data})
        self._update_state = self.update.state
        self.say(self.update.message())

    def _candidate(self, cmd) -> None:
        """A design from the designer: the family's candidate (never the robot's controller)."""
        name = cmd.name
        if isinstance(cmd, cm.SwapDesign):
            try:
                blob = encode_blob(cmd.runtime)
                decode_blob(blob)
            except (ValueError, BlobError) as e:
                self.design_info[name] = {**self.design_info.get(name, {}), "error": str(e)}
                self.say(f"{name} design cannot go to the robot: {e}")
                return
            rev = self.design_info.get(name, {}).get("rev", 0) + 1
            self._candidates[name] = (rev, blob)
            self.design_info[name] = {**cmd.info, "data": cmd.data, "rev": rev,
                                      "requested_at": cmd.requested_at, "analysis": None,
                                      "id_hex": id_hex(update_id(blob))}
            self.say(f"{name} designed (not sent): slowest closed-loop pole |z| = "
                     f"{cmd.info['max_pole']:.5f}; the Monte Carlo checks it next")
        elif isinstance(cmd, cm.DesignAnalysis):
            info = self.design_info.get(name)
            if info is not None and info.get("requested_at") == cmd.requested_at:
                self.design_info[name] = {**info, "analysis": cmd.analysis}
        else:
            self.design_info[name] = {**self.design_info.get(name, {}), "error": cmd.reason}
            self.say(f"{name} design refused (nothing sent): {cmd.reason}")

    def _send_design(self, cmd: cm.SendDesign, now: float) -> None:
        """Send the family's candidate of revision ``cmd.rev`` (the one the browser checked)."""
        cand = self._candidates.get(cmd.name)
        info = self.design_info.get(cmd.name, {})
        if cand is None:
            self.say(f"no {cmd.name} design to send: change a weight or gain first")
            return
        rev, blob = cand
        if rev != cmd.rev or "error" in info:
            self.say(f"not sent: the {cmd.name} design changed since it was checked; wait "
                     "for its Monte Carlo")
            return
        label = cmd.label or f"{cmd.name} design {rev}"
        self._send_controller(cm.SendController(cmd.client_id, blob, label, info.get("data")),
                              now)

    def _rollback(self, cmd: cm.RollbackController, now: float) -> None:
        if not self._may_send(cmd):
            return
        if self.real is None:
            self.say("no telemetry from the robot yet: nothing to roll back")
            return
        if self.real.controller_id == 0:
            self.say("the robot runs its built-in controller: nothing to roll back to")
            return
        self.update = RollbackSender(self.real.controller_id, self._next_transfer(), now)
        self._update_state = self.update.state
        self.say(self.update.message())

    def _follow_update(self) -> None:
        """Say it when the update's state changes."""
        if self.update is not None and self.update.state != self._update_state:
            self._update_state = self.update.state
            self.say(self.update.message())

    def _shadow_controller(self, controller_id: int, name: str):
        """The runtime controller the robot reports in force (``None``: unknown here)."""
        if controller_id == 0:
            return (registry.build(name, self.params, role="shadow", preview=self.preview)
                    if name in registry.names("shadow") else None)
        blob = self.blobs.get(controller_id)
        return load_blob(blob) if blob is not None else None

    def _run_scenario(self, name: str) -> None:
        from controllers.scripts import scenario_script
        if not self.scripted:
            self.say("scripted runs are for rada hardware --scenario")
            return
        try:
            script = scenario_script(name, self.dt)
        except ValueError as e:
            self.say(str(e))
            return
        self.teleop.start_script(script, wait_until_settled=True)
        self.metrics = None
        self._script_rows = []
        self.say(f"scripted run {name}: waiting for the robot to settle")

    # ---------------------------------------------------------------- one period
    def step(self, now: float) -> None:
        while self.inbox:
            self._take(*self.inbox.popleft())
        stats = self.receiver.stats
        stale = stats.stale or self.real is None
        if self.real is None and stats.dropped_total:
            self.say(waiting_message(stats.dropped_by()))
        if self.mocap is not None:
            self._take_mocap(now)
        teleop = self.teleop
        settled = self._settled_packets >= round(SETTLED_S / self.dt)
        refs = teleop.tick(now, link_ok=not stale, settled=settled)
        if teleop.finished is not None:
            self._finish_script(teleop.finished)
        if self.refused:
            return  # commands stopped: the robot's deadman takes over
        psi = float(refs[Output.PSI])
        clamped = min(max(psi, -YAW_REF_LIMIT), YAW_REF_LIMIT)
        if clamped != psi and not self._yaw_clamped:  # said once while it lasts
            self.say(f"yaw reference {psi:.3f} rad clamped to {clamped:.3f} rad (+-pi)")
        self._yaw_clamped = clamped != psi
        try:  # gated: zero velocity, heading held (never stop=1, which zeroes the yaw too)
            self.sender.send(clamped, refs[Output.XDOT], refs[Output.YDOT])
        except ValueError as e:
            self.say(f"command not sent: {e}")
        if self.update is not None:  # the update's chunks (or request), in the same stream
            for pkt in self.update.due(now):
                self.sender.send_packet(pkt)
            self._follow_update()

    def _restart_shadow(self, pkt: Telemetry, why: str) -> None:
        """A fresh shadow simulation running the robot's controller, upright at rest at the
        robot's measured position and heading (so the ghost stays beside the robot)."""
        true = self.plant.params if self.plant is not None else self.params
        camera = self.plant.camera if self.plant is not None else CameraConfig()
        state0 = equilibrium_state(true, psi=float(pkt.y[Output.PSI]))
        state0[State.X], state0[State.Y] = pkt.positions
        ctrl = self._shadow_controller(pkt.controller_id, pkt.controller)
        if ctrl is None:  # an update this console did not send: its family's design
            ctrl = registry.build(self.controller_name, self.params, role="shadow",
                                  preview=self.preview)
        self.shadow = ClosedLoop(ctrl, Simulator(true, self.sim_config, camera, state0=state0))
        self._shadow_refs = pkt.refs  # what its first period runs with
        self._activation = (pkt.controller_id, pkt.swap_time)
        self._log_design("shadow", pkt.controller_id, pkt.controller, pkt.timestamp)
        self.say(why)

    def _swap_shadow(self, pkt: Telemetry, robot_time: float, refs) -> None:
        """The robot reports another controller in force: the shadow takes it, bumpless as the
        robot does, before its period at ``robot_time``, with ``refs``, the references in force
        in the shadow at that period (as the robot swaps with its own)."""
        self._activation = (pkt.controller_id, pkt.swap_time)
        ctrl = self._shadow_controller(pkt.controller_id, pkt.controller)
        if ctrl is None:
            self.say(f"the robot runs controller {id_hex(pkt.controller_id)}, which this console "
                     f"did not send: the shadow keeps its own")
            return
        self.shadow.swap(ctrl, refs)
        if pkt.controller in registry.names("shadow"):
            self.controller_name = pkt.controller
        self.shadow_swaps.append((robot_time, pkt.controller_id))
        self._log_design("shadow", pkt.controller_id, pkt.controller, robot_time)

    def _log_design(self, where: str, controller_id: int, name: str,
                    robot_time: float | None) -> None:
        """The recording's ``/design`` row of a controller taking effect on the robot or in
        the shadow (at its robot time); the built-in one's data is ``null`` (the thesis's)."""
        if self.recorder is None:
            return
        d = self.designs.get(controller_id, {}) if controller_id else {}
        t = self.t if robot_time is None else robot_time - self.t0_robot
        self.recorder.log_design(t, where, d.get("name", name), id_hex(controller_id),
                                 d.get("data"), robot_time=robot_time,
                                 label=d.get("label", "" if controller_id else "built-in"))

    def _take_mocap(self, now: float) -> None:
        """The motion-capture poses that arrived: the latest is drawn, each is logged on the
        robot's timelines (its arrival mapped to the robot's clock through the latest packet's
        arrival; before any telemetry there is no robot time to put it on)."""
        mocap = self.mocap
        mocap.poll(now)
        for t_local, pose in mocap.take():
            self.mocap_pose = frozen(np.asarray(pose, dtype=float))
            self.updates += 1
            if self.real is None or self.recorder is None:
                continue
            robot_time = self.real.timestamp + (t_local - self.real_received_at)
            self.recorder.log_mocap(robot_time - self.t0_robot, robot_time, pose)
            self.mocap_logged += 1
        if not mocap.ok(now) and self.mocap_pose is not None:
            self.mocap_pose = None  # nothing drawn from a stopped stream
            self.updates += 1

    def _take(self, pkt: Telemetry, recv_time: float, counts: LinkCounts) -> None:
        """One accepted telemetry packet: the real sample, the shadow's matching periods, logs
        (with the link's totals after it: packets lost and dropped so far)."""
        prev = self.real
        self.real, self.real_received_at = pkt, recv_time
        self.updates += 1
        self.robot_simulated = Flag.SIMULATED in pkt.flags  # a real robot: the deadman, always
        self.teleop.scripts_need_deadman = not (self.scripted and self.robot_simulated)
        if self.update is not None:
            self.update.on_telemetry(pkt, recv_time)
            self._follow_update()
        name = pkt.controller
        known = name in registry.names("shadow")
        activation = (pkt.controller_id, pkt.swap_time)
        swap_at = None
        if self.t0_robot is None or (activation == self._activation and known
                                     and pkt.controller_id == 0 and name != self.controller_name):
            first = self.t0_robot is None
            if first:
                self.t0_robot = pkt.timestamp
            if known:
                self.controller_name = name
            self._restart_shadow(pkt, f"telemetry from the robot ({name})" if first else
                                 f"the robot switched to {name}: shadow restarted with it")
            prev = None
        elif activation != self._activation:
            swap_at = pkt.swap_time  # the shadow swaps at the robot's period of the swap
        self.t = pkt.timestamp - self.t0_robot
        if activation != self._logged_robot:
            self._logged_robot = activation
            self._log_design("robot", pkt.controller_id, name, pkt.swap_time)
        # One shadow period per 10 ms of robot time (packets lost on the way still advance it).
        periods = 1 if prev is None else max(0, round((pkt.timestamp - prev.timestamp) / self.dt))
        shadow = self.shadow.sample()
        n = min(periods, MAX_SHADOW_CATCH_UP)
        for i in range(n):
            robot_time = pkt.timestamp - (n - 1 - i) * self.dt  # this shadow period's
            if swap_at is not None and robot_time >= swap_at - self.dt / 2:
                self._swap_shadow(pkt, robot_time, pkt.refs)  # this period's
                swap_at = None
            shadow = self.shadow.step(pkt.refs, pkt.batteries)
            self._shadow_refs = pkt.refs
        if swap_at is not None:  # (no period of the shadow to put it on: swap now, with the
            # references of its last period, still in force: not this packet's if it ran none)
            self._swap_shadow(pkt, pkt.timestamp, self._shadow_refs)
        y = pkt.y
        self._speeds.append((y[Output.XDOT], y[Output.YDOT]))
        speed = np.abs(np.mean(self._speeds, axis=0))
        still = (max(speed) < SETTLED_SPEED
                 and max(abs(y[Output.PHI]), abs(y[Output.THETA])) < SETTLED_ANGLE)
        self._settled_packets = self._settled_packets + 1 if still else 0
        if self.teleop.script is not None and not self.teleop.script_waiting:
            self._script_rows.append((pkt.timestamp, y))
        if self.recorder is not None:  # every accepted packet, with the shadow's period
            self.recorder.log_snapshot(Snapshot(
                k=self.packets_logged, t=self.t, mode="hardware", controller=self.controller_name,
                refs=pkt.refs, main=pkt.to_sample(), shadow=shadow, message=self.message,
                robot_time=pkt.timestamp,
                health=Health(lost=counts.lost, dropped=counts.dropped)))
            self.packets_logged += 1
        if Flag.FALLEN in pkt.flags and "fell" not in self.message:
            self.say("the robot reports the mast fell: motors stopped")
        if (not self.robot_simulated and self.endpoint.key is None and not self.unauthenticated
                and not self.refused):
            self.refused = UNAUTHENTICATED_REFUSAL
            self.say(f"refused: {UNAUTHENTICATED_REFUSAL}")

    def _finish_script(self, script: StepScript) -> None:
        """Metrics on the robot's own clock, from the packet at which the test started."""
        rows = self._script_rows
        self._script_rows = []
        self.scripts_done += 1
        if not isinstance(script, StepScript):
            self.say(f"scripted run {getattr(script, 'name', '')} done")
            return
        if len(rows) < 2:
            self.say("step test ended without telemetry: no metrics")
            return
        t = np.array([r[0] for r in rows]) - rows[0][0]
        y = np.array([r[1] for r in rows])
        self.metrics, self.metrics_axis = script.metrics(t, y), script.axis
        self.say(f"step test on {script.axis} done")

    def snapshot(self, health: Health) -> Snapshot:
        link = self.receiver.stats.health_fields()
        health = Health(rtf=health.rtf, missed=health.missed, clients=health.clients,
                        packet_rate=link["packet_rate"], packet_loss=link["packet_loss"],
                        latency_ms=link["latency_ms"], stale=bool(link["stale"]),
                        dropped=int(link["dropped"]), lost=int(link["lost"]),
                        dropped_by=link["dropped_by"],
                        mocap=self.mocap.status() if self.mocap is not None else "",
                        recorder=self.recorder.status if self.recorder is not None else "",
                        accepted=int(self.receiver.stats.accepted), logged=self.packets_logged)
        if self.real is not None:
            main = self.real.to_sample()
            refs, robot_time = self.real.refs, self.real.timestamp
        else:
            z = frozen(np.zeros(5))
            main = Sample(t=0.0, y=z, positions=frozen(np.zeros(2)), U=z,
                          motors=frozen(np.zeros(8)), status="waiting")
            refs, robot_time = z, None
        teleop = self.teleop
        return Snapshot(
            k=self.updates, t=self.t, mode=self.mode, controller=self.controller_name,
            refs=frozen(refs), main=main,
            shadow=self.shadow.sample() if self.shadow is not None else None, health=health,
            mocap=self.mocap_pose,
            message=self.message, robot_time=robot_time, targets=frozen(teleop.target),
            targets_rev=teleop.revision,
            driver=teleop.driver, deadman_required=True, deadman_held=teleop.held,
            deadman_max_gap_s=teleop.max_gap,
            gate=teleop.gate, metrics=self.metrics, metrics_axis=self.metrics_axis,
            resets=self.resets, rate=1.0, refused=self.refused,
            design_errors={k: v["error"] for k, v in self.design_info.items() if "error" in v},
            design_info={k: {key: v.get(key) for key in ("max_pole", "design_ms", "analysis",
                                                       "data", "rev", "id_hex")}
                         for k, v in self.design_info.items() if "rev" in v},
            update=self.update.status(self._clock()) if self.update is not None else None,
            controller_id=self.real.controller_id if self.real is not None else 0,
            controller_since=self.real.swap_time if self.real is not None else None,
            script=teleop.script_status,
            input_source=teleop.input.source if teleop.input_active else "",
            input_pad=teleop.input_pad)

    def close(self) -> None:
        """A last zero-velocity command (heading held), then silence: the robot's heartbeat
        rule takes over (nothing at all after a refusal). Nothing received is lost from the
        recording."""
        if not self.refused:
            try:
                psi = float(self.teleop.value[2])
                self.sender.send(min(max(psi, -YAW_REF_LIMIT), YAW_REF_LIMIT), 0.0, 0.0)
            except ValueError:
                pass
        self.receiver.close()
        self.sender.close()
        if self.designer is not None:
            self.designer.close()
        if self.mocap is not None:
            self.mocap.close()
        while self.inbox:
            self._take(*self.inbox.popleft())
