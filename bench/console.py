"""Console load: the simulator at real time with 1, 5 and 10 browser clients.

The console is started as ``rada sim`` starts it: the viser server and render loop in this
process, the session loop (simulator, controller, designer) in a process of its own; the clients
are pages of Debian's headless Chromium (separate processes, small viewports, light rendering).
For each client count, over a window of ``--seconds``:

* ``rtf``: simulated seconds per wall second (goal 1.0);
* ``missed_pct``: controller periods finished after their deadline (goal < 0.1 %), and
  ``missed``, their number;
* ``server_cpu``: CPU seconds per wall second of the console: this process (viser server, render
  loop) and the session process (loop, designer), also given apart as ``viser_cpu`` and
  ``session_cpu``;
* ``scene_hz``: 3D scene updates sent per second (goal >= 30);
* ``swap_ms_median`` / ``swap_ms_p95``: from a weight change (a design request, as a slider
  makes) to the redesigned controller running in the loop (goal < 10 ms median).

Anchor, measured in the same run: the same window with no client connected. The browsers run
at the lowest CPU priority (``nice 19``, their threads and their scheduling group): on this
2-core machine ten software-rendering WebGL clients would otherwise take the server's cores,
which in use they would not share. ``machine``: the browsers on another console process, so
that row shows what their load on the machine alone does to this console.

    python bench/console.py [--json] [--seconds 20] [--clients 1,5,10]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402


def measure(console, seconds: float, design_every: float = 0.25) -> dict:
    from controllers.weights import preset_data
    s = console.session
    base = {k: v for k, v in preset_data("lqg").items() if k != "controller"}
    s.swap_latencies_ms.clear()
    k0, m0, f0 = s.k_total, s.missed, console.dashboard.frames
    t0, c0, sim0 = time.perf_counter(), time.process_time(), s.latest.t
    cs0 = s.cpu_seconds()
    next_design = t0
    i = 0
    while time.perf_counter() - t0 < seconds:
        if time.perf_counter() >= next_design:
            w = dict(base)
            w["Q_x"] = [120.0 * (1.0 + 0.01 * (i % 7))] + base["Q_x"][1:]
            s.request_design("lqg", w)
            i += 1
            next_design += design_every
        time.sleep(0.01)
    wall = time.perf_counter() - t0
    lat = np.array(s.swap_latencies_ms) if s.swap_latencies_ms else np.array([np.nan])
    ticks = max(1, s.k_total - k0)
    viser_cpu = (time.process_time() - c0) / wall
    session_cpu = (s.cpu_seconds() - cs0) / wall
    return {"rtf": (s.latest.t - sim0) / wall, "missed_pct": 100.0 * (s.missed - m0) / ticks,
            "missed": s.missed - m0, "periods": ticks,
            "server_cpu": viser_cpu + session_cpu, "viser_cpu": viser_cpu,
            "session_cpu": session_cpu,
            "scene_hz": (console.dashboard.frames - f0) / wall,
            "swap_ms_median": float(np.median(lat)), "swap_ms_p95": float(np.percentile(lat, 95)),
            "swaps": int(np.isfinite(lat).sum())}


def renice_browsers() -> None:
    """Lowest CPU priority for every chromium process: on this 2-core machine the clients'
    software WebGL would otherwise starve the server, which in use runs on its own machine.

    Two settings, because Playwright starts Chromium in a session of its own: with the
    kernel's autogroup scheduling (``/proc/sys/kernel/sched_autogroup_enabled``) a thread's
    nice only ranks it within its session's group, and the groups share the CPU as equals. So
    the browsers' group gets nice 19 too (``/proc/<pid>/autogroup``), not only their threads."""
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/comm") as f:
                if "chrom" not in f.read():
                    continue
            for tid in os.listdir(f"/proc/{pid}/task"):  # nice is per thread on Linux
                os.setpriority(os.PRIO_PROCESS, int(tid), 19)
            with open(f"/proc/{pid}/autogroup", "w") as f:
                f.write("19")
        except OSError:
            pass


def control_experiment(console, n: int, seconds: float) -> dict:
    """The same window with ``n`` browsers connected to *another* console process: what the
    co-located browsers alone do to this server's deadlines."""
    import socket
    import subprocess

    from playwright.sync_api import sync_playwright

    from tests import browser as br
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    root = Path(__file__).resolve().parent.parent
    other = subprocess.Popen([sys.executable, "-m", "app.cli", "sim", "--light", "--port",
                              str(port)], cwd=root, stdout=subprocess.PIPE,
                             stderr=subprocess.DEVNULL, text=True)
    try:
        while "RADA console" not in (other.stdout.readline() or "RADA console"):
            pass
        with sync_playwright() as pw:
            browser = br.launch(pw)
            pages = [br.open_console(browser, f"http://127.0.0.1:{port}", 480, 360,
                                     timeout_s=120) for _ in range(n)]
            renice_browsers()
            time.sleep(2.0)
            out = measure(console, seconds)
            for p in pages:
                p.close()
            browser.close()
    finally:
        other.terminate()
        other.wait(timeout=20)
    out["clients_seen"] = len(console.server.get_clients())
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--seconds", type=float, default=20.0,
                    help="window per client count (2000 periods at 20 s: one miss is 0.05 %%)")
    ap.add_argument("--clients", default="1,5,10")
    args = ap.parse_args()
    counts = [int(c) for c in args.clients.split(",")]

    from playwright.sync_api import sync_playwright

    from app.console import start_sim_console
    from rada_model.parameter_sets import parameter_set
    from tests import browser as br

    console = start_sim_console(parameter_set(), port=0, light=True)
    results = {}
    try:
        time.sleep(1.0)
        results["0"] = measure(console, args.seconds)
        with sync_playwright() as pw:
            browser = br.launch(pw)
            pages = []
            for n in counts:
                while len(pages) < n:
                    pages.append(br.open_console(browser, console.url, 480, 360, timeout_s=120))
                renice_browsers()
                time.sleep(2.0)
                results[str(n)] = measure(console, args.seconds)
                results[str(n)]["clients_seen"] = len(console.server.get_clients())
            for p in pages:
                p.close()
            browser.close()
        results["machine"] = control_experiment(console, max(counts), args.seconds)
    finally:
        console.close()
    if args.json:
        print(json.dumps(results))
        return 0
    print(f"{'clients':>7} {'rtf':>6} {'missed %':>9} {'missed':>11} {'cpu':>6} "
          f"{'scene Hz':>9} {'swap ms med':>12} {'p95':>7}")
    for n, r in results.items():
        print(f"{n:>7} {r['rtf']:6.3f} {r['missed_pct']:9.3f} "
              f"{r['missed']:>5}/{r['periods']:<5} {r['server_cpu']:6.2f} "
              f"{r['scene_hz']:9.1f} {r['swap_ms_median']:12.2f} {r['swap_ms_p95']:7.2f}")
    print("(clients 0 is the anchor: the same window with no browser connected; 'machine' has "
          "the browsers on another console process, so it shows what they alone cost this one)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
