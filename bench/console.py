"""Console load: the simulator at real time, and the robot link, with 1, 5 and 10 browser clients.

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

``--mode hardware`` runs ``rada hardware`` against the robot emulator, started as its own
process (``rada robot-emulator``, ideal profile): the session process receives the emulator's
100 Hz telemetry, runs the shadow simulation, records nothing and sends commands back. Its rows
give ``missed`` periods, ``pkt_rate``, ``pkt_loss_pct`` (telemetry lost on the way, from the
sequence numbers), ``dropped`` (malformed or out-of-order packets), ``latency_ms`` (the link's
one-way latency estimate) and ``stale_pct`` (snapshots taken while the robot's telemetry was
stale: no packet for 0.1 s, which stops teleop); the result's ``emulator`` gives the emulator's
own periods and missed deadlines; there are no swaps (the robot's controller is not redesigned
from the console). ``--mode both`` runs one after the other.

``--robust`` adds the row ``robust``: the same window with no client, while the "Robustness"
folder (``app.console.robustness``) runs a Monte Carlo of 200 robots after a weight change every
``--robust-every`` seconds and a tuning run (a spec it cannot meet, so it lasts the window) goes
on: ``missed_pct`` there is the goal (< 0.1 %), beside ``mc_runs`` (Monte Carlos finished),
``mc_latency_s`` (median, from the change to all robots shown; goal <= 2 s) and
``tune_generations``. ``--clients none`` skips the browser rows.

Anchor, measured in the same run: the same window with no client connected. The browsers run
at the lowest CPU priority (``nice 19``, their threads and their scheduling group): on this
2-core machine ten software-rendering WebGL clients would otherwise take the server's cores,
which in use they would not share. ``machine``: the browsers on another console process, so
that row shows what their load on the machine alone does to this console.

    python bench/console.py [--json] [--seconds 20] [--clients 1,5,10|none]
                            [--mode sim|hardware|both] [--robust] [--robust-every 3]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app import runtime

runtime.setup()  # this benchmark's process set-up, before numpy loads

import numpy as np


def measure(console, seconds: float, design_every: float = 0.25, tally=None) -> dict:
    from controllers.weights import preset_data
    s = console.session
    stale0, snaps0 = (tally["stale"], tally["snapshots"]) if tally is not None else (0, 0)
    hardware = s.spec.mode == "hardware"
    base = {k: v for k, v in preset_data("lqg").items() if k != "controller"}
    s.swap_latencies_ms.clear()
    k0, m0, f0 = s.k_total, s.missed, console.dashboard.frames
    t0, c0, sim0 = time.perf_counter(), time.process_time(), s.latest.t
    cs0 = s.cpu_seconds()
    h0 = s.latest.health
    next_design = t0
    i = 0
    rates, losses, latencies = [], [], []
    while time.perf_counter() - t0 < seconds:
        if hardware:
            h = s.latest.health
            rates.append(h.packet_rate)
            losses.append(h.packet_loss)
            latencies.append(h.latency_ms)
        elif time.perf_counter() >= next_design:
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
    out = {"rtf": (s.latest.t - sim0) / wall, "missed_pct": 100.0 * (s.missed - m0) / ticks,
           "missed": s.missed - m0, "periods": ticks,
           "server_cpu": viser_cpu + session_cpu, "viser_cpu": viser_cpu,
           "session_cpu": session_cpu,
           "scene_hz": (console.dashboard.frames - f0) / wall,
           "swap_ms_median": float(np.median(lat)), "swap_ms_p95": float(np.percentile(lat, 95)),
           "swaps": int(np.isfinite(lat).sum())}
    if hardware:
        h = s.latest.health
        out.update(pkt_rate=float(np.median(rates)), pkt_loss_pct=100.0 * float(np.max(losses)),
                   dropped=h.dropped - h0.dropped, latency_ms=float(np.median(latencies)))
        if tally is not None:
            n = max(1, tally["snapshots"] - snaps0)
            out["stale_pct"] = 100.0 * (tally["stale"] - stale0) / n
    return out


def stale_tally(console) -> dict:
    """Counts of the snapshots the console receives, and of those with stale telemetry."""
    tally = {"stale": 0, "snapshots": 0}

    def sink(snap) -> None:
        tally["snapshots"] += 1
        tally["stale"] += bool(snap.health.stale)

    console.session.add_sink(sink)
    return tally


def measure_robust(console, seconds: float, every: float) -> dict:
    """:func:`measure` while the Robustness folder's Monte Carlo and tuning run."""
    import threading
    panel = console.dashboard.robust
    end = time.monotonic() + 300
    while panel.mc_done_jobs < 1 and time.monotonic() < end:  # the start-up Monte Carlo
        time.sleep(0.1)
    runs0 = panel.mc_done_jobs
    latencies = []
    stop = threading.Event()
    panel.start_tune("[max]\npeak_accel_deg = 0.01\n", seconds + 10.0, 0)

    def changes():
        i = 0
        while not stop.is_set():
            w = console.dashboard.weights_now()
            w["Q_x"][0] = 120.0 * (1.0 + 0.05 * (i % 5))
            i += 1
            done = panel.mc_done_jobs
            panel.redesigned("lqg", w)
            t_end = time.monotonic() + every
            while time.monotonic() < t_end and not stop.is_set():
                if panel.mc_done_jobs > done and panel.mc_latency_s is not None:
                    latencies.append(panel.mc_latency_s)
                    done = panel.mc_done_jobs
                time.sleep(0.01)

    t = threading.Thread(target=changes, daemon=True)
    t.start()
    try:
        out = measure(console, seconds)
    finally:
        stop.set()
        t.join(timeout=5)
        state = panel.tune_state or {}
        panel.cancel_tune()
    out.update(mc_runs=panel.mc_done_jobs - runs0,
               mc_latency_s=float(np.median(latencies)) if latencies else float("nan"),
               mc_latency_max_s=float(np.max(latencies)) if latencies else float("nan"),
               tune_generations=int(state.get("generation", 0)))
    return out


