"""Recording sets: one session split into files in sequence, and the names that stand for them.

``--record run.rrd --record-split 1h`` writes ``run-0001.rrd``, ``run-0002.rrd``, ... (the base
name's stem, a dash, the part number in at least four digits, the base name's suffix; part 10000
is ``run-10000.rrd``). Each part is a complete recording on its own (the static scene, the
parameters and the blueprint again; see ``app.record.writer``) and every part of a set has the
same Rerun recording id, so a viewer given several parts shows them as one recording.

Names a reader takes (:func:`recording_files`): a file that exists is that file; a base name
that does not exist as a file (``run.rrd``) means its parts, in order of their numbers.

A split value (:func:`parse_split`) is a duration of recorded time (``90s``, ``30min``, ``1h``)
or a size (``500MB``, ``2GB``; decimal units: 1 MB = 10^6 bytes, as the recorder's status shows
them); see :data:`SPLIT_HELP`.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

DURATION_UNITS = {"s": 1.0, "min": 60.0, "h": 3600.0}
SIZE_UNITS = {"kb": 1e3, "mb": 1e6, "gb": 1e9}
MIN_SPLIT_S = 10.0
"""Shortest duration a set may be split by [s]."""
MIN_SPLIT_BYTES = 1_000_000
"""Smallest size a set may be split by [bytes]."""
SPLIT_HELP = ("start a new file every DURATION of recorded time (s, min, h: 90s, 30min, 1h) or "
              "SIZE (kB, MB, GB, decimal: 500MB, 2GB); files FILE-0001.rrd, FILE-0002.rrd, ...")
PART_DIGITS = 4
_VALUE = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*([a-zA-Z]+)\s*$")


@dataclass(frozen=True)
class Split:
    """When a recording starts its next file: after ``seconds`` of recorded time, or before it
    would pass ``max_bytes``; exactly one of the two is set.

    Attributes
    ----------
    seconds : float, optional
        Recorded (session) time per file [s].
    max_bytes : int, optional
        Largest size of a file [bytes].
    text : str
        The value as given (for messages).
    """

    seconds: float | None = None
    max_bytes: int | None = None
    text: str = ""

    def __post_init__(self) -> None:
        if (self.seconds is None) == (self.max_bytes is None):
            raise ValueError("a split is either a duration or a size")
        if self.seconds is not None and not (math.isfinite(self.seconds) and self.seconds > 0):
            raise ValueError(f"split duration must be positive, got {self.seconds!r}")
        if self.max_bytes is not None and self.max_bytes <= 0:
            raise ValueError(f"split size must be positive, got {self.max_bytes!r}")

    def describe(self) -> str:
        """E.g. ``every 1 h of recorded time`` or ``at 500 MB``."""
        if self.seconds is not None:
            s = self.seconds
            for unit, f in (("h", 3600.0), ("min", 60.0)):
                if s >= f and (s / f) == round(s / f, 3):
                    return f"every {s / f:g} {unit} of recorded time"
            return f"every {s:g} s of recorded time"
        b = self.max_bytes
        return f"at {b / 1e9:g} GB" if b >= 1e9 else f"at {b / 1e6:g} MB"


def parse_split(text: str) -> Split:
    """A ``--record-split`` value: ``90s``, ``30min``, ``1h``, ``1.5h``, ``500MB``, ``2GB``.

    Raises
    ------
    ValueError
        An unknown unit, a value that is not a positive number, or less than
        :data:`MIN_SPLIT_S` / :data:`MIN_SPLIT_BYTES`; the message is one line.
    """
    m = _VALUE.match(str(text))
    if m is None:
        raise ValueError(f"--record-split {text!r}: expected a duration (90s, 30min, 1h) or a "
                         f"size (500MB, 2GB)")
    value, unit = float(m.group(1)), m.group(2)
    if unit in DURATION_UNITS:
        seconds = value * DURATION_UNITS[unit]
        if seconds < MIN_SPLIT_S:
            raise ValueError(f"--record-split {text!r}: at least {MIN_SPLIT_S:g} s")
        return Split(seconds=seconds, text=str(text).strip())
    if unit.lower() in SIZE_UNITS:
        size = int(round(value * SIZE_UNITS[unit.lower()]))
        if size < MIN_SPLIT_BYTES:
            raise ValueError(f"--record-split {text!r}: at least {MIN_SPLIT_BYTES / 1e6:g} MB")
        return Split(max_bytes=size, text=str(text).strip())
    raise ValueError(f"--record-split {text!r}: unknown unit {unit!r}; durations take s, min, "
                     f"h and sizes kB, MB, GB")


# ---------------------------------------------------------------------------- names
def part_path(base: str | os.PathLike, index: int) -> str:
    """The name of part ``index`` (1, 2, ...) of the set ``base``: ``run.rrd`` ->
    ``run-0001.rrd``."""
    if index < 1:
        raise ValueError(f"part numbers start at 1, got {index}")
    p = Path(os.fspath(base))
    return os.fspath(p.with_name(f"{p.stem}-{index:0{PART_DIGITS}d}{p.suffix}"))


def _part_pattern(base: str | os.PathLike) -> tuple[Path, re.Pattern]:
    p = Path(os.fspath(base))
    pat = re.compile(re.escape(p.stem) + r"-(\d{%d,})" % PART_DIGITS + re.escape(p.suffix) + "$")
    return p.parent, pat


def parts_of(base: str | os.PathLike) -> list[str]:
    """The existing parts of the set ``base``, in order of their numbers."""
    folder, pat = _part_pattern(base)
    try:
        names = os.listdir(folder if str(folder) else ".")
    except OSError:
        return []
    found = []
    for name in names:
        m = pat.match(name)
        if m and os.path.isfile(folder / name):
            found.append((int(m.group(1)), os.fspath(folder / name)))
    return [path for _, path in sorted(found)]


def part_number(path: str | os.PathLike) -> int | None:
    """The part number in a name such as ``run-0003.rrd`` (None if it has none)."""
    m = re.search(r"-(\d{%d,})$" % PART_DIGITS, Path(os.fspath(path)).stem)
    return int(m.group(1)) if m else None


def missing_parts(paths: Sequence[str]) -> list[int]:
    """Part numbers absent between the first and the last part of each set among ``paths``
    (sets told apart by their folder and base name), in order."""
    sets: dict[tuple[str, str], set[int]] = {}
    for p in paths:
        n = part_number(p)
        if n is not None:
            path = Path(os.fspath(p))
            base = re.sub(r"-\d{%d,}$" % PART_DIGITS, "", path.stem)
            sets.setdefault((str(path.parent), base), set()).add(n)
    return [n for have in sets.values() for n in range(min(have), max(have) + 1)
            if n not in have]


def recording_files(name: str | os.PathLike) -> list[str]:
    """The files ``name`` stands for: itself if it is a file, else the parts of the set it is the
    base name of.

    Raises
    ------
    ValueError
        Neither a file nor the base name of any part; a directory.
    """
    path = os.fspath(name)
    if os.path.isdir(path):
        raise ValueError(f"{path} is a directory, not a recording")
    if os.path.exists(path):
        return [path]
    parts = parts_of(path)
    if not parts:
        raise ValueError(f"no recording at {path} (nor {os.path.basename(part_path(path, 1))}, "
                         f"... of a split set)")
    return parts


def resolve_recordings(names: Sequence[str | os.PathLike]) -> list[str]:
    """Every file the ``names`` stand for (:func:`recording_files`), in the order given, each
    once."""
    out: list[str] = []
    seen: set[str] = set()
    for name in names:
        for f in recording_files(name):
            key = os.path.realpath(f)
            if key not in seen:
                seen.add(key)
                out.append(f)
    if not out:
        raise ValueError("no recording given")
    return out
