"""Where a sweep's chunks run: in this process (the default), or on a Dask cluster.

A chunk is a range of robots of a sweep (``controllers.montecarlo.run_samples``); every robot
depends only on the sweep's spec and its index, so both engines give the same rows, bit for
bit, whatever the chunking (``tests/test_engine.py`` compares them on a real cluster).

* :class:`LocalEngine`: the compiled batch over all cores of this machine, no extra service; the
  next chunk simulates on a helper thread (the kernel releases the GIL) while this one's metrics
  are computed.
* :class:`DaskEngine`: an existing ``dask.distributed`` cluster (``--scheduler tcp://HOST:PORT``),
  one task per chunk (``app.studies.dask_worker`` runs on the workers: the project must be
  installed there). A worker plugin sets each worker's numba threads (its host's cores shared
  among the workers there) and warms the kernels before the first task; a lost worker costs its
  chunk a retry elsewhere, a task that raises is retried twice.

:func:`run_chunks` drives either with a progress bar on a terminal and stops on Ctrl-C, keeping
the chunks finished.
"""

from __future__ import annotations

import os
import sys
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from controllers import montecarlo as mc

CONNECT_TIMEOUT_S = 3.0
"""How long to try to reach a scheduler [s]: with the command's start-up (mostly importing the
numerics) the whole failure stays under 10 s."""
WORKER_WAIT_S = 10.0
TASK_RETRIES = 2
LOCAL_CHUNK = 50
"""Robots per chunk in this process (100 rollouts with both axes)."""
DASK_CHUNK = 100
"""Robots per task on a cluster (200 rollouts with both axes)."""


@dataclass
class ChunkRun:
    """What :func:`run_chunks` did.

    Attributes
    ----------
    results : list
        Every finished chunk's result, in the order they finished.
    done : int
        Items (robots) finished.
    total : int
        Items asked for.
    interrupted : bool
        Stopped by Ctrl-C before the end.
    error : str
        Why it stopped early otherwise (a chunk that failed for good on a cluster), or ''.
    seconds : float
        Wall time.
    """

    results: list = field(default_factory=list)
    done: int = 0
    total: int = 0
    interrupted: bool = False
    error: str = ""
    seconds: float = 0.0

    @property
    def complete(self) -> bool:
        return self.done == self.total and not self.interrupted and not self.error


def progress_bar(total: int, unit: str, desc: str, enabled: bool | None = None):
    """A tqdm bar on stderr (off when stderr is not a terminal, unless ``enabled``)."""
    from tqdm import tqdm
    if enabled is None:
        enabled = sys.stderr.isatty()
    return tqdm(total=total, unit=unit, desc=desc, disable=not enabled, file=sys.stderr,
                dynamic_ncols=True, leave=True)


def run_chunks(engine, spec, chunks: list[range], progress: bool | None = None,
               on_result: Callable[[list], None] | None = None, desc: str = "sweep") -> ChunkRun:
    """Run ``chunks`` of ``spec`` on ``engine``; Ctrl-C, or a chunk that fails for good, stops
    and keeps what was done (a ``ValueError``, bad input such as a robot drawn outside what its
    parameters may be, is raised)."""
    run = ChunkRun(total=sum(len(c) for c in chunks))
    t0 = time.perf_counter()
    bar = progress_bar(run.total, "robot", desc, progress)
    it = engine.map(spec, chunks)
    try:
        for rows in it:
            run.results.append(rows)
            run.done += len(rows)
            bar.update(len(rows))
            if on_result is not None:
                on_result(rows)
    except KeyboardInterrupt:
        run.interrupted = True
    except ValueError:
        raise
    except Exception as e:  # noqa: BLE001 - a chunk failed for good (retries spent, cluster lost)
        run.error = f"{type(e).__name__}: {' '.join(str(e).split())}"
    finally:
        close = getattr(it, "close", None)
        if close is not None:
            try:
                close()
            except KeyboardInterrupt:  # a second Ctrl-C while cancelling
                run.interrupted = True
        bar.close()
    run.seconds = time.perf_counter() - t0
    return run


