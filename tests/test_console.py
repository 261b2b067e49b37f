"""The console: lifecycle (start, stop, port freed, Ctrl-C, host warning) and, in a real
headless Chromium, what the user sees and changes."""

import contextlib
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
from app.console.dashboard import weight_label
from app.console.process import SessionSpec
from app.console.server import host_warning, start_console
from app.console.simcore import SessionConfig
from app.console.teleop import HOLD_TIMEOUT_S
from controllers import lqg
from rada_model.names import INPUT_NAMES
from rada_model.parameter_sets import parameter_set
from tests import browser as br
from tests.helpers import free_port, readline_within, wait_until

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
        wait_until(lambda: c.session.latest.t > 0.1, timeout=30, what="the session running")
    finally:
        c.close()
    assert port_is_free(port)
    assert not c.session.alive and not c.dashboard._thread


@pytest.mark.realtime  # a console's stop is bounded in wall time (10 s): not at idle priority
def test_ctrl_c_stops_the_console_cleanly_and_frees_the_port():
    port = free_port()
    proc = subprocess.Popen([*RADA, "sim", "--light", "--port", str(port)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        line = ""
        end = time.monotonic() + 60
        while "RADA console" not in line and time.monotonic() < end:
            line = readline_within(proc.stdout, max(0.1, end - time.monotonic()))
        # the port the console serves (a port taken meanwhile is refused: one line, exit 2)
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


FOLDERS = ("Run", "Controller", "Teleop", "Keyboard and gamepad", "LQG weights", "PID gains",
           "Margins", "Robustness", "Disturbances", "Plots", "Step test")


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
    br.press_slider(page, weight_label("Q_x", "phi"), "End")
    br.wait_until(lambda: pole() != before, timeout=8)
    assert pole() > before  # a heavy roll weight makes the slowest pole slower here
    page.get_by_role("button", name="Reset to thesis weights").click()
    br.wait_until(lambda: pole() == before, timeout=8)
    # dragged with the mouse: the slider's value label does not cover the readout
    thumb = br.slider(page, weight_label("Q_x", "phi"))
    thumb.scroll_into_view_if_needed()
    box = thumb.bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] / 2 + 25, box["y"] + box["height"] / 2, steps=5)
    time.sleep(0.8)
    label = page.locator(".mantine-Slider-label").first.bounding_box()
    shown = readout.bounding_box()
    page.mouse.up()
    assert label is not None and shown is not None
    assert label["y"] >= shown["y"] + shown["height"] or \
        label["y"] + label["height"] <= shown["y"], (label, shown)
    page.get_by_role("button", name="Reset to thesis weights").click()
    br.wait_until(lambda: pole() == before, timeout=8)


@pytest.mark.browser
def test_the_margins_follow_a_redesign(page, console, artifacts):
    """The Margins folder: every input's margins, the weakest named, its Bode plot and the
    pole table; a heavier roll weight redesigns and the table changes with it."""
    br.expand_folder(page, "Margins")
    table = page.locator("table").filter(has_text="u_theta").first
    table.wait_for(state="visible", timeout=10000)
    before = table.inner_text()
    for name in INPUT_NAMES:
        assert name in before
    assert page.get_by_text("the weakest loop (smallest delay margin) is at").count() > 0
    assert page.get_by_text("Closed-loop poles").count() > 0
    titles = page.evaluate("""() => Object.values(window.__viserTestpoints.uplots)
        .map(u => u.chart.root.querySelector('.u-title')?.textContent)""")
    assert any(t and t.startswith("Bode of the loop at u_") for t in titles), titles
    br.expand_folder(page, "LQG weights")
    br.press_slider(page, weight_label("Q_x", "phi"), "End")
    br.wait_until(lambda: table.inner_text() != before, timeout=15)
    page.screenshot(path=str(artifacts / "console-margins.png"))
    page.get_by_role("button", name="Reset to thesis weights").click()
    br.wait_until(lambda: table.inner_text() == before, timeout=15)


