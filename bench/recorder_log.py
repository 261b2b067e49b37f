"""Benchmark the recorder: batched ``send_columns`` against one ``rr.log`` per signal per tick.

Logs N hardware-mode snapshots (real robot + shadow simulation + references, default 10 s at
100 Hz) through :class:`app.record.writer.Recorder` as fast as it goes (snapshots/s), then, as the
anchor in the same run, the same data (every scalar signal and the three robot transforms of each
source) with one ``rec.log(path, ...)`` per signal per tick into another file; the ratio is the
recorder's speed over the anchor's. Then the recorder again, paced at 100 Hz real time as in a
session (batches of 25 ticks): the process CPU seconds (all threads, Rerun's included) per second
of data, the wall time of each ``log_snapshot`` call, and the file size. ``--no-paced`` skips the
paced run (then the CPU figure comes from the unpaced run, whose batches are larger).

Usage::

    python bench/recorder_log.py [--seconds 10] [--dir /tmp] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from app import runtime

runtime.setup()  # this benchmark's process set-up, before numpy loads

import numpy as np
import rerun as rr

from app.record.schema import GROUPS, ROBOT_TIME, SIM_TIME, entity, poses
from app.record.writer import open_recorder
from app.snapshot import Snapshot
from controllers.closed_loop import Sample, frozen
from rada_model.names import N_STATE, REF_NAMES, State
from rada_model.parameter_sets import parameter_set

DT = 0.01


def make_snapshots(n: int, seed: int = 0) -> list[Snapshot]:
    """``n`` hardware snapshots of random-walk data (real + shadow + refs)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        t = k * DT

        def sample(with_state: bool, t=t) -> Sample:
            return Sample(t=t, y=frozen(rng.normal(0, 0.05, 5)),
                          positions=frozen(rng.normal(0, 1, 2)),
                          U=frozen(rng.normal(0, 1000, 5)),
                          motors=frozen(rng.normal(15000, 500, 8)),
                          state=frozen(rng.normal(0, 0.1, N_STATE)) if with_state else None,
                          batteries=frozen([14.8, 7.4]))
        out.append(Snapshot(k=k, t=t, mode="hardware", controller="lqg",
                            refs=frozen([0, 0, 0, 0.35 if t >= 1 else 0.0, 0]),
                            main=sample(False), shadow=sample(True), robot_time=1000.0 + t))
    return out


def run_recorder(path: str, snaps: list[Snapshot], params, paced: bool = False
                 ) -> tuple[float, float, np.ndarray]:
    """(wall, cpu) seconds to log ``snaps`` with the recorder, including open and close, and
    the wall time of each ``log_snapshot`` call [s] (the session loop's cost). ``paced`` logs
    one snapshot every 10 ms of wall time."""
    calls = np.empty(len(snaps))
    w0, c0 = time.perf_counter(), time.process_time()
    with open_recorder(path, "hardware", params) as rec:
        start = time.perf_counter()
        for i, s in enumerate(snaps):
            if paced:
                delay = start + i * DT - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            t = time.perf_counter()
            rec.log_snapshot(s)
            calls[i] = time.perf_counter() - t
    return time.perf_counter() - w0, time.process_time() - c0, calls


def _signals(sample: Sample):
    fields = {"y": sample.y, "positions": sample.positions, "U": sample.U,
              "motors": sample.motors, "batteries": sample.batteries, "state": sample.state}
    for group, names, _units in GROUPS:
        vals = fields.get(group)  # (the link counts are not part of a sample)
        if vals is None:
            continue
        yield from zip(names, vals, strict=False)


