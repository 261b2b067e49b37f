"""``rada calibrate``: fit a plant profile to the robot's logs, or to step-test figures.

``rada calibrate LOG... [--free NAME,...] [--profile START] [--out FILE.toml] [--json]`` reads one
or more logs (``.rrd`` of ``rada hardware --record``, or the robot logger's CSV of
``docs/compare.md``), checks and cuts them, and fits the free parameters with
:func:`controllers.calibrate.fit_runs`: the robot's controller, designed on the nominal model,
flying a plant with the candidate parameters, replayed with each log's references and battery
voltages, until it reproduces the measured outputs. ``--targets FILE.toml`` fits to step-test metric
targets instead (:func:`controllers.calibrate.fit_targets`; the format of ``controllers.targets``).
``--out`` writes the fitted profile, which every command's ``--profile`` takes. ``docs/profiles.md``
describes it all. What is used of a log and what is refused (each a one-line ``ValueError``, exit
2): :func:`prepare_run` and :func:`check_out`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from importlib import resources
from pathlib import Path

import numpy as np

from app.review.logs import DT
from rada_model.names import Output

MIN_DURATION_S = 5.0
"""Shortest log (after cutting) that is calibrated on [s]."""
MOVING = 1e-6
"""A reference beyond this counts as excitation (m/s, rad)."""
STILL_M, STILL_RAD = 0.02, math.radians(1.0)
"""A robot that moved less than this (m, along x or y) and turned less than this (rad, 1 deg)
over the log stood still: nothing to identify, whatever its references did."""
DELAY_SEARCH_S = 2.0
"""The least of a log after its first reference change [s]: the camera delay (0-3 samples)
and everything else show in the response to that change, and the replay's start needs the
commands' first second."""


def parse_free(text: str | None, default) -> list:
    """``--free NAME,NAME=LO:HI,...`` as names and ``(name, lo, hi)`` tuples."""
    if text is None:
        return list(default)
    out = []
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        if "=" in item:
            name, _, rng = item.partition("=")
            lo, sep, hi = rng.partition(":")
            try:
                out.append((name.strip(), float(lo), float(hi)))
            except ValueError:
                raise ValueError(f"--free: {item!r}: bounds are NAME=LO:HI with numbers") from None
            if not sep:
                raise ValueError(f"--free: {item!r}: bounds are NAME=LO:HI")
        else:
            out.append(item)
    if not out:
        raise ValueError("--free: no parameter named")
    return out


