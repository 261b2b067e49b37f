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

``--split`` measures instead where a period's time goes, in CPU nanoseconds per rollout and
period of a batch of ``--batch`` step tests (default 200; the LQG, camera noise and a delay of
one period), for the sweep's RK4 at 2 x 5 ms and the batch's SSPRK(4,3) at one 10 ms step: the
loop itself (``rollout_batch``), its plant alone (the loop's mixing and
``dynamics.plant_period_lanes``, blocks of rollouts side by side as the loop flies them,
replaying the commands the loop gave) and its camera alone (the noise draws and
``simulator.camera_sample``); the controller's update and the rest are the
difference. Each part is the loop's own functions, so the split follows the loop as it
changes. Against them: the floating-point work of a period (``FLOPS``, counted from the code:
``docs/measurements.md``) and the time of its sines, cosines and exponentials alone (a
compiled loop of independent calls).

    python bench/sim_speed.py [--json] [--batch N] [--repeat K]
    python bench/sim_speed.py --split [--json] [--batch 200] [--repeat 5]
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


# Floating-point operations counted from the code (docs/measurements.md): the derivative
# (dynamics.deriv with the body's accelerations) is about 550 additions and multiplications, 6
# sines and cosines and up to 3 exponentials; the integrators combine the stages (RK4: 234 per
# step, SSPRK(4,3): about 200); the LQG's update is a 23 x 18 matrix-vector product (828).
FLOPS = {"rk4 x2": {"plant": 2 * (4 * 550 + 234), "transcendental": 2 * 4 * 9},
         "ssprk43 x1": {"plant": 4 * 550 + 200, "transcendental": 4 * 9},
         "controller": 23 * 18 * 2 + 5, "rest": 40}


