r"""The nonlinear RADA model of thesis chapter 3: state derivative as a pure function.

``derivative(t, s, a, params) -> sdot`` is python-control's ``updfcn`` order. ``s`` is the
simulator state of ``rada_model.names.State`` (18), ``a`` the actuator input of
``names.Actuator`` (12): the eight raw motor commands (after mixing), both battery voltages and
two external torques. The body is the Lagrangian of eq. 3.14-3.23 in generalised coordinates
``(phi, theta, psi, x, y)``; the actuators are the saturation, dead zone, propeller motor speeds,
thrust and drag, and wheel forces of chapter 3 (the equations: :func:`derivative`).

The kernels are compiled with numba, so that a closed loop runs far faster than real time and
a batch of rollouts runs on every core (``prange``; the figures: ``docs/measurements.md``),
while the physics stays in this one readable Python file; ``tests/test_dynamics.py`` holds it
against an independent Lagrangian built from the energies of eq. 3.14 and 3.16.

Each physics function reads its state, inputs and parameters through a lane address
(:func:`_at`), so that the same code serves one plain vector (:func:`deriv`,
:func:`plant_period`: the console's simulator) and a block of ``LANES`` rollouts laid out
lanes innermost (:func:`deriv_lanes`, :func:`advance_lanes`, :func:`plant_period_lanes`: the
compiled batch), where the compiler turns the arithmetic into one vector instruction for four
rollouts; the sines, cosines and exponentials (no vector library here) are taken lane by lane
beforehand. Both give the same bits.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np
from numba import njit

from rada_model.names import N_ACT, N_STATE, Actuator, State
from rada_model.parameters import Params


class Packed(IntEnum):
    """Layout of the packed parameter vector the compiled kernels read (internal)."""

    M_P = 0
    M_C = 1
    J_ZZ_R = 2
    J_XX = 3
    J_YY = 4
    J_ZZ = 5
    X_CM = 6
    Y_CM = 7
    L_P = 8
    G = 9
    H_TOP = 10
    K_T = 11
    K_D = 12
    DELTA_T = 13
    TAU = 14
    J_R = 15
    K_Q = 16
    R_M = 17
    I_F = 18
    U_MAX = 19
    W_GAIN = 20
    R_W = 21
    A_H = 22
    U_WG = 23
    K_G = 24
    K_VW = 25
    R_R = 26
    MU_RX = 27
    MU_RY = 28
    MU_RPSI = 29
    M_TOT = 30
    C_T = 31
    U_W_MAX = 32
    U_DEAD = 33
    OVALITY = 34
    K_V = 35
    # Coefficients derived from the above once per parameter set (``derive_packed``), so that
    # the derivative does no divisions by parameters (about 9 % of a rollout's time).
    C_WU = 36  # wheel force per (V_bat x effective command): gain r_w a_H / u_wg (eq. 3.25)
    C_WV = 37  # wheel force per rim speed: gain K_g / K_Vw (eq. 3.25)
    C_FRIC = 38  # i_f / (K_Q J_r) (eq. 3.28)
    C_DRAG = 39  # K_d / J_r
    C_IN = 40  # 1 / (u_max J_r R_m K_Q): input term per V_quad x command
    INV_TAU = 41
    INV_RW = 42
    INV_MT = 43  # 1 / M_tot
    KD_H = 44  # K_d / h_top (drag torque as a force at the mast top, eq. 3.32-3.33)
    G_TOT = 45  # M_tot g (normal force of the rolling resistance, eq. 3.26)
    # The candidate mechanisms (Params.MECHANISMS; 0 is off), then whether any of those that
    # act once per period is on (``plant_period``).
    WHEEL_SLEW = 46
    WHEEL_TRACTION = 47
    WHEEL_LAG = 48
    PROP_LAG = 49
    FLEX_W = 50  # 2 pi mast_flex_hz [rad/s]
    FLEX_Z = 51
    PERIOD_MECH = 52  # 1.0 if wheel_slew, wheel_lag, propeller_lag or mast_flex_hz is on


class Aux(IntEnum):
    """Layout of the per-period mechanisms' own state (``plant_period``; internal)."""

    INIT = 0  # 0 until the first period has set the rest
    WHEEL_CMD = 1  # 1..4: the commands the wheels' slew limit last let through
    WHEEL_LAG = 5  # 5..8: the lagged wheel commands
    PROP_LAG = 9  # 9..12: the lagged propeller commands
    TOP_PHI = 13  # the mast top's roll, roll rate, pitch, pitch rate (bending mode)
    TOP_PHIDOT = 14
    TOP_THETA = 15
    TOP_THETADOT = 16


N_AUX = max(Aux) + 1


N_PACKED = len(Packed)

# Floating-point licence for the hot kernels: reciprocals for divisions (``arcp``: a division by
# a constant becomes a multiplication), zeros of either sign alike (``nsz``), approximate library
# functions allowed (``afn``). Never the no-NaN/no-inf assumptions (a diverging state must stay
# visible to the simulator's check), and never contraction into fused multiply-adds: which
# products the compiler fuses depends on the code around a kernel, and numba's cache holds each
# kernel optimised again inside its caller, so a run compiled afresh and the same run loaded
# from the cache could differ in the last bits; each rollout's result must be one number
# wherever and however it runs (docs/measurements.md).
FAST = {"arcp", "nsz", "afn"}

# Lane addresses. A kernel reads a state, an input or a parameter set either from a plain vector
# or from one lane of a block of rollouts integrated side by side (``advance_lanes``), whose rows
# are ``LANES`` wide with the lanes innermost, so that the same arithmetic on four rollouts is one
# AVX2 instruction. ``(row, stride, lane)`` names the vector: entry ``i`` is at
# ``(row + i) * stride + lane``; a plain vector is ``PLAIN``.
LANES = 4
PLAIN = (0, 1, 0)


@njit(cache=True, inline="always")
def _at(x, ln, i):
    """Entry ``i`` of the vector at lane address ``ln`` in ``x``."""
    return x[(ln[0] + i) * ln[1] + ln[2]]


@njit(cache=True, inline="always")
def _put(x, ln, i, v):
    """Set entry ``i`` of the vector at lane address ``ln`` in ``x`` to ``v``."""
    x[(ln[0] + i) * ln[1] + ln[2]] = v


