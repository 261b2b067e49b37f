"""The RADA model: parameters, dynamics, linearisation, simulator (see the modules).

Compiled-code cache: numba's ``cache=True`` checks only the source file of the function it
loads, so after an edit to ``dynamics.py`` the cached closed loop of ``simulator.py`` (which
inlines the derivative) would still run the old physics. The cache therefore lives in a
directory named by a hash of this package's sources: any edit here starts a fresh cache. A
``NUMBA_CACHE_DIR`` set by the user is respected.
"""

import hashlib
import os
import sys
from pathlib import Path


def _numba_cache_dir() -> str:
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for p in sorted(here.glob("*.py")):
        digest.update(p.name.encode())
        digest.update(p.read_bytes())
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return str(base / "rada" / "numba" / digest.hexdigest()[:16])


if "NUMBA_CACHE_DIR" not in os.environ:
    os.environ["NUMBA_CACHE_DIR"] = _numba_cache_dir()
    if "numba" in sys.modules:  # numba read its configuration already
        sys.modules["numba"].config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]
