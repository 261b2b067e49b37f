"""Playwright helpers for the browser tests: Debian's Chromium, never a downloaded browser."""

from __future__ import annotations

import os
import re
import time

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--disable-quic"]


def launch(pw, *extra_args: str):
    return pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                              args=CHROMIUM_ARGS + list(extra_args))


CROWD_ARGS = ("--process-per-site",)
"""The crowd's browser keeps the tabs of one site in one renderer process, as Chrome does when
memory is short: each page is still a client of its own (its own document, scripts and
websocket). The ten pages' scripts then took 15-16 s of CPU to load against 23-24 s with a
process each, and the ten loaded in 20-23 s against 22-23 s."""


def launch_crowd(pw):
    """The browser for :func:`open_crowd`'s pages."""
    return launch(pw, *CROWD_ARGS)


PAGE_FRAME_RATE = 10.0
"""Frames per second a test's page draws at most: half of what Chromium draws the console's
scene at in software on this machine anyway (17-22), at a fraction of the cost (the console's
browser tests took 134 s of CPU at 15, 121 s at 10)."""
PAGE_CANVAS_SCALE = 0.5
"""The 3D view's pixels per CSS pixel on a test's page (viser's ``fixedDpr``): the GUI is
laid out and hit-tested as ever, the scene is drawn at a quarter of the pixels."""


def frame_rate_cap(fps: float) -> str:
    """A page script that lets the page draw at most ``fps`` frames per second: its
    ``requestAnimationFrame`` callbacks run on a timer. viser draws on demand, and while
    updates come it draws every frame it can; in software, on two cores, every frame costs
    about 0.1 s of CPU at full size, so a page left at its own pace takes 1.2-1.5 cores and
    starves the console it tests. (viser also applies its websocket messages in these
    callbacks: a message waits at most ``1 / fps``, 100 ms at :data:`PAGE_FRAME_RATE`.)"""
    return (f"window.requestAnimationFrame = cb => setTimeout(() => cb(performance.now()), "
            f"{1000.0 / fps:.0f});")


GAMEPAD_STAND_IN = """
(() => {
  // A scripted stand-in for a real gamepad: navigator.getGamepads() returns one pad in the
  // browser's standard mapping (17 buttons, 4 axes) whose axes and buttons the test sets with
  // window.__pad.set(axes, pressedButtons) and unplugs with window.__pad.unplug(). A real pad
  // is read the same way, once per animation frame, by the console's page script: what the
  // Gamepad API reports is all the page ever sees of a pad.
  const pad = {id: "RADA test pad (STANDARD GAMEPAD)", index: 0, connected: true,
               mapping: "standard", timestamp: 0, axes: [0, 0, 0, 0],
               buttons: Array.from({length: 17}, () => ({pressed: false, touched: false,
                                                        value: 0}))};
  window.__pad = {
    set(axes, pressed) {
      pad.axes = axes.slice();
      pad.buttons = pad.buttons.map((_, i) => {
        const on = pressed.includes(i);
        return {pressed: on, touched: on, value: on ? 1 : 0};
      });
      pad.timestamp = performance.now();
    },
    unplug() { pad.connected = false; window.dispatchEvent(new Event("gamepaddisconnected")); },
  };
  Object.defineProperty(navigator, "getGamepads", {configurable: true,
    value: () => [pad.connected ? pad : null, null, null, null]});
})();
"""
"""The gamepad stand-in a test injects before the page loads (``open_console(gamepad=True)``)."""


def open_console(browser, url: str, width: int = 1400, height: int = 900,
                 timeout_s: float = 30.0, gamepad: bool = False):
    """A page of the console at ``url``, loaded: drawing at most :data:`PAGE_FRAME_RATE`
    frames per second, its 3D view at :data:`PAGE_CANVAS_SCALE`; with ``gamepad``, the
    scripted pad of :data:`GAMEPAD_STAND_IN` plugged in."""
    page = browser.new_page(viewport={"width": width, "height": height})
    page.add_init_script(frame_rate_cap(PAGE_FRAME_RATE))
    if gamepad:
        page.add_init_script(GAMEPAD_STAND_IN)
    page.goto(f"{url}?fixedDpr={PAGE_CANVAS_SCALE}", timeout=timeout_s * 1000)
    wait_loaded(page, timeout_s)
    wait_connected(page, timeout_s)
    no_raised_priority()
    return page


