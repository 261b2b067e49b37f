"""Stability margins of the discrete loop broken at each plant input, and the closed-loop poles
as damping and natural frequency: what a control engineer reads while tuning (MATLAB's Control
System Designer shows the same).

The loop is the design model discretised by zero-order hold, ``(A_d, B_d, C)``, in feedback
with a controller on ``[r; y] -> U`` (any runtime controller's ``state_space()``: LQG, PID,
split; ``r = 0``). Broken at input ``i`` with every other loop closed: a signal ``v`` replaces
``u_i``, ``w`` is what the controller commands on ``u_i``, and ``L_i(z) = -w/v``, so that the
loop closed again is the usual negative feedback ``1 + L_i`` (:func:`loop_at_input`).

Margins (:func:`margins`) are our own, computed on the discrete loop's exact frequency response
``L(e^{jwT})`` (python-control's ``stability_margins`` takes the same discrete system; the
tests check ours against it and against closed forms): a grid of :data:`GRID_POINTS`
frequencies, log-spaced from :data:`W_MIN` to the Nyquist frequency ``pi/T``, locates every
crossing, and Brent's method on the response refines each to 1e-12 relative.

* Gain margins: at each crossing of the negative real axis (phase -180 deg), ``1/|L|``. The
  smallest above 1 is how much the gain may rise; the largest below 1 how much it may fall (a
  loop with unstable open-loop poles, as the pendulum's, has both, as MATLAB's ``allmargin``
  reports them); ``None`` where there is no such crossing (an infinite margin).
* Phase margin: at each gain crossover (``|L| = 1``), ``180 deg + arg L`` wrapped to
  (-180, 180] deg; the smallest.
* Delay margin: the smallest ``PM / w_c`` over the crossovers with a positive phase margin: the
  extra delay the loop takes before it goes unstable [s], also in samples of ``T`` (the camera
  runs at the controller's 100 Hz, so one sample is one camera frame).

:func:`pole_table` writes poles ``z`` as ``s = ln(z)/T``: natural frequency ``|s|`` and damping
``-Re(s)/|s|``. Everything here is pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

W_MIN = 1e-3
"""The lowest frequency searched [rad/s]."""
GRID_POINTS = 600
BODE_POINTS = 160
"""Frequencies of the Bode plot of the weakest loop (log-spaced to the Nyquist frequency) ..."""
BODE_W_MIN = 0.05
"""... from this one [rad/s] (0.008 Hz)."""


# ---------------------------------------------------------------------------- the loops
def loop_at_input(A_d, B_d, C, A_c, B_c, C_c, D_c, i: int):
    """The state space ``(A, B, C, D)`` of ``L_i`` (module docstring): the plant ``(A_d, B_d,
    C)`` with the controller's ``y`` half (``B_c[:, p:]``, ``D_c[:, p:]``) closed on every input
    but ``i``."""
    A_d, B_d, C = (np.asarray(m, dtype=float) for m in (A_d, B_d, C))
    A_c, B_c, C_c, D_c = (np.asarray(m, dtype=float) for m in (A_c, B_c, C_c, D_c))
    n, m = B_d.shape
    p = C.shape[0]
    nc = A_c.shape[0]
    B_y, D_y = B_c[:, p:], D_c[:, p:]
    E = np.eye(m)
    E[i, i] = 0.0
    A = np.block([[A_d + B_d @ E @ D_y @ C, B_d @ E @ C_c], [B_y @ C, A_c]])
    B = np.concatenate([B_d[:, i], np.zeros(nc)])[:, None]
    Cl = -np.concatenate([D_y[i] @ C, C_c[i]])[None, :]  # L = -w/v
    return A, B, Cl, np.zeros((1, 1))


def frequency_response(A, B, C, D, w, Ts: float) -> np.ndarray:
    """``C (zI - A)^{-1} B + D`` at ``z = e^{j w Ts}`` for every ``w`` [rad/s] (SISO)."""
    return _Response(A, B, C, D, Ts)(w)


class _Response:
    """The frequency response of one SISO system, fast: in the modal form ``sum_k r_k / (z -
    lambda_k) + D`` when ``A``'s eigenvectors are well conditioned (one division per mode and
    frequency), by solving ``(zI - A) x = B`` otherwise."""

    def __init__(self, A, B, C, D, Ts: float):
        self.A, self.B, self.C = (np.asarray(m, dtype=float) for m in (A, B, C))
        self.D = complex(np.asarray(D, dtype=float).reshape(-1)[0]) if np.size(D) else 0j
        self.Ts = float(Ts)
        lam, V = np.linalg.eig(self.A)
        self.modal = bool(np.linalg.cond(V) < 1e8)
        if self.modal:
            self.lam = lam
            self.res = (self.C @ V)[0] * np.linalg.solve(V, self.B.astype(complex))[:, 0]

    def __call__(self, w) -> np.ndarray:
        w = np.atleast_1d(np.asarray(w, dtype=float))
        z = np.exp(1j * w * self.Ts)
        if self.modal:
            return (self.res[None, :] / (z[:, None] - self.lam[None, :])).sum(axis=1) + self.D
        n = self.A.shape[0]
        M = z[:, None, None] * np.eye(n)[None] - self.A[None].astype(complex)
        rhs = np.broadcast_to(self.B.astype(complex), (len(w), n, 1))
        x = np.linalg.solve(M, rhs)
        return (self.C.astype(complex) @ x)[:, 0, 0] + self.D


@dataclass(frozen=True)
class Margins:
    """The margins of one loop (module docstring); ``None`` where there is no crossing."""

    gain_up: float | None
    """The factor the gain may rise by (> 1)."""
    gain_down: float | None
    """The factor the gain may fall to (< 1), for a loop with unstable open-loop poles."""
    phase_deg: float | None
    crossover: float | None
    """The gain crossover of the smallest phase margin [rad/s]."""
    delay_s: float | None
    delay_samples: float | None

    def to_json(self) -> dict:
        return {"gain_up": self.gain_up, "gain_down": self.gain_down,
                "phase_deg": self.phase_deg, "crossover_rad_s": self.crossover,
                "delay_s": self.delay_s, "delay_samples": self.delay_samples}


def _root(f, a: float, b: float) -> float:
    """The root of ``f`` between the grid frequencies ``a`` and ``b`` (a sign change), by
    Brent's method on log frequency, to 1e-12 relative."""
    from scipy.optimize import brentq

    def g(u: float) -> float:
        return f(math.exp(u))

    ua, ub = math.log(a), math.log(b)
    fa, fb = g(ua), g(ub)
    if fa == 0.0 or fb == 0.0 or (fa > 0) == (fb > 0):  # on a grid point (within rounding)
        return math.exp(ua if abs(fa) <= abs(fb) else ub)
    return math.exp(brentq(g, ua, ub, xtol=1e-12))


