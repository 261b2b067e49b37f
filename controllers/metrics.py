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
metrics on real data") gives the method and its figures. The method runs compiled
(``controllers.metric_kernels``): :func:`step_metrics_batch` measures N records at once over
the cores, each exactly as :func:`step_metrics` measures it alone (which is the batch of one);
sweeps, tuning and the console's Monte Carlo measure their batches so. Everything here is
pure. :func:`fit_percent` is the fit figure of MATLAB's ``compare``.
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
# The method runs compiled (``controllers.metric_kernels``, imported on first use: numba and
# scipy take a second to import, which a command that computes no metric does not pay). What
# stays here prepares a record's windows and filters and turns the kernel's raw numbers into the
# metrics.
def _kernels():
    from controllers import metric_kernels
    return metric_kernels


@functools.lru_cache(maxsize=64)
def _savgol_coeffs(n: int, order: int) -> np.ndarray:
    """``scipy.signal.savgol_coeffs(n, order)`` for an odd ``n``, computed as scipy computes it
    (the same least-squares problem, solved by the same ``scipy.linalg.lstsq``), without
    importing ``scipy.signal`` (0.7 s, or seconds in a busy hour)."""
    from scipy.linalg import lstsq
    h = n // 2
    x = np.arange(-h, n - h, dtype=float)[::-1]
    A = x ** np.arange(order + 1, dtype=float).reshape(-1, 1)
    y = np.zeros(order + 1)
    y[0] = 1.0
    c = lstsq(A, y, cond=np.finfo(float).eps * max(A.shape))[0]
    c.setflags(write=False)
    return c


def _filter_size(size: int, dt: float, window_s: float, order: int) -> int:
    """The Savitzky-Golay window over ``window_s`` for a window of ``size`` samples: an odd
    number of samples, at most the window's; 0 (no smoothing) when it holds no more samples
    than ``order``."""
    n = int(round(window_s / dt)) | 1
    n = min(n, size if size % 2 else size - 1)
    return 0 if n <= order else n


def _filter(n: int, order: int) -> tuple[np.ndarray, int]:
    """The kernel's form of a filter of ``n`` taps: the reversed coefficients and whether
    scipy takes its symmetric form for them."""
    w = np.ascontiguousarray(_savgol_coeffs(n, order)[::-1])
    return w, _kernels().symmetric_filter(w)


def _rounded(x: float) -> float | None:
    """A time of the kernel to the nanosecond (``0.17``, not ``0.16999..``); NaN is none."""
    return None if x != x else round(float(x), 9)


def _spread(mid: float | None, lo: float | None, hi: float | None) -> float:
    """A band time's spread from its times ``mid`` at the band, ``lo`` and ``hi`` at the band
    moved by one noise floor either way: half their difference (the noise over the slope where
    the crossing is clean, large where the signal runs along the band); a band that never sees
    the crossing counts as the other's distance from ``mid`` (``inf`` if both)."""
    if lo is None and hi is None:
        return math.inf
    if lo is None or hi is None:
        return abs((lo if lo is not None else hi) - mid) if mid is not None else math.inf
    return abs(lo - hi) / 2.0


# ---------------------------------------------------------------------------- public
_ALL_KEYS = (*METRIC_KEYS, *UNCERTAINTY_KEYS.values())


@functools.lru_cache(maxsize=256)
def _bank(sizes: tuple[int, int, int], dt: float, s: MetricSettings):
    """The smoothing filters of windows of ``sizes`` (rest, accelerating, stopping) samples:
    the kernel's (15, taps) reversed coefficients, their sizes and symmetric flags."""
    k = _kernels()
    spans = (s.velocity_window_s, s.velocity_window_s / 2, s.angle_window_s,
             s.reject_window_s, s.reject_window_s / 2)
    n = np.zeros(3 * k.N_FILTERS, dtype=np.int64)
    sym = np.zeros(3 * k.N_FILTERS, dtype=np.int64)
    coefs = {}
    for w, size in enumerate(sizes):
        for f, span in enumerate(spans):
            i = w * k.N_FILTERS + f
            n[i] = _filter_size(size, dt, span, s.polyorder)
            if n[i]:
                coefs[i], sym[i] = _filter(int(n[i]), s.polyorder)
    taps = np.zeros((3 * k.N_FILTERS, max([int(m) for m in n] + [1])))
    for i, c in coefs.items():
        taps[i, :c.size] = c
    return taps, n, sym  # writable, as every array the kernel is given (one compiled form)


