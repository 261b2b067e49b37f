"""The plant: the camera model, falls, divergence and bad input (the loop around it is
``tests/test_closed_loop.py``)."""

import math

import numpy as np
import pytest

from controllers.mixing import Mixer
from rada_model import dynamics as dyn
from rada_model import simulator as sim
from rada_model.names import Output, State

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure


def test_camera_differences_positions_and_delays_samples(params):
    cam = sim.CameraConfig(delay=3)
    s = sim.Simulator(params, camera=cam)
    s0 = dyn.equilibrium_state(params)
    s0[State.XDOT] = 0.2
    s.reset(s0)
    mixer = Mixer.for_params(params)
    xs, ys = [s.state[State.X]], []
    for _ in range(10):
        rep = s.step(mixer(np.zeros(5), s.y, np.zeros(5)))
        xs.append(s.state[State.X])
        ys.append(rep)
    # sample k delivers the position of sample k - 3, velocity = its difference / dt
    for k in range(4, 10):
        assert ys[k].positions[0] == pytest.approx(xs[k + 1 - 3], abs=1e-15)
        assert ys[k].y[Output.XDOT] == pytest.approx((xs[k + 1 - 3] - xs[k - 3]) / 0.01, rel=1e-9)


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


def test_an_uncontrolled_mast_falls_and_is_reported_not_nan(params):
    s0 = dyn.equilibrium_state(params)
    s0[State.THETA] = math.radians(5)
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
    st[State.XDOT] = np.nan
    assert sim.plant_status(st, 0.5) == sim.DIVERGED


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
