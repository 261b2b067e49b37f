"""The step metrics on a batch (``step_metrics_batch``) are, record by record, those of
``step_metrics`` on that record alone, and both are those of the method written with numpy and
scipy (``tests/metrics_reference.py``), to the last bit on every key: on the compiled loop's
step tests of every scenario controller and axis, noiseless and with camera noise, on runs that
fell (shorter records, windows missing) and on random records (hypothesis); the compiled pieces
equal numpy's and scipy's functions bit for bit."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controllers import metric_kernels as mk
from controllers import metrics, registry
from controllers.closed_loop import rollout_batch
from controllers.metrics import (
    DEFAULT_SETTINGS,
    METRIC_KEYS,
    RAW,
    UNCERTAINTY_KEYS,
    MetricSettings,
    step_metrics,
    step_metrics_batch,
)
from controllers.steptest import AXES, T_STEP, T_STOP, V_STEP, StepScript
from rada_model.names import AXIS_COLUMNS
from rada_model.simulator import CAMERA_NOISE_TYPICAL, CameraConfig, SimConfig
from tests import metrics_reference as reference

# Computes only (the `pure` marker, pyproject.toml).
pytestmark = pytest.mark.pure

SCENARIO = registry.names("scenario")
ALL_KEYS = (*METRIC_KEYS, *UNCERTAINTY_KEYS.values())


def same(a: dict, b: dict) -> bool:
    """Every key equal, ``None`` where the other is, floats to the bit."""
    return list(a) == list(b) and all(
        (x is None and y is None) or (x is not None and y is not None
                                      and np.float64(x).tobytes() == np.float64(y).tobytes())
        for x, y in zip(a.values(), b.values(), strict=True))


def check_batch(t, V, A, lengths, t_step=T_STEP, t_stop=T_STOP, v_ref=V_STEP,
                s=DEFAULT_SETTINGS) -> list[dict]:
    """The batch's results, asserted equal to the single function's and the reference's."""
    got = step_metrics_batch(t, V, A, t_step, t_stop, v_ref, lengths, settings=s)
    assert len(got) == V.shape[0]
    for r, m in enumerate(got):
        n = int(lengths[r])
        one = step_metrics(t[:n], V[r, :n], A[r, :n], t_step, t_stop, v_ref, settings=s)
        ref = reference.step_metrics(t[:n], V[r, :n], A[r, :n], t_step, t_stop, v_ref,
                                     settings=s)
        assert list(m) == list(ALL_KEYS)
        assert same(m, one), (r, m, one)
        assert same(m, ref), (r, {k: (m[k], ref[k]) for k in m if m[k] != ref[k]})
    return got


# ------------------------------------------------------------------ the pieces
def _savgol(x, n, order):
    """The kernel's Savitzky-Golay filter of ``x`` (as the metrics call it on a window)."""
    w, sym = metrics._filter(n, order)
    out = np.empty_like(x)
    mk.smooth_into(x, 0, x.size, w, n, sym, np.empty(x.size + n), out)
    return out


def test_the_compiled_pieces_equal_numpy_and_scipy():
    from scipy.signal import savgol_filter
    from scipy.stats import linregress, median_abs_deviation
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(0, 3000))
        x = rng.standard_normal(n) * 10.0 ** rng.uniform(-8, 8, n)
        assert mk.pairwise_sum(x, 0, n) == float(np.add.reduce(x))
        if n:
            assert mk.median(x) == float(np.median(x))
            assert float(mk.mad_normal(x)) == float(median_abs_deviation(x, scale="normal"))
        assert float(mk.sample_noise(x, x.size)) == reference.sample_noise(x)
    from scipy.signal import savgol_coeffs
    for n in (1, 3, 5, 7, 9, 17, 21, 35, 99, 151, 301, 999):
        for order in range(min(n, 7)):
            assert np.array_equal(metrics._savgol_coeffs(n, order), savgol_coeffs(n, order)), \
                (n, order)
    for size in (2, 5, 17, 35, 100, 999, 1000):
        x = rng.standard_normal(size) * 10.0 ** rng.uniform(-6, 2)
        for order in (0, 1, 2, 3, 4, 5, 6):
            for n in (1, 3, 5, 7, 17, 21, 35, 151, 301):
                if order < n <= size:
                    assert np.array_equal(_savgol(x, n, order),
                                          savgol_filter(x, n, order, mode="mirror")), \
                        (size, n, order)
    for m in (3, 10, 57, 300):
        x = np.sort(rng.uniform(0.0, 20.0, m))
        y = 3.0 - 0.7 * x + rng.standard_normal(m) * 0.01
        b, a = (float(v) for v in mk.fit_line(x, y, 0, x.size))
        assert (b, a) == reference._line(x, y)
        fit = linregress(x, y)
        assert b == pytest.approx(fit.slope, rel=1e-12)
        assert a == pytest.approx(fit.intercept, rel=1e-12)


