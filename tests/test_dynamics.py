"""The nonlinear model against physics: energy, an independent Lagrangian, virtual work, the
robot's 4-fold symmetry, the motor fixed point, and the actuator edges."""

import math

import numpy as np
import pytest

from rada_model import dynamics as dyn
from rada_model import energy
from rada_model.kinematics import a_pe, mast_top, rot_ep
from rada_model.names import N_ACT, N_STATE, Actuator, State

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure

Q_IDX = [State.PHI, State.THETA, State.PSI, State.X, State.Y]
QD_IDX = [State.PHIDOT, State.THETADOT, State.PSIDOT, State.XDOT, State.YDOT]


def free_motion_pack(p):
    """Packed parameters with wheel forces, propeller forces and friction removed."""
    pk = dyn.pack(p)
    for k in (dyn.Packed.W_GAIN, dyn.Packed.K_T, dyn.Packed.K_D, dyn.Packed.DELTA_T,
              dyn.Packed.MU_RX, dyn.Packed.MU_RY, dyn.Packed.MU_RPSI, dyn.Packed.OVALITY):
        pk[k] = 0.0
    return dyn.derive_packed(pk)


def integrate(s, a, pk, t_end, h):
    s = s.copy()
    work = np.zeros((5, N_STATE))
    n = round(t_end / h)
    dyn.advance(s, a, pk, 0.0, t_end, n, dyn.Integrator.RK4, work)
    return s


def swinging_state():
    """All five degrees of freedom moving, the mast hanging (so 10 s of motion stays regular)."""
    s = np.zeros(N_STATE)
    s[State.PHI], s[State.THETA], s[State.PSI] = math.pi - 0.35, 0.25, 0.3
    s[State.PHIDOT], s[State.THETADOT], s[State.PSIDOT] = 0.4, -0.3, 0.8
    s[State.XDOT], s[State.YDOT] = 0.3, -0.2
    return s


@pytest.mark.parametrize("offsets", [(0.0, 0.0), (0.02, -0.015)])
def test_energy_is_conserved_in_free_motion(params, offsets):
    p = params.replace(x_cm=offsets[0], y_cm=offsets[1])
    pk = free_motion_pack(p)
    s0 = swinging_state()
    a = np.zeros(N_ACT)
    e0 = energy.total(s0, p)
    scale = energy.kinetic(s0, p) + abs(energy.potential(s0, p))
    s = s0
    drift = 0.0
    for _ in range(10):  # 10 s in 1 s pieces, checking along the way
        s = integrate(s, a, pk, 1.0, 1e-4)
        drift = max(drift, abs(energy.total(s, p) - e0) / scale)
        assert abs(s[State.THETA]) < 1.2  # regular motion, away from the Euler singularity
    assert drift < 1e-6
    # The motion was not trivial: energy moved between kinetic and potential.
    assert abs(energy.kinetic(s, p) - energy.kinetic(s0, p)) > 1e-3 * scale


def test_energy_is_not_conserved_when_friction_is_on(params):
    """The same check catches dissipation: with rolling resistance on, energy must fall."""
    pk = free_motion_pack(params)
    pk[dyn.Packed.MU_RX] = pk[dyn.Packed.MU_RY] = 0.1014
    s0 = swinging_state()
    s = integrate(s0, np.zeros(N_ACT), pk, 1.0, 1e-4)
    assert energy.total(s, params) < energy.total(s0, params) - 1e-2


