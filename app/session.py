"""The session: the loop that owns the running system.

    GUI / keyboard / network  --commands-->  queue  -->  session loop (only writer)
                                                          |  source -> controller -> plant
                                                          v
                                         immutable Snapshot  -->  dashboard (latest only)
                                                             -->  recorder (every one)

* Callbacks never touch the simulator or the controller: they call ``Session.submit`` (or the
  helpers below), which puts a command on a queue. The loop applies commands between controller
  periods, so two browsers moving the same slider are serialised, never torn.
* Controller redesigns run on a designer thread (debounced, latest request wins) and come back
  as a swap command; the swap is bumpless (``bumpless_state``). A design that fails leaves the
  running controller as it is and its reason is published in the snapshot.
* The loop keeps real time at a fixed rate (``rate`` x real time): it advances a target time,
  sleeps the remainder, and counts the periods it finished after their deadline.
* Teleop references are clamped (and said so), rate-limited, gated by the driver role (one client
  drives, the others watch) and, where required, by a hold-to-drive deadman: the targets (the
  sliders) are kept, but without a fresh hold the velocity references in force ramp to zero
  within 0.3 s and the heading is held; holding again resumes toward the targets. A driving
  browser that disconnects, or Stop, sets the velocity targets themselves to zero.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace

import numpy as np

from app.snapshot import Health, Sample, Snapshot, frozen
from controllers import lqg
from controllers.metrics import step_metrics
from controllers.mixing import Mixer
from controllers.pid import PIDGains, PIDSet
from controllers.steptest import T_END, T_STEP, T_STOP, V_STEP, build_controller
from rada_model.linearize import linearize
from rada_model.names import LinState, Output
from rada_model.parameters import Params
from rada_model.simulator import CAMERA_NOISE_TYPICAL, CameraConfig, SimConfig, Simulator

CONTROLLER_LABELS = {"LQG": "lqg", "PID": "pid", "LQG (subsystems)": "lqg-split"}
CONSOLE_CONTROLLERS = tuple(CONTROLLER_LABELS.values())
V_MAX = 0.5  # m/s, teleop velocity reference limit
YAW_MAX = math.pi  # rad
ACCEL_LIMIT = 1.0  # m/s^2, teleop reference rate limit
STOP_DECEL = 2.5  # m/s^2: 0.5 m/s to 0 in 0.2 s (deadman: within 0.3 s)
YAW_RATE_LIMIT = math.radians(90.0)  # rad/s
DEADMAN_TIMEOUT = 0.1  # s without a hold heartbeat before the references go to zero
PUSH_TORQUE = 3.0  # N m, for 0.1 s
PUSH_DURATION = 0.1
OVALITY_FORCE = 0.3  # N, the "wheel ovality on" amplitude (chapter 8's order of magnitude)


# ---------------------------------------------------------------------------- commands
@dataclass(frozen=True)
class Command:
    client_id: int | None = None


@dataclass(frozen=True)
class SetReference(Command):
    """Teleop target for 'x', 'y' (m/s, earth frame) or 'yaw' (rad)."""
    axis: str = "x"
    value: float = 0.0


@dataclass(frozen=True)
class NudgeReference(Command):
    axis: str = "x"
    delta: float = 0.0


@dataclass(frozen=True)
class Stop(Command):
    pass


@dataclass(frozen=True)
class Hold(Command):
    """A deadman heartbeat from a held button."""


@dataclass(frozen=True)
class ReleaseDriver(Command):
    pass


@dataclass(frozen=True)
class ClientGone(Command):
    pass


@dataclass(frozen=True)
class ClientsChanged(Command):
    """The number of connected browsers (for the status line)."""
    count: int = 0


@dataclass(frozen=True)
class ThesisStep(Command):
    axis: str = "x"


@dataclass(frozen=True)
class SelectController(Command):
    name: str = "lqg"


@dataclass(frozen=True)
class SwapDesign(Command):
    """A finished redesign (from the designer thread)."""
    name: str = "lqg"
    runtime: object = None
    info: dict = field(default_factory=dict)
    requested_at: float = 0.0


@dataclass(frozen=True)
class DesignFailed(Command):
    name: str = "lqg"
    reason: str = ""


@dataclass(frozen=True)
class Pause(Command):
    paused: bool = True


@dataclass(frozen=True)
class Reset(Command):
    pass


@dataclass(frozen=True)
class SetRate(Command):
    rate: float = 1.0


@dataclass(frozen=True)
class PushMast(Command):
    axis: str = "pitch"
    torque: float = PUSH_TORQUE


@dataclass(frozen=True)
class SetOvality(Command):
    on: bool = False


@dataclass(frozen=True)
class SetNoise(Command):
    on: bool = False


@dataclass(frozen=True)
class RequireDeadman(Command):
    on: bool = True


# ---------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class SessionConfig:
    controller: str = "lqg"
    rate: float = 1.0
    deadman_required: bool = False
    seed: int = 0
    noise: bool = False
    history_s: float = 30.0
    """How much of the past the session keeps for plots and step-test metrics."""

    def validate(self) -> "SessionConfig":
        if self.controller not in CONSOLE_CONTROLLERS:
            raise ValueError(f"unknown controller {self.controller!r}; choose one of "
                             f"{', '.join(CONSOLE_CONTROLLERS)}")
        check_rate(self.rate)
        return self


def check_rate(rate: float) -> float:
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and 0.05 <= rate <= 20.0):
        raise ValueError(f"real-time rate must be between 0.05 and 20, got {rate!r}")
    return float(rate)


# ---------------------------------------------------------------------------- references
@dataclass
class References:
    """Teleop targets and the rate-limited references in force (earth frame)."""

    target: np.ndarray = field(default_factory=lambda: np.zeros(3))  # vx, vy, yaw
    value: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def step(self, dt: float, gated: bool = False) -> None:
        """Move the references toward the targets at the rate limits. ``gated`` (deadman not
        held): toward zero velocity at the stopping deceleration, heading held."""
        target = self.target.copy()
        if gated:
            target[:2] = 0.0
            target[2] = self.value[2]
        stopping = gated or not np.any(target[:2])
        lim = np.array([STOP_DECEL if stopping else ACCEL_LIMIT] * 2 + [YAW_RATE_LIMIT]) * dt
        self.value += np.clip(target - self.value, -lim, lim)

    def as_y_ref(self) -> np.ndarray:
        r = np.zeros(5)
        r[Output.XDOT], r[Output.YDOT], r[Output.PSI] = self.value
        return r


AXIS_INDEX = {"x": 0, "y": 1, "yaw": 2}
AXIS_LIMIT = {"x": V_MAX, "y": V_MAX, "yaw": YAW_MAX}
AXIS_UNIT = {"x": "m/s", "y": "m/s", "yaw": "rad"}


def clamp_reference(axis: str, value: float) -> tuple[float, str]:
    """The reference clamped to its limit, and a message if it had to be."""
    if axis not in AXIS_INDEX:
        raise ValueError(f"unknown reference axis {axis!r}")
    v = float(value)
    if not math.isfinite(v):
        return 0.0, f"{axis} reference {value!r} is not a number: set to 0"
    lim = AXIS_LIMIT[axis]
    if abs(v) > lim:
        c = math.copysign(lim, v)
        return c, f"{axis} reference {v:.3g} {AXIS_UNIT[axis]} clamped to {c:.3g}"
    return v, ""


# ---------------------------------------------------------------------------- designer
class Designer:
    """Runs controller designs off the loop: latest request wins, results become commands."""

    def __init__(self, params: Params, submit):
        self.params = params
        self.model = linearize(params)
        self.plant = lqg.prepare(self.model)  # shared by every redesign on this model
        self._submit = submit
        self._pending: dict[str, tuple[object, float]] = {}
        self._cv = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="rada-designer", daemon=True)
        self._thread.start()

    def request(self, name: str, data, requested_at: float | None = None) -> None:
        """Design ``name`` ('lqg' with a weights mapping, 'pid' with a gains mapping);
        ``requested_at`` (``time.perf_counter()``, default now) starts the swap latency."""
        with self._cv:
            self._pending[name] = (data, time.perf_counter() if requested_at is None
                                   else requested_at)
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._pending and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                name, (data, t_req) = self._pending.popitem()
            try:
                rt, info = design_runtime(self.params, self.model, name, data, self.plant)
                self._submit(SwapDesign(name=name, runtime=rt, info=info, requested_at=t_req))
            except ValueError as e:
                self._submit(DesignFailed(name=name, reason=str(e)))
            except Exception as e:  # a design must never take the console down
                self._submit(DesignFailed(name=name, reason=f"design error: {e}"))

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=2.0)


def design_runtime(params: Params, model, name: str, data=None, plant=None):
    """(runtime controller, info) for a console controller, with optional weights/gains.

    ``model`` is the full linearisation of ``params`` (weights change at slider speed, the model
    does not; ``plant`` is ``lqg.prepare(model)``, what every design on it shares). ``info``
    has the largest |z| of the linear closed loop on the full plant and the design time; a PID
    set that does not stabilise it is refused like a failed LQG design.
    """
    t0 = time.perf_counter()
    if name == "pid":
        rt = PIDSet.for_params(params, PIDGains.from_mapping(data) if data is not None else None)
    elif name == "lqg":
        rt = lqg.runtime(lqg.design_lqg(model, lqg.weights_for(model, data, "lqg"), name="lqg",
                                        plant=plant))
    elif name == "lqg-split":
        rt = build_controller("lqg-split", params)
    else:
        raise ValueError(f"unknown controller {name!r}")
    A, B, C, D = rt.state_space()
    max_pole = float(np.max(np.abs(lqg.plant_loop_poles(model, A, B, C, D, rt.Ts, plant))))
    if not max_pole < 1.0:
        raise ValueError(f"this {name} controller does not stabilise the linear model "
                         f"(largest |z| = {max_pole:.4f})")
    return rt, {"max_pole": max_pole, "design_ms": (time.perf_counter() - t0) * 1e3}


def _raise_thread_priority(nice: int = -10) -> bool:
    """Ask the OS to prefer the control loop's thread (Linux: nice is per thread). Allowed for
    root or with CAP_SYS_NICE; otherwise the loop runs at normal priority (and says nothing)."""
    import os
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
        return True
    except (OSError, AttributeError):
        return False


# ---------------------------------------------------------------------------- session
class Session:
    """The running simulation, its controller and its references (sim mode)."""

    def __init__(self, params: Params, config: SessionConfig = SessionConfig(),
                 sim_config: SimConfig = SimConfig(), clock=time.perf_counter):
        self._init_loop(params, config, sim_config, clock)
        for name in CONSOLE_CONTROLLERS:
            rt, info = design_runtime(self.params, self.designer.model, name,
                                      plant=self.designer.plant)
            self.bank[name], self.design_info[name] = rt, info
        self._reset_state()

    def _init_loop(self, params: Params, config: SessionConfig, sim_config: SimConfig,
                   clock) -> None:
        """What every session has: the queue, the loop thread, the designer, counters."""
        self.params = params.validate()
        self.config = config.validate()
        self.sim_config = sim_config.validate()
        self.dt = self.sim_config.dt
        self._clock = clock
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._sinks: list = []
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._wake = threading.Event()
        self.rate = check_rate(config.rate)
        self.designer = Designer(self.params, self.submit)
        self.bank: dict[str, object] = {}
        self.design_info: dict[str, dict] = {}
        self.swap_latencies_ms: deque = deque(maxlen=1000)
        self.swaps = 0
        self.missed = 0
        self.k_total = 0
        self.clients = 0
        self._latest: Snapshot | None = None

    # ---------------------------------------------------------------- public, thread-safe
    def submit(self, command: Command) -> None:
        """Queue a command for the loop (the only way anything changes the running state).

        A sleeping loop wakes up and applies it at once: the loop sleeps between steps, so a
        redesigned controller is swapped in as soon as it is ready, still between two steps.
        """
        self._queue.put(command)
        self._wake.set()

    @property
    def latest(self) -> Snapshot | None:
        """The most recent snapshot (immutable)."""
        return self._latest

    def add_sink(self, fn) -> None:
        """``fn(snapshot)`` is called in the loop thread for every snapshot (keep it fast)."""
        self._sinks.append(fn)

    def request_design(self, name: str, data) -> None:
        """Ask for a redesign; the result arrives as a swap (or a refusal) between steps."""
        self.designer.request(name, data)

    def start(self) -> None:
        if self._thread is not None:
            return
        self._running.set()
        self._thread = threading.Thread(target=self._loop, name="rada-session", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.designer.close()

    # ---------------------------------------------------------------- state (loop thread only)
    def _reset_state(self) -> None:
        cam = CameraConfig(noise_std=CAMERA_NOISE_TYPICAL if self.config.noise else (0.0,) * 5)
        self.noise_on = self.config.noise
        self.ovality_on = False
        self.sim = Simulator(self.params, self.sim_config, cam, self.config.seed)
        self._use(self.config.controller)
        self._reset_teleop(self.config.deadman_required)
        self.message = ""
        self.prev_y = self.sim.y
        self._publish()

    def _use(self, name: str) -> None:
        """Run controller ``name`` from its initial state (a reset, not a bumpless switch)."""
        self.controller_name = name
        self.controller = self.bank[name]
        self.z = self.controller.initial_state()
        self.mixer = Mixer.for_params(self.params, self.controller.mixing)
        self.U = np.zeros(5)
        self.motors = self.mixer(self.U, self.sim.y, np.zeros(5))

    def _reset_teleop(self, deadman_required: bool) -> None:
        """References, driver, deadman, step-test script and history: what both modes reset."""
        self.refs = References()
        self.driver: int | None = None
        self.deadman_required = deadman_required
        self.last_hold = -math.inf
        self.script: tuple[str, float] | None = None
        self.metrics: dict | None = None
        self.metrics_axis: str | None = None
        self.paused = False
        self.history: deque = deque(maxlen=int(self.config.history_s / self.dt))
        self.resets = getattr(self, "resets", -1) + 1

    def _say(self, text: str) -> None:
        self.message = text

    def _may_drive(self, cmd: Command) -> bool:
        """Claim the driver role if free; refuse clients that are not the driver."""
        if cmd.client_id is None:
            return True
        if self.driver is None:
            self.driver = cmd.client_id
            return True
        if self.driver == cmd.client_id:
            return True
        self._say(f"client {cmd.client_id} is watching: client {self.driver} is driving")
        return False

    def _stop_refs(self, why: str) -> None:
        self.refs.target[:2] = 0.0
        self.refs.target[2] = self.refs.value[2]  # stop turning: hold the current heading
        self.script = None
        self._say(why)

    def _apply(self, cmd: Command) -> None:
        if isinstance(cmd, SetReference | NudgeReference):
            if not self._may_drive(cmd):
                return
            i = AXIS_INDEX.get(cmd.axis)
            if i is None:
                self._say(f"unknown reference axis {cmd.axis!r}")
                return
            raw = cmd.value if isinstance(cmd, SetReference) else self.refs.target[i] + cmd.delta
            value, note = clamp_reference(cmd.axis, raw)
            self.refs.target[i] = value
            self.script = None
            self._say(note)
        elif isinstance(cmd, Stop):
            self._stop_refs("stop: velocity references to zero")
        elif isinstance(cmd, Hold):
            if self._may_drive(cmd):
                self.last_hold = self._sim_t()
        elif isinstance(cmd, ReleaseDriver):
            if cmd.client_id == self.driver:
                self.driver = None
                self._stop_refs("driver released control: references to zero")
        elif isinstance(cmd, ClientsChanged):
            self.clients = int(cmd.count)
        elif isinstance(cmd, ClientGone):
            if cmd.client_id == self.driver:
                self.driver = None
                self._stop_refs(f"driving client {cmd.client_id} disconnected: stopped")
        elif isinstance(cmd, ThesisStep):
            if cmd.axis not in ("x", "y"):
                self._say(f"unknown step-test axis {cmd.axis!r}")
            elif self._may_drive(cmd):
                self.refs.target[:] = self.refs.value[:] = 0.0
                self.script = (cmd.axis, self._sim_t())
                self.metrics = None
                self._say(f"thesis step test on {cmd.axis}: 0 -> 0.35 -> 0 m/s, 20 s")
        elif isinstance(cmd, SelectController):
            self._switch(cmd.name, self.bank.get(cmd.name))
        elif isinstance(cmd, SwapDesign):
            self.bank[cmd.name] = cmd.runtime
            self.design_info[cmd.name] = dict(cmd.info)  # a success clears an earlier refusal
            if cmd.name == self.controller_name:
                self._switch(cmd.name, cmd.runtime, announce=False)
            self.swap_latencies_ms.append((time.perf_counter() - cmd.requested_at) * 1e3)
            self.swaps += 1
            self._say(f"{cmd.name} redesigned: largest |z| = {cmd.info['max_pole']:.5f}")
        elif isinstance(cmd, DesignFailed):
            self.design_info.setdefault(cmd.name, {})
            self.design_info[cmd.name] = {**self.design_info[cmd.name], "error": cmd.reason}
            self._say(f"{cmd.name} design refused, running controller kept: {cmd.reason}")
        elif isinstance(cmd, Pause):
            self.paused = cmd.paused
        elif isinstance(cmd, Reset):  # the switches and the controller in use stay as they are
            noise, ovality, deadman, name = (self.noise_on, self.ovality_on,
                                             self.deadman_required, self.controller_name)
            self._reset_state()
            self.set_noise(noise)
            self.set_ovality(ovality)
            self.deadman_required = deadman
            self._use(name)
            self._say("reset")
        elif isinstance(cmd, SetRate):
            try:
                self.rate = check_rate(cmd.rate)
            except ValueError as e:
                self._say(str(e))
        elif isinstance(cmd, PushMast):
            try:
                self.sim.push("pitch" if cmd.axis == "pitch" else "roll", cmd.torque,
                              PUSH_DURATION)
                self._say(f"push in {cmd.axis}: {cmd.torque:g} N m for {PUSH_DURATION:g} s")
            except ValueError as e:
                self._say(str(e))
        elif isinstance(cmd, SetOvality):
            self.set_ovality(cmd.on)
        elif isinstance(cmd, SetNoise):
            self.set_noise(cmd.on)
        elif isinstance(cmd, RequireDeadman):
            self.deadman_required = bool(cmd.on)

    def _sim_t(self) -> float:
        """The session's time base: simulated time (hardware mode: the console's clock)."""
        return self.sim.t

    def set_noise(self, on: bool) -> None:
        self.noise_on = bool(on)
        self.sim.set_camera(replace(self.sim.camera, noise_std=CAMERA_NOISE_TYPICAL if on
                                    else (0.0,) * 5))

    def set_ovality(self, on: bool) -> None:
        self.ovality_on = bool(on)
        self.sim.set_params(self.params.replace(wheel_ovality=OVALITY_FORCE if on else 0.0))

    def state_estimate(self) -> np.ndarray:
        """Eq. 6.1's state for a bumpless start: the running LQG's estimate if it has one, else
        measurements with rates from the last two samples."""
        ctrl = self.controller
        x_hat = np.zeros(8)
        y, y0 = self.sim.y, self.prev_y
        x_hat[[LinState.PHI, LinState.THETA, LinState.PSI, LinState.XDOT, LinState.YDOT]] = y
        x_hat[[LinState.PHIDOT, LinState.THETADOT, LinState.PSIDOT]] = (y[:3] - y0[:3]) / self.dt
        for zi, xi in getattr(ctrl, "estimate_index", ()):
            x_hat[xi] = self.z[zi]
        return x_hat

    def _switch(self, name: str, rt, announce: bool = True) -> None:
        if rt is None:
            self._say(f"unknown controller {name!r}")
            return
        refs = self.refs.as_y_ref()
        self.z = rt.bumpless_state(self.state_estimate(), self.U, refs, self.sim.y)
        self.controller, self.controller_name = rt, name
        self.mixer = Mixer.for_params(self.params, rt.mixing)
        if announce:
            self._say(f"controller: {name} (bumpless)")

    # ---------------------------------------------------------------- one period
    def _script_refs(self) -> None:
        if self.script is None:
            return
        axis, t0 = self.script
        tau = self.sim.t - t0
        i = AXIS_INDEX[axis]
        v = V_STEP if T_STEP - 1e-9 <= tau < T_STOP - 1e-9 else 0.0
        self.refs.target[i] = self.refs.value[i] = v
        if tau >= T_END - 1e-9:
            self._finish_script(axis, t0)

    def _finish_script(self, axis: str, t0: float) -> None:
        rows = [h for h in self.history if h[0] >= t0 - 1e-9]
        t = np.array([r[0] for r in rows]) - t0
        y = np.array([r[1] for r in rows])
        vel, ang = (Output.XDOT, Output.THETA) if axis == "x" else (Output.YDOT, Output.PHI)
        self.metrics = step_metrics(t, y[:, vel], y[:, ang], T_STEP, T_STOP, V_STEP)
        self.metrics_axis = axis
        self.script = None
        self._say(f"step test on {axis} done")

    def step_once(self) -> None:
        """One controller period: commands already applied; references, controller, plant."""
        sim = self.sim
        self._script_refs()
        gated = (self.deadman_required and self.script is None
                 and sim.t - self.last_hold > DEADMAN_TIMEOUT)
        if gated and np.any(self.refs.value[:2] != 0.0) and not self.message.startswith("dead"):
            self._say("deadman released: velocity references to zero")
        self.refs.step(self.dt, gated)
        y_ref = self.refs.as_y_ref()
        y = sim.y
        self.z, U = self.controller.step(self.z, y_ref, y)
        self.U = U
        self.motors = self.mixer(U, y, y_ref)
        self.prev_y = y
        rep = sim.step(self.motors)
        if rep.status != "ok" and not self.message.startswith("the mast"):
            self._say(f"the mast {rep.status} at t = {sim.t:.2f} s: press Reset")
        self.history.append((sim.t, rep.y, y_ref))

    def _publish(self, health: Health | None = None) -> None:
        sim = self.sim
        info = self.design_info.get(self.controller_name, {})
        main = Sample(t=sim.t, y=frozen(sim.y), positions=frozen(sim.positions),
                      U=frozen(self.U), motors=frozen(self.motors), state=frozen(sim.state),
                      batteries=frozen([self.params.V_quad, self.params.V_bat]),
                      status=sim.status)
        self._latest = Snapshot(
            k=sim.k, t=sim.t, mode="sim", controller=self.controller_name,
            refs=frozen(self.refs.as_y_ref()), main=main, paused=self.paused,
            health=health or Health(missed=self.missed), message=self.message,
            design_time_ms=float(info.get("design_ms", math.nan)),
            max_pole=float(info.get("max_pole", math.nan)),
            targets=frozen(self.refs.target), driver=self.driver,
            deadman_required=self.deadman_required, metrics=self.metrics,
            metrics_axis=self.metrics_axis, resets=self.resets, rate=self.rate,
            noise=self.noise_on, ovality=self.ovality_on,
            design_errors={k: v["error"] for k, v in self.design_info.items() if "error" in v},
            design_info={k: {"max_pole": v.get("max_pole"), "design_ms": v.get("design_ms")}
                         for k, v in self.design_info.items()},
            swaps=self.swaps,
            last_swap_ms=self.swap_latencies_ms[-1] if self.swap_latencies_ms else math.nan)
        for sink in self._sinks:
            try:
                sink(self._latest)
            except Exception as e:  # a sink (recorder) must not stop the loop
                self.message = f"recorder: {e}"

    def drain(self) -> None:
        """Apply every queued command (loop thread; tests call it directly)."""
        while True:
            try:
                cmd = self._queue.get_nowait()
            except queue.Empty:
                return
            self._apply(cmd)

    def tick(self, health: Health | None = None) -> None:
        """Commands, then one period (unless paused), then a snapshot. Deterministic."""
        self.drain()
        if not self.paused:
            self.step_once()
            self.k_total += 1
        self._publish(health)

    def _loop(self) -> None:
        _raise_thread_priority()
        clock = self._clock
        next_t = clock()
        window = deque(maxlen=200)
        while self._running.is_set():
            period = self.dt / self.rate
            now = clock()
            window.append((now, self._sim_t()))
            rtf = 0.0
            if len(window) > 1 and window[-1][0] > window[0][0]:
                rtf = (window[-1][1] - window[0][1]) / (window[-1][0] - window[0][0])
            health = Health(rtf=rtf, missed=self.missed, clients=self.clients)
            self.tick(health)
            next_t += period
            now = clock()
            if now > next_t:
                self.missed += 1
                if now - next_t > 0.25:  # far behind (debugger, suspend): resynchronise
                    next_t = now
                continue
            while now < next_t and self._running.is_set():  # sleep between steps...
                if self._wake.wait(next_t - now):
                    self._wake.clear()
                    self.drain()  # ...applying commands as they come
                now = clock()
