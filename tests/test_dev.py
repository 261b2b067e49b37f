"""`./dev test`: the whole suite's four runs and the exit code it gives CI.

The script runs here against a stand-in virtual environment whose `python` only records its
arguments, when it started and ended, and exits with the code chosen for that run, so what is
checked is the script's own logic: which runs it starts and in which order, that all four always
run, and that its exit code is the first failing run's (0 only when all four pass).
"""

from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# the stand-in interpreter: records "<marker expression>" per run, exits with the code given in
# the environment for that run (FAKE_RC_LOGIC, FAKE_RC_REALTIME, FAKE_RC_BROWSER, FAKE_RC_PURE);
# the kernels' compilation before them (`python -c ...`) is the event "compile", the lint gate
# before that (`python -m ruff check ...`) the event "lint ARGS" (exit code FAKE_RC_LINT)
FAKE_PYTHON = r"""#!/usr/bin/env bash
if [ "$1" = "-m" ] && [ "$2" = "ruff" ]; then
    shift 2
    echo "lint $*" >> "$FAKE_LOG.events"
    exit "${FAKE_RC_LINT:-0}"
fi
if [ "$1" = "-c" ]; then
    case "$2" in *compile_all_kernels*) echo "compile" >> "$FAKE_LOG.events" ;; esac
    exit "${FAKE_RC_COMPILE:-0}"
fi
marker=""
prev=""
for a in "$@"; do
    [ "$prev" = "-m" ] && [ "$a" != "pytest" ] && marker=$a
    prev=$a
done
echo "$marker" >> "$FAKE_LOG"
echo "start $marker" >> "$FAKE_LOG.events"
echo "end $marker" >> "$FAKE_LOG.events"
[ -d "$RADA_CACHE_DIR" ] && echo "$RADA_CACHE_DIR" >> "$FAKE_LOG.cache"
v1=$(sed -n 's/^[0-9]*:\(cpu\|cpu,cpuacct\|cpuacct,cpu\):\(.*\)$/\2/p' /proc/self/cgroup)
v2=$(sed -n 's/^0::\(.*\)$/\1/p' /proc/self/cgroup)
idle=$(cat "/sys/fs/cgroup/cpu$v1/cpu.idle" 2>/dev/null || cat "/sys/fs/cgroup$v2/cpu.idle" \
       2>/dev/null || echo "-")
echo "$marker|cpu:$v1 unified:$v2|$idle" >> "$FAKE_LOG.cgroup"
case "$marker" in
    "not browser and not realtime and not pure") exit "${FAKE_RC_LOGIC:-0}" ;;
    "realtime and not browser") exit "${FAKE_RC_REALTIME:-0}" ;;
    browser) exit "${FAKE_RC_BROWSER:-0}" ;;
    "pure and not browser and not realtime") exit "${FAKE_RC_PURE:-0}" ;;
esac
exit 99
"""

pytestmark = pytest.mark.skipif(
    not (Path("/usr/bin/chromium").exists() and shutil.which("cc")),
    reason="./dev test would install Chromium and a C compiler first",
)


