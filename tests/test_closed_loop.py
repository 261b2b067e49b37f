"""The closed loop: the compiled form equals the Python-stepped one, batches equal single runs
(with a plant, camera and batteries per rollout), the fixed step is accurate, disturbances, and
the wiring every user shares (feedforward, mixing, stopped motors after a fall)."""

import math

import numpy as np
import pytest

from controllers import registry
from controllers.closed_loop import (
    ClosedLoop,
    LinearController,
    reference_rollout,
    rollout,
    rollout_batch,
)
from controllers.steptest import thesis_references
from rada_model import dynamics as dyn
from rada_model import simulator as sim
from rada_model.names import Actuator, Input, Output, State

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure


@pytest.fixture(scope="module")
def lqg_runtime(params):
    return registry.build("lqg", params)


def python_loop(params, rt, refs, camera, seed, config=sim.SimConfig(), plant=None):
    loop = ClosedLoop(rt, sim.Simulator(plant or params, config, camera, seed))
    samples = [loop.step(refs[k]) for k in range(refs.shape[0])]
    return (np.array([s.y for s in samples]), np.array([s.state for s in samples]),
            np.array([s.U for s in samples]))


NOISY = sim.CameraConfig(noise_std=sim.CAMERA_NOISE_TYPICAL, delay=1)


def test_compiled_loop_equals_python_stepping(params, lqg_runtime):
    refs = thesis_references("y")[:600]
    r = rollout(params, LinearController.of(lqg_runtime), refs, camera=NOISY, seed=4)
    ys, states, _ = python_loop(params, lqg_runtime, refs, NOISY, 4)
    assert r.status == "ok"
    assert np.allclose(r.y, ys, rtol=0, atol=1e-11)
    assert np.allclose(r.states, states, rtol=0, atol=1e-11)


def test_read_only_inputs_run_the_kernels_compiled_for_writable_ones(params, lqg_runtime):
    """Read-only references and batteries (a published sample's arrays, a broadcast view) are
    another argument type to numba, which would compile the kernels once more for them (5-10 s
    at a cold start): the loop's entry points hand the kernels writable copies instead."""
    from controllers import closed_loop as cl
    c = LinearController.of(lqg_runtime)
    refs = thesis_references("x")[:50]
    frozen = refs.copy()
    frozen.setflags(write=False)
    volts = np.broadcast_to(np.array([params.V_quad, params.V_bat]), (50, 2))  # read-only
    assert not (frozen.flags.writeable or volts.flags.writeable)
    a = rollout(params, c, refs)
    b = rollout(params, c, frozen, batteries=volts)
    m = rollout_batch(params, c, refs, n=1)
    n = rollout_batch(params, c, frozen, n=1, batteries=np.array([params.V_quad, params.V_bat]))
    assert np.array_equal(a.y, b.y) and np.array_equal(m.y[0], n.y[0])
    assert np.allclose(a.y, m.y[0], rtol=0, atol=1e-12)
    many = rollout_batch(params, c, frozen, n=dyn.LANES + 1, batteries=volts[0])  # the threads'
    assert np.array_equal(many.y[dyn.LANES], a.y)
    assert len(cl._closed_loop_lanes.signatures) == 1, cl._closed_loop_lanes.signatures
    assert len(cl._closed_loop_batch.signatures) == 1, cl._closed_loop_batch.signatures


def test_runs_are_seeded_and_deterministic(params, lqg_runtime):
    refs = thesis_references("x")[:300]
    c = LinearController.of(lqg_runtime)
    a = rollout(params, c, refs, camera=NOISY, seed=7)
    b = rollout(params, c, refs, camera=NOISY, seed=7)
    d = rollout(params, c, refs, camera=NOISY, seed=8)
    assert np.array_equal(a.states, b.states)
    assert not np.array_equal(a.y, d.y)


def test_batch_equals_single_rollouts(params, lqg_runtime):
    refs = thesis_references("x")[:400]
    c = LinearController.of(lqg_runtime)
    plist = [params.replace(x_cm=0.004 * i) for i in range(5)]
    b = rollout_batch(plist, c, refs)
    for i, p in enumerate(plist):
        r = rollout(p, c, refs)
        assert b.status[i] == r.status == "ok"
        assert np.array_equal(b.y[i], r.y)
        assert np.array_equal(b.u[i], r.u)
    assert not np.array_equal(b.y[0], b.y[4])  # the offsets did change the runs


