"""Process set-up, explicit: :func:`setup` is the one call every entry point makes first (the
``rada`` command, the session process, the Monte Carlo and tuning children, the Dask workers'
plugin, the motion-capture client, the benchmarks and the tests' conftest); importing any module
of the project changes nothing in the process (``tests/test_runtime.py`` checks it).

:func:`setup` sets what must be set before the numerics load: one OpenBLAS thread (the loop's
small matrices are slower with OpenBLAS's threads fighting it for the cores) and numba's cache
folder (:func:`numba_cache_dir`). The rest is for the processes and threads of a 100 Hz loop:
:func:`realtime_process` (a short GIL switch interval, start-up objects frozen out of the cyclic
collector's sight), :func:`realtime_thread` (real-time scheduling where allowed, so a browser on
the same cores cannot make the robot's telemetry stale), and for how a process stops
:func:`stop_on_signals` (SIGINT and SIGTERM as an event; the stop bounded: a process still
running :data:`STOP_GRACE_S` after the signal, or given a second one, exits at once, saying so),
:func:`bound_interrupts` (a whole command's Ctrl-C, bounded the same way) and
:func:`ignore_interrupts`. This module imports nothing heavy, so an entry point can import it
first.
"""

from __future__ import annotations

import _thread
import gc
import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

SWITCH_INTERVAL_S = 0.001
"""The GIL switch interval of a process with a real-time loop [s] (Python's default: 5 ms)."""


REALTIME_PRIORITY = 10
"""The ``SCHED_FIFO`` priority of a real-time loop's threads (1..99: above every normal thread,
below the kernel's own real-time threads, which run at 50 and above)."""
LOOP_NICE = -10
"""The nice value a loop's thread asks for when real-time scheduling is refused."""
REALTIME_ENV = "RADA_REALTIME"
"""``RADA_REALTIME=0`` in the environment keeps every thread at normal priority."""


def realtime_thread() -> str:
    """Prefer the calling thread (Linux schedules threads one by one) over normal work.

    ``SCHED_FIFO`` at :data:`REALTIME_PRIORITY`, with ``SCHED_RESET_ON_FORK`` so that no thread
    or process it starts inherits it (a Monte Carlo child, a designer thread); if the system
    refuses (no root, no ``CAP_SYS_NICE``, no ``RLIMIT_RTPRIO``), nice :data:`LOOP_NICE`; if that
    is refused too, nothing changes. The kernel's real-time throttling (95 % of each second by
    default) keeps a loop that never sleeps from freezing the machine.

    Returns
    -------
    str
        ``"fifo"``, ``"nice"`` or ``"normal"`` (also with ``RADA_REALTIME=0``, or off Linux).
    """
    if os.environ.get(REALTIME_ENV, "1").strip() in ("0", "off", "no", "false"):
        return "normal"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK,
                              os.sched_param(REALTIME_PRIORITY))
        return "fifo"
    except (OSError, AttributeError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), LOOP_NICE)
        return "nice"
    except (OSError, AttributeError):
        return "normal"


def realtime_line() -> str:
    """One line saying what :func:`realtime_thread` gives the loops of this machine and user
    (found on a short-lived thread, so nothing here changes), for a start-up banner."""
    got: list[str] = []
    probe = threading.Thread(target=lambda: got.append(realtime_thread()), name="rada-rt-probe")
    probe.start()
    probe.join()
    level = got[0] if got else "normal"
    if level == "fifo":
        return f"control loops: real-time priority (SCHED_FIFO {REALTIME_PRIORITY})"
    if level == "nice":
        return (f"control loops: raised priority (nice {LOOP_NICE}); real-time scheduling was "
                f"refused (it needs root, CAP_SYS_NICE or an rtprio limit of "
                f"{REALTIME_PRIORITY})")
    if os.environ.get(REALTIME_ENV, "1").strip() in ("0", "off", "no", "false"):
        return f"control loops: normal priority ({REALTIME_ENV}=0)"
    return ("control loops: normal priority (raising it was refused: it needs root, "
            "CAP_SYS_NICE or an rtprio limit)")


COMPILED_PACKAGES = ("rada_model", "controllers")
"""The packages whose sources numba compiles into one kernel (the closed loop inlines the
model's derivative)."""


def setup() -> None:
    """The process-wide set-up of an entry point: call it first, before numpy or numba is
    imported. Idempotent; what the user set in the environment is kept.

    * ``OPENBLAS_NUM_THREADS=1``;
    * ``NUMBA_CACHE_DIR``: :func:`numba_cache_dir` (also numba's configuration, if numba is
      loaded already).

    The children a process starts inherit both through the environment. A script of one's own
    that runs the compiled kernels calls it first too: without it numba caches beside the
    sources, where an edit of the model would leave the closed loop's cached kernel stale.
    """
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if "NUMBA_CACHE_DIR" not in os.environ:
        os.environ["NUMBA_CACHE_DIR"] = numba_cache_dir()
        if "numba" in sys.modules:  # numba read its configuration already
            sys.modules["numba"].config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]


