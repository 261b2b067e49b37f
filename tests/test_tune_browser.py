"""The hardware console's tuning in the browser, against the robot emulator (its own process):
a design loaded from a file that the Monte Carlo fails is never offered; one that passes is
offered to both browsers but only the driver's send reaches the robot; the status says in
force and how long it took; the design in force saves as a weights TOML; a bad file is one line
in the folder."""

from __future__ import annotations

import contextlib
import os
import time
import tomllib

import pytest

from app.console.process import SessionSpec
from app.console.server import start_console
from controllers.onboard import id_hex
from controllers.weights import preset_data
from tests.clirun import start_emulator
from tests.helpers import free_udp_port, toml_of

pytestmark = pytest.mark.browser

THESIS = {k: [float(x) for x in v] for k, v in preset_data("lqg").items() if k != "controller"}


def unstarve(pid: int) -> None:
    """Every thread of the Monte Carlo child back to nice 0 and its scheduling group to 0: the
    console runs it at the lowest priority (its production choice), which on a machine loaded by
    other work starves it for minutes; the test wants its verdicts, not its priority."""
    with contextlib.suppress(OSError):
        with open(f"/proc/{pid}/autogroup", "w") as f:
            f.write("0")
    with contextlib.suppress(OSError):
        for tid in os.listdir(f"/proc/{pid}/task"):
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, int(tid), 0)


def wait_text(page, text: str, pid: int, timeout: float) -> str:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        unstarve(pid)
        loc = page.locator("p", has_text=text).first  # the whole line, not its bold part
        if page.locator("p", has_text=text).count() and loc.is_visible():
            return loc.inner_text()
        time.sleep(0.5)
    raise AssertionError(f"{text!r} not shown within {timeout:g} s")


def test_only_a_design_that_passed_the_monte_carlo_is_sent_and_only_by_the_driver(
        params, tmp_path, artifacts):
    pw_mod = pytest.importorskip("playwright.sync_api")
    from tests import browser as br
    fragile, good, bad = (tmp_path / "fragile.toml", tmp_path / "good.toml",
                          tmp_path / "bad.toml")
    fragile.write_text(toml_of({**THESIS, "Q_v": [1e5] * 5}))  # 198 of 200 robots hold
    good.write_text(toml_of({**THESIS, "Q_u": [2.0] * 5}))
    bad.write_text("Q_x = [1, 2")
    tport, cport = free_udp_port(), free_udp_port()
    emu = start_emulator(tport, cport, 300.0, "ideal", "lqg")
    console = start_console(SessionSpec("hardware", params, telemetry_port=tport,
                                        robot=("127.0.0.1", cport)), port=0, light=True)
    try:
        br.wait_until(lambda: console.session.latest.robot_time is not None, timeout=15)
        with pw_mod.sync_playwright() as pw:
            b = br.launch(pw)
            a_page = br.open_console(b, console.url, timeout_s=90.0)
            mc = console.dashboard.robust.mc_proc.pid
            send_a = a_page.get_by_role("button", name="Send to robot")
            assert send_a.is_disabled()  # nothing checked yet

            def load(path):
                a_page.locator("input[type=file]").first.set_input_files(str(path))

            load(fragile)
            shown = wait_text(a_page, "failed the gate", mc, 300)
            assert "99.0 % of 200 robots held (needed 100 %)" in shown, shown
            assert send_a.is_disabled()  # not offered
            load(bad)
            a_page.get_by_text("not loaded: bad.toml: not valid TOML").first.wait_for(
                state="visible", timeout=10000)
            load(good)
            wait_text(a_page, "Ready to send", mc, 300)
            br.wait_until(lambda: not send_a.is_disabled(), timeout=30)
            # a second browser, in front (a tab behind is throttled): nobody drives, so its
            # click is refused by the session
            b_page = br.open_console(b, console.url, timeout_s=90.0)
            send_b = b_page.get_by_role("button", name="Send to robot")
            br.wait_until(lambda: not send_b.is_disabled(), timeout=30)
            send_b.dispatch_event("click")
            br.wait_until(lambda: "only the driver" in console.session.latest.message,
                          timeout=10)
            assert console.session.latest.update is None
            assert console.session.latest.controller_id == 0
            a_page.bring_to_front()
            # A drives (its Stop claims the role). The clicks are dispatched to the buttons, as
            # a pointer's would be, without Playwright's wait for a page that stands still (a
            # page drawing the robot at 60 Hz on a loaded machine may not, for long)
            a_page.get_by_role("button", name="Stop").first.dispatch_event("click")
            br.wait_until(lambda: console.session.latest.driver is not None, timeout=10)
            driver = console.session.latest.driver
            b_page.bring_to_front()
            send_b.dispatch_event("click")  # the watcher's click, with a driver: refused too
            br.wait_until(lambda: "only the driver" in console.session.latest.message,
                          timeout=10)
            assert console.session.latest.update is None
            a_page.bring_to_front()
            send_a.dispatch_event("click")  # the driver, not holding the deadman: sent at once
            a_page.get_by_text("in force on the robot").first.wait_for(state="visible",
                                                                       timeout=20000)
            snap = console.session.latest
            assert snap.update.state == "in force" and snap.update.elapsed_s < 1.0
            assert id_hex(snap.controller_id) == snap.design_info["lqg"]["id_hex"]
            assert snap.driver == driver
            a_page.screenshot(path=str(artifacts / "hardware-send.png"))
            with a_page.expect_download(timeout=20000) as dl:
                a_page.get_by_role("button", name="Save design (TOML)").dispatch_event("click")
            saved = tomllib.loads(open(dl.value.path(), encoding="utf-8").read())
            assert saved["controller"] == "lqg" and saved["Q_u"] == [2.0] * 5
            assert saved["Q_x"] == pytest.approx(THESIS["Q_x"], rel=1e-15)
            time.sleep(0.5)
            assert console.session.latest.controller_id == snap.controller_id  # kept
            b.close()
    finally:
        console.close()
        emu.terminate()
        emu.wait(timeout=20)
