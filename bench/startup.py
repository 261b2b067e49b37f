"""Start-up: the commands that need no design, against the interpreter's own start.

Each command (``rada --help``, ``rada params``, ``rada keygen FILE``, ``rada export --help``)
runs as a new process, as a user runs it, ``--repeat`` times; the best wall time counts (the
machine is shared), the median is printed too. Anchor, in the same run: ``python -c pass`` with
the same interpreter. ``rada params`` reads the derived a_H and u_nom from the cache on disk
(``rada_model.parameter_sets.derived_values``); the run before the clock starts fills it. Goal:
each command under 1 s. ``python -X importtime`` shows where a command's imports go.

    python bench/startup.py [--json] [--repeat 7]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
COMMANDS = (("--help",), ("params",), ("keygen", "KEY"), ("export", "--help"))


def wall(cmd: list[str], cwd: Path) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   check=True)
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    rada = str(Path(sys.executable).parent / "rada")
    out = {"repeat": args.repeat, "commands": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        subprocess.run([rada, "params"], cwd=tmp, stdout=subprocess.DEVNULL, check=True)
        runs = {"python -c pass": [wall([sys.executable, "-c", "pass"], tmp)
                                   for _ in range(args.repeat)]}
        for c in COMMANDS:
            times = []
            for i in range(args.repeat):
                argv = [rada, *(f"key{i}" if a == "KEY" else a for a in c)]
                times.append(wall(argv, tmp))
            runs["rada " + " ".join(c).replace("KEY", "FILE")] = times
    anchor = min(runs["python -c pass"])
    for name, times in runs.items():
        out["commands"][name] = {"best_s": min(times), "median_s": statistics.median(times),
                                 "vs_python": min(times) / anchor}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"best of {args.repeat} (median), {os.cpu_count()} cores; goal: each command < 1 s")
    for name, r in out["commands"].items():
        print(f"  {name:<22} {r['best_s']:6.3f} s ({r['median_s']:.3f})  "
              f"{r['vs_python']:5.1f} x python -c pass")
    return 0


if __name__ == "__main__":
    sys.exit(main())