def prepare_run(log, controller: str | None = None, preview: int = 0):
    """The part of ``log`` (an ``app.review.logs.RobotLog``) a fit can use, and notes.

    Cut at the first gap and at a change of controller; refused if too short or without
    excitation. ``preview``: ``lqg-preview``'s N, which the log does not hold (the telemetry
    names the controller, not its preview; ``rada calibrate --preview``).

    Returns
    -------
    run : controllers.calibrate.Run
    notes : list of str

    Raises
    ------
    ValueError
        Too short, no excitation (one line naming the log).

    Notes
    -----
    What is used of a log, and what is refused (each a one-line ``ValueError``, exit 2):

    * a log that does not parse: the loader's message (missing column, a NaN, a duplicated or
      out-of-order timestamp, not about 100 Hz: ``app.review.logs``);
    * a gap of more than ``GAP_NOTE_S`` (0.1 s) in the timestamps, or a change of controller: the
      log is cut there and the rows before it are used (a note says which); the closed loop cannot
      be restarted mid-run from a state nobody measured;
    * too short (less than :data:`MIN_DURATION_S` after the cut, or less than
      :data:`DELAY_SEARCH_S` after the first reference change, which the camera-delay search
      needs) or without excitation (no velocity or yaw reference ever leaves 0, or the robot
      stood still whatever they did): refused;
    * targets that give a figure the start profile never produces ("never", as ``rada
      scenario`` prints it): refused by the fit, such a figure has no residual to follow;
    * ``--out`` that is one of the inputs (a log, the start profile, the targets file): refused,
      calibration never writes over an input.
    """
    from controllers import registry
    from controllers.calibrate import Run
    name = log.source or "log"
    notes = [f"{name}: {n}" for n in log.notes if "controller" not in n and "gap" not in n]
    end = log.n
    cuts = []
    if log.gaps:
        a, b = log.gaps[0]
        cuts.append((a + 1e-6, f"a gap of {b - a:.3f} s in the timestamps after t = {a:.3f} s"))
    if log.controller_change_t is not None:
        cuts.append((log.controller_change_t - 1e-6, f"the controller changes at t = "
                     f"{log.controller_change_t:.3f} s"))
    if cuts:
        t_cut, why = min(cuts)
        end = int(np.searchsorted(log.t, t_cut, side="right"))
        notes.append(f"{name}: {why}: using the {end} rows before it "
                     f"({log.t[max(end - 1, 0)] - log.t[0]:.2f} s of {log.duration:.2f} s)")
    used = (log.t[end - 1] - log.t[0]) if end > 0 else 0.0
    if end < 2 or used < MIN_DURATION_S:
        raise ValueError(f"{name}: too short to calibrate on: {used:.2f} s of rows"
                         f"{' before the cut' if cuts else ''} (need at least "
                         f"{MIN_DURATION_S:g} s)")
    refs = np.asarray(log.refs[:end])
    moves = np.abs(refs[:, [Output.XDOT, Output.YDOT]]) > MOVING
    turns = np.abs(refs[:, Output.PSI] - refs[0, Output.PSI]) > MOVING
    if not (moves.any() or turns.any()):
        raise ValueError(f"{name}: no excitation: the velocity and yaw references never move, "
                         "so nothing can be identified (drive a step: rada hardware --scenario "
                         "excite)")
    y = np.asarray(log.y[:end])
    k_move = int(np.argmax(moves.any(axis=1) | turns))
    path = np.cumsum(y[:, [Output.XDOT, Output.YDOT]], axis=0) * DT
    travel = float(np.max(np.ptp(path, axis=0)))  # how far the cart went [m]
    yawed = float(np.ptp(y[:, Output.PSI]))
    if travel < STILL_M and yawed < STILL_RAD:
        raise ValueError(f"{name}: no excitation: the robot stood still (moved {travel * 1e3:.0f} "
                         f"mm, turned {np.degrees(yawed):.2f} deg) although its references "
                         "moved, so nothing can be identified")
    after = (log.t[end - 1] - log.t[min(k_move, end - 1)])
    if after < DELAY_SEARCH_S:
        raise ValueError(f"{name}: too short for the camera-delay search: {after:.2f} s of rows "
                         f"after the first reference change (need at least {DELAY_SEARCH_S:g} "
                         "s of the robot's response)")
    ctrl = controller or log.controller
    registry.info(ctrl, "shadow")
    if controller is None and not log.controller_from_log:
        notes.append(f"{name}: names no controller: assuming {ctrl} (--controller)")
    U = np.asarray(log.U[:end])
    run = Run(refs=refs, batteries=np.asarray(log.batteries[:end]),
              y=np.asarray(log.y[:end]), controller=ctrl,
              positions=np.asarray(log.positions[:end]), source=name,
              U=U if np.all(np.isfinite(U)) else None,
              preview=int(preview) if ctrl == "lqg-preview" else 0)
    return run, notes


def check_out(out: str | None, inputs: list[str]) -> None:
    """Refuse an ``--out`` that is one of the inputs, or not a ``.toml``."""
    if out is None:
        return
    if not out.lower().endswith(".toml"):
        raise ValueError(f"--out {out}: a profile is a .toml file")
    from app.review.logs import same_file
    for i in inputs:
        if i and os.path.exists(i) and os.path.exists(out) and same_file(out, i):
            raise ValueError(f"--out {out} is an input ({i}); calibration never writes over an "
                             "input: choose another file")
    parent = Path(out).resolve().parent
    if not parent.is_dir():
        raise ValueError(f"--out {out}: the directory {parent} does not exist")


# ---------------------------------------------------------------------------- the report
def _fmt(v, unit: str = "") -> str:
    if v is None:
        return "-"
    a = abs(v)
    return f"{v:.4g}" if (a >= 1e-3 or a == 0) and a < 1e5 else f"{v:.3e}"


