"""Telemetry received and recorded: packets/s decoded AND logged, with nothing lost, on one core.

What the console's receiving side does with each robot packet in hardware mode, in one thread:
``decode`` the datagram, ``LinkMonitor.packet`` (sequencing, link statistics), and
``Recorder.log_sample("real", ...)`` into a hardware-mode ``.rrd`` (with the references and the
robot's clock). The timed run ends when the recorder has closed the file; the file is then read
back with ``rerun.chunk.RrdReader`` and its ``/real`` and ``/ref`` rows counted: they must equal
the packets sent ("nothing lost"), else the benchmark fails (exit 1).

The packets are realistic: the thesis's LQG step test on the simulator (measurements, commands,
motor commands, references), repeated with increasing sequence numbers and robot clock, batteries
draining slowly. The anchor, in the same run on the same bytes, is decode + sequencing alone;
the ratio is how much of that rate is left once every packet is also recorded. Requirement:
>= 1000 packets/s (ten times the robot's 100 Hz).

Then the cost in a session: packets fed at 100 Hz real time for a few seconds through the same
path; the process CPU time (``time.process_time``: every thread, Rerun's writers included) per
second of wall time.

The process is pinned to one CPU (``os.sched_setaffinity``; ``--no-pin`` to skip), so Rerun's
background threads share that core with the receiving thread, as on a loaded console.

Usage: ``python bench/telemetry.py [--n N] [--repeats R] [--seconds S] [--dir DIR] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app import runtime

runtime.setup()  # this benchmark's process set-up, before numpy loads


from app.link.protocol import Flag, Telemetry, decode, encode_telemetry
from app.link.stats import LinkMonitor, Verdict
from app.record.schema import SIM_TIME
from app.record.writer import open_recorder
from rada_model.names import State
from rada_model.parameter_sets import parameter_set

REQUIRED_PER_S = 1000.0
RATE_HZ = 100.0


def make_datagrams(n: int) -> list[bytes]:
    """``n`` valid telemetry datagrams of a robot running the thesis's step test.

    Parameters
    ----------
    n : int
        Packets; the 20 s step test (2000 periods) repeats as needed.

    Returns
    -------
    list of bytes
        Consecutive sequence numbers from 0, the robot clock advancing 10 ms per packet.
    """
    from controllers.steptest import run_step_test
    p = parameter_set()
    r = run_step_test("lqg", "x", p)
    m = r.t.size
    out = []
    for k in range(n):
        j = k % m
        out.append(encode_telemetry(Telemetry(
            y=r.y[j], positions=r.states[j, [State.X, State.Y]], U=r.u[j], motors=r.motors[j],
            refs=r.refs[j], batteries=[p.V_quad - 2e-5 * k, p.V_bat - 1e-5 * k],
            controller="lqg", flags=Flag.ARMED, last_command_seq=k // 5, seq=k,
            timestamp=1000.0 + k / RATE_HZ)))
    return out


def time_decode(datagrams: list[bytes]) -> float:
    """Seconds to decode and sequence every datagram (the anchor)."""
    mon = LinkMonitor()
    clock = time.monotonic
    t0 = time.perf_counter()
    for d in datagrams:
        p = decode(d)
        mon.packet(p.seq, p.timestamp, clock())
    dt = time.perf_counter() - t0
    if mon.sequencer.accepted != len(datagrams):
        raise RuntimeError("benchmark datagrams were not all accepted")
    return dt


def receive_and_log(datagrams: list[bytes], path: str, params, paced_hz: float | None = None
                    ) -> tuple[float, float, dict]:
    """Decode, sequence and record every datagram into ``path``; close the file.

    Parameters
    ----------
    datagrams : list of bytes
    path : str
        The ``.rrd`` to write.
    params : Params
        For the recording's parameter table and geometry.
    paced_hz : float, optional
        Feed one datagram every ``1 / paced_hz`` s of wall time (a session), else flat out.

    Returns
    -------
    wall_s : float
        From the first datagram until the file is closed (flat out), or until the last
        datagram was logged (paced).
    cpu_s : float
        ``time.process_time`` over the same span.
    rows : dict
        ``Recorder.rows_logged``.
    """
    mon = LinkMonitor()
    clock = time.monotonic
    rec = open_recorder(path, "hardware", params)
    t_first = None
    try:
        w0, c0 = time.perf_counter(), time.process_time()
        for i, d in enumerate(datagrams):
            if paced_hz is not None:
                delay = w0 + i / paced_hz - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            p = decode(d)
            if mon.packet(p.seq, p.timestamp, clock()) is not Verdict.ACCEPT:
                continue
            if t_first is None:
                t_first = p.timestamp
            rec.log_sample("real", p.to_sample(), p.timestamp - t_first, refs=p.refs,
                           robot_time=p.timestamp)
        if paced_hz is not None:
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            rec.close()
        else:
            rec.close()
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    finally:
        rec.close()
    if rec.failed:
        raise RuntimeError(f"the recording failed: {rec.status}")
    return wall, cpu, dict(rec.rows_logged)


def rows_in_file(path: str) -> tuple[int, int]:
    """(``/real/xdot`` rows, ``/ref/xdot_ref`` rows) read back from the ``.rrd``."""
    from rerun.chunk import RrdReader
    df = RrdReader(path).stream().collect().reader(
        index=SIM_TIME, contents=["/real/xdot", "/ref/xdot_ref"]).to_pandas()
    return (int(df["/real/xdot:Scalars:scalars"].notna().sum()),
            int(df["/ref/xdot_ref:Scalars:scalars"].notna().sum()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10000, help="packets (default 10000)")
    ap.add_argument("--repeats", type=int, default=3, help="best of R runs (default 3)")
    ap.add_argument("--seconds", type=float, default=5.0,
                    help="length of the 100 Hz paced run (default 5 s)")
    ap.add_argument("--dir", default=None, help="where to write the .rrd files (default: a "
                    "temporary directory, removed)")
    ap.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.n < 1 or args.repeats < 1 or not args.seconds > 0:
        print("telemetry: --n and --repeats must be >= 1, --seconds > 0", file=sys.stderr)
        return 2
    cpu = None
    if not args.no_pin and hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
    params = parameter_set()
    data = make_datagrams(args.n)
    paced = make_datagrams(max(1, round(args.seconds * RATE_HZ)))
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        path = os.path.join(tmp, "telemetry.rrd")
        time_decode(data[: min(len(data), 2000)])  # warm-up
        dec = logged = float("inf")
        rows = (0, 0)
        logged_rows: dict = {}
        for _ in range(args.repeats):  # interleaved, so both see the same machine load
            dec = min(dec, time_decode(data))
            wall, _, logged_rows = receive_and_log(data, path, params)
            logged = min(logged, wall)
            rows = rows_in_file(path)
            if rows != (args.n, args.n) or logged_rows["real"] != args.n:
                break
        size = os.path.getsize(path)
        wall, cpu_s, _ = receive_and_log(paced, os.path.join(tmp, "paced.rrd"), params,
                                         paced_hz=RATE_HZ)
    decode_per_s = args.n / dec
    logged_per_s = args.n / logged
    ratio = logged_per_s / decode_per_s
    cpu_fraction = cpu_s / wall
    lost = args.n - min(rows)
    result = {"decoded_logged_per_s": logged_per_s, "decode_only_per_s": decode_per_s,
              "ratio": ratio, "rows_in_file": rows[0], "packets": args.n,
              "cpu_fraction_at_100hz": cpu_fraction, "ref_rows_in_file": rows[1],
              "file_bytes": size, "paced_seconds": wall, "pinned_cpu": cpu}
    if args.json:
        print(json.dumps(result))
    else:
        ok = "ok" if logged_per_s >= REQUIRED_PER_S else "TOO SLOW"
        pin = f"pinned to CPU {cpu}" if cpu is not None else "not pinned"
        print(f"telemetry decoded + sequenced + recorded: {logged_per_s:,.0f} packets/s "
              f"({1e6 / logged_per_s:.1f} us/packet, {args.n} packets, best of {args.repeats}, "
              f"{pin}; file closed)")
        print(f"rows read back from the .rrd: /real {rows[0]}, /ref {rows[1]} of {args.n} "
              f"({'nothing lost' if lost == 0 else f'{lost} LOST'}); {size / 1e6:.1f} MB")
        print(f"anchor, decode + sequencing only: {decode_per_s:,.0f} packets/s "
              f"({1e6 / decode_per_s:.1f} us/packet)")
        print(f"ratio recorded / decode only: {ratio:.3f}")
        print(f"requirement >= {REQUIRED_PER_S:,.0f} packets/s: {ok}")
        print(f"at 100 Hz real time for {wall:.1f} s: {cpu_fraction:.3f} CPU seconds per second "
              f"({100 * cpu_fraction:.1f} % of one core, all threads)")
    return 0 if lost == 0 else 1


if __name__ == "__main__":
    from bench.provenance import announce
    announce()
    sys.exit(main())