@pytest.mark.browser
def test_a_refused_design_shows_its_reason_and_keeps_the_controller(page, console, artifacts):
    running = console.session.latest.design_info["lqg"]["rev"]
    br.expand_folder(page, "LQG weights")
    br.press_slider(page, weight_label("Q_I", "psi"), "Home")  # a weight of 0 on the yaw integral
    # the reason, as the user reads it: waited for visible (the design runs in the session
    # process and its text comes with the next GUI update; a count of matches would also take
    # a text in a closed folder)
    page.get_by_text("refused").first.wait_for(state="visible", timeout=8000)
    page.get_by_text("not detectable").first.wait_for(state="visible", timeout=8000)
    page.screenshot(path=str(artifacts / "console-refused.png"))
    assert console.session.latest.design_info["lqg"]["rev"] == running  # the same design runs
    assert console.session.latest.controller == "lqg"
    page.get_by_role("button", name="Reset to thesis weights").click()
    br.wait_until(lambda: page.get_by_text("refused").count() == 0, timeout=8)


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
        t_zero = br.wait_until(lambda: (s := console.session.latest).refs[3] == 0.0 and [s.t],
                               timeout=5)[0]
        assert t_zero - t0 < 1.5  # sim time incl. the websocket's notice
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
    q_psi = weight_label("Q_x", "psi")
    assert q_psi == "Q_x psi [rad⁻²]"
    assert br.slider_box(page, q_psi) == pytest.approx(182.4, abs=0.05)  # 4 digits: the box
    assert br.slider_box(page, weight_label("Q_x", "psidot")) == 0.0
    assert br.slider_box(page, weight_label("Q_I", "xdot")) == pytest.approx(60000.0)
    assert br.slider_box(page, weight_label("Q_v", "psi")) == pytest.approx(100.0)
    br.press_slider(page, q_psi, "ArrowRight", 3)  # one step is a thousandth of the decade
    br.wait_until(lambda: br.slider_box(page, q_psi) == pytest.approx(185.0, abs=0.6))
    page.get_by_role("button", name="Reset to thesis weights").click()
    br.wait_until(lambda: br.slider_box(page, q_psi) == pytest.approx(182.4, abs=0.05))


@pytest.mark.browser
def test_the_step_test_table_names_its_metrics_in_words(page, console):
    """The step test says how far it is while it runs, that it was aborted (and why, without
    figures) when Stop ends it, and its metrics in words when it is done."""
    # what is tested is the table, not the run's timing: the step test at 4x real time
    console.session.submit(cm.SetRate(None, 4.0))
    try:
        console.session.submit(cm.ThesisStep(None, "y"))
        page.get_by_text(re.compile(r"running: \d+\.\d of 20 s")).first.wait_for(timeout=10000)
        console.session.submit(cm.Stop(None))  # aborted: said so, and no figures
        page.get_by_text(re.compile(r"aborted after \d+\.\d of 20 s: Stop was pressed\. No "
                                    r"figures")).first.wait_for(timeout=5000)
        assert page.locator("table").filter(has_text="velocity rise time [s]").count() == 0
        console.session.submit(cm.ThesisStep(None, "x"))
        br.wait_until(lambda: console.session.latest.metrics is not None, timeout=40)
    finally:
        console.session.submit(cm.SetRate(None, 1.0))
    br.wait_until(lambda: page.locator("table").filter(has_text="velocity rise time [s]")
                  .count() > 0, timeout=5)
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
        let_go = br.page_call(page, f"() => {{ {LET_GO[how]}; }}")  # on this process's clock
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
        assert readline_within(proc.stdout).startswith("connected")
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


