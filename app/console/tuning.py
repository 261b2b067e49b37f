"""Designs as files and designs to the robot: the console's "Design files" and "Send to robot"
folders, and the gate in front of "Send to robot".

Both folders only read snapshots and submit commands (``app.console.commands``). A design goes
to the robot in three steps, each its own check: the designer refuses one whose closed loop on
the nominal model is not stable (``app.console.designer.design_runtime``); the Robustness folder
flies the candidate through its Monte Carlo over the uncertainty file; :func:`send_gate` offers
"Send to robot" only when that Monte Carlo was of this very design (its family and weights or
gains) and its success rate reaches the threshold the user set (default: every robot). Sending
while the driver holds the deadman asks first (a modal on the driver's page). The session core
(``HardwareCore``) sends only the revision that was checked, only for the driver.

A design file is a weights TOML in the format of ``static/weights/`` (LQG diagonals with
``controller = "lqg"``, or the PID set's loop tables with ``controller = "pid"``);
:func:`design_toml` writes one, :func:`read_design` reads one back, each refusal one line.
Labels are a contract: "Design files", "Save design (TOML)", "Load design (TOML)", "Send to
robot", "success rate needed [%]", "Roll back".
"""

from __future__ import annotations

import html
import math
import tomllib

import numpy as np

from app.console import commands as cm
from controllers.pid import GAIN_KEYS, LOOPS, PIDGains
from controllers.weights import PID_LOOPS, WEIGHT_KEYS, LQGWeights, check_data, kind_of, preset_data
from rada_model.names import INPUT_NAMES, LIN_STATE_NAMES, OUTPUT_NAMES

DEFAULT_THRESHOLD_PCT = 100.0
"""The success rate the Monte Carlo must reach by default: every robot."""
SIZES = (len(LIN_STATE_NAMES), len(INPUT_NAMES), len(OUTPUT_NAMES))
"""The design model's states, inputs and outputs: the sizes of the LQG weights."""


# ---------------------------------------------------------------------------- files
def design_toml(name: str, data: dict | None) -> str:
    """The weights TOML of design ``name`` (``lqg`` or ``pid``) with ``data`` (``None``: the
    thesis's), in the format of ``static/weights/``."""
    if name not in ("lqg", "pid"):
        raise ValueError(f"no design file for {name}: lqg or pid")
    data = preset_data(name) if data is None else data
    if name == "lqg":
        w = LQGWeights.from_mapping({k: data[k] for k in WEIGHT_KEYS}, *SIZES)
        return "# LQG weights saved by the RADA console (eq. 6.16-6.20)\n" + w.to_toml("lqg")
    gains = PIDGains.from_mapping(data).as_mapping()
    lines = ["# PID gains saved by the RADA console (chapter 5)", 'controller = "pid"']
    for loop in LOOPS:
        lines.append(f"[{loop}]")
        lines += [f"{k} = {float(gains[loop][k])!r}" for k in GAIN_KEYS]
    return "\n".join(lines) + "\n"


def read_design(filename: str, content: bytes) -> tuple[str, dict]:
    """(``lqg`` or ``pid``, weights or gains) of a design file; ``ValueError``, one line,
    naming the file, if it is not one."""
    try:
        data = tomllib.loads(content.decode("utf-8"))
    except UnicodeDecodeError:
        raise ValueError(f"{filename}: not a text file") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{filename}: not valid TOML ({' '.join(str(e).split())})") from None
    try:  # the checks of a file given on the command line (argtypes.read_toml)
        check_data(data)
    except ValueError as e:
        raise ValueError(f"{filename}: {e}") from None
    named = data.get("controller")
    if not any(k in data for k in (*WEIGHT_KEYS, *PID_LOOPS)):
        raise ValueError(f"{filename}: neither LQG weights (Q_x, ...) nor PID gains "
                         "([roll], ...)")
    name = kind_of(data)
    if named is not None and named != name:
        held = "LQG weights (Q_x, ...)" if name == "lqg" else "PID gains ([roll], ...)"
        raise ValueError(f"{filename}: controller = \"{named}\" but the file holds {held}: "
                         "a design file is lqg weights or pid gains")
    try:
        if name == "lqg":
            body = {k: v for k, v in data.items() if k != "controller"}
            w = LQGWeights.from_mapping(body, *SIZES)
            out = {k: [float(x) for x in v] for k, v in w.diagonals().items()}
            if any((getattr(w, k) != np.diag(out[k])).any()
                   for k in WEIGHT_KEYS):
                raise ValueError("full (non-diagonal) weight matrices: the sliders hold "
                                 "diagonals only")
            return name, out
        return name, PIDGains.from_mapping({k: v for k, v in data.items()
                                            if k != "controller"}).as_mapping()
    except (ValueError, TypeError, AttributeError) as e:
        raise ValueError(f"{filename}: {' '.join(str(e).split())}") from None


