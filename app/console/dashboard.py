"""The browser console (viser): the robot in 3D, tuning sliders, teleop, plots, status.

No physics here and no direct access to the running system: every callback turns the user's
action into a session command (``Session.submit``) or a design request, and a render thread
draws the latest snapshot inside ``server.atomic()`` at up to 60 Hz. The deadman's callbacks
are ``async``: they run on viser's event loop in the order the browser sent them (a release is
never overtaken by a late heartbeat), without waiting for a thread of the pool. Slider values
the session changes (the keyboard, Stop, the deadman, clamping) are written back to the GUI,
when ``Snapshot.targets_rev`` says the session changed them, never as an echo of what a slider
sent (an echo of an older value would move the slider back under a user still moving it); such
programmatic updates arrive at callbacks without a client and are ignored there.

Layout: nothing above "Hold to drive" changes height while the session runs (the status and the
controller's line are boxes of a fixed height), so the button never moves under a pointer;
each folder starts with a line saying what it is for. Numbers are written as a person reads
them (``app.numfmt``).

GUI labels are a contract (tests and users rely on them): folders "Run", "Controller",
"Teleop", "Keyboard and gamepad", "LQG weights", "PID gains", "Margins", "Robustness"
(``app.console.robustness``), "Design files", "Send to robot" (with the robot;
``app.console.tuning``), "Disturbances" (simulation), "Plots", "Step test"; see ``build_gui``.
"""

from __future__ import annotations

import html
import math
import threading
import time
from collections import deque

import numpy as np

from app.console import commands as cm
from app.console import inputs, release
from app.console.drive import DriveConfig
from app.console.liveness import Liveness
from app.console.scene import (
    MocapOutline,
    RobotScene,
    add_environment,
    follow_camera,
    initial_camera_pose,
)
from app.console.teleop import HOLD_HZ, V_MAX
from app.numfmt import fixed, readable
from app.snapshot import Health, Snapshot
from controllers import registry
from controllers.metrics import METRIC_KEYS, metric_title
from controllers.pid import GAIN_KEYS, LOOPS, PIDGains, thesis_gains
from controllers.weights import R_TYPE, WEIGHT_KEYS, preset_data
from rada_model.names import INPUT_NAMES, LIN_STATE_NAMES, OUTPUT_NAMES, Output


def link_line(h: Health) -> str:
    """The status line's link part in hardware mode: the telemetry rate, the loss over the
    last second and the packets lost since the start, the relative latency, the datagrams
    dropped by their commonest reason, and STALE.

    Parameters
    ----------
    h : Health
        The snapshot's health (``LinkStats.health_fields``).
    """
    text = (f"link {h.packet_rate:.0f} pkt/s, loss {100 * h.packet_loss:.1f} % "
            f"({h.lost} lost), latency {h.latency_ms:.1f} ms")
    if h.dropped:
        top = f", mostly {h.dropped_by[0][0]}" if h.dropped_by else ""
        text += f", {h.dropped} dropped{top}"
    return text + (" · **STALE**" if h.stale else "")


RENDER_HZ = 60.0
RENDER_HZ_MANY = 40.0  # with more than MANY_CLIENTS browsers: every client costs the server
RENDER_HZ_LIGHT = 10.0
HOLD_LABEL = "Hold to drive"
"""Scene updates per second in light mode (for browsers that render in software, at 11-18
frames/s at best): a page flooded with more updates than it can draw starves its own timers,
the deadman's heartbeats among them."""
GUI_HZ = 10.0
STATUS_LINES, STATUS_LINES_HARDWARE = 5.0, 7.0
DESIGN_LINES = 5.0
"""The design's readout at the top of the LQG and PID folders: a refusal first, then the
slowest pole and the weakest loop."""
"""The status box's height in lines (the link's line and the mocap's join it in hardware)."""
GHOST_OFFSET_M = 1.0  # the shadow simulation is drawn this far to the robot's side (viewer y)
GUI_HZ_MANY = 4.0
MANY_CLIENTS = 2
PLOT_HZ = 50.0  # plot sample rate (decimated from 100 Hz)
PLOT_WINDOWS = ("10 s", "30 s", "60 s", "120 s", "300 s")
"""The plots' time windows the user can choose."""
PLOT_HISTORY_S = 300.0
"""The plots keep this much history (the longest window) [s]."""
PLOT_POINTS = 600
"""The most points per series sent to a page (a longer window is thinned)."""
PLOT_SPAN = {"angles": 0.5, "vel": 0.05, "yaw": 5.0}
"""Each plot's y axis spans at least +- this about zero (deg, m/s, deg): the camera's noise at
rest is not stretched into a motion over the whole height."""
DECADES = {"Q": (-2.0, 7.0), "R": (-3.0, 5.0), "gain": (0.0, 7.0), "N": (1.0, 3.0)}
"""The smallest and largest decade tops of the weight and gain sliders (powers of ten)."""
WEIGHT_NAMES = {"Q_x": LIN_STATE_NAMES, "Q_u": INPUT_NAMES, "Q_I": OUTPUT_NAMES,
                "Q_w": LIN_STATE_NAMES, "Q_v": OUTPUT_NAMES}
SIGNAL_UNIT = {"phi": "rad", "theta": "rad", "psi": "rad", "xdot": "m/s", "ydot": "m/s",
               "phidot": "rad/s", "thetadot": "rad/s", "psidot": "rad/s"}
INTEGRAL_UNIT = {"phi": "rad·s", "theta": "rad·s", "psi": "rad·s", "xdot": "m", "ydot": "m"}
WORDS = {"phi": "the roll angle phi", "theta": "the pitch angle theta", "psi": "the heading psi",
         "xdot": "the x velocity", "ydot": "the y velocity", "phidot": "the roll rate",
         "thetadot": "the pitch rate", "psidot": "the heading rate",
         "u_phi": "the roll command", "u_theta": "the pitch command",
         "u_psi": "the heading command", "u_x": "the x command", "u_y": "the y command"}
WEIGHT_TITLE = {
    "Q_x": "**Q_x** state cost (eq. 6.17): what an error of each state costs the regulator",
    "Q_u": "**Q_u** input cost (eq. 6.18): what each command costs (commands scaled by 1/G_B, "
           "eq. 6.13)",
    "Q_I": "**Q_I** integral cost (eq. 6.16): what the integral of each output's tracking "
           "error costs (it removes steady errors)",
    "Q_w": "**Q_w** process noise (eq. 6.19): the Kalman filter's variance of each state's "
           "disturbance per period (more: trust the model less)",
    "Q_v": "**Q_v** measurement noise (eq. 6.20): the Kalman filter's variance of each camera "
           "output (more: trust the camera less)",
}


def _squared(unit: str, inverse: bool) -> str:
    u = unit if len(unit.replace("·", "").replace("/", "")) == len(unit) and "/" not in unit \
        and "·" not in unit else f"({unit})"
    return f"{u}⁻²" if inverse else f"{u}²"


def weight_unit(key: str, name: str) -> str:
    """The unit of the weight ``key`` on ``name`` (``rad⁻²``, ``(m/s)²``...)."""
    if key == "Q_u":
        return "(PWM/G_B)⁻²"
    if key == "Q_I":
        return _squared(INTEGRAL_UNIT[name], True)
    return _squared(SIGNAL_UNIT[name], key == "Q_x")


def weight_label(key: str, name: str) -> str:
    """A weight slider's label: the matrix, the state, input or output, the unit."""
    return f"{key} {name} [{weight_unit(key, name)}]"


GAIN_UNIT = {"angle": {"P": "PWM/rad", "I": "PWM/(rad·s)", "D": "PWM·s/rad", "N": "1/s"},
             "velocity": {"P": "PWM·s/m", "I": "PWM/m", "D": "PWM·s²/m", "N": "1/s"}}
GAIN_WORDS = {"P": "proportional gain", "I": "integral gain", "D": "derivative gain",
              "N": "the derivative's filter coefficient: the D term is D·N·s/(s + N), N its "
                   "corner frequency"}


