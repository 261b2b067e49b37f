"""The page's raw input, reported to the console: the keys held and a gamepad, with their ends.

viser's keyboard shortcuts report presses but not releases, and it has no gamepad support, so
each page gets a script of ours (sent as ``app.console.release`` sends its own) that reports
what is held, raw, and nothing else: the teleop component decides what it means
(``app.console.drive``, ``app.console.teleop``). A report is ``{"k": [codes held], "p": pad
name, "a": [axes], "b": [button values], "s": seq}``; the page sends one on every change and,
while anything is held (a key, a button, a stick off its centre), every ``1 / HOLD_HZ`` s, as
"Hold to drive" sends its heartbeats.

* **Keys** (``keydown``/``keyup``, taken in the capture phase before viser's own listeners):
  the drive keys and Space, unless the focus is in a text box or on a slider (where the keys
  edit a value). A key the page takes is not passed on: viser's camera does not move with W or
  the arrows, the page does not scroll, Space does not press a focused button. Key repeat is
  ignored (the key is held already). With "Keyboard drives" off the drive keys go to the
  camera as before; Space is the deadman either way.
* **Gamepad** (the Gamepad API, ``navigator.getGamepads()``, read each animation frame, and
  at each heartbeat period too, so that a page drawing few frames still reads it at
  ``HOLD_HZ``): the first connected pad, or the last one whose button was pressed; its axes
  and buttons rounded to 0.01.
* **Ends.** The window losing focus or the page being hidden reports everything let go at
  once; a key held across such a loss needs a fresh press (its repeats are ignored), a gamepad
  button held across it reads as up until it is let go, and a stick reads as at rest until it
  comes back near its centre. A gamepad disconnected reports no pad. A page that stops running
  its scripts stops its reports, and the session counts their silence as let go
  (``teleop.HOLD_TIMEOUT_S``).

Transport: each client gets a hidden text element of its own (``client.gui.add_text``, not
drawn) whose value the script sets with viser's ``GuiUpdateMessage`` through the page's
``window.__viserMutable.sendMessage`` (viser 1.1.1 exposes its viewer state there; the
``GuiComponentContext`` sender every GUI element uses is throttled to one message per 50 ms and
keeps only the latest, so reports sent through it could swallow the hold button's heartbeats).
``tests/test_console.py`` checks that the page has it.
"""

from __future__ import annotations

import json
import math

from app.console import commands as cm
from app.console.drive import DEADMAN_KEY, DRIVE_KEYS, TURBO_KEYS
from app.console.teleop import HOLD_HZ

ELEMENT_LABEL = "rada-input"
"""The label of each client's hidden report element."""
MAX_KEYS, MAX_AXES, MAX_BUTTONS, MAX_NAME = 16, 16, 32, 120

SCRIPT = """
(() => {
  const uuid = %(uuid)s;
  const prev = window.__radaInput;
  if (prev && prev.uuid === uuid) return;
  if (prev && prev.stop) prev.stop();
  const drive = new Set(%(drive)s), deadman = %(deadman)s, turbo = new Set(%(turbo)s);
  const st = window.__radaInput = {uuid, keyboard: %(keyboard)s, keys: new Set(), seq: 0,
    pad: null, padIndex: -1, blockedButtons: new Set(), blockedAxes: new Set(), last: "",
    sent: 0};
  const typing = (t) => t instanceof Element && (t.isContentEditable ||
    /^(INPUT|TEXTAREA|SELECT)$/.test(t.tagName) || t.closest("[role=slider]") !== null);
  const ours = (code) => code === deadman || (st.keyboard && (drive.has(code) ||
    turbo.has(code)));
  const report = () => {
    const p = st.pad;
    return {k: [...st.keys], p: p ? p.id : "", a: p ? p.axes : [], b: p ? p.buttons : []};
  };
  const held = () => st.keys.size > 0 || (st.pad !== null && (st.pad.buttons.some((b) => b > 0)
    || st.pad.axes.some((a) => Math.abs(a) > 0.02)));
  const send = (force) => {
    const r = report(), text = JSON.stringify(r);
    if (!force && text === st.last) return;
    st.last = text;
    const m = window.__viserMutable;
    if (!m || typeof m.sendMessage !== "function") return;
    st.seq += 1;
    r.s = st.seq;
    st.sent += 1;
    m.sendMessage({type: "GuiUpdateMessage", uuid, updates: {value: JSON.stringify(r)}});
  };
  const down = (e) => {
    if (!ours(e.code) || e.ctrlKey || e.altKey || e.metaKey || typing(e.target)) return;
    e.preventDefault();
    e.stopImmediatePropagation();  // not viser's camera, no scrolling, no button pressed
    if (st.keys.has(e.code) || e.repeat) return;  // a repeat, or held since a focus loss
    st.keys.add(e.code);
    send(false);
  };
  const up = (e) => {
    if (!st.keys.has(e.code)) return;
    e.preventDefault();
    e.stopImmediatePropagation();
    st.keys.delete(e.code);
    send(false);
  };
  const letGo = () => {
    st.keys.clear();
    if (st.pad !== null) {
      st.pad.buttons.forEach((b, i) => { if (b > 0) st.blockedButtons.add(i); });
      st.pad.axes.forEach((a, i) => { if (Math.abs(a) > 0.25) st.blockedAxes.add(i); });
      st.pad = {id: st.pad.id, axes: st.pad.axes.map(() => 0), buttons:
        st.pad.buttons.map(() => 0)};
    }
    send(false);
  };
  const r2 = (v) => Math.round(v * 100) / 100;
  const poll = () => {
    if (st.stopped) return;
    requestAnimationFrame(poll);
    readPad();
  };
  const readPad = () => {
    if (document.hidden || !document.hasFocus()) return;
    const pads = navigator.getGamepads ? [...navigator.getGamepads()] : [];
    const live = pads.filter((p) => p && p.connected);
    for (const p of live) {  // the pad last pressed is the one in the driver's hands
      if (p.index !== st.padIndex && p.buttons.some((b) => b.pressed)) st.padIndex = p.index;
    }
    let p = live.find((q) => q.index === st.padIndex) || live[0] || null;
    if (p === null) {
      if (st.pad !== null) { st.pad = null; st.padIndex = -1; send(false); }
      return;
    }
    st.padIndex = p.index;
    const buttons = p.buttons.map((b, i) => {
      const v = r2(typeof b === "number" ? b : b.value);
      if (st.blockedButtons.has(i)) { if (v > 0) return 0; st.blockedButtons.delete(i); }
      return v;
    });
    const axes = [...p.axes].map((a, i) => {
      const v = r2(a);
      if (st.blockedAxes.has(i)) { if (Math.abs(v) > 0.25) return 0; st.blockedAxes.delete(i); }
      return v;
    });
    st.pad = {id: String(p.id).slice(0, %(max_name)d), axes: axes.slice(0, %(max_axes)d),
              buttons: buttons.slice(0, %(max_buttons)d)};
    send(false);
  };
  window.addEventListener("keydown", down, true);
  window.addEventListener("keyup", up, true);
  window.addEventListener("blur", letGo);
  window.addEventListener("pagehide", letGo);
  const onHidden = () => { if (document.hidden) letGo(); };
  document.addEventListener("visibilitychange", onHidden);
  window.addEventListener("gamepaddisconnected", readPad);
  // the heartbeat's timer reads the pad too: a page that draws few frames (software WebGL,
  // a slow machine) still sees a button let go within a heartbeat period
  const beat = setInterval(() => { readPad(); if (held()) send(true); }, %(period_ms)d);
  st.stop = () => {
    st.stopped = true;
    clearInterval(beat);
    window.removeEventListener("keydown", down, true);
    window.removeEventListener("keyup", up, true);
    window.removeEventListener("blur", letGo);
    window.removeEventListener("pagehide", letGo);
    document.removeEventListener("visibilitychange", onHidden);
  };
  requestAnimationFrame(poll);
})();
"""


