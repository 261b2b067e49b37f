"""The browser console (viser): the robot in 3D, tuning sliders, teleop, plots, status.

No physics here and no direct access to the running system: every callback turns the user's
action into a session command (``Session.submit``) or a design request, and a render thread
draws the latest snapshot inside ``server.atomic()`` at up to 60 Hz. The deadman's callbacks
are ``async``: they run on viser's event loop in the order the browser sent them (a release is
never overtaken by a late heartbeat), without waiting for a thread of the pool. Slider values
the session changes (hotkeys, Stop, the deadman, clamping) are written back to the GUI, when
``Snapshot.targets_rev`` says the session changed them, never as an echo of what a slider sent
(an echo of an older value would move the slider back under a user still moving it); such
programmatic updates arrive at callbacks without a client and are ignored there.

GUI labels are a contract (tests and users rely on them): folders "Run", "Controller",
"LQG weights", "PID gains", "Robustness" (``app.console.robustness``), "Teleop",
"Disturbances"; see ``build_gui``.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque

import numpy as np

from app.console import commands as cm
from app.console import release
from app.console.liveness import Liveness
from app.console.scene import (
    MocapOutline,
    RobotScene,
    add_environment,
    follow_camera,
    initial_camera_pose,
)
from app.console.teleop import HOLD_HZ, V_MAX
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
GUI_HZ_MANY = 4.0
MANY_CLIENTS = 2
PLOT_WINDOW_S = 10.0
PLOT_HZ = 50.0  # plot sample rate (decimated from 100 Hz)
DECADES = {"Q": (-2.0, 7.0), "R": (-3.0, 5.0), "gain": (0.0, 7.0), "N": (1.0, 3.0)}
"""The smallest and largest decade tops of the weight and gain sliders (powers of ten)."""
WEIGHT_NAMES = {"Q_x": LIN_STATE_NAMES, "Q_u": INPUT_NAMES, "Q_I": OUTPUT_NAMES,
                "Q_w": LIN_STATE_NAMES, "Q_v": OUTPUT_NAMES}
HOTKEYS = (("W", "x", +0.05), ("S", "x", -0.05), ("A", "y", -0.05), ("D", "y", +0.05),
           ("Q", "yaw", math.radians(5.0)), ("E", "yaw", -math.radians(5.0)))
GHOST_OFFSET_M = 1.0  # the shadow simulation is drawn this far to the robot's side (viewer y)


class WeightSlider:
    """A slider whose value is the weight (or gain) itself, over one decade at a time.

    A viser slider is linear and its box shows the slider's value, so a slider over log10 of
    the weight showed ``2.25`` for a weight of 178. This one runs linearly over ``[0, top]``
    with ``top`` a power of ten above the value (1000 for 178); reaching the top end moves the
    range up a decade, falling below a hundredth of it moves the range down, and a value typed
    into the box sets the range around it. The box always reads the weight in force.

    Parameters
    ----------
    gui : viser GUI API
    label : str
    value : float
        The initial weight (>= 0).
    lo_exp, hi_exp : float
        The smallest and largest decade tops, as powers of ten.
    """

    STEPS = 1000

    def __init__(self, gui, label: str, value: float, lo_exp: float, hi_exp: float):
        self.top_min, self.top_max = 10.0 ** lo_exp, 10.0 ** hi_exp
        self.top = self.top_for(value)
        self.handle = gui.add_slider(label, min=0.0, max=self.top, step=self.top / self.STEPS,
                                     initial_value=float(value),
                                     hint="drag to an end to move a decade, or type a value")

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
        self.handle.value = float(value)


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
        self._plot_buf: deque = deque(maxlen=int(PLOT_WINDOW_S * PLOT_HZ))
        self._last_plot_t = -math.inf
        self._seen_targets_rev: int | None = None
        self._seen_resets = -1
        self._running = threading.Event()
        self._thread: threading.Thread | None = None
        self.weights, self.gains = initial_tuning(session)
        self.follow = True
        add_environment(server.scene, params, light)
        self.robot = RobotScene(server.scene, params, "/robot", light=light)
        self.ghost = (RobotScene(server.scene, params, "/shadow", opacity=0.35,
                                 color=(90, 140, 255), light=light) if hardware else None)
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

    # ---------------------------------------------------------------- GUI
    def build_gui(self) -> None:
        gui = self.server.gui
        sub = self.session.submit
        hw = self.hardware  # with the real robot nothing of the simulation's tuning is offered
        with gui.add_folder("Run"):
            self.pause = gui.add_button("Pause", icon=None, visible=not hw)
            self.pause.on_click(self._on_pause)
            gui.add_button("Reset shadow" if hw else "Reset").on_click(
                lambda e: e.client and sub(cm.Reset(e.client_id)))
            self.rate = gui.add_slider("real-time rate", min=0.1,
                                       max=max(4.0, self._first.rate), step=0.1,
                                       initial_value=self._first.rate, visible=not hw)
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
            self.follow_box = gui.add_checkbox("Follow robot", True)
            self.follow_box.on_update(self._on_follow)
            self.status = gui.add_markdown("starting...")
        with gui.add_folder("Controller"):
            role = "shadow" if hw else "console"
            labels = [registry.info(n).label for n in registry.names(role)]
            initial = registry.info(self._first.controller).label
            self.ctrl = gui.add_dropdown("Controller", labels, initial_value=initial,
                                         disabled=hw,
                                         hint="the robot's own controller" if hw else None)
            self.ctrl.on_update(lambda e: e.client and sub(cm.SelectController(
                e.client_id, registry.name_of_label(e.target.value))))
            self.ctrl_info = gui.add_markdown("")
        if not hw:
            self._tuning_folders(gui)
        self._teleop_folder(gui, sub)

    def _tuning_folders(self, gui) -> None:
        with gui.add_folder("LQG weights", expand_by_default=False):
            self.lqg_info = gui.add_markdown("")
            self.weight_sliders: dict[tuple[str, int], WeightSlider] = {}
            for key in WEIGHT_KEYS:
                lo, hi = DECADES["R" if key in R_TYPE else "Q"]
                for i, name in enumerate(WEIGHT_NAMES[key]):
                    sl = WeightSlider(gui, f"{key} {name}", self.weights[key][i], lo, hi)
                    sl.handle.on_update(self._weight_cb(key, i, sl))
                    self.weight_sliders[(key, i)] = sl
            self.lqg_values = gui.add_markdown(_values_text(self.weights))
            gui.add_button("Reset to thesis weights").on_click(self._reset_weights)
        with gui.add_folder("PID gains", expand_by_default=False):
            self.pid_info = gui.add_markdown("")
            self.gain_sliders: dict[tuple[str, str], WeightSlider] = {}
            for loop in LOOPS:
                for k in GAIN_KEYS:
                    lo, hi = DECADES["N" if k == "N" else "gain"]
                    sl = WeightSlider(gui, f"{loop} {k}", self.gains[loop][k], lo, hi)
                    sl.handle.on_update(self._gain_cb(loop, k, sl))
                    self.gain_sliders[(loop, k)] = sl
            self.pid_values = gui.add_markdown(_gains_text(self.gains))
            gui.add_button("Reset to thesis gains").on_click(self._reset_gains)
        # "Robustness": a Monte Carlo after each redesign and the Tune action, each in a child
        # process of its own (app/console/robustness.py)
        from app.console.robustness import RobustnessPanel
        self.robust = RobustnessPanel(gui, self.params, self._accept_weights, self.weights_now)
        self.robust.redesigned("lqg", self.weights_now())

    def weights_now(self) -> dict:
        """The sliders' LQG weights now (a copy): the Robustness folder's start, and what a
        benchmark changes."""
        with self._lock:
            return {k: list(v) for k, v in self.weights.items()}

    def _accept_weights(self, weights: dict) -> None:
        """Tuned weights into the sliders, then a redesign (the user accepted them)."""
        with self._lock:
            self.weights = {k: [float(v) for v in weights[k]] for k in WEIGHT_KEYS}
            for (key, i), sl in self.weight_sliders.items():
                sl.set(self.weights[key][i])
            data = {k: list(v) for k, v in self.weights.items()}
        self.session.request_design("lqg", data)
        self.robust.redesigned("lqg", data)

    def _teleop_folder(self, gui, sub) -> None:
        hw = self.hardware
        with gui.add_folder("Teleop"):
            self.ref_x = gui.add_slider("x velocity ref [m/s]", min=-V_MAX, max=V_MAX,
                                        step=0.01, initial_value=0.0)
            self.ref_y = gui.add_slider("y velocity ref [m/s]", min=-V_MAX, max=V_MAX,
                                        step=0.01, initial_value=0.0)
            self.ref_yaw = gui.add_slider("yaw ref [deg]", min=-180.0, max=180.0, step=1.0,
                                          initial_value=0.0)
            self.ref_x.on_update(self._ref_cb("x", 1.0))
            self.ref_y.on_update(self._ref_cb("y", 1.0))
            self.ref_yaw.on_update(self._ref_cb("yaw", math.pi / 180.0))
            gui.add_button("Stop", color="red").on_click(
                lambda e: e.client and sub(cm.Stop(e.client_id)))
            self.hold = gui.add_button(HOLD_LABEL, color="green",
                                       hint="deadman: references apply only while held")
            self.hold.on_hold(self._on_hold, callback_hz=HOLD_HZ)
            self.hold.on_click(self._on_hold_released)  # the pointer went up
            self.deadman_box = gui.add_checkbox("Require deadman", self._first.deadman_required,
                                                disabled=self.hardware)
            self.deadman_box.on_update(lambda e: e.client and sub(cm.RequireDeadman(
                e.client_id, bool(e.target.value))))
            gui.add_button("Release control").on_click(
                lambda e: e.client and sub(cm.ReleaseDriver(e.client_id)))
            gui.add_button("Thesis step x").on_click(
                lambda e: e.client and sub(cm.ThesisStep(e.client_id, "x")))
            gui.add_button("Thesis step y").on_click(
                lambda e: e.client and sub(cm.ThesisStep(e.client_id, "y")))
            self.read = {name: gui.add_number(name, 0.0, disabled=True, step=0.001)
                         for name in ("x velocity [m/s]", "y velocity [m/s]", "yaw [deg]",
                                      "pitch [deg]", "roll [deg]")}
            self.teleop_info = gui.add_markdown("")
        for key, axis, delta in HOTKEYS:
            cmd = gui.add_command(f"{axis} reference {'+' if delta > 0 else '-'}", hotkey=key,
                                  description=f"nudge the {axis} reference")
            cmd.on_trigger(self._nudge_cb(axis, delta))
        gui.add_command("stop", hotkey="space", description="all velocity references to zero") \
            .on_trigger(lambda e: e.client and sub(cm.Stop(e.client_id)))
        if hw:
            self.ovality = self.noise = None
        else:
            self._disturbance_folder(gui, sub)
        with gui.add_folder("Plots"):
            self._make_plots(gui)
        with gui.add_folder("Step test"):
            self.metrics_md = gui.add_markdown("Press **Thesis step x** or **Thesis step y**.")

    def _disturbance_folder(self, gui, sub) -> None:
        with gui.add_folder("Disturbances", expand_by_default=False):
            gui.add_button("Push pitch").on_click(
                lambda e: e.client and sub(cm.PushMast(e.client_id, "pitch")))
            gui.add_button("Push roll").on_click(
                lambda e: e.client and sub(cm.PushMast(e.client_id, "roll")))
            self.ovality = gui.add_checkbox("Wheel ovality", self._first.ovality)
            self.ovality.on_update(lambda e: e.client and sub(cm.SetOvality(
                e.client_id, bool(e.target.value))))
            self.noise = gui.add_checkbox("Sensor noise", self._first.noise)
            self.noise.on_update(lambda e: e.client and sub(cm.SetNoise(
                e.client_id, bool(e.target.value))))

    def _make_plots(self, gui) -> None:
        from viser import uplot
        empty = np.zeros(1)

        def series(label, color, dash=None):
            s = {"label": label, "stroke": color, "width": 1.5}
            if dash:
                s["dash"] = dash
            return uplot.Series(**s)

        t = uplot.Series(label="t [s]")
        # Seconds of simulated time, not dates; y ranges follow the data.
        scales = {"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)}
        axes = (uplot.Axis(label="t [s]"), uplot.Axis(size=55))
        common = dict(scales=scales, axes=axes, aspect=2.0)
        self.plot_angles = gui.add_uplot(
            (empty, empty, empty), (t, series("pitch [deg]", "#d62728"),
                                    series("roll [deg]", "#1f77b4")),
            title="pitch and roll [deg]", **common)
        self.plot_vel = gui.add_uplot(
            (empty,) * 5, (t, series("x velocity", "#d62728"), series("x ref", "#ff9896"),
                           series("y velocity", "#1f77b4"), series("y ref", "#aec7e8")),
            title="x and y velocity [m/s]", **common)
        self.plot_yaw = gui.add_uplot(
            (empty,) * 3, (t, series("yaw [deg]", "#2ca02c"), series("yaw ref", "#98df8a")),
            title="yaw [deg]", **common)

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

    def _nudge_cb(self, axis: str, delta: float):
        def cb(e):
            if e.client is not None:
                self.session.submit(cm.NudgeReference(e.client_id, axis, delta))
        return cb

    async def _on_hold(self, e) -> None:
        if e.client is not None:
            self.session.submit(cm.Hold(e.client_id))

    async def _on_hold_released(self, e) -> None:
        if e.client is not None:
            self.session.submit(cm.HoldReleased(e.client_id))

    def _weight_cb(self, key: str, i: int, slider: WeightSlider):
        def cb(e):
            if e.client is None:
                return
            with self._lock:
                self.weights[key][i] = slider.follow()
                data = {k: list(v) for k, v in self.weights.items()}
            self.session.request_design("lqg", data)
            self.robust.redesigned("lqg", data)
        return cb

    def _gain_cb(self, loop: str, k: str, slider: WeightSlider):
        def cb(e):
            if e.client is None:
                return
            with self._lock:
                self.gains[loop][k] = slider.follow()
                data = {n: dict(g) for n, g in self.gains.items()}
            self.session.request_design("pid", data)
            self.robust.redesigned("pid", data)
        return cb

    def _reset_weights(self, e) -> None:
        if e.client is None:
            return
        thesis = thesis_weights()
        with self._lock:
            self.weights = thesis
            for (key, i), sl in self.weight_sliders.items():
                sl.set(thesis[key][i])
        self.session.request_design("lqg", {k: list(v) for k, v in thesis.items()})
        self.robust.redesigned("lqg", {k: list(v) for k, v in thesis.items()})

    def _reset_gains(self, e) -> None:
        if e.client is None:
            return
        thesis = thesis_gains().as_mapping()
        with self._lock:
            self.gains = thesis
            for (loop, k), sl in self.gain_sliders.items():
                sl.set(thesis[loop][k])
        self.session.request_design("pid", {n: dict(g) for n, g in thesis.items()})
        self.robust.redesigned("pid", {n: dict(g) for n, g in thesis.items()})

    def _on_connect(self, client) -> None:
        self.session.submit(cm.ClientsChanged(count=len(self.server.get_clients())))
        client.gui.add_markdown(f"You are **client {client.client_id}**.")
        release.install(client, HOLD_LABEL)  # focus lost, page hidden: released at once

    def _on_disconnect(self, client) -> None:
        self.session.submit(cm.ClientsChanged(count=len(self.server.get_clients())))
        self.session.submit(cm.ClientGone(client.client_id))

    def _sink(self, snap: Snapshot) -> None:
        """Loop thread: keep a decimated history for the plots (cheap)."""
        if snap.t - self._last_plot_t < 1.0 / PLOT_HZ - 1e-9 and snap.t >= self._last_plot_t:
            return
        self._last_plot_t = snap.t
        y = snap.main.y
        with self._lock:
            if snap.resets != self._seen_resets:
                self._plot_buf.clear()
            self._plot_buf.append((snap.t, y[Output.THETA], y[Output.PHI], y[Output.XDOT],
                                   y[Output.YDOT], y[Output.PSI], snap.refs[Output.XDOT],
                                   snap.refs[Output.YDOT], snap.refs[Output.PSI]))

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
                    self.status.content = f"render error: {e}"
            many = len(self.server.get_clients()) > MANY_CLIENTS
            hz = RENDER_HZ_MANY if many else RENDER_HZ
            period = 1.0 / (min(hz, RENDER_HZ_LIGHT) if self.light else hz)
            now = time.perf_counter()
            if snap is not None and now >= next_gui:
                next_gui = now + 1.0 / (GUI_HZ_MANY if many else GUI_HZ)
                try:
                    self.update_gui(snap)
                except Exception as e:  # noqa: BLE001 - nor the GUI's updates
                    self.status.content = f"gui error: {e}"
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
        driver = "nobody" if snap.driver is None else f"client {snap.driver}"
        link = f" · {link_line(h)}" if snap.mode == "hardware" else ""
        if h.mocap:
            link += f" · {h.mocap}"
        design = "" if self.hardware else f"design {snap.design_time_ms:.1f} ms · "
        deadman = " · deadman **held**" if snap.deadman_held else ""
        gate = f" · **{snap.gate}**: velocity references to zero" if snap.gate else ""
        self.status.content = (
            f"t = {snap.t:.2f} s · RTF {h.rtf:.2f} · missed {h.missed} · clients {h.clients} · "
            f"{design}{'paused' if snap.paused else 'running'}{deadman}{gate}"
            f"{link}{' · ' + h.recorder if h.recorder else ''}\n\n{snap.message}")
        want = "Resume" if snap.paused else "Pause"
        if self.pause.label != want:
            self.pause.label = want
        info = snap.design_info or {}
        errs = snap.design_errors or {}
        self.ctrl_info.content = (f"running **{snap.controller}**, largest |z| = "
                                  f"{snap.max_pole:.5f}")
        if self.hardware:
            label = (registry.info(snap.controller).label
                     if snap.controller in registry.names("shadow") else None)
            if label and self.ctrl.value != label:
                self.ctrl.value = label
            self.ctrl_info.content = f"the robot runs **{snap.controller}**"
            for handle in (self.ref_x, self.ref_y, self.ref_yaw, self.hold):
                if handle.disabled != h.stale:
                    handle.disabled = h.stale  # teleop disabled while telemetry is stale
        else:
            self._tuning_readouts(snap, info, errs)
            self._sync_plant(snap)
        self.teleop_info.content = (f"driver: {driver}"
                                    + (" · deadman required" if snap.deadman_required else ""))
        self._sync_and_plot(snap)

    def _sync_plant(self, snap) -> None:
        """The plant choice and the switches a plant sets (noise, ovality), as the session
        has them."""
        for handle, value in ((self.plant, snap.plant), (self.noise, snap.noise),
                              (self.ovality, snap.ovality)):
            if handle is not None and value != "" and handle.value != value:
                handle.value = value

    def _tuning_readouts(self, snap, info, errs) -> None:
        self.lqg_info.content = _design_text("lqg", info, errs)
        self.pid_info.content = _design_text("pid", info, errs)
        with self._lock:
            lqg_values, pid_values = _values_text(self.weights), _gains_text(self.gains)
        lqg_values += "\n\n" + self.lqg_info.content
        pid_values += "\n\n" + self.pid_info.content
        if self.lqg_values.content != lqg_values:
            self.lqg_values.content = lqg_values
        if self.pid_values.content != pid_values:
            self.pid_values.content = pid_values
        self.robust.update()

    def _sync_and_plot(self, snap) -> None:
        """Slider values the session changed, the metrics table, plots, camera follow."""
        if snap.targets is not None and snap.targets_rev != self._seen_targets_rev:
            self._seen_targets_rev = snap.targets_rev  # the session changed them (Teleop.revision)
            t = np.asarray(snap.targets)
            self._sync(self.ref_x, float(t[0]))
            self._sync(self.ref_y, float(t[1]))
            self._sync(self.ref_yaw, math.degrees(float(t[2])))
        if snap.metrics is not None:
            self.metrics_md.content = metrics_table(snap.metrics_axis, snap.controller,
                                                    snap.metrics)
        self._seen_resets = snap.resets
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

    def _update_plots(self) -> None:
        with self._lock:
            rows = np.array(self._plot_buf) if self._plot_buf else None
        if rows is None or rows.shape[0] < 2:
            return
        t = rows[:, 0]
        deg = 180.0 / math.pi
        self.plot_angles.data = (t, rows[:, 1] * deg, rows[:, 2] * deg)
        self.plot_vel.data = (t, rows[:, 3], rows[:, 6], rows[:, 4], rows[:, 7])
        self.plot_yaw.data = (t, rows[:, 5] * deg, rows[:, 8] * deg)


def _design_text(name: str, info: dict, errs: dict) -> str:
    i = info.get(name) or {}
    text = ""
    if i.get("max_pole") is not None:
        text = (f"closed loop: largest |z| = **{i['max_pole']:.5f}** · designed in "
                f"{i['design_ms']:.1f} ms")
    if name in errs:
        text += f"\n\n**refused** (running controller kept): {errs[name]}"
    return text


def _num(v: float) -> str:
    return "0" if v == 0 else f"{v:.4g}"


def _values_text(weights: dict) -> str:
    """The diagonals in force."""
    return "  \n".join(f"{k} = diag({', '.join(_num(v) for v in weights[k])})"
                       for k in WEIGHT_KEYS)


def _gains_text(gains: dict) -> str:
    return "  \n".join(f"{n}: " + ", ".join(f"{k} {_num(gains[n][k])}" for k in GAIN_KEYS)
                       for n in LOOPS)


def metrics_table(axis: str | None, controller: str, m: dict) -> str:
    """The step test's metrics as a markdown table, each in words with its unit."""
    rows = "\n".join(f"| {metric_title(k)} | {'never' if m[k] is None else f'{m[k]:.3f}'} |"
                     for k in METRIC_KEYS)
    return (f"Step test on **{axis}** with **{controller}**\n\n| metric | value |\n"
            f"|---|---:|\n{rows}")
