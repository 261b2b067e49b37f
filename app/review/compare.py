"""``rada compare LOG``: the real robot against the nonlinear simulation (thesis 5.5.1, offline).

The thesis validates its model by driving the simulation with the references the robot
followed and the battery voltages it reported, and comparing the two responses (procedure
5.5.1). This module does that for a finished run:

1. ``app.review.logs.load_log`` reads the robot's run, either the console's own capture (an
   ``.rrd`` that ``rada hardware --record`` wrote) or a CSV written by the robot's logger
   (columns in ``docs/compare.md``), into a ``RobotLog`` on a 10 ms grid;
2. :func:`compare` runs the shadow simulation (a :class:`controllers.closed_loop.ClosedLoop`) one
   period per row with the log's references and batteries, writes both into one hardware-mode
   ``.rrd`` (``/real`` from the log, ``/sim`` from the simulation), finds the thesis's step test in
   the references and computes :func:`controllers.metrics.step_metrics` for both, plus the RMS
   difference of every output;
3. :func:`add_arguments` / :func:`run_from_args` are the ``rada compare`` sub-command: a
   side-by-side table, or JSON with ``--json``.

Alignment: row ``k`` of a log is one controller period: the measurement ``y_k`` at ``t_k``, the
references in force and the commands computed from ``y_k``, the batteries during the period
(what the telemetry packet of that period carries, and how
:func:`controllers.steptest.run_step_test` stores its rows). The simulated row ``k`` is the
same: the shadow's measurement before its ``k``-th step and the commands of that step. So a log
of the simulator itself compares exactly equal to it.

Every bad input is a ``ValueError`` whose message names the problem (the file, the row, the
column); the command prints it as one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.review.logs import RobotLog, load_log, same_file, with_mocap_positions
from controllers import registry
from controllers.closed_loop import frozen
from controllers.metrics import METRIC_UNITS
from controllers.steptest import AXIS_COLUMNS
from rada_model.names import OUTPUT_NAMES, Output

ZERO_REF = 1e-6
"""A velocity reference with ``|v| <= ZERO_REF`` [m/s] counts as zero for the step detection."""
STEP_FLAT = 1e-6
"""Relative (and absolute, m/s) tolerance for a step's reference to count as constant."""
RMS_KEYS = tuple(n + ("_deg" if i <= Output.PSI else "_mps") for i, n in enumerate(OUTPUT_NAMES))
"""Keys of :attr:`CompareResult.rms`: angles in degrees, velocities in m/s (as the metrics)."""


# ---------------------------------------------------------------------------- the step test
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


def _metrics(sim_time: np.ndarray, y: np.ndarray, step: StepTest) -> dict:
    from controllers.metrics import step_metrics
    vcol, acol = AXIS_COLUMNS[step.axis]
    w = slice(0, step.k_end)
    return step_metrics(sim_time[w], y[w, vcol], y[w, acol], step.t_step, step.t_stop,
                        step.v_ref)


def rms_difference(real_y: np.ndarray, sim_y: np.ndarray) -> dict[str, float]:
    """RMS of ``real - sim`` per output over all rows (:data:`RMS_KEYS`: deg, m/s)."""
    d = np.asarray(real_y, dtype=float) - np.asarray(sim_y, dtype=float)
    rms = np.sqrt(np.mean(d * d, axis=0))
    out = {}
    for i, key in enumerate(RMS_KEYS):
        out[key] = float(math.degrees(rms[i]) if i <= Output.PSI else rms[i])
    return out


