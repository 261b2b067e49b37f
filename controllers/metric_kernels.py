"""The step metrics' compiled kernels: the method of ``controllers.metrics`` on N records at once.

:func:`records` runs the whole method of one record per rollout, over the cores (``prange``);
``controllers.metrics`` prepares its inputs (windows, smoothing coefficients) and turns its raw
numbers into the metrics (the band times' rounding to 1e-9 s and their uncertainties are
Python's ``round`` and ``math.hypot``, done there). Every piece gives what the numpy and scipy
form of the method gives, to the last bit (``tests/test_metrics_batch.py`` holds them equal on
the scenarios and on random records), because it does the same floating-point operations in
the same order: the Savitzky-Golay filters are ``scipy.ndimage.convolve1d``'s loops with its
mirrored edges (its symmetric form where scipy takes it, which the caller decides), sums are
numpy's pairwise summation, medians select the same order statistics. Nothing here is compiled
with ``fastmath``: a contracted multiply-add or a reordered sum would change the figures. The
loops run along the time axis, outputs innermost, so that the compiler vectorises them (what
a batch costs: ``docs/measurements.md``, the sweep's rows).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# The raw numbers of a record (one row of :func:`records`'s output). Each band time has five:
# its mode (0 absent, 1 the definition, 2 an estimate with an uncertainty), the time at its
# band, at the band lowered and raised by one noise floor, and the time of the half-window
# smoothing (NaN where the band is never reached or the number is not computed).
RISE, STOP, REJECT_ACCEL, REJECT_STOP = 0, 5, 10, 15
MODE, MID, LOWER, UPPER, OTHER = 0, 1, 2, 3, 4
OVERSHOOT, PEAK_ACCEL, PEAK_STOP = 20, 21, 22
N_OUT = 23
# The smoothing filters of a window (the bank's second index): the velocity's, half of it, the
# angle's, the rejection's and half of it.
F_VEL, F_VEL_HALF, F_ANGLE, F_REJECT, F_REJECT_HALF = 0, 1, 2, 3, 4
N_FILTERS = 5
MAD_NORMAL = 0.6744897501960817
"""``scipy.stats.norm.ppf(0.75)``: a normal-scaled MAD divides by it."""
NAN = math.nan


# ---------------------------------------------------------------------------- numpy's pieces
@njit(cache=True)
def _block_sum(a, lo, n):
    """numpy's sum of at most 128 contiguous float64 numbers: 8 partial sums."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    stop = n - n % 8
    while i < stop:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(cache=True)
def pairwise_sum(a, lo, n):
    """``numpy.add.reduce(a[lo:lo + n])`` for a contiguous float64 array: numpy's pairwise
    summation (blocks of at most 128 numbers, each a tree of 8 partial sums; longer runs split
    in two halves at a multiple of 8, left sum plus right sum). Written with a stack of its own:
    numba's cache does not load a recursive function safely."""
    if n <= 128:
        return _block_sum(a, lo, n)
    los = np.empty(64, np.int64)
    ns = np.empty(64, np.int64)
    stage = np.empty(64, np.int64)  # 0 new, 1 left half under way, 2 right half under way
    left = np.empty(64)
    sp = 0
    los[0], ns[0], stage[0] = lo, n, 0
    while True:
        m = ns[sp]
        if m > 128:  # a new inner node: its left half first
            h = m // 2
            h -= h % 8
            stage[sp] = 1
            sp += 1
            los[sp], ns[sp], stage[sp] = los[sp - 1], h, 0
            continue
        v = _block_sum(a, los[sp], m)
        while True:  # hand the sum up to the parents that are complete
            sp -= 1
            if sp < 0:
                return v
            if stage[sp] == 1:  # the left half done: the right half next
                left[sp] = v
                stage[sp] = 2
                m = ns[sp]
                h = m // 2
                h -= h % 8
                sp += 1
                los[sp], ns[sp], stage[sp] = los[sp - 1] + h, m - h, 0
                break
            v = left[sp] + v


