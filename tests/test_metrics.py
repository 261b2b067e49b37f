"""Step-test metrics (controllers/metrics.py): on noiseless records the thesis's definitions on
the raw samples; with camera noise within stated tolerances of the noiseless run for every
scenario controller and axis, or within three of the standard uncertainties reported beside the
figure where the noise leaves it undetermined; synthetic responses with known answers; bad
inputs are refused; the fit figure of MATLAB's compare."""

import math

import numpy as np
import pytest

from controllers import registry
from controllers.metrics import (
    METRIC_KEYS,
    RAW,
    UNCERTAINTY_KEYS,
    MetricSettings,
    fit_percent,
    step_metrics,
)
from controllers.steptest import AXES, run_step_test
from rada_model.simulator import CAMERA_NOISE_TYPICAL, CameraConfig, SimConfig

SCENARIO = tuple(n for n in registry.names("scenario") if n != "lqg-preview")
"""The controllers whose noisy step tests are held to the noiseless ones. Not lqg-preview: its
slow tail after the stop runs along the 1 % band of the rejection time (docs/experiments.md),
so that at the default N = 0, where the noiseless run meets it, camera noise leaves it unmet
in some seeds (no figure, no uncertainty to compare), and its accelerating rejection moves by
more than the tolerance in more runs than the 10 % the four others stay within. Its metrics'
batch and reference
forms are still checked (``tests/test_metrics_batch.py``)."""

# Computes only (the `pure` marker, pyproject.toml). One worker computes the module's noisy runs
# (13-16 s): under ./dev test's --dist loadgroup its tests are not spread over the workers, each
# of which would compute them all again.
pytestmark = [pytest.mark.pure, pytest.mark.xdist_group("camera-noise-runs")]

SEEDS = (0, 1, 2, 3, 4)
# The required tolerances (noisy - noiseless), plus the overshoot's (3 % of the 0.35 m/s step).
TOL = {"rise_s": 0.05, "stop_s": 0.05, "overshoot_mps": 0.01, "peak_accel_deg": 0.1,
       "peak_stop_deg": 0.1, "reject_accel_s": 0.3, "reject_stop_s": 0.3}
EPS = 1e-9  # band times are whole samples: 0.05 s may come out as 0.0500000001


def deviations(noisy: dict, clean: dict) -> dict:
    """|noisy - clean| per metric; inf where only one of them is None."""
    out = {}
    for k in METRIC_KEYS:
        a, b = noisy[k], clean[k]
        out[k] = 0.0 if a is None and b is None else math.inf if a is None or b is None \
            else abs(a - b)
    return out


# ------------------------------------------------------------------ the scenarios with noise
@pytest.fixture(scope="module")
def scenario_runs(params):
    """(controller, axis, seed) -> ScenarioResult; seed None is the noiseless run."""
    noisy = CameraConfig(noise_std=CAMERA_NOISE_TYPICAL)
    runs = {}
    for c in SCENARIO:
        for ax in AXES:
            runs[(c, ax, None)] = run_step_test(c, ax, params)
            for s in SEEDS:
                runs[(c, ax, s)] = run_step_test(c, ax, params, SimConfig(), noisy, s)
    return runs


def _metrics(r, settings):
    vel, ang = (3, 1) if r.axis == "x" else (4, 0)  # Yo.XDOT, Yo.THETA / Yo.YDOT, Yo.PHI
    return step_metrics(r.t, r.y[:, vel], r.y[:, ang], 1.0, 11.0, 0.35, settings=settings)


@pytest.mark.parametrize("controller", SCENARIO)
@pytest.mark.parametrize("axis", AXES)
def test_noiseless_records_give_the_definitions_on_the_raw_samples(scenario_runs, controller,
                                                                   axis):
    """Without camera noise every metric is the thesis's definition on the raw samples (5 %
    band for rise and stop, 1 % of the disturbance's peak for rejection): RAW's figures, to
    the sample, with uncertainties 0. The figures of PID and LQG on x, as docs/compare.md
    prints them, pin the definitions themselves."""
    clean = scenario_runs[(controller, axis, None)]
    assert clean.status == "ok" and all(clean.metrics[k] is not None for k in METRIC_KEYS)
    raw = _metrics(clean, RAW)
    for k in METRIC_KEYS:
        assert clean.metrics[k] == pytest.approx(raw[k], abs=1e-12), k
    assert all(clean.metrics[k] == 0.0 for k in UNCERTAINTY_KEYS.values())
    pinned = {("pid", "x"): (0.52, 0.17, 6.01, 5.84), ("lqg", "x"): (0.55, 0.21, 2.93, 3.2)}
    if (controller, axis) in pinned:
        m = clean.metrics
        assert (m["rise_s"], m["stop_s"], m["reject_accel_s"], m["reject_stop_s"]) == \
            pinned[(controller, axis)]


