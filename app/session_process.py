"""The simulator session in a process of its own, behind the interface of ``Session``.

Why a process: the session loop must finish a step every 10 ms and a redesign should be swapped
in within a few milliseconds, but in one Python process the loop and the designer share the GIL
with the viser server and the render loop, whose work grows with every connected browser. With
ten browsers 0.6 % of the periods were late and the swap latency doubled; with the session in
its own process, 0.1 % (and none to 0.1 % once ``gc.freeze`` was added, ``bench/console.py``). In a process of its own the loop shares its GIL only with the designer,
and the console process keeps serving the browsers.

Parent side (``SessionProcess``): ``submit``, ``request_design``, ``latest``, ``add_sink``,
``start``, ``stop`` as ``Session`` has them, plus the loop's counters (``k_total``, ``missed``,
``swap_latencies_ms``) as of the latest snapshot. Child side: a ``Session`` (and the recorder,
if any, so that every snapshot is logged where it is made), a thread that forwards commands from
the pipe to the session's queue, and a thread that sends every snapshot back. The child ignores
Ctrl-C (the parent stops it, so the recording is closed properly) and stops by itself when the
parent disappears (its pipe closes).
"""

from __future__ import annotations

import gc
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from multiprocessing.connection import Connection
from pathlib import Path

from app.session import Session, SessionConfig
from rada_model.parameters import Params
from rada_model.simulator import SimConfig

START_TIMEOUT_S = 120.0  # the child imports numpy, scipy, control and the compiled model


class SessionProcess:
    """A ``Session`` running in a child process (sim mode)."""

    def __init__(self, params: Params, config: SessionConfig = SessionConfig(),
                 sim_config: SimConfig = SimConfig(), record: str | None = None):
        self.params = params.validate()
        self.config = config.validate()
        self.rate = config.rate
        self.noise_on = config.noise
        self.deadman_required = config.deadman_required
        self.controller_name = config.controller
        self.k_total = 0
        self.missed = 0
        self.swap_latencies_ms: deque = deque(maxlen=1000)
        self.error: str | None = None
        self._swaps_seen = 0
        self._latest = None
        self._sinks: list = []
        self._send_lock = threading.Lock()
        self._init = (self.params, self.config, sim_config, record)
        self._conn: Connection | None = None
        self._proc: subprocess.Popen | None = None
        self._receiver: threading.Thread | None = None
        self._ready = threading.Event()

    # ---------------------------------------------------------------- Session's interface
    def submit(self, command) -> None:
        self._send(("cmd", command))

    def request_design(self, name: str, data) -> None:
        self._send(("design", name, data, time.perf_counter()))

    @property
    def latest(self):
        return self._latest

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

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
        """Start the child and wait for its first snapshot. ``ValueError`` with the child's
        reason if it could not start (an unwritable recording), ``RuntimeError`` otherwise."""
        if self._receiver is not None:
            return
        # A fresh interpreter (``python -m app.session_process FD``), not multiprocessing's
        # spawn, which would re-run the caller's main script in the child; the two ends of a
        # socket pair carry pickled messages (multiprocessing's Connection framing).
        mine, theirs = socket.socketpair()
        root = str(Path(__file__).resolve().parent.parent)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "app.session_process", str(theirs.fileno())],
            pass_fds=(theirs.fileno(),), env=env, stdin=subprocess.DEVNULL)
        theirs.close()
        self._conn = Connection(mine.detach())
        self._send(("init", *self._init))
        self._receiver = threading.Thread(target=self._receive, name="rada-session-rx",
                                          daemon=True)
        self._receiver.start()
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
            if msg[0] == "error":
                self.error = msg[1]
                continue
            _, snap, self.k_total, self.missed = msg
            if snap.swaps > self._swaps_seen:  # (two swaps between snapshots: the last counts)
                self._swaps_seen = snap.swaps
                self.swap_latencies_ms.append(snap.last_swap_ms)
            self._latest = snap
            self._ready.set()
            for sink in self._sinks:
                try:
                    sink(snap)
                except Exception as e:  # a sink must not stop the stream
                    self.error = f"sink: {e}"


def _child_main(conn: Connection) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when we stop
    sys.setswitchinterval(0.001)  # the loop gets the GIL back from the designer quickly
    try:
        _, params, config, sim_config, record = conn.recv()
    except (EOFError, OSError, ValueError):
        return
    try:
        session = Session(params, config, sim_config)
        recorder = None
        if record:
            from app.recorder import open_recorder
            recorder = open_recorder(record, mode="sim", params=params)
            session.add_sink(recorder.log_snapshot)
    except ValueError as e:  # reported to the parent, which raises it
        conn.send(("error", str(e)))
        return
    except Exception as e:
        conn.send(("error", f"the session could not start: {type(e).__name__}: {e}"))
        return
    out: queue.SimpleQueue = queue.SimpleQueue()
    session.add_sink(out.put)
    sender = threading.Thread(target=_send_snapshots, args=(session, out, conn),
                              name="rada-session-tx", daemon=True)
    sender.start()
    gc.freeze()  # see app.console._serve: no full collection walks the start-up objects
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
            elif msg[0] == "design":
                session.designer.request(msg[1], msg[2], requested_at=msg[3])
    finally:
        session.stop()
        if recorder is not None:
            recorder.close()
        out.put(None)
        sender.join(timeout=5.0)
        conn.close()


def _send_snapshots(session: Session, out: queue.SimpleQueue, conn) -> None:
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
