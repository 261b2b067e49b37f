"""The compiled batch for Monte Carlo and tuning: a plant, camera, noise stream, controller and
reference sequence per rollout, and chunks of a batch equal to the whole, bit for bit."""

import numpy as np
import pytest

from controllers import registry
from controllers.closed_loop import LinearController, rollout, rollout_batch
from controllers.steptest import thesis_references
from controllers.weights import preset_data
from rada_model import simulator as sim

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure

NOISY = sim.CameraConfig(noise_std=sim.CAMERA_NOISE_TYPICAL)


@pytest.fixture(scope="module")
def lqg_runtime(params):
    return registry.build("lqg", params)


def robots(params, n):
    rng = np.random.default_rng(3)
    return [params.replace(x_cm=float(rng.normal(0, 0.003)), V_bat=float(rng.uniform(6.8, 8.2)),
                           mu_rx=float(rng.uniform(0.10, 0.16))) for _ in range(n)]


def test_a_chunk_of_a_batch_equals_the_whole_with_the_global_streams(params, lqg_runtime):
    refs = thesis_references("x")[:300]
    plants = robots(params, 6)
    cams = [sim.CameraConfig(noise_std=sim.CAMERA_NOISE_TYPICAL, delay=d % 3) for d in range(6)]
    whole = rollout_batch(plants, lqg_runtime, refs, camera=cams, seed=11)
    part = rollout_batch(plants[2:5], lqg_runtime, refs, camera=cams[2:5], seed=11,
                         streams=[2, 3, 4])
    assert np.array_equal(whole.y[2:5], part.y) and np.array_equal(whole.u[2:5], part.u)
    # without the global indices the chunk draws other noise: the argument matters
    shifted = rollout_batch(plants[2:5], lqg_runtime, refs, camera=cams[2:5], seed=11)
    assert not np.array_equal(whole.y[2:5], shifted.y)


def test_a_seed_per_rollout_is_stream_of_that_seed(params, lqg_runtime):
    refs = thesis_references("y")[:200]
    b = rollout_batch(params, lqg_runtime, refs, n=3, camera=NOISY, seed=[5, 9, 5],
                      streams=[0, 0, 2])
    for r, (s, i) in enumerate(((5, 0), (9, 0), (5, 2))):
        assert np.array_equal(b.y[r], rollout(params, lqg_runtime, refs, camera=NOISY, seed=s,
                                              stream=i).y)
    with pytest.raises(ValueError, match="stream"):
        rollout_batch(params, lqg_runtime, refs, n=3, seed=[1, 2])


def test_both_axes_and_a_controller_per_rollout_in_one_batch(params, lqg_runtime):
    """A tuning generation: each rollout its own design and its own axis's references."""
    rx, ry = thesis_references("x")[:400], thesis_references("y")[:400]
    w2 = dict(preset_data("lqg"), Q_I=[800.0, 800.0, 500.0, 20000.0, 20000.0])
    other = registry.build("lqg", params, w2)
    ctrls = [lqg_runtime, other, other]
    refs = np.stack([rx, rx, ry])
    b = rollout_batch(params, ctrls, refs, camera=NOISY, seed=4)
    for r, (c, ref) in enumerate(zip(ctrls, refs, strict=False)):
        one = rollout(params, LinearController.of(c), ref, camera=NOISY, seed=4, stream=r)
        assert np.array_equal(b.y[r], one.y) and np.array_equal(b.u[r], one.u)
    assert not np.allclose(b.y[0], b.y[1], atol=1e-6)  # the weights did change the run
    with pytest.raises(ValueError, match="controllers"):
        rollout_batch(params, [lqg_runtime, registry.build("pid", params)], rx, n=2)
    with pytest.raises(ValueError, match="references for 2"):
        rollout_batch(params, lqg_runtime, refs[:2], n=3)
