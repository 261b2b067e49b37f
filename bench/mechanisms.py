"""Which candidate mechanism lets the model predict the real robot: judged by cross-prediction.

For the start profile alone, and for it with each candidate mechanism of the compiled plant
switched on (``docs/profiles.md``, "Mechanisms"), the uncertain parameters and the
mechanism's strength are fitted to one controller's real-robot figures
(``static/targets/thesis-real-robot.toml``: the PID set's, section 5.5.2, or the full LQG's,
section 6.3), and the fitted profile predicts the other controller's figures
(``controllers.calibrate.cross_predict``, the same as ``rada calibrate --targets``). The
error (the mean relative error of the predicted figures) sits beside the ideal model's on the
same figures: a mechanism is evidence only where it predicts better than the ideal model,
fitted both ways. A mechanism given as an integer (the camera's velocity span) is searched
over its values on the fitted controller's figures, as the camera delay is.

    python bench/mechanisms.py [--only NAME,...] [--axes x|xy] [--quick] [--json]

``--quick`` fits from the start only with few evaluations (a smoke test of the script, not
figures to quote). Each candidate costs two targets fits.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app import runtime

runtime.setup()  # this benchmark's process set-up, before numpy loads

START = "static/targets/reality-start.toml"
BASE_FREE = ("V_bat", "V_quad", "u_dead", "mu_rx", "mu_ry")
"""What every candidate fits (the start's uncertain parameters the figures see; the
centre-of-mass offsets they do not, ``docs/reality.md``)."""
CANDIDATES = {
    "none": None,
    "wheel_slew": "wheel_slew",
    "wheel_traction": "wheel_traction",
    "wheel_lag": "wheel_lag",
    "propeller_lag": "propeller_lag",
    "propeller_tau": "tau",
    "mast_flex_hz": "mast_flex_hz",
    "velocity_samples": "span",
}
"""Each candidate: the parameter freed, over its physically defensible range
(``controllers.calibrate.BOUNDS``; ``docs/profiles.md`` says why), ``None`` for the start
alone, ``"span"`` for the velocity span (searched)."""
WEAK_HIGH = ("wheel_slew", "wheel_traction", "mast_flex_hz")
"""Mechanisms weakest at the top of their range (a fast slew, a firm grip, a stiff mast): a
fit starts there, at the model nearest the thesis's; the lags start at their smallest."""
SPANS = (1, 2, 4)
DELAYS = (0, 1, 2)
"""The camera delays searched (the start's, 1, and either side)."""


def run(name, spec, targets, design, start, ideal, fit_kw):
    from controllers.calibrate import cross_predict
    free = list(BASE_FREE) + ["delay"]
    if spec == "span":
        best = None
        for span in SPANS:
            s = start.replace(camera=dataclasses.replace(start.camera, velocity_span=span))
            cp = cross_predict(targets, design, s, ideal, free, **fit_kw)
            for fold in cp["folds"]:
                fold["velocity_samples"] = span
            if best is None:
                best = cp
            else:  # per fold, the span that fits its own figures best
                best["folds"] = [f if f["fit_error"] <= b["fit_error"] else b
                                 for f, b in zip(cp["folds"], best["folds"], strict=False)]
        import numpy as np
        best["error"] = float(np.mean([f["error"] for f in best["folds"]]))
        best["ideal_error"] = float(np.mean([f["ideal_error"] for f in best["folds"]]))
        best["better_than_ideal"] = best["error"] < best["ideal_error"]
        return best
    if spec is not None:
        from controllers.calibrate import BOUNDS
        name, (lo, hi) = spec, BOUNDS[spec]
        free.append((name, lo, hi))
        if name in WEAK_HIGH or getattr(start.params, name) == 0.0:  # start at its weakest
            weak = hi if name in WEAK_HIGH else lo
            start = start.replace(params=start.params.replace(**{name: weak}))
    return cross_predict(targets, design, start, ideal, free, **fit_kw)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", help="candidates to run, comma-separated (default all)")
    ap.add_argument("--axes", choices=("x", "xy"), default="xy",
                    help="the figures' axes (default both, as rada calibrate fits them)")
    ap.add_argument("--quick", action="store_true", help="a smoke test: few evaluations")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    names = list(CANDIDATES) if not args.only else args.only.split(",")
    for n in names:
        if n not in CANDIDATES:
            ap.error(f"unknown candidate {n!r}; choose from {', '.join(CANDIDATES)}")

    from controllers.targets import Targets, thesis_real_robot
    from rada_model.parameter_sets import parameter_set
    from rada_model.profiles import load_profile
    t = thesis_real_robot()
    if args.axes == "x":
        t = Targets({c: {"x": v["x"]} for c, v in t.values.items()}, t.sections, t.source)
    design = parameter_set("table-4.5")
    root = Path(__file__).resolve().parent.parent
    start, ideal = load_profile(root / START), load_profile("ideal")
    fit_kw = (dict(starts=1, max_nfev=6, delays=(1,)) if args.quick
              else dict(starts=1, max_nfev=30, delays=DELAYS))
    rows = {}
    for n in names:
        t0 = time.perf_counter()
        cp = run(n, CANDIDATES[n], t, design, start, ideal, fit_kw)
        cp["seconds"] = time.perf_counter() - t0
        rows[n] = cp
        if not args.json:
            folds = "  ".join(f"on {f['fitted_on']}: fit {f['fit_error']:.3f}, predicts "
                              f"{f['error']:.3f} (ideal {f['ideal_error']:.3f})"
                              for f in cp["folds"])
            print(f"{n:<18} mean {cp['error']:.3f} (ideal {cp['ideal_error']:.3f})  {folds}  "
                  f"[{cp['seconds']:.0f} s]", flush=True)
    if args.json:
        print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
