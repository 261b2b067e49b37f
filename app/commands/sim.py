"""``rada sim`` (and plain ``rada``): the simulator in real time with the browser console
(``app.console.server``), on 127.0.0.1:8080 unless told otherwise."""

from __future__ import annotations

import argparse
import dataclasses

from app import argtypes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--params``, ``--host``, ``--port``, ``--controller``, ``--light``, ``--rate``,
    ``--record``, ``--record-split``, ``--noise``, ``--weights``, ``--deadman``, ``--teleop``,
    ``--seed``, ``--duration``, ``--profile``."""
    from app.plants import add_camera_link_arguments, add_profile_argument
    from controllers import registry
    argtypes.add_params_arguments(parser, rod=False)
    parser.add_argument("--host", default="127.0.0.1",
                        help="interface to listen on (default 127.0.0.1; others print a "
                             "warning)")
    parser.add_argument("--port", type=argtypes.port, default=8080)
    parser.add_argument("--controller", choices=registry.names("console"), default="lqg")
    parser.add_argument("--light", action="store_true",
                        help="no environment map, no shadows: fast on software rendering")
    parser.add_argument("--rate", type=argtypes.positive_float, default=1.0,
                        help="real-time factor")
    argtypes.add_record_arguments(parser)
    parser.add_argument("--noise", action="store_true", help="camera noise on at start")
    parser.add_argument("--weights", metavar="FILE.toml", type=argtypes.input_file("weights file"),
                        help="LQG weights or PID gains at start (e.g. of rada tune --out)")
    parser.add_argument("--deadman", action="store_true",
                        help="require the hold-to-drive deadman in simulation too (locked on)")
    argtypes.add_teleop_argument(parser)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=argtypes.positive_float, metavar="S",
                        help="run S seconds, then exit 0")
    add_profile_argument(parser)
    add_camera_link_arguments(parser)
    from app.experiment_args import add_preview_argument
    add_preview_argument(parser)


def run(args: argparse.Namespace) -> int:
    """Run the console until Ctrl-C, SIGTERM or ``--duration``; returns 0 (1 if the session
    process died)."""
    from app.argtypes import check_listen
    from app.console.process import SessionSpec
    from app.console.server import run_console
    from app.console.simcore import SessionConfig
    from app.plants import plant_choices, plant_profile, with_camera_link
    from rada_model.parameter_sets import parameter_set
    check_listen(args.host, args.port)  # one line, before anything starts
    weights = None
    if getattr(args, "weights", None):  # LQG weights or PID gains (e.g. of `rada tune`)
        from controllers import registry
        from controllers.weights import kind_of
        weights = argtypes.read_toml(args.weights)
        try:  # the design itself (shapes, definiteness, a stable loop): one line
            registry.build(kind_of(weights), parameter_set(args.params), weights)
        except ValueError as e:
            raise ValueError(f"weights file {args.weights}: {e}") from None
    config = SessionConfig(controller=args.controller, rate=args.rate,
                           deadman_required=args.deadman, noise=args.noise,
                           seed=args.seed, weights=weights,
                           preview=args.preview).validate()
    params = parameter_set(args.params)
    plants, plant = plant_choices(params, plant_profile(getattr(args, "profile", None)))
    plants = {label: dataclasses.replace(pr, camera=with_camera_link(pr.camera, args))
              for label, pr in plants.items()}  # --camera-loss/--camera-burst: every plant
    spec = SessionSpec("sim", params, config=config, record=args.record,
                       record_split=args.record_split, plants=plants, plant=plant,
                       teleop=argtypes.teleop_settings(args)).validate()
    console = run_console(spec, args.host, args.port, args.light, args.duration,
                          lambda c: f"RADA console (simulator, {args.controller}): {c.url}")
    print("RADA console stopped", flush=True)
    return 1 if console.died else 0