def lagrangian_accel(s, p, h=1e-6):
    """Accelerations from the Euler-Lagrange equations of eq. 3.14 and 3.16, by finite
    differences of the energies (independent of the kernel's projected Newton-Euler form)."""
    q, qd = s[Q_IDX], s[QD_IDX]
    M = energy.mass_matrix(q, p)
    Mdot = np.zeros((5, 5))
    dT = np.zeros(5)
    dV = np.zeros(5)
    for k in range(5):
        e = np.zeros(5)
        e[k] = h
        Mp, Mm = energy.mass_matrix(q + e, p), energy.mass_matrix(q - e, p)
        Mdot += (Mp - Mm) / (2 * h) * qd[k]
        dT[k] = 0.5 * qd @ ((Mp - Mm) / (2 * h)) @ qd
        sp, sm = s.copy(), s.copy()
        sp[Q_IDX[k]] += h
        sm[Q_IDX[k]] -= h
        dV[k] = (energy.potential(sp, p) - energy.potential(sm, p)) / (2 * h)
    return np.linalg.solve(M, dT - dV - Mdot @ qd)


def test_kernel_equals_the_lagrangian_of_eq_3_14_and_3_16(params):
    p = params.replace(x_cm=0.03, y_cm=-0.02)
    pk = free_motion_pack(p)
    rng = np.random.default_rng(11)
    for _ in range(20):
        s = np.zeros(N_STATE)
        s[Q_IDX] = rng.uniform(-0.6, 0.6, 5)
        s[QD_IDX] = rng.uniform(-1.5, 1.5, 5)
        ds = np.empty(N_STATE)
        dyn.deriv(0.0, s, np.zeros(N_ACT), pk, ds)
        ref = lagrangian_accel(s, p)
        assert np.allclose(ds[QD_IDX], ref, rtol=1e-6, atol=1e-6 * np.abs(ref).max())


def test_propeller_forces_do_the_virtual_work_of_the_mast_top(params):
    """Generalised forces of f_x, f_y are the transpose of the Jacobian of the point they act at
    (eq. 3.18, docs/model-notes.md 1.3): M (qdd_with - qdd_without) = J_top^T L_EP [f_x, f_y, 0]."""
    p = params
    rng = np.random.default_rng(5)
    pk_free = free_motion_pack(p)
    pk_prop = pk_free.copy()
    pk_prop[dyn.Packed.K_T] = p.K_T
    for _ in range(10):
        s = np.zeros(N_STATE)
        s[Q_IDX] = rng.uniform(-0.5, 0.5, 5)
        s[[State.OMEGA1, State.OMEGA2, State.OMEGA3, State.OMEGA4]] = rng.uniform(300, 900, 4)
        d_free, d_prop = np.empty(N_STATE), np.empty(N_STATE)
        dyn.deriv(0.0, s, np.zeros(N_ACT), pk_free, d_free)
        dyn.deriv(0.0, s, np.zeros(N_ACT), pk_prop, d_prop)
        M = energy.mass_matrix(s[Q_IDX], p)
        Q = M @ (d_prop[QD_IDX] - d_free[QD_IDX])
        w1, w2, w3, w4 = s[[State.OMEGA1, State.OMEGA2, State.OMEGA3, State.OMEGA4]]
        f_body = np.array([p.K_T * (w3**2 - w1**2), p.K_T * (w4**2 - w2**2), 0.0])
        F = rot_ep(*s[[State.PHI, State.THETA, State.PSI]]) @ f_body
        J = np.zeros((3, 5))
        for k in range(5):
            e = np.zeros(5)
            e[k] = 1e-6
            def top(q):
                return mast_top(q[0], q[1], q[2], q[3], q[4], p.h_top)

            J[:, k] = (top(s[Q_IDX] + e) - top(s[Q_IDX] - e)) / 2e-6
        assert np.allclose(Q, J.T @ F, rtol=1e-6, atol=1e-9)


def test_positive_pitch_tilts_the_top_toward_minus_x_and_gravity_pulls_it_further(params):
    s = dyn.equilibrium_state(params)
    s[State.THETA] = 0.05
    top = mast_top(0.0, 0.05, 0.0, 0.0, 0.0, params.l)
    assert top[0] < 0 and top[2] < 0  # toward -x, and up (z is down)
    ds = dyn.derivative(0.0, s, dyn.nominal_input(params), params)
    assert ds[State.THETADOT] > 0  # the inverted pendulum falls further


