r"""Linearisation about the upright equilibrium of eq. 6.5, and the subsystems of chapter 7.1.

The design model (chapter 6.1) is the chapter 3 model with three reductions the thesis makes:
the propeller motors are at their steady speed for their command (eq. 3.29, motor states
removed); the rolling-resistance signs are the disturbance inputs ``w = (w_psi, w_x, w_y)``
(eq. 6.3-6.4); saturation, dead zone and the sign offset are left out. Its inputs are the
controller commands U of eq. 6.2 through the mixing of eq. 3.37. About
``Lambda* = 0, U* = 0, w* = 0`` (eq. 6.5):

.. math::  \dot\Lambda = A \Lambda + B U + W w, \qquad Y = C \Lambda + D_U U + D_w w

with states in eq. 6.1's order, ``C = [I_5 0]`` (eq. 6.10) and zero feedthrough (eq. 6.11-6.12).
The Jacobians are central differences of the full nonlinear kernel with Richardson extrapolation
(relative accuracy ~1e-10, far below the published digits).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rada_model import dynamics as dyn
from rada_model.mixing import mix
from rada_model.names import (
    BOT_INPUTS,
    BOT_OUTPUTS,
    BOT_STATES,
    DIST_NAMES,
    INPUT_NAMES,
    LIN_FROM_SIM,
    LIN_STATE_NAMES,
    N_STATE,
    OUTPUT_NAMES,
    PEN_INPUTS,
    PEN_OUTPUTS,
    PEN_STATES,
    Disturbance,
    LinState,
    State,
)
from rada_model.parameters import Params

SUBSYSTEMS = ("full", "pendulum", "bot")


def design_derivative(lam, u, w, params: Params, pk: np.ndarray | None = None) -> np.ndarray:
    """Right-hand side of the design model (eq. 6.6 before linearisation).

    Parameters
    ----------
    lam : array_like, shape (8,)
        State Lambda of eq. 6.1.
    u : array_like, shape (5,)
        Command U of eq. 6.2.
    w : array_like, shape (3,)
        Disturbance inputs of eq. 6.3 (signs of psidot, robot-frame xdot and ydot).
    """
    pk = dyn.pack(params) if pk is None else pk
    lam = np.asarray(lam, dtype=float)
    s = np.zeros(N_STATE)
    for i, j in enumerate(LIN_FROM_SIM):
        s[j] = lam[i]
    motors = mix(u, lam[LinState.PSI], params.u_nom)
    om = [dyn.omega_steady(m, params.V_quad, pk) for m in motors[:4]]
    cp, sp = np.cos(s[State.PSI]), np.sin(s[State.PSI])
    v = dyn.rim_speeds(cp * s[State.XDOT] + sp * s[State.YDOT],
                       -sp * s[State.XDOT] + cp * s[State.YDOT], s[State.PSIDOT], pk,
                       dyn.PLAIN)
    fw = [dyn.wheel_force(motors[4 + i], v[i], params.V_bat, pk, dyn.PLAIN) for i in range(4)]
    qdd = np.empty(5)
    dyn.body_accel(s, om[0], om[1], om[2], om[3], fw[0], fw[1], fw[2], fw[3],
                   float(w[Disturbance.X]), float(w[Disturbance.Y]), float(w[Disturbance.PSI]),
                   0.0, 0.0, pk, qdd)
    out = np.empty(8)
    out[LinState.PHI], out[LinState.THETA], out[LinState.PSI] = (
        lam[LinState.PHIDOT], lam[LinState.THETADOT], lam[LinState.PSIDOT])
    out[LinState.XDOT], out[LinState.YDOT] = qdd[3], qdd[4]
    out[LinState.PHIDOT], out[LinState.THETADOT], out[LinState.PSIDOT] = qdd[0], qdd[1], qdd[2]
    return out


def _jacobian(f, n: int, step: float) -> np.ndarray:
    """d f / d z at z = 0 by central differences with one Richardson extrapolation."""
    cols = []
    for j in range(n):
        e = np.zeros(n)

        def cd(h, e=e, j=j):
            e[j] = h
            fp = f(e.copy())
            e[j] = -h
            fm = f(e.copy())
            return (fp - fm) / (2.0 * h)

        d1, d2 = cd(step), cd(step / 2.0)
        cols.append((4.0 * d2 - d1) / 3.0)
    return np.column_stack(cols)


def g_b(B: np.ndarray) -> float:
    """Eq. 6.13: ``1 / min(max |B|)`` (MATLAB's max over each column, then the smallest)."""
    return float(1.0 / np.min(np.max(np.abs(B), axis=0)))


@dataclass(frozen=True)
class LinearModel:
    """A linearised (sub)system ``xdot = A x + B u + W w``, ``y = C x + D_U u + D_w w``."""

    A: np.ndarray
    B: np.ndarray
    W: np.ndarray
    C: np.ndarray
    D_U: np.ndarray
    D_w: np.ndarray
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    disturbances: tuple[str, ...]
    outputs: tuple[str, ...]
    u_nom: float
    subsystem: str = "full"

    @property
    def G_B(self) -> float:
        """Eq. 6.13 (7.17 and 7.24 for the subsystems)."""
        return g_b(self.B)

    def subsystem_of(self, name: str) -> "LinearModel":
        """The pendulum (eq. 7.1-7.7) or ground-robot (eq. 7.8-7.16) subsystem of the full model.

        The pendulum subsystem keeps the rows of W for its states (the cart's rolling resistance
        does reach the pendulum); eq. 7.1 leaves W out because its design does not use it.
        """
        if self.subsystem != "full":
            raise ValueError("subsystems are taken from the full model")
        if name == "full":
            return self
        if name == "pendulum":
            xs, us, ys = PEN_STATES, PEN_INPUTS, PEN_OUTPUTS
        elif name == "bot":
            xs, us, ys = BOT_STATES, BOT_INPUTS, BOT_OUTPUTS
        else:
            raise ValueError(f"unknown subsystem {name!r}; choose one of {', '.join(SUBSYSTEMS)}")
        xs, us, ys = list(xs), list(us), list(ys)
        C = np.zeros((len(ys), len(xs)))
        for r, y in enumerate(ys):  # every output is one of the subsystem's states, by name
            C[r, [LIN_STATE_NAMES[x] for x in xs].index(OUTPUT_NAMES[y])] = 1.0
        return LinearModel(
            A=self.A[np.ix_(xs, xs)], B=self.B[np.ix_(xs, us)], W=self.W[xs, :],
            C=C, D_U=np.zeros((len(ys), len(us))), D_w=np.zeros((len(ys), self.W.shape[1])),
            states=tuple(LIN_STATE_NAMES[x] for x in xs),
            inputs=tuple(INPUT_NAMES[u] for u in us), disturbances=self.disturbances,
            outputs=tuple(OUTPUT_NAMES[y] for y in ys), u_nom=self.u_nom, subsystem=name)

    def to_json(self) -> dict:
        """The ``rada linearize --json`` object."""
        return {
            "subsystem": self.subsystem,
            "A": self.A.tolist(), "B": self.B.tolist(), "W": self.W.tolist(),
            "C": self.C.tolist(), "D_U": self.D_U.tolist(), "D_w": self.D_w.tolist(),
            "states": list(self.states), "inputs": list(self.inputs),
            "disturbances": list(self.disturbances), "outputs": list(self.outputs),
            "u_nom": self.u_nom, "G_B": self.G_B,
        }


def linearize(params: Params, subsystem: str = "full") -> LinearModel:
    """A, B, W, C, D_U, D_w about eq. 6.5 (``subsystem``: 'full', 'pendulum' or 'bot')."""
    if subsystem not in SUBSYSTEMS:
        raise ValueError(f"unknown subsystem {subsystem!r}; choose one of {', '.join(SUBSYSTEMS)}")
    pk = dyn.pack(params)
    z8, z5, z3 = np.zeros(8), np.zeros(5), np.zeros(3)
    A = _jacobian(lambda x: design_derivative(x, z5, z3, params, pk), 8, 1e-4)
    B = _jacobian(lambda u: design_derivative(z8, u, z3, params, pk), 5, 0.05 * params.u_nom)
    Wm = _jacobian(lambda w: design_derivative(z8, z5, w, params, pk), 3, 0.5)
    C = np.zeros((5, 8))
    C[np.arange(5), np.arange(5)] = 1.0
    full = LinearModel(A=A, B=B, W=Wm, C=C, D_U=np.zeros((5, 5)), D_w=np.zeros((5, 3)),
                       states=LIN_STATE_NAMES, inputs=INPUT_NAMES, disturbances=DIST_NAMES,
                       outputs=OUTPUT_NAMES, u_nom=params.u_nom)
    return full.subsystem_of(subsystem)
