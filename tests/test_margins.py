"""Loop margins at each plant input and the closed-loop poles as damping and natural frequency
(controllers/margins.py): closed forms, python-control, and the RADA loop itself."""

import math
import warnings

import numpy as np
import pytest

from controllers import lqg, registry
from controllers.margins import analyse, loop_at_input, margins, pole_table
from rada_model.linearize import linearize
from rada_model.names import INPUT_NAMES
from rada_model.parameter_sets import parameter_set

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure

T = 0.01


def integrator(K: float):
    """L(z) = K T / (z - 1): a discrete integrator loop."""
    return np.array([[1.0]]), np.array([[1.0]]), np.array([[K * T]]), np.zeros((1, 1))


@pytest.mark.parametrize("K", [5.0, 20.0, 80.0])
def test_an_integrator_loop_against_its_closed_form(K):
    """|L| = K T / (2 sin(wT/2)) and arg L = -(pi + wT)/2: the crossover is at
    wT = 2 asin(K T / 2), the phase margin (pi - wT)/2, the phase is -180 deg at the Nyquist
    frequency where |L| = K T / 2 (gain margin 2 / (K T)), the delay margin PM / w_c."""
    m = margins(*integrator(K), T)
    th = 2 * math.asin(K * T / 2)
    assert m.crossover == pytest.approx(th / T, rel=1e-9)
    assert m.phase_deg == pytest.approx(math.degrees((math.pi - th) / 2), rel=1e-9)
    assert m.gain_up == pytest.approx(2 / (K * T), rel=1e-9) and m.gain_down is None
    assert m.delay_s == pytest.approx((math.pi - th) / 2 / (th / T), rel=1e-9)
    assert m.delay_samples == pytest.approx(m.delay_s / T)


def tf_ss(num, den):
    control = pytest.importorskip("control")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sys = control.tf(num, den, T)
        s = control.ss(sys)
        return (s.A, s.B, s.C, s.D), control.stability_margins(sys, returnall=True)


def test_against_python_control_where_both_see_the_crossings():
    """A loop with two samples of delay (crossings inside the band): the same margins as
    python-control's stability_margins. (python-control leaves out the crossing at the Nyquist
    frequency, z = -1, which ours counts: the integrator above has a finite gain margin there.)"""
    ss, (gm, pm, _sm, _wpc, wgc, _wms) = tf_ss(
        [0.03, 0.015], np.polymul([1, -1.0], np.polymul([1, -0.8], [1, 0, 0])))
    m = margins(*ss, T)
    assert m.gain_up == pytest.approx(min(gm), rel=1e-7)
    assert m.phase_deg == pytest.approx(min(pm), rel=1e-7)
    assert m.crossover == pytest.approx(wgc[np.argmin(pm)], rel=1e-7)


def test_an_unstable_open_loop_has_a_lower_gain_margin():
    """L = (0.5 z - 0.25) / ((z - 1.05)(z - 0.9)): at z = 1 (w = 0) L = -50, so the gain may
    fall to 1/50 before the loop goes unstable, as python-control finds; at z = -1 L is real and
    negative too, so it may rise to 3.895/0.75."""
    ss, (gm, pm, *_rest) = tf_ss([0.5, -0.25], np.polymul([1, -1.05], [1, -0.9]))
    m = margins(*ss, T)
    assert m.gain_down == pytest.approx(0.02, rel=1e-9) and m.gain_down == pytest.approx(gm[0])
    assert m.gain_up == pytest.approx(3.895 / 0.75, rel=1e-9)
    assert m.phase_deg == pytest.approx(pm[0], rel=1e-7)


@pytest.fixture(scope="module")
def rada():
    params = parameter_set()
    model = linearize(params)
    plant = lqg.prepare(model)
    out = {}
    for name in ("lqg", "pid"):
        ss = registry.build(name, params, role="console").state_space()
        out[name] = (plant, model, ss, analyse(plant.A_d, plant.B_d, model.C, ss, T,
                                                INPUT_NAMES))
    return out