# ------------------------------------------------------------------ 4-fold symmetry
def euler_zyx(R):
    """(phi, theta, psi) of L_EP = Rz(psi) Ry(theta) Rx(phi)."""
    return (math.atan2(R[2, 1], R[2, 2]), -math.asin(np.clip(R[2, 0], -1, 1)),
            math.atan2(R[1, 0], R[0, 0]))


RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # x -> y


def rotate_quarter(s):
    """The robot turned a quarter turn about z and relabelled (its body looks the same): world
    vectors rotate x -> y, the mast's attitude is conjugated, propellers and wheels shift by one
    label (1 -> 2 -> 3 -> 4 -> 1 for propellers; wheel 1 -> 4 -> 3 -> 2 -> 1)."""
    out = s.copy()
    R = rot_ep(s[State.PHI], s[State.THETA], s[State.PSI])
    Rn = RZ90 @ R @ RZ90.T
    phi, th, psi = euler_zyx(Rn)
    out[State.PHI], out[State.THETA], out[State.PSI] = phi, th, s[State.PSI] + (psi - s[State.PSI])
    # Angular velocity: body rates rotate with the relabelled body frame.
    w_body = a_pe(s[State.PHI], s[State.THETA]) @ s[[State.PHIDOT, State.THETADOT, State.PSIDOT]]
    w_new = RZ90 @ w_body
    out[[State.PHIDOT, State.THETADOT, State.PSIDOT]] = np.linalg.solve(a_pe(phi, th), w_new)
    out[[State.X, State.Y]] = RZ90[:2, :2] @ s[[State.X, State.Y]]
    out[[State.XDOT, State.YDOT]] = RZ90[:2, :2] @ s[[State.XDOT, State.YDOT]]
    w = s[[State.OMEGA1, State.OMEGA2, State.OMEGA3, State.OMEGA4]]
    out[[State.OMEGA1, State.OMEGA2, State.OMEGA3, State.OMEGA4]] = [w[3], w[0], w[1], w[2]]
    al = s[[State.ALPHA1, State.ALPHA2, State.ALPHA3, State.ALPHA4]]
    out[[State.ALPHA1, State.ALPHA2, State.ALPHA3, State.ALPHA4]] = [al[1], al[2], al[3], al[0]]
    return out


def rotate_quarter_input(a):
    out = a.copy()
    u = a[[Actuator.U1, Actuator.U2, Actuator.U3, Actuator.U4]]
    out[[Actuator.U1, Actuator.U2, Actuator.U3, Actuator.U4]] = [u[3], u[0], u[1], u[2]]
    uw = a[[Actuator.UW1, Actuator.UW2, Actuator.UW3, Actuator.UW4]]
    out[[Actuator.UW1, Actuator.UW2, Actuator.UW3, Actuator.UW4]] = [uw[1], uw[2], uw[3], uw[0]]
    return out


def random_motion(rng, p, scale=1.0):
    s = dyn.equilibrium_state(p)
    s[[State.PHI, State.THETA]] = scale * rng.uniform(-0.1, 0.1, 2)
    s[[State.PHIDOT, State.THETADOT, State.PSIDOT]] = scale * rng.uniform(-0.3, 0.3, 3)
    s[[State.XDOT, State.YDOT]] = scale * rng.uniform(-0.3, 0.3, 2)
    s[[State.OMEGA1, State.OMEGA2, State.OMEGA3, State.OMEGA4]] *= (
        1.0 + scale * rng.uniform(-0.1, 0.1, 4))
    a = dyn.nominal_input(p)
    a[[Actuator.U1, Actuator.U2, Actuator.U3, Actuator.U4]] += scale * rng.uniform(-2000, 2000, 4)
    # Wheels well outside the dead zone (so a flipped command shows), not scaled.
    a[[Actuator.UW1, Actuator.UW2, Actuator.UW3, Actuator.UW4]] = [-15000.0, 12000.0, 9000.0,
                                                                   -11000.0]
    return s, a


