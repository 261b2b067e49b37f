"""Hardware mode. The session core tick by tick against a scripted robot on loopback sockets
with a made-up clock (the deadman, stale telemetry, the shadow, refusals, the step test waiting
for the robot to settle); and end to end, the robot emulator and the console as separate
processes, the recording counted against the packets."""

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from app import runtime
from app.console import commands as cm
from app.console.hardware import HardwareCore
from app.link.auth import Endpoint
from app.link.keys import write_key_file
from app.link.protocol import Flag, PacketType, Telemetry
from app.link.sockets import CommandReceiver, CommandSender, TelemetryReceiver, TelemetrySender
from app.snapshot import Health
from controllers.mixing import Mixing
from controllers.onboard import blob_for, update_id
from rada_model.names import Output
from tests.clirun import start_emulator
from tests.helpers import free_udp_port, readline_within, retried, wait_until

ROOT = Path(__file__).resolve().parent.parent
RADA = [sys.executable, "-m", "app.cli"]
RERUN = str(Path(sys.executable).parent / "rerun")
DT = 0.01


def wait(condition, what: str, timeout: float = 5.0) -> None:
    """Wait for a loopback datagram to be handled by a receiver thread (no timing logic)."""
    wait_until(condition, timeout, 0.0005, what)


class FakeClock:
    def __init__(self):
        self.now = 50.0

    def __call__(self):
        return self.now


class ScriptedRobot:
    """The robot's end of the link, driven by the test: sends a telemetry packet when told,
    and keeps what the console commanded."""

    def __init__(self, core: HardwareCore, command_port: int, key: bytes | None = None):
        robot = Endpoint(PacketType.COMMAND, key)  # shared by the robot's receiver and sender
        self.commands = CommandReceiver(command_port, endpoint=robot)
        self.sender = TelemetrySender("127.0.0.1", core.telemetry_port, endpoint=robot)
        self.core = core
        self.t = 0.0

    def send(self, controller="lqg", y=(0.0,) * 5, refs=(0.0,) * 5, flags=Flag.ARMED,
             accepted=True, **fields):
        self.t += DT
        before = self.core.receiver.stats
        self.sender.send(Telemetry(y=y, positions=[0.0, 0.0], U=np.zeros(5), motors=np.zeros(8),
                                   refs=refs, batteries=[14.8, 7.4], controller=controller,
                                   flags=flags, timestamp=self.t, **fields))
        if accepted:
            wait(lambda: self.core.receiver.stats.accepted > before.accepted,
                 "telemetry did not arrive")
        else:
            wait(lambda: self.core.receiver.stats.received > before.received,
                 "telemetry did not arrive")

    def commands_seen(self) -> int:
        return self.commands.stats.accepted

    def close(self):
        self.commands.close()
        self.sender.close()


@pytest.fixture
def rig(params):
    """A console and a scripted robot that does not report itself simulated, on an open link
    the test chose (``unauthenticated``: as ``rada hardware --unauthenticated``)."""
    clock = FakeClock()
    robot_port = free_udp_port()
    core = HardwareCore(params, 0, ("127.0.0.1", robot_port), clock=clock, unauthenticated=True)
    robot = ScriptedRobot(core, robot_port)
    try:
        yield core, robot, clock
    finally:
        core.close()
        robot.close()


def period(core, robot, clock, cmds=(), telemetry=True, **kw):
    """One console period: a telemetry packet (unless not), the commands, a step."""
    if telemetry:
        robot.send(**kw)
    for c in cmds:
        core.apply(c, clock.now)
    before = robot.commands_seen()
    core.step(clock.now)
    clock.now += DT
    wait(lambda: robot.commands_seen() > before, "the console's command did not arrive")
    return robot.commands.latest()[0]


def test_teleop_sends_references_only_while_the_deadman_is_held(rig):
    core, robot, clock = rig
    period(core, robot, clock)
    assert "telemetry from the robot (lqg)" in core.message
    k = core.snapshot(Health()).k
    period(core, robot, clock)  # a new packet is a new snapshot to draw, recorded or not
    assert core.snapshot(Health()).k == k + 1 and core.recorder is None
    core.apply(cm.SetReference(1, "x", 0.3), clock.now)
    for _ in range(50):  # target set, deadman not held: nothing is sent
        c = period(core, robot, clock)
    assert c.xdot_ref == 0.0 and core.teleop.gate == "deadman not held"
    xs = []
    for k in range(60):  # held: heartbeats every 5th period (20 Hz)
        xs.append(period(core, robot, clock, [cm.Hold(1)] if k % 5 == 0 else []).xdot_ref)
    assert xs[-1] == pytest.approx(0.3) and np.all(np.diff(xs) >= 0.0)
    core.apply(cm.HoldReleased(1), clock.now)
    t0 = clock.now
    while period(core, robot, clock).xdot_ref != 0.0:
        assert clock.now - t0 < 1.0
    assert clock.now - t0 <= 0.3
    snap = core.snapshot(Health())
    assert snap.gate == "deadman released" and snap.deadman_required


@pytest.mark.parametrize("flags, unauthenticated, refused", [
    (Flag.ARMED, False, True), (Flag.ARMED | Flag.SIMULATED, False, False),
    (Flag.ARMED, True, False)], ids=["real", "simulated", "real-unauthenticated"])
def test_without_a_key_a_real_robot_is_refused_unless_the_user_says_so(params, flags,
                                                                      unauthenticated, refused):
    """No key: a robot that does not report itself simulated gets no command at all once its
    first packet arrives (the snapshot says why; rada hardware exits 2 with it), unless
    --unauthenticated; the emulator (SIMULATED) is driven as before."""
    clock = FakeClock()
    robot_port = free_udp_port()
    core = HardwareCore(params, 0, ("127.0.0.1", robot_port), clock=clock,
                        unauthenticated=unauthenticated)
    robot = ScriptedRobot(core, robot_port)
    try:
        core.step(clock.now)  # before any telemetry: the zero-velocity heartbeat goes out
        wait(lambda: robot.commands_seen() == 1, "no command before the first packet")
        robot.send(flags=flags)
        for _ in range(30):
            core.step(clock.now)
            clock.now += DT
        snap = core.snapshot(Health())
        if refused:
            assert snap.refused == core.refused and "--unauthenticated" in snap.refused
            assert "--key-file" in snap.refused and "refused" in core.message
            assert core.sender.sent == 1  # the console's own count: nothing more went out
            assert robot.commands_seen() == 1 and robot.commands.stats.received == 1
        else:
            assert snap.refused == ""
            wait(lambda: robot.commands_seen() == 31, "the console's commands did not arrive")
        core.close()  # a refused console does not even send the closing command
        assert core.sender.sent == (1 if refused else 32)
        wait(lambda: robot.commands.stats.received == core.sender.sent,
             "the console's last commands did not arrive")
    finally:
        core.close()
        robot.close()


