"""``rada compare LOG``: the real robot against the nonlinear simulation (thesis 5.5.1, offline).

The thesis validates its model by driving the simulation with the references the robot
followed and the battery voltages it reported, and comparing the two responses (procedure
5.5.1). This module does that for a finished run:

1. :func:`load_log` reads the robot's run, either the console's own capture (an ``.rrd`` that
   ``rada hardware --record`` wrote) or a CSV written by the robot's logger (columns in
   ``docs/compare.md``), into a :class:`RobotLog` on a 10 ms grid;
2. :func:`compare` runs :class:`app.shadow.ShadowSim` one controller period per row with the
   log's references and batteries, writes both into one hardware-mode ``.rrd`` (``/real`` from
   the log, ``/sim`` from the simulation), finds the thesis's step test in the references and
   computes :func:`controllers.metrics.step_metrics` for both, plus the RMS difference of every
   output;
3. :func:`add_arguments` / :func:`run_from_args` are the ``rada compare`` sub-command: a
   side-by-side table, or JSON with ``--json``.

Alignment: row ``k`` of a log is one controller period: the measurement ``y_k`` at ``t_k``, the
references in force and the commands computed from ``y_k``, the batteries during the period
(what the telemetry packet of that period carries, and how
:func:`controllers.steptest.run_step_test` stores its rows). The simulated row ``k`` is the
same: the shadow's measurement before its ``k``-th step and the commands of that step. So a log
of the simulator itself compares exactly equal to it.

Every bad input is a ``ValueError`` whose message names the problem (the file, the row, the
column); the command prints it as one line on stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy, as app.cli

import numpy as np  # noqa: E402

from rada_model.names import INPUT_NAMES, MOTOR_NAMES, OUTPUT_NAMES, REF_NAMES, Output# noqa: E402

DT = 0.01
"""The controller period and the grid every log is put on [s]."""
GRID_TOLERANCE_S = 0.5e-3
"""A log whose every timestamp lies within this of ``t0 + k * DT`` is used as it is; any other
is resampled onto that grid."""
MIN_PERIOD_S, MAX_PERIOD_S = 0.002, 0.05
"""A median sample interval outside these [s] is refused: not a 100 Hz log in seconds."""
GAP_NOTE_S = 0.1
"""Intervals longer than this are reported (they are interpolated across when resampling)."""
ZERO_REF = 1e-6
"""A velocity reference with ``|v| <= ZERO_REF`` [m/s] counts as zero for the step detection."""
STEP_FLAT = 1e-6
"""Relative (and absolute, m/s) tolerance for a step's reference to count as constant."""

CONTROLLERS = ("pid", "lqg", "lqg-split", "lqg-pendulum-openloop")
"""The controllers the shadow simulation runs (``app.shadow.SHADOW_CONTROLLERS``)."""
POSITION_NAMES = ("x", "y")
BATTERY_NAMES = ("V_quad", "V_bat")
CSV_REQUIRED = ("t",) + OUTPUT_NAMES + POSITION_NAMES + REF_NAMES + BATTERY_NAMES
"""CSV columns a log must have (SI units; see ``docs/compare.md``)."""
CSV_OPTIONAL = INPUT_NAMES + MOTOR_NAMES + ("controller",)
"""CSV columns a log may have; absent commands are NaN (``not logged``)."""
CSV_NONE_LABELS = ("", "none")
"""``controller`` cells that say nothing about the controller."""
RMS_KEYS = tuple(n + ("_deg" if i <= Output.PSI else "_mps") for i, n in enumerate(OUTPUT_NAMES))
"""Keys of :attr:`CompareResult.rms`: angles in degrees, velocities in m/s (as the metrics)."""
AXIS_COLUMNS = {"x": (Output.XDOT, Output.THETA), "y": (Output.YDOT, Output.PHI)}
"""Per axis: the velocity output and the mast angle of its metrics (pitch for x, roll for y)."""


# ---------------------------------------------------------------------------- the log
@dataclass(frozen=True, eq=False)
class RobotLog:
    """One run of a robot on a 10 ms grid: what :func:`load_log` returns.

    Every array is read-only, one row per controller period, columns in the model's order
    (:mod:`rada_model.names`).

    Attributes
    ----------
    t : (N,) ndarray
        The robot's clock [s] (``robot_time``); increasing, ``DT`` apart.
    y : (N, 5) ndarray
        Measured outputs phi, theta, psi [rad], xdot, ydot [m/s] (``OUTPUT_NAMES``).
    positions : (N, 2) ndarray
        Measured x, y [m].
    refs : (N, 5) ndarray
        References in force (``REF_NAMES``).
    batteries : (N, 2) ndarray
        V_quad, V_bat [V]; NaN where a recording has no reading at all (the simulation then
        uses the parameter set's nominal voltages).
    U : (N, 5) ndarray
        Controller commands (``INPUT_NAMES``) [PWM]; NaN if the log has none.
    motors : (N, 8) ndarray
        Motor commands after mixing (``MOTOR_NAMES``) [PWM]; NaN if the log has none.
    controller : str
        The controller the robot ran (one of :data:`CONTROLLERS`).
    controller_from_log : bool
        True if the log named the controller, False if ``controller`` is the default.
    source : str
        The file it came from.
    resampled : bool
        True if the timestamps were irregular and the log was resampled onto the grid.
    notes : tuple of str
        What the loader noticed (resampling, gaps, controller changes, a missing footer).
    """

    t: np.ndarray
    y: np.ndarray
    positions: np.ndarray
    refs: np.ndarray
    batteries: np.ndarray
    U: np.ndarray
    motors: np.ndarray
    controller: str = "lqg"
    controller_from_log: bool = False
    source: str = ""
    resampled: bool = False
    notes: tuple[str, ...] = ()

    @property
    def n(self) -> int:
        """Number of rows."""
        return int(self.t.shape[0])

    @property
    def sim_time(self) -> np.ndarray:
        """Session time of each row, ``t - t[0]`` [s]."""
        return self.t - self.t[0]

    @property
    def duration(self) -> float:
        """``t[-1] - t[0]`` [s]."""
        return float(self.t[-1] - self.t[0])


