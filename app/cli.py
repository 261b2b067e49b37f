"""``rada``: the command line. Every sub-command prints readable text by default and JSON with
``--json``; every bad input is one line on stderr and a non-zero exit, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: fast small designs


class UsageError(Exception):
    """A user mistake: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not argparse's usage dump
        raise UsageError(f"{self.prog}: {message}")


# ---------------------------------------------------------------------------- formatting
def format_matrix(name: str, M, row_names=None, col_names=None, width: int = 12) -> str:
    """A labelled, aligned matrix for the terminal."""
    import numpy as np
    M = np.atleast_2d(np.asarray(M, dtype=float))
    rows = row_names or [str(i) for i in range(M.shape[0])]
    cols = col_names or [str(j) for j in range(M.shape[1])]
    rw = max([len(r) for r in rows] + [4])

    def cell(v):
        if v == 0.0:
            return "0".rjust(width)
        a = abs(v)
        s = f"{v:.4e}" if (a < 1e-3 or a >= 1e5) else f"{v:.5g}"
        return s.rjust(width)

    out = [f"{name} ({M.shape[0]}x{M.shape[1]})",
           " " * rw + " " + "".join(c[:width - 1].rjust(width) for c in cols)]
    for r, row in zip(rows, M):
        out.append(r.ljust(rw) + " " + "".join(cell(v) for v in row))
    return "\n".join(out)


def _poles_text(poles) -> str:
    import numpy as np
    p = sorted(np.asarray(poles, dtype=complex), key=lambda z: -abs(z))
    return ", ".join(f"{z.real:.5f}{z.imag:+.5f}j" if abs(z.imag) > 1e-9 else f"{z.real:.5f}"
                     for z in p)


def _emit(args, obj, text: str) -> None:
    if getattr(args, "json", False):
        print(json.dumps(obj, indent=None, allow_nan=False))
    else:
        print(text)


# ---------------------------------------------------------------------------- commands
def cmd_params(args) -> int:
    from rada_model.parameter_sets import parameter_set
    p = parameter_set(args.params, args.rod_inertia)
    rows = p.table()
    if args.json:
        print(json.dumps({n: {"value": v, "unit": u, "source": s} for n, v, u, s in rows}))
        return 0
    w = max(len(r[0]) for r in rows)
    print(f"RADA parameters, set {p.name} (rod inertia: {p.rod_inertia})")
    for n, v, u, s in rows:
        val = f"{v:.6g}" if isinstance(v, float) else str(v)
        print(f"  {n.ljust(w)}  {val:>14}  {u:<18} {s}")
    return 0


def cmd_linearize(args) -> int:
    from rada_model.linearize import linearize
    from rada_model.parameter_sets import parameter_set
    p = parameter_set(args.params, args.rod_inertia)
    lm = linearize(p, args.subsystem)
    if args.json:
        _emit(args, lm.to_json(), "")
        return 0
    parts = [f"RADA linearisation about eq. 6.5, parameters {p.name}, subsystem {lm.subsystem}",
             f"u_nom = {lm.u_nom:.4f}   G_B = 1/min(max|B|) = {lm.G_B:.4f} (eq. 6.13)", ""]
    s, u, w, y = list(lm.states), list(lm.inputs), list(lm.disturbances), list(lm.outputs)
    parts += [format_matrix("A", lm.A, s, s), "", format_matrix("B", lm.B, s, u), "",
              format_matrix("W", lm.W, s, w), "", format_matrix("C", lm.C, y, s), "",
              format_matrix("D_U", lm.D_U, y, u), "", format_matrix("D_w", lm.D_w, y, w)]
    print("\n".join(parts))
    return 0


def _load_weights(path):
    if path is None:
        return None
    from controllers.weights import read_toml
    return read_toml(path)


