"""Hardware mode. The session core tick by tick against a scripted robot on loopback sockets
with a made-up clock (the deadman, stale telemetry, the shadow, refusals, the step test waiting
for the robot to settle); and end to end, the robot emulator and the console as separate
processes, the recording counted against the packets."""

import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from app.console import commands as cm
from app.console.hardware import HardwareCore
from app.link.protocol import Flag, Telemetry
from app.link.sockets import CommandReceiver, TelemetrySender
from app.snapshot import Health
from controllers.mixing import Mixing
from rada_model.names import Output

ROOT = Path(__file__).resolve().parent.parent
RADA = [sys.executable, "-m", "app.cli"]
RERUN = str(Path(sys.executable).parent / "rerun")
DT = 0.01


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait(condition, what: str, timeout: float = 5.0) -> None:
    """Wait for a loopback datagram to be handled by a receiver thread (no timing logic)."""
    end = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < end, what
        time.sleep(0.0005)


class FakeClock:
    def __init__(self):
        self.now = 50.0

    def __call__(self):
        return self.now


class ScriptedRobot:
    """The robot's end of the link, driven by the test: sends a telemetry packet when told,
    and keeps what the console commanded."""

    def __init__(self, core: HardwareCore, command_port: int):
        self.commands = CommandReceiver(command_port)
        self.sender = TelemetrySender("127.0.0.1", core.telemetry_port)
        self.core = core
        self.t = 0.0

    def send(self, controller="lqg", y=(0.0,) * 5, refs=(0.0,) * 5, flags=Flag.ARMED):
        self.t += DT
        before = self.core.receiver.stats.accepted
        self.sender.send(Telemetry(y=y, positions=[0.0, 0.0], U=np.zeros(5), motors=np.zeros(8),
                                   refs=refs, batteries=[14.8, 7.4], controller=controller,
                                   flags=flags, timestamp=self.t))
        wait(lambda: self.core.receiver.stats.accepted > before, "telemetry did not arrive")

    def commands_seen(self) -> int:
        return self.commands.stats.accepted

    def close(self):
        self.commands.close()
        self.sender.close()


@pytest.fixture
def rig(params):
    clock = FakeClock()
    robot_port = free_udp_port()
    core = HardwareCore(params, 0, ("127.0.0.1", robot_port), clock=clock)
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


def test_simulation_only_controls_are_refused_with_the_robot(rig):
    core, robot, clock = rig
    period(core, robot, clock)
    for cmd in (cm.PushMast(1, "pitch"), cm.SelectController(1, "pid"), cm.SetNoise(1, True),
                cm.Pause(1, True), cm.RequireDeadman(1, False), cm.SetRate(1, 2.0)):
        core.apply(cmd, clock.now)
        assert "real robot" in core.message, cmd
    assert core.teleop.deadman_required
    core.request_design("lqg", {})
    assert "not available with the real robot" in core.message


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


@pytest.mark.realtime
def test_console_and_emulator_as_separate_processes_record_every_packet(tmp_path):
    tport, cport = free_udp_port(), free_udp_port()
    rrd = tmp_path / "hw.rrd"
    emu = start_emulator(tport, cport, duration=12.0)
    try:
        con = subprocess.run([*RADA, "hardware", "--telemetry-port", str(tport), "--robot",
                              f"127.0.0.1:{cport}", "--port", "0", "--light", "--record",
                              str(rrd), "--duration", "4"], cwd=ROOT, capture_output=True,
                             text=True, timeout=180)
        emu_out, emu_err = emu.communicate(timeout=60)
    finally:
        if emu.poll() is None:
            emu.kill()
    assert con.returncode == 0, con.stderr
    assert emu.returncode == 0, emu_err
    assert "Traceback" not in con.stderr + emu_err
    m = re.search(r"(\d+) telemetry packets accepted, (\d+) dropped, (\d+) logged", con.stdout)
    accepted, dropped, logged = map(int, m.groups())
    assert accepted > 300 and dropped == 0 and logged == accepted
    sent = int(re.search(r"(\d+) telemetry packets sent", emu_out).group(1))
    assert sent >= accepted  # the emulator ran longer than the console listened
    commands = int(re.search(r"(\d+) commands accepted", emu_out).group(1))
    assert commands > 300  # the console sent its heartbeat at 100 Hz
    v = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True,
                       timeout=60)
    assert v.returncode == 0, v.stderr
    assert rows(rrd, "/real/xdot") == accepted  # every valid packet received is recorded
    assert rows(rrd, "/real/xdot", "robot_time") == accepted
    assert rows(rrd, "/sim/xdot") == accepted  # and the shadow beside each


