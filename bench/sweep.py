"""Sweep speed: N robots of ``static/uncertainty/thesis.toml`` through the step test of both
axes, in this process and on a Dask cluster on loopback, and the two compared bit for bit.

* ``local_s``: ``rada sweep``'s in-process engine (the compiled batch on all cores, the next
  chunk simulating while this one's metrics are computed);
* ``dask_s``: the same sweep on a real ``dask scheduler`` with ``--workers`` ``dask worker``
  processes on this machine (one thread each; started and warmed before the clock starts);
* ``identical``: every row of the two runs equal.

Both give robots per second and the aggregate real-time factor (simulated seconds per wall
second: 20 s per run, two runs per robot). On a single machine the cluster adds scheduling and
the transfer of rows; it pays off when the workers are on other machines.

    python bench/sweep.py [--json] [--samples 1000] [--workers 2] [--no-dask]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app import runtime

runtime.setup()  # this benchmark's process set-up, before numpy loads


def start_cluster(workers: int, tmp: Path):
    """A scheduler and ``workers`` workers on loopback: (address, processes)."""
    dask = str(Path(sys.executable).parent / "dask")
    log = open(tmp / "cluster.log", "w")
    sched_file = tmp / "scheduler.json"
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(sched_file)],
                              stdout=log, stderr=subprocess.STDOUT, cwd=tmp)]
    end = time.monotonic() + 60
    while True:
        try:
            address = json.loads(sched_file.read_text())["address"]
            break
        except (OSError, ValueError, KeyError):
            if time.monotonic() > end:
                raise RuntimeError("the scheduler did not start") from None
            time.sleep(0.2)
    procs += [subprocess.Popen([dask, "worker", address, "--nthreads", "1", "--no-dashboard",
                                "--memory-limit", "0"], stdout=log, stderr=subprocess.STDOUT,
                               cwd=ROOT) for _ in range(workers)]
    return address, procs


def stop(procs) -> None:
    import signal
    for p in procs[::-1]:
        p.send_signal(signal.SIGINT)
    for p in procs[::-1]:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-dask", action="store_true")
    args = ap.parse_args()

    import tempfile

    from app.studies import engine as eng
    from controllers.montecarlo import SweepSpec, chunks
    from controllers.uncertainty import Uncertainty
    from rada_model.parameter_sets import parameter_set
    spec = SweepSpec(Uncertainty.load(nominal=parameter_set())).validate()
    eng.run_chunks(eng.LocalEngine(), spec, chunks(2, 2), progress=False)  # warm
    n = args.samples
    sim_s = 20.0 * 2 * n
    local = eng.run_chunks(eng.LocalEngine(), spec, chunks(n, eng.LOCAL_CHUNK), progress=False)
    rows_local = sorted((r for p in local.results for r in p), key=lambda r: r["sample"])
    out = {"samples": n, "cores": os.cpu_count(), "local_s": local.seconds,
           "local_rtf": sim_s / local.seconds, "local_robots_per_s": n / local.seconds}
    if not args.no_dask:
        with tempfile.TemporaryDirectory() as tmp:
            address, procs = start_cluster(args.workers, Path(tmp))
            try:
                engine = eng.DaskEngine(address, worker_wait=120, min_workers=args.workers)
                try:
                    eng.run_chunks(engine, spec, chunks(2 * args.workers, 2), progress=False)
                    run = eng.run_chunks(engine, spec, chunks(n, eng.DASK_CHUNK),
                                         progress=False)
                finally:
                    engine.close()
            finally:
                stop(procs)
        rows_dask = sorted((r for p in run.results for r in p), key=lambda r: r["sample"])
        out.update(dask_s=run.seconds, dask_rtf=sim_s / run.seconds,
                   dask_robots_per_s=n / run.seconds, dask_workers=args.workers,
                   identical=rows_dask == rows_local)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{n} robots x 2 axes of 20 s, {os.cpu_count()} cores")
    print(f"in process : {out['local_s']:7.2f} s  ({out['local_robots_per_s']:.0f} robots/s, "
          f"{out['local_rtf']:.0f} x real time aggregate)")
    if "dask_s" in out:
        print(f"Dask       : {out['dask_s']:7.2f} s  ({out['dask_robots_per_s']:.0f} robots/s, "
              f"{out['dask_rtf']:.0f} x; {args.workers} workers on loopback); identical rows: "
              f"{'yes' if out['identical'] else 'NO'}")
    return 0


if __name__ == "__main__":
    from bench.provenance import announce
    announce()
    sys.exit(main())