def _writable(a) -> np.ndarray:
    """``a`` as a C-contiguous, writable float array (a copy only when needed: numba compiles
    a kernel once more for a read-only array)."""
    return np.require(a, dtype=float, requirements=("C", "W"))


def compile_kernels() -> None:
    """Compile the kernels now (or load them from numba's cache): a record alone and a batch,
    the noisy path (``controllers.closed_loop.compile_all_kernels`` calls this)."""
    t = np.arange(400) * 0.01
    rng = np.random.default_rng(0)
    v = np.where(t >= 1.0, 0.35, 0.0) + 0.01 * rng.standard_normal((3, t.size))
    a = 1e-3 * rng.standard_normal((3, t.size))
    step_metrics(t, v[0], a[0], 1.0, 3.0, 0.35)
    step_metrics_batch(t, v, a, 1.0, 3.0, 0.35)


def _check_common(t_step, t_stop, v_ref, band, reject_band) -> None:
    if not (math.isfinite(t_step) and math.isfinite(t_stop) and t_step < t_stop):
        raise ValueError(f"need finite t_step < t_stop, got {t_step!r} and {t_stop!r}")
    if not (math.isfinite(v_ref) and v_ref != 0.0):
        raise ValueError(f"v_ref must be finite and non-zero, got {v_ref!r}")
    if not (0 < band < 1 and 0 < reject_band < 1):
        raise ValueError(f"bands must lie in (0, 1), got {band!r} and {reject_band!r}")


def _finish(raw: list[float], quanta: tuple[float, float]) -> dict:
    """The metrics of a record from its kernel row (``metric_kernels``'s layout)."""
    k = _kernels()
    out: dict[str, float | None] = dict.fromkeys(_ALL_KEYS)
    for key, base, q in (("rise_s", k.RISE, quanta[0]), ("stop_s", k.STOP, quanta[1]),
                         ("reject_accel_s", k.REJECT_ACCEL, quanta[0]),
                         ("reject_stop_s", k.REJECT_STOP, quanta[1])):
        mode, time = raw[base + k.MODE], _rounded(raw[base + k.MID])
        if mode == 0.0 or time is None:
            continue
        sd = 0.0  # noise-free: the definition itself
        if mode == 2.0:  # an estimate: the noise over the slope and the smoothing's bias
            lo, hi, other = (_rounded(raw[base + j]) for j in (k.LOWER, k.UPPER, k.OTHER))
            sd = max(float(math.hypot(_spread(time, lo, hi),
                                      0.0 if other is None else time - other)), q)
        out[key], out[UNCERTAINTY_KEYS[key]] = time, sd
    over, pa, ps = raw[k.OVERSHOOT], raw[k.PEAK_ACCEL], raw[k.PEAK_STOP]
    out["overshoot_mps"] = None if over != over else over
    out["peak_accel_deg"] = None if pa != pa else math.degrees(pa)
    out["peak_stop_deg"] = None if ps != ps else math.degrees(ps)
    return out