def margins(A, B, C, D, Ts: float) -> Margins:
    """The margins of the SISO discrete loop ``(A, B, C, D)`` (negative feedback)."""
    A, B, C, D = (np.asarray(m, dtype=float) for m in (A, B, C, D))
    w_top = math.pi / Ts
    w = np.geomspace(W_MIN, w_top, GRID_POINTS)
    response = _Response(A, B, C, D, Ts)
    L = response(w)

    def at(x: float) -> complex:
        return complex(response(x)[0])

    # gain margins: crossings of the negative real axis
    gains = []
    im = L.imag
    for k in np.flatnonzero(np.sign(im[:-1]) != np.sign(im[1:])):
        wx = _root(lambda x: at(x).imag, w[k], w[k + 1])
        v = at(wx)
        if v.real < 0 and abs(v) > 0:
            gains.append(1.0 / abs(v))
    ends = [L[-1]]  # the Nyquist frequency: z = -1, where the response is real
    if np.linalg.cond(np.eye(A.shape[0]) - A) < 1e12:  # and z = 1, unless an integrator
        ends.append(at(0.0))
    for end in ends:
        if abs(end.imag) <= 1e-9 * max(1.0, abs(end)) and end.real < 0:
            gains.append(1.0 / abs(end))
    up = min((g for g in gains if g > 1.0), default=None)
    down = max((g for g in gains if g < 1.0), default=None)
    # phase and delay margins: the gain crossovers
    mag = np.abs(L) - 1.0
    pm, wc, dm = None, None, None
    for k in np.flatnonzero(np.sign(mag[:-1]) != np.sign(mag[1:])):
        wx = _root(lambda x: abs(at(x)) - 1.0, w[k], w[k + 1])
        phase = math.degrees(math.atan2(at(wx).imag, at(wx).real))
        margin = (180.0 + phase + 180.0) % 360.0 - 180.0  # wrapped to (-180, 180]
        if margin == -180.0:
            margin = 180.0
        if pm is None or abs(margin) < abs(pm):
            pm, wc = margin, wx
        if margin > 0:
            d = math.radians(margin) / wx
            dm = d if dm is None else min(dm, d)
    def f(v):
        return None if v is None else float(v)

    return Margins(f(up), f(down), f(pm), f(wc), f(dm), None if dm is None else float(dm / Ts))