@pytest.mark.parametrize("controller", SCENARIO)
@pytest.mark.parametrize("axis", AXES)
def test_camera_noise_leaves_the_metrics_within_tolerance_or_their_uncertainty(
        scenario_runs, controller, axis):
    """``rada scenario --noise`` (0.05 deg, 0.2 mm, seeds 0-4) against the noiseless run: rise
    within 0.05 s, peaks within 0.1 deg and overshoot within 0.01 m/s outright; stop within
    0.05 s and rejection within 0.3 s, or, where the noise leaves the figure undetermined (the
    response runs along the band), within three of its reported standard uncertainties. The
    thesis's definitions on the raw samples (RAW) fail the same check."""
    clean = scenario_runs[(controller, axis, None)]
    for s in SEEDS:
        noisy = scenario_runs[(controller, axis, s)]
        assert noisy.status == "ok"
        m = noisy.metrics
        dev = deviations(m, clean.metrics)
        allowed = {k: TOL[k] if k in ("rise_s",) or k not in UNCERTAINTY_KEYS
                   else max(TOL[k], 3.0 * m[UNCERTAINTY_KEYS[k]]) for k in METRIC_KEYS}
        bad = {k: (round(d, 3), round(allowed[k], 3)) for k, d in dev.items()
               if d > allowed[k] + EPS}
        assert not bad, f"seed {s}: {bad}"
        for sd_key in UNCERTAINTY_KEYS.values():
            assert m[sd_key] is not None and 0.0 <= m[sd_key] < math.inf, (s, sd_key)
    raw_dev = deviations(_metrics(scenario_runs[(controller, axis, 0)], RAW),
                         _metrics(clean, RAW))
    assert sum(raw_dev[k] > TOL[k] for k in METRIC_KEYS) >= 3, raw_dev


def test_most_noisy_figures_are_within_the_tolerance_itself(scenario_runs):
    """The uncertainties do the work only where they must: over the four controllers, both
    axes and seeds 0-4, at least 90 % of the stop times and of the accelerating rejection
    times are within 0.05 s and 0.3 s of the noiseless figure, 70 % of the stopping rejection
    times (LQG's stopping tail runs along its 1 % band; docs/compare.md gives the counts)."""
    counts = {k: [0, 0] for k in ("stop_s", "reject_accel_s", "reject_stop_s")}
    for c in SCENARIO:
        for ax in AXES:
            clean = scenario_runs[(c, ax, None)].metrics
            for s in SEEDS:
                dev = deviations(scenario_runs[(c, ax, s)].metrics, clean)
                for k in counts:
                    counts[k][0] += dev[k] <= TOL[k] + EPS
                    counts[k][1] += 1
    for k, share in (("stop_s", 0.9), ("reject_accel_s", 0.9), ("reject_stop_s", 0.7)):
        assert counts[k][0] >= share * counts[k][1], counts


def test_run_step_test_reports_the_default_method(scenario_runs):
    r = scenario_runs[("lqg", "x", 1)]
    assert r.metrics == _metrics(r, MetricSettings())
    assert list(r.metrics)[:len(METRIC_KEYS)] == list(METRIC_KEYS)
    assert set(r.metrics) == set(METRIC_KEYS) | set(UNCERTAINTY_KEYS.values())


# ------------------------------------------------------------------ synthetic, known answers
DT = 0.01
T = np.arange(2000) * DT
T_STEP, T_STOP, V = 1.0, 11.0, 0.35


def first_order_velocity(tau: float, position_noise: float, rng) -> np.ndarray:
    """A first-order step 0 -> V -> 0 with time constant ``tau``, measured as the camera does:
    differences of positions carrying white noise."""
    v = np.where(T < T_STEP, 0.0, V * (1 - np.exp(-(T - T_STEP) / tau)))
    v_stop = V * (1 - math.exp(-(T_STOP - T_STEP) / tau))
    v = np.where(T >= T_STOP, v_stop * np.exp(-(T - T_STOP) / tau), v)
    x = np.concatenate([[0.0], np.cumsum(v[1:]) * DT])
    x = x + position_noise * rng.standard_normal(T.size)
    return np.concatenate([[0.0], np.diff(x) / DT])