def _measure(t: np.ndarray, V: np.ndarray, A: np.ndarray, lengths: np.ndarray,
             t_step: float, t_stop: float, v_ref: float, band: float, reject_band: float,
             s: MetricSettings) -> list[dict]:
    """The metrics of checked records ``V[r, :lengths[r]]``, ``A[r, :lengths[r]]`` on ``t``:
    the records of one length share their windows and filters and go to the kernel
    together."""
    k = _kernels()
    out: list[dict | None] = [None] * V.shape[0]
    tol = band * abs(v_ref)
    for n in np.unique(lengths):
        n = int(n)
        rows = np.flatnonzero(lengths == n)
        tn = t[:n]
        dt = float(np.median(np.diff(tn))) if n > 1 else 1.0
        r1 = min(int(np.searchsorted(t, t_step, "left")), n)
        r2 = min(int(np.searchsorted(t, t_stop, "left")), n)
        win = np.array([[0, r1], [r1, r2], [r2, n]], dtype=np.int64)
        quiet = win.copy()
        for w in (1, 2):  # the last quiet_s of each window
            a, b = win[w]
            if b > a:
                quiet[w, 0] = a + int(np.searchsorted(tn[a:b], float(tn[b - 1]) - s.quiet_s,
                                                      "right"))
        quanta = tuple(float(tn[a + 1] - tn[a]) / math.sqrt(12.0) if b - a > 1 else 0.0
                       for a, b in win[1:])
        taps, sizes, sym = _bank((r1, r2 - r1, n - r2), dt, s)
        raw = np.empty((rows.size, k.N_OUT))
        kernel = k.records if rows.size > 2 else k.records_serial
        kernel(t, V, A, rows, n, win, quiet, t_step, t_stop, v_ref, tol, reject_band, taps,
               sizes, sym, s.velocity_window_s > 0, s.angle_window_s > 0,
               s.rejection == "estimate" and s.reject_window_s > 0, s.noise_free, s.hysteresis,
               s.reject_hysteresis, s.reject_window_s, raw)
        for j, r in enumerate(rows.tolist()):
            out[r] = _finish(raw[j].tolist(), quanta)
    return out  # type: ignore[return-value]


def step_metrics(t, velocity, angle, t_step: float, t_stop: float, v_ref: float,
                 band: float = 0.05, reject_band: float = 0.01,
                 settings: MetricSettings = DEFAULT_SETTINGS) -> dict:
    """The metrics of a step test (the module docstring; the method: ``docs/compare.md``, "The
    metrics on real data").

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
    _check_common(t_step, t_stop, v_ref, band, reject_band)
    return _measure(_writable(t), _writable(v[None]), _writable(ang[None]),
                    np.array([t.size]), t_step, t_stop, v_ref, band, reject_band, s)[0]


def step_metrics_batch(t, velocity, angle, t_step: float, t_stop: float, v_ref: float,
                       lengths=None, band: float = 0.05, reject_band: float = 0.01,
                       settings: MetricSettings = DEFAULT_SETTINGS) -> list[dict]:
    """:func:`step_metrics` of N records at once, over the cores: each result is the one
    :func:`step_metrics` gives for that record alone, to the last bit.

    Parameters
    ----------
    t : array_like, shape (n,)
        The records' common sample times [s], strictly increasing, evenly spaced.
    velocity, angle : array_like, shape (N, n)
        One record per row (a batch of rollouts' outputs).
    lengths : array_like of int, shape (N,), optional
        Record ``r`` is the first ``lengths[r]`` samples of its row (a run that fell ends
        early); default ``n`` for all. Samples past a record's end are not read.
    t_step, t_stop, v_ref, band, reject_band, settings
        As for :func:`step_metrics`, the same for every record.

    Returns
    -------
    list of dict
        The metrics of each record, in order.

    Raises
    ------
    ValueError
        As :func:`step_metrics` (a sample past a record's end may be anything), or lengths
        not N integers in [0, n].
    """
    s = settings.validate()
    t, V, A = (_writable(x) for x in (t, velocity, angle))
    if t.ndim != 1 or V.ndim != 2 or V.shape != A.shape or V.shape[1] != t.size:
        raise ValueError("time must be 1-D (n,), velocity and angle 2-D (records, n)")
    N, n = V.shape
    L = np.full(N, n, dtype=np.int64) if lengths is None else np.asarray(lengths)
    if (L.shape != (N,) or not np.issubdtype(L.dtype, np.integer) or np.any(L < 0)
            or np.any(L > n)):
        raise ValueError(f"lengths must be {N} integers in [0, {n}]")
    L = L.astype(np.int64)
    inside = np.arange(n) < L[:, None]
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(V) | ~inside)
            and np.all(np.isfinite(A) | ~inside)):
        raise ValueError("time, velocity and angle must be finite")
    if t.size > 1 and not np.all(np.diff(t) > 0):
        raise ValueError("time must be strictly increasing")
    _check_common(t_step, t_stop, v_ref, band, reject_band)
    return _measure(t, V, A, L, t_step, t_stop, v_ref, band, reject_band, s)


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