def start_emulator(telemetry_port: int, listen_port: int, duration: float,
                   profile: str = "reality", controller: str = "lqg"):
    p = subprocess.Popen([*RADA, "robot-emulator", "--telemetry-to",
                          f"127.0.0.1:{telemetry_port}", "--listen", str(listen_port),
                          "--profile", profile, "--duration", str(duration),
                          "--controller", controller], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    line = p.stdout.readline()
    assert "RADA robot emulator" in line, p.stderr.read() if p.poll() is not None else line
    return p


def rows(path: Path, entity: str, index: str = "sim_time") -> int:
    df = RrdReader(str(path)).stream().collect().reader(index=index,
                                                          contents=[entity]).to_pandas()
    return int(df[f"{entity}:Scalars:scalars"].notna().sum())


@pytest.mark.realtime
def test_the_emulated_robot_follows_a_held_deadman_and_stops_on_release(params):
    """Against the emulator process, in real time: the robot follows the target while the
    deadman is held and its reference in force goes to zero once it is let go."""
    from app.console.loop import Session
    tport, cport = free_udp_port(), free_udp_port()
    emu = start_emulator(tport, cport, duration=40.0, profile="ideal")
    s = Session(HardwareCore(params, tport, ("127.0.0.1", cport)), clock=time.monotonic)
    s.start()
    try:
        end = time.monotonic() + 10.0
        while s.latest.robot_time is None:
            assert time.monotonic() < end
            time.sleep(0.02)
        s.submit(cm.SetReference(1, "x", 0.3))
        end = time.monotonic() + 4.0
        while time.monotonic() < end:
            s.submit(cm.Hold(1))
            time.sleep(0.05)
        assert s.latest.refs[Output.XDOT] == pytest.approx(0.3, abs=1e-6)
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
def test_the_hardware_console_shows_robot_ghost_and_link_health(params, artifacts):
    pw_mod = pytest.importorskip("playwright.sync_api")
    from app.console.process import SessionSpec
    from app.console.server import start_console
    from tests import browser as br
    tport, cport = free_udp_port(), free_udp_port()
    emu = start_emulator(tport, cport, duration=60.0)
    console = start_console(SessionSpec("hardware", params, telemetry_port=tport,
                                        robot=("127.0.0.1", cport)), port=0, light=True)
    try:
        br.wait_until(lambda: console.session.latest.robot_time is not None, timeout=10)
        with pw_mod.sync_playwright() as pw:
            b = br.launch(pw)
            page = br.open_console(b, console.url)
            br.wait_until(lambda: page.get_by_text("pkt/s").count() > 0, timeout=10)
            assert page.get_by_text("Teleop", exact=True).first.is_visible()
            for hidden in ("LQG weights", "PID gains", "Disturbances"):
                assert page.get_by_text(hidden, exact=True).count() == 0  # not offered
            status = page.get_by_text("pkt/s").first.inner_text()
            rate = float(re.search(r"link (\d+) pkt/s", status).group(1))
            assert 80 <= rate <= 110
            assert page.get_by_text("deadman required").first.is_visible()
            time.sleep(1.0)
            page.screenshot(path=str(artifacts / "hardware.png"))
            b.close()
    finally:
        console.close()
        emu.terminate()
        emu.wait(timeout=20)


@pytest.mark.browser
def test_a_held_deadman_drives_the_robot_with_ten_other_browsers(params, artifacts):
    """Hardware mode's own process against the emulator process, 10 other clients connected:
    Chromium holds "Hold to drive" for 8 s; the robot's reference in force (its telemetry) rises
    exactly once and the robot follows; letting go zeroes it within 0.3 s of the pointer going
    up, plus the link's latency."""
    pw_mod = pytest.importorskip("playwright.sync_api")
    from app.console.process import SessionSpec
    from app.console.server import start_console
    from app.console.teleop import HOLD_TIMEOUT_S
    from tests import browser as br
    tport, cport = free_udp_port(), free_udp_port()
    emu = start_emulator(tport, cport, duration=120.0, profile="ideal")
    console = start_console(SessionSpec("hardware", params, telemetry_port=tport,
                                        robot=("127.0.0.1", cport)), port=0, light=True)
    try:
        br.wait_until(lambda: console.session.latest.robot_time is not None, timeout=20)
        with pw_mod.sync_playwright() as pw:
            ours = br.chromium_pids()
            crowd = br.launch(pw)
            br.open_crowd(crowd, console.url, 10)
            br.renice_browsers(exclude=ours)
            b = br.launch(pw)
            page = br.open_console(b, console.url, 1024, 720)
            br.press_slider(page, "x velocity ref [m/s]", "ArrowRight", 20)
            br.wait_until(lambda: console.session.latest.targets[0] == pytest.approx(0.2))
            assert console.session.latest.refs[Output.XDOT] == 0.0
            seen = []
            console.session.add_sink(lambda s: seen.append((time.time(), s)))
            released = br.hold_button(page, "Hold to drive", 8.0)
            time.sleep(1.0)
            assert len(console.server.get_clients()) >= 11
            b.close()
            crowd.close()
        held = [s for t, s in seen if t < released]
        x_ref = [s.refs[Output.XDOT] for s in held]  # the robot's reference in force
        assert br.rises(x_ref) == 1 and max(x_ref) == pytest.approx(0.2)
        first = next(i for i, r in enumerate(x_ref) if r > 0.02)
        assert min(x_ref[first:]) > 0.02  # not a single gap while held
        assert np.mean([s.main.y[Output.XDOT] for s in held[-100:]]) == pytest.approx(0.2,
                                                                                  abs=0.02)
        zero = next(t for t, s in seen if t >= released and s.refs[Output.XDOT] == 0.0)
        assert zero - released < 0.3 + 0.1  # the release, then the robot's next telemetry
        gap = max(s.deadman_max_gap_s for s in held)
        assert gap < HOLD_TIMEOUT_S
        (artifacts / "deadman-hardware.txt").write_text(
            f"largest heartbeat gap {gap * 1e3:.0f} ms, pointer up to the robot's reference at "
            f"zero {(zero - released) * 1e3:.0f} ms, with 10 other clients\n")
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
