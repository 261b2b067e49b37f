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
import time
from dataclasses import dataclass

from app import runtime
from app.console.process import SessionProcess, SessionSpec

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
        start on a machine).

    Raises
    ------
    ValueError
        A recording that cannot be opened, a port that cannot be bound.
    """
    from app.vendor import viser_private
    viser_private.check()  # the deadman needs viser's internals: one line before anything starts
    if spec.record:
        from app.record.writer import check_recording_path
        check_recording_path(spec.record)  # a one-line error before anything starts
    if on_compile is not None:
        if not runtime.compiled_cache_is_warm():
            on_compile("compiling the simulator (the first start on this machine takes longer)")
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
                duration: float | None, banner, refused=None) -> Console:
    """Run a console until Ctrl-C, SIGTERM or the end of ``duration``; returns it stopped.

    ``banner(console)`` gives the line printed once it is up; ``refused(console)``, if given,
    is asked every 0.1 s and a non-empty answer (why the session refused to go on) stops the
    console too.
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
            if refused is None:
                stop.wait(duration)  # until a signal, or the end of --duration
            else:
                end = None if duration is None else time.monotonic() + duration
                while not refused(console):
                    left = 0.1 if end is None else min(0.1, end - time.monotonic())
                    if left <= 0 or stop.wait(left):
                        break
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