# ------------------------------------------------------------------ a dead session process
@pytest.mark.realtime
def test_a_killed_session_process_stops_the_console_and_says_so():
    """The session process killed under a running console: one line on the terminal saying
    so, and the command exits 1 (it served the page on, exiting 0)."""
    proc = subprocess.Popen([*RADA, "sim", "--light", "--port", "0"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"},
                            start_new_session=True)
    try:
        line = ""
        end = time.monotonic() + 60
        while "RADA console" not in line and time.monotonic() < end:
            line = readline_within(proc.stdout, max(0.1, end - time.monotonic()))
        kids = [k for k in children(proc.pid)
                if b"app.console.process" in Path(f"/proc/{k}/cmdline").read_bytes()]
        assert len(kids) == 1, kids  # the session process
        t0 = time.monotonic()
        os.kill(kids[0], signal.SIGKILL)
        out, err = proc.communicate(timeout=60)
        took = time.monotonic() - t0
    finally:
        with contextlib.suppress(ProcessLookupError):  # its Monte Carlo children too
            os.killpg(proc.pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.communicate(timeout=10)
    assert proc.returncode == 1, err
    assert "rada: error: the session process died (killed by SIGKILL): the console stops" in err
    assert "Traceback" not in err and "RADA console stopped" in out
    assert took < 15.0  # noticed within a period of the watch, served 3 s more, closed


@pytest.mark.browser
def test_every_page_says_that_the_session_process_died(chromium):
    """Every connected browser gets a notification that stays: the session has stopped, and
    how."""
    import threading

    from app.console.server import notify_clients, watch
    c = start_sim_console(parameter_set())
    pages = []
    try:
        pages = [br.open_console(chromium, c.url) for _ in range(2)]
        os.kill(c.session.pid, signal.SIGKILL)
        why = watch(threading.Event(), 20.0, c.session)
        assert why.startswith("the session process died (killed by SIGKILL)"), why
        notify_clients(c.server, why)
        for p in pages:
            p.get_by_text("The session has stopped").first.wait_for(timeout=15_000)
            assert p.get_by_text("killed by SIGKILL").first.is_visible()
    finally:
        for p in pages:
            p.close()
        c.close()


# ------------------------------------------------------------------ keyboard and gamepad
def watch(console) -> list:
    """Every snapshot from now on, with this process's time of its arrival."""
    seen = []
    console.session.add_sink(lambda s: seen.append((time.time(), s)))
    return seen


def at_rest(console) -> None:
    console.session.submit(cm.Reset())
    br.wait_until(lambda: console.session.latest.refs[3] == 0.0
                  and console.session.latest.targets[0] == 0.0, timeout=10)


def check_one_rise_and_zero(seen, start: int, released: float, level: float, column: int = 3):
    """While held (from ``start`` to ``released``): the reference in force rose exactly once to
    ``level`` and never fell back; after the release it is zero within 0.3 s."""
    held = [s for t, s in seen[start:] if t < released]
    ref = [s.refs[column] for s in held]
    assert br.rises(ref) == 1 and max(ref) == pytest.approx(level), \
        f"{br.rises(ref)} rises, largest {max(ref, default=None)}; gates " \
        f"{sorted({s.gate for s in held})}; {held[-1].message if held else ''}"
    first = next(i for i, r in enumerate(ref) if r > 0.02)
    assert min(ref[first:]) > 0.02  # not a single gap while held
    zero = next(t for t, s in seen if t >= released and s.refs[column] == 0.0)
    assert zero - released < 0.3, f"{zero - released:.3f} s from the release to zero"
    return held, zero - released


@pytest.mark.browser
def test_keys_held_drive_only_while_space_is_held_and_letting_go_stops(deadman_console, chromium,
                                                                      artifacts):
    """rada sim --deadman. Chromium holds W on the 3D view (keyboard.down): the target is the
    keyboard's speed but nothing moves; with Space held as well the x reference in force rises
    once and the robot follows; Space let go with W still down: zero within 0.3 s and it stays
    zero; W let go: the target is zero again (nothing waits for a later press)."""
    console = deadman_console
    page = br.open_console(chromium, console.url, 1024, 720)
    try:
        at_rest(console)
        page.mouse.click(300, 400)  # the focus in the 3D view
        seen = watch(console)
        page.keyboard.down("w")
        br.wait_until(lambda: console.session.latest.targets[0] == pytest.approx(0.2))
        time.sleep(1.0)
        assert all(s.refs[3] == 0.0 for _, s in seen)  # the deadman not held: nothing moves
        start = len(seen)
        page.keyboard.down(" ")
        time.sleep(6.0)
        released = br.key_up(page, " ")
        time.sleep(1.0)
        held, took = check_one_rise_and_zero(seen, start, released, 0.2)
        assert np.mean([s.main.y[3] for s in held[-100:]]) == pytest.approx(0.2, abs=0.02)
        after = [s for t, s in seen if t > released + 0.3]
        assert after and all(s.refs[3] == 0.0 for s in after)  # W still down: it stays zero
        assert after[-1].gate == "deadman released"
        page.keyboard.up("w")
        br.wait_until(lambda: console.session.latest.targets[0] == 0.0, timeout=10)
        gap = max(s.deadman_max_gap_s for s in held)
        (artifacts / "deadman-keyboard-sim.txt").write_text(
            f"largest report gap {gap * 1e3:.0f} ms, Space up to zero {took * 1e3:.0f} ms\n")
    finally:
        page.close()


CAMERA = "() => window.__viserMutable.camera.position.toArray()"


@pytest.mark.browser
def test_keys_repeat_two_at_once_a_release_without_focus_and_the_camera(page, console):
    """Without the deadman: W held drives at the keyboard's speed and its repeats change
    nothing; W and D together drive both axes; the window losing focus while both are down
    zeroes them at once (within 0.3 s; their key-ups come later); while they drove, viser's
    camera did not move with them; with "Keyboard drives" off the same W moves the camera and
    not the robot."""
    console.dashboard.follow = False  # the camera moves only if the keys move it
    page.mouse.click(300, 400)
    cam = page.evaluate(CAMERA)
    page.keyboard.down("w")
    br.wait_until(lambda: console.session.latest.targets[0] == pytest.approx(0.2))
    sent = page.evaluate("() => window.__radaInput.sent")
    for _ in range(5):
        page.keyboard.down("w")  # auto-repeat: Playwright sends these with repeat set
    page.keyboard.down("d")
    br.wait_until(lambda: console.session.latest.targets[1] == pytest.approx(0.2))
    assert console.session.latest.targets[0] == pytest.approx(0.2)
    assert page.evaluate("() => window.__radaInput.keys.size") == 2
    br.wait_until(lambda: console.session.latest.refs[4] == pytest.approx(0.2), timeout=5)
    assert page.evaluate("() => window.__radaInput.sent") > sent  # D (and the heartbeats)
    time.sleep(1.0)
    assert page.evaluate(CAMERA) == pytest.approx(cam, abs=1e-9)  # driving, not the camera
    seen = watch(console)
    offset = br.page_clock_offset(page)
    lost = page.evaluate("() => { window.dispatchEvent(new FocusEvent('blur'));"
                         " return performance.timeOrigin + performance.now(); }") / 1e3 - offset
    time.sleep(1.0)
    zero = next(t for t, s in seen if t >= lost and s.refs[3] == 0.0 and s.refs[4] == 0.0)
    assert zero - lost < 0.3
    assert console.session.latest.targets[0] == 0.0 == console.session.latest.targets[1]
    page.keyboard.up("w")  # the key-ups come after the focus came back: nothing changes
    page.keyboard.up("d")
    time.sleep(0.5)
    assert console.session.latest.refs[3] == 0.0
    br.expand_folder(page, "Keyboard and gamepad")
    uid = br.label(page, "Keyboard drives").get_attribute("for")
    page.locator(f"[id='{uid}']").click()
    br.wait_until(lambda: not page.evaluate("() => window.__radaInput.keyboard"), timeout=5)
    page.mouse.click(300, 400)
    page.keyboard.down("w")
    time.sleep(1.0)
    page.keyboard.up("w")
    moved = np.linalg.norm(np.subtract(page.evaluate(CAMERA), cam))
    assert moved > 0.1 and console.session.latest.targets[0] == 0.0
    page.locator(f"[id='{uid}']").click()  # back on, for the next test
    br.wait_until(lambda: page.evaluate("() => window.__radaInput.keyboard"), timeout=5)
    console.dashboard.follow = True


def pad(page, axes, pressed=()) -> float:
    """Set the stand-in pad's axes and the buttons pressed; returns when the page did, on this
    process's clock (``tests.browser.page_call``)."""
    return br.page_call(page, "([a, b]) => window.__pad.set(a, b)", [list(axes), list(pressed)])


@pytest.mark.browser
def test_a_gamepad_drives_while_its_enable_button_is_held(deadman_console, chromium, artifacts):
    """rada sim --deadman, a scripted stand-in for the Gamepad API (tests/browser.py
    GAMEPAD_STAND_IN). The left stick up without the enable button: nothing moves; LB held:
    one rise of the x reference in force to the stick's speed; LB let go with the stick still
    up: zero within 0.3 s; the pad unplugged while held: zero within 0.3 s. The Teleop folder
    shows the pad's name and its axes."""
    console = deadman_console
    page = br.open_console(chromium, console.url, 1024, 720, gamepad=True)
    try:
        at_rest(console)
        seen = watch(console)
        enable = console.dashboard.drive.enable_button
        pad(page, (0.0, -1.0, 0.0, 0.0))
        br.wait_until(lambda: console.session.latest.targets[0] == pytest.approx(0.2))
        time.sleep(1.0)
        assert all(s.refs[3] == 0.0 for _, s in seen)
        br.expand_folder(page, "Keyboard and gamepad")
        page.get_by_text("RADA test pad").first.wait_for(state="visible", timeout=5000)
        assert page.get_by_text("1: -1.00").count() > 0  # the live axes
        start = len(seen)
        pad(page, (0.0, -1.0, 0.0, 0.0), [enable])
        time.sleep(6.0)
        released = pad(page, (0.0, -1.0, 0.0, 0.0))
        time.sleep(1.0)
        _, took = check_one_rise_and_zero(seen, start, released, 0.2)
        assert all(s.refs[3] == 0.0 for t, s in seen if t > released + 0.3)
        pad(page, (0.0, 0.0, 0.0, 0.0))
        time.sleep(0.5)
        start = len(seen)
        pad(page, (0.0, -1.0, 0.0, 0.0), [enable])
        time.sleep(3.0)
        unplugged = br.page_call(page, "() => window.__pad.unplug()")
        time.sleep(1.0)
        check_one_rise_and_zero(seen, start, unplugged, 0.2)
        page.screenshot(path=str(artifacts / "console-gamepad.png"))
        (artifacts / "deadman-gamepad-sim.txt").write_text(
            f"enable button up to zero {took * 1e3:.0f} ms\n")
    finally:
        page.close()


@pytest.mark.browser
def test_rada_sim_deadman_locks_require_deadman(deadman_console, chromium):
    """The command line asked for the deadman: the box is ticked and disabled in the page, and
    a browser that sends the change anyway is refused (the session says so)."""
    console = deadman_console
    page = br.open_console(chromium, console.url, 1024, 720)
    try:
        uid = br.label(page, "Require deadman").get_attribute("for")
        box = page.locator(f"[id='{uid}']")
        assert box.is_checked() and box.is_disabled()
        console.session.submit(cm.RequireDeadman(None, False))
        br.wait_until(lambda: "stays required" in console.session.latest.message)
        assert console.session.latest.deadman_required
    finally:
        page.close()


@pytest.mark.browser
def test_hold_to_drive_never_moves_when_the_status_changes(page, console):
    """Messages of one line and of many, a push, the step test's progress: the button stays
    where it was, to the pixel. Where it was is where it came to rest after the page loaded (a
    folder opening on the first draw slides it, and a loaded machine draws that slowly)."""
    button = page.get_by_role("button", name="Hold to drive")
    last = [button.bounding_box()["y"]]

    def at_rest():
        time.sleep(0.3)
        y = button.bounding_box()["y"]
        still, last[0] = y == last[0], y
        return still

    br.wait_until(at_rest, what="the page's layout to come to rest")
    y0 = last[0]
    ys = []
    for cmd in (cm.PushMast(None, "pitch"), cm.SelectPlant(None, "no such plant " * 30),
                cm.SetReference(None, "x", 0.1), cm.ThesisStep(None, "x"),
                cm.SelectPlant(None, "x"), cm.Stop(None)):
        console.session.submit(cmd)
        for _ in range(4):
            time.sleep(0.15)
            ys.append((type(cmd).__name__, button.bounding_box()["y"]))
    moved = [(name, y) for name, y in ys if abs(y - y0) >= 0.5]
    assert not moved, f"at rest at {y0}, then {moved}"


PLOTS = """() => Object.values(window.__viserTestpoints.uplots).map(u => ({
  title: u.chart.root.querySelector('.u-title')?.textContent, y: [u.chart.scales.y.min,
  u.chart.scales.y.max], x: [u.chart.scales.x.min, u.chart.scales.x.max],
  ticks: u.chart.axes[1]._values}))"""


def plots(page) -> dict:
    return {p["title"]: p for p in page.evaluate(PLOTS)}


@pytest.mark.browser
def test_the_plots_keep_a_minimum_range_readable_ticks_a_window_and_freeze(page, console,
                                                                           artifacts):
    """At rest the pitch plot spans at least +-0.5 deg (the camera's noise is not stretched
    over its height) with distinct ticks; after a push it grows to the peak; the window can be
    lengthened to 30 s; frozen, the plots stop moving."""
    br.wait_until(lambda: "pitch and roll [deg]" in plots(page), timeout=10)
    time.sleep(1.0)
    p = plots(page)
    for title, half in (("pitch and roll [deg]", 0.5), ("x and y velocity [m/s]", 0.05),
                        ("yaw [deg]", 5.0)):
        lo, hi = p[title]["y"]
        assert lo <= -half and hi >= half, (title, lo, hi)
        ticks = p[title]["ticks"]
        assert len(ticks) >= 3 and len(set(ticks)) == len(ticks), ticks
    console.session.submit(cm.PushMast(None, "pitch"))
    br.wait_until(lambda: max(map(abs, plots(page)["pitch and roll [deg]"]["y"])) > 0.8, 5)
    ticks = plots(page)["pitch and roll [deg]"]["ticks"]
    assert len(set(ticks)) == len(ticks) >= 4 and "0" in ticks
    page.screenshot(path=str(artifacts / "console-plots.png"))
    console.session.submit(cm.SetRate(None, 4.0))
    try:
        console.dashboard.plot_window.value = "30 s"
        br.wait_until(lambda: np.diff(plots(page)["yaw [deg]"]["x"])[0] > 20.0, timeout=15)
        uid = br.label(page, "Freeze plots").get_attribute("for")
        page.locator(f"[id='{uid}']").click()
        br.wait_until(lambda: console.dashboard.plot_freeze.value, timeout=10)  # the server's
        time.sleep(0.5)  # what it sent before is drawn
        frozen = plots(page)["yaw [deg]"]["x"]
        time.sleep(1.5)
        assert plots(page)["yaw [deg]"]["x"] == frozen
        page.locator(f"[id='{uid}']").click()
        br.wait_until(lambda: plots(page)["yaw [deg]"]["x"] != frozen, timeout=5)
    finally:
        console.session.submit(cm.SetRate(None, 1.0))
        console.dashboard.plot_window.value = "10 s"
