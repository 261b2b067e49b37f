"""The metrics' scipy pieces computed without scipy's per-call overheads give the results of
``savgol_filter``, ``median_abs_deviation`` and ``linregress`` to the last bit, so step metrics
are those of the scipy functions exactly (sweeps and tuning compute thousands of them)."""

import numpy as np
import pytest

from controllers import metrics, registry
from controllers.closed_loop import rollout
from controllers.steptest import StepScript
from rada_model import simulator as sim

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure


def scipy_pieces():
    """scipy.signal's and scipy.stats's functions, imported by the tests that use them, not at
    collection (slow to import, in every pytest process of the suite)."""
    from scipy.signal import savgol_filter
    from scipy.stats import linregress, median_abs_deviation
    return savgol_filter, median_abs_deviation, linregress


def test_each_piece_equals_scipy_bit_for_bit():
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
        assert metrics._line(lx, y) == (fit.slope, fit.intercept)


@pytest.mark.parametrize("controller,noise,seed", [("lqg", False, 0), ("lqg", True, 3),
                                                   ("pid", True, 5), ("lqg", True, 8)])
def test_step_metrics_equal_those_of_the_scipy_functions(params, monkeypatch, controller, noise,
                                                         seed):
    savgol_filter, median_abs_deviation, linregress = scipy_pieces()
    script = StepScript("x")
    cam = sim.CameraConfig(noise_std=sim.CAMERA_NOISE_TYPICAL if noise else (0.0,) * 5)
    r = rollout(params, registry.build(controller, params), script.references(), camera=cam,
                seed=seed)
    fast = script.metrics(r.t, r.y)
    monkeypatch.setattr(metrics, "_savgol", lambda x, n, o: savgol_filter(x, n, o,
                                                                          mode="mirror"))
    monkeypatch.setattr(metrics, "_mad_normal",
                        lambda x: float(median_abs_deviation(x, scale="normal")))
    monkeypatch.setattr(metrics, "_line", lambda x, y: tuple(linregress(x, y))[:2])
    assert script.metrics(r.t, r.y) == fast
    assert fast["reject_accel_s"] is not None  # the fit ran