# ---------------------------------------------------------------------------- poles
def pole_table(poles, Ts: float, limit: int | None = None) -> list[dict]:
    """Poles ``z`` as ``{"z": |z|, "damping", "wn_rad_s", "fn_hz", "tau_s"}``, the slowest
    first, a complex pair once (its upper half); poles at the origin are left out.

    ``tau_s`` is the time constant ``1/(damping wn)`` (``None`` for an undamped pole)."""
    out = []
    for z in sorted(np.asarray(poles, dtype=complex), key=lambda q: (-abs(q), -q.imag)):
        if abs(z) < 1e-12 or z.imag < -1e-12:
            continue
        s = np.log(z) / Ts
        wn = abs(s)
        zeta = -s.real / wn if wn > 0 else 1.0
        sigma = -s.real
        out.append({"z": float(abs(z)), "damping": float(zeta), "wn_rad_s": float(wn),
                    "fn_hz": float(wn / (2 * math.pi)),
                    "tau_s": float(1.0 / sigma) if sigma > 0 else None})
        if limit is not None and len(out) >= limit:
            break
    return out


# ---------------------------------------------------------------------------- the console's
def analyse(A_d, B_d, C, controller_ss, Ts: float, input_names, poles=None) -> dict:
    """Every input's margins, the Bode data of the weakest loop (the smallest delay margin)
    and the pole table, as plain data (the console's "Margins" folder).

    Parameters
    ----------
    A_d, B_d, C : arrays
        The discrete design plant.
    controller_ss : tuple
        ``(A_c, B_c, C_c, D_c)`` on ``[r; y] -> U``.
    Ts : float
    input_names : sequence of str
    poles : array, optional
        The closed loop's poles (default: those of the loop closed at every input).
    """
    A_c, B_c, C_c, D_c = controller_ss
    rows = []
    loops = []
    for i, name in enumerate(input_names):
        ss = loop_at_input(A_d, B_d, C, A_c, B_c, C_c, D_c, i)
        loops.append(ss)
        rows.append({"input": name, **margins(*ss, Ts).to_json()})

    def fragility(r):  # the smallest delay margin; no crossover at all is the strongest
        return (r["delay_s"] if r["delay_s"] is not None else math.inf,
                r["phase_deg"] if r["phase_deg"] is not None else math.inf)

    weakest = min(range(len(rows)), key=lambda i: fragility(rows[i]))
    w = np.geomspace(BODE_W_MIN, math.pi / Ts, BODE_POINTS)
    L = _Response(*loops[weakest], Ts)(w)
    phase = np.degrees(np.unwrap(np.angle(L)))
    if phase.size and phase[0] > 0:  # the usual picture: the phase starts at or below 0
        phase -= 360.0 * math.ceil(phase[0] / 360.0)
    mag_db = 20.0 * np.log10(np.maximum(np.abs(L), 1e-30))
    if poles is None:
        A, B, Cl, _ = loops[weakest]
        poles = np.linalg.eigvals(A + B @ Cl * -1.0)  # the loop closed again: v = w = -L v
    return {"inputs": rows, "weakest": input_names[weakest],
            "bode": np.array([w / (2 * math.pi), mag_db, phase], dtype=np.float32),
            "poles": pole_table(poles, Ts), "Ts": Ts}
