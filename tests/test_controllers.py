"""Controllers: the designs are right (Riccati residuals, structure of eq. 6.21), stable, fast to
swap, refuse bad weights; the PID discretisation; the step tests keep the mast up and track."""

import math
import shutil
import subprocess

import numpy as np
import pytest
import scipy.linalg

from controllers import lqg, registry
from controllers.closed_loop import ClosedLoop
from controllers.export import cpp_header
from controllers.mixing import Mixer
from controllers.pid import LOOPS, PIDGains, PIDSet, thesis_gains
from controllers.steptest import run_step_test
from controllers.weights import LQGWeights, preset_data, read_toml
from rada_model.linearize import linearize
from rada_model.names import Input, Output
from rada_model.simulator import Simulator

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure


@pytest.fixture(scope="module")
def designs(params):
    return {name: lqg.design(params, name) for name in ("lqg", "lqg-pendulum", "lqg-bot")}


# ------------------------------------------------------------------ LQG designs
@pytest.mark.parametrize("name,n,p", [("lqg", 8, 5), ("lqg-pendulum", 4, 2), ("lqg-bot", 4, 3)])
def test_lqg_has_the_form_of_eq_6_21(designs, name, n, p):
    d = designs[name]
    assert d.A_lqg.shape == (n + p, n + p) and d.B_lqg.shape == (n + p, 2 * p)
    assert d.C_lqg.shape == (len(d.model.inputs), n + p) and np.all(d.D_lqg == 0)
    assert np.array_equal(d.A_lqg[n:, n:], np.eye(p)) and np.all(d.A_lqg[n:, :n] == 0)
    assert np.allclose(d.B_lqg[n:, :p], d.Ts * np.eye(p)) and np.allclose(d.B_lqg[n:, p:],
                                                                          -d.Ts * np.eye(p))
    assert np.allclose(d.B_lqg[:n, p:], d.L) and np.all(d.B_lqg[:n, :p] == 0)
    assert np.allclose(d.C_lqg, -d.G_B * d.K)
    assert d.states[:n] == tuple(s + "_hat" for s in d.model.states)
    assert d.states[n:] == tuple("int_" + y for y in d.model.outputs)


@pytest.mark.parametrize("name", ["lqg", "lqg-pendulum", "lqg-bot"])
def test_riccati_solutions_satisfy_their_equations(designs, name):
    """Independent of python-control: scipy's DARE on the same augmented plant, and residuals."""
    d = designs[name]
    n, p = len(d.model.states), len(d.model.outputs)
    A_aug = np.block([[d.A_d, np.zeros((n, p))], [-d.Ts * d.model.C, np.eye(p)]])
    B_aug = np.vstack([d.G_B * d.B_d, np.zeros((p, d.B_d.shape[1]))])
    Q = scipy.linalg.block_diag(d.weights.Q_x, d.weights.Q_I)
    R = d.weights.Q_u
    P = scipy.linalg.solve_discrete_are(A_aug, B_aug, Q, R)
    assert np.allclose(d.P_reg, P, rtol=1e-6, atol=1e-6 * np.abs(P).max())
    K = np.linalg.solve(R + B_aug.T @ P @ B_aug, B_aug.T @ P @ A_aug)
    assert np.allclose(d.K, K, rtol=1e-6, atol=1e-9 * np.abs(K).max())
    # Estimator: a-priori covariance and predictor gain L = A P C^T (C P C^T + V)^-1.
    C, W, V = d.model.C, d.weights.Q_w, d.weights.Q_v
    Pe = scipy.linalg.solve_discrete_are(d.A_d.T, C.T, W, V)
    assert np.allclose(d.P_est, Pe, rtol=1e-6, atol=1e-9 * np.abs(Pe).max())
    assert np.allclose(d.L, d.A_d @ Pe @ C.T @ np.linalg.inv(C @ Pe @ C.T + V), rtol=1e-6,
                       atol=1e-9)


