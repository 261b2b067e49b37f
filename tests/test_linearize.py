"""The linearisation reproduces the published eq. 6.7-6.10, 6.13, 7.4-7.6, 7.11-7.14, 7.17, 7.24."""

import numpy as np
import pytest

from rada_model.linearize import design_derivative, linearize
from rada_model.parameter_sets import parameter_set
from tests.data import published as pub

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure


def _check(ours: np.ndarray, printed: list[list[str]], name: str):
    assert ours.shape == (len(printed), len(printed[0])), name
    bad = []
    for i, row in enumerate(printed):
        for j, s in enumerate(row):
            d = abs(ours[i, j] - float(s))
            if not d <= pub.tolerance(s):  # also catches NaN
                bad.append(f"{name}[{i},{j}] = {ours[i, j]:.6g}, published {s}")
    assert not bad, "\n".join(bad)


def test_full_model_matches_eq_6_7_to_6_10(params):
    lm = linearize(params)
    _check(lm.A, pub.A, "A")
    _check(lm.B, pub.B, "B")
    _check(lm.W, pub.W, "W")
    _check(lm.C, pub.C, "C")
    assert np.all(lm.D_U == 0) and lm.D_U.shape == (5, 5)  # eq. 6.11
    assert np.all(lm.D_w == 0) and lm.D_w.shape == (5, 3)  # eq. 6.12


def test_g_b_matches_eq_6_13_7_17_7_24(params):
    assert round(linearize(params).G_B) == int(pub.G_B)
    assert round(linearize(params, "pendulum").G_B) == int(pub.G_B_PEN)
    assert round(linearize(params, "bot").G_B) == int(pub.G_B_BOT)


def test_pendulum_subsystem_matches_eq_7_4_to_7_6(params):
    pen = linearize(params, "pendulum")
    _check(pen.A, pub.A_PEN, "A_pen")
    _check(pen.B, pub.B_PEN, "B_pen")
    _check(pen.C, pub.C_PEN, "C_pen")
    assert pen.states == ("phi", "theta", "phidot", "thetadot")
    assert pen.inputs == ("u_phi", "u_theta") and pen.outputs == ("phi", "theta")


def test_bot_subsystem_matches_eq_7_11_to_7_14(params):
    bot = linearize(params, "bot")
    _check(bot.A, pub.A_BOT, "A_bot")
    _check(bot.B, pub.B_BOT, "B_bot")
    _check(bot.W, pub.W_BOT, "W_bot")
    _check(bot.C, pub.C_BOT, "C_bot")
    assert bot.states == ("psi", "xdot", "ydot", "psidot")


def test_tolerance_rule_would_catch_a_wrong_entry(params):
    lm = linearize(params)
    wrong = lm.A.copy()
    wrong[5, 0] *= 1.002  # 0.2 % off the published 7.7252
    with pytest.raises(AssertionError, match=r"A\[5,0\]"):
        _check(wrong, pub.A, "A")


def test_table_4_6_changes_what_it_should():
    a = linearize(parameter_set("table-4.6"))
    b = linearize(parameter_set("table-4.5"))
    assert np.allclose(a.A[5:7, :3], b.A[5:7, :3])  # gravity terms: the pendulum is the same
    assert a.A[3, 3] != pytest.approx(b.A[3, 3], rel=1e-3)  # back-EMF damping: the wheels differ
    assert a.W[3, 1] / b.W[3, 1] == pytest.approx(0.1562 / 0.1014, rel=1e-9)


@pytest.mark.parametrize("direction", ["state", "input"])
def test_nonlinear_against_linear_bounded_from_both_sides(params, direction):
    """For a perturbation eps v the linear model's error shrinks with the right order when eps
    halves (upper bound) and is really there (lower bound: not zero). It is second order in the
    states (products of rates, gravity's sines); third order in the inputs, because the
    propellers act in opposed pairs (u_nom +- u) so the even terms of omega^2(u) cancel."""
    lm = linearize(params)
    rng = np.random.default_rng(3)
    z3 = np.zeros(3)
    for _ in range(5):
        if direction == "state":
            v = rng.normal(size=8) * np.array([1, 1, 1, 0.3, 0.3, 1, 1, 1])
            def f(e, v=v):
                return design_derivative(e * v, np.zeros(5), z3, params)

            def lin(e, v=v):
                return lm.A @ (e * v)
        else:
            v = rng.normal(size=5) * 3000.0
            v[2] = 0.0  # yaw command is linear in the model; keep it out of the ratio
            def f(e, v=v):
                return design_derivative(np.zeros(8), e * v, z3, params)

            def lin(e, v=v):
                return lm.B @ (e * v)
        eps = (0.04, 0.02, 0.01) if direction == "state" else (0.4, 0.2, 0.1)
        errs = [np.linalg.norm(f(e) - lin(e)) for e in eps]
        sizes = [np.linalg.norm(lin(e)) for e in eps]
        ratio = 4.0 if direction == "state" else 8.0
        for e_big, e_small in zip(errs, errs[1:], strict=False):
            assert 0.75 * ratio < e_big / e_small < 1.25 * ratio
        assert errs[-1] > 1e-7 * sizes[-1]  # the nonlinearity is there
        assert errs[-1] < 0.05 * sizes[-1]  # and small for small perturbations