def pack(p: Params) -> np.ndarray:
    """The packed float64 parameter vector of ``p`` (derived quantities computed once)."""
    v = np.empty(N_PACKED)
    v[Packed.M_P], v[Packed.M_C], v[Packed.J_ZZ_R] = p.M_p, p.M_c, p.J_zz_R
    v[Packed.J_XX], v[Packed.J_YY], v[Packed.J_ZZ] = p.J_xx, p.J_yy, p.J_zz
    v[Packed.X_CM], v[Packed.Y_CM], v[Packed.L_P], v[Packed.G], v[Packed.H_TOP] = (
        p.x_cm, p.y_cm, p.l_p, p.g, p.h_top)
    v[Packed.K_T], v[Packed.K_D], v[Packed.DELTA_T] = p.K_T, p.K_d, p.delta_T
    v[Packed.TAU], v[Packed.J_R], v[Packed.K_Q], v[Packed.R_M], v[Packed.I_F], v[Packed.U_MAX] = (
        p.tau, p.J_r, p.K_Q, p.R_m, p.i_f, p.u_max)
    (v[Packed.W_GAIN], v[Packed.R_W], v[Packed.A_H], v[Packed.U_WG], v[Packed.K_G],
     v[Packed.K_VW]) = (p.wheel_force_gain, p.r_w, p.a_H, p.u_wg, p.K_g, p.K_Vw)
    v[Packed.R_R], v[Packed.MU_RX], v[Packed.MU_RY], v[Packed.MU_RPSI], v[Packed.M_TOT] = (
        p.R_r, p.mu_rx, p.mu_ry, p.mu_rpsi, p.M_tot)
    v[Packed.C_T], v[Packed.U_W_MAX], v[Packed.U_DEAD], v[Packed.OVALITY], v[Packed.K_V] = (
        p.C_t, p.u_w_max, p.u_dead, p.wheel_ovality, p.K_V)
    v[Packed.WHEEL_SLEW], v[Packed.WHEEL_TRACTION], v[Packed.WHEEL_LAG], v[Packed.PROP_LAG] = (
        p.wheel_slew, p.wheel_traction, p.wheel_lag, p.propeller_lag)
    v[Packed.FLEX_W], v[Packed.FLEX_Z] = 2.0 * np.pi * p.mast_flex_hz, p.mast_flex_damping
    return derive_packed(v)


def derive_packed(v: np.ndarray) -> np.ndarray:
    """Fill the derived coefficients of a packed vector from its base entries (in place; call
    it again after changing a base entry)."""
    v[Packed.C_WU] = v[Packed.W_GAIN] * v[Packed.R_W] * v[Packed.A_H] / v[Packed.U_WG]
    v[Packed.C_WV] = v[Packed.W_GAIN] * v[Packed.K_G] / v[Packed.K_VW]
    v[Packed.C_FRIC] = v[Packed.I_F] / (v[Packed.K_Q] * v[Packed.J_R])
    v[Packed.C_DRAG] = v[Packed.K_D] / v[Packed.J_R]
    v[Packed.C_IN] = 1.0 / (v[Packed.U_MAX] * v[Packed.J_R] * v[Packed.R_M] * v[Packed.K_Q])
    v[Packed.INV_TAU] = 1.0 / v[Packed.TAU]
    v[Packed.INV_RW] = 1.0 / v[Packed.R_W]
    v[Packed.INV_MT] = 1.0 / v[Packed.M_TOT]
    v[Packed.KD_H] = v[Packed.K_D] / v[Packed.H_TOP]
    v[Packed.G_TOT] = v[Packed.M_TOT] * v[Packed.G]
    v[Packed.PERIOD_MECH] = float(v[Packed.WHEEL_SLEW] > 0.0 or v[Packed.WHEEL_LAG] > 0.0
                                  or v[Packed.PROP_LAG] > 0.0 or v[Packed.FLEX_W] > 0.0)
    return v


# ---------------------------------------------------------------------------- actuators
@njit(cache=True, inline="always")
def smooth_sign(v: float, c_t: float) -> float:
    """Eq. 3.27: ``sign(v) (1 - exp(-C_t |v|))``. Past ``C_t |v| = 40`` the exponential is
    below half an ulp of 1, so the result is exactly +-1 and the exp is skipped."""
    x = c_t * v
    if x > 40.0:
        return 1.0
    if x < -40.0:
        return -1.0
    if v > 0.0:
        return 1.0 - np.exp(-x)
    if v < 0.0:
        return -(1.0 - np.exp(x))
    return 0.0


@njit(cache=True, inline="always")
def saturate(u: float, lo: float, hi: float) -> float:
    """Eq. 3.34-3.35."""
    if u < lo:
        return lo
    if u > hi:
        return hi
    return u


@njit(cache=True, inline="always")
def dead_zone(u: float, u_dead: float) -> float:
    """Eq. 3.36: the H-bridge does not switch on within +-u_dead."""
    if u > u_dead:
        return u - u_dead
    if u < -u_dead:
        return u + u_dead
    return 0.0


@njit(cache=True)
def omega_steady(u: float, v_quad: float, pk: np.ndarray) -> float:
    """Eq. 3.29: the propeller speed at which eq. 3.28 is at rest (0 if the command cannot
    overcome the friction current).

    Solved from eq. 3.28 itself: its input term divides by K_Q where the printed eq. 3.29 has
    K_V; the thesis's K_V and K_Q are the same number (Table 4.4), so the two agree there.
    """
    k_v = pk[Packed.K_V]
    a = 1.0 / (pk[Packed.R_M] * k_v * pk[Packed.K_Q])
    c = pk[Packed.I_F] / pk[Packed.K_Q] - v_quad * u / (pk[Packed.U_MAX] * pk[Packed.R_M]
                                                        * pk[Packed.K_Q])
    if c >= 0.0:
        return 0.0
    return (-a + np.sqrt(a * a - 4.0 * pk[Packed.K_D] * c)) / (2.0 * pk[Packed.K_D])


# ---------------------------------------------------------------------------- body dynamics
@njit(cache=True)
def body_accel(s, w1, w2, w3, w4, fw1, fw2, fw3, fw4, s_x, s_y, s_psi, tau_phi, tau_theta,
               pk, out):
    """Generalised accelerations (phidd, thetadd, psidd, xdd, ydd) into ``out[0:5]``.

    ``w1..w4`` are the propeller speeds, ``fw1..fw4`` the wheel forces of eq. 3.25, ``s_x, s_y,
    s_psi`` the (smooth or disturbance-input) signs of the rolling-resistance velocities.
    """
    cf, sf, ct, st, cp, sp = _trig(s, PLAIN)
    out[0], out[1], out[2], out[3], out[4] = _body_accel(
        s, PLAIN, cf, sf, ct, st, cp, sp, w1, w2, w3, w4, fw1, fw2, fw3, fw4, s_x, s_y, s_psi,
        tau_phi, tau_theta, pk, PLAIN)


@njit(cache=True, inline="always")
def _trig(s, sl):
    """Cosine and sine of roll, pitch and yaw of the state at ``sl``: (cf, sf, ct, st, cp, sp)."""
    phi, th, psi = _at(s, sl, State.PHI), _at(s, sl, State.THETA), _at(s, sl, State.PSI)
    return np.cos(phi), np.sin(phi), np.cos(th), np.sin(th), np.cos(psi), np.sin(psi)