# ---------------------------------------------------------------------------- compare
@dataclass(frozen=True, eq=False)
class CompareResult:
    """The outcome of :func:`compare`.

    Attributes
    ----------
    log : RobotLog
        The real run.
    sim : RobotLog
        The simulated run on the same rows (same ``t``, references and batteries; ``y``,
        ``positions``, ``U``, ``motors`` are the shadow simulation's).
    sim_states : (N, 18) ndarray
        The simulator's full state per row (``STATE_NAMES``).
    sim_status : str
        'ok', or why the simulation stopped (e.g. fallen).
    controller, params : str
        The controller the simulation ran and its parameter set.
    step : StepTest or None
        The step test found in the references.
    real_metrics, sim_metrics, difference : dict or None
        :data:`controllers.metrics.METRIC_KEYS` of the real and simulated run and
        ``real - sim`` (``None`` where a metric is); ``None`` without a step.
    rms : dict
        RMS of ``real - sim`` per output (:data:`RMS_KEYS`).
    fit : dict
        :func:`controllers.metrics.fit_percent` of the simulation per output
        (``OUTPUT_NAMES``; ``None`` where undefined, e.g. a constant output).
    profile : str or None
        The simulated plant's profile (``None``: the model ``params`` itself).
    out : str or None
        The ``.rrd`` written.
    rows_logged : dict
        Rows confirmed in the ``.rrd`` per source ('real', 'sim', 'ref').
    recording : str
        The recorder's final status line.
    recording_failed : bool
    notes : tuple of str
    """

    log: RobotLog
    sim: RobotLog
    sim_states: np.ndarray
    sim_status: str
    controller: str
    params: str
    step: StepTest | None
    real_metrics: dict | None
    sim_metrics: dict | None
    difference: dict | None
    rms: dict
    out: str | None
    fit: dict = field(default_factory=dict)
    profile: str | None = None
    rows_logged: dict = field(default_factory=dict)
    recording: str = ""
    recording_failed: bool = False
    notes: tuple[str, ...] = ()

    def to_json(self) -> dict:
        """The ``--json`` object (``null`` for metrics that are ``None``)."""
        return {"log": self.log.source, "out": self.out, "controller": self.controller,
                "params": self.params, "axis": self.step.axis if self.step else None,
                "step": self.step.to_json() if self.step else None,
                "real": self.real_metrics, "sim": self.sim_metrics,
                "difference": self.difference, "rms": self.rms,
                "fit_percent": dict(self.fit), "profile": self.profile, "rows": self.log.n,
                "duration_s": self.log.duration, "resampled": self.log.resampled,
                "sim_status": self.sim_status, "rows_logged": dict(self.rows_logged),
                "recording": self.recording, "notes": list(self.notes)}


