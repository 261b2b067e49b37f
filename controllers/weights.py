"""LQG weights (Q_x, Q_u, Q_I, Q_w, Q_v of eq. 6.16-6.20) as validated objects and TOML files.

A TOML weights file has the keys ``Q_x``, ``Q_u``, ``Q_I``, ``Q_w``, ``Q_v``, each a list (the
diagonal) or a list of rows (the full matrix); an optional ``controller`` key names the design it
is for. The thesis's weights are presets in ``static/weights/``. Anything that is not a finite,
symmetric matrix of the right shape, positive semi-definite (Q_x, Q_I, Q_w) or positive definite
(the R-type weights Q_u and Q_v), is refused with a ``ValueError`` naming the matrix and the reason.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

WEIGHT_KEYS = ("Q_x", "Q_u", "Q_I", "Q_w", "Q_v")
R_TYPE = ("Q_u", "Q_v")
PRESETS = {"lqg": "thesis-lqg.toml", "lqg-pendulum": "thesis-lqg-pendulum.toml",
           "lqg-bot": "thesis-lqg-bot.toml", "pid": "thesis-pid.toml"}


def as_weight_matrix(name: str, value, n: int) -> np.ndarray:
    """``value`` (a diagonal list or a list of rows) as an n x n weight matrix, checked."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a list of numbers or a list of rows of numbers") from None
    if arr.ndim == 1:
        if arr.shape != (n,):
            raise ValueError(f"{name} must have {n} diagonal entries, got {arr.shape[0]}")
        arr = np.diag(arr)
    elif arr.shape != (n, n):
        raise ValueError(f"{name} must be {n}x{n}, got {'x'.join(map(str, arr.shape))}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has entries that are not finite (NaN or infinity)")
    if not np.allclose(arr, arr.T, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(arr).max())):
        raise ValueError(f"{name} is not symmetric")
    arr = 0.5 * (arr + arr.T)
    eig = np.linalg.eigvalsh(arr)
    scale = max(1.0, float(np.abs(eig).max()))
    if name in R_TYPE:
        if eig.min() <= 1e-12 * scale:
            raise ValueError(f"{name} must be positive definite (smallest eigenvalue "
                             f"{eig.min():.3g})")
    elif eig.min() < -1e-12 * scale:
        raise ValueError(f"{name} must be positive semi-definite (smallest eigenvalue "
                         f"{eig.min():.3g})")
    return arr


@dataclass(frozen=True)
class LQGWeights:
    """The five weight matrices of an LQG design with integral tracking."""

    Q_x: np.ndarray
    Q_u: np.ndarray
    Q_I: np.ndarray
    Q_w: np.ndarray
    Q_v: np.ndarray

    @classmethod
    def from_mapping(cls, data: dict, n_x: int, n_u: int, n_y: int) -> "LQGWeights":
        """Build and check weights for a plant with n_x states, n_u inputs and n_y outputs."""
        missing = [k for k in WEIGHT_KEYS if k not in data]
        if missing:
            raise ValueError(f"weights are missing {', '.join(missing)}")
        unknown = sorted(set(data) - set(WEIGHT_KEYS) - {"controller"})
        if unknown:
            raise ValueError(f"unknown weight keys: {', '.join(unknown)}")
        sizes = {"Q_x": n_x, "Q_u": n_u, "Q_I": n_y, "Q_w": n_x, "Q_v": n_y}
        return cls(**{k: as_weight_matrix(k, data[k], sizes[k]) for k in WEIGHT_KEYS})

    def diagonals(self) -> dict[str, list[float]]:
        return {k: np.diag(getattr(self, k)).tolist() for k in WEIGHT_KEYS}

    def with_diagonal(self, key: str, index: int, value: float) -> dict:
        """A mapping (for ``from_mapping``) with one diagonal entry changed."""
        data = {k: getattr(self, k).copy() for k in WEIGHT_KEYS}
        data[key][index, index] = value
        return data

    def to_toml(self, controller: str) -> str:
        lines = [f'controller = "{controller}"']
        for k in WEIGHT_KEYS:
            m = getattr(self, k)
            if np.count_nonzero(m - np.diag(np.diag(m))) == 0:
                lines.append(f"{k} = [{', '.join(repr(float(v)) for v in np.diag(m))}]")
            else:
                rows = ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in m)
                lines.append(f"{k} = [{rows}]")
        return "\n".join(lines) + "\n"


def read_toml(path: str | Path, what: str = "weights file") -> dict:
    """Parse a TOML file; ``ValueError`` with ``what``, the file and the parser's reason if it
    does not."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ValueError(f"cannot read {what} {path}: {e.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{what} {path} is not valid TOML: {e}") from None


def preset_data(controller: str) -> dict:
    """The thesis's weights (or PID gains) for ``controller`` from ``static/weights/``."""
    try:
        name = PRESETS[controller]
    except KeyError:
        raise ValueError(f"no preset for controller {controller!r}") from None
    text = resources.files("static").joinpath("weights", name).read_text(encoding="utf-8")
    return tomllib.loads(text)
