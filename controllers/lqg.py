r"""LQG with integral tracking (thesis chapter 6.2; the reading of docs/model-notes.md section 4)
and the subsystem LQGs of chapter 7, designed with python-control from the linearised model.

The thesis used MATLAB's ``lqg(sys, QXU, QWV, QI)`` on the discrete plant; :func:`design_lqg`
reproduces it (zero-order hold with ``G_B``, the regulator on the plant augmented with one
integrator per tracked output, the Kalman one-step predictor, the controller of eq. 6.21: the
steps are its Notes). The Riccati equations are solved through python-control's ``scipy``
method (``controllers.riccati``), whose DARE residual on this plant is the smaller
(``docs/measurements.md``). Before solving, the pairs are checked (PBH test) and after it the
closed loop's poles: any failure is a ``ValueError`` naming the matrix and the reason.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from controllers import riccati
from controllers.mixing import Mixer, OpenLoopWheel
from controllers.weights import LQGWeights, preset_data
from rada_model.linearize import LinearModel, linearize
from rada_model.names import (
    BOT_INPUTS,
    BOT_OUTPUTS,
    INPUT_NAMES,
    LIN_STATE_NAMES,
    OUTPUT_NAMES,
    PEN_INPUTS,
    PEN_OUTPUTS,
    REF_NAMES,
)
from rada_model.parameters import Params

T_S = 0.01  # controller period [s], 100 Hz
DESIGNS = {"lqg": "full", "lqg-pendulum": "pendulum", "lqg-bot": "bot"}


def c2d_zoh(A: np.ndarray, B: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 6.14-6.15 (without G_B): ``e^{AT}`` and ``\\int_0^T e^{A tau} B d tau``."""
    n, m = B.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n], big[:n, n:] = A, B
    e = scipy.linalg.expm(big * T)
    return e[:n, :n], e[:n, n:]


