r"""The thesis's PID set (chapter 5, Tables 5.1-5.3), discretised at 100 Hz.

Five loops: roll and pitch PID on the mast angles, yaw PID on the heading, and PI on the robot-
frame x and y velocities (the earth-frame references and measurements are turned into the robot
frame with the measured yaw; the commands go through the simplified mixing of eq. 5.1). Each loop
is MATLAB's parallel PID block

.. math::  C(s) = P + \frac{I}{s} + D \frac{N}{1 + N/s}

discretised by replacing ``1/s`` with ``T g(z)`` (forward Euler by default, as MATLAB's discrete
PID block of the thesis's Simulink models: the difference equations, the methods and the
anti-windup are :class:`PIDSet`'s Notes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers.mixing import Mixer, Mixing
from rada_model.names import Input, LinState, Output
from rada_model.parameters import Params

LOOPS = ("roll", "pitch", "yaw", "x", "y")
LOOP_COMMAND = {"roll": Input.PHI, "pitch": Input.THETA, "yaw": Input.PSI, "x": Input.X,
                "y": Input.Y}
_LOOP_OUTPUT = {"roll": Output.PHI, "pitch": Output.THETA, "yaw": Output.PSI, "x": Output.XDOT,
                "y": Output.YDOT}
GAIN_KEYS = ("P", "I", "D", "N")
DISCRETIZATIONS = {"forward-euler": 0.0, "backward-euler": 1.0, "tustin": 0.5}
ANTI_WINDUP = ("none", "clamp")


@dataclass(frozen=True)
class LoopGains:
    P: float
    I: float  # noqa: E741 - I: the integral gain, the thesis's name
    D: float
    N: float


@dataclass(frozen=True)
class PIDGains:
    """Gains of the five loops, in command units per SI unit of error."""

    roll: LoopGains
    pitch: LoopGains
    yaw: LoopGains
    x: LoopGains
    y: LoopGains

    @classmethod
    def from_mapping(cls, data: dict, Ts: float = 0.01) -> "PIDGains":
        """From ``{"roll": {"P":..., "I":..., "D":..., "N":...}, ...}``; checked."""
        loops = {}
        unknown = sorted(set(data) - set(LOOPS) - {"controller"})
        if unknown:
            raise ValueError(f"unknown PID loops: {', '.join(unknown)}")
        for name in LOOPS:
            if name not in data:
                raise ValueError(f"PID gains are missing the {name} loop")
            g = data[name]
            vals = {}
            for k in GAIN_KEYS:
                v = g.get(k, 0.0 if k == "D" else (16.0 if k == "N" else None))
                if v is None:
                    raise ValueError(f"PID gain {name} {k} is missing")
                try:
                    v = float(v)
                except (TypeError, ValueError):
                    raise ValueError(f"PID gain {name} {k} must be a number") from None
                if not math.isfinite(v):
                    raise ValueError(f"PID gain {name} {k} is not finite")
                if v < 0.0:
                    raise ValueError(f"PID gain {name} {k} must not be negative, got {v:g}")
                vals[k] = v
            if vals["D"] > 0.0 and not vals["N"] > 0.0:
                raise ValueError(f"PID gain {name} N must be positive when D is used")
            if vals["N"] * Ts >= 2.0:
                raise ValueError(f"PID gain {name} N = {vals['N']:g} makes the discrete filter "
                                 f"unstable (N T must stay below 2)")
            loops[name] = LoopGains(**vals)
        return cls(**loops)

    def as_mapping(self) -> dict:
        return {n: {k: getattr(getattr(self, n), k) for k in GAIN_KEYS} for n in LOOPS}


def thesis_gains() -> PIDGains:
    from controllers.weights import preset_data
    return PIDGains.from_mapping(preset_data("pid"))


@dataclass(frozen=True)
class PIDSet:
    """The runtime PID set: ``step(state, y_ref, y) -> (state, U)``, pure.

    Notes
    -----
    The loops are discretised by replacing ``1/s`` with ``T g(z)``. **Forward Euler** (``g =
    1/(z-1)``) is the default because it is the default integrator and filter method of MATLAB's
    discrete PID block, which the thesis's Simulink models used; with ``N T = 0.16`` it is well
    inside its stability limit ``N T < 2``. Backward Euler (``z/(z-1)``) and Tustin
    (``(z+1)/(2(z-1))``) are options. In difference equations, with ``c`` = 0, 1 or 1/2 for the
    three methods:

        d[k]    = N (D e[k] - f[k]) / (1 + c N T),      f[k+1] = f[k] + T d[k]
        i[k]    = x_i[k] + c I T e[k],                  x_i[k+1] = x_i[k] + I T e[k]
        u[k]    = P e[k] + i[k] + d[k]

    The controller state is explicit: ``(x_i, f)`` per loop, 10 numbers. Anti-windup
    (``anti_windup="clamp"``, off by default as in the thesis) stops a loop's integrator while its
    command is past the actuator limit and the error would push it further: the propeller loops are
    limited by ``min(u_nom, u_max - u_nom)`` (where one propeller of the pair saturates), the wheel
    loops by ``u_w_max``.
    """

    gains: PIDGains
    Ts: float = 0.01
    discretization: str = "forward-euler"
    anti_windup: str = "none"
    limits: tuple[float, ...] = (math.inf,) * 5
    """Command limit per loop (roll, pitch, yaw, x, y) for the anti-windup clamp."""
    name: str = "pid"
    mixer: Mixer | None = None
    """The mixing of eq. 5.1 with the design model's ``u_nom`` (set by ``for_params``)."""
    feedforward = None
    """No feedforward on U."""

    def __post_init__(self):
        if self.discretization not in DISCRETIZATIONS:
            raise ValueError(f"unknown discretisation {self.discretization!r}; choose one of "
                             f"{', '.join(DISCRETIZATIONS)}")
        if self.anti_windup not in ANTI_WINDUP:
            raise ValueError(f"unknown anti-windup {self.anti_windup!r}; choose 'none' or 'clamp'")
        g = self.gains
        self_arr = np.array([[getattr(getattr(g, n), k) for k in GAIN_KEYS] for n in LOOPS])
        object.__setattr__(self, "_g", self_arr)

    @classmethod
    def for_params(cls, params: Params, gains: PIDGains | None = None, **kw) -> "PIDSet":
        lim_prop = min(params.u_nom, params.u_max - params.u_nom)
        limits = (lim_prop, lim_prop, params.u_w_max, params.u_w_max, params.u_w_max)
        kw.setdefault("mixer", Mixer.for_params(params, Mixing.ROBOT_FRAME))
        return cls(gains or thesis_gains(), limits=limits, **kw)

    @property
    def n_states(self) -> int:
        return 2 * len(LOOPS)

    def initial_state(self) -> np.ndarray:
        return np.zeros(self.n_states)

    def errors(self, y_ref, y) -> np.ndarray:
        """Loop errors: angles directly, velocities in the robot frame (measured yaw)."""
        y_ref = np.asarray(y_ref, dtype=float)
        y = np.asarray(y, dtype=float)
        c, s = math.cos(y[Output.PSI]), math.sin(y[Output.PSI])
        ex = y_ref[Output.XDOT] - y[Output.XDOT]
        ey = y_ref[Output.YDOT] - y[Output.YDOT]
        return np.array([y_ref[Output.PHI] - y[Output.PHI], y_ref[Output.THETA] - y[Output.THETA],
                         y_ref[Output.PSI] - y[Output.PSI], c * ex + s * ey, -s * ex + c * ey])

    def step(self, state: np.ndarray, y_ref, y) -> tuple[np.ndarray, np.ndarray]:
        e = self.errors(y_ref, y)
        c = DISCRETIZATIONS[self.discretization]
        T = self.Ts
        P, I, D, N = self._g.T  # noqa: E741 - I: the integral gain, the thesis's name
        xi, f = state[0::2], state[1::2]
        d = N * (D * e - f) / (1.0 + c * N * T)
        u_loop = P * e + xi + c * I * T * e + d
        xi_next = xi + I * T * e
        if self.anti_windup == "clamp":
            lim = np.asarray(self.limits)
            winding = (np.abs(u_loop) > lim) & (np.sign(e) == np.sign(u_loop))
            xi_next = np.where(winding, xi, xi_next)
        new = np.empty_like(state)
        new[0::2] = xi_next
        new[1::2] = f + T * d
        U_cmd = np.zeros(5)
        for j, name in enumerate(LOOPS):
            U_cmd[LOOP_COMMAND[name]] = u_loop[j]
        return new, U_cmd

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C, D) of the set on ``[Y_ref; Y] -> U``, states ``(x_i, f)`` per loop in
        ``LOOPS`` order. Exact for the runtime ``step`` at yaw 0 without anti-windup (the
        velocity loops rotate into the robot frame with the measured yaw)."""
        c = DISCRETIZATIONS[self.discretization]
        T = self.Ts
        n = self.n_states
        A = np.eye(n)
        B = np.zeros((n, 10))
        C = np.zeros((5, n))
        D = np.zeros((5, 10))
        for j, name in enumerate(LOOPS):
            P, I, Dg, N = self._g[j]  # noqa: E741 - I: the integral gain, the thesis's name
            k = N / (1.0 + c * N * T)
            out, col = LOOP_COMMAND[name], _LOOP_OUTPUT[name]
            A[2 * j + 1, 2 * j + 1] = 1.0 - T * k
            for sign, cc in ((1.0, col), (-1.0, 5 + col)):  # e = r - y
                B[2 * j, cc] = sign * I * T
                B[2 * j + 1, cc] = sign * T * k * Dg
                D[out, cc] = sign * (P + c * I * T + k * Dg)
            C[out, 2 * j] = 1.0
            C[out, 2 * j + 1] = -k
        return A, B, C, D

    def bumpless_state(self, x_hat: np.ndarray, u_now: np.ndarray, y_ref=None,
                       y=None) -> np.ndarray:
        """A start state whose first command equals ``u_now``: each loop's derivative filter is
        set so the derivative term starts at zero, its integrator takes up the rest."""
        if y is None:
            y = np.array([x_hat[i] for i in (LinState.PHI, LinState.THETA, LinState.PSI,
                                             LinState.XDOT, LinState.YDOT)])
        y_ref = np.zeros(5) if y_ref is None else y_ref
        e = self.errors(y_ref, y)
        c = DISCRETIZATIONS[self.discretization]
        P, I, D, N = self._g.T  # noqa: E741 - I: the integral gain, the thesis's name
        u_loop = np.array([u_now[LOOP_COMMAND[n]] for n in LOOPS])
        state = np.empty(self.n_states)
        state[1::2] = D * e
        state[0::2] = u_loop - P * e - c * I * self.Ts * e
        return state
