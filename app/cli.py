"""``rada``: the command line. This module only assembles the parser and dispatches.

Every command is a module (:data:`COMMANDS`) with ``add_arguments(parser)`` and
``run(args) -> int``: its flags in one function, its work behind one call; the files it reads
and writes are typed (``app.argtypes.FileArg``, plus an optional ``files(args)`` for those it
derives) and checked before it runs (``app.filecheck``). Every bad input is
one line on stderr and exit code 2, never a traceback: argparse's errors
(:class:`_Parser`), a command's own :class:`app.argtypes.UsageError`, and any ``ValueError``
a command raises (``rada: error: ...``). Readable text by default, JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from app import argtypes, runtime
from app.argtypes import UsageError

COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("params", "app.commands.params", "print the parameter table"),
    ("linearize", "app.commands.linearize", "A, B, W, C, D_U, D_w about eq. 6.5"),
    ("design", "app.commands.design", "design a controller from the linearised model"),
    ("scenario", "app.commands.scenario", "the thesis's 0 -> 0.35 -> 0 m/s step test"),
    ("sim", "app.commands.sim", "the simulator in real time with the browser console "
     "(the default)"),
    ("hardware", "app.commands.hardware", "the console for the real robot (or its emulator)"),
    ("keygen", "app.commands.keygen", "write a random key for the authenticated robot link"),
    ("review", "app.review.viewer", "open the Rerun viewer on a recording (or a set), or on "
     "several runs side by side"),
    ("robot-emulator", "app.robot.emulator", "a separate process that behaves like the robot "
     "over the wire protocol"),
    ("compare", "app.review.compare", "a recorded run of the robot against the shadow "
     "simulation (thesis 5.5.1)"),
    ("verify", "app.review.verify", "whether each recording is complete, or cut, damaged or "
     "not closed (one line per file)"),
    ("export", "app.review.export", "a recording's time series as a table (CSV, Parquet) for "
     "pandas or MATLAB"),
    ("calibrate", "app.review.calibrate", "fit a plant profile to the robot's logs (or to "
     "step-test figures, --targets)"),
    ("sweep", "app.studies.sweep", "the step test on N robots drawn from an uncertainty file: "
     "success rate, percentiles, sensitivities, worst robots"),
    ("tune", "app.studies.tune", "LQG weights that meet time-domain specs on the step test "
     "(CMA-ES), for the nominal robot or the worst of N"),
    ("study", "app.studies.experiments", "the experiments of chapter 8.1: lqg-preview against "
     "N, every controller against camera packet loss (a table and a figure)"),
)
"""Each command: its name, the module that adds its arguments and runs it, its one-line help
(in the order ``rada --help`` lists them)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not argparse's usage dump
        raise UsageError(f"{self.prog}: {message}")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``rada`` parser: one sub-parser per entry of :data:`COMMANDS`, each with its flags
    when ``command`` is ``None`` (the whole parser), else only ``command``'s: a command's
    module, and what its flags need (the model, the controllers, the console), is imported only
    when that command runs, which ``rada --help``, ``rada params`` or ``rada keygen`` need not
    pay (``tests/test_startup.py``)."""
    ap = _Parser(prog="rada", description="RADA console: simulate, tune, drive and review the "
                 "2-DOF pendulum on an omnidirectional robot.")
    sub = ap.add_subparsers(dest="command", parser_class=_Parser)
    for name, module, help in COMMANDS:
        sp = sub.add_parser(name, help=help)
        if command is None or command == name:
            cmd = importlib.import_module(module)
            cmd.add_arguments(sp)
            sp.set_defaults(func=cmd.run, rada_files=(argtypes.file_arguments(sp),
                                                      getattr(cmd, "files", None)))
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run ``rada`` with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    runtime.setup()  # before any command imports numpy
    if argv is None:  # the process's own command: its Ctrl-C ends it within the grace
        runtime.bound_interrupts()
    argv = sys.argv[1:] if argv is None else argv
    try:
        if not argv or argv[0].startswith("-") and argv[0] not in ("-h", "--help"):
            argv = ["sim", *argv]  # plain `rada` is `rada sim`
        ap = build_parser(argv[0])  # only that command's flags
        args = ap.parse_args(argv)
        if args.command is None:
            ap.print_help()
            return 0
        argtypes.check_files(args, *args.rada_files)  # before the command starts: one line
        return int(args.func(args) or 0)
    except UsageError as e:
        print(f"{e}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"rada: error: {' '.join(str(e).split())}", file=sys.stderr)  # always one line
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
    except OSError as e:
        print(f"rada: error: {e.strerror or e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
