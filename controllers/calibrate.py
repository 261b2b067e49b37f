r"""Calibration: fit the uncertain parameters of a plant so that the closed loop reproduces a
robot, from its logs or from step-test figures.

The closed loop is always the robot's: its controller designed on the nominal model (Table 4.5,
as the robot's code was), mixing and feedforward included, flying a plant with the candidate
parameters (:func:`controllers.closed_loop.rollout_batch`, compiled). Two kinds of data: logs
(:func:`fit_runs`: each run replayed with its references and battery voltages, residuals the
measured minus the simulated outputs, and the robot's commands where logged, each scaled by
its spread, so the cost follows :func:`controllers.metrics.fit_percent`) and step-test figures
(:func:`fit_targets`: the thesis's metrics of the simulated plant against the figures,
relative; :func:`cross_predict` judges such a fit where it was not fitted). Parameters are fitted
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
from rada_model.names import INPUT_NAMES, OUTPUT_NAMES, Output, State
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
UNIDENTIFIED = 0.5
"""A parameter whose 95 % interval would span more than this share of its range is reported
as not identified by the logs (its interval: the whole range)."""
BOOTSTRAP = 20
"""Replicate logs of a log fit's parametric bootstrap."""
BOOTSTRAP_STEPS = 4
"""Levenberg-Marquardt steps of each replicate's refit (from the fit's optimum)."""
RATE_PREFIX = "start rate "
"""The names of a run's fitted start rates (``RunProblem.rates``): ``start rate 0.psidot``."""
RATE_BOUND = 0.05
"""The largest start rate fitted [rad/s] (a standing robot's creep is a few mrad/s)."""
SETTLE_S = 10.0
"""How long a logged robot has stood before its log starts [s] (a scripted run starts once the
robot has settled): the replay's candidate robots stand as long first."""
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
    "wheel_slew": (5e3, 5e5),
    "wheel_traction": (1.0, 12.0),
    "wheel_lag": (0.005, 0.3),
    "propeller_lag": (0.005, 0.2),
    "mast_flex_hz": (1.5, 10.0),
}
"""Physically defensible ranges of the usual free parameters: the
batteries within a LiPo's range (2S for the wheels, 4S for the propellers: 3.0 to 4.2 V a
cell); the dead zone within a factor 2 of Table 4.5's 5632; the rolling resistance within a
factor 2 of the thesis's two identifications (0.1014 in Table 4.5, 0.156-0.177 in Table 4.6);
the centre of mass within 5 mm of the axis; the propeller time constant within a factor 2 of
0.06 s; the wheel motor constant within 20 % of both tables. The mechanisms
(``docs/profiles.md``): a wheel command ramp of 5e3-5e5 PWM/s (a full command in 13 s to
0.13 s); a wheel's traction of 1-12 N (its share of the robot's weight, 10.6 N, times a floor's
friction coefficient of about 0.1 to 1.1); lags of 5 ms to 0.3 s (wheels) and 0.2 s (ESCs);
a mast bending at 1.5-10 Hz. Any other parameter is bounded within a factor 2 of its start
value (a zero start needs explicit bounds)."""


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
    U : (n, 5) ndarray, optional
        The controller's commands (``INPUT_NAMES``); ``None`` or NaN where not logged.
    settled : bool
        The log starts with the robot standing settled (as a scripted run starts: its
        integrators already hold what the mast needs); ``False``: from a cold start.
    preview : int
        ``lqg-preview``'s preview N [periods] (``rada calibrate --preview``); the other
        controllers ignore it.
    """

    refs: np.ndarray
    batteries: np.ndarray
    y: np.ndarray
    controller: str = "lqg"
    positions: np.ndarray | None = None
    source: str = ""
    dt: float = 0.01
    U: np.ndarray | None = None
    settled: bool = True
    preview: int = 0

    @property
    def n(self) -> int:
        return int(self.y.shape[0])

    @property
    def has_commands(self) -> bool:
        """Every command of every row logged."""
        return self.U is not None and bool(np.all(np.isfinite(self.U)))


def _ctrl_key(run: Run) -> tuple[str, int]:
    """The controller a run's replay flies: its name, and its preview where it has one."""
    return run.controller, (run.preview if run.controller == "lqg-preview" else 0)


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