def test_the_yaw_sent_is_clamped_to_pi(rig):
    core, robot, clock = rig
    period(core, robot, clock, y=(0.0, 0.0, 3.0, 0.0, 0.0))
    core.teleop.value[2] = 3.6  # e.g. a script's yaw offset from a heading near pi
    core.teleop.target[2] = 3.6
    c = period(core, robot, clock)
    assert c.psi_ref == pytest.approx(np.pi) and "clamped" in core.message
    core.say("another line")  # the clamp, still on, is not said again every period...
    assert period(core, robot, clock).psi_ref == pytest.approx(np.pi)
    assert core.message == "another line"
    core.teleop.value[2] = core.teleop.target[2] = 3.0
    assert period(core, robot, clock).psi_ref == pytest.approx(3.0)
    core.teleop.value[2] = core.teleop.target[2] = -3.6  # ...but each time it begins
    assert period(core, robot, clock).psi_ref == pytest.approx(-np.pi)
    assert core.message == "yaw reference -3.600 rad clamped to -3.142 rad (+-pi)"


def test_stale_telemetry_disables_teleop_until_packets_return(rig):
    core, robot, clock = rig
    period(core, robot, clock, [cm.SetReference(1, "y", 0.2)])
    for k in range(40):
        c = period(core, robot, clock, [cm.Hold(1)] if k % 5 == 0 else [])
    assert c.ydot_ref > 0.1
    for k in range(15):  # 150 ms without a packet (the heartbeats keep coming)
        c = period(core, robot, clock, [cm.Hold(1)] if k % 5 == 0 else [], telemetry=False)
    assert core.receiver.stats.stale and core.teleop.gate == "link stale"
    assert "telemetry stale" in core.message and core.teleop.target[1] == 0.0
    assert c.ydot_ref < 0.2
    for k in range(10):
        c = period(core, robot, clock, [cm.Hold(1)] if k % 5 == 0 else [])
    assert not core.receiver.stats.stale and core.teleop.gate == ""


def test_the_shadow_runs_the_robots_controller_and_restarts_when_it_changes(rig):
    core, robot, clock = rig
    period(core, robot, clock, controller="pid")
    assert core.controller_name == "pid"
    assert core.shadow.controller.mixer.mode == Mixing.ROBOT_FRAME  # eq. 5.1 for the PID set
    for _ in range(5):
        period(core, robot, clock, controller="pid")
    period(core, robot, clock, controller="lqg-split")
    assert core.controller_name == "lqg-split" and "switched to lqg-split" in core.message
    assert core.shadow.controller.name == "lqg-split"


def test_the_shadow_flies_the_built_in_preview_it_is_told(params):
    """``rada hardware --preview 5``: a robot whose built-in controller is lqg-preview (the
    telemetry's code names no N) is shadowed at N = 5, its 23 states; without it, at N = 0."""
    for preview, states in ((5, 23), (0, 13)):
        clock = FakeClock()
        robot_port = free_udp_port()
        core = HardwareCore(params, 0, ("127.0.0.1", robot_port), clock=clock,
                            unauthenticated=True, preview=preview)
        robot = ScriptedRobot(core, robot_port)
        try:
            period(core, robot, clock, controller="lqg-preview")
            shadow = core.shadow.controller
            assert shadow.name == "lqg-preview" and shadow.preview == preview
            assert shadow.n_states == states
        finally:
            core.close()
            robot.close()


def test_a_swap_with_no_shadow_period_to_put_it_on_uses_the_references_in_force(rig, params):
    """A packet reporting a new controller at its own robot time, which the shadow already ran
    (no period of it left): the shadow swaps with the references of its latest period, still in
    force in it, not the packet's new ones; a swap on one of its periods uses that period's."""
    core, robot, clock = rig
    for _ in range(4):
        period(core, robot, clock, controller="pid", refs=(0.0, 0.0, 0.0, 0.1, 0.0))
    blob = blob_for("pid", params)
    uid = update_id(blob)
    core.blobs[uid] = blob  # as if this console had sent it
    swapped = []
    real = core.shadow.swap
    core.shadow.swap = lambda ctrl, refs: (swapped.append(tuple(refs)), real(ctrl, refs))
    robot.t -= DT  # the next packet repeats the latest one's robot time
    period(core, robot, clock, controller="pid", refs=(0.0, 0.0, 0.0, 0.3, 0.0),
           controller_id=uid, swap_time=robot.t + DT)
    assert swapped == [(0.0, 0.0, 0.0, 0.1, 0.0)] and core.shadow_swaps[-1][1] == uid
    period(core, robot, clock, controller="pid", refs=(0.0, 0.0, 0.0, 0.4, 0.0),
           controller_id=1, swap_time=robot.t + DT)  # unknown here: the shadow keeps its own
    core.blobs[2] = blob
    period(core, robot, clock, controller="pid", refs=(0.0, 0.0, 0.0, 0.5, 0.0),
           controller_id=2, swap_time=robot.t + DT)
    assert swapped[1:] == [(0.0, 0.0, 0.0, 0.5, 0.0)]


def test_simulation_only_controls_are_refused_with_the_robot(rig):
    core, robot, clock = rig
    period(core, robot, clock)
    for cmd in (cm.PushMast(1, "pitch"), cm.SelectController(1, "pid"), cm.SetNoise(1, True),
                cm.Pause(1, True), cm.RequireDeadman(1, False), cm.SetRate(1, 2.0)):
        core.apply(cmd, clock.now)
        assert "real robot" in core.message, cmd
    assert core.teleop.deadman_required and core.designer is None


def test_a_redesign_does_not_hold_up_the_commands_behind_it(rig, monkeypatch):
    """The candidates' designer linearizes the model on its own thread: the driver's redesign,
    asked while it drives, is queued at once and the release behind it stops the robot within
    the deadman's bound while the model is still being linearized; the candidate comes once it
    is."""
    import app.console.designer as designer
    core, robot, clock = rig
    linearizing, go = threading.Event(), threading.Event()
    real = designer.linearize

    def held_linearize(params):
        linearizing.set()
        assert go.wait(60.0), "the test never let the linearization finish"
        return real(params)

    monkeypatch.setattr(designer, "linearize", held_linearize)
    posted = []
    core.post = posted.append
    try:
        period(core, robot, clock, [cm.SetReference(1, "x", 0.3)])
        for k in range(40):
            c = period(core, robot, clock, [cm.Hold(1)] if k % 5 == 0 else [])
        assert c.xdot_ref == pytest.approx(0.3)
        c = period(core, robot, clock, [cm.RequestDesign(1, "lqg", None, 1.0),
                                        cm.HoldReleased(1)])
        assert not core.teleop.held and core.teleop.gate == "deadman released"
        wait(linearizing.is_set, "the designer did not start linearizing")
        t0 = clock.now
        while c.xdot_ref != 0.0:
            c = period(core, robot, clock)
            assert clock.now - t0 < 1.0
        assert clock.now - t0 <= 0.3 and not core.designer.ready and posted == []
    finally:
        go.set()
    wait(lambda: posted, "no candidate came from the designer", timeout=60.0)
    assert isinstance(posted[0], cm.SwapDesign) and posted[0].name == "lqg"