def _frozen(a: np.ndarray) -> np.ndarray:
    arr = np.array(a, dtype=float)
    arr.setflags(write=False)
    return arr


def load_log(path: str | os.PathLike, controller: str = "lqg") -> RobotLog:
    """Read a robot's run from an ``.rrd`` (``rada hardware --record``) or a ``.csv``.

    a) ``.rrd``: the ``/real/...`` and ``/ref/...`` signals of a hardware-mode recording of
       :mod:`app.recorder`, row by row on ``sim_time``; ``t`` is each row's ``robot_time``
       (``sim_time`` if the robot did not report its clock). References and batteries missing
       on a row hold their previous value (references are zero, batteries the first reading,
       before the first). The controller is the first ``controller: ...`` event of ``/events``.
    b) ``.csv``: a header row and one row per period; columns :data:`CSV_REQUIRED`, optionally
       :data:`CSV_OPTIONAL`, others ignored; SI units; lines starting with ``#`` and blank
       lines are skipped. See ``docs/compare.md``.

    Either way ``t`` must increase. A log whose timestamps all lie within
    :data:`GRID_TOLERANCE_S` of a 10 ms grid is kept as it is; otherwise it is resampled onto
    ``t0 + k * DT`` (linear interpolation; references by zero-order hold) and
    :attr:`RobotLog.resampled` is set.

    Parameters
    ----------
    path : str or PathLike
        The log; the extension (``.rrd`` or ``.csv``, any case) says which kind.
    controller : str
        The controller to assume when the log does not name one.

    Returns
    -------
    RobotLog

    Raises
    ------
    ValueError
        Unreadable file, unknown extension, missing column, a cell that is not a number or not
        finite (named by row, line and column), ``t`` not increasing, an empty log, a log not
        sampled at about 100 Hz, an unknown controller.
    """
    name = os.fspath(path)
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; choose one of "
                         f"{', '.join(CONTROLLERS)}")
    ext = Path(name).suffix.lower()
    if ext not in (".csv", ".rrd"):
        raise ValueError(f"{name}: unknown log type {ext or '(no extension)'!r}; expected .csv "
                         "(the robot's logger) or .rrd (rada hardware --record)")
    if not os.path.exists(name):
        raise ValueError(f"cannot read {name}: no such file")
    if os.path.isdir(name):
        raise ValueError(f"cannot read {name}: it is a directory")
    if ext == ".csv":
        cols, label, notes = _read_csv(name)
    else:
        cols, label, notes = _read_rrd(name)
    from_log = label is not None
    return _regularise(name, cols, label if from_log else controller, from_log, notes)


