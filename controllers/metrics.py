"""Step-test metrics of thesis chapter 5.5.2, from time series of velocity and mast angle.

For a step of the velocity reference to ``v_ref`` at ``t_step`` and back to 0 at ``t_stop``:

* ``rise_s``: from the step until the velocity enters and stays within 5 % of v_ref (until the stop);
* ``stop_s``: from the stop until |velocity| stays within 5 % of v_ref;
* ``overshoot_mps``: the largest velocity above v_ref before the stop (0 if none);
* ``peak_accel_deg``, ``peak_stop_deg``: the largest |angle| (pitch for x, roll for y) after the
  step (before the stop) and after the stop;
* ``reject_accel_s``, ``reject_stop_s``: from the step (the stop) until the angle stays within
  1 % of that peak (the disturbance rejection time of 5.5.2).

A metric whose condition is never met within the record is ``None``. Angles are in degrees here
(the user's edge); inputs are SI.
"""

from __future__ import annotations

import math

import numpy as np

METRIC_KEYS = ("rise_s", "stop_s", "overshoot_mps", "peak_accel_deg", "peak_stop_deg",
               "reject_accel_s", "reject_stop_s")


def _settle_time(t: np.ndarray, inside: np.ndarray, t0: float) -> float | None:
    """Time from t0 until ``inside`` holds from then to the end of the window."""
    if inside.size == 0 or not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    first = 0 if outside.size == 0 else outside[-1] + 1
    return round(float(t[first] - t0), 9)  # times are whole samples: 0.17, not 0.16999999999999993


def step_metrics(t, velocity, angle, t_step: float, t_stop: float, v_ref: float,
                 band: float = 0.05, reject_band: float = 0.01) -> dict:
    """The metrics above (see module docstring). ``velocity`` [m/s], ``angle`` [rad]."""
    t = np.asarray(t, dtype=float)
    v = np.asarray(velocity, dtype=float)
    ang = np.abs(np.asarray(angle, dtype=float))
    if not (t.shape == v.shape == ang.shape) or t.ndim != 1:
        raise ValueError("time, velocity and angle must be 1-D arrays of one length")
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(ang))):
        raise ValueError("velocity and angle must be finite")
    tol = band * abs(v_ref)
    acc = (t >= t_step) & (t < t_stop)
    stop = t >= t_stop
    out: dict[str, float | None] = dict.fromkeys(METRIC_KEYS)
    if acc.any():
        out["rise_s"] = _settle_time(t[acc], np.abs(v[acc] - v_ref) <= tol, t_step)
        over = (np.max(v[acc] * math.copysign(1.0, v_ref)) - abs(v_ref))
        out["overshoot_mps"] = float(max(over, 0.0))
        peak = float(np.max(ang[acc]))
        out["peak_accel_deg"] = math.degrees(peak)
        out["reject_accel_s"] = _settle_time(t[acc], ang[acc] <= reject_band * peak, t_step)
    if stop.any():
        out["stop_s"] = _settle_time(t[stop], np.abs(v[stop]) <= tol, t_stop)
        peak = float(np.max(ang[stop]))
        out["peak_stop_deg"] = math.degrees(peak)
        out["reject_stop_s"] = _settle_time(t[stop], ang[stop] <= reject_band * peak, t_stop)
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
