"""Playwright helpers for the browser tests: the console's page driven as the benchmarks drive
it (``bench/browser.py``: Debian's Chromium, never a downloaded browser), and what the tests do
on it (sliders, folders, a held button, a crowd of other clients)."""

from __future__ import annotations

import re
import time

from bench import browser as _bench_browser
from bench.browser import (  # noqa: F401 - CHROMIUM, launch and the pids: the tests use them here
    CHROMIUM,
    chromium_pids,
    frame_rate_cap,
    launch,
    no_raised_priority,
    renice_browsers,
    wait_loaded,
)
from tests import helpers

CROWD_ARGS = ("--process-per-site",)
"""The crowd's browser keeps the tabs of one site in one renderer process, as Chrome does when
memory is short: each page is still a client of its own (its own document, scripts and
websocket); their scripts load with less CPU (``docs/measurements.md``, "Browsers")."""


def launch_crowd(pw):
    """The browser for :func:`open_crowd`'s pages."""
    return launch(pw, *CROWD_ARGS)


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


KEY_UP_RECORDER = """window.__keyUpAt = {};
window.addEventListener('keyup',
    e => { window.__keyUpAt[e.key] = performance.timeOrigin + e.timeStamp; }, true);"""
"""Each key's last key-up time on the page's epoch clock [ms], recorded before the console's own
listener (which stops the event) sees it: :func:`key_up` reads it."""


def open_console(browser, url: str, width: int = 1400, height: int = 900,
                 timeout_s: float = 30.0, gamepad: bool = False):
    """``bench.browser.open_console``, with :data:`KEY_UP_RECORDER` in the page before it
    loads; with ``gamepad``, the scripted pad of :data:`GAMEPAD_STAND_IN` plugged in too."""
    scripts = (KEY_UP_RECORDER, GAMEPAD_STAND_IN) if gamepad else (KEY_UP_RECORDER,)
    return _bench_browser.open_console(browser, url, width, height, timeout_s,
                                       init_scripts=scripts)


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


def wait_until(fn, timeout: float = 10.0, interval: float = 0.1, what: str = "the condition"):
    """:func:`tests.helpers.wait_until`, asking a page at most ten times a second."""
    return helpers.wait_until(fn, timeout, interval, what)


def expand_folder(page, title: str) -> None:
    page.get_by_text(title, exact=True).first.click()
    time.sleep(0.3)


def slider_box(page, text: str) -> float:
    """The number in the box beside the slider labelled ``text`` (what the user reads)."""
    uid = label(page, text).get_attribute("for")
    box = page.locator(f"[id='{uid}']").locator("xpath=..").locator("input").first
    return float(box.input_value())


CROWD_FRAME_S = 1.0
"""A crowd page draws its scene at most once a second (a background tab draws none)."""
CROWD_CANVAS_SCALE = 0.25
"""The 3D view's pixels per CSS pixel on a crowd page (viser's ``fixedDpr``): what the console
sends a client does not depend on it, and the pages load faster (``docs/measurements.md``)."""


LOADED_JS = """() => [...document.querySelectorAll('canvas')].some(c => c.width * c.height > 0)
    && [...document.querySelectorAll('body *')].some(e => e.textContent.trim() === 'Teleop')"""
"""What ``bench.browser.wait_loaded`` waits for (the 3D canvas and the "Teleop" folder), as
one check a test can make of a page without waiting."""


def _loaded(page) -> bool:
    """:data:`LOADED_JS` on ``page``; False while its document is still being replaced."""
    from playwright.sync_api import Error
    try:
        return bool(page.evaluate(LOADED_JS))
    except Error:
        return False


