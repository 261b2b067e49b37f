"""``rada``: the command line. Every sub-command parses its flags, calls the module that does the
work, and prints readable text by default and JSON with ``--json``; every bad input is one line
on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

from app import argtypes, runtime

runtime.configure_numerics()  # before numpy is imported anywhere below

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402


class UsageError(Exception):
    """A user mistake: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not argparse's usage dump
        raise UsageError(f"{self.prog}: {message}")


def _print_json(obj) -> None:
    print(json.dumps(obj, allow_nan=False))


def _load_toml(path):
    if path is None:
        return None
    from controllers.weights import read_toml
    return read_toml(path)


# ---------------------------------------------------------------------------- commands
def cmd_params(args) -> int:
    from rada_model.parameter_sets import parameter_set
    p = parameter_set(args.params, args.rod_inertia)
    rows = p.table()
    if args.json:
        _print_json({n: {"value": v, "unit": u, "source": s} for n, v, u, s in rows})
        return 0
    w = max(len(r[0]) for r in rows)
    print(f"RADA parameters, set {p.name} (rod inertia: {p.rod_inertia})")
    for n, v, u, s in rows:
        val = f"{v:.6g}" if isinstance(v, float) else str(v)
        print(f"  {n.ljust(w)}  {val:>14}  {u:<18} {s}")
    return 0


def cmd_linearize(args) -> int:
    from app.reports import linearization_text
    from rada_model.linearize import linearize
    from rada_model.parameter_sets import parameter_set
    p = parameter_set(args.params, args.rod_inertia)
    lm = linearize(p, args.subsystem)
    if args.json:
        _print_json(lm.to_json())
    else:
        print(linearization_text(lm, p))
    return 0


def cmd_design(args) -> int:
    from app.reports import design_report
    from rada_model.parameter_sets import parameter_set
    p = parameter_set(args.params)
    obj, text, exp = design_report(args.controller, p, _load_toml(args.weights))
    if args.format == "cpp":
        from controllers.export import cpp_header
        print(cpp_header(args.controller, note=f"parameters {p.name}", **exp), end="")
    elif args.json or args.format == "json":
        _print_json(obj)
    else:
        print(text)
    return 0


