"""Hardware mode: the console drives a real robot (or the robot emulator) over UDP.

Telemetry comes in at 100 Hz (``app.telemetry.TelemetryReceiver`` on its own thread, packets
handed over through a queue); the session loop turns every accepted packet into the real robot's
sample, advances the shadow simulation with the packet's references and battery voltages, logs
both (every packet, nothing dropped), and sends the teleop references back with a heartbeat.

Safety, where the robot is real:

* the hold-to-drive deadman is always required: without a fresh hold the velocity references
  sent ramp to zero within 0.3 s (and if the console dies, the robot's own heartbeat timeout
  zeroes them);
* stale telemetry (no packet for 100 ms) is shown and disables teleop until packets return:
  zero-velocity commands (heading held) are sent meanwhile;
* nothing of the simulation's tuning (weights, gains, pushes, noise) reaches the robot: those
  controls are not offered in hardware mode.
"""

from __future__ import annotations

import time
from collections import deque

import numpy as np

from app import session as ss
from app.shadow import SHADOW_CONTROLLERS, ShadowSim
from app.snapshot import Health, Sample, Snapshot, frozen
from app.telemetry import CommandSender, Flag, Telemetry, TelemetryReceiver
from rada_model.dynamics import equilibrium_state
from rada_model.names import State, Output
from rada_model.parameters import Params

REFUSED_IN_HARDWARE = (ss.SelectController, ss.PushMast, ss.SetOvality, ss.SetNoise,
                       ss.Pause, ss.SwapDesign, ss.DesignFailed, ss.SetRate)


