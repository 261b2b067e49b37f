"""Hardware mode end to end: the robot emulator and the console as separate processes on
loopback, the deadman, stale telemetry, and the recording counted against the packets."""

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

from app import session as ss
from app.hardware import HardwareSession, wait_for_telemetry
from rada_model.names import Output

ROOT = Path(__file__).resolve().parent.parent
RADA = [sys.executable, "-m", "app.cli"]
RERUN = str(Path(sys.executable).parent / "rerun")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


def test_console_and_emulator_as_separate_processes_record_every_packet(tmp_path):
    tport, cport = free_udp_port(), free_udp_port()
    rrd = tmp_path / "hw.rrd"
    emu = start_emulator(tport, cport, duration=9.0)
    try:
        con = subprocess.run([*RADA, "hardware", "--telemetry-port", str(tport), "--robot",
                              f"127.0.0.1:{cport}", "--port", "0", "--light", "--record",
                              str(rrd), "--duration", "4"], cwd=ROOT, capture_output=True,
                             text=True, timeout=120)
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


@pytest.fixture
def live(params):
    tport, cport = free_udp_port(), free_udp_port()
    emu = start_emulator(tport, cport, duration=40.0)
    s = HardwareSession(params, tport, ("127.0.0.1", cport))
    s.start()
    try:
        assert wait_for_telemetry(s, 10.0)
        yield s, emu
    finally:
        s.stop()
        emu.terminate()
        emu.wait(timeout=20)


def hold_for(s, seconds: float, client: int = 1):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        s.submit(ss.Hold(client))
        time.sleep(0.05)


def test_teleop_drives_the_robot_only_while_the_deadman_is_held(live):
    s, _ = live
    s.submit(ss.SetReference(1, "x", 0.3))
    time.sleep(1.0)  # target set, deadman not held: nothing may move
    assert s.latest.refs[Output.XDOT] == 0.0  # the robot reports no reference in force
    assert abs(s.latest.main.y[Output.XDOT]) < 0.05
    hold_for(s, 4.0)
    assert s.latest.refs[Output.XDOT] == pytest.approx(0.3, abs=1e-6)
    vel = []
    for _ in range(10):
        s.submit(ss.Hold(1))
        vel.append(s.latest.main.y[Output.XDOT])
        time.sleep(0.05)
    assert np.mean(vel) == pytest.approx(0.3, abs=0.05)  # the (noisy) robot follows
    assert s.latest.shadow.y[Output.XDOT] == pytest.approx(0.3, abs=0.03)  # and the shadow too
    released = time.monotonic()
    while s.latest.refs[Output.XDOT] != 0.0:
        assert time.monotonic() - released < 2.0
        time.sleep(0.01)
    # The console ramps within 0.3 s of its deadman timeout; add the link's own latency.
    assert time.monotonic() - released < 0.3 + ss.DEADMAN_TIMEOUT + 0.15


def test_stale_telemetry_is_shown_and_disables_teleop(live):
    s, emu = live
    s.submit(ss.SetReference(1, "y", 0.2))
    hold_for(s, 0.5)
    assert not s.latest.health.stale
    emu.terminate()
    emu.wait(timeout=20)
    time.sleep(0.4)
    assert s.latest.health.stale
    assert "stale" in s.latest.message
    assert s.latest.targets[1] == 0.0
    assert s.latest.health.packet_rate < 50


def test_the_shadow_runs_the_robots_controller(params):
    tport, cport = free_udp_port(), free_udp_port()
    emu = start_emulator(tport, cport, duration=20.0, controller="pid")
    s = HardwareSession(params, tport, ("127.0.0.1", cport))
    s.start()
    try:
        assert wait_for_telemetry(s, 10.0)
        time.sleep(0.3)
        assert s.latest.controller == "pid" and s.shadow.controller_name == "pid"
        assert s.shadow.mixer.mode == s.shadow.ctrl.mixing  # eq. 5.1 for the PID set
        assert np.allclose(s.latest.shadow.positions, s.latest.main.positions, atol=0.05)
    finally:
        s.stop()
        emu.terminate()
        emu.wait(timeout=20)


def test_simulation_only_controls_are_refused_with_the_robot(live):
    s, _ = live
    for cmd in (ss.PushMast(1, "pitch"), ss.SelectController(1, "pid"), ss.SetNoise(1, True),
                ss.Pause(1, True), ss.RequireDeadman(1, False)):
        s.submit(cmd)
        time.sleep(0.05)
        assert "real robot" in s.latest.message
    assert s.latest.deadman_required and not s.latest.paused


@pytest.mark.browser
def test_the_hardware_console_shows_robot_ghost_and_link_health(params, artifacts):
    pw_mod = pytest.importorskip("playwright.sync_api")
    from app.console import start_hardware_console
    from tests import browser as br
    tport, cport = free_udp_port(), free_udp_port()
    emu = start_emulator(tport, cport, duration=40.0)
    console = start_hardware_console(params, tport, ("127.0.0.1", cport), port=0, light=True)
    try:
        assert wait_for_telemetry(console.session, 10.0)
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
