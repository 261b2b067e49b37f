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
    except UnicodeDecodeError as e:
        raise ValueError(f"{what} {path} is not UTF-8 text (byte {e.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{what} {path} is not valid TOML: {e}") from None


PID_LOOPS = ("roll", "pitch", "yaw", "x", "y")
"""The loops of a gains file (``controllers.pid.LOOPS``)."""
PID_GAIN_KEYS = ("P", "I", "D", "N")
"""The gains of a loop (``controllers.pid.GAIN_KEYS``)."""
MAX_WEIGHT = 1e12
"""The largest weight entry accepted (the thesis's are at most about 10^5; the Riccati
equations lose every digit of the others long before 10^308)."""
MAX_GAIN = 1e8
"""The largest PID gain accepted (the thesis's are at most about 5 * 10^4)."""


def kind_of(data: dict) -> str:
    """``'lqg'`` for a file of weights (``Q_x``, ...), ``'pid'`` for one of gains."""
    return "lqg" if any(k in data for k in WEIGHT_KEYS) else "pid"


def check_data(data: dict, controller: str | None = None) -> dict:
    """Refuse, in one line naming the key, what a weights or gains file must not hold: a
    ``controller`` that is not a name (or, given ``controller``, names another kind), weights
    for the other kind, a value that is not a number (``true`` is not 1), a PID loop that is
    not a table, a gain or key unknown, an entry beyond :data:`MAX_WEIGHT` or
    :data:`MAX_GAIN`. Returns ``data``; the shapes and definiteness are checked where the
    design reads it."""
    named = data.get("controller")
    if named is not None and not isinstance(named, str):
        raise ValueError(f"controller = {named!r} must be a controller's name in quotes "
                         "(\"lqg\", \"pid\", ...)")
    kind = kind_of(data)
    if controller is not None:
        want = "pid" if controller == "pid" else "lqg"
        if kind != want:
            what = "LQG weights (Q_x, ...)" if kind == "lqg" else "PID gains (roll, ...)"
            raise ValueError(f"{what} given to --controller {controller}: use a file of "
                             f"{'PID gains' if want == 'pid' else 'LQG weights'}")
        if named is not None and ("pid" if named == "pid" else "lqg") != want:
            raise ValueError(f"controller = \"{named}\": the file is for {named}, not "
                             f"--controller {controller}")

    def numbers(key: str, value, bound: float) -> None:
        items = value if isinstance(value, list) else [value]
        for v in items:
            if isinstance(v, list):
                numbers(key, v, bound)
            elif isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"{key}: {str(v).lower() if isinstance(v, bool) else repr(v)}"
                                 " is not a number")
            elif abs(v) > bound:
                raise ValueError(f"{key}: {v:g} is beyond {bound:g}")

    if kind == "lqg":
        for k in WEIGHT_KEYS:
            if k in data:
                numbers(k, data[k], MAX_WEIGHT)
        return data
    for loop in PID_LOOPS:
        if loop not in data:
            continue
        g = data[loop]
        if not isinstance(g, dict):
            raise ValueError(f"{loop} = {g!r} must be a table of gains ([{loop}] with "
                             f"{', '.join(PID_GAIN_KEYS)})")
        unknown = sorted(set(g) - set(PID_GAIN_KEYS))
        if unknown:
            raise ValueError(f"{loop}: unknown gains {', '.join(unknown)} (expected "
                             f"{', '.join(PID_GAIN_KEYS)})")
        for k, v in g.items():
            numbers(f"{loop}.{k}", v, MAX_GAIN)
    return data


def preset_file(controller: str):
    """The file of the thesis's weights (or PID gains) for ``controller`` in ``static/weights/``
    (an ``importlib.resources`` path: a file of the installed package)."""
    try:
        name = PRESETS[controller]
    except KeyError:
        raise ValueError(f"no preset for controller {controller!r}") from None
    return resources.files("static").joinpath("weights", name)


def preset_data(controller: str) -> dict:
    """The thesis's weights (or PID gains) for ``controller`` from ``static/weights/``."""
    return tomllib.loads(preset_file(controller).read_text(encoding="utf-8"))
