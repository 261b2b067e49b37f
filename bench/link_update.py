"""Controller updates: how long from "send" to the robot's swap, how large a step the swap makes,
how fast the watchdog undoes a controller the robot cannot hold.

1. **Send to swap**, live: ``rada robot-emulator`` (keyed, the ideal plant) as a process of its
   own and the hardware console's session (``HardwareCore`` on its loop thread) in this one, on
   loopback, clean and with ``--loss`` both ways; ``--sends`` updates alternating between the
   split LQG (4 chunks) and the PID set (1 chunk). Per send: from the console's send to the
   robot's swap (the robot's ``swap_time`` mapped onto the console's clock by the fastest
   telemetry packet), and to the telemetry that reports it in force.
2. **The step at a swap**, by ticks of the emulated robot (deterministic, no sockets): cruising
   at 0.2 m/s on the calibrated plant, the built-in LQG swapped for another controller. How far
   the swap period's motor commands are from those of the same run without the swap (the
   bumpless transfer's error), and the largest per-period motor step in the 0.1 s after the
   swap against the largest in the second before (the new design's own reaction).
3. **The watchdog's reaction** to a controller the robot cannot hold (an LQG designed with its
   integrators weighted a thousand times the thesis's, and the PID set at 5 % of its gains), sent
   with no gate: by ticks, from the swap to the rollback (and, watchdog off, to the fall), at the
   default limit and at 7 and 8 deg; and live against the emulator process (its default).

Usage: ``python bench/link_update.py [--sends N] [--loss P] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app import runtime

runtime.setup()  # this benchmark's process set-up, before numpy loads

import numpy as np

from app.console import commands as cm
from app.console.hardware import HardwareCore
from app.console.loop import Session
from app.link.keys import write_key_file
from app.link.protocol import CommandPacket, RollbackRequest, UpdateState
from app.link.update import split
from app.robot.emulator import EmulatedRobot
from app.robot.onboard import WATCHDOG_DEG
from bench import provenance
from bench.console import free_udp_port
from controllers import registry
from controllers.onboard import blob_for, encode_blob
from controllers.weights import preset_data
from rada_model.parameter_sets import parameter_set

PARAMS = parameter_set("table-4.5")
CRUISE = CommandPacket(0.0, 0.2, 0.0)


def unholdable() -> dict[str, bytes]:
    """Controllers the emulated robot cannot hold."""
    data = dict(preset_data("lqg"))
    data["Q_I"] = [q * 1e3 for q in data["Q_I"]]
    pid = {k: dict(v) for k, v in preset_data("pid").items() if isinstance(v, dict)}
    for loop in pid.values():
        for k in ("P", "I", "D"):
            loop[k] *= 0.05
    return {"LQG, Q_I x 1000": encode_blob(registry.build("lqg", PARAMS, data)),
            "PID set at 5 % of its gains": encode_blob(registry.build("pid", PARAMS, pid))}


# ---------------------------------------------------------------------------- 1. live
def start_emulator(tport: int, cport: int, key_file: Path, *flags: str) -> subprocess.Popen:
    """``rada robot-emulator`` as its own process, keyed, with ``flags`` (``bench.console``'s
    starts an unkeyed ideal one)."""
    p = subprocess.Popen([sys.executable, "-m", "app.cli", "robot-emulator", "--telemetry-to",
                          f"127.0.0.1:{tport}", "--listen", str(cport), "--duration", "600",
                          "--key-file", str(key_file), *flags], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    if "RADA robot emulator" not in p.stdout.readline():
        p.kill()
        raise RuntimeError("the emulator did not start")
    return p


class LiveLink:
    def __init__(self, folder: Path, *flags: str) -> None:
        key_file = write_key_file(folder / f"k{time.monotonic_ns()}.key")
        tport, cport = free_udp_port(), free_udp_port()
        self.emu = start_emulator(tport, cport, key_file, *flags)
        self.core = HardwareCore(PARAMS, tport, ("127.0.0.1", cport), key=key_file.read_bytes())
        self.session = Session(self.core, clock=time.monotonic)
        self.offsets: list[float] = []  # console arrival - robot timestamp of every packet
        self.session.add_sink(self._sample)
        self.session.start()
        end = time.monotonic() + 20.0
        while self.session.latest.robot_time is None:
            if time.monotonic() > end:
                raise RuntimeError("no telemetry from the emulator")
            time.sleep(0.02)

    def _sample(self, snap) -> None:  # the session's thread, after its period
        real = self.core.real
        if real is not None:
            self.offsets.append(self.core.real_received_at - real.timestamp)

    def wait(self, pred, seconds: float):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            snap = self.session.latest
            if pred(snap):
                return snap
            time.sleep(0.002)
        return None

    def close(self) -> None:
        self.session.stop()
        self.emu.terminate()
        self.emu.communicate(timeout=30)


def send_to_swap(folder: Path, sends: int, loss: float) -> dict:
    flags = ("--profile", "ideal") + (("--loss", str(loss), "--seed", "7") if loss else ())
    link = LiveLink(folder, *flags)
    blobs = [("split LQG", blob_for("lqg-split", PARAMS)), ("PID set", blob_for("pid", PARAMS))]
    to_swap, to_report, timeouts = [], [], 0
    try:
        for i in range(sends):
            label, blob = blobs[i % 2]
            link.session.submit(cm.SendController(None, blob, f"{label} #{i}"))
            snap = link.wait(lambda s, n=f"{label} #{i}": s.update is not None
                             and s.update.label == n and s.update.state != "pending", 10.0)
            if snap is None or snap.update.state != "in force":
                timeouts += 1
                continue
            u = snap.update
            offset = min(link.offsets)
            to_swap.append(u.robot_time + offset - u.started_at)
            to_report.append(u.elapsed_s)
            time.sleep(0.3)
    finally:
        link.close()
    return {"loss": loss, "sends": sends, "failed": timeouts,
            "to_swap_ms": summary(to_swap), "to_report_ms": summary(to_report)}


def summary(xs: list[float]) -> dict | None:
    """Median, largest and smallest of ``xs`` in ms; ``None`` for no value."""
    if not xs:
        return None
    ms = [1e3 * x for x in xs]
    return {"median": statistics.median(ms), "max": max(ms), "min": min(ms)}


def watchdog_live(folder: Path) -> dict:
    out = {}
    for name, blob in unholdable().items():
        link = LiveLink(folder, "--profile", "reality")
        try:
            link.session.submit(cm.SendController(None, blob, name))
            snap = link.wait(lambda s: s.update is not None and s.update.state == "rolled back",
                             15.0)
            swaps = link.core.shadow_swaps
            if snap is None or not swaps:
                out[name] = None
                continue
            out[name] = {"reaction_s": snap.update.robot_time - swaps[0][0],
                         "reason": snap.update.reason,
                         "fell": bool(link.wait(lambda s: s.main.status != "ok", 2.0))}
        finally:
            link.close()
    return out


# ---------------------------------------------------------------------------- 2. the step
def run(robot: EmulatedRobot, periods: int, start: int, packets=None, at=None):
    tel = []
    for k in range(start, start + periods):
        if at is not None and k == at:
            for p in packets:
                robot.take(p)
        tel.append(robot.period(CRUISE, 0.01 * k, 0.01 * k))
    return tel


def swap_steps(profile: str) -> dict:
    """On ``profile``: the swap period's error against the run without the swap, and the
    largest per-period motor step in the 0.1 s after the swap, in the second before it (the
    old controller's) and in the last second of the run (the new one's own, settled)."""
    out = {}
    cases = {"LQG -> PID set": blob_for("pid", PARAMS),
             "LQG -> split LQG": blob_for("lqg-split", PARAMS),
             "LQG -> the same LQG as an update": blob_for("lqg", PARAMS)}
    k_swap, n = 300, 600
    for name, blob in cases.items():
        ref = run(EmulatedRobot(profile, "lqg"), n, 0)
        rob = EmulatedRobot(profile, "lqg")
        tel = run(rob, n, 0, split(blob, 1), k_swap)
        m, mr = np.array([t.motors for t in tel]), np.array([t.motors for t in ref])
        steps = np.max(np.abs(np.diff(m, axis=0)), axis=1)  # steps[k - 1]: period k - 1 -> k
        out[name] = {"swap_error_pwm": float(np.max(np.abs(m[k_swap] - mr[k_swap]))),
                     "step_before_max_pwm": float(steps[k_swap - 101:k_swap - 1].max()),
                     "step_after_max_pwm": float(steps[k_swap:k_swap + 10].max()),
                     "step_settled_max_pwm": float(steps[-100:].max())}
    rob = EmulatedRobot(profile, "lqg")
    run(rob, 300, 0, split(blob_for("pid", PARAMS), 1), 100)
    uid = rob.onboard.active.uid
    stay = EmulatedRobot(profile, "lqg")
    ref = run(stay, 400, 0, split(blob_for("pid", PARAMS), 1), 100)[300:]
    tel = run(rob, 300, 300, [RollbackRequest(uid, 2)], 300)
    m, mr = np.array([t.motors for t in tel]), np.array([t.motors for t in ref])
    steps = np.max(np.abs(np.diff(m, axis=0)), axis=1)
    out["PID set -> LQG (a rollback)"] = {
        "swap_error_pwm": float(np.max(np.abs(m[0] - mr[0]))),
        "step_before_max_pwm": float(np.max(np.abs(np.diff(mr[:2], axis=0)))),
        "step_after_max_pwm": float(steps[:10].max()),
        "step_settled_max_pwm": float(steps[-100:].max())}
    return out


# ---------------------------------------------------------------------------- 3. watchdog
TICK_S, SWAP_AT_S = 18.0, 2.0
"""The watchdog runs by ticks last this long [s]; the controller is sent at this time."""


def watchdog_ticks(limit_deg: float) -> dict:
    out = {}
    for name, blob in unholdable().items():
        res = {}
        for watched in (True, False):
            rob = EmulatedRobot("reality", "lqg", watchdog_deg=limit_deg,
                                watchdog_s=10.0 if watched else 0.0)
            rolled, peak = None, 0.0
            for k in range(round(TICK_S / 0.01)):
                if k == round(SWAP_AT_S / 0.01):
                    for p in split(blob, 1):
                        rob.take(p)
                t = rob.period(CommandPacket(0.0, 0.0, 0.0), 0.01 * k, 0.01 * k)
                peak = max(peak, math.degrees(max(abs(t.y[0]), abs(t.y[1]))))
                if rolled is None and t.update_state is UpdateState.ROLLED_BACK:
                    rolled = t.timestamp - SWAP_AT_S
            if watched:
                res.update(reaction_s=rolled, peak_deg=peak, fell=rob.fallen)
            else:
                res["fall_without_watchdog_s"] = (None if rob.fall_period is None
                                                  else 0.01 * rob.fall_period - SWAP_AT_S)
        out[name] = res
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sends", type=int, default=20)
    ap.add_argument("--loss", type=float, default=0.2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    cmd = provenance.command([__file__, *(sys.argv[1:] if argv is None else argv)])
    res: dict = {"command": cmd, "steps": {p: swap_steps(p) for p in ("ideal", "reality")},
                 "watchdog_ticks": {d: watchdog_ticks(d) for d in (WATCHDOG_DEG, 7.0, 8.0)}}
    with tempfile.TemporaryDirectory() as d:
        res["live"] = [send_to_swap(Path(d), args.sends, 0.0),
                       send_to_swap(Path(d), args.sends, args.loss)]
        res["watchdog_live"] = watchdog_live(Path(d))
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        report(res)
    return 0


def report(res: dict) -> None:
    """Print ``main``'s result as lines of text."""
    print(f"controller updates ({res['command']})")
    for r in res["live"]:
        s, t = r["to_swap_ms"], r["to_report_ms"]
        head = f"  send -> swap at {100 * r['loss']:g} % loss, {r['sends']} sends " \
               f"({r['failed']} failed)"
        if s is None:
            print(f"{head}: none in force")
            continue
        print(f"{head}: median {s['median']:.0f} ms, max {s['max']:.0f} ms; "
              f"-> in force reported: median {t['median']:.0f} ms, max {t['max']:.0f} ms")
    for profile, steps in res["steps"].items():
        for name, r in steps.items():
            print(f"  swap {name} ({profile} plant, 0.2 m/s): {r['swap_error_pwm']:.1e} PWM "
                  f"from the run without it; largest motor step in the 0.1 s after "
                  f"{r['step_after_max_pwm']:.0f} PWM (old controller, before: "
                  f"{r['step_before_max_pwm']:.0f}; new one, settled: "
                  f"{r['step_settled_max_pwm']:.0f})")
    for deg, ticks in res["watchdog_ticks"].items():
        for name, r in ticks.items():
            when = "no rollback" if r["reaction_s"] is None else (
                f"rolled back {r['reaction_s']:.2f} s after the swap")
            fall = r["fall_without_watchdog_s"]
            unwatched = (f"it does not fall in the {TICK_S - SWAP_AT_S:g} s after" if fall is None
                         else f"it falls {fall:.2f} s after")
            print(f"  watchdog at {deg:g} deg, {name} (by ticks): {when}, peak "
                  f"{r['peak_deg']:.1f} deg, {'fell' if r['fell'] else 'held'}; without the "
                  f"watchdog {unwatched}")
    for name, r in res["watchdog_live"].items():
        if r is None:
            print(f"  watchdog, {name} (live): no rollback seen")
        else:
            print(f"  watchdog, {name} (live, emulator process): rolled back "
                  f"{r['reaction_s']:.2f} s after the swap ({r['reason']}), "
                  f"{'fell' if r['fell'] else 'held'}")


if __name__ == "__main__":
    provenance.announce()
    sys.exit(main())