@njit(cache=True, fastmath=FAST, inline="always")
def _body_accel(s, sl, cf, sf, ct, st, cp, sp, w1, w2, w3, w4, fw1, fw2, fw3, fw4, s_x, s_y,
                s_psi, tau_phi, tau_theta, pk, pl):
    """``body_accel`` of the state at lane address ``sl`` and the parameters at ``pl``, the
    sines and cosines of phi, theta, psi given; returns the five accelerations."""
    phd, thd = _at(s, sl, State.PHIDOT), _at(s, sl, State.THETADOT)
    psd = _at(s, sl, State.PSIDOT)
    xd, yd = _at(s, sl, State.XDOT), _at(s, sl, State.YDOT)
    mp, jxx = _at(pk, pl, Packed.M_P), _at(pk, pl, Packed.J_XX)
    jyy, jzz = _at(pk, pl, Packed.J_YY), _at(pk, pl, Packed.J_ZZ)
    cx, cy, cz = _at(pk, pl, Packed.X_CM), _at(pk, pl, Packed.Y_CM), -_at(pk, pl, Packed.L_P)
    h = _at(pk, pl, Packed.H_TOP)

    # Rows 0 and 1 of L_EP (eq. 2.1): earth x and y axes seen in the body frame.
    ex0, ex1, ex2 = ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp
    ey0, ey1, ey2 = ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp
    # Columns of A_PE (eq. 2.5); the psi column is also earth z (gravity) in the body frame.
    a_th1, a_th2 = cf, -sf
    ap0, ap1, ap2 = -st, sf * ct, cf * ct

    # Body-frame centre-of-mass velocity per unit rate: u_j = A_j x c (columns of R^T Jv).
    uf0, uf1, uf2 = 0.0, -cz, cy
    ut0, ut1, ut2 = a_th1 * cz - a_th2 * cy, a_th2 * cx, -a_th1 * cx
    up0, up1, up2 = ap1 * cz - ap2 * cy, ap2 * cx - ap0 * cz, ap0 * cy - ap1 * cx

    # Body angular velocity and d/dt(A_PE) Theta_dot.
    p = phd - st * psd
    q = cf * thd + sf * ct * psd
    r = -sf * thd + cf * ct * psd
    al0 = -ct * thd * psd
    al1 = -sf * phd * thd + cf * ct * phd * psd - sf * st * thd * psd
    al2 = -cf * phd * thd - sf * ct * phd * psd - cf * st * thd * psd
    # beta = alpha x c + omega x (omega x c): centre-of-mass acceleration bias, body frame.
    wc0, wc1, wc2 = q * cz - r * cy, r * cx - p * cz, p * cy - q * cx
    be0 = al1 * cz - al2 * cy + q * wc2 - r * wc1
    be1 = al2 * cx - al0 * cz + r * wc0 - p * wc2
    be2 = al0 * cy - al1 * cx + p * wc1 - q * wc0
    # rho = J alpha + omega x (J omega): rotational bias, body frame.
    jw0, jw1, jw2 = jxx * p, jyy * q, jzz * r
    rh0 = jxx * al0 + q * jw2 - r * jw1
    rh1 = jyy * al1 + r * jw0 - p * jw2
    rh2 = jzz * al2 + p * jw1 - q * jw0

    # Mass matrix (eq. 3.23), Theta block and Theta-X coupling.
    m00 = mp * (uf0 * uf0 + uf1 * uf1 + uf2 * uf2) + jxx
    m01 = mp * (uf0 * ut0 + uf1 * ut1 + uf2 * ut2)
    m02 = mp * (uf0 * up0 + uf1 * up1 + uf2 * up2) + jxx * ap0
    m11 = mp * (ut0 * ut0 + ut1 * ut1 + ut2 * ut2) + jyy * a_th1 * a_th1 + jzz * a_th2 * a_th2
    m12 = mp * (ut0 * up0 + ut1 * up1 + ut2 * up2) + jyy * a_th1 * ap1 + jzz * a_th2 * ap2
    m22 = (mp * (up0 * up0 + up1 * up1 + up2 * up2) + jxx * ap0 * ap0 + jyy * ap1 * ap1
           + jzz * ap2 * ap2 + _at(pk, pl, Packed.J_ZZ_R))
    c0x = mp * (uf0 * ex0 + uf1 * ex1 + uf2 * ex2)
    c1x = mp * (ut0 * ex0 + ut1 * ex1 + ut2 * ex2)
    c2x = mp * (up0 * ex0 + up1 * ex1 + up2 * ex2)
    c0y = mp * (uf0 * ey0 + uf1 * ey1 + uf2 * ey2)
    c1y = mp * (ut0 * ey0 + ut1 * ey1 + ut2 * ey2)
    c2y = mp * (up0 * ey0 + up1 * ey1 + up2 * ey2)

    # Right-hand side: gravity - bias + generalised forces.
    mpg = mp * _at(pk, pl, Packed.G)
    f0 = mpg * (uf0 * ap0 + uf1 * ap1 + uf2 * ap2) - mp * (uf0 * be0 + uf1 * be1 + uf2 * be2) - rh0
    f1 = (mpg * (ut0 * ap0 + ut1 * ap1 + ut2 * ap2) - mp * (ut0 * be0 + ut1 * be1 + ut2 * be2)
          - (a_th1 * rh1 + a_th2 * rh2))
    f2 = (mpg * (up0 * ap0 + up1 * ap1 + up2 * ap2) - mp * (up0 * be0 + up1 * be1 + up2 * be2)
          - (ap0 * rh0 + ap1 * rh1 + ap2 * rh2))
    fx = -mp * (ex0 * be0 + ex1 * be1 + ex2 * be2)
    fy = -mp * (ey0 * be0 + ey1 * be1 + ey2 * be2)

    # Propeller forces (eq. 3.32-3.33), body frame, at h = l + l_mot along body -z.
    rxd = cp * xd + sp * yd  # robot-frame velocity, L_RE X_dot
    ryd = -sp * xd + cp * yd
    kt, dt_ = _at(pk, pl, Packed.K_T), _at(pk, pl, Packed.DELTA_T)
    w1s, w2s, w3s, w4s = w1 * abs(w1), w2 * abs(w2), w3 * abs(w3), w4 * abs(w4)
    kdh = _at(pk, pl, Packed.KD_H)
    fpx = kt * (w3s - w1s) + dt_ * (h * q - rxd) * (w3 - w1) + kdh * (w4s - w2s)
    fpy = kt * (w4s - w2s) + dt_ * (h * p + ryd) * (w4 - w2) - kdh * (w3s - w1s)
    # Q = Jtop^T (L_EP f): torque e_top x f = (h f_y, -h f_x, 0) projected on A_PE's columns.
    tq0, tq1 = h * fpy, -h * fpx
    f0 += tq0 + tau_phi
    f1 += a_th1 * tq1 + tau_theta
    f2 += ap0 * tq0 + ap1 * tq1
    # Earth-frame force: L_EP [f_x, f_y, 0]; row 0 of L_EP is (ex0, ex1, ex2) etc.
    fx += ex0 * fpx + ex1 * fpy
    fy += ey0 * fpx + ey1 * fpy

    # Wheels and rolling resistance (eq. 3.18 second row, eq. 3.25-3.26), robot frame.
    g_tot = _at(pk, pl, Packed.G_TOT)
    frx = -fw1 + fw3 - _at(pk, pl, Packed.MU_RX) * g_tot * s_x
    fry = fw2 - fw4 - _at(pk, pl, Packed.MU_RY) * g_tot * s_y
    fx += cp * frx - sp * fry
    fy += sp * frx + cp * fry
    f2 += (-_at(pk, pl, Packed.R_R) * (fw1 + fw2 + fw3 + fw4)
           - _at(pk, pl, Packed.MU_RPSI) * _at(pk, pl, Packed.R_R) * g_tot / 4.0 * s_psi)

    # Solve [[Mtt, C], [C^T, mt I]] qdd = f by the Schur complement on the 3x3 angle block.
    ix = _at(pk, pl, Packed.INV_MT)
    s00 = m00 - (c0x * c0x + c0y * c0y) * ix
    s01 = m01 - (c0x * c1x + c0y * c1y) * ix
    s02 = m02 - (c0x * c2x + c0y * c2y) * ix
    s11 = m11 - (c1x * c1x + c1y * c1y) * ix
    s12 = m12 - (c1x * c2x + c1y * c2y) * ix
    s22 = m22 - (c2x * c2x + c2y * c2y) * ix
    g0 = f0 - (c0x * fx + c0y * fy) * ix
    g1 = f1 - (c1x * fx + c1y * fy) * ix
    g2 = f2 - (c2x * fx + c2y * fy) * ix
    # 3x3 symmetric solve by cofactors.
    k00 = s11 * s22 - s12 * s12
    k01 = s02 * s12 - s01 * s22
    k02 = s01 * s12 - s02 * s11
    k11 = s00 * s22 - s02 * s02
    k12 = s01 * s02 - s00 * s12
    k22 = s00 * s11 - s01 * s01
    det = s00 * k00 + s01 * k01 + s02 * k02
    idet = 1.0 / det
    a0 = (k00 * g0 + k01 * g1 + k02 * g2) * idet
    a1 = (k01 * g0 + k11 * g1 + k12 * g2) * idet
    a2 = (k02 * g0 + k12 * g1 + k22 * g2) * idet
    return (a0, a1, a2, (fx - c0x * a0 - c1x * a1 - c2x * a2) * ix,
            (fy - c0y * a0 - c1y * a1 - c2y * a2) * ix)