@njit(cache=True)
def median(a):
    """``numpy.median`` of a 1-D array (NaN for none)."""
    if a.shape[0] == 0:
        return NAN
    return np.median(a)


@njit(cache=True)
def mad_normal(x):
    """``scipy.stats.median_abs_deviation(x, scale="normal")`` of a 1-D array."""
    return median(np.abs(x - median(x))) / MAD_NORMAL


@njit(cache=True)
def fit_line(x, y, lo, hi):
    """(slope, intercept) of the least-squares line through ``(x, y)[lo:hi]``: the deviations
    from the means (numpy's pairwise sums), ``sum dx dy / sum dx dx``."""
    n = hi - lo
    xm = pairwise_sum(x, lo, n) / n
    ym = pairwise_sum(y, lo, n) / n
    dxx = np.empty(n)
    dxy = np.empty(n)
    for i in range(n):
        dx = x[lo + i] - xm
        dxx[i] = dx * dx
        dxy[i] = dx * (y[lo + i] - ym)
    slope = pairwise_sum(dxy, 0, n) / pairwise_sum(dxx, 0, n)
    return slope, ym - slope * xm


@njit(cache=True)
def smooth_into(x, lo, hi, w, n, sym, ext, out):
    """``out[lo:hi]`` = ``scipy.ndimage.convolve1d(x[lo:hi], c, mode="mirror")`` for the
    odd-length filter ``c`` whose reverse is ``w[:n]`` (``n <= hi - lo``); ``sym`` the form
    scipy takes for it (:func:`symmetric_filter`). ``n`` 0: a copy. ``ext`` is scratch of at
    least ``hi - lo + n`` entries."""
    size = hi - lo
    if n == 0:
        for i in range(size):
            out[lo + i] = x[lo + i]
        return
    h = n // 2
    for i in range(size):
        ext[h + i] = x[lo + i]
    for j in range(1, h + 1):  # mirrored: d c b | a b c d | c b a
        ext[h - j] = x[lo + j]
        ext[h + size - 1 + j] = x[lo + size - 1 - j]
    o = out[lo:hi]
    if sym != 0:
        wc = w[h]
        mid = ext[h:h + size]
        for i in range(size):
            o[i] = mid[i] * wc
        for j in range(h, 0, -1):
            wj = w[h - j]
            left = ext[h - j:h - j + size]
            right = ext[h + j:h + j + size]
            if sym == 1:
                for i in range(size):
                    o[i] += (left[i] + right[i]) * wj
            else:
                for i in range(size):
                    o[i] += (left[i] - right[i]) * wj
    else:
        wl = w[n - 1]
        last = ext[n - 1:n - 1 + size]
        for i in range(size):
            o[i] = last[i] * wl
        for j in range(n - 1):
            wj = w[j]
            xs = ext[j:j + size]
            for i in range(size):
                o[i] += xs[i] * wj


def symmetric_filter(w: np.ndarray) -> int:
    """The form ``scipy.ndimage.correlate1d`` takes for the odd-length weights ``w``: 1
    symmetric (each pair of taps about the centre equal within machine epsilon), else -1
    antisymmetric (each pair's sum within epsilon: a filter whose taps are all but the centre's
    rounding noise, as a Savitzky-Golay filter of order ``n - 1``), else 0."""
    eps = np.finfo(float).eps
    h = len(w) // 2
    if all(abs(w[h + i] - w[h - i]) <= eps for i in range(1, h + 1)):
        return 1
    if all(abs(w[h + i] + w[h - i]) <= eps for i in range(1, h + 1)):
        return -1
    return 0


@njit(cache=True)
def sample_noise(x, n):
    """The sample-to-sample noise of ``x[:n]``: ``mad_normal(numpy.diff(x[:n], 4)) /
    sqrt(70)``; 0 for fewer than five samples."""
    if n < 5:
        return 0.0
    d = x[:n].copy()
    for p in range(4):
        for i in range(n - 1 - p):
            d[i] = d[i + 1] - d[i]
    return mad_normal(d[:n - 4]) / math.sqrt(70.0)


