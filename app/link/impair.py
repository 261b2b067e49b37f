"""A lossy, late network on demand (``rada robot-emulator --loss P --latency MS --jitter MS``).

:class:`Impairment` is the pure, clock-injected rule: each datagram offered is lost with
probability ``loss``, else delayed by ``latency_s`` plus a uniform draw in ``[0, jitter_s)`` and
released once its time has come (so jitter reorders datagrams, as a real network does).
:class:`DelayLine` applies it to a ``deliver(datagram)`` function on a small thread; a sender
passes its ``sendto`` through one, a receiver its handling of each received datagram
(``impairment=`` of ``app.link.sockets``'s senders and receivers). Give each direction its own
:class:`Impairment` (e.g. seeds ``s`` and ``s + 1``).
"""

from __future__ import annotations

import heapq
import itertools
import math
import random
import threading
import time
from collections.abc import Callable


class Impairment:
    """Decides the fate of each datagram: lost, or delayed, by a seeded random generator.

    Parameters
    ----------
    loss
        Probability that a datagram is lost, in [0, 1].
    latency_s
        Delay of every datagram kept [s], >= 0.
    jitter_s
        Extra delay, uniform in [0, ``jitter_s``) [s], >= 0.
    seed
        Seed of the generator (``None``: unpredictable); the same seed and the same offers give
        the same fates.

    Raises
    ------
    ValueError
        For a loss outside [0, 1] or a negative or non-finite delay.
    """

    def __init__(self, loss: float = 0.0, latency_s: float = 0.0, jitter_s: float = 0.0,
                 seed: int | None = None) -> None:
        loss, latency_s, jitter_s = float(loss), float(latency_s), float(jitter_s)
        if not 0.0 <= loss <= 1.0:
            raise ValueError(f"loss must be a probability in [0, 1], got {loss}")
        for name, v in (("latency", latency_s), ("jitter", jitter_s)):
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be a finite delay >= 0 s, got {v}")
        self.loss, self.latency_s, self.jitter_s = loss, latency_s, jitter_s
        self._rng = random.Random(seed)
        self._queue: list[tuple[float, int, bytes]] = []  # (release time, arrival no., data)
        self._count = itertools.count()
        self.offered = 0
        """Datagrams offered."""
        self.lost = 0
        """Datagrams lost."""

    @property
    def pending(self) -> int:
        """Datagrams delayed and not yet released."""
        return len(self._queue)

    def offer(self, datagram: bytes, now: float) -> float | None:
        """Offer a datagram at local time ``now`` [s]; returns its release time, or ``None`` if
        it is lost."""
        self.offered += 1
        if self._rng.random() < self.loss:
            self.lost += 1
            return None
        due = now + self.latency_s + self.jitter_s * self._rng.random()
        heapq.heappush(self._queue, (due, next(self._count), bytes(datagram)))
        return due

    def next_release(self) -> float | None:
        """The earliest pending release time [s] (``None`` if nothing is pending)."""
        return self._queue[0][0] if self._queue else None

    def release(self, now: float) -> list[bytes]:
        """The datagrams whose release time is at or before ``now``, earliest first (ties in the
        order offered)."""
        out, q = [], self._queue
        while q and q[0][0] <= now:
            out.append(heapq.heappop(q)[2])
        return out


class DelayLine:
    """Applies an :class:`Impairment` to ``deliver(datagram)`` on a daemon thread.

    :meth:`put` offers a datagram; the thread calls ``deliver`` for each when its release time
    comes (lost ones never). Exceptions from ``deliver`` are counted in :attr:`errors` and do not
    stop the thread.

    Parameters
    ----------
    impairment
        The rule.
    deliver
        Called with each released datagram, on the delay line's thread.
    clock
        Monotonic clock [s] for the release times.
    """

    def __init__(self, impairment: Impairment, deliver: Callable[[bytes], object],
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.impairment = impairment
        self._deliver = deliver
        self._clock = clock
        self._cond = threading.Condition()
        self._closed = False
        self.errors = 0
        self.last_error = ""
        self._thread = threading.Thread(target=self._run, daemon=True, name="DelayLine")
        self._thread.start()

    def put(self, datagram: bytes) -> bool:
        """Offer a datagram now; returns ``False`` if it is lost (or the line is closed)."""
        with self._cond:
            if self._closed:
                return False
            kept = self.impairment.offer(datagram, self._clock()) is not None
            self._cond.notify()
        return kept

    def _run(self) -> None:
        imp = self.impairment
        while True:
            with self._cond:
                while not self._closed:
                    due = imp.next_release()
                    now = self._clock()
                    if due is not None and due <= now:
                        break
                    self._cond.wait(None if due is None else due - now)
                if self._closed:
                    return
                ready = imp.release(self._clock())
            for d in ready:
                try:
                    self._deliver(d)
                except Exception as e:  # noqa: BLE001 - a failed delivery must not stop the line
                    self.errors += 1
                    self.last_error = f"{type(e).__name__}: {e}"

    def close(self) -> None:
        """Stop the thread (datagrams still pending are dropped) and join it. Idempotent."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