class HardwareSession(ss.Session):
    """The session loop of ``rada hardware`` (same commands, snapshots and teleop rules)."""

    def __init__(self, params: Params, telemetry_port: int, robot: tuple[str, int],
                 telemetry_host: str = "127.0.0.1", recorder=None,
                 config: ss.SessionConfig = ss.SessionConfig(deadman_required=True),
                 clock=time.perf_counter):
        self._init_loop(params, config, ss.SimConfig(), clock)  # nothing is designed here
        self.recorder = recorder
        self._packets: deque = deque()
        self.packets_logged = 0
        self._latest = None
        self.receiver = TelemetryReceiver(telemetry_port, host=telemetry_host,
                                          on_packet=self._on_packet)
        self.sender = CommandSender(*robot, first_seq=1)  # 0 reads as 'no command yet'
        self._reset_state()

    @property
    def telemetry_port(self) -> int:
        return self.receiver.port

    def _on_packet(self, telemetry: Telemetry, recv_time: float) -> None:
        """Receiver thread: hand the packet to the loop (deque append is thread-safe)."""
        self._packets.append(telemetry)

    # ---------------------------------------------------------------- state (loop thread)
    def _reset_state(self) -> None:
        self.controller_name = "lqg"  # until the robot says which it runs
        self.shadow = ShadowSim(self.params, self.controller_name)
        self.real: Telemetry | None = None
        self.t0_robot: float | None = None
        self._reset_teleop(deadman_required=True)
        self.message = "waiting for telemetry"
        self.t_console = 0.0
        self._publish()

    def _restart_shadow(self, pkt: Telemetry, why: str) -> None:
        """A fresh shadow simulation running the robot's controller, upright at rest at the
        robot's measured position and heading (so the ghost stays beside the robot)."""
        state0 = equilibrium_state(self.params, psi=float(pkt.y[Output.PSI]))
        state0[State.X], state0[State.Y] = pkt.positions
        self.shadow = ShadowSim(self.params, self.controller_name, state0=state0)
        self._say(why)

    def _apply(self, cmd: ss.Command) -> None:
        if isinstance(cmd, REFUSED_IN_HARDWARE):
            self._say(f"{type(cmd).__name__} is not available with the real robot")
        elif isinstance(cmd, ss.RequireDeadman):
            self._say("the deadman is always required with the real robot")
        elif isinstance(cmd, ss.Reset):
            self._stop_refs("references to zero")
            if self.real is not None:
                self._restart_shadow(self.real, "shadow simulation restarted at the robot")
        elif isinstance(cmd, ss.ThesisStep):
            if cmd.axis in ("x", "y") and self._may_drive(cmd):
                self.refs.target[:2] = 0.0
                self.script = (cmd.axis, self.t_console)
                self._script_robot_t0 = self.history[-1][0] if self.history else 0.0
                self.metrics = None
                self._say(f"thesis step test on {cmd.axis}: hold the deadman for 20 s")
        else:
            super()._apply(cmd)

    def _sim_t(self) -> float:
        return self.t_console

    # ---------------------------------------------------------------- one period
    def step_once(self) -> None:
        self.t_console += self.dt
        while self._packets:
            self._take(self._packets.popleft())
        stats = self.receiver.stats
        stale = stats.stale or self.real is None
        if stale and np.any(self.refs.target[:2]):
            self._stop_refs("telemetry stale: teleop disabled until packets return")
        self._script_refs_hw()
        gated = self.t_console - self.last_hold > ss.DEADMAN_TIMEOUT or stale
        self.refs.step(self.dt, gated)
        r = self.refs.value  # gated: ramping to zero velocity, heading held (never stop=1,
        try:                 # which on the robot also sends the yaw reference to 0)
            self.sender.send(r[2], r[0], r[1])
        except ValueError as e:
            self._say(f"command not sent: {e}")

    def _script_refs_hw(self) -> None:
        """The thesis step test, timed on the console clock (the deadman still gates it)."""
        if self.script is None:
            return
        axis, t0 = self.script
        tau = self.t_console - t0
        i = ss.AXIS_INDEX[axis]
        self.refs.target[i] = ss.V_STEP if ss.T_STEP <= tau < ss.T_STOP else 0.0
        if tau >= ss.T_END:
            self._finish_script(axis, t0)

    def _take(self, pkt: Telemetry) -> None:
        """One accepted telemetry packet: the real sample, the shadow's matching periods, logs."""
        prev = self.real
        self.real = pkt
        label = pkt.controller.label
        if self.t0_robot is None or (label != self.controller_name
                                     and label in SHADOW_CONTROLLERS):
            first = self.t0_robot is None
            if first:
                self.t0_robot = pkt.timestamp
            if label in SHADOW_CONTROLLERS:
                self.controller_name = label
            self._restart_shadow(pkt, f"telemetry from the robot ({label})" if first else
                                 f"the robot switched to {label}: shadow restarted with it")
            prev = None
        t_rel = pkt.timestamp - self.t0_robot
        # One shadow period per 10 ms of robot time (packets lost on the way still advance it).
        periods = 1 if prev is None else max(0, round((pkt.timestamp - prev.timestamp) / self.dt))
        shadow = self.shadow.sample()
        for _ in range(min(periods, 100)):
            shadow = self.shadow.step(pkt.refs, pkt.batteries)
        self.history.append((t_rel, pkt.y, pkt.refs))
        if self.recorder is not None:  # every accepted packet, with the shadow's period
            self.recorder.log_snapshot(Snapshot(
                k=self.packets_logged, t=t_rel, mode="hardware", controller=self.controller_name,
                refs=pkt.refs, main=pkt.to_sample(), shadow=shadow, message=self.message,
                robot_time=pkt.timestamp))
            self.packets_logged += 1
        if Flag.FALLEN in pkt.flags and "fell" not in self.message:
            self._say("the robot reports the mast fell: motors stopped")

    def _finish_script(self, axis: str, t0: float) -> None:
        """Metrics on the robot's own clock, from the packet at which the test started."""
        super()._finish_script(axis, self._script_robot_t0)

    def _publish(self, health: Health | None = None) -> None:
        link = dict(self.receiver.stats.health_fields())
        h = health or Health()
        health = Health(rtf=h.rtf, missed=self.missed, clients=self.clients,
                        packet_rate=link.get("packet_rate", 0.0),
                        packet_loss=link.get("packet_loss", 0.0),
                        latency_ms=link.get("latency_ms", 0.0),
                        stale=bool(link.get("stale", True)),
                        dropped=int(link.get("dropped", 0)),
                        recorder=getattr(self.recorder, "status", "") if self.recorder else "")
        if self.real is not None:
            main = self.real.to_sample()
            refs, robot_time = self.real.refs, self.real.timestamp
        else:
            z = np.zeros(5)
            main = Sample(t=0.0, y=frozen(z), positions=frozen(np.zeros(2)), U=frozen(z),
                          motors=frozen(np.zeros(8)), status="waiting")
            refs, robot_time = frozen(z), None
        self._latest = Snapshot(
            k=self.k_total, t=self.t_console, mode="hardware", controller=self.controller_name,
            refs=frozen(refs), main=main, shadow=self.shadow.sample(), health=health,
            message=self.message, robot_time=robot_time, targets=frozen(self.refs.target),
            driver=self.driver, deadman_required=True, metrics=self.metrics,
            metrics_axis=self.metrics_axis, resets=self.resets, rate=1.0)
        for sink in self._sinks:
            try:
                sink(self._latest)
            except Exception as e:
                self.message = f"sink: {e}"

    def stop(self) -> None:
        super().stop()
        # A last zero-velocity command (heading held), then silence: the robot's heartbeat rule
        # takes over.
        try:
            self.sender.send(self.refs.value[2], 0.0, 0.0)
        except ValueError:
            pass
        self.receiver.close()
        self.sender.close()
        while self._packets:  # nothing received is lost from the recording
            self._take(self._packets.popleft())


def wait_for_telemetry(session: HardwareSession, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if session.latest is not None and session.latest.robot_time is not None:
            return True
        time.sleep(0.02)
    return False


