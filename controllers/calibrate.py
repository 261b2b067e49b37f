r"""Calibration: fit the uncertain parameters of a plant so that the closed loop reproduces a
robot, from its logs or from step-test figures.

The closed loop is always the robot's: its controller designed on the nominal model (Table 4.5,
as the robot's code was), mixing and feedforward included, flying a plant with the candidate
parameters (:func:`controllers.closed_loop.rollout_batch`, compiled). Two kinds of data: logs
(:func:`fit_runs`: each run replayed with its references and battery voltages, residuals the
measured minus the simulated outputs scaled by their spread, so the cost follows
:func:`controllers.metrics.fit_percent`) and step-test figures (:func:`fit_targets`: the
thesis's metrics of the simulated plant against the figures, relative). Parameters are fitted
within :data:`BOUNDS` by trust-region reflective least squares in coordinates scaled to the
bounds, the Jacobian's columns simulated as one batch; the camera delay, an integer, is searched
over :data:`DELAYS` with a continuous fit per value. :class:`Calibration` holds the estimate
with its uncertainty, as a system-identification tool gives it.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from controllers import registry
from controllers.closed_loop import LinearController, rollout_batch
from controllers.metrics import fit_percent
from controllers.steptest import AXES, StepScript
from rada_model import dynamics as dyn
from rada_model.names import OUTPUT_NAMES, Output
from rada_model.parameters import Params
from rada_model.profiles import Profile
from rada_model.simulator import CameraConfig

DEFAULT_FREE = ("V_bat", "u_dead", "mu_rx", "mu_ry", "mu_rpsi", "x_cm", "y_cm", "delay")
"""What a log fit frees by default: what a real robot most plausibly gets wrong."""
TARGET_FREE = ("V_bat", "V_quad", "u_dead", "mu_rx", "mu_ry", "x_cm", "y_cm", "delay")
"""What a fit to step-test figures frees by default (the reality profile's uncertain part)."""
DELAYS = (0, 1, 2, 3)
"""Camera delays searched [samples of 10 ms]."""
CORRELATED = 0.95
"""Pairs correlated above this (in magnitude) are flagged as not separately identifiable."""
MISSING_METRIC = 1.0
"""The residual of a metric the simulation never meets (a rise that never settles): 100 %."""

BOUNDS = {
    "V_bat": (6.0, 8.4),
    "V_quad": (12.0, 16.8),
    "u_dead": (2816.0, 11264.0),
    "mu_rx": (0.05, 0.35),
    "mu_ry": (0.05, 0.35),
    "mu_rpsi": (0.05, 0.35),
    "x_cm": (-0.005, 0.005),
    "y_cm": (-0.005, 0.005),
    "tau": (0.03, 0.12),
    "K_Vw": (100.0, 150.0),
    "wheel_ovality": (0.0, 1.0),
}
"""Physically defensible ranges of the usual free parameters: the
batteries within a LiPo's range (2S for the wheels, 4S for the propellers: 3.0 to 4.2 V a
cell); the dead zone within a factor 2 of Table 4.5's 5632; the rolling resistance within a
factor 2 of the thesis's two identifications (0.1014 in Table 4.5, 0.156-0.177 in Table 4.6);
the centre of mass within 5 mm of the axis; the propeller time constant within a factor 2 of
0.06 s; the wheel motor constant within 20 % of both tables. Any other parameter is bounded
within a factor 2 of its start value (a zero start needs explicit bounds)."""


# ---------------------------------------------------------------------------- the free set
@dataclass(frozen=True)
class Free:
    """One continuous free parameter and its bounds.

    Attributes
    ----------
    name : str
        A numeric field of :class:`rada_model.parameters.Params`.
    lo, hi : float
        Its bounds, ``lo < hi``.
    """

    name: str
    lo: float
    hi: float

    def z(self, value: float) -> float:
        """``value`` in the scaled coordinate, clipped to [0, 1]."""
        return min(max((value - self.lo) / (self.hi - self.lo), 0.0), 1.0)

    def value(self, z: float) -> float:
        """The parameter at scaled coordinate ``z``."""
        return self.lo + float(z) * (self.hi - self.lo)


def numeric_params() -> tuple[str, ...]:
    """The names a fit may free (every numeric field of ``Params``), and ``delay``."""
    return tuple(f.name for f in dataclasses.fields(Params)
                 if f.name not in ("name", "rod_inertia")) + ("delay",)


def resolve_free(requested, start: Params) -> tuple[list[Free], bool]:
    """The continuous free parameters with their bounds, and whether the delay is searched.

    Parameters
    ----------
    requested : iterable
        Names, or ``(name, lo, hi)`` with explicit bounds (``None`` for the default).
    start : Params
        The start values (a start outside the bounds is clipped into them by the fit).

    Raises
    ------
    ValueError
        An unknown or repeated name, bounds not ``lo < hi``, a parameter with a zero start and
        no known range, a parameter the fit cannot vary (``u_nom`` and the like stay as they
        are designed).
    """
    allowed = numeric_params()
    out: list[Free] = []
    delay = False
    seen: set[str] = set()
    for item in requested:
        name, lo, hi = (item, None, None) if isinstance(item, str) else item
        if name in seen:
            raise ValueError(f"--free: {name} is given twice")
        seen.add(name)
        if name not in allowed:
            raise ValueError(f"--free: {name!r} is not a parameter of `rada params` (or delay)")
        if name == "delay":
            if lo is not None or hi is not None:
                raise ValueError("--free: the delay takes no bounds (it is searched over "
                                 f"{', '.join(map(str, DELAYS))})")
            delay = True
            continue
        v = float(getattr(start, name))
        dlo, dhi = BOUNDS.get(name, (None, None))
        if dlo is None:
            if v == 0.0:
                if lo is None or hi is None:
                    raise ValueError(f"--free: {name} starts at 0 and has no known range; give "
                                     f"bounds as {name}=LO:HI")
            else:
                dlo, dhi = sorted((v / 2.0, v * 2.0))
        lo = dlo if lo is None else float(lo)
        hi = dhi if hi is None else float(hi)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"--free: the bounds of {name} must be finite with LO < HI, got "
                             f"{lo!r}:{hi!r}")
        try:
            start.replace(**{name: lo})
            start.replace(**{name: hi})
        except ValueError as e:
            raise ValueError(f"--free: the bounds of {name} are not physical: {e}") from None
        out.append(Free(name, lo, hi))
    if not out and not delay:
        raise ValueError("--free: nothing to fit")
    return out, delay