# ------------------------------------------------------------------ the compiled loop's runs
def step_tests(params, controller: str, noise_seeds, config=SimConfig()):
    """Both axes' step tests of ``controller`` (compiled batch), noiseless (seed None) and with
    the typical camera noise: (t, [(axis, y, periods)])."""
    ctrl = registry.build(controller, params, role="scenario")
    runs = [(a, s) for a in AXES for s in (None, *noise_seeds)]
    refs = np.stack([StepScript(a).references() for a, _ in runs])
    cams = [CameraConfig(noise_std=CAMERA_NOISE_TYPICAL) if s is not None else CameraConfig()
            for _, s in runs]
    b = rollout_batch(params, ctrl, refs, config=config, camera=cams,
                      seed=[s or 0 for _, s in runs], streams=[0] * len(runs))
    return b.t, [(a, b.y[i], int(b.periods[i])) for i, (a, _) in enumerate(runs)]


def check_runs(t, runs) -> list[dict]:
    out = []
    for axis in AXES:
        mine = [(y, k) for a, y, k in runs if a == axis]
        vel, ang = AXIS_COLUMNS[axis]
        V = np.stack([y[:, vel] for y, _ in mine])
        A = np.stack([y[:, ang] for y, _ in mine])
        out += check_batch(t, V, A, np.array([k for _, k in mine]))
    return out


@pytest.mark.parametrize("controller", SCENARIO)
def test_the_batch_equals_each_record_alone_on_the_step_tests(params, controller):
    """Both axes, noiseless and camera noise of seeds 0-2 in one batch per axis."""
    t, runs = step_tests(params, controller, (0, 1, 2))
    got = check_runs(t, runs)
    # every figure is there to compare, except the preview's stop rejection: its slow tail
    # after the stop never stays within 1 % (docs/experiments.md)
    last = "reject_accel_s" if controller == "lqg-preview" else "reject_stop_s"
    assert all(m["rise_s"] is not None and m[last] is not None for m in got)
    assert all(m["reject_accel_s"] is not None for m in got)  # the rejection's fit ran
    assert any(m["rise_sd_s"] == 0.0 for m in got) and any(m["rise_sd_s"] > 0 for m in got)


def test_runs_that_fell_have_the_metrics_of_their_shorter_records(params):
    """A fall limit of 0.5, 1.0 and 1.5 deg: the LQG's runs end just after the step (only the
    accelerating window, cut short), after the stop, or not at all; each record's metrics are
    those of the record up to its fall, with the windows it never reached ``None``."""
    got = []
    for deg in (0.5, 1.0, 1.5):
        t, runs = step_tests(params, "lqg", (3,), SimConfig(fall_limit=math.radians(deg)))
        got += check_runs(t, runs)
    lengths_seen = {m["stop_s"] is None for m in got}
    assert lengths_seen == {True, False}
    assert any(m["peak_stop_deg"] is None and m["peak_accel_deg"] is not None for m in got)


def test_records_cut_anywhere_and_windows_never_reached():
    """One record cut at lengths across the rest, the step, the stop and the end, in one batch
    (0 to 2000 samples): each its own metrics; a record that never reaches the band has None."""
    rng = np.random.default_rng(5)
    t = np.arange(2000) * 0.01
    v = np.where(t < 1.0, 0.0, 0.35 * (1 - np.exp(-(t - 1.0) / 0.2)))
    v = np.where(t >= 11.0, 0.35 * np.exp(-(t - 11.0) / 0.2), v)
    a = np.where(t >= 1.0, 0.01 * np.exp(-(t - 1.0)) * np.sin(9.0 * (t - 1.0)), 0.0)
    cuts = np.array([0, 1, 4, 5, 99, 100, 101, 150, 1099, 1100, 1101, 1300, 1999, 2000])
    for noise in (0.0, 1e-3):
        V = np.tile(v + noise * rng.standard_normal(t.size), (cuts.size, 1))
        A = np.tile(a + noise * 0.01 * rng.standard_normal(t.size), (cuts.size, 1))
        got = check_batch(t, V, A, cuts)
        assert all(m[k] is None for m in got[:6] for k in ALL_KEYS if k != "overshoot_mps")
    never = check_batch(t, V[:1] * 0.5, A[:1], np.array([2000]))[0]
    assert never["rise_s"] is None and never["rise_sd_s"] is None


