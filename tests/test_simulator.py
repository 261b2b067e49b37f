"""The simulator: the compiled loop equals stepping from Python, batches equal single runs, the
fixed step is accurate, the camera model, disturbances, falls and bad input."""

import math

import numpy as np
import pytest

from controllers import lqg
from controllers.mixing import Mixer
from controllers.steptest import thesis_references
from rada_model import dynamics as dyn
from rada_model import simulator as sim
from rada_model.names import S, Yo


@pytest.fixture(scope="module")
def lqg_runtime(params):
    return lqg.runtime(lqg.design(params, "lqg"))


def python_loop(params, rt, refs, camera, seed, config=sim.SimConfig()):
    s = sim.Simulator(params, config, camera, seed)
    mixer = Mixer.for_params(params, rt.mixing)
    z = rt.initial_state()
    ys, states = [], []
    for k in range(refs.shape[0]):
        y = s.y
        z, U = rt.step(z, refs[k], y)
        ys.append(y)
        states.append(s.state.copy())
        s.step(mixer(U, y, refs[k]))
    return np.array(ys), np.array(states)


NOISY = sim.CameraConfig(noise_std=sim.CAMERA_NOISE_TYPICAL, delay=1)


def test_compiled_loop_equals_python_stepping(params, lqg_runtime):
    refs = thesis_references("y")[:600]
    r = sim.rollout(params, lqg_runtime.as_linear_controller(), refs, camera=NOISY, seed=4)
    ys, states = python_loop(params, lqg_runtime, refs, NOISY, 4)
    assert r.status == "ok"
    assert np.allclose(r.y, ys, rtol=0, atol=1e-11)
    assert np.allclose(r.states, states, rtol=0, atol=1e-11)


def test_runs_are_seeded_and_deterministic(params, lqg_runtime):
    refs = thesis_references("x")[:300]
    c = lqg_runtime.as_linear_controller()
    a = sim.rollout(params, c, refs, camera=NOISY, seed=7)
    b = sim.rollout(params, c, refs, camera=NOISY, seed=7)
    d = sim.rollout(params, c, refs, camera=NOISY, seed=8)
    assert np.array_equal(a.states, b.states)
    assert not np.array_equal(a.y, d.y)


def test_batch_equals_single_rollouts(params, lqg_runtime):
    refs = thesis_references("x")[:400]
    c = lqg_runtime.as_linear_controller()
    plist = [params.replace(x_cm=0.004 * i) for i in range(5)]
    b = sim.rollout_batch(plist, c, refs)
    for i, p in enumerate(plist):
        r = sim.rollout(p, c, refs)
        assert b.status[i] == r.status == "ok"
        assert np.array_equal(b.y[i], r.y)
        assert np.array_equal(b.u[i], r.u)
    assert not np.array_equal(b.y[0], b.y[4])  # the offsets did change the runs


def test_batch_rollout_r_draws_noise_stream_r(params, lqg_runtime):
    refs = thesis_references("y")[:300]
    c = lqg_runtime.as_linear_controller()
    b = sim.rollout_batch(params, c, refs, n=3, camera=NOISY, seed=5)
    for r in range(3):
        one = sim.rollout(params, c, refs, camera=NOISY, seed=5, stream=r)
        assert np.array_equal(b.y[r], one.y)
    assert not np.array_equal(b.y[0], b.y[1])
    assert np.array_equal(b.y[0], sim.rollout(params, c, refs, camera=NOISY, seed=5).y)


def test_fixed_step_is_within_1e_4_rad_of_a_tight_reference(params, lqg_runtime):
    """RK4 at 2 x 5 ms against DOP853 at rtol 1e-10 over the 20 s step test with camera noise
    (which keeps the stiff yaw friction busy) and a yaw step."""
    refs = thesis_references("x")
    refs[300:, Yo.PSI] = 0.3
    cam = sim.CameraConfig(noise_std=sim.CAMERA_NOISE_TYPICAL)
    c = lqg_runtime.as_linear_controller()
    r = sim.rollout(params, c, refs, camera=cam, seed=1)
    ref = sim.reference_rollout(params, c, refs, camera=cam, seed=1)
    err = np.abs(r.states[:, [S.PHI, S.THETA, S.PSI]]
                 - ref.states[:, [S.PHI, S.THETA, S.PSI]]).max()
    assert err < 1e-4
    # and a single 10 ms step is not good enough (the check can fail)
    r1 = sim.rollout(params, c, refs, camera=cam, seed=1, config=sim.SimConfig(substeps=1))
    err1 = np.abs(r1.states[:, [S.PHI, S.THETA, S.PSI]]
                  - ref.states[:, [S.PHI, S.THETA, S.PSI]]).max()
    assert err1 > err
    # SSPRK(4,3) with one 10 ms step: as many derivatives per period as RK4 at one step, but
    # stable on the stiff friction, and still within the bound (the batch benchmark's setting)
    r3 = sim.rollout(params, c, refs, camera=cam, seed=1,
                     config=sim.SimConfig(integrator="ssprk43", substeps=1))
    err3 = np.abs(r3.states[:, [S.PHI, S.THETA, S.PSI]]
                  - ref.states[:, [S.PHI, S.THETA, S.PSI]]).max()
    assert err3 < 1e-4 < err1


