"""Starting and stopping the console: the session process, the viser server and the dashboard.

``rada sim`` (and plain ``rada``) runs the simulator in real time under the LQG with the browser
console on 127.0.0.1:8080; ``rada hardware`` drives the robot (or its emulator) over UDP. Either
way the session (loop, controller or link, recorder) runs in a process of its own
(``app.console.process``) and this process serves the browsers. Ctrl-C or SIGTERM stops the
session, closes the recording and frees the port. Binding anything but loopback prints a
warning: viser has no authentication, so anyone who can reach the port can drive the robot.
"""

from __future__ import annotations

import ipaddress
import sys
from dataclasses import dataclass

from app import runtime
from app.console.process import SessionProcess, SessionSpec
from app.console.session import SessionConfig

LOOPBACK = "127.0.0.1"


def is_loopback(host: str) -> bool:
    """``host`` is a loopback address (or ``localhost``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def host_warning(host: str) -> str | None:
    """The warning to print for a console bound to ``host`` (None for loopback)."""
    if is_loopback(host):
        return None
    return (f"WARNING: the console is listening on {host}: anyone on that network can open it "
            f"and drive the robot (viser has no authentication). Use --host {LOOPBACK} and an "
            f"SSH tunnel (ssh -N -L PORT:{LOOPBACK}:PORT THIS-HOST; README) unless you mean it.")


@dataclass
class Console:
    """A running console: ``close()`` stops it."""

    server: object
    session: SessionProcess
    dashboard: object
    url: str

    def close(self) -> None:
        self.dashboard.stop()
        self.session.stop()
        self.server.stop()


def start_console(spec: SessionSpec, host: str = LOOPBACK, port: int = 8080,
                  light: bool = False, on_compile=None) -> Console:
    """The session process of ``spec`` and the browser console for it; everything started, or
    everything undone.

    Parameters
    ----------
    spec : SessionSpec
        The session to run (simulator or hardware).
    host, port : str, int
        Where the browsers connect.
    light : bool
        No environment map and no shadows (fast on software rendering).
    on_compile : callable, optional
        Called with a message when the compiled simulator has to be built first (the first
        start on a machine takes a minute).

    Raises
    ------
    ValueError
        A recording that cannot be opened, a port that cannot be bound.
    """
    if spec.record:
        from app.record.writer import check_recording_path
        check_recording_path(spec.record)  # a one-line error before anything starts
    if on_compile is not None:
        from rada_model import compiled_cache_is_warm
        if not compiled_cache_is_warm():
            on_compile("compiling the simulator (first start on this machine: about a minute)")
    session = SessionProcess(spec)
    session.launch()  # its start-up (imports, the session) overlaps viser's import here
    try:
        import viser

        from app.console.dashboard import Dashboard
        server = viser.ViserServer(host=host, port=port, verbose=False)
    except OSError as e:
        session.stop()
        raise ValueError(f"cannot listen on {host}:{port}: {e.strerror or e}") from None
    except BaseException:
        session.stop()
        raise
    try:
        session.wait_started()
    except BaseException:
        server.stop()
        raise
    dashboard = None
    try:
        dashboard = Dashboard(server, session, spec.params, light=light)
        dashboard.start()
    except BaseException:  # everything started, or everything undone
        if dashboard is not None:
            dashboard.stop()
        session.stop()
        server.stop()
        raise
    # Everything imported and built so far lives as long as the console: out of the garbage
    # collector's sight (app.runtime), the render loop never stalls on a full collection.
    runtime.realtime_process()
    shown = LOOPBACK if host in ("0.0.0.0", "::") else host
    return Console(server, session, dashboard, f"http://{shown}:{server.get_port()}")


def run_console(spec: SessionSpec, host: str, port: int, light: bool,
                duration: float | None, banner) -> Console:
    """Run a console until Ctrl-C, SIGTERM or the end of ``duration``; returns it stopped.

    ``banner(console)`` gives the line printed once it is up.
    """
    warning = host_warning(host)
    if warning:
        print(warning, file=sys.stderr, flush=True)
    with runtime.stop_on_signals() as stop:
        console = start_console(spec, host, port, light,
                                on_compile=lambda text: print(text, flush=True))
        try:
            print(banner(console), flush=True)
            print(runtime.realtime_line(), flush=True)
            if spec.record:
                print(f"recording to {recording_banner(spec.record, spec.record_split)}",
                      flush=True)
            stop.wait(duration)  # until a signal, or the end of --duration
        finally:
            console.close()
    return console


def recording_banner(record: str, split) -> str:
    """``run.rrd``, or with a split ``run-0001.rrd, run-0002.rrd, ... (a new file every 1 h of
    recorded time)``."""
    if split is None:
        return record
    from app.record.sets import part_path
    return (f"{part_path(record, 1)}, {part_path(record, 2)}, ... (a new file "
            f"{split.describe()})")


def run_sim(args) -> int:
    """The ``rada sim`` command."""
    from app.plants import plant_choices, plant_profile
    from rada_model.parameter_sets import parameter_set
    weights = None
    if getattr(args, "weights", None):  # LQG weights or PID gains (e.g. of `rada tune`)
        from controllers import registry
        from controllers.weights import read_toml
        weights = read_toml(args.weights)
        weights_for = "lqg" if "Q_x" in weights else "pid"
        registry.build(weights_for, parameter_set(args.params), weights)  # one-line refusal
    config = SessionConfig(controller=args.controller, rate=args.rate,
                           deadman_required=args.deadman, noise=args.noise,
                           seed=args.seed, weights=weights).validate()
    params = parameter_set(args.params)
    plants, plant = plant_choices(params, plant_profile(getattr(args, "profile", None)))
    spec = SessionSpec("sim", params, config=config, record=args.record,
                       record_split=args.record_split, plants=plants, plant=plant,
                       teleop=teleop_settings(args)).validate()
    run_console(spec, args.host, args.port, args.light, args.duration,
                lambda c: f"RADA console (simulator, {args.controller}): {c.url}")
    print("RADA console stopped", flush=True)
    return 0


def teleop_settings(args):
    """The keyboard's and gamepad's settings of ``--teleop FILE.toml`` (``None`` without;
    ``app.console.drive``): a bad file is one line, before anything starts."""
    path = getattr(args, "teleop", None)
    if not path:
        return None
    from app.console.drive import read_drive_config
    return read_drive_config(path)


def unkeyed_warning(telemetry_port: int) -> str:
    """What ``rada hardware`` prints at start without a key file."""
    return (f"WARNING: no --key-file: the robot link is not authenticated; any host that can "
            f"reach the robot's command port can drive the robot, and any that can reach UDP "
            f"port {telemetry_port} can feed this console telemetry (create a key with "
            f"`rada keygen FILE` and give it to both ends with --key-file FILE)")


def run_hardware(args) -> int:
    """The ``rada hardware`` command."""
    from app.link.sockets import parse_hostport
    from app.link.keys import load_key
    from app.plants import plant_profile
    from rada_model.parameter_sets import parameter_set
    robot = parse_hostport(args.robot)
    key = load_key(args.key_file)  # a bad key file: one line, exit 2, before anything starts
    shadow = plant_profile(getattr(args, "profile", None))  # the shadow's plant
    spec = SessionSpec("hardware", parameter_set(args.params), record=args.record,
                       record_split=args.record_split, telemetry_port=args.telemetry_port,
                       robot=robot, key=key, mocap=args.mocap, mocap_body=args.mocap_body,
                       plants={shadow.name: shadow} if shadow else None,
                       teleop=teleop_settings(args)).validate()
    if key is None:
        print(unkeyed_warning(args.telemetry_port), file=sys.stderr, flush=True)
    if getattr(args, "scenario", None):  # headless: no browser, exits when the script is done
        from app.console.scripted import run_scripted
        return run_scripted(spec, args.scenario)

    def banner(c: Console) -> str:
        auth = "authenticated" if key is not None else "NOT authenticated"
        return (f"RADA console (hardware: telemetry on {LOOPBACK}:"
                f"{c.session.info.get('telemetry_port')}, robot {robot[0]}:{robot[1]}, link "
                f"{auth}): {c.url}")

    console = run_console(spec, args.host, args.port, args.light, args.duration, banner)
    f = console.session.final
    reasons = ", ".join(f"{r} {n}" for r, n in f.get("dropped_by", {}).items())
    print(f"RADA console stopped: {f.get('accepted', 0)} telemetry packets accepted, "
          f"{f.get('dropped', 0)} dropped{f' ({reasons})' if reasons else ''}, "
          f"{f.get('lost', 0)} lost, {f.get('packets_logged', 0)} logged", flush=True)
    return 0