def largest_pole(A) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A))))


@pytest.mark.parametrize("name", ["lqg", "pid"])
def test_the_margins_of_the_rada_loop_are_where_it_goes_unstable(rada, name):
    """At every input: the loop's gain scaled just inside a gain margin keeps every pole inside
    the unit circle, just outside it does not; a delay of whole samples below the delay margin
    keeps it stable, one sample above does not (the weakest input)."""
    plant, model, ss, a = rada[name]
    for i, row in enumerate(a["inputs"]):
        A, B, C, _ = loop_at_input(plant.A_d, plant.B_d, model.C, *ss, i)
        assert largest_pole(A - B @ C) < 1.0  # closed again: the design's loop
        for g in (row["gain_up"], row["gain_down"]):
            if g is None:
                continue
            assert largest_pole(A - 0.999 * g * B @ C) < 1.0 if g > 1 else \
                largest_pole(A - 1.001 * g * B @ C) < 1.0
            assert largest_pole(A - 1.001 * g * B @ C) > 1.0 if g > 1 else \
                largest_pole(A - 0.999 * g * B @ C) > 1.0
    w = [r["input"] for r in a["inputs"]].index(a["weakest"])
    dm = a["inputs"][w]["delay_samples"]
    assert dm == min(r["delay_samples"] for r in a["inputs"])
    A, B, C, _ = loop_at_input(plant.A_d, plant.B_d, model.C, *ss, w)
    assert largest_pole(delayed(A, B, C, math.floor(dm))) < 1.0
    assert largest_pole(delayed(A, B, C, math.ceil(dm))) > 1.0


def delayed(A, B, C, d: int):
    """The loop closed with ``d`` samples of delay between the controller and the input."""
    n = A.shape[0]
    if d == 0:
        return A - B @ C
    M = np.zeros((n + d, n + d))
    M[:n, :n] = A
    M[:n, n + d - 1] = B[:, 0]  # the oldest delayed sample drives the plant
    M[n, :n] = -C[0]  # the newest: v = -C x
    for k in range(1, d):
        M[n + k, n + k - 1] = 1.0
    return M


def test_the_pole_table_reads_damping_and_natural_frequency():
    """s = -2 +- 3j rad/s sampled at T: the table gives wn = sqrt(13), damping 2/sqrt(13), the
    time constant 0.5 s, the pair once; a pole at the origin is left out."""
    s = complex(-2.0, 3.0)
    z = np.exp(np.array([s, s.conjugate(), -5.0 + 0j]) * T)
    rows = pole_table(np.concatenate([z, [0.0]]), T)
    assert len(rows) == 2
    assert rows[0]["wn_rad_s"] == pytest.approx(math.sqrt(13.0))
    assert rows[0]["damping"] == pytest.approx(2.0 / math.sqrt(13.0))
    assert rows[0]["tau_s"] == pytest.approx(0.5) and rows[0]["z"] == pytest.approx(abs(z[0]))
    assert rows[1]["damping"] == pytest.approx(1.0) and rows[1]["tau_s"] == pytest.approx(0.2)


def test_the_console_analysis_has_every_input_and_the_bode_of_the_weakest(rada):
    plant, model, ss, a = rada["lqg"]
    assert [r["input"] for r in a["inputs"]] == list(INPUT_NAMES)
    f, mag, phase = a["bode"]
    assert f[0] == pytest.approx(0.05 / (2 * math.pi), rel=1e-6)
    assert f[-1] == pytest.approx(50.0, rel=1e-6)  # the Nyquist frequency of 100 Hz
    w = [r["input"] for r in a["inputs"]].index(a["weakest"])
    wc = a["inputs"][w]["crossover_rad_s"] / (2 * math.pi)
    assert np.interp(np.log(wc), np.log(f), mag) == pytest.approx(0.0, abs=0.3)  # |L| = 1
    full = lqg.plant_loop_poles(model, *ss, T, plant)
    assert a["poles"][0]["z"] == pytest.approx(np.max(np.abs(full)), rel=1e-9)
