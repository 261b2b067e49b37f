"""Shared fixtures, and the suite's process set-up (:func:`pytest_configure`, before any test
module imports numpy)."""

import os
import signal
import warnings

import psutil
import pytest


def pytest_configure(config):
    """The suite's entry point: the project's process set-up (``app.runtime.setup``), then what
    the tests need of this process."""
    from app import runtime
    runtime.setup()
    _own_design_cache()
    # A suite started in the background by a non-interactive shell inherits SIGINT ignored, and
    # so would every child it starts: the tests that stop a child with Ctrl-C (SIGINT) would
    # then wait for nothing. A handler here (not SIG_IGN) is reset to the default in each exec'd
    # child.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    _become_subreaper()


_retries: list[tuple[str, str]] = []  # (test, what it said) of every retry in this run


def pytest_warning_recorded(warning_message, when, nodeid, location):
    """Count the tests that tried a step again (``tests.helpers.retried``), on every worker."""
    from tests.helpers import Retry
    if issubclass(warning_message.category, Retry):
        _retries.append((nodeid, str(warning_message.message)))


def pytest_terminal_summary(terminalreporter):
    """A retry is a flake: each one is listed, and counted, at the end of the report."""
    if not _retries:
        return
    terminalreporter.section("retries", sep="=", yellow=True)
    for nodeid, message in _retries:
        terminalreporter.write_line(f"RETRIED {nodeid}: {message}")
    n = len(_retries)
    terminalreporter.write_line(f"{n} retr{'y' if n == 1 else 'ies'} in "
                                f"{len({t for t, _ in _retries})} test(s)", yellow=True)


def _own_design_cache() -> None:
    """The Riccati solutions the suite's processes keep on disk (``controllers.riccati``) go to
    a folder of this run, shared by its workers and every process they start (they inherit the
    environment), never to the user's cache; removed at the end. ``./dev test`` gives its four
    runs one folder."""
    import atexit
    import shutil
    import tempfile
    if "RADA_CACHE_DIR" not in os.environ:
        folder = tempfile.mkdtemp(prefix="rada-test-cache-")
        os.environ["RADA_CACHE_DIR"] = folder
        atexit.register(shutil.rmtree, folder, True)


def _become_subreaper() -> None:
    """Orphans of the tests' children (a viewer whose parent a test killed) are re-parented to
    this process rather than to init, so the fixture below still sees them (Linux's
    ``PR_SET_CHILD_SUBREAPER``; elsewhere nothing happens)."""
    import ctypes
    try:
        ctypes.CDLL(None, use_errno=True).prctl(36, 1, 0, 0, 0)  # PR_SET_CHILD_SUBREAPER
    except (OSError, AttributeError):
        pass


def _started_by(proc: psutil.Process, owners: set[int]) -> bool:
    """Whether ``proc`` descends from one of ``owners``: the processes of a module's fixture (its
    browser, which starts and ends a renderer per page), which outlive each test by design and
    look after their own children."""
    try:
        return any(p.pid in owners for p in proc.parents())
    except psutil.Error:
        return True  # gone meanwhile


@pytest.fixture(autouse=True)
def _no_process_outlives_its_test():
    """Kill what a test leaves running (a child its own clean-up missed, e.g. after a failed
    assertion), so that it cannot load the machine for the tests after it; warns naming it."""
    me = psutil.Process()
    before = {p.pid for p in me.children(recursive=True)}
    yield
    left = [p for p in me.children(recursive=True)
            if p.pid not in before and not _started_by(p, before)]
    if not left:
        return
    _, alive = psutil.wait_procs(left, timeout=2.0)  # a child still exiting by itself
    for p in alive:
        try:
            name = " ".join(p.cmdline()[:3])
            p.kill()
            warnings.warn(f"killed process {p.pid} ({name}) left running by the test",
                          stacklevel=1)
        except psutil.Error:
            pass
    psutil.wait_procs(alive, timeout=5.0)


@pytest.fixture(autouse=True)
def _realtime_tests_run_as_the_loops_processes(request):
    """A test marked ``realtime`` runs its loops (an emulator, a hardware session, a receiver)
    in this process as the product's processes run theirs (``app.runtime.realtime``: a short
    switch interval, the objects alive now frozen out of the collector's sight), and with the
    cyclic garbage collector off; then the process is as it was. A full collection holds the
    GIL, and beyond 0.1 s the link goes stale: over a pytest worker's heap (every test module,
    numba's compiled code) and a test's own objects (the 20 %-loss test keeps its snapshots) a
    collection can take that long, where the product's processes keep no such objects."""
    if request.node.get_closest_marker("realtime") is None:
        yield
        return
    import gc

    from app import runtime
    enabled = gc.isenabled()
    with runtime.realtime():
        gc.disable()
        try:
            yield
        finally:
            if enabled:
                gc.enable()


@pytest.fixture(scope="session")
def params():
    from rada_model.parameter_sets import parameter_set
    return parameter_set("table-4.5")


@pytest.fixture(scope="session")
def artifacts(tmp_path_factory):
    """Directory for test artefacts (screenshots) kept after the run: test-artifacts/."""
    from pathlib import Path
    d = Path(__file__).resolve().parent.parent / "test-artifacts"
    d.mkdir(exist_ok=True)
    return d


RUN_LAST = (
    "tests/test_hardware.py::test_a_held_deadman_drives_the_robot_with_ten_other_browsers",
)
"""Tests run after the others of their run: beside ``./dev test``'s run 4 (the tests that only
compute) at nice 19, where it cannot have a control group of its own whose CPU share is idle, the
ten other browsers, themselves at the lowest priority, would share the CPU with it while they load;
run 4 is over by then."""


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: item.nodeid in RUN_LAST)  # stable: the others keep their order