# ---------------------------------------------------------------------------- runs
@dataclass(frozen=True)
class Run:
    """One recorded run, as the fit uses it (rows on the 10 ms grid).

    Attributes
    ----------
    refs : (n, 5) ndarray
        References in force (``REF_NAMES`` order).
    batteries : (n, 2) ndarray
        Reported (V_quad, V_bat) [V]; NaN where not logged (the start profile's voltages).
    y : (n, 5) ndarray
        Measured outputs (``OUTPUT_NAMES``).
    controller : str
        The robot's controller (a registry name with the ``shadow`` role).
    positions : (n, 2) ndarray, optional
        Measured x, y [m] (for the camera's noise).
    source : str
    dt : float
        The grid [s].
    """

    refs: np.ndarray
    batteries: np.ndarray
    y: np.ndarray
    controller: str = "lqg"
    positions: np.ndarray | None = None
    source: str = ""
    dt: float = 0.01

    @property
    def n(self) -> int:
        return int(self.y.shape[0])


def battery_line(t: np.ndarray, v: np.ndarray) -> tuple[float, float, float] | None:
    """Straight-line fit ``v = a + b t`` of one battery's readings: (a, b, residual std), or
    ``None`` without readings."""
    ok = np.isfinite(v) & (v > 0)
    if ok.sum() < 2:
        return None
    b, a = np.polyfit(t[ok], v[ok], 1)
    res = v[ok] - (a + b * t[ok])
    return float(a), float(b), float(np.std(res, ddof=2) if ok.sum() > 2 else 0.0)


def noise_estimate(run_list) -> tuple[float | None, float | None]:
    """The camera's noise in the logs: (angle [rad], position [m]) standard deviations from
    the median absolute second difference of the samples (white noise e has ``var(d2 e) =
    6 var(e)``; the smooth motion adds little at 100 Hz). ``None`` where not logged."""
    def sd(cols):
        d2 = np.concatenate([np.diff(c, 2) for c in cols if c.size > 2])
        if d2.size == 0:
            return None
        return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))
    ang = sd([r.y[:, i] for r in run_list for i in (Output.PHI, Output.THETA, Output.PSI)])
    pos = [r.positions[:, i] for r in run_list if r.positions is not None for i in (0, 1)]
    return ang, (sd(pos) if pos else None)


