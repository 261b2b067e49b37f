"""``rada hardware``: the console for the real robot (or its emulator) over the UDP link, with a
shadow simulation beside it; ``--scenario`` plays a script headless (``app.console.scripted``)
on a robot that reports itself simulated."""

from __future__ import annotations

import argparse
import sys

from app import argtypes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--params``, ``--telemetry-port``, ``--robot``, ``--host``, ``--port``, ``--record``,
    ``--record-split``, ``--light``, ``--duration``, ``--key-file``, ``--mocap``,
    ``--mocap-body``, ``--teleop``, ``--profile``, ``--scenario``, ``--weights``, ``--no-gate``,
    ``--preview``."""
    from app.plants import add_profile_argument
    from controllers.scripts import SCENARIOS
    argtypes.add_params_arguments(parser, rod=False)
    parser.add_argument("--telemetry-port", type=argtypes.port, required=True,
                        help="UDP port the robot sends telemetry to")
    parser.add_argument("--robot", required=True, metavar="HOST:PORT",
                        help="the robot's command port")
    parser.add_argument("--host", default="127.0.0.1", help="interface for the browser console")
    parser.add_argument("--port", type=argtypes.port, default=8080, help="browser console port")
    argtypes.add_record_arguments(parser)
    parser.add_argument("--light", action="store_true")
    parser.add_argument("--duration", type=argtypes.positive_float, metavar="S",
                        help="run S seconds, then exit 0")
    parser.add_argument("--key-file", metavar="FILE", type=argtypes.input_file("key file", "key"),
                        help="the link's shared key (`rada keygen FILE`; the robot needs the "
                             "same file): tag every command, accept only authenticated, fresh "
                             "telemetry")
    parser.add_argument("--unauthenticated", action="store_true",
                        help="without --key-file, drive a robot that does not report itself "
                             "simulated anyway (refused by default: anyone on the network could "
                             "drive it too)")
    parser.add_argument("--mocap", metavar="TYPE[:HOST]", type=argtypes.MocapArg(),
                        help="motion capture beside the robot: mock, vrpn, optitrack (NatNet), "
                             "vicon or qualisys with its HOST (the [mocap] extra), or "
                             "replay:FILE.csv|FILE.rrd; logged as /mocap, drawn as an outline")
    parser.add_argument("--mocap-body", metavar="NAME", default="rada",
                        help="the rigid body to follow (default rada)")
    argtypes.add_teleop_argument(parser)
    add_profile_argument(parser,
                         help="the shadow simulation's plant (default: the --params model)")
    parser.add_argument("--scenario", choices=SCENARIOS, default=None,
                        help="headless: play this script (the thesis's step test, or excite "
                             "for rada calibrate) and exit when done; only on a robot that "
                             "reports itself simulated (the emulator)")
    parser.add_argument("--weights", metavar="FILE.toml", default=None,
                        type=argtypes.input_file("weights file"),
                        help="with --scenario: send this design (LQG weights or PID gains, "
                             "e.g. of rada tune --out) first, designed on --params, and wait "
                             "until the robot reports it in force (exit 2 with the robot's "
                             "reason if it refuses it); it must pass the Monte Carlo gate "
                             "first (every robot of the Robustness folder's, drawn from the "
                             "uncertainty file, holds the step test)")
    parser.add_argument("--no-gate", action="store_true",
                        help="with --weights: send the design without the Monte Carlo gate "
                             "(the robot's own checks and watchdog still apply)")
    from app.experiment_args import add_preview_argument
    from controllers.onboard import MAX_ONBOARD_PREVIEW
    add_preview_argument(parser, help="the preview N of the robot's built-in lqg-preview "
                                      "(rada robot-emulator --preview N): what the shadow "
                                      "flies for it, as the telemetry names the controller "
                                      f"but not its N (default 0; the robot holds "
                                      f"0..{MAX_ONBOARD_PREVIEW})")


def check_ports(robot: tuple[str, int], telemetry_port: int) -> None:
    """Refuse a telemetry port that is the robot's own command port on this machine: the
    console would receive its own commands as telemetry and send them to itself.

    Raises
    ------
    ValueError
        One line naming both flags.
    """
    import socket
    host, port = robot
    if telemetry_port != port:
        return
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind((host, 0))  # an address of this machine
    except OSError:
        return  # the robot is another machine: the ports may well be equal
    raise ValueError(f"--telemetry-port {telemetry_port} is the robot's own command port "
                     f"(--robot {host}:{port}, on this machine): give the telemetry a port "
                     "of its own")


def check_link(robot: tuple[str, int], telemetry_port: int,
               telemetry_host: str = "127.0.0.1") -> None:
    """Refuse, before anything starts, a robot address that does not resolve and a telemetry
    port taken on ``telemetry_host`` (the session's receiver would fail only after the
    browser's server had started).

    Raises
    ------
    ValueError
        One line naming the flag.
    """
    import errno
    import socket
    host, port = robot
    argtypes.resolve(host, port, "--robot", socket.SOCK_DGRAM)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((telemetry_host, telemetry_port))
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise ValueError(f"--telemetry-port {telemetry_port} is taken on "
                                 f"{telemetry_host} (another console or program receives "
                                 "there): choose another port, or --telemetry-port 0 for "
                                 "any free one") from None
            raise ValueError(f"--telemetry-port {telemetry_port}: cannot receive on "
                             f"{telemetry_host}: {e.strerror or e}") from None


def unkeyed_warning(telemetry_port: int) -> str:
    """What ``rada hardware`` prints at start without a key file."""
    return (f"WARNING: no --key-file: the robot link is not authenticated; any host that can "
            f"reach the robot's command port can drive the robot, and any that can reach UDP "
            f"port {telemetry_port} can feed this console telemetry (create a key with "
            f"`rada keygen FILE` and give it to both ends with --key-file FILE)")


def checked_design(params, path: str, gate: bool = True) -> tuple[bytes, str, dict]:
    """(blob, label, weights or gains) of the design in ``path`` on ``params``: refused
    (``ValueError``, one line) if it is not a design, if its nominal closed loop is not
    stable, or if it fails the Monte Carlo gate (unless ``gate`` is False)."""
    from pathlib import Path

    from app.console.designer import design_runtime
    from app.console.tuning import monte_carlo_gate
    from controllers.onboard import encode_blob
    from controllers.weights import kind_of
    from rada_model.linearize import linearize
    data = argtypes.read_toml(path)
    name = data.get("controller", kind_of(data))
    if name not in ("lqg", "pid"):
        raise ValueError(f"{path}: a design to send is LQG weights or PID gains, not {name}")
    try:
        rt, info = design_runtime(params, linearize(params), name, data)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    label = Path(path).name
    if gate:
        ok, line = monte_carlo_gate(params, name, data)
        if not ok:
            raise ValueError(f"{path}: {line}")
        print(f"RADA {label}: {line}", flush=True)
    else:
        print(f"RADA {label}: sent without the Monte Carlo gate (--no-gate)", flush=True)
    return encode_blob(rt), label, {k: v for k, v in data.items() if k != "controller"}


def run(args: argparse.Namespace) -> int:
    """Run the console (or the headless script) until it ends; returns its exit code."""
    from app.argtypes import check_listen
    from app.console.process import SessionSpec
    from app.console.server import LOOPBACK, run_console
    from app.link.keys import load_key
    from app.link.sockets import parse_hostport
    from app.plants import plant_profile
    from rada_model.parameter_sets import parameter_set
    robot = parse_hostport(args.robot)
    if getattr(args, "unauthenticated", False) and args.key_file is not None:
        raise ValueError("--unauthenticated and --key-file contradict each other: a key "
                         "authenticates the link")
    from controllers.onboard import check_onboard_preview
    check_onboard_preview(args.preview)  # a built-in preview the robot cannot hold: one line
    check_ports(robot, args.telemetry_port)
    check_link(robot, args.telemetry_port)
    if not getattr(args, "scenario", None):
        check_listen(args.host, args.port)  # one line, before anything starts
    key = load_key(args.key_file)  # a bad key file: one line, exit 2, before anything starts
    shadow = plant_profile(getattr(args, "profile", None))  # the shadow's plant
    spec = SessionSpec("hardware", parameter_set(args.params), record=args.record,
                       record_split=args.record_split, telemetry_port=args.telemetry_port,
                       robot=robot, key=key, mocap=args.mocap, mocap_body=args.mocap_body,
                       plants={shadow.name: shadow} if shadow else None,
                       unauthenticated=bool(getattr(args, "unauthenticated", False)),
                       teleop=argtypes.teleop_settings(args),
                       preview=args.preview).validate()
    if key is None:
        print(unkeyed_warning(args.telemetry_port), file=sys.stderr, flush=True)
    weights = getattr(args, "weights", None)
    if weights is not None and not getattr(args, "scenario", None):
        raise ValueError("--weights needs --scenario (headless); in the browser console load "
                         "the file in the Design files folder")
    if getattr(args, "no_gate", False) and weights is None:
        raise ValueError("--no-gate goes with --weights")
    if getattr(args, "scenario", None):  # headless: no browser, exits when the script is done
        from app.console.scripted import run_scripted
        blob, label, data = (None, "", None) if weights is None else checked_design(
            spec.params, weights, gate=not args.no_gate)
        return run_scripted(spec, args.scenario, blob, label, data)

    def banner(c) -> str:
        auth = "authenticated" if key is not None else "NOT authenticated"
        return (f"RADA console (hardware: telemetry on {LOOPBACK}:"
                f"{c.session.info.get('telemetry_port')}, robot {robot[0]}:{robot[1]}, link "
                f"{auth}): {c.url}")

    def refused(c) -> str:
        snap = c.session.latest
        return snap.refused if snap is not None else ""

    console = run_console(spec, args.host, args.port, args.light, args.duration, banner,
                          refused)
    print(final_line(console.session.final, console.session.latest), flush=True)
    if refused(console):
        raise ValueError(refused(console))  # one line, exit 2: nothing was commanded
    return 1 if console.died else 0


def final_line(final: dict, latest) -> str:
    """The summary ``rada hardware`` prints when it stops: the session's own counts, or, if
    the session process died before it could send them, those of its last snapshot, said so.
    """
    if final:
        f = final
        reasons = ", ".join(f"{r} {n}" for r, n in f.get("dropped_by", {}).items())
        return (f"RADA console stopped: {f.get('accepted', 0)} telemetry packets accepted, "
                f"{f.get('dropped', 0)} dropped{f' ({reasons})' if reasons else ''}, "
                f"{f.get('lost', 0)} lost, {f.get('packets_logged', 0)} logged")
    if latest is None:
        return "RADA console stopped: the session process ended before its first snapshot"
    h = latest.health
    reasons = ", ".join(f"{r} {n}" for r, n in h.dropped_by)
    return (f"RADA console stopped: the session process died; as of its last snapshot "
            f"{h.accepted} telemetry packets accepted, {h.dropped} dropped"
            f"{f' ({reasons})' if reasons else ''}, {h.lost} lost, {h.logged} logged")
