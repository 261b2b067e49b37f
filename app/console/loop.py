"""The session loop: one writer of the running system, at a fixed rate, with a command queue.

    GUI / keyboard / designer  --commands-->  queue  -->  Session (this loop, the only writer)
                                                           |  core.apply, core.step
                                                           v
                                          immutable Snapshot  -->  dashboard (latest only)
                                                              -->  recorder (every one)

A :class:`Session` runs a *core*, the simulator's (:class:`app.console.simcore.SimCore`) or the
robot's (:class:`app.console.hardware.HardwareCore`): between two periods it applies the queued
commands, then advances the core one period and publishes its snapshot to every sink.

* :meth:`Session.tick` does one period at a given time: the tests drive it with a made-up clock.
* :meth:`Session.start` runs it on a thread at ``core.period_s`` of the real clock: it advances a
  target time, sleeps the remainder (applying commands as they arrive, so a redesign is swapped in
  as soon as it is ready), and counts the periods finished after their deadline (more than
  0.25 s behind, after a debugger pause or a suspend, it resynchronises).
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from collections.abc import Callable

from app import runtime
from app.console import commands as cm
from app.snapshot import Health, Snapshot

RESYNC_AFTER_S = 0.25
"""A loop further behind than this stops catching up and resynchronises [s]."""
RTF_WINDOW = 200
"""Periods over which the achieved real-time factor is measured."""


class Session:
    """Runs a core (see the module docstring) and publishes its snapshots.

    Parameters
    ----------
    core
        ``SimCore`` or ``HardwareCore``.
    clock : callable
        The loop's clock [s] (``time.perf_counter``; the tests inject their own).
    wait : callable, optional
        ``wait(seconds) -> bool``: sleep up to ``seconds``, True if woken early by a command
        (default: an event that :meth:`submit` sets; the tests inject one that advances their
        clock).
    """

    def __init__(self, core, clock: Callable[[], float] = time.perf_counter,
                 wait: Callable[[float], bool] | None = None):
        self.core = core
        self._clock = clock
        self._wait = wait if wait is not None else self._wait_for_wake
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._sinks: list[Callable[[Snapshot], None]] = []
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._wake = threading.Event()
        self._latest: Snapshot | None = None
        self._window: deque = deque(maxlen=RTF_WINDOW)
        self.k_total = 0
        """Periods run."""
        self.missed = 0
        """Periods finished after their deadline."""
        self.clients = 0
        core.post = self.submit  # the designer's results come back as commands
        self._publish(core.snapshot(Health()))

    # ---------------------------------------------------------------- public, thread-safe
    def submit(self, command: cm.Command) -> None:
        """Queue a command for the loop (the only way anything changes the running system); a
        sleeping loop wakes up and applies it at once."""
        self._queue.put(command)
        self._wake.set()

    def request_design(self, name: str, data, requested_at: float | None = None,
                       client_id: int | None = None) -> None:
        """Ask for a redesign as client ``client_id`` (``None``: the console itself): a
        :class:`~app.console.commands.RequestDesign` for the loop, which refuses a watcher's;
        the result arrives as a swap (or a refusal) between periods."""
        self.submit(cm.RequestDesign(client_id, name, data, time.perf_counter()
                                     if requested_at is None else requested_at))

    @property
    def latest(self) -> Snapshot | None:
        """The most recent snapshot (immutable)."""
        return self._latest

    def add_sink(self, fn: Callable[[Snapshot], None]) -> None:
        """``fn(snapshot)`` is called in the loop thread for every snapshot (keep it fast)."""
        self._sinks.append(fn)

    def start(self) -> None:
        """Run the loop on its own thread at the core's period."""
        if self._thread is not None:
            return
        self._running.set()
        self._thread = threading.Thread(target=self._loop, name="rada-session", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the loop thread and close the core (idempotent)."""
        self._running.clear()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self.core.close()

    # ---------------------------------------------------------------- one period
    def drain(self, now: float) -> None:
        """Apply every queued command at time ``now``."""
        while True:
            try:
                cmd = self._queue.get_nowait()
            except queue.Empty:
                return
            if isinstance(cmd, cm.ClientsChanged):
                self.clients = int(cmd.count)
            else:
                self.core.apply(cmd, now)

    def tick(self, now: float | None = None) -> Snapshot:
        """Commands, then one period of the core at ``now`` (the clock's now by default), then
        its snapshot to every sink. Deterministic for a given sequence of commands and times."""
        now = self._clock() if now is None else now
        self.drain(now)
        self.core.step(now)
        self.k_total += 1
        if self._window and self.core.t < self._window[-1][1]:
            self._window.clear()  # simulated time restarted (reset, step test from rest)
        self._window.append((now, self.core.t))
        rtf = 0.0
        if len(self._window) > 1 and self._window[-1][0] > self._window[0][0]:
            rtf = ((self._window[-1][1] - self._window[0][1])
                   / (self._window[-1][0] - self._window[0][0]))
        snap = self.core.snapshot(Health(rtf=rtf, missed=self.missed, clients=self.clients))
        self._publish(snap)
        return snap

    def _publish(self, snap: Snapshot) -> None:
        self._latest = snap
        for sink in self._sinks:
            try:
                sink(snap)
            except Exception as e:  # noqa: BLE001 - a sink (recorder) must not stop the loop
                self.core.say(f"sink: {e}")

    def _wait_for_wake(self, seconds: float) -> bool:
        if self._wake.wait(seconds):
            self._wake.clear()
            return True
        return False

    def _loop(self) -> None:
        runtime.realtime_thread()
        self._fixed_rate(None)

    def run(self, until: Callable[[], bool]) -> None:
        """The fixed-rate loop in the calling thread, until ``until()`` (or :meth:`stop`)."""
        self._running.set()
        self._fixed_rate(until)

    def _fixed_rate(self, until: Callable[[], bool] | None) -> None:
        clock = self._clock
        next_t = clock()
        while self._running.is_set() and not (until is not None and until()):
            self.tick(clock())
            next_t += self.core.period_s
            now = clock()
            if now > next_t:
                self.missed += 1
                if now - next_t > RESYNC_AFTER_S:  # far behind (debugger, suspend): resync
                    next_t = now
                continue
            while now < next_t and self._running.is_set():  # sleep between periods...
                if self._wait(next_t - now):
                    self.drain(clock())  # ...applying commands as they come
                now = clock()
