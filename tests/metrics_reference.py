"""The step metrics' method written with numpy and scipy's own functions, one record at a time:
the reference ``controllers.metrics`` (compiled, ``controllers.metric_kernels``) is held equal
to, bit for bit (``tests/test_metrics_batch.py``). It is the method as it was written before it
was compiled, with scipy's ``savgol_filter`` and ``median_abs_deviation`` in place of their
transcriptions; only the rejection time's line fit is the kernel's (:func:`_line`)."""

from __future__ import annotations

import functools
import math

import numpy as np

from controllers.metrics import DEFAULT_SETTINGS, METRIC_KEYS, UNCERTAINTY_KEYS, MetricSettings


def _savgol(x: np.ndarray, n: int, order: int) -> np.ndarray:
    from scipy.signal import savgol_filter
    return savgol_filter(np.asarray(x, dtype=float), n, order, mode="mirror")


def _mad_normal(x: np.ndarray) -> float:
    from scipy.stats import median_abs_deviation
    return float(median_abs_deviation(x, scale="normal"))


def _line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """The least-squares line of ``controllers.metric_kernels.fit_line``: numpy's sums of the
    deviations from the means (``scipy.stats.linregress`` takes its sums from BLAS)."""
    n = x.size
    xm = np.add.reduce(x) / n
    ym = np.add.reduce(y) / n
    dx = x - xm
    slope = np.add.reduce(dx * (y - ym)) / np.add.reduce(dx * dx)
    return slope, ym - slope * xm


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
    """The metrics of a step test (module docstring).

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