@njit(cache=True)
def quiet_floor_median(x, parts):
    """The pooled normal-scaled MAD of ``x[a:b]`` about its own median, for the ``(a, b)`` rows
    of ``parts``; 0 without samples."""
    total = 0
    for k in range(parts.shape[0]):
        total += max(parts[k, 1] - parts[k, 0], 0)
    if total == 0:
        return 0.0
    q = np.empty(total)
    j = 0
    for k in range(parts.shape[0]):
        a, b = parts[k, 0], parts[k, 1]
        if b > a:
            m = median(x[a:b])
            for i in range(a, b):
                q[j] = x[i] - m
                j += 1
    return mad_normal(q)


@njit(cache=True)
def rms(x, parts, k0, k1):
    """The root mean square of ``x`` over the rows ``k0..k1 - 1`` of ``parts`` pooled
    (``sqrt(mean(q * q))`` of their concatenation ``q``, numpy's sum); NaN without samples."""
    total = 0
    for k in range(k0, k1):
        total += max(parts[k, 1] - parts[k, 0], 0)
    if total == 0:
        return NAN
    q2 = np.empty(total)
    j = 0
    for k in range(k0, k1):
        for i in range(parts[k, 0], parts[k, 1]):
            q2[j] = x[i] * x[i]
            j += 1
    return np.sqrt(pairwise_sum(q2, 0, total) / total)


# ---------------------------------------------------------------------------- the method's
@njit(cache=True)
def band_time(t, err, lo, hi, tol, margin, t0):
    """The settling time on ``[lo, hi)`` before its rounding: the first sample
    with ``err <= tol`` after the last one with ``err > tol + margin``, minus ``t0``; NaN if
    none."""
    limit = tol + margin
    start = lo
    for i in range(hi - 1, lo - 1, -1):
        if err[i] > limit:
            start = i + 1
            break
    for i in range(start, hi):
        if err[i] <= tol:
            return t[i] - t0
    return NAN


@njit(cache=True)
def crossing(t, mag, lo, hi, band, floor, t0, hysteresis, edge_s):
    """The rejection crossing of ``band`` by a smoothed |angle| on ``[lo, hi)`` before its
    rounding (``controllers.metrics``, "rejection"): after the last certain exit (beyond ``band
    + hysteresis floor``, not within ``edge_s`` of the window's end), the straight line through
    the samples down to ``max(band - hysteresis floor, band / 4)`` read at ``band``; NaN if
    never within the band."""
    if not band > 0:
        return NAN
    limit = band + hysteresis * floor
    t_edge = t[hi - 1] - edge_s
    start = lo
    for i in range(hi - 1, lo - 1, -1):
        if mag[i] > limit and t[i] <= t_edge:
            start = i + 1
            break
    first = -1
    for i in range(start, hi):
        if mag[i] <= band:
            first = i
            break
    if first < 0:
        return NAN
    low = band - hysteresis * floor
    if 0.25 * band > low:
        low = 0.25 * band
    end = hi - 1
    for i in range(start, hi):
        if mag[i] <= low:
            end = i
            break
    begin = start - 1 if start - 1 > lo else lo
    tc = t[first]
    if end - begin >= 2:
        b, a = fit_line(t, mag, begin, end + 1)
        if b < 0:
            tc = (band - a) / b
            if t[begin] > tc:
                tc = t[begin]
            if t[end] < tc:
                tc = t[end]
    return tc - t0


@njit(cache=True)
def _max_abs(x, lo, hi):
    m = abs(x[lo])
    for i in range(lo + 1, hi):
        if abs(x[i]) > m:
            m = abs(x[i])
    return m


@njit(cache=True)
def _smooth_windows(x, win, bank_w, bank_n, bank_sym, f, ext, out):
    for w in range(3):
        lo, hi = win[w, 0], win[w, 1]
        if hi > lo:
            k = w * N_FILTERS + f
            smooth_into(x, lo, hi, bank_w[k], bank_n[k], bank_sym[k], ext, out)