def test_the_step_test_waits_for_the_robot_to_settle_and_needs_the_deadman(rig):
    core, robot, clock = rig
    moving = (0.0, 0.0, 0.0, 0.1, 0.0)
    period(core, robot, clock, y=moving)
    core.apply(cm.ThesisStep(1, "x"), clock.now)
    assert "waiting for the robot to settle" in core.message
    for k in range(150):  # still moving: no step
        c = period(core, robot, clock, [cm.Hold(1)] if k % 5 == 0 else [], y=moving)
    assert core.teleop.script_waiting and c.xdot_ref == 0.0
    xs = []
    for k in range(300):  # at rest for 1 s, then the script's step at 1 s of the test
        xs.append(period(core, robot, clock, [cm.Hold(1)] if k % 5 == 0 else []).xdot_ref)
    assert core.teleop.script_k > 0 and not core.teleop.script_waiting
    first = next(i for i, x in enumerate(xs) if x > 0)
    # the speed's 0.25 s mean falls below 0.02 m/s after ~20 packets, then 1 s of settling,
    # then 1 s of the test
    assert 215 <= first <= 225 and xs[first] == 0.35


def test_a_step_test_the_deadman_interrupts_is_aborted_and_shows_no_figures(rig):
    """The robot's step test runs while the deadman is held; let go at 3 s of the test it is
    aborted: no metrics (the console's table would show figures of no test), the snapshot's
    script says aborted and why, the references go to zero."""
    core, robot, clock = rig
    period(core, robot, clock)
    core.apply(cm.ThesisStep(1, "x"), clock.now)
    for k in range(300 + 300):  # settles (1 s and the speed's mean), then 3 s of the test
        period(core, robot, clock, [cm.Hold(1)] if k % 5 == 0 else [])
    snap = core.snapshot(Health())
    assert snap.script.state == "running" and snap.script.elapsed_s > 2.0
    c = period(core, robot, clock, [cm.HoldReleased(1)])
    for _ in range(2000):  # the rest of the test's 20 s, and more
        c = period(core, robot, clock)
    snap = core.snapshot(Health())
    assert snap.script.state == "aborted" and snap.script.reason == "the deadman was released"
    assert snap.metrics is None and core.scripts_done == 0 and c.xdot_ref == 0.0
    assert "aborted after" in snap.message


@pytest.mark.parametrize("robot_key", ["same", "other"])
def test_a_keyed_console_handshakes_with_a_keyed_robot_and_names_a_wrong_key(params, robot_key):
    key = bytes(range(32))
    clock = FakeClock()
    robot_port = free_udp_port()
    core = HardwareCore(params, 0, ("127.0.0.1", robot_port), clock=clock, key=key)
    robot = ScriptedRobot(core, robot_port, key if robot_key == "same" else bytes(32))
    try:
        robot.send(accepted=False)  # echoes nothing yet: refused; the console learns its
        # challenge (or, with another key, cannot even read it)
        assert core.receiver.stats.dropped["stale_session" if robot_key == "same" else "bad_tag"]
        core.step(clock.now)
        assert "waiting for telemetry: 1 datagrams refused" in core.message
        clock.now += DT
        if robot_key == "other":
            assert "bad_tag 1" in core.message and "another key" in core.message
            wait(lambda: robot.commands.stats.received == 1, "no command")
            assert robot.commands.stats.dropped["bad_tag"] == 1
            return
        wait(lambda: robot.commands_seen() == 1, "the command echoing the robot was refused")
        robot.send()  # echoes the console's challenge: accepted
        core.step(clock.now)
        clock.now += DT
        assert core.real is not None and "telemetry from the robot" in core.message
        wait(lambda: robot.commands_seen() == 2, "the console's command did not arrive")
        for k in range(19):
            period(core, robot, clock, [cm.Hold(1)] if k % 5 == 0 else [])
        assert robot.commands.stats.dropped_total == 0
        assert core.receiver.stats.dropped_total == 1 and core.receiver.stats.accepted == 20
    finally:
        core.close()
        robot.close()


@pytest.mark.realtime
def test_console_and_emulator_as_separate_processes_record_every_packet(tmp_path):
    tport, cport = free_udp_port(), free_udp_port()
    rrd = tmp_path / "hw.rrd"
    emu = start_emulator(tport, cport, duration=120.0)  # ended once the console is done
    try:
        con = subprocess.run([*RADA, "hardware", "--telemetry-port", str(tport), "--robot",
                              f"127.0.0.1:{cport}", "--port", "0", "--light", "--record",
                              str(rrd), "--duration", str(WINDOW_S)], cwd=ROOT,
                             capture_output=True, text=True, timeout=180)
        emu.terminate()
        emu_out, emu_err = emu.communicate(timeout=60)
    finally:
        if emu.poll() is None:
            emu.kill()
    assert con.returncode == 0, con.stderr
    assert emu.returncode == 0, emu_err
    assert "Traceback" not in con.stderr + emu_err
    m = re.search(r"(\d+) telemetry packets accepted, (\d+) dropped, (\d+) lost, (\d+) logged",
                  con.stdout)
    accepted, dropped, lost, logged = map(int, m.groups())
    assert accepted > 300 and dropped == 0 and lost == 0 and logged == accepted
    for err in (con.stderr, emu_err):  # both ends say that anyone can drive the robot
        warning = [line for line in err.splitlines() if line.startswith("WARNING: no --key")]
        assert len(warning) == 1 and "can drive the robot" in warning[0], err
    sent = int(re.search(r"(\d+) telemetry packets sent", emu_out).group(1))
    assert sent >= accepted  # the emulator ran longer than the console listened
    commands = int(re.search(r"(\d+) commands accepted", emu_out).group(1))
    assert commands > 300  # the console sent its heartbeat at 100 Hz
    # The console records without a footer (app.record.writer's docstring; app.record.finish
    # may not have given it one yet).
    v = subprocess.run([RERUN, "rrd", "verify", "--check-footers", "false", str(rrd)],
                       capture_output=True, text=True, timeout=60)
    assert v.returncode == 0, v.stderr
    assert rows(rrd, "/real/xdot") == accepted  # every valid packet received is recorded
    assert rows(rrd, "/real/xdot", "robot_time") == accepted
    assert rows(rrd, "/sim/xdot") == accepted  # and the shadow beside each


WINDOW_S = 5.0
"""How long ``rada hardware --duration`` runs against the emulator in the link tests: at 100 Hz
their "more than 300 packets" leaves room for a loaded machine's stalls (4 s once did not)."""