def wait_loaded(page, timeout_s: float) -> None:
    """Until the page shows its 3D canvas and the GUI's "Teleop" folder."""
    page.wait_for_function("""() => [...document.querySelectorAll('canvas')]
                                     .some(c => c.width * c.height > 0)""",
                           timeout=timeout_s * 1000)
    page.get_by_text("Teleop", exact=True).first.wait_for(timeout=timeout_s * 1000)


def wait_connected(page, timeout_s: float) -> None:
    """Until the console has taken the page as a client: its "You are client N" line, the
    deadman's release script (``app.console.release``) and the input script
    (``app.console.inputs``), all sent when the client connects."""
    page.get_by_text("You are client").first.wait_for(timeout=timeout_s * 1000)
    page.wait_for_function("() => window.__radaRelease !== undefined"
                           " && window.__radaInput !== undefined", timeout=timeout_s * 1000)


def label(page, text: str):
    return page.locator("label").filter(has_text=re.compile("^" + re.escape(text) + "$")).first


def slider(page, text: str):
    uid = label(page, text).get_attribute("for")
    return page.locator(f"[id='{uid}'] [role=slider]").first


def press_slider(page, text: str, key: str, times: int = 1) -> None:
    s = slider(page, text)
    s.scroll_into_view_if_needed()
    s.focus()
    for _ in range(times):
        page.keyboard.press(key)


def number(page, text: str) -> float:
    return float(page.get_by_label(text, exact=True).first.input_value())


def wait_until(fn, timeout: float = 10.0, interval: float = 0.1):
    end = time.monotonic() + timeout
    last = None
    while time.monotonic() < end:
        last = fn()
        if last:
            return last
        time.sleep(interval)
    raise AssertionError(f"condition not met within {timeout} s (last value {last!r})")


def expand_folder(page, title: str) -> None:
    page.get_by_text(title, exact=True).first.click()
    time.sleep(0.3)


def chromium_pids() -> set[int]:
    """The process ids of every Chromium process now."""
    out = set()
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                with open(f"/proc/{pid}/comm") as f:
                    if "chrom" in f.read():
                        out.add(int(pid))
            except OSError:
                pass
    return out


def no_raised_priority() -> None:
    """Chromium run as root raises its browser and GPU processes to nice -8 (display-critical
    work). Here the page renders its WebGL scene in software, so those processes would preempt
    the console's own 100 Hz loops on this 2-core machine (in use the browser has a GPU, or a
    machine of its own). Every Chromium thread above the normal priority goes back to nice 0."""
    for pid in chromium_pids():
        try:
            for tid in _threads(pid):
                if os.getpriority(os.PRIO_PROCESS, tid) < 0:
                    os.setpriority(os.PRIO_PROCESS, tid, 0)
        except OSError:  # gone meanwhile
            pass


def _threads(pid: int) -> list[int]:
    """The thread ids of a process (nice is per thread on Linux)."""
    return [int(t) for t in os.listdir(f"/proc/{pid}/task")]


def renice_browsers(exclude: set[int] = frozenset()) -> None:
    """Lowest CPU priority for every Chromium process but ``exclude``: on this 2-core machine
    the clients' software WebGL would otherwise starve the server, which in use runs on its own
    machine.

    Two settings, because Playwright starts Chromium in a session of its own: with the
    kernel's autogroup scheduling (``/proc/sys/kernel/sched_autogroup_enabled``) a thread's
    nice only ranks it within its session's group, and the groups share the CPU as equals. So
    the browsers' group gets nice 19 too (``/proc/<pid>/autogroup``), not only their threads."""
    for pid in chromium_pids() - set(exclude):
        try:
            for tid in _threads(pid):
                os.setpriority(os.PRIO_PROCESS, tid, 19)
            with open(f"/proc/{pid}/autogroup", "w") as f:
                f.write("19")
        except OSError:
            pass


def slider_box(page, text: str) -> float:
    """The number in the box beside the slider labelled ``text`` (what the user reads)."""
    uid = label(page, text).get_attribute("for")
    box = page.locator(f"[id='{uid}']").locator("xpath=..").locator("input").first
    return float(box.input_value())


CROWD_FRAME_S = 1.0
"""A crowd page draws its scene at most once a second (a background tab draws none)."""
CROWD_CANVAS_SCALE = 0.25
"""The 3D view's pixels per CSS pixel on a crowd page (viser's ``fixedDpr``): what the console
sends a client does not depend on it. The ten pages took 23-28 s to load and 9-11 s of the GPU
process's CPU at 0.25, against 28-32 s and 12-14 s at 1; once they were frozen the GPU process
took 0.15-0.19 of a core against 0.31-0.39."""


