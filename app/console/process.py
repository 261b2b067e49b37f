"""A session (simulator or hardware) in a process of its own, behind the interface of
:class:`app.console.loop.Session`.

Why a process: the session loop must finish a period every 10 ms and a redesign should be swapped
in within a few milliseconds, but in one Python process the loop shares the GIL with the viser
server and the render loop, whose work grows with every connected browser; in a process of its
own the loop shares its GIL only with its designer or telemetry receiver (``bench/console.py``
measures both).

Parent side (:class:`SessionProcess`): ``submit``, ``request_design``, ``latest``, ``add_sink``,
``start``, ``stop`` as ``Session`` has them, plus the loop's counters (``k_total``, ``missed``,
``swap_latencies_ms``) as of the latest snapshot, what the child reported when it was ready
(``info``: the telemetry port it bound) and when it stopped (``final``: link counters, packets
logged). Child side: the session built from a :class:`SessionSpec` (with its recorder, so every
snapshot or packet is logged where it is made), a thread that forwards commands from the pipe to
the session's queue, and a thread that sends every snapshot back. The child ignores Ctrl-C (the
parent stops it, so the recording is closed properly) and stops by itself when the parent
disappears (its pipe closes).
"""

from __future__ import annotations

if __name__ == "__main__":  # this child's entry point: its set-up before numpy loads
    from app.runtime import setup
    setup()

import os
import queue
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from pathlib import Path

from app import runtime
from app.console import commands as cm
from app.console.simcore import SessionConfig
from rada_model.parameters import Params
from rada_model.simulator import SimConfig

START_TIMEOUT_S = 120.0
"""The child imports numpy, scipy, control and the compiled model (the first start compiles)."""
MODES = ("sim", "hardware")


@dataclass(frozen=True)
class SessionSpec:
    """What the child builds (picklable).

    Attributes
    ----------
    mode : str
        ``'sim'`` or ``'hardware'``.
    params : Params
        The thesis's model.
    config : SessionConfig
        Sim mode: the controller, rate, deadman, seed, noise.
    sim_config : SimConfig
    record : str, optional
        A recording to write.
    record_split : app.record.sets.Split, optional
        Split the recording into files in sequence (``--record-split``).
    telemetry_port, telemetry_host, robot
        Hardware mode: where telemetry arrives, where commands go.
    key : bytes, optional
        Hardware mode: the link's shared key, read and checked by the parent
        (``app.link.keys.read_key_file``) so that a bad key file stops ``rada hardware`` before
        anything starts; ``None``: the unkeyed link. Never shown in the spec's repr.
    mocap, mocap_body : str
        Hardware mode: a motion-capture source (``TYPE[:HOST]``, ``app.mocap.source``; checked
        by :meth:`validate`) and the rigid body to follow.
    plants : dict, optional
        ``{label: rada_model.profiles.Profile}``: the simulated plants (sim mode: the "Plant"
        choice; hardware mode: the shadow simulation's plant); default the design model.
    plant : str, optional
        The label of the plant to start with (default the first).
    scripted : bool
        Hardware mode: scripted runs (``rada hardware --scenario``) may go ahead without the
        deadman while the robot reports itself simulated.
    unauthenticated : bool
        Hardware mode without a key: drive a robot that does not report itself simulated
        anyway (``--unauthenticated``); refused otherwise.
    teleop : app.console.drive.DriveConfig, optional
        The keyboard's and gamepad's settings (``--teleop FILE.toml``); default
        ``DriveConfig()``.
    preview : int
        Hardware mode: the preview N of the robot's built-in ``lqg-preview`` (``--preview``),
        what the shadow flies for it.
    """

    mode: str
    params: Params
    config: SessionConfig = field(default_factory=SessionConfig)
    sim_config: SimConfig = field(default_factory=SimConfig)
    record: str | None = None
    record_split: object | None = None
    telemetry_port: int = 0
    telemetry_host: str = "127.0.0.1"
    robot: tuple[str, int] | None = None
    key: bytes | None = field(default=None, repr=False)
    mocap: str | None = None
    mocap_body: str = "rada"
    plants: dict | None = None
    plant: str | None = None
    scripted: bool = False
    unauthenticated: bool = False
    teleop: object | None = None
    preview: int = 0

    def validate(self) -> SessionSpec:
        if self.mode not in MODES:
            raise ValueError(f"unknown session mode {self.mode!r}")
        self.params.validate()
        self.config.validate()
        self.sim_config.validate()
        if self.mode == "hardware" and self.robot is None:
            raise ValueError("a hardware session needs the robot's address")
        if self.key is not None and (not isinstance(self.key, bytes) or not self.key):
            raise ValueError("the link key must be non-empty bytes (or None)")
        if self.mocap is not None:
            from app.mocap.source import parse_spec
            parse_spec(self.mocap)
            if not self.mocap_body.strip():
                raise ValueError("--mocap-body: the rigid body's name must not be empty")
        if self.record_split is not None and not self.record:
            raise ValueError("--record-split needs --record FILE.rrd")
        if self.plant is not None and self.plant not in (self.plants or {}):
            raise ValueError(f"unknown plant {self.plant!r}")
        if self.teleop is not None:
            from app.console.drive import DriveConfig
            if not isinstance(self.teleop, DriveConfig):
                raise ValueError("teleop settings must be a DriveConfig")
            self.teleop.validate()
        return self

    @property
    def plant_profile(self):
        """The plant to start with (``None``: the design model)."""
        if not self.plants:
            return None
        return self.plants[self.plant if self.plant is not None else next(iter(self.plants))]