def gain_label(loop: str, k: str) -> str:
    """A PID gain slider's label: the loop, the gain, its unit (command per error)."""
    kind = "velocity" if loop in ("x", "y") else "angle"
    return f"{loop} {k} [{GAIN_UNIT[kind][k]}]"


FOLDER_HELP = {
    "Run": "The session: pause, reset, the real-time rate and the plant; the box says what "
           "runs now.",
    "Controller": "The controller running now; switching is bumpless.",
    "Teleop": "Drive: the sliders set targets, the references follow them at their rate "
              "limits; Hold to drive is the deadman.",
    "Keyboard and gamepad": "Held, not latched: W/A/S/D or the arrows drive, Q/E turn, Shift "
                            "is the turbo, Space the deadman (click the 3D view first). A "
                            "gamepad: left stick drives, right stick turns, LB the deadman, "
                            "RB the turbo.",
    "LQG weights": "The LQG's weights (eq. 6.16-6.20), one slider per diagonal entry: every "
                   "change redesigns at once.",
    "PID gains": "The PID loops' gains (chapter 5), in command units (PWM) per unit of error: "
                 "every change redesigns at once.",
    "Margins": "Each plant input's loop broken, the others closed: how far its gain, phase "
               "and delay may change before the loop goes unstable; the poles as damping "
               "and natural frequency.",
    "Disturbances": "Push the mast, wheel ovality, camera noise and packet loss: what the "
                    "controller must reject.",
    "Plots": "The last seconds of the run; choose the window, freeze to read them.",
    "Step test": "The thesis's step test: 0 -> 0.35 -> 0 m/s over 20 s, and its figures.",
}
FOLDER_HELP_HARDWARE = {
    "Run": "The session with the robot: reset the shadow simulation beside it; the box says "
           "what the robot runs and how the link is.",
    "Controller": "The controller the robot reports in force (the shadow runs the same).",
    "LQG weights": "The LQG's weights (eq. 6.16-6.20): every change designs a candidate to send "
                   "(nothing reaches the robot but Send to robot).",
    "PID gains": "The PID loops' gains (chapter 5): every change designs a candidate to send "
                 "(nothing reaches the robot but Send to robot).",
    "Margins": "The margins of the design to send: each plant input's loop broken, the others "
               "closed; the poles as damping and natural frequency.",
}
"""Where a folder is for something else with the robot (``FOLDER_HELP`` elsewhere)."""


def help_line(gui, folder: str, hardware: bool = False):
    """The folder's one line of help (with the robot: its own where it differs), small and
    dimmed above its controls."""
    text = (FOLDER_HELP_HARDWARE if hardware else {}).get(folder, FOLDER_HELP[folder])
    return gui.add_html('<div style="font-size:0.78em;line-height:1.35em;font-style:italic;'
                        'color:var(--mantine-color-dimmed);padding:0 0.9em 0.45em 0.9em">'
                        f"{html.escape(text)}</div>")


def fixed_box(lines: float, content: str = "") -> str:
    """HTML of a box ``lines`` lines high whatever its text (a scroll bar if it is longer): a
    status above the hold button must not push it."""
    return (f'<div style="height:{1.45 * lines:.2f}em;overflow-y:auto;font-size:0.85em;'
            f'line-height:1.45em;padding:0 0.9em 0.4em 0.9em;box-sizing:content-box">'
            f'{content}</div>')


class WeightSlider:
    """A slider whose value is the weight (or gain) itself, over one decade at a time.

    A viser slider is linear and its box shows the slider's value, so a slider over log10 of
    the weight showed ``2.25`` for a weight of 178. This one runs linearly over ``[0, top]``
    with ``top`` a power of ten above the value (1000 for 178); reaching the top end moves the
    range up a decade, falling below a hundredth of it moves the range down, and a value typed
    into the box sets the range around it. The box reads the weight in force to four
    significant digits (182.4 for 1800/pi^2, which the box's width holds).

    Parameters
    ----------
    gui : viser GUI API
    label : str
    value : float
        The initial weight (>= 0).
    lo_exp, hi_exp : float
        The smallest and largest decade tops, as powers of ten.
    hint : str
        The tooltip.
    """

    STEPS = 1000

    def __init__(self, gui, label: str, value: float, lo_exp: float, hi_exp: float,
                 hint: str = ""):
        self.top_min, self.top_max = 10.0 ** lo_exp, 10.0 ** hi_exp
        self.top = self.top_for(value)
        self.handle = gui.add_slider(label, min=0.0, max=self.top, step=self.top / self.STEPS,
                                     initial_value=self.shown(value),
                                     hint=(hint + "; " if hint else "")
                                     + "drag to an end to move a decade, or type a value")

    @staticmethod
    def shown(value: float) -> float:
        """``value`` to four significant digits (the box's width)."""
        return float(f"{float(value):.4g}")

    def top_for(self, value: float) -> float:
        """The decade top for ``value``: the power of ten above it (within the limits)."""
        if not value > 0.0:
            return min(max(1.0, self.top_min), self.top_max)
        top = 10.0 ** (math.floor(math.log10(value)) + 1)
        return min(max(top, self.top_min), self.top_max)

    @property
    def value(self) -> float:
        return float(self.handle.value)

    def follow(self) -> float:
        """After a user change: move the decade if the value left it; returns the value."""
        v = self.value
        top = self.top
        if v >= 0.999 * top and top < self.top_max:
            top = min(top * 10.0, self.top_max)
        elif 0.0 < v < top / 100.0 or v > top:
            top = self.top_for(v)
        if top != self.top:
            self.top = top
            self.handle.max = top
            self.handle.step = top / self.STEPS
        return v

    def set(self, value: float) -> None:
        """Show ``value`` (a reset to the thesis's weights)."""
        top = self.top_for(value)
        if top != self.top:
            self.top = top
            self.handle.max = top
            self.handle.step = top / self.STEPS
        self.handle.value = self.shown(value)


def thesis_weights() -> dict[str, list[float]]:
    """The diagonals of the thesis's full-LQG weights (eq. 6.16-6.20), from the preset."""
    return {k: [float(v) for v in preset_data("lqg")[k]] for k in WEIGHT_KEYS}


def initial_tuning(session) -> tuple[dict, dict]:
    """The sliders' start: the session's ``--weights`` (LQG diagonals or PID gains) where it
    has them, else the thesis's."""
    weights, gains = thesis_weights(), thesis_gains().as_mapping()
    config = getattr(getattr(session, "spec", None), "config", None)
    data = getattr(config, "weights", None)
    if data is not None and config.weights_for == "lqg":
        weights = {k: [float(v) for v in np.diag(np.array(data[k], dtype=float))]
                   if np.ndim(data[k]) == 2 else [float(v) for v in data[k]]
                   for k in WEIGHT_KEYS}
    elif data is not None:
        gains = PIDGains.from_mapping(data).as_mapping()
    return weights, gains


