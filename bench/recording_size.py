"""How large an hour of recording is: MB per simulated hour, and which signals take the bytes.

Runs a simulator session (``SimCore`` in a ``Session``, ticked with a made-up clock, so as fast
as the machine goes and the same on every run) for ``--seconds`` of simulated time through the
recorder as ``rada sim --record`` does, with a lab's activity: a thesis step test on x, then a
drive on y, then rest, repeated every 60 s (the references change, most of the time they
hold). The recorder is flushed every ``flush_period`` of data, so that its batches are as long
as in a session at rate 1 (here the ticks come faster than a session's). ``--mode hardware``
records hardware-mode snapshots instead: a second, noisy simulation stands in for the robot
(``/real``, its state not logged, ``robot_time`` set) beside the shadow.

Prints the file's MB per simulated hour, chunks per simulated second, and the bytes of the rows
per group of entities (``/sim/state/**``, ``/ref/**``, transforms, ...: the arrow data of the
chunks' rows, 36 bytes per scalar row; the rest of the file is each chunk's schema and metadata,
about 0.9 kB per chunk, which longer batches spread over more rows). ``--flush-period``
overrides the recorder's batch length.

Usage::

    python bench/recording_size.py [--seconds 300] [--mode sim|hardware] [--flush-period S]
                                   [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections import defaultdict

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from app import runtime

runtime.setup()  # this benchmark's process set-up, before numpy loads



def group_of(path: str) -> str:
    """The group an entity's bytes are reported under."""
    parts = path.strip("/").split("/")
    if parts[0] in ("sim", "real"):
        src = parts[0]
        if len(parts) > 1 and parts[1] in ("state", "motors"):
            return f"/{src}/{parts[1]}/**"
        if len(parts) > 1 and parts[1] == "robot":
            return f"/{src}/robot/** (transforms, scene)"
        if len(parts) > 1 and parts[1] in ("V_quad", "V_bat"):
            return f"/{src}/V_quad, V_bat"
        if len(parts) > 1 and parts[1] in ("x", "y"):
            return f"/{src}/x, y"
        if len(parts) > 1 and parts[1].startswith("u_"):
            return f"/{src}/u_* (U)"
        return f"/{src}/phi..ydot (y)"
    return "/" + parts[0] + ("/**" if len(parts) > 1 else "")


def activity(session, t: float, cm) -> None:
    """The lab's minute: a thesis step on x at 0 s, a drive on y at 30-40 s, rest after."""
    phase = t % 60.0
    if abs(phase - 0.0) < 1e-6:
        session.submit(cm.ThesisStep(None, "x"))
    elif abs(phase - 30.0) < 1e-6:
        session.submit(cm.SetReference(None, "y", 0.2))
    elif abs(phase - 40.0) < 1e-6:
        session.submit(cm.SetReference(None, "y", 0.0))


def run(seconds: float, mode: str, path: str, flush_period: float | None) -> dict:
    import numpy as np

    from app.console import commands as cm
    from app.console.loop import Session
    from app.console.simcore import SessionConfig, SimCore
    from app.record.writer import open_recorder
    from app.snapshot import Snapshot
    from rada_model.parameter_sets import parameter_set

    params = parameter_set()
    kw = {} if flush_period is None else {"flush_period": flush_period}
    rec = open_recorder(path, "hardware" if mode == "hardware" else "sim", params,
                        footer=False, **kw)
    core = SimCore(params, SessionConfig(controller="lqg"))
    session = Session(core, clock=lambda: 0.0)
    robot = None
    if mode == "hardware":
        robot = Session(SimCore(params, SessionConfig(controller="lqg", noise=True, seed=3)),
                        clock=lambda: 0.0)
    else:
        session.add_sink(rec.log_snapshot)
    dt = core.dt
    n = int(round(seconds / dt))
    per_batch = max(1, int(round(rec.flush_period / dt)))
    w0 = time.perf_counter()
    for k in range(n):
        now = k * dt
        activity(session, now, cm)
        snap = session.tick(now)
        if robot is not None:
            activity(robot, now, cm)
            real = robot.tick(now).main
            real = type(real)(t=real.t, y=real.y, positions=real.positions, U=real.U,
                              motors=real.motors, state=None, batteries=real.batteries)
            rec.log_snapshot(Snapshot(k=k, t=snap.t, mode="hardware", controller="lqg",
                                      refs=snap.refs, main=real, shadow=snap.main,
                                      robot_time=1000.0 + snap.t, message=snap.message))
        if (k + 1) % per_batch == 0:
            # Batches of flush_period, as in a session at rate 1 (here the ticks come faster
            # than the batches are confirmed, which would make them larger).
            rec.flush()
    rec.close()
    wall = time.perf_counter() - w0
    core.close()
    if robot is not None:
        robot.core.close()
    size = os.path.getsize(path)
    from rerun.chunk import RrdReader
    groups: dict[str, int] = defaultdict(int)
    chunks = 0
    for c in RrdReader(path).stream().to_chunks():
        if c.is_static:
            continue
        chunks += 1
        b = c.to_record_batch()
        groups[group_of(c.entity_path)] += b.nbytes
    total = sum(groups.values()) or 1
    sim_h = n * dt / 3600.0
    return {"mode": mode, "sim_s": n * dt, "wall_s": wall, "file_mb": size / 1e6,
            "mb_per_sim_h": size / 1e6 / sim_h, "chunks_per_sim_s": chunks / (n * dt),
            "rows_sim": rec.rows_logged["sim"], "rows_ref": rec.rows_logged["ref"],
            "groups": {g: {"share": v / total, "mb_per_sim_h": v / 1e6 / sim_h}
                       for g, v in sorted(groups.items(), key=lambda kv: -kv[1])},
            "flush_period_s": rec.flush_period, "numpy": np.__version__}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=300.0, help="simulated seconds")
    ap.add_argument("--mode", choices=("sim", "hardware"), default="sim")
    ap.add_argument("--flush-period", type=float, default=None,
                    help="the recorder's batch length [s of data]")
    ap.add_argument("--dir", default=None, help="where to write the file (default: temp)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(dir=args.dir, prefix="recording_size_") as d:
        res = run(args.seconds, args.mode, os.path.join(d, "size.rrd"), args.flush_period)
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"{args.mode}: {res['sim_s']:.0f} s simulated in {res['wall_s']:.0f} s, "
          f"batches of {res['flush_period_s']:g} s: {res['file_mb']:.1f} MB = "
          f"{res['mb_per_sim_h']:.0f} MB per simulated hour, "
          f"{res['chunks_per_sim_s']:.0f} chunks per simulated second")
    for g, v in res["groups"].items():
        print(f"  {g:36s} {100 * v['share']:5.1f} %  {v['mb_per_sim_h']:7.1f} MB/h")
    return 0


if __name__ == "__main__":
    from bench.provenance import announce
    announce()
    sys.exit(main())
