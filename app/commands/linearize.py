"""``rada linearize``: the linear model about the upright equilibrium (eq. 6.5) of a parameter
set, the full system or a subsystem, as aligned matrices or JSON."""

from __future__ import annotations

import argparse

from app import argtypes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--params``, ``--rod-inertia``, ``--subsystem``, ``--json``."""
    from rada_model.linearize import SUBSYSTEMS
    argtypes.add_params_arguments(parser)
    parser.add_argument("--subsystem", choices=SUBSYSTEMS, default="full")
    parser.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    """Print the model; returns 0."""
    from app.commands.reports import linearization_text
    from rada_model.linearize import linearize
    from rada_model.parameter_sets import parameter_set
    p = parameter_set(args.params, args.rod_inertia)
    lm = linearize(p, args.subsystem)
    if args.json:
        argtypes.print_json(lm.to_json())
    else:
        print(linearization_text(lm, p))
    return 0
