"""The simulator session, driven tick by tick at made-up times: determinism, commands,
refusals, bumpless switching and redesigns, the deadman, the step test from rest, the switches;
and the real-time loop on its thread."""

import math
import time

import numpy as np
import pytest

from app.console import commands as cm
from app.console.loop import Session
from app.console.simcore import SessionConfig, SimCore
from controllers.steptest import run_step_test
from controllers.weights import preset_data
from rada_model.names import Output

DT = 0.01


class Ticker:
    """A Session ticked at now = k * DT."""

    def __init__(self, params, config=SessionConfig()):
        self.s = Session(SimCore(params, config))
        self.k = 0

    def run(self, n=1):
        for _ in range(n):
            self.s.tick(self.k * DT)
            self.k += 1
        return self.s.latest

    def until(self, predicate, timeout=20.0):
        """Tick until predicate(snapshot): designs arrive from the designer thread."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            snap = self.run()
            if predicate(snap):
                return snap
            time.sleep(0.001)
        raise AssertionError("condition not reached")

    def submit(self, cmd):
        self.s.submit(cmd)


@pytest.fixture
def ticker(params):
    t = Ticker(params)
    yield t
    t.s.stop()


SCRIPT = [(0, cm.SetReference(1, "x", 0.3)), (50, cm.PushMast(1, "roll", 2.0)),
          (120, cm.SetReference(1, "yaw", 0.4)), (200, cm.SelectController(1, "pid")),
          (260, cm.SetReference(1, "y", -0.2)), (320, cm.Stop(1)),
          (350, cm.SelectController(1, "lqg-split"))]


def scripted(params):
    t = Ticker(params, SessionConfig(noise=True, seed=3))
    states = []
    try:
        for k in range(400):
            for at, cmd in SCRIPT:
                if at == k:
                    t.submit(cmd)
            states.append(np.array(t.run().main.state))
    finally:
        t.s.stop()
    return np.array(states), t.s.latest


def test_the_loop_is_deterministic_under_a_scripted_command_sequence(params):
    a, snap_a = scripted(params)
    b, snap_b = scripted(params)
    assert np.array_equal(a, b)
    assert snap_a.controller == "lqg-split" and snap_a.main.status == "ok"
    assert np.abs(a[:, 8]).max() > 0.2  # it really drove


def test_snapshots_are_immutable(ticker):
    snap = ticker.run()
    with pytest.raises(ValueError):
        snap.main.state[0] = 1.0
    with pytest.raises(AttributeError):
        snap.t = 3.0


def test_teleop_commands_reach_the_plant_and_are_said(ticker):
    ticker.submit(cm.SetReference(1, "x", 0.9))
    snap = ticker.run(150)
    assert snap.targets[0] == pytest.approx(0.5) and snap.driver == 1
    assert snap.refs[Output.XDOT] == pytest.approx(0.5)
    assert snap.main.y[Output.XDOT] > 0.3  # the robot follows


def test_the_deadman_in_simulation_gates_and_says_why(params):
    t = Ticker(params, SessionConfig(deadman_required=True))
    try:
        t.submit(cm.SetReference(1, "y", 0.4))
        snap = t.run(20)
        assert snap.refs[Output.YDOT] == 0.0 and snap.gate == "deadman not held"
        for _ in range(100):
            if t.k % 5 == 0:
                t.submit(cm.Hold(1))
            snap = t.run()
        assert snap.refs[Output.YDOT] == pytest.approx(0.4) and snap.deadman_held
        t.submit(cm.HoldReleased(1))
        snap = t.run(25)
        assert snap.refs[Output.YDOT] == 0.0 and snap.gate == "deadman released"
        assert not snap.deadman_held
    finally:
        t.s.stop()


def test_a_refused_design_leaves_the_controller_untouched(ticker):
    ticker.run(20)
    before = ticker.s.core.loop.controller
    bad = {k: v for k, v in preset_data("lqg").items() if k != "controller"}
    bad["Q_I"] = [800, 800, 0, 60000, 60000]
    ticker.s.request_design("lqg", bad)
    snap = ticker.until(lambda sn: "lqg" in (sn.design_errors or {}))
    assert ticker.s.core.loop.controller is before
    assert "not detectable" in snap.design_errors["lqg"]
    assert "running controller kept" in snap.message
    nan = dict(bad, Q_I=[800, 800, 500, 60000, 60000], Q_u=[1, 1, float("nan"), 1, 1])
    ticker.s.request_design("lqg", nan)
    snap = ticker.until(lambda sn: "not finite" in (sn.design_errors or {}).get("lqg", ""))
    assert ticker.s.core.loop.controller is before


def test_a_weight_change_is_swapped_in_bumplessly(ticker):
    ticker.submit(cm.SetReference(1, "x", 0.3))
    u_before = np.array(ticker.run(100).main.U)
    before = ticker.s.core.loop.controller
    w = {k: v for k, v in preset_data("lqg").items() if k != "controller"}
    w["Q_x"] = [1200.0] + w["Q_x"][1:]
    ticker.s.request_design("lqg", w)
    snap = ticker.until(lambda sn: ticker.s.core.loop.controller is not before)
    assert snap.max_pole < 1.0 and "lqg" not in (snap.design_errors or {})
    assert np.abs(np.array(snap.main.U) - u_before).max() < 0.05 * np.abs(u_before).max() + 200
    assert snap.swaps == 1 and len(ticker.s.core.swap_latencies_ms) == 1


def test_a_redesign_brings_its_weights_and_then_its_margins(ticker):
    """The snapshot says which design is in force (its weights, a revision) at once, and its
    margins and poles once the designer has computed them after the swap; a refused design
    changes neither."""
    first = ticker.run(2).design_info["lqg"]
    assert first["rev"] == 0 and first["data"] is None and first["analysis"]["weakest"]
    w = {k: v for k, v in preset_data("lqg").items() if k != "controller"}
    w["Q_x"] = [1200.0] + w["Q_x"][1:]
    ticker.s.request_design("lqg", w)
    snap = ticker.until(lambda sn: sn.design_info["lqg"]["rev"] == 1)
    assert snap.design_info["lqg"]["data"]["Q_x"][0] == 1200.0
    snap = ticker.until(lambda sn: sn.design_info["lqg"]["analysis"] is not None)
    a = snap.design_info["lqg"]["analysis"]
    assert a != first["analysis"] and len(a["inputs"]) == 5
    assert a["poles"][0]["z"] == pytest.approx(snap.design_info["lqg"]["max_pole"], rel=1e-9)
    bad = dict(w, Q_I=[800, 800, 0, 60000, 60000])
    ticker.s.request_design("lqg", bad)
    snap = ticker.until(lambda sn: "lqg" in (sn.design_errors or {}))
    assert snap.design_info["lqg"]["rev"] == 1 and snap.design_info["lqg"]["analysis"] == a


def test_the_command_lines_deadman_cannot_be_turned_off(params):
    t = Ticker(params, SessionConfig(deadman_required=True))
    try:
        t.submit(cm.RequireDeadman(1, False))
        snap = t.run(2)
        assert snap.deadman_required and "stays required" in snap.message
        t.submit(cm.Reset(1))
        assert t.run(2).deadman_required
    finally:
        t.s.stop()
    free = Ticker(params)
    try:
        free.submit(cm.RequireDeadman(1, True))
        assert free.run(2).deadman_required  # asked for in the page: it may be turned off again
        free.submit(cm.RequireDeadman(1, False))
        assert not free.run(2).deadman_required
    finally:
        free.s.stop()


def test_the_keyboard_drives_the_simulation_and_its_settings_survive_a_reset(ticker):
    from app.console.drive import DriveConfig
    ticker.submit(cm.SetDriveConfig(1, DriveConfig(speed_x=0.3)))
    ticker.submit(cm.Reset(1))
    for k in range(150):
        if k % 5 == 0:
            ticker.submit(cm.DriveInput(1, keys=("KeyW",), seq=k))
        snap = ticker.run()
    assert snap.targets[0] == pytest.approx(0.3) and snap.input_source == "keyboard"
    assert snap.main.y[Output.XDOT] > 0.15
    ticker.submit(cm.DriveInput(1, keys=(), seq=999))
    snap = ticker.run(20)
    assert snap.refs[Output.XDOT] == 0.0 and snap.input_source == ""


@pytest.mark.parametrize("target", ["pid", "lqg-split", "lqg"])
def test_switching_controllers_while_running_is_bumpless(params, target):
    t = Ticker(params, SessionConfig(controller="pid" if target == "lqg" else "lqg"))
    try:
        t.submit(cm.SetReference(1, "x", 0.25))
        snap = t.run(300)
        u_before, th_before = np.array(snap.main.U), snap.main.y[Output.THETA]
        t.submit(cm.SelectController(1, target))
        snap = t.run()
        assert snap.controller == target
        assert np.abs(np.array(snap.main.U) - u_before).max() < (
            0.05 * np.abs(u_before).max() + 300)
        snap = t.run(100)
        assert abs(snap.main.y[Output.THETA] - th_before) < math.radians(1.0)
    finally:
        t.s.stop()


def test_pause_holds_the_simulation_and_reset_restarts_it(ticker):
    ticker.submit(cm.SetReference(1, "x", 0.3))
    ticker.run(50)
    ticker.submit(cm.Pause(1, True))
    t = ticker.run(5).t
    snap = ticker.run(20)
    assert snap.t == t and snap.paused
    ticker.submit(cm.Pause(1, False))
    ticker.submit(cm.Reset(1))
    snap = ticker.run()
    assert snap.t == 0.0 and snap.resets == 1 and np.all(snap.targets == 0)


def test_only_the_driver_changes_the_run_in_simulation(ticker):
    """A second browser (client 2) while client 1 drives: its Pause, Reset, pushes, deadman
    choice, rate, switches, camera loss, plant and controller are refused with a line saying
    who drives; the driver's own go through; once nobody drives, the first to change the run
    drives."""
    ticker.submit(cm.SetReference(1, "x", 0.2))
    ticker.run(100)
    before = ticker.run()
    for cmd in (cm.Pause(2, True), cm.Reset(2), cm.PushMast(2, "pitch"),
                cm.RequireDeadman(2, True), cm.SetRate(2, 2.0), cm.SetOvality(2, True),
                cm.SetNoise(2, True), cm.SelectController(2, "pid"), cm.SetCameraLoss(2, 0.4)):
        ticker.submit(cmd)
        snap = ticker.run()
        assert snap.message == "client 2 is watching: client 1 is driving", (cmd, snap.message)
    snap = ticker.run(20)
    assert not snap.paused and snap.resets == before.resets and snap.rate == 1.0
    assert not snap.ovality and not snap.noise and not snap.deadman_required
    assert snap.camera_loss == before.camera_loss == 0.0
    assert snap.controller == before.controller and snap.targets[0] == pytest.approx(0.2)
    ticker.submit(cm.Pause(1, True))  # the driver's own
    assert ticker.run(2).paused
    ticker.submit(cm.Pause(None, False))  # the console itself
    assert not ticker.run().paused
    ticker.submit(cm.ReleaseDriver(1))
    ticker.run()
    ticker.submit(cm.Pause(2, True))  # nobody drives: client 2 may, and now drives
    snap = ticker.run()
    assert snap.paused and snap.driver == 2


def test_only_the_driver_redesigns_the_running_controller(ticker):
    """A watcher's redesign (a slider, a reset button, a design file, accepted weights: each a
    ``request_design`` with its client) is refused with the line saying who drives and never
    reaches the designer; the driver's is designed and swapped in; with nobody driving, the
    first to redesign drives."""
    ticker.submit(cm.SetReference(1, "x", 0.2))
    ticker.run(5)
    w = {k: v for k, v in preset_data("lqg").items() if k != "controller"}
    w["Q_x"] = [1200.0] + w["Q_x"][1:]
    asked = []
    designer = ticker.s.core.designer
    real = designer.request
    designer.request = lambda *a: (asked.append(a[0]), real(*a))
    ticker.s.request_design("lqg", w, client_id=2)
    snap = ticker.run()
    assert snap.message == "client 2 is watching: client 1 is driving" and asked == []
    assert snap.design_info["lqg"]["rev"] == 0
    ticker.s.request_design("lqg-preview", {"preview": 3}, client_id=2)
    assert ticker.run().message == "client 2 is watching: client 1 is driving" and asked == []
    ticker.s.request_design("lqg", w, client_id=1)
    snap = ticker.until(lambda sn: sn.design_info["lqg"]["rev"] == 1)
    assert asked == ["lqg"] and snap.design_info["lqg"]["data"]["Q_x"][0] == 1200.0
    ticker.submit(cm.ReleaseDriver(1))
    ticker.run()
    ticker.s.request_design("pid", None, client_id=2)
    snap = ticker.until(lambda sn: sn.design_info["pid"]["rev"] == 1)
    assert asked == ["lqg", "pid"] and snap.driver == 2


def test_thesis_step_after_driving_starts_from_rest_and_equals_the_scenario(params, ticker):
    """Driven about (and turned) first, the console's step test still gives rada scenario's
    metrics: it starts from rest, as the thesis's test does."""
    ticker.submit(cm.SetReference(1, "x", 0.3))
    ticker.submit(cm.SetReference(1, "yaw", 0.5))
    ticker.run(300)
    before = ticker.run()
    ticker.submit(cm.ThesisStep(1, "x"))
    start = ticker.run()
    assert "from rest" in start.message
    assert start.resets == before.resets + 1  # time restarts: the plots are cleared
    assert start.health.rtf >= 0.0 and ticker.run(100).health.rtf == pytest.approx(1.0)
    snap = ticker.run(1900)
    assert snap.metrics_axis == "x" and "done" in snap.message
    ours = snap.metrics
    ref = run_step_test("lqg", "x", params).metrics
    for k, v in ref.items():
        assert ours[k] == pytest.approx(v, abs=1e-6), k