def compare(log: RobotLog, params, controller: str | None = None,
            out_rrd: str | os.PathLike | None = None, plant=None) -> CompareResult:
    """Run the shadow simulation on ``log``'s references and batteries and compare.

    One shadow period (:class:`controllers.closed_loop.ClosedLoop`) per row. If ``out_rrd`` is
    given, a hardware-mode recording is written with ``/real`` from the log (``sim_time = t - t0``,
    ``robot_time = t``), ``/sim`` from the simulation, ``/ref`` the references, the controller on
    ``/events`` and the metric tables (``real ...``, ``sim ...``, ``rms real - sim``) on
    ``/metrics``.

    Parameters
    ----------
    log : RobotLog
    params : rada_model.parameters.Params
        The model to simulate (the thesis's: ``parameter_set("table-4.5")``).
    controller : str, optional
        The controller to simulate (default: the log's).
    out_rrd : str or PathLike, optional
        The ``.rrd`` to write (overwritten).
    plant : rada_model.profiles.Profile, optional
        The simulated plant (its parameters and camera); default ``params`` itself. The
        controller is designed on ``params`` either way.

    Returns
    -------
    CompareResult

    Raises
    ------
    ValueError
        Unknown controller, or an ``out_rrd`` that cannot be written.
    """
    from app.record.writer import open_recorder
    from app.snapshot import Snapshot
    from controllers.closed_loop import ClosedLoop, Sample
    from controllers.metrics import fit_percent
    from rada_model.simulator import CameraConfig, Simulator

    ctrl = controller or log.controller
    registry.info(ctrl, "shadow")
    true = plant.params if plant is not None else params
    camera = plant.camera if plant is not None else CameraConfig()
    shadow = ClosedLoop(registry.build(ctrl, params, role="shadow"), Simulator(true,
                                                                               camera=camera))
    n = log.n
    st = log.sim_time
    sy, sp, su, sm = np.empty((n, 5)), np.empty((n, 2)), np.empty((n, 5)), np.empty((n, 8))
    sb = np.empty((n, 2))
    states = np.empty((n, shadow.plant.state.shape[0]))
    notes = list(log.notes)
    status, fell_at = "ok", None
    rec = None
    if out_rrd is not None:
        rec = open_recorder(os.fspath(out_rrd), "hardware", params,
                            recording_name=f"compare {Path(log.source).name or 'log'}")
    try:
        message = (f"rada compare: /real = {log.source or 'log'}, /sim = shadow simulation "
                   f"({params.name}, {ctrl})")
        for k in range(n):
            sim = shadow.step(log.refs[k], log.batteries[k])
            sy[k], sp[k], su[k], sm[k] = sim.y, sim.positions, sim.U, sim.motors
            sb[k], states[k] = sim.batteries, sim.state
            if sim.status != "ok" and fell_at is None:
                status, fell_at = sim.status, float(st[k])
            if rec is not None:
                bat = log.batteries[k]
                real = Sample(t=float(log.t[k]), y=log.y[k], positions=log.positions[k],
                              U=log.U[k], motors=log.motors[k],
                              batteries=bat if np.all(np.isfinite(bat)) else None)
                rec.log_snapshot(Snapshot(k=k, t=float(st[k]), mode="hardware", controller=ctrl,
                                          refs=frozen(log.refs[k]), main=real, shadow=sim,
                                          robot_time=float(log.t[k]), message=message))
        if fell_at is not None:
            notes.append(f"the simulation stopped ({status}) at {fell_at:.3f} s")
        step, step_notes = find_step(log.refs, st)
        if step is None:
            notes.append("no step test found in the references: " + "; ".join(step_notes))
            real_m = sim_m = diff = None
        else:
            notes.extend(step_notes)
            real_m = _metrics(st, log.y, step)
            sim_m = _metrics(st, sy, step)
            diff = {k: (None if real_m[k] is None or sim_m[k] is None
                        else float(real_m[k] - sim_m[k])) for k in real_m}
        rms = rms_difference(log.y, sy)
        fits = fit_percent(log.y, sy)
        fit = {n: (float(v) if np.isfinite(v) else None) for n, v in zip(OUTPUT_NAMES, fits)}
        if rec is not None:
            if step is not None:
                tag = f"{ctrl} {step.axis}"
                rec.log_metrics(f"real {tag}", real_m)
                rec.log_metrics(f"sim {tag}", sim_m)
            rec.log_metrics("rms real - sim", rms)
    finally:
        if rec is not None:
            rec.close()
    sim_log = RobotLog(t=log.t, y=frozen(sy), positions=frozen(sp), refs=log.refs,
                       batteries=frozen(sb), U=frozen(su), motors=frozen(sm),
                       controller=ctrl,
                       controller_from_log=False, source=f"simulation ({params.name})")
    if rec is not None and rec.failed:
        notes.append(f"the recording failed: {rec.status}")
    return CompareResult(log=log, sim=sim_log, sim_states=frozen(states), sim_status=status,
                         controller=ctrl, params=params.name, step=step, real_metrics=real_m,
                         sim_metrics=sim_m, difference=diff, rms=rms, fit=fit,
                         profile=plant.name if plant is not None else None,
                         out=None if out_rrd is None else os.fspath(out_rrd),
                         rows_logged=dict(rec.rows_logged) if rec is not None else {},
                         recording=rec.status if rec is not None else "",
                         recording_failed=bool(rec is not None and rec.failed),
                         notes=tuple(notes))


