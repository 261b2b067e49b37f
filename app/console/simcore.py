"""The simulator's session core: the closed loop, teleop, redesigns, the switches (sim mode).

:class:`SimCore` is what :class:`app.console.loop.Session` runs in ``rada sim``: one period of
:class:`controllers.closed_loop.ClosedLoop` per :meth:`SimCore.step`, with the references of its
:class:`app.console.teleop.Teleop`, controllers redesigned off the loop by its
:class:`app.console.designer.Designer` and swapped in bumplessly, and the simulation's switches
(pause, rate, pushes, ovality, camera noise, reset). A design that fails leaves the running
controller as it is; its reason is published in the snapshot.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from app.console import commands as cm
from app.console.designer import Designer
from app.console.teleop import Teleop
from app.snapshot import Snapshot
from controllers import registry
from controllers.closed_loop import ClosedLoop, frozen
from controllers.weights import kind_of
from rada_model.dynamics import equilibrium_state
from rada_model.names import State
from rada_model.parameters import Params
from rada_model.profiles import Profile, profile_of_params
from rada_model.simulator import CAMERA_NOISE_TYPICAL, CameraConfig, SimConfig, Simulator

PUSH_TORQUE = 3.0
"""The "Push" buttons' torque [N m], held for :data:`PUSH_DURATION`."""
PUSH_DURATION = 0.1
OVALITY_FORCE = 0.3
"""The "Wheel ovality" amplitude [N] (chapter 8's order of magnitude)."""
RATE_RANGE = (0.05, 20.0)


@dataclass(frozen=True)
class SessionConfig:
    """How a simulator session starts.

    Attributes
    ----------
    controller : str
        A registry name with the ``console`` role.
    rate : float
        Real-time factor.
    deadman_required : bool
        Require the hold-to-drive deadman in simulation too.
    seed : int
        The camera noise's seed.
    noise : bool
        Camera noise on at start.
    weights : dict, optional
        LQG weights (a mapping with ``Q_x``, ...) or PID gains to start with (``rada sim
        --weights``, e.g. a file of ``rada tune``); default the thesis's.
    """

    controller: str = "lqg"
    rate: float = 1.0
    deadman_required: bool = False
    seed: int = 0
    noise: bool = False
    preview: int = registry.DEFAULT_PREVIEW
    """``lqg-preview``'s preview at start [periods] (``--preview``)."""
    weights: dict | None = None

    @property
    def weights_for(self) -> str | None:
        """The controller ``weights`` are for: ``lqg`` (weights) or ``pid`` (gains)."""
        if self.weights is None:
            return None
        return kind_of(self.weights)

    def validate(self) -> SessionConfig:
        registry.info(self.controller, "console")
        check_rate(self.rate)
        return self


def controller_id_hex(rt) -> str:
    """The id the robot would give controller ``rt`` (``controllers.onboard``: the hash of
    its blob), '' for one it cannot run."""
    from controllers.onboard import encode_blob, id_hex, update_id
    try:
        return id_hex(update_id(encode_blob(rt)))
    except (ValueError, AttributeError):
        return ""


def check_rate(rate: float) -> float:
    """``rate`` as a float within :data:`RATE_RANGE`, or ``ValueError``."""
    lo, hi = RATE_RANGE
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and lo <= rate <= hi):
        raise ValueError(f"real-time rate must be between {lo:g} and {hi:g}, got {rate!r}")
    return float(rate)


def _camera(noise: bool, plant: Profile | None = None) -> CameraConfig:
    """The plant's camera (its delay) with its noise (the typical noise if it has none) or
    none."""
    cam = plant.camera if plant is not None else CameraConfig()
    if not noise:
        return replace(cam, noise_std=(0.0,) * 5)
    return cam if any(cam.noise_std) else replace(cam, noise_std=CAMERA_NOISE_TYPICAL)