def open_crowd(browser, url: str, n: int, width: int = 480, height: int = 360,
               timeout_s: float = 120.0):
    """``n`` small pages of the console in ``browser`` (:func:`launch_crowd`), each frozen (as
    Chrome freezes a background tab) once it has loaded: the other clients of a load test. Each
    stays connected and costs the console what any client costs (its scene and GUI updates are
    serialised and sent to it), but none takes this two-core machine's cores from the driver's
    page, as on their own machines they would not. The pages load together (each navigation is
    started before the first has loaded), each draws its scene at most every
    :data:`CROWD_FRAME_S` while it loads (its ``requestAnimationFrame`` deferred; it builds its
    GUI and takes its scene as any page does), and each is frozen as soon as it has loaded. The
    pages are tabs of one browser profile (one context): each is a client of its own, and they
    share the profile's HTTP cache, as a user's tabs do. Their 3D view is drawn at
    :data:`CROWD_CANVAS_SCALE`. Drawing in software at its own pace, the ten took 45 s to load,
    throttled 23 s, as tabs of one profile 18-22 s. Returns the pages."""
    tabs = browser.new_context(viewport={"width": width, "height": height})
    tabs.add_init_script(frame_rate_cap(1.0 / CROWD_FRAME_S))  # for every page of the context
    pages = [tabs.new_page() for _ in range(n)]
    for p in pages:
        p.goto(f"{url}?fixedDpr={CROWD_CANVAS_SCALE}", wait_until="commit",
               timeout=timeout_s * 1000)
    for p in pages:
        wait_loaded(p, timeout_s)
        p.context.new_cdp_session(p).send("Page.setWebLifecycleState", {"state": "frozen"})
    no_raised_priority()
    return pages


def page_clock_offset(page, tries: int = 7) -> float:
    """The page's epoch clock (``performance.timeOrigin + performance.now()``) minus this
    process's ``time.time()`` [s], read at the middle of the shortest of ``tries`` round trips:
    its error is at most half that round trip. (From one round trip, in a loaded hour, it was
    once off by more than the release's own way to the console, and a snapshot after the release
    counted as one before it.)"""
    best = None
    for _ in range(tries):
        t0 = time.time()
        t_page = page.evaluate("() => performance.timeOrigin + performance.now()") / 1e3
        t1 = time.time()
        if best is None or t1 - t0 < best[0]:
            best = (t1 - t0, t_page - (t0 + t1) / 2)
    return best[1]


def hold_button(page, label: str, seconds: float) -> float:
    """Press the button ``label`` with a real pointer for ``seconds`` and let go; returns the
    time the page took the pointer up on this process's clock (``time.time()``): the event's own
    timestamp, moved by the page's clock offset, and kept within the call that let go (a page
    clock a little off cannot put the release before the pointer went up, or after)."""
    page.evaluate("""() => window.addEventListener('pointerup',
        e => { window.__pointer_up = performance.timeOrigin + e.timeStamp; }, true)""")
    no_raised_priority()
    aim_at_button(page, label)
    page.mouse.down()
    time.sleep(seconds)
    offset = page_clock_offset(page)
    before = time.time()
    page.mouse.up()
    after = time.time()
    up = page.evaluate("() => window.__pointer_up") / 1e3 - offset
    return min(max(up, before), after)


def aim_at_button(page, label: str, tries: int = 20) -> None:
    """Move the pointer onto the button ``label`` and check that it is the button under the
    pointer now: the status lines above it change height as their text changes, so a box taken
    a moment earlier may have moved (a press there would hit "Stop", or nothing)."""
    button = page.get_by_role("button", name=label)
    button.scroll_into_view_if_needed()
    for _ in range(tries):
        box = button.bounding_box()
        x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        page.mouse.move(x, y)
        under = page.evaluate("""([x, y, label]) => {
            const b = document.elementFromPoint(x, y)?.closest('button');
            return b !== null && b !== undefined && b.textContent.trim() === label; }""",
                              [x, y, label])
        if under:
            return
    raise AssertionError(f"the button {label!r} kept moving from under the pointer")


def rises(values, level: float = 0.02) -> int:
    """How many times ``values`` goes from at most ``level`` to above it."""
    import numpy as np
    v = np.asarray(values)
    return int(np.count_nonzero((v[1:] > level) & (v[:-1] <= level)))
