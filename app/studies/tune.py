"""``rada tune``: LQG weights that meet a spec on the step test (``controllers.tune``), with a
progress bar on the terminal; Ctrl-C stops the search and keeps the best weights found.

The weights file it writes (``--out``) is the format of ``static/weights/thesis-lqg.toml`` with
the spec and the verdict as comments: ``rada design --weights``, ``rada scenario --weights``,
``rada sim --weights`` and ``rada sweep --weights`` load it.

``--profile NAME|FILE.toml`` tunes for the robot a plant profile describes (e.g. one ``rada
calibrate`` fitted): the controller is still designed on ``--params``, as the robot's is, and
flown on the profile's plant and camera; with ``--robust N`` on N robots of the uncertainty
file's spread around that robot, its camera too (:func:`camera_around`; ``docs/workflow.md``).
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

from app import argtypes
from controllers.metrics import METRIC_UNITS


def add_arguments(sp) -> None:
    """The flags of ``rada tune``."""
    from rada_model.parameter_sets import PARAM_SETS
    sp.add_argument("--spec", metavar="FILE.toml", required=True,
                    type=argtypes.input_file("spec file"),
                    help="[max] and [min] tables of step-test metrics")
    sp.add_argument("--controller", choices=("lqg",), default="lqg")
    sp.add_argument("--params", choices=PARAM_SETS, default="table-4.5",
                    help="design model (default table-4.5)")
    from app.plants import add_profile_argument
    add_profile_argument(sp, help="tune for the robot this plant profile describes (a name of "
                                  "docs/profiles.md or a FILE.toml, e.g. of rada calibrate); "
                                  "the controller is still designed on --params")
    sp.add_argument("--robust", type=argtypes.at_most(
                        argtypes.positive_int, MAX_ROBUST, "every design is flown on each "
                        "robot: a generation would outlast any budget"), metavar="N",
                    help="meet the spec on the worst of N robots of the uncertainty file "
                         f"(at most {MAX_ROBUST})")
    sp.add_argument("--uncertainty", metavar="FILE.toml",
                    type=argtypes.input_file("uncertainty file"),
                    help="for --robust (default static/uncertainty/thesis.toml)")
    sp.add_argument("--weights", metavar="FILE.toml", type=argtypes.input_file("weights file"),
                    help="start weights (default the thesis's)")
    sp.add_argument("--independent", action="store_true",
                    help="every diagonal entry on its own (default: x/y pairs share one)")
    sp.add_argument("--budget", type=argtypes.at_most(argtypes.positive_float, MAX_BUDGET_S,
                                                      "a week"),
                    default=120.0, metavar="SECONDS",
                    help="stop after this long (checked between generations; default 120)")
    sp.add_argument("--seed", type=argtypes.seed, default=0, metavar="S")
    sp.add_argument("--out", metavar="weights.toml", type=argtypes.output_file("weights file"),
                    help="write the weights found")
    sp.add_argument("--json", action="store_true")


def files(args):
    """The files ``rada tune`` reads without a flag naming them (``app.argtypes.check_files``):
    the thesis's weights it starts from without ``--weights``, the default uncertainty file with
    ``--robust``; ``--out`` may overwrite neither."""
    from app.studies.sweep import default_inputs
    return default_inputs([] if args.weights else [args.controller],
                          uncertainty=bool(args.robust) and not args.uncertainty), []


MAX_ROBUST = 1000
"""The most robots ``--robust`` flies every design on: a generation takes as long as its
designs' step tests on all of them, and the budget is checked between generations."""
MAX_BUDGET_S = 7 * 86400.0
"""The longest ``--budget`` [s]."""



def camera_around(robot, drawn):
    """The camera of a robot the uncertainty file draws around a profile's: the profile's
    (``robot``: its link, its velocity span) with the draw's delay added to its own and the
    draw's noise added to its own as independent noises (standard deviations in quadrature)."""
    import numpy as np
    noise = np.hypot(np.asarray(robot.noise_std, float), np.asarray(drawn.noise_std, float))
    return dataclasses.replace(robot, delay=int(robot.delay) + int(drawn.delay),
                               noise_std=tuple(float(v) for v in noise)).validate()


