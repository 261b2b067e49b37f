"""Calibration from a log: what the fit recovers, how often its 95 % intervals hold the truth.

Each of ``--robots`` hidden robots (seeds 0, 1, ...) has the default free set of ``rada
calibrate`` drawn uniformly across its bounds (``controllers.calibrate.BOUNDS``, 5 % in from
each end), a camera delay of 0-3 samples, the typical camera noise and sagging, noisily
reported batteries. It stands for ``SETTLE_S`` (as a scripted run starts once the robot has
settled) and flies the identification sequence (``excite``, 60 s) with the controller designed
on the nominal model: the closed loop of ``rada robot-emulator`` under ``rada hardware
--scenario excite``, in-process (``controllers.calibrate.simulate_run``). The log, commands
included, is fitted as ``rada calibrate LOG`` fits it (``app.review.calibrate.prepare_run``,
``controllers.calibrate.fit_runs``, default free set, from the ideal profile).

Reported: per parameter, how often it was identified and its true value lies inside its 95 %
interval (goal: 90 % or more; an unidentified parameter is not covered, its interval being
its whole range), how often it was identified, its median and largest error in standard errors; the
offsets' largest error [mm] (goal: within 1.5 mm); the delay found; each fit's seconds, and
their cost in rollouts of the same log (the anchor, run in the same process: a figure that
does not depend on how loaded the machine is).

    python bench/calibrate.py [--robots 20] [--first 0] [--controller lqg] [--quick] [--json]
                              [--save F]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app import runtime

runtime.setup()  # this benchmark's process set-up, before numpy loads

MARGIN = 0.05
"""The share of each bound's range left out at each end when the truth is drawn."""
OFFSET_GOAL_MM = 1.5
COVERAGE_GOAL = 0.9