@njit(cache=True, inline="always")
def rim_speeds(rxd, ryd, psidot, pk, pl):
    """Rim speeds of the four wheels (eq. 3.25, docs/model-notes.md 1.4) from the robot-frame
    velocity and yaw rate (``pl``: the parameters' lane address, ``PLAIN`` for a vector)."""
    rp = _at(pk, pl, Packed.R_R) * psidot
    return -rxd - rp, ryd - rp, rxd - rp, -ryd - rp


@njit(cache=True, inline="always")
def wheel_force(u_out, v, v_bat, pk, pl):
    """Eq. 3.25 (docs/model-notes.md 1.4): force of one wheel from its effective command and rim
    speed (``pl`` as for :func:`rim_speeds`)."""
    return _at(pk, pl, Packed.C_WU) * v_bat * u_out - _at(pk, pl, Packed.C_WV) * v


@njit(cache=True, inline="always")
def _signs(s, sl, pk, pl, cp, sp):
    """The derivative's other library calls, apart so that a block's lanes can make them one
    by one (``deriv_lanes``): the smooth signs of eq. 3.27 of the robot-frame velocity, the yaw
    rate and the four propeller speeds, and the wheel-ovality sines at twice each wheel's angle
    (0 where the ovality is off)."""
    c_t = _at(pk, pl, Packed.C_T)
    xd, yd = _at(s, sl, State.XDOT), _at(s, sl, State.YDOT)
    rxd = cp * xd + sp * yd  # robot-frame velocity, as _deriv_rest has it (the same bits)
    ryd = -sp * xd + cp * yd
    n1 = n2 = n3 = n4 = 0.0
    if _at(pk, pl, Packed.OVALITY) != 0.0:
        half_pi = 0.5 * np.pi
        n1 = np.sin(2.0 * _at(s, sl, State.ALPHA1))
        n2 = np.sin(2.0 * _at(s, sl, State.ALPHA2) + half_pi)
        n3 = np.sin(2.0 * _at(s, sl, State.ALPHA3) + 2.0 * half_pi)
        n4 = np.sin(2.0 * _at(s, sl, State.ALPHA4) + 3.0 * half_pi)
    return (smooth_sign(rxd, c_t), smooth_sign(ryd, c_t),
            smooth_sign(_at(s, sl, State.PSIDOT), c_t),
            smooth_sign(_at(s, sl, State.OMEGA1), c_t), smooth_sign(_at(s, sl, State.OMEGA2), c_t),
            smooth_sign(_at(s, sl, State.OMEGA3), c_t), smooth_sign(_at(s, sl, State.OMEGA4), c_t),
            n1, n2, n3, n4)


