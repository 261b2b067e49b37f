"""Step-test metrics of thesis chapter 5.5.2, from time series of velocity and mast angle.

For a step of the velocity reference to ``v_ref`` at ``t_step`` and back to 0 at ``t_stop``
(:data:`METRIC_KEYS`, each as the thesis defines it): ``rise_s`` and ``stop_s``, the time until
the velocity enters and stays within 5 % of ``v_ref`` of its new reference; ``overshoot_mps``;
``peak_accel_deg`` and ``peak_stop_deg``, the largest |angle| (pitch for x, roll for y) of each
disturbance; ``reject_accel_s`` and ``reject_stop_s``, the time from the disturbance's start
until the angle stays within 1 % of that disturbance's peak. ``None`` where never met.

A record whose sample-to-sample noise is far below the bands (a simulation without camera
noise) is measured on its raw samples: the definitions exactly. A noisy one is smoothed first
(zero-phase Savitzky-Golay), and each band time is then an *estimate* of the definition's
figure, with its standard uncertainty in an extra key (:data:`UNCERTAINTY_KEYS`; 0 for a
noise-free record): no estimator both equals the definition on clean records and stays within
the 0.3 s of a noisy one where the response runs along the 1 % band. ``docs/compare.md`` ("The
metrics on real data") gives the method and its figures. Each piece is a function of arrays
with the time axis last and explicit (``t``), so that it extends to a batch of records;
everything here is pure. :func:`fit_percent` is the fit figure of MATLAB's ``compare``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

METRIC_KEYS = ("rise_s", "stop_s", "overshoot_mps", "peak_accel_deg", "peak_stop_deg",
               "reject_accel_s", "reject_stop_s")
UNCERTAINTY_KEYS = {"rise_s": "rise_sd_s", "stop_s": "stop_sd_s",
                    "reject_accel_s": "reject_accel_sd_s", "reject_stop_s": "reject_stop_sd_s"}
"""The band times' standard uncertainties [s], extra keys of :func:`step_metrics` (``None``
where the figure is): 0 for a noise-free record, where each figure is the definition."""


@dataclass(frozen=True)
class MetricSettings:
    """The method's parameters (``docs/compare.md``, "The metrics on real data"). Times in s.

    Attributes
    ----------
    velocity_window_s, angle_window_s : float
        Savitzky-Golay window of a noisy velocity (band times, overshoot) and angle (peaks);
        0 for none.
    reject_window_s : float
        Window of a noisy angle for the rejection times (the slow tail where the 1 % band is
        crossed); 0 for none.
    polyorder : int
        Polynomial order of the Savitzky-Golay filters.
    quiet_s : float
        Length of the end of each window counted as quiet for the noise floors.
    hysteresis : float
        Noise floors a noisy velocity must leave its band by to count as outside.
    reject_hysteresis : float
        Noise floors a noisy angle must leave the 1 % band by to count as outside.
    noise_free : float
        A signal whose sample-to-sample noise is below this fraction of its band is measured
        on its raw samples (the band is resolved sample by sample).
    rejection : str
        ``"estimate"`` (smoothed, as above) or ``"direct"`` (|angle| sample by sample).
    """

    velocity_window_s: float = 0.35
    angle_window_s: float = 0.21
    reject_window_s: float = 3.01
    polyorder: int = 3
    quiet_s: float = 1.0
    hysteresis: float = 3.0
    reject_hysteresis: float = 1.0
    noise_free: float = 0.01
    rejection: str = "estimate"

    def validate(self) -> "MetricSettings":
        nums = (self.velocity_window_s, self.angle_window_s, self.reject_window_s,
                self.quiet_s, self.hysteresis, self.reject_hysteresis,
                self.noise_free)
        if not all(math.isfinite(x) and x >= 0 for x in nums):
            raise ValueError("metric settings: windows, hysteresis and noise_free must be finite "
                             "and non-negative")
        if int(self.polyorder) != self.polyorder or self.polyorder < 0:
            raise ValueError(f"polyorder must be a non-negative integer, got {self.polyorder!r}")
        if self.rejection not in ("estimate", "direct"):
            raise ValueError(f"rejection must be 'estimate' or 'direct', got "
                             f"{self.rejection!r}")
        return self


DEFAULT_SETTINGS = MetricSettings()
RAW = MetricSettings(velocity_window_s=0.0, angle_window_s=0.0, reject_window_s=0.0,
                     hysteresis=0.0, reject_hysteresis=0.0, rejection="direct")
"""The definitions applied to the raw samples, noisy or not (no smoothing, no noise floor)."""


# ---------------------------------------------------------------------------- pieces
# The scipy functions the method uses, computed as scipy computes them (the same operations in
# the same order, so the results are identical to the last bit; tests/test_metrics_fast.py)
# without their per-call overheads (argument inspection, coefficient fits): sweeps and tuning
# compute thousands of step tests' metrics.
@functools.lru_cache(maxsize=64)
def _savgol_coeffs(n: int, order: int) -> np.ndarray:
    from scipy.signal import savgol_coeffs  # heavy to import: only once metrics are computed
    c = savgol_coeffs(n, order)
    c.setflags(write=False)
    return c


def _savgol(x: np.ndarray, n: int, order: int) -> np.ndarray:
    """``scipy.signal.savgol_filter(x, n, order, mode="mirror", axis=-1)``."""
    from scipy.ndimage import convolve1d  # heavy to import: only once metrics are computed
    return convolve1d(np.asarray(x, dtype=float), _savgol_coeffs(n, order), axis=-1,
                      mode="mirror")


def _mad_normal(x: np.ndarray) -> float:
    """``scipy.stats.median_abs_deviation(x, scale="normal")`` of a 1-D array."""
    return float(np.median(np.abs(x - np.median(x))) / 0.6744897501960817)


def _line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(slope, intercept) of ``scipy.stats.linregress(x, y)``."""
    ssxm, ssxym, _, _ = np.cov(x, y, bias=1).flat
    slope = ssxym / ssxm
    return slope, np.mean(y, None) - slope * np.mean(x, None)


