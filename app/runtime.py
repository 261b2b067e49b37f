"""Process set-up shared by every entry point (the ``rada`` command, the session process, the
robot emulator, benchmarks and tests): numerics, the garbage collector, the GIL, signals.

* :func:`configure_numerics` must run before numpy is imported: one OpenBLAS thread makes the
  small matrix work of a design about 20x faster on a two-core machine (a 13-state ``dlqr``:
  0.36 ms against 8 ms with OpenBLAS's threads fighting the loop for the cores).
* :func:`realtime_process` is for processes that run a 100 Hz loop: a 1 ms switch interval gives
  the loop's thread the GIL back quickly from a designer or receiver thread, and
  ``gc.freeze()`` (call it once everything is imported and built) takes the ~190,000 start-up
  objects out of the cyclic collector's sight, whose full collections otherwise took ~80 ms and
  stalled the loop for several periods.
* :func:`stop_on_signals` turns SIGINT and SIGTERM into an event the caller waits on;
  :func:`ignore_interrupts` is for a child that its parent stops.

This module imports nothing heavy, so an entry point can import it first.
"""

from __future__ import annotations

import gc
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

SWITCH_INTERVAL_S = 0.001
"""The GIL switch interval of a process with a real-time loop [s] (Python's default: 5 ms)."""


def configure_numerics() -> None:
    """One OpenBLAS thread (unless the user set another count). Call before importing numpy."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def realtime_process(freeze: bool = True) -> None:
    """Set the switch interval for a real-time loop and, with ``freeze``, move every object
    alive now out of the garbage collector's generations (``gc.freeze``)."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    if freeze:
        gc.freeze()


@contextmanager
def realtime() -> Iterator[None]:
    """:func:`realtime_process` for the duration of a block (the switch interval and the
    collector's generations are restored afterwards); nothing changes off the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    switch = sys.getswitchinterval()
    realtime_process()
    try:
        yield
    finally:
        gc.unfreeze()
        sys.setswitchinterval(switch)


@contextmanager
def stop_on_signals(event: threading.Event | None = None) -> Iterator[threading.Event]:
    """An event (``event``, or a new one) set by SIGINT or SIGTERM while the block runs (the
    previous handlers are restored afterwards). Outside the main thread no handler can be
    installed: the event is then only set by the caller."""
    stop = event if event is not None else threading.Event()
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


def ignore_interrupts() -> None:
    """Ignore Ctrl-C: for a child process whose parent decides when it stops (so that the
    child can close its recording properly)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
