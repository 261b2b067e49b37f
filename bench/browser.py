"""Debian's headless Chromium driving the console (Playwright, never a downloaded browser): the
one way the benchmarks and the browser tests (``tests/browser.py``) open a page.

On a machine without a GPU a page renders the console's WebGL scene in software, on the same
cores as the console it measures, and viser draws every frame it can while updates come. So a
page here draws at most :data:`PAGE_FRAME_RATE` frames a second at :data:`PAGE_CANVAS_SCALE` of
the pixels (the GUI is laid out and hit-tested as ever), Chromium's raised priorities are taken
back (:func:`no_raised_priority`), and the other clients of a load test run at the lowest
priority (:func:`renice_browsers`). Costs: ``docs/measurements.md``, "Browsers".
"""

from __future__ import annotations

import os

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--disable-quic"]


def launch(pw, *extra_args: str):
    """Debian's Chromium, headless, through Playwright's ``pw``."""
    return pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                              args=CHROMIUM_ARGS + list(extra_args))


PAGE_FRAME_RATE = 10.0
"""Frames per second a page draws at most (below what software rendering reaches anyway)."""
PAGE_CANVAS_SCALE = 0.5
"""The 3D view's pixels per CSS pixel on a page (viser's ``fixedDpr``)."""


def frame_rate_cap(fps: float) -> str:
    """A page script that lets the page draw at most ``fps`` frames per second: its
    ``requestAnimationFrame`` callbacks run on a timer. (viser also applies its websocket
    messages in these callbacks: a message waits at most ``1 / fps``.)"""
    return (f"window.requestAnimationFrame = cb => setTimeout(() => cb(performance.now()), "
            f"{1000.0 / fps:.0f});")


def open_console(browser, url: str, width: int = 1400, height: int = 900,
                 timeout_s: float = 30.0, init_scripts: tuple[str, ...] = ()):
    """A page of the console at ``url``, loaded and taken as a client: drawing at most
    :data:`PAGE_FRAME_RATE` frames per second, its 3D view at :data:`PAGE_CANVAS_SCALE`;
    ``init_scripts`` run before the page's own (a test's stand-ins)."""
    page = browser.new_page(viewport={"width": width, "height": height})
    page.add_init_script(frame_rate_cap(PAGE_FRAME_RATE))
    for script in init_scripts:
        page.add_init_script(script)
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
    """Every Chromium thread above the normal priority back to nice 0: Chromium run as root
    raises its browser and GPU processes to nice -8 (display-critical work), which here, rendering
    in software, would preempt the console's own 100 Hz loops."""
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
    """Lowest CPU priority for every Chromium process but ``exclude`` (a load test's other
    clients, which in use run on machines of their own).

    Two settings, because Playwright starts Chromium in a session of its own: with the
    kernel's autogroup scheduling a thread's nice only ranks it within its session's group, and
    the groups share the CPU as equals. So the browsers' group gets nice 19 too
    (``/proc/<pid>/autogroup``), not only their threads."""
    for pid in chromium_pids() - set(exclude):
        try:
            for tid in _threads(pid):
                os.setpriority(os.PRIO_PROCESS, tid, 19)
            with open(f"/proc/{pid}/autogroup", "w") as f:
                f.write("19")
        except OSError:
            pass