def design_logger(recorder):
    """A sink that logs each design as it takes effect in the simulation (the running
    controller or its revision changed): ``Recorder.log_design`` on ``sim``."""
    seen: list = [None]

    def sink(snap) -> None:
        info = (snap.design_info or {}).get(snap.controller) or {}
        key = (snap.controller, info.get("rev"))
        if key != seen[0]:
            seen[0] = key
            recorder.log_design(snap.t, "sim", snap.controller, info.get("id_hex") or "",
                                info.get("data"), label=f"design {info.get('rev', 0)}")
    return sink


def build_session(spec: SessionSpec):
    """The ``Session`` of ``spec`` and its recorder (or None), started recording.

    Raises
    ------
    ValueError
        A recording that cannot be opened, a telemetry port that cannot be bound.
    """
    from app.console.loop import Session
    from rada_model.simulator import compile_kernels
    compile_kernels(spec.params)  # before the loop's clock starts, not in its first period
    recorder = None
    if spec.record:
        from app.record.writer import open_recorder
        # No footer: Rerun would keep its manifest in memory for as long as the session runs
        # (app.record.writer's docstring); each file closed cleanly gets it
        # afterwards (app.record.finish).
        recorder = open_recorder(spec.record, mode=spec.mode, params=spec.params, footer=False,
                                 split=spec.record_split, finish=True)
    try:
        if spec.mode == "sim":
            from app.console.simcore import SimCore
            session = Session(SimCore(spec.params, spec.config, spec.sim_config, spec.plants,
                                      spec.plant))
            if recorder is not None:
                session.add_sink(recorder.log_snapshot)
                session.add_sink(design_logger(recorder))
        else:
            from app.console.hardware import HardwareCore
            try:
                core = HardwareCore(spec.params, spec.telemetry_port, spec.robot,
                                    spec.telemetry_host, recorder, key=spec.key,
                                    mocap=spec.mocap, mocap_body=spec.mocap_body,
                                    plant=spec.plant_profile, scripted=spec.scripted,
                                    unauthenticated=spec.unauthenticated,
                                    preview=spec.preview)
            except OSError as e:
                raise ValueError(f"cannot listen for telemetry on {spec.telemetry_host}:"
                                 f"{spec.telemetry_port}: {e.strerror or e}") from None
            session = Session(core, clock=time.monotonic)
            if not spec.scripted:  # a headless scripted run designs nothing
                core.start_designer()  # linearizes on its thread: the first redesign is quick
    except BaseException:
        if recorder is not None:
            recorder.close()
        raise
    if spec.teleop is not None:  # before the first period: a scripted run has them too
        session.submit(cm.SetDriveConfig(None, spec.teleop))
    return session, recorder