def decaying_swing(amp: float, tau: float, freq: float, noise: float, rng) -> np.ndarray:
    """``amp exp(-t/tau) sin(2 pi freq t)`` from the step and (negated) from the stop, plus white
    noise [rad]."""
    a = np.zeros(T.size)
    for t0, sign in ((T_STEP, 1.0), (T_STOP, -1.0)):
        m = T >= t0
        a[m] += sign * amp * np.exp(-(T[m] - t0) / tau) * np.sin(2 * math.pi * freq * (T[m] - t0))
    return a + noise * rng.standard_normal(T.size)


def slow_tail(amp: float, fast: float, slow: float, noise: float, rng) -> np.ndarray:
    """A lean that rises and dies away slowly, ``amp (exp(-t/slow) - exp(-t/fast))`` from the
    step and (negated) from the stop (the shape of the PID set's tail), plus white noise."""
    a = np.zeros(T.size)
    for t0, sign in ((T_STEP, 1.0), (T_STOP, -1.0)):
        m = T >= t0
        a[m] += sign * amp * (np.exp(-(T[m] - t0) / slow) - np.exp(-(T[m] - t0) / fast))
    return a + noise * rng.standard_normal(T.size)


def definition(a: np.ndarray, t0: float, t1: float) -> float:
    """The thesis's rejection time written out: after the last sample of [t0, t1) with |a|
    beyond 1 % of the window's peak, the next sample's time, from t0."""
    m = (T >= t0) & (T < t1)
    mag = np.abs(a[m])
    last = np.flatnonzero(mag > 0.01 * mag.max())[-1]
    return float(T[m][last + 1] - t0)


@pytest.mark.parametrize("seed", range(4))
def test_first_order_step_with_noise_rises_and_stops_on_time(seed):
    """tau = 0.15 s: the band of 5 % is entered tau ln 20 = 0.449 s after each step. With 0.2 mm
    of position noise (0.028 m/s on the velocity, more than the band) the figures stay within
    0.05 s of that; on the raw samples there is no rise time or a meaningless one."""
    rng = np.random.default_rng(seed)
    v = first_order_velocity(0.15, 2e-4, rng)
    a = decaying_swing(math.radians(2.0), 0.6, 1.5, math.radians(0.05), rng)
    m = step_metrics(T, v, a, T_STEP, T_STOP, V)
    analytic = 0.15 * math.log(20.0)
    assert m["rise_s"] == pytest.approx(analytic, abs=0.05)
    assert m["stop_s"] == pytest.approx(analytic, abs=0.05)
    assert 0.0 <= m["overshoot_mps"] < 0.01
    assert 0.0 < m["rise_sd_s"] < 0.05 and 0.0 < m["stop_sd_s"] < 0.05
    raw = step_metrics(T, v, a, T_STEP, T_STOP, V, settings=RAW)
    assert raw["rise_s"] is None or raw["rise_s"] > 5.0
    clean = step_metrics(T, first_order_velocity(0.15, 0.0, rng), a, T_STEP, T_STOP, V)
    assert clean["rise_s"] == clean["stop_s"] == pytest.approx(analytic, abs=DT)


@pytest.mark.parametrize("tau,freq", [(0.6, 1.5), (1.0, 1.5), (1.0, 0.5)])
def test_a_noiseless_decaying_oscillation_is_measured_by_the_definition(tau, freq):
    """Noise-free, the rejection time is the definition itself, to the sample, oscillating or
    not; uncertainty 0."""
    rng = np.random.default_rng(0)
    v = first_order_velocity(0.15, 0.0, rng)
    a = decaying_swing(math.radians(2.0), tau, freq, 0.0, rng)
    m = step_metrics(T, v, a, T_STEP, T_STOP, V)
    assert m["reject_accel_s"] == pytest.approx(definition(a, T_STEP, T_STOP), abs=1e-9)
    assert m["reject_stop_s"] == pytest.approx(definition(a, T_STOP, 99.0), abs=1e-9)
    assert m["reject_accel_sd_s"] == m["reject_stop_sd_s"] == 0.0