def cmd_scenario(args) -> int:
    if getattr(args, "replay", None):  # a robot of `rada sweep --out` (app/robust.py)
        from app.robust import replay
        return replay(args)
    from app.plants import plant_profile, scenario_camera
    from app.reports import scenario_text
    from controllers.steptest import StepScript, run_step_test
    from controllers.targets import thesis_real_robot
    from rada_model.parameter_sets import parameter_set
    from rada_model.simulator import SimConfig
    p = parameter_set(args.params)
    profile = plant_profile(args.profile)  # the plant; the controller is designed on p
    camera = scenario_camera(profile, args.noise)
    recorder = restore = None
    if args.record:
        from app.record.writer import install_signal_flush, open_recorder
        recorder = open_recorder(args.record, mode="scenario", params=p)
        restore = install_signal_flush(recorder)  # Ctrl-C / SIGTERM still leave a valid file
    try:
        r = run_step_test(args.controller, args.axis, p, SimConfig(), camera, args.seed,
                          _load_toml(args.weights),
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
        _print_json(obj)
    else:
        print(scenario_text(r, p, thesis, targets.sections.get(args.controller),
                            plant_name=profile.name if profile else None))
    return 0 if r.status == "ok" else 1


def _run_sim(args) -> int:
    from app.console.server import run_sim
    return run_sim(args)


def _run_hardware(args) -> int:
    from app.console.server import run_hardware
    return run_hardware(args)


def _run_review(args) -> int:
    from app.review.viewer import review
    try:
        return int(review(args.file, web=args.web, port=args.port, grpc_port=args.grpc_port,
                          labels=args.label) or 0)
    except ValueError as e:  # refused before anything starts: one line, exit 2
        raise UsageError(f"rada review: {' '.join(str(e).split())}") from None


def _run_emulator(args) -> int:
    from app.robot.emulator import run_from_args
    return run_from_args(args)


def cmd_keygen(args) -> int:
    from app.link.keys import KEY_FILE_MODE, write_key_file
    from app.link.protocol import KEY_SIZE
    path = write_key_file(args.file)  # ValueError (one line) if it exists or cannot be made
    print(f"wrote a {KEY_SIZE}-byte key to {path} (mode {KEY_FILE_MODE:04o}): copy it to the "
          f"robot and give it to both ends with --key-file {path}")
    return 0


def _run_compare(args) -> int:
    from app.review.compare import run_from_args
    return run_from_args(args)


def _run_export(args) -> int:
    from app.review.export import run_from_args
    try:
        return run_from_args(args)
    except ValueError as e:  # one line, exit 2; nothing written
        raise UsageError(f"rada export: {' '.join(str(e).split())}") from None


def _run_calibrate(args) -> int:
    from app.review.calibrate import run_from_args
    return run_from_args(args)


# ---------------------------------------------------------------------------- parser
# Each command's flags are added by a function of its own, only for the command being run (and
# for every command when a caller asks for the whole parser): the modules they come from (the
# model, the controllers, the console) take seconds to import, which `rada --help`, `rada
# params` or `rada keygen` need not pay.
def _params_flags(sp, rod=True):
    from rada_model.parameter_sets import PARAM_SETS
    sp.add_argument("--params", choices=PARAM_SETS, default="table-4.5",
                    help="parameter set (default table-4.5, the thesis's designs)")
    if rod:
        sp.add_argument("--rod-inertia", choices=("printed", "physical"), default="printed",
                        help="rod term of eq. 4.4 (docs/model-notes.md)")


def _record_flags(sp):
    from app.record.sets import SPLIT_HELP
    sp.add_argument("--record", metavar="FILE.rrd",
                    help="write a Rerun recording (without a footer: verify it with rerun "
                         "rrd verify --check-footers false)")
    sp.add_argument("--record-split", type=_split, metavar="DURATION|SIZE",
                    help=f"with --record: {SPLIT_HELP}; an earlier set of that name is "
                         "replaced")


def _args_params(sp):
    _params_flags(sp)
    sp.add_argument("--json", action="store_true")
    sp.set_defaults(func=cmd_params)


def _args_linearize(sp):
    from rada_model.linearize import SUBSYSTEMS
    _params_flags(sp)
    sp.add_argument("--subsystem", choices=SUBSYSTEMS, default="full")
    sp.add_argument("--json", action="store_true")
    sp.set_defaults(func=cmd_linearize)


def _args_design(sp):
    from controllers import registry
    _params_flags(sp, rod=False)
    sp.add_argument("--controller", choices=registry.DESIGNS, default="lqg")
    sp.add_argument("--weights", metavar="FILE.toml", help="weights (or PID gains) file")
    sp.add_argument("--json", action="store_true")
    sp.add_argument("--format", choices=("text", "json", "cpp"), default="text",
                    help="cpp: a self-contained C++ header for the robot")
    sp.set_defaults(func=cmd_design)


def _args_scenario(sp):
    from app.plants import add_profile_argument
    from controllers import registry
    from controllers.steptest import AXES
    _params_flags(sp, rod=False)
    sp.add_argument("--controller", choices=registry.names("scenario"), default="lqg")
    sp.add_argument("--axis", choices=AXES, default="x")
    sp.add_argument("--weights", metavar="FILE.toml", help="LQG weights or PID gains file")
    sp.add_argument("--noise", action="store_true", help="camera noise on")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--record", metavar="FILE.rrd", help="write a Rerun recording")
    sp.add_argument("--json", action="store_true")
    add_profile_argument(sp)
    sp.add_argument("--replay", metavar="FILE.parquet:K",
                    help="robot K of a `rada sweep --out` file again (its plant, camera, seed "
                         "and controller)")
    sp.set_defaults(func=cmd_scenario)


def _args_sim(sp):
    from app.plants import add_profile_argument
    from controllers import registry
    _params_flags(sp, rod=False)
    sp.add_argument("--host", default="127.0.0.1",
                    help="interface to listen on (default 127.0.0.1; others print a warning)")
    sp.add_argument("--port", type=argtypes.port, default=8080)
    sp.add_argument("--controller", choices=registry.names("console"), default="lqg")
    sp.add_argument("--light", action="store_true",
                    help="no environment map, no shadows: fast on software rendering")
    sp.add_argument("--rate", type=argtypes.positive_float, default=1.0, help="real-time factor")
    _record_flags(sp)
    sp.add_argument("--noise", action="store_true", help="camera noise on at start")
    sp.add_argument("--weights", metavar="FILE.toml",
                    help="LQG weights or PID gains at start (e.g. of rada tune --out)")
    sp.add_argument("--deadman", action="store_true",
                    help="require the hold-to-drive deadman in simulation too")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--duration", type=argtypes.positive_float, metavar="S",
                    help="run S seconds, then exit 0")
    add_profile_argument(sp)
    sp.set_defaults(func=_run_sim)