def run_dev(tmp_path: Path, *args: str, command: str = "test",
            **codes: int) -> tuple[int, list[str], str]:
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True, exist_ok=True)
    python = venv / "bin" / "python"
    python.write_text(FAKE_PYTHON)
    python.chmod(0o755)
    stamp = venv / ".installed-[test,mocap]"
    stamp.touch()
    # newer than pyproject.toml, so the script installs nothing
    future = (ROOT / "pyproject.toml").stat().st_mtime + 3600
    os.utime(stamp, (future, future))
    log = tmp_path / "runs.log"
    env = dict(os.environ, RADA_VENV=str(venv), FAKE_LOG=str(log), TMPDIR=str(tmp_path))
    env.update({f"FAKE_RC_{name.upper()}": str(code) for name, code in codes.items()})
    proc = subprocess.run(
        ["bash", str(ROOT / "dev"), command, *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    runs = log.read_text().splitlines() if log.exists() else []
    return proc.returncode, runs, proc.stdout + proc.stderr


LOGIC, REALTIME = "not browser and not realtime and not pure", "realtime and not browser"
BROWSER, PURE = "browser", "pure and not browser and not realtime"


def test_all_four_runs_pass_and_the_script_exits_0(tmp_path):
    rc, runs, out = run_dev(tmp_path)
    assert rc == 0, out
    assert sorted(runs) == sorted([LOGIC, REALTIME, BROWSER, PURE])
    # the kernels are compiled first, once; the browsers and the pure computations start
    # once both others have ended
    events = (tmp_path / "runs.log.events").read_text().splitlines()
    assert events[0] == "lint check ." and events.count("lint check .") == 1, events
    assert events[1] == "compile" and events.count("compile") == 1, events
    assert max(events.index(f"end {m}") for m in (LOGIC, REALTIME)) < \
        min(events.index(f"start {m}") for m in (BROWSER, PURE))
    # the background runs' reports are printed and their temporary files removed
    assert "== 1. the logic tests (run in the background)" in out
    assert "== 4. the tests that only compute (run in the background)" in out
    assert out.index("== 1. the logic tests (run") < out.index("== 3. the browser tests")
    assert not list(tmp_path.glob("rada-*"))
    # one folder of Riccati solutions for the four runs, in TMPDIR, removed at the end
    caches = (tmp_path / "runs.log.cache").read_text().splitlines()
    assert len(caches) == 4 and len(set(caches)) == 1
    assert Path(caches[0]).parent == tmp_path and not Path(caches[0]).exists()


def idle_cgroup_possible() -> bool:
    """Whether this machine lets ``./dev test`` make a control group with ``cpu.idle``."""
    return os.geteuid() == 0 and any(
        Path(b, "cpu.idle").exists() or Path(b, "cgroup.subtree_control").exists()
        and "cpu" in Path(b, "cgroup.subtree_control").read_text().split()
        for b in ("/sys/fs/cgroup/cpu", "/sys/fs/cgroup"))


def test_run_4_has_an_idle_cpu_group_removed_at_the_end(tmp_path):
    """Run 4 runs in a control group of its own (``rada-tests-<pid>``, its CPU share idle), runs
    1, 2 and 3 where the script runs; the group is gone once the script has ended."""
    if not idle_cgroup_possible():
        pytest.skip("no control group with cpu.idle can be made here: run 4 is at nice 19 "
                    "only")
    rc, runs, out = run_dev(tmp_path)
    assert rc == 0, out
    rows = [line.split("|") for line in (tmp_path / "runs.log.cgroup").read_text().splitlines()]
    where = {marker: group for marker, group, _ in rows}
    idle = {marker: flag for marker, _, flag in rows}
    assert set(where) == {LOGIC, REALTIME, BROWSER, PURE}
    found = re.search(r"/(rada-tests-\d+)", where[PURE])
    assert found, where
    assert idle[PURE] == "1", idle  # its CPU share idle
    name = found.group(1)  # (the others run where this test runs, in a group or not)
    assert all(name not in where[m] for m in (LOGIC, REALTIME, BROWSER)), where
    assert not Path("/sys/fs/cgroup/cpu", name).exists() and \
        not Path("/sys/fs/cgroup", name).exists()


@pytest.mark.parametrize(
    ("codes", "expected"),
    [
        ({"logic": 1}, 1),
        ({"realtime": 2}, 2),
        ({"browser": 1}, 1),
        ({"pure": 4}, 4),
        # the first failing run's code, in the runs' order: 1 logic, 2 realtime, 3 browser,
        # 4 pure
        ({"realtime": 2, "browser": 1}, 2),
        ({"logic": 3, "browser": 1}, 3),
        ({"logic": 3, "realtime": 2}, 3),
        ({"browser": 1, "pure": 4}, 1),
        ({"realtime": 2, "pure": 4}, 2),
    ],
)
def test_a_failing_run_fails_the_script_and_the_others_still_run(tmp_path, codes, expected):
    rc, runs, out = run_dev(tmp_path, **codes)
    assert rc == expected, out
    assert len(runs) == 4, runs


@pytest.mark.parametrize("code", [1, 2])
def test_a_failing_lint_gate_fails_the_suite_and_runs_no_test(tmp_path, code):
    """ruff's findings (exit 1) or its own error (exit 2): the suite's exit code, nothing run."""
    rc, runs, out = run_dev(tmp_path, lint=code)
    assert rc == code, out
    assert runs == [] and "== 0. the lint gate" in out and "== 2." not in out
    events = (tmp_path / "runs.log.events").read_text().splitlines()
    assert events == ["lint check ."], events


def test_dev_lint_runs_the_gate_alone_with_its_arguments(tmp_path):
    rc, runs, _ = run_dev(tmp_path, command="lint")
    assert rc == 0 and runs == []
    rc, _, _ = run_dev(tmp_path, "app/cli.py", "--statistics", command="lint", lint=1)
    assert rc == 1
    events = (tmp_path / "runs.log.events").read_text().splitlines()
    assert events == ["lint check .", "lint check app/cli.py --statistics"], events


def test_a_failing_compilation_of_the_kernels_still_runs_the_four(tmp_path):
    """The kernels' compilation only saves time: if it fails, the runs still run (their
    tests then say what is wrong) and the exit code is theirs."""
    rc, runs, out = run_dev(tmp_path, compile=1)
    assert rc == 0, out
    assert sorted(runs) == sorted([LOGIC, REALTIME, BROWSER, PURE])
    rc, runs, out = run_dev(tmp_path / "again", compile=1, browser=3)
    assert rc == 3 and len(runs) == 4, out


# ------------------------------------------------------------------ the `pure` marker's promise
# What a test marked `pure` may not do: it runs at the lowest priority beside the browser tests
# and may wait for the CPU for tens of seconds, so nothing in it may wait on the wall clock (a
# process it runs to its end, a compiler say, is allowed: without a timeout nothing can expire).
NOT_PURE_NAMES = {"Popen", "Thread", "Timer", "socket", "sleep", "monotonic", "perf_counter",
                  "open_recorder", "start_console", "start_emulator", "scripted_against_emulator",
                  "sync_playwright", "SessionProcess", "DaskEngine"}
NOT_PURE_KEYWORDS = {"timeout", "timeout_s", "process"}
NOT_PURE_FLAGS = {"--record", "--port"}  # a command's recording or server, run in-process
NOT_PURE_MARKS = {"realtime", "browser"}


def pure_modules() -> list[Path]:
    """The test modules whose module-level ``pytestmark`` holds ``pytest.mark.pure``."""
    out = []
    for path in sorted((ROOT / "tests").glob("test_*.py")):
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.Assign) and any(
                    isinstance(t, ast.Name) and t.id == "pytestmark" for t in node.targets):
                if any(isinstance(n, ast.Attribute) and n.attr == "pure"
                       for n in ast.walk(node.value)):
                    out.append(path)
    return out


def wall_clock_uses(path: Path) -> list[str]:
    """``name (line)`` of everything in ``path`` that would wait on the wall clock."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Name) and node.id in NOT_PURE_NAMES:
            found.append(f"{node.id} ({node.lineno})")
        elif isinstance(node, ast.Attribute) and node.attr in NOT_PURE_NAMES | NOT_PURE_MARKS:
            found.append(f"{node.attr} ({node.lineno})")
        elif isinstance(node, ast.keyword) and node.arg in NOT_PURE_KEYWORDS:
            found.append(f"{node.arg}= ({node.value.lineno})")
        elif isinstance(node, ast.Constant) and node.value in NOT_PURE_FLAGS:
            found.append(f"{node.value} ({node.lineno})")
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names = [a.name for a in node.names] + [getattr(node, "module", None) or ""]
            found += [f"import {n} ({node.lineno})" for n in names
                      if n.split(".")[0] in ("threading", "socket", "viser", "playwright")]
    return found


def test_the_pure_modules_wait_on_nothing():
    mods = pure_modules()
    assert len(mods) >= 10, mods  # the marker is in use (a rename would empty this test)
    bad = {p.name: uses for p in mods if (uses := wall_clock_uses(p))}
    assert not bad, f"marked pure but waits on the wall clock: {bad}"


def test_the_guard_sees_what_it_forbids(tmp_path):
    f = tmp_path / "test_x.py"
    f.write_text("import threading\nimport time\n\n"
                 "def test_a():\n    time.sleep(1)\n    rada('sim', process=True)\n"
                 "    subprocess.run(['cc'], timeout=5)\n"
                 "    rada('scenario', '--record', 'r.rrd')\n")
    assert sorted(wall_clock_uses(f)) == sorted(
        ["import threading (1)", "sleep (5)", "process= (6)", "timeout= (7)", "--record (8)"])