@njit(cache=True)
def record(t, v, a, n, win, quiet, t_step, t_stop, v_ref, tol, reject_band, bank_w, bank_n,
           bank_sym, smooth_velocity, smooth_angle, estimate, noise_free, hysteresis,
           reject_hysteresis, reject_window_s, out):
    """The raw numbers of one record ``t[:n], v[:n], a[:n]`` into ``out`` (``N_OUT``).

    ``win`` (3, 2) and ``quiet`` (3, 2) are the windows (rest, accelerating, stopping) and
    their quiet parts as index ranges; ``bank_*`` the smoothing filters per window and filter
    (:func:`smooth_into`); ``smooth_velocity``, ``smooth_angle`` and ``estimate`` whether the
    settings smooth a noisy velocity, a noisy angle, and estimate the rejection times."""
    for i in range(N_OUT):
        out[i] = NAN
    for key in (RISE, STOP, REJECT_ACCEL, REJECT_STOP):
        out[key + MODE] = 0.0
    ext = np.empty(n + bank_w.shape[1])
    # the velocity: raw if its noise is below noise_free of the band, else smoothed
    v_noisy = smooth_velocity and sample_noise(v, n) > noise_free * tol
    vs = v
    floor_v = 0.0
    if v_noisy:
        vs = np.empty(n)
        _smooth_windows(v, win, bank_w, bank_n, bank_sym, F_VEL, ext, vs)
        floor_v = quiet_floor_median(vs, quiet)
    margin = hysteresis * floor_v
    sign = math.copysign(1.0, v_ref)
    err = np.empty(n)
    for w in range(1, 3):
        t0, target, key = (t_step, v_ref, RISE) if w == 1 else (t_stop, 0.0, STOP)
        lo, hi = win[w, 0], win[w, 1]
        if hi == lo:
            continue
        for i in range(lo, hi):
            err[i] = abs(vs[i] - target)
        mid = band_time(t, err, lo, hi, tol, margin, t0)
        out[key + MODE] = 2.0 if v_noisy else 1.0
        out[key + MID] = mid
        if v_noisy and not math.isnan(mid):
            out[key + LOWER] = band_time(t, err, lo, hi, tol - floor_v, margin, t0)
            out[key + UPPER] = band_time(t, err, lo, hi, tol + floor_v, margin, t0)
            k = w * N_FILTERS + F_VEL_HALF
            smooth_into(v, lo, hi, bank_w[k], bank_n[k], bank_sym[k], ext, err)
            for i in range(lo, hi):
                err[i] = abs(err[i] - target)
            out[key + OTHER] = band_time(t, err, lo, hi, tol, margin, t0)
        if w == 1:
            top = vs[lo] * sign
            for i in range(lo + 1, hi):
                if vs[i] * sign > top:
                    top = vs[i] * sign
            over = top - abs(v_ref)
            out[OVERSHOOT] = 0.0 if 0.0 > over else over

    # the angle: peaks, and the rejection times against 1 % of each peak
    short = np.empty(n)
    if smooth_angle:
        _smooth_windows(a, win, bank_w, bank_n, bank_sym, F_ANGLE, ext, short)
    peaks = np.full(3, NAN)
    lowest = math.inf
    for w in (1, 2):
        lo, hi = win[w, 0], win[w, 1]
        if hi > lo:
            peaks[w] = _max_abs(short if smooth_angle else a, lo, hi)
            if peaks[w] > 0 and reject_band * peaks[w] < lowest:
                lowest = reject_band * peaks[w]
    a_noisy = (smooth_angle and lowest < math.inf
               and sample_noise(a, n) > noise_free * lowest)
    if not a_noisy:
        for w in (1, 2):
            if win[w, 1] > win[w, 0]:
                peaks[w] = _max_abs(a, win[w, 0], win[w, 1])
    est = a_noisy and estimate
    long, half = short, short
    floor0 = floor1 = calm = 0.0
    if est:
        long = np.empty(n)
        half = np.empty(n)
        _smooth_windows(a, win, bank_w, bank_n, bank_sym, F_REJECT, ext, long)
        _smooth_windows(a, win, bank_w, bank_n, bank_sym, F_REJECT_HALF, ext, half)
        floor0 = rms(long, quiet, 0, 3)
        floor1 = rms(half, quiet, 0, 3)
        floor0 = 0.0 if math.isnan(floor0) else floor0
        floor1 = 0.0 if math.isnan(floor1) else floor1
        calms = np.empty(3)
        nc = 0
        for w in range(3):
            r = rms(short, quiet, w, w + 1)
            if not math.isnan(r):
                calms[nc] = r
                nc += 1
        calm = median(calms[:nc])
        for i in range(n):
            long[i] = abs(long[i])
            half[i] = abs(half[i])
    for w in range(1, 3):
        t0, key, pk = (t_step, REJECT_ACCEL, PEAK_ACCEL) if w == 1 else (t_stop, REJECT_STOP,
                                                                         PEAK_STOP)
        lo, hi = win[w, 0], win[w, 1]
        if hi == lo:
            continue
        out[pk] = peaks[w]
        level = reject_band * peaks[w]
        if not est:  # noise-free or "direct": the definition on the raw samples
            for i in range(lo, hi):
                err[i] = abs(a[i])
            out[key + MODE] = 1.0
            out[key + MID] = band_time(t, err, lo, hi, level, 0.0, t0)
            continue
        qa, qb = quiet[w, 0], quiet[w, 1]
        if qb > qa:
            if median(np.abs(short[qa:qb])) > level + 3.0 * calm:
                continue  # the window's end is still disturbed (a limit cycle): never rejected
        mid = crossing(t, long, lo, hi, level, floor0, t0, reject_hysteresis,
                       reject_window_s / 2)
        out[key + MODE] = 2.0
        out[key + MID] = mid
        if not math.isnan(mid):
            out[key + LOWER] = crossing(t, long, lo, hi, level - floor0, floor0, t0,
                                        reject_hysteresis, reject_window_s / 2)
            out[key + UPPER] = crossing(t, long, lo, hi, level + floor0, floor0, t0,
                                        reject_hysteresis, reject_window_s / 2)
            out[key + OTHER] = crossing(t, half, lo, hi, level, floor1, t0, reject_hysteresis,
                                        reject_window_s / 4)