def truth(seed: int):
    """The hidden robot of ``seed``: its profile, the true free values and delay."""
    import numpy as np

    from controllers.calibrate import BOUNDS, DEFAULT_FREE
    from rada_model.profiles import load_profile
    from rada_model.simulator import CAMERA_NOISE_TYPICAL, CameraConfig
    rng = np.random.default_rng([seed, 0xCA1])
    ideal = load_profile("ideal")
    values = {}
    for name in DEFAULT_FREE:
        if name != "delay":
            lo, hi = BOUNDS[name]
            m = MARGIN * (hi - lo)
            values[name] = float(rng.uniform(lo + m, hi - m))
    delay = int(rng.integers(0, 4))
    profile = ideal.replace(name=f"hidden-{seed}", params=ideal.params.replace(**values),
                            camera=CameraConfig(noise_std=CAMERA_NOISE_TYPICAL, delay=delay),
                            battery_sag=(0.1 / 60, 0.05 / 60), battery_noise_std=0.01)
    return profile, values, delay


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, default=20, help="hidden robots (default 20)")
    ap.add_argument("--first", type=int, default=0,
                    help="the first robot's seed (default 0): a share of the robots per process")
    ap.add_argument("--controller", default="lqg", help="the robot's controller (default lqg)")
    ap.add_argument("--quick", action="store_true",
                    help="two robots, for a smoke test (no statistics)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--save", metavar="FILE.json", help="also write the JSON object there")
    args = ap.parse_args()
    robots = 2 if args.quick else args.robots
    if robots < 1:
        ap.error("--robots must be at least 1")

    import numpy as np

    from app.review.calibrate import prepare_run
    from app.review.logs import log_of_run
    from controllers.calibrate import BOUNDS, DEFAULT_FREE, fit_runs, simulate_run
    from controllers.scripts import ExciteScript
    from rada_model.parameter_sets import parameter_set
    from rada_model.profiles import load_profile
    design, start = parameter_set("table-4.5"), load_profile("ideal")
    refs = ExciteScript().references()
    names = [n for n in DEFAULT_FREE if n != "delay"]
    simulate_run(start, design, args.controller, refs[:100])  # compile before any clock
    rows = []
    for seed in range(args.first, args.first + robots):
        profile, values, delay = truth(seed)
        t0 = time.perf_counter()
        run, U = simulate_run(profile, design, args.controller, refs, seed=seed)
        rollout_s = time.perf_counter() - t0
        fit_run, _ = prepare_run(log_of_run(run, U, controller=args.controller))
        cal = fit_runs([fit_run], design, start)
        row = {"seed": seed, "seconds": cal.seconds, "simulations": cal.simulations,
               "rollout_s": rollout_s, "fit_per_rollout": cal.seconds / rollout_s,
               "delay_true": delay, "delay_found": cal.delay, "params": {}}
        for n in names:
            identified = n not in cal.unidentified
            lo, hi = cal.ci95.get(n) or (None, None)
            se = cal.stderr.get(n)
            err = cal.values[n] - values[n]
            # an unidentified parameter's interval is its whole range (or none): it holds the
            # truth by construction, so it does not count as covered
            row["params"][n] = {"true": values[n], "value": cal.values[n], "stderr": se,
                                "ci95": [lo, hi], "identified": identified,
                                "covered": bool(identified and lo is not None
                                                and lo <= values[n] <= hi),
                                "error_in_se": (abs(err) / se if se else math.inf)}
        rows.append(row)
        if not args.json:
            p = row["params"]
            print(f"robot {seed:>2}: {row['seconds']:5.1f} s, delay {cal.delay} ({delay}), "
                  f"offsets {1e3 * (p['x_cm']['value'] - values['x_cm']):+.2f} "
                  f"{1e3 * (p['y_cm']['value'] - values['y_cm']):+.2f} mm, missed: "
                  f"{', '.join(n for n in names if not p[n]['covered']) or 'none'}",
                  flush=True)
    summary = {}
    for n in names:
        cells = [r["params"][n] for r in rows]
        err = [c["error_in_se"] for c in cells if c["identified"]]
        summary[n] = {"covered": sum(c["covered"] for c in cells),
                      "identified": sum(c["identified"] for c in cells), "robots": len(cells),
                      "median_error_in_se": float(np.median(err)) if err else None,
                      "max_error_in_se": float(max(err)) if err else None,
                      "range": list(BOUNDS[n])}
    off = max(abs(r["params"][k]["value"] - r["params"][k]["true"]) for r in rows
              for k in ("x_cm", "y_cm")) * 1e3
    delays = sum(r["delay_found"] == r["delay_true"] for r in rows)
    out = {"robots": len(rows), "controller": args.controller, "summary": summary,
           "offset_max_error_mm": off, "delay_found": delays,
           "seconds_median": float(np.median([r["seconds"] for r in rows])),
           "fit_per_rollout_median": float(np.median([r["fit_per_rollout"] for r in rows])),
           "cores": os.cpu_count(), "rows": rows}
    if args.save:
        Path(args.save).write_text(json.dumps(out), encoding="utf-8")
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"\n{len(rows)} hidden robots, controller {args.controller}, excite (60 s):")
    print(f"  {'parameter':<10}{'in 95 % interval':>18}{'identified':>12}"
          f"{'median |err|/se':>17}{'max |err|/se':>14}")
    for n, s in summary.items():
        cov = f"{s['covered']}/{s['robots']}"
        med = "-" if s["median_error_in_se"] is None else f"{s['median_error_in_se']:.2f}"
        mx = "-" if s["max_error_in_se"] is None else f"{s['max_error_in_se']:.2f}"
        flag = "" if s["covered"] >= COVERAGE_GOAL * s["robots"] else "  (below 90 %)"
        print(f"  {n:<10}{cov:>18}{s['identified']:>12}{med:>17}{mx:>14}{flag}")
    print(f"  offsets: largest error {off:.2f} mm "
          f"({'within' if off <= OFFSET_GOAL_MM else 'OVER'} the {OFFSET_GOAL_MM} mm goal)")
    print(f"  camera delay found in {delays} of {len(rows)}")
    print(f"  a fit: median {out['seconds_median']:.1f} s, "
          f"{out['fit_per_rollout_median']:.0f} rollouts of its log ({os.cpu_count()} cores)")
    return 0


if __name__ == "__main__":
    from bench.provenance import announce
    announce()
    sys.exit(main())