def run_anchor(path: str, snaps: list[Snapshot]) -> tuple[float, float]:
    """(wall, cpu) seconds to log the same data with one ``rec.log`` per signal per tick."""
    w0, c0 = time.perf_counter(), time.process_time()
    rec = rr.RecordingStream("rada_bench_anchor")
    rec.save(path)
    for s in snaps:
        rec.set_time(SIM_TIME, duration=s.t)
        for source, sample in (("real", s.main), ("sim", s.shadow)):
            if source == "real":
                rec.set_time(ROBOT_TIME, duration=s.robot_time)
            else:
                rec.disable_timeline(ROBOT_TIME)
            for name, v in _signals(sample):
                rec.log(entity(source, name), rr.Scalars(float(v)))
            if sample.state is not None:
                ang = sample.state[[State.PHI, State.THETA, State.PSI]]
                xy = sample.state[[State.X, State.Y]]
            else:
                ang, xy = sample.y[:3], sample.positions
            tr, cq, mq = poses(ang[None, :], xy[None, :])
            rec.log(entity(source, "robot"), rr.Transform3D(translation=tr[0]))
            rec.log(entity(source, "robot/cart"), rr.Transform3D(quaternion=cq[0]))
            rec.log(entity(source, "robot/mast"), rr.Transform3D(quaternion=mq[0]))
        rec.disable_timeline(ROBOT_TIME)
        for name, v in zip(REF_NAMES, s.refs, strict=False):
            rec.log(entity("ref", name), rr.Scalars(float(v)))
    rec.flush()
    rec.disconnect()
    return time.perf_counter() - w0, time.process_time() - c0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="seconds of 100 Hz data")
    ap.add_argument("--dir", default=None,
                    help="where to write the two files (default: a temp dir)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--no-paced", action="store_true", help="skip the real-time run")
    args = ap.parse_args(argv)
    n = int(round(args.seconds / DT))
    snaps = make_snapshots(n)
    with tempfile.TemporaryDirectory(dir=args.dir) as d:
        params = parameter_set()  # derived once (about 1.5 s), outside the timing
        wall, cpu, calls = run_recorder(os.path.join(d, "recorder.rrd"), snaps, params)
        size = os.path.getsize(os.path.join(d, "recorder.rrd"))
        a_wall, a_cpu = run_anchor(os.path.join(d, "anchor.rrd"), snaps)
        a_size = os.path.getsize(os.path.join(d, "anchor.rrd"))
        if not args.no_paced:
            _, cpu, calls = run_recorder(os.path.join(d, "paced.rrd"), snaps, params, paced=True)
            size = os.path.getsize(os.path.join(d, "paced.rrd"))
    data_s = n * DT
    res = {"snapshots_per_s": n / wall, "anchor_per_s": n / a_wall, "ratio": a_wall / wall,
           "cpu_fraction_at_100hz": cpu / data_s,
           "call_ms_median": 1e3 * float(np.median(calls)),
           "call_ms_p99": 1e3 * float(np.percentile(calls, 99)),
           "call_ms_max": 1e3 * float(calls.max()),
           "mb_per_10s": size / 1e6 * 10.0 / data_s}
    if args.json:
        print(json.dumps(res))
        return 0
    n_scalars = (sum(1 for _ in _signals(snaps[0].main)) + sum(1 for _ in _signals(snaps[0].shadow))
                 + len(REF_NAMES))
    print(f"{n} hardware snapshots ({data_s:.1f} s at 100 Hz; real + shadow + refs, "
          f"{n_scalars} scalars + 6 transforms per tick)")
    print(f"  recorder (send_columns): {res['snapshots_per_s']:8.0f} snapshots/s")
    print(f"  anchor (rr.log/signal):  {res['anchor_per_s']:8.0f} snapshots/s "
          f"({a_cpu:.2f} CPU s, {a_size / 1e6:.2f} MB)")
    print(f"  ratio: {res['ratio']:.1f}x faster")
    how = "paced at 100 Hz" if not args.no_paced else "unpaced"
    print(f"  recorder, {how}: {cpu:.3f} CPU s = {100 * res['cpu_fraction_at_100hz']:.2f} % of a "
          f"core per second of data, {size / 1e6:.2f} MB "
          f"({res['mb_per_10s'] * 360 / 1e3:.2f} GB/h)")
    print(f"  log_snapshot call: median {res['call_ms_median']:.3f} ms, "
          f"p99 {res['call_ms_p99']:.2f} ms, max {res['call_ms_max']:.2f} ms")
    return 0


if __name__ == "__main__":
    from bench.provenance import announce
    announce()
    sys.exit(main())