class SimCore:
    """The simulator session (see the module docstring).

    Parameters
    ----------
    params : Params
        The design model (and the simulated plant without ``plants``).
    config : SessionConfig
    sim_config : SimConfig
    plants : dict, optional
        ``{label: rada_model.profiles.Profile}``: the plants the "Plant" choice offers
        (default: the design model only, as ``model (NAME)``).
    plant : str, optional
        The label of the plant to start with (default the first).
    """

    mode = "sim"

    def __init__(self, params: Params, config: SessionConfig = SessionConfig(),
                 sim_config: SimConfig = SimConfig(), plants: dict | None = None,
                 plant: str | None = None):
        self.params = params.validate()
        self.plants = (dict(plants) if plants else
                       {f"model ({params.name})": profile_of_params(params,
                                                                    f"model ({params.name})")})
        self.plant_name = plant if plant is not None else next(iter(self.plants))
        if self.plant_name not in self.plants:
            raise ValueError(f"unknown plant {self.plant_name!r}; choose one of "
                             f"{', '.join(self.plants)}")
        self.config = config.validate()
        self.sim_config = sim_config.validate()
        self.dt = self.sim_config.dt
        self.rate = check_rate(config.rate)
        self.post = lambda command: None  # replaced by the Session that runs this core
        self.designer = Designer(self.params, lambda command: self.post(command))
        self.bank: dict[str, object] = {}
        self.design_info: dict[str, dict] = {}
        for name in registry.names("console"):
            data = self.config.weights if name == self.config.weights_for else None
            if name == "lqg-preview":
                data = {"preview": self.config.preview}
            self.bank[name], info = self.designer.design(name, data)
            self.design_info[name] = {**info, "data": data, "rev": 0, "requested_at": None,
                                      "analysis": self._analysis(self.bank[name]),
                                      "id_hex": controller_id_hex(self.bank[name])}
        self.swap_latencies_ms: deque = deque(maxlen=1000)
        self.swaps = 0
        self.resets = -1
        self.message = ""
        self._plant_switches()
        self.noise_on = self.noise_on or self.config.noise
        self.controller_name = self.config.controller
        self._reset(self.config.deadman_required)

    # ---------------------------------------------------------------- state
    @property
    def plant(self) -> Profile:
        """The simulated plant's profile."""
        return self.plants[self.plant_name]

    def _plant_switches(self) -> None:
        """The noise and ovality switches as the plant has them."""
        self.noise_on = bool(any(self.plant.camera.noise_std))
        self.ovality_on = self.plant.params.wheel_ovality > 0.0

    def _plant_params(self) -> Params:
        """The plant's parameters with the ovality switch applied (its own amplitude, or
        :data:`OVALITY_FORCE` for a plant without)."""
        own = self.plant.params.wheel_ovality
        return self.plant.params.replace(
            wheel_ovality=(own if own > 0 else OVALITY_FORCE) if self.ovality_on else 0.0)

    def _reset(self, deadman_required: bool) -> None:
        plant = Simulator(self._plant_params(), self.sim_config,
                          _camera(self.noise_on, self.plant), self.config.seed)
        self.loop = ClosedLoop(self.bank[self.controller_name], plant)
        drive = getattr(getattr(self, "teleop", None), "drive", None)  # kept over a reset
        self.teleop = Teleop(self.dt, deadman_required, scripts_need_deadman=False, say=self.say,
                             drive=drive)
        self.paused = False
        self.metrics: dict | None = None
        self.metrics_axis: str | None = None
        self._script_rows: list[tuple[float, np.ndarray]] = []
        self.resets += 1
        self.last = self.loop.sample()
        self.refs = np.zeros(5)

    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self.loop.t

    @property
    def period_s(self) -> float:
        """Wall-clock seconds per period (``dt / rate``)."""
        return self.dt / self.rate

    def say(self, text: str) -> None:
        """Show ``text`` on the status line (empty texts are ignored)."""
        if text:
            self.message = text

    def request_design(self, name: str, data, requested_at: float | None = None) -> None:
        self.designer.request(name, data, requested_at)

    def _analysis(self, rt) -> dict | None:
        try:
            return self.designer.analyse(rt)
        except Exception as e:  # noqa: BLE001 - a controller without margins still runs
            return {"error": f"{type(e).__name__}: {e}"}

    def close(self) -> None:
        self.designer.close()

    # ---------------------------------------------------------------- commands
    def apply(self, cmd: cm.Command, now: float) -> None:
        """Apply one command at the console's time ``now``."""
        if isinstance(cmd, cm.DRIVER_ONLY) and not self.teleop.claim(cmd):
            return  # a watcher: only the driver changes the run (teleop says so)
        if isinstance(cmd, cm.TELEOP_COMMANDS):
            if self.teleop.apply(cmd, now) and isinstance(cmd, cm.ThesisStep):
                self._start_from_rest(cmd.axis)
        elif isinstance(cmd, cm.RequestDesign):
            self.request_design(cmd.name, cmd.data, cmd.requested_at)
        elif isinstance(cmd, cm.SelectController):
            self._switch(cmd.name, self.bank.get(cmd.name))
        elif isinstance(cmd, cm.SwapDesign):
            self.bank[cmd.name] = cmd.runtime
            rev = self.design_info.get(cmd.name, {}).get("rev", 0) + 1
            # a success clears an earlier refusal; its margins follow (DesignAnalysis)
            self.design_info[cmd.name] = {**cmd.info, "data": cmd.data, "rev": rev,
                                          "requested_at": cmd.requested_at, "analysis": None,
                                          "id_hex": controller_id_hex(cmd.runtime)}
            if cmd.name == self.controller_name:
                self._switch(cmd.name, cmd.runtime, announce=False)
            self.swap_latencies_ms.append((time.perf_counter() - cmd.requested_at) * 1e3)
            self.swaps += 1
            self.say(f"{cmd.name} redesigned: slowest closed-loop pole |z| = "
                     f"{cmd.info['max_pole']:.5f}")
        elif isinstance(cmd, cm.DesignAnalysis):
            info = self.design_info.get(cmd.name)
            if info is not None and info.get("requested_at") == cmd.requested_at:
                self.design_info[cmd.name] = {**info, "analysis": cmd.analysis}
        elif isinstance(cmd, cm.DesignFailed):
            self.design_info[cmd.name] = {**self.design_info.get(cmd.name, {}),
                                          "error": cmd.reason}
            self.say(f"{cmd.name} design refused, running controller kept: {cmd.reason}")
        elif isinstance(cmd, cm.Pause):
            self.paused = bool(cmd.paused)
        elif isinstance(cmd, cm.Reset):  # the switches and the controller in use stay
            self._reset(self.teleop.deadman_required)
            self.say("reset")
        elif isinstance(cmd, cm.SetRate):
            try:
                self.rate = check_rate(cmd.rate)
            except ValueError as e:
                self.say(str(e))
        elif isinstance(cmd, cm.PushMast):
            try:
                self.loop.plant.push(cmd.axis, cmd.torque, PUSH_DURATION)
                self.say(f"push in {cmd.axis}: {cmd.torque:g} N m for {PUSH_DURATION:g} s")
            except ValueError as e:
                self.say(str(e))
        elif isinstance(cmd, cm.SetOvality):
            self.ovality_on = bool(cmd.on)
            self.loop.plant.set_params(self._plant_params())
        elif isinstance(cmd, cm.SetNoise):
            self.noise_on = bool(cmd.on)
            plant = self.loop.plant
            plant.set_camera(replace(plant.camera,
                                     noise_std=_camera(self.noise_on, self.plant).noise_std))
        elif isinstance(cmd, cm.SetCameraLoss):
            plant = self.loop.plant
            try:
                plant.set_camera(replace(plant.camera, loss=float(cmd.loss)))
                self.say(f"camera packet loss: {100 * float(cmd.loss):g} %")
            except (TypeError, ValueError) as e:
                self.say(str(e))
        elif isinstance(cmd, cm.SelectPlant):
            if cmd.name not in self.plants:
                self.say(f"unknown plant {cmd.name!r}; choose one of {', '.join(self.plants)}")
            elif cmd.name != self.plant_name:
                self.plant_name = cmd.name
                self._plant_switches()
                self._reset(self.teleop.deadman_required)
                self.say(f"plant: {cmd.name} (reset; the controller is still designed on "
                         f"{self.params.name})")
        elif isinstance(cmd, cm.RequireDeadman):
            if self.config.deadman_required and not cmd.on:
                self.say("the deadman stays required: the command line asked for it "
                         "(--deadman)")
            else:
                self.teleop.deadman_required = bool(cmd.on)

    def _switch(self, name: str, rt, announce: bool = True) -> None:
        if rt is None:
            self.say(f"unknown controller {name!r}")
            return
        self.loop.swap(rt, self.refs)
        self.controller_name = name
        if announce:
            self.say(f"controller: {name} (bumpless)")

    def _start_from_rest(self, axis: str) -> None:
        """The thesis's test starts from rest: the robot is put upright at rest where it stands,
        heading 0, with the controller's state cleared (the run then equals ``rada scenario``)."""
        plant = self.loop.plant
        state0 = equilibrium_state(plant.params)
        state0[State.X], state0[State.Y] = plant.state[State.X], plant.state[State.Y]
        plant.reset(state0)
        self.teleop.target[2] = self.teleop.value[2] = 0.0  # the thesis's test holds yaw 0
        self.loop = ClosedLoop(self.loop.controller, plant)
        self.resets += 1  # time starts again at 0: the dashboard clears its plots and trail
        self.metrics = None
        self._script_rows = []
        self.say(f"thesis step test on {axis}: from rest, 0 -> 0.35 -> 0 m/s, 20 s")

    # ---------------------------------------------------------------- one period
    def step(self, now: float) -> None:
        """One controller period (nothing while paused)."""
        if self.paused:
            return
        teleop = self.teleop
        running = teleop.script
        self.refs = teleop.tick(now)
        was_ok = self.loop.ok
        self.last = self.loop.step(self.refs, self.plant.batteries(self.loop.t))
        if running is not None and (teleop.script is not None or teleop.finished is not None):
            self._script_rows.append((self.last.t, self.last.y))
        elif running is not None:  # aborted: its rows are no test's
            self._script_rows = []
        if teleop.finished is not None:
            script = teleop.finished
            t0 = self._script_rows[0][0]
            t = np.array([r[0] for r in self._script_rows]) - t0
            y = np.array([r[1] for r in self._script_rows])
            self.metrics, self.metrics_axis = script.metrics(t, y), script.axis
            self._script_rows = []
            self.say(f"step test on {script.axis} done")
        if was_ok and not self.loop.ok:
            self.say(f"the mast {self.loop.plant.status} at t = {self.loop.t:.2f} s: press Reset")

    def snapshot(self, health) -> Snapshot:
        """The snapshot of the last period."""
        info = self.design_info.get(self.controller_name, {})
        teleop = self.teleop
        return Snapshot(
            k=self.loop.plant.k, t=self.last.t, mode=self.mode, controller=self.controller_name,
            refs=frozen(self.refs), main=self.last, paused=self.paused, health=health,
            message=self.message, design_time_ms=float(info.get("design_ms", math.nan)),
            max_pole=float(info.get("max_pole", math.nan)), targets=frozen(teleop.target),
            targets_rev=teleop.revision,
            driver=teleop.driver, deadman_required=teleop.deadman_required,
            deadman_held=teleop.held, deadman_max_gap_s=teleop.max_gap, gate=teleop.gate,
            metrics=self.metrics,
            metrics_axis=self.metrics_axis, resets=self.resets, rate=self.rate,
            noise=self.noise_on, ovality=self.ovality_on,
            camera_loss=float(self.loop.plant.camera.loss),
            design_errors={k: v["error"] for k, v in self.design_info.items() if "error" in v},
            design_info={k: {key: v.get(key) for key in ("max_pole", "design_ms", "analysis",
                                                       "data", "rev", "id_hex")}
                         for k, v in self.design_info.items()},
            swaps=self.swaps,
            last_swap_ms=self.swap_latencies_ms[-1] if self.swap_latencies_ms else math.nan,
            plant=self.plant_name, plants=tuple(self.plants), script=teleop.script_status,
            input_source=teleop.input.source if teleop.input_active else "",
            input_pad=teleop.input_pad)