def test_disturbance_switches_and_pushes(ticker):
    ticker.submit(cm.SetOvality(1, True))
    ticker.submit(cm.SetNoise(1, True))
    ticker.submit(cm.PushMast(1, "pitch"))
    snap = ticker.run(30)
    assert snap.ovality and snap.noise
    assert abs(snap.main.state[1]) > 1e-3  # the push tilted the mast in pitch
    ticker.submit(cm.PushMast(1, "yaw"))
    assert "push axis must be 'roll' or 'pitch'" in ticker.run().message
    ticker.submit(cm.SetRate(1, 100.0))
    snap = ticker.run()
    assert "real-time rate" in snap.message and snap.rate == 1.0


@pytest.mark.realtime
def test_the_real_time_loop_keeps_time(params):
    s = Session(SimCore(params, SessionConfig(rate=2.0)))
    try:
        s.start()
        time.sleep(1.0)
        t = s.latest.t
    finally:
        s.stop()
    assert 1.7 < t < 2.2


class SlowCore:
    """A core whose periods take the given times on a fake clock (to test the loop's timing)."""

    mode, dt, rate, t = "sim", DT, 1.0, 0.0
    period_s = DT

    def __init__(self, clock, durations):
        self.clock, self.durations, self.k, self.applied = clock, list(durations), 0, []
        self.post = None

    def apply(self, cmd, now):
        self.applied.append((cmd, now))

    def step(self, now):
        self.clock.now += self.durations[self.k % len(self.durations)]
        self.k += 1
        self.t = self.k * DT

    def snapshot(self, health):
        return health

    def say(self, text):
        pass

    def close(self):
        pass


class FakeClock:
    def __init__(self):
        self.now = 10.0

    def __call__(self):
        return self.now

    def wait(self, seconds):
        self.now += seconds  # sleeping advances the clock; nothing wakes us early
        return False


def test_the_fixed_rate_loop_counts_late_periods_and_resynchronises():
    clock = FakeClock()
    # 9 periods of 3 ms, then one of 14 ms: that one ends 4 ms late and the next starts at once
    core = SlowCore(clock, [0.003] * 9 + [0.014])
    s = Session(core, clock=clock, wait=clock.wait)
    s.run(until=lambda: core.k >= 100)
    assert s.missed == 10 and s.k_total == 100
    assert clock.now == pytest.approx(10.0 + 100 * DT, abs=0.02)  # it caught up: real time kept
    # a period far behind (a debugger, a suspend) resynchronises instead of racing to catch up
    clock2 = FakeClock()
    core2 = SlowCore(clock2, [0.003] * 49 + [1.0] + [0.003] * 100)
    s2 = Session(core2, clock=clock2, wait=clock2.wait)
    s2.run(until=lambda: core2.k >= 100)
    assert s2.missed == 1  # one late period, no burst of back-to-back periods after it