@njit(cache=True, fastmath=FAST, inline="always")
def _deriv_rest(s, sl, a, al, pk, pl, ds, dl, tr, g):
    """The derivative of the state at ``sl`` under the input at ``al`` into ``ds`` at ``dl``,
    from its sines and cosines ``tr`` (:func:`_trig`) and its signs and ovality sines ``g``
    (:func:`_signs`): arithmetic and comparisons only, so that it vectorises across lanes."""
    cf, sf, ct, st, cp, sp = tr
    u_max = _at(pk, pl, Packed.U_MAX)
    uwm, udz = _at(pk, pl, Packed.U_W_MAX), _at(pk, pl, Packed.U_DEAD)
    v_bat = _at(a, al, Actuator.V_BAT)
    xd, yd = _at(s, sl, State.XDOT), _at(s, sl, State.YDOT)
    rxd = cp * xd + sp * yd  # robot-frame velocity, L_RE X_dot
    ryd = -sp * xd + cp * yd
    v1, v2, v3, v4 = rim_speeds(rxd, ryd, _at(s, sl, State.PSIDOT), pk, pl)
    fw1 = wheel_force(dead_zone(saturate(_at(a, al, Actuator.UW1), -uwm, uwm), udz), v1, v_bat,
                      pk, pl)
    fw2 = wheel_force(dead_zone(saturate(_at(a, al, Actuator.UW2), -uwm, uwm), udz), v2, v_bat,
                      pk, pl)
    fw3 = wheel_force(dead_zone(saturate(_at(a, al, Actuator.UW3), -uwm, uwm), udz), v3, v_bat,
                      pk, pl)
    fw4 = wheel_force(dead_zone(saturate(_at(a, al, Actuator.UW4), -uwm, uwm), udz), v4, v_bat,
                      pk, pl)
    ov = _at(pk, pl, Packed.OVALITY)
    if ov != 0.0:
        fw1 += ov * g[7]
        fw2 += ov * g[8]
        fw3 += ov * g[9]
        fw4 += ov * g[10]
    grip = _at(pk, pl, Packed.WHEEL_TRACTION)
    if grip > 0.0:  # mechanism: a wheel slips beyond its traction
        fw1 = saturate(fw1, -grip, grip)
        fw2 = saturate(fw2, -grip, grip)
        fw3 = saturate(fw3, -grip, grip)
        fw4 = saturate(fw4, -grip, grip)
    q = _body_accel(s, sl, cf, sf, ct, st, cp, sp,
                    _at(s, sl, State.OMEGA1), _at(s, sl, State.OMEGA2),
                    _at(s, sl, State.OMEGA3), _at(s, sl, State.OMEGA4),
                    fw1, fw2, fw3, fw4, g[0], g[1], g[2],
                    _at(a, al, Actuator.TAU_PHI), _at(a, al, Actuator.TAU_THETA), pk, pl)
    for i in range(5):
        _put(ds, dl, i, _at(s, sl, 5 + i))
        _put(ds, dl, 5 + i, q[i])
    # Propeller motors, eq. 3.28 with J_r = tau / (K_V K_Q R_m) (eq. 4.7).
    k_fric = _at(pk, pl, Packed.C_FRIC)
    k_drag = _at(pk, pl, Packed.C_DRAG)
    k_in = _at(a, al, Actuator.V_QUAD) * _at(pk, pl, Packed.C_IN)
    inv_tau = _at(pk, pl, Packed.INV_TAU)
    for i in range(4):
        w = _at(s, sl, State.OMEGA1 + i)
        u = saturate(_at(a, al, Actuator.U1 + i), 0.0, u_max)
        _put(ds, dl, State.OMEGA1 + i,
             -inv_tau * w - k_drag * w * abs(w) - k_fric * g[3 + i] + k_in * u)
    inv_rw = _at(pk, pl, Packed.INV_RW)
    _put(ds, dl, State.ALPHA1, v1 * inv_rw)
    _put(ds, dl, State.ALPHA2, v2 * inv_rw)
    _put(ds, dl, State.ALPHA3, v3 * inv_rw)
    _put(ds, dl, State.ALPHA4, v4 * inv_rw)


@njit(cache=True, fastmath=FAST)
def deriv(t, s, a, pk, ds):
    """Full-model state derivative into ``ds`` (see module docstring)."""
    tr = _trig(s, PLAIN)
    _deriv_rest(s, PLAIN, a, PLAIN, pk, PLAIN, ds, PLAIN, tr,
                _signs(s, PLAIN, pk, PLAIN, tr[4], tr[5]))


N_TRIG = 6
"""Values :func:`_trig` returns."""
N_SIGNS = 11
"""Values :func:`_signs` returns."""


class Row(IntEnum):
    """Rows of a block (``advance_lanes``; internal): ``LANES`` values each, one per rollout,
    in one flat array so that every offset is a constant and the compiler sees the rows apart."""

    X = 0  # the state a derivative is taken of
    D = X + N_STATE  # its derivative
    A = D + N_STATE  # the inputs held over the period
    P = A + N_ACT  # the packed parameters
    T = P + N_PACKED  # cf, sf, ct, st, cp, sp (_trig)
    G = T + N_TRIG  # the smooth signs and the ovality sines (_signs)
    S = G + N_SIGNS  # the state being integrated
    K1 = S + N_STATE  # RK4's earlier stages' derivatives (RK2 keeps its first too)
    K2 = K1 + N_STATE
    K3 = K2 + N_STATE
    END = K3 + N_STATE


BLOCK_SIZE = int(Row.END) * LANES
"""Length of a block's flat array."""
LANE_SCRATCH = N_STATE + 2 * N_ACT + N_PACKED + 4
"""Length of a lane's scratch row for :func:`plant_period_lanes`."""


@njit(cache=True, inline="always")
def lane_set(B, row, lane, v):
    """Lane ``lane`` of block ``B``'s rows from ``row`` on set to the vector ``v``."""
    for i in range(v.shape[0]):
        B[(row + i) * LANES + lane] = v[i]


@njit(cache=True, inline="always")
def lane_get(B, row, lane, out):
    """Lane ``lane`` of block ``B``'s rows from ``row`` on into the vector ``out``; returns it."""
    for i in range(out.shape[0]):
        out[i] = B[(row + i) * LANES + lane]
    return out


@njit(cache=True, fastmath=FAST, error_model="numpy")
def deriv_lanes(B):
    """:func:`deriv` of the ``LANES`` states in block ``B``'s rows ``X`` under its inputs ``A``
    and parameters ``P``, into its rows ``D``: the library calls lane by lane (rows ``T`` and
    ``G``), then the arithmetic of :func:`_deriv_rest` on all lanes at once, which the
    compiler vectorises (each lane's result is the same to the bit as :func:`deriv`'s)."""
    for lane in range(LANES):
        xl = (Row.X, LANES, lane)
        tr = _trig(B, xl)
        for i in range(N_TRIG):
            B[(Row.T + i) * LANES + lane] = tr[i]
    for lane in range(LANES):
        xl, pl = (Row.X, LANES, lane), (Row.P, LANES, lane)
        g = _signs(B, xl, B, pl, B[(Row.T + 4) * LANES + lane], B[(Row.T + 5) * LANES + lane])
        for i in range(N_SIGNS):
            B[(Row.G + i) * LANES + lane] = g[i]
    for lane in range(LANES):
        t0 = Row.T * LANES + lane
        g0 = Row.G * LANES + lane
        tr = (B[t0], B[t0 + LANES], B[t0 + 2 * LANES], B[t0 + 3 * LANES], B[t0 + 4 * LANES],
              B[t0 + 5 * LANES])
        g = (B[g0], B[g0 + LANES], B[g0 + 2 * LANES], B[g0 + 3 * LANES], B[g0 + 4 * LANES],
             B[g0 + 5 * LANES], B[g0 + 6 * LANES], B[g0 + 7 * LANES], B[g0 + 8 * LANES],
             B[g0 + 9 * LANES], B[g0 + 10 * LANES])
        _deriv_rest(B, (Row.X, LANES, lane), B, (Row.A, LANES, lane), B, (Row.P, LANES, lane),
                    B, (Row.D, LANES, lane), tr, g)


