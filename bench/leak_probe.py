"""Memory probe of a recorded session: the RSS slope of the console and the session process.

Starts ``rada sim --light --port 0 --record FILE --rate R --duration D`` (no browser), or with
``--mode hardware`` ``rada robot-emulator`` as its own process and ``rada hardware --record FILE``
against it (rate 1: the robot's clock). Finds the session's own process (``python -m
app.console.process``, a child of the console), samples the ``VmRSS`` of both processes and the
size of the recording (every file of the set with ``--record-split``) every ``--interval``
seconds, and prints the least-squares slope of each RSS after the first ``--warmup`` seconds, in
MB per hour of wall time and per hour of simulated time, with the recording's growth. After the
run it counts the rows of ``/sim/xdot`` (``/real/xdot`` in hardware mode; one row per period or
packet) in the files (``rerun rrd print``) to get the time actually recorded, so a session that
could not keep up with ``--rate`` is not misreported. ``--no-record`` runs the same session
without a recording (the reference: flat).

Windows of a few minutes measure slopes to a few MB/h (the allocator's steps); ``bench/soak.py``
runs for hours.

Usage::

    python bench/leak_probe.py [--mode sim|hardware] [--rate 4] [--duration 240] [--warmup 60]
                               [--record-split 100MB] [--no-record] [--json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from app import runtime

runtime.setup()  # this benchmark's process set-up, before numpy loads


def children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (Linux ``/proc``)."""
    out = []
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid:
            out.append(int(name))
    return out


def session_pid(console_pid: int) -> int | None:
    """The session process (``python -m app.console.process``) started by ``console_pid``."""
    for pid in children(console_pid):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if b"app.console.process" in f.read():
                    return pid
        except OSError:
            continue
    return None


def rss_mb(pid: int | None) -> float | None:
    """``VmRSS`` of ``pid`` [MB], None once it has ended."""
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def slope(ts: list[float], ys: list[float]) -> float:
    """Least-squares slope dy/dt."""
    n = len(ts)
    if n < 2:
        return float("nan")
    mt, my = sum(ts) / n, sum(ys) / n
    den = sum((t - mt) ** 2 for t in ts)
    if den <= 0:
        return float("nan")
    return sum((t - mt) * (y - my) for t, y in zip(ts, ys, strict=False)) / den


def set_files(record: str) -> list[str]:
    """The files a recording to ``record`` has written so far (one, or the split set)."""
    from app.record.sets import recording_files
    try:
        return recording_files(record)
    except ValueError:
        return []


def set_bytes(record: str | None) -> int:
    if not record:
        return 0
    total = 0
    for f in set_files(record):
        with contextlib.suppress(OSError):
            total += os.path.getsize(f)
    return total


def recorded_rows(paths: list[str], entity: str) -> int:
    """Rows of the scalars of ``entity`` in ``paths`` (``rerun rrd print``: one line per chunk;
    the static styling chunk does not count)."""
    from app.review.viewer import rerun_executable
    rows = 0
    pat = re.compile(r"with (\d+) rows .* - " + re.escape(entity) + r" - data columns: "
                     r"\[Scalars:scalars\]")
    for p in paths:
        try:
            out = subprocess.run([rerun_executable(), "rrd", "print", p], capture_output=True,
                                 text=True, timeout=1200).stdout
        except (OSError, subprocess.TimeoutExpired):
            continue
        rows += sum(int(m.group(1)) for m in pat.finditer(out))
    return rows


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict:
    return dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=os.pathsep.join(
        [ROOT] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))