def settle(plist: list[Params], ctrl: LinearController, refs0: np.ndarray, batteries,
           states0: np.ndarray, camera, seed=0, streams=None,
           settle_s: float = SETTLE_S, dt: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """The plants and controllers after standing ``settle_s`` at the references ``refs0`` (the
    log's first row) and ``batteries`` ((N, 2): the log's first readings): (plant states,
    controller states) where a log of a settled robot starts. A fallen plant keeps its state
    (its replay falls at once)."""
    n = max(1, round(settle_s / dt))
    refs = np.repeat(np.asarray(refs0, dtype=float)[None, :], n, axis=0)
    b = rollout_batch(plist, ctrl, refs, states0=states0, camera=camera, seed=seed,
                      batteries=np.asarray(batteries, dtype=float)[:, None, :],
                      streams=streams)
    return b.final_states, b.final_xc


def controller_state(ctrl: LinearController, refs: np.ndarray, y: np.ndarray, U: np.ndarray,
                     periods: int = 100) -> np.ndarray:
    """The robot's controller state at a log's start, from its logged commands: the
    controller is a known linear system (eq. 6.21) driven by the logged references and
    measurements, so ``U_k - D v_k - ff_k - C sum_j A^(k-1-j) B v_j = C A^k x_0`` over the
    first ``periods`` rows determines ``x_0`` (least squares; a part that never shows in the
    commands does not matter to the loop either). Whatever the robot did before the log (stood
    a while, its integrators holding what the mast needs, or just switched on), the replay's
    controller starts where the robot's was."""
    A, B, C, D = ctrl.arrays()
    k_max = min(int(periods), refs.shape[0])
    uff = ctrl.feedforward_of(np.ascontiguousarray(refs[:k_max], dtype=float))
    rows, rhs = [], []
    forced, Ak = np.zeros(A.shape[0]), np.eye(A.shape[0])
    for k in range(k_max):
        v = np.concatenate([refs[k], y[k]])
        rows.append(C @ Ak)
        rhs.append(U[k] - uff[k] - D @ v - C @ forced)
        forced, Ak = A @ forced + B @ v, A @ Ak
    x0, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    return x0


def initial_state(p: Params, ctrl: LinearController, run: Run) -> np.ndarray:
    """The plant's state at a log's start as far as the log shows it: at rest, the angles the
    first tenth of a second measures (medians), the propellers at the steady speeds of the
    first commands (eq. 3.29)."""
    s = dyn.equilibrium_state(p)
    n = min(10, run.n)
    for st, out in ((State.PHI, Output.PHI), (State.THETA, Output.THETA),
                    (State.PSI, Output.PSI)):
        s[st] = float(np.median(run.y[:n, out]))
    if run.has_commands:
        motors = ctrl.mixer(run.U[0], run.y[0], run.refs[0])
        pk = dyn.pack(p)
        for i in range(4):
            s[State.OMEGA1 + i] = dyn.omega_steady(float(motors[i]), p.V_quad, pk)
    return s


def simulate_run(profile: Profile, design: Params, controller: str, refs: np.ndarray,
                 seed: int = 0, dt: float = 0.01, settled: bool = True,
                 preview: int = 0) -> tuple[Run, np.ndarray]:
    """A run of the robot ``profile`` describes, as the emulator would log it: the controller
    designed on ``design`` flying the profile's plant with its camera noise and delay, the true
    (sagging) batteries driving it and reported with the profile's noise; ``settled``: the
    robot has stood :data:`SETTLE_S` before the log starts (as a scripted run starts).

    Returns
    -------
    run : Run
        With the measured positions (integrated back from the camera's differenced
        velocities, from the first sample at 0) and the commands.
    U : (n, 5) ndarray
        The controller's commands.
    """
    refs = np.ascontiguousarray(refs, dtype=float)
    n = refs.shape[0]
    true = profile.battery_series(n, dt)
    ctrl = LinearController.of(registry.build(controller, design, role="shadow",
                                              preview=preview))
    p = profile.params
    s0 = dyn.equilibrium_state(p)[None, :]
    xc0 = None
    if settled:  # the standing before the log: its own noise stream
        s0, xc0 = settle([p], ctrl, refs[0], true[:1], s0, [profile.camera], seed=seed,
                         streams=[1], dt=dt)
    b = rollout_batch([p], ctrl, refs, states0=s0, camera=[profile.camera], seed=seed,
                      batteries=true[None], streams=[0], xc0=xc0)
    rng = np.random.default_rng([int(seed), 0xBA77])
    reported = np.maximum(true + rng.standard_normal(true.shape) * profile.battery_noise_std,
                          0.0)
    k = int(b.periods[0])
    y, U = b.y[0, :k], b.u[0, :k]
    pos = np.zeros((k, 2))
    pos[1:] = np.cumsum(y[1:, [Output.XDOT, Output.YDOT]], axis=0) * dt
    run = Run(refs=refs[:k], batteries=reported[:k], y=y, controller=controller,
              positions=pos, source=f"simulated {profile.name}", dt=dt, U=U, settled=settled,
              preview=preview if controller == "lqg-preview" else 0)
    return run, U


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
        Parameters the data do not identify (no effect on them, or a bootstrap interval wider
        than :data:`UNIDENTIFIED` of the range), left at their start values.
    metrics : dict or None
        Targets fit: ``{controller: {axis: {metric: {target, before, after}}}}``.
    notes : list of str
    residuals : int
        The number of residuals.
    bias : dict
        ``{name: bias}``: the mean of the bootstrap's refits less the fit (log fits); the
        interval is centred on ``value - bias``.
    replicates : int
        The bootstrap's replicate logs (0: asymptotic intervals).
    interval : str
        How the intervals were found: ``"parametric bootstrap"`` or ``"asymptotic"``.

    Notes
    -----
    Uncertainty. A log fit's intervals come from a parametric bootstrap over noise seeds
    (:func:`bootstrap`, :data:`BOOTSTRAP` replicate logs of the fitted robot, each refitted from
    the fit): the standard error is the replicates' spread, or the Newey-West sandwich of the
    log's own residuals if larger (``(J^T J)^{-1} S (J^T J)^{-1} m / (m - n)``, ``S`` the
    long-run covariance of the score, Bartlett weights, :meth:`_Problem.long_run`: the
    residuals are correlated from one period to the next); the 95 % interval holds the fit and
    the fit less the replicates' mean offset, each ``+- t se``. A targets fit's are asymptotic,
    ``s^2 (J^T J)^{-1}`` with ``s^2 = |r|^2 / (m - n)``. A pair whose correlation exceeds
    :data:`CORRELATED` in magnitude is flagged as not separately identifiable. A parameter
    without effect on the data (a zero column, e.g. the yaw friction without yaw motion), or
    whose interval would span more than :data:`UNIDENTIFIED` of its range, is not identified:
    left at its start value, its interval the whole range, and said so.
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
    bias: dict = field(default_factory=dict)
    replicates: int = 0
    interval: str = "asymptotic"

    def to_json(self) -> dict:
        """The ``--json`` object: ``params``, ``delay``, ``fit_before``, ``fit_after``,
        ``correlated``, ``simulations``, ``seconds`` (and ``metrics`` for a targets fit)."""
        def num(v):
            return None if v is None or not math.isfinite(v) else float(v)
        params = {}
        for n in self.names + self.unidentified:
            ci = self.ci95.get(n)
            params[n] = {"value": float(self.values[n]), "stderr": num(self.stderr.get(n)),
                         "ci95": None if ci is None else [num(ci[0]), num(ci[1])],
                         "identified": n not in self.unidentified,
                         "bias": num(self.bias.get(n))}
        out = {"params": params, "delay": int(self.delay),
               "fit_before": {k: num(v) for k, v in self.fit_before.items()},
               "fit_after": {k: num(v) for k, v in self.fit_after.items()},
               "correlated": [[a, b, float(r)] for a, b, r in self.correlated],
               "simulations": int(self.simulations), "seconds": float(self.seconds),
               "unidentified": list(self.unidentified),
               "interval": {"method": self.interval, "replicates": int(self.replicates)}}
        if self.metrics is not None:
            out["metrics"] = self.metrics
        return out