def session_info(session) -> dict:
    """What the parent learns once the child is ready."""
    core = session.core
    return {"mode": core.mode, "telemetry_port": getattr(core, "telemetry_port", None)}


def session_final(session) -> dict:
    """What the parent learns when the child stops."""
    core = session.core
    out = {"k_total": session.k_total, "missed": session.missed}
    if core.mode == "hardware":
        s = core.receiver.stats
        out.update(accepted=s.accepted, dropped=s.dropped_total, lost=s.gaps,
                   dropped_by=dict(s.dropped_by()), packets_logged=core.packets_logged)
    return out


QUIET_RERUN = "warn,re_log_encoding::rrd::file_sink=error"
"""The session process's ``RUST_LOG`` unless the user sets one: Rerun's warnings, but not the
file sink's about the footer written later."""


class SessionProcess:
    """A session running in a child process (either mode).

    Parameters
    ----------
    spec : SessionSpec
    """

    def __init__(self, spec: SessionSpec):
        self.spec = spec.validate()
        self.k_total = 0
        self.missed = 0
        self.swap_latencies_ms: deque = deque(maxlen=1000)
        self.error: str | None = None
        self.info: dict = {}
        self.final: dict = {}
        self._swaps_seen = 0
        self._latest = None
        self._sinks: list = []
        self._send_lock = threading.Lock()
        self._conn: Connection | None = None
        self._proc: subprocess.Popen | None = None
        self._receiver: threading.Thread | None = None
        self._ready = threading.Event()

    # ---------------------------------------------------------------- Session's interface
    def submit(self, command) -> None:
        self._send(("cmd", command))

    def request_design(self, name: str, data, requested_at: float | None = None,
                       client_id: int | None = None) -> None:
        self.submit(cm.RequestDesign(client_id, name, data, time.perf_counter()
                                     if requested_at is None else requested_at))

    @property
    def latest(self):
        return self._latest

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    @property
    def exit_status(self) -> str:
        """How the child ended: ``exit code N``, ``killed by SIGKILL``, or ``running``."""
        code = None if self._proc is None else self._proc.poll()
        if code is None:
            return "running"
        if code < 0:
            import signal
            try:
                return f"killed by {signal.Signals(-code).name}"
            except ValueError:
                return f"killed by signal {-code}"
        return f"exit code {code}"

    @property
    def pid(self) -> int | None:
        """The child's process id (None before start)."""
        return None if self._proc is None else self._proc.pid

    def cpu_seconds(self) -> float:
        """CPU time (user + system) the session process has used so far [s] (Linux)."""
        if self._proc is None:
            return 0.0
        try:
            with open(f"/proc/{self._proc.pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            return 0.0
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def add_sink(self, fn) -> None:
        """``fn(snapshot)`` is called for every snapshot, in this process's receiver thread."""
        self._sinks.append(fn)

    def start(self) -> None:
        """Start the child and wait for its first snapshot (:meth:`launch`, then
        :meth:`wait_started`).

        Raises
        ------
        ValueError
            With the child's reason if it could not start (a recording that cannot be opened,
            a port that cannot be bound).
        RuntimeError
            If it did not start for another reason.
        """
        self.launch()
        self.wait_started()

    def launch(self) -> None:
        """Start the child and return at once: it takes a second or two to import and build its
        session, which the caller can spend on its own start-up (the console imports viser and
        binds its port meanwhile). Idempotent; :meth:`wait_started` waits for it."""
        if self._receiver is not None:
            return
        # A fresh interpreter (``python -m app.console.process FD``), not multiprocessing's
        # spawn, which would re-run the caller's main script in the child; the two ends of a
        # socket pair carry pickled messages (multiprocessing's Connection framing).
        mine, theirs = socket.socketpair()
        root = str(Path(__file__).resolve().parent.parent.parent)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
        # Rerun's file sink warns at every recording that a file without a footer is slow to
        # seek: this one gets its footer at close (app.record.finish), so that line is noise.
        env.setdefault("RUST_LOG", QUIET_RERUN)
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "app.console.process", str(theirs.fileno())],
            pass_fds=(theirs.fileno(),), env=env, stdin=subprocess.DEVNULL)
        theirs.close()
        self._conn = Connection(mine.detach())
        self._send(("init", self.spec))
        self._receiver = threading.Thread(target=self._receive, name="rada-session-rx",
                                          daemon=True)
        self._receiver.start()

    def wait_started(self) -> None:
        """Wait for the first snapshot of the child :meth:`launch` started.

        Raises
        ------
        ValueError, RuntimeError
            As :meth:`start`; the child is stopped first.
        """
        end = time.monotonic() + START_TIMEOUT_S
        while not self._ready.wait(0.1):
            if not self.alive or time.monotonic() > end:
                self.stop()
                if self.error:
                    raise ValueError(self.error)
                raise RuntimeError("the session process did not start (no snapshot within "
                                   f"{START_TIMEOUT_S:g} s)")

    def stop(self) -> None:
        """Stop the child (it closes its recording first); idempotent."""
        if self.alive:
            self._send(("stop",))
            try:
                self._proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=5.0)
        if self._receiver is not None:
            self._receiver.join(timeout=5.0)
            self._receiver = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    # ---------------------------------------------------------------- internals
    def _send(self, msg) -> None:
        """Send to the child; after it stopped (or died) the message is dropped and ``error``
        says so: a GUI callback must never raise into viser."""
        with self._send_lock:  # Connection.send is not thread-safe; GUI callbacks are threads
            if self._conn is None:
                return
            try:
                self._conn.send(msg)
            except OSError as e:
                self.error = f"the session process is gone ({e.strerror or e})"

    def _receive(self) -> None:
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                return  # the child has stopped (or died: ``alive`` says so)
            kind = msg[0]
            if kind == "error":
                self.error = msg[1]
            elif kind == "ready":
                self.info = msg[1]
            elif kind == "final":
                self.final = msg[1]
            elif kind == "snap":
                _, snap, self.k_total, self.missed = msg
                if snap.swaps > self._swaps_seen:  # (two swaps between snapshots: last counts)
                    self._swaps_seen = snap.swaps
                    self.swap_latencies_ms.append(snap.last_swap_ms)
                self._latest = snap
                self._ready.set()
                for sink in self._sinks:
                    try:
                        sink(snap)
                    except Exception as e:  # noqa: BLE001 - a sink must not stop the stream
                        self.error = f"sink: {e}"


