"""The deadman's release as an event, also when the pointer never comes up on the page.

viser's "Hold to drive" button sends a heartbeat while the pointer is down on it and a click when
it comes up (``app.console.dashboard``: ``Hold`` and ``HoldReleased``). Three ways of letting go
send neither: the window losing focus (another window, alt-tab), the page being hidden (another
tab, a minimised window) and the browser cancelling the pointer (a touch turned into a scroll).
The heartbeats then stop, or slow to the throttled 1 Hz of a background page, and the session's
heartbeat timeout (``app.console.teleop.HOLD_TIMEOUT_S``) ends the hold: about a second late.

This module gives each page a small script that turns those three into the button's release: on
``blur``, ``visibilitychange`` to hidden, ``pagehide`` or ``pointercancel`` while the button is
held, it cancels the button's pointer (which stops viser's heartbeat timers) and clicks it (which
the server receives as ``HoldReleased``, as for a pointer coming up). So the references go to zero
within the link's latency and one period, as for a pointer up.

viser has no public call to run a script on a page: :func:`install` sends it once per connecting
client through ``app.vendor.viser_private``.
"""

from __future__ import annotations

import json

SCRIPT = """
(() => {
  const label = %(label)s;
  if (window.__radaRelease === label) return;
  window.__radaRelease = label;
  let held = false;
  const button = () => [...document.querySelectorAll("button")]
    .find((b) => b.textContent.trim() === label);
  document.addEventListener("pointerdown", (e) => {
    const b = button();
    if (e.button === 0 && b && b.contains(e.target)) held = true;
  }, true);
  // A pointer coming up is released by the button's own click.
  window.addEventListener("pointerup", () => { held = false; }, true);
  const release = () => {
    if (!held) return;
    held = false;
    const b = button();
    if (!b) return;
    b.dispatchEvent(new PointerEvent("pointercancel", {bubbles: true}));  // viser stops its timers
    b.click();  // the server's HoldReleased
  };
  window.addEventListener("blur", release);
  window.addEventListener("pagehide", release);
  window.addEventListener("pointercancel", (e) => { if (e.isTrusted) release(); }, true);
  document.addEventListener("visibilitychange", () => { if (document.hidden) release(); });
})();
"""


def script(label: str) -> str:
    """The page script for the hold button labelled ``label``."""
    return SCRIPT % {"label": json.dumps(label)}


def install(client, label: str) -> None:
    """Send the release script for the button ``label`` to one viser client (see the module
    docstring); a client that has gone already is ignored."""
    from app.vendor import viser_private
    viser_private.check()  # a viser this was not written for: refused, not swallowed below
    try:
        viser_private.run_javascript(client, script(label))
    except Exception:  # noqa: BLE001 - a vanished client: nothing to release
        pass
