"""Step-test metrics of thesis chapter 5.5.2, from time series of velocity and mast angle.

For a step of the velocity reference to ``v_ref`` at ``t_step`` and back to 0 at ``t_stop``
(:data:`METRIC_KEYS`):

* ``rise_s`` (``stop_s``): from the step (stop) until the velocity stays within 5 % of v_ref (0);
* ``overshoot_mps``: the largest velocity above v_ref before the stop (0 if none);
* ``peak_accel_deg`` (``peak_stop_deg``): the largest |angle| (pitch for x, roll for y) after the
  step, before the stop (after the stop);
* ``reject_accel_s``, ``reject_stop_s``: from the step (the stop) until the angle has decayed to 1 %
  of that disturbance's peak (the disturbance rejection time of 5.5.2).

A metric never met within the record is ``None``. Angles are in degrees here (the user's edge);
inputs are SI. Everything here is a pure function of its arguments. Measured signals are not the
ideal curves the definitions assume (camera noise larger than the 5 % band, a mast that never stands
still to 1 % of its peak), so :func:`step_metrics` applies one method to measured and noiseless
records alike: per-window zero-phase smoothing, a noise floor from the data, band times with
hysteresis, and rejection times from a fitted decay (its Notes). :data:`RAW` switches it off;
``docs/compare.md`` gives the figures; :func:`fit_percent` is MATLAB's ``compare`` fit.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

METRIC_KEYS = ("rise_s", "stop_s", "overshoot_mps", "peak_accel_deg", "peak_stop_deg",
               "reject_accel_s", "reject_stop_s")


@dataclass(frozen=True)
class MetricSettings:
    """The method's parameters (:func:`step_metrics`, Notes). Times in seconds.

    Attributes
    ----------
    velocity_window_s, angle_window_s : float
        Savitzky-Golay window of the velocity and of the angle; 0 for none.
    polyorder : int
        Polynomial order of the Savitzky-Golay filter.
    quiet_s : float
        Length of the end of each window counted as quiet for the noise floor.
    hysteresis : float
        Noise floors of the smoothed velocity a sample must leave the band by to count as out.
    rejection : str
        ``"fit"`` (the fitted decay) or ``"direct"`` (|angle| sample by sample, the thesis's
        definition on the raw record).
    envelope_s : float
        Window of the moving mean square of the angle.
    fit_levels : tuple of float
        Lowest and highest envelope level of the fit, relative to the envelope's maximum.
    resolve : float
        Noise floors the envelope must exceed for a level to be used.
    plateau_s : float
        A jump of the settling time between neighbouring levels longer than this ends the fit.
    n_levels : int
        Levels of the fit (log-spaced).
    """

    velocity_window_s: float = 0.35
    angle_window_s: float = 0.21
    polyorder: int = 3
    quiet_s: float = 1.0
    hysteresis: float = 3.0
    rejection: str = "fit"
    envelope_s: float = 1.0
    fit_levels: tuple[float, float] = (0.05, 0.5)
    resolve: float = 2.0
    plateau_s: float = 0.8
    n_levels: int = 40

    def validate(self) -> "MetricSettings":
        nums = (self.velocity_window_s, self.angle_window_s, self.quiet_s, self.hysteresis,
                self.envelope_s, self.resolve, self.plateau_s)
        if not all(math.isfinite(x) and x >= 0 for x in nums):
            raise ValueError("metric settings: windows, hysteresis, resolve and plateau must be "
                             "finite and non-negative")
        if int(self.polyorder) != self.polyorder or self.polyorder < 0:
            raise ValueError(f"polyorder must be a non-negative integer, got {self.polyorder!r}")
        if self.rejection not in ("fit", "direct"):
            raise ValueError(f"rejection must be 'fit' or 'direct', got {self.rejection!r}")
        lo, hi = self.fit_levels
        if not 0 < lo < hi <= 1:
            raise ValueError(f"fit_levels must satisfy 0 < low < high <= 1, got {self.fit_levels}")
        if int(self.n_levels) != self.n_levels or self.n_levels < 3:
            raise ValueError(f"n_levels must be an integer >= 3, got {self.n_levels!r}")
        return self


DEFAULT_SETTINGS = MetricSettings()
RAW = MetricSettings(velocity_window_s=0.0, angle_window_s=0.0, hysteresis=0.0,
                     rejection="direct")
"""The definitions applied to the raw samples (no smoothing, no noise floor, no fit)."""


# ---------------------------------------------------------------------------- pieces
# The three scipy functions of the method, computed as scipy computes them (the same operations
# in the same order, so the results are identical to the last bit; tests/test_metrics_fast.py)
# without their per-call overheads (argument inspection, coefficient fits), which made up two
# thirds of a step test's metrics: sweeps and tuning compute thousands.
@functools.lru_cache(maxsize=64)
def _savgol_coeffs(n: int, order: int) -> np.ndarray:
    from scipy.signal import savgol_coeffs  # heavy to import: only once metrics are computed
    c = savgol_coeffs(n, order)
    c.setflags(write=False)
    return c


def _savgol(x: np.ndarray, n: int, order: int) -> np.ndarray:
    """``scipy.signal.savgol_filter(x, n, order, mode="mirror")``."""
    from scipy.ndimage import convolve1d  # heavy to import: only once metrics are computed
    return convolve1d(np.asarray(x, dtype=float), _savgol_coeffs(n, order), mode="mirror")


def _mad_normal(x: np.ndarray) -> float:
    """``scipy.stats.median_abs_deviation(x, scale="normal")`` of a 1-D array."""
    return float(np.median(np.abs(x - np.median(x))) / 0.6744897501960817)


def _line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(slope, intercept) of ``scipy.stats.linregress(x, y)``."""
    ssxm, ssxym, _, _ = np.cov(x, y, bias=1).flat
    slope = ssxym / ssxm
    return slope, np.mean(y, None) - slope * np.mean(x, None)


