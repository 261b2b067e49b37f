r"""``lqg-preview``: the subsystem LQGs of chapter 7.4 with the cart's velocity command delayed by
N periods and the pendulum's LQG told it N periods ahead (the co-operative control of 8.1).

The ground robot's LQG computes its velocity commands ``c_k = (u_x, u_y)`` as in ``lqg-split``;
the wheels get ``c_{k-N}``. Both LQGs are designed for that, from the linearised model (eq. 6.5):

* **Ground robot**: the wheels' N-period input delay is taken out of its loop by prediction.
  Its Kalman predictor runs on the commands the wheels actually get, and its regulator (the
  thesis's gain ``K_b``) acts on the N-step prediction of its augmented state (estimates and
  integrators, eq. 6.21) from the commands already in the buffer, the reference held:
  ``c_k = -G_B K_b (A^N z_b + sum_j A^{N-1-j} (B c_{k-N+j} + E r))``. For the linear model
  this is the LQR optimum for the delayed plant (the cart answers as under ``lqg-split``,
  N periods later).
* **Pendulum**: an LQ optimal preview controller (Tomizuka's, the previewed signal a known
  input): the regulator is designed with ``dlqr`` on the pendulum's states and the cart's
  velocities (the full model's coupling rows, eq. 6.5) augmented with the delay chain of the
  known commands ``c_{k-N} .. c_k`` (the wheels' next N + 1 inputs; beyond them, zero mean)
  and the pendulum's integrators, weighted by the thesis's pendulum weights (zero on the cart
  and the chain). The cart velocities come from the ground robot's estimator; the pendulum's
  Kalman predictor (the thesis's gain) adds the coupling of those velocities and of the
  applied command as known inputs. The certainty-equivalence (separation) principle makes the
  pair optimal for the quadratic cost of the augmented model.

It is linear: its ``state_space()`` on ``[Y_ref; Y] -> U`` (pendulum and ground-robot estimates
and integrators, the N buffered commands) is what both loops run, and what the robot flies up
to N = 9 (13 + 2 N states within its 32), the buffer marked as delay lines in the blob so its
bumpless start continues the command across them (``PreviewRuntime.bumpless_state``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from controllers.camera_loss import PREDICT_BOTH
from controllers.lqg import T_S, c2d_zoh, design
from controllers.mixing import Mixer
from rada_model.linearize import linearize
from rada_model.names import BOT_OUTPUTS, LIN_STATE_NAMES, OUTPUT_NAMES, PEN_OUTPUTS, Input
from rada_model.parameters import Params

MAX_PREVIEW = 100
"""The longest preview [periods]: the step test's time before its step,
``controllers.steptest.T_STEP / T_S`` (1 s at 100 Hz), so that every delayed command still falls
in the test's windows. A number here, not that quotient: ``controllers.steptest`` imports the
registry, which builds this controller (an import cycle); ``tests/test_preview.py`` checks the
two agree."""


def check_preview(n) -> int:
    """``n`` as a preview length in 0 .. :data:`MAX_PREVIEW` periods, or ``ValueError``."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not (
            0 <= n <= MAX_PREVIEW):
        raise ValueError(f"preview must be a whole number of periods in 0..{MAX_PREVIEW} (the "
                         f"step test's time before its step), got {n!r}")
    return int(n)


def _dlqr(A, B, Q, R):
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


