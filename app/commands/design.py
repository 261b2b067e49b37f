"""``rada design``: a controller designed from the linearised model (the thesis's PID set, an
LQG, a subsystem LQG), as a report, JSON, or a C++ header for the robot."""

from __future__ import annotations

import argparse

from app import argtypes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--params``, ``--controller``, ``--preview``, ``--weights``, ``--json``, ``--format``."""
    from app.experiment_args import add_preview_argument
    from controllers import registry
    argtypes.add_params_arguments(parser, rod=False)
    parser.add_argument("--controller", choices=registry.DESIGNS, default="lqg")
    add_preview_argument(parser)
    parser.add_argument("--weights", metavar="FILE.toml",
                        type=argtypes.input_file("weights file"),
                        help="weights (or PID gains) file")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--format", choices=("text", "json", "cpp"), default="text",
                        help="cpp: a self-contained C++ header for the robot")


def run(args: argparse.Namespace) -> int:
    """Print the design; returns 0."""
    from app.commands.reports import design_report
    from rada_model.parameter_sets import parameter_set
    p = parameter_set(args.params)
    if args.controller == "lqg-preview":
        if args.weights is not None:
            raise ValueError("--weights: lqg-preview takes no weights (the thesis's subsystem "
                             "weights); its one setting is --preview N")
        if args.format == "cpp":  # the header is the robot's: it must hold the delay lines
            from controllers.onboard import check_onboard_preview
            check_onboard_preview(args.preview)
        data = {"preview": args.preview}
    else:
        data = argtypes.read_toml(args.weights, args.controller)
    obj, text, exp = design_report(args.controller, p, data)
    if args.format == "cpp":
        from controllers.export import cpp_header
        print(cpp_header(args.controller, note=f"parameters {p.name}", **exp), end="")
    elif args.json or args.format == "json":
        argtypes.print_json(obj)
    else:
        print(text)
    return 0