def rows(path: Path, entity: str, index: str = "sim_time") -> int:
    df = RrdReader(str(path)).stream().collect().reader(index=index,
                                                          contents=[entity]).to_pandas()
    return int(df[f"{entity}:Scalars:scalars"].notna().sum())


@pytest.mark.realtime
def test_the_emulated_robot_follows_a_held_deadman_and_stops_on_release(params):
    """Against the emulator process, in real time: the robot follows the target while the
    deadman is held and its reference in force goes to zero once it is let go.

    The hold is tried again, once, if the link's stale rule stopped teleop meanwhile (no packet
    for 0.1 s: a machine too loaded to run the 100 Hz loops, the safety stop doing its job);
    a reference that falls for any other reason fails at once."""
    from app.console.loop import Session
    from app.console.teleop import GATE_STALE
    tport, cport = free_udp_port(), free_udp_port()
    emu = start_emulator(tport, cport, duration=60.0, profile="ideal")
    s = Session(HardwareCore(params, tport, ("127.0.0.1", cport)), clock=time.monotonic)
    gates = []
    s.add_sink(lambda snap: gates.append(snap.gate))
    s.start()
    try:
        wait_until(lambda: s.latest.robot_time is not None, 10.0, what="telemetry")
        for attempt in range(2):
            gates.clear()
            s.submit(cm.SetReference(1, "x", 0.3))
            end = time.monotonic() + 4.0
            while time.monotonic() < end:
                s.submit(cm.Hold(1))
                time.sleep(0.05)
            held = s.latest.refs[Output.XDOT] == pytest.approx(0.3, abs=1e-6)
            if held or attempt == 1 or GATE_STALE not in gates:
                break
            retried(1, 1, f"teleop's stale-link stop ended the hold (gates {sorted(set(gates))})")
        assert held, f"reference {s.latest.refs[Output.XDOT]} while held; gates seen: " \
            f"{sorted(set(gates))}; {s.latest.message}"
        assert s.latest.main.y[Output.XDOT] == pytest.approx(0.3, abs=0.03)
        assert s.latest.shadow.y[Output.XDOT] == pytest.approx(0.3, abs=0.03)
        s.submit(cm.HoldReleased(1))
        released = time.monotonic()
        while s.latest.refs[Output.XDOT] != 0.0:
            assert time.monotonic() - released < 2.0
            time.sleep(0.01)
        assert time.monotonic() - released < 0.3 + 0.15  # the ramp, and the link's latency
    finally:
        s.stop()
        emu.terminate()
        emu.wait(timeout=20)


@pytest.mark.browser
@pytest.mark.parametrize("loss", [0.0, 0.2], ids=["clean", "lossy"])
def test_the_hardware_console_shows_robot_ghost_and_link_health(params, artifacts, loss):
    pw_mod = pytest.importorskip("playwright.sync_api")
    from app.console.process import SessionSpec
    from app.console.server import start_console
    from tests import browser as br
    tport, cport = free_udp_port(), free_udp_port()
    emu = start_emulator(tport, cport, 60.0, "reality", "lqg", "--loss", str(loss))
    console = start_console(SessionSpec("hardware", params, telemetry_port=tport,
                                        robot=("127.0.0.1", cport)), port=0, light=True)
    try:
        br.wait_until(lambda: console.session.latest.robot_time is not None, timeout=10)
        with pw_mod.sync_playwright() as pw:
            b = br.launch(pw)
            page = br.open_console(b, console.url)
            br.wait_until(lambda: page.get_by_text("pkt/s").count() > 0, timeout=10)
            assert page.get_by_text("Teleop", exact=True).first.is_visible()
            assert page.get_by_text("Disturbances", exact=True).count() == 0  # not offered
            for offered in ("LQG weights", "PID gains", "Send to robot", "Design files"):
                assert page.get_by_text(offered, exact=True).count() > 0
            time.sleep(1.5)  # a full second of the loss window
            status = page.get_by_text("pkt/s").first.inner_text()
            rate = float(re.search(r"link (\d+) pkt/s", status).group(1))
            shown = re.search(r"loss (\d+\.\d) % \((\d+) lost\)", status)
            assert shown, status
            if loss:  # the link line shows the loss: the last second's fraction, the count
                assert 55 <= rate <= 100 and 5.0 <= float(shown.group(1)) <= 40.0, status
                assert int(shown.group(2)) > 0
            else:
                assert 80 <= rate <= 110 and shown.groups() == ("0.0", "0"), status
            assert page.get_by_text("deadman required").first.is_visible()
            page.screenshot(path=str(artifacts / f"hardware-{'lossy' if loss else 'clean'}.png"))
            b.close()
    finally:
        console.close()
        emu.terminate()
        emu.wait(timeout=20)


def falls_while_held(seen, released):
    """Each snapshot, before ``released``, after the reference in force first rose, in which it
    was down again: (time to the release [s], the console's gate, its status message, the
    largest heartbeat gap [s], stale telemetry, missed periods, lost packets)."""
    held = [s for t, s in seen if t < released]
    x_ref = [s.refs[Output.XDOT] for s in held]
    first = next((i for i, r in enumerate(x_ref) if r > 0.02), len(x_ref))
    return [(round(t - released, 3), s.gate, s.message, round(s.deadman_max_gap_s, 3),
             s.health.stale, s.health.missed, s.health.lost) for t, s in seen[first:len(held)]
            if s.refs[Output.XDOT] <= 0.02]


REALTIME = runtime.realtime_line().startswith("control loops: real-time")
"""The 100 Hz loops get real-time scheduling on this machine (root, CAP_SYS_NICE or rtprio)."""


@pytest.mark.browser
@pytest.mark.xfail(not REALTIME, strict=False, raises=AssertionError,
                   reason="the loops run at normal priority here (no real-time scheduling): "
                   "with 10 browsers rendering on two cores the robot's telemetry can go stale "
                   "(no packet for 0.1 s), and the link's stale rule stops teleop")