# ---------------------------------------------------------------------------- CSV
def _read_csv(name: str) -> tuple[dict[str, np.ndarray], str | None, list[str]]:
    """Columns of a CSV log (``t``, ``y``, ...), the controller it names, notes."""
    try:
        f = open(name, newline="", encoding="utf-8-sig")
    except OSError as e:
        raise ValueError(f"cannot read {name}: {e.strerror or e}") from None
    rows: list[tuple[int, list[str]]] = []
    header: list[str] | None = None
    header_line = 0
    with f:
        reader = csv.reader(f)
        try:
            for cells in reader:
                if not cells or all(not c.strip() for c in cells):
                    continue
                if cells[0].lstrip().startswith("#"):
                    continue
                if header is None:
                    header, header_line = [c.strip() for c in cells], reader.line_num
                else:
                    rows.append((reader.line_num, cells))
        except UnicodeDecodeError:
            raise ValueError(f"cannot read {name}: not a UTF-8 text file") from None
        except (csv.Error, OSError) as e:
            raise ValueError(f"cannot read {name} (line {reader.line_num}): {e}") from None
    if header is None:
        raise ValueError(f"{name}: empty log: no header row (expected columns "
                         f"{','.join(CSV_REQUIRED)})")
    if len(header) == 1 and any(sep in header[0] for sep in ";\t"):
        raise ValueError(f"{name}: the header is not comma-separated (line {header_line})")
    seen: set[str] = set()
    for h in header:
        if h in seen:
            raise ValueError(f"{name}: column {h!r} appears twice in the header "
                             f"(line {header_line})")
        seen.add(h)
    missing = [c for c in CSV_REQUIRED if c not in seen]
    if missing:
        raise ValueError(f"{name}: missing column{'s' if len(missing) > 1 else ''} "
                         f"{', '.join(missing)} (line {header_line} is the header)")
    if not rows:
        raise ValueError(f"{name}: empty log: a header but no data rows")
    idx = {h: i for i, h in enumerate(header)}
    numeric = [c for c in CSV_REQUIRED + CSV_OPTIONAL if c in idx and c != "controller"]
    width = len(header)
    for r, (line, cells) in enumerate(rows, start=1):
        if len(cells) != width:
            raise ValueError(f"{name}: row {r} (line {line}) has {len(cells)} cells, the header "
                             f"has {width}")
    table = _parse_numbers(name, rows, [idx[c] for c in numeric], numeric)
    cols = {c: table[:, j] for j, c in enumerate(numeric)}

    label: str | None = None
    notes: list[str] = []
    if "controller" in idx:
        ci = idx["controller"]
        labels = []
        for r, (line, cells) in enumerate(rows, start=1):
            v = cells[ci].strip()
            if v in CSV_NONE_LABELS:
                continue
            if v not in CONTROLLERS:
                raise ValueError(f"{name}: row {r} (line {line}), column controller: unknown "
                                 f"controller {v!r}; expected one of {', '.join(CONTROLLERS)} "
                                 f"or none")
            if not labels or labels[-1] != v:
                labels.append(v)
        if labels:
            label = labels[0]
            if len(labels) > 1:
                notes.append(f"the controller changes during the log ({' -> '.join(labels)}); "
                             f"the simulation runs {label}")
    out = {"t": cols["t"],
           "y": np.column_stack([cols[n] for n in OUTPUT_NAMES]),
           "positions": np.column_stack([cols[n] for n in POSITION_NAMES]),
           "refs": np.column_stack([cols[n] for n in REF_NAMES]),
           "batteries": np.column_stack([cols[n] for n in BATTERY_NAMES])}
    n = len(rows)
    for key, names in (("U", INPUT_NAMES), ("motors", MOTOR_NAMES)):
        present = [c for c in names if c in cols]
        if present and len(present) != len(names):
            absent = [c for c in names if c not in cols]
            raise ValueError(f"{name}: missing column{'s' if len(absent) > 1 else ''} "
                             f"{', '.join(absent)} (the {key} columns {names[0]}..{names[-1]} "
                             f"come all or none)")
        out[key] = (np.column_stack([cols[c] for c in names]) if present
                    else np.full((n, len(names)), np.nan))
    out["_lines"] = np.array([line for line, _ in rows])
    return out, label, notes


def _parse_numbers(name: str, rows: list[tuple[int, list[str]]], cidx: list[int],
                   cnames: list[str]) -> np.ndarray:
    """The numeric cells as an (n, len(cidx)) float array; non-numbers and non-finite values
    raise with the row, line and column."""
    cells = [[cells[i] for i in cidx] for _, cells in rows]
    try:
        table = np.array(cells, dtype=float)
    except ValueError:
        table = None
    if table is None:  # find the first bad cell
        for r, (line, row) in enumerate(rows, start=1):
            for i, c in zip(cidx, cnames):
                try:
                    float(row[i])
                except ValueError:
                    what = "is empty" if not row[i].strip() else f"is not a number: {row[i]!r}"
                    raise ValueError(f"{name}: row {r} (line {line}), column {c} "
                                     f"{what}") from None
        raise ValueError(f"{name}: cannot parse the numbers")  # pragma: no cover
    bad = ~np.isfinite(table)
    if bad.any():
        r, j = np.argwhere(bad)[0]
        line = rows[r][0]
        raise ValueError(f"{name}: row {r + 1} (line {line}), column {cnames[j]} is "
                         f"{rows[r][1][cidx[j]].strip()!r}, not a finite number (rows are "
                         f"never dropped: fix or cut the log)")
    return table


# ---------------------------------------------------------------------------- .rrd
def _rrd_paths() -> dict[str, tuple[str, ...]]:
    from app.recorder import entity
    return {"y": tuple(entity("real", n) for n in OUTPUT_NAMES),
            "positions": tuple(entity("real", n) for n in POSITION_NAMES),
            "U": tuple(entity("real", n) for n in INPUT_NAMES),
            "motors": tuple(entity("real", "motors/" + n) for n in MOTOR_NAMES),
            "batteries": tuple(entity("real", n) for n in BATTERY_NAMES),
            "refs": tuple(entity("ref", n) for n in REF_NAMES)}


