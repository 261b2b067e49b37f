"""Controller design speed: the full 13-state LQG of eq. 6.21 from the linearised model.

Times ``controllers.lqg.design_lqg`` (ZOH discretisation, PBH checks, two Riccati equations,
the controller matrices, closed-loop poles) on the cached linearisation, as a slider redesign
does, and the subsystem designs, and the margins the console computes after each swap
(``controllers.margins.analyse``: every input's loop, the Bode data, the poles). Anchor in the
same run: one bare ``scipy.linalg.solve_discrete_are`` on the same augmented 13-state plant (the
irreducible core).
OPENBLAS_NUM_THREADS=1 is set before numpy loads (``app.runtime.setup``).

    python bench/design_speed.py [--json] [--n 200]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app import runtime

runtime.setup()  # this benchmark's process set-up, before numpy loads

import numpy as np


def timed(fn, n):
    fn()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)) * 1e3, float(np.percentile(ts, 95)) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--n", type=int, default=200)
    args = ap.parse_args()
    import scipy.linalg

    from controllers import lqg
    from rada_model.linearize import linearize
    from rada_model.parameter_sets import parameter_set
    p = parameter_set()
    out = {}
    for name, sub in (("lqg", "full"), ("lqg-pendulum", "pendulum"), ("lqg-bot", "bot")):
        lm = linearize(p, sub)
        w = lqg.weights_for(lm, controller=name)
        out[name] = timed(lambda lm=lm, w=w, name=name: lqg.design_lqg(lm, w, name=name), args.n)
    lm = linearize(p)
    d = lqg.design_lqg(lm, lqg.weights_for(lm))
    A = np.block([[d.A_d, np.zeros((8, 5))], [-d.Ts * lm.C, np.eye(5)]])
    B = np.vstack([d.G_B * d.B_d, np.zeros((5, 5))])
    Q = scipy.linalg.block_diag(d.weights.Q_x, d.weights.Q_I)
    anchor = timed(lambda: scipy.linalg.solve_discrete_are(A, B, Q, d.weights.Q_u), args.n)
    lin = timed(lambda: linearize(p), max(10, args.n // 10))
    # the margins the console computes after each swap (controllers.margins, Margins folder)
    from controllers import registry
    from controllers.margins import analyse
    from rada_model.names import INPUT_NAMES
    plant = lqg.prepare(lm)
    runtimes = {name: registry.build(name, p, role="console") for name in ("lqg", "pid")}
    margins = {name: timed(lambda rt=rt: analyse(
        plant.A_d, plant.B_d, lm.C, rt.state_space(), rt.Ts, INPUT_NAMES),
        max(5, args.n // 20)) for name, rt in runtimes.items()}
    res = {"lqg_ms_median": out["lqg"][0], "lqg_ms_p95": out["lqg"][1],
           "pendulum_ms_median": out["lqg-pendulum"][0], "bot_ms_median": out["lqg-bot"][0],
           "anchor_dare_ms_median": anchor[0], "ratio_to_anchor": out["lqg"][0] / anchor[0],
           "linearize_ms_median": lin[0], "margins_lqg_ms_median": margins["lqg"][0],
           "margins_pid_ms_median": margins["pid"][0],
           "margins_lqg_ratio_to_design": margins["lqg"][0] / out["lqg"][0]}
    if args.json:
        print(json.dumps(res))
    else:
        print(f"full LQG (13 states) : {out['lqg'][0]:6.2f} ms median, {out['lqg'][1]:6.2f} p95")
        print(f"pendulum LQG (6)     : {out['lqg-pendulum'][0]:6.2f} ms median")
        print(f"bot LQG (7)          : {out['lqg-bot'][0]:6.2f} ms median")
        print(f"anchor: one DARE     : {anchor[0]:6.2f} ms median "
              f"(design = {res['ratio_to_anchor']:.1f} x anchor)")
        print(f"linearisation        : {lin[0]:6.2f} ms median (cached for slider redesigns)")
        print(f"margins, LQG         : {margins['lqg'][0]:6.2f} ms median "
              f"({res['margins_lqg_ratio_to_design']:.1f} x its design; after the swap)")
        print(f"margins, PID         : {margins['pid'][0]:6.2f} ms median")
    return 0


if __name__ == "__main__":
    from bench.provenance import announce
    announce()
    sys.exit(main())