def simulate_run(profile: Profile, design: Params, controller: str, refs: np.ndarray,
                 seed: int = 0, dt: float = 0.01) -> tuple[Run, np.ndarray]:
    """A run of the robot ``profile`` describes, as the emulator would log it: the controller
    designed on ``design`` flying the profile's plant with its camera noise and delay, the true
    (sagging) batteries driving it and reported with the profile's noise.

    Returns
    -------
    run : Run
        With the measured positions (integrated back from the camera's differenced
        velocities, from the first sample at 0).
    U : (n, 5) ndarray
        The controller's commands.
    """
    from controllers.closed_loop import rollout
    refs = np.ascontiguousarray(refs, dtype=float)
    n = refs.shape[0]
    true = profile.battery_series(n, dt)
    ctrl = LinearController.of(registry.build(controller, design, role="shadow"))
    ro = rollout(profile.params, ctrl, refs, camera=profile.camera, seed=seed,
                 record_states=False, batteries=true)
    rng = np.random.default_rng([int(seed), 0xBA77])
    reported = np.maximum(true + rng.standard_normal(true.shape) * profile.battery_noise_std,
                          0.0)
    k = ro.periods
    pos = np.zeros((k, 2))
    pos[1:] = np.cumsum(ro.y[1:, [Output.XDOT, Output.YDOT]], axis=0) * dt
    run = Run(refs=refs[:k], batteries=reported[:k], y=ro.y, controller=controller,
              positions=pos, source=f"simulated {profile.name}", dt=dt)
    return run, ro.u


# ---------------------------------------------------------------------------- the result
@dataclass
class Calibration:
    """The outcome of a fit.

    Attributes
    ----------
    names : list of str
        The continuous free parameters, in order.
    values, stderr : dict
        ``{name: value}`` and ``{name: standard error}`` (``None`` where not identifiable).
    ci95 : dict
        ``{name: (lo, hi)}`` (``None`` where not identifiable).
    delay : int
        The camera delay [samples].
    fit_before, fit_after : dict
        ``{output: fit percent}`` (logs), or ``{"controller axis metric": agreement percent}``
        (targets: ``100 (1 - |sim - target| / target)``).
    correlated : list
        ``[a, b, r]`` for each pair with ``|r| > CORRELATED``.
    simulations : int
        Closed-loop rollouts run.
    seconds : float
        Wall-clock time of the fit.
    profile : Profile
        The start profile with the fitted parameters and delay.
    cost_by_delay : dict
        ``{delay: cost}`` (``0.5 |r|^2`` at each delay's optimum).
    at_bound : list of str
        Parameters that ended on a bound (their interval is not meaningful).
    unidentified : list of str
        Parameters without effect on the data, left at their start values.
    metrics : dict or None
        Targets fit: ``{controller: {axis: {metric: {target, before, after}}}}``.
    notes : list of str

    Notes
    -----
    Uncertainty, as a system-identification tool gives it: the covariance of the estimate is
    ``s^2 (J^T J)^{-1}`` with ``J`` the Jacobian at the optimum and ``s^2 = |r|^2 / (m - n)``; for
    logs, whose residuals are correlated from one period to the next, the Newey-West sandwich
    ``(J^T J)^{-1} S (J^T J)^{-1} m / (m - n)`` instead (``S`` the long-run covariance of the
    score, Bartlett weights, :meth:`_Problem.long_run`); the standard error is the root of its
    diagonal, the 95 % interval ``value +- t_{0.975, m - n} se``, and a pair whose correlation
    exceeds :data:`CORRELATED` in magnitude is flagged as not separately identifiable. A parameter
    that has no effect on the data (a zero column, e.g. the yaw friction without yaw motion) is left
    at its start value and said so.
    """

    names: list[str]
    values: dict
    stderr: dict
    ci95: dict
    delay: int
    fit_before: dict
    fit_after: dict
    correlated: list
    simulations: int
    seconds: float
    profile: Profile
    cost_by_delay: dict = field(default_factory=dict)
    at_bound: list = field(default_factory=list)
    unidentified: list = field(default_factory=list)
    metrics: dict | None = None
    notes: list = field(default_factory=list)
    residuals: int = 0

    def to_json(self) -> dict:
        """The ``--json`` object: ``params``, ``delay``, ``fit_before``, ``fit_after``,
        ``correlated``, ``simulations``, ``seconds`` (and ``metrics`` for a targets fit)."""
        def num(v):
            return None if v is None or not math.isfinite(v) else float(v)
        params = {}
        for n in self.names + self.unidentified:
            ci = self.ci95.get(n)
            params[n] = {"value": float(self.values[n]), "stderr": num(self.stderr.get(n)),
                         "ci95": None if ci is None else [num(ci[0]), num(ci[1])]}
        out = {"params": params, "delay": int(self.delay),
               "fit_before": {k: num(v) for k, v in self.fit_before.items()},
               "fit_after": {k: num(v) for k, v in self.fit_after.items()},
               "correlated": [[a, b, float(r)] for a, b, r in self.correlated],
               "simulations": int(self.simulations), "seconds": float(self.seconds)}
        if self.metrics is not None:
            out["metrics"] = self.metrics
        return out