# ---------------------------------------------------------------------------- the engine
class _Problem:
    """What both fits share: the free set, the plants of a batch, the counters."""

    series: list = []
    """(periods, outputs) of each run whose residuals are a time series (row-major), for the
    covariance of :meth:`long_run`; empty: independent residuals."""

    def __init__(self, start: Profile, free: list[Free]):
        self.start = start
        self.free = free
        self.simulations = 0
        self.z0 = np.array([f.z(getattr(start.params, f.name)) for f in free])

    def params_of(self, z) -> dict:
        return {f.name: f.value(zi) for f, zi in zip(self.free, z, strict=False)}

    def camera(self, delay: int, noise=None) -> CameraConfig:
        """The replays' camera: the start profile's velocity span, ``delay``, ``noise`` (five
        standard deviations; default none)."""
        return dataclasses.replace(self.start.camera, delay=int(delay),
                                   noise_std=(0.0,) * 5 if noise is None else tuple(noise))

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
        values = {f.name: f.value(zi) for f, zi in zip(self.free, z, strict=False)}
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
        the outputs of period ``t``, Bartlett weights up to the bandwidth of :meth:`bandwidth`."""
        g_runs, off = [], 0
        for periods, outputs in self.series:
            size = periods * outputs
            Jr = Jp[off:off + size].reshape(periods, outputs, -1)
            g_runs.append(np.einsum("tjk,tj->tk", Jr, r[off:off + size].reshape(periods,
                                                                                 outputs)))
            off += size
        lag = self.bandwidth(r)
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


class RunProblem(_Problem):
    """Residuals of logs: measured minus replayed outputs, and commands where logged, each
    column scaled by its measured spread. What :func:`fit_runs` solves; its ``solve``,
    ``residuals`` and ``replicate_logs`` are also what ``bench/calibrate_spread.py`` uses to
    compare a fit's spread with its bootstrap's."""

    def __init__(self, runs: list[Run], design: Params, start: Profile, free: list[Free]):
        super().__init__(start, free)
        self.runs = runs
        self.commands = [r.has_commands for r in runs]
        self.series = [(r.n, 10 if c else 5) for r, c in zip(runs, self.commands, strict=False)]
        self.ctrl = {c: LinearController.of(registry.build(c[0], design, role="shadow",
                                                           preview=c[1]))
                     for c in sorted({_ctrl_key(r) for r in runs})}
        y = np.concatenate([r.y for r in runs])
        self.scale = np.maximum(np.std(y, axis=0), [1e-5, 1e-5, 1e-5, 1e-4, 1e-4])
        u = [r.U for r, c in zip(runs, self.commands, strict=False) if c]
        self.u_scale = (np.maximum(np.std(np.concatenate(u), axis=0), 1e-3) if u
                        else np.ones(5))
        nominal = np.array(start.battery_start)
        self.bat, self.v0 = [], []
        for r in runs:
            b, v0 = _readings(r, nominal)
            self.bat.append(b)
            self.v0.append(v0)
        self.ref_v0 = self.v0[0]
        """The first run's batteries at its start: a free V_quad / V_bat scales every run's
        readings by ``value / ref_v0`` and starts from the reading."""
        for i, f in enumerate(self.free):
            if f.name in ("V_quad", "V_bat"):
                self.z0[i] = f.z(self.ref_v0[0 if f.name == "V_quad" else 1])
        self.xc0 = [controller_state(self.ctrl[_ctrl_key(r)], r.refs, r.y, r.U)
                    if c else None for r, c in zip(runs, self.commands, strict=False)]
        """Per run, its controller's state at the start, from the logged commands (``None``:
        not logged; the replay assumes ``Run.settled``)."""
        self.rates = []
        """(index in ``free``, run, state): the mast's and the yaw's rates at the start of each
        run with commands, fitted beside the parameters (a standing robot is never quite
        still: it creeps in yaw inside the wheels' dead zone, and the mast answers noise)."""
        for j, c in enumerate(self.commands):
            if c:
                for st, name in ((State.PHIDOT, "phidot"), (State.THETADOT, "thetadot"),
                                 (State.PSIDOT, "psidot")):
                    self.rates.append((len(self.free), j, st))
                    self.free.append(Free(f"{RATE_PREFIX}{j}.{name}", -RATE_BOUND, RATE_BOUND))
                    self.z0 = np.append(self.z0, 0.5)
        ang, pos = noise_estimate(runs)
        self.noise = tuple([ang or 0.0] * 3 + [pos or 0.0] * 2)
        """The camera's noise the logs show (the bootstrap's replicate logs fly it)."""

    def params_of(self, z) -> dict:
        return {f.name: f.value(zi) for f, zi in zip(self.free, z, strict=False)
                if not f.name.startswith(RATE_PREFIX)}

    def _with_rates(self, S0: np.ndarray, Z: np.ndarray, j: int) -> np.ndarray:
        """The start states ``S0`` of run ``j``'s candidates with their fitted rates."""
        for i, jj, st in self.rates:
            if jj == j:
                S0[:, st] = [self.free[i].value(z[i]) for z in Z]
        return S0

    def plants(self, Z: np.ndarray, j: int) -> tuple[list[Params], np.ndarray]:
        """The N candidates' plants for run ``j`` and the batteries that drive them, (N, n, 2):
        the run's readings scaled by ``V_quad / ref_v0``, ``V_bat / ref_v0`` where free."""
        bat = self.bat[j]
        plist, B = [], np.empty((Z.shape[0], bat.shape[0], 2))
        for i, z in enumerate(Z):
            p, B[i] = self.plant(z, bat, self.ref_v0)
            plist.append(p)
        return plist, B

    def plant(self, z: np.ndarray, bat: np.ndarray, v0) -> tuple[Params, np.ndarray]:
        """Candidate ``z``'s plant and its batteries (n, 2): the readings ``bat`` scaled by
        ``V_quad / v0[0]``, ``V_bat / v0[1]`` where free, the plant starting from them."""
        vals = self.params_of(z)
        gain = np.array([vals.get("V_quad", v0[0]) / v0[0], vals.get("V_bat", v0[1]) / v0[1]])
        B = bat * gain[None, :]
        vals["V_quad"], vals["V_bat"] = float(B[0, 0]), float(B[0, 1])
        return self.start.params.replace(**vals), B

    def _fly(self, plist, ctrl, refs, S0, xc0, B, cams, seed, streams):
        b = rollout_batch(plist, ctrl, refs, states0=S0, camera=cams, batteries=B, xc0=xc0,
                          seed=seed, streams=streams)
        self.simulations += len(plist)
        y, u = b.y, b.u
        for i, k in enumerate(b.periods):  # a fallen plant holds its last measurement
            if k < refs.shape[0]:
                y[i, k:] = y[i, max(k - 1, 0)]
                u[i, k:] = 0.0  # and its motors stop
        return y, u

    def _start(self, plist, ctrl, run: Run, xc0, B, dt) -> tuple[np.ndarray, np.ndarray]:
        """Where the replays of ``run`` start: the robot's state at the log's start as the log
        shows it (its commands logged: the controller's state solved from them, ``xc0``), else
        the candidates settled or from rest."""
        N = len(plist)
        if xc0 is not None:
            return (np.stack([initial_state(p, ctrl, run) for p in plist]),
                    np.repeat(np.asarray(xc0)[None, :], N, axis=0))
        psi0 = float(np.median(run.y[:10, Output.PSI]))
        S0 = np.stack([dyn.equilibrium_state(p, psi=psi0) for p in plist])
        if not run.settled:
            return S0, np.zeros((N, ctrl.A.shape[0]))
        cams = [CameraConfig()] * N
        self.simulations += N
        return settle(plist, ctrl, run.refs[0], B[:, 0], S0, cams, dt=dt)

    def simulate(self, Z: np.ndarray, delay: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per run, the (N, n, 5) noise-free replayed outputs and commands of the N
        candidates."""
        out = []
        cams = [self.camera(delay)] * Z.shape[0]
        for j, r in enumerate(self.runs):
            plist, B = self.plants(Z, j)
            ctrl = self.ctrl[_ctrl_key(r)]
            S0, xc0 = self._start(plist, ctrl, r, self.xc0[j], B, r.dt)
            S0 = self._with_rates(S0, Z, j)
            out.append(self._fly(plist, ctrl, r.refs, S0, xc0, B, cams, 0, None))
        return out

    def _residuals_of(self, sims, runs=None) -> np.ndarray:
        parts = []
        for r, c, (y, u) in zip(runs or self.runs, self.commands, sims, strict=False):
            e = (r.y[None] - y) / self.scale
            if c:
                e = np.concatenate([e, (r.U[None] - u) / self.u_scale], axis=2)
            parts.append(e.reshape(y.shape[0], -1))
        return np.concatenate(parts, axis=1)

    def residuals(self, Z: np.ndarray, delay: int) -> np.ndarray:
        return self._residuals_of(self.simulate(Z, delay))

    def replicate_logs(self, z: np.ndarray, delay: int, replicates: int,
                       seed: int) -> list[list[Run]]:
        """Per replicate, logs of the robot ``z`` made as the logs were: from where the fit's
        replay of each run starts (:meth:`simulate`), the robot flies the run's references with
        the logs' camera noise (its own seed each), driven by the readings' straight line and
        reporting it with the readings' noise (a parametric bootstrap over noise seeds). Without
        noise a replicate is the fit's replay itself."""
        K = replicates
        Zr = np.repeat(z[None, :], K, axis=0)
        cams = [self.camera(delay, self.noise)] * K
        rng = np.random.default_rng([int(seed), 0xB007])
        out: list[list[Run]] = [[] for _ in range(K)]
        for j, (r, c) in enumerate(zip(self.runs, self.commands, strict=False)):
            plist, B = self.plants(Zr, j)
            ctrl = self.ctrl[_ctrl_key(r)]
            t = np.arange(r.n) * r.dt
            true, reported = B.copy(), np.repeat(np.asarray(r.batteries, float)[None], K, 0)
            for jj in range(2):  # the truth a straight line, reported with the readings' noise
                line = battery_line(t, np.asarray(r.batteries[:, jj], dtype=float))
                if line is not None:
                    gain = B[:, :1, jj] / self.bat[j][0, jj]
                    true[:, :, jj] = (line[0] + line[1] * t)[None, :] * gain
                    reported[:, :, jj] = np.maximum(
                        line[0] + line[1] * t + rng.standard_normal((K, r.n)) * line[2], 0.0)
            # each replicate starts where the fit's replay of the log starts (its angles, its
            # fitted rates, the controller's state its commands give): a settle of its own
            # would stand it longer than the logged robot stood, and its yaw, creeping in the
            # wheels' dead zone, and the integrators would start elsewhere than the log's
            S0, xc0 = self._start(plist, ctrl, r, self.xc0[j], true, r.dt)
            S0 = self._with_rates(S0, Zr, j)
            streams = [2 * (j * K + i) for i in range(K)]
            y, u = self._fly(plist, ctrl, r.refs, S0, xc0, true, cams, seed, streams)
            for i in range(K):
                out[i].append(dataclasses.replace(r, y=y[i], U=u[i] if c else None,
                                                  batteries=reported[i]))
        return out

    def residuals_of_logs(self, Z: np.ndarray, delay: int, logs: list[list[Run]]
                          ) -> np.ndarray:
        """(N, m): candidate ``i``'s residuals against its own logs ``logs[i]`` (each replayed
        from what it shows, as :meth:`residuals` replays the fit's logs), one batch per run."""
        N = Z.shape[0]
        cams = [self.camera(delay)] * N
        nominal = np.array(self.start.battery_start)
        parts = []
        for j, r in enumerate(self.runs):
            ctrl = self.ctrl[_ctrl_key(r)]
            plist, B, S0, X0 = [], np.empty((N, r.n, 2)), [], []
            for i, z in enumerate(Z):
                log = logs[i][j]
                p, B[i] = self.plant(z, *_readings(log, nominal))
                plist.append(p)
                xc = (controller_state(ctrl, log.refs, log.y, log.U) if log.has_commands
                      else None)
                s0, x0 = self._start([p], ctrl, log, xc, B[i:i + 1], r.dt)
                S0.append(s0[0])
                X0.append(x0[0])
            S0 = self._with_rates(np.array(S0), Z, j)
            y, u = self._fly(plist, ctrl, r.refs, S0, np.array(X0), B, cams, 0, None)
            e = np.stack([(logs[i][j].y - y[i]) / self.scale for i in range(N)])
            if self.commands[j]:
                e = np.concatenate([e, np.stack([(logs[i][j].U - u[i]) / self.u_scale
                                                 for i in range(N)])], axis=2)
            parts.append(e.reshape(N, -1))
        return np.concatenate(parts, axis=1)

    def fit_table(self, z, delay) -> dict:
        sims = self.simulate(z[None, :], delay)
        f = fit_percent(np.concatenate([r.y for r in self.runs]),
                        np.concatenate([y[0] for y, _ in sims]))
        out = {n: (float(v) if np.isfinite(v) else None)
               for n, v in zip(OUTPUT_NAMES, f, strict=False)}
        with_u = [(r, u) for r, c, (_, u) in zip(self.runs, self.commands, sims, strict=False) if c]
        if with_u:
            fu = fit_percent(np.concatenate([r.U for r, _ in with_u]),
                             np.concatenate([u[0] for _, u in with_u]))
            out.update({n: (float(v) if np.isfinite(v) else None)
                        for n, v in zip(INPUT_NAMES, fu, strict=False)})
        return out


def _readings(run: Run, nominal) -> tuple[np.ndarray, np.ndarray]:
    """A run's battery readings with the gaps filled by their straight line (or the nominal
    voltages where none is logged), and the line's values at the start."""
    t = np.arange(run.n) * run.dt
    b = np.array(run.batteries, dtype=float)
    v0 = []
    for j in range(2):
        line = battery_line(t, b[:, j])
        if line is None:
            b[:, j] = nominal[j]
            v0.append(float(nominal[j]))
        else:
            bad = ~(np.isfinite(b[:, j]) & (b[:, j] > 0))
            b[bad, j] = line[0] + line[1] * t[bad]
            v0.append(line[0])
    return b, np.array(v0)


def bootstrap(prob: RunProblem, z: np.ndarray, delay: int, replicates: int, seed: int,
              step: float, iterations: int = BOOTSTRAP_STEPS) -> np.ndarray:
    """The parametric bootstrap of a log fit over noise seeds: ``replicates`` logs of the
    fitted robot ``z`` (:meth:`RunProblem.replicate_logs`), each refitted from ``z`` by
    ``iterations`` Levenberg-Marquardt steps within the bounds, every replicate's residuals
    and forward-difference Jacobian (``step``) simulated as one batch. Returns the refits
    (replicates, parameters) in physical units."""
    logs = prob.replicate_logs(z, delay, replicates, seed)
    K, n = replicates, z.size
    Z = np.repeat(z[None, :], K, axis=0)
    lam = np.full(K, 1e-3)
    cost = np.full(K, np.inf)
    best = Z.copy()
    jac: list = [None] * K  # each replicate's Jacobian and residuals at its best point
    for it in range(iterations + 1):
        E = np.eye(n) * step
        hs = np.where(Z[:, None, :] + E[None] <= 1.0, step, -step)  # (K, n, n) per coordinate
        cand = np.concatenate([Z[:, None, :], Z[:, None, :] + hs * np.eye(n)[None]], axis=1)
        stacked = cand.reshape(K * (n + 1), n)
        rep = [lg for lg in logs for _ in range(n + 1)]
        F = prob.residuals_of_logs(stacked, delay, rep).reshape(K, n + 1, -1)
        r0 = F[:, 0]
        c0 = 0.5 * np.einsum("km,km->k", r0, r0)
        better = c0 < cost
        best[better], cost[better] = Z[better], c0[better]
        lam = np.where(better, lam / 3.0, lam * 4.0)
        if it == iterations:
            break
        for k in range(K):  # the step from the best point so far
            if better[k]:
                h = hs[k, np.arange(n), np.arange(n)]
                Jk = ((F[k, 1:] - r0[k][None, :]) / h[:, None]).T
                jac[k] = (Jk, r0[k])
            Jk, rk = jac[k]
            JTJ = Jk.T @ Jk
            A = JTJ + lam[k] * np.diag(np.diag(JTJ) + 1e-12)
            Z[k] = np.clip(best[k] - np.linalg.solve(A, Jk.T @ rk), 0.0, 1.0)
    span = np.array([f.hi - f.lo for f in prob.free])
    lo = np.array([f.lo for f in prob.free])
    return lo[None, :] + best * span[None, :]


def fit_runs(runs: list[Run], design: Params, start: Profile, free=DEFAULT_FREE,
             delays=DELAYS, step: float = 0.01, max_nfev: int = 40, search_nfev: int = 12,
             replicates: int = BOOTSTRAP, seed: int = 0) -> Calibration:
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
        Forward-difference step in the scaled coordinates: wide enough that the small jumps
        a dead zone puts into the residuals do not stall the solver in a flat valley.
    max_nfev, search_nfev : int
        Evaluations of the least-squares solver: ``max_nfev`` at the start profile's delay,
        ``search_nfev`` at each other delay searched (from the first's optimum), then
        ``max_nfev`` at the best one.
    replicates, seed : int
        The parametric bootstrap of the intervals: its replicate logs and their noise seed.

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
    prob = RunProblem(runs, design, start, cont)
    notes: list[str] = []
    if not all(prob.commands):
        missing = [r.source or "a log" for r, c in zip(runs, prob.commands, strict=False) if not c]
        notes.append(f"no commands logged in {', '.join(missing)}: fitted on the outputs only "
                     "(a centre-of-mass offset shows in the commands that hold the mast up)")
    d0 = int(start.camera.delay)
    candidates = tuple(delays) if search else (d0,)
    dead = prob.drop_unidentified(d0 if d0 in candidates else candidates[0], step, notes)
    before = prob.fit_table(prob.z0, d0)
    costs, fits = {}, {}
    first = d0 if d0 in candidates else candidates[0]
    z1, r1, J1 = prob.solve(prob.z0.copy(), first, step, max_nfev)
    fits[first], costs[first] = (z1, r1, J1), 0.5 * float(r1 @ r1)
    for d in candidates:  # the other delays from the first one's optimum, briefly
        if d != first:
            z, r, J = prob.solve(z1.copy(), d, step, search_nfev)
            fits[d], costs[d] = (z, r, J), 0.5 * float(r @ r)
    delay = min(costs, key=costs.get)
    z, r, J = fits[delay]
    if delay != first:  # the best one to the end
        z, r, J = prob.solve(z, delay, step, max_nfev)
        costs[delay] = 0.5 * float(r @ r)
    values = prob.params_of(z)
    profile = _log_profile(_profile_with(start, values, delay), runs, prob, values)
    se, ci, bias, correlated, at_bound, weak = _intervals(prob, z, r, J, delay, profile,
                                                          replicates, seed, notes, step)
    all_values = dict(values)
    for n in dead:
        all_values[n] = float(getattr(start.params, n))
    for n in weak:  # not identified: the start's value, the interval its whole range
        all_values[n] = float(getattr(start.params, n))
    after = prob.fit_table(z, delay)
    if at_bound:
        notes.append(f"at a bound of its range: {', '.join(at_bound)}")
    if weak:
        profile = profile.replace(params=profile.params.replace(
            **{n: all_values[n] for n in weak}))
    rates = [f"{f.name[len(RATE_PREFIX):]} {f.value(z[i]):+.4f} rad/s"
             for i, f in enumerate(prob.free) if f.name.startswith(RATE_PREFIX)]
    if rates:
        notes.append("the robot's rates at the start of its logs (run.rate), fitted beside "
                     "the parameters: " + ", ".join(rates))
    return Calibration(names=[f.name for f in prob.free if f.name in values],
                       values=all_values, stderr=se,
                       ci95=ci, delay=delay, fit_before=before, fit_after=after,
                       correlated=correlated, simulations=prob.simulations,
                       seconds=time.perf_counter() - t0, profile=profile, cost_by_delay=costs,
                       at_bound=[n for n in at_bound if n in values],
                       unidentified=dead + weak, notes=notes, residuals=r.size, bias=bias,
                       replicates=replicates, interval="parametric bootstrap")


def _intervals(prob: RunProblem, z, r, J, delay: int, profile: Profile, replicates: int,
               seed: int, notes: list, step: float):
    """Standard errors, 95 % intervals, biases, correlated pairs, parameters at a bound and
    parameters the logs do not identify (module docstring, "Uncertainty")."""
    from scipy.stats import t as student
    values = prob.params_of(z)
    phys = [i for i, f in enumerate(prob.free) if f.name in values]
    names = [prob.free[i].name for i in phys]
    se, ci, bias = dict.fromkeys(names), dict.fromkeys(names), dict.fromkeys(names)
    se_nw, _, _, _, at_bound = prob.uncertainty(z, r, J, [])
    if not names:
        return se, ci, bias, [], at_bound, []
    refits = bootstrap(prob, z, delay, replicates, seed, step)[:, phys]
    dp = refits - np.array([values[n] for n in names])[None, :]
    mean = dp.mean(axis=0)
    sd = dp.std(axis=0, ddof=1)
    q = float(student.ppf(0.975, replicates - 1))
    weak = []
    for i, n in enumerate(names):
        f = prob.free[phys[i]]
        s = max(float(sd[i]), se_nw[n] or 0.0)
        se[n], bias[n] = s, float(mean[i])
        # the fit and the fit less the bootstrap's bias, each +- t se: the interval holds both
        lo = min(values[n], values[n] - bias[n]) - q * s
        hi = max(values[n], values[n] - bias[n]) + q * s
        if hi - lo > UNIDENTIFIED * (f.hi - f.lo):
            weak.append(n)
            lo, hi = f.lo, f.hi
        ci[n] = (lo, hi)
    cov = np.cov(dp.T) if len(names) > 1 else np.atleast_2d(np.var(dp, ddof=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    correlated = [[names[i], names[j], float(corr[i, j])] for i in range(len(names))
                  for j in range(i + 1, len(names))
                  if np.isfinite(corr[i, j]) and abs(corr[i, j]) > CORRELATED]
    if correlated:
        notes.append("not separately identifiable from these data (|correlation| > "
                     f"{CORRELATED}): " + ", ".join(f"{a} and {b} ({c:+.3f})"
                                                  for a, b, c in correlated))
    if weak:
        notes.append("not identified by these logs (the 95 % interval would span more than "
                     f"{UNIDENTIFIED:.0%} of its range), left at the start value: "
                     f"{', '.join(weak)}")
    return se, ci, bias, correlated, at_bound, weak


def _log_profile(profile: Profile, runs: list[Run], prob: RunProblem, values: dict) -> Profile:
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
        cams = [self.camera(delay)] * N
        out = [[None] * len(self.tests) for _ in range(N)]
        plist = [self.start.params.replace(**self.params_of(z)) for z in Z]
        for j, (_c, axis, ctrl, _) in enumerate(self.tests):
            script = StepScript(axis)
            refs = script.references()
            bat = np.stack([self.start.replace(params=p).battery_series(script.periods)
                            for p in plist])
            b = rollout_batch(plist, ctrl, refs, camera=cams, batteries=bat)
            self.simulations += N
            for i, m in enumerate(script.metrics_batch(b.t, b.y, b.periods)):
                out[i][j] = m if b.status[i] == "ok" else {}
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
    before, table_before = prob.table(prob.z0, d0)
    never = [f"{c} {axis} {key}" for c, axes in table_before.items()
             for axis, keys in axes.items() for key, cell in keys.items() if cell["sim"] is None]
    if never:
        raise ValueError(f"{targets.source}: the start profile never produces "
                         f"{', '.join(never)} (as rada scenario prints it: never), so there "
                         "is nothing to fit it by; leave it out or start from another profile")
    dead = prob.drop_unidentified(d0 if d0 in candidates else candidates[0], step, notes)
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


# ---------------------------------------------------------------------------- cross-prediction
ERROR_MEASURE = "mean relative error |sim - target| / target (a figure never met counts 1)"
"""How :func:`figure_errors` and :func:`cross_predict` score a profile against figures."""


def figure_errors(profile: Profile, targets, design: Params) -> dict:
    """How well ``profile`` (noise-free, its camera delay) produces the figures of
    ``targets``, the controllers designed on ``design``.

    Returns
    -------
    dict
        ``figures``: ``{"controller axis metric": {"target", "sim"}}`` (``sim`` ``None`` where
        never met); ``error``: their mean relative error (:data:`ERROR_MEASURE`).
    """
    prob = _TargetProblem(targets, design, profile, [])
    _, table = prob.table(np.zeros(0), int(profile.camera.delay))
    figures, errs = {}, []
    for c, axes in table.items():
        for axis, keys in axes.items():
            for key, cell in keys.items():
                figures[f"{c} {axis} {key}"] = {"target": cell["target"], "sim": cell["sim"]}
                errs.append(MISSING_METRIC if cell["sim"] is None
                            else abs(cell["sim"] - cell["target"]) / cell["target"])
    return {"figures": figures, "error": float(np.mean(errs)) if errs else None}


def _subset(targets, controllers) -> "object":
    from controllers.targets import Targets
    return Targets({c: targets.values[c] for c in controllers},
                   {c: s for c, s in targets.sections.items() if c in controllers},
                   targets.source)


def cross_predict(targets, design: Params, start: Profile, reference: Profile,
                  free=TARGET_FREE, delays=DELAYS, **fit_kw) -> dict | None:
    """Judge a fit by what it predicts where it was not fitted.

    For each controller of ``targets``: the free parameters fitted on that controller's
    figures alone (:func:`fit_targets` from ``start``), then the error on the other
    controllers' figures, beside the error of ``reference`` (the ideal model) on the same
    figures. ``None`` for targets of fewer than two controllers.

    Returns
    -------
    dict
        ``measure`` (:data:`ERROR_MEASURE`); ``folds``: per controller fitted on,
        ``{"fitted_on", "predicted" (the other controllers), "fit_error" (on its own figures),
        "error" (on the others'), "ideal_error" (the reference's on the others'), "delay",
        "params" ({name: value}), "figures" ({figure: {"target", "predicted", "ideal"}})}``;
        ``error`` and ``ideal_error``, the folds' means; ``better_than_ideal``: ``error <
        ideal_error``.
    """
    controllers = list(targets.values)
    if len(controllers) < 2:
        return None
    folds = []
    for c in controllers:
        others = [o for o in controllers if o != c]
        cal = fit_targets(_subset(targets, [c]), design, start, free, delays, **fit_kw)
        test = _subset(targets, others)
        pred = figure_errors(cal.profile, test, design)
        ideal = figure_errors(reference, test, design)
        own = figure_errors(cal.profile, _subset(targets, [c]), design)
        folds.append({
            "fitted_on": c, "predicted": others, "fit_error": own["error"],
            "error": pred["error"], "ideal_error": ideal["error"], "delay": int(cal.delay),
            "params": {n: float(cal.values[n]) for n in cal.names},
            "figures": {k: {"target": v["target"], "predicted": v["sim"],
                            "ideal": ideal["figures"][k]["sim"]}
                        for k, v in pred["figures"].items()}})
    error = float(np.mean([f["error"] for f in folds]))
    ideal_error = float(np.mean([f["ideal_error"] for f in folds]))
    return {"measure": ERROR_MEASURE, "folds": folds, "error": error,
            "ideal_error": ideal_error, "better_than_ideal": error < ideal_error}


__all__ = ["BOUNDS", "CORRELATED", "Calibration", "DEFAULT_FREE", "DELAYS", "ERROR_MEASURE",
           "Free", "Run", "RunProblem", "cross_predict", "figure_errors",
           "TARGET_FREE", "battery_line", "fit_runs", "fit_targets", "noise_estimate",
           "numeric_params", "resolve_free", "simulate_run"]