# ------------------------------------------------------------------ random records
def records(draw_seed: int, n_records: int, noise_v: float, noise_a: float, tau: float,
            limit_cycle: bool):
    rng = np.random.default_rng(draw_seed)
    t_step = float(rng.uniform(0.0, 3.0))
    t_stop = t_step + float(rng.uniform(0.5, 12.0))
    v_ref = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.05, 1.0))
    n = int(rng.integers(0, 2100))
    t = np.arange(n) * 0.01
    V = np.empty((n_records, n))
    A = np.empty((n_records, n))
    for r in range(n_records):
        v = np.where(t < t_step, 0.0, v_ref * (1 - np.exp(-(t - t_step) / tau)))
        v = np.where(t >= t_stop, v_ref * np.exp(-(t - t_stop) / tau), v)
        amp, swing, freq = rng.uniform(1e-4, 0.05), rng.uniform(0.2, 3.0), rng.uniform(0.3, 3.0)
        a = np.zeros(n)
        for t0, sign in ((t_step, 1.0), (t_stop, -1.0)):
            m = t >= t0
            a[m] += sign * amp * np.exp(-(t[m] - t0) / swing) * np.sin(
                2 * math.pi * freq * (t[m] - t0))
        if limit_cycle:
            m = (t >= t_step) & (t < t_stop)
            a[m] = amp * np.sin(2 * math.pi * freq * t[m])
        V[r] = v + noise_v * rng.standard_normal(n)
        A[r] = a + noise_a * rng.standard_normal(n)
    lengths = rng.integers(0, n + 1, n_records)
    lengths[0] = n
    return t, V, A, lengths, t_step, t_stop, v_ref


method = st.one_of(st.just(DEFAULT_SETTINGS), st.just(RAW), st.builds(
    MetricSettings, velocity_window_s=st.floats(0.0, 1.0), angle_window_s=st.floats(0.0, 0.5),
    reject_window_s=st.floats(0.0, 4.0), polyorder=st.integers(0, 4),
    quiet_s=st.floats(0.0, 2.0), hysteresis=st.floats(0.0, 5.0),
    reject_hysteresis=st.floats(0.0, 3.0), noise_free=st.floats(0.0, 0.1),
    rejection=st.sampled_from(("estimate", "direct"))))


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n_records=st.integers(1, 5),
       noise_v=st.sampled_from((0.0, 1e-4, 3e-3, 0.03)),
       noise_a=st.sampled_from((0.0, 1e-5, 3e-4, 2e-3)), tau=st.floats(0.05, 1.0),
       limit_cycle=st.booleans(), s=method)
def test_random_records_in_a_batch_equal_each_alone(seed, n_records, noise_v, noise_a, tau,
                                                    limit_cycle, s):
    """Steps of either sign and any size, windows anywhere in records of any length (some cut
    short), noise from none to more than the bands, any settings."""
    t, V, A, lengths, t_step, t_stop, v_ref = records(seed, n_records, noise_v, noise_a, tau,
                                                      limit_cycle)
    check_batch(t, V, A, lengths, t_step, t_stop, v_ref, s)


# ------------------------------------------------------------------ bad input
def test_bad_batches_are_refused():
    t = np.arange(100) * 0.01
    V = np.zeros((2, 100))
    with pytest.raises(ValueError, match="2-D"):
        step_metrics_batch(t, V[0], V[0], 0.1, 0.5, 0.35)
    with pytest.raises(ValueError, match="lengths"):
        step_metrics_batch(t, V, V, 0.1, 0.5, 0.35, lengths=[100, 101])
    with pytest.raises(ValueError, match="lengths"):
        step_metrics_batch(t, V, V, 0.1, 0.5, 0.35, lengths=[1.5, 3])
    bad = V.copy()
    bad[1, 50] = np.nan
    with pytest.raises(ValueError, match="finite"):
        step_metrics_batch(t, bad, V, 0.1, 0.5, 0.35)
    # a sample past a record's end is never read
    assert step_metrics_batch(t, bad, V, 0.1, 0.5, 0.35, lengths=[100, 50])[1] == \
        step_metrics(t[:50], V[1, :50], V[1, :50], 0.1, 0.5, 0.35)
    with pytest.raises(ValueError, match="increasing"):
        step_metrics_batch(t[::-1].copy(), V, V, 0.1, 0.5, 0.35)
    with pytest.raises(ValueError, match="t_step"):
        step_metrics_batch(t, V, V, 0.5, 0.1, 0.35)
    assert step_metrics_batch(t, np.zeros((0, 100)), np.zeros((0, 100)), 0.1, 0.5, 0.35) == []
