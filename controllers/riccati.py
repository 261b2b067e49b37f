"""The two Riccati equations of an LQG design (``control.dlqr``, ``control.dlqe``), and a cache
on disk of the solutions of the designs a process makes when it starts.

Every console session process and every robot emulator designs the thesis's LQGs when it starts.
python-control, with the scipy.signal, scipy.stats and matplotlib it imports, costs seconds of
CPU in a fresh process (``docs/measurements.md``), for equations whose solutions the previous
start found already. :func:`solve` with ``cached=True`` keeps them with
``joblib.Memory``: a hit returns the arrays python-control returned for exactly these inputs
(joblib hashes the arrays' bytes, shapes and types; the key also holds the versions of
python-control, scipy and numpy, and joblib clears the entries when the solving function's code
changes), and python-control is not imported. The cache is for the designs with the thesis's
weights; any other weights (a slider's redesigns and the Monte Carlo after each, the tuner's
candidates, a weights file) are solved every time, so that it holds a few entries per parameter
set. Failures are not kept: a refused design is solved again, and refused again.

Where: ``RADA_CACHE_DIR``; else ``$XDG_CACHE_HOME/rada``; else ``~/.cache/rada``; a folder
``riccati`` inside it. ``RADA_CACHE_DIR=off`` (or empty) solves every time. A folder that cannot
be made, an entry that cannot be read (solved again and written again) or written (a full disk)
cost only the time.
"""

from __future__ import annotations

import functools
import logging
import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from rada_model.parameter_sets import CACHE_ENV, cache_root  # noqa: F401 - CACHE_ENV re-exported

_lock = threading.Lock()
_cached_solve = None  # the memorised function, made on first use
_cache_dir: str | None = None  # the folder it was made for


def cache_dir() -> Path | None:
    """The folder the solutions are kept in: ``riccati/`` in the project's cache
    (``rada_model.parameter_sets.cache_root``; ``None``: no cache)."""
    root = cache_root()
    return None if root is None else root / "riccati"


def solve(A_aug, B_aug, Q_aug, Q_u, A_d, C, Q_w, Q_v, *, cached: bool = False):
    """The regulator and the estimator of an LQG design, by python-control's ``scipy`` method.

    Parameters
    ----------
    A_aug, B_aug
        The discrete plant augmented with the integrators (the regulator's pair).
    Q_aug, Q_u
        The regulator's state and input weights.
    A_d, C
        The discrete plant and its outputs (the estimator's pair; process noise on every state).
    Q_w, Q_v
        The process and measurement noise weights.
    cached
        Look the solution up in the cache on disk first, and keep it there (see the module).

    Returns
    -------
    K, P_reg, poles_reg, L, P_est, poles_est : ndarray
        ``control.dlqr``'s gain, Riccati solution and closed-loop poles, then ``control.dlqe``'s.

    Raises
    ------
    ValueError
        The Riccati equations have no stabilising solution.
    """
    args = tuple(np.asarray(a, dtype=float) for a in (A_aug, B_aug, Q_aug, Q_u, A_d, C, Q_w, Q_v))
    memorised = _memorised() if cached else None
    if memorised is None:
        return _solve(*args)
    import scipy
    try:
        with _joblib_quiet():
            return memorised(*args, versions=(_control_version(), scipy.__version__,
                                              np.__version__))
    except OSError:  # the cache's own files (its record of the function's code: a full disk)
        return _solve(*args)


def _solve(A_aug, B_aug, Q_aug, Q_u, A_d, C, Q_w, Q_v, versions=None):
    """The two equations (``versions`` is only part of the cache's key)."""
    import control  # here only: see the module
    try:
        K, P_reg, poles_reg = control.dlqr(A_aug, B_aug, Q_aug, Q_u, method="scipy")
        L, P_est, poles_est = control.dlqe(A_d, np.eye(A_d.shape[0]), C, Q_w, Q_v,
                                           method="scipy")
    except (ValueError, np.linalg.LinAlgError, control.ControlArgument) as e:
        raise ValueError(f"the Riccati equations have no stabilising solution: {e}") from None
    return tuple(np.asarray(x) for x in (K, P_reg, poles_reg, L, P_est, poles_est))


@functools.cache
def _control_version() -> str:
    """python-control's version, part of every cache key (read once: the installed package
    does not change under a running process, and each design would read its metadata again)."""
    from importlib.metadata import version
    return version("control")


@contextmanager
def _joblib_quiet() -> Iterator[None]:
    """joblib's complaints about its cache, silenced for one call and nothing else: a write that
    fails (a full disk: its ``CacheWarning``) or that a busy machine makes slow (a
    ``UserWarning`` beyond 0.5 s), an entry that cannot be read (a traceback on its logger) all
    cost only the time. (``warnings.catch_warnings`` swaps the process's filters for the block;
    the filters added only match joblib's own warnings.)"""
    from joblib.memory import CacheWarning
    joblib_log = logging.getLogger("joblib")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=CacheWarning)
        warnings.filterwarnings("ignore", message="Persisting input arguments took",
                                category=UserWarning)
        joblib_log.addFilter(_drop_record)
        try:
            yield
        finally:
            joblib_log.removeFilter(_drop_record)


def _drop_record(record: logging.LogRecord) -> bool:
    return False


def _memorised():
    """``_solve`` memorised in :func:`cache_dir` (``None`` if there is no cache, or its folder
    cannot be made)."""
    global _cached_solve, _cache_dir
    where = cache_dir()
    if where is None:
        return None
    with _lock:
        if _cached_solve is None or _cache_dir != str(where):
            try:
                import joblib
                where.mkdir(parents=True, exist_ok=True)
                _cached_solve = joblib.Memory(str(where), verbose=0).cache(_solve)
            except OSError:
                _cached_solve = None
                return None
            _cache_dir = str(where)
        return _cached_solve