def _read_rrd(name: str) -> tuple[dict[str, np.ndarray], str | None, list[str]]:
    """Columns of the ``/real`` rows of a hardware recording, its controller, notes."""
    import pyarrow.compute as pc
    from rerun.chunk import ChunkStore, RrdReader

    from app.recorder import ROBOT_TIME, SIM_TIME

    notes: list[str] = []
    groups = _rrd_paths()
    paths = [p for ps in groups.values() for p in ps]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            chunks = RrdReader(name).stream().filter(content=paths + ["/events"]).to_chunks()
            store = ChunkStore.from_chunks([c for c in chunks if c.entity_path != "/events"])
            table = store.reader(index=SIM_TIME, contents=paths).to_arrow_table()
        except Exception as e:  # noqa: BLE001 - rerun raises assorted errors on bad files
            msg = " ".join(str(e).split()) or type(e).__name__
            raise ValueError(f"cannot read {name} as a Rerun recording: {msg}") from None
        # Events straight from their chunks: the dataframe view keeps one row per instant, and
        # a controller change and a message often share one.
        events: list[tuple[int, bytes, str]] = []
        for c in chunks:
            if c.entity_path != "/events":
                continue
            with contextlib.suppress(Exception):
                for row in c.to_record_batch().to_pylist():
                    when = row.get(SIM_TIME)
                    ns = 0 if when is None else int(when.value)
                    for text in row.get("TextLog:text") or ():
                        events.append((ns, row.get("rerun.controls.RowId") or b"", text))
        events.sort(key=lambda e: (e[0], e[1]))
    for w in caught:
        text = " ".join(str(w.message).split())
        if text and text not in notes:
            notes.append(f"reading the recording: {text}")

    def column(path: str):
        key = f"{path}:Scalars:scalars"
        return table.column(key) if key in table.column_names else None

    anchor = column(groups["y"][Output.XDOT])
    if anchor is None or table.num_rows == 0:
        raise ValueError(f"{name}: no /real data: not a hardware recording of the robot "
                         "(rada hardware --record FILE.rrd)")
    sim_t = _seconds(table.column(SIM_TIME))
    order = np.argsort(sim_t, kind="stable")
    sim_t = sim_t[order]

    def values(path: str) -> tuple[np.ndarray, np.ndarray]:
        col = column(path)
        if col is None:
            n = table.num_rows
            return np.full(n, np.nan), np.zeros(n, dtype=bool)
        v = pc.list_element(col, 0).to_numpy(zero_copy_only=False).astype(float)
        ok = pc.is_valid(col).to_numpy(zero_copy_only=False).astype(bool)
        return v[order], ok[order]

    _, real = values(groups["y"][Output.XDOT])
    if not real.any():
        raise ValueError(f"{name}: empty log: the recording has no /real rows")
    t_rows = sim_t[real]
    rows = np.flatnonzero(real)
    out: dict[str, np.ndarray] = {}
    for key in ("y", "positions", "U", "motors"):
        cols = []
        for path in groups[key]:
            v, ok = values(path)
            if key in ("y", "positions") and not ok[rows].all():
                k = int(np.flatnonzero(~ok[rows])[0])
                raise ValueError(f"{name}: row {k + 1} (sim_time {t_rows[k]:.3f} s) has no "
                                 f"{path}")
            cols.append(np.where(ok, v, np.nan)[rows])
        out[key] = np.column_stack(cols)
    # References and batteries: zero-order hold of the latest row at or before each /real row.
    for key, before in (("refs", "zero"), ("batteries", "first")):
        cols = []
        for path in groups[key]:
            v, ok = values(path)
            t_have, v_have = sim_t[ok], v[ok]
            if v_have.size == 0:
                if key == "refs":
                    raise ValueError(f"{name}: the recording has no {path}: no references to "
                                     "drive the simulation with")
                cols.append(np.full(rows.size, np.nan))
                continue
            i = np.searchsorted(t_have, t_rows, side="right") - 1
            fill = 0.0 if before == "zero" else v_have[0]
            cols.append(np.where(i >= 0, v_have[np.maximum(i, 0)], fill))
        out[key] = np.column_stack(cols)
    if np.isnan(out["batteries"]).all():
        notes.append("the recording has no battery voltages: the simulation uses the nominal ones")

    robot_col = table.column(ROBOT_TIME) if ROBOT_TIME in table.column_names else None
    if robot_col is not None:
        rt = _seconds(robot_col)[order][rows]
        have = np.isfinite(rt)
    else:
        rt, have = None, np.zeros(rows.size, dtype=bool)
    if have.all():
        out["t"] = rt
    else:
        out["t"] = t_rows
        if have.any():
            notes.append("robot_time is missing on some rows: the log is timed by sim_time")
    for key in ("y", "positions", "refs"):
        bad = ~np.isfinite(out[key])
        if bad.any():
            k = int(np.argwhere(bad)[0][0])
            raise ValueError(f"{name}: row {k + 1} (sim_time {t_rows[k]:.3f} s) has a value that "
                             f"is not finite in {key} (rows are never dropped)")
    out["_sim_time"] = t_rows

    label = None
    labels: list[str] = []
    for _, _, text in events:
        if text.startswith("controller: "):
            v = text[len("controller: "):].strip()
            if not labels or labels[-1] != v:
                labels.append(v)
    known = [v for v in labels if v in CONTROLLERS]
    if known:
        label = known[0]
    if len(labels) > 1 or (labels and not known):
        notes.append(f"controllers in the recording: {' -> '.join(labels)}"
                     + (f"; the simulation runs {label}" if label else ""))
    return out, label, notes


