"""The process set-up helpers: real-time priority for the 100 Hz loops' threads, and only theirs."""

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from app import runtime
from app.link.sockets import TelemetryReceiver

RESET = getattr(os, "SCHED_RESET_ON_FORK", 0)
linux_only = pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="Linux scheduling")


def on_thread(fn):
    """``fn()`` on a thread of its own (its scheduling changes die with it); its result."""
    out = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join()
    return out[0]


def policy(tid: int = 0) -> tuple[int, int, int]:
    """(policy without the reset-on-fork flag, real-time priority, nice) of a thread."""
    tid = tid or threading.get_native_id()
    return (os.sched_getscheduler(tid) & ~RESET, os.sched_getparam(tid).sched_priority,
            os.getpriority(os.PRIO_PROCESS, tid))


@linux_only
def test_a_loop_thread_gets_what_the_helper_says():
    """The level returned is the thread's scheduling afterwards: SCHED_FIFO 10, or nice -10, or
    as it was; the start-up line names the same level."""
    def run():
        level = runtime.realtime_thread()
        return level, policy()

    level, (pol, prio, nice) = on_thread(run)
    expected = {"fifo": (os.SCHED_FIFO, runtime.REALTIME_PRIORITY),
                "nice": (os.SCHED_OTHER, 0), "normal": (os.SCHED_OTHER, 0)}[level]
    assert (pol, prio) == expected
    if level == "nice":
        assert nice == runtime.LOOP_NICE
    words = {"fifo": "real-time priority (SCHED_FIFO 10)", "nice": "raised priority",
             "normal": "normal priority"}
    assert words[level] in runtime.realtime_line()
    if os.geteuid() == 0 and level != "fifo":  # root without CAP_SYS_NICE: said, not hidden
        assert "refused" in runtime.realtime_line()


@linux_only
def test_nothing_the_loop_starts_inherits_its_priority():
    """A thread the real-time thread starts and a process it runs are normal (reset on fork):
    a Monte Carlo child or a designer thread must not outrank the browser's cores."""
    def run():
        level = runtime.realtime_thread()
        child_thread = on_thread(policy)
        proc = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0),"
                               " os.getpriority(os.PRIO_PROCESS, 0))"],
                              capture_output=True, text=True, check=True)
        return level, child_thread, proc.stdout.split()

    level, (pol, prio, _), (child_policy, _child_nice) = on_thread(run)
    if level != "fifo":
        pytest.skip("real-time scheduling is refused here")
    assert (pol, prio) == (os.SCHED_OTHER, 0)
    assert int(child_policy) == os.SCHED_OTHER


@linux_only
def test_rada_realtime_0_keeps_normal_priority(monkeypatch):
    monkeypatch.setenv(runtime.REALTIME_ENV, "0")
    before = on_thread(policy)
    level, after = on_thread(lambda: (runtime.realtime_thread(), policy()))
    assert level == "normal" and after == before
    assert "RADA_REALTIME=0" in runtime.realtime_line()


@linux_only
def test_the_links_receiver_thread_runs_at_the_loops_priority():
    """``realtime=True`` (the hardware session's and the emulator's receivers) raises the
    receiving thread; the default leaves it alone."""
    level = on_thread(runtime.realtime_thread)
    here = policy()  # what a thread started from here gets
    expected = {"fifo": (os.SCHED_FIFO, runtime.REALTIME_PRIORITY, here[2]),
                "nice": (here[0], here[1], runtime.LOOP_NICE), "normal": here}
    with TelemetryReceiver(0, realtime=True) as fast, TelemetryReceiver(0) as plain:
        # the thread sets its priority as it starts: until then it is the creator's (normal)
        deadline = time.monotonic() + 10.0
        while policy(fast.thread_id) != expected[level] and time.monotonic() < deadline:
            time.sleep(0.01)
        assert policy(fast.thread_id) == expected[level]
        assert policy(plain.thread_id) == expected["normal"]


