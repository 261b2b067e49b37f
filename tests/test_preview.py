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


def test_bumpless_state_continues_the_command(params):
    rt = registry.build("lqg-preview", params, preview=5)
    u = np.array([100.0, -200.0, 50.0, 3000.0, -1000.0])
    z = rt.bumpless_state(np.zeros(8), u, np.zeros(5), np.zeros(5))
    np.testing.assert_allclose(rt.step(z, np.zeros(5), np.zeros(5))[1], u, atol=1e-6)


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