def test_a_rollout_flies_the_same_in_any_block_of_lanes(params, lqg_runtime):
    """A batch flies its rollouts side by side in blocks of ``dyn.LANES``: each one's result
    is what it gives alone, to the bit, whatever block and lane it lands in and whoever its
    neighbours are: here robots, cameras (delays, noise, lost packets) and batteries apart,
    one that falls at its third period beside them, and a last block left partly empty."""
    refs = thesis_references("x")[:400]
    c = LinearController.of(lqg_runtime)
    n = 2 * dyn.LANES - 1
    robots = [params.replace(V_bat=7.0 + 0.1 * i, x_cm=0.002 * (i - 3)) for i in range(n)]
    cams = [sim.CameraConfig(noise_std=sim.CAMERA_NOISE_TYPICAL, delay=i % 3,
                             loss=0.2 if i % 2 else 0.0, burst=3.0) for i in range(n)]
    s0 = np.stack([dyn.equilibrium_state(p) for p in robots])
    s0[2, State.PHI], s0[2, State.PHIDOT] = math.radians(29.0), 2.0  # past 30 deg at once
    sag = np.linspace(1.0, 0.97, refs.shape[0])[:, None]
    bat = np.stack([np.array([p.V_quad, p.V_bat]) * sag for p in robots])  # (n, periods, 2)
    whole = rollout_batch(robots, c, refs, states0=s0, camera=cams, seed=11, batteries=bat)
    assert whole.status[2] == "fallen" and whole.periods[2] <= 3, whole.periods[2]
    assert [st for i, st in enumerate(whole.status) if i != 2] == ["ok"] * (n - 1)
    backwards = rollout_batch(robots[::-1], c, refs, states0=s0[::-1], camera=cams[::-1],
                              seed=11, streams=list(range(n))[::-1], batteries=bat[::-1])
    for r in range(n):
        alone = rollout_batch([robots[r]], c, refs, states0=s0[r:r + 1], camera=[cams[r]],
                              seed=11, streams=[r], batteries=bat[r:r + 1])
        k = whole.periods[r]
        for other, i in ((alone, 0), (backwards, n - 1 - r)):
            assert other.periods[i] == k and other.status[i] == whole.status[r], r
            assert np.array_equal(other.y[i, :k], whole.y[r, :k]), r
            assert np.array_equal(other.u[i, :k], whole.u[r, :k]), r
            assert np.array_equal(other.final_states[i], whole.final_states[r]), r
            assert np.array_equal(other.final_xc[i], whole.final_xc[r]), r
    assert not np.array_equal(whole.y[0], whole.y[1])


def test_batch_rollout_r_draws_noise_stream_r(params, lqg_runtime):
    refs = thesis_references("y")[:300]
    c = LinearController.of(lqg_runtime)
    b = rollout_batch(params, c, refs, n=3, camera=NOISY, seed=5)
    for r in range(3):
        one = rollout(params, c, refs, camera=NOISY, seed=5, stream=r)
        assert np.array_equal(b.y[r], one.y)
    assert not np.array_equal(b.y[0], b.y[1])
    assert np.array_equal(b.y[0], rollout(params, c, refs, camera=NOISY, seed=5).y)


def test_indexed_references_fly_as_references_given_per_rollout(params):
    """``ref_index``: a few sequences (the two axes, one with a feedforward controller) flown
    by many rollouts equal, to the bit, the same sequences stacked one per rollout; an index
    out of range or of the wrong length is refused."""
    axes = np.stack([thesis_references("x")[:300], thesis_references("y")[:300]])
    plants = [params.replace(x_cm=0.002 * i) for i in range(4)]
    which = [1, 0, 0, 1]
    for ctrl in (registry.build("lqg", params), registry.build("lqg-pendulum-openloop", params)):
        got = rollout_batch(plants, ctrl, axes, camera=NOISY, seed=[3, 4, 5, 6],
                            ref_index=which)
        want = rollout_batch(plants, ctrl, axes[which], camera=NOISY, seed=[3, 4, 5, 6])
        assert np.array_equal(got.y, want.y) and np.array_equal(got.u, want.u)
        assert np.array_equal(got.final_states, want.final_states)
    assert not np.array_equal(got.y[0], got.y[1])  # the two axes did differ
    one = rollout_batch(params, ctrl, axes, ref_index=which)  # one plant: a rollout per index
    assert one.y.shape[0] == 4
    for bad in ([0, 1, 2, 0], [0, 1, 0], [0.0, 1.0, 0.0, 1.0]):
        with pytest.raises(ValueError, match="ref_index must hold 4 indices into the 2"):
            rollout_batch(plants, ctrl, axes, ref_index=bad)