# ---------------------------------------------------------------------------- the gate
def send_gate(candidate: tuple[str, int] | None, info: dict, errors: dict,
              started: dict | None, mc: dict | None, mc_error: str, mc_job: int,
              threshold_pct: float) -> tuple[bool, str]:
    """Whether "Send to robot" may be offered for ``candidate`` (family, revision), and why.

    Parameters
    ----------
    candidate : (str, int) or None
        The design last made in the folders (``None``: none yet).
    info, errors : dict
        ``Snapshot.design_info`` and ``design_errors``.
    started, mc, mc_error, mc_job
        The Robustness folder's latest request (``mc_started``: its job, controller, data),
        its latest summary, error and the job the summary belongs to.
    threshold_pct : float
        The success rate needed [%].
    """
    if candidate is None:
        return False, ("Change a weight or gain (or load a design file): the new design is "
                       "checked, then offered here.")
    name, rev = candidate
    i = info.get(name) or {}
    if name in errors:
        return False, f"**{name}** refused on the nominal model: {errors[name]}"
    if i.get("rev") != rev:
        return False, f"**{name}**: designing..."
    head = (f"**{name}** design {rev} ({i.get('id_hex', '')[:8]}): nominal closed loop "
            f"stable (largest |z| {i['max_pole']:.4f})")
    if (started is None or started.get("controller") != name
            or started.get("data") != i.get("data")):
        return False, head + "; waiting for its Monte Carlo (Robustness)."
    if mc_error:
        return False, head + f"; Monte Carlo failed: {mc_error}"
    if mc is None or mc_job != started["job"] or mc["done"] < mc["total"]:
        done = 0 if mc is None or mc_job != started["job"] else mc["done"]
        return False, head + f"; Monte Carlo running: {done} of {started['robots']} robots."
    rate = 100.0 * mc["success_rate"]
    need = float(threshold_pct)
    if not rate >= need - 1e-9:
        return False, (head + f"; Monte Carlo **failed the gate**: {rate:.1f} % of "
                       f"{mc['total']} robots held (needed {need:g} %). Not offered.")
    return True, (head + f"; Monte Carlo **passed**: {rate:.1f} % of {mc['total']} robots "
                  f"held (needed {need:g} %). Ready to send.")


def update_text(u) -> str:
    """The update's line: what was sent, where it stands, how long it took."""
    if u is None:
        return "Nothing sent yet."
    what = "rollback" if u.kind == "rollback" else f"**{html.escape(u.label or u.id_hex)}**"
    took = f"{u.elapsed_s:.2f} s" if math.isfinite(u.elapsed_s) else "-"
    state = {"pending": f"pending ({u.chunks_acked} of {u.chunks_total} chunks acknowledged)"
             if u.kind != "rollback" else "pending",
             "in force": "**in force** on the robot",
             "refused": f"**refused** by the robot: {u.reason}",
             "rolled back": f"**rolled back** ({u.reason}): the previous controller runs",
             "timed out": "**timed out**: the robot did not answer; the controller it ran "
                          "before keeps running"}.get(u.state, u.state)
    return f"{what} ({u.id_hex[:8]}): {state}, after {took}."


# ---------------------------------------------------------------------------- the folders
class DesignFiles:
    """The "Design files" folder: save the design in force, load one into the sliders.

    ``in_force()`` gives (family, data) of the design in force; ``load(name, data,
    client_id)`` puts a loaded design into the sliders (that client's redesign follows). A
    refusal is one line in the folder.
    """

    def __init__(self, gui, in_force, load):
        self._in_force, self._load = in_force, load
        with gui.add_folder("Design files"):
            gui.add_markdown("*The design in force as a weights TOML (the format of "
                             "static/weights/), or one loaded into the sliders.*")
            self.save = gui.add_button("Save design (TOML)",
                                       hint="download the weights or gains in force")
            self.save.on_click(self._on_save)
            self.upload = gui.add_upload_button("Load design (TOML)", mime_type="*/*",
                                                hint="a weights or gains file; it is designed "
                                                     "and checked like a slider change")
            self.upload.on_upload(self._on_upload)
            self.line = gui.add_markdown("")

    def _on_save(self, e) -> None:
        if e.client is None:
            return
        name, data = self._in_force()
        try:
            text = design_toml(name, data)
        except ValueError as err:
            self.line.content = f"not saved: {err}"
            return
        e.client.send_file_download(f"rada-{name}.toml", text.encode("utf-8"),
                                    save_immediately=True)
        self.line.content = f"saved the {name} design in force as rada-{name}.toml"

    def _on_upload(self, e) -> None:
        if e.client is None:
            return
        f = e.target.value
        try:
            name, data = read_design(f.name, f.content)
        except ValueError as err:
            self.line.content = f"not loaded: {html.escape(str(err))}"
            return
        self._load(name, data, e.client_id)
        self.line.content = f"loaded {html.escape(f.name)} ({name}): designing it"


