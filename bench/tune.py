"""Weight tuning: CMA-ES meets a spec 15 % tighter than the thesis's LQG, within 120 s.

The spec, from the thesis LQG's own simulated step tests (``rada scenario``, both axes, the
larger of the two): the accelerating peak angle and the accelerating rejection time 15 % below
the thesis's, and the cart no slower than 0.7 s (rise time). ``controllers.tune.tune`` searches
from the thesis's weights (nominal robot, noiseless, as ``rada scenario``) with a 120 s budget,
once per seed (``--independent``: every diagonal entry on its own); each row gives whether the
spec was met, the candidates evaluated (designs), the generations and the seconds, and the
tuned metrics beside the bounds. Goal: met within 120 s.

``--generation`` measures instead where one generation's time goes (CMA-ES's first
generation of the same search, ``--popsize`` candidates, on the nominal robot and on
``--robust`` robots of ``static/uncertainty/thesis.toml``): the designs (``Evaluator.designs``),
the batch of rollouts alone (``Evaluator.simulate``, the anchor), the metrics and verdicts
(``Evaluator.judge``) and the whole ``Evaluator.evaluate``, best of ``--repeat``; goal: the
rollouts the largest part.

    python bench/tune.py [--json] [--seeds 0,1,2] [--budget 120]
    python bench/tune.py --generation [--json] [--robust 10] [--repeat 5]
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


def generation(params, spec, robust: int, popsize: int | None, repeat: int) -> list[dict]:
    """Where a generation's time goes, on the nominal robot and on ``robust`` robots."""
    import time

    import cma

    from controllers.tune import SIGMA0, Evaluator, Space
    from controllers.uncertainty import Uncertainty
    space = Space.around()
    opts = {"seed": 1, "verbose": -9, **({"popsize": popsize} if popsize else {})}
    X = cma.CMAEvolutionStrategy(space.x0(), SIGMA0, opts).ask()
    cands = [space.weights(x) for x in X]
    unc = Uncertainty.load(None, params)
    out = []
    for robots in (None, [unc.robot(params, 0, k) for k in range(robust)] if robust else None):
        if robots is None and out:
            continue
        ev = Evaluator(params, spec, robots)
        ev.evaluate(cands)  # warm
        best = {"designs_s": 1e9, "rollouts_s": 1e9, "judge_s": 1e9, "generation_s": 1e9}
        for _ in range(max(1, repeat)):
            t0 = time.perf_counter()
            gen = ev.designs(cands)
            t1 = time.perf_counter()
            b = ev.simulate(gen)
            t2 = time.perf_counter()
            ev.judge(gen, b)
            t3 = time.perf_counter()
            ev.evaluate(cands)
            t4 = time.perf_counter()
            for k, v in (("designs_s", t1 - t0), ("rollouts_s", t2 - t1), ("judge_s", t3 - t2),
                         ("generation_s", t4 - t3)):
                best[k] = min(best[k], v)
        out.append({"robots": len(ev.robots), "candidates": len(cands),
                    "rollouts": len(gen.owner), **best,
                    "rollouts_share": best["rollouts_s"] / best["generation_s"]})
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--budget", type=float, default=120.0)
    ap.add_argument("--independent", action="store_true",
                    help="every diagonal entry searched on its own (16 values, not 6 pairs)")
    ap.add_argument("--generation", action="store_true",
                    help="where one generation's time goes, instead of whole searches")
    ap.add_argument("--robust", type=int, default=10, help="robots for --generation")
    ap.add_argument("--popsize", type=int, help="candidates for --generation (CMA-ES's)")
    ap.add_argument("--repeat", type=int, default=5, help="--generation runs; the best counts")
    args = ap.parse_args()

    from controllers.tune import tune
    from rada_model.parameter_sets import parameter_set
    p = parameter_set()
    spec, thesis = benchmark_spec(p)
    if args.generation:
        gens = generation(p, spec, args.robust, args.popsize, args.repeat)
        if args.json:
            print(json.dumps({"generation": gens, "cores": os.cpu_count()}))
            return 0
        for g in gens:
            print(f"{g['candidates']} candidates x {g['robots']} robots ({g['rollouts']} "
                  f"rollouts): generation {g['generation_s'] * 1e3:7.1f} ms = designs "
                  f"{g['designs_s'] * 1e3:.1f} + rollouts {g['rollouts_s'] * 1e3:.1f} "
                  f"[anchor] + metrics and verdicts {g['judge_s'] * 1e3:.1f}; rollouts "
                  f"{100 * g['rollouts_share']:.0f} % (best of {args.repeat})")
        return 0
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
