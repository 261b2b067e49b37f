"""Seeded Gaussian noise drawn inside compiled loops: one stream per (seed, stream index).

The camera noise of every simulation comes from here, so the Python-stepped ``Simulator``, the
compiled ``rollout`` and rollout ``r`` of ``rollout_batch`` (stream ``r``) draw the same numbers
for the same seed, and a batch draws its noise in parallel, inside each rollout, instead of
filling an array of rollouts x periods x channels normals first.

* Uniform bits: SplitMix64 (Steele, Lea & Flood 2014; the generator of Java's
  ``SplittableRandom``, which passes BigCrush), 64 bits per call from one ``uint64`` of state.
* Normals: Doornik's ZIGNOR ziggurat (J. A. Doornik, "An improved ziggurat method to generate
  normal random samples", 2005), 128 layers; the 53 high bits of one draw give the uniform and
  the 7 low bits the layer, so the two are independent.

The state is a plain ``uint64`` passed in and returned (``x, state = standard_normal(state)``):
numba passes scalars for free, where an array argument costs reference counting on every call
(``docs/measurements.md``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_STREAM = np.uint64(0xD1B54A32D192ED03)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_LAYER = np.uint64(0x7F)
_TO_UNIT = 1.0 / 9007199254740992.0  # 2**-53

# Ziggurat tables (Doornik 2005): 128 layers of equal area V, the base layer's edge at R.
_R = 3.442619855899
_V = 9.91256303526217e-3


def _tables() -> tuple[np.ndarray, np.ndarray]:
    x = np.zeros(129)
    f = math.exp(-0.5 * _R * _R)
    x[0] = _V / f
    x[1] = _R
    for i in range(2, 128):
        x[i] = math.sqrt(-2.0 * math.log(_V / x[i - 1] + f))
        f = math.exp(-0.5 * x[i] * x[i])
    return x, x[1:] / x[:-1]


ZIG_X, ZIG_RATIO = _tables()


@njit(cache=True)
def _mix(z):
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit(cache=True)
def uniform(state):
    """``(u, state)``: a uniform double in [0, 1) with 53 random bits."""
    state = np.uint64(state)
    state += _GOLDEN
    # signed conversion: numba's unsigned-to-double is several times slower
    return np.int64(_mix(state) >> _S11) * _TO_UNIT, state


@njit(cache=True)
def _tail(state, negative):
    state = np.uint64(state)
    # Marsaglia's method for the tail beyond R.
    while True:
        u1, state = uniform(state)
        u2, state = uniform(state)
        x = math.log(1.0 - u1) / _R
        y = math.log(1.0 - u2)
        if -2.0 * y >= x * x:
            return ((x - _R) if negative else (_R - x)), state


@njit(cache=True)
def _edge(state, u, i):
    """The rare ziggurat cases (1.2 % of draws): the base layer's tail, or the wedge between
    two layers. Returns (accepted, value, state)."""
    state = np.uint64(state)
    if i == 0:
        x, state = _tail(state, u < 0.0)
        return True, x, state
    x = u * ZIG_X[i]
    f0 = math.exp(-0.5 * (ZIG_X[i] * ZIG_X[i] - x * x))
    f1 = math.exp(-0.5 * (ZIG_X[i + 1] * ZIG_X[i + 1] - x * x))
    w, state = uniform(state)
    return f1 + w * (f0 - f1) < 1.0, x, state


@njit(cache=True)
def standard_normal(state):
    """``(x, state)``: one N(0, 1) sample."""
    state = np.uint64(state)
    while True:
        state += _GOLDEN
        b = _mix(state)
        u = np.int64(b >> _S11) * (2.0 * _TO_UNIT) - 1.0
        i = np.int64(b & _LAYER)
        if abs(u) < ZIG_RATIO[i]:
            return u * ZIG_X[i], state
        ok, x, state = _edge(state, u, i)
        if ok:
            return x, state


@njit(cache=True)
def scaled_normals(state, std, out):
    """``out[i] = std[i] N(0, 1)``; returns the state. Draws nothing (``out`` zero) when every
    ``std`` is zero, so switching noise off does not consume the stream."""
    state = np.uint64(state)
    on = False
    for i in range(std.shape[0]):
        on = on or std[i] > 0.0
    for i in range(std.shape[0]):
        if on:
            x, state = standard_normal(state)
            out[i] = std[i] * x
        else:
            out[i] = 0.0
    return state


@njit(cache=True)
def fill_standard_normal(state, out):
    """Fill a 1-D array with N(0, 1) samples; returns the state."""
    state = np.uint64(state)
    for i in range(out.shape[0]):
        out[i], state = standard_normal(state)
    return state


@njit(cache=True)
def stream_seed(seed, stream):
    """The state at the start of stream ``stream`` of ``seed`` (both ``uint64``; compiled)."""
    return _mix(np.uint64(seed) * _GOLDEN + np.uint64(stream) * _STREAM + _STREAM)


def check_seed(v, name: str = "seed") -> np.uint64:
    """``v`` as a ``uint64``; ``ValueError`` unless it is an integer in [0, 2**64)."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v < 2**64:
        raise ValueError(f"noise {name} must be an integer in [0, 2**64), got {v!r}")
    return np.uint64(v)


def stream_state(seed: int, stream: int = 0) -> np.uint64:
    """The state at the start of stream ``stream`` of ``seed`` (non-negative integers)."""
    return np.uint64(stream_seed(check_seed(seed), check_seed(stream, "stream")))
