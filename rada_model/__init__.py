"""The RADA model: parameters, dynamics, linearisation, simulator (see the modules).

Compiled-code cache: numba's ``cache=True`` checks only the source file of the function it
loads, so after an edit to ``dynamics.py`` the cached closed loop (which inlines the derivative,
``controllers/closed_loop.py``) would still run the old physics. The cache therefore lives in a
directory named by a hash of the sources of the two packages with compiled code, this one and
``controllers`` beside it: any edit there starts a fresh cache. (The other package is only
read, never imported.) A ``NUMBA_CACHE_DIR`` set by the user is respected.
"""

import hashlib
import os
import sys
from pathlib import Path


def _numba_cache_dir() -> str:
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for package in (here, here.parent / "controllers"):
        for p in sorted(package.glob("*.py")):
            digest.update(f"{package.name}/{p.name}".encode())
            digest.update(p.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return str(base / "rada" / "numba" / digest.hexdigest()[:16])


if "NUMBA_CACHE_DIR" not in os.environ:
    os.environ["NUMBA_CACHE_DIR"] = _numba_cache_dir()
    if "numba" in sys.modules:  # numba read its configuration already
        sys.modules["numba"].config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]


def compiled_cache_is_warm() -> bool:
    """Whether the compiled kernels of these sources are on disk already (otherwise the first
    simulation compiles them, which takes about a minute)."""
    cache = Path(os.environ.get("NUMBA_CACHE_DIR", _numba_cache_dir()))
    return cache.is_dir() and any(cache.rglob("*.nbi"))