def open_crowd(browser, url: str, n: int, width: int = 480, height: int = 360,
               timeout_s: float = 300.0):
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
    :data:`CROWD_CANVAS_SCALE`. Every page is looked at in turn (:data:`LOADED_JS`) and frozen
    as soon as it has loaded, whichever comes first, so that those still loading get what it
    took; all must have loaded within ``timeout_s`` in all (on a loaded two-core machine the
    last took over 120 s after the one before it). Returns the pages."""
    tabs = browser.new_context(viewport={"width": width, "height": height})
    tabs.add_init_script(frame_rate_cap(1.0 / CROWD_FRAME_S))  # for every page of the context
    pages = [tabs.new_page() for _ in range(n)]
    for p in pages:
        p.goto(f"{url}?fixedDpr={CROWD_CANVAS_SCALE}", wait_until="commit",
               timeout=timeout_s * 1000)
    loading = list(range(n))
    end = time.monotonic() + timeout_s
    while True:
        for i in list(loading):
            if _loaded(pages[i]):
                pages[i].context.new_cdp_session(pages[i]).send(
                    "Page.setWebLifecycleState", {"state": "frozen"})
                loading.remove(i)
        if not loading:
            break
        if time.monotonic() > end:
            raise AssertionError(f"{len(loading)} of the {n} crowd pages not loaded within "
                                 f"{timeout_s:g} s")
        time.sleep(0.5)
    no_raised_priority()
    return pages


def page_clock_offset(page, tries: int = 7) -> float:
    """The page's epoch clock (``performance.timeOrigin + performance.now()``) minus this
    process's ``time.time()`` [s], read at the middle of the shortest of ``tries`` round trips:
    its error is at most half that round trip (one round trip alone, on a loaded machine, can be
    off by more than the release's own way to the console)."""
    best = None
    for _ in range(tries):
        t0 = time.time()
        t_page = page.evaluate("() => performance.timeOrigin + performance.now()") / 1e3
        t1 = time.time()
        if best is None or t1 - t0 < best[0]:
            best = (t1 - t0, t_page - (t0 + t1) / 2)
    return best[1]


def on_this_clock(page, act, page_time) -> float:
    """Run ``act()`` (a Playwright action) and return the page's time of it, ``page_time()``
    (its epoch clock [ms], read afterwards), on this process's clock (``time.time()``): moved by
    the page's clock offset and kept within the call (a page clock a little off cannot put it
    before the action began, or after it returned)."""
    offset = page_clock_offset(page)
    before = time.time()
    act()
    after = time.time()
    at = page_time()
    assert at is not None, "the page recorded no time for the action"
    return min(max(at / 1e3 - offset, before), after)


def hold_button(page, label: str, seconds: float) -> float:
    """Press the button ``label`` with a real pointer for ``seconds`` and let go; returns the
    time the page took the pointer up (the event's own timestamp) on this process's clock
    (:func:`on_this_clock`)."""
    page.evaluate("""() => window.addEventListener('pointerup',
        e => { window.__pointer_up = performance.timeOrigin + e.timeStamp; }, true)""")
    no_raised_priority()
    aim_at_button(page, label)
    page.mouse.down()
    time.sleep(seconds)
    return on_this_clock(page, page.mouse.up, lambda: page.evaluate("() => window.__pointer_up"))


def key_up(page, key: str) -> float:
    """Let go of ``key`` (a one-character key name, as ``e.key`` has it) and return the time the
    page took the key up (:data:`KEY_UP_RECORDER`, so ``page`` is one of :func:`open_console`'s)
    on this process's clock: a release measured from there leaves out the way the key took to
    reach the page, which is the test's, not the console's."""
    return on_this_clock(page, lambda: page.keyboard.up(key), lambda: page.evaluate(
        "(k) => (window.__keyUpAt || {})[k] ?? null", key))


def page_call(page, js: str, arg=None) -> float:
    """Call the page's function ``js`` with ``arg`` and return when it ran on this process's
    clock (:func:`on_this_clock`)."""
    ran = []
    return on_this_clock(page, lambda: ran.append(page.evaluate(
        f"(a) => {{ ({js})(a); return performance.timeOrigin + performance.now(); }}", arg)),
        lambda: ran[0])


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
