"""The worker side of :class:`app.studies.engine.DaskEngine`: what runs inside ``dask worker``
processes (imported there; the project must be installed on the workers).

:class:`WarmPlugin` is registered on every worker, present and future (a worker restarted by its
nanny, one that joins later): it sets the worker's numba threads (``NUMBA_NUM_THREADS`` if numba
has not loaded yet; ``numba.set_num_threads`` is per thread, so every task sets it again) and
compiles or loads the kernels on a thread of its own, which the first task waits for. Nothing
here imports numba at module level: unpickling the plugin must not load it before the plugin
sets the variable.
:func:`sweep_task` is one chunk; within a worker one chunk simulates at a time (the batch uses
the worker's numba threads), the metrics of others go on meanwhile.
"""

from __future__ import annotations

import os
import socket
import sys
import threading

from distributed.diagnostics.plugin import WorkerPlugin

_WORKER: dict = {}
_SIM_LOCK = threading.Lock()


def host_of(address: str) -> str:
    """The host of a Dask address (``tcp://10.0.0.5:40123`` -> ``10.0.0.5``)."""
    rest = address.split("://", 1)[-1]
    return rest.rsplit(":", 1)[0]


def warm_kernels() -> None:
    """Compile (or load from numba's cache) every kernel a chunk uses, on a tiny sweep."""
    from controllers import montecarlo as mc
    from controllers.uncertainty import Uncertainty
    spec = mc.SweepSpec(Uncertainty.from_text("", "<warm-up>"), axes=("x",))
    mc.run_samples(spec, [0])


class WarmPlugin(WorkerPlugin):
    """Set a worker's numba threads and warm its kernels.

    Parameters
    ----------
    threads : dict
        Numba threads per host: the host's cores over its workers.
    """

    name = "rada-warm"
    idempotent = False

    def __init__(self, threads: dict[str, int]):
        self.threads = dict(threads)

    def setup(self, worker) -> None:
        n = self.threads.get(host_of(worker.address)) or max(
            1, (os.cpu_count() or 1) // max(1, worker.state.nthreads))
        from app import runtime
        runtime.setup()  # this worker's process set-up (numba's cache folder), before numba
        if "numba" not in sys.modules:
            os.environ["NUMBA_NUM_THREADS"] = str(n)
        ready = threading.Event()
        _WORKER.update(threads=n, ready=ready)

        def warm() -> None:
            try:
                import numba
                numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
                warm_kernels()
            finally:
                ready.set()

        threading.Thread(target=warm, name="rada-warm", daemon=True).start()


def worker_state() -> dict:
    """What the plugin set on this worker: numba threads, warmed, threading layer, pid."""
    import numba
    ready = _WORKER.get("ready")
    try:
        layer = numba.threading_layer()
    except ValueError:  # no parallel kernel ran yet
        layer = "none"
    return {"threads": _WORKER.get("threads"), "warmed": bool(ready and ready.is_set()),
            "numba_max_threads": numba.config.NUMBA_NUM_THREADS, "layer": layer,
            "pid": os.getpid(), "host": socket.gethostname()}


def sweep_task(spec, indices: list[int]) -> list[dict]:
    """One chunk of a sweep: wait for the warm-up, simulate (one chunk at a time in this
    worker, on its numba threads), then the metrics."""
    import numba

    from controllers import montecarlo as mc
    ready = _WORKER.get("ready")
    if ready is not None:
        ready.wait()
    n = _WORKER.get("threads")
    if n:
        numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    with _SIM_LOCK:
        sim = mc.simulate(spec, indices)
    return mc.measure(spec, sim)


__all__ = ["WarmPlugin", "host_of", "sweep_task", "warm_kernels", "worker_state"]