def _smooth(x: np.ndarray, dt: float, window_s: float, order: int) -> np.ndarray:
    """Zero-phase cubic (``order``) Savitzky-Golay smoothing over ``window_s`` (odd samples)."""
    n = int(round(window_s / dt)) | 1
    n = min(n, x.size if x.size % 2 else x.size - 1)
    if n <= order:
        return x.copy()
    return _savgol(x, n, order)


def _floor(parts: list[np.ndarray]) -> float:
    """Normal-scaled MAD of the quiet parts, each about its own median."""
    dev = np.concatenate([p - np.median(p) for p in parts if p.size])
    return _mad_normal(dev) if dev.size else 0.0


def _settle(t: np.ndarray, err: np.ndarray, tol: float, margin: float, t0: float) -> float | None:
    """Time from ``t0`` to the first sample with ``err <= tol`` after the last one with
    ``err > tol + margin`` (``margin = 0``: enters and stays within ``tol``)."""
    out = np.flatnonzero(err > tol + margin)
    start = 0 if out.size == 0 else out[-1] + 1
    inside = np.flatnonzero(err[start:] <= tol)
    if inside.size == 0:
        return None
    return round(float(t[start + inside[0]] - t0), 9)  # whole samples: 0.17, not 0.1699999...


def _reject_fit(t: np.ndarray, a: np.ndarray, dt: float, noise: float, t0: float, band: float,
                s: MetricSettings) -> float | None:
    """Step 6 of :func:`step_metrics` (Notes) on one window (``a``: smoothed angle)."""
    from scipy.ndimage import uniform_filter1d
    n = max(1, min(int(round(s.envelope_s / dt)), a.size))
    power = uniform_filter1d(a * a, n, mode="mirror") - noise * noise
    top = float(power.max())
    if not top > 0.0:
        return None
    env = np.sqrt(np.clip(power / top, 0.0, None))
    lo = max(s.fit_levels[0], s.resolve * noise / math.sqrt(top))
    hi = s.fit_levels[1]
    if not lo < hi:
        return None  # the noise floor is above the fit's highest level
    i_hi = np.flatnonzero(env >= hi)[-1]
    reached = np.flatnonzero(env[i_hi:] <= lo)
    if reached.size == 0:
        return None  # never decays to the lowest level in this window
    seg = env[:i_hi + reached[0] + 1]
    stays = np.maximum.accumulate(seg[::-1])[::-1]  # largest envelope from each sample on
    levels = np.geomspace(hi, lo, s.n_levels)
    T = t[np.searchsorted(-stays, -levels, side="left")]  # first sample with stays <= level
    jumps = np.flatnonzero(np.diff(T) > s.plateau_s)
    k = jumps[-1] + 1 if jumps.size else 0
    if levels.size - k < 3:
        return None
    slope, intercept = _line(np.log(levels[k:]), T[k:])
    if not slope < 0:
        return None
    tc = max(intercept + slope * math.log(band), float(T[-1]))
    if tc > t[-1]:
        return None
    return round(float(tc - t0), 9)