def smooth(x: np.ndarray, dt: float, window_s: float, order: int) -> np.ndarray:
    """Zero-phase Savitzky-Golay smoothing of ``x`` along its last (time) axis over
    ``window_s`` (an odd number of samples, at most the record's); ``x`` itself when the
    window holds no more samples than ``order``."""
    size = x.shape[-1]
    n = int(round(window_s / dt)) | 1
    n = min(n, size if size % 2 else size - 1)
    if n <= order:
        return np.array(x, dtype=float)
    return _savgol(x, n, order)


def sample_noise(x: np.ndarray) -> float:
    """The sample-to-sample noise of a 1-D record: the normal-scaled median absolute fourth
    difference over ``sqrt(70)`` (white noise ``e`` has ``var(d4 e) = 70 var(e)``; a response
    sampled at 100 Hz adds next to nothing: a 1.5 Hz swing's fourth difference is 8e-5 of its
    amplitude). 0 for fewer than five samples."""
    if x.shape[-1] < 5:
        return 0.0
    return _mad_normal(np.diff(x, 4)) / math.sqrt(70.0)


def quiet_floor(parts: list[np.ndarray], about: str = "median") -> float:
    """The noise floor of the quiet parts of a record: the normal-scaled MAD of each part about
    its own median, pooled (``about="median"``), or the root mean square about zero of them
    all (``"zero"``: a response whose reference is 0, so that an offset counts too). 0
    without samples."""
    parts = [p for p in parts if p.size]
    if not parts:
        return 0.0
    if about == "zero":
        q = np.concatenate(parts)
        return float(np.sqrt(np.mean(q * q)))
    return _mad_normal(np.concatenate([p - np.median(p) for p in parts]))


def band_time(t: np.ndarray, err: np.ndarray, tol: float, margin: float,
              t0: float) -> float | None:
    """When ``err`` enters and stays within ``tol``, from ``t0``: the first sample with
    ``err <= tol`` after the last one with ``err > tol + margin`` (``margin = 0``: the
    definition; a margin of noise floors keeps noise from counting as leaving the band).
    ``None`` if ``err`` is never within ``tol`` after its last exit."""
    n = err.shape[-1]
    outside = err > tol + margin
    last = n - 1 - int(np.argmax(outside[::-1])) if outside.any() else -1
    inside = err[last + 1:] <= tol
    if not inside.any():
        return None
    return round(float(t[last + 1 + int(np.argmax(inside))] - t0), 9)  # 0.17, not 0.16999..