class Dashboard:
    """Builds the GUI and the 3D scene on ``server`` for ``session`` and draws its snapshots."""

    def __init__(self, server, session, params, light: bool = False):
        first = session.latest  # the session is running: its first snapshot says what it is
        self.server = server
        self.session = session
        self.params = params
        self.hardware = first.mode == "hardware"
        hardware = self.hardware
        self._first = first
        self.light = light
        self.frames = 0
        self._lock = threading.Lock()
        self._plot_buf: deque = deque(maxlen=int(PLOT_HISTORY_S * PLOT_HZ))
        self._last_plot_t = -math.inf
        self._seen_targets_rev: int | None = None
        self._seen_resets = -1
        self._seen_rev: dict[str, int] = {}
        self._analysis_of: str | None = None
        self._shown_analysis = None
        self._running = threading.Event()
        self._thread: threading.Thread | None = None
        self.weights, self.gains = initial_tuning(session)
        spec = getattr(session, "spec", None)
        self.drive = getattr(spec, "teleop", None) or DriveConfig()
        self._inputs: dict[int, tuple[float, cm.DriveInput]] = {}
        """Each client's latest raw input report (for the gamepad's line)."""
        self.follow = True
        add_environment(server.scene, params, light)
        self.robot = RobotScene(server.scene, params, "/robot", light=light,
                                label="robot" if hardware else None)
        self.ghost = (RobotScene(server.scene, params, "/shadow", opacity=0.35,
                                 color=(90, 140, 255), light=light,
                                 label="shadow (simulation)") if hardware else None)
        if self.ghost is not None:  # beside the robot, not on it: both stay visible
            self.ghost.root.position = (0.0, GHOST_OFFSET_M, 0.0)
        self.outline = MocapOutline(server.scene, params) if hardware else None
        pos, look = initial_camera_pose(params)
        server.initial_camera.position = tuple(pos)
        server.initial_camera.look_at = tuple(look)
        if light:
            server.scene.configure_environment_map(None)
        self.build_gui()
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        session.add_sink(self._sink)
        self.liveness = Liveness(server, session.submit)
        session.submit(cm.SetDriveConfig(None, self.drive))  # the folder's settings in force

    # ---------------------------------------------------------------- GUI
    def build_gui(self) -> None:
        gui = self.server.gui
        sub = self.session.submit
        hw = self.hardware  # with the robot: no pause, rate, plant or disturbances; the tuning
        # folders make designs to send
        with gui.add_folder("Run"):
            help_line(gui, "Run", self.hardware)
            self.pause = gui.add_button("Pause", icon=None, visible=not hw)
            self.pause.on_click(self._on_pause)
            gui.add_button("Reset shadow" if hw else "Reset",
                           hint="put the shadow simulation back beside the robot, at rest"
                           if hw else "the robot back upright at rest where it started").on_click(
                lambda e: e.client and sub(cm.Reset(e.client_id)))
            self.rate = gui.add_slider("real-time rate", min=0.1,
                                       max=max(4.0, self._first.rate), step=0.1,
                                       initial_value=self._first.rate, visible=not hw,
                                       hint="simulated seconds per second of the wall clock")
            self.rate.on_update(lambda e: e.client and sub(cm.SetRate(e.client_id,
                                                                      float(e.target.value))))
            self.plant = None
            if not hw and self._first.plants:  # the simulated plant: a profile (a reset)
                self.plant = gui.add_dropdown(
                    "Plant", list(self._first.plants), initial_value=self._first.plant,
                    hint="what the simulated robot is made of (docs/profiles.md); the "
                         "controllers stay designed on the thesis's model")
                self.plant.on_update(lambda e: e.client and sub(cm.SelectPlant(
                    e.client_id, str(e.target.value))))
            self.follow_box = gui.add_checkbox("Follow robot", True,
                                               hint="the 3D view's camera follows the cart")
            self.follow_box.on_update(self._on_follow)
            if hw:
                gui.add_markdown("In 3D: **robot** is the real robot as it measures itself; "
                                 "**shadow** (translucent blue, 1 m to its side) the "
                                 "simulation of the same controller fed the same references. "
                                 "The plots draw the shadow dashed.")
            self.status_lines = STATUS_LINES_HARDWARE if hw else STATUS_LINES
            self.status = gui.add_html(fixed_box(self.status_lines, "starting..."))
        with gui.add_folder("Controller"):
            help_line(gui, "Controller", self.hardware)
            role = "shadow" if hw else "console"
            labels = [registry.info(n).label for n in registry.names(role)]
            initial = registry.info(self._first.controller).label
            self.ctrl = gui.add_dropdown("Controller", labels, initial_value=initial,
                                         disabled=hw,
                                         hint="the robot's own controller" if hw else None)
            self.ctrl.on_update(lambda e: e.client and sub(cm.SelectController(
                e.client_id, registry.name_of_label(e.target.value))))
            self.ctrl_info = gui.add_html(fixed_box(3.0))
            self.preview = None
            if not hw and "lqg-preview" in registry.names("console"):
                from controllers.preview import MAX_PREVIEW
                self.preview = gui.add_slider(
                    "preview N [periods]", min=0, max=MAX_PREVIEW, step=1,
                    initial_value=int(((self._first.design_info or {}).get(
                        "lqg-preview", {}).get("data") or {}).get(
                        "preview", registry.DEFAULT_PREVIEW)),
                    hint="lqg-preview: the cart's command is delayed N periods and told to "
                         "the pendulum's LQG ahead")
                self.preview.on_update(lambda e: e.client and self.session.request_design(
                    "lqg-preview", {"preview": int(e.target.value)}, client_id=e.client_id))
        self._teleop_folder(gui, sub)
        self._tuning_folders(gui)
        if not hw:
            self._disturbance_folder(gui, sub)
        else:
            self.ovality = self.noise = self.camera_loss = None
        with gui.add_folder("Plots"):
            help_line(gui, "Plots")
            self.plot_window = gui.add_dropdown("plot window", PLOT_WINDOWS,
                                                initial_value=PLOT_WINDOWS[0],
                                                hint="how many seconds the plots show")
            self.plot_freeze = gui.add_checkbox("Freeze plots", False,
                                                hint="stop redrawing the plots to read them; "
                                                     "the history keeps filling")
            self._make_plots(gui)
        with gui.add_folder("Step test"):
            help_line(gui, "Step test")
            self.metrics_md = gui.add_markdown("Press **Thesis step x** or **Thesis step y** "
                                               "(Teleop).")
        gui.add_command("Stop", hotkey="X",
                        description="all velocity references to zero (heading held)") \
            .on_trigger(lambda e: e.client and sub(cm.Stop(e.client_id)))

    def _tuning_folders(self, gui) -> None:
        with gui.add_folder("LQG weights", expand_by_default=False):
            help_line(gui, "LQG weights", self.hardware)
            self.lqg_info = gui.add_html(fixed_box(DESIGN_LINES))
            self.weight_sliders: dict[tuple[str, int], WeightSlider] = {}
            for key in WEIGHT_KEYS:
                lo, hi = DECADES["R" if key in R_TYPE else "Q"]
                gui.add_markdown(WEIGHT_TITLE[key])
                for i, name in enumerate(WEIGHT_NAMES[key]):
                    what = {"Q_x": "the cost of", "Q_u": "the cost of", "Q_I":
                            "the cost of the integrated error of", "Q_w": "the process noise "
                            "on", "Q_v": "the measurement noise on"}[key]
                    sl = WeightSlider(gui, weight_label(key, name), self.weights[key][i], lo,
                                      hi, hint=f"{key}: {what} {WORDS[name]}")
                    sl.handle.on_update(self._weight_cb(key, i, sl))
                    self.weight_sliders[(key, i)] = sl
            self.lqg_values = gui.add_markdown(_values_text(self.weights))
            gui.add_button("Reset to thesis weights").on_click(self._reset_weights)
        with gui.add_folder("PID gains", expand_by_default=False):
            help_line(gui, "PID gains", self.hardware)
            self.pid_info = gui.add_html(fixed_box(DESIGN_LINES))
            self.gain_sliders: dict[tuple[str, str], WeightSlider] = {}
            for loop in LOOPS:
                for k in GAIN_KEYS:
                    lo, hi = DECADES["N" if k == "N" else "gain"]
                    sl = WeightSlider(gui, gain_label(loop, k), self.gains[loop][k], lo, hi,
                                      hint=f"the {loop} loop's {GAIN_WORDS[k]}")
                    sl.handle.on_update(self._gain_cb(loop, k, sl))
                    self.gain_sliders[(loop, k)] = sl
            self.pid_values = gui.add_markdown(_gains_text(self.gains))
            gui.add_button("Reset to thesis gains").on_click(self._reset_gains)
        self._margins_folder(gui)
        # "Robustness": a Monte Carlo after each redesign and the Tune action, each in a child
        # process of its own (app/console/robustness.py)
        from app.console.robustness import RobustnessPanel
        self.robust = RobustnessPanel(gui, self.params, self._accept_weights, self.weights_now,
                                      hardware=self.hardware)
        info = (self._first.design_info or {}).get(self._first.controller, {})
        self._seen_rev = {k: v.get("rev", 0) for k, v in (self._first.design_info or {}).items()}
        # designs as files, both modes; with the robot, its candidates go through the gate
        from app.console.tuning import DesignFiles, SendPanel, send_gate
        self._designs_seen: dict[str, tuple[str, dict | None]] = {}
        """Every candidate's (family, data) by its id (hardware: what the robot may run)."""
        self.files = DesignFiles(gui, self.design_in_force, self.load_design)
        self.send_panel = None
        if self.hardware:
            def gate():
                snap = self.session.latest
                return send_gate(self.send_panel.candidate, snap.design_info or {},
                                 snap.design_errors or {}, *self.robust.gate_state(),
                                 float(self.send_panel.threshold.value))
            self.send_panel = SendPanel(gui, self.session, gate)
        else:
            self.robust.redesigned(self._first.controller, info.get("data"),
                                   "the design in force")

    def _margins_folder(self, gui) -> None:
        from viser import uplot
        with gui.add_folder("Margins", expand_by_default=False):
            help_line(gui, "Margins", self.hardware)
            self.margins_md = gui.add_markdown("")
            empty = np.array([1e-3, 50.0])
            scales = {"x": uplot.Scale(time=False, auto=True, distr=3, log=10),
                      "y": uplot.Scale(auto=True)}
            axes = (uplot.Axis(size=34), uplot.Axis(size=56, space=18))  # f [Hz]: the legend
            self.bode_mag = gui.add_uplot(
                (empty, np.zeros(2), np.zeros(2)),
                (uplot.Series(label="f [Hz]"),
                 uplot.Series(label="|L| [dB]", stroke="#1f77b4", width=1.5),
                 uplot.Series(label="0 dB", stroke="#999999", width=1.0, dash=(4.0, 4.0))),
                title="Bode: |L| [dB]", scales=scales, axes=axes, aspect=1.8,
                padding=(12, 16, 0, 0))
            self.bode_phase = gui.add_uplot(
                (empty, np.zeros(2), np.zeros(2)),
                (uplot.Series(label="f [Hz]"),
                 uplot.Series(label="arg L [deg]", stroke="#d62728", width=1.5),
                 uplot.Series(label="-180 deg", stroke="#999999", width=1.0, dash=(4.0, 4.0))),
                title="Bode: arg L [deg]", scales=scales, axes=axes, aspect=1.8,
                padding=(12, 16, 0, 0))
            self.poles_md = gui.add_markdown("")

    def weights_now(self) -> dict:
        """The sliders' LQG weights now (a copy): the Robustness folder's start, and what a
        benchmark changes."""
        with self._lock:
            return {k: list(v) for k, v in self.weights.items()}

    def _accept_weights(self, weights: dict, client_id: int | None = None) -> None:
        """Tuned weights into the sliders, then client ``client_id``'s redesign (the user
        accepted them)."""
        with self._lock:
            self.weights = {k: [float(v) for v in weights[k]] for k in WEIGHT_KEYS}
            for (key, i), sl in self.weight_sliders.items():
                sl.set(self.weights[key][i])
            data = {k: list(v) for k, v in self.weights.items()}
        self.session.request_design("lqg", data, client_id=client_id)

    def _teleop_folder(self, gui, sub) -> None:
        hw = self.hardware
        with gui.add_folder("Teleop"):
            help_line(gui, "Teleop")
            self.ref_x = gui.add_slider("x velocity ref [m/s]", min=-V_MAX, max=V_MAX,
                                        step=0.01, initial_value=0.0)
            self.ref_y = gui.add_slider("y velocity ref [m/s]", min=-V_MAX, max=V_MAX,
                                        step=0.01, initial_value=0.0)
            self.ref_yaw = gui.add_slider("yaw ref [deg]", min=-180.0, max=180.0, step=1.0,
                                          initial_value=0.0)
            self.ref_x.on_update(self._ref_cb("x", 1.0))
            self.ref_y.on_update(self._ref_cb("y", 1.0))
            self.ref_yaw.on_update(self._ref_cb("yaw", math.pi / 180.0))
            gui.add_button("Stop", color="red",
                           hint="velocity targets to zero, heading held (key X)").on_click(
                lambda e: e.client and sub(cm.Stop(e.client_id)))
            self.hold = gui.add_button(HOLD_LABEL, color="green",
                                       hint="the deadman: where it is required, references "
                                            "apply only while this is held (or Space, or the "
                                            "gamepad's LB)")
            self.hold.on_hold(self._on_hold, callback_hz=HOLD_HZ)
            self.hold.on_click(self._on_hold_released)  # the pointer went up
            locked = self.hardware or self._first.deadman_required
            self.deadman_box = gui.add_checkbox(
                "Require deadman", self._first.deadman_required, disabled=locked,
                hint=("always, with the real robot" if self.hardware else
                      "the command line asked for it (--deadman)" if locked else
                      "velocity references apply only while the deadman is held"))
            self.deadman_box.on_update(lambda e: e.client and sub(cm.RequireDeadman(
                e.client_id, bool(e.target.value))))
            gui.add_button("Release control",
                           hint="give up driving (the references go to zero) so that "
                                "another browser may drive").on_click(
                lambda e: e.client and sub(cm.ReleaseDriver(e.client_id)))
            gui.add_button("Thesis step x", hint="the thesis's step test on x: 0.35 m/s for "
                           "10 s, 20 s in all").on_click(
                lambda e: e.client and sub(cm.ThesisStep(e.client_id, "x")))
            gui.add_button("Thesis step y", hint="the same on y").on_click(
                lambda e: e.client and sub(cm.ThesisStep(e.client_id, "y")))
            self.read = {name: gui.add_number(name, 0.0, disabled=True, step=0.001)
                         for name in ("x velocity [m/s]", "y velocity [m/s]", "yaw [deg]",
                                      "pitch [deg]", "roll [deg]")}
            self.teleop_info = gui.add_markdown("")
            self._drive_folder(gui, hw)

    def _drive_folder(self, gui, hw: bool) -> None:
        d = self.drive
        with gui.add_folder("Keyboard and gamepad", expand_by_default=False):
            help_line(gui, "Keyboard and gamepad")
            self.kb_box = gui.add_checkbox("Keyboard drives", d.keyboard,
                                           hint="off: W/A/S/D, Q/E and the arrows move the 3D "
                                                "view's camera instead; Space stays the "
                                                "deadman")
            self.kb_box.on_update(self._drive_cb("keyboard", bool))
            self.drive_sliders = {}
            for name, label, lo, hi, step in (
                    ("speed_x", "speed [m/s]", 0.0, V_MAX, 0.01),
                    ("turbo_x", "turbo speed [m/s]", 0.0, V_MAX, 0.01),
                    ("turn_rate_deg", "turn rate [deg/s]", 0.0, 90.0, 1.0),
                    ("turbo_turn_rate_deg", "turbo turn rate [deg/s]", 0.0, 90.0, 1.0),
                    ("dead_band", "dead band", 0.0, 0.9, 0.01)):
                value = abs(getattr(d, name))
                h = gui.add_slider(label, min=lo, max=hi, step=step,
                                   initial_value=min(hi, value),
                                   hint="a key held is a stick pushed all the way" if
                                   name.startswith(("speed", "turbo_x")) else
                                   "stick travel ignored around the centre (a fraction)"
                                   if name == "dead_band" else "the heading's rate at full "
                                   "travel of the right stick (or Q/E held)")
                h.on_update(self._drive_cb(name, float))
                self.drive_sliders[name] = h
            self.pad_buttons = {}
            for name, label in (("enable_button", "enable button"),
                                ("enable_turbo_button", "turbo button")):
                h = gui.add_number(label, getattr(d, name), min=0, max=16, step=1,
                                   hint="its number in the browser's standard mapping (4: "
                                        "LB, 5: RB); the gamepad line below shows the "
                                        "buttons held")
                h.on_update(self._drive_cb(name, int))
                self.pad_buttons[name] = h
            self.pad_md = gui.add_markdown("gamepad: none seen (press a button on it)")

    def _disturbance_folder(self, gui, sub) -> None:
        with gui.add_folder("Disturbances", expand_by_default=False):
            help_line(gui, "Disturbances")
            gui.add_button("Push pitch", hint="3 N m on the mast for 0.1 s").on_click(
                lambda e: e.client and sub(cm.PushMast(e.client_id, "pitch")))
            gui.add_button("Push roll", hint="3 N m on the mast for 0.1 s").on_click(
                lambda e: e.client and sub(cm.PushMast(e.client_id, "roll")))
            self.ovality = gui.add_checkbox("Wheel ovality", self._first.ovality,
                                            hint="a force that varies with each wheel's "
                                                 "angle")
            self.ovality.on_update(lambda e: e.client and sub(cm.SetOvality(
                e.client_id, bool(e.target.value))))
            self.noise = gui.add_checkbox("Sensor noise", self._first.noise,
                                          hint="the camera's noise on every measurement")
            self.noise.on_update(lambda e: e.client and sub(cm.SetNoise(
                e.client_id, bool(e.target.value))))
            self.camera_loss = gui.add_slider(
                "Camera packet loss [%]", min=0.0, max=50.0, step=1.0,
                initial_value=round(100.0 * self._first.camera_loss),
                hint="camera packets lost at random (the plant's burst length): the LQGs "
                     "predict without the measurement, the PID set holds the last one")
            self.camera_loss.on_update(lambda e: e.client and sub(cm.SetCameraLoss(
                e.client_id, float(e.target.value) / 100.0)))

    def _make_plots(self, gui) -> None:
        from viser import uplot
        empty = np.zeros(1)
        hw = self.hardware

        def series(label, color, dash=None, width=1.5):
            s = {"label": label, "stroke": color, "width": width}
            if dash:
                s["dash"] = dash
            return uplot.Series(**s)

        def y_scale(half: float):
            # uPlot's soft range (mode 1): at least +-half about zero, more as the data need
            soft = {"min": {"soft": -half, "mode": 1, "pad": 0.1},
                    "max": {"soft": half, "mode": 1, "pad": 0.1}}
            return {"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True,
                                                                               range=soft)}

        t = uplot.Series(label="t [s]")
        axes = (uplot.Axis(size=34), uplot.Axis(size=56, space=18))  # t [s]: the legend
        common = dict(axes=axes, aspect=1.5, padding=(14, 18, 0, 0))
        who = " (robot)" if hw else ""
        shadow = " (shadow)"
        dashed = (5.0, 3.0)
        s_angles = [t, series(f"pitch{who}", "#d62728"), series(f"roll{who}", "#1f77b4")]
        s_vel = [t, series(f"x velocity{who}", "#d62728"), series("x ref", "#ff9896", width=1.0),
                 series(f"y velocity{who}", "#1f77b4"), series("y ref", "#aec7e8", width=1.0)]
        s_yaw = [t, series(f"yaw{who}", "#2ca02c"), series("yaw ref", "#98df8a", width=1.0)]
        if hw:
            s_angles += [series(f"pitch{shadow}", "#d62728", dashed, 1.0),
                         series(f"roll{shadow}", "#1f77b4", dashed, 1.0)]
            s_vel += [series(f"x velocity{shadow}", "#d62728", dashed, 1.0),
                      series(f"y velocity{shadow}", "#1f77b4", dashed, 1.0)]
            s_yaw += [series(f"yaw{shadow}", "#2ca02c", dashed, 1.0)]
        self.plot_angles = gui.add_uplot((empty,) * len(s_angles), tuple(s_angles),
                                         title="pitch and roll [deg]",
                                         scales=y_scale(PLOT_SPAN["angles"]), **common)
        self.plot_vel = gui.add_uplot((empty,) * len(s_vel), tuple(s_vel),
                                      title="x and y velocity [m/s]",
                                      scales=y_scale(PLOT_SPAN["vel"]), **common)
        self.plot_yaw = gui.add_uplot((empty,) * len(s_yaw), tuple(s_yaw), title="yaw [deg]",
                                      scales=y_scale(PLOT_SPAN["yaw"]), **common)

    # ---------------------------------------------------------------- callbacks (enqueue only)
    def _on_pause(self, e) -> None:
        if e.client is None:
            return
        snap = self.session.latest
        self.session.submit(cm.Pause(e.client_id, not (snap and snap.paused)))

    def _on_follow(self, e) -> None:
        self.follow = bool(e.target.value)

    def _ref_cb(self, axis: str, scale: float):
        def cb(e):
            if e.client is not None:
                self.session.submit(cm.SetReference(e.client_id, axis,
                                                    float(e.target.value) * scale))
        return cb

    async def _on_hold(self, e) -> None:
        if e.client is not None:
            self.session.submit(cm.Hold(e.client_id))

    async def _on_hold_released(self, e) -> None:
        if e.client is not None:
            self.session.submit(cm.HoldReleased(e.client_id))

    def _on_input(self, cmd: cm.DriveInput) -> None:
        """A page's raw input report (on viser's event loop, in the order sent)."""
        self._inputs[cmd.client_id] = (time.monotonic(), cmd)
        self.session.submit(cmd)

    def _drive_cb(self, name: str, kind):
        def cb(e):
            if e.client is None:
                return
            value = kind(e.target.value)
            if name in ("speed_x", "turbo_x"):  # one speed for both axes, signs kept
                other = "speed_y" if name == "speed_x" else "turbo_y"
                values = {name: math.copysign(value, getattr(self.drive, name)),
                          other: math.copysign(value, getattr(self.drive, other))}
            elif name in ("turn_rate_deg", "turbo_turn_rate_deg"):
                values = {name: math.copysign(value, getattr(self.drive, name))}
            else:
                values = {name: value}
            try:
                self.drive = self.drive.with_values(**values)
            except ValueError as err:
                self.session.submit(cm.SetDriveConfig(e.client_id, self.drive))
                self.status.content = fixed_box(self.status_lines, html.escape(str(err)))
                return
            self.session.submit(cm.SetDriveConfig(e.client_id, self.drive))
            if name == "keyboard":
                for client in list(self.server.get_clients().values()):
                    inputs.send_script(client, inputs.keyboard_script(value))
        return cb

    def _weight_cb(self, key: str, i: int, slider: WeightSlider):
        def cb(e):
            if e.client is None:
                return
            with self._lock:
                self.weights[key][i] = slider.follow()
                data = {k: list(v) for k, v in self.weights.items()}
            self.session.request_design("lqg", data, client_id=e.client_id)
        return cb

    def _gain_cb(self, loop: str, k: str, slider: WeightSlider):
        def cb(e):
            if e.client is None:
                return
            with self._lock:
                self.gains[loop][k] = slider.follow()
                data = {n: dict(g) for n, g in self.gains.items()}
            self.session.request_design("pid", data, client_id=e.client_id)
        return cb

    def _reset_weights(self, e) -> None:
        if e.client is None:
            return
        thesis = thesis_weights()
        with self._lock:
            self.weights = thesis
            for (key, i), sl in self.weight_sliders.items():
                sl.set(thesis[key][i])
        self.session.request_design("lqg", {k: list(v) for k, v in thesis.items()},
                                    client_id=e.client_id)

    def _reset_gains(self, e) -> None:
        if e.client is None:
            return
        thesis = thesis_gains().as_mapping()
        with self._lock:
            self.gains = thesis
            for (loop, k), sl in self.gain_sliders.items():
                sl.set(thesis[loop][k])
        self.session.request_design("pid", {n: dict(g) for n, g in thesis.items()},
                                    client_id=e.client_id)

    def _on_connect(self, client) -> None:
        self.session.submit(cm.ClientsChanged(count=len(self.server.get_clients())))
        client.gui.add_markdown(
            f"You are **client {client.client_id}** (this browser's number: the Teleop folder "
            "says which client drives; one drives, the others watch).")
        release.install(client, HOLD_LABEL)  # focus lost, page hidden: released at once
        inputs.install(client, self._on_input, self.drive.keyboard)  # keys and gamepad

    def _on_disconnect(self, client) -> None:
        self._inputs.pop(client.client_id, None)
        self.session.submit(cm.ClientsChanged(count=len(self.server.get_clients())))
        self.session.submit(cm.ClientGone(client.client_id))

    def _sink(self, snap: Snapshot) -> None:
        """The snapshots' receiver thread, for every one: a design newly in force (its Monte
        Carlo starts at once, its margins are shown), and a decimated history for the plots
        (cheap)."""
        robust = getattr(self, "robust", None)
        if robust is not None and snap.design_info:
            for name, i in snap.design_info.items():
                rev = i.get("rev", 0)
                if rev != self._seen_rev.get(name, 0):
                    self._seen_rev[name] = rev
                    self._analysis_of = name
                    if i.get("id_hex"):
                        self._designs_seen[i["id_hex"]] = (name, i.get("data"))
                    if self.send_panel is not None:  # the candidate to check, then offer
                        self.send_panel.candidate = (name, rev)
                        robust.in_force(name, i.get("data"))
                    robust.redesigned(name, i.get("data"),
                                      "the design to send" if self.hardware
                                      else "the design just made")
        if snap.t - self._last_plot_t < 1.0 / PLOT_HZ - 1e-9 and snap.t >= self._last_plot_t:
            return
        self._last_plot_t = snap.t
        y = snap.main.y
        sh = snap.shadow.y if snap.shadow is not None else y
        with self._lock:
            if snap.resets != self._seen_resets:
                self._plot_buf.clear()
            self._plot_buf.append((snap.t, y[Output.THETA], y[Output.PHI], y[Output.XDOT],
                                   y[Output.YDOT], y[Output.PSI], snap.refs[Output.XDOT],
                                   snap.refs[Output.YDOT], snap.refs[Output.PSI],
                                   sh[Output.THETA], sh[Output.PHI], sh[Output.XDOT],
                                   sh[Output.YDOT], sh[Output.PSI]))

    # ---------------------------------------------------------------- render loop
    def start(self) -> None:
        self.liveness.start()
        self._running.set()
        self._thread = threading.Thread(target=self._render_loop, name="rada-render",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if getattr(self, "robust", None) is not None:
            self.robust.close()
        self.liveness.stop()
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
            self._thread = None

    def _render_loop(self) -> None:
        next_gui = 0.0
        last_k = None
        next_t = time.perf_counter()
        while self._running.is_set():
            snap = self.session.latest
            if snap is not None and (snap.k, snap.resets) != last_k:
                last_k = (snap.k, snap.resets)
                try:
                    self.draw(snap)
                except Exception as e:  # noqa: BLE001 - a disappearing client must not stop the drawing
                    self.status.content = fixed_box(self.status_lines,
                                                    html.escape(f"render error: {e}"))
            many = len(self.server.get_clients()) > MANY_CLIENTS
            hz = RENDER_HZ_MANY if many else RENDER_HZ
            period = 1.0 / (min(hz, RENDER_HZ_LIGHT) if self.light else hz)
            now = time.perf_counter()
            if snap is not None and now >= next_gui:
                next_gui = now + 1.0 / (GUI_HZ_MANY if many else GUI_HZ)
                try:
                    self.update_gui(snap)
                except Exception as e:  # noqa: BLE001 - nor the GUI's updates
                    self.status.content = fixed_box(self.status_lines,
                                                    html.escape(f"gui error: {e}"))
            next_t += period
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.perf_counter()

    def draw(self, snap: Snapshot) -> None:
        """The 3D scene from one snapshot."""
        if snap.resets != self._seen_resets:
            self.robot.clear_trail()
        with self.server.atomic():
            if snap.mode == "sim":
                self.robot.update(snap.main.state, snap.refs, snap.t)
            else:
                self.robot.update_measured(snap.main.y, snap.main.positions, snap.main.motors,
                                           snap.refs, snap.t)
                if self.ghost is not None and snap.shadow is not None:
                    self.ghost.update(snap.shadow.state, snap.refs, snap.t)
                if self.outline is not None:
                    self.outline.update(snap.mocap)
        self.frames += 1

    def update_gui(self, snap: Snapshot) -> None:
        """Readouts, status, plots and the values the session changed (10 Hz)."""
        y = snap.main.y
        h = snap.health
        read = self.read
        read["x velocity [m/s]"].value = round(float(y[Output.XDOT]), 3)
        read["y velocity [m/s]"].value = round(float(y[Output.YDOT]), 3)
        read["yaw [deg]"].value = round(math.degrees(y[Output.PSI]), 2)
        read["pitch [deg]"].value = round(math.degrees(y[Output.THETA]), 3)
        read["roll [deg]"].value = round(math.degrees(y[Output.PHI]), 3)
        box = status_html(snap, self.hardware, self.status_lines)
        if self.status.content != box:
            self.status.content = box
        want = "Resume" if snap.paused else "Pause"
        if self.pause.label != want:
            self.pause.label = want
        info = snap.design_info or {}
        errs = snap.design_errors or {}
        if self.hardware:
            label = (registry.info(snap.controller).label
                     if snap.controller in registry.names("shadow") else None)
            if label and self.ctrl.value != label:
                self.ctrl.value = label
            text = fixed_box(3.0, f"the robot runs <b>{html.escape(snap.controller)}</b>"
                                  f" ({self._in_force_words(snap)}); the shadow simulation "
                                  "runs the same")
            self._hardware_readouts(snap, info, errs)
            for handle in (self.ref_x, self.ref_y, self.ref_yaw, self.hold):
                if handle.disabled != h.stale:
                    handle.disabled = h.stale  # teleop disabled while telemetry is stale
        else:
            text = fixed_box(3.0, controller_line(snap.controller, info.get(snap.controller)))
            self._tuning_readouts(snap, info, errs)
            self._sync_plant(snap)
        if self.ctrl_info.content != text:
            self.ctrl_info.content = text
        self.teleop_info.content = teleop_text(snap)
        self.pad_md.content = self._pad_text(snap)
        self._sync_and_plot(snap)

    def _pad_text(self, snap) -> str:
        """The gamepad the driver's page reports (or the latest one seen), live."""
        now = time.monotonic()
        mine = self._inputs.get(snap.driver) if snap.driver is not None else None
        seen = [v for v in self._inputs.values() if v[1].pad]
        entry = mine if mine is not None and mine[1].pad else (
            max(seen, key=lambda v: v[0]) if seen else None)
        if entry is None:
            return "gamepad: none seen (press a button on it)"
        t, cmd = entry
        d = self.drive
        ax = cmd.axes
        stick = ", ".join(f"{i}: {fixed(v, 2)}" for i, v in enumerate(ax))
        held = [i for i, b in enumerate(cmd.buttons) if b > 0.5]
        names = {d.enable_button: "enable", d.enable_turbo_button: "turbo"}
        buttons = ", ".join(f"{i}" + (f" ({names[i]})" if i in names else "") for i in held)
        counts = ("counts: it is the driver's" if cmd.client_id == snap.driver else
                  f"does not count: client {cmd.client_id} is not driving")
        age = "" if now - t < 2.0 else f" · {now - t:.0f} s ago"
        return (f"gamepad of client {cmd.client_id}: **{cmd.pad}** ({counts}){age}  \n"
                f"axes {stick or '-'}  \nbuttons held: {buttons or 'none'}")

    def _sync_plant(self, snap) -> None:
        """The plant choice and the switches a plant sets (noise, ovality), as the session
        has them."""
        for handle, value in ((self.plant, snap.plant), (self.noise, snap.noise),
                              (self.ovality, snap.ovality),
                              (self.camera_loss, round(100.0 * snap.camera_loss))):
            if handle is not None and value != "" and handle.value != value:
                handle.value = value

    def _design_readouts(self, info, errs, empty: str = "", designs: bool = True) -> None:
        """The LQG and PID folders' boxes and values (``empty``: a box with no design yet;
        ``designs``: each design's text under its values)."""
        boxes = {n: fixed_box(DESIGN_LINES, _design_html(n, info, errs) or empty)
                 for n in ("lqg", "pid")}
        with self._lock:
            values = {"lqg": _values_text(self.weights), "pid": _gains_text(self.gains)}
        for n, box, md in (("lqg", self.lqg_info, self.lqg_values),
                           ("pid", self.pid_info, self.pid_values)):
            text = values[n] + ("\n\n" + _design_text(n, info, errs) if designs else "")
            if box.content != boxes[n]:
                box.content = boxes[n]
            if md.content != text:
                md.content = text

    def _tuning_readouts(self, snap, info, errs) -> None:
        self._design_readouts(info, errs)
        running = info.get(snap.controller, {})
        self.robust.in_force(snap.controller, running.get("data"))
        if self._analysis_of is None or self._analysis_of not in info:
            self._analysis_of = snap.controller
        self._show_analysis(self._analysis_of, info.get(self._analysis_of, {}),
                            snap.controller)
        self.robust.update()

    def _hardware_readouts(self, snap, info, errs) -> None:
        """The tuning folders with the robot: the candidates' readouts, their margins, the
        Monte Carlo and the gate (nothing of it reaches the robot but "Send to robot")."""
        self._design_readouts(info, errs, "the robot's design in force: change a weight or "
                                          "gain to make a design to send", designs=False)
        name = self._analysis_of if self._analysis_of in info else None
        if name is not None:
            self._show_analysis(name, info.get(name, {}), None)
        self.robust.update()
        self.send_panel.update(snap)

    def _in_force_words(self, snap) -> str:
        if not snap.controller_id:
            return "its built-in design"
        from controllers.onboard import id_hex
        h = id_hex(snap.controller_id)
        return (f"design {h[:8]} from this console" if h in self._designs_seen
                else f"design {h[:8]}")

    def design_in_force(self) -> tuple[str, dict | None]:
        """(family, weights or gains) of the design in force: the running controller's in
        simulation; with the robot, the one it reports (its built-in one: the thesis's)."""
        snap = self.session.latest
        if not self.hardware:
            return snap.controller, ((snap.design_info or {}).get(snap.controller)
                                     or {}).get("data")
        if snap.controller_id:
            from controllers.onboard import id_hex
            seen = self._designs_seen.get(id_hex(snap.controller_id))
            if seen is None:  # design_toml refuses it, naming it
                return f"design {id_hex(snap.controller_id)[:8]} (not sent from here)", None
            return seen
        return snap.controller, None

    def load_design(self, name: str, data: dict, client_id: int | None = None) -> None:
        """A design file's weights or gains into the sliders, then client ``client_id``'s
        redesign."""
        if name == "lqg":
            self._accept_weights(data, client_id)
            return
        with self._lock:
            self.gains = {n: dict(g) for n, g in data.items()}
            for (loop, k), sl in self.gain_sliders.items():
                sl.set(self.gains[loop][k])
            data = {n: dict(g) for n, g in self.gains.items()}
        self.session.request_design("pid", data, client_id=client_id)

    def _show_analysis(self, name: str, info: dict, running: str | None) -> None:
        a = info.get("analysis")
        key = (name, info.get("rev"), a is None, running)
        if key == self._shown_analysis:
            return
        self._shown_analysis = key
        self.margins_md.content = margins_text(name, a, running)
        self.poles_md.content = poles_text(a)
        if a is None or "error" in a:
            return
        f, mag, phase = np.frombuffer(a["bode"], dtype=np.float32).reshape(3, -1) \
            .astype(float)
        self.bode_mag.data = (f, mag, np.zeros_like(f))
        self.bode_mag.title = f"Bode of the loop at {a['weakest']}: |L| [dB]"
        self.bode_phase.data = (f, phase, np.full_like(f, -180.0))
        self.bode_phase.title = f"Bode of the loop at {a['weakest']}: arg L [deg]"

    def _sync_and_plot(self, snap) -> None:
        """Slider values the session changed, the metrics table, plots, camera follow."""
        if snap.targets is not None and snap.targets_rev != self._seen_targets_rev:
            self._seen_targets_rev = snap.targets_rev  # the session changed them (Teleop.revision)
            t = np.asarray(snap.targets)
            self._sync(self.ref_x, float(t[0]))
            self._sync(self.ref_y, float(t[1]))
            self._sync(self.ref_yaw, math.degrees(float(t[2])))
        text = step_test_text(snap)
        if self.metrics_md.content != text:
            self.metrics_md.content = text
        self._seen_resets = snap.resets
        if not self.plot_freeze.value:
            self._update_plots()
        if self.follow:
            for cid, client in list(self.server.get_clients().items()):
                if cid in self.server.get_clients():  # not gone meanwhile (a closed page)
                    follow_camera(client, np.asarray(snap.main.positions))

    @staticmethod
    def _sync(handle, value: float) -> None:
        value = round(value, 6)  # 0.1 + 0.05 shows as 0.15, not 0.15000000000000002
        if abs(handle.value - value) > 1e-9:
            handle.value = value

    def plot_rows(self) -> np.ndarray | None:
        """The rows the plots show now: the chosen window, at most :data:`PLOT_POINTS`."""
        with self._lock:
            rows = np.array(self._plot_buf) if self._plot_buf else None
        if rows is None or rows.shape[0] < 2:
            return None
        window = float(str(self.plot_window.value).split()[0])
        rows = rows[rows[:, 0] >= rows[-1, 0] - window]
        step = max(1, math.ceil(rows.shape[0] / PLOT_POINTS))
        if step > 1:
            rows = np.concatenate([rows[-1::-step][::-1]])  # the newest row always in
        return rows

    def _update_plots(self) -> None:
        rows = self.plot_rows()
        if rows is None or rows.shape[0] < 2:
            return
        t = rows[:, 0]
        deg = 180.0 / math.pi
        angles = [t, rows[:, 1] * deg, rows[:, 2] * deg]
        vel = [t, rows[:, 3], rows[:, 6], rows[:, 4], rows[:, 7]]
        yaw = [t, rows[:, 5] * deg, rows[:, 8] * deg]
        if self.hardware:
            angles += [rows[:, 9] * deg, rows[:, 10] * deg]
            vel += [rows[:, 11], rows[:, 12]]
            yaw += [rows[:, 13] * deg]
        self.plot_angles.data = tuple(angles)
        self.plot_vel.data = tuple(vel)
        self.plot_yaw.data = tuple(yaw)




# ---------------------------------------------------------------------------- texts
def status_html(snap: Snapshot, hardware: bool, lines_high: float = 5.0) -> str:
    """The status box: time and health, what the references are now (the truth, not the
    last command), the deadman, the link, and the latest message."""
    h = snap.health
    state = "paused" if snap.paused else "running"
    parts = [f"t = {snap.t:.2f} s", f"{state}",
             f'<span title="real-time factor: simulated seconds per second">'
             f"real-time {h.rtf:.2f}</span>",
             f'<span title="control periods that finished after their deadline, since the '
             f'start">deadlines missed {h.missed}</span>',
             f"{h.clients} client{'s' if h.clients != 1 else ''}"]
    if not hardware and math.isfinite(snap.design_time_ms):
        parts.append(f'<span title="the running controller\'s last design">'
                     f"designed in {snap.design_time_ms:.1f} ms</span>")
    r = snap.refs
    refs = (f"references x {readable(r[Output.XDOT], 3)} m/s, y {readable(r[Output.YDOT], 3)} "
            f"m/s, yaw {readable(math.degrees(r[Output.PSI]), 3)}°")
    if snap.gate:
        refs += f" · <b>{html.escape(snap.gate)}</b>: velocity references held at zero"
    elif snap.deadman_required:
        refs += " · deadman <b>held</b>" if snap.deadman_held else ""
    lines = [" · ".join(parts), refs]
    if snap.mode == "hardware":
        lines.append(html.escape(link_line(h)).replace("**STALE**", "<b>STALE</b>"))
    extra = [x for x in (h.mocap, h.recorder) if x]
    if extra:
        lines.append(html.escape(" · ".join(extra)))
    if snap.message:
        lines.append(f"last: {html.escape(snap.message)}")
    return fixed_box(lines_high, "<br>".join(lines))


def teleop_text(snap: Snapshot) -> str:
    driver = "nobody" if snap.driver is None else f"client {snap.driver}"
    how = f" with the {snap.input_source}" if snap.input_source else ""
    return (f"driver: {driver}{how}"
            + (" · deadman required" if snap.deadman_required else ""))


def controller_line(name: str, info: dict | None) -> str:
    """The Controller folder's line: what runs, its slowest pole, its weakest loop."""
    info = info or {}
    text = f"running <b>{html.escape(name)}</b>"
    if info.get("max_pole") is not None:
        text += f" · slowest closed-loop pole |z| = {info['max_pole']:.5f} (1: unstable)"
    a = info.get("analysis")
    if a and "error" not in a:
        text += f"<br>{html.escape(weakest_line(a))}"
    return text


def weakest_line(a: dict) -> str:
    row = next(r for r in a["inputs"] if r["input"] == a["weakest"])
    return f"weakest loop {a['weakest']}: " + margin_words(row, a.get("Ts", 0.01))


def gain_margin_text(row: dict) -> str:
    up, down = row.get("gain_up"), row.get("gain_down")
    parts = []
    if down is not None:
        parts.append(f"×{readable(down, 2)} ({fixed(20 * math.log10(down), 1)} dB)")
    parts.append("∞" if up is None else f"×{readable(up, 2)} (+{fixed(20 * math.log10(up), 1)} "
                                        f"dB)")
    return " to ".join(parts)


def margin_words(row: dict, Ts: float) -> str:
    pm = row.get("phase_deg")
    dm = row.get("delay_s")
    return (f"gain {gain_margin_text(row)}, phase "
            f"{'∞' if pm is None else fixed(pm, 0) + '°'}, delay "
            + ("∞" if dm is None else f"{readable(dm * 1e3, 3)} ms "
                                      f"({readable(row['delay_samples'], 2)} camera samples)"))


def margins_text(name: str, a: dict | None, running: str | None) -> str:
    """The Margins folder's table in markdown (narrow: the panel's width) of design ``name``;
    ``running``: the controller running in simulation (``None``: with the robot, where
    ``name`` is the design to send)."""
    which = f"**{name}**" + (" (the design to send; the robot runs its design in force)"
                             if running is None else " (running)" if name == running else
                             f" (just redesigned; **{running}** runs)")
    if a is None:
        return f"{which}: computing the margins..."
    if "error" in a:
        return f"{which}: no margins ({a['error']})"
    lines = [f"{which}: the weakest loop (smallest delay margin) is at **{a['weakest']}**", "",
             "| input | gain × | phase | delay |", "|---|---|---:|---|"]
    for r in a["inputs"]:
        pm, dm = r.get("phase_deg"), r.get("delay_s")
        up, down = r.get("gain_up"), r.get("gain_down")
        gain = (f"{readable(down, 2)} … " if down is not None else "") + \
            ("∞" if up is None else readable(up, 2))
        delay = "∞" if dm is None else (f"{readable(dm * 1e3, 2)} ms · "
                                        f"{readable(r['delay_samples'], 2)}")
        lines.append(f"| {r['input']} | {gain} | {'∞' if pm is None else fixed(pm, 0) + '°'} "
                     f"| {delay} |")
    row = next(r for r in a["inputs"] if r["input"] == a["weakest"])
    wc = row.get("crossover_rad_s")
    lines += ["", f"gain ×: the factor the loop's gain may fall to and rise to; delay: the "
                  f"extra delay it takes, in ms and in samples of the 100 Hz camera. At "
                  f"{a['weakest']}: {gain_margin_text(row)}"
                  + ("" if wc is None else f", crossover {readable(wc / (2 * math.pi), 3)} "
                                           "Hz") + ". As MATLAB's allmargin, on the discrete "
                  "loop."]
    return "\n".join(lines)


def poles_text(a: dict | None, rows: int = 8) -> str:
    if not a or "error" in a:
        return ""
    lines = ["**Closed-loop poles**, the slowest first (a pair once)", "",
             "| z | damping | natural frequency | time constant |", "|---:|---:|---:|---:|"]
    for p in a["poles"][:rows]:
        tau = "-" if p["tau_s"] is None else f"{readable(p['tau_s'], 3)} s"
        lines.append(f"| {p['z']:.5f} | {fixed(p['damping'], 2)} | "
                     f"{readable(p['wn_rad_s'], 3)} rad/s ({readable(p['fn_hz'], 3)} Hz) | "
                     f"{tau} |")
    return "\n".join(lines)


def _design_text(name: str, info: dict, errs: dict) -> str:
    i = info.get(name) or {}
    text = ""
    if i.get("max_pole") is not None:
        text = (f"closed loop: largest |z| = **{i['max_pole']:.5f}** (the slowest pole; 1 is "
                f"unstable) · designed in {i['design_ms']:.1f} ms")
        if i.get("analysis") and "error" not in i["analysis"]:
            text += f"  \n{weakest_line(i['analysis'])}"
    if name in errs:
        text += f"\n\n**refused** (running controller kept): {errs[name]}"
    return text


def _design_html(name: str, info: dict, errs: dict) -> str:
    """The readout box: a refusal first (what the user must see), then the design in force."""
    ok = html.escape(_design_text(name, info, {})).replace("**", "").replace("  \n", "<br>")
    if name in errs:
        return (f"<b>refused</b> (running controller kept): {html.escape(errs[name])}<br>"
                + ok)
    return ok


def _values_text(weights: dict) -> str:
    """The diagonals in force."""
    return "  \n".join(f"{k} = diag({', '.join(readable(v) for v in weights[k])})"
                       for k in WEIGHT_KEYS)


def _gains_text(gains: dict) -> str:
    return "  \n".join(f"{n}: " + ", ".join(f"{k} {readable(gains[n][k])}" for k in GAIN_KEYS)
                       for n in LOOPS)


def metrics_table(axis: str | None, controller: str, m: dict) -> str:
    """The step test's metrics as a markdown table, each in words with its unit."""
    rows = "\n".join(f"| {metric_title(k)} | {'never' if m[k] is None else readable(m[k])} |"
                     for k in METRIC_KEYS)
    return (f"Step test on **{axis}** with **{controller}**\n\n| metric | value |\n"
            f"|---|---:|\n{rows}")


def step_test_text(snap: Snapshot) -> str:
    """The Step test folder: its progress while it runs, its figures when it is done, why it
    has none when it was aborted."""
    st = snap.script
    state = getattr(st, "state", "")
    if state == "waiting":
        return f"**{st.name}**: waiting for {st.reason}..."
    if state == "running":
        return (f"**{st.name}** running: {st.elapsed_s:.1f} of {st.total_s:.0f} s "
                f"({100 * st.elapsed_s / st.total_s:.0f} %)")
    if state == "aborted":
        when = (f"after {st.elapsed_s:.1f} of {st.total_s:.0f} s" if st.elapsed_s > 0
                else "before it started")
        return (f"**{st.name}** aborted {when}: {st.reason}. No figures: they would not be "
                "the test's. Press **Thesis step x** or **Thesis step y** to run it again.")
    if snap.metrics is not None:
        return metrics_table(snap.metrics_axis, snap.controller, snap.metrics)
    return "Press **Thesis step x** or **Thesis step y** (Teleop)."
