"""The lossy camera link: the channel's statistics and seeding, what each controller does with a
lost packet, the compiled loop equal to the Python-stepped one under loss, and loss 0 bit for
bit the loop of before the link existed (digests of that code's runs on this machine)."""

import dataclasses
import hashlib
import re

import numpy as np
import pytest

from controllers import registry
from controllers.camera_loss import HOLD, PREDICT_BOTH, substitution
from controllers.closed_loop import ClosedLoop, LinearController, rollout, rollout_batch
from controllers.steptest import StepScript, run_step_test, thesis_references
from rada_model import simulator as sim
from rada_model.camera_link import BLOCK, LossChannel, check_link, loss_mask
from rada_model.names import Output

pytestmark = pytest.mark.pure

NOISY = sim.CameraConfig(noise_std=sim.CAMERA_NOISE_TYPICAL, delay=1)


def test_independent_losses_have_the_rate_and_no_memory():
    m = loss_mask(0.2, None, seed=5, stream=0, periods=200_000).astype(bool)
    assert abs(m.mean() - 0.2) < 0.005
    # independent: P(lost | previous lost) = P(lost)
    assert abs(m[1:][m[:-1]].mean() - 0.2) < 0.01


@pytest.mark.parametrize("loss, burst", [(0.1, 1.0), (0.3, 4.0), (0.5, 10.0)])
def test_gilbert_elliott_has_the_rate_and_the_mean_burst(loss, burst):
    m = loss_mask(loss, burst, seed=11, stream=2, periods=400_000).astype(np.int8)
    assert abs(m.mean() - loss) < 0.03 * max(1.0, burst / 3)
    edges = np.diff(np.concatenate([[0], m, [0]]))
    lengths = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    assert abs(lengths.mean() - burst) < 0.05 * burst
    if burst == 1.0:
        assert lengths.max() == 1  # a burst of exactly one: never two losses in a row


@pytest.mark.parametrize("loss, burst", [(0.25, 3.0), (0.25, None), (0.5, 1.0)])
@pytest.mark.parametrize("periods", [1, BLOCK, 3 * BLOCK + 17])
def test_the_stepped_form_equals_the_mask(loss, burst, periods):
    """The whole-run mask (blocks compared at once, the two states in one compiled pass)
    against the channel stepped a period at a time: the same periods lost."""
    a = loss_mask(loss, burst, seed=7, stream=4, periods=periods)
    ch = LossChannel(loss, burst, seed=7, stream=4)
    b = np.array([ch.lost() for _ in range(periods)], dtype=np.uint8)
    assert a.dtype == np.uint8 and np.array_equal(a, b) and ch.lost_count == int(a.sum())


def test_the_channel_is_seeded_and_a_prefix_is_the_same():
    a = loss_mask(0.25, 3.0, seed=7, stream=4, periods=3 * BLOCK + 17)
    assert np.array_equal(a[:100], loss_mask(0.25, 3.0, 7, 4, 100))  # a prefix is the same
    assert not np.array_equal(a, loss_mask(0.25, 3.0, 8, 4, a.shape[0]))
    assert not np.array_equal(a, loss_mask(0.25, 3.0, 7, 5, a.shape[0]))
    assert not loss_mask(0.0, None, 7, 4, 1000).any()


@pytest.mark.parametrize("loss, burst, words", [
    (-0.1, None, "[0, 1)"), (1.0, None, "[0, 1)"), (float("nan"), None, "[0, 1)"),
    (0.1, 0.5, ">= 1"), (0.9, 2.0, "cannot have bursts as short")])
def test_bad_links_are_refused(loss, burst, words):
    with pytest.raises(ValueError, match=re.escape(words)):
        check_link(loss, burst)
    with pytest.raises(ValueError):
        sim.CameraConfig(loss=loss, burst=burst).validate()


