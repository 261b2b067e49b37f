"""Robot logs: a run of the robot read from a recording or a CSV onto a 10 ms grid.

:func:`load_log` reads the console's own capture (an ``.rrd`` that ``rada hardware --record``
wrote) or a CSV written by the robot's logger (columns in ``docs/compare.md``) into a
:class:`RobotLog`. Row ``k`` of a log is one controller period: the measurement ``y_k`` at
``t_k``, the references in force and the commands computed from ``y_k``, the batteries during the
period (what the telemetry packet of that period carries). Every bad input is a ``ValueError``
whose message names the problem (the file, the row, the column).
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controllers import registry
from controllers.sample import frozen
from rada_model.names import (
    BATTERY_NAMES,
    INPUT_NAMES,
    MOTOR_NAMES,
    OUTPUT_NAMES,
    POSITION_NAMES,
    REF_NAMES,
    Output,
)

DT = 0.01
"""The controller period and the grid every log is put on [s]."""
GRID_TOLERANCE_S = 0.5e-3
"""A log whose every timestamp lies within this of ``t0 + k * DT`` is used as it is; any other
is resampled onto that grid."""
MIN_PERIOD_S, MAX_PERIOD_S = 0.002, 0.05
"""A median sample interval outside these [s] is refused: not a 100 Hz log in seconds."""
GAP_NOTE_S = 0.1
"""Intervals longer than this are reported (they are interpolated across when resampling)."""
CONTROLLERS = registry.names("shadow")
"""The controllers a log may name (the registry's ``shadow`` role: what the simulation replays)."""
CSV_REQUIRED = ("t",) + OUTPUT_NAMES + POSITION_NAMES + REF_NAMES + BATTERY_NAMES
"""CSV columns a log must have (SI units; see ``docs/compare.md``)."""
CSV_OPTIONAL = INPUT_NAMES + MOTOR_NAMES + ("controller",)
"""CSV columns a log may have; absent commands are NaN (``not logged``)."""
CSV_NONE_LABELS = ("", "none")
"""``controller`` cells that say nothing about the controller."""


def same_file(a: str, b: str) -> bool:
    """``a`` and ``b`` name one file (or, for files not there, the same resolved path)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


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
    gaps : tuple of (float, float)
        The robot times (``t``) before and after every interval longer than
        :data:`GAP_NOTE_S` in the original timestamps (interpolated across on the grid).
    controller_change_t : float or None
        The robot time of the first row that names another controller than the first one
        (``None`` if the controller never changes).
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
    gaps: tuple[tuple[float, float], ...] = ()
    controller_change_t: float | None = None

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


def load_log(path: str | os.PathLike, controller: str = "lqg", source: str = "real") -> RobotLog:
    """Read a robot's run from an ``.rrd`` (``rada hardware --record``) or a ``.csv``.

    a) ``.rrd``: the ``/real/...`` and ``/ref/...`` signals of a hardware-mode recording of
       :mod:`app.record` (one file, any part of a split set, or, by its base name, the whole
       set: ``run.rrd`` for ``run-0001.rrd``, ... when no ``run.rrd`` exists), row by row on
       ``sim_time``; ``t`` is each row's ``robot_time``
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
    source : str
        ``.rrd`` only: 'real' (the robot, above) or 'sim' (the ``/sim/...`` rows of any
        recording, the simulator's or a hardware recording's shadow, timed by ``sim_time``:
        what ``rada export --what sim`` writes).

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
    if source not in ("real", "sim"):
        raise ValueError(f"unknown source {source!r}; expected real or sim")
    if controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; choose one of "
                         f"{', '.join(CONTROLLERS)}")
    ext = Path(name).suffix.lower()
    if ext not in (".csv", ".rrd"):
        raise ValueError(f"{name}: unknown log type {ext or '(no extension)'!r}; expected .csv "
                         "(the robot's logger) or .rrd (rada hardware --record)")
    if os.path.isdir(name):
        raise ValueError(f"cannot read {name}: it is a directory")
    files = [name]
    if ext == ".rrd" and not os.path.exists(name):
        from app.record.sets import parts_of
        files = parts_of(name)  # the base name of a split set stands for its parts
    if not files or not os.path.exists(files[0]):
        raise ValueError(f"cannot read {name}: no such file")
    if ext == ".csv":
        cols, label, notes = _read_csv(name)
    else:
        cols, label, notes = _read_rrd(name, files, source)
        if len(files) > 1:
            from app.record.sets import missing_parts
            gaps = missing_parts(files)
            notes.insert(0, f"a split set of {len(files)} files ({Path(files[0]).name} .. "
                            f"{Path(files[-1]).name})"
                            + (f"; parts {', '.join(map(str, gaps))} missing" if gaps else ""))
    from_log = label is not None
    return _regularise(name, cols, label if from_log else controller, from_log, notes)