def level_spread(time_at, level: float, floor: float) -> float:
    """Half the change of a band time when its band moves by one noise floor either way,
    ``(T(level - floor) - T(level + floor)) / 2`` for ``time_at(level) = T``: the noise over
    the slope where the crossing is clean, large where the signal runs along the band. A
    band that never sees the crossing counts as the other band's distance (``inf`` if both)."""
    mid, lo, hi = time_at(level), time_at(level - floor), time_at(level + floor)
    if lo is None and hi is None:
        return math.inf
    if lo is None or hi is None:
        return abs((lo if lo is not None else hi) - mid) if mid is not None else math.inf
    return abs(lo - hi) / 2.0


def _quantum(t: np.ndarray) -> float:
    """The uncertainty of a time read off whole samples, ``dt / sqrt(12)`` (the least a noisy
    record's band time is given)."""
    return float(t[1] - t[0]) / math.sqrt(12.0) if t.shape[-1] > 1 else 0.0


def rejection_time(t: np.ndarray, long: np.ndarray, half: np.ndarray, t0: float, band: float,
                   floors: tuple[float, float], hysteresis: float, window_s: float
                   ) -> tuple[float | None, float | None]:
    """The time from ``t0`` until a noisy |angle| stays within ``band``, and its uncertainty.

    ``long`` and ``half`` are one disturbance's window of the angle smoothed over ``window_s``
    and half of it, ``floors`` their noise floors in the record's quiet parts. On ``long``, the
    last sample beyond ``band + hysteresis * floor`` is the last certain exit, and the crossing
    of ``band`` after it is read off the straight line through |long| from there down to
    ``max(band - hysteresis * floor, band / 4)`` (:func:`_crossing`). The uncertainty combines
    :func:`level_spread` (the noise over the slope, large where the response runs along the
    band) with the change of the estimate on ``half`` (the smoothing's own bias, which grows
    with the window); at least :func:`_quantum`."""
    mag = np.abs(long)

    def at(level):
        return _crossing(t, mag, level, floors[0], t0, hysteresis, window_s / 2)

    est = at(band)
    if est is None:
        return None, None
    other = _crossing(t, np.abs(half), band, floors[1], t0, hysteresis, window_s / 4)
    sd = math.hypot(level_spread(at, band, floors[0]), 0.0 if other is None else est - other)
    return est, max(float(sd), _quantum(t))