@pytest.mark.parametrize("slow", [0.8, 1.5])
def test_a_slow_tail_with_noise_is_rejected_near_the_definition(slow):
    """A lean of 1.5 deg dying away with a time constant of 0.8 or 1.5 s, with 0.05 deg of
    white camera noise (seeds 0-5): the estimate is within 0.3 s of the noise-free definition,
    or within three of its uncertainties, and the uncertainty is finite; the peak within
    0.05 deg."""
    amp = math.radians(1.5) / 0.6  # the hump's height is about 0.6 amp for these constants
    clean_a = slow_tail(amp, 0.2, slow, 0.0, np.random.default_rng(0))
    v = first_order_velocity(0.15, 0.0, np.random.default_rng(0))
    clean = step_metrics(T, v, clean_a, T_STEP, T_STOP, V)
    assert clean["reject_accel_s"] == pytest.approx(definition(clean_a, T_STEP, T_STOP))
    for s in range(6):
        rng = np.random.default_rng(200 + s)
        m = step_metrics(T, first_order_velocity(0.15, 2e-4, rng),
                         slow_tail(amp, 0.2, slow, math.radians(0.05), rng), T_STEP, T_STOP, V)
        for k in ("reject_accel_s", "reject_stop_s"):
            sd = m[UNCERTAINTY_KEYS[k]]
            assert 0.0 < sd < math.inf, (s, k)
            assert abs(m[k] - clean[k]) <= max(0.3, 3 * sd), (s, k, m[k], clean[k], sd)
        assert m["peak_accel_deg"] == pytest.approx(clean["peak_accel_deg"], abs=0.05)


def test_a_response_that_never_decays_is_not_rejected():
    """A swing that keeps its amplitude while the robot moves (a limit cycle) has no rejection
    time, noisy or not; the stop's decaying swing afterwards still has one."""
    rng = np.random.default_rng(3)
    for noise in (0.0, math.radians(0.05)):
        v = first_order_velocity(0.15, 2e-4 if noise else 0.0, rng)
        a = decaying_swing(math.radians(2.0), 0.6, 1.5, noise, rng)
        moving = (T >= T_STEP) & (T < T_STOP)
        a[moving] = math.radians(1.0) * np.sin(2 * math.pi * 1.5 * T[moving])
        m = step_metrics(T, v, a, T_STEP, T_STOP, V)
        assert m["reject_accel_s"] is None and m["reject_accel_sd_s"] is None, noise
        assert m["reject_stop_s"] is not None, noise
        assert m["peak_accel_deg"] == pytest.approx(1.0, abs=0.05)


def test_a_negative_step_measures_the_same():
    rng = np.random.default_rng(4)
    v = first_order_velocity(0.15, 2e-4, rng)
    a = decaying_swing(math.radians(2.0), 0.6, 1.5, math.radians(0.05), rng)
    up = step_metrics(T, v, a, T_STEP, T_STOP, V)
    down = step_metrics(T, -v, -a, T_STEP, T_STOP, -V)
    assert down == up


def band_time(t, err, tol, margin, t0):
    """The kernel's band time (``None``: never within the band after its last exit)."""
    from controllers import metric_kernels as mk
    x = mk.band_time(t, err, 0, err.size, tol, margin, t0)
    return None if math.isnan(x) else float(x)


def test_band_time_and_level_spread():
    """The band time is the first sample within the band after the last one beyond band plus
    margin; its spread is half the change of that time when the band moves by one floor
    either way (a clean ramp: the floor over the slope)."""
    from controllers.metrics import _spread
    t = np.arange(100) * 0.1
    err = np.maximum(5.0 - t, 0.0)  # falls 1 per second, within 1.0 from t = 4.0 s
    assert band_time(t, err, 1.0, 0.0, 0.0) == pytest.approx(4.0)
    spike = err.copy()
    spike[70] = 1.2  # a late excursion: counts without a margin, not with one
    assert band_time(t, spike, 1.0, 0.0, 0.0) == pytest.approx(7.1)
    assert band_time(t, spike, 1.0, 0.5, 0.0) == pytest.approx(4.0)
    assert band_time(t, err + 2.0, 1.0, 0.0, 0.0) is None
    at = [band_time(t, err, level, 0.0, 0.0) for level in (1.0, 0.8, 1.2)]
    assert _spread(*at) == pytest.approx(0.2)
    assert _spread(None, None, None) == math.inf
    assert _spread(4.0, None, 4.3) == pytest.approx(0.3)  # one side unseen: the other's distance


# ------------------------------------------------------------------ bad inputs
def _good():
    rng = np.random.default_rng(0)
    return T.copy(), first_order_velocity(0.15, 2e-4, rng), decaying_swing(0.03, 0.6, 1.5, 0, rng)


