"""A log fit's real spread against its bootstrap's, for one hidden robot of ``bench/calibrate.py``.

    python bench/calibrate_spread.py [--robot 3] [--logs 12] [--starts] [--json]

Four figures per parameter, each a relative error to the truth [%] (mean and standard
deviation over the fits):

* ``logs``: ``--logs`` logs of the hidden robot ``--robot`` (``bench/calibrate.py``'s
  ``truth``) flown with other noise seeds (201, 202, ...), each fitted as ``rada calibrate LOG``
  fits it, from the start profile: the estimator's real sampling spread and bias;
* ``replicates``: as many replicate logs that the bootstrap's generator
  (``RunProblem.replicate_logs``) makes of the *true* robot, each fitted the same way: the
  spread and bias the bootstrap can see;
* ``refits``: the same replicate logs refitted by the bootstrap's own procedure
  (``controllers.calibrate.bootstrap`` at the truth, its Levenberg-Marquardt steps from there):
  equal to ``replicates`` when the refits go as far as full fits do;
* ``bootstrap``: the bootstrap's standard error and bias (mean of its refits less the fit) at
  the fit of the robot's own log (seed = ``--robot``), as ``rada calibrate`` reports them.

Where ``logs`` is wider or further off than ``replicates``, the bootstrap's intervals are too
narrow for this robot: what ``bench/calibrate.py``'s coverage counts.

``--starts`` adds whether the fit finds the truth at all: the robot's log made **without noise**
(neither the camera's nor the batteries'), fitted from several starts (the start profile, the
middle of every range, and a quarter, half and three quarters of the way from the truth to the
first fit), each fit's relative errors and cost beside the cost at the truth (where the
noise-free log's cost is nearly 0), and by when half of the first fit's cost has accrued.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app import runtime

runtime.setup()  # this benchmark's process set-up, before numpy loads


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", type=int, default=3, help="the hidden robot's seed (default 3)")
    ap.add_argument("--logs", type=int, default=12, help="fits of each kind (default 12)")
    ap.add_argument("--starts", action="store_true",
                    help="also fit the robot's noise-free log from several starts")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    if args.logs < 2:
        ap.error("--logs must be at least 2 (a spread needs two fits)")

    import numpy as np

    from app.review.calibrate import prepare_run
    from app.review.logs import log_of_run
    from bench.calibrate import truth
    from controllers import calibrate as cc
    from controllers.scripts import ExciteScript
    from rada_model.parameter_sets import parameter_set
    from rada_model.profiles import load_profile
    design, start = parameter_set("table-4.5"), load_profile("ideal")
    refs = ExciteScript().references()
    profile, values, delay = truth(args.robot)
    names = list(values)
    true = np.array([values[n] for n in names])

    def problem(runs):
        free, _ = cc.resolve_free(cc.DEFAULT_FREE, start.params)
        return cc.RunProblem(runs, design, start, free)

    def fitted(runs) -> np.ndarray:  # relative errors [%] of one fit from the start
        prob = problem(runs)
        z, _, _ = prob.solve(prob.z0.copy(), delay, 0.01, 40)
        v = prob.params_of(z)
        return (np.array([v[n] for n in names]) - true) / true * 100.0

    def log_at(seed: int):
        run, U = cc.simulate_run(profile, design, "lqg", refs, seed=seed)
        return prepare_run(log_of_run(run, U, controller="lqg"))[0]

    own = log_at(args.robot)
    logs = np.array([fitted([log_at(200 + k + 1)]) for k in range(args.logs)])
    prob = problem([own])
    zt = at_truth(prob, values)
    reps = np.array([fitted(lg) for lg in prob.replicate_logs(zt, delay, args.logs, 7)])
    phys = [i for i, f in enumerate(prob.free) if f.name in values]
    refit = cc.bootstrap(prob, zt, delay, args.logs, 7, 0.01)[:, phys]  # the same logs
    refits = (refit - true[None, :]) / true[None, :] * 100.0
    cal = cc.fit_runs([own], design, start)
    out = {"robot": args.robot, "fits": args.logs, "parameters": {}}
    for i, n in enumerate(names):
        out["parameters"][n] = {
            **{kind: {"mean": float(errs[:, i].mean()), "sd": float(errs[:, i].std(ddof=1))}
               for kind, errs in (("logs", logs), ("replicates", reps), ("refits", refits))},
            "bootstrap": {"sd": 100.0 * cal.stderr[n] / abs(values[n]),
                          "bias": 100.0 * cal.bias[n] / abs(values[n]),
                          "fit": 100.0 * (cal.values[n] - values[n]) / abs(values[n])}}
    if args.starts:
        out["starts"] = starts(problem, profile, design, refs, values, delay)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"hidden robot {args.robot}, {args.logs} fits of each kind, relative errors [%]:")
    print(f"  {'parameter':<10}{'logs: mean sd':>16}{'replicates: mean sd':>22}"
          f"{'refits: mean sd':>18}{'bootstrap: sd bias':>21}{'own fit':>10}")
    for n, p in out["parameters"].items():
        lg, rp, rf, bs = p["logs"], p["replicates"], p["refits"], p["bootstrap"]
        print(f"  {n:<10}{lg['mean']:>+9.2f}{lg['sd']:>7.2f}{rp['mean']:>+15.2f}{rp['sd']:>7.2f}"
              f"{rf['mean']:>+11.2f}{rf['sd']:>7.2f}{bs['sd']:>12.2f}{bs['bias']:>+9.2f}"
              f"{bs['fit']:>+10.2f}")
    if args.starts:
        st = out["starts"]
        print(f"the noise-free log: cost {st['truth_cost']:.4g} at the truth; half of the first "
              f"fit's cost accrued by {st['half_cost_s']:.1f} s")
        for f in st["fits"]:
            errs = " ".join(f"{n} {e:+.2f}" for n, e in f["errors"].items())
            print(f"  from {f['start']:<22} cost {f['cost']:9.4g}   {errs}")
    return 0


def at_truth(prob, values: dict):
    """``prob``'s scaled coordinates of the true ``values``, the start rates at zero."""
    z = prob.z0.copy()
    for i, f in enumerate(prob.free):
        z[i] = f.z(values.get(f.name, 0.0))  # a rate: none
    return z