class SendPanel:
    """The "Send to robot" folder (hardware mode; module docstring).

    ``gate()`` gives (ok, text) now; the send goes through ``session.submit``.
    """

    def __init__(self, gui, session, gate):
        self.session, self._gate = session, gate
        self.candidate: tuple[str, int] | None = None
        with gui.add_folder("Send to robot"):
            gui.add_markdown("*A design from the LQG or PID folder, once the nominal closed "
                             "loop is stable and its Monte Carlo reaches the rate below; "
                             "only the driver sends.*")
            self.threshold = gui.add_number("success rate needed [%]", DEFAULT_THRESHOLD_PCT,
                                            min=0.0, max=100.0, step=0.5,
                                            hint="of the Monte Carlo's robots (Robustness)")
            self.gate_md = gui.add_markdown("")
            self.send = gui.add_button("Send to robot", color="orange", disabled=True,
                                       hint="offered once the design passed both checks")
            self.send.on_click(self._on_send)
            self.status_md = gui.add_markdown(update_text(None))
            gui.add_button("Roll back", hint="the robot returns to the controller before the "
                                             "one in force").on_click(
                lambda e: e.client and session.submit(cm.RollbackController(e.client_id)))

    def _on_send(self, e) -> None:
        if e.client is None:
            return
        ok, _ = self._gate()
        if not ok or self.candidate is None:  # a stale page's click: not offered now
            return
        name, rev = self.candidate
        snap = self.session.latest
        if snap is not None and snap.deadman_held and snap.driver == e.client_id:
            self._confirm(e.client, name, rev)
            return
        self.session.submit(cm.SendDesign(e.client_id, name, rev))

    def _confirm(self, client, name: str, rev: int) -> None:
        """The driver holds the deadman: the robot is being driven; ask first."""
        with client.gui.add_modal("Send to robot while driving?") as modal:
            client.gui.add_markdown(f"You hold the deadman. Send **{name}** design {rev} now? "
                                    "The robot swaps at its next period, bumpless; its "
                                    "watchdog returns to the old one if the mast tips.")
            yes = client.gui.add_button("Send now", color="orange")
            no = client.gui.add_button("Cancel")

            @yes.on_click
            def _(e, modal=modal) -> None:
                modal.close()
                self.session.submit(cm.SendDesign(client.client_id, name, rev))

            @no.on_click
            def _(e, modal=modal) -> None:
                modal.close()

    def update(self, snap) -> None:
        """The gate and the update's line (the GUI thread)."""
        ok, text = self._gate()
        if self.gate_md.content != text:
            self.gate_md.content = text
        if self.send.disabled == ok:
            self.send.disabled = not ok
        line = update_text(snap.update)
        if self.status_md.content != line:
            self.status_md.content = line


# ---------------------------------------------------------------------------- headless
def monte_carlo_gate(params, name: str, data: dict | None) -> tuple[bool, str]:
    """The Robustness folder's Monte Carlo for the command line (``rada hardware --weights``):
    design ``name`` with ``data`` flown through the step test of both axes on the folder's
    ``MC_ROBOTS`` robots of the default uncertainty file, as the folder flies them
    (``robustness.mc_spec``, ``monte_carlo``, ``mc_summary``: its robots of seed ``MC_SEED``,
    its integrator). Returns (every one held, one line saying so)."""
    from app.console.robustness import MC_ROBOTS, MC_SEED, mc_spec, mc_summary, monte_carlo
    from controllers import registry
    from controllers.uncertainty import Uncertainty
    unc = Uncertainty.load(None, params)
    n = MC_ROBOTS
    spec = mc_spec(unc)
    ctrl = registry.build(name, params, data, role="scenario")
    rows = [r for part in monte_carlo(spec, [unc.robot(params, MC_SEED, k) for k in range(n)],
                                      ctrl) for r in part]
    summary = mc_summary(rows, n, 0.0, spec.axes)
    held = round(summary["success_rate"] * n) if n else 0
    if held < n:
        return False, (f"the Monte Carlo gate refused the design: {held} of {n} robots "
                       f"of the uncertainty file held the step test (every one must; --no-gate "
                       f"sends it anyway)")
    return True, f"the Monte Carlo gate passed: all {n} robots held the step test"
