"""Starting and stopping the console: viser server, session, dashboard, recorder.

``rada sim`` (and plain ``rada``) runs the simulator in real time under the LQG with the browser
console on 127.0.0.1:8080. Ctrl-C or SIGTERM stops the session, flushes the recording and frees
the port. Binding anything but loopback prints a warning: viser has no authentication, so anyone
who can reach the port can drive the robot.
"""

from __future__ import annotations

import gc
import ipaddress
import signal
import sys
import threading
from contextlib import contextmanager
from dataclasses import dataclass

LOOPBACK = "127.0.0.1"


def is_loopback(host: str) -> bool:
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def host_warning(host: str) -> str | None:
    if is_loopback(host):
        return None
    return (f"WARNING: the console is listening on {host}: anyone on that network can open it "
            f"and drive the robot (viser has no authentication). Use --host {LOOPBACK} unless "
            f"you mean it.")


@contextmanager
def stop_on_signals():
    """An Event set by SIGINT or SIGTERM (restores the previous handlers afterwards)."""
    stop = threading.Event()
    previous = {}

    def handler(signum, frame):
        stop.set()

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, handler)
    try:
        yield stop
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)


@dataclass
class Console:
    server: object
    session: object
    dashboard: object
    recorder: object | None
    url: str

    def close(self) -> None:
        self.dashboard.stop()
        self.session.stop()
        if self.recorder is not None:
            self.recorder.close()
        self.server.stop()


def start_sim_console(params, host: str = LOOPBACK, port: int = 8080, controller: str = "lqg",
                      light: bool = False, rate: float = 1.0, record: str | None = None,
                      noise: bool = False, deadman: bool = False, seed: int = 0) -> Console:
    """Everything of ``rada sim`` started; ``close()`` stops it.

    The session loop (simulator, controller, designer, recorder) runs in a process of its own
    (``app.session_process``): its deadlines and redesigns do not wait for the GIL of the viser
    server and render loop, whose work grows with every browser. A recording is opened there,
    so an unwritable path is reported when the console starts."""
    from app.session import SessionConfig
    from app.session_process import SessionProcess

    config = SessionConfig(controller=controller, rate=rate, deadman_required=deadman,
                           noise=noise, seed=seed).validate()
    if record:
        from app.recorder import check_recording_path
        check_recording_path(record)
    session = SessionProcess(params, config, record=record)
    return _serve(session, None, params, host, port, light, hardware=False)


def _serve(session, recorder, params, host: str, port: int, light: bool,
           hardware: bool) -> Console:
    """The viser server and dashboard for a session; everything started, or all undone."""
    import viser

    from app.dashboard import Dashboard
    try:
        server = viser.ViserServer(host=host, port=port, verbose=False)
    except OSError as e:
        session.stop()
        if recorder is not None:
            recorder.close()
        raise ValueError(f"cannot listen on {host}:{port}: {e.strerror or e}") from None
    dashboard = Dashboard(server, session, params, light=light, hardware=hardware)
    try:
        session.start()
    except (ValueError, RuntimeError):
        server.stop()
        raise
    dashboard.start()
    # Everything imported and built so far lives as long as the console: out of the cyclic
    # garbage collector's sight, its full collections take microseconds instead of ~80 ms
    # (192,000 objects after numpy, scipy, control, viser), which otherwise stall the loop
    # (hardware mode runs it in this process) and the render loop several periods at a time.
    gc.freeze()
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    return Console(server, session, dashboard, recorder, f"http://{shown}:{server.get_port()}")


def start_hardware_console(params, telemetry_port: int, robot: tuple[str, int],
                           host: str = LOOPBACK, port: int = 8080, record: str | None = None,
                           light: bool = False, telemetry_host: str = LOOPBACK) -> Console:
    """Everything of ``rada hardware`` started; ``close()`` stops it."""
    from app.hardware import HardwareSession
    sys.setswitchinterval(0.001)
    recorder = None
    if record:
        from app.recorder import open_recorder
        recorder = open_recorder(record, mode="hardware", params=params)
    try:
        session = HardwareSession(params, telemetry_port, robot, telemetry_host, recorder)
    except OSError as e:
        if recorder is not None:
            recorder.close()
        raise ValueError(f"cannot listen for telemetry on {telemetry_host}:{telemetry_port}: "
                         f"{e.strerror or e}") from None
    return _serve(session, recorder, params, host, port, light, hardware=True)


def run_hardware(args) -> int:
    """The ``rada hardware`` command."""
    from app.telemetry import parse_hostport
    from rada_model.parameter_sets import parameter_set
    robot = parse_hostport(args.robot)
    warning = host_warning(args.host)
    if warning:
        print(warning, file=sys.stderr, flush=True)
    params = parameter_set(args.params)
    with stop_on_signals() as stop:
        console = start_hardware_console(params, args.telemetry_port, robot, args.host,
                                         args.port, args.record, args.light)
        try:
            print(f"RADA console (hardware: telemetry on 127.0.0.1:"
                  f"{console.session.telemetry_port}, robot {robot[0]}:{robot[1]}): "
                  f"{console.url}", flush=True)
            stop.wait(args.duration)  # until a signal, or the end of --duration
        finally:
            console.close()
        s = console.session.receiver.stats
        print(f"RADA console stopped: {s.accepted} telemetry packets accepted, "
              f"{s.dropped_total} dropped, {console.session.packets_logged} logged", flush=True)
    return 0


def run_sim(args) -> int:
    """The ``rada sim`` command."""
    from rada_model.parameter_sets import parameter_set
    warning = host_warning(args.host)
    if warning:
        print(warning, file=sys.stderr, flush=True)
    params = parameter_set(args.params)
    with stop_on_signals() as stop:
        console = start_sim_console(params, args.host, args.port, args.controller, args.light,
                                    args.rate, args.record, args.noise, args.deadman, args.seed)
        try:
            print(f"RADA console (simulator, {args.controller}): {console.url}", flush=True)
            if args.record:
                print(f"recording to {args.record}", flush=True)
            stop.wait(args.duration)  # until a signal, or the end of --duration
        finally:
            console.close()
    print("RADA console stopped", flush=True)
    return 0