def test_a_held_deadman_drives_the_robot_with_ten_other_browsers(params, artifacts):
    """Hardware mode's own process against the emulator process, 10 other clients connected:
    Chromium holds "Hold to drive" for 8 s; the robot's reference in force (its telemetry) rises
    exactly once and the robot follows; letting go zeroes it within 0.3 s of the pointer going
    up, plus the link's latency.

    One hold is tried again, once, if the reference fell only because the robot's telemetry went
    stale (the link's own safety stop, a machine too loaded to run the 100 Hz loops: not the
    deadman); a fall for any other reason, the deadman's gate above all, fails at once."""
    pw_mod = pytest.importorskip("playwright.sync_api")
    from app.console.process import SessionSpec
    from app.console.server import start_console
    from app.console.teleop import GATE_STALE, HOLD_TIMEOUT_S
    from tests import browser as br
    tport, cport = free_udp_port(), free_udp_port()
    # ended in the finally: opening the crowd alone takes 30-110 s on a loaded 2-core machine
    emu = start_emulator(tport, cport, duration=900.0, profile="ideal")
    console = start_console(SessionSpec("hardware", params, telemetry_port=tport,
                                        robot=("127.0.0.1", cport)), port=0, light=True)
    try:
        br.wait_until(lambda: console.session.latest.robot_time is not None, timeout=20)
        with pw_mod.sync_playwright() as pw:
            ours = br.chromium_pids()
            crowd = br.launch_crowd(pw)
            br.open_crowd(crowd, console.url, 10)
            br.renice_browsers(exclude=ours)
            b = br.launch(pw)
            page = br.open_console(b, console.url, 1024, 720)
            before = []
            log = []
            console.session.add_sink(lambda s: log.append((time.time(), s)))
            for attempt in range(2):
                # from a target of 0 (the start, or the stale link's stop), as the user would
                br.wait_until(lambda: console.session.latest.targets[0] == 0.0
                              and br.slider_box(page, "x velocity ref [m/s]") == 0.0)
                br.wait_until(lambda: console.session.latest.refs[Output.XDOT] == 0.0)
                br.press_slider(page, "x velocity ref [m/s]", "ArrowRight", 20)
                try:
                    br.wait_until(lambda: console.session.latest.targets[0] == pytest.approx(0.2))
                except AssertionError:  # say why (a stale link's stop zeroes the target)
                    latest = console.session.latest
                    raise AssertionError(f"target {latest.targets[0]} after 20 steps of 0.01: "
                                         f"{latest.message} (before: {before})") from None
                assert console.session.latest.refs[Output.XDOT] == 0.0
                start = len(log)
                released = br.hold_button(page, "Hold to drive", 8.0)
                time.sleep(1.0)
                seen = log[start:]
                falls = falls_while_held(seen, released)
                if not falls:
                    break
                # not a single gap while held; if one comes, say why
                # (the stale link's stop zeroes the target and says so; once the packets are
                # back the gate is clear again while the reference ramps down)
                stale = all(f[1] == GATE_STALE or f[2].startswith("telemetry stale")
                            for f in falls)
                assert attempt == 0 and stale, \
                    f"the reference in force fell while held: {falls[:3]} (before: {before})"
                before = falls[:3]
                retried(1, 1, f"the robot's telemetry went stale while held: {before}")
            assert len(console.server.get_clients()) >= 11
            b.close()
            crowd.close()
        held = [s for t, s in seen if t < released]
        x_ref = [s.refs[Output.XDOT] for s in held]  # the robot's reference in force
        states = sorted({(s.deadman_held, s.gate, s.driver, s.message) for s in held}, key=str)
        assert br.rises(x_ref) == 1 and max(x_ref) == pytest.approx(0.2), \
            f"{br.rises(x_ref)} rises, largest {max(x_ref, default=None)}, over {len(held)} " \
            f"snapshots held; (held, gate, driver, message) seen: {states[:8]}"
        assert np.mean([s.main.y[Output.XDOT] for s in held[-100:]]) == pytest.approx(0.2,
                                                                                  abs=0.02)
        zero = next(t for t, s in seen if t >= released and s.refs[Output.XDOT] == 0.0)
        assert zero - released < 0.3 + 0.1  # the release, then the robot's next telemetry
        gap = max(s.deadman_max_gap_s for s in held)
        assert gap < HOLD_TIMEOUT_S
        (artifacts / "deadman-hardware.txt").write_text(
            f"largest heartbeat gap {gap * 1e3:.0f} ms, pointer up to the robot's reference at "
            f"zero {(zero - released) * 1e3:.0f} ms, with 10 other clients"
            + (f"; a first hold stopped by stale telemetry: {before}" if before else "")
            + "\n")
    finally:
        console.close()
        emu.terminate()
        emu.wait(timeout=20)


def test_each_packet_is_a_new_snapshot_without_a_recorder(rig):
    """The dashboard redraws when ``k`` changes: it counts the packets taken, recorded or not."""
    core, robot, clock = rig
    ks = []
    for _ in range(5):
        period(core, robot, clock)
        ks.append(core.snapshot(Health()).k)
    assert core.recorder is None and ks == [1, 2, 3, 4, 5]
    period(core, robot, clock, telemetry=False)  # no packet: the same snapshot number
    assert core.snapshot(Health()).k == 5


# ---------------------------------------------------------------------------- the keyed link
def run_hardware_against_emulator(tmp_path, console_flags=(), emulator_flags=(),
                                  seconds: float = WINDOW_S):
    """``rada hardware`` (a process) for ``seconds`` against ``rada robot-emulator`` (another),
    with a recording; (console's final counters, its stderr, the emulator's stats JSON and
    stderr, the recording)."""
    tport, cport = free_udp_port(), free_udp_port()
    rrd, stats = tmp_path / "hw.rrd", tmp_path / "emulator-stats.json"
    emu = start_emulator(tport, cport, 120.0, "reality", "lqg", "--stats-json",
                         str(stats), *emulator_flags)  # ended once the console is done
    try:
        con = subprocess.run([*RADA, "hardware", "--telemetry-port", str(tport), "--robot",
                              f"127.0.0.1:{cport}", "--port", "0", "--light", "--record",
                              str(rrd), "--duration", str(seconds), *console_flags], cwd=ROOT,
                             capture_output=True, text=True, timeout=180)
        emu.terminate()  # the console has gone: no need to wait for the emulator's duration
        _, emu_err = emu.communicate(timeout=60)
    finally:
        if emu.poll() is None:
            emu.kill()
    assert con.returncode == 0, con.stderr
    assert emu.returncode == 0, emu_err
    assert "Traceback" not in con.stderr + emu_err
    m = re.search(r"(\d+) telemetry packets accepted, (\d+) dropped(?: \(([^)]*)\))?, "
                  r"(\d+) lost, (\d+) logged", con.stdout)
    assert m, con.stdout
    reasons = dict((r, int(n)) for r, n in (x.split() for x in (m.group(3) or "").split(", ")
                                           if x))
    final = {"accepted": int(m.group(1)), "dropped": int(m.group(2)), "by": reasons,
             "lost": int(m.group(4)), "logged": int(m.group(5))}
    return final, con.stderr, json.loads(stats.read_text()), emu_err, rrd


@pytest.mark.realtime
def test_keyed_console_and_emulator_accept_each_other(tmp_path):
    key = write_key_file(tmp_path / "robot.key")
    flags = ("--key-file", str(key))
    final, con_err, emu, emu_err, rrd = run_hardware_against_emulator(tmp_path, flags, flags)
    # the handshake drops a few packets each way at most (those sent before each end had
    # heard the other), a stall of either process past the age bound a few more as stale
    # (tests/test_link_proxy.py), and nothing else is refused
    assert final["accepted"] > 300 and final["logged"] == final["accepted"]
    assert set(final["by"]) <= {"stale_session", "stale"} and final["dropped"] <= 50, final
    assert final["by"].get("stale", 0) <= 5, final
    assert emu["accepted"] > 300
    assert {r for r, n in emu["dropped"].items() if n} <= {"stale_session", "stale"}, emu
    assert emu["dropped"]["stale_session"] <= 50 and emu["dropped"].get("stale", 0) <= 5, emu
    assert "no --key-file" not in con_err + emu_err
    assert rows(rrd, "/real/xdot") == final["accepted"]