# ---------------------------------------------------------------------------- command line
def default_out(log_path: str | os.PathLike) -> str:
    """``LOG`` with its suffix replaced by ``.compare.rrd``."""
    return os.fspath(Path(log_path).with_suffix(".compare.rrd"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``rada compare`` arguments to ``parser``.

    ``LOG``, ``--out FILE.rrd``, ``--controller``, ``--params``, ``--profile``, ``--positions``,
    ``--json``.
    """
    from app.plants import add_profile_argument
    from rada_model.parameter_sets import PARAM_SETS
    parser.add_argument("log", metavar="LOG",
                        help="the robot's run: FILE.rrd (rada hardware --record) or FILE.csv "
                             "(columns in docs/compare.md)")
    parser.add_argument("--out", metavar="FILE.rrd",
                        help="the comparison recording (default: LOG with suffix .compare.rrd)")
    parser.add_argument("--controller", choices=registry.names("shadow"), default=None,
                        help="controller to simulate (default: the log's, else lqg)")
    parser.add_argument("--params", choices=PARAM_SETS, default="table-4.5",
                        help="the model to simulate (default table-4.5, the thesis's)")
    parser.add_argument("--positions", choices=("real", "mocap"), default="real",
                        help="where the robot's positions come from: its telemetry (real), or "
                             "the motion-capture poses recorded beside it (mocap; a recording "
                             "of rada hardware --mocap)")
    add_profile_argument(parser, help="the simulated plant (ideal, reality or a profile "
                         "FILE.toml, docs/profiles.md; default the --params model itself); the "
                         "controller is still designed on --params")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _fmt(v, width: int = 11) -> str:
    if v is None:
        return "never".rjust(width)
    return f"{v:.4g}".rjust(width) if abs(v) < 1e-3 and v != 0 else f"{v:.3f}".rjust(width)


def format_result(res: CompareResult) -> str:
    """The readable report: a metric | real | simulated | real - sim table, RMS, notes."""
    log = res.log
    if res.controller != log.controller:
        src = "--controller"
    else:
        src = "from the log" if log.controller_from_log else "default"
    plant = f" flying the plant {res.profile}" if res.profile else ""
    lines = [f"RADA compare: {log.source} ({log.n} rows, {log.duration:.2f} s"
             f"{', resampled' if log.resampled else ''}) against the model {res.params}{plant}, "
             f"controller {res.controller} ({src}); simulation {res.sim_status}", ""]
    if res.step is not None:
        s = res.step
        lines.append(f"step test: {s.axis} axis, 0 -> {s.v_ref:.3f} m/s at {s.t_step:.3f} s, "
                     f"back to 0 at {s.t_stop:.3f} s (window to {s.t_end:.3f} s)")
        lines.append("")
        lines.append(f"  {'metric':<16}{'real':>11}{'simulated':>11}{'real - sim':>11}  unit")
        for k in res.real_metrics:
            lines.append(f"  {k:<16}{_fmt(res.real_metrics[k])}{_fmt(res.sim_metrics[k])}"
                         f"{_fmt(res.difference[k])}  {METRIC_UNITS.get(k, '')}")
    else:
        lines.append("step test: none found")
    lines += ["", "  RMS real - sim over the whole log, and the simulation's fit:"]
    for (k, v), f in zip(res.rms.items(), res.fit.values() if res.fit else [None] * 5):
        name, unit = k.rsplit("_", 1)
        fit = "" if f is None else f"   fit {f:6.1f} %"
        lines.append(f"  {name:<16}{v:>11.4g}  {'deg' if unit == 'deg' else 'm/s'}{fit}")
    if res.notes:
        lines += [""] + [f"  note: {n}" for n in res.notes]
    if res.out is not None:
        lines += ["", f"recording: {res.out} ({res.recording}); view with: rerun {res.out}"]
    return "\n".join(lines)


def run_from_args(args: argparse.Namespace) -> int:
    """Run ``rada compare`` from parsed arguments: print the report, write the ``.rrd``.

    Returns
    -------
    int
        0 on success, 1 if the recording failed, 2 on bad input (one line on stderr).
    """
    from app.plants import plant_profile
    from rada_model.parameter_sets import parameter_set
    out = args.out or default_out(args.log)  # errors: app.cli.main makes them one line
    if os.path.exists(args.log) and same_file(out, args.log):
        raise ValueError(f"--out {out} is the log itself; choose another file")
    params = parameter_set(args.params)
    plant = plant_profile(args.profile)
    log = load_log(args.log)
    if getattr(args, "positions", "real") == "mocap":
        log = with_mocap_positions(log, args.log)
    res = compare(log, params, args.controller, out, plant=plant)
    if args.json:
        print(json.dumps(res.to_json(), allow_nan=False))
    else:
        print(format_result(res))
    if res.recording_failed:
        print(f"rada: error: {res.recording}", file=sys.stderr)
        return 1
    return 0
