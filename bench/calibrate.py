"""Calibration speed: a 60 s log calibrated in under 60 s, and what the fit recovers.

For each seed, a robot with known parameters (the default free set of ``rada calibrate``, each
moved from Table 4.5 by a seeded amount within its bounds, and a camera delay of 0-3 samples)
flies the identification sequence (``excite``, 60 s) with the LQG designed on the nominal model,
its camera noisy and its batteries sagging, as ``rada robot-emulator`` would log it. The log is
then fitted as ``rada calibrate LOG`` does (``app.review.calibrate.prepare_run``,
``controllers.calibrate.fit_runs``, default free set, from the ideal profile). Each row: the
fit's seconds and simulations, the delay found against the true one, the largest relative error
of the physical parameters and the largest offset error [mm].

The anchor, run in the same process: one compiled closed-loop rollout of the same 60 s log
(``controllers.calibrate.simulate_run``). ``fit / rollout`` is the fit's cost in rollouts, a
figure that does not depend on how loaded the machine is. Goal: under 60 s a fit.

    python bench/calibrate.py [--seeds 4] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app import runtime

runtime.setup()  # this benchmark's process set-up, before numpy loads

SHIFT = {"V_bat": 0.06, "u_dead": 0.3, "mu_rx": 0.4, "mu_ry": 0.4, "mu_rpsi": 0.4}
"""The largest relative move of each physical parameter from Table 4.5's value."""
OFFSET_M = 0.004
"""The largest centre-of-mass offset drawn [m]."""


def truth(seed: int):
    """The robot of ``seed``: its profile and the true values of the free parameters."""
    import numpy as np

    from rada_model.profiles import load_profile
    from rada_model.simulator import CAMERA_NOISE_TYPICAL, CameraConfig
    rng = np.random.default_rng(seed)
    ideal = load_profile("ideal")
    values = {k: getattr(ideal.params, k) * (1 + s * rng.uniform(-1, 1)) for k, s in SHIFT.items()}
    values.update(x_cm=OFFSET_M * rng.uniform(-1, 1), y_cm=OFFSET_M * rng.uniform(-1, 1))
    delay = int(rng.integers(0, 4))
    profile = ideal.replace(name=f"truth-{seed}", params=ideal.params.replace(**values),
                            camera=CameraConfig(noise_std=CAMERA_NOISE_TYPICAL, delay=delay),
                            battery_sag=(0.1 / 60, 0.05 / 60), battery_noise_std=0.01)
    return profile, values, delay


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    from app.review.calibrate import prepare_run
    from app.review.logs import log_of_run
    from controllers.calibrate import DEFAULT_FREE, fit_runs, simulate_run
    from controllers.scripts import ExciteScript
    from rada_model.parameter_sets import parameter_set
    from rada_model.profiles import load_profile
    design, start = parameter_set("table-4.5"), load_profile("ideal")
    refs = ExciteScript().references()
    simulate_run(start, design, "lqg", refs[:100])  # compile the kernels before any clock
    rows = []
    for seed in range(args.seeds):
        profile, values, delay = truth(seed)
        t0 = time.perf_counter()
        run, U = simulate_run(profile, design, "lqg", refs, seed=seed)
        rollout_s = time.perf_counter() - t0
        fit_run, _ = prepare_run(log_of_run(run, U))
        cal = fit_runs([fit_run], design, start, DEFAULT_FREE)
        phys = max(abs(cal.values[k] - v) / abs(v) for k, v in values.items() if k in SHIFT)
        off = max(abs(cal.values[k] - values[k]) for k in ("x_cm", "y_cm"))
        rows.append({"seed": seed, "log_s": run.n * 0.01, "seconds": cal.seconds,
                     "simulations": cal.simulations, "rollout_s": rollout_s,
                     "fit_per_rollout": cal.seconds / rollout_s, "delay_true": delay,
                     "delay_found": cal.delay, "max_rel_error": phys, "max_offset_mm": off * 1e3})
    if args.json:
        print(json.dumps({"rows": rows, "cores": os.cpu_count(), "goal_s": 60.0}))
        return 0
    print(f"{'seed':>4} {'log':>5} {'fit [s]':>8} {'sims':>6} {'rollout [s]':>11} "
          f"{'fit/rollout':>11} {'delay':>9} {'max rel err':>11} {'offset [mm]':>11}")
    for r in rows:
        print(f"{r['seed']:>4} {r['log_s']:>4.0f}s {r['seconds']:>8.1f} {r['simulations']:>6} "
              f"{r['rollout_s']:>11.3f} {r['fit_per_rollout']:>11.0f} "
              f"{r['delay_found']:>4} ({r['delay_true']}) {100 * r['max_rel_error']:>10.1f}% "
              f"{r['max_offset_mm']:>11.2f}")
    worst = max(r["seconds"] for r in rows)
    print(f"slowest fit {worst:.1f} s: {'within' if worst < 60 else 'OVER'} the 60 s goal "
          f"({os.cpu_count()} cores)")
    return 0


if __name__ == "__main__":
    from bench.provenance import announce
    announce()
    sys.exit(main())