def test_fixed_step_is_within_1e_4_rad_of_a_tight_reference(params, lqg_runtime):
    """RK4 at 2 x 5 ms against DOP853 at rtol 1e-10 over the 20 s step test with camera noise
    (which keeps the stiff yaw friction busy) and a yaw step."""
    refs = thesis_references("x")
    refs[300:, Output.PSI] = 0.3
    cam = sim.CameraConfig(noise_std=sim.CAMERA_NOISE_TYPICAL)
    c = LinearController.of(lqg_runtime)
    r = rollout(params, c, refs, camera=cam, seed=1)
    ref = reference_rollout(params, c, refs, camera=cam, seed=1)
    err = np.abs(r.states[:, [State.PHI, State.THETA, State.PSI]]
                 - ref.states[:, [State.PHI, State.THETA, State.PSI]]).max()
    assert err < 1e-4
    # and a single 10 ms step is not good enough (the check can fail)
    r1 = rollout(params, c, refs, camera=cam, seed=1, config=sim.SimConfig(substeps=1))
    err1 = np.abs(r1.states[:, [State.PHI, State.THETA, State.PSI]]
                  - ref.states[:, [State.PHI, State.THETA, State.PSI]]).max()
    assert err1 > err
    # SSPRK(4,3) with one 10 ms step: as many derivatives per period as RK4 at one step, but
    # stable on the stiff friction, and still within the bound (the batch benchmark's setting)
    r3 = rollout(params, c, refs, camera=cam, seed=1,
                     config=sim.BATCH_CONFIG)
    err3 = np.abs(r3.states[:, [State.PHI, State.THETA, State.PSI]]
                  - ref.states[:, [State.PHI, State.THETA, State.PSI]]).max()
    assert err3 < 1e-4 < err1


def test_a_push_tilts_the_mast_and_the_lqg_recovers(params, lqg_runtime):
    loop = ClosedLoop(lqg_runtime, sim.Simulator(params))
    s = loop.plant
    peak = 0.0
    for k in range(500):
        if k == 50:
            s.push("roll", 2.0, 0.1)
        loop.step(np.zeros(5))
        peak = max(peak, abs(s.state[State.PHI]))
    assert peak > math.radians(0.5)
    assert abs(s.state[State.PHI]) < 0.05 * peak
    assert abs(s.state[State.THETA]) < 0.2 * peak


def test_wheel_ovality_ripples_at_twice_the_wheel_speed(params, lqg_runtime):
    p = params.replace(wheel_ovality=0.3)
    refs = np.zeros((1000, 5))
    refs[:, Output.XDOT] = 0.35
    r = rollout(p, LinearController.of(lqg_runtime), refs)
    v = r.states[400:, State.XDOT]
    spec = np.abs(np.fft.rfft(v - v.mean()))
    f = np.fft.rfftfreq(v.size, 0.01)
    wheel_rate = 0.35 / p.r_w  # rad/s of the x-axis wheels
    expected = 2 * wheel_rate / (2 * math.pi)
    assert abs(f[np.argmax(spec[1:]) + 1] - expected) < 0.15
    plain = rollout(params, LinearController.of(lqg_runtime), refs)
    assert np.std(v) > 3 * np.std(plain.states[400:, State.XDOT])