@njit(cache=True, parallel=True, nogil=True)
def records(t, V, A, rows, n, win, quiet, t_step, t_stop, v_ref, tol, reject_band, bank_w,
            bank_n, bank_sym, smooth_velocity, smooth_angle, estimate, noise_free, hysteresis,
            reject_hysteresis, reject_window_s, out):
    """The raw numbers of records ``rows`` of ``V``, ``A`` (each ``n`` samples long, on ``t``)
    into ``out`` (``len(rows)``, ``N_OUT``), over the cores; releases the GIL."""
    for j in prange(rows.shape[0]):
        r = rows[j]
        record(t, V[r], A[r], n, win, quiet, t_step, t_stop, v_ref, tol, reject_band, bank_w,
               bank_n, bank_sym, smooth_velocity, smooth_angle, estimate, noise_free,
               hysteresis, reject_hysteresis, reject_window_s, out[j])


@njit(cache=True, nogil=True)
def records_serial(t, V, A, rows, n, win, quiet, t_step, t_stop, v_ref, tol, reject_band,
                   bank_w, bank_n, bank_sym, smooth_velocity, smooth_angle, estimate,
                   noise_free, hysteresis, reject_hysteresis, reject_window_s, out):
    """:func:`records` on the calling thread alone (a few records, or beside a parallel
    batch). (A function of its own: numba's cache keeps one compiled form per function.)"""
    for j in range(rows.shape[0]):
        r = rows[j]
        record(t, V[r], A[r], n, win, quiet, t_step, t_stop, v_ref, tol, reject_band, bank_w,
               bank_n, bank_sym, smooth_velocity, smooth_angle, estimate, noise_free,
               hysteresis, reject_hysteresis, reject_window_s, out[j])