def write_csv(path: str | os.PathLike, log: RobotLog, comment: str = "") -> None:
    """Write ``log`` as a robot logger's CSV (``docs/compare.md``) that :func:`load_log` reads
    back: the required columns, the commands if the log has them, the controller.

    Parameters
    ----------
    path : str or PathLike
        The file (overwritten).
    log : RobotLog
    comment : str
        Lines written first as ``#`` comments.
    """
    cols = ["t", *OUTPUT_NAMES, *POSITION_NAMES, *REF_NAMES, *BATTERY_NAMES]
    blocks = [log.t[:, None], log.y, log.positions, log.refs, log.batteries]
    for names, a in ((INPUT_NAMES, log.U), (MOTOR_NAMES, log.motors)):
        if np.all(np.isfinite(a)):
            cols += names
            blocks.append(a)
    table = np.column_stack(blocks)
    with open(path, "w", encoding="utf-8", newline="") as f:
        for line in comment.splitlines():
            f.write(f"# {line}\n")
        f.write(",".join(cols + ["controller"]) + "\n")
        for row in table:
            f.write(",".join(f"{v:.10g}" for v in row) + f",{log.controller}\n")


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
    change_t = None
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
                if len(labels) == 2:
                    change_t = float(cols["t"][r - 1])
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
    out["_change_t"] = change_t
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
            for i, c in zip(cidx, cnames, strict=False):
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
def _rrd_paths(source: str = "real") -> dict[str, tuple[str, ...]]:
    from app.record.schema import entity
    return {"y": tuple(entity(source, n) for n in OUTPUT_NAMES),
            "positions": tuple(entity(source, n) for n in POSITION_NAMES),
            "U": tuple(entity(source, n) for n in INPUT_NAMES),
            "motors": tuple(entity(source, "motors/" + n) for n in MOTOR_NAMES),
            "batteries": tuple(entity(source, n) for n in BATTERY_NAMES),
            "refs": tuple(entity("ref", n) for n in REF_NAMES)}


class _Nothing(Exception):
    """A damaged recording of which nothing readable is left before its damage."""


def _read_rrd(name: str, files: list[str], source: str = "real"
              ) -> tuple[dict[str, np.ndarray], str | None, list[str]]:
    """Columns of the ``/real`` (or ``/sim``) rows of a recording (``files``: one, or the parts
    of a set, read as one), its controller, notes. A damaged file that lacks what a log needs
    says so beside the reason (what was lost)."""
    losses: list = []
    try:
        return _read_rrd_salvaged(name, files, source, losses)
    except ValueError as e:
        if not losses or "damaged recording" in str(e):
            raise
        raise ValueError(f"{e} (damaged recording: "
                         + "; ".join(loss.line() for loss in losses) + ")") from None


