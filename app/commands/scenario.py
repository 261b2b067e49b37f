"""``rada scenario``: the thesis's step test (0 -> 0.35 -> 0 m/s on one axis) of one controller,
simulated, its metrics beside the thesis's real-robot figures; optionally recorded. With
``--replay FILE:K`` it is robot K of a ``rada sweep --out`` file again (``app.studies.sweep``)."""

from __future__ import annotations

import argparse

from app import argtypes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--params``, ``--controller``, ``--axis``, ``--weights``, ``--noise``, ``--seed``,
    ``--record``, ``--json``, ``--profile``, ``--replay``."""
    from app.plants import add_camera_link_arguments, add_profile_argument
    from controllers import registry
    from controllers.steptest import AXES
    argtypes.add_params_arguments(parser, rod=False)
    parser.add_argument("--controller", choices=registry.names("scenario"), default="lqg")
    parser.add_argument("--axis", choices=AXES, default="x")
    parser.add_argument("--weights", metavar="FILE.toml",
                        type=argtypes.input_file("weights file"),
                        help="LQG weights or PID gains file")
    parser.add_argument("--noise", action="store_true", help="camera noise on")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--record", metavar="FILE.rrd", type=argtypes.RecordArg(),
                        help="write a Rerun recording")
    parser.add_argument("--json", action="store_true")
    add_profile_argument(parser)
    add_camera_link_arguments(parser)
    from app.experiment_args import add_preview_argument
    add_preview_argument(parser)
    parser.add_argument("--replay", metavar="FILE.parquet:K", type=argtypes.ReplayArg(),
                        help="robot K of a `rada sweep --out` file again (its plant, camera, "
                             "seed and controller)")


def run(args: argparse.Namespace) -> int:
    """Run and print the step test; returns 0 if the robot stayed up, else 1."""
    if getattr(args, "replay", None):
        from app.studies.sweep import replay
        return replay(args)
    from app.commands.reports import scenario_text
    from app.plants import plant_profile, scenario_camera, with_camera_link
    from controllers.steptest import StepScript, run_step_test
    from controllers.targets import thesis_real_robot
    from rada_model.parameter_sets import parameter_set
    from rada_model.simulator import SimConfig
    p = parameter_set(args.params)
    profile = plant_profile(args.profile)  # the plant; the controller is designed on p
    camera = with_camera_link(scenario_camera(profile, args.noise), args)
    from controllers import registry
    ctrl = registry.build(args.controller, p, argtypes.read_toml(args.weights, args.controller),
                          role="scenario", preview=args.preview)
    recorder = restore = None
    if args.record:
        from app.record.writer import install_signal_flush, open_recorder
        recorder = open_recorder(args.record, mode="scenario", params=p)
        restore = install_signal_flush(recorder)  # Ctrl-C / SIGTERM still leave a valid file
    try:
        r = run_step_test(ctrl, args.axis, p, SimConfig(), camera, args.seed,
                          None,
                          on_step=recorder.scenario_hook() if recorder else None,
                          plant=profile.params if profile else None,
                          batteries=profile.battery_series(StepScript(args.axis).periods)
                          if profile else None)
        if recorder is not None:
            recorder.log_metrics(f"{args.controller} {args.axis}", r.metrics)
    finally:
        if recorder is not None:
            recorder.close()
            restore()
    targets = thesis_real_robot()
    thesis = targets.for_controller(args.controller, args.axis)
    if args.json:
        obj = r.to_json()
        if thesis:
            obj["thesis_real_robot"] = {"section": targets.sections.get(args.controller),
                                        "metrics": thesis}
        obj["profile"] = profile.name if profile else None
        argtypes.print_json(obj)
    else:
        print(scenario_text(r, p, thesis, targets.sections.get(args.controller),
                            plant_name=profile.name if profile else None))
    return 0 if r.status == "ok" else 1
