"""Soak: a recorded, split session run accelerated for hours of simulated time with a browser.

The console is started as ``rada sim`` starts it (``app.console.server.start_console`` with a
``SessionSpec``: the viser server and render loop in this process, the session loop and the
recorder in a process of its own), at ``--rate`` (default 10), recording to a set split every
``--record-split`` (default ``1h`` of recorded time), with one page of Debian's headless Chromium
connected (``tests/browser.py``; the browser is driven from a helper process, so that this
process's memory is the console's alone, and runs at the lowest CPU priority). It runs until
``--hours`` of simulated time (default 8) are recorded, sampling every ``--interval`` seconds:

* the resident memory of the console process (this one), the session process and the browser
  (the sum of the proportional set sizes of its processes), and their least-squares slope after
  the first ``--warmup`` seconds (default 60), in MB per hour of wall time and per simulated
  hour;
* the recording: MB per simulated hour, the files of the set;
* the periods the session ran, those it missed (finished after their deadline), the rate it
  achieved;
* at the end, ``rerun rrd verify --check-footers false`` of every file of the set, and the rows
  of ``/sim/xdot`` in the set against the periods run (a split drops none).

``--mode hardware`` runs ``rada hardware`` against ``rada robot-emulator`` (its own process),
recorded the same way, at the robot's rate 1 (``--hours`` is then wall hours). ``--no-browser``
leaves the browser out. Benchmarks report figures, nothing here is asserted.

Usage::

    python bench/soak.py [--hours 8] [--rate 10] [--record-split 1h] [--mode sim|hardware]
                         [--warmup 60] [--interval 5] [--dir DIR] [--keep] [--json]
    python bench/soak.py --hours 0.5 --record-split 10min     # a short run
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app import runtime

runtime.setup()  # this benchmark's process set-up, before numpy loads

from bench.leak_probe import (
    free_udp_port,
    recorded_rows,
    rss_mb,
    set_bytes,
    set_files,
    slope,
)


# ---------------------------------------------------------------------------- the browser
def browser_client(url: str) -> int:
    """The helper process: one page of the console, open until stdin closes."""
    from playwright.sync_api import sync_playwright

    from bench import browser as br
    with sync_playwright() as pw:
        browser = br.launch(pw)
        br.open_console(browser, url, 1000, 700, timeout_s=180)
        br.renice_browsers()
        print("ready", flush=True)
        sys.stdin.read()  # until the soak closes our stdin
        browser.close()
    return 0


def descendants(pid: int) -> list[int]:
    """``pid``'s children, grandchildren, ... (Linux ``/proc``)."""
    parent: dict[int, int] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as f:
                    parent[int(name)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        todo += kids
    return out


def pss_mb(pid: int) -> float:
    """Proportional set size of ``pid`` [MB] (0 once it has ended)."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def browser_mb(helper_pid: int) -> float:
    """The browser's memory: the summed PSS of the Chromium processes under the helper."""
    total = 0.0
    for pid in descendants(helper_pid):
        try:
            with open(f"/proc/{pid}/comm") as f:
                if "chrom" not in f.read():
                    continue
        except OSError:
            continue
        total += pss_mb(pid)
    return total


# ---------------------------------------------------------------------------- the soak
def verify_files(files: list[str]) -> list[tuple[str, int, str]]:
    """``rerun rrd verify --check-footers false`` of each file: (name, exit code, last line)."""
    from app.review.viewer import rerun_executable
    out = []
    for f in files:
        r = subprocess.run([rerun_executable(), "rrd", "verify", "--check-footers", "false", f],
                           capture_output=True, text=True, timeout=3600)
        last = (r.stderr.strip() or r.stdout.strip()).splitlines()
        out.append((os.path.basename(f), r.returncode, last[-1] if last else ""))
    return out


def soak(mode: str, hours: float, rate: float, split: str, warmup: float, interval: float,
         folder: str, browser: bool, log=print) -> dict:
    from app.console.process import SessionSpec
    from app.console.server import start_console
    from app.console.simcore import SessionConfig
    from app.record.sets import parse_split
    from rada_model.parameter_sets import parameter_set

    params = parameter_set()
    record = os.path.join(folder, "soak.rrd")
    emulator = None
    if mode == "hardware":
        rate = 1.0
        tport, cport = free_udp_port(), free_udp_port()
        emulator = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "robot-emulator", "--telemetry-to",
             f"127.0.0.1:{tport}", "--listen", str(cport), "--duration",
             str(hours * 3600.0 + 600.0)], cwd=ROOT, stdout=subprocess.DEVNULL,
            stdin=subprocess.DEVNULL, start_new_session=True,
            env={**os.environ, "PYTHONPATH": str(ROOT)})
        spec = SessionSpec("hardware", params, record=record, record_split=parse_split(split),
                           telemetry_port=tport, robot=("127.0.0.1", cport))
    else:
        spec = SessionSpec("sim", params, config=SessionConfig(rate=rate), record=record,
                           record_split=parse_split(split))
    target_s = hours * 3600.0
    with contextlib.redirect_stdout(sys.stderr):  # viser's banner: not in the JSON output
        console = start_console(spec, port=0, light=True)
    session = console.session
    helper = None
    samples: list[tuple] = []  # (wall s, sim s, console MB, session MB, browser MB, bytes)
    try:
        if browser:
            helper = subprocess.Popen([sys.executable, __file__, "--browser-client",
                                       console.url], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, text=True, cwd=ROOT)
            line = helper.stdout.readline()
            if "ready" not in line:
                raise RuntimeError(f"the browser did not open the console: {line!r}")
        log(f"soak: {mode}, rate {rate:g}, {hours:g} h recorded, split {split}, "
            f"browser {'on' if browser else 'off'}: {console.url}, files in {folder}")
        t0 = time.monotonic()
        sim0 = session.latest.t
        next_report = t0 + 300.0
        while True:
            now = time.monotonic()
            snap = session.latest
            recorded = snap.t - sim0 if mode == "sim" else now - t0
            samples.append((now - t0, recorded, rss_mb(os.getpid()), rss_mb(session.pid),
                            browser_mb(helper.pid) if helper is not None else 0.0,
                            set_bytes(record)))
            if recorded >= target_s or not session.alive:
                break
            if emulator is not None and emulator.poll() is not None:
                break
            if now >= next_report:
                next_report += 300.0
                s = samples[-1]
                log(f"  {s[0] / 60:6.1f} min wall, {s[1] / 3600:5.2f} h recorded: console "
                    f"{s[2]:.0f} MB, session {s[3]:.0f} MB, browser {s[4]:.0f} MB, "
                    f"{s[5] / 1e9:.2f} GB in {len(set_files(record))} files, missed "
                    f"{session.missed}")
            time.sleep(interval)
    finally:
        if helper is not None:
            with contextlib.suppress(OSError):
                helper.stdin.close()
            try:
                helper.wait(timeout=60)
            except subprocess.TimeoutExpired:
                helper.kill()
        console.close()
        if emulator is not None and emulator.poll() is None:
            emulator.terminate()
            emulator.wait(timeout=30)
    final = dict(session.final)
    wall = samples[-1][0]
    late = [s for s in samples if s[0] >= warmup]
    files = set_files(record)
    recorded_s = samples[-1][1]
    achieved = recorded_s / wall if wall > 0 else float("nan")
    res: dict = {"mode": mode, "rate": rate, "achieved_rate": achieved, "split": split,
                 "browser": browser, "wall_s": wall, "recorded_h": recorded_s / 3600.0,
                 "samples": len(samples), "warmup_s": warmup,
                 "periods": final.get("k_total", session.k_total),
                 "missed": final.get("missed", session.missed)}
    for j, who in ((2, "console"), (3, "session"), (4, "browser")):
        if who == "browser" and not browser:
            continue
        per_s = slope([s[0] for s in late], [s[j] for s in late])
        res[who] = {"start_mb": samples[0][j], "at_warmup_mb": late[0][j] if late else None,
                    "end_mb": samples[-1][j], "slope_mb_per_wall_h": per_s * 3600.0,
                    "slope_mb_per_sim_h": per_s * 3600.0 / achieved}
    total = set_bytes(record)
    entity = "/real/xdot" if mode == "hardware" else "/sim/xdot"
    rows = recorded_rows(files, entity)
    res.update(files=[os.path.basename(f) for f in files], file_gb=total / 1e9,
               mb_per_recorded_h=total / 1e6 / max(recorded_s / 3600.0, 1e-9),
               rows=rows, verify=verify_files(files))
    if mode == "hardware":
        res["packets_logged"] = final.get("packets_logged")
    return res