# ---------------------------------------------------------------------------- public
def step_metrics(t, velocity, angle, t_step: float, t_stop: float, v_ref: float,
                 band: float = 0.05, reject_band: float = 0.01,
                 settings: MetricSettings = DEFAULT_SETTINGS) -> dict:
    """The metrics of a step test (the module docstring; the method: Notes).

    Parameters
    ----------
    t : array_like
        Sample times [s], strictly increasing, evenly spaced (the 10 ms grid).
    velocity : array_like
        Velocity of the stepped axis [m/s].
    angle : array_like
        Mast angle of that axis [rad] (pitch for x, roll for y).
    t_step, t_stop : float
        Times of the step to ``v_ref`` and back to 0 [s], ``t_step < t_stop``.
    v_ref : float
        Size of the step [m/s], non-zero (either sign).
    band, reject_band : float
        Settling band of the velocity (fraction of |v_ref|) and rejection band of the angle
        (fraction of the peak).
    settings : MetricSettings
        The method's parameters; :data:`RAW` for the definitions on the raw samples.

    Returns
    -------
    dict
        :data:`METRIC_KEYS` to floats (angles in degrees), ``None`` where a condition is never
        met.

    Raises
    ------
    ValueError
        Arrays not 1-D of one length, non-finite samples, times not increasing, or bad
        ``t_step``, ``t_stop``, ``v_ref``, bands or settings.

    Notes
    -----
    The camera velocity is a difference of positions 10 ms apart: 0.2 mm of position noise is
    0.028 m/s of velocity noise, more than the 5 % band (0.0175 m/s). The mast never stands still
    to 1 % of its peak: with camera noise the smoothed angle keeps a floor (real motion, the
    controller answering the noise, as much as sensor noise). Applied to the raw samples the
    definitions report the noise; so:

    1. **Windows.** ``[t_step, t_stop)`` (accelerating), ``[t_stop, end]`` (stopping) and the rest
       before the step are processed separately, so filters do not smear the kinks at the
       reference steps from one window into the other.
    2. **Zero-phase smoothing**: a cubic Savitzky-Golay filter (``scipy.signal.savgol_filter``,
       mirrored edges) over ``velocity_window_s`` for the velocity and ``angle_window_s`` for
       the angle. Zero phase shifts no time; a cubic filter keeps peaks and crossings of smooth
       curves. The angle window is short against the mast's swing (about 0.6 s) so peaks keep
       their height; the velocity window is the longest that keeps the noiseless stop times.
    3. **Noise floor from the data itself**: the normal-scaled median absolute deviation of each
       smoothed signal about its median over the quiet parts of the record: the rest before the
       step and the last ``quiet_s`` of each window. Unlike a MAD of differences, which sees only
       white sensor noise, this includes vibration and the mast's own jitter. A window that ends
       before the response has died out gives a larger floor: more cautious, never less.
    4. **Band times with hysteresis**: settled from the first sample inside the 5 % band after
       the last sample outside the band widened by ``hysteresis`` noise floors of the smoothed
       velocity. A noiseless record has a zero floor: the plain definition.
    5. **Overshoot and peaks** are the maxima of the smoothed signals.
    6. **Rejection time by a fitted decay.** A 1 % band below the noise floor cannot be tested
       sample by sample; the time is extrapolated from the levels the data resolve:

       a. power envelope: the moving mean of the squared smoothed angle over ``envelope_s``
          (about two swings of the mast, so an oscillation's envelope is smooth), minus the
          noise power (the floor squared); ``E`` = its square root relative to its maximum;
       b. for levels ``L`` log-spaced between ``fit_levels`` of that maximum, and not below
          ``resolve`` noise floors, the time ``T(L)`` after which ``E`` stays below ``L`` until it
          first reaches the lowest level (noise crossings later are ignored);
       c. where ``T(L)`` jumps by more than ``plateau_s`` between neighbouring levels (a second,
          slower hump of the response, as PID's), only the levels below the jump;
       d. a straight line ``T = a + b ln L`` through them (least squares; exact for an
          exponential decay), evaluated at 1 %, not earlier than the time at the lowest level.
          ``None`` if the envelope never reaches the lowest level in the window, the line does
          not fall, or 1 % lies beyond the record.

       The same levels serve noiseless records, so that a noisy and a noiseless record of one
       response are judged on the same part of its decay; structure below the lowest level no
       longer counts. The 1 % is of the envelope's own maximum, which the mean square takes
       over the first swing and the start of the decay, so the time comes out a little after
       the amplitude of a damped sine falls to 1 % (``docs/measurements.md``, "Metrics").
    """
    s = settings.validate()
    t = np.asarray(t, dtype=float)
    v = np.asarray(velocity, dtype=float)
    ang = np.asarray(angle, dtype=float)
    if not (t.shape == v.shape == ang.shape) or t.ndim != 1:
        raise ValueError("time, velocity and angle must be 1-D arrays of one length")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v)) and np.all(np.isfinite(ang))):
        raise ValueError("time, velocity and angle must be finite")
    if t.size > 1 and not np.all(np.diff(t) > 0):
        raise ValueError("time must be strictly increasing")
    if not (math.isfinite(t_step) and math.isfinite(t_stop) and t_step < t_stop):
        raise ValueError(f"need finite t_step < t_stop, got {t_step!r} and {t_stop!r}")
    if not (math.isfinite(v_ref) and v_ref != 0.0):
        raise ValueError(f"v_ref must be finite and non-zero, got {v_ref!r}")
    if not (0 < band < 1 and 0 < reject_band < 1):
        raise ValueError(f"bands must lie in (0, 1), got {band!r} and {reject_band!r}")
    dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    k = s.polyorder
    windows = {"rest": t < t_step, "accel": (t >= t_step) & (t < t_stop), "stop": t >= t_stop}
    sm = {name: (t[m], _smooth(v[m], dt, s.velocity_window_s, k),
                 _smooth(ang[m], dt, s.angle_window_s, k)) for name, m in windows.items()}
    quiet_v, quiet_a = [], []  # the rest before the step, the last quiet_s of each window
    for name, (tw, vs, As) in sm.items():
        q = (tw > tw[-1] - s.quiet_s) if name != "rest" and tw.size else slice(None)
        quiet_v.append(vs[q])
        quiet_a.append(As[q])
    noise_v, noise_a = _floor(quiet_v), _floor(quiet_a)

    tol = band * abs(v_ref)
    sign = math.copysign(1.0, v_ref)
    out: dict[str, float | None] = dict.fromkeys(METRIC_KEYS)
    for name, t0 in (("accel", t_step), ("stop", t_stop)):
        tw, vs, As = sm[name]
        if tw.size == 0:
            continue
        if name == "accel":
            out["rise_s"] = _settle(tw, np.abs(vs - v_ref), tol, s.hysteresis * noise_v, t0)
            out["overshoot_mps"] = float(max(np.max(vs * sign) - abs(v_ref), 0.0))
        else:
            out["stop_s"] = _settle(tw, np.abs(vs), tol, s.hysteresis * noise_v, t0)
        mag = np.abs(As)
        peak = float(np.max(mag))
        out[f"peak_{name}_deg"] = math.degrees(peak)
        if s.rejection == "direct":
            out[f"reject_{name}_s"] = _settle(tw, mag, reject_band * peak, 0.0, t0)
        else:
            out[f"reject_{name}_s"] = _reject_fit(tw, As, dt, noise_a, t0, reject_band, s)
    return out


