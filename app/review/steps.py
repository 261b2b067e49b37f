"""The step test in a run's references: where the thesis's ``0 -> v -> 0`` velocity step is.

:func:`find_step` is what ``rada compare`` computes its metrics on and what ``rada review`` of
several runs lines them up by; it needs nothing but numpy, so a viewer can use it without
importing the controllers (:func:`step_test_metrics`, the metrics of the step found, imports
them when called).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rada_model.names import AXIS_COLUMNS, Output

ZERO_REF = 1e-6
"""A velocity reference with ``|v| <= ZERO_REF`` [m/s] counts as zero for the step detection."""
STEP_FLAT = 1e-6
"""Relative (and absolute, m/s) tolerance for a step's reference to count as constant."""


@dataclass(frozen=True)
class StepTest:
    """A velocity step found in a log's references (the thesis's 0 -> v -> 0 test).

    Attributes
    ----------
    axis : str
        'x' or 'y'.
    v_ref : float
        The step size [m/s].
    t_step, t_stop : float
        Session times (``t - t0``) of the step and of the return to 0 [s].
    t_end : float
        End of the metrics window: the next time a velocity reference leaves 0, or the end of
        the log [s].
    k_step, k_stop, k_end : int
        The matching row indices (``k_end`` is exclusive).
    """

    axis: str
    v_ref: float
    t_step: float
    t_stop: float
    t_end: float
    k_step: int
    k_stop: int
    k_end: int

    def to_json(self) -> dict:
        return {"axis": self.axis, "v_ref_mps": self.v_ref, "t_step_s": self.t_step,
                "t_stop_s": self.t_stop, "t_end_s": self.t_end}


def find_step(refs: np.ndarray, sim_time: np.ndarray) -> tuple[StepTest | None, list[str]]:
    """The first velocity step 0 -> v -> 0 in ``refs``, on either axis.

    A step is a row where the axis's velocity reference leaves 0 (``|v| > ZERO_REF``) after at
    least one zero row, stays at that value (within :data:`STEP_FLAT`) and returns to 0. Its
    metrics window ends where a velocity reference next leaves 0 (or at the end of the log).

    Parameters
    ----------
    refs : (N, 5) array
        References, ``REF_NAMES`` order.
    sim_time : (N,) array
        Session time of each row [s].

    Returns
    -------
    step : StepTest or None
    notes : list of str
        Why no step was found, or what else the references do.
    """
    refs = np.asarray(refs, dtype=float)
    n = refs.shape[0]
    moving = np.abs(refs[:, [Output.XDOT, Output.YDOT]]) > ZERO_REF
    found: list[StepTest] = []
    reasons: list[str] = []
    for axis, (vcol, _) in AXIS_COLUMNS.items():
        r = refs[:, vcol]
        nz = np.abs(r) > ZERO_REF
        if not nz.any():
            continue
        starts = np.flatnonzero(nz[1:] & ~nz[:-1]) + 1
        if starts.size == 0:
            reasons.append(f"the {axis} velocity reference is non-zero from the first row")
            continue
        i = int(starts[0])
        after = np.flatnonzero(~nz[i:])
        if after.size == 0:
            reasons.append(f"the {axis} velocity reference leaves 0 at {sim_time[i]:.3f} s "
                           "and never returns")
            continue
        j = i + int(after[0])
        v = float(r[i])
        if np.max(np.abs(r[i:j] - v)) > STEP_FLAT * (1.0 + abs(v)):
            reasons.append(f"the {axis} velocity reference varies between {sim_time[i]:.3f} s "
                           f"and {sim_time[j]:.3f} s: not a step")
            continue
        later = np.flatnonzero(moving[j:].any(axis=1))
        k_end = j + int(later[0]) if later.size else n
        t_end = float(sim_time[k_end]) if k_end < n else float(sim_time[-1])
        found.append(StepTest(axis, v, float(sim_time[i]), float(sim_time[j]), t_end, i, j,
                              k_end))
    if not found:
        if not reasons:
            reasons.append("no velocity reference leaves 0")
        return None, reasons
    step = min(found, key=lambda s: s.k_step)
    notes = []
    other = "y" if step.axis == "x" else "x"
    ocol = AXIS_COLUMNS[other][0]
    if np.any(np.abs(refs[step.k_step:step.k_stop, ocol]) > ZERO_REF):
        notes.append(f"the {other} velocity reference is non-zero during the {step.axis} step")
    if step.k_end < n:
        notes.append(f"the metrics window ends at {step.t_end:.3f} s, where a velocity "
                     "reference leaves 0 again")
    return step, notes


def step_test_metrics(sim_time: np.ndarray, y: np.ndarray, step: StepTest) -> dict:
    """The step metrics of ``step`` (on the axis it is on) over its window: from the log's
    start to the step's end (``step.k_end``)."""
    from controllers.metrics import step_metrics
    vcol, acol = AXIS_COLUMNS[step.axis]
    w = slice(0, step.k_end)
    return step_metrics(sim_time[w], y[w, vcol], y[w, acol], step.t_step, step.t_stop,
                        step.v_ref)