# A child that takes a signal while its main thread holds the stop event's own lock, which a
# 100 Hz loop's ``stop.wait(dt)`` does for a moment every period (the event's lock is private to
# ``threading``: this reaches in to hit that moment every time rather than once in a thousand).
# A handler that set the event itself waited for ever there: the emulator once ignored a Ctrl-C.
SIGNAL_WHILE_WAITING = """
import os, signal, sys
from app import runtime
with runtime.stop_on_signals() as stop:
    with stop._cond:
        os.kill(os.getpid(), signal.SIG{sig})
        for _ in range(1000):  # bytecodes: the handler runs here, on this thread
            pass
    print("set" if stop.wait(5.0) else "not set", flush=True)
"""


@pytest.mark.parametrize("sig", ["INT", "TERM"])
def test_a_signal_while_the_loop_holds_the_stop_events_lock_still_stops_it(sig):
    child = subprocess.run([sys.executable, "-c", SIGNAL_WHILE_WAITING.format(sig=sig)],
                           capture_output=True, text=True, timeout=30)
    assert (child.returncode, child.stdout.strip()) == (0, "set"), child.stderr


# ---------------------------------------------------------------------------- explicit set-up
# A fresh interpreter, without what the suite's own set-up put in the environment: the libraries
# first (what they change when imported is theirs), then every module of the project; then
# app.runtime.setup(), which must change what the imports did not.
IMPORT_EVERYTHING = """
import importlib, json, os, pkgutil, sys, warnings
import control, dask, distributed, joblib, matplotlib, numba, numpy, pyarrow, rerun, scipy
import scipy.signal, scipy.stats, viser
def state():
    return {"environ": dict(os.environ), "filters": [repr(f) for f in warnings.filters],
            "switch": sys.getswitchinterval(), "path": list(sys.path),
            "numba_cache": str(numba.config.CACHE_DIR)}
before = state()
imported = []
for package in ("rada_model", "controllers", "static", "app"):
    importlib.import_module(package)
    imported.append(package)
    for info in pkgutil.walk_packages(sys.modules[package].__path__, package + "."):
        importlib.import_module(info.name)
        imported.append(info.name)
after = state()
from app import runtime
runtime.setup()
print(json.dumps({"imported": imported, "before": before, "after": after, "setup": state()}))
"""


def test_importing_the_project_changes_nothing_in_the_process():
    """No module changes the environment, the warning filters, the GIL's switch interval,
    ``sys.path`` or numba's configuration when imported; ``app.runtime.setup()`` (the entry
    points' call) is what sets the numerics' environment."""
    import json
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "NUMBA_CACHE_DIR", "NUMBA_NUM_THREADS")}
    child = subprocess.run([sys.executable, "-c", IMPORT_EVERYTHING], capture_output=True,
                           text=True, timeout=300, env=env, cwd=runtime.__file__.rsplit("/", 2)[0])
    assert child.returncode == 0, child.stderr
    out = json.loads(child.stdout)
    assert {"rada_model.simulator", "controllers.closed_loop", "app.cli",
            "app.record.writer", "app.console.dashboard"} <= set(out["imported"])
    before, after = out["before"], out["after"]
    changed = {k: v for k, v in after["environ"].items() if before["environ"].get(k) != v}
    assert changed == {} and after["environ"].keys() == before["environ"].keys(), changed
    assert after["filters"] == before["filters"]
    assert (after["switch"], after["path"], after["numba_cache"]) == (
        before["switch"], before["path"], before["numba_cache"])
    done = out["setup"]["environ"]  # what the entry points' set-up does, and only it
    assert done["OPENBLAS_NUM_THREADS"] == "1"
    assert done["NUMBA_CACHE_DIR"] == runtime.numba_cache_dir()
    assert out["setup"]["numba_cache"] == done["NUMBA_CACHE_DIR"]  # numba was loaded already


