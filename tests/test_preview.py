"""``lqg-preview``: the cart's command delayed N periods and told to the pendulum ahead. Its step
test on the ideal plant against ``lqg-split``'s, its pieces (the delay, the buffer, the loss
rule), the compiled loop equal to the Python one, and bad previews refused."""

import numpy as np
import pytest

from controllers import registry
from controllers.closed_loop import ClosedLoop, rollout, rollout_batch
from controllers.lqg import plant_loop_poles
from controllers.preview import MAX_PREVIEW, check_preview
from controllers.steptest import StepScript
from rada_model import simulator as sim
from rada_model.linearize import linearize
from rada_model.names import Input

pytestmark = pytest.mark.pure

PEAKS = ("peak_accel_deg", "peak_stop_deg")


def _peaks(params, rt):
    out = {}
    for axis in ("x", "y"):
        script = StepScript(axis)
        r = rollout(params, rt, script.references(), record_states=False)
        assert r.status == "ok"
        out[axis] = script.metrics(r.t, r.y)
    return out


@pytest.mark.parametrize("n", [0, 1])
def test_preview_has_smaller_peaks_than_split_on_both_axes(params, n):
    """The best previews (the study, docs/experiments.md: N = 0 and 1) beat lqg-split's peak
    angle accelerating and stopping on both axes of the ideal plant."""
    split = _peaks(params, registry.build("lqg-split", params))
    prev = _peaks(params, registry.build("lqg-preview", params, preview=n))
    for axis in ("x", "y"):
        for m in PEAKS:
            assert prev[axis][m] < 0.97 * split[axis][m], (axis, m, prev[axis][m],
                                                            split[axis][m])


def test_the_stopping_peak_falls_with_the_preview(params):
    stops = [_peaks(params, registry.build("lqg-preview", params, preview=n))["y"][
        "peak_stop_deg"] for n in (0, 5, 10)]
    assert stops[0] > stops[1] > stops[2], stops


@pytest.mark.parametrize("n", [0, 3, 20])
def test_the_design_is_stable_and_the_cart_command_is_delayed(params, n):
    rt = registry.build("lqg-preview", params, preview=n)
    assert rt.n_states == 13 + 2 * n
    poles = plant_loop_poles(linearize(params, "full"), *rt.state_space())
    assert np.max(np.abs(poles)) < 1.0
    # the wheels' command of period k is what the ground robot's LQG asked N periods before
    script = StepScript("x")
    loop = ClosedLoop(rt, sim.Simulator(params))
    refs = script.references()
    asked, applied = [], []
    for k in range(160):
        s = loop.step(refs[k])
        applied.append(s.U[Input.X])
        # what the ground robot asks now: the newest buffer slot after the step (or U at N 0)
        asked.append(loop.z[rt.buffer_index[0]] if n else s.U[Input.X])
    applied, asked = np.array(applied), np.array(asked)
    np.testing.assert_allclose(applied[n:], asked[:len(asked) - n], atol=1e-9)
    assert np.abs(applied[:100 + n]).max() < 1e-9  # nothing moves before the step arrives
    assert abs(applied[101 + n]) > 100.0  # and then it does


def test_compiled_equals_python_with_loss(params):
    rt = registry.build("lqg-preview", params, preview=4)
    cam = sim.CameraConfig(noise_std=sim.CAMERA_NOISE_TYPICAL, loss=0.2, burst=2.0)
    refs = StepScript("y").references()[:600]
    r = rollout(params, rt, refs, camera=cam, seed=2)
    loop = ClosedLoop(rt, sim.Simulator(params, sim.SimConfig(), cam, 2))
    ys = np.array([loop.step(refs[k]).y for k in range(refs.shape[0])])
    np.testing.assert_allclose(ys, r.y, atol=1e-11)
    b = rollout_batch(params, rt, refs, camera=cam, seed=2, streams=[0], n=1)
    assert np.array_equal(b.y[0], r.y)


def _running_split(params, seed=3):
    """A running ``lqg-split``'s state estimate (eq. 6.1 order), its command now, r and y."""
    split = registry.build("lqg-split", params)
    rng = np.random.default_rng(seed)
    z = split.initial_state()
    for _ in range(200):
        r, y = rng.normal(0, 0.2, 5), rng.normal(0, 0.2, 5)
        z, _ = split.step(z, r, y)
    x_hat = np.zeros(8)
    for zi, xi in split.estimate_index:
        x_hat[xi] = z[zi]
    _, u_now = split.step(z, r, y)
    assert np.abs(u_now[[Input.X, Input.Y]]).min() > 100.0  # a command worth continuing
    return x_hat, u_now, r, y