# ---------------------------------------------------------------------------- integrators
class Integrator(IntEnum):
    """The fixed-step integrators of :func:`advance` (``SimConfig.integrator`` names them)."""

    RK4 = 0
    """Classical fourth-order Runge-Kutta."""
    RK2 = 1
    """Explicit midpoint rule."""
    EULER = 2
    """Forward Euler."""
    SSPRK43 = 3
    """Four-stage third-order strong-stability-preserving Runge-Kutta, SSPRK(4,3)."""


INTEGRATORS = ("rk4", "ssprk43", "rk2", "euler")
"""The integrator names a ``SimConfig`` accepts (``Integrator`` members, lower case)."""


@njit(cache=True, fastmath=FAST)
def advance(s, a, pk, t, dt, nsub, method, work):
    """Integrate ``s`` in place over ``dt`` with ``nsub`` fixed steps, input ``a`` held (ZOH).

    ``method`` is an :class:`Integrator`; ``SSPRK43`` is the four-stage
    third-order strong-stability-preserving Runge-Kutta method SSPRK(4,3) (Kraaijevanger 1991;
    Spiteri & Ruuth 2002): as many derivatives as RK4 but a real stability interval of 5.15
    against RK4's 2.79, so one 10 ms step stays stable on the stiff yaw rolling resistance
    (eigenvalue -426 1/s at rest, ``bench/sim_speed.py``). ``work`` is a (5, N_STATE) scratch
    array.
    """
    n = s.shape[0]
    h = dt / nsub
    k1, k2, k3, k4, tmp = work[0], work[1], work[2], work[3], work[4]
    for j in range(nsub):
        tj = t + j * h
        deriv(tj, s, a, pk, k1)
        if method == Integrator.SSPRK43:
            # y1 = u + h/2 f(u); y2 = y1 + h/2 f(y1); y3 = 2/3 u + 1/3 (y2 + h/2 f(y2));
            # u+ = y3 + h/2 f(y3)
            for i in range(n):
                tmp[i] = s[i] + 0.5 * h * k1[i]
            deriv(tj + 0.5 * h, tmp, a, pk, k2)
            for i in range(n):
                tmp[i] += 0.5 * h * k2[i]
            deriv(tj + h, tmp, a, pk, k3)
            for i in range(n):
                tmp[i] = (2.0 * s[i] + tmp[i] + 0.5 * h * k3[i]) / 3.0
            deriv(tj + 0.5 * h, tmp, a, pk, k4)
            for i in range(n):
                s[i] = tmp[i] + 0.5 * h * k4[i]
            continue
        if method == Integrator.EULER:
            for i in range(n):
                s[i] += h * k1[i]
            continue
        for i in range(n):
            tmp[i] = s[i] + 0.5 * h * k1[i]
        deriv(tj + 0.5 * h, tmp, a, pk, k2)
        if method == Integrator.RK2:
            for i in range(n):
                s[i] += h * k2[i]
            continue
        for i in range(n):
            tmp[i] = s[i] + 0.5 * h * k2[i]
        deriv(tj + 0.5 * h, tmp, a, pk, k3)
        for i in range(n):
            tmp[i] = s[i] + h * k3[i]
        deriv(tj + h, tmp, a, pk, k4)
        for i in range(n):
            s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@njit(cache=True, fastmath=FAST, inline="always")
def _keep_and_step(B, keep, c):
    """An RK stage of a block: its derivative kept in rows from ``keep``, and the next stage's
    state ``S + c D`` into rows ``X``."""
    x, d, s = Row.X * LANES, Row.D * LANES, Row.S * LANES
    for i in range(N_STATE * LANES):
        B[keep + i] = B[d + i]
        B[x + i] = B[s + i] + c * B[d + i]


@njit(cache=True, fastmath=FAST, error_model="numpy")
def advance_lanes(B, dt, nsub, method):
    """:func:`advance` of the ``LANES`` states in block ``B``'s rows ``S``, inputs ``A`` held:
    the same stages in the same order, each on all lanes at once (each lane's result is
    :func:`advance`'s to the bit)."""
    n = N_STATE * LANES
    x, d, s = Row.X * LANES, Row.D * LANES, Row.S * LANES
    k1, k2, k3 = Row.K1 * LANES, Row.K2 * LANES, Row.K3 * LANES
    h = dt / nsub
    for _ in range(nsub):
        for i in range(n):
            B[x + i] = B[s + i]
        deriv_lanes(B)
        if method == Integrator.SSPRK43:
            for i in range(n):
                B[x + i] = B[s + i] + 0.5 * h * B[d + i]
            deriv_lanes(B)
            for i in range(n):
                B[x + i] += 0.5 * h * B[d + i]
            deriv_lanes(B)
            for i in range(n):
                B[x + i] = (2.0 * B[s + i] + B[x + i] + 0.5 * h * B[d + i]) / 3.0
            deriv_lanes(B)
            for i in range(n):
                B[s + i] = B[x + i] + 0.5 * h * B[d + i]
            continue
        if method == Integrator.EULER or method == Integrator.RK2:
            if method == Integrator.RK2:  # the derivative at the midpoint
                _keep_and_step(B, k1, 0.5 * h)
                deriv_lanes(B)
            for i in range(n):
                B[s + i] += h * B[d + i]
            continue
        _keep_and_step(B, k1, 0.5 * h)
        deriv_lanes(B)
        _keep_and_step(B, k2, 0.5 * h)
        deriv_lanes(B)
        _keep_and_step(B, k3, h)
        deriv_lanes(B)
        for i in range(n):
            B[s + i] += h / 6.0 * (B[k1 + i] + 2.0 * B[k2 + i] + 2.0 * B[k3 + i] + B[d + i])


@njit(cache=True, inline="always")
def _lagged(u, f0, e, c):
    """A first-order lag of time constant ``tau`` behind a command ``u`` held over a period
    ``dt`` from ``f0``: (its mean over the period, its end value), ``e = exp(-dt / tau)``,
    ``c = tau / dt (1 - e)``."""
    return u + (f0 - u) * c, u + (f0 - u) * e


@njit(cache=True, inline="always")
def _lag4(held, aux, first, lag, tau, dt):
    """Four commands ``held[first:first + 4]`` through :func:`_lagged` of time constant
    ``tau`` (0: none), their lag state ``aux[lag:lag + 4]``."""
    if tau > 0.0:
        e = np.exp(-dt / tau)
        c = tau / dt * (1.0 - e)
        for i in range(4):
            held[first + i], aux[lag + i] = _lagged(held[first + i], aux[lag + i], e, c)