def _seconds(col) -> np.ndarray:
    """A duration/timestamp arrow column as float seconds (NaN for null)."""
    import pyarrow as pa
    import pyarrow.compute as pc
    ok = pc.is_valid(col).to_numpy(zero_copy_only=False).astype(bool)
    ns = pc.cast(col, pa.int64()).to_numpy(zero_copy_only=False)
    out = np.where(ok, np.nan_to_num(ns.astype(float)), np.nan) / 1e9
    return out


# ---------------------------------------------------------------------------- the grid
def _where(cols: dict, k: int) -> str:
    """'row k+1 (line L)' or 'row k+1 (sim_time ...)' for messages."""
    if "_lines" in cols:
        return f"row {k + 1} (line {int(cols['_lines'][k])})"
    if "_sim_time" in cols:
        return f"row {k + 1} (sim_time {cols['_sim_time'][k]:.3f} s)"
    return f"row {k + 1}"


def _regularise(name: str, cols: dict, controller: str, from_log: bool,
                notes: list[str]) -> RobotLog:
    t = np.asarray(cols["t"], dtype=float)
    n = t.size
    if n == 0:
        raise ValueError(f"{name}: empty log: no rows")
    d = np.diff(t)
    if d.size and not np.all(d > 0):
        k = int(np.flatnonzero(~(d > 0))[0]) + 1
        raise ValueError(f"{name}: {_where(cols, k)}: t = {float(t[k])!r} s is not after the "
                         f"previous row's {float(t[k - 1])!r} s (t must increase)")
    data = {k: np.asarray(cols[k], dtype=float)
            for k in ("y", "positions", "refs", "batteries", "U", "motors")}
    resampled = False
    if n >= 2:
        med = float(np.median(d))
        if not MIN_PERIOD_S <= med <= MAX_PERIOD_S:
            raise ValueError(f"{name}: rows are {med * 1e3:.6g} ms apart ({1.0 / med:.4g} Hz); "
                             "expected about 100 Hz with t in seconds")
        big = float(d.max())
        if big > GAP_NOTE_S:
            k = int(np.argmax(d))
            notes.append(f"largest gap in the log: {big:.3f} s after t = {t[k]:.3f} s")
        ideal = t[0] + np.arange(n) * DT
        off = float(np.max(np.abs(t - ideal)))
        if off > GRID_TOLERANCE_S:
            k_max = int(math.floor((t[-1] - t[0]) / DT + 1e-9))
            grid = t[0] + np.arange(k_max + 1) * DT
            for key in ("y", "positions", "batteries", "U", "motors"):
                a = data[key]
                data[key] = np.column_stack([np.interp(grid, t, a[:, j])
                                             for j in range(a.shape[1])])
            hold = np.searchsorted(t, grid + 1e-9, side="right") - 1
            data["refs"] = data["refs"][hold]
            notes.append(f"timestamps irregular (intervals {d.min() * 1e3:.2f}..{big * 1e3:.2f} "
                         f"ms, up to {off * 1e3:.2f} ms off a 10 ms grid): resampled onto a "
                         f"10 ms grid ({n} -> {grid.size} rows; references held)")
            t = grid
            resampled = True
    return RobotLog(t=_frozen(t), **{k: _frozen(v) for k, v in data.items()},
                    controller=controller, controller_from_log=from_log, source=name,
                    resampled=resampled, notes=tuple(notes))


# ---------------------------------------------------------------------------- the step test
@dataclass(frozen=True)
class StepTest:
    """A velocity step found in a log's references (the thesis's 0 -> v -> 0 test).

    Attributes
    ----------
    axis : str
        'x' or 'y'.
    v_ref : float
        The step size [m/s].
    t_step, t_stop : float
        Session times (``t - t0``) of the step and of the return to 0 [s].
    t_end : float
        End of the metrics window: the next time a velocity reference leaves 0, or the end of
        the log [s].
    k_step, k_stop, k_end : int
        The matching row indices (``k_end`` is exclusive).
    """

    axis: str
    v_ref: float
    t_step: float
    t_stop: float
    t_end: float
    k_step: int
    k_stop: int
    k_end: int

    def to_json(self) -> dict:
        return {"axis": self.axis, "v_ref_mps": self.v_ref, "t_step_s": self.t_step,
                "t_stop_s": self.t_stop, "t_end_s": self.t_end}