# ---------------------------------------------------------------------------- the engine
class _Problem:
    """What both fits share: the free set, the plants of a batch, the counters."""

    series: list = []
    """(periods, outputs) of each run whose residuals are a time series (row-major), for the
    covariance of :meth:`long_run`; empty: independent residuals."""
    lag: int | None = None
    """The Newey-West bandwidth [samples] (``None``: from the residuals)."""

    def __init__(self, start: Profile, free: list[Free]):
        self.start = start
        self.free = free
        self.simulations = 0
        self.z0 = np.array([f.z(getattr(start.params, f.name)) for f in free])

    def params_of(self, z) -> dict:
        return {f.name: f.value(zi) for f, zi in zip(self.free, z, strict=False)}

    def residuals(self, Z: np.ndarray, delay: int) -> np.ndarray:  # (N, m)
        raise NotImplementedError

    # least squares with a batched Jacobian and a cache of the last point
    def solve(self, z0: np.ndarray, delay: int, step: float, max_nfev: int):
        from scipy.optimize import least_squares
        cache: dict = {}

        def fun(z):
            key = z.tobytes()
            if key not in cache:
                cache.clear()
                cache[key] = self.residuals(z[None, :], delay)[0]
            return cache[key]

        def jac(z):
            f0 = fun(z)
            Z, hs = [], []
            for i in range(z.size):
                h = step if z[i] + step <= 1.0 else -step
                zi = z.copy()
                zi[i] += h
                Z.append(zi)
                hs.append(h)
            F = self.residuals(np.array(Z), delay)
            return np.column_stack([(F[i] - f0) / hs[i] for i in range(z.size)])

        if z0.size == 0:  # only the delay is searched
            r = fun(z0)
            return z0, r, np.zeros((r.size, 0))
        res = least_squares(fun, z0, jac=jac, bounds=(0.0, 1.0), method="trf", x_scale=1.0,
                            ftol=1e-8, xtol=1e-8, gtol=1e-8, max_nfev=max_nfev)
        return res.x, res.fun, res.jac

    def uncertainty(self, z, r, J, notes) -> tuple[dict, dict, dict, list, list]:
        """Standard errors, 95 % intervals, correlated pairs, parameters at a bound."""
        from scipy.stats import t as student
        names = [f.name for f in self.free]
        span = np.array([f.hi - f.lo for f in self.free])
        m, n = r.size, len(names)
        se = {k: None for k in names}
        ci = {k: None for k in names}
        correlated, at_bound = [], [f.name for f, zi in zip(self.free, z, strict=False)
                                    if zi <= 1e-3 or zi >= 1.0 - 1e-3]
        if n == 0 or m <= n:
            return se, ci, {}, correlated, at_bound
        Jp = J / span[None, :]  # d r / d p
        s2 = float(r @ r) / (m - n)
        JTJ = Jp.T @ Jp
        inv = np.linalg.pinv(JTJ, rcond=1e-12, hermitian=True)
        cov = inv * s2
        if self.series:  # residuals correlated in time: the Newey-West sandwich
            cov = inv @ self.long_run(Jp, r) @ inv * (m / (m - n))
        q = float(student.ppf(0.975, m - n))
        values = self.params_of(z)
        sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        for i, k in enumerate(names):
            se[k] = float(sd[i])
            ci[k] = (values[k] - q * sd[i], values[k] + q * sd[i])
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = cov / np.outer(sd, sd)
        for i in range(n):
            for j in range(i + 1, n):
                if np.isfinite(corr[i, j]) and abs(corr[i, j]) > CORRELATED:
                    correlated.append([names[i], names[j], float(corr[i, j])])
        if correlated:
            notes.append("not separately identifiable from these data (|correlation| > "
                         f"{CORRELATED}): " + ", ".join(f"{a} and {b} ({r:+.3f})"
                                                      for a, b, r in correlated))
        return se, ci, cov, correlated, at_bound

    def long_run(self, Jp: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Newey-West estimate of ``sum_t sum_s g_t g_s^T`` with ``g_t = J_t^T r_t`` summed over
        the outputs of period ``t``, Bartlett weights up to the bandwidth :attr:`used_lag`."""
        g_runs, off = [], 0
        for periods, outputs in self.series:
            size = periods * outputs
            Jr = Jp[off:off + size].reshape(periods, outputs, -1)
            g_runs.append(np.einsum("tjk,tj->tk", Jr, r[off:off + size].reshape(periods,
                                                                                 outputs)))
            off += size
        lag = self.lag if self.lag is not None else self.bandwidth(r)
        self.used_lag = lag
        S = sum(g.T @ g for g in g_runs)
        for ell in range(1, lag + 1):
            w = 1.0 - ell / (lag + 1.0)
            for g in g_runs:
                if ell < g.shape[0]:
                    G = g[ell:].T @ g[:-ell]
                    S = S + w * (G + G.T)
        return S

    def bandwidth(self, r: np.ndarray) -> int:
        """The lag beyond which every output's residual autocorrelation stays below 0.05 (at
        least 10 samples, at most a quarter of the shortest run)."""
        acfs, off, shortest = [], 0, min(p for p, _ in self.series)
        top = max(10, shortest // 4)
        for periods, outputs in self.series:
            e = r[off:off + periods * outputs].reshape(periods, outputs)
            off += periods * outputs
            e = e - e.mean(axis=0)
            f = np.fft.rfft(e, n=2 * periods, axis=0)
            ac = np.fft.irfft(f * np.conj(f), n=2 * periods, axis=0)[:top + 1]
            acfs.append(ac / np.maximum(ac[:1], 1e-300))
        worst = np.max(np.abs(np.concatenate(acfs, axis=1)), axis=1)
        above = np.flatnonzero(worst >= 0.05)
        return int(min(max(10, above[-1] + 1 if above.size else 10), top))

    def drop_unidentified(self, delay: int, step: float, notes: list) -> list[str]:
        """Remove the parameters with no effect on the residuals (a zero Jacobian column)."""
        if not self.free:
            return []
        z = self.z0
        Z = [z] + [z + np.eye(z.size)[i] * (step if z[i] + step <= 1 else -step)
                   for i in range(z.size)]
        F = self.residuals(np.array(Z), delay)
        norms = np.linalg.norm(F[1:] - F[0][None, :], axis=1)
        floor = 1e-9 * max(norms.max(), 1e-300)
        dead = [f.name for f, nm in zip(self.free, norms, strict=False) if not nm > floor]
        if dead:
            notes.append(f"no effect on these data, left at the start value: {', '.join(dead)}")
            keep = [i for i, f in enumerate(self.free) if f.name not in dead]
            self.free = [self.free[i] for i in keep]
            self.z0 = self.z0[keep]
        return dead


def _profile_with(start: Profile, values: dict, delay: int) -> Profile:
    return start.replace(params=start.params.replace(**values),
                         camera=dataclasses.replace(start.camera, delay=int(delay)))


class _RunProblem(_Problem):
    """Residuals of logs: measured minus replayed outputs, scaled per output."""

    def __init__(self, runs: list[Run], design: Params, start: Profile, free: list[Free]):
        super().__init__(start, free)
        self.runs = runs
        self.series = [(r.n, 5) for r in runs]
        self.ctrl = {c: LinearController.of(registry.build(c, design, role="shadow"))
                     for c in sorted({r.controller for r in runs})}
        y = np.concatenate([r.y for r in runs])
        self.scale = np.maximum(np.std(y, axis=0), [1e-5, 1e-5, 1e-5, 1e-4, 1e-4])
        nominal = np.array(start.battery_start)
        self.bat, self.v0 = [], []
        for r in runs:
            t = np.arange(r.n) * r.dt
            b = np.array(r.batteries, dtype=float)
            v0 = []
            for j in range(2):
                line = battery_line(t, b[:, j])
                if line is None:
                    b[:, j] = nominal[j]
                    v0.append(nominal[j])
                else:
                    bad = ~(np.isfinite(b[:, j]) & (b[:, j] > 0))
                    b[bad, j] = line[0] + line[1] * t[bad]
                    v0.append(line[0])
            self.bat.append(b)
            self.v0.append(np.array(v0))
        self.ref_v0 = self.v0[0]
        """The first run's batteries at its start: a free V_quad / V_bat scales every run's
        readings by ``value / ref_v0`` and starts from the reading."""
        for i, f in enumerate(self.free):
            if f.name in ("V_quad", "V_bat"):
                self.z0[i] = f.z(self.ref_v0[0 if f.name == "V_quad" else 1])
        self.psi0 = [float(np.median(r.y[:10, Output.PSI])) for r in runs]

    def simulate(self, Z: np.ndarray, delay: int) -> list[np.ndarray]:
        """Per run, (N, n, 5) replayed outputs of the N candidates."""
        out = []
        N = Z.shape[0]
        cams = [CameraConfig(delay=int(delay))] * N
        v0 = self.ref_v0
        for r, bat, psi0 in zip(self.runs, self.bat, self.psi0, strict=False):
            plist, B, S0 = [], np.empty((N, r.n, 2)), np.empty((N, 18))
            for i, z in enumerate(Z):
                vals = self.params_of(z)
                gain = np.array([vals.get("V_quad", v0[0]) / v0[0],
                                 vals.get("V_bat", v0[1]) / v0[1]])
                B[i] = bat * gain[None, :]
                vals["V_quad"], vals["V_bat"] = float(B[i, 0, 0]), float(B[i, 0, 1])
                p = self.start.params.replace(**vals)
                plist.append(p)
                S0[i] = dyn.equilibrium_state(p, psi=psi0)
            b = rollout_batch(plist, self.ctrl[r.controller], r.refs, states0=S0, camera=cams,
                              batteries=B)
            self.simulations += N
            y = b.y
            for i, k in enumerate(b.periods):  # a fallen plant holds its last measurement
                if k < r.n:
                    y[i, k:] = y[i, max(k - 1, 0)]
            out.append(y)
        return out

    def residuals(self, Z: np.ndarray, delay: int) -> np.ndarray:
        sims = self.simulate(Z, delay)
        parts = [((r.y[None] - y) / self.scale).reshape(Z.shape[0], -1)
                 for r, y in zip(self.runs, sims, strict=False)]
        return np.concatenate(parts, axis=1)

    def fit_table(self, z, delay) -> dict:
        sims = self.simulate(z[None, :], delay)
        f = fit_percent(np.concatenate([r.y for r in self.runs]),
                        np.concatenate([y[0] for y in sims]))
        return {n: (float(v) if np.isfinite(v) else None)
                for n, v in zip(OUTPUT_NAMES, f, strict=False)}


def fit_runs(runs: list[Run], design: Params, start: Profile, free=DEFAULT_FREE,
             delays=DELAYS, step: float = 1e-3, max_nfev: int = 40) -> Calibration:
    """Fit the free parameters to recorded runs (module docstring).

    Parameters
    ----------
    runs : list of Run
    design : Params
        The model the robot's controller was designed on (Table 4.5).
    start : Profile
        The start values (and everything not freed).
    free : iterable
        Names or ``(name, lo, hi)`` (:func:`resolve_free`); ``"delay"`` searches the delay.
    delays : tuple of int
        The delays searched when the delay is free.
    step : float
        Forward-difference step in the scaled coordinates.
    max_nfev : int
        Evaluations of the least-squares solver per delay.

    Returns
    -------
    Calibration

    Notes
    -----
    The free ``V_bat`` (and ``V_quad``) of a log fit is the effective voltage of that battery at
    the log's start: the replay drives the plant with the logged readings scaled by
    ``V_bat / V_0``, ``V_0`` being the readings' straight-line fit at the start, so that a battery
    reported wrong (an ADC's gain, an H-bridge's drop) is found while the sag the log shows is
    kept.
    """
    t0 = time.perf_counter()
    cont, search = resolve_free(free, start.params)
    prob = _RunProblem(runs, design, start, cont)
    notes: list[str] = []
    d0 = int(start.camera.delay)
    candidates = tuple(delays) if search else (d0,)
    dead = prob.drop_unidentified(d0 if d0 in candidates else candidates[0], step, notes)
    before = prob.fit_table(prob.z0, d0)
    best = None
    costs = {}
    for d in candidates:
        z, r, J = prob.solve(prob.z0.copy(), d, step, max_nfev)
        costs[d] = 0.5 * float(r @ r)
        if best is None or costs[d] < best[0]:
            best = (costs[d], d, z, r, J)
    _, delay, z, r, J = best
    se, ci, _, correlated, at_bound = prob.uncertainty(z, r, J, notes)
    values = prob.params_of(z)
    all_values = dict(values)
    for n in dead:
        all_values[n] = float(getattr(start.params, n))
    after = prob.fit_table(z, delay)
    if at_bound:
        notes.append(f"at a bound of its range (the interval is not meaningful): "
                     f"{', '.join(at_bound)}")
    profile = _profile_with(start, values, delay)
    profile = _log_profile(profile, runs, prob, values)
    return Calibration(names=[f.name for f in prob.free], values=all_values, stderr=se,
                       ci95=ci, delay=delay, fit_before=before, fit_after=after,
                       correlated=correlated, simulations=prob.simulations,
                       seconds=time.perf_counter() - t0, profile=profile, cost_by_delay=costs,
                       at_bound=at_bound, unidentified=dead, notes=notes, residuals=r.size)


def _log_profile(profile: Profile, runs: list[Run], prob: _RunProblem, values: dict) -> Profile:
    """The fitted profile with the camera noise and the batteries the logs show."""
    ang, pos = noise_estimate(runs)
    std = list(profile.camera.noise_std)
    if ang is not None:
        std[0:3] = [ang] * 3
    if pos is not None:
        std[3:5] = [pos] * 2
    camera = dataclasses.replace(profile.camera, noise_std=tuple(std))
    r, t = runs[0], np.arange(runs[0].n) * runs[0].dt
    sag, noise, start_v = list(profile.battery_sag), [], {}
    for j, key in enumerate(("V_quad", "V_bat")):
        line = battery_line(t, np.asarray(r.batteries[:, j], dtype=float))
        if line is None:
            continue
        gain = values.get(key, prob.ref_v0[j]) / prob.ref_v0[j]
        start_v[key] = line[0] * gain
        sag[j] = max(0.0, -line[1] * gain)
        noise.append(line[2])
    params = profile.params.replace(**start_v) if start_v else profile.params
    return profile.replace(params=params, camera=camera, battery_sag=tuple(sag),
                           battery_noise_std=float(np.mean(noise)) if noise else
                           profile.battery_noise_std)


# ---------------------------------------------------------------------------- targets
class _TargetProblem(_Problem):
    """Residuals of step-test figures: (simulated metric - figure) / figure."""

    def __init__(self, targets, design: Params, start: Profile, free: list[Free]):
        super().__init__(start, free)
        self.tests = []
        for c in targets.values:
            ctrl = LinearController.of(registry.build(c, design, role="scenario"))
            for axis in AXES:
                figures = targets.for_controller(c, axis)
                if figures:
                    self.tests.append((c, axis, ctrl, figures))
        self.last_metrics: list = []

    def metrics(self, Z: np.ndarray, delay: int) -> list[list[dict]]:
        """Per candidate, per test: the simulated metrics."""
        N = Z.shape[0]
        cams = [CameraConfig(delay=int(delay))] * N
        out = [[None] * len(self.tests) for _ in range(N)]
        plist = [self.start.params.replace(**self.params_of(z)) for z in Z]
        for j, (_c, axis, ctrl, _) in enumerate(self.tests):
            script = StepScript(axis)
            refs = script.references()
            bat = np.stack([self.start.replace(params=p).battery_series(script.periods)
                            for p in plist])
            b = rollout_batch(plist, ctrl, refs, camera=cams, batteries=bat)
            self.simulations += N
            for i in range(N):
                k = int(b.periods[i])
                out[i][j] = (script.metrics(b.t[:k], b.y[i, :k]) if b.status[i] == "ok"
                             else {})
        return out

    def residuals(self, Z: np.ndarray, delay: int) -> np.ndarray:
        rows = []
        for per_test in self.metrics(Z, delay):
            r = []
            for (_c, _axis, _, figures), m in zip(self.tests, per_test, strict=False):
                for key, target in figures.items():
                    v = m.get(key)
                    r.append(MISSING_METRIC if v is None else (v - target) / target)
            rows.append(r)
        return np.array(rows, dtype=float)

    def table(self, z, delay) -> tuple[dict, dict]:
        """(agreement per figure, metrics per controller/axis) at ``z``."""
        per_test = self.metrics(z[None, :], delay)[0]
        agree, table = {}, {}
        for (c, axis, _, figures), m in zip(self.tests, per_test, strict=False):
            for key, target in figures.items():
                v = m.get(key)
                agree[f"{c} {axis} {key}"] = (None if v is None
                                              else 100.0 * (1.0 - abs(v - target) / target))
                table.setdefault(c, {}).setdefault(axis, {})[key] = {"target": target,
                                                                     "sim": v}
        return agree, table


def fit_targets(targets, design: Params, start: Profile, free=TARGET_FREE, delays=DELAYS,
                step: float = 0.02, max_nfev: int = 60, starts: int = 2) -> Calibration:
    """Fit the free parameters to step-test figures (module docstring).

    Parameters
    ----------
    targets : controllers.targets.Targets
        The figures per controller and axis.
    design : Params
        The model the controllers are designed on (Table 4.5).
    start : Profile
        The start values (and everything not freed; its batteries' sag over the test).
    free, delays
        As :func:`fit_runs`.
    step : float
        Forward-difference step in the scaled coordinates: large, because the rise and stop
        times move in whole samples of 10 ms.
    max_nfev : int
        Evaluations of the least-squares solver per start and delay.
    starts : int
        1: from the start profile; 2: also from the middle of every range.

    Returns
    -------
    Calibration
        ``fit_before`` / ``fit_after`` hold each figure's agreement, ``metrics`` the table.
    """
    t0 = time.perf_counter()
    cont, search = resolve_free(free, start.params)
    prob = _TargetProblem(targets, design, start, cont)
    notes: list[str] = []
    d0 = int(start.camera.delay)
    candidates = tuple(delays) if search else (d0,)
    dead = prob.drop_unidentified(d0 if d0 in candidates else candidates[0], step, notes)
    before, table_before = prob.table(prob.z0, d0)
    best = None
    costs = {}
    origins = [prob.z0.copy()] + ([np.full_like(prob.z0, 0.5)] if starts > 1 else [])
    for d in candidates:
        for z_start in origins:
            z, r, J = prob.solve(z_start, d, step, max_nfev)
            c = 0.5 * float(r @ r)
            costs[d] = min(costs.get(d, math.inf), c)
            if best is None or c < best[0]:
                best = (c, d, z, r, J)
    _, delay, z, r, J = best
    se, ci, _, correlated, at_bound = prob.uncertainty(z, r, J, notes)
    values = prob.params_of(z)
    all_values = dict(values)
    for n in dead:
        all_values[n] = float(getattr(start.params, n))
    after, table_after = prob.table(z, delay)
    metrics = {}
    for c, axes in table_after.items():
        for axis, keys in axes.items():
            for key, cell in keys.items():
                metrics.setdefault(c, {}).setdefault(axis, {})[key] = {
                    "target": cell["target"], "before": table_before[c][axis][key]["sim"],
                    "after": cell["sim"]}
    if at_bound:
        notes.append(f"at a bound of its range: {', '.join(at_bound)}")
    return Calibration(names=[f.name for f in prob.free], values=all_values, stderr=se,
                       ci95=ci, delay=delay, fit_before=before, fit_after=after,
                       correlated=correlated, simulations=prob.simulations,
                       seconds=time.perf_counter() - t0,
                       profile=_profile_with(start, values, delay), cost_by_delay=costs,
                       at_bound=at_bound, unidentified=dead, metrics=metrics, notes=notes,
                       residuals=r.size)


__all__ = ["BOUNDS", "CORRELATED", "Calibration", "DEFAULT_FREE", "DELAYS", "Free", "Run",
           "TARGET_FREE", "battery_line", "fit_runs", "fit_targets", "noise_estimate",
           "numeric_params", "resolve_free", "simulate_run"]
