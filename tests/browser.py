"""Playwright helpers for the browser tests: Debian's Chromium, never a downloaded browser."""

from __future__ import annotations

import re
import time

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--disable-quic"]


def launch(pw):
    return pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)


def open_console(browser, url: str, width: int = 1400, height: int = 900,
                 timeout_s: float = 30.0):
    page = browser.new_page(viewport={"width": width, "height": height})
    page.goto(url, timeout=timeout_s * 1000)
    page.wait_for_function("""() => [...document.querySelectorAll('canvas')]
                                     .some(c => c.width * c.height > 0)""",
                           timeout=timeout_s * 1000)
    page.get_by_text("Teleop", exact=True).first.wait_for(timeout=timeout_s * 1000)
    time.sleep(1.0)
    return page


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