def probe(mode: str, rate: float, duration: float, warmup: float, interval: float,
          record: str | None, split: str | None = None) -> dict:
    cmd = [sys.executable, "-m", "app.cli"]
    emulator = None
    if mode == "hardware":
        tport, cport = free_udp_port(), free_udp_port()
        emulator = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "robot-emulator", "--telemetry-to",
             f"127.0.0.1:{tport}", "--listen", str(cport), "--duration", str(duration + 180)],
            cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
            start_new_session=True)
        cmd += ["hardware", "--telemetry-port", str(tport), "--robot", f"127.0.0.1:{cport}"]
        rate = 1.0
    else:
        cmd += ["sim", "--rate", str(rate)]
    cmd += ["--light", "--port", "0", "--duration", str(duration)]
    if record:
        cmd += ["--record", record]
        if split:
            cmd += ["--record-split", split]
    console = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL,
                               stdin=subprocess.DEVNULL, start_new_session=True)
    # (s since the session process appeared, console RSS, session RSS, recording bytes)
    samples: list[tuple[float, float, float, int]] = []
    try:
        child, t0 = None, None
        while console.poll() is None:
            if child is None:
                child = session_pid(console.pid)
                if child is None:
                    time.sleep(0.2)
                    continue
            s_rss, c_rss = rss_mb(child), rss_mb(console.pid)
            if s_rss is None or c_rss is None:
                break  # the session has ended
            now = time.monotonic()
            if t0 is None:
                t0 = now
            samples.append((now - t0, c_rss, s_rss, set_bytes(record)))
            time.sleep(interval)
        console.wait(timeout=duration + 120)
    finally:
        for p in (console, emulator):
            if p is not None and p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
                p.wait(timeout=30)
    late = [s for s in samples if s[0] >= warmup]
    if len(late) < 2:
        raise RuntimeError(f"only {len(late)} samples after the warm-up ({len(samples)} in all)")
    ts = [s[0] for s in late]
    wall = samples[-1][0]
    res: dict = {"mode": mode, "rate": rate, "duration_s": duration, "warmup_s": warmup,
                 "record": bool(record), "split": split, "samples": len(samples)}
    for j, who in ((1, "console"), (2, "session")):
        per_s = slope(ts, [s[j] for s in late])
        res[who] = {"rss_start_mb": samples[0][j], "rss_at_warmup_mb": late[0][j],
                    "rss_end_mb": samples[-1][j], "slope_mb_per_wall_h": per_s * 3600.0}
    res["file_mb_per_wall_s"] = slope(ts, [s[3] / 1e6 for s in late])
    achieved = rate
    if record:
        from rada_model.simulator import SimConfig
        files = set_files(record)
        res["files"] = len(files)
        res["file_mb"] = set_bytes(record) / 1e6
        rows = recorded_rows(files, "/real/xdot" if mode == "hardware" else "/sim/xdot")
        sim_s = rows * SimConfig().dt
        res["recorded_s"] = sim_s
        if sim_s and wall > 0:
            res["file_mb_per_sim_h"] = res["file_mb"] / sim_s * 3600.0
            achieved = sim_s / wall
    res["achieved_rate"] = achieved
    for who in ("console", "session"):
        res[who]["slope_mb_per_sim_h"] = res[who]["slope_mb_per_wall_h"] / achieved
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=("sim", "hardware"), default="sim",
                    help="hardware: rada hardware against rada robot-emulator (rate 1)")
    ap.add_argument("--rate", type=float, default=4.0, help="real-time factor (default 4)")
    ap.add_argument("--duration", type=float, default=240.0, help="wall seconds (default 240)")
    ap.add_argument("--warmup", type=float, default=60.0,
                    help="wall seconds left out of the slope (default 60)")
    ap.add_argument("--interval", type=float, default=1.0, help="sampling period [s]")
    ap.add_argument("--record", default=None, help="the .rrd file (default: a temporary one)")
    ap.add_argument("--record-split", default=None, help="passed to rada (e.g. 100MB, 10min)")
    ap.add_argument("--no-record", action="store_true", help="the same session, not recorded")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="leak_probe_") as d:
        record = None if args.no_record else (args.record or os.path.join(d, "probe.rrd"))
        res = probe(args.mode, args.rate, args.duration, args.warmup, args.interval, record,
                    args.record_split)
    if args.json:
        print(json.dumps(res))
        return 0
    what = "recorded" if record else "not recorded"
    if args.record_split and record:
        what += f", split every {args.record_split}"
    print(f"rada {args.mode} --rate {res['rate']:g} (achieved {res['achieved_rate']:.2f}), "
          f"{what}, {args.duration:g} s; RSS slope after {args.warmup:g} s:")
    for who in ("console", "session"):
        r = res[who]
        print(f"  {who:8s} {r['rss_start_mb']:7.1f} MB at start, {r['rss_at_warmup_mb']:7.1f} at "
              f"{args.warmup:g} s, {r['rss_end_mb']:7.1f} at the end: "
              f"{r['slope_mb_per_wall_h']:8.1f} MB/h of wall time "
              f"({r['slope_mb_per_sim_h']:.1f} MB per simulated hour)")
    if record:
        print(f"  recording: {res['files']} file(s), {res['file_mb']:.1f} MB, "
              f"{res['file_mb_per_wall_s']:.3f} MB/s of wall time", end="")
        if res.get("recorded_s"):
            print(f"; {res['recorded_s']:.0f} s recorded, "
                  f"{res['file_mb_per_sim_h']:.0f} MB per simulated hour")
        else:
            print()
    return 0


if __name__ == "__main__":
    from bench.provenance import announce
    announce()
    sys.exit(main())