def run(args) -> int:
    """``rada tune``."""
    from app import runtime
    from app.studies.engine import progress_bar
    from controllers.tune import TuneSpec, tune, weights_toml
    from controllers.uncertainty import Uncertainty
    from controllers.weights import read_toml
    from rada_model.parameter_sets import parameter_set
    if args.out and Path(args.out).suffix != ".toml":
        raise ValueError(f"--out must name a .toml file, got {args.out}")
    spec = TuneSpec.load(args.spec)
    params = parameter_set(args.params)
    start = read_toml(args.weights) if args.weights else None
    from app.plants import plant_profile
    profile = plant_profile(getattr(args, "profile", None))  # one line if it is not one
    plant = profile.params if profile is not None else params  # the robot flown
    robots = None
    if args.robust:
        unc = Uncertainty.load(args.uncertainty, plant)
        robots = [unc.robot(plant, args.seed, k) for k in range(args.robust)]
        if profile is not None:  # the drawn cameras spread around the profile's own
            robots = [dataclasses.replace(r, camera=camera_around(profile.camera, r.camera))
                      for r in robots]
    elif args.uncertainty:
        raise ValueError("--uncertainty is for --robust N")
    elif profile is not None:
        from controllers.uncertainty import Robot
        robots = [Robot(0, args.seed, {}, profile.params, profile.camera)]
    bar = progress_bar(round(args.budget), "s", "tune")
    shown = [0.0]

    def on_generation(gen, elapsed, best):
        step = min(elapsed, args.budget) - shown[0]
        shown[0] += step
        bar.set_postfix_str(f"gen {gen}, {best.evaluations} designs, best score "
                            f"{best.evaluation.score:.3g}", refresh=False)
        bar.update(step)

    with runtime.stop_on_signals() as stop:
        try:
            result = tune(params, spec, args.budget, args.seed, robots, start,
                          args.independent, on_generation=on_generation,
                          should_stop=stop.is_set)
        finally:
            bar.close()
    note = (f"robust over {args.robust} robots (seed {args.seed})" if args.robust
            else "nominal robot")
    if profile is not None:
        note += f" of profile {profile.name}"
    text = weights_toml(result, spec, note)
    if args.out:
        Path(args.out).write_text(text, encoding="utf-8")
    obj = {"weights": tomllib.loads(text), "metrics": result.evaluation.metrics,
           "met": result.met, "evaluations": result.evaluations, "seconds": result.seconds,
           "generations": result.generations, "score": result.evaluation.score,
           "stopped": result.stopped, "robots": args.robust or 1,
           "start": {"score": result.start.score, "metrics": result.start.metrics}}
    if args.json:
        print(json.dumps(obj, allow_nan=False))
    else:
        print(tune_text(obj, spec, args, note))
    if result.stopped == "asked":
        return 130
    return 0 if result.met else 1


def tune_text(obj: dict, spec, args, note: str) -> str:
    from app.numfmt import readable
    bounds = ", ".join([f"{k} <= {readable(v, 4, ' ')}" for k, v in spec.max.items()]
                       + [f"{k} >= {readable(v, 4, ' ')}" for k, v in spec.min.items()])
    verdict = "met" if obj["met"] else "NOT met"
    lines = [f"RADA tune: LQG weights for {bounds} ({note}): {verdict} after "
             f"{obj['evaluations']} designs, {obj['generations']} generations, "
             f"{obj['seconds']:.1f} s (stopped: {obj['stopped']})", ""]
    axes = list(obj["metrics"] or {})
    lines.append(f"  {'metric':<18}" + "".join(f"{a + ' start':>10}{a + ' tuned':>10}"
                                              for a in axes) + "  unit  bound")
    for m in spec.metrics:
        u = METRIC_UNITS[m]
        bound = " ".join(([f"<= {readable(spec.max[m], 4, ' ')}"] if m in spec.max else [])
                         + ([f">= {readable(spec.min[m], 4, ' ')}"] if m in spec.min else []))
        row = f"  {m:<18}"
        for a in axes:
            for src in (obj["start"]["metrics"], obj["metrics"]):
                v = (src or {}).get(a, {}).get(m)
                row += f"{'never' if v is None else f'{v:.3f}':>10}"
        lines.append(f"{row}  {u:<5} {bound}")
    w = obj["weights"]
    lines += ["", "  " + "\n  ".join(f"{k} = diag({', '.join(readable(v, 4, ' ') for v in w[k])})"
                                     for k in ("Q_x", "Q_u", "Q_I", "Q_w", "Q_v"))]
    lines.append("" if not getattr(args, "out", None) else
                 f"\nwritten to {args.out} (rada design/scenario/sim/sweep --weights "
                 f"{args.out})")
    return "\n".join(lines).rstrip()


__all__ = ["add_arguments", "files", "run", "tune_text"]
