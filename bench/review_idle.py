"""The web viewer of ``rada review`` with nobody watching: the CPU its process takes.

Rerun 0.41's viewer, given a recording on its command line (``rerun FILE --web-viewer``),
polls the finished file source without rest once it has read it; ``rada review --web`` gives
it the files as a client of its gRPC server instead (``app/review/viewer.py``), and the viewer
then waits. This starts each of the two for the same recording with no browser connected, lets
it read the file for ``--settle`` seconds, then samples its CPU time over ``--seconds``, and
prints the share of a core each took (and the anchor: the same viewer with no file, idle).

Usage::

    python bench/review_idle.py FILE.rrd [--settle 10] [--seconds 30] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from app import runtime

runtime.setup()  # this benchmark's process set-up


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of ``pid`` [s] (Linux ``/proc``)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def viewer_pid(proc: subprocess.Popen) -> int:
    """The rerun viewer: ``proc`` itself, or (for ``rada review``) its one child."""
    if os.path.basename(proc.args[0]) == "rerun":
        return proc.pid
    end = time.monotonic() + 60
    while time.monotonic() < end:
        try:
            kids = open(f"/proc/{proc.pid}/task/{proc.pid}/children").read().split()
        except OSError:
            kids = []
        if kids:
            return int(kids[0])
        time.sleep(0.2)
    raise RuntimeError("rada review started no viewer")


def measure(cmd: list[str], settle: float, seconds: float) -> float:
    """Cores taken by the viewer ``cmd`` starts, over ``seconds`` after ``settle``."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            stdin=subprocess.DEVNULL, env={**os.environ, "BROWSER": "true"},
                            start_new_session=True)
    try:
        pid = viewer_pid(proc)
        time.sleep(settle)
        a = cpu_seconds(pid)
        time.sleep(seconds)
        return (cpu_seconds(pid) - a) / seconds
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("file", metavar="FILE.rrd")
    ap.add_argument("--settle", type=float, default=10.0)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    from app.review.viewer import rerun_executable
    rerun = rerun_executable()
    web = ["--web-viewer", "--bind", "127.0.0.1", "--web-viewer-port", "0", "--port", "0"]
    res = {
        "idle viewer, no file": measure([rerun, *web], a.settle, a.seconds),
        "rerun FILE --web-viewer (before)": measure([rerun, a.file, *web], a.settle, a.seconds),
        "rada review --web FILE (now)": measure(
            [sys.executable, "-m", "app.cli", "review", "--web", "--port", "0", "--grpc-port",
             "0", a.file], a.settle, a.seconds),
    }
    if a.json:
        print(json.dumps({"file": a.file, "seconds": a.seconds, "cores": res}))
    else:
        print(f"web viewer CPU with no browser connected, {os.path.basename(a.file)} "
              f"({os.path.getsize(a.file) / 1e6:.1f} MB), over {a.seconds:g} s after "
              f"{a.settle:g} s:")
        for k, v in res.items():
            print(f"  {k:<36} {100 * v:5.1f} % of a core")
        print("  (python bench/review_idle.py FILE.rrd)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