OBSERVED = [State.PHI, State.THETA, State.X, State.Y, State.XDOT, State.YDOT]


def quarter_turn_mismatch(p, scale, seed=2, t_end=0.3, flip_wheel=False):
    """(largest mismatch of the quarter-turned motions, largest excursion) after t_end."""
    rng = np.random.default_rng(seed)
    s, a = random_motion(rng, p, scale)
    pk = dyn.pack(p)
    a2 = rotate_quarter_input(a)
    if flip_wheel:
        a2[Actuator.UW2] *= -1.0
    s1 = integrate(s, a, pk, t_end, 1e-3)
    s2 = integrate(rotate_quarter(s), a2, pk, t_end, 1e-3)
    return (np.abs(rotate_quarter(s1)[OBSERVED] - s2[OBSERVED]).max(),
            np.abs(s1[OBSERVED] - s[OBSERVED]).max())


@pytest.mark.parametrize("delta_T", ["thesis", 0.0])
def test_x_and_y_mirror_each_other_to_second_order(params, delta_T):
    """The robot is 4-fold symmetric (wheels, propellers, their drag torques, friction, dead
    zone): a quarter-turned, relabelled motion is the same motion quarter-turned, exactly to
    first order. Two second-order effects break it: the gimbal (pitch axis on the cart, roll on
    the mast, eq. 2.1) is not symmetric under a quarter turn (its effect here is third order),
    and the thesis's delta_T term (eq. 3.32-3.33) multiplies a velocity by (w3 - w1) with one
    sign on both sides of the mast (second order). So the mismatch falls at least four-fold when
    the motion halves, and is small."""
    p = params if delta_T == "thesis" else params.replace(delta_T=0.0)
    (m1, x1), (m2, x2) = quarter_turn_mismatch(p, 1.0), quarter_turn_mismatch(p, 0.5)
    assert x1 > 0.05 and x2 > 0.02
    assert m1 / m2 > 3.5
    if delta_T == "thesis":
        assert m1 / m2 < 4.5  # second order: the delta_T term
    assert m1 < 0.01 * x1


def test_a_wrong_wheel_sign_would_break_the_symmetry(params):
    """The symmetry check can fail: with one wheel command flipped the mismatch does not shrink
    faster than the motion and is large."""
    (m1, x1), (m2, _) = (quarter_turn_mismatch(params, 1.0, flip_wheel=True),
                         quarter_turn_mismatch(params, 0.5, flip_wheel=True))
    assert m1 / m2 < 2.5
    assert m1 > 0.05 * x1


# ------------------------------------------------------------------ actuators
@pytest.mark.parametrize("u", [2000.0, 8000.0, 14494.27, 22000.0, 30000.0])
def test_eq_3_29_is_the_fixed_point_of_eq_3_28(params, u):
    pk = dyn.pack(params)
    w = dyn.omega_steady(u, params.V_quad, pk)
    assert w > 0
    s = np.zeros(N_STATE)
    s[[State.OMEGA1, State.OMEGA2, State.OMEGA3, State.OMEGA4]] = w
    a = dyn.nominal_input(params, [u, u, u, u, 0, 0, 0, 0])
    ds = np.empty(N_STATE)
    dyn.deriv(0.0, s, a, pk, ds)
    assert np.all(np.abs(ds[[State.OMEGA1, State.OMEGA2, State.OMEGA3, State.OMEGA4]])
                  < 1e-9 * w / params.tau)
    # And it attracts: slightly off, the speed returns with time constant about tau.
    s[State.OMEGA1] = 1.1 * w
    dyn.deriv(0.0, s, a, pk, ds)
    assert ds[State.OMEGA1] < 0


