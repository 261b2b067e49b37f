"""The camera noise generator: standard normal in distribution (tails included), seeded,
independent streams, and clear errors for bad seeds."""

import math

import numpy as np
import pytest

from rada_model import noise as nz

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure

N = 1_000_000


@pytest.fixture(scope="module")
def sample():
    out = np.empty(N)
    nz.fill_standard_normal(nz.stream_state(12345), out)
    return out


def test_moments_are_those_of_a_standard_normal(sample):
    from scipy import stats  # here, not at collection (0.6 s in every pytest process of the suite)
    se = 1.0 / math.sqrt(N)  # standard error of the mean
    assert abs(sample.mean()) < 5 * se
    assert abs(sample.std() - 1.0) < 5 / math.sqrt(2 * N)  # standard error of the std
    assert abs(stats.skew(sample)) < 5 * math.sqrt(6.0 / N)
    assert abs(stats.kurtosis(sample)) < 5 * math.sqrt(24.0 / N)


def test_distribution_and_tails_match_the_normal(sample):
    from scipy import stats
    assert stats.kstest(sample, "norm").pvalue > 1e-3
    # the ziggurat's wedges and its tail beyond R = 3.4426 are separate code paths
    for edge in (1.0, 2.0, 3.0, nz._R, 4.0):
        expected = 2.0 * stats.norm.sf(edge) * N
        seen = np.count_nonzero(np.abs(sample) > edge)
        assert abs(seen - expected) < 5.0 * math.sqrt(expected), edge
    counts, bins = np.histogram(sample, bins=np.linspace(-4, 4, 81))
    expected = N * np.diff(stats.norm.cdf(bins))
    chi2 = float((((counts - expected) ** 2) / expected).sum())
    assert stats.chi2.sf(chi2, df=len(counts) - 1) > 1e-3


def test_streams_are_reproducible_and_independent():
    a, b, c = np.empty(20000), np.empty(20000), np.empty(20000)
    nz.fill_standard_normal(nz.stream_state(7, 0), a)
    nz.fill_standard_normal(nz.stream_state(7, 0), b)
    nz.fill_standard_normal(nz.stream_state(7, 1), c)
    assert np.array_equal(a, b)
    assert abs(np.corrcoef(a, c)[0, 1]) < 5.0 / math.sqrt(a.size)
    d = np.empty(20000)
    nz.fill_standard_normal(nz.stream_state(8, 0), d)
    assert abs(np.corrcoef(a, d)[0, 1]) < 5.0 / math.sqrt(a.size)


def test_scaled_normals_draw_nothing_when_noise_is_off():
    s0 = nz.stream_state(3)
    out = np.ones(5)
    s1 = nz.scaled_normals(s0, np.zeros(5), out)
    assert s1 == s0 and not out.any()
    s2 = nz.scaled_normals(s0, np.array([1.0, 0.0, 2.0, 0.0, 0.0]), out)
    assert s2 != s0 and out[1] == 0.0 and out[0] != 0.0


@pytest.mark.parametrize("bad", [-1, 1.5, True, 2**64, "3", None])
def test_bad_seeds_are_refused(bad):
    with pytest.raises(ValueError, match="noise seed"):
        nz.stream_state(bad)
    with pytest.raises(ValueError, match="noise stream"):
        nz.stream_state(0, bad)