def test_numbas_cache_folder_follows_the_compiled_sources(tmp_path, monkeypatch):
    """The folder is named by the sources of both packages numba compiles into one kernel: an
    edit of the model (inlined into the closed loop) gives a new folder, so no stale kernel."""
    import shutil
    from importlib.machinery import ModuleSpec
    trees = {}
    for name in runtime.COMPILED_PACKAGES:
        src = Path(importlib_spec(name))
        trees[name] = tmp_path / name
        shutil.copytree(src, trees[name], ignore=shutil.ignore_patterns("__pycache__"))

    def find_spec(name):
        spec = ModuleSpec(name, None, is_package=True)
        spec.submodule_search_locations = [str(trees[name])]
        return spec

    monkeypatch.setattr("importlib.util.find_spec", find_spec)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    first = runtime.numba_cache_dir()
    assert first.startswith(str(tmp_path / "cache" / "rada" / "numba"))
    assert runtime.numba_cache_dir() == first  # the same sources, the same folder
    for name, tree in trees.items():
        source = tree / ("dynamics.py" if name == "rada_model" else "closed_loop.py")
        source.write_text(source.read_text() + "\n# an edit\n")
        assert runtime.numba_cache_dir() != first, name
        first = runtime.numba_cache_dir()


def importlib_spec(name: str) -> str:
    from importlib.util import find_spec
    return next(iter(find_spec(name).submodule_search_locations))


def test_a_run_is_one_number_whether_numba_compiled_it_or_loaded_it(tmp_path):
    """The loop's kernels give the same bits compiled afresh in a process and loaded from
    numba's cache in the next (the cache holds each kernel optimised again inside its caller:
    with a licence to fuse multiply-adds the two can differ in the last bits), and as with the
    project's own cache: a batch with noise, delay, lost packets and every mechanism on."""
    code = (
        "import hashlib, numpy as np\n"
        "from controllers import registry\n"
        "from controllers.closed_loop import rollout_batch\n"
        "from controllers.steptest import thesis_references\n"
        "from rada_model import simulator as sim\n"
        "from rada_model.parameter_sets import parameter_set\n"
        "p = parameter_set()\n"
        "robots = [p, p.replace(wheel_ovality=0.3, wheel_slew=40.0, mast_flex_hz=6.0,\n"
        "                       propeller_lag=0.02, wheel_traction=4.0, x_cm=0.003)]\n"
        "cam = sim.CameraConfig(noise_std=sim.CAMERA_NOISE_TYPICAL, delay=1, loss=0.2)\n"
        "b = rollout_batch(robots * 3, registry.build('lqg', p), thesis_references('x')[:300],\n"
        "                  camera=cam, seed=2, config=sim.BATCH_CONFIG)\n"
        "print(hashlib.sha256(b.y.tobytes() + b.u.tobytes()"
        " + b.final_states.tobytes()).hexdigest())\n")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    runs = [subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                           text=True, timeout=600) for _ in range(2)]
    for run in runs:
        assert run.returncode == 0, run.stderr[-2000:]
    assert any((tmp_path / "numba").rglob("*closed_loop_batch*.nbc"))  # the second loaded it
    here = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=600)
    assert runs[0].stdout == runs[1].stdout == here.stdout, [r.stdout for r in runs + [here]]


def test_bound_interrupts_installs_only_over_pythons_default_in_the_main_thread():
    """A child that ignores Ctrl-C keeps ignoring it; on another thread nothing is installed;
    over Python's default the bounded handler goes in (what it does:
    ``tests/test_bad_input.py::test_ctrl_c_of_a_whole_command_is_bounded``)."""
    import signal
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers are the main thread's")
    saved = signal.getsignal(signal.SIGINT)
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        runtime.bound_interrupts()
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        signal.signal(signal.SIGINT, signal.default_int_handler)
        on_thread(runtime.bound_interrupts)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        runtime.bound_interrupts()  # not called here: its timer would end this process
        handler = signal.getsignal(signal.SIGINT)
        assert handler not in (signal.default_int_handler, signal.SIG_IGN, signal.SIG_DFL)
    finally:
        signal.signal(signal.SIGINT, saved)