def _args_hardware(sp):
    from app.plants import add_profile_argument
    from controllers.scripts import SCENARIOS
    _params_flags(sp, rod=False)
    sp.add_argument("--telemetry-port", type=argtypes.port, required=True,
                    help="UDP port the robot sends telemetry to")
    sp.add_argument("--robot", required=True, metavar="HOST:PORT",
                    help="the robot's command port")
    sp.add_argument("--host", default="127.0.0.1", help="interface for the browser console")
    sp.add_argument("--port", type=argtypes.port, default=8080, help="browser console port")
    _record_flags(sp)
    sp.add_argument("--light", action="store_true")
    sp.add_argument("--duration", type=argtypes.positive_float, metavar="S",
                    help="run S seconds, then exit 0")
    sp.add_argument("--key-file", metavar="FILE",
                    help="the link's shared key (`rada keygen FILE`; the robot needs the same "
                         "file): tag every command, accept only authenticated, fresh telemetry")
    sp.add_argument("--mocap", metavar="TYPE[:HOST]",
                    help="motion capture beside the robot: mock, vrpn, optitrack (NatNet), "
                         "vicon or qualisys with its HOST (the [mocap] extra), or "
                         "replay:FILE.csv|FILE.rrd; logged as /mocap, drawn as an outline")
    sp.add_argument("--mocap-body", metavar="NAME", default="rada",
                    help="the rigid body to follow (default rada)")
    add_profile_argument(sp, help="the shadow simulation's plant (default: the --params model)")
    sp.add_argument("--scenario", choices=SCENARIOS, default=None,
                    help="headless: play this script (the thesis's step test, or excite for "
                         "rada calibrate) and exit when done; only on a robot that reports "
                         "itself simulated (the emulator)")
    sp.set_defaults(func=_run_hardware)


def _args_keygen(sp):
    sp.add_argument("file", metavar="FILE", help="the key file to create (never overwritten)")
    sp.set_defaults(func=cmd_keygen)


def _args_review(sp):
    sp.add_argument("file", metavar="FILE.rrd", nargs="+",
                    help="recordings; the base name of a split set (run.rrd, if no such file "
                         "exists) stands for its parts run-0001.rrd, run-0002.rrd, ...; several "
                         "runs are shown side by side, each under its label, lined up on the "
                         "step's start when every run has one")
    sp.add_argument("--label", metavar="NAME", action="append", default=None,
                    help="a run's label and prefix (once per run, in the order of the runs; "
                         "default: each file's stem)")
    sp.add_argument("--web", action="store_true",
                    help="the web viewer on 127.0.0.1 (the default without a display); prints "
                         "the URL to open")
    sp.add_argument("--port", type=argtypes.port, default=None,
                    help="web viewer HTTP port (default 9090; 0: any free port)")
    sp.add_argument("--grpc-port", type=argtypes.port, default=None,
                    help="web viewer: the gRPC port it loads the data from (default 9876; 0: "
                         "any free port); tunnel both ports to view from another machine")
    sp.set_defaults(func=_run_review)


