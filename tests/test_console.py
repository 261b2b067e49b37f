"""The console: lifecycle (start, stop, port freed, Ctrl-C, host warning) and, in a real
headless Chromium, what the user sees and changes."""

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.console import commands as cm
from app.console.process import SessionSpec
from app.console.server import host_warning, start_console
from app.console.simcore import SessionConfig
from app.console.teleop import HOLD_TIMEOUT_S
from controllers import lqg
from rada_model.parameter_sets import parameter_set
from tests import browser as br
from tests.helpers import free_port

ROOT = Path(__file__).resolve().parent.parent
RADA = [sys.executable, "-m", "app.cli"]


def port_is_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def start_sim_console(params, **config):
    return start_console(SessionSpec("sim", params, config=SessionConfig(**config)), port=0,
                         light=True)


def test_server_starts_and_stops_and_frees_its_port(params):
    c = start_sim_console(params)
    port = int(c.url.rsplit(":", 1)[1])
    try:
        assert c.url.startswith("http://127.0.0.1:")
        assert not port_is_free(port)
        time.sleep(0.3)
        assert c.session.latest.t > 0.1  # running
    finally:
        c.close()
    assert port_is_free(port)
    assert not c.session.alive and not c.dashboard._thread


def test_ctrl_c_stops_the_console_cleanly_and_frees_the_port():
    port = free_port()
    proc = subprocess.Popen([*RADA, "sim", "--light", "--port", str(port)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        line = ""
        end = time.monotonic() + 60
        while "RADA console" not in line and time.monotonic() < end:
            line = proc.stdout.readline()
        # viser moves to the next port if another process took this one meanwhile
        port = int(re.search(r"http://127\.0\.0\.1:(\d+)", line).group(1))
        kids = children(proc.pid)
        assert kids  # the session process
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert "stopped" in out
    assert port_is_free(port)
    assert not [k for k in kids if Path(f"/proc/{k}").exists()]  # stopped with it


def children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, ValueError):
                pass
    return out


def test_anything_but_loopback_warns():
    assert host_warning("127.0.0.1") is None and host_warning("localhost") is None
    assert "anyone on that network can" in host_warning("0.0.0.0")
    assert "SSH tunnel (ssh -N -L PORT:127.0.0.1:PORT" in host_warning("192.168.1.5")
    port = free_port()
    r = subprocess.run([*RADA, "sim", "--light", "--host", "0.0.0.0", "--port", str(port),
                        "--duration", "1"], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0
    assert "WARNING" in r.stderr and "drive the robot" in r.stderr


def test_bad_flags_are_one_line_errors():
    r = subprocess.run([*RADA, "sim", "--port", "99999"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "port must be 0..65535" in r.stderr


# ------------------------------------------------------------------ in a real browser
@pytest.fixture(scope="module")
def console():
    c = start_sim_console(parameter_set())
    yield c
    c.close()


@pytest.fixture(scope="module")
def chromium():
    pw_mod = pytest.importorskip("playwright.sync_api")
    if not Path(br.CHROMIUM).exists():
        pytest.fail("Debian's chromium is not installed (./dev test installs it)")
    with pw_mod.sync_playwright() as pw:
        b = br.launch(pw)
        yield b
        b.close()


@pytest.fixture
def page(console, chromium):
    console.session.submit(cm.Reset())
    p = br.open_console(chromium, console.url)
    yield p
    p.close()
    time.sleep(0.3)


FOLDERS = ("Run", "Controller", "LQG weights", "PID gains", "Teleop", "Disturbances")


@pytest.mark.browser
def test_the_page_shows_the_robot_and_every_folder(page, artifacts):
    box = page.evaluate("""() => Math.max(...[...document.querySelectorAll('canvas')]
                                  .map(c => c.width * c.height))""")
    assert box > 200 * 200
    for f in FOLDERS:
        assert page.get_by_text(f, exact=True).first.is_visible(), f
    for name in ("x velocity [m/s]", "y velocity [m/s]", "yaw [deg]", "pitch [deg]",
                 "roll [deg]"):
        assert br.number(page, name) == pytest.approx(0.0, abs=0.01)
    assert br.label(page, "x velocity ref [m/s]").is_visible()
    time.sleep(1.5)
    page.screenshot(path=str(artifacts / "console.png"))


@pytest.mark.browser
def test_x_velocity_follows_its_slider_and_stop_brings_it_back(page, artifacts):
    br.press_slider(page, "x velocity ref [m/s]", "ArrowRight", 30)
    assert br.slider(page, "x velocity ref [m/s]").get_attribute("aria-valuenow") == "0.3"
    br.wait_until(lambda: abs(br.number(page, "x velocity [m/s]") - 0.3) < 0.02, timeout=8)
    page.screenshot(path=str(artifacts / "console-driving.png"))
    page.get_by_role("button", name="Stop").click()
    br.wait_until(lambda: abs(br.number(page, "x velocity [m/s]")) < 0.01, timeout=8)
    br.wait_until(lambda: br.slider(page, "x velocity ref [m/s]")
                  .get_attribute("aria-valuenow") == "0")


@pytest.mark.browser
def test_a_q_slider_changes_the_poles_readout(page, console):
    br.expand_folder(page, "LQG weights")
    readout = page.get_by_text("closed loop: largest |z|").first

    def pole():
        return float(re.search(r"largest \|z\| = ([0-9.]+)", readout.inner_text()).group(1))

    before = pole()
    assert before == pytest.approx(lqg.design(parameter_set(), "lqg").max_pole, abs=1e-5)
    br.press_slider(page, "Q_x phi", "End")
    br.wait_until(lambda: pole() != before, timeout=8)
    assert pole() > before  # a heavy roll weight makes the slowest pole slower here
    page.get_by_role("button", name="Reset to thesis weights").click()
    br.wait_until(lambda: pole() == before, timeout=8)


@pytest.mark.browser
def test_a_refused_design_shows_its_reason_and_keeps_the_controller(page, console, artifacts):
    running = console.session.latest.design_info["lqg"]
    br.expand_folder(page, "LQG weights")
    br.press_slider(page, "Q_I psi", "Home")  # leftmost: a weight of 0 on the yaw integrator
    # the reason, as the user reads it: waited for visible (the design runs in the session
    # process and its text comes with the next GUI update; a count of matches would also take
    # a text in a closed folder)
    page.get_by_text("refused").first.wait_for(state="visible", timeout=8000)
    page.get_by_text("not detectable").first.wait_for(state="visible", timeout=8000)
    page.screenshot(path=str(artifacts / "console-refused.png"))
    assert console.session.latest.design_info["lqg"] == running  # the same design runs
    assert console.session.latest.controller == "lqg"
    page.get_by_role("button", name="Reset to thesis weights").click()
    br.wait_until(lambda: page.get_by_text("refused").count() == 0, timeout=8)


@pytest.mark.browser
def test_keyboard_hotkeys_move_the_references(page):
    page.mouse.click(400, 450)  # focus the 3D view
    for _ in range(3):
        page.keyboard.press("w")
        time.sleep(0.1)
    def shown(name):
        return float(br.slider(page, name).get_attribute("aria-valuenow"))

    br.wait_until(lambda: shown("x velocity ref [m/s]") == pytest.approx(0.15), timeout=5)
    page.keyboard.press("d")
    br.wait_until(lambda: shown("y velocity ref [m/s]") == pytest.approx(0.05), timeout=5)
    page.keyboard.press("q")
    br.wait_until(lambda: shown("yaw ref [deg]") == pytest.approx(5.0), timeout=5)
    br.wait_until(lambda: br.number(page, "x velocity [m/s]") > 0.1, timeout=8)
    page.keyboard.press(" ")
    br.wait_until(lambda: abs(br.number(page, "x velocity [m/s]")) < 0.01, timeout=8)


@pytest.mark.browser
def test_a_closed_browser_stops_the_robot_it_was_driving(console, chromium):
    console.session.submit(cm.Reset())
    driver = br.open_console(chromium, console.url)
    watcher = br.open_console(chromium, console.url)
    try:
        br.press_slider(driver, "x velocity ref [m/s]", "ArrowRight", 20)
        br.wait_until(lambda: console.session.latest.refs[3] > 0.15, timeout=8)
        assert console.session.latest.driver is not None
        br.press_slider(watcher, "y velocity ref [m/s]", "ArrowRight", 10)
        br.wait_until(lambda: "is watching" in console.session.latest.message, timeout=5)
        assert console.session.latest.targets[1] == 0.0
        driver.close()
        t0 = console.session.latest.t
        br.wait_until(lambda: console.session.latest.refs[3] == 0.0, timeout=5)
        assert console.session.latest.t - t0 < 1.5  # sim time incl. the websocket's notice
        br.wait_until(lambda: abs(br.number(watcher, "x velocity [m/s]")) < 0.01, timeout=8)
    finally:
        if not driver.is_closed():
            driver.close()
        watcher.close()


@pytest.mark.browser
def test_weight_sliders_show_the_weight_itself(page):
    """The box next to a weight's slider reads the weight in force (182 for Q_x psi, 0 for a
    zero weight), not its logarithm."""
    br.expand_folder(page, "LQG weights")
    assert br.slider_box(page, "Q_x psi") == pytest.approx(182.0, abs=0.6)
    assert br.slider_box(page, "Q_x psidot") == 0.0
    assert br.slider_box(page, "Q_I xdot") == pytest.approx(60000.0)
    assert br.slider_box(page, "Q_v psi") == pytest.approx(100.0)
    br.press_slider(page, "Q_x psi", "ArrowRight", 3)  # one step is a thousandth of the decade
    br.wait_until(lambda: br.slider_box(page, "Q_x psi") == pytest.approx(185.0, abs=0.6))
    page.get_by_role("button", name="Reset to thesis weights").click()
    br.wait_until(lambda: br.slider_box(page, "Q_x psi") == pytest.approx(182.0, abs=0.6))


@pytest.mark.browser
def test_the_step_test_table_names_its_metrics_in_words(page, console):
    # what is tested is the table, not the run's timing: the step test at 4x real time
    console.session.submit(cm.SetRate(None, 4.0))
    try:
        console.session.submit(cm.ThesisStep(None, "x"))
        br.wait_until(lambda: console.session.latest.metrics is not None, timeout=40)
    finally:
        console.session.submit(cm.SetRate(None, 1.0))
    br.wait_until(lambda: page.get_by_text("velocity rise time [s]").count() > 0, timeout=5)
    for words in ("stopping time [s]", "peak angle, accelerating [deg]",
                  "rejection time, stopping [s]"):
        assert page.get_by_text(words).count() > 0, words
    table = page.locator("table").filter(has_text="velocity rise time [s]").first.inner_text()
    assert "rise_s" not in table and "reject_stop_s" not in table  # (a tuning spec may show keys)


@pytest.fixture(scope="module")
def deadman_console():
    c = start_sim_console(parameter_set(), deadman_required=True)
    yield c
    c.close()


@pytest.mark.browser
def test_a_held_deadman_drives_without_a_gap_and_letting_go_stops(deadman_console, chromium,
                                                                  artifacts):
    """Chromium holds "Hold to drive" down for 8 s: the x reference in force rises exactly once
    and the robot follows the 0.2 m/s target; letting go zeroes it within 0.3 s of the pointer
    going up. (With 10 other clients and hardware mode's process: tests/test_hardware.py.)"""
    console = deadman_console
    page = br.open_console(chromium, console.url, 1024, 720)
    try:
        console.session.submit(cm.Reset())
        br.press_slider(page, "x velocity ref [m/s]", "ArrowRight", 20)
        br.wait_until(lambda: console.session.latest.targets[0] == pytest.approx(0.2))
        assert console.session.latest.refs[3] == 0.0  # nothing moves without the deadman
        seen = []
        console.session.add_sink(lambda s: seen.append((time.time(), s)))
        released = br.hold_button(page, "Hold to drive", 8.0)
        time.sleep(0.5)
        held = [s for t, s in seen if t < released]
        x_ref = [s.refs[3] for s in held]
        assert br.rises(x_ref) == 1 and max(x_ref) == pytest.approx(0.2)
        first = next(i for i, r in enumerate(x_ref) if r > 0.02)
        assert min(x_ref[first:]) > 0.02  # not a single gap while held
        assert np.mean([s.main.y[3] for s in held[-100:]]) == pytest.approx(0.2, abs=0.02)
        zero = next(t for t, s in seen if t >= released and s.refs[3] == 0.0)
        assert zero - released < 0.3
        assert seen[-1][1].gate == "deadman released"
        gap = max(s.deadman_max_gap_s for s in held)
        assert gap < HOLD_TIMEOUT_S
        (artifacts / "deadman-sim.txt").write_text(
            f"largest heartbeat gap {gap * 1e3:.0f} ms, pointer up to zero "
            f"{(zero - released) * 1e3:.0f} ms\n")
    finally:
        page.close()


LET_GO = {
    "focus lost": "window.dispatchEvent(new FocusEvent('blur'))",
    "page hidden": "Object.defineProperty(document, 'hidden', "
                   "{configurable: true, get: () => true});"
                   " document.dispatchEvent(new Event('visibilitychange'))",
}


@pytest.mark.browser
@pytest.mark.parametrize("how", sorted(LET_GO))
def test_focus_lost_or_page_hidden_while_held_releases_at_once(deadman_console, chromium, how):
    """The pointer stays down on "Hold to drive" while the window loses focus (or the page is
    hidden): the x reference in force is zero within 0.3 s of that event and stays zero while
    the pointer is still down (the page's heartbeats stopped; a new press is needed)."""
    console = deadman_console
    page = br.open_console(chromium, console.url, 1024, 720)
    try:
        console.session.submit(cm.Reset())
        br.press_slider(page, "x velocity ref [m/s]", "ArrowRight", 20)
        br.wait_until(lambda: console.session.latest.targets[0] == pytest.approx(0.2))
        br.aim_at_button(page, "Hold to drive")
        page.mouse.down()
        br.wait_until(lambda: console.session.latest.refs[3] > 0.15, timeout=10)
        seen = []
        console.session.add_sink(lambda s: seen.append((time.time(), s)))
        let_go = page.evaluate(f"() => {{ {LET_GO[how]}; "
                               "return performance.timeOrigin + performance.now(); }") / 1e3
        time.sleep(1.5)  # the pointer is still down
        page.mouse.up()
        zero = next(t for t, s in seen if t >= let_go and s.refs[3] == 0.0)
        assert zero - let_go < 0.3
        after = [s for t, s in seen if zero <= t < let_go + 1.5]
        assert after and all(s.refs[3] == 0.0 for s in after)
        assert after[-1].gate == "deadman released" and not after[-1].deadman_held
    finally:
        page.close()


def test_liveness_reports_a_client_that_stops_answering_and_its_return():
    """By ticks every PING_S: a client whose last pong is older than LINK_TIMEOUT_S is lost,
    once."""
    from app.console.liveness import LINK_TIMEOUT_S, PING_S, Liveness
    seen = []
    lv = Liveness(server=None, submit=seen.append)
    lv.check(10.0, {1, 2})
    lv.last_pong.update({1: 10.0, 2: 10.0})
    for k in range(1, 4):  # up to 10.3
        lv.check(10.0 + k * PING_S, {1, 2})
    assert 10.0 + 3 * PING_S < 10.0 + LINK_TIMEOUT_S and seen == []
    lv.last_pong[2] = 10.3
    lv.check(10.0 + 4 * PING_S, {1, 2})  # 0.4 s since client 1's last pong
    lv.check(10.0 + 4.5 * PING_S, {1, 2})
    assert seen == [cm.ClientLost(1)] and lv.late_checks == 0
    lv.last_pong[1] = 10.5
    lv.check(10.5, {1, 2})
    assert seen[-1] == cm.ClientBack(1) and len(seen) == 2
    lv.check(10.6, {2})  # client 1 disconnected: forgotten, nothing reported
    assert 1 not in lv.last_pong and len(seen) == 2


def test_liveness_does_not_count_its_own_late_check_against_the_clients():
    """The console's loop held off for 0.6 s (the pongs that came meanwhile are still unread):
    nobody is lost at the late check; a client that then stays silent is lost LINK_TIMEOUT_S
    of listening time after its last pong, not sooner."""
    from app.console.liveness import LINK_TIMEOUT_S, PING_S, Liveness
    seen = []
    lv = Liveness(server=None, submit=seen.append)
    lv.check(10.0, {1})
    lv.last_pong[1] = 10.0
    lv.check(10.6, {1})  # 0.5 s late
    assert seen == [] and lv.late_checks == 1
    assert lv.last_pong[1] == pytest.approx(10.5)
    t = 10.6
    while t < 10.5 + LINK_TIMEOUT_S - 1e-9:
        assert seen == []
        t += PING_S
        lv.check(t, {1})
    assert seen == [cm.ClientLost(1)]
    assert t - 10.5 == pytest.approx(LINK_TIMEOUT_S, abs=PING_S + 1e-9)


CLIENT = """
import sys, websockets.sync.client as c
ws = c.connect(sys.argv[1], subprotocols=["viser-v1.1.1"], max_size=None)
print("connected", flush=True)
while True:
    ws.recv()
"""


@pytest.mark.realtime
def test_a_stopped_client_is_lost_within_half_a_second_and_back_when_it_resumes(params):
    """A websocket client that stops answering (SIGSTOP: no pongs, no close) is reported lost
    within 0.5 s; when it resumes, back."""
    c = start_sim_console(params)
    proc = subprocess.Popen([sys.executable, "-c", CLIENT, c.url.replace("http", "ws")],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().startswith("connected")
        lv = c.dashboard.liveness
        br.wait_until(lambda: len(lv.last_pong) == 1, timeout=10)
        (cid,) = lv.last_pong
        time.sleep(0.5)
        assert not lv.lost
        os.kill(proc.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        br.wait_until(lambda: cid in lv.lost, timeout=3, interval=0.005)
        assert time.monotonic() - t0 < 0.5
        os.kill(proc.pid, signal.SIGCONT)
        br.wait_until(lambda: cid not in lv.lost, timeout=3)
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        proc.kill()
        c.close()