def script(uuid: str, keyboard: bool = True) -> str:
    """The page script reporting to the element ``uuid``."""
    return SCRIPT % {"uuid": json.dumps(uuid), "drive": json.dumps(list(DRIVE_KEYS)),
                     "deadman": json.dumps(DEADMAN_KEY), "turbo": json.dumps(list(TURBO_KEYS)),
                     "keyboard": json.dumps(bool(keyboard)),
                     "period_ms": round(1000.0 / HOLD_HZ), "max_name": MAX_NAME,
                     "max_axes": MAX_AXES, "max_buttons": MAX_BUTTONS}


def keyboard_script(on: bool) -> str:
    """The script that turns the page's keyboard driving on or off."""
    return f"if (window.__radaInput) window.__radaInput.keyboard = {json.dumps(bool(on))};"


def parse_report(text: str, client_id: int | None) -> cm.DriveInput | None:
    """A page's report as a command, or ``None`` for anything that is not one (checked: a page
    is not trusted to send what its script would)."""
    try:
        r = json.loads(text)
    except (ValueError, TypeError):
        return None
    if not isinstance(r, dict):
        return None
    keys, pad, axes, buttons, seq = r.get("k", []), r.get("p", ""), r.get("a", []), \
        r.get("b", []), r.get("s", 0)
    if not (isinstance(keys, list) and isinstance(axes, list) and isinstance(buttons, list)
            and isinstance(pad, str)):
        return None
    if len(keys) > MAX_KEYS or len(axes) > MAX_AXES or len(buttons) > MAX_BUTTONS:
        return None
    if not all(isinstance(k, str) and len(k) <= 24 for k in keys):
        return None

    def numbers(values) -> tuple[float, ...] | None:
        out = []
        for v in values:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                return None
            out.append(max(-1.0, min(1.0, float(v))))
        return tuple(out)

    a, b = numbers(axes), numbers(buttons)
    if a is None or b is None:
        return None
    return cm.DriveInput(client_id, keys=tuple(keys), pad=pad[:MAX_NAME], axes=a, buttons=b,
                         seq=int(seq) if isinstance(seq, int) else 0)


def install(client, on_report, keyboard: bool = True):
    """Give one viser client its hidden report element and the page script; ``on_report(
    command)`` gets each report as a ``DriveInput``. Returns the element (``None`` for a client
    that has gone already)."""
    from app.vendor import viser_private
    try:
        element = client.gui.add_text(ELEMENT_LABEL, "", visible=False)
    except Exception:  # noqa: BLE001 - a vanished client
        return None
    cid = client.client_id

    async def on_update(event) -> None:
        cmd = parse_report(event.target.value, cid)
        if cmd is not None:
            on_report(cmd)

    element.on_update(on_update)
    try:
        viser_private.run_javascript(
            client, script(viser_private.gui_element_uuid(element), keyboard))
    except Exception:  # noqa: BLE001 - a vanished client
        return None
    return element


def send_script(client, source: str) -> None:
    """Run ``source`` on one client's page (a client that has gone is ignored)."""
    from app.vendor import viser_private
    try:
        viser_private.run_javascript(client, source)
    except Exception:  # noqa: BLE001 - a client that has gone
        pass
