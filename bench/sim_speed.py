"""Simulator speed: a 20 s closed-loop rollout of the full model against python-control.

The rollout: the thesis's step test on the x axis (0 -> 0.35 -> 0 m/s) plus a yaw step, the full
nonlinear model (motor dynamics, friction, saturation, dead zone) under the full LQG at 100 Hz,
camera noise on. Timings in the same run:

* ``single_rtf``: one compiled rollout (``rada_model.simulator.rollout``), real-time factor;
* ``anchor_rtf``: python-control's ``input_output_response`` on the same model
  (``control.nlsys`` around ``rada_model.dynamics.derivative``) and the same controller, one call
  per 10 ms zero-order-hold period (python-control cannot mix the continuous plant with the
  discrete controller in one interconnection);
* ``batch_rtf``: 1000 rollouts at once (``rollout_batch``, all cores), aggregate simulated
  seconds per wall second, each with its own centre-of-mass offset (a Monte Carlo sweep) and its
  own camera-noise stream, drawn inside the compiled loop. The batch integrates with SSPRK(4,3),
  one 10 ms step per period (four derivatives, against RK4's eight at 2 x 5 ms): the step that
  keeps the trajectory within 1e-4 rad. The best of ``--repeat`` runs counts (the machine is
  shared and noisy); the median is printed too.
* ``plants_rtf``: the same batch with a different robot per rollout, as a Monte Carlo sweep
  samples them (``static/uncertainty/thesis.toml``'s spreads): wheel battery, propeller battery,
  wheel motor constants and rolling resistances between Tables 4.5 and 4.6, centre-of-mass
  offsets, and a camera delay of 0-2 periods per rollout. Goal: >= 20000 x aggregate.

Each batch row also gives ``*_cpu_rtf``: simulated seconds per CPU second of the process (all
threads); on an idle machine the wall figure approaches it times the cores (the machine this
runs on is shared, so the wall figure can be a fraction of that).

Accuracy: each fixed-step setting's trajectory against a DOP853 integration at rtol 1e-10
(``reference_rollout``): largest roll/pitch/yaw difference in rad.

    python bench/sim_speed.py [--json] [--batch N] [--repeat K]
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

import numpy as np


def sample_robots(p, n: int, cam):
    """``n`` robots and cameras spread as ``static/uncertainty/thesis.toml`` spreads them."""
    from rada_model.simulator import CameraConfig
    rng = np.random.default_rng(1)
    plants = []
    for _ in range(n):
        k = float(rng.uniform(124.6165, 127.6347))
        plants.append(p.replace(
            V_bat=float(rng.uniform(6.8, 8.2)), V_quad=float(rng.uniform(14.0, 16.4)),
            K_Vw=k, K_Qw=k, mu_rx=float(rng.uniform(0.1014, 0.1562)),
            mu_ry=float(rng.uniform(0.1014, 0.1765)), mu_rpsi=float(rng.uniform(0.1014, 0.1663)),
            x_cm=float(rng.normal(0.0, 0.003)), y_cm=float(rng.normal(0.0, 0.003))))
    cams = [CameraConfig(noise_std=cam.noise_std, delay=int(d)) for d in rng.integers(0, 3, n)]
    return plants, cams


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3, help="batch runs; the best counts")
    ap.add_argument("--anchor-seconds", type=float, default=2.0,
                    help="simulated seconds for the (slow) python-control anchor")
    args = ap.parse_args()

    import control

    from controllers import closed_loop as cl
    from controllers import registry
    from controllers.steptest import thesis_references
    from rada_model import dynamics as dyn
    from rada_model import simulator as sim
    from rada_model.names import N_ACT, N_STATE, Output, State
    from rada_model.parameter_sets import parameter_set

    p = parameter_set()
    runtime = registry.build("lqg", p)
    ctrl = cl.LinearController.of(runtime)
    refs = thesis_references("x")
    refs[300:, Output.PSI] = 0.3
    cam = sim.CameraConfig(noise_std=sim.CAMERA_NOISE_TYPICAL)
    cfg = sim.SimConfig()
    batch_cfg = sim.SimConfig(integrator="ssprk43", substeps=1)
    t_sim = refs.shape[0] * cfg.dt

    t0 = time.perf_counter()
    cl.rollout(p, ctrl, refs[:10], camera=cam)  # compile (cached after the first run)
    compile_s = time.perf_counter() - t0
    best = np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        r = cl.rollout(p, ctrl, refs, camera=cam, seed=1)
        best = min(best, time.perf_counter() - t0)
    single_rtf = t_sim / best

    ref = cl.reference_rollout(p, ctrl, refs, camera=cam, seed=1)
    idx = [State.PHI, State.THETA, State.PSI]
    accuracy = float(np.abs(r.states[:, idx] - ref.states[:, idx]).max())
    rb = cl.rollout(p, ctrl, refs, camera=cam, seed=1, config=batch_cfg)
    batch_accuracy = float(np.abs(rb.states[:, idx] - ref.states[:, idx]).max())

    # Anchor: python-control on the same model and controller.
    plant = control.nlsys(lambda t, x, u, prm: dyn.derivative(t, x, u, p), None,
                          states=N_STATE, inputs=N_ACT, outputs=N_STATE, name="rada")
    n_anchor = round(args.anchor_seconds / cfg.dt)
    Ac, Bc, Cc, Dc = ctrl.arrays()
    s = dyn.equilibrium_state(p)
    xc = np.zeros(Ac.shape[0])
    a = dyn.nominal_input(p)
    cam_state, buf, m = sim.new_camera_state(cfg.dt), np.zeros((1, 5)), np.zeros(sim.N_MEAS)
    noise = np.random.default_rng(1).standard_normal((n_anchor + 1, 5)) * cam.noise_std
    sim.camera_sample(s, noise[0], cam_state, buf, m)
    t0 = time.perf_counter()
    for k in range(n_anchor):
        v = np.concatenate([refs[k], m[:5]])
        Uc = Cc @ xc + Dc @ v
        xc = Ac @ xc + Bc @ v
        a[:8] = runtime.mixer(Uc, m[:5], refs[k])
        resp = control.input_output_response(plant, [k * cfg.dt, (k + 1) * cfg.dt],
                                             np.tile(a[:, None], (1, 2)), s)
        s = resp.states[:, -1].copy()
        sim.camera_sample(s, noise[k + 1], cam_state, buf, m)
    anchor_rtf = n_anchor * cfg.dt / (time.perf_counter() - t0)

    # Batch: N rollouts with different centre-of-mass offsets.
    rng = np.random.default_rng(0)
    plist = [p.replace(x_cm=float(dx), y_cm=float(dy))
             for dx, dy in rng.uniform(-0.01, 0.01, (args.batch, 2))]
    cl.rollout_batch(plist[:4], ctrl, refs[:10], camera=cam, config=batch_cfg)  # compile
    runs, cpu = [], []
    for _ in range(max(1, args.repeat)):
        t0, c0 = time.perf_counter(), time.process_time()
        b = cl.rollout_batch(plist, ctrl, refs, camera=cam, seed=2, config=batch_cfg)
        runs.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        fallen = sum(st != "ok" for st in b.status)
        del b  # free the outputs before the next run
    batch_s = min(runs)
    batch_rtf = args.batch * t_sim / batch_s
    batch_median_rtf = args.batch * t_sim / float(np.median(runs))
    batch_cpu_rtf = args.batch * t_sim / min(cpu)

    # Per-plant batch: N different robots and camera delays.
    plants, cams = sample_robots(p, args.batch, cam)
    plant_runs, plant_cpu = [], []
    for _ in range(max(1, args.repeat)):
        t0, c0 = time.perf_counter(), time.process_time()
        b = cl.rollout_batch(plants, ctrl, refs, camera=cams, seed=3, config=batch_cfg)
        plant_runs.append(time.perf_counter() - t0)
        plant_cpu.append(time.process_time() - c0)
        plants_fallen = sum(st != "ok" for st in b.status)
        del b
    plants_rtf = args.batch * t_sim / min(plant_runs)
    plants_cpu_rtf = args.batch * t_sim / min(plant_cpu)

    out = {"single_rtf": single_rtf, "anchor_rtf": anchor_rtf, "batch_rtf": batch_rtf,
           "single_vs_anchor": single_rtf / anchor_rtf, "batch_n": args.batch,
           "batch_median_rtf": batch_median_rtf, "batch_runs_s": runs,
           "batch_not_ok": fallen, "batch_cpu_rtf": batch_cpu_rtf, "plants_rtf": plants_rtf,
           "plants_cpu_rtf": plants_cpu_rtf, "plants_runs_s": plant_runs,
           "plants_not_ok": plants_fallen, "accuracy_rad": accuracy,
           "batch_accuracy_rad": batch_accuracy,
           "integrator": f"{cfg.integrator} x{cfg.substeps} per {cfg.dt * 1e3:g} ms",
           "batch_integrator": (f"{batch_cfg.integrator} x{batch_cfg.substeps} per "
                                f"{batch_cfg.dt * 1e3:g} ms"),
           "compile_s": compile_s, "cores": os.cpu_count()}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"single rollout : {single_rtf:10.0f} x real time  (20 s in {best * 1e3:.1f} ms)")
        print(f"python-control : {anchor_rtf:10.2f} x real time  (anchor, same model and "
              f"controller, {args.anchor_seconds:g} s)")
        print(f"ratio          : {single_rtf / anchor_rtf:10.0f}")
        print(f"batch of {args.batch:<5} : {batch_rtf:10.0f} x real time aggregate "
              f"(best of {len(runs)}: {batch_s:.2f} s wall; median {batch_median_rtf:.0f} x; "
              f"{fallen} not ok; {batch_cpu_rtf:.0f} x per CPU second)")
        print(f"{f'{args.batch} robots':<15}: {plants_rtf:10.0f} x real time aggregate, a plant "
              f"and camera delay per rollout (best of {len(plant_runs)}: {min(plant_runs):.2f} s "
              f"wall; {plants_fallen} not ok; {plants_cpu_rtf:.0f} x per CPU second; "
              f"goal 20000 x)")
        print(f"accuracy       : {accuracy:.2e} rad against DOP853 rtol 1e-10 "
              f"(single: {out['integrator']})")
        print(f"                 {batch_accuracy:.2e} rad (batch: {out['batch_integrator']})")
        print(f"first-call JIT : {compile_s:.2f} s (cached on disk afterwards)")
    return 0


if __name__ == "__main__":
    from bench.provenance import announce
    announce()
    sys.exit(main())