@dataclass(frozen=True)
class PreviewRuntime:
    """The runtime ``lqg-preview`` (module docstring): a linear controller, as ``LinearRuntime``."""

    name: str
    preview: int
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    mixer: Mixer
    estimate_index: tuple[tuple[int, int], ...]
    integrator_index: tuple[tuple[int, int], ...]
    buffer_index: tuple[int, ...]
    H: np.ndarray
    """(5, n): each output's prediction from the state (a lost camera packet)."""
    Ts: float = T_S
    feedforward: None = None

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    def state_space(self):
        return self.A, self.B, self.C, self.D

    def initial_state(self) -> np.ndarray:
        return np.zeros(self.n_states)

    def step(self, state, y_ref, y):
        v = np.concatenate([np.asarray(y_ref, dtype=float), np.asarray(y, dtype=float)])
        return self.A @ state + self.B @ v, self.C @ state + self.D @ v

    def measurement_prediction(self):
        """``(H, hold)`` of ``controllers.camera_loss``: every output predicted by an LQG."""
        return self.H, np.full(5, PREDICT_BOTH, dtype=np.uint8)

    @property
    def held_index(self) -> tuple[tuple[int, int], ...]:
        """(state, input of U) of the buffer's states: slot k's u_x, then its u_y."""
        return tuple((zi, int(Input.X if k % 2 == 0 else Input.Y))
                     for k, zi in enumerate(self.buffer_index))

    def bumpless_state(self, x_hat, u_now, y_ref=None, y=None) -> np.ndarray:
        r"""A start state from eq. 6.1's estimates ``x_hat`` whose commands continue ``u_now``,
        at the swap and when the wheels get the first command computed after it.

        The estimates are copied from ``x_hat``, every buffer slot of u_x (u_y) is set to
        ``u_now``'s u_x (u_y), and the five integrators ``x_i`` solve, with v = [y_ref; y] and
        ``x_o`` the states set so far:

        * u_phi, u_theta, u_psi (rows 0..2): the first command,
          ``C_j,i x_i = u_now[j] - C_j,o x_o - D_j v``;
        * u_x, u_y (rows 3, 4): the applied command is the oldest slot (``u_now`` already,
          whatever x_i), so the row is the command entering the buffer this period, the next
          value of the newest slot h_j (the ground robot's regulator on its N-step prediction,
          which depends on its integrators): ``A_hj,i x_i = u_now[j] - A_hj,o x_o - B_hj v``.

        The buffer then holds ``u_now`` for one more period, so the wheels get ``u_now`` for
        N + 1 periods: no bump at the swap nor N periods later. Without a preview the rows
        3, 4 are C's too. The same derivation as ``controllers.onboard.StateSpaceRuntime``'s
        (the robot's), on the same matrices."""
        z = np.zeros(self.n_states)
        for zi, xi in self.estimate_index:
            z[zi] = x_hat[xi]
        u_now = np.asarray(u_now, dtype=float)
        for zi, j in self.held_index:
            z[zi] = u_now[j]
        v = np.zeros(10)
        if y_ref is not None:
            v[:5] = y_ref
        if y is not None:
            v[5:] = y
        ii = [zi for zi, _ in self.integrator_index]
        rhs = u_now - self.C @ z - self.D @ v
        M = self.C[:, ii].copy()
        if self.preview:
            for j, h in ((Input.X, self.buffer_index[0]), (Input.Y, self.buffer_index[1])):
                M[j] = self.A[h, ii]
                rhs[j] = u_now[j] - self.A[h] @ z - self.B[h] @ v
        z[ii] = np.linalg.solve(M, rhs)
        return z