def find_step(refs: np.ndarray, sim_time: np.ndarray) -> tuple[StepTest | None, list[str]]:
    """The first velocity step 0 -> v -> 0 in ``refs``, on either axis.

    A step is a row where the axis's velocity reference leaves 0 (``|v| > ZERO_REF``) after at
    least one zero row, stays at that value (within :data:`STEP_FLAT`) and returns to 0. Its
    metrics window ends where a velocity reference next leaves 0 (or at the end of the log).

    Parameters
    ----------
    refs : (N, 5) array
        References, ``REF_NAMES`` order.
    sim_time : (N,) array
        Session time of each row [s].

    Returns
    -------
    step : StepTest or None
    notes : list of str
        Why no step was found, or what else the references do.
    """
    refs = np.asarray(refs, dtype=float)
    n = refs.shape[0]
    moving = np.abs(refs[:, [Output.XDOT, Output.YDOT]]) > ZERO_REF
    found: list[StepTest] = []
    reasons: list[str] = []
    for axis, (vcol, _) in AXIS_COLUMNS.items():
        r = refs[:, vcol]
        nz = np.abs(r) > ZERO_REF
        if not nz.any():
            continue
        starts = np.flatnonzero(nz[1:] & ~nz[:-1]) + 1
        if starts.size == 0:
            reasons.append(f"the {axis} velocity reference is non-zero from the first row")
            continue
        i = int(starts[0])
        after = np.flatnonzero(~nz[i:])
        if after.size == 0:
            reasons.append(f"the {axis} velocity reference leaves 0 at {sim_time[i]:.3f} s "
                           "and never returns")
            continue
        j = i + int(after[0])
        v = float(r[i])
        if np.max(np.abs(r[i:j] - v)) > STEP_FLAT * (1.0 + abs(v)):
            reasons.append(f"the {axis} velocity reference varies between {sim_time[i]:.3f} s "
                           f"and {sim_time[j]:.3f} s: not a step")
            continue
        later = np.flatnonzero(moving[j:].any(axis=1))
        k_end = j + int(later[0]) if later.size else n
        t_end = float(sim_time[k_end]) if k_end < n else float(sim_time[-1])
        found.append(StepTest(axis, v, float(sim_time[i]), float(sim_time[j]), t_end, i, j,
                              k_end))
    if not found:
        if not reasons:
            reasons.append("no velocity reference leaves 0")
        return None, reasons
    step = min(found, key=lambda s: s.k_step)
    notes = []
    other = "y" if step.axis == "x" else "x"
    ocol = AXIS_COLUMNS[other][0]
    if np.any(np.abs(refs[step.k_step:step.k_stop, ocol]) > ZERO_REF):
        notes.append(f"the {other} velocity reference is non-zero during the {step.axis} step")
    if step.k_end < n:
        notes.append(f"the metrics window ends at {step.t_end:.3f} s, where a velocity "
                     "reference leaves 0 again")
    return step, notes


def _metrics(sim_time: np.ndarray, y: np.ndarray, step: StepTest) -> dict:
    from controllers.metrics import step_metrics
    vcol, acol = AXIS_COLUMNS[step.axis]
    w = slice(0, step.k_end)
    return step_metrics(sim_time[w], y[w, vcol], y[w, acol], step.t_step, step.t_stop,
                        step.v_ref)


def rms_difference(real_y: np.ndarray, sim_y: np.ndarray) -> dict[str, float]:
    """RMS of ``real - sim`` per output over all rows (:data:`RMS_KEYS`: deg, m/s)."""
    d = np.asarray(real_y, dtype=float) - np.asarray(sim_y, dtype=float)
    rms = np.sqrt(np.mean(d * d, axis=0))
    out = {}
    for i, key in enumerate(RMS_KEYS):
        out[key] = float(math.degrees(rms[i]) if i <= Output.PSI else rms[i])
    return out


# ---------------------------------------------------------------------------- compare
@dataclass(frozen=True, eq=False)
class CompareResult:
    """The outcome of :func:`compare`.

    Attributes
    ----------
    log : RobotLog
        The real run.
    sim : RobotLog
        The simulated run on the same rows (same ``t``, references and batteries; ``y``,
        ``positions``, ``U``, ``motors`` are the shadow simulation's).
    sim_states : (N, 18) ndarray
        The simulator's full state per row (``STATE_NAMES``).
    sim_status : str
        'ok', or why the simulation stopped (e.g. fallen).
    controller, params : str
        The controller the simulation ran and its parameter set.
    step : StepTest or None
        The step test found in the references.
    real_metrics, sim_metrics, difference : dict or None
        :data:`controllers.metrics.METRIC_KEYS` of the real and simulated run and
        ``real - sim`` (``None`` where a metric is); ``None`` without a step.
    rms : dict
        RMS of ``real - sim`` per output (:data:`RMS_KEYS`).
    out : str or None
        The ``.rrd`` written.
    rows_logged : dict
        Rows confirmed in the ``.rrd`` per source ('real', 'sim', 'ref').
    recording : str
        The recorder's final status line.
    recording_failed : bool
    notes : tuple of str
    """

    log: RobotLog
    sim: RobotLog
    sim_states: np.ndarray
    sim_status: str
    controller: str
    params: str
    step: StepTest | None
    real_metrics: dict | None
    sim_metrics: dict | None
    difference: dict | None
    rms: dict
    out: str | None
    rows_logged: dict = field(default_factory=dict)
    recording: str = ""
    recording_failed: bool = False
    notes: tuple[str, ...] = ()

    def to_json(self) -> dict:
        """The ``--json`` object (``null`` for metrics that are ``None``)."""
        return {"log": self.log.source, "out": self.out, "controller": self.controller,
                "params": self.params, "axis": self.step.axis if self.step else None,
                "step": self.step.to_json() if self.step else None,
                "real": self.real_metrics, "sim": self.sim_metrics,
                "difference": self.difference, "rms": self.rms, "rows": self.log.n,
                "duration_s": self.log.duration, "resampled": self.log.resampled,
                "sim_status": self.sim_status, "rows_logged": dict(self.rows_logged),
                "recording": self.recording, "notes": list(self.notes)}