def _psd_sqrt(Q: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(Q)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def _uncontrollable_modes(A, B, tol=1e-9, eigs=None) -> list[complex]:
    """Eigenvalues z of A with |z| >= 1 that B cannot reach (PBH test); ``eigs``: A's
    eigenvalues if the caller has them."""
    bad = []
    n = A.shape[0]
    scale = max(1.0, np.abs(A).max(), np.abs(B).max())
    for z in (np.linalg.eigvals(A) if eigs is None else eigs):
        if abs(z) < 1.0 - 1e-9:
            continue
        M = np.hstack([z * np.eye(n) - A, B])
        sv = np.linalg.svd(M, compute_uv=False)
        if sv[-1] <= tol * scale:
            bad.append(complex(z))
    return bad


@dataclass(frozen=True)
class LQGDesign:
    """Everything an LQG design produced (eq. 6.21 and its ingredients)."""

    name: str
    A_lqg: np.ndarray
    B_lqg: np.ndarray
    C_lqg: np.ndarray
    D_lqg: np.ndarray
    K: np.ndarray
    """Regulator gain on [x; x_i] for the G_B-scaled plant (u_s = -K z); U = G_B u_s."""
    L: np.ndarray
    """Estimator (one-step predictor) gain."""
    P_reg: np.ndarray
    """Regulator Riccati solution (augmented plant)."""
    P_est: np.ndarray
    """Estimator Riccati solution (a-priori error covariance)."""
    poles_reg: np.ndarray
    poles_est: np.ndarray
    poles_cl: np.ndarray
    """Poles of the linear closed loop (plant and controller), inside the unit circle."""
    G_B: float
    Ts: float
    design_time_s: float
    model: LinearModel
    weights: LQGWeights
    A_d: np.ndarray = field(repr=False)
    B_d: np.ndarray = field(repr=False)
    """Discrete plant, unscaled (B_d of the real commands)."""

    @property
    def states(self) -> tuple[str, ...]:
        return tuple(f"{s}_hat" for s in self.model.states) + tuple(
            f"int_{y}" for y in self.model.outputs)

    @property
    def inputs(self) -> tuple[str, ...]:
        return tuple(f"{y}_ref" for y in self.model.outputs) + tuple(self.model.outputs)

    @property
    def outputs(self) -> tuple[str, ...]:
        return self.model.inputs

    @property
    def max_pole(self) -> float:
        """Largest |z| of the closed-loop poles."""
        return float(np.max(np.abs(self.poles_cl)))

    def to_json(self) -> dict:
        return {
            "controller": self.name, "Ts": self.Ts, "G_B": self.G_B,
            "A": self.A_lqg.tolist(), "B": self.B_lqg.tolist(), "C": self.C_lqg.tolist(),
            "D": self.D_lqg.tolist(), "states": list(self.states), "inputs": list(self.inputs),
            "outputs": list(self.outputs), "poles": pole_list(self.poles_cl),
            "poles_regulator": pole_list(self.poles_reg),
            "poles_estimator": pole_list(self.poles_est),
            "K": self.K.tolist(), "L": self.L.tolist(), "design_time_s": self.design_time_s,
        }


def pole_list(p: np.ndarray) -> list[list[float]]:
    """Poles as [re, im] pairs, sorted by |z| (largest first)."""
    p = sorted(np.asarray(p, dtype=complex), key=lambda z: (-abs(z), -z.imag))
    return [[float(z.real), float(z.imag)] for z in p]


@dataclass(frozen=True)
class DesignPlant:
    """What every design on one model shares, whatever the weights: the discrete plant, the
    augmented plant, their eigenvalues and the weight-independent PBH checks. The console's
    designer prepares it once (``prepare``); a slider redesign then only solves."""

    model: LinearModel
    Ts: float
    A_d: np.ndarray
    B_d: np.ndarray
    A_aug: np.ndarray
    B_aug: np.ndarray
    eig_aug: np.ndarray
    eig_d: np.ndarray
    reason: str | None
    """Why no weights can work on this plant (stabilisability, detectability by C), or None."""

    def fits(self, model: LinearModel, Ts: float) -> bool:
        return self.model is model and self.Ts == Ts


def prepare(model: LinearModel, Ts: float = T_S) -> DesignPlant:
    """The ``DesignPlant`` of ``model`` at ``Ts``."""
    A, B, C = model.A, model.B, model.C
    n, m = B.shape
    p = C.shape[0]
    A_d, B_d = c2d_zoh(A, B, Ts)
    A_aug = np.block([[A_d, np.zeros((n, p))], [-Ts * C, np.eye(p)]])
    B_aug = np.vstack([model.G_B * B_d, np.zeros((p, m))])
    eig_aug, eig_d = np.linalg.eigvals(A_aug), np.linalg.eigvals(A_d)
    reason = None
    if bad := _uncontrollable_modes(A_aug, B_aug, eigs=eig_aug):
        reason = (f"the plant augmented with integrators is not stabilisable "
                  f"(modes {_fmt(bad)} cannot be reached by U)")
    elif bad := _uncontrollable_modes(A_d.T, C.T, eigs=eig_d):
        reason = f"the outputs cannot see modes {_fmt(bad)}: (A, C) is not detectable"
    return DesignPlant(model, Ts, A_d, B_d, A_aug, B_aug, eig_aug, eig_d, reason)


def design_lqg(model: LinearModel, weights: LQGWeights, Ts: float = T_S,
               name: str = "lqg", plant: DesignPlant | None = None,
               cached: bool = False) -> LQGDesign:
    r"""Design the LQG with integral tracking of eq. 6.21 for ``model`` (full or a subsystem);
    ``plant`` is ``prepare(model, Ts)`` when designs are repeated on one model; ``cached``: the
    Riccati solutions from the cache on disk where it has them (``controllers.riccati``: for
    the thesis's weights only).

    Notes
    -----
    The thesis used MATLAB's ``lqg(sys, QXU, QWV, QI)`` on the discrete plant. This reproduces it:

    1. zero-order hold at ``T = 0.01 s`` with the input matrix scaled by ``G_B`` (eq. 6.13-6.15):
       ``A_d = e^{AT}``, ``B_d = G_B \int_0^T e^{A\tau} B d\tau``;
    2. the regulator on the plant augmented with one integrator per tracked output,
       ``x_i[k+1] = x_i[k] + T (r[k] - y[k])``, weighted ``blkdiag(Q_x, Q_I)`` and ``Q_u``
       (``control.dlqr``): ``u_s = -K [x; x_i]``;
    3. the Kalman one-step predictor with process noise on every state (G = I, weight Q_w) and
       measurement noise Q_v (``control.dlqe``, gain ``L = A P C^T (C P C^T + Q_v)^{-1}``):
       ``x^[k+1] = A_d x^[k] + B_d u_s[k] + L (y[k] - C x^[k])``;
    4. the controller of eq. 6.21 with states ``[x^; x_i]`` (model-state estimates in eq. 6.1's
       order, then the integrators in output order) and inputs ``[Y_ref; Y]``:

    .. math::

       A_{lqg} = \begin{bmatrix} A_d - B_d K_x - L C & -B_d K_i \\ 0 & I \end{bmatrix},\quad
       B_{lqg} = \begin{bmatrix} 0 & L \\ T I & -T I \end{bmatrix},\quad
       C_{lqg} = -G_B [K_x\; K_i],\quad D_{lqg} = 0

    (``C_lqg`` is the regulator multiplied back by G_B, so U is in the robot's command units.)

    Before solving, the pairs are checked (PBH test): ``(A_aug, B_aug)`` stabilisable and
    ``(A_aug, Q^{1/2})`` detectable for the regulator, ``(A_d, C)`` detectable and
    ``(A_d, Q_w^{1/2})`` stabilisable for the estimator; the closed loop must have every pole inside
    the unit circle. Any failure is a ``ValueError`` naming the matrix and the reason.
    """
    t0 = time.perf_counter()
    if plant is None or not plant.fits(model, Ts):
        plant = prepare(model, Ts)
    C = model.C
    n, m = model.B.shape
    p = C.shape[0]
    G_B = model.G_B
    A_d, B_d, A_aug, B_aug = plant.A_d, plant.B_d, plant.A_aug, plant.B_aug
    B_ds = G_B * B_d
    # Regulator on the augmented plant.
    Q_aug = scipy.linalg.block_diag(weights.Q_x, weights.Q_I)
    if reason := plant.reason or _why_not(plant, Q_aug, weights):
        raise ValueError(reason)  # before solving: a marginal mode can "solve" numerically
    # python-control (with the matplotlib and scipy.signal it loads, slow to import) is
    # imported only where an equation is solved, not for a solution on disk
    K, P_reg, poles_reg, L, P_est, poles_est = riccati.solve(
        A_aug, B_aug, Q_aug, weights.Q_u, A_d, C, weights.Q_w, weights.Q_v, cached=cached)
    Kx, Ki = K[:, :n], K[:, n:]
    A_lqg = np.block([[A_d - B_ds @ Kx - L @ C, -B_ds @ Ki], [np.zeros((p, n)), np.eye(p)]])
    B_lqg = np.block([[np.zeros((n, p)), L], [Ts * np.eye(p), -Ts * np.eye(p)]])
    C_lqg = -G_B * K
    D_lqg = np.zeros((m, 2 * p))
    poles_cl = closed_loop_poles(A_d, B_d, C, A_lqg, B_lqg, C_lqg, D_lqg)
    if not np.all(np.isfinite(A_lqg)) or not np.all(np.isfinite(C_lqg)):
        raise ValueError("the design is not finite")
    if np.max(np.abs(poles_cl)) >= 1.0:
        raise ValueError(f"the closed loop is not stable (largest |z| = "
                         f"{np.max(np.abs(poles_cl)):.6f})")
    return LQGDesign(name=name, A_lqg=A_lqg, B_lqg=B_lqg, C_lqg=C_lqg, D_lqg=D_lqg, K=K, L=L,
                     P_reg=np.asarray(P_reg), P_est=np.asarray(P_est),
                     poles_reg=np.asarray(poles_reg), poles_est=np.asarray(poles_est),
                     poles_cl=poles_cl, G_B=G_B, Ts=Ts,
                     design_time_s=time.perf_counter() - t0, model=model, weights=weights,
                     A_d=A_d, B_d=B_d)


def plant_loop_poles(model: LinearModel, A_c, B_c, C_c, D_c, Ts: float = T_S,
                     plant: DesignPlant | None = None) -> np.ndarray:
    """Poles of ``model``, discretised by ZOH at ``Ts``, in feedback with a discrete controller
    on ``[r; y] -> U`` (any runtime controller's state space: PID, LQG, split)."""
    A_d, B_d = ((plant.A_d, plant.B_d) if plant is not None and plant.fits(model, Ts)
                else c2d_zoh(model.A, model.B, Ts))
    return closed_loop_poles(A_d, B_d, model.C, A_c, B_c, C_c, D_c)


def _why_not(plant: DesignPlant, Q_aug, weights) -> str | None:
    """The reason the weights cannot give a design, from PBH tests of their two pairs (the
    plant's own two are ``plant.reason``); None if they pass."""
    if bad := _uncontrollable_modes(plant.A_aug.T, _psd_sqrt(Q_aug).T, eigs=plant.eig_aug):
        return (f"Q_x and Q_I leave modes {_fmt(bad)} on or outside the unit circle "
                f"unweighted: (A, Q^1/2) is not detectable")
    if bad := _uncontrollable_modes(plant.A_d, _psd_sqrt(weights.Q_w), eigs=plant.eig_d):
        return (f"Q_w puts no noise on modes {_fmt(bad)}: the estimator's "
                f"(A, Q_w^1/2) is not stabilisable")
    return None


def closed_loop_poles(A_d, B_d, C, A_c, B_c, C_c, D_c) -> np.ndarray:
    """Poles of the discrete plant ``(A_d, B_d, C)`` in feedback with a controller whose
    inputs are ``[r; y]`` (the reference half is irrelevant to the poles)."""
    p = C.shape[0]
    B_y, D_y = B_c[:, p:], D_c[:, p:]
    A_cl = np.block([[A_d + B_d @ D_y @ C, B_d @ C_c], [B_y @ C, A_c]])
    return np.linalg.eigvals(A_cl)


def _fmt(modes: list[complex]) -> str:
    return ", ".join(f"z={z.real:.4g}" + (f"{z.imag:+.4g}j" if abs(z.imag) > 1e-12 else "")
                     for z in modes)


def weights_for(model: LinearModel, data: dict | None = None,
                controller: str | None = None) -> LQGWeights:
    """Checked weights for ``model`` from a mapping (default: the thesis's preset)."""
    controller = controller or {"full": "lqg", "pendulum": "lqg-pendulum",
                                "bot": "lqg-bot"}[model.subsystem]
    data = preset_data(controller) if data is None else data
    return LQGWeights.from_mapping(data, len(model.states), len(model.inputs),
                                   len(model.outputs))


def design(params: Params, controller: str = "lqg", weights: dict | None = None) -> LQGDesign:
    """The thesis's design ``controller`` ('lqg', 'lqg-pendulum', 'lqg-bot') for ``params``."""
    if controller not in DESIGNS:
        raise ValueError(f"unknown LQG design {controller!r}; choose one of {', '.join(DESIGNS)}")
    model = linearize(params, DESIGNS[controller])
    return design_lqg(model, weights_for(model, weights, controller), name=controller,
                      cached=weights is None)


# ---------------------------------------------------------------------------- runtime
def _embed(d: LQGDesign, outs: tuple, ins: tuple) -> tuple[np.ndarray, ...]:
    """A design's matrices with inputs spread over [r(5); y(5)] and outputs over U(5)."""
    p = len(ins)
    nz = d.A_lqg.shape[0]
    B = np.zeros((nz, 10))
    C = np.zeros((5, nz))
    D = np.zeros((5, 10))
    for j, yi in enumerate(ins):
        B[:, yi] = d.B_lqg[:, j]
        B[:, 5 + yi] = d.B_lqg[:, p + j]
    for i, ui in enumerate(outs):
        C[ui, :] = d.C_lqg[i, :]
        for j, yi in enumerate(ins):
            D[ui, yi] = d.D_lqg[i, j]
            D[ui, 5 + yi] = d.D_lqg[i, p + j]
    return d.A_lqg, B, C, D


@dataclass(frozen=True)
class LinearRuntime:
    """A runtime linear controller on the full ``[Y_ref; Y] -> U`` interface, built from one or
    two designs (the split controller of chapter 7.4 is the pendulum and bot designs side by side).

    ``step(state, y_ref, y) -> (state, U)`` is eq. 6.21; it is pure (the state is passed in and
    returned) so the session can swap controllers between steps.
    """

    name: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    designs: tuple[LQGDesign, ...]
    estimate_index: tuple[tuple[int, int], ...]
    """(controller-state index, eq. 6.1 state index) of every model-state estimate."""
    integrator_index: tuple[tuple[int, int], ...]
    """(controller-state index, output index) of every integrator."""
    mixer: Mixer
    """Eq. 3.37 with the design model's ``u_nom`` and sign offset."""
    feedforward: OpenLoopWheel | None = None
    """A feedforward on U from the references (chapter 7.2.1's open-loop cart), or None."""

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    @property
    def Ts(self) -> float:
        return self.designs[0].Ts

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C, D) on ``[Y_ref; Y] -> U`` (the same interface as ``PIDSet.state_space``)."""
        return self.A, self.B, self.C, self.D

    def initial_state(self) -> np.ndarray:
        return np.zeros(self.n_states)

    def step(self, state: np.ndarray, y_ref, y) -> tuple[np.ndarray, np.ndarray]:
        v = np.concatenate([np.asarray(y_ref, dtype=float), np.asarray(y, dtype=float)])
        u = self.C @ state + self.D @ v
        return self.A @ state + self.B @ v, u

    def bumpless_state(self, x_hat: np.ndarray, u_now: np.ndarray, y_ref=None,
                       y=None) -> np.ndarray:
        """A start state from a state estimate (eq. 6.1's 8 states) whose first command equals
        ``u_now`` (the running controller's), so switching to this controller does not jump.

        The estimates are copied in; the integrators are solved for so that ``C z = u_now`` (in
        least squares on the commands this controller drives). ``y_ref`` and ``y`` are not
        needed (the controller has no feedthrough) and accepted for a common interface.
        """
        z = np.zeros(self.n_states)
        for zi, xi in self.estimate_index:
            z[zi] = x_hat[xi]
        ii = [zi for zi, _ in self.integrator_index]
        rows = np.flatnonzero(np.any(self.C != 0.0, axis=1))
        Ci = self.C[np.ix_(rows, ii)]
        rhs = np.asarray(u_now, dtype=float)[rows] - self.C[rows] @ z
        z[ii] = np.linalg.lstsq(Ci, rhs, rcond=None)[0]
        return z



def runtime(*designs: LQGDesign, mixer: Mixer, name: str | None = None,
            feedforward: OpenLoopWheel | None = None) -> LinearRuntime:
    """The runtime controller for one full design, or for pendulum + bot designs together.

    Parameters
    ----------
    *designs : LQGDesign
        One full design, or a pendulum and a bot design (side by side, chapter 7.4).
    mixer : Mixer
        The mixing of the design model (``Mixer.for_params(params)``).
    name : str, optional
        Default: the design names joined by ``+``.
    feedforward : OpenLoopWheel, optional
        A feedforward on U.
    """
    blocks = []
    est, integ = [], []
    offset = 0
    for d in designs:
        sub = d.model.subsystem
        outs = {"full": tuple(range(5)), "pendulum": PEN_INPUTS, "bot": BOT_INPUTS}[sub]
        ins = {"full": tuple(range(5)), "pendulum": PEN_OUTPUTS, "bot": BOT_OUTPUTS}[sub]
        blocks.append(_embed(d, outs, ins))
        n = len(d.model.states)
        est += [(offset + i, LIN_STATE_NAMES.index(s)) for i, s in enumerate(d.model.states)]
        integ += [(offset + n + j, OUTPUT_NAMES.index(y)) for j, y in enumerate(d.model.outputs)]
        offset += d.A_lqg.shape[0]
    A = scipy.linalg.block_diag(*[b[0] for b in blocks])
    B = np.vstack([b[1] for b in blocks])
    C = np.hstack([b[2] for b in blocks])
    D = sum(b[3] for b in blocks)
    return LinearRuntime(name=name or "+".join(d.name for d in designs), A=A, B=B, C=C, D=D,
                         designs=tuple(designs), estimate_index=tuple(est),
                         integrator_index=tuple(integ), mixer=mixer, feedforward=feedforward)


INTERFACE_INPUTS = REF_NAMES + OUTPUT_NAMES
INTERFACE_OUTPUTS = INPUT_NAMES
