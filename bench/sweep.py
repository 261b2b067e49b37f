"""Sweep speed: N robots of ``static/uncertainty/thesis.toml`` through the step test of both
axes, against the batch of rollouts alone, in this process and on a Dask cluster on loopback.

Anchor, in the same run: ``rollouts_s``, the compiled batch of the sweep's rollouts alone
(``controllers.montecarlo.simulate`` of every chunk, one after the other, nothing else). Then:

* ``metrics_s``: the step metrics of those chunks alone (``controllers.montecarlo.measure``, the
  batch metrics over the cores); goal: under a quarter of ``local_s``;
* ``local_s``: ``rada sweep``'s in-process engine end to end (the compiled batch on all cores,
  the next chunk simulating while this one's metrics are computed), and ``local_vs_rollouts``,
  its ratio to the anchor;
* ``command_s``: the ``rada sweep --json`` command as a user runs it (a new process: start-up,
  the design, the sweep, its summary), and its ``sweep_s`` (the sweep's own ``seconds``);
* ``console``: the console's Monte Carlo (``app.console.robustness.monte_carlo``, the code of
  its child, here at normal priority) of ``--console-robots`` robots (200, SSPRK(4,3) at one
  10 ms step, chunks of 25): ``mc_s`` against its rollouts alone (``mc_rollouts_s``), and the
  CPU seconds of both (on an idle machine the wall time approaches the CPU time over the
  cores); goal: under 0.5 s on an idle machine;
* ``dask_s``: the same sweep on a real ``dask scheduler`` with ``--workers`` ``dask worker``
  processes on this machine (one thread each; started and warmed before the clock starts), and
  ``identical``: every row of the two runs equal; and a task's data (its spec and robots in,
  the bytes of a robot's row out, as pickled) and this process's peak memory, for
  ``docs/scale.md``.

Each gives the aggregate real-time factor (``*_rtf``: simulated seconds per wall second, 20 s
per run, two runs per robot); goal for the command: 10 000 x on two cores. ``--repeat`` runs
each of the in-process figures several times (the machine is shared): the best counts, the
median is printed too. On a single machine the cluster adds scheduling and the transfer of rows;
it pays off when the workers are on other machines.

    python bench/sweep.py [--json] [--samples 1000] [--workers 2] [--repeat 3] [--no-dask]
                          [--no-command] [--console-robots 200] [--integrator ssprk43|rk4]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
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


def parts(spec, chunk_list, ctrl) -> tuple[float, float, list]:
    """The anchor and the metrics alone: (rollouts_s, metrics_s, rows)."""
    from controllers import montecarlo as sw
    t0 = time.perf_counter()
    sims = [sw.simulate(spec, c, ctrl) for c in chunk_list]
    t1 = time.perf_counter()
    rows = [r for s in sims for r in sw.measure(spec, s)]
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, rows


def command(n: int, integrator: str) -> tuple[float, float]:
    """``rada sweep --samples n --integrator I --json``: (wall seconds of the process, the
    sweep's seconds)."""
    rada = str(Path(sys.executable).parent / "rada")
    t0 = time.perf_counter()
    out = subprocess.run([rada, "sweep", "--samples", str(n), "--integrator", integrator,
                          "--json"], capture_output=True, text=True, check=True,
                         cwd=ROOT).stdout
    return time.perf_counter() - t0, float(json.loads(out)["seconds"])


def console_mc(n: int, repeat: int) -> dict:
    """The console's Monte Carlo of ``n`` robots against its rollouts alone (best of
    ``repeat``): wall and CPU seconds of each."""
    from app.console import robustness as rb
    from controllers import registry
    from controllers.montecarlo import chunks, simulate_robots
    from controllers.uncertainty import Uncertainty
    from rada_model.parameter_sets import parameter_set
    params = parameter_set()
    unc = Uncertainty.load(None, params)
    spec = rb.mc_spec(unc)
    robots = [unc.robot(params, rb.MC_SEED, k) for k in range(n)]
    ctrl = registry.build("lqg", params, None, role="scenario")
    list(rb.monte_carlo(spec, robots[:4], ctrl))  # warm
    best = {"mc_rollouts_s": 1e9, "mc_rollouts_cpu_s": 1e9, "mc_s": 1e9, "mc_cpu_s": 1e9}
    runs = []
    for _ in range(max(1, repeat)):
        t0, c0 = time.perf_counter(), time.process_time()
        for c in chunks(n, rb.MC_CHUNK):
            simulate_robots(spec, robots[c.start:c.stop], ctrl)
        t1, c1 = time.perf_counter(), time.process_time()
        rows = [r for part in rb.monte_carlo(spec, robots, ctrl) for r in part]
        t2, c2 = time.perf_counter(), time.process_time()
        assert len(rows) == n
        runs.append((t1 - t0, t2 - t1))
        for k, v in (("mc_rollouts_s", t1 - t0), ("mc_rollouts_cpu_s", c1 - c0),
                     ("mc_s", t2 - t1), ("mc_cpu_s", c2 - c1)):
            best[k] = min(best[k], v)
    return {"mc_robots": n, **best, "mc_vs_rollouts": best["mc_s"] / best["mc_rollouts_s"],
            "mc_runs_s": runs}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--samples", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument("--no-command", action="store_true")
    ap.add_argument("--console-robots", type=int, default=200, help="0: no console row")
    from rada_model.simulator import INTEGRATION
    ap.add_argument("--integrator", default="ssprk43", choices=tuple(INTEGRATION),
                    help="the sweep's integration, as rada sweep --integrator (default its)")
    args = ap.parse_args()

    import pickle
    import resource
    import tempfile

    from app.studies import engine as eng
    from controllers.montecarlo import SweepSpec, chunks
    from controllers.uncertainty import Uncertainty
    from rada_model.parameter_sets import parameter_set
    # the sweep `rada sweep` runs by default (its --integrator), or --integrator rk4's
    spec = SweepSpec(Uncertainty.load(nominal=parameter_set()),
                     config=INTEGRATION[args.integrator]).validate()
    ctrl = spec.build()
    eng.run_chunks(eng.LocalEngine(), spec, chunks(6, 3), progress=False)  # warm
    n = args.samples
    sim_s = 20.0 * 2 * n
    todo = chunks(n, eng.LOCAL_CHUNK)
    runs: dict[str, list[float]] = {"rollouts": [], "metrics": [], "local": [], "command": [],
                                    "sweep": []}
    rows_local = None
    for _ in range(max(1, args.repeat)):
        r_s, m_s, rows_parts = parts(spec, todo, ctrl)
        local = eng.run_chunks(eng.LocalEngine(), spec, todo, progress=False)
        runs["rollouts"].append(r_s)
        runs["metrics"].append(m_s)
        runs["local"].append(local.seconds)
        rows_local = sorted((r for p in local.results for r in p), key=lambda r: r["sample"])
        assert rows_local == sorted(rows_parts, key=lambda r: r["sample"])
        if not args.no_command:
            c_s, s_s = command(n, args.integrator)
            runs["command"].append(c_s)
            runs["sweep"].append(s_s)
    best = {k: min(v) for k, v in runs.items() if v}
    med = {k: statistics.median(v) for k, v in runs.items() if v}
    out = {"samples": n, "cores": os.cpu_count(), "repeat": args.repeat, "runs_s": runs,
           "integrator": args.integrator}
    for k in best:
        out[f"{k}_s"] = best[k]
        out[f"{k}_rtf"] = sim_s / best[k]
        out[f"{k}_median_s"] = med[k]
    out["local_vs_rollouts"] = best["local"] / best["rollouts"]
    out["metrics_share_of_local"] = best["metrics"] / best["local"]
    if args.console_robots:
        out.update(console_mc(args.console_robots, args.repeat))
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
        # the data of a task as pickle carries it (Dask's own framing adds little): its spec
        # and chunk in, its rows out
        task_in = len(pickle.dumps((spec, list(chunks(n, eng.DASK_CHUNK)[0]))))
        out.update(dask_task_in_bytes=task_in, dask_tasks=len(run.results),
                   dask_row_bytes=len(pickle.dumps(rows_dask)) / n,
                   client_maxrss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
        out.update(dask_s=run.seconds, dask_rtf=sim_s / run.seconds,
                   dask_robots_per_s=n / run.seconds, dask_workers=args.workers,
                   dask_vs_rollouts=run.seconds / best["rollouts"],
                   identical=rows_dask == rows_local)
    if args.json:
        print(json.dumps(out))
        return 0

    def line(label, key, extra=""):
        print(f"{label:<22}: {out[key + '_s']:7.2f} s  ({out[key + '_rtf']:7.0f} x real time, "
              f"median {out[key + '_median_s']:.2f} s){extra}")

    print(f"{n} robots x 2 axes of 20 s ({spec.config.describe()}), {os.cpu_count()} cores, "
          f"best of {args.repeat}")
    line("rollouts alone", "rollouts", "  [anchor]")
    line("metrics alone", "metrics",
         f"  {100 * out['metrics_share_of_local']:.0f} % of in process (goal < 25 %)")
    line("in process", "local", f"  {out['local_vs_rollouts']:.2f} x the anchor")
    if "command_s" in out:
        line("rada sweep (command)", "command",
             f"  {out['command_s'] / best['rollouts']:.2f} x the anchor (goal: 10 000 x real "
             f"time)")
        line("  its sweep", "sweep")
    if "mc_s" in out:
        print(f"{'console Monte Carlo':<22}: {out['mc_s']:7.2f} s  ({out['mc_robots']} robots; "
              f"{out['mc_vs_rollouts']:.2f} x its rollouts alone, {out['mc_rollouts_s']:.2f} s; "
              f"CPU {out['mc_cpu_s']:.2f} s against {out['mc_rollouts_cpu_s']:.2f} s; goal "
              f"< 0.5 s idle)")
    if "dask_s" in out:
        print(f"{'Dask':<22}: {out['dask_s']:7.2f} s  ({out['dask_rtf']:7.0f} x; "
              f"{args.workers} workers on loopback; {out['dask_vs_rollouts']:.2f} x the anchor); "
              f"identical rows: {'yes' if out['identical'] else 'NO'}")
        print(f"{'  its data':<22}: {out['dask_tasks']} tasks of {eng.DASK_CHUNK} robots, "
              f"{out['dask_task_in_bytes'] / 1e3:.1f} kB in each, "
              f"{out['dask_row_bytes']:.0f} B a robot's row out; this process's peak RSS "
              f"{out['client_maxrss_mb']:.0f} MB")
    return 0


if __name__ == "__main__":
    from bench.provenance import announce
    announce()
    sys.exit(main())