def test_a_command_below_the_friction_current_gives_no_speed(params):
    pk = dyn.pack(params)
    u_min = params.i_f * params.R_m * params.u_max / params.V_quad  # torque balance at rest
    assert dyn.omega_steady(0.99 * u_min, params.V_quad, pk) == 0.0
    assert dyn.omega_steady(1.01 * u_min, params.V_quad, pk) > 0.0


def test_saturation_and_dead_zone_edges(params):
    pd = params.u_dead
    assert dyn.dead_zone(pd, pd) == 0.0 and dyn.dead_zone(-pd, pd) == 0.0
    assert dyn.dead_zone(pd + 1.0, pd) == 1.0 and dyn.dead_zone(-pd - 1.0, pd) == -1.0
    assert dyn.saturate(70000.0, -65535.0, 65535.0) == 65535.0
    assert dyn.saturate(-70000.0, -65535.0, 65535.0) == -65535.0
    assert dyn.saturate(-5.0, 0.0, 30000.0) == 0.0

    def xdd(uw):
        s = dyn.equilibrium_state(params)
        a = dyn.nominal_input(params, [params.u_nom] * 4 + [-uw, 0.0, uw, 0.0])
        return dyn.derivative(0.0, s, a, params)[State.XDOT]

    assert abs(xdd(pd)) < 1e-12  # inside the dead zone: no force (rounding aside)
    assert xdd(pd + 100.0) > 1e-4
    assert xdd(65535.0) == xdd(90000.0)  # saturated
    assert xdd(65535.0) > xdd(60000.0)

    def thdd(u1):
        s = dyn.equilibrium_state(params)
        s[[State.OMEGA1, State.OMEGA2, State.OMEGA3, State.OMEGA4]] = 0.0
        a = dyn.nominal_input(params, [u1, 0, 0, 0, 0, 0, 0, 0])
        return dyn.derivative(0.0, s, a, params)[State.OMEGA1]

    assert thdd(30000.0) == thdd(45000.0) and thdd(-100.0) == thdd(0.0)


def test_smooth_sign_is_eq_3_27(params):
    for v in (-0.2, -0.01, 0.0, 0.003, 0.05):
        assert dyn.smooth_sign(v, 100.0) == pytest.approx(
            np.sign(v) * (1 - math.exp(-100.0 * abs(v))), abs=1e-15)


def test_nan_state_and_input_are_refused_by_name(params):
    s = dyn.equilibrium_state(params)
    s[State.THETADOT] = math.nan
    with pytest.raises(ValueError, match="thetadot"):
        dyn.derivative(0.0, s, dyn.nominal_input(params), params)
    a = dyn.nominal_input(params)
    a[Actuator.V_BAT] = math.inf
    with pytest.raises(ValueError, match="V_bat"):
        dyn.derivative(0.0, dyn.equilibrium_state(params), a, params)
    with pytest.raises(ValueError, match="18 entries"):
        dyn.derivative(0.0, np.zeros(5), a, params)