def build_preview(params: Params, preview: int, mixer: Mixer) -> PreviewRuntime:
    """The ``lqg-preview`` controller with a preview of ``preview`` periods, designed on
    ``params`` (the thesis's subsystem weights)."""
    N = check_preview(preview)
    T = T_S
    pen, bot = design(params, "lqg-pendulum"), design(params, "lqg-bot")
    full = linearize(params, "full")
    fs = list(full.states)
    # ---- pendulum + cart velocities, inputs (u_phi, u_theta | u_x, u_y), from eq. 6.5
    order = [fs.index(s) for s in pen.model.states] + [fs.index("xdot"), fs.index("ydot")]
    fin = list(full.inputs)
    inp = [fin.index("u_phi"), fin.index("u_theta"), fin.index("u_x"), fin.index("u_y")]
    A6c, B6c = full.A[np.ix_(order, order)], full.B[np.ix_(order, inp)]
    A6, B6 = c2d_zoh(A6c, B6c, T)
    Bp6, Bc6 = B6[:, :2], B6[:, 2:]
    n6, nch = 6, 2 * (N + 1)
    Cp = pen.model.C  # (2, 4): phi, theta of the pendulum states
    C6 = np.hstack([Cp, np.zeros((2, 2))])
    # regulator state xi = [x6; e_0 .. e_N; x_ip]
    nx = n6 + nch + 2
    Aa = np.zeros((nx, nx))
    Aa[:n6, :n6] = A6
    Aa[:n6, n6:n6 + 2] = Bc6
    for j in range(N):  # e_j+ = e_{j+1}; e_N+ = 0 (the command after the last one known)
        Aa[n6 + 2 * j:n6 + 2 * j + 2, n6 + 2 * j + 2:n6 + 2 * j + 4] = np.eye(2)
    Aa[n6 + nch:, :n6] = -T * C6
    Aa[n6 + nch:, n6 + nch:] = np.eye(2)
    G = pen.G_B
    Ba = np.zeros((nx, 2))
    Ba[:n6] = G * Bp6
    w = pen.weights
    Q = scipy.linalg.block_diag(w.Q_x, np.zeros((2 + nch, 2 + nch)), w.Q_I)
    K = _dlqr(Aa, Ba, Q, w.Q_u)  # u_p = -G K xi
    Kx, Kv = K[:, :4], K[:, 4:6]
    Ke, Ki = K[:, n6:n6 + nch], K[:, n6 + nch:]
    # ---- ground robot: its design, on the predicted augmented state
    nb = len(bot.model.states)
    pb = len(bot.model.outputs)
    Ab_aug = np.block([[bot.A_d, np.zeros((nb, pb))], [-T * bot.model.C, np.eye(pb)]])
    Bb_aug = np.vstack([bot.B_d, np.zeros((pb, bot.B_d.shape[1]))])  # real command units
    Eb = np.vstack([np.zeros((nb, pb)), T * np.eye(pb)])
    bin_ = list(bot.model.inputs)
    jx, jy, jpsi = bin_.index("u_x"), bin_.index("u_y"), bin_.index("u_psi")
    Cb = -bot.G_B * bot.K  # (3, nb + pb): U_bot = Cb z_b
    # ---- the combined controller's state: [x^_p(4), x_ip(2), z_b(nb + pb), buf(2N)]
    o_p, o_ip, o_b, o_buf = 0, 4, 6, 6 + nb + pb
    n = o_buf + 2 * N
    A = np.zeros((n, n))
    B = np.zeros((n, 10))
    C = np.zeros((5, n))
    D = np.zeros((5, 10))
    ref, meas = np.arange(5), 5 + np.arange(5)
    bot_out = list(BOT_OUTPUTS)
    pen_out = list(PEN_OUTPUTS)
    # c_k (xy) = Mz z + Mr r: the ground robot's regulator on the N-step prediction
    AN = np.linalg.matrix_power(Ab_aug, N)
    Pz = np.zeros((nb + pb, n))
    Pz[:, o_b:o_b + nb + pb] = AN
    Pr = np.zeros((nb + pb, 10))
    for j in range(N):  # c_{k-N+j} is buffer slot N-1-j (slot 0 = c_{k-1})
        Aj = np.linalg.matrix_power(Ab_aug, N - 1 - j)
        slot = o_buf + 2 * (N - 1 - j)
        Pz[:, slot] += Aj @ Bb_aug[:, jx]
        Pz[:, slot + 1] += Aj @ Bb_aug[:, jy]
        Pr[:, [ref[i] for i in bot_out]] += Aj @ Eb
    Mz, Mr = Cb[[jx, jy]] @ Pz, Cb[[jx, jy]] @ Pr  # (2, n), (2, 10)
    # the applied command c_{k-N}: the oldest buffer slot, or c_k itself without a preview
    if N:
        Az = np.zeros((2, n))
        Az[:, o_buf + 2 * (N - 1):o_buf + 2 * N] = np.eye(2)
        Ar = np.zeros((2, 10))
    else:
        Az, Ar = Mz, Mr
    # the previewed chain e_0 .. e_N = c_{k-N} .. c_k
    Ez, Er = np.zeros((nch, n)), np.zeros((nch, 10))
    for j in range(N + 1):
        if j == N:
            Ez[2 * j:2 * j + 2], Er[2 * j:2 * j + 2] = Mz, Mr
        else:
            slot = o_buf + 2 * (N - 1 - j)
            Ez[2 * j:2 * j + 2, slot:slot + 2] = np.eye(2)
    # cart velocities from the ground robot's estimates
    bs = list(bot.model.states)
    Vz = np.zeros((2, n))
    Vz[0, o_b + bs.index("xdot")] = 1.0
    Vz[1, o_b + bs.index("ydot")] = 1.0
    # pendulum command u_p = -G (Kx x^_p + Kv v + Ke e + Ki x_ip)
    Xp = np.zeros((4, n))
    Xp[:, o_p:o_p + 4] = np.eye(4)
    Xi = np.zeros((2, n))
    Xi[:, o_ip:o_ip + 2] = np.eye(2)
    Upz = -G * (Kx @ Xp + Kv @ Vz + Ke @ Ez + Ki @ Xi)
    Upr = -G * (Ke @ Er)
    # outputs U
    C[[Input.PHI, Input.THETA]] = Upz
    D[[Input.PHI, Input.THETA]] = Upr
    C[Input.PSI] = 0.0
    C[Input.PSI, o_b:o_b + nb + pb] = Cb[jpsi]
    C[[Input.X, Input.Y]] = Az
    D[[Input.X, Input.Y]] = Ar
    # pendulum estimator: x^+ = A_pp x^ + A_pv v + B_pp u_p + B_pc c_{k-N} + L (y_p - C x^)
    Lp = pen.L
    rows = slice(o_p, o_p + 4)
    A[rows] = A6[:4, :4] @ Xp + A6[:4, 4:] @ Vz + Bp6[:4] @ Upz + Bc6[:4] @ Az - Lp @ Cp @ Xp
    B[rows] = Bp6[:4] @ Upr + Bc6[:4] @ Ar
    B[rows, [meas[i] for i in pen_out]] += Lp
    # pendulum integrators
    A[o_ip:o_ip + 2] = Xi
    B[o_ip:o_ip + 2, [ref[i] for i in pen_out]] += T * np.eye(2)
    B[o_ip:o_ip + 2, [meas[i] for i in pen_out]] -= T * np.eye(2)
    # ground robot: estimator on the applied commands, integrators as in eq. 6.21
    Lb = bot.L
    Zb = np.zeros((nb, n))
    Zb[:, o_b:o_b + nb] = np.eye(nb)
    Ub_z = np.zeros((3, n))
    Ub_r = np.zeros((3, 10))
    Ub_z[jpsi] = C[Input.PSI]
    Ub_z[[jx, jy]] = Az
    Ub_r[[jx, jy]] = Ar
    rb = slice(o_b, o_b + nb)
    A[rb] = bot.A_d @ Zb + bot.B_d @ Ub_z - Lb @ bot.model.C @ Zb
    B[rb] = bot.B_d @ Ub_r
    B[rb, [meas[i] for i in bot_out]] += Lb
    ri = slice(o_b + nb, o_b + nb + pb)
    A[ri, o_b + nb:o_b + nb + pb] = np.eye(pb)
    B[ri, [ref[i] for i in bot_out]] += T * np.eye(pb)
    B[ri, [meas[i] for i in bot_out]] -= T * np.eye(pb)
    # buffer: slot 0 <- c_k, slot j <- slot j-1
    for j in range(N):
        s = slice(o_buf + 2 * j, o_buf + 2 * j + 2)
        if j == 0:
            A[s], B[s] = Mz, Mr
        else:
            A[s, o_buf + 2 * (j - 1):o_buf + 2 * j] = np.eye(2)
    # roles and the prediction of each output
    est = [(o_p + i, LIN_STATE_NAMES.index(s)) for i, s in enumerate(pen.model.states)]
    est += [(o_b + i, LIN_STATE_NAMES.index(s)) for i, s in enumerate(bs)]
    integ = [(o_ip + j, OUTPUT_NAMES.index(y)) for j, y in enumerate(pen.model.outputs)]
    integ += [(o_b + nb + j, OUTPUT_NAMES.index(y)) for j, y in enumerate(bot.model.outputs)]
    H = np.zeros((5, n))
    H[pen_out] = Cp @ Xp
    H[bot_out] = bot.model.C @ Zb
    for M in (A, B, C, D):
        if not np.all(np.isfinite(M)):
            raise ValueError("the preview design is not finite")
    return PreviewRuntime(name="lqg-preview", preview=N, A=A, B=B, C=C, D=D, mixer=mixer,
                          estimate_index=tuple(est), integrator_index=tuple(integ),
                          buffer_index=tuple(range(o_buf, n)), H=H)


__all__ = ["MAX_PREVIEW", "PreviewRuntime", "build_preview", "check_preview"]
