"""The candidate mechanisms of the compiled plant (rada_model/dynamics.py ``plant_period``, the
traction limit in ``deriv``, the camera's velocity span): all off, the plant is today's to the
bit; each on does what its parameter says, in the stepped and the compiled loop alike; a
profile switches them on in its ``[mechanisms]`` table."""

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

from controllers import registry
from controllers.closed_loop import ClosedLoop, LinearController, rollout, rollout_batch
from controllers.steptest import StepScript
from rada_model import dynamics as dyn
from rada_model.names import N_ACT, Actuator, State
from rada_model.parameters import MECHANISMS
from rada_model.profiles import load_profile, parse_profile, profile_toml, read_profile
from rada_model.simulator import CAMERA_NOISE_TYPICAL, CameraConfig, SimConfig, Simulator

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure

DIGESTS = Path(__file__).parent / "data" / "plant_digests.json"
DEVIATIONS = {"base": "table-4.6",
              "params": {"V_quad": 12.3616, "V_bat": 7.5224, "mu_rx": 0.347331, "mu_ry": 0.2722,
                         "u_dead": 11264.0, "x_cm": 0.0041708, "y_cm": -0.00291988,
                         "wheel_ovality": 0.3},
              "camera": {"delay": 1, "angle_noise_deg": 0.05, "position_noise_mm": 0.2},
              "batteries": {"V_quad_sag_per_min": 0.1, "V_bat_sag_per_min": 0.05,
                            "reported_noise_V": 0.01}}
"""A robot with deviations (Table 4.6's wheels, offsets, ovality, delay, noise, sag)."""


def plant_digests(params) -> dict:
    """SHA-256 of the float64 bytes of short runs of four controllers on the ideal and the
    deviating robot: compiled, batched and stepped (``tests/data/plant_digests.json`` holds
    them as the plant without mechanisms computes them, its arithmetic as the kernels compute
    it, no multiply-adds fused)."""
    out = {}
    for name in ("ideal", "deviations"):
        pr = (load_profile("ideal") if name == "ideal"
              else parse_profile(DEVIATIONS, "test", "deviations"))
        for c in ("pid", "lqg", "lqg-split", "lqg-pendulum-openloop"):
            ctrl = registry.build(c, params, role="scenario")
            refs = StepScript("x").references()[:300]
            cam = CameraConfig(noise_std=CAMERA_NOISE_TYPICAL, delay=pr.camera.delay)
            r = rollout(pr.params, ctrl, refs, camera=cam, seed=3,
                        batteries=pr.battery_series(300))
            out[f"{name}/{c}/rollout_y"], out[f"{name}/{c}/rollout_u"] = r.y, r.u
            out[f"{name}/{c}/rollout_s"] = r.states
            b = rollout_batch([pr.params, params], ctrl, refs, camera=[cam, CameraConfig()],
                              seed=5)
            out[f"{name}/{c}/batch_y"], out[f"{name}/{c}/batch_s"] = b.y, b.final_states
            loop = ClosedLoop(registry.build(c, params, role="scenario"),
                              Simulator(pr.params, SimConfig(), cam, 7))
            rows = []
            for k in range(200):
                smp = loop.step(refs[k])
                rows.append(np.concatenate([smp.y, smp.U, smp.state]))
            out[f"{name}/{c}/stepped"] = np.array(rows)
    return {k: hashlib.sha256(np.ascontiguousarray(v, dtype=np.float64).tobytes()).hexdigest()
            for k, v in out.items()}


def test_with_every_mechanism_off_the_plant_is_todays_to_the_bit(params):
    """The runs of the plant without its mechanisms, to the last bit (the digests
    are of float64 bytes computed on the project's machine with its C library's sine, cosine and
    exponential: another library can compute other last bits, and would record its own)."""
    expected = json.loads(DIGESTS.read_text())
    got = plant_digests(params)
    assert set(got) == set(expected)
    differ = sorted(k for k in got if got[k] != expected[k])
    assert not differ, differ


def _period(p, a, aux=None, s=None):
    s = dyn.equilibrium_state(p) if s is None else s
    aux = np.zeros(dyn.N_AUX) if aux is None else aux
    dyn.plant_period(s, aux, a, dyn.pack(p), 0.0, 0.01, 2, dyn.Integrator.RK4,
                     np.zeros((5, s.size)), np.zeros(N_ACT))
    return s, aux