def test_the_lqgs_predict_and_the_pid_set_holds(params):
    H, hold = substitution(registry.build("pid", params))
    assert (hold == HOLD).all() and not H.any()
    lqg = registry.build("lqg", params)
    H, hold = substitution(lqg)
    assert (hold == PREDICT_BOTH).all()
    split = registry.build("lqg-split", params)
    H, hold = substitution(split)
    assert (hold == PREDICT_BOTH).all()
    # in a lost period the estimator's innovation is zero: the update is the prediction
    for rt in (lqg, split):
        z = np.random.default_rng(0).normal(size=rt.n_states) * 1e-2
        y_pred = H @ z if rt is split else substitution(rt)[0] @ z
        z_next, _ = rt.step(z, y_pred, y_pred)  # the reference is the prediction too
        for d_off, d in _blocks(rt):
            n = len(d.model.states)
            x = z[d_off:d_off + n]
            xi = z[d_off + n:d_off + d.A_lqg.shape[0]]
            u_s = -d.K @ np.concatenate([x, xi])
            np.testing.assert_allclose(z_next[d_off:d_off + n], d.A_d @ x
                                       + d.G_B * d.B_d @ u_s, atol=1e-12)
            np.testing.assert_array_equal(z_next[d_off + n:d_off + d.A_lqg.shape[0]], xi)
    ol = registry.build("lqg-pendulum-openloop", params)
    H, hold = substitution(ol)
    assert list(np.flatnonzero(hold != HOLD)) == [Output.PHI, Output.THETA]


def _blocks(rt):
    off = 0
    for d in rt.designs:
        yield off, d
        off += d.A_lqg.shape[0]


@pytest.mark.parametrize("name", ["pid", "lqg", "lqg-split"])
@pytest.mark.parametrize("loss, burst", [(0.2, None), (0.3, 4.0)])
def test_compiled_equals_python_and_batch_under_loss(params, name, loss, burst):
    rt = registry.build(name, params)
    cam = dataclasses.replace(sim.CameraConfig(), loss=loss, burst=burst)
    refs = thesis_references("x")[:700]  # through the start and the first seconds at speed
    r = rollout(params, rt, refs, camera=cam, seed=3)
    loop = ClosedLoop(rt, sim.Simulator(params, sim.SimConfig(), cam, 3))
    ys, lost = [], []
    for k in range(r.periods):
        ys.append(loop.step(refs[k]).y)
        lost.append(loop.lost)
    assert r.status == "ok"
    np.testing.assert_allclose(np.array(ys), r.y, atol=1e-11)
    assert np.array_equal(np.array(lost, dtype=np.uint8), loss_mask(loss, burst, 3, 0,
                                                                     r.periods))
    b = rollout_batch(params, rt, refs, n=2, camera=[sim.CameraConfig(), cam], seed=3,
                      streams=[0, 0])
    assert np.array_equal(b.y[1], r.y)  # bit for bit, beside a rollout without loss
    assert not np.array_equal(b.y[0], r.y)


def test_more_loss_is_a_slower_step(params):
    refs = thesis_references("x")
    script = StepScript("x")
    rt = registry.build("lqg", params)
    rises = []
    for loss in (0.0, 0.3, 0.5):
        r = rollout(params, rt, refs, camera=sim.CameraConfig(loss=loss), seed=1)
        assert r.status == "ok"
        rises.append(script.metrics(r.t, r.y)["rise_s"])
    assert rises[0] + 0.05 < rises[1] and rises[1] + 0.05 < rises[2], rises


def _digest(*arrays) -> str:
    return hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes()
                                   for a in arrays)).hexdigest()[:16]


@pytest.mark.parametrize("name, stepped, compiled", [
    ("pid", "6d9df70157ce1aaf", "e6b1251cf86074e0"),
    ("lqg-split", "6798c33990684e39", "760888069a00897b")])
def test_loss_zero_is_bit_for_bit_the_loop_before_the_link(params, name, stepped, compiled):
    """The digests are of the runs of the loop without a camera link (the code before the link,
    its arithmetic as the kernels compute it, no multiply-adds fused), noisy and delayed camera,
    seed 7, the y axis: an explicit loss 0 gives them bit for bit."""
    cam = dataclasses.replace(NOISY, loss=0.0)
    s = run_step_test(name, "y", params, sim.SimConfig(), cam, 7)
    r = rollout(params, registry.build(name, params), thesis_references("y"), camera=cam,
                seed=7)
    assert (_digest(s.y, s.u, s.motors), _digest(r.y, r.u)) == (stepped, compiled)


def test_a_linear_controller_without_designs_holds(params):
    lc = LinearController.of(registry.build("lqg", params))
    bare = LinearController(lc.A, lc.B, lc.C, lc.D, lc.mixer)
    H, hold = bare.loss_arrays()
    assert (hold == HOLD).all() and not H.any() and hold.dtype == np.uint8