def report(cal, start, what: str, command: str) -> str:
    """The readable report of a calibration."""
    import dataclasses

    from rada_model.parameters import Params
    units = {f.name: f.metadata["unit"] for f in dataclasses.fields(Params)}
    lines = [f"RADA calibrate: {what}", f"  start profile {start.name} ({start.source}); the "
             f"controller designed on the nominal model", ""]
    delays = ", ".join(f"{d}: {c:.5g}{' <-' if d == cal.delay else ''}"
                       for d, c in sorted(cal.cost_by_delay.items()))
    lines += [f"camera delay: {cal.delay} sample{'s' if cal.delay != 1 else ''} of 10 ms "
              f"(cost at each delay's optimum: {delays})", ""]
    lines.append(f"  {'parameter':<14}{'start':>11}{'fitted':>12}{'stderr':>11}"
                 f"{'95 % interval':>26}  unit")
    for n in cal.names + [u for u in cal.unidentified if u not in cal.names]:
        ci = cal.ci95.get(n)
        interval = "-" if ci is None else f"[{_fmt(ci[0])}, {_fmt(ci[1])}]"
        flag = (" (no effect)" if n not in cal.names else
                " (not identified: its range)" if n in cal.unidentified else
                " (at a bound)" if n in cal.at_bound else "")
        lines.append(f"  {n:<14}{_fmt(getattr(start.params, n)):>11}{_fmt(cal.values[n]):>12}"
                     f"{_fmt(cal.stderr.get(n)):>11}{interval:>26}  {units.get(n, '')}{flag}")
    lines.append("")
    if cal.metrics is None:
        lines.append(f"  {'fit [%]':<14}{'before':>11}{'after':>12}")
        for k in cal.fit_before:
            lines.append(f"  {k:<14}{_fmt(cal.fit_before[k]):>11}{_fmt(cal.fit_after[k]):>12}")
    else:
        lines.append(f"  {'figure':<34}{'target':>9}{'before':>10}{'after':>10}")
        for c, axes in cal.metrics.items():
            for axis, keys in axes.items():
                for key, cell in keys.items():
                    lines.append(f"  {c + ' ' + axis + ' ' + key:<34}{_fmt(cell['target']):>9}"
                                 f"{_fmt(cell['before']):>10}{_fmt(cell['after']):>10}")
    if cal.correlated:
        lines += ["", "  not separately identifiable (|correlation| > 0.95):"]
        lines += [f"    {a} and {b}: {r:+.3f}" for a, b, r in cal.correlated]
    if cal.notes:
        lines += [""] + [f"  note: {n}" for n in cal.notes]
    lines += ["", f"{cal.simulations} closed-loop simulations in {cal.seconds:.1f} s"]
    return "\n".join(lines)


def cross_report(cross: dict) -> str:
    """The text of a targets fit's judgement: its own error, the cross-prediction folds and
    the ideal model beside each (``docs/reality.md`` reads it)."""
    from controllers.calibrate import ERROR_MEASURE
    lines = ["", f"judged by what it predicts ({ERROR_MEASURE}, noise-free):",
             f"  the fit on all figures: {cross['fit_error']:.3f} (the ideal model: "
             f"{cross['ideal_fit_error']:.3f})"]
    cp = cross["cross_prediction"]
    if cp is None:
        lines.append("  cross-prediction: needs the figures of two controllers")
        return "\n".join(lines)
    lines.append(f"  {'fitted on':<24}{'its fit':>9}{'predicts':>24}{'error':>9}{'ideal':>9}")
    for f in cp["folds"]:
        lines.append(f"  {f['fitted_on']:<24}{f['fit_error']:>9.3f}"
                     f"{', '.join(f['predicted']):>24}{f['error']:>9.3f}"
                     f"{f['ideal_error']:>9.3f}")
    verdict = ("predicts better than the ideal model" if cp["better_than_ideal"]
               else "predicts no better than the ideal model")
    lines.append(f"  {'mean':<24}{'':>9}{'':>24}{cp['error']:>9.3f}{cp['ideal_error']:>9.3f}"
                 f"  -> {verdict}")
    return "\n".join(lines)