def design_object(controller: str, params, weights_data=None) -> tuple[dict, str, dict]:
    """(JSON object, readable text, C++ export arguments) of ``rada design``."""
    from controllers import lqg
    from controllers.pid import LOOPS, PIDGains, PIDSet
    from rada_model.linearize import linearize
    if controller == "pid":
        gains = PIDGains.from_mapping(weights_data) if weights_data is not None else None
        pid = PIDSet.for_params(params, gains)
        A, B, C, D = pid.state_space()
        poles = lqg.plant_loop_poles(linearize(params), A, B, C, D, pid.Ts)
        from rada_model.names import INPUT_NAMES, OUTPUT_NAMES, REF_NAMES
        states = tuple(f"{k}_{n}" for n in LOOPS for k in ("int", "filt"))
        inputs = REF_NAMES + OUTPUT_NAMES
        obj = {"controller": "pid", "Ts": pid.Ts, "G_B": None, "A": A.tolist(),
               "B": B.tolist(), "C": C.tolist(), "D": D.tolist(), "states": list(states),
               "inputs": list(inputs), "outputs": list(INPUT_NAMES),
               "poles": lqg._pole_list(poles), "discretization": pid.discretization,
               "gains": pid.gains.as_mapping(),
               "note": "state space exact at yaw 0 (velocity loops run in the robot frame)"}
        text = "\n".join([
            f"RADA PID set (Tables 5.1-5.3), {pid.discretization} at {1 / pid.Ts:g} Hz, "
            f"mixing eq. 5.1", "",
            "\n".join(f"  {n:<6} P={g['P']:<9g} I={g['I']:<9g} D={g['D']:<9g} N={g['N']:g}"
                      for n, g in pid.gains.as_mapping().items()), "",
            format_matrix("A", A, list(states), list(states)), "",
            format_matrix("B", B, list(states), list(inputs)), "",
            format_matrix("C", C, list(INPUT_NAMES), list(states)), "",
            format_matrix("D", D, list(INPUT_NAMES), list(inputs)), "",
            f"closed-loop poles (linear plant, largest |z| = {max(abs(complex(*z)) for z in obj['poles']):.5f}):",
            "  " + _poles_text(poles)])
        return obj, text, dict(A=A, B=B, C=C, D=D, Ts=pid.Ts, states=states, inputs=inputs,
                               outputs=INPUT_NAMES)
    d = lqg.design(params, controller, weights_data)
    obj = d.to_json()
    s, i, o = list(d.states), list(d.inputs), list(d.outputs)
    text = "\n".join([
        f"RADA {controller} design (eq. 6.21), Ts = {d.Ts:g} s, G_B = {d.G_B:.4f}, "
        f"designed in {d.design_time_s * 1e3:.2f} ms", "",
        format_matrix("A_lqg", d.A_lqg, s, s), "", format_matrix("B_lqg", d.B_lqg, s, i), "",
        format_matrix("C_lqg", d.C_lqg, o, s), "", format_matrix("D_lqg", d.D_lqg, o, i), "",
        f"regulator poles: {_poles_text(d.poles_reg)}",
        f"estimator poles: {_poles_text(d.poles_est)}",
        f"closed loop: largest |z| = {d.max_pole:.5f}"])
    return obj, text, dict(A=d.A_lqg, B=d.B_lqg, C=d.C_lqg, D=d.D_lqg, Ts=d.Ts, states=s,
                           inputs=i, outputs=o)


def cmd_design(args) -> int:
    from rada_model.parameter_sets import parameter_set
    p = parameter_set(args.params)
    data = _load_weights(args.weights)
    obj, text, exp = design_object(args.controller, p, data)
    if args.format == "cpp":
        from controllers.export import cpp_header
        print(cpp_header(args.controller, note=f"parameters {p.name}", **exp), end="")
    elif args.json or args.format == "json":
        print(json.dumps(obj, allow_nan=False))
    else:
        print(text)
    return 0


# Qualitative claims of the thesis about the step tests (its numbers are withheld in our copy).
THESIS_SAYS = {
    "lqg": "faster rejection and smaller accelerating peak than PID; larger stopping peak; "
           "cart accelerates and stops more slowly than PID (6.3.1)",
    "lqg-split": "cart faster than full LQG, slower than PID, overshoots; rejection faster "
                 "than PID, slower than full LQG; peak worse than both (7.4)",
    "lqg-pendulum-openloop": "rejection faster than PID, slower than full LQG; peak larger "
                             "than both (7.2.1)",
    "pid": "reference set for the comparisons of 6.3.1 (5.5.2)",
}


