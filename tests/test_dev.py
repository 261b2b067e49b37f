"""`./dev test`: the whole suite's three runs and the exit code it gives CI.

The script runs here against a stand-in virtual environment whose `python` only records its
arguments and exits with the code chosen for that run, so what is checked is the script's own
logic: which runs it starts, that all three always run, and that its exit code is the first
failing run's (0 only when all three pass).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# the stand-in interpreter: records "<marker expression>" per run, exits with the code given in
# the environment for that run (FAKE_RC_LOGIC, FAKE_RC_REALTIME, FAKE_RC_BROWSER)
FAKE_PYTHON = r"""#!/usr/bin/env bash
marker=""
prev=""
for a in "$@"; do
    [ "$prev" = "-m" ] && [ "$a" != "pytest" ] && marker=$a
    prev=$a
done
echo "$marker" >> "$FAKE_LOG"
case "$marker" in
    "not browser and not realtime") exit "${FAKE_RC_LOGIC:-0}" ;;
    "realtime and not browser") exit "${FAKE_RC_REALTIME:-0}" ;;
    browser) exit "${FAKE_RC_BROWSER:-0}" ;;
esac
exit 99
"""

pytestmark = pytest.mark.skipif(
    not (Path("/usr/bin/chromium").exists() and shutil.which("cc")),
    reason="./dev test would install Chromium and a C compiler first",
)


def run_dev(tmp_path: Path, **codes: int) -> tuple[int, list[str], str]:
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
        ["bash", str(ROOT / "dev"), "test"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    runs = log.read_text().splitlines() if log.exists() else []
    return proc.returncode, runs, proc.stdout + proc.stderr


def test_all_three_runs_pass_and_the_script_exits_0(tmp_path):
    rc, runs, out = run_dev(tmp_path)
    assert rc == 0, out
    assert sorted(runs) == sorted(
        ["not browser and not realtime", "realtime and not browser", "browser"]
    )
    # the browsers run last, after both others have ended
    assert runs[-1] == "browser"
    # the logic run's log is printed and its temporary file removed
    assert "== 1. the logic tests (run in the background)" in out
    assert not list(tmp_path.glob("rada-logic-tests.*"))


@pytest.mark.parametrize(
    ("codes", "expected"),
    [
        ({"logic": 1}, 1),
        ({"realtime": 2}, 2),
        ({"browser": 1}, 1),
        # the first failing run's code, in the runs' order: 1 logic, 2 realtime, 3 browser
        ({"realtime": 2, "browser": 1}, 2),
        ({"logic": 3, "browser": 1}, 3),
        ({"logic": 3, "realtime": 2}, 3),
    ],
)
def test_a_failing_run_fails_the_script_and_the_others_still_run(tmp_path, codes, expected):
    rc, runs, out = run_dev(tmp_path, **codes)
    assert rc == expected, out
    assert len(runs) == 3, runs