def split(n: int, repeat: int) -> dict:
    """CPU ns per rollout-period of a batch: the loop itself (``rollout_batch``), and beside it
    its plant and its camera alone, each the loop's own functions run on what the loop did."""
    from numba import njit, prange

    from controllers import closed_loop as cl
    from controllers import registry
    from controllers.steptest import thesis_references
    from rada_model import dynamics as dyn
    from rada_model import noise as nz
    from rada_model import simulator as sim
    from rada_model.names import N_ACT, Actuator, Output
    from rada_model.parameter_sets import parameter_set

    @njit(parallel=True)
    def plant(S0, pk, U, Y, refs, yaw, u_nom, offset, bat, dt, nsub, method, out):
        # the loop's mixing and plant (blocks of LANES side by side) on the loop's own commands
        # and measured yaw
        L, n = dyn.LANES, S0.shape[0]
        for b in prange((n + L - 1) // L):
            B, aux = np.zeros(dyn.BLOCK_SIZE), np.zeros((L, dyn.N_AUX))
            sc, a = np.zeros((L, dyn.LANE_SCRATCH)), np.zeros(N_ACT)
            for lane in range(L):
                dyn.lane_set(B, dyn.Row.S, lane, S0[min(b * L + lane, n - 1)])
                dyn.lane_set(B, dyn.Row.P, lane, pk)
            a[Actuator.V_QUAD], a[Actuator.V_BAT] = bat[0], bat[1]
            for k in range(U.shape[1]):
                for lane in range(L):
                    r = min(b * L + lane, n - 1)
                    cl.mix_into(U[r, k], Y[r, k, Output.PSI], yaw, u_nom, offset,
                                refs[k, Output.XDOT], refs[k, Output.YDOT], a)
                    dyn.lane_set(B, dyn.Row.A, lane, a)
                dyn.plant_period_lanes(B, aux, dt, nsub, method, sc)
            out[b * L] = B[dyn.Row.S * L]

    @njit(parallel=True)
    def camera(S0, pk, std, RNG, delay, dt, periods, out):
        # the loop's noise draws and camera sample, on the state at rest
        for r in prange(S0.shape[0]):
            s, aux, sv = S0[r].copy(), np.zeros(dyn.N_AUX), np.zeros(S0.shape[1])
            noise, y = np.zeros(sim.N_CAM), np.zeros(sim.N_MEAS)
            cam, buf = sim.new_camera_state(dt), np.zeros((delay + 1, sim.N_CAM))
            rng = RNG[r]
            for _ in range(periods):
                rng = nz.scaled_normals(rng, std, noise)
                sim.camera_sample(dyn.seen(s, aux, pk, sv), noise, cam, buf, y)
            out[r] = y[0]

    @njit
    def libm(n, x0):  # independent calls, as a derivative's: the throughput of sin, cos, exp
        acc, x = 0.0, x0
        for _ in range(n):
            x = x * 0.9999 + 1e-4
            acc += np.sin(x) + np.cos(x) + np.exp(-x)
        return acc

    p = parameter_set()
    lc = cl.LinearController.of(registry.build("lqg", p, role="scenario"))
    refs = thesis_references("x")
    periods = refs.shape[0]
    std = np.asarray(sim.CAMERA_NOISE_TYPICAL, dtype=float)
    cam_cfg = sim.CameraConfig(noise_std=sim.CAMERA_NOISE_TYPICAL, delay=1)
    S0 = np.stack([dyn.equilibrium_state(p)] * n)
    RNG = np.array([nz.stream_state(0, r) for r in range(n)], dtype=np.uint64)
    out = {}
    for cfg in (sim.SimConfig(), sim.BATCH_CONFIG):
        pk, res = dyn.pack(p), np.zeros(n)
        bat = np.array([p.V_quad, p.V_bat])
        code = dyn.method_code(cfg.integrator)
        best = {"loop": np.inf, "plant": np.inf, "camera": np.inf}
        for _ in range(max(1, repeat) + 1):  # the first compiles
            c0 = time.process_time()
            b = cl.rollout_batch([p] * n, lc, refs, config=cfg, camera=cam_cfg, seed=0)
            best["loop"] = min(best["loop"], time.process_time() - c0)
            assert (b.periods == periods).all()
            U, Y = np.ascontiguousarray(b.u), np.ascontiguousarray(b.y)
            c0 = time.process_time()
            plant(S0, pk, U, Y, refs, lc.mixer.mode == cl.Mixing.YAW, lc.mixer.u_nom,
                  lc.mixer.sign_offset, bat, cfg.dt, cfg.substeps, code, res)
            best["plant"] = min(best["plant"], time.process_time() - c0)
            c0 = time.process_time()
            camera(S0, pk, std, RNG, 1, cfg.dt, periods, res)
            best["camera"] = min(best["camera"], time.process_time() - c0)
        ns = {k: v / (n * periods) * 1e9 for k, v in best.items()}
        key = f"{cfg.integrator} x{cfg.substeps}"
        out[key] = {"loop_ns": ns["loop"], "plant_ns": ns["plant"], "camera_ns": ns["camera"],
                    "controller_and_rest_ns": ns["loop"] - ns["plant"] - ns["camera"],
                    "flops": FLOPS[key]["plant"] + FLOPS["controller"] + FLOPS["rest"],
                    "transcendentals": FLOPS[key]["transcendental"] + 2}
    libm(10, 0.1)
    m = 2_000_000
    c0 = time.process_time()
    libm(m, 0.1)
    call_ns = (time.process_time() - c0) / (3 * m) * 1e9
    for r in out.values():
        r["libm_call_ns"] = call_ns
        r["libm_ns"] = call_ns * r["transcendentals"]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--batch", type=int, default=None,
                    help="rollouts of a batch (default 1000; with --split 200)")
    ap.add_argument("--repeat", type=int, default=3, help="batch runs; the best counts")
    ap.add_argument("--anchor-seconds", type=float, default=2.0,
                    help="simulated seconds for the (slow) python-control anchor")
    ap.add_argument("--split", action="store_true",
                    help="where a period's time goes, instead of the speeds")
    args = ap.parse_args()
    if args.batch is not None and args.batch < 1:
        ap.error(f"--batch must be at least 1, got {args.batch}")
    if args.split:
        n = args.batch or 200
        res = split(n, args.repeat)
        if args.json:
            print(json.dumps({"rollouts": n, **res}))
            return 0
        print(f"CPU ns per rollout and period, batch of {n} (best of {args.repeat})")
        for key, r in res.items():
            print(f"{key:<11}: loop {r['loop_ns']:6.0f} = plant {r['plant_ns']:5.0f} + "
                  f"camera {r['camera_ns']:3.0f} + controller and the rest "
                  f"{r['controller_and_rest_ns']:4.0f}; {r['flops']} flops and "
                  f"{r['transcendentals']} "
                  f"sin/cos/exp a period: {r['flops'] / r['loop_ns']:.2f} flops per ns; the "
                  f"sin/cos/exp alone {r['libm_ns']:.0f} ns ({r['libm_call_ns']:.1f} ns a call)")
        return 0

    args.batch = args.batch or 1000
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
    batch_cfg = sim.BATCH_CONFIG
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