def test_plugs_into_python_control_nlsys(params):
    """The derivative has python-control's updfcn signature and runs inside control.nlsys."""
    import control
    sys = control.nlsys(lambda t, x, u, prm: dyn.derivative(t, x, u, params), None,
                        states=N_STATE, inputs=N_ACT, outputs=N_STATE)
    s0 = dyn.equilibrium_state(params)
    s0[State.THETA] = 0.01
    a = dyn.nominal_input(params)
    resp = control.input_output_response(sys, [0.0, 0.1], np.tile(a[:, None], (1, 2)), s0,
                                         solve_ivp_kwargs={"rtol": 1e-10, "atol": 1e-12})
    ours = integrate(s0, a, dyn.pack(params), 0.1, 1e-4)
    assert np.allclose(resp.states[:, -1], ours, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("method, order", [("rk4", 4), ("ssprk43", 3), ("rk2", 2), ("euler", 1)])
def test_each_integrator_converges_at_its_order(params, method, order):
    """Halving the step divides the error by 2^order (0.3 s of the swinging free motion against
    RK4 at 1e-5 s): catches a wrong stage coefficient, which drops the order."""
    pk, a = free_motion_pack(params), np.zeros(N_ACT)
    s0 = swinging_state()
    exact = integrate(s0, a, pk, 0.3, 1e-5)
    code = dyn.method_code(method)

    def err(h):
        s, work = s0.copy(), np.zeros((5, N_STATE))
        dyn.advance(s, a, pk, 0.0, 0.3, round(0.3 / h), code, work)
        return np.abs(s - exact).max()

    ratio = err(0.01) / err(0.005)
    assert 2 ** order * 0.8 < ratio < 2 ** order * 1.25


@pytest.mark.parametrize("method", list(dyn.Integrator))
def test_a_block_of_lanes_integrates_each_lane_as_the_plant_alone_to_the_bit(params, method):
    """``plant_period_lanes`` on a block whose lanes hold different robots (ovality, traction,
    slew, lags and a bending mast among them, each lane a different mix), three periods of new
    commands: every
    lane's state and mechanisms' state equal ``plant_period``'s on that lane alone, bit for
    bit, whatever its neighbours."""
    robots = [params, params.replace(wheel_ovality=0.3), params.replace(wheel_traction=3.0),
              params.replace(wheel_slew=50.0, mast_flex_hz=8.0, propeller_lag=0.02,
                             wheel_lag=0.03)]
    rng = np.random.default_rng(int(method))
    L = dyn.LANES
    block = np.zeros(dyn.BLOCK_SIZE)
    rows = block.reshape(-1, L)  # a view: row i, lane lane
    aux = np.zeros((L, dyn.N_AUX))
    scratch = np.zeros((L, dyn.LANE_SCRATCH))
    for trial in range(len(robots)):
        lanes = [robots[(trial + lane) % len(robots)] for lane in range(L)]
        s0 = [dyn.equilibrium_state(p) + 0.05 * rng.standard_normal(N_STATE) for p in lanes]
        a0 = [dyn.nominal_input(p) + 0.05 * rng.standard_normal(N_ACT) for p in lanes]
        rows[dyn.Row.S:dyn.Row.S + N_STATE] = np.array(s0).T
        rows[dyn.Row.A:dyn.Row.A + N_ACT] = np.array(a0).T
        rows[dyn.Row.P:dyn.Row.P + dyn.N_PACKED] = np.array([dyn.pack(p) for p in lanes]).T
        steps = np.zeros((3, L, N_ACT))  # new motor commands every period, past the dead zone
        steps[:, :, :Actuator.UW1] = rng.uniform(-3000.0, 3000.0, (3, L, 4))
        steps[:, :, Actuator.UW1:Actuator.V_QUAD] = rng.uniform(-20000.0, 20000.0, (3, L, 4))
        aux[:] = 0.0
        for k in range(3):
            given = np.array(a0).T + steps[k].T
            rows[dyn.Row.A:dyn.Row.A + N_ACT] = given
            dyn.plant_period_lanes(block, aux, 0.01, 2, method, scratch)
            assert np.array_equal(rows[dyn.Row.A:dyn.Row.A + N_ACT], given)  # left as given
        for lane, p in enumerate(lanes):
            s, a_aux = s0[lane].copy(), np.zeros(dyn.N_AUX)
            work, held = np.zeros((5, N_STATE)), np.zeros(N_ACT)
            for k in range(3):
                dyn.plant_period(s, a_aux, a0[lane] + steps[k, lane], dyn.pack(p), 0.0, 0.01, 2,
                                 method, work, held)
            got = rows[dyn.Row.S:dyn.Row.S + N_STATE, lane]
            assert np.array_equal(s, got), (trial, lane, np.abs(s - got).max())
            assert np.array_equal(a_aux, aux[lane]), (trial, lane)
