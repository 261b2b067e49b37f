"""``rada compare LOG``: the real robot against the nonlinear simulation (thesis 5.5.1, offline).

The thesis validates its model by driving the simulation with the references the robot followed and
the battery voltages it reported, and comparing the two responses (procedure 5.5.1). This module
does that for a finished run: ``app.review.logs.load_log`` reads the run (an ``.rrd`` of ``rada
hardware --record``, or a CSV of the robot's logger, ``docs/compare.md``) onto a 10 ms grid;
:func:`compare` runs the shadow simulation one period per row with the log's references and
batteries, writes both into one hardware-mode ``.rrd`` (with ``--out``), finds the thesis's step
test in the references and computes the step metrics of both and the RMS difference of every output;
:func:`add_arguments` / :func:`run` are the command. A log of the simulator itself compares exactly
equal to it (the alignment: :func:`compare`). Every bad input is a ``ValueError`` whose message
names the file, the row, the column.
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

from app.numfmt import fixed, readable
from app.review.logs import RobotLog, load_log, same_file, with_mocap_positions
from app.review.steps import STEP_FLAT, ZERO_REF, StepTest, find_step, step_test_metrics  # noqa: F401 - re-exported
from controllers import registry
from controllers.metrics import METRIC_KEYS, METRIC_UNITS
from controllers.sample import frozen
from rada_model.names import OUTPUT_NAMES, Output

RMS_KEYS = tuple(n + ("_deg" if i <= Output.PSI else "_mps") for i, n in enumerate(OUTPUT_NAMES))
"""Keys of :attr:`CompareResult.rms`: angles in degrees, velocities in m/s (as the metrics)."""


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
        :data:`controllers.metrics.METRIC_KEYS` of the real and simulated run (with their
        uncertainties, ``UNCERTAINTY_KEYS``) and ``real - sim`` of the metrics (``None``
        where a metric is); ``None`` without a step.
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
            out_rrd: str | os.PathLike | None = None, plant=None,
            preview: int | None = None) -> CompareResult:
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
    preview : int, optional
        ``lqg-preview``'s N (default ``controllers.registry.DEFAULT_PREVIEW``; the telemetry
        names the controller, not its N); the other controllers ignore it.

    Returns
    -------
    CompareResult

    Raises
    ------
    ValueError
        Unknown controller, or an ``out_rrd`` that cannot be written.

    Notes
    -----
    Alignment: row ``k`` of a log is one controller period: the measurement ``y_k`` at ``t_k``, the
    references in force and the commands computed from ``y_k``, the batteries during the period
    (what the telemetry packet of that period carries, and how
    :func:`controllers.steptest.run_step_test` stores its rows). The simulated row ``k`` is the
    same: the shadow's measurement before its ``k``-th step and the commands of that step. So a log
    of the simulator itself compares exactly equal to it.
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
    shadow = ClosedLoop(registry.build(ctrl, params, role="shadow", preview=preview),
                        Simulator(true, camera=camera))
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
            real_m = step_test_metrics(st, log.y, step)
            sim_m = step_test_metrics(st, sy, step)
            diff = {k: (None if real_m[k] is None or sim_m[k] is None
                        else float(real_m[k] - sim_m[k])) for k in METRIC_KEYS}
        rms = rms_difference(log.y, sy)
        fits = fit_percent(log.y, sy)
        fit = {n: (float(v) if np.isfinite(v) else None)
               for n, v in zip(OUTPUT_NAMES, fits, strict=False)}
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
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``rada compare`` arguments to ``parser``.

    ``LOG...``, ``--label``, ``--out FILE.rrd``, ``--controller``, ``--preview``, ``--params``,
    ``--profile``, ``--positions``, ``--plot FILE.png|FILE.svg``, ``--plot-size``,
    ``--plot-dpi``, ``--json``.
    """
    from app import argtypes
    from app.plants import add_profile_argument
    from app.review.plot import DEFAULT_DPI, DEFAULT_SIZE_IN
    from rada_model.parameter_sets import PARAM_SETS
    parser.add_argument("log", metavar="LOG", nargs="+",
                        type=argtypes.RecordingsArg("log", csv=True),
                        help="the robot's run: FILE.rrd (rada hardware --record) or FILE.csv "
                             "(columns in docs/compare.md); several: each run's metrics side "
                             "by side")
    parser.add_argument("--label", metavar="NAME", action="append", default=None,
                        help="several logs: a run's name (once per log, in order; default: "
                             "each file's stem)")
    parser.add_argument("--out", metavar="FILE.rrd", action="append", default=None,
                        type=argtypes.output_file("recording"),
                        help="also write the comparison recording (robot and simulation side "
                             "by side, for rada review); with several logs, once per log in "
                             "their order; none is written without it")
    parser.add_argument("--controller", choices=registry.names("shadow"), default=None,
                        help="controller to simulate (default: the log's, else lqg)")
    from app.experiment_args import add_preview_argument
    add_preview_argument(parser)  # the N the log's lqg-preview flew (the telemetry: code 5)
    parser.add_argument("--params", choices=PARAM_SETS, default="table-4.5",
                        help="the model to simulate (default table-4.5, the thesis's)")
    parser.add_argument("--positions", choices=("real", "mocap"), default="real",
                        help="where the robot's positions come from: its telemetry (real), or "
                             "the motion-capture poses recorded beside it (mocap; a recording "
                             "of rada hardware --mocap)")
    add_profile_argument(parser, help="the simulated plant (ideal, reality or a profile "
                         "FILE.toml, docs/profiles.md; default the --params model itself); the "
                         "controller is still designed on --params")
    parser.add_argument("--plot", metavar="FILE.png|FILE.svg", type=argtypes.output_file("figure"),
                        help="also draw the report figure: velocity and reference, pendulum "
                             "angle, real against simulated, one column per axis")
    parser.add_argument("--plot-size", metavar="WxH", default=None,
                        help=f"the figure's size in inches (default "
                             f"{DEFAULT_SIZE_IN[0]:g}x{DEFAULT_SIZE_IN[1]:g})")
    parser.add_argument("--plot-dpi", type=int, default=DEFAULT_DPI, metavar="N",
                        help=f"PNG pixels per inch (default {DEFAULT_DPI}; a PNG is W*N x H*N "
                             "pixels, an SVG 72 pt per inch)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")