def header(cal, command: str, what: str, cross: dict | None = None) -> str:
    """The comment header of a written profile: how it was made (and, for a targets fit, how
    well it predicts: its errors beside the ideal model's)."""
    fits = ", ".join(f"{k} {v:.1f} %" for k, v in cal.fit_after.items()
                     if v is not None and cal.metrics is None)
    lines = [f"Made by: {command}", f"From: {what}",
             f"Camera delay {cal.delay}; {cal.simulations} simulations in "
             f"{cal.seconds:.1f} s" + (f"; fit after: {fits}" if fits else "")]
    if cross is not None:
        lines.append(f"Error on the figures fitted: {cross['fit_error']:.3f} (the ideal "
                     f"model: {cross['ideal_fit_error']:.3f}); mean |sim - target| / target")
        cp = cross["cross_prediction"]
        if cp is not None:
            for f in cp["folds"]:
                lines.append(f"Fitted on {f['fitted_on']} only, it predicts "
                             f"{', '.join(f['predicted'])} with {f['error']:.3f} (the ideal "
                             f"model: {f['ideal_error']:.3f})")
            lines.append(f"Cross-prediction: {cp['error']:.3f} against the ideal model's "
                         f"{cp['ideal_error']:.3f}: "
                         + ("better" if cp["better_than_ideal"] else "no better"))
    lines.append("Format: docs/profiles.md")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``LOG...``, ``--targets``, ``--free``, ``--profile``, ``--params``, ``--controller``,
    ``--preview``, ``--out``, ``--json``."""
    from app import argtypes
    from app.plants import add_profile_argument
    from controllers import registry
    from controllers.calibrate import DEFAULT_FREE, TARGET_FREE
    from rada_model.parameter_sets import PARAM_SETS
    parser.add_argument("logs", nargs="*", metavar="LOG",
                        type=argtypes.RecordingsArg("log", csv=True),
                        help="the robot's runs: FILE.rrd (rada hardware --record) or FILE.csv "
                             "(docs/compare.md)")
    parser.add_argument("--targets", metavar="FILE.toml", type=argtypes.input_file("targets file"),
                        help="fit to step-test metric targets instead of logs "
                             "(static/targets/thesis-real-robot.toml's format)")
    parser.add_argument("--free", metavar="NAME,...",
                        help=f"parameters to fit, NAME or NAME=LO:HI (default "
                             f"{','.join(DEFAULT_FREE)}; with --targets {','.join(TARGET_FREE)})"
                             "; delay searches the camera delay")
    add_profile_argument(parser, help="the start values and everything not fitted (default "
                         "ideal; with --targets reality)")
    parser.add_argument("--params", choices=PARAM_SETS, default="table-4.5",
                        help="the model the robot's controller was designed on (default "
                             "table-4.5)")
    parser.add_argument("--controller", choices=registry.names("shadow"), default=None,
                        help="the robot's controller (default: the log's, else lqg)")
    from app.experiment_args import add_preview_argument
    add_preview_argument(parser)
    parser.add_argument("--out", metavar="FILE.toml", type=argtypes.output_file("profile"),
                        help="write the fitted profile")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace, argv: list[str] | None = None) -> int:
    """Run ``rada calibrate``; returns the exit code (bad input raises ``ValueError``)."""
    from app.plants import plant_profile
    from controllers.calibrate import DEFAULT_FREE, TARGET_FREE, fit_runs, fit_targets
    from rada_model.parameter_sets import parameter_set
    from rada_model.profiles import PROFILE_NAMES, profile_toml
    if args.targets and args.logs:
        raise ValueError("give logs or --targets, not both")
    if not args.targets and not args.logs:
        raise ValueError("no log given (rada calibrate LOG... or --targets FILE.toml)")
    start_name = args.profile or ("reality" if args.targets else "ideal")
    inputs = list(args.logs) + [args.targets or "", start_name]
    if start_name in PROFILE_NAMES:  # a built-in profile is its file
        inputs.append(str(resources.files("static").joinpath("profiles", f"{start_name}.toml")))
    check_out(args.out, inputs)
    start = plant_profile(start_name)
    design = parameter_set(args.params)
    free = parse_free(args.free, TARGET_FREE if args.targets else DEFAULT_FREE)
    command = "rada calibrate " + " ".join(argv if argv is not None else sys.argv[2:])
    if args.targets:
        from controllers.calibrate import cross_predict, figure_errors
        from controllers.targets import read_targets
        from rada_model.profiles import load_profile
        targets = read_targets(args.targets)
        what = f"the step-test figures of {targets.source}"
        cal = fit_targets(targets, design, start, free)
        ideal = load_profile("ideal")
        cross = {"fit_error": figure_errors(cal.profile, targets, design)["error"],
                 "ideal_fit_error": figure_errors(ideal, targets, design)["error"],
                 "cross_prediction": cross_predict(targets, design, start, ideal, free)}
        notes: list[str] = []
    else:
        from app.review.logs import load_log
        runs, notes = [], []
        for path in args.logs:
            run, n = prepare_run(load_log(path), args.controller, args.preview)
            runs.append(run)
            notes += n
        rows = sum(r.n for r in runs)
        ctrls = ", ".join(sorted({r.controller + (f" --preview {r.preview}" if r.preview else "")
                                  for r in runs}))
        what = (f"{len(runs)} log{'s' if len(runs) > 1 else ''} ({', '.join(args.logs)}; "
                f"{rows} rows, {rows * 0.01:.2f} s; controller {ctrls})")
        cal = fit_runs(runs, design, start, free)
        cross = None
    cal.notes = notes + cal.notes
    if args.out:
        text = profile_toml(cal.profile.replace(description=f"calibrated: {what}"),
                            header(cal, command, what, cross), digits=6)
        Path(args.out).write_text(text, encoding="utf-8")
    if args.json:
        for n in cal.notes:
            print(f"rada calibrate: note: {n}", file=sys.stderr)
        print(json.dumps({**cal.to_json(), **(cross or {})}, allow_nan=False))
    else:
        print(report(cal, start, what, command))
        if cross is not None:
            print(cross_report(cross))
        if args.out:
            print(f"profile written: {args.out} (rada scenario --profile {args.out})")
    return 0