def test_plant_period_without_mechanisms_is_advance(params):
    a = dyn.nominal_input(params)
    a[Actuator.UW1], a[Actuator.U3] = 20000.0, 16000.0
    s1, _ = _period(params, a)
    s2 = dyn.equilibrium_state(params)
    dyn.advance(s2, a, dyn.pack(params), 0.0, 0.01, 2, dyn.Integrator.RK4, np.zeros((5, 18)))
    assert np.array_equal(s1, s2)


def test_the_wheel_slew_limit_and_the_lags(params):
    """A wheel command stepping 0 -> 30000: with a slew limit of 1e5 per second it reaches
    the plant 1000 a period; a lag of 0.05 s holds its period mean, ``u (1 - tau/dt (1 -
    exp(-dt/tau)))`` the first period; a propeller lag likewise on the propellers."""
    a = dyn.nominal_input(params)
    _, aux = _period(params.replace(wheel_slew=1e5), a)  # the first period sets the state
    a[Actuator.UW1] = 30000.0
    p = params.replace(wheel_slew=1e5)
    for k in range(1, 4):
        s, aux = _period(p, a, aux)
        assert aux[dyn.Aux.WHEEL_CMD] == pytest.approx(1000.0 * k)
    tau, dt = 0.05, 0.01
    q = params.replace(wheel_lag=tau)
    _, aux = _period(q, dyn.nominal_input(params))
    s, aux = _period(q, a, aux)
    assert aux[dyn.Aux.WHEEL_LAG] == pytest.approx(30000.0 * (1 - math.exp(-dt / tau)))
    # the wheel's force over the first period is that of the mean command: the same step
    # from rest as a plant driven by the mean directly
    mean = 30000.0 * (1 - tau / dt * (1 - math.exp(-dt / tau)))
    b = a.copy()
    b[Actuator.UW1] = mean
    ref = dyn.equilibrium_state(params)
    dyn.advance(ref, b, dyn.pack(params), 0.0, dt, 2, dyn.Integrator.RK4, np.zeros((5, 18)))
    np.testing.assert_allclose(s, ref, rtol=0, atol=1e-12)
    r = params.replace(propeller_lag=0.1)
    _, aux = _period(r, dyn.nominal_input(params))
    c = dyn.nominal_input(params)
    c[Actuator.U1] += 3000.0
    _, aux = _period(r, c, aux)
    assert aux[dyn.Aux.PROP_LAG] == pytest.approx(params.u_nom + 3000.0 * (1 - math.exp(-0.1)))


def test_a_wheel_slips_beyond_its_traction(params):
    """Full wheel commands on x from rest: the cart accelerates at what two wheels of 2 N can
    give (the pendulum on top takes a share: at most 4 N over the cart's mass M_c), far below
    what the motors would."""
    a = dyn.nominal_input(params)
    a[Actuator.UW1], a[Actuator.UW3] = -60000.0, 60000.0  # eq. 3.37: +x on wheels 1 and 3
    s = dyn.equilibrium_state(params)
    free = dyn.derivative(0.0, s, a, params)
    held = dyn.derivative(0.0, s, a, params.replace(wheel_traction=2.0))
    assert free[State.XDOT] > 5.0
    assert 0.0 < held[State.XDOT] <= 2 * 2.0 / params.M_c + 1e-9
    assert held[State.XDOT] < free[State.XDOT] / 4


def test_the_mast_top_rings_at_its_bending_mode(params):
    """A push on the pitch axis: the camera reads the top of a mast bending at 4 Hz (damping
    0.02), which differs from the rigid mast's angle and rings at 4 Hz; rigid, the camera
    reads the rigid angle."""
    bent = params.replace(mast_flex_hz=4.0, mast_flex_damping=0.02)
    for p, flex in ((params, False), (bent, True)):
        sim = Simulator(p)
        loop = ClosedLoop(registry.build("lqg", params, role="scenario"), sim)
        sim.push("pitch", 2.0, 0.05)
        seen, rigid = [], []
        for _ in range(300):
            smp = loop.step(np.zeros(5))
            seen.append(smp.y[1])
            rigid.append(smp.state[State.THETA])
        d = np.array(seen) - np.array(rigid)
        if not flex:
            assert np.all(d == 0.0)
            continue
        assert np.max(np.abs(d)) > 1e-4
        spec = np.abs(np.fft.rfft(d - d.mean()))
        f = np.fft.rfftfreq(d.size, 0.01)
        assert f[np.argmax(spec[1:]) + 1] == pytest.approx(4.0, abs=0.35)