@pytest.mark.parametrize("which", [0, 1, 2])
def test_nan_and_inf_are_refused(which):
    arrays = list(_good())
    for bad in (np.nan, np.inf):
        a = [x.copy() for x in arrays]
        a[which][700] = bad
        with pytest.raises(ValueError, match="finite"):
            step_metrics(*a, T_STEP, T_STOP, V)


def test_shapes_and_times_are_checked():
    t, v, a = _good()
    with pytest.raises(ValueError, match="one length"):
        step_metrics(t, v[:-1], a, T_STEP, T_STOP, V)
    with pytest.raises(ValueError, match="one length"):
        step_metrics(t, v, a[:10], T_STEP, T_STOP, V)
    with pytest.raises(ValueError, match="1-D"):
        step_metrics(t[:, None], v[:, None], a[:, None], T_STEP, T_STOP, V)
    t2 = t.copy()
    t2[500] = t2[499]
    with pytest.raises(ValueError, match="increasing"):
        step_metrics(t2, v, a, T_STEP, T_STOP, V)
    with pytest.raises(ValueError, match="t_step < t_stop"):
        step_metrics(t, v, a, T_STOP, T_STEP, V)
    with pytest.raises(ValueError, match="v_ref"):
        step_metrics(t, v, a, T_STEP, T_STOP, 0.0)
    with pytest.raises(ValueError, match="bands"):
        step_metrics(t, v, a, T_STEP, T_STOP, V, band=0.0)
    with pytest.raises(ValueError, match="rejection"):
        step_metrics(t, v, a, T_STEP, T_STOP, V, settings=MetricSettings(rejection="guess"))
    with pytest.raises(ValueError, match="non-negative"):
        step_metrics(t, v, a, T_STEP, T_STOP, V, settings=MetricSettings(reject_window_s=-1.0))
    with pytest.raises(ValueError, match="polyorder"):
        step_metrics(t, v, a, T_STEP, T_STOP, V, settings=MetricSettings(polyorder=1.5))


def test_windows_outside_the_record_give_none():
    t, v, a = _good()
    m = step_metrics(t[:50], v[:50], a[:50], T_STEP, T_STOP, V)  # ends before the step
    assert all(m[k] is None for k in METRIC_KEYS)


# ------------------------------------------------------------------ fit_percent
def test_fit_percent_closed_form():
    """y = 1, 2, 3, 4 (||y - mean|| = sqrt 5); y_sim off by 1 in one sample: 100 (1 - 1/sqrt 5).
    A perfect model is 100, the mean of y is 0, per column for 2-D input."""
    y = np.array([1.0, 2.0, 3.0, 4.0])
    assert fit_percent(y, [1.0, 2.0, 3.0, 5.0]) == pytest.approx(100 * (1 - 1 / math.sqrt(5)))
    assert fit_percent(y, y) == 100.0
    assert fit_percent(y, np.full(4, y.mean())) == pytest.approx(0.0, abs=1e-12)
    assert fit_percent(y, -y) < 0
    two = fit_percent(np.column_stack([y, 2 * y]), np.column_stack([y + [0, 0, 0, 1], 2 * y]))
    np.testing.assert_allclose(two, [100 * (1 - 1 / math.sqrt(5)), 100.0])
    assert isinstance(fit_percent(y, y), float) and two.shape == (2,)


def test_fit_percent_leaves_nan_rows_out():
    y = np.array([1.0, 2.0, np.nan, 3.0, 4.0])
    ys = np.array([1.0, 2.0, 7.0, 3.0, np.nan])
    # rows 2 and 4 dropped: y = 1, 2, 3 against 1, 2, 3
    assert fit_percent(y, ys) == 100.0
    cols = fit_percent(np.column_stack([y, np.full(5, np.nan)]), np.column_stack([ys, ys]))
    assert cols[0] == 100.0 and math.isnan(cols[1])
    assert math.isnan(fit_percent(np.ones(4), np.arange(4.0)))  # constant y: no scale


def test_fit_percent_refuses_mismatched_shapes():
    with pytest.raises(ValueError, match="one shape"):
        fit_percent(np.zeros(5), np.zeros(4))
    with pytest.raises(ValueError, match="one shape"):
        fit_percent(np.zeros((5, 2)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="1-D or 2-D"):
        fit_percent(np.zeros((2, 2, 2)), np.zeros((2, 2, 2)))
