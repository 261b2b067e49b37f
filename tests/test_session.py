"""The session loop, driven tick by tick: determinism, commands, refusals, bumpless switching,
references (clamping, rate limits, driver role, deadman), step tests."""

import math
import time

import numpy as np
import pytest

from app import session as ss
from controllers.weights import preset_data
from rada_model.names import Output


@pytest.fixture
def session(params):
    s = ss.Session(params, ss.SessionConfig())
    yield s
    s.stop()


def run(s, n):
    for _ in range(n):
        s.tick()


def wait_for(s, predicate, timeout=10.0):
    """Tick until predicate(snapshot) (designs arrive from the designer thread)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        s.tick()
        if predicate(s.latest):
            return s.latest
        time.sleep(0.001)
    raise AssertionError("condition not reached")


SCRIPT = [(0, ss.SetReference(1, "x", 0.3)), (50, ss.PushMast(1, "roll", 2.0)),
          (120, ss.SetReference(1, "yaw", 0.4)), (200, ss.SelectController(1, "pid")),
          (260, ss.SetReference(1, "y", -0.2)), (320, ss.Stop(1)),
          (350, ss.SelectController(1, "lqg-split"))]


def scripted(params):
    s = ss.Session(params, ss.SessionConfig(noise=True, seed=3))
    states = []
    try:
        for k in range(400):
            for at, cmd in SCRIPT:
                if at == k:
                    s.submit(cmd)
            s.tick()
            states.append(np.array(s.latest.main.state))
    finally:
        s.stop()
    return np.array(states), s.latest


def test_the_loop_is_deterministic_under_a_scripted_command_sequence(params):
    a, snap_a = scripted(params)
    b, snap_b = scripted(params)
    assert np.array_equal(a, b)
    assert snap_a.controller == "lqg-split" and snap_a.main.status == "ok"
    assert np.abs(a[:, 8]).max() > 0.2  # it really drove


def test_snapshots_are_immutable(session):
    session.tick()
    snap = session.latest
    with pytest.raises(ValueError):
        snap.main.state[0] = 1.0
    with pytest.raises(AttributeError):
        snap.t = 3.0


def test_references_follow_rate_limited_and_are_clamped_and_said_so(session):
    session.submit(ss.SetReference(1, "x", 0.9))
    session.tick()
    assert session.latest.targets[0] == pytest.approx(ss.V_MAX)
    assert "clamped to 0.5" in session.latest.message
    refs = []
    for _ in range(80):
        session.tick()
        refs.append(session.latest.refs[Output.XDOT])
    steps = np.diff(refs)
    assert steps.max() <= ss.ACCEL_LIMIT * 0.01 + 1e-12  # rate-limited
    assert refs[-1] == pytest.approx(0.5)
    session.submit(ss.SetReference(1, "x", float("nan")))
    session.tick()
    assert session.latest.targets[0] == 0.0 and "not a number" in session.latest.message


def test_one_client_drives_the_others_watch(session):
    session.submit(ss.SetReference(7, "x", 0.2))
    session.tick()
    assert session.latest.driver == 7
    session.submit(ss.SetReference(8, "x", -0.4))
    session.tick()
    assert session.latest.targets[0] == pytest.approx(0.2)
    assert "client 8 is watching" in session.latest.message
    session.submit(ss.ReleaseDriver(7))
    session.submit(ss.SetReference(8, "x", -0.1))
    session.tick()
    assert session.latest.driver == 8 and session.latest.targets[0] == pytest.approx(-0.1)


def test_a_browser_that_disappears_stops_the_robot_it_was_driving(session):
    session.submit(ss.SetReference(3, "x", 0.4))
    session.submit(ss.SetReference(3, "yaw", 0.3))
    run(session, 150)
    assert session.latest.refs[Output.XDOT] == pytest.approx(0.4)
    yaw_before = session.latest.refs[Output.PSI]
    session.submit(ss.ClientGone(3))
    t0 = session.latest.t
    while session.latest.refs[Output.XDOT] != 0.0:
        session.tick()
    assert session.latest.t - t0 <= 0.3
    assert session.latest.driver is None and "disconnected" in session.latest.message
    assert session.latest.refs[Output.PSI] == pytest.approx(yaw_before)  # heading held, no turn
    session.submit(ss.ClientGone(99))  # someone else leaving changes nothing
    session.tick()


def test_deadman_brings_the_references_to_zero_within_0_3_s(params):
    s = ss.Session(params, ss.SessionConfig(deadman_required=True))
    try:
        s.submit(ss.SetReference(1, "y", 0.5))
        s.tick()
        for _ in range(100):  # held at 20 Hz: every 5th period a heartbeat
            if s.sim.k % 5 == 0:
                s.submit(ss.Hold(1))
            s.tick()
        assert s.latest.refs[Output.YDOT] == pytest.approx(0.5)
        t_release = s.latest.t
        while s.latest.refs[Output.YDOT] != 0.0:
            s.tick()
            assert s.latest.t - t_release < 1.0
        assert s.latest.t - t_release <= 0.3
        assert s.latest.targets[1] == 0.5  # the slider keeps the driver's target
        # without a hold nothing moves at all; holding again resumes
        run(s, 50)
        assert s.latest.refs[Output.YDOT] == 0.0
        for _ in range(20):
            if s.sim.k % 5 == 0:
                s.submit(ss.Hold(1))
            s.tick()
        assert s.latest.refs[Output.YDOT] > 0.1
    finally:
        s.stop()


def test_a_refused_design_leaves_the_controller_untouched(session):
    run(session, 20)
    before = session.controller
    bad = {k: v for k, v in preset_data("lqg").items() if k != "controller"}
    bad["Q_I"] = [800, 800, 0, 60000, 60000]
    session.request_design("lqg", bad)
    snap = wait_for(session, lambda sn: "lqg" in (sn.design_errors or {}))
    assert session.controller is before
    assert "not detectable" in snap.design_errors["lqg"]
    assert "running controller kept" in snap.message
    nan = dict(bad, Q_I=[800, 800, 500, 60000, 60000], Q_u=[1, 1, float("nan"), 1, 1])
    session.request_design("lqg", nan)
    snap = wait_for(session, lambda sn: "not finite" in (sn.design_errors or {}).get("lqg", ""))
    assert session.controller is before


def test_a_weight_change_is_swapped_in_bumplessly(session):
    session.submit(ss.SetReference(1, "x", 0.3))
    run(session, 100)
    w = {k: v for k, v in preset_data("lqg").items() if k != "controller"}
    w["Q_x"] = [1200.0] + w["Q_x"][1:]
    before, u_before = session.controller, np.array(session.latest.main.U)
    session.request_design("lqg", w)
    snap = wait_for(session, lambda sn: session.controller is not before)
    assert snap.max_pole < 1.0 and "lqg" not in (snap.design_errors or {})
    assert np.abs(np.array(snap.main.U) - u_before).max() < 0.05 * np.abs(u_before).max() + 200
    assert len(session.swap_latencies_ms) == 1


@pytest.mark.parametrize("target", ["pid", "lqg-split", "lqg"])
def test_switching_controllers_while_running_is_bumpless(params, target):
    s = ss.Session(params, ss.SessionConfig(controller="pid" if target == "lqg" else "lqg"))
    try:
        s.submit(ss.SetReference(1, "x", 0.25))
        run(s, 300)
        u_before = np.array(s.latest.main.U)
        th_before = s.latest.main.y[Output.THETA]
        s.submit(ss.SelectController(1, target))
        s.tick()
        u_after = np.array(s.latest.main.U)
        assert s.latest.controller == target
        assert np.abs(u_after - u_before).max() < 0.05 * np.abs(u_before).max() + 300
        run(s, 100)
        assert abs(s.latest.main.y[Output.THETA] - th_before) < math.radians(1.0)
    finally:
        s.stop()


def test_pause_holds_the_simulation_and_reset_restarts_it(session):
    session.submit(ss.SetReference(1, "x", 0.3))
    run(session, 50)
    session.submit(ss.Pause(1, True))
    run(session, 5)
    t = session.latest.t
    run(session, 20)
    assert session.latest.t == t and session.latest.paused
    session.submit(ss.Pause(1, False))
    session.submit(ss.Reset(1))
    session.tick()
    assert session.latest.t == pytest.approx(0.01) and session.latest.resets == 1  # one period
    assert np.all(session.latest.targets == 0)


def test_thesis_step_button_runs_the_test_and_reports_metrics(session):
    session.submit(ss.ThesisStep(1, "y"))
    run(session, 2005)
    m = session.latest.metrics
    assert session.latest.metrics_axis == "y"
    assert m is not None and 0.2 < m["rise_s"] < 2.0 and m["peak_accel_deg"] > 0.2


def test_disturbance_switches_and_pushes(session):
    session.submit(ss.SetOvality(1, True))
    session.submit(ss.SetNoise(1, True))
    session.submit(ss.PushMast(1, "pitch"))
    run(session, 30)
    snap = session.latest
    assert snap.ovality and snap.noise
    assert abs(snap.main.state[1]) > 1e-3  # the push tilted the mast in pitch
    session.submit(ss.SetRate(1, 100.0))
    session.tick()
    assert "real-time rate" in session.latest.message and session.latest.rate == 1.0


def test_the_real_time_loop_keeps_time(params):
    s = ss.Session(params, ss.SessionConfig(rate=2.0))
    try:
        s.start()
        time.sleep(1.0)
        t = s.latest.t
    finally:
        s.stop()
    assert 1.7 < t < 2.2
