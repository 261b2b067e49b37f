"""Motion capture (app/mocap): specs and frames, the status by ticks with a made-up clock, the
replay source, the client as its own process (replay; the motioncapture package's mock type and
a system that never answers, when the package is installed), the hardware core logging poses on
the robot's timelines, and ``rada compare --positions mocap``."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.console import commands as cm
from app.console.hardware import HardwareCore
from app.mocap.source import (
    CONNECT_TIMEOUT_S,
    STALE_AFTER_S,
    MocapMonitor,
    MocapSource,
    parse_spec,
    pose_in_earth_frame,
    read_replay,
)
from app.snapshot import Health
from rada_model.kinematics import rot_ep
from tests.clirun import rada, start_emulator
from tests.helpers import free_udp_port, wait_until
from tests.test_hardware import FakeClock, ScriptedRobot, period, rows

ROOT = Path(__file__).resolve().parent.parent
RADA = [sys.executable, "-m", "app.cli"]
RX_PI = np.diag([1.0, -1.0, -1.0])
try:
    import motioncapture  # noqa: F401 - only whether the optional package is there
    HAVE_MOTIONCAPTURE = True
except ImportError:
    HAVE_MOTIONCAPTURE = False
needs_package = pytest.mark.skipif(not HAVE_MOTIONCAPTURE, reason="the [mocap] extra "
                                   "(motioncapture) is not installed")


def quat_matrix(w, x, y, z) -> np.ndarray:
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def write_csv(path: Path, n: int = 50, dt: float = 0.01, bodies=("rada",)) -> Path:
    lines = ["t,body,x,y,z,qw,qx,qy,qz"]
    for k in range(n):
        for b in bodies:
            lines.append(f"{k * dt:.4f},{b},{0.01 * k:.4f},0.5,0.1,1,0,0,0")
    path.write_text("\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------------------- specs, frames
@pytest.mark.parametrize("text, want", [
    ("mock", ("mock", None)), ("vicon:10.0.0.5", ("vicon", "10.0.0.5")),
    ("NatNet:192.168.1.2", ("optitrack", "192.168.1.2")), ("replay:a.csv", ("replay", "a.csv")),
    ("mock:rada(0,0,0,1,0,0,0)", ("mock", "rada(0,0,0,1,0,0,0)"))])
def test_parse_spec(text, want):
    assert parse_spec(text) == want


@pytest.mark.parametrize("text, words", [
    ("kinect", "unknown motion-capture type 'kinect'"), ("vicon", "vicon needs the system's host"),
    ("replay", "replay needs a file"), ("", "unknown motion-capture type")])
def test_bad_specs_are_one_line(text, words):
    with pytest.raises(ValueError, match=words):
        parse_spec(text)


def test_poses_come_into_the_earth_frame():
    assert pose_in_earth_frame((1.0, 2.0, 3.0), (1, 0, 0, 0)) == [1.0, -2.0, -3.0, 0.0, 0.0, 0.0]
    # a quarter turn counter-clockwise seen from above (z up) is psi = -pi/2 with z down
    c = math.sqrt(0.5)
    assert pose_in_earth_frame((0, 0, 0), (c, 0, 0, c))[5] == pytest.approx(-math.pi / 2)
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        pose = pose_in_earth_frame((0, 0, 0), q)
        want = RX_PI @ quat_matrix(*q) @ RX_PI  # the system's rotation seen in the earth frame
        np.testing.assert_allclose(rot_ep(*pose[3:]), want, atol=1e-9)


def test_replay_csv_frames_and_bad_files(tmp_path):
    frames = read_replay(write_csv(tmp_path / "p.csv", 5, bodies=("rada", "other")))
    assert [t for t, _ in frames] == pytest.approx([0.0, 0.01, 0.02, 0.03, 0.04])
    assert set(frames[2][1]) == {"rada", "other"}
    assert frames[2][1]["rada"] == pytest.approx([0.02, -0.5, -0.1, 0, 0, 0])
    bad = tmp_path / "bad.csv"
    for text, words in (("t,body,x\n0,rada,1\n", "missing column"),
                        ("t,body,x,y,z,qw,qx,qy,qz\n0,rada,1,2,x,1,0,0,0\n", "line 2"),
                        ("t,body,x,y,z,qw,qx,qy,qz\n1,a,0,0,0,1,0,0,0\n0,a,0,0,0,1,0,0,0\n",
                         "t goes back"),
                        ("t,body,x,y,z,qw,qx,qy,qz\n", "holds no poses")):
        bad.write_text(text)
        with pytest.raises(ValueError, match=words):
            read_replay(bad)
    with pytest.raises(ValueError, match="cannot read replay file"):
        read_replay(tmp_path / "missing.csv")
    with pytest.raises(ValueError, match="expected FILE.csv or FILE.rrd"):
        read_replay(tmp_path / "p.txt")


# ---------------------------------------------------------------------------- status by ticks
def test_the_status_by_ticks():
    m = MocapMonitor("vicon at 10.0.0.5", "rada", started=100.0)
    assert m.status(101.0) == "mocap: vicon at 10.0.0.5: connecting"
    assert not m.timed_out(100.0 + CONNECT_TIMEOUT_S)
    assert m.timed_out(100.0 + CONNECT_TIMEOUT_S + 0.01)
    assert m.status(106.0) == "mocap: vicon at 10.0.0.5 did not answer within 5 s (no frame)"

    m = MocapMonitor("mock", "rada", started=0.0)
    m.on_connected("mock", 0.2)
    assert m.status(0.3) == "mocap: mock: connected, waiting for a frame"
    for k in range(100):
        assert m.on_frame({"rada": [0.0] * 6, "wand": [1.0] * 6}, 1.0 + 0.01 * k) == [0.0] * 6
    now = 1.0 + 0.01 * 99
    assert m.ok(now) and m.status(now) == "mocap: mock, body 'rada', 100 Hz"
    assert m.status(now + STALE_AFTER_S + 0.1).startswith("mocap: mock: stopped streaming (0.6 s")
    assert not m.ok(now + STALE_AFTER_S + 0.1)
    m.on_frame({"wand": [1.0] * 6}, now + 1.0)  # the body left the volume (or was never set up)
    assert m.status(now + 1.0) == "mocap: no rigid body 'rada' in mock (it streams: wand)"
    assert not m.ok(now + 1.0)
    m.on_frame({}, now + 1.1)
    assert m.status(now + 1.1) == "mocap: no rigid body 'rada' in mock (it streams: none)"
    m.on_error("vicon: connection refused")
    assert m.status(now + 1.2) == "mocap: vicon: connection refused" and not m.ok(now + 1.2)

    m = MocapMonitor("replay of p.csv", "rada", started=0.0)
    m.on_frame({"recorded": [0.0] * 6}, 0.1)  # a replayed recording's one body, any name
    assert m.ok(0.1) and m.poses == 1
    m.on_end("replay of p.csv finished")
    assert m.status(1.0) == "mocap: replay of p.csv: replay of p.csv finished (0.9 s without " \
                            "a frame)"


# ---------------------------------------------------------------------------- the client process
def wait_for(cond, timeout: float, what: str) -> None:
    wait_until(cond, timeout, what=what)


@pytest.mark.realtime
def test_a_replay_streams_at_its_pace_then_says_it_stopped(tmp_path):
    src = MocapSource(f"replay:{write_csv(tmp_path / 'p.csv', 100)}", "rada")
    try:
        wait_for(lambda: src.monitor.frames > 0, 10.0, "no frame from the replay")
        assert "replay of" in src.status() and "body 'rada'" in src.status()
        wait_for(lambda: not src.alive, 10.0, "the replay did not end")
        poses = src.take()
        assert len(poses) == 100
        t = np.array([p[0] for p in poses])
        assert 0.5 < t[-1] - t[0] < 5.0  # about 1 s: paced, not dumped
        assert poses[-1][1] == pytest.approx([0.99, -0.5, -0.1, 0, 0, 0])
        later = time.monotonic() + STALE_AFTER_S + 0.1  # the source's clock (monotonic), ahead
        assert "finished" in src.status(later) and not src.ok(later)
    finally:
        src.close()


@pytest.mark.realtime
def test_a_missing_replay_file_is_one_line_in_the_status(tmp_path):
    src = MocapSource(f"replay:{tmp_path / 'none.csv'}", "rada")
    try:
        wait_for(lambda: not src.alive, 10.0, "the client did not stop")
        wait_for(lambda: "cannot read" in src.status(), 2.0, src.status())
        assert src.status().startswith("mocap: cannot read replay file")
    finally:
        src.close()


@needs_package
@pytest.mark.realtime
def test_the_packages_mock_system_streams_and_a_missing_body_is_named():
    src = MocapSource("mock:rada(1,2,0.1,1,0,0,0);wand(0,0,1,1,0,0,0)", "rada")
    other = MocapSource("mock:wand(0,0,1,1,0,0,0)", "rada")
    try:
        wait_for(lambda: src.monitor.poses >= 3, 15.0, src.status())
        assert src.ok() and "mock, body 'rada'" in src.status()
        assert src.take()[-1][1] == pytest.approx([1.0, -2.0, -0.1, 0.0, 0.0, 0.0], abs=1e-6)
        wait_for(lambda: other.monitor.frames >= 3, 15.0, other.status())
        assert other.status() == "mocap: no rigid body 'rada' in mock (it streams: wand)"
        assert other.take() == []
    finally:
        src.close()
        other.close()


@needs_package
@pytest.mark.realtime
def test_a_system_that_never_answers_is_said_within_5_s_and_never_hangs():
    """``motioncapture.connect('vicon', ...)`` with no server waits forever holding the
    interpreter lock: in its own process it is ended after 5 s, and the status says so."""
    t0 = time.monotonic()
    src = MocapSource("vicon:127.0.0.1", "rada")
    try:
        assert src.status().endswith("connecting")
        while src.alive:
            src.poll()
            assert time.monotonic() - t0 < CONNECT_TIMEOUT_S + 5.0, "never ended"
            time.sleep(0.05)
        took = time.monotonic() - t0
        assert CONNECT_TIMEOUT_S <= took < CONNECT_TIMEOUT_S + 3.0
        assert src.status() == "mocap: vicon at 127.0.0.1 did not answer within 5 s (no frame)"
    finally:
        t1 = time.monotonic()
        src.close()
        assert time.monotonic() - t1 < 3.0


# ---------------------------------------------------------------------------- the hardware core
class FakeMocap:
    """A motion-capture source driven by the test (the interface HardwareCore uses)."""

    def __init__(self):
        self.poses, self.closed, self.text, self.good = [], False, "mocap: fake", True

    def poll(self, now):
        pass

    def take(self):
        out, self.poses = self.poses, []
        return out

    def status(self, now=None):
        return self.text

    def ok(self, now=None):
        return self.good

    def close(self):
        self.closed = True


def test_the_core_logs_poses_on_the_robots_timelines_and_shows_them(params, tmp_path):
    from app.record.writer import open_recorder
    clock, mocap = FakeClock(), FakeMocap()
    rrd = tmp_path / "mocap.rrd"
    rec = open_recorder(str(rrd), mode="hardware", params=params)
    robot_port = free_udp_port()
    core = HardwareCore(params, 0, ("127.0.0.1", robot_port), recorder=rec, clock=clock,
                        mocap=mocap, unauthenticated=True)  # a scripted real robot
    robot = ScriptedRobot(core, robot_port)
    try:
        mocap.poses.append((clock.now, [9.0] * 6))  # before any telemetry: no robot time yet
        core.step(clock.now)
        assert core.mocap_logged == 0
        for k in range(30):
            mocap.poses.append((clock.now + 0.004, [0.01 * k, 0.5, 0.0, 0.0, 0.0, 0.1]))
            period(core, robot, clock, [cm.Hold(1)] if k % 5 == 0 else [])
        snap = core.snapshot(Health())
        assert snap.mocap == pytest.approx([0.29, 0.5, 0.0, 0.0, 0.0, 0.1])
        assert snap.health.mocap == "mocap: fake" and core.mocap_logged == 30
        mocap.good = False
        core.step(clock.now)
        assert core.snapshot(Health()).mocap is None  # nothing drawn from a stopped stream
    finally:
        core.close()
        robot.close()
        rec.close()
    assert mocap.closed
    assert rows(rrd, "/mocap/x") == 30 and rows(rrd, "/mocap/x", "robot_time") == 30
    frames = read_replay(rrd)  # and a recording replays as a source
    assert len(frames) == 30 and frames[-1][1]["recorded"] == pytest.approx(
        [0.29, 0.5, 0.0, 0.0, 0.0, 0.1])
    # each pose sits on the robot's clock: 4 ms after the packet that arrived before it
    t_real = real_times(rrd)
    assert [t for t, _ in frames] == pytest.approx(list(t_real + 0.004), abs=1e-6)


def real_times(rrd: Path, entity: str = "/real/x") -> np.ndarray:
    """The ``robot_time`` of each row of ``entity`` [s]."""
    from rerun.chunk import RrdReader
    df = RrdReader(str(rrd)).stream().collect().reader(index="robot_time",
                                                       contents=[entity]).to_pandas()
    df = df.dropna(subset=[f"{entity}:Scalars:scalars"])
    return np.array([t.total_seconds() for t in df["robot_time"]])


@pytest.mark.realtime
def test_rada_hardware_with_a_replayed_mocap_and_rada_compare_takes_its_positions(tmp_path):
    tport, cport = free_udp_port(), free_udp_port()
    poses = write_csv(tmp_path / "poses.csv", 2000)  # 20 s of poses, x growing 1 m/s
    rrd = tmp_path / "run.rrd"
    emu = start_emulator(tport, cport, 30.0, "ideal", "lqg")
    try:
        con = subprocess.run([*RADA, "hardware", "--telemetry-port", str(tport), "--robot",
                              f"127.0.0.1:{cport}", "--port", "0", "--light", "--record",
                              str(rrd), "--duration", "4", "--mocap", f"replay:{poses}"],
                             cwd=ROOT, capture_output=True, text=True, timeout=180)
    finally:
        emu.terminate()
        emu.communicate(timeout=30)
    assert con.returncode == 0, con.stderr
    # Logged at the replay's 100 Hz from the first pose on (the client is a process of its own:
    # in a loaded hour the 4 s run had poses for its last 1.45 s only), at least 1 s of them.
    t = real_times(rrd, "/mocap/x")
    assert len(t) >= 100, con.stdout
    assert len(t) >= 0.9 * (t.max() - t.min()) / 0.01, (len(t), t.max() - t.min())
    r = subprocess.run([*RADA, "compare", str(rrd), "--positions", "mocap", "--json", "--out",
                        str(tmp_path / "c.rrd")], cwd=ROOT, capture_output=True, text=True,
                       timeout=180)
    assert r.returncode == 0, r.stderr
    notes = json.loads(r.stdout)["notes"]
    assert any("positions from the motion capture" in note for note in notes), notes
    bad = subprocess.run([*RADA, "compare", str(poses), "--positions", "mocap"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr


@pytest.mark.parametrize("flags, words", [
    (("--mocap", "kinect"), "unknown motion-capture type 'kinect'"),
    (("--mocap", "vicon"), "vicon needs the system's host"),
    (("--mocap", "mock", "--mocap-body", " "), "--mocap-body"),
])
def test_bad_mocap_flags_are_one_line(flags, words):
    r = rada("hardware", "--telemetry-port", "0", "--robot", "127.0.0.1:9", "--port", "0",
             *flags, check=False)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert words in r.stderr


@pytest.mark.browser
def test_the_console_draws_the_mocap_outline_and_says_its_status(params, artifacts, tmp_path):
    pw_mod = pytest.importorskip("playwright.sync_api")
    from app.console.process import SessionSpec
    from app.console.server import start_console
    from tests import browser as br
    poses = tmp_path / "poses.csv"
    lines = ["t,body,x,y,z,qw,qx,qy,qz"]
    for k in range(3000):  # beside the robot, toward the ghost, the mast tilted 10 degrees
        a = 0.2 * k * 0.01
        lines.append(f"{k * 0.01:.2f},rada,{0.4 + 0.1 * math.cos(a):.4f},"
                     f"{0.5 + 0.1 * math.sin(a):.4f},0,"
                     f"{math.cos(0.0873):.6f},{math.sin(0.0873):.6f},0,0")
    poses.write_text("\n".join(lines) + "\n")
    tport, cport = free_udp_port(), free_udp_port()
    emu = start_emulator(tport, cport, 60.0, "ideal", "lqg")
    console = start_console(SessionSpec("hardware", params, telemetry_port=tport,
                                        robot=("127.0.0.1", cport), mocap=f"replay:{poses}"),
                            port=0, light=True)
    try:
        br.wait_until(lambda: console.session.latest.mocap is not None, timeout=20)
        with pw_mod.sync_playwright() as pw:
            b = br.launch(pw)
            page = br.open_console(b, console.url)
            br.wait_until(lambda: page.get_by_text("mocap: replay").count() > 0, timeout=20)
            status = page.get_by_text("mocap: replay").first.inner_text()
            assert "body 'rada'" in status and " Hz" in status, status
            time.sleep(1.0)
            page.screenshot(path=str(artifacts / "hardware-mocap.png"))
            outline = console.dashboard.outline
            assert outline.lines.visible and outline.pose is not None  # drawn, and moving
            b.close()
        assert console.session.latest.mocap[3] == pytest.approx(0.1745, abs=1e-3)  # phi
    finally:
        console.close()
        emu.terminate()
        emu.wait(timeout=20)