def cmd_scenario(args) -> int:
    from controllers.metrics import METRIC_KEYS
    from controllers.steptest import run_step_test
    from rada_model.parameter_sets import parameter_set
    from rada_model.simulator import CAMERA_NOISE_TYPICAL, CameraConfig, SimConfig
    p = parameter_set(args.params)
    camera = CameraConfig(noise_std=CAMERA_NOISE_TYPICAL if args.noise else (0.0,) * 5)
    recorder, restore = None, None
    if args.record:
        from app.recorder import install_signal_flush, open_recorder
        recorder = open_recorder(args.record, mode="scenario", params=p)
        restore = install_signal_flush(recorder)  # Ctrl-C / SIGTERM still leave a valid file
    try:
        r = run_step_test(args.controller, args.axis, p, SimConfig(), camera, args.seed,
                          _load_weights(args.weights),
                          on_step=recorder.scenario_hook() if recorder else None)
        if recorder is not None:
            recorder.log_metrics(f"{args.controller} {args.axis}", r.metrics)
    finally:
        if recorder is not None:
            recorder.close()
            restore()
    if args.json:
        print(json.dumps(r.to_json(), allow_nan=False))
        return 0 if r.status == "ok" else 1
    units = {"rise_s": "s", "stop_s": "s", "overshoot_mps": "m/s", "peak_accel_deg": "deg",
             "peak_stop_deg": "deg", "reject_accel_s": "s", "reject_stop_s": "s"}
    lines = [f"RADA step test: {args.controller}, {args.axis} axis, 0 -> 0.35 -> 0 m/s "
             f"(parameters {p.name}); run {r.status}", ""]
    for k in METRIC_KEYS:
        v = r.metrics[k]
        lines.append(f"  {k:<16} {('%.3f' % v) if v is not None else 'never':>9} {units[k]}")
    lines += ["", f"  thesis: {THESIS_SAYS[args.controller]}",
              "  (the thesis's measured figures are withheld from this project's copy)"]
    print("\n".join(lines))
    return 0 if r.status == "ok" else 1