def test_g_b_only_rescales_the_input_weight(params, designs):
    """The G_B trick (eq. 6.13-6.15) is a conditioning device: the design equals one on the
    unscaled plant with Q_u / G_B^2."""
    import control
    d = designs["lqg"]
    n, p = 8, 5
    A_aug = np.block([[d.A_d, np.zeros((n, p))], [-d.Ts * d.model.C, np.eye(p)]])
    B_aug = np.vstack([d.B_d, np.zeros((p, 5))])
    K, _, _ = control.dlqr(A_aug, B_aug, scipy.linalg.block_diag(d.weights.Q_x, d.weights.Q_I),
                           d.weights.Q_u / d.G_B**2)
    assert np.allclose(-K, d.C_lqg, rtol=1e-5, atol=1e-6 * np.abs(d.C_lqg).max())


@pytest.mark.parametrize("name", ["lqg", "lqg-pendulum", "lqg-bot"])
def test_closed_loops_are_stable(designs, name):
    d = designs[name]
    assert np.all(np.abs(d.poles_cl) < 1.0)
    assert np.all(np.abs(d.poles_reg) < 1.0) and np.all(np.abs(d.poles_est) < 1.0)
    # separation principle: the closed loop's poles are the regulator's and the estimator's
    remaining = list(np.concatenate([d.poles_reg, d.poles_est]))
    assert len(remaining) == len(d.poles_cl)
    for z in d.poles_cl:
        j = int(np.argmin([abs(z - w) for w in remaining]))
        assert abs(z - remaining.pop(j)) < 1e-6


def test_pid_closed_loop_is_stable(params):
    pid = PIDSet.for_params(params)
    A, B, C, D = pid.state_space()
    lm = linearize(params)
    A_d, B_d = lqg.c2d_zoh(lm.A, lm.B, pid.Ts)
    poles = lqg.closed_loop_poles(A_d, B_d, lm.C, A, B, C, D)
    assert np.max(np.abs(poles)) < 1.0


def test_split_controller_is_stable_on_the_full_plant(params, designs):
    rt = registry.build("lqg-split", params)
    lm = linearize(params)
    A_d, B_d = lqg.c2d_zoh(lm.A, lm.B, 0.01)
    poles = lqg.closed_loop_poles(A_d, B_d, lm.C, rt.A, rt.B, rt.C, rt.D)
    assert np.max(np.abs(poles)) < 1.0


def test_runtime_controller_equals_the_state_space_form_step_by_step(designs):
    """Our pure step() against python-control simulating (A_lqg, B_lqg, C_lqg, D_lqg)."""
    import control
    d = designs["lqg"]
    rt = lqg.runtime(d, mixer=Mixer(0.0, 0.0))
    rng = np.random.default_rng(0)
    v = rng.normal(size=(300, 10)) * np.r_[0, 0, 0.1, 0.3, 0.3, 0.02, 0.02, 0.1, 0.3, 0.3]
    z = rt.initial_state()
    ours = []
    for k in range(v.shape[0]):
        z, u = rt.step(z, v[k, :5], v[k, 5:])
        ours.append(u)
    sys = control.ss(d.A_lqg, d.B_lqg, d.C_lqg, d.D_lqg, d.Ts)
    resp = control.forced_response(sys, U=v.T)
    assert np.allclose(np.array(ours), resp.outputs.T, rtol=1e-10, atol=1e-6)


def test_pid_runtime_equals_its_state_space_at_zero_yaw(params):
    import control
    pid = PIDSet.for_params(params)
    A, B, C, D = pid.state_space()
    rng = np.random.default_rng(1)
    v = rng.normal(size=(200, 10)) * 0.05
    v[:, 5 + Output.PSI] = 0.0  # yaw 0: robot frame = earth frame
    z = pid.initial_state()
    ours = []
    for k in range(v.shape[0]):
        z, u = pid.step(z, v[k, :5], v[k, 5:])
        ours.append(u)
    resp = control.forced_response(control.ss(A, B, C, D, pid.Ts), U=v.T)
    assert np.allclose(np.array(ours), resp.outputs.T, rtol=1e-10, atol=1e-6)


