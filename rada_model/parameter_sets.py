"""The named parameter sets of the thesis, with the two values it does not print precisely.

``table-4.5`` is the set the thesis's linearisation and controllers were computed with (the
default); ``table-4.6`` is its later re-identification of the wheel motors and rolling resistance
(``docs/model-notes.md``, "Parameters").

Two values are derived here from the published matrices, with the model's own linearisation:

* ``a_H``, the H-bridge slope, printed rounded as 0.0040: the published ``B_bot[xdot, u_x]``
  (eq. 7.12) is linear in ``a_H``, so ``a_H = published / B_bot(a_H = 1)``;
* ``u_nom``, the nominal propeller command of eq. 3.37, not stated: the published
  ``B_pen[phidot, u_phi]`` (eq. 7.5) is a monotonic function of it through eq. 3.29, found by
  root finding.

This module sits above both ``parameters`` and ``linearize`` (it needs the model to derive the
values), so neither of them imports the other's user. The two derivations take the compiled
model and scipy's root finder (a second or more in a fresh process); the values are kept on disk
(:func:`derived_values`), so that a command that only reads a parameter set (``rada params``)
imports neither.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import platform
import sys
from pathlib import Path

from rada_model.names import Input, LinState
from rada_model.parameters import Params, RodInertia

PUBLISHED_B_BOT_XDOT_UX = 1.2402e-4
"""Eq. 7.12, ``B_bot[1, 1]`` (row xdot, column u_x)."""
PUBLISHED_B_PEN_PHIDOT_UPHI = 3.8356e-4
"""Eq. 7.5, ``B_pen[2, 0]`` (row phidot, column u_phi)."""

PARAM_SETS = ("table-4.5", "table-4.6")
"""The parameter sets ``parameter_set`` knows."""

TABLE_4_6 = dict(K_Vw=124.6165, K_Qw=124.6165, mu_rx=0.1562, mu_ry=0.1765, mu_rpsi=0.1663)
"""Table 4.6's re-identified wheel values (the rest is Table 4.5's)."""


def derive_a_H(p: Params) -> float:
    """a_H such that the model's ``B_bot[xdot, u_x]`` equals the published eq. 7.12 value.

    The wheel force (eq. 3.25) is linear in ``a_H`` and nothing else in ``B[xdot, u_x]`` depends
    on it, so one linearisation at ``a_H = 1`` gives it exactly.
    """
    from rada_model.linearize import linearize
    unit = dataclasses.replace(p, a_H=1.0)
    return PUBLISHED_B_BOT_XDOT_UX / linearize(unit).B[LinState.XDOT, Input.X]


def derive_u_nom(p: Params) -> float:
    """u_nom such that the model's ``B_pen[phidot, u_phi]`` equals the published eq. 7.5 value.

    ``B[phidot, u_phi]`` is proportional to ``omega(u_nom) * d omega / du (u_nom)`` (eq. 3.29),
    which grows monotonically with the command; Brent's method finds the root in (0, u_max).
    """
    from scipy.optimize import brentq

    from rada_model.linearize import linearize

    def residual(u_nom: float) -> float:
        q = dataclasses.replace(p, u_nom=u_nom)
        return linearize(q).B[LinState.PHIDOT, Input.PHI] - PUBLISHED_B_PEN_PHIDOT_UPHI

    return brentq(residual, 0.05 * p.u_max, 0.95 * p.u_max, xtol=1e-9, rtol=1e-13)


CACHE_ENV = "RADA_CACHE_DIR"
"""The cache's folder (``off`` or empty: none), as ``controllers.riccati``'s; else
``$XDG_CACHE_HOME/rada``, else ``~/.cache/rada``; the values go to ``derived/`` inside it."""


def cache_root() -> Path | None:
    """The project's cache folder, from the environment (:data:`CACHE_ENV`; ``None``: no
    cache). ``controllers.riccati`` keeps its solutions in it too."""
    env = os.environ.get(CACHE_ENV)
    if env is not None:
        env = env.strip()
        return None if env.lower() in ("", "off", "0", "no") else Path(env)
    home = os.environ.get("XDG_CACHE_HOME", "").strip() or os.path.join(
        os.path.expanduser("~"), ".cache")
    return Path(home) / "rada"


def _cache_file(base: Params) -> Path | None:
    """Where the derived values of ``base`` are kept: a file named by a hash of the model's
    sources (this package's modules, the project's pinned versions if present), the Python
    version and the machine, and of ``base`` itself; ``None`` without a cache."""
    folder = cache_root()
    if folder is None:
        return None
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in [*sorted(here.glob("*.py")), here.parent / "pyproject.toml"]:
        if path.is_file():
            digest.update(path.name.encode())
            digest.update(path.read_bytes())
    digest.update(f"{sys.version} {platform.machine()} {base!r}".encode())
    return folder / "derived" / f"{digest.hexdigest()[:24]}.json"


def derived_values(base: Params) -> tuple[float, float]:
    """(a_H, u_nom) of ``base`` (:func:`derive_a_H`, then :func:`derive_u_nom` with it): read
    from the cache when these sources derived them already, else derived and kept there. A
    cache that cannot be read or written costs only the time (the values are derived again)."""
    path = _cache_file(base)
    if path is not None:
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            return float(data["a_H"]), float(data["u_nom"])
        except (OSError, ValueError, KeyError, TypeError):
            pass
    a_H = float(derive_a_H(base))
    u_nom = float(derive_u_nom(dataclasses.replace(base, a_H=a_H)))
    if path is not None:
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps({"a_H": a_H, "u_nom": u_nom}), encoding="utf-8")
            os.replace(tmp, path)  # whole or not at all, whoever else writes it meanwhile
        except OSError:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:  # its folder could not be made
                pass
    return a_H, u_nom


@functools.lru_cache(maxsize=None)
def parameter_set(name: str = "table-4.5", rod_inertia: RodInertia = "printed") -> Params:
    """The named parameter set with ``a_H`` and ``u_nom`` derived from the published B matrices.

    Both sets use the values derived with Table 4.5, which the published matrices were computed
    with: ``a_H`` is the H-bridge's and ``u_nom`` the propellers', neither depends on the wheel
    motor re-identification of Table 4.6.
    """
    if name not in PARAM_SETS:
        raise ValueError(f"unknown parameter set {name!r}; choose one of {', '.join(PARAM_SETS)}")
    if rod_inertia not in ("printed", "physical"):
        raise ValueError(f"unknown rod inertia {rod_inertia!r}; choose 'printed' or 'physical'")
    base = Params()  # Table 4.5, printed rod inertia: the thesis's design model
    a_H, u_nom = derived_values(base)
    p = dataclasses.replace(base, a_H=a_H, u_nom=u_nom, rod_inertia=rod_inertia, name=name)
    if name == "table-4.6":
        p = dataclasses.replace(p, **TABLE_4_6)
    return p.validate()