def _child_main(conn: Connection) -> None:
    runtime.ignore_interrupts()  # the parent decides when we stop
    try:
        _, spec = conn.recv()
    except (EOFError, OSError, ValueError):
        return
    try:
        session, recorder = build_session(spec)
    except ValueError as e:  # reported to the parent, which raises it
        conn.send(("error", str(e)))
        return
    except Exception as e:  # noqa: BLE001 - anything else: one line to the parent
        conn.send(("error", f"the session could not start: {type(e).__name__}: {e}"))
        return
    out: queue.SimpleQueue = queue.SimpleQueue()
    session.add_sink(out.put)
    conn.send(("ready", session_info(session)))
    sender = threading.Thread(target=_send_snapshots, args=(session, out, conn),
                              name="rada-session-tx", daemon=True)
    sender.start()
    out.put(session.latest)
    runtime.realtime_process()  # switch interval, and no full collection over start-up objects
    session.start()
    try:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break  # the parent is gone
            if msg[0] == "stop":
                break
            if msg[0] == "cmd":
                session.submit(msg[1])
    finally:
        session.stop()
        if recorder is not None:
            recorder.close()
        out.put(None)
        sender.join(timeout=5.0)
        try:
            conn.send(("final", session_final(session)))
        except (OSError, ValueError):
            pass
        conn.close()


def _send_snapshots(session, out: queue.SimpleQueue, conn) -> None:
    """Every snapshot to the parent, with the loop's period counters."""
    while True:
        snap = out.get()
        if snap is None:
            return
        try:
            conn.send(("snap", snap, session.k_total, session.missed))
        except (OSError, ValueError):
            return


if __name__ == "__main__":
    _child_main(Connection(int(sys.argv[1])))
