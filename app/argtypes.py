"""What the commands of ``rada`` share: the argparse types (each turns a bad value into
argparse's one-line error, exit 2, naming what was wrong), the flag groups several commands
take, and the one-line usage error a command raises itself."""

from __future__ import annotations

import argparse
import math


def _number(text: str, kind, what: str):
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not {what}: {text!r}") from None


def positive_float(text: str) -> float:
    """A finite number > 0."""
    v = _number(text, float, "a number")
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return v


def positive_int(text: str) -> int:
    """A whole number >= 1."""
    v = _number(text, int, "a whole number")
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


def seed(text: str) -> int:
    """A seed in [0, 2**63)."""
    v = _number(text, int, "a whole number")
    if not 0 <= v < 2**63:
        raise argparse.ArgumentTypeError(f"must be in [0, 2**63), got {v}")
    return v


def port(text: str) -> int:
    """A port number 0..65535 (0: the system picks one)."""
    v = _number(text, int, "a port number")
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0..65535, got {v}")
    return v


def split(text: str):
    """A ``--record-split`` value (``app.record.sets.parse_split``)."""
    from app.record.sets import parse_split
    try:
        return parse_split(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("--record-split ")) from None


# ---------------------------------------------------------------------------- shared flags
class UsageError(Exception):
    """A user mistake a command reports itself: printed as one line, exit code 2."""


def add_params_arguments(parser: argparse.ArgumentParser, rod: bool = True) -> None:
    """``--params`` (the design model) and, with ``rod``, ``--rod-inertia``."""
    from rada_model.parameter_sets import PARAM_SETS
    parser.add_argument("--params", choices=PARAM_SETS, default="table-4.5",
                        help="parameter set (default table-4.5, the thesis's designs)")
    if rod:
        parser.add_argument("--rod-inertia", choices=("printed", "physical"), default="printed",
                            help="rod term of eq. 4.4 (docs/model-notes.md)")


def add_record_arguments(parser: argparse.ArgumentParser) -> None:
    """``--record FILE.rrd`` and ``--record-split DURATION|SIZE`` of the consoles."""
    from app.record.sets import SPLIT_HELP
    parser.add_argument("--record", metavar="FILE.rrd",
                        help="write a Rerun recording (without a footer: verify it with rerun "
                             "rrd verify --check-footers false)")
    parser.add_argument("--record-split", type=split, metavar="DURATION|SIZE",
                        help=f"with --record: {SPLIT_HELP}; an earlier set of that name is "
                             "replaced")


def add_teleop_argument(parser: argparse.ArgumentParser) -> None:
    """``--teleop FILE.toml`` of the consoles: the keyboard's and gamepad's settings."""
    parser.add_argument("--teleop", metavar="FILE.toml",
                        help="the keyboard's and gamepad's settings (enable and turbo "
                             "buttons, axes, scales, dead band; teleop_twist_joy's names: "
                             "docs/architecture.md, The deadman)")


def teleop_settings(args: argparse.Namespace):
    """The settings of ``--teleop FILE.toml`` (``None`` without; ``app.console.drive``): a bad
    file is one line, before anything starts."""
    path = getattr(args, "teleop", None)
    if not path:
        return None
    from app.console.drive import read_drive_config
    return read_drive_config(path)


def print_json(obj) -> None:
    """One JSON object on stdout (no NaN: a command's JSON is strict)."""
    import json
    print(json.dumps(obj, allow_nan=False))


def read_toml(path):
    """A weights or gains file (``controllers.weights.read_toml``), or ``None`` without one."""
    if path is None:
        return None
    from controllers.weights import read_toml as read
    return read(path)