def report(res: dict) -> str:
    lines = [f"soak ({res['mode']}): {res['recorded_h']:.2f} h recorded in "
             f"{res['wall_s'] / 3600:.2f} h of wall time (rate {res['rate']:g}, achieved "
             f"{res['achieved_rate']:.2f}), split {res['split']}, browser "
             f"{'connected' if res['browser'] else 'none'}",
             f"  memory, least-squares slope after the first {res['warmup_s']:g} s:"]
    for who in ("console", "session", "browser"):
        if who in res:
            r = res[who]
            lines.append(f"    {who:8s} {r['start_mb']:7.1f} MB at start, {r['at_warmup_mb']:7.1f} "
                         f"after warm-up, {r['end_mb']:7.1f} at the end: "
                         f"{r['slope_mb_per_wall_h']:+7.2f} MB/h of wall time "
                         f"({r['slope_mb_per_sim_h']:+.2f} per simulated hour)")
    expected = res["packets_logged"] if res["mode"] == "hardware" else res["periods"]
    what = "packets logged" if res["mode"] == "hardware" else "periods run"
    lines += [f"  recording: {len(res['files'])} files, {res['file_gb']:.2f} GB, "
              f"{res['mb_per_recorded_h']:.0f} MB per recorded hour",
              f"  periods: {res['periods']} run, {res['missed']} missed "
              f"({100.0 * res['missed'] / max(res['periods'], 1):.3f} %); rows of the set "
              f"{res['rows']} against {expected} {what}"]
    ok = sum(1 for _, rc, _ in res["verify"] if rc == 0)
    lines.append(f"  rerun rrd verify --check-footers false: {ok} of {len(res['verify'])} files "
                 f"pass")
    for name, rc, last in res["verify"]:
        if rc != 0:
            lines.append(f"    {name}: exit {rc}: {last}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--browser-client", metavar="URL", help=argparse.SUPPRESS)
    ap.add_argument("--mode", choices=("sim", "hardware"), default="sim")
    ap.add_argument("--hours", type=float, default=8.0,
                    help="hours to record (simulated; wall hours in hardware mode)")
    ap.add_argument("--rate", type=float, default=10.0, help="real-time factor (sim)")
    ap.add_argument("--record-split", default="1h", help="as rada sim --record-split (default 1h)")
    ap.add_argument("--warmup", type=float, default=60.0,
                    help="wall seconds left out of the memory slopes")
    ap.add_argument("--interval", type=float, default=5.0, help="sampling period [s]")
    ap.add_argument("--no-browser", action="store_true", help="no browser connected")
    ap.add_argument("--dir", default=None, help="where the set goes (default: a temporary one)")
    ap.add_argument("--keep", action="store_true", help="keep the recording")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.browser_client:
        return browser_client(args.browser_client)
    folder = tempfile.mkdtemp(prefix="soak_", dir=args.dir)
    try:
        res = soak(args.mode, args.hours, args.rate, args.record_split, args.warmup, args.interval,
                   folder, not args.no_browser,
                   log=(lambda *a: print(*a, file=sys.stderr, flush=True)) if args.json
                   else (lambda *a: print(*a, flush=True)))
    finally:
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)
    print(json.dumps(res) if args.json else report(res))
    return 0


if __name__ == "__main__":
    from bench.provenance import announce
    announce()
    sys.exit(main())