# ---------------------------------------------------------------------------- in process
class LocalEngine:
    """Chunks in this process: the compiled batch on all cores, simulation of the next chunk
    overlapping the metrics of this one."""

    name = "in-process"

    def map(self, spec, chunks: list[range]) -> Iterator[list[dict]]:
        """Yield each chunk's rows, in order."""
        if not chunks:
            return
        ctrl = spec.build()
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rada-sweep")
        try:
            pending = pool.submit(mc.simulate, spec, chunks[0], ctrl)
            for i in range(len(chunks)):
                sim = pending.result()
                if i + 1 < len(chunks):
                    pending = pool.submit(mc.simulate, spec, chunks[i + 1], ctrl)
                yield mc.measure(spec, sim)
        finally:
            pool.shutdown(wait=False, cancel_futures=True)

    def close(self) -> None:
        pass


# ---------------------------------------------------------------------------- Dask
class DaskEngine:
    """Chunks as tasks on an existing Dask cluster.

    Parameters
    ----------
    address : str
        The scheduler, ``tcp://HOST:PORT``.
    connect_timeout : float
        Seconds to reach it.
    worker_wait, min_workers : float, int
        Wait up to ``worker_wait`` seconds for ``min_workers`` workers (the numba threads are
        shared out among the workers present then).

    Raises
    ------
    ValueError
        The scheduler cannot be reached (its address in the message), or it has no worker.
    """

    name = "dask"

    def __init__(self, address: str, connect_timeout: float = CONNECT_TIMEOUT_S,
                 worker_wait: float = WORKER_WAIT_S, min_workers: int = 1):
        try:
            from distributed import Client
        except ImportError:  # pragma: no cover - a pinned dependency
            raise ValueError("--scheduler needs dask[distributed] installed") from None
        self.address = address
        try:
            self.client = Client(address, timeout=connect_timeout, set_as_default=False)
        except Exception as e:  # noqa: BLE001 - OSError, TimeoutError, a malformed address
            reason = " ".join(str(e).split()) or type(e).__name__
            raise ValueError(f"cannot reach the Dask scheduler at {address}: {reason}") from None
        try:
            self.client.wait_for_workers(min_workers, timeout=worker_wait)
        except Exception:  # noqa: BLE001 - a TimeoutError, or the scheduler gone meanwhile
            self.client.close()
            raise ValueError(f"the Dask scheduler at {address} has fewer than {min_workers} "
                             f"worker(s) (waited {worker_wait:g} s)") from None
        from app.studies import dask_worker
        self.threads = self._threads_per_host()
        self.client.register_plugin(dask_worker.WarmPlugin(self.threads),
                                    name=dask_worker.WarmPlugin.name)

    def _threads_per_host(self) -> dict[str, int]:
        workers = self.client.scheduler_info(n_workers=-1)["workers"]
        cpus = self.client.run(os.cpu_count)
        from app.studies.dask_worker import host_of
        per_host: dict[str, list[str]] = {}
        for addr in workers:
            per_host.setdefault(host_of(addr), []).append(addr)
        return {h: max(1, min(cpus.get(a) or 1 for a in addrs) // len(addrs))
                for h, addrs in per_host.items()}

    def workers(self) -> dict:
        """Each worker's ``app.studies.dask_worker.worker_state``, by address."""
        from app.studies.dask_worker import worker_state
        return self.client.run(worker_state)

    def map(self, spec, chunks: Iterable[range]) -> Iterator[list[dict]]:
        """Yield each chunk's rows as it finishes (any order)."""
        from distributed import as_completed

        from app.studies.dask_worker import sweep_task
        token = uuid.uuid4().hex[:8]
        futures = [self.client.submit(sweep_task, spec, list(c), key=f"rada-sweep-{token}-{i}",
                                      retries=TASK_RETRIES, pure=False)
                   for i, c in enumerate(chunks)]
        try:
            for fut in as_completed(futures, loop=self.client.loop):
                yield fut.result()
        finally:
            self.client.cancel([f for f in futures if not f.done()])

    def close(self) -> None:
        self.client.close()


def engine_for(scheduler: str | None):
    """:class:`DaskEngine` for a scheduler address, else :class:`LocalEngine`."""
    return DaskEngine(scheduler) if scheduler else LocalEngine()


__all__ = ["ChunkRun", "DaskEngine", "LocalEngine", "engine_for", "progress_bar", "run_chunks"]