def _read_rrd_salvaged(name: str, files: list[str], source: str, found: list
                       ) -> tuple[dict[str, np.ndarray], str | None, list[str]]:
    """:func:`_read_rrd`; ``found`` gets the losses of the damaged files."""
    import pyarrow.compute as pc
    from rerun.chunk import ChunkStore

    from app.record.schema import ROBOT_TIME, SIM_TIME
    from app.review.salvage import read_files

    notes: list[str] = []
    groups = _rrd_paths(source)
    paths = [p for ps in groups.values() for p in ps]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            chunks, losses = read_files(files, paths + ["/events"])  # a damaged file salvaged
            found.extend(losses)
            if losses and not any(SIM_TIME in c.timeline_names for c in chunks
                                  if c.entity_path != "/events"):
                raise _Nothing("; ".join(loss.line() for loss in losses))
            store = ChunkStore.from_chunks([c for c in chunks if c.entity_path != "/events"])
            table = store.reader(index=SIM_TIME, contents=paths).to_arrow_table()
        except _Nothing as e:
            raise ValueError(f"{name}: nothing of /{source} read from the damaged recording ({e})"
                             ) from None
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
        if "no footer" in text:  # the consoles record without one (app.record.writer): fine
            continue
        if text and text not in notes:
            notes.append(f"reading the recording: {text}")

    def column(path: str):
        key = f"{path}:Scalars:scalars"
        return table.column(key) if key in table.column_names else None

    anchor = column(groups["y"][Output.XDOT])
    if anchor is None or table.num_rows == 0:
        if source == "sim":
            raise ValueError(f"{name}: no /sim data: neither a simulation nor a shadow in it")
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
    if losses:  # rows a skipped part held some of: dropped whole, and counted
        whole = np.ones_like(real)
        for path in groups["y"] + groups["positions"] + groups["U"] + groups["motors"]:
            ok = values(path)[1]
            if path in groups["y"] + groups["positions"] or ok.any():  # commands: if logged
                whole &= ok
        partial = real & ~whole
        for loss in losses:
            partial |= real & loss.covers(sim_t)
        real = real & ~partial
        notes[:0] = ["damaged recording: " + loss.line() for loss in losses]
        if partial.any():
            notes.insert(len(losses), f"{int(partial.sum())} rows left out: a damaged part held "
                                      "some of their signals")
    if not real.any() and losses:
        raise ValueError(f"{name}: nothing of /{source} read from the damaged recording ("
                         + "; ".join(loss.line() for loss in losses) + ")")
    if not real.any():
        raise ValueError(f"{name}: empty log: the recording has no /{source} rows")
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
    # References and batteries: zero-order hold of the latest row at or before each /real row;
    # ``crossed``: rows whose held value was logged before a lost time range they follow.
    lost_ranges = [(-np.inf if a is None else a, np.inf if b is None else b)
                   for loss in losses for a, b in loss.lost]
    crossed = np.zeros(rows.size, dtype=bool)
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
            # a run's first and last rows are logged: if the next row logged holds another
            # value (or there is none), the value changed where its first row was lost
            since = np.where(i >= 0, t_have[np.maximum(i, 0)], -np.inf)
            j = np.minimum(i + 1, v_have.size - 1)
            now = v_have[np.maximum(i, 0)]
            changed = (i + 1 >= v_have.size) | ~((v_have[j] == now) | (np.isnan(v_have[j])
                                                                       & np.isnan(now)))
            for a, b in lost_ranges:
                crossed |= (since < a - 1e-9) & (t_rows > b + 1e-9) & changed
            fill = 0.0 if before == "zero" else v_have[0]
            cols.append(np.where(i >= 0, v_have[np.maximum(i, 0)], fill))
        out[key] = np.column_stack(cols)
    if np.isnan(out["batteries"]).all():
        notes.append("the recording has no battery voltages: the simulation uses the nominal ones")
    if losses and crossed.any():
        notes.append(f"{int(crossed.sum())} rows hold a reference or battery voltage logged "
                     "before a lost time range (a change inside it is lost with it)")

    robot_col = (table.column(ROBOT_TIME) if ROBOT_TIME in table.column_names
                 and source == "real" else None)
    if robot_col is not None:
        rt = _seconds(robot_col)[order][rows]
        have = np.isfinite(rt)
    else:
        rt, have = None, np.zeros(rows.size, dtype=bool)
    if have.all():
        out["t"] = rt
    else:
        out["t"] = t_rows
        if have.any() and source == "real":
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
    for ns, _, text in events:
        if text.startswith("controller: "):
            v = text[len("controller: "):].strip()
            if not labels or labels[-1] != v:
                labels.append(v)
                if len(labels) == 2:  # the first /real row at or after the change
                    k = min(int(np.searchsorted(t_rows, ns / 1e9 - 1e-9)), t_rows.size - 1)
                    out["_change_t"] = float(out["t"][k])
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
    gaps: tuple[tuple[float, float], ...] = ()
    if n >= 2:
        long = np.flatnonzero(d > GAP_NOTE_S)
        gaps = tuple((float(t[k]), float(t[k + 1])) for k in long)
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
    return RobotLog(t=frozen(t), **{k: frozen(v) for k, v in data.items()},
                    controller=controller, controller_from_log=from_log, source=name,
                    resampled=resampled, notes=tuple(notes), gaps=gaps,
                    controller_change_t=cols.get("_change_t"))