def _commands(rt, z, r, y, periods):
    out = []
    for _ in range(periods):
        z, u = rt.step(z, r, y)
        out.append(u)
    return np.array(out)


@pytest.mark.parametrize("n", [1, 5, 9])
def test_bumpless_state_continues_a_running_split_across_the_delay(params, n):
    """From a running lqg-split's estimates and command: the first command is that command
    (1e-9 relative), and the wheels get it for N + 1 periods, the first command computed after
    the swap included (a start that filled the buffer but solved the integrators from C's rows
    would bump them at period N)."""
    x_hat, u_now, r, y = _running_split(params)
    rt = registry.build("lqg-preview", params, preview=n)
    us = _commands(rt, rt.bumpless_state(x_hat, u_now, r, y), r, y, n + 2)
    tol = 1e-9 * np.abs(u_now).max()
    np.testing.assert_allclose(us[0], u_now, rtol=0, atol=tol)
    np.testing.assert_allclose(us[:n + 1, [Input.X, Input.Y]],
                               np.broadcast_to(u_now[[Input.X, Input.Y]], (n + 1, 2)), rtol=0,
                               atol=tol)


def _steady_point(rt, seed=5):
    """A point where the preview's state, its inputs (r = y) and its command stay put: chosen
    integrators (a trim of the order the robot's hold) and measurements, the other states
    at their fixed point (the non-integrator block decays, so I - A_rr is invertible)."""
    rng = np.random.default_rng(seed)
    ii = [zi for zi, _ in rt.integrator_index]
    rest = [i for i in range(rt.n_states) if i not in ii]
    y = rng.normal(0, 0.05, 5)
    v = np.concatenate([y, y])
    z = np.zeros(rt.n_states)
    z[ii] = rng.normal(0, 1e-3, 5)
    A, B = rt.A, rt.B
    z[rest] = np.linalg.solve(np.eye(len(rest)) - A[np.ix_(rest, rest)],
                              A[np.ix_(rest, ii)] @ z[ii] + B[rest] @ v)
    x_hat = np.zeros(8)
    for zi, xi in rt.estimate_index:
        x_hat[xi] = z[zi]
    u_now = rt.C @ z + rt.D @ v
    return z, x_hat, u_now, y


@pytest.mark.parametrize("n", [1, 5, 9])
def test_at_a_steady_point_the_command_stays_put_for_n_plus_5_periods(params, n):
    """Inputs held at a steady point: the bumpless start is that point itself, so every
    command stays u_now for N + 5 periods (1e-9 relative), no bump at the swap nor at N."""
    rt = registry.build("lqg-preview", params, preview=n)
    z_star, x_hat, u_now, y = _steady_point(rt)
    assert np.abs(u_now).min() > 10.0, u_now
    z0 = rt.bumpless_state(x_hat, u_now, y, y)
    np.testing.assert_allclose(z0, z_star, rtol=1e-9, atol=1e-9 * np.abs(z_star).max())
    us = _commands(rt, z0, y, y, n + 5)
    np.testing.assert_allclose(us, np.broadcast_to(u_now, us.shape), rtol=0,
                               atol=1e-9 * np.abs(u_now).max())


@pytest.mark.parametrize("bad", [-1, MAX_PREVIEW + 1, 2.5, True, "3"])
def test_bad_previews_are_refused(params, bad):
    with pytest.raises(ValueError, match="preview must be a whole number"):
        check_preview(bad)
    with pytest.raises(ValueError, match="preview must be a whole number"):
        registry.build("lqg-preview", params, preview=bad)


def test_the_longest_preview_is_the_step_tests_time_before_its_step():
    from controllers.lqg import T_S
    from controllers.steptest import T_STEP
    assert MAX_PREVIEW == round(T_STEP / T_S) and check_preview(MAX_PREVIEW) == MAX_PREVIEW


def test_the_default_preview_has_the_smallest_largest_peak(params):
    # DEFAULT_PREVIEW's rule, against the Ns the study's figure spans (docs/experiments.md)
    def largest(n):
        p = _peaks(params, registry.build("lqg-preview", params, preview=n))
        return max(p[a][m] for a in ("x", "y") for m in PEAKS)

    best = largest(registry.DEFAULT_PREVIEW)
    for n in (1, 2, 5, 10, 20):
        assert best < largest(n) - 0.05, n