METRIC_LABELS = {
    "rise_s": "velocity rise time",
    "stop_s": "stopping time",
    "overshoot_mps": "velocity overshoot",
    "peak_accel_deg": "peak angle, accelerating",
    "peak_stop_deg": "peak angle, stopping",
    "reject_accel_s": "rejection time, accelerating",
    "reject_stop_s": "rejection time, stopping",
}
"""Each metric in words (the console's tables, the reports)."""
METRIC_UNITS = {"rise_s": "s", "stop_s": "s", "overshoot_mps": "m/s", "peak_accel_deg": "deg",
                "peak_stop_deg": "deg", "reject_accel_s": "s", "reject_stop_s": "s"}
"""Each metric's unit."""


def metric_title(key: str) -> str:
    """``"velocity rise time [s]"`` for ``"rise_s"``."""
    return f"{METRIC_LABELS[key]} [{METRIC_UNITS[key]}]"


def fit_percent(y, y_sim):
    """Normalised-RMSE fit of a simulated response, per column: the figure of MATLAB's
    ``compare``, ``100 (1 - ||y - y_sim|| / ||y - mean(y)||)``.

    Parameters
    ----------
    y, y_sim : array_like
        Measured and simulated outputs, one (n,) series or (n, m) columns of one shape. Rows
        where either holds a NaN are left out of that column.

    Returns
    -------
    float or ndarray
        100 for a perfect fit, 0 for one no better than the mean of ``y``, negative when
        worse; a float for 1-D input, else one value per column. NaN for a column with no
        complete rows or a constant ``y``.

    Raises
    ------
    ValueError
        ``y`` and ``y_sim`` of different shapes, or not 1-D or 2-D.
    """
    y = np.asarray(y, dtype=float)
    ys = np.asarray(y_sim, dtype=float)
    if y.shape != ys.shape:
        raise ValueError(f"y and y_sim must have one shape, got {y.shape} and {ys.shape}")
    if y.ndim not in (1, 2):
        raise ValueError(f"y must be 1-D or 2-D (samples x outputs), got {y.ndim}-D")
    cols_y, cols_s = (y[:, None], ys[:, None]) if y.ndim == 1 else (y, ys)
    fits = np.full(cols_y.shape[1], np.nan)
    for j in range(cols_y.shape[1]):
        ok = np.isfinite(cols_y[:, j]) & np.isfinite(cols_s[:, j])
        if not ok.any():
            continue
        yj = cols_y[ok, j]
        spread = np.linalg.norm(yj - yj.mean())
        if spread > 0:
            fits[j] = 100.0 * (1.0 - np.linalg.norm(yj - cols_s[ok, j]) / spread)
    return float(fits[0]) if y.ndim == 1 else fits