def _fmt(v, width: int = 11) -> str:
    """A metric in a column: three decimals, or four significant digits for a small one, never
    ``-0.000`` or an e-notation (``app.numfmt``)."""
    if v is None:
        return "never".rjust(width)
    if v != 0 and abs(v) < 1e-3:
        return readable(v, 4, sep=" ").rjust(width)
    return fixed(v, 3, sep=" ").rjust(width)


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
                         f"{_fmt(res.difference.get(k))}  {METRIC_UNITS.get(k, 's')}")
    else:
        lines.append("step test: none found")
    lines += ["", "  RMS real - sim over the whole log, and the simulation's fit:"]
    fits = res.fit.values() if res.fit else [None] * 5
    for (k, v), f in zip(res.rms.items(), fits, strict=False):
        name, unit = k.rsplit("_", 1)
        fit = "" if f is None else f"   fit {fixed(f, 1, sep=' '):>6} %"
        lines.append(f"  {name:<16}{readable(v, 4, sep=' '):>11}  "
                     f"{'deg' if unit == 'deg' else 'm/s'}{fit}")
    if res.notes:
        lines += [""] + [f"  note: {n}" for n in res.notes]
    if res.out is not None:
        lines += ["", f"recording: {res.out} ({res.recording}); view with: rada review "
                      f"{res.out}"]
    return "\n".join(lines)