# ---------------------------------------------------------------------------- mocap positions
MOCAP_GAP_S = 0.1
"""A row whose latest motion-capture pose is older than this is noted (the pose is held)."""


def log_of_run(run, U: np.ndarray, controller: str = "lqg", dt: float = 0.01,
               source: str = "synthetic") -> RobotLog:
    """A simulated run (``controllers.calibrate.Run``, e.g. of ``simulate_run``) and its
    commands ``U`` as the robot's log would hold them: what the tests and ``bench/calibrate.py``
    fit (the motors not logged)."""
    n = run.n
    return RobotLog(t=frozen(np.arange(n) * dt), y=frozen(run.y),
                    positions=frozen(run.positions), refs=frozen(run.refs),
                    batteries=frozen(run.batteries), U=frozen(U),
                    motors=frozen(np.full((n, 8), np.nan)), controller=controller,
                    controller_from_log=True, source=source)


def with_mocap_positions(log: RobotLog, path: str | os.PathLike) -> RobotLog:
    """``log`` with its positions taken from the motion-capture poses recorded beside it
    (``/mocap/x``, ``/mocap/y`` of a ``rada hardware --mocap ... --record`` file, on the robot's
    clock): each row gets the latest pose at or before its time (rows before the first pose
    get the first; rows more than :data:`MOCAP_GAP_S` after their pose are noted).

    Raises
    ------
    ValueError
        A log that is not a recording, or one without ``/mocap`` poses (one line).
    """
    from dataclasses import replace

    from app.mocap.source import POSE_NAMES, read_replay
    if Path(path).suffix.lower() != ".rrd":
        raise ValueError(f"--positions mocap: {path} is not a recording (.rrd) with /mocap "
                         "poses")
    from app.record.sets import recording_files
    try:  # one recording, or every part of a split set (by its base name)
        frames = [f for part in recording_files(path) for f in read_replay(part)]
    except ValueError as e:
        raise ValueError(f"--positions mocap: {e}") from None
    t_m = np.array([f[0] for f in frames])
    xy = np.array([[f[1]["recorded"][POSE_NAMES.index(n)] for n in POSITION_NAMES]
                   for f in frames])
    i = np.searchsorted(t_m, log.t, side="right") - 1
    held = np.maximum(i, 0)
    notes = list(log.notes) + [f"positions from the motion capture ({len(frames)} poses)"]
    before = int(np.count_nonzero(i < 0))
    if before:
        notes.append(f"{before} rows before the first motion-capture pose take its position")
    stale = int(np.count_nonzero((i >= 0) & (log.t - t_m[held] > MOCAP_GAP_S)))
    if stale:
        notes.append(f"{stale} rows are more than {MOCAP_GAP_S:g} s after their "
                     "motion-capture pose (held)")
    return replace(log, positions=frozen(xy[held]), notes=tuple(notes))