def control_experiment(console, n: int, seconds: float) -> dict:
    """The same window with ``n`` browsers connected to *another* console process: what the
    co-located browsers alone do to this server's deadlines."""
    import socket
    import subprocess

    from playwright.sync_api import sync_playwright

    from bench import browser as br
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
            br.renice_browsers()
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


def free_udp_port() -> int:
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_emulator(telemetry_port: int, listen_port: int, seconds: float):
    """``rada robot-emulator`` as its own process, sending telemetry to ``telemetry_port``."""
    import subprocess
    root = Path(__file__).resolve().parent.parent
    p = subprocess.Popen([sys.executable, "-m", "app.cli", "robot-emulator", "--telemetry-to",
                          f"127.0.0.1:{telemetry_port}", "--listen", str(listen_port),
                          "--profile", "ideal", "--duration", str(seconds)], cwd=root,
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    if "RADA robot emulator" not in (p.stdout.readline() or ""):
        p.kill()
        raise RuntimeError("the robot emulator did not start")
    return p


def run_mode(mode: str, counts: list[int], seconds: float, robust: bool = False,
             every: float = 3.0) -> dict:
    """Every client count of one mode; the rows by client count (and 'machine')."""
    from playwright.sync_api import sync_playwright

    from app.console.process import SessionSpec
    from app.console.server import start_console
    from bench import browser as br
    from rada_model.parameter_sets import parameter_set

    emulator = None
    if mode == "hardware":
        tport, cport = free_udp_port(), free_udp_port()
        emulator = start_emulator(tport, cport, 3600.0)  # stopped at the end
        spec = SessionSpec("hardware", parameter_set(), telemetry_port=tport,
                           robot=("127.0.0.1", cport))
    else:
        spec = SessionSpec("sim", parameter_set())
    console = start_console(spec, port=0, light=True)
    tally = stale_tally(console) if mode == "hardware" else None
    results = {}
    try:
        end = time.monotonic() + 20.0
        while console.session.latest.robot_time is None and mode == "hardware":
            if time.monotonic() > end:
                raise RuntimeError("no telemetry from the robot emulator")
            time.sleep(0.05)
        time.sleep(1.0)
        results["0"] = measure(console, seconds, tally=tally)
        if robust and mode == "sim":
            results["robust"] = measure_robust(console, seconds, every)
        if not counts:
            return results
        with sync_playwright() as pw:
            browser = br.launch(pw)
            pages = []
            for n in counts:
                while len(pages) < n:
                    pages.append(br.open_console(browser, console.url, 480, 360, timeout_s=120))
                br.renice_browsers()
                time.sleep(2.0)
                results[str(n)] = measure(console, seconds, tally=tally)
                results[str(n)]["clients_seen"] = len(console.server.get_clients())
            for p in pages:
                p.close()
            browser.close()
        results["machine"] = control_experiment(console, max(counts), seconds)
    finally:
        console.close()
        if emulator is not None:
            emulator.terminate()
            out, _ = emulator.communicate(timeout=20)
            m = re.search(r"(\d+) periods, (\d+) missed deadlines", out or "")
            if m:
                results["emulator"] = {"periods": int(m.group(1)), "missed": int(m.group(2))}
    return results


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--seconds", type=float, default=20.0,
                    help="window per client count (2000 periods at 20 s: one miss is 0.05 %%)")
    ap.add_argument("--clients", default="1,5,10")
    ap.add_argument("--mode", choices=("sim", "hardware", "both"), default="both")
    ap.add_argument("--robust", action="store_true",
                    help="a row with the Robustness folder's Monte Carlo and tuning going")
    ap.add_argument("--robust-every", type=float, default=3.0,
                    help="seconds between weight changes in the robust row")
    args = ap.parse_args()
    counts = [] if args.clients == "none" else [int(c) for c in args.clients.split(",")]
    modes = ("sim", "hardware") if args.mode == "both" else (args.mode,)
    results = {mode: run_mode(mode, counts, args.seconds, args.robust, args.robust_every)
               for mode in modes}
    if args.json:
        print(json.dumps(results))
        return 0
    for mode, rows in results.items():
        print(f"== {mode}")
        if mode == "sim":
            print(f"{'clients':>7} {'rtf':>6} {'missed %':>9} {'missed':>11} {'cpu':>6} "
                  f"{'scene Hz':>9} {'swap ms med':>12} {'p95':>7}")
            for n, r in rows.items():
                print(f"{n:>7} {r['rtf']:6.3f} {r['missed_pct']:9.3f} "
                      f"{r['missed']:>5}/{r['periods']:<5} {r['server_cpu']:6.2f} "
                      f"{r['scene_hz']:9.1f} {r['swap_ms_median']:12.2f} {r['swap_ms_p95']:7.2f}")
                if "mc_runs" in r:
                    print(f"{'':>7} robust: {r['mc_runs']} Monte Carlos of 200 robots, median "
                          f"{r['mc_latency_s']:.2f} s (max {r['mc_latency_max_s']:.2f} s) from "
                          f"the change to all robots; {r['tune_generations']} tuning generations")
        else:
            print(f"{'clients':>7} {'missed':>11} {'pkt/s':>6} {'lost %':>7} {'dropped':>8} "
                  f"{'lat ms':>7} {'cpu':>6} {'scene Hz':>9} {'stale %':>8}")
            emu = rows.pop("emulator", None)
            for n, r in rows.items():
                stale = f"{r['stale_pct']:8.3f}" if "stale_pct" in r else f"{'-':>8}"
                print(f"{n:>7} {r['missed']:>5}/{r['periods']:<5} {r['pkt_rate']:6.1f} "
                      f"{r['pkt_loss_pct']:7.3f} {r['dropped']:>8} {r['latency_ms']:7.2f} "
                      f"{r['server_cpu']:6.2f} {r['scene_hz']:9.1f} {stale}")
            if emu is not None:
                print(f"{'':>7} the emulator: {emu['missed']} of {emu['periods']} deadlines "
                      "missed over the whole run")
    print("(clients 0 is the anchor: the same window with no browser connected; 'machine' has "
          "the browsers on another console process, so it shows what they alone cost this one)")
    return 0


if __name__ == "__main__":
    from bench.provenance import announce
    announce()
    sys.exit(main())