def format_runs(labels: list[str], results: list[CompareResult]) -> str:
    """The readable report of several runs: one table with each run's real and simulated
    metrics side by side, then each run's RMS, fit and notes."""
    lines = [f"RADA compare: {len(results)} runs against the model {results[0].params}, "
             "side by side", ""]
    for label, res in zip(labels, results, strict=False):
        s = res.step
        what = (f"{s.axis} axis, 0 -> {s.v_ref:.3f} m/s at {s.t_step:.3f} s" if s is not None
                else "no step test found")
        lines.append(f"  {label}: {res.log.source} ({res.log.n} rows, controller "
                     f"{res.controller}, simulation {res.sim_status}); step: {what}")
    width = max(11, *(len(f"{label} real") + 1 for label in labels))
    head = "".join(f"{label + ' real':>{width}}{label + ' sim':>{width}}" for label in labels)
    lines += ["", f"  {'metric':<16}{head}  unit"]
    keys = next((list(r.real_metrics) for r in results if r.real_metrics), [])
    for k in keys:
        row = ""
        for res in results:
            for m in (res.real_metrics, res.sim_metrics):
                row += _fmt(None if m is None else m[k], width) if m else "-".rjust(width)
        lines.append(f"  {k:<16}{row}  {METRIC_UNITS.get(k, 's')}")
    lines += ["", "  RMS real - sim over the whole log:"]
    for key in RMS_KEYS:
        name, unit = key.rsplit("_", 1)
        vals = "".join(f"{readable(res.rms[key], 4, sep=' '):>{width}}" for res in results)
        lines.append(f"  {name:<16}{vals}  {'deg' if unit == 'deg' else 'm/s'}")
    for label, res in zip(labels, results, strict=False):
        lines += [f"  note ({label}): {n}" for n in res.notes]
        if res.out is not None:
            lines.append(f"  recording ({label}): {res.out} ({res.recording})")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run ``rada compare`` from parsed arguments: print the report, write the ``.rrd`` with
    ``--out`` (and the figure with ``--plot``).

    One log prints its report (or ``--json``: :meth:`CompareResult.to_json`). Several print
    their metrics side by side (``--json``: ``{"runs": [{"label", "file", ...}, ...]}``, each
    run's entry the single-log object plus its label and file); with ``--out`` once per log,
    each run's recording is written.

    Returns
    -------
    int
        0 on success, 1 if a recording failed, 2 on bad input (one line on stderr).
    """
    from app.plants import plant_profile
    from app.review.plot import check_target, parse_size, plot_comparison
    from app.review.runs import run_labels
    from rada_model.parameter_sets import parameter_set
    logs = [args.log] if isinstance(args.log, str) else list(args.log)
    given = [args.out] if isinstance(args.out, str) else list(args.out or [])
    if given and len(given) != len(logs):
        raise ValueError(f"--out: once per log ({len(logs)} log{'s' if len(logs) > 1 else ''}, "
                         f"{len(given)} --out)")
    labels = run_labels([[log] for log in logs], getattr(args, "label", None))
    outs = given or [None] * len(logs)  # no recording unless asked for
    if len({os.path.abspath(o) for o in given}) != len(given):
        raise ValueError("--out: the same file twice")
    for out in given:
        for log in logs:
            if os.path.exists(log) and same_file(out, log):
                raise ValueError(f"--out {out} is the log itself; choose another file")
    plot = getattr(args, "plot", None)
    size = parse_size(args.plot_size) if getattr(args, "plot_size", None) else None
    dpi = getattr(args, "plot_dpi", None)
    if plot is not None:
        check_target(plot)
        if dpi is not None and not 10 <= dpi <= 1200:
            raise ValueError(f"--plot-dpi {dpi}: expected 10..1200")
        for f in logs + given:
            if os.path.exists(f) and same_file(plot, f):
                raise ValueError(f"--plot {plot} is {f}, an input or the recording; choose "
                                 "another file")
    params = parameter_set(args.params)
    plant = plant_profile(args.profile)
    loaded = []
    for log_path in logs:  # every log read before any simulation runs
        log = load_log(log_path)
        if getattr(args, "positions", "real") == "mocap":
            log = with_mocap_positions(log, log_path)
        loaded.append(log)
    steps = [find_step(log.refs, log.sim_time)[0] for log in loaded]
    if len({s.axis for s in steps if s is not None}) > 1:  # before anything is written
        which = ", ".join(f"{label}: {s.axis if s else 'none'}"
                          for label, s in zip(labels, steps, strict=False))
        raise ValueError(f"the runs have no common signal: their step tests are on different "
                         f"axes ({which})")
    results = [compare(log, params, args.controller, out, plant=plant, preview=args.preview)
               for log, out in zip(loaded, outs, strict=False)]
    if plot is not None:
        from app.review.plot import DEFAULT_DPI, DEFAULT_SIZE_IN
        plot_comparison(results, labels, plot, size or DEFAULT_SIZE_IN, dpi or DEFAULT_DPI)
    if len(results) == 1:
        res = results[0]
        parts = []
        if logs[0].lower().endswith(".rrd"):  # several designs in it: the metrics of each
            from app.record.sets import recording_files
            from app.review.designs import per_design_text, read_designs, steps_per_design
            parts = steps_per_design(loaded[0], read_designs(recording_files(logs[0])))
        if args.json:
            obj = res.to_json()
            if parts:
                obj["designs"] = parts
            print(json.dumps(obj, allow_nan=False))
        else:
            print(format_result(res) + (per_design_text(parts) if parts else ""))
    elif args.json:
        runs = [{"label": label, "file": log, **res.to_json()}
                for label, log, res in zip(labels, logs, results, strict=False)]
        print(json.dumps({"runs": runs}, allow_nan=False))
    else:
        print(format_runs(labels, results))
    if plot is not None:
        print(f"rada compare: figure {plot}", file=sys.stderr)
    failed = [res for res in results if res.recording_failed]
    for res in failed:
        print(f"rada: error: {res.recording}", file=sys.stderr)
    return 1 if failed else 0