def numba_cache_dir() -> str:
    """numba's cache folder for the current sources: ``rada/numba/<hash>`` in the user's cache.

    numba's ``cache=True`` checks only the source file of the function it loads, but the closed
    loop (``controllers/closed_loop.py``) inlines the model's derivative
    (``rada_model/dynamics.py``): after an edit of the model the cached loop would still run the
    old physics. So the folder is named by a hash of the sources of both packages
    (:data:`COMPILED_PACKAGES`): any edit there starts a fresh cache. The sources are read, not
    imported.
    """
    import hashlib
    from importlib.util import find_spec
    from pathlib import Path
    digest = hashlib.sha256()
    for name in COMPILED_PACKAGES:
        spec = find_spec(name)
        folder = Path(next(iter(spec.submodule_search_locations))) if spec else None
        for p in sorted(folder.glob("*.py")) if folder else ():
            digest.update(f"{name}/{p.name}".encode())
            digest.update(p.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return str(base / "rada" / "numba" / digest.hexdigest()[:16])


def compiled_cache_is_warm() -> bool:
    """Whether the compiled kernels of these sources are on disk already (otherwise the first
    simulation compiles them)."""
    from pathlib import Path
    cache = Path(os.environ.get("NUMBA_CACHE_DIR") or numba_cache_dir())
    return cache.is_dir() and any(cache.rglob("*.nbi"))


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


STOP_GRACE_S = 10.0
"""How long a process may take to stop after SIGINT or SIGTERM [s] before it exits regardless
(:func:`stop_on_signals`): a console closes its session (and its recording) in about a second;
a child it leaves behind notices its parent gone and closes its own files."""


def _exit_after(signum: int, seconds: float, done: threading.Event) -> None:
    if done.wait(seconds):
        return
    _hard_exit(signum, f"still running {seconds:g} s after {signal.Signals(signum).name}")


def _hard_exit(signum: int, why: str) -> None:
    try:
        sys.stderr.write(f"rada: {why}: exiting now\n")
        sys.stderr.flush()
    except (OSError, ValueError):
        pass
    os._exit(128 + signum)


@contextmanager
def stop_on_signals(event: threading.Event | None = None,
                    grace: float = STOP_GRACE_S) -> Iterator[threading.Event]:
    """An event (``event``, or a new one) set by SIGINT or SIGTERM while the block runs (the
    previous handlers are restored afterwards). Outside the main thread no handler can be
    installed: the event is then only set by the caller.

    The stop is bounded: if the block has not ended ``grace`` seconds after the first signal,
    or a second signal comes, the process exits at once with ``128 + signal`` (one line on
    stderr says so). Whatever state it is in (a start-up waiting for a server thread that
    died, a close waiting for a wedged library), a signal ends it within ``grace`` seconds."""
    stop = event if event is not None else threading.Event()
    previous = {}
    done = threading.Event()
    signalled = []

    def handler(signum, frame):
        # Python runs this handler on the main thread between two bytecodes, possibly while that
        # thread holds the event's own (non-reentrant) lock inside ``stop.wait()``, which a 100 Hz
        # loop calls every period: ``stop.set()`` here would then wait for ever. A new thread sets
        # it instead, as soon as the main thread lets the lock go.
        if signalled:
            _hard_exit(signum, f"a second {signal.Signals(signum).name}")
        signalled.append(signum)
        _thread.start_new_thread(stop.set, ())
        _thread.start_new_thread(_exit_after, (signum, grace, done))

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, handler)
    try:
        yield stop
    finally:
        done.set()
        for sig, h in previous.items():
            signal.signal(sig, h)


def bound_interrupts(grace: float = STOP_GRACE_S) -> None:
    """Ctrl-C as Python's default answers it (``KeyboardInterrupt`` in the main thread), and
    bounded: the first SIGINT also starts a timer, and a process still running ``grace``
    seconds later exits with 130, saying so in one line. For a command's whole process (the
    ``rada`` entry point): whatever the interrupt meets (an import, a cluster starting, a
    library's thread that the interpreter waits for at exit), the command ends within
    ``grace`` seconds; a command that keeps its partial results writes them well within it. A
    block under :func:`stop_on_signals` answers the signals its own way, and this one again
    after it. Nothing is installed outside the main thread or where SIGINT is not Python's
    default (a child that ignores interrupts keeps ignoring them)."""
    if threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        return
    started = []

    def handler(signum, frame):
        if not started:
            started.append(signum)
            _thread.start_new_thread(_exit_after, (signum, grace, threading.Event()))
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, handler)


def ignore_interrupts() -> None:
    """Ignore Ctrl-C: for a child process whose parent decides when it stops (so that the
    child can close its recording properly)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