def test_camera_differences_positions_and_delays_samples(params):
    cam = sim.CameraConfig(delay=3)
    s = sim.Simulator(params, camera=cam)
    s0 = dyn.equilibrium_state(params)
    s0[S.XDOT] = 0.2
    s.reset(s0)
    mixer = Mixer.for_params(params)
    xs, ys = [s.state[S.X]], []
    for _ in range(10):
        rep = s.step(mixer(np.zeros(5), s.y, np.zeros(5)))
        xs.append(s.state[S.X])
        ys.append(rep)
    # sample k delivers the position of sample k - 3, velocity = its difference / dt
    for k in range(4, 10):
        assert ys[k].positions[0] == pytest.approx(xs[k + 1 - 3], abs=1e-15)
        assert ys[k].y[Yo.XDOT] == pytest.approx((xs[k + 1 - 3] - xs[k - 3]) / 0.01, rel=1e-9)


def test_camera_noise_has_its_standard_deviation(params):
    std = (0.001, 0.002, 0.003, 0.0005, 0.0005)
    s = sim.Simulator(params, camera=sim.CameraConfig(noise_std=std), seed=3)
    s.reset(np.zeros(18))  # everything at rest and zero: the measurement is the noise
    mixer = Mixer.for_params(params)
    samples = []
    for _ in range(2000):
        s.step(mixer(np.zeros(5), s.y, np.zeros(5)) * 0.0)
        samples.append(np.concatenate([s.y[:3], s.positions]))
    est = np.std(np.array(samples) - np.array(samples).mean(0), axis=0)
    assert np.allclose(est, std, rtol=0.08)


def test_a_push_tilts_the_mast_and_the_lqg_recovers(params, lqg_runtime):
    s = sim.Simulator(params)
    mixer = Mixer.for_params(params)
    z = lqg_runtime.initial_state()
    peak = 0.0
    for k in range(500):
        if k == 50:
            s.push("roll", 2.0, 0.1)
        y = s.y
        z, U = lqg_runtime.step(z, np.zeros(5), y)
        s.step(mixer(U, y, np.zeros(5)))
        peak = max(peak, abs(s.state[S.PHI]))
    assert peak > math.radians(0.5)
    assert abs(s.state[S.PHI]) < 0.05 * peak
    assert abs(s.state[S.THETA]) < 0.2 * peak


def test_wheel_ovality_ripples_at_twice_the_wheel_speed(params, lqg_runtime):
    p = params.replace(wheel_ovality=0.3)
    refs = np.zeros((1000, 5))
    refs[:, Yo.XDOT] = 0.35
    r = sim.rollout(p, lqg_runtime.as_linear_controller(), refs)
    v = r.states[400:, S.XDOT]
    spec = np.abs(np.fft.rfft(v - v.mean()))
    f = np.fft.rfftfreq(v.size, 0.01)
    wheel_rate = 0.35 / p.r_w  # rad/s of the x-axis wheels
    expected = 2 * wheel_rate / (2 * math.pi)
    assert abs(f[np.argmax(spec[1:]) + 1] - expected) < 0.15
    plain = sim.rollout(params, lqg_runtime.as_linear_controller(), refs)
    assert np.std(v) > 3 * np.std(plain.states[400:, S.XDOT])


def test_an_uncontrolled_mast_falls_and_is_reported_not_nan(params):
    s0 = dyn.equilibrium_state(params)
    s0[S.THETA] = math.radians(5)
    s = sim.Simulator(params, state0=s0)
    mixer = Mixer.for_params(params)
    for _ in range(500):
        rep = s.step(mixer(np.zeros(5), s.y, np.zeros(5)))
        if rep.status != "ok":
            break
    assert rep.status == "fallen"
    assert s.fall_time is not None and 0.3 < s.fall_time < 5.0
    assert np.all(np.isfinite(s.state))
    t = s.t
    again = s.step(np.zeros(8))
    assert again.status == "fallen" and s.t == t  # nothing advances after a fall


def test_divergence_is_detected(params):
    st = np.zeros(18)
    st[S.XDOT] = np.nan
    assert sim._status(st, 0.5) == sim.DIVERGED


@pytest.mark.parametrize("bad", [
    lambda p: sim.Simulator(p, sim.SimConfig(substeps=0)),
    lambda p: sim.Simulator(p, sim.SimConfig(integrator="leapfrog")),
    lambda p: sim.Simulator(p, camera=sim.CameraConfig(noise_std=(0, 0, -1, 0, 0))),
    lambda p: sim.Simulator(p).step([np.nan] * 8),
    lambda p: sim.Simulator(p).step([0.0] * 7),
    lambda p: sim.Simulator(p).push("yaw", 1.0),
])
def test_bad_configuration_and_input_are_refused(params, bad):
    with pytest.raises(ValueError):
        bad(params)