def starts(problem, profile, design, refs, values: dict, delay: int) -> dict:
    """``--starts``: the noise-free log of ``profile`` fitted from several starts."""
    import dataclasses

    import numpy as np

    from controllers import calibrate as cc
    clean = profile.replace(battery_noise_std=0.0, camera=dataclasses.replace(
        profile.camera, noise_std=(0.0,) * 5))
    run, _ = cc.simulate_run(clean, design, "lqg", refs, seed=0)
    prob = problem([run])
    names = list(values)
    zt = at_truth(prob, values)

    def cost(z) -> float:
        return float((prob.residuals(z[None, :], delay)[0] ** 2).sum())

    def fit(label: str, z0) -> tuple[dict, np.ndarray]:
        z, r, _ = prob.solve(np.array(z0, dtype=float), delay, 0.01, 40)
        v = prob.params_of(z)
        return {"start": label, "cost": float((r ** 2).sum()),
                "errors": {n: 100.0 * (v[n] - values[n]) / abs(values[n]) for n in names}}, z
    first, zf = fit("the start profile", prob.z0.copy())
    middle = prob.z0.copy()
    for i, f in enumerate(prob.free):
        if f.name in values and f.name != "V_bat":  # V_bat starts at the readings
            middle[i] = 0.5
    fits = [first, fit("the middle of the ranges", middle)[0]]
    for frac in (0.25, 0.5, 0.75):
        fits.append(fit(f"{frac:g} of the way", zt + frac * (zf - zt))[0])
    fits.append(fit("the truth", zt)[0])
    per = (prob.residuals(zf[None, :], delay)[0].reshape(run.n, -1) ** 2).sum(axis=1)
    half = float(np.searchsorted(np.cumsum(per) / per.sum(), 0.5) * run.dt)
    return {"truth_cost": cost(zt), "half_cost_s": half, "fits": fits}


if __name__ == "__main__":
    from bench.provenance import announce
    announce()
    sys.exit(main())