def compare(log: RobotLog, params, controller: str | None = None,
            out_rrd: str | os.PathLike | None = None) -> CompareResult:
    """Run the shadow simulation on ``log``'s references and batteries and compare.

    One :class:`app.shadow.ShadowSim` period per row. If ``out_rrd`` is given, a hardware-mode
    recording is written with ``/real`` from the log (``sim_time = t - t0``, ``robot_time =
    t``), ``/sim`` from the simulation, ``/ref`` the references, the controller on ``/events``
    and the metric tables (``real ...``, ``sim ...``, ``rms real - sim``) on ``/metrics``.

    Parameters
    ----------
    log : RobotLog
    params : rada_model.parameters.Params
        The model to simulate (the thesis's: ``parameter_set("table-4.5")``).
    controller : str, optional
        The controller to simulate (default: the log's).
    out_rrd : str or PathLike, optional
        The ``.rrd`` to write (overwritten).

    Returns
    -------
    CompareResult

    Raises
    ------
    ValueError
        Unknown controller, or an ``out_rrd`` that cannot be written.
    """
    from app.recorder import open_recorder
    from app.shadow import ShadowSim
    from app.snapshot import Sample, Snapshot, frozen

    ctrl = controller or log.controller
    if ctrl not in CONTROLLERS:
        raise ValueError(f"unknown controller {ctrl!r}; choose one of {', '.join(CONTROLLERS)}")
    shadow = ShadowSim(params, ctrl)
    n = log.n
    st = log.sim_time
    sy, sp, su, sm = np.empty((n, 5)), np.empty((n, 2)), np.empty((n, 5)), np.empty((n, 8))
    sb = np.empty((n, 2))
    states = np.empty((n, shadow.sim.state.shape[0]))
    notes = list(log.notes)
    status, fell_at = "ok", None
    rec = None
    if out_rrd is not None:
        rec = open_recorder(os.fspath(out_rrd), "hardware", params,
                            recording_name=f"compare {Path(log.source).name or 'log'}")
    try:
        message = (f"rada compare: /real = {log.source or 'log'}, /sim = shadow simulation "
                   f"({params.name}, {ctrl})")
        for k in range(n):
            pre = shadow.sample()
            post = shadow.step(log.refs[k], log.batteries[k])
            sy[k], sp[k], su[k], sm[k] = pre.y, pre.positions, post.U, post.motors
            sb[k], states[k] = post.batteries, pre.state
            if pre.status != "ok" and fell_at is None:
                status, fell_at = pre.status, float(st[k])
            if rec is not None:
                bat = log.batteries[k]
                real = Sample(t=float(log.t[k]), y=log.y[k], positions=log.positions[k],
                              U=log.U[k], motors=log.motors[k],
                              batteries=bat if np.all(np.isfinite(bat)) else None)
                sim = Sample(t=pre.t, y=pre.y, positions=pre.positions, U=post.U,
                             motors=post.motors, state=pre.state, batteries=post.batteries,
                             status=pre.status)
                rec.log_snapshot(Snapshot(k=k, t=float(st[k]), mode="hardware", controller=ctrl,
                                          refs=frozen(log.refs[k]), main=real, shadow=sim,
                                          robot_time=float(log.t[k]), message=message))
        if fell_at is not None:
            notes.append(f"the simulation stopped ({status}) at {fell_at:.3f} s")
        step, step_notes = find_step(log.refs, st)
        if step is None:
            notes.append("no step test found in the references: " + "; ".join(step_notes))
            real_m = sim_m = diff = None
        else:
            notes.extend(step_notes)
            real_m = _metrics(st, log.y, step)
            sim_m = _metrics(st, sy, step)
            diff = {k: (None if real_m[k] is None or sim_m[k] is None
                        else float(real_m[k] - sim_m[k])) for k in real_m}
        rms = rms_difference(log.y, sy)
        if rec is not None:
            if step is not None:
                tag = f"{ctrl} {step.axis}"
                rec.log_metrics(f"real {tag}", real_m)
                rec.log_metrics(f"sim {tag}", sim_m)
            rec.log_metrics("rms real - sim", rms)
    finally:
        if rec is not None:
            rec.close()
    sim_log = RobotLog(t=log.t, y=_frozen(sy), positions=_frozen(sp), refs=log.refs,
                       batteries=_frozen(sb), U=_frozen(su), motors=_frozen(sm), controller=ctrl,
                       controller_from_log=False, source=f"simulation ({params.name})")
    if rec is not None and rec.failed:
        notes.append(f"the recording failed: {rec.status}")
    return CompareResult(log=log, sim=sim_log, sim_states=_frozen(states), sim_status=status,
                         controller=ctrl, params=params.name, step=step, real_metrics=real_m,
                         sim_metrics=sim_m, difference=diff, rms=rms,
                         out=None if out_rrd is None else os.fspath(out_rrd),
                         rows_logged=dict(rec.rows_logged) if rec is not None else {},
                         recording=rec.status if rec is not None else "",
                         recording_failed=bool(rec is not None and rec.failed),
                         notes=tuple(notes))