@njit(cache=True)
def _flex_top(x, xd, b0, b1, bd0, bd1, w, z, dt):
    """The mast top's angle and rate after ``dt``: ``x'' = w^2 (b - x) + 2 z w (b' - x')``, the
    rigid mast's angle ``b`` and rate ``b'`` taken linear over the period (RK4, 8 steps)."""
    n = 8
    h = dt / n
    for j in range(n):
        f0, f1 = j / n, (j + 0.5) / n
        f2 = (j + 1.0) / n
        ba, bm, bb = b0 + (b1 - b0) * f0, b0 + (b1 - b0) * f1, b0 + (b1 - b0) * f2
        va, vm, vb = bd0 + (bd1 - bd0) * f0, bd0 + (bd1 - bd0) * f1, bd0 + (bd1 - bd0) * f2
        k1x, k1v = xd, w * w * (ba - x) + 2.0 * z * w * (va - xd)
        x2, v2 = x + 0.5 * h * k1x, xd + 0.5 * h * k1v
        k2x, k2v = v2, w * w * (bm - x2) + 2.0 * z * w * (vm - v2)
        x3, v3 = x + 0.5 * h * k2x, xd + 0.5 * h * k2v
        k3x, k3v = v3, w * w * (bm - x3) + 2.0 * z * w * (vm - v3)
        x4, v4 = x + h * k3x, xd + h * k3v
        k4x, k4v = v4, w * w * (bb - x4) + 2.0 * z * w * (vb - v4)
        x += h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
        xd += h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    return x, xd


@njit(cache=True)
def plant_period(s, aux, a, pk, t, dt, nsub, method, work, held):
    """One controller period of the plant with the commands ``a`` held: :func:`advance`, and
    the candidate mechanisms that act once per period (``Params.MECHANISMS``), their own
    state in ``aux`` (:class:`Aux`, zeros at the start: the first period sets it).

    * ``wheel_slew``: each wheel command reaches the H-bridge changed by at most
      ``wheel_slew dt`` since the last period's;
    * ``wheel_lag``, ``propeller_lag``: each wheel's (after the slew limit) and propeller's
      command followed by a first-order lag, its mean over the period held;
    * ``mast_flex_hz``: the mast top, where the camera's markers sit, follows the rigid mast
      through a second-order mode (:func:`_flex_top`; the camera reads it, :func:`measure`).

    With none of them on this is :func:`advance` itself. ``held`` is a scratch copy of ``a``.
    """
    if pk[Packed.PERIOD_MECH] == 0.0:
        advance(s, a, pk, t, dt, nsub, method, work)
        return
    rigid = _mechanisms_before(s, aux, a, pk, dt, held)
    advance(s, held, pk, t, dt, nsub, method, work)
    _mechanisms_after(s, aux, pk, dt, rigid)


@njit(cache=True)
def _mechanisms_before(s, aux, a, pk, dt, held):
    """:func:`plant_period`'s mechanisms before the integration: ``held`` the commands the
    plant gets; returns the rigid mast's roll, pitch and their rates at the period's start."""
    if aux[Aux.INIT] == 0.0:
        for i in range(4):
            aux[Aux.WHEEL_CMD + i] = a[Actuator.UW1 + i]
            aux[Aux.WHEEL_LAG + i] = a[Actuator.UW1 + i]
            aux[Aux.PROP_LAG + i] = a[Actuator.U1 + i]
        aux[Aux.TOP_PHI], aux[Aux.TOP_PHIDOT] = s[State.PHI], s[State.PHIDOT]
        aux[Aux.TOP_THETA], aux[Aux.TOP_THETADOT] = s[State.THETA], s[State.THETADOT]
        aux[Aux.INIT] = 1.0
    for i in range(a.shape[0]):
        held[i] = a[i]
    slew = pk[Packed.WHEEL_SLEW] * dt
    if slew > 0.0:
        for i in range(4):
            u = saturate(a[Actuator.UW1 + i] - aux[Aux.WHEEL_CMD + i], -slew, slew)
            u += aux[Aux.WHEEL_CMD + i]
            aux[Aux.WHEEL_CMD + i] = u
            held[Actuator.UW1 + i] = u
    _lag4(held, aux, Actuator.UW1, Aux.WHEEL_LAG, pk[Packed.WHEEL_LAG], dt)
    _lag4(held, aux, Actuator.U1, Aux.PROP_LAG, pk[Packed.PROP_LAG], dt)
    return s[State.PHI], s[State.THETA], s[State.PHIDOT], s[State.THETADOT]


@njit(cache=True)
def _mechanisms_after(s, aux, pk, dt, rigid):
    """:func:`plant_period`'s mechanisms after the integration (the mast's bending mode),
    ``rigid`` what :func:`_mechanisms_before` returned."""
    w = pk[Packed.FLEX_W]
    if w > 0.0:
        phi0, th0, phid0, thd0 = rigid
        z = pk[Packed.FLEX_Z]
        aux[Aux.TOP_PHI], aux[Aux.TOP_PHIDOT] = _flex_top(
            aux[Aux.TOP_PHI], aux[Aux.TOP_PHIDOT], phi0, s[State.PHI], phid0,
            s[State.PHIDOT], w, z, dt)
        aux[Aux.TOP_THETA], aux[Aux.TOP_THETADOT] = _flex_top(
            aux[Aux.TOP_THETA], aux[Aux.TOP_THETADOT], th0, s[State.THETA], thd0,
            s[State.THETADOT], w, z, dt)


@njit(cache=True)
def plant_period_lanes(B, AUX, dt, nsub, method, SC):
    """:func:`plant_period` of the ``LANES`` rollouts of block ``B`` (rows ``S``, ``A``, ``P``;
    ``AUX`` (LANES, N_AUX) their mechanisms' state): a lane whose parameters turn on a
    per-period mechanism gets it as :func:`plant_period` gives it, through its scratch row
    ``SC[lane]`` (LANE_SCRATCH: its state, commands, held commands, parameters and the rigid
    mast at the period's start); each lane's result is :func:`plant_period`'s to the bit, and
    the rows ``A`` hold the commands given again afterwards."""
    for lane in range(LANES):
        if _mechanisms_on(B, lane):
            s, a, held, pk = _lane_scratch(B, SC[lane], lane)
            SC[lane, -4], SC[lane, -3], SC[lane, -2], SC[lane, -1] = _mechanisms_before(
                s, AUX[lane], a, pk, dt, held)
            lane_set(B, Row.A, lane, held)
    advance_lanes(B, dt, nsub, method)
    for lane in range(LANES):
        if _mechanisms_on(B, lane):
            lane_set(B, Row.A, lane, SC[lane, N_STATE:N_STATE + N_ACT])  # its own commands
            s, a, held, pk = _lane_scratch(B, SC[lane], lane)
            _mechanisms_after(s, AUX[lane], pk, dt,
                              (SC[lane, -4], SC[lane, -3], SC[lane, -2], SC[lane, -1]))