def _crossing(t: np.ndarray, mag: np.ndarray, band: float, floor: float, t0: float,
              hysteresis: float, edge_s: float) -> float | None:
    """:func:`rejection_time`'s crossing of ``band`` by a smoothed |angle|; exits within the
    last ``edge_s`` of the window (half the smoothing window, where its mirrored edge bends
    the curve) do not count (the end of a window is taken as quiet, as for the floors)."""
    if not band > 0:
        return None
    outside = (mag > band + hysteresis * floor) & (t <= t[-1] - edge_s)
    start = mag.shape[-1] - int(np.argmax(outside[::-1])) if outside.any() else 0
    tail = mag[start:]
    if not (tail <= band).any():
        return None
    below = tail <= max(band - hysteresis * floor, 0.25 * band)
    end = start + (int(np.argmax(below)) if below.any() else tail.size - 1)
    begin = max(start - 1, 0)
    tc = float(t[start + int(np.argmax(tail <= band))])
    if end - begin >= 2:
        b, a = _line(t[begin:end + 1], mag[begin:end + 1])
        if b < 0:
            tc = min(max((band - a) / b, float(t[begin])), float(t[end]))
    return round(tc - t0, 9)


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
        met; then the uncertainties of :data:`UNCERTAINTY_KEYS` [s].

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
    masks = {"rest": t < t_step, "accel": (t >= t_step) & (t < t_stop), "stop": t >= t_stop}
    win = {name: (t[m], v[m], ang[m]) for name, m in masks.items()}
    tol = band * abs(v_ref)
    out: dict[str, float | None] = dict.fromkeys((*METRIC_KEYS, *UNCERTAINTY_KEYS.values()))

    def quiet(name, x):  # the rest before the step, the last quiet_s of each window
        tw = win[name][0]
        return x if name == "rest" or not tw.size else x[tw > tw[-1] - s.quiet_s]

    # the velocity: raw if its noise is below noise_free of the band, else smoothed
    v_noisy = sample_noise(v) > s.noise_free * tol and s.velocity_window_s > 0
    vs = {n: (smooth(w[1], dt, s.velocity_window_s, k) if v_noisy else w[1])
          for n, w in win.items()}
    floor_v = quiet_floor([quiet(n, x) for n, x in vs.items()]) if v_noisy else 0.0
    sign = math.copysign(1.0, v_ref)
    for name, t0, target, key in (("accel", t_step, v_ref, "rise_s"),
                                  ("stop", t_stop, 0.0, "stop_s")):
        tw = win[name][0]
        if tw.size == 0:
            continue
        err = np.abs(vs[name] - target)
        at = functools.partial(band_time, tw, err, margin=s.hysteresis * floor_v, t0=t0)
        time, sd = at(tol), None
        if time is not None:
            sd = level_spread(at, tol, floor_v) if v_noisy else 0.0
        if time is not None and v_noisy:  # the smoothing's own bias: the change when the
            half = smooth(win[name][1], dt, s.velocity_window_s / 2, k)  # window is halved
            other = band_time(tw, np.abs(half - target), tol, s.hysteresis * floor_v, t0)
            sd = max(float(math.hypot(sd, 0.0 if other is None else time - other)),
                     _quantum(tw))
        out[key], out[UNCERTAINTY_KEYS[key]] = time, sd
        if name == "accel":
            out["overshoot_mps"] = float(max(np.max(vs[name] * sign) - abs(v_ref), 0.0))

    # the angle: peaks, and the rejection times against 1 % of each peak
    peaks = {}
    a_noisy = s.angle_window_s > 0
    for name in ("accel", "stop"):
        if win[name][0].size:
            a = win[name][2]
            peaks[name] = float(np.max(np.abs(smooth(a, dt, s.angle_window_s, k)
                                              if a_noisy else a)))
    noise_a = sample_noise(ang)
    resolved = [reject_band * p for p in peaks.values() if p > 0]
    a_noisy = a_noisy and bool(resolved) and noise_a > s.noise_free * min(resolved)
    if not a_noisy:  # noise-free: the raw samples' peaks
        peaks = {n: float(np.max(np.abs(win[n][2]))) for n in peaks}
    est = None  # noisy: per window the long, half and short smoothings, and their floors
    if a_noisy and s.rejection == "estimate" and s.reject_window_s > 0:
        est = {n: (smooth(w[2], dt, s.reject_window_s, k),
                   smooth(w[2], dt, s.reject_window_s / 2, k),
                   smooth(w[2], dt, s.angle_window_s, k)) for n, w in win.items()}
        floors = tuple(quiet_floor([quiet(n, x[j]) for n, x in est.items()], about="zero")
                       for j in range(2))
        # the short smoothing's floor: the median of the quiet parts' (one may be disturbed)
        calm = float(np.median([np.sqrt(np.mean(q * q)) for q in
                                (quiet(n, x[2]) for n, x in est.items()) if q.size]))
    for name, t0 in (("accel", t_step), ("stop", t_stop)):
        if name not in peaks:
            continue
        tw, _, a = win[name]
        out[f"peak_{name}_deg"] = math.degrees(peaks[name])
        key = f"reject_{name}_s"
        if est is None:  # noise-free or "direct": the definition on the raw samples
            time = band_time(tw, np.abs(a), reject_band * peaks[name], 0.0, t0)
            out[key], out[UNCERTAINTY_KEYS[key]] = time, (None if time is None else 0.0)
        else:
            long, half, short = est[name]
            end = np.abs(quiet(name, short))
            if end.size and np.median(end) > reject_band * peaks[name] + 3.0 * calm:
                continue  # the window's end is still disturbed (a limit cycle): never rejected
            out[key], out[UNCERTAINTY_KEYS[key]] = rejection_time(
                tw, long, half, t0, reject_band * peaks[name], floors,
                s.reject_hysteresis, s.reject_window_s)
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
