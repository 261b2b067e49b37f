"""The metrics' scipy pieces, compiled (``controllers.metric_kernels``), give the results of
``savgol_filter`` and ``median_abs_deviation`` to the last bit, and the rejection time's line
fit is ``linregress``'s to 1e-12 (its sums are numpy's, the same on every machine, where
``linregress`` takes them from BLAS); so step metrics are those of the method written with the
scipy functions (``tests/metrics_reference.py``) exactly, on the compiled loop's records."""

import numpy as np
import pytest

from controllers import metrics, registry
from controllers.closed_loop import rollout
from controllers.steptest import StepScript
from rada_model import simulator as sim
from tests import metrics_reference

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure


def scipy_pieces():
    """scipy.signal's and scipy.stats's functions, imported by the tests that use them, not at
    collection (slow to import, in every pytest process of the suite)."""
    from scipy.signal import savgol_filter
    from scipy.stats import linregress, median_abs_deviation
    return savgol_filter, median_abs_deviation, linregress


def test_each_piece_equals_scipy():
    savgol_filter, median_abs_deviation, linregress = scipy_pieces()
    rng = np.random.default_rng(0)
    for size in (7, 35, 101, 999, 1000):
        x = rng.standard_normal(size) * 10.0 ** rng.uniform(-6, 2)
        for n in (5, 21, 35):
            if n <= size:
                assert np.array_equal(metrics._savgol(x, n, 3),
                                      savgol_filter(x, n, 3, mode="mirror"))
        assert metrics._mad_normal(x) == float(median_abs_deviation(x, scale="normal"))
        lx = np.log(np.geomspace(0.5, 0.05, 40))
        y = 3.0 - 0.7 * lx + rng.standard_normal(40) * 0.01
        fit = linregress(lx, y)
        slope, intercept = metrics._line(lx, y)
        assert slope == pytest.approx(fit.slope, rel=1e-12)
        assert intercept == pytest.approx(fit.intercept, rel=1e-12)


@pytest.mark.parametrize("controller,noise,seed", [("lqg", False, 0), ("lqg", True, 3),
                                                   ("pid", True, 5), ("lqg", True, 8)])
def test_step_metrics_equal_those_of_the_scipy_functions(params, controller, noise, seed):
    script = StepScript("x")
    cam = sim.CameraConfig(noise_std=sim.CAMERA_NOISE_TYPICAL if noise else (0.0,) * 5)
    r = rollout(params, registry.build(controller, params), script.references(), camera=cam,
                seed=seed)
    fast = script.metrics(r.t, r.y)
    assert metrics_reference.step_metrics(r.t, r.y[:, 3], r.y[:, 1], 1.0, 11.0, 0.35) == fast
    assert fast["reject_accel_s"] is not None  # the fit ran