def test_batch_takes_a_plant_camera_and_batteries_per_rollout(params, lqg_runtime):
    """N rollouts sample N robots: each equals its own single rollout and the Python-stepped
    loop on that plant, flown by the controller designed on the nominal model."""
    refs = thesis_references("x")[:400]
    plants = [params.replace(x_cm=0.003, V_bat=7.0), params.replace(mu_rx=0.15, u_dead=6000.0),
              params.replace(y_cm=-0.002, V_quad=14.0)]
    cams = [sim.CameraConfig(delay=d) for d in (0, 1, 2)]
    b = rollout_batch(plants, lqg_runtime, refs, camera=cams)
    for i, (p, cam) in enumerate(zip(plants, cams, strict=False)):
        one = rollout(p, lqg_runtime, refs, camera=cam)
        assert np.array_equal(b.y[i], one.y) and np.array_equal(b.u[i], one.u)
        ys, _, us = python_loop(params, lqg_runtime, refs, cam, 0, plant=p)
        assert np.allclose(one.y, ys, rtol=0, atol=1e-11)
        assert np.allclose(one.u, us, rtol=0, atol=1e-6)  # U in PWM units: ~1e4
    assert not np.allclose(b.y[0], b.y[1], atol=1e-6)
    # batteries per period: a sagging wheel battery slows the cart
    sag = np.column_stack([np.full(400, 14.8), np.linspace(7.4, 6.0, 400)])
    slow = rollout_batch(params, lqg_runtime, refs, n=1, batteries=sag)
    fresh = rollout_batch(params, lqg_runtime, refs, n=1)
    assert not np.array_equal(slow.y, fresh.y)
    with pytest.raises(ValueError, match="batteries"):
        rollout_batch(params, lqg_runtime, refs, n=2, batteries=np.ones((7, 2)))
    with pytest.raises(ValueError, match="cameras"):
        rollout_batch(params, lqg_runtime, refs, n=2, camera=cams)


def test_open_loop_feedforward_is_carried_by_the_controller(params):
    """The compiled loop and the Python loop run chapter 7.2.1's open-loop cart alike, and the
    wheels of the moving axis get +-26880 after mixing."""
    ctrl = registry.build("lqg-pendulum-openloop", params)
    refs = thesis_references("x")[:300]
    r = rollout(params, ctrl, refs)
    ys, _, us = python_loop(params, ctrl, refs, sim.CameraConfig(), 0)
    assert np.allclose(r.y, ys, rtol=0, atol=1e-11) and np.allclose(r.u, us, atol=1e-6)
    loop = ClosedLoop(ctrl, sim.Simulator(params))
    moving = [loop.step(refs[k]) for k in range(200)][150]
    # eq. 3.37 at the measured yaw (~0): uw1 = -u_psi - (u_x + 6656), uw3 = -u_psi + (...)
    assert moving.motors[4] + moving.U[Input.PSI] == pytest.approx(-26880.0, abs=30.0)
    assert moving.motors[6] + moving.U[Input.PSI] == pytest.approx(26880.0, abs=30.0)



def test_a_fallen_mast_stops_the_motors(params, lqg_runtime):
    s0 = dyn.equilibrium_state(params)
    s0[State.THETA] = math.radians(40)  # beyond the fall limit: fallen at the first step
    loop = ClosedLoop(lqg_runtime, sim.Simulator(params, state0=s0))
    first = loop.step(np.zeros(5))
    assert np.any(first.motors != 0.0)  # the first period still ran the controller
    assert not loop.ok and loop.plant.status == "fallen"
    after = loop.step(np.zeros(5))
    assert np.all(after.motors == 0.0) and np.all(after.U == 0.0) and after.status == "fallen"


@pytest.mark.parametrize("first, then", [("pid", "lqg"), ("lqg", "pid")])
def test_a_swap_at_a_yaw_continues_the_wheel_commands(params, first, then):
    # at yaw 0.62 rad the two mixings differ (eq. 5.1 against eq. 3.37): handing the running U
    # over untranslated jumped the wheels by ~16 000 PWM; the swap continues them (the next
    # period differs by that period's motion only)
    loop = ClosedLoop(registry.build(first, params), sim.Simulator(params))
    refs = np.zeros(5)
    refs[Output.XDOT], refs[Output.PSI] = 0.2, 0.62
    for _ in range(300):
        last = loop.step(refs)
    assert abs(loop.plant.y[Output.PSI] - 0.62) < 0.05
    loop.swap(registry.build(then, params), refs)
    nxt = loop.step(refs)
    assert np.abs(nxt.motors[Actuator.UW1:] - last.motors[Actuator.UW1:]).max() < 50.0
    assert np.abs(nxt.motors[:Actuator.UW1] - last.motors[:Actuator.UW1]).max() < 50.0