@pytest.mark.parametrize("method", ["forward-euler", "backward-euler", "tustin"])
@pytest.mark.parametrize("omega", [0.3, 1.0, 3.0])
def test_pid_discretisation_matches_the_continuous_pid_at_low_frequency(method, omega):
    """Drive the pitch loop with a sinusoidal error; its steady response matches
    P + I/s + D N s/(s + N) at s = j omega."""
    pid = PIDSet(thesis_gains(), discretization=method)
    T = pid.Ts
    n = int(round(40 * 2 * math.pi / omega / T))
    t = np.arange(n) * T
    e = np.sin(omega * t)
    z = pid.initial_state()
    u = np.empty(n)
    for k in range(n):
        y = np.zeros(5)
        y[Output.THETA] = -e[k]  # error = ref - y = e
        z, U_cmd = pid.step(z, np.zeros(5), y)
        u[k] = U_cmd[Input.THETA]
    g = thesis_gains().pitch
    s = 1j * omega
    Cs = g.P + g.I / s + g.D * g.N * s / (s + g.N)
    tail = slice(n // 2, n)
    # least-squares fit of the steady response (integrator offset included)
    basis = np.column_stack([np.sin(omega * t[tail]), np.cos(omega * t[tail]),
                             np.ones(n - n // 2)])
    a, b, _ = np.linalg.lstsq(basis, u[tail], rcond=None)[0]
    measured = a + 1j * b  # u = Re(C e^{j w t} / j) for e = sin
    assert abs(measured - Cs) / abs(Cs) < 0.01 * max(1.0, omega)


def test_pid_anti_windup_clamps_the_integrator(params):
    wind = PIDSet.for_params(params, anti_windup="clamp")
    free = PIDSet.for_params(params)
    y = np.zeros(5)
    y[Output.THETA] = -0.5  # a huge pitch error: the loop saturates
    zw, zf = wind.initial_state(), free.initial_state()
    for _ in range(200):
        zw, _ = wind.step(zw, np.zeros(5), y)
        zf, _ = free.step(zf, np.zeros(5), y)
    assert zf[2] > 10 * max(zw[2], 1.0)  # pitch integrator: index 2 (loop 1, x_i)


# ------------------------------------------------------------------ weights
def test_presets_hold_the_thesis_weights():
    full = preset_data("lqg")
    assert full["Q_I"] == [800.0, 800.0, 500.0, 60000.0, 60000.0]  # eq. 6.16 (model notes 3.1)
    assert full["Q_x"][2] == pytest.approx(1800 / math.pi**2)  # eq. 6.17
    assert full["Q_w"] == [0.2] * 5 + [25.0] * 3  # eq. 6.19 (model notes 3.2)
    assert full["Q_v"] == [10.0, 10.0, 100.0, 100.0, 100.0]  # eq. 6.20
    pen = preset_data("lqg-pendulum")
    # eq. 7.18 (model notes 3.3)
    assert pen["Q_w"] + pen["Q_v"] == [0.2, 0.2, 25.0, 25.0, 100.0, 100.0]
    assert pen["Q_I"] == [8500.0, 8500.0]
    bot = preset_data("lqg-bot")
    assert bot["Q_x"][0] == pytest.approx(1800 / math.pi**2)  # eq. 7.25, model notes 3.4
    assert thesis_gains().pitch.P == 48000 and thesis_gains().x.I == 380000  # Tables 5.1, 5.2


def test_weights_round_trip_through_toml(tmp_path, params):
    lm = linearize(params)
    w = lqg.weights_for(lm)
    f = tmp_path / "w.toml"
    f.write_text(w.to_toml("lqg"))
    w2 = LQGWeights.from_mapping(read_toml(f), 8, 5, 5)
    for k in ("Q_x", "Q_u", "Q_I", "Q_w", "Q_v"):
        assert np.array_equal(getattr(w, k), getattr(w2, k))


def _with(key, value):
    d = preset_data("lqg")
    d = {k: v for k, v in d.items() if k != "controller"}
    d[key] = value
    return d


@pytest.mark.parametrize("data,words", [
    (_with("Q_x", [120, 120, float("nan"), 500, 500, 25, 25, 0]),
     "Q_x has entries that are not finite"),
    (_with("Q_u", [1, 1, -1, 1, 1]), "Q_u must be positive definite"),
    (_with("Q_v", [10, 10, 0, 100, 100]), "Q_v must be positive definite"),
    (_with("Q_w", [0.2] * 5 + [25, -25, 25]), "Q_w must be positive semi-definite"),
    (_with("Q_I", [800, 800, 500]), "Q_I must have 5 diagonal entries"),
    (_with("Q_u", [[1, 2], [3, 4]]), "Q_u must be 5x5"),
    (_with("Q_x", np.triu(np.ones((8, 8))).tolist()), "Q_x is not symmetric"),
    (_with("Q_u", "abc"), "Q_u must be a list"),
    ({"Q_x": [1] * 8}, "missing"),
    (_with("Q_z", [1]), "unknown weight keys: Q_z"),
    (_with("Q_I", [800, 800, 0, 60000, 60000]), "not detectable"),
    (_with("Q_w", [0, 0, 0.2, 0, 0, 0, 0, 25]), "not stabilisable"),
])
def test_bad_weights_are_refused_with_the_matrix_and_reason(params, data, words):
    with pytest.raises(ValueError, match=words):
        lqg.design(params, "lqg", data)


def test_a_toml_that_does_not_parse_is_refused(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("Q_x = [1, 2,\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        read_toml(f)


@pytest.mark.parametrize("gains,words", [
    ({"roll": {"P": -1, "I": 0, "D": 0, "N": 16}}, "negative"),
    ({n: {"P": 1, "I": 1, "D": 1, "N": 300} for n in LOOPS}, "unstable"),
    ({n: {"P": float("nan"), "I": 1, "D": 1, "N": 16} for n in LOOPS}, "not finite"),
])
def test_bad_pid_gains_are_refused(gains, words):
    full = {n: {"P": 1.0, "I": 1.0, "D": 0.0, "N": 16.0} for n in LOOPS}
    full.update(gains)
    with pytest.raises(ValueError, match=words):
        PIDGains.from_mapping(full)
    with pytest.raises(ValueError, match="missing the pitch loop"):
        PIDGains.from_mapping({"roll": {"P": 1.0, "I": 1.0, "D": 0.0, "N": 16.0}})


# ------------------------------------------------------------------ step tests
@pytest.fixture(scope="module")
def step_results(params):
    return {(c, ax): run_step_test(c, ax, params)
            for c in ("pid", "lqg", "lqg-split", "lqg-pendulum-openloop") for ax in ("x", "y")}


@pytest.mark.parametrize("controller", ["pid", "lqg", "lqg-split", "lqg-pendulum-openloop"])
@pytest.mark.parametrize("axis", ["x", "y"])
def test_step_tests_keep_the_mast_up_and_track(step_results, controller, axis):
    r = step_results[(controller, axis)]
    m = r.metrics
    assert r.status == "ok"
    vel = r.y[:, Output.XDOT if axis == "x" else Output.YDOT]
    assert abs(vel[r.t.searchsorted(10.5)] - 0.35) < 0.05 * 0.35  # tracking before the stop
    assert abs(vel[-1]) < 0.05 * 0.35  # stopped at the end
    assert m["rise_s"] is not None and 0.1 < m["rise_s"] < 3.0
    assert m["stop_s"] is not None and m["stop_s"] < 3.0
    assert 0.1 < m["peak_accel_deg"] < 5.0 and 0.1 < m["peak_stop_deg"] < 5.0
    assert m["reject_accel_s"] is not None and m["reject_accel_s"] < 9.0
    other = r.y[:, Output.YDOT if axis == "x" else Output.XDOT]
    assert np.abs(other).max() < 0.02  # the other axis stays (almost) still


@pytest.mark.parametrize("controller", ["pid", "lqg", "lqg-pendulum-openloop"])
def test_x_and_y_step_tests_mirror_each_other(step_results, controller):
    """The robot is 4-fold symmetric up to second-order terms (see test_dynamics): the x and y
    step tests agree within 2 % (5 % for the rejection times, which are crossings of a slow
    tail at 1 % of the peak and so amplify small differences)."""
    mx, my = step_results[(controller, "x")].metrics, step_results[(controller, "y")].metrics
    for k in ("rise_s", "stop_s", "peak_accel_deg", "peak_stop_deg"):
        assert mx[k] == pytest.approx(my[k], rel=0.02, abs=0.02), k
    for k in ("reject_accel_s", "reject_stop_s"):
        assert mx[k] == pytest.approx(my[k], rel=0.05), k


def test_split_design_is_asymmetric_only_through_its_printed_q_v(params, step_results):
    """Eq. 7.25 weights ydot's measurement noise 10x xdot's; with Q_v made symmetric the split
    controller's x and y step tests mirror each other too."""
    mx = step_results[("lqg-split", "x")].metrics
    my = step_results[("lqg-split", "y")].metrics
    assert abs(mx["rise_s"] - my["rise_s"]) > 0.05  # visibly different as printed
    bot = preset_data("lqg-bot")
    bot["Q_v"] = [10.0, 100.0, 100.0]
    pen = lqg.design(params, "lqg-pendulum")
    rt = lqg.runtime(pen, lqg.design(params, "lqg-bot", bot), name="lqg-split",
                     mixer=Mixer.for_params(params))
    res = {ax: run_step_test(rt, ax, params).metrics for ax in ("x", "y")}
    assert res["x"]["rise_s"] == pytest.approx(res["y"]["rise_s"], rel=0.02, abs=0.02)
    assert res["x"]["peak_accel_deg"] == pytest.approx(res["y"]["peak_accel_deg"], rel=0.02)


def test_lqg_rejects_faster_and_smaller_than_pid_when_accelerating(step_results):
    """The thesis's qualitative finding (6.3.1), reproduced in simulation."""
    p, q = step_results[("pid", "x")].metrics, step_results[("lqg", "x")].metrics
    assert q["reject_accel_s"] < p["reject_accel_s"]
    assert q["peak_accel_deg"] < p["peak_accel_deg"]
    assert q["rise_s"] > p["rise_s"]  # the cart accelerates more slowly


# ------------------------------------------------------------------ bumpless switching
@pytest.mark.parametrize("first,second", [("lqg", "pid"), ("pid", "lqg"), ("lqg", "lqg-split")])
def test_switching_controllers_is_bumpless(params, first, second):
    from rada_model.names import State
    c1, c2 = registry.build(first, params), registry.build(second, params)
    loop = ClosedLoop(c1, Simulator(params))
    sim = loop.plant
    refs = np.zeros(5)
    refs[Output.XDOT] = 0.2
    for _k in range(300):
        prev_u = loop.step(refs).U
    x_hat = np.array([sim.state[State.PHI], sim.state[State.THETA], sim.state[State.PSI],
                      sim.state[State.XDOT], sim.state[State.YDOT], sim.state[State.PHIDOT],
                      sim.state[State.THETADOT], sim.state[State.PSIDOT]])
    y = sim.y
    z2 = c2.bumpless_state(x_hat, prev_u, refs, y)
    _, u_new = c2.step(z2, refs, y)
    scale = np.abs(prev_u) + 100.0
    assert np.all(np.abs(u_new - prev_u) < 0.02 * scale)
    fresh = c2.initial_state()
    _, u_cold = c2.step(fresh, refs, y)
    assert np.abs(u_cold - prev_u).max() > np.abs(u_new - prev_u).max()


# ------------------------------------------------------------------ C++ export
@pytest.mark.skipif(shutil.which("g++") is None, reason="needs g++")
def test_cpp_header_compiles_and_matches_python(tmp_path, designs):
    """The exported header is C++17 (rada::lqg::step) and C99 (rada_lqg_step), both strict-clean,
    and both step like the Python runtime."""
    d = designs["lqg"]
    rt = lqg.runtime(d, mixer=Mixer(0.0, 0.0))
    hdr = cpp_header("lqg", d.A_lqg, d.B_lqg, d.C_lqg, d.D_lqg, d.Ts, d.states, d.inputs,
                     d.outputs)
    (tmp_path / "lqg.hpp").write_text(hdr)
    rng = np.random.default_rng(2)
    v = rng.normal(size=(50, 10)) * 0.1
    table = "{" + ",".join("{" + ",".join(f"{a:.17g}" for a in row) + "}" for row in v) + "}"
    src = ['#include "lqg.hpp"', "#include <cstdio>", "int main() {",
           "  double x[rada::lqg::n_states] = {0}; double U[5];",
           "  const double v[][10] = " + table + ";",
           "  for (int k = 0; k < 50; ++k) { rada::lqg::step(x, v[k], U);",
           '    for (int i = 0; i < 5; ++i) std::printf("%.17g\\n", U[i]); }', "}"]
    (tmp_path / "main.cpp").write_text("\n".join(src))
    c_src = ['#include "lqg.hpp"', "#include <stdio.h>", "int main(void) {",
             "  double x[rada_lqg_n_states] = {0}; double U[rada_lqg_n_outputs]; int k, i;",
             "  static const double v[][rada_lqg_n_inputs] = " + table + ";",
             "  for (k = 0; k < 50; ++k) { rada_lqg_step(x, v[k], U);",
             '    for (i = 0; i < 5; ++i) printf("%.17g\\n", U[i]); }',
             "  return rada_lqg_Ts == 0.01 ? 0 : 1;", "}"]
    (tmp_path / "main.c").write_text("\n".join(c_src))
    z = rt.initial_state()
    ours = []
    for k in range(50):
        z, u = rt.step(z, v[k, :5], v[k, 5:])
        ours.append(u)

    def run(exe: str) -> np.ndarray:
        out = subprocess.run([str(tmp_path / exe)], capture_output=True, text=True, check=True)
        return np.array(out.stdout.split(), dtype=float).reshape(50, 5)

    subprocess.run(["g++", "-std=c++17", "-O1", "-Wall", "-Wextra", "-Werror", "-o",
                    str(tmp_path / "m"), str(tmp_path / "main.cpp")], check=True, cwd=tmp_path)
    cpp = run("m")
    assert np.allclose(cpp, np.array(ours), rtol=1e-9, atol=1e-6)
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("C++ header checked; no C compiler (cc) for the C99 half")
    subprocess.run([cc, "-std=c99", "-pedantic", "-O1", "-Wall", "-Wextra", "-Werror", "-o",
                    str(tmp_path / "mc"), str(tmp_path / "main.c")], check=True, cwd=tmp_path)
    np.testing.assert_array_equal(run("mc"), cpp)  # the same arithmetic, bit for bit


def test_a_target_of_zero_is_refused_it_would_divide_a_relative_residual():
    from controllers.targets import parse_targets
    with pytest.raises(ValueError, match="lqg.stop_s must be a positive number"):
        parse_targets({"lqg": {"rise_s": 1.5, "stop_s": 0.0}}, "t.toml")