@njit(cache=True, inline="always")
def _mechanisms_on(B, lane):
    """Whether lane ``lane``'s parameters turn on a per-period mechanism."""
    return B[(Row.P + Packed.PERIOD_MECH) * LANES + lane] != 0.0


@njit(cache=True)
def _lane_scratch(B, sc, lane):
    """Lane ``lane`` of block ``B`` copied into ``sc``: (its state, inputs, a row for the held
    inputs, parameters) as plain vectors."""
    held = sc[N_STATE + N_ACT:N_STATE + 2 * N_ACT]
    return (lane_get(B, Row.S, lane, sc[:N_STATE]),
            lane_get(B, Row.A, lane, sc[N_STATE:N_STATE + N_ACT]), held,
            lane_get(B, Row.P, lane, sc[N_STATE + 2 * N_ACT:N_STATE + 2 * N_ACT + N_PACKED]))


@njit(cache=True)
def seen(s, aux, pk, out):
    """The state as the camera sees it into ``out``: ``s``, with the mast top's roll and pitch
    where the mast bends (``mast_flex_hz``, once a period has set them); returns ``out``."""
    for i in range(s.shape[0]):
        out[i] = s[i]
    if pk[Packed.FLEX_W] > 0.0 and aux[Aux.INIT] != 0.0:
        out[State.PHI] = aux[Aux.TOP_PHI]
        out[State.THETA] = aux[Aux.TOP_THETA]
    return out


def method_code(name: str) -> Integrator:
    """The :class:`Integrator` called ``name`` (``"rk4"``, ...).

    Raises
    ------
    ValueError
        For an unknown name.
    """
    if name not in INTEGRATORS:
        raise ValueError(f"unknown integrator {name!r}; choose one of {', '.join(INTEGRATORS)}")
    return Integrator[name.upper()]


# ---------------------------------------------------------------------------- python API
def check_state(s: np.ndarray, what: str = "state") -> np.ndarray:
    """``s`` as a float array of the simulator's shape, or a ``ValueError`` naming what is wrong."""
    arr = np.asarray(s, dtype=float)
    if arr.shape != (N_STATE,):
        raise ValueError(f"{what} must have {N_STATE} entries, got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        from rada_model.names import STATE_NAMES
        names = ", ".join(STATE_NAMES[i] for i in np.flatnonzero(bad))
        raise ValueError(f"{what} is not finite in: {names}")
    return arr


def check_input(a: np.ndarray) -> np.ndarray:
    """``a`` as a float array of the actuator-input shape, or a ``ValueError`` naming the entry."""
    arr = np.asarray(a, dtype=float)
    if arr.shape != (N_ACT,):
        raise ValueError(f"input must have {N_ACT} entries, got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        from rada_model.names import ACT_NAMES
        names = ", ".join(ACT_NAMES[i] for i in np.flatnonzero(bad))
        raise ValueError(f"input is not finite in: {names}")
    return arr


def derivative(t: float, s, a, params: Params) -> np.ndarray:
    """The full nonlinear state derivative (python-control ``updfcn`` order).

    Parameters
    ----------
    t : float
        Time [s] (the model is time-invariant; kept for the standard signature).
    s : array_like, shape (18,)
        Simulator state, ``rada_model.names.State``.
    a : array_like, shape (12,)
        Actuator input, ``rada_model.names.Actuator``.
    params : Params
        Model parameters (validated).

    Returns
    -------
    ndarray, shape (18,)

    Notes
    -----
    Body dynamics (eq. 3.14-3.23). The generalised coordinates are ``q = (phi, theta, psi, x, y)``
    (z held at 0). The Lagrangian of eq. 3.17 gives ``M(q) qdd + b(q, qd) = Q_g(q) + Q`` with

    * ``M = M_p Jv^T Jv + Jw^T J Jw + diag(0, 0, J_zz_R, M_c, M_c)``, where ``Jv`` is the Jacobian
      of the pendulum centre of mass ``L_EP [x_cm, y_cm, -l_p] + X`` (eq. 3.2) and ``Jw = A_PE``
      (eq. 2.5) maps Euler rates to body rates; this is the mass matrix of eq. 3.23;
    * ``b`` the velocity-product terms (eq. 3.19-3.21), written in the equivalent projected
      Newton-Euler form ``Jv^T M_p (Jdot_v qd) + Jw^T (J Jdot_w qd + omega x J omega)``;
    * ``Q_g = Jv^T [0, 0, M_p g]`` the gravity of eq. 3.16;
    * ``Q`` the generalised forces: the propeller forces f_x, f_y (eq. 3.32-3.33) at the mast top
      plus l_mot, mapped by the transpose of that point's Jacobian (eq. 3.18,
      docs/model-notes.md 1.3); the wheel forces (eq. 3.25, docs/model-notes.md 1.4) and rolling
      resistance (eq. 3.26-3.27) in the robot frame, rotated by L_ER; the yaw torques
      ``-R_r sum F_wi + T_f_psi``; and external pushes on roll and pitch.

    Actuators: saturation (eq. 3.34-3.35) and dead zone (eq. 3.36) of the commands, propeller motor
    speeds (eq. 3.28, four states), thrust and drag torque with the delta_T term (eq. 3.30-3.33),
    wheel forces with the yaw term in every rim speed, and a wheel-ovality force at twice each
    wheel's angle (chapter 8), for which four wheel angles are integrated.

    Motor-speed note: eq. 3.28 assumes omega >= 0. The ESCs cannot reverse, so the friction current
    acts against the motion through the smooth sign of eq. 3.27 and the drag as ``K_d omega
    |omega|``; for any positive speed this is eq. 3.28 exactly.
    """
    s = check_state(s)
    a = check_input(a)
    ds = np.empty(N_STATE)
    deriv(float(t), s, a, pack(params.validate()), ds)
    return ds


def nominal_input(params: Params, motor_commands=None) -> np.ndarray:
    """Actuator input with the given eight motor commands (default: the hover-like nominal:
    propellers at u_nom, wheels 0) and the nominal battery voltages, no pushes."""
    a = np.zeros(N_ACT)
    if motor_commands is None:
        a[Actuator.U1:Actuator.U4 + 1] = params.u_nom
    else:
        a[:8] = motor_commands
    a[Actuator.V_QUAD] = params.V_quad
    a[Actuator.V_BAT] = params.V_bat
    return a


def equilibrium_state(params: Params, psi: float = 0.0,
                      pk: np.ndarray | None = None) -> np.ndarray:
    """Upright at rest with every propeller at its steady speed for u_nom (eq. 3.29); ``pk``
    is ``pack(params)`` if the caller has it."""
    s = np.zeros(N_STATE)
    s[State.PSI] = psi
    w = omega_steady(params.u_nom, params.V_quad, pack(params) if pk is None else pk)
    s[State.OMEGA1:State.OMEGA4 + 1] = w
    return s