def _args_emulator(sp):
    from app.robot.emulator import add_arguments
    add_arguments(sp)
    sp.set_defaults(func=_run_emulator)


def _args_compare(sp):
    from app.review.compare import add_arguments
    add_arguments(sp)
    sp.set_defaults(func=_run_compare)


def _args_export(sp):
    from app.review.export import add_arguments
    add_arguments(sp)
    sp.set_defaults(func=_run_export)


def _args_calibrate(sp):
    from app.review.calibrate import add_arguments
    add_arguments(sp)
    sp.set_defaults(func=_run_calibrate)


# Robust design (app/robust.py, app/tuning.py): Monte Carlo over the robot's uncertainty,
# weights tuned to a spec.
def _args_sweep(sp):
    from app.robust import add_sweep_arguments, run_sweep
    from rada_model.parameter_sets import PARAM_SETS
    add_sweep_arguments(sp, PARAM_SETS)
    sp.set_defaults(func=run_sweep)


def _args_tune(sp):
    from app.tuning import add_tune_arguments, run_tune
    from rada_model.parameter_sets import PARAM_SETS
    add_tune_arguments(sp, PARAM_SETS)
    sp.set_defaults(func=run_tune)


COMMANDS = (
    ("params", "print the parameter table", _args_params),
    ("linearize", "A, B, W, C, D_U, D_w about eq. 6.5", _args_linearize),
    ("design", "design a controller from the linearised model", _args_design),
    ("scenario", "the thesis's 0 -> 0.35 -> 0 m/s step test", _args_scenario),
    ("sim", "the simulator in real time with the browser console (the default)", _args_sim),
    ("hardware", "the console for the real robot (or its emulator)", _args_hardware),
    ("keygen", "write a random key for the authenticated robot link", _args_keygen),
    ("review", "open the Rerun viewer on a recording (or a set), or on several runs side by "
               "side", _args_review),
    ("robot-emulator", "a separate process that behaves like the robot over the wire "
                       "protocol", _args_emulator),
    ("compare", "a recorded run of the robot against the shadow simulation (thesis 5.5.1)",
     _args_compare),
    ("export", "a recording's time series as a table (CSV, Parquet) for pandas or MATLAB",
     _args_export),
    ("calibrate", "fit a plant profile to the robot's logs (or to step-test figures, "
                  "--targets)", _args_calibrate),
    ("sweep", "the step test on N robots drawn from an uncertainty file: success rate, "
              "percentiles, sensitivities, worst robots", _args_sweep),
    ("tune", "LQG weights that meet time-domain specs on the step test (CMA-ES), for the "
             "nominal robot or the worst of N", _args_tune),
)
"""Every command: its name, its line in ``rada --help`` and the function adding its flags."""


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The command line's parser: every command, with the flags of ``command`` only (of all of
    them when ``None``)."""
    ap = _Parser(prog="rada", description="RADA console: simulate, tune, drive and review the "
                 "2-DOF pendulum on an omnidirectional robot.")
    sub = ap.add_subparsers(dest="command", parser_class=_Parser)
    for name, text, add_flags in COMMANDS:
        sp = sub.add_parser(name, help=text)
        if command is None or command == name:
            add_flags(sp)
    return ap


def _split(text: str):
    from app.record.sets import parse_split
    try:
        return parse_split(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("--record-split ")) from None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        if not argv or argv[0].startswith("-") and argv[0] not in ("-h", "--help"):
            argv = ["sim", *argv]  # plain `rada` is `rada sim`
        ap = build_parser(argv[0])  # only that command's flags (COMMANDS)
        args = ap.parse_args(argv)
        if args.command is None:
            ap.print_help()
            return 0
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