def test_the_velocity_span(params):
    """The LQG holding the robot at rest, the camera's positions noisy: velocities over 5
    samples are the position difference over 0.05 s, and carry about a fifth of the noise of
    consecutive samples' (0.028 m/s for 0.2 mm)."""
    spans = {}
    for span in (1, 5):
        cam = CameraConfig(noise_std=(0, 0, 0, 2e-4, 2e-4), velocity_span=span)
        loop = ClosedLoop(registry.build("lqg", params, role="scenario"),
                          Simulator(params, camera=cam, seed=2))
        v, x = [], []
        for _ in range(300):
            smp = loop.step(np.zeros(5))
            v.append(smp.y[3])
            x.append(smp.positions[0])
        assert loop.ok
        v, x = np.array(v), np.array(x)
        spans[span] = float(np.std(v[20:]))
        if span == 5:
            np.testing.assert_allclose(v[10:], (x[10:] - x[5:-5]) / 0.05, rtol=1e-9,
                                       atol=1e-12)
    assert spans[1] == pytest.approx(math.sqrt(2) * 2e-4 / 0.01, rel=0.15)
    assert spans[5] == pytest.approx(spans[1] / 5, rel=0.3)
    with pytest.raises(ValueError, match="velocity_span"):
        CameraConfig(velocity_span=0).validate()


@pytest.mark.parametrize("mechanism", ["wheel_slew", "wheel_lag", "propeller_lag",
                                       "mast_flex_hz", "wheel_traction", "velocity_span"])
def test_stepped_and_compiled_loops_agree_with_a_mechanism_on(params, mechanism):
    """The console's stepped loop and the compiled rollout fly the same plant (1e-9)."""
    values = {"wheel_slew": 3e5, "wheel_lag": 0.04, "propeller_lag": 0.05,
              "mast_flex_hz": 5.0, "wheel_traction": 1.5}
    p = params if mechanism == "velocity_span" else params.replace(**{mechanism:
                                                                      values[mechanism]})
    cam = CameraConfig(velocity_span=3 if mechanism == "velocity_span" else 1)
    refs = StepScript("x").references()[:400]
    ctrl = registry.build("lqg", params, role="scenario")
    r = rollout(p, LinearController.of(ctrl), refs, camera=cam)
    loop = ClosedLoop(registry.build("lqg", params, role="scenario"), Simulator(p, camera=cam))
    ys = np.array([loop.step(refs[k]).y for k in range(400)])
    np.testing.assert_allclose(r.y, ys, rtol=0, atol=1e-9)
    base = rollout(params, LinearController.of(ctrl), refs)
    assert np.max(np.abs(base.y - r.y)) > 1e-6  # the mechanism changed the run


def test_a_profile_switches_mechanisms_on(tmp_path):
    text = """base = "table-4.5"
[mechanisms]
wheel_lag = 0.05
mast_flex_hz = 3.5
[camera]
velocity_samples = 4
"""
    f = tmp_path / "m.toml"
    f.write_text(text)
    p = read_profile(f)
    assert (p.params.wheel_lag, p.params.mast_flex_hz, p.camera.velocity_span) == (0.05, 3.5, 4)
    assert all(getattr(load_profile("ideal").params, m) == 0.0 for m in MECHANISMS
               if m != "mast_flex_damping")
    again = tmp_path / "again.toml"
    again.write_text(profile_toml(p))
    assert "[mechanisms]" in again.read_text()
    q = read_profile(again, name=p.name)
    assert q.params == p.params and q.camera == p.camera


@pytest.mark.parametrize("text,message", [
    ("[mechanisms]\nwheel_lag = -0.1", "mechanisms.wheel_lag must be a non-negative number"),
    ("[mechanisms]\nslip = 1.0", "mechanisms.slip is not a mechanism"),
    ("[params]\nwheel_lag = 0.1", "params.wheel_lag is a mechanism: set it in [mechanisms]"),
    ("[mechanisms]\nmast_flex_hz = 40.0", "mast_flex_hz must be below 25 Hz"),
    ("[camera]\nvelocity_samples = 0", "camera.velocity_samples must be an integer"),
    ("[camera]\nvelocity_samples = 2.5", "camera.velocity_samples must be an integer"),
])
def test_bad_mechanisms_are_refused_with_one_line(tmp_path, text, message):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")) as e:
        read_profile(f)
    assert "\n" not in str(e.value) and str(f) in str(e.value)