@pytest.mark.realtime
def test_a_key_mismatch_drops_everything_as_bad_tags(tmp_path):
    ours, theirs = write_key_file(tmp_path / "a.key"), write_key_file(tmp_path / "b.key")
    final, _, emu, _, _ = run_hardware_against_emulator(
        tmp_path, ("--key-file", str(ours)), ("--key-file", str(theirs)), seconds=3.0)
    assert final["accepted"] == 0 and final["logged"] == 0
    assert final["dropped"] > 200 and final["by"] == {"bad_tag": final["dropped"]}
    assert emu["accepted"] == 0 and emu["dropped"]["bad_tag"] > 200
    assert sum(emu["dropped"].values()) == emu["dropped"]["bad_tag"]


class Tap:
    """A UDP relay that records every datagram it forwards (an eavesdropper on the wire)."""

    def __init__(self, to_port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.to = ("127.0.0.1", to_port)
        self.seen: list[bytes] = []
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop:
            try:
                data = self.sock.recv(65536)
            except (TimeoutError, OSError):
                continue
            self.seen.append(data)
            try:
                self.sock.sendto(data, self.to)
            except OSError:
                pass  # nobody listening there now

    def close(self):
        self._stop = True
        self._thread.join(2.0)
        self.sock.close()


def replay(datagrams, port: int) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for d in datagrams:
            s.sendto(d, ("127.0.0.1", port))
            time.sleep(0.0005)  # loopback never loses, but a burst could overflow a buffer


@pytest.mark.realtime
def test_recorded_packets_are_refused_in_their_session_and_after_a_restart(tmp_path):
    """An eavesdropper records both directions of a keyed session; replayed to the same robot
    they are stale (older than 0.3 s) or duplicates, to a restarted robot (and to a restarted
    console) they are stale sessions, and the console that stayed up reconnects to the
    restarted robot."""
    key = write_key_file(tmp_path / "robot.key").read_bytes()
    key_flags = ("--key-file", str(tmp_path / "robot.key"))
    console = Endpoint(PacketType.TELEMETRY, key)
    packets = []
    rx = TelemetryReceiver(0, endpoint=console, on_packet=lambda p, t: packets.append(p))
    cport = free_udp_port()
    commands_tap, telemetry_tap = Tap(cport), Tap(rx.port)
    tx = CommandSender("127.0.0.1", commands_tap.port, endpoint=console, first_seq=1)

    def drive(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            tx.send(0.0, 0.2, 0.0)
            time.sleep(0.01)

    def run_robot(name, during):
        stats = tmp_path / f"{name}.json"
        emu = start_emulator(telemetry_tap.port, cport, 60.0, "ideal", "lqg", *key_flags,
                             "--stats-json", str(stats))
        try:
            during()
        finally:
            emu.terminate()
            emu.communicate(timeout=30)
        assert emu.returncode == 0
        return json.loads(stats.read_text())

    box = {}
    try:
        def first_session():
            drive(1.5)
            assert packets and packets[-1].last_command_seq > 0  # the robot follows us
            assert Flag.HEARTBEAT_LOST not in packets[-1].flags
            box["commands"] = list(commands_tap.seen)  # the live commands, as recorded
            replay(box["commands"], cport)  # to the same robot, in the same session
            time.sleep(0.3)

        first = run_robot("first", first_session)
        recorded_commands = box["commands"]
        n = len(recorded_commands)
        # every live command was accepted or refused in the handshake; every replay refused
        assert first["accepted"] > 100
        assert sum(first["dropped"].values()) == 2 * n - first["accepted"]
        assert {r for r, k in first["dropped"].items() if k} <= {"duplicate", "out_of_order",
                                                                "stale_session", "stale"}
        replays = sum(first["dropped"][r] for r in ("duplicate", "out_of_order", "stale"))
        assert replays >= n - 5 and first["dropped"]["stale"] >= n - 40  # 1.5 s of them

        recorded_telemetry = list(telemetry_tap.seen)
        before = rx.stats
        replay(recorded_telemetry, rx.port)  # to the console's own session, the robot gone
        time.sleep(0.3)
        after = rx.stats
        assert after.accepted == before.accepted
        assert after.dropped_total - before.dropped_total == len(recorded_telemetry)

        sent_before = tx.sent

        def second_session():
            replay(recorded_commands, cport)  # a restarted robot: nothing recorded gets in
            time.sleep(0.3)
            k = len(packets)
            drive(1.5)  # the console that stayed up reconnects
            assert any(p.last_command_seq > sent_before for p in packets[k:])
            replay(recorded_commands, cport)  # and still nothing recorded gets in
            time.sleep(0.3)
            box["sent_in_session"] = tx.sent

        second = run_robot("second", second_session)
        stale = second["dropped"]["stale_session"]
        assert 2 * n <= stale <= 2 * n + 5  # the replays, and the handshake's few
        # every live command the robot heard was accepted (or refused in the handshake): at least
        # those sent while the session ran, at most all sent until the robot had stopped
        heard_live = second["accepted"] + stale - 2 * n
        assert box["sent_in_session"] - sent_before <= heard_live <= tx.sent - sent_before
        assert sum(second["dropped"].values()) == stale

        restarted = Endpoint(PacketType.TELEMETRY, key)  # a restarted console
        with TelemetryReceiver(0, endpoint=restarted) as fresh:
            replay(recorded_telemetry, fresh.port)
            time.sleep(0.3)
            s = fresh.stats
        assert s.accepted == 0 and s.dropped["stale_session"] == len(recorded_telemetry)
    finally:
        tx.close()
        rx.close()
        commands_tap.close()
        telemetry_tap.close()


# ---------------------------------------------------------------------------- a lossy network
def last_values(path: Path, entity: str) -> np.ndarray:
    df = RrdReader(str(path)).stream().collect().reader(index="sim_time",
                                                          contents=[entity]).to_pandas()
    col = df[f"{entity}:Scalars:scalars"].dropna()
    return np.array([v[0] for v in col])


@pytest.mark.realtime
def test_at_20_percent_loss_the_deadman_holds_the_link_line_shows_it_and_every_loss_is_recorded(
        params, tmp_path, artifacts):
    """The emulator (a process) loses 20 % of the datagrams both ways, 5 ms late plus up to
    3 ms of jitter. The console (its session core, in this process, with a recording) drives it
    with the deadman held: the robot's reference in force never drops (its heartbeat is never
    lost), the status line's link part shows the loss, and the recording's lost-packet count is
    exactly what the seeded network lost between the first and last packet received (plus any
    packet it made late). The hold is tried again, once, if only the stale-link stop ended it.
    Then the console goes silent with the references up: the robot's heartbeat rule zeroes them
    within 0.3 s."""
    from app.console.dashboard import link_line
    from app.console.loop import Session
    from app.link.impair import Impairment
    from app.record.writer import open_recorder
    seed, loss, latency, jitter = 5, 0.2, 0.005, 0.003
    tport, cport = free_udp_port(), free_udp_port()
    emu = start_emulator(tport, cport, 120.0, "ideal", "lqg", "--loss", str(loss), "--latency",
                         str(latency * 1e3), "--jitter", str(jitter * 1e3), "--seed", str(seed))
    rrd = tmp_path / "lossy.rrd"
    try:
        rec = open_recorder(str(rrd), mode="hardware", params=params)
        core = HardwareCore(params, tport, ("127.0.0.1", cport), recorder=rec)
        session = Session(core, clock=time.monotonic)
        seen: list = []
        session.add_sink(seen.append)
        session.start()
        try:
            wait_until(lambda: session.latest.robot_time is not None, 10.0, what="telemetry")
            for attempt in range(2):
                # the deadman held through the lossy network: once up, the robot's reference
                # stays up. Tried again, once, if it fell only because teleop's stale-link stop
                # ended the hold (a machine too loaded to run the 100 Hz loops, as in the other
                # held-deadman tests); a fall for any other reason fails at once.
                start = len(seen)
                session.submit(cm.SetReference(1, "x", 0.3))
                end = time.monotonic() + 5.0
                while time.monotonic() < end:
                    session.submit(cm.Hold(1))
                    time.sleep(0.05)
                held = seen[start:]
                x_ref = [s.refs[Output.XDOT] for s in held]
                # from its rise on (a reference that never rose: every snapshot, and why)
                first = next((i for i, r in enumerate(x_ref) if r > 0.3 - 1e-9), 0)
                falls = [(round(s.t, 2), s.gate, s.message, s.health.stale,
                          round(s.deadman_max_gap_s, 3))
                         for s in held[first:] if s.refs[Output.XDOT] <= 0.3 - 1e-9]
                if not falls:
                    break
                stale = all(f[2].startswith("telemetry stale") for f in falls)
                assert attempt == 0 and stale, falls[:4]
                retried(1, 1, f"teleop's stale-link stop ended the hold: {falls[:2]}")
        finally:
            session.stop()
            rec.close()
        stats = core.receiver.stats
        # the link line shows the loss (the last second's fraction, and the count)
        late = [s.health for s in held[-300:]]
        assert 0.12 <= np.mean([h.packet_loss for h in late]) <= 0.28
        h = late[-1]
        line = link_line(h)
        assert f"loss {100 * h.packet_loss:.1f} % ({h.lost} lost)" in line and h.lost > 50
        # the recording counts every lost packet
        lost = last_values(rrd, "/real/link/lost")
        assert len(lost) == stats.accepted and lost[-1] == stats.gaps
        assert np.all(np.diff(lost) >= 0) and lost[0] == 0
        fates = Impairment(loss, latency, jitter, seed=2 * seed)  # the telemetry's direction
        kept = [fates.offer(b"", 0.0) is not None for _ in range(stats.last_seq + 1)]
        a = stats.last_seq - (stats.accepted + stats.gaps) + 1  # the first packet accepted
        assert kept[a] and kept[stats.last_seq]
        network_lost = kept[a:].count(False)
        assert stats.gaps == network_lost + stats.dropped["out_of_order"]
        assert stats.dropped_total == stats.dropped["out_of_order"]

        # the console goes silent with the references up: the robot's own rule (this stand-in
        # console sends and receives on real-time threads, as the console's loop and receiver
        # do: on this thread, a loaded hour once held the 100 Hz sends off for 0.3 s)
        got: list = []
        with (TelemetryReceiver(tport, on_packet=lambda p, t: got.append((p, t)),
                                realtime=True) as rx,
              CommandSender("127.0.0.1", cport, first_seq=1) as tx):
            def send_for(seconds):
                runtime.realtime_thread()
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    tx.send(0.0, 0.3, 0.0)
                    time.sleep(0.01)
            sender = threading.Thread(target=send_for, args=(2.0,), name="stand-in console")
            sender.start()
            sender.join()
            last_sent = time.monotonic()
            following = [p for p, t in got if t > last_sent - 1.0]
            assert following and all(Flag.HEARTBEAT_LOST not in p.flags for p in following)
            assert all(p.refs[Output.XDOT] == 0.3 for p in following)
            end = last_sent + 2.0
            while not any(Flag.HEARTBEAT_LOST in p.flags for p, _ in got[-5:]):
                assert time.monotonic() < end, "the robot never noticed the silence"
                time.sleep(0.005)
            p, t = next((p, t) for p, t in got if t > last_sent and Flag.HEARTBEAT_LOST in p.flags)
            silence = t - last_sent
            assert silence < 0.3 + 0.15  # the rule's 0.3 s, and the lossy way back
            assert p.refs[Output.XDOT] == 0.0
            assert rx.stats.loss_total > 0.1
        (artifacts / "link-loss.txt").write_text(
            f"20 % loss both ways, 5 ms + 0..3 ms: {stats.accepted} telemetry packets accepted, "
            f"{stats.gaps} lost ({network_lost} by the network, "
            f"{stats.dropped['out_of_order']} late), recorded {int(lost[-1])}; loss shown over "
            f"the last 300 periods {100 * np.mean([h.packet_loss for h in late]):.1f} % "
            f"(last line: {line}); smallest x reference in force while held "
            f"{min(x_ref[first:]):.3f} m/s; silence to HEARTBEAT_LOST seen "
            f"{silence * 1e3:.0f} ms\n")
    finally:
        emu.terminate()
        out, _ = emu.communicate(timeout=30)
    m = re.search(r"lost (\d+) telemetry packets and (\d+) commands", out)
    assert m and int(m.group(1)) >= network_lost and int(m.group(2)) > 50


@pytest.mark.realtime
def test_a_killed_session_process_gives_the_counts_of_its_last_snapshot(tmp_path):
    """``rada hardware`` whose session process is killed: exit 1, and the summary is not the
    zeros of a session that never reported (it printed "0 telemetry packets accepted ... 0
    logged" although hundreds of rows were recorded) but the counts of its last snapshot,
    said so; the recording holds the packets its writer had confirmed."""
    from tests.test_console import children
    tport, cport = free_udp_port(), free_udp_port()
    rrd = tmp_path / "hw.rrd"
    emu = start_emulator(tport, cport, duration=120.0)
    con = subprocess.Popen([*RADA, "hardware", "--telemetry-port", str(tport), "--robot",
                            f"127.0.0.1:{cport}", "--port", "0", "--light", "--record",
                            str(rrd)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        line = ""
        end = time.monotonic() + 60
        while "RADA console" not in line and time.monotonic() < end:
            line = readline_within(con.stdout, max(0.1, end - time.monotonic()))
        time.sleep(WINDOW_S)
        kids = [k for k in children(con.pid)
                if b"app.console.process" in Path(f"/proc/{k}/cmdline").read_bytes()]
        assert len(kids) == 1, kids
        os.kill(kids[0], signal.SIGKILL)
        out, err = con.communicate(timeout=30)
    finally:
        for p in (con, emu):
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert con.returncode == 1, err
    assert "the session process died (killed by SIGKILL)" in err
    m = re.search(r"the session process died; as of its last snapshot (\d+) telemetry packets "
                  r"accepted, (\d+) dropped, (\d+) lost, (\d+) logged", out)
    assert m, out
    accepted, dropped, lost, logged = map(int, m.groups())
    assert accepted > 300 and logged > 300 and abs(accepted - logged) <= 5
    recorded = rows(rrd, "/real/xdot")
    # what the writer had confirmed: everything but the batch being written (2 s at most,
    # 200 packets) and what came after the last snapshot sent
    assert logged - 300 <= recorded <= logged, (recorded, logged)


def let_go_of_direction(page, how: str) -> None:
    """W let go (``how`` "keyboard") or the stand-in gamepad's stick back to the middle."""
    if how == "keyboard":
        page.keyboard.up("w")
    else:
        page.evaluate("() => window.__pad.set([0, 0, 0, 0], [])")


def drive_once(page, s, log, how: str):
    """From rest: the direction alone (W, or the stick up) sets the target and moves nothing;
    then the deadman too (Space, or LB) for 5 s, let go. Returns where in ``log`` the hold
    began and the time it was let go (``time.time()``, as ``log``'s)."""
    from tests import browser as br
    br.wait_until(lambda: s.latest.refs[Output.XDOT] == 0.0, timeout=10)
    if how == "keyboard":
        page.keyboard.down("w")
    else:
        page.evaluate("() => window.__pad.set([0, -1, 0, 0], [])")
    br.wait_until(lambda: s.latest.targets[0] == pytest.approx(0.2), timeout=10)
    start = len(log)
    time.sleep(1.0)
    assert all(snap.refs[Output.XDOT] == 0.0 for _, snap in log[start:])
    start = len(log)
    if how == "keyboard":
        page.keyboard.down(" ")
    else:
        page.evaluate("() => window.__pad.set([0, -1, 0, 0], [4])")
    time.sleep(5.0)
    if how == "keyboard":  # the page's own time of the release (tests/browser.py)
        released = br.key_up(page, " ")
    else:
        released = br.page_call(page, "() => window.__pad.set([0, -1, 0, 0], [])")
    time.sleep(1.0)
    return start, released


@pytest.mark.browser
def test_the_keyboard_and_a_gamepad_drive_the_robot_through_the_emulator(params, artifacts):
    """Hardware mode against the emulator's process, in Chromium. Space and W held
    (keyboard.down): the robot's own reference in force (its telemetry) rises once to the
    keyboard's speed; Space let go: zero within 0.3 s; W alone: nothing. The same with a
    scripted stand-in for the Gamepad API (tests/browser.py GAMEPAD_STAND_IN): LB and the left
    stick up, then LB let go. The 3D scene names the robot and the shadow, and every plot has
    the shadow's series beside the robot's. A hold whose reference fell only by teleop's
    stale-link stop (a machine too loaded for the 100 Hz loops) is tried once more."""
    pw_mod = pytest.importorskip("playwright.sync_api")
    from app.console.process import SessionSpec
    from app.console.server import start_console
    from app.console.teleop import GATE_STALE
    from tests import browser as br
    tport, cport = free_udp_port(), free_udp_port()
    emu = start_emulator(tport, cport, duration=600.0, profile="ideal")
    console = start_console(SessionSpec("hardware", params, telemetry_port=tport,
                                        robot=("127.0.0.1", cport)), port=0, light=True)
    s = console.session
    try:
        br.wait_until(lambda: s.latest.robot_time is not None, timeout=20)
        with pw_mod.sync_playwright() as pw:
            b = br.launch(pw)
            page = br.open_console(b, console.url, 1024, 720, gamepad=True)
            log = []
            s.add_sink(lambda snap: log.append((time.time(), snap)))
            names = page.evaluate("""() => Object.values(window.__viserSceneTree.getState())
                .map(n => n?.message?.props?.text).filter(t => typeof t === 'string')""")
            assert "robot" in names and "shadow (simulation)" in names
            series = page.evaluate("""() => Object.values(window.__viserTestpoints.uplots)
                .flatMap(u => u.chart.series.map(x => x.label))""")
            for name in ("pitch", "roll", "x velocity", "y velocity", "yaw"):
                assert f"{name} (robot)" in series and f"{name} (shadow)" in series, series
            page.mouse.click(300, 400)
            results = {}
            for how in ("keyboard", "gamepad"):
                for attempt in range(2):
                    start, released = drive_once(page, s, log, how)
                    held = [snap for t, snap in log[start:] if t < released]
                    falls = falls_while_held(log[start:], released)
                    stale = falls and all(f[1] == GATE_STALE or f[2].startswith(
                        "telemetry stale") for f in falls)
                    if not (attempt == 0 and stale):
                        break
                    # teleop's stale-link stop (the product's rule) zeroed the reference
                    # while held: the direction let go, and the hold tried once more
                    retried(1, 1, f"{how}: the robot's telemetry went stale while held: "
                                  f"{falls[:3]}")
                    let_go_of_direction(page, how)
                    br.wait_until(lambda: s.latest.targets[0] == 0.0, timeout=10)
                x_ref = [snap.refs[Output.XDOT] for snap in held]
                assert br.rises(x_ref) == 1 and max(x_ref) == pytest.approx(0.2), \
                    f"{how}: {br.rises(x_ref)} rises; {sorted({x.gate for x in held})}"
                zero = next(t for t, snap in log if t >= released
                            and snap.refs[Output.XDOT] == 0.0)
                results[how] = zero - released
                assert zero - released < 0.3, f"{how}: {zero - released:.3f} s to zero"
                assert all(snap.refs[Output.XDOT] == 0.0 for t, snap in log
                           if t > released + 0.3)
                let_go_of_direction(page, how)  # the next input starts from a zero target
                br.wait_until(lambda: s.latest.targets[0] == 0.0, timeout=10)
            page.screenshot(path=str(artifacts / "hardware-keyboard-gamepad.png"))
            b.close()
        (artifacts / "deadman-keyboard-gamepad-hardware.txt").write_text(
            "".join(f"{how}: let go to the robot's reference at zero {v * 1e3:.0f} ms\n"
                    for how, v in results.items()))
    finally:
        console.close()
        emu.terminate()
        emu.wait(timeout=20)