# ---------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    from controllers.steptest import AXES, SCENARIO_CONTROLLERS
    from rada_model.linearize import SUBSYSTEMS
    from rada_model.parameter_sets import PARAM_SETS
    ap = _Parser(prog="rada", description="RADA console: simulate, tune, drive and review the "
                 "2-DOF pendulum on an omnidirectional robot.")
    sub = ap.add_subparsers(dest="command", parser_class=_Parser)

    def params_flags(sp, rod=True):
        sp.add_argument("--params", choices=PARAM_SETS, default="table-4.5",
                        help="parameter set (default table-4.5, the thesis's designs)")
        if rod:
            sp.add_argument("--rod-inertia", choices=("printed", "physical"), default="printed",
                            help="rod term of eq. 4.4 (ERRATA)")

    sp = sub.add_parser("params", help="print the parameter table")
    params_flags(sp)
    sp.add_argument("--json", action="store_true")
    sp.set_defaults(func=cmd_params)

    sp = sub.add_parser("linearize", help="A, B, W, C, D_U, D_w about eq. 6.5")
    params_flags(sp)
    sp.add_argument("--subsystem", choices=SUBSYSTEMS, default="full")
    sp.add_argument("--json", action="store_true")
    sp.set_defaults(func=cmd_linearize)

    sp = sub.add_parser("design", help="design a controller from the linearised model")
    params_flags(sp, rod=False)
    sp.add_argument("--controller", choices=("pid", "lqg", "lqg-pendulum", "lqg-bot"),
                    default="lqg")
    sp.add_argument("--weights", metavar="FILE.toml", help="weights (or PID gains) file")
    sp.add_argument("--json", action="store_true")
    sp.add_argument("--format", choices=("text", "json", "cpp"), default="text",
                    help="cpp: a self-contained C++ header for the robot")
    sp.set_defaults(func=cmd_design)

    sp = sub.add_parser("scenario", help="the thesis's 0 -> 0.35 -> 0 m/s step test")
    params_flags(sp, rod=False)
    sp.add_argument("--controller", choices=SCENARIO_CONTROLLERS, default="lqg")
    sp.add_argument("--axis", choices=AXES, default="x")
    sp.add_argument("--weights", metavar="FILE.toml", help="LQG weights file (lqg only)")
    sp.add_argument("--noise", action="store_true", help="camera noise on")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--record", metavar="FILE.rrd", help="write a Rerun recording")
    sp.add_argument("--json", action="store_true")
    sp.set_defaults(func=cmd_scenario)

    sp = sub.add_parser("sim", help="the simulator in real time with the browser console "
                        "(the default)")
    params_flags(sp, rod=False)
    sp.add_argument("--host", default="127.0.0.1",
                    help="interface to listen on (default 127.0.0.1; others print a warning)")
    sp.add_argument("--port", type=_port, default=8080)
    sp.add_argument("--controller", choices=("lqg", "pid", "lqg-split"), default="lqg")
    sp.add_argument("--light", action="store_true",
                    help="no environment map, no shadows: fast on software rendering")
    sp.add_argument("--rate", type=_positive_float, default=1.0, help="real-time factor")
    sp.add_argument("--record", metavar="FILE.rrd", help="write a Rerun recording")
    sp.add_argument("--noise", action="store_true", help="camera noise on at start")
    sp.add_argument("--deadman", action="store_true",
                    help="require the hold-to-drive deadman in simulation too")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--duration", type=_positive_float, metavar="S",
                    help="run S seconds, then exit 0")
    sp.set_defaults(func=_run_sim)

    sp = sub.add_parser("hardware", help="the console for the real robot (or its emulator)")
    params_flags(sp, rod=False)
    sp.add_argument("--telemetry-port", type=_port, required=True,
                    help="UDP port the robot sends telemetry to")
    sp.add_argument("--robot", required=True, metavar="HOST:PORT",
                    help="the robot's command port")
    sp.add_argument("--host", default="127.0.0.1", help="interface for the browser console")
    sp.add_argument("--port", type=_port, default=8080, help="browser console port")
    sp.add_argument("--record", metavar="FILE.rrd", help="write a Rerun recording")
    sp.add_argument("--light", action="store_true")
    sp.add_argument("--duration", type=_positive_float, metavar="S",
                    help="run S seconds, then exit 0")
    sp.set_defaults(func=_run_hardware)

    sp = sub.add_parser("review", help="open the Rerun viewer on a recording")
    sp.add_argument("file", metavar="FILE.rrd")
    sp.add_argument("--web", action="store_true", help="the web viewer on localhost")
    sp.add_argument("--port", type=_port, default=None, help="web viewer port")
    sp.set_defaults(func=_run_review)

    from app import emulator
    sp = sub.add_parser("robot-emulator", help="a separate process that behaves like the robot "
                        "over the wire protocol")
    emulator.add_arguments(sp)
    sp.set_defaults(func=emulator.run_from_args)

    from app import compare
    sp = sub.add_parser("compare", help="a recorded run of the robot against the shadow "
                        "simulation (thesis 5.5.1)")
    compare.add_arguments(sp)
    sp.set_defaults(func=compare.run_from_args)

    return ap


def _run_hardware(args) -> int:
    from app.console import run_hardware
    return run_hardware(args)


def _run_review(args) -> int:
    from app.recorder import review
    return int(review(args.file, web=args.web, port=args.port) or 0)


def _run_sim(args) -> int:
    from app.console import run_sim
    return run_sim(args)


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0..65535, got {v}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (v > 0 and v == v and v != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return v


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        ap = build_parser()
        if not argv or argv[0].startswith("-") and argv[0] not in ("-h", "--help"):
            argv = ["sim", *argv]  # plain `rada` is `rada sim`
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
