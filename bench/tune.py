"""Weight tuning: CMA-ES meets a spec 15 % tighter than the thesis's LQG, within 120 s.

The spec, from the thesis LQG's own simulated step tests (``rada scenario``, both axes, the
larger of the two): the accelerating peak angle and the accelerating rejection time 15 % below
the thesis's, and the cart no slower than 0.7 s (rise time). ``controllers.tune.tune`` searches
from the thesis's weights (nominal robot, noiseless, as ``rada scenario``) with a 120 s budget,
once per seed (``--independent``: every diagonal entry on its own); each row gives whether the
spec was met, the candidates evaluated (designs), the generations and the seconds, and the
tuned metrics beside the bounds. Goal: met within 120 s.

    python bench/tune.py [--json] [--seeds 0,1,2] [--budget 120]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app import runtime

runtime.setup()  # this benchmark's process set-up, before numpy loads


def benchmark_spec(params):
    """The spec of the benchmark and the thesis LQG's metrics it is derived from."""
    from controllers.steptest import AXES, run_step_test
    from controllers.tune import TuneSpec
    thesis = {a: run_step_test("lqg", a, params).metrics for a in AXES}
    peak = max(thesis[a]["peak_accel_deg"] for a in AXES)
    reject = max(thesis[a]["reject_accel_s"] for a in AXES)
    spec = TuneSpec.from_mapping({"max": {"rise_s": 0.7, "peak_accel_deg": 0.85 * peak,
                                          "reject_accel_s": 0.85 * reject}},
                                 "15 % tighter than the thesis LQG")
    return spec, thesis


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--budget", type=float, default=120.0)
    ap.add_argument("--independent", action="store_true",
                    help="every diagonal entry searched on its own (16 values, not 6 pairs)")
    args = ap.parse_args()

    from controllers.tune import tune
    from rada_model.parameter_sets import parameter_set
    p = parameter_set()
    spec, thesis = benchmark_spec(p)
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        r = tune(p, spec, budget_s=args.budget, seed=seed, independent=args.independent)
        rows.append({"seed": seed, "met": r.met, "evaluations": r.evaluations,
                     "generations": r.generations, "seconds": r.seconds, "stopped": r.stopped,
                     "metrics": {a: {m: r.evaluation.metrics[a][m] for m in spec.metrics}
                                 for a in r.evaluation.metrics}})
    out = {"spec": spec.max, "thesis": {a: {m: thesis[a][m] for m in spec.metrics}
                                        for a in thesis},
           "budget_s": args.budget, "independent": args.independent, "runs": rows,
           "cores": os.cpu_count()}
    if args.json:
        print(json.dumps(out))
        return 0
    print("spec: " + ", ".join(f"{k} <= {v:.4g}" for k, v in spec.max.items())
          + " (thesis LQG: " + ", ".join(f"{a} {m} {thesis[a][m]:.4g}" for a in thesis
                                          for m in ("peak_accel_deg", "reject_accel_s")) + ")")
    for r in rows:
        m = r["metrics"]
        print(f"seed {r['seed']}: {'met' if r['met'] else 'NOT met'} after {r['evaluations']:4d} "
              f"evaluations, {r['generations']:3d} generations, {r['seconds']:6.1f} s  ("
              + "; ".join(f"{a}: " + ", ".join(f"{k} {v:.3f}" for k, v in m[a].items())
                          for a in m) + ")")
    return 0


if __name__ == "__main__":
    from bench.provenance import announce
    announce()
    sys.exit(main())
