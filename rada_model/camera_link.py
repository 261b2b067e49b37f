r"""The camera's network link, which may lose packets: which periods' measurements never arrive.

The thesis's robot receives the camera's measurements over the lab's network (chapter 8.1
proposes forcing packet loss on it). A packet carries one 100 Hz sample (roll, pitch, yaw, the
positions and the velocities differenced at the camera); a lost packet loses all of them. Two
channels, both seeded and reproducible:

* independent losses (``burst`` ``None``): each period is lost with probability ``loss``;
* the two-state Gilbert-Elliott channel (``burst`` ``L`` >= 1, the Gilbert case: every packet
  lost in the bad state, none in the good one): bad -> good with probability ``r = 1 / L`` (so a
  burst lasts ``L`` periods on average) and good -> bad with ``q = loss r / (1 - loss)`` (so the
  stationary loss rate is ``loss``); the first period is bad with probability ``loss``.

One uniform draw per period from NumPy's PCG64 seeded by ``(seed, stream)``, drawn in blocks of
:data:`BLOCK`: :func:`loss_mask` (the compiled batch, whole runs) and :class:`LossChannel` (the
Python-stepped loop, a period at a time) give the same sequence bit for bit, in any process.
``loss`` 0 loses nothing and draws nothing.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

BLOCK = 1024
"""Uniform draws per block (the sequence does not depend on how many periods are asked for)."""
_TAG = 0xCA3E7A  # the camera link's own streams, apart from the camera noise's


def check_link(loss: float, burst: float | None) -> tuple[float, float | None]:
    """``(loss, burst)`` checked: loss in [0, 1), burst ``None`` or >= 1 with ``q <= 1``.

    Raises
    ------
    ValueError
        One line naming the value.
    """
    if isinstance(loss, bool) or not isinstance(loss, (int, float)) or not (
            math.isfinite(loss) and 0.0 <= loss < 1.0):
        raise ValueError(f"camera loss must be a probability in [0, 1), got {loss!r}")
    if burst is None:
        return float(loss), None
    if isinstance(burst, bool) or not isinstance(burst, (int, float)) or not (
            math.isfinite(burst) and burst >= 1.0):
        raise ValueError(f"camera burst must be a mean burst length >= 1 period, got {burst!r}")
    if loss > 0 and loss / (burst * (1.0 - loss)) > 1.0:
        raise ValueError(f"camera loss {loss:g} cannot have bursts as short as {burst:g} periods "
                         f"(need burst >= loss / (1 - loss) = {loss / (1.0 - loss):.3g})")
    return float(loss), float(burst)


def _generator(seed: int, stream: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(
        [int(seed), int(stream), _TAG])))


class LossChannel:
    """The channel a period at a time: :meth:`lost` says whether this period's packet is lost.

    Parameters
    ----------
    loss, burst
        As :func:`check_link`.
    seed, stream
        The sequence's seed and stream (a run's seed; rollout ``r`` of a batch: its stream).
    """

    def __init__(self, loss: float, burst: float | None = None, seed: int = 0, stream: int = 0):
        self.loss, self.burst = check_link(loss, burst)
        self._rng = _generator(seed, stream) if self.loss > 0 else None
        self._u = np.zeros(0)
        self._i = 0
        self._bad = False
        self._k = 0
        self.lost_count = 0
        """Packets lost so far."""

    def lost(self) -> bool:
        """Whether the next period's packet is lost (advances one period)."""
        if self._rng is None:
            return False
        if self._i >= self._u.shape[0]:
            self._u, self._i = self._rng.random(BLOCK), 0
        u = float(self._u[self._i])
        self._i += 1
        p = self.loss
        if self.burst is None:
            bad = u < p
        elif self._k == 0:
            bad = u < p
        else:
            r = 1.0 / self.burst
            bad = (u >= r) if self._bad else (u < p * r / (1.0 - p))
        self._bad = bad
        self._k += 1
        self.lost_count += bad
        return bad


def loss_mask(loss: float, burst: float | None, seed: int, stream: int, periods: int) -> np.ndarray:
    """(periods,) uint8, 1 where the period's packet is lost (the :class:`LossChannel` of the
    same arguments, period by period): the same blocks of draws, compared at once (independent
    losses) or run through the channel's two states in one compiled pass (:func:`_gilbert`)."""
    loss, burst = check_link(loss, burst)
    out = np.zeros(periods, dtype=np.uint8)
    if loss <= 0 or periods <= 0:
        return out
    rng = _generator(seed, stream)
    u = np.concatenate([rng.random(BLOCK) for _ in range(-(-periods // BLOCK))])[:periods]
    if burst is None:
        out[:] = u < loss
    else:
        r = 1.0 / burst
        _gilbert(u, loss, r, loss * r / (1.0 - loss), out)  # q as LossChannel.lost has it
    return out


@njit(cache=True)
def _gilbert(u, p, r, q, out):
    """The Gilbert-Elliott channel on the draws ``u``: the first period bad if ``u < p``, then
    a bad one stays bad if ``u >= r``, a good one turns bad if ``u < q`` (as
    :meth:`LossChannel.lost`, comparison for comparison)."""
    bad = u[0] < p
    out[0] = bad
    for k in range(1, u.shape[0]):
        bad = (u[k] >= r) if bad else (u[k] < q)
        out[k] = bad


__all__ = ["BLOCK", "LossChannel", "check_link", "loss_mask"]