# ---------------------------------------------------------------------------- command line
METRIC_UNITS = {"rise_s": "s", "stop_s": "s", "overshoot_mps": "m/s", "peak_accel_deg": "deg",
                "peak_stop_deg": "deg", "reject_accel_s": "s", "reject_stop_s": "s"}


def default_out(log_path: str | os.PathLike) -> str:
    """``LOG`` with its suffix replaced by ``.compare.rrd``."""
    return os.fspath(Path(log_path).with_suffix(".compare.rrd"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``rada compare`` arguments to ``parser``.

    ``LOG``, ``--out FILE.rrd``, ``--controller``, ``--params``, ``--json``.
    """
    from rada_model.parameter_sets import PARAM_SETS
    parser.add_argument("log", metavar="LOG",
                        help="the robot's run: FILE.rrd (rada hardware --record) or FILE.csv "
                             "(columns in docs/compare.md)")
    parser.add_argument("--out", metavar="FILE.rrd",
                        help="the comparison recording (default: LOG with suffix .compare.rrd)")
    parser.add_argument("--controller", choices=CONTROLLERS, default=None,
                        help="controller to simulate (default: the log's, else lqg)")
    parser.add_argument("--params", choices=PARAM_SETS, default="table-4.5",
                        help="the model to simulate (default table-4.5, the thesis's)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _fmt(v, width: int = 11) -> str:
    if v is None:
        return "never".rjust(width)
    return f"{v:.4g}".rjust(width) if abs(v) < 1e-3 and v != 0 else f"{v:.3f}".rjust(width)


def format_result(res: CompareResult) -> str:
    """The readable report: a metric | real | simulated | real - sim table, RMS, notes."""
    log = res.log
    if res.controller != log.controller:
        src = "--controller"
    else:
        src = "from the log" if log.controller_from_log else "default"
    lines = [f"RADA compare: {log.source} ({log.n} rows, {log.duration:.2f} s"
             f"{', resampled' if log.resampled else ''}) against the model {res.params}, "
             f"controller {res.controller} ({src}); simulation {res.sim_status}", ""]
    if res.step is not None:
        s = res.step
        lines.append(f"step test: {s.axis} axis, 0 -> {s.v_ref:.3f} m/s at {s.t_step:.3f} s, "
                     f"back to 0 at {s.t_stop:.3f} s (window to {s.t_end:.3f} s)")
        lines.append("")
        lines.append(f"  {'metric':<16}{'real':>11}{'simulated':>11}{'real - sim':>11}  unit")
        for k in res.real_metrics:
            lines.append(f"  {k:<16}{_fmt(res.real_metrics[k])}{_fmt(res.sim_metrics[k])}"
                         f"{_fmt(res.difference[k])}  {METRIC_UNITS.get(k, '')}")
    else:
        lines.append("step test: none found")
    lines += ["", "  RMS real - sim over the whole log:"]
    for k, v in res.rms.items():
        name, unit = k.rsplit("_", 1)
        lines.append(f"  {name:<16}{v:>11.4g}  {'deg' if unit == 'deg' else 'm/s'}")
    if res.notes:
        lines += [""] + [f"  note: {n}" for n in res.notes]
    if res.out is not None:
        lines += ["", f"recording: {res.out} ({res.recording}); view with: rerun {res.out}"]
    return "\n".join(lines)


def _same_file(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def run_from_args(args: argparse.Namespace) -> int:
    """Run ``rada compare`` from parsed arguments: print the report, write the ``.rrd``.

    Returns
    -------
    int
        0 on success, 1 if the recording failed, 2 on bad input (one line on stderr).
    """
    from rada_model.parameter_sets import parameter_set
    out = args.out or default_out(args.log)  # errors: app.cli.main makes them one line
    if os.path.exists(args.log) and _same_file(out, args.log):
        raise ValueError(f"--out {out} is the log itself; choose another file")
    params = parameter_set(args.params)
    log = load_log(args.log)
    res = compare(log, params, args.controller, out)
    if args.json:
        print(json.dumps(res.to_json(), allow_nan=False))
    else:
        print(format_result(res))
    if res.recording_failed:
        print(f"rada: error: {res.recording}", file=sys.stderr)
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m app.compare LOG [...]``: ``rada compare`` through the one CLI."""
    from app.cli import main as rada_main
    return rada_main(["compare", *(sys.argv[1:] if argv is None else list(argv))])


if __name__ == "__main__":
    sys.exit(main())
