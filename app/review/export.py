"""``rada export FILE.rrd --out FILE.csv|FILE.parquet``: a recording's time series as a table.

For pandas, MATLAB or a spreadsheet. ``--what`` says which series (``docs/compare.md``):

* ``real`` (default): the robot's measured run, in the CSV format a robot logger writes and
  ``rada compare`` reads (``t`` the robot's clock, outputs, positions, references, batteries,
  the commands when logged, the controller), one row per controller period; so an exported
  run compared again gives the metrics of the recording itself;
* ``sim``: the same columns of the ``/sim`` rows (the simulator's run, or a hardware
  recording's shadow simulation), ``t`` the session clock ``sim_time``;
* ``ref``: ``t`` and the references in force, per row of the run (``/real``, else ``/sim``);
* ``all``: every scalar series of the recording, one column per entity path named
  ``<source>_<name>`` with ``/`` as ``_`` (``real_theta``, ``sim_state_omega1``,
  ``ref_xdot_ref``, ``mocap_x``), one row per ``sim_time`` instant at which any series has a
  value; each cell holds the series' latest value at or before the row (as the viewer shows
  it), empty before its first value; ``sim_time`` and (when recorded) ``robot_time`` in seconds.

The table is written to a temporary file beside ``--out`` and renamed when complete; an output
that is one of the inputs is refused.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path

import numpy as np

from app.outfiles import replaced
from app.review.logs import RobotLog, load_log, same_file
from rada_model.names import (
    BATTERY_NAMES,
    INPUT_NAMES,
    MOTOR_NAMES,
    OUTPUT_NAMES,
    POSITION_NAMES,
    REF_NAMES,
)

WHATS = ("real", "sim", "ref", "all")
"""What ``--what`` may choose."""
FORMATS = (".csv", ".parquet")
"""The output formats, by the extension of ``--out``."""


def log_columns(log: RobotLog) -> tuple[dict[str, np.ndarray], list[str]]:
    """The columns of ``docs/compare.md``'s CSV for ``log`` (commands only when logged), and
    notes (batteries the recording lacks: the default parameter set's nominal voltages)."""
    cols: dict[str, np.ndarray] = {"t": np.asarray(log.t, dtype=float)}
    for names, a in ((OUTPUT_NAMES, log.y), (POSITION_NAMES, log.positions),
                     (REF_NAMES, log.refs)):
        cols.update({n: np.asarray(a[:, j], dtype=float) for j, n in enumerate(names)})
    notes = []
    bat = np.array(log.batteries, dtype=float)
    if not np.all(np.isfinite(bat)):
        from rada_model.parameter_sets import parameter_set
        p = parameter_set()
        nominal = (p.V_quad, p.V_bat)
        for j, n in enumerate(BATTERY_NAMES):
            if not np.all(np.isfinite(bat[:, j])):
                bat[:, j] = np.where(np.isfinite(bat[:, j]), bat[:, j], nominal[j])
                notes.append(f"the recording has no {n}: written as the nominal {nominal[j]:g} V "
                             f"of {p.name}")
    cols.update({n: bat[:, j] for j, n in enumerate(BATTERY_NAMES)})
    for names, a in ((INPUT_NAMES, log.U), (MOTOR_NAMES, log.motors)):
        if np.all(np.isfinite(a)):
            cols.update({n: np.asarray(a[:, j], dtype=float) for j, n in enumerate(names)})
    return cols, notes


def all_columns(path: str, notes: list[str] | None = None) -> dict[str, np.ndarray]:
    """Every scalar series of the recording ``path`` (one file or a split set by its base
    name) on its ``sim_time`` instants (see the module docstring). A damaged file is salvaged
    (``app.review.salvage``): the rows of a lost time range are left out and ``notes`` (if
    given) gets one line per damaged file saying what was lost.

    Raises
    ------
    ValueError
        Not a readable recording, or one without scalar series on ``sim_time``.
    """
    import pyarrow.compute as pc

    from app.record.schema import ROBOT_TIME, SIM_TIME
    from app.record.sets import recording_files

    files = recording_files(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            chunks, losses, ends = _read_salvaged(files)
        except Exception as e:  # noqa: BLE001 - rerun raises assorted errors on bad files
            raise ValueError(f"cannot read {path} as a Rerun recording: "
                             f"{' '.join(str(e).split())}") from None
    paths = sorted({c.entity_path for c in chunks
                    if not c.is_static and SIM_TIME in c.timeline_names
                    and "Scalars:scalars" in c.to_record_batch().schema.names})
    if not paths:
        raise ValueError(f"{path}: no time series on {SIM_TIME} (not a recording of the console)")
    from rerun.chunk import ChunkStore
    store = ChunkStore.from_chunks([c for c in chunks if c.entity_path in set(paths)])
    table = store.reader(index=SIM_TIME, contents=paths, fill_latest_at=True).to_arrow_table()
    t = table.column(SIM_TIME).cast("int64").to_numpy(zero_copy_only=False) / 1e9
    order = np.argsort(t, kind="stable")
    if losses:  # the rows of a lost time range: left out, and counted
        lost = np.zeros(t.shape, dtype=bool)
        for loss in losses:
            lost |= loss.covers(t)
        for loss in losses:
            if notes is not None:
                notes.append("damaged recording: " + loss.line(
                    int(loss.covers(t).sum()) if loss.lost else None))
        order = order[~lost[order]]
    for end, last in ends:  # a cut file's last rows, after the first series it cut short
        late = (t[order] > end + 1e-9) & (t[order] <= last + 1e-9)
        if late.any() and notes is not None:
            notes.append(f"{int(late.sum())} rows after sim_time {end:.2f} s left out: the cut "
                         "ended some series there (the others' later values would be shown "
                         "beside stale ones)")
        order = order[~late]
    cols: dict[str, np.ndarray] = {"sim_time": t[order]}
    if ROBOT_TIME in table.column_names:
        rt = table.column(ROBOT_TIME)
        ok = pc.is_valid(rt).to_numpy(zero_copy_only=False).astype(bool)
        ns = pc.fill_null(rt.cast("int64"), 0).to_numpy(zero_copy_only=False)
        cols["robot_time"] = np.where(ok, ns / 1e9, np.nan)[order]
    for p in paths:
        name = p.strip("/").replace("/", "_")
        if name in cols:
            raise ValueError(f"{path}: two series would both be column {name!r}")
        col = table.column(f"{p}:Scalars:scalars")
        v = pc.list_element(col, 0).to_numpy(zero_copy_only=False).astype(float)
        cols[name] = v[order]
    return cols


def _read_salvaged(files: list[str]) -> tuple[list, list, list[tuple[float, float]]]:
    """The chunks of ``files`` (salvaged), the losses of those damaged and, per file that ends
    early (cut, or read up to its last damage), where its first series ends and its last."""
    from app.review.salvage import read_files
    chunks, losses = read_files(files)
    ends = [(loss.whole_to, loss.read_to) for loss in losses
            if (loss.gave_up or (loss.cut_at is not None and not loss.cut_in_end))
            and loss.whole_to is not None and loss.read_to is not None]
    return chunks, losses, ends


def export(path: str | os.PathLike, out: str | os.PathLike, what: str = "real") -> dict:
    """Write the time series of the recording ``path`` to ``out`` (``.csv`` or ``.parquet``).

    Parameters
    ----------
    path : str or PathLike
        The recording (``.rrd``; a split set by its base name).
    out : str or PathLike
        The table; its extension chooses the format. Written to a temporary file beside it and
        renamed when complete (an earlier file of that name is replaced).
    what : str
        'real', 'sim', 'ref' or 'all' (the module docstring).

    Returns
    -------
    dict
        ``{"file", "out", "what", "rows", "columns", "notes"}``.

    Raises
    ------
    ValueError
        Unknown ``what`` or format, an output that is an input, an unreadable recording or one
        without the series asked for, an output that cannot be written.
    """
    from app.record.sets import recording_files

    name, target = os.fspath(path), os.fspath(out)
    if what not in WHATS:
        raise ValueError(f"--what {what!r}: choose one of {', '.join(WHATS)}")
    fmt = Path(target).suffix.lower()
    if fmt not in FORMATS:
        raise ValueError(f"--out {target}: unknown table format {fmt or '(no extension)'!r}; "
                         "expected .csv or .parquet")
    if Path(name).suffix.lower() != ".rrd":
        raise ValueError(f"{name}: not a recording (.rrd)")
    inputs = recording_files(name) if not os.path.exists(name) else [name]
    if not inputs:
        raise ValueError(f"cannot read {name}: no such file")
    for f in inputs:
        if same_file(target, f):
            raise ValueError(f"--out {target} is the recording itself; choose another file")
    d = os.path.dirname(os.path.abspath(target))
    if not os.path.isdir(d):
        raise ValueError(f"cannot write {target}: directory {d} does not exist")
    if os.path.isdir(target):
        raise ValueError(f"cannot write {target}: it is a directory")
    notes: list[str] = []
    controller = None
    if what == "all":
        cols = all_columns(name, notes)
    else:
        if what == "ref":
            try:
                log = load_log(name)
            except ValueError as e:
                if "no /real data" not in str(e):
                    raise
                log = load_log(name, source="sim")
            cols = {"t": np.asarray(log.t, dtype=float)}
            cols.update({n: np.asarray(log.refs[:, j], dtype=float)
                         for j, n in enumerate(REF_NAMES)})
        else:
            log = load_log(name, source=what)
            cols, notes = log_columns(log)
            controller = log.controller
        notes = list(log.notes) + notes
    n = len(next(iter(cols.values())))
    comment = f"rada export {Path(name).name} --what {what}"
    _write_atomically(target, fmt, cols, controller, [comment, *notes])
    return {"file": name, "out": target, "what": what, "rows": int(n),
            "columns": list(cols) + (["controller"] if controller else []), "notes": notes}


def _write_atomically(target: str, fmt: str, cols: dict[str, np.ndarray],
                      controller: str | None, comments: list[str]) -> None:
    """Write the table to a temporary file beside ``target``, then rename it over ``target``."""
    with replaced(target) as tmp:
        if fmt == ".csv":
            names = list(cols)
            table = np.column_stack([cols[k] for k in names])
            with open(tmp, "w", encoding="utf-8", newline="") as f:
                for line in comments:
                    f.write(f"# {' '.join(line.split())}\n")
                f.write(",".join(names + (["controller"] if controller else [])) + "\n")
                tail = f",{controller}\n" if controller else "\n"
                for row in table:  # repr: every float written exactly; empty for NaN
                    f.write(",".join("" if v != v else repr(float(v)) for v in row) + tail)
        else:
            import pyarrow as pa
            import pyarrow.parquet as pq
            arrays = {k: pa.array(v, type=pa.float64(), from_pandas=True) for k, v in cols.items()}
            if controller:
                arrays["controller"] = pa.array([controller] * len(next(iter(cols.values()))))
            table = pa.table(arrays).replace_schema_metadata(
                {"rada": "\n".join(comments)})
            pq.write_table(table, tmp)


# ---------------------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``rada export`` arguments: ``FILE.rrd``, ``--out``, ``--what``."""
    from app import argtypes
    parser.add_argument("file", metavar="FILE.rrd", type=argtypes.RecordingsArg(),
                        help="the recording (a split set by its base name)")
    parser.add_argument("--out", metavar="FILE.csv|FILE.parquet", required=True,
                        type=argtypes.output_file("table"),
                        help="the table to write (the extension chooses the format; written "
                             "whole or not at all)")
    parser.add_argument("--what", choices=WHATS, default="real",
                        help="real (default): the robot's run in the CSV format of "
                             "docs/compare.md, which rada compare reads; sim: the same columns "
                             "of the simulation; ref: the references; all: every series, "
                             "columns <source>_<name>")


def run(args: argparse.Namespace) -> int:
    """Run ``rada export``: write the table, say what was written (one line on stderr).

    Returns
    -------
    int
        0 (bad input raises ``app.argtypes.UsageError``: one line, exit 2; nothing written).
    """
    from app.argtypes import UsageError
    try:
        res = export(args.file, args.out, args.what)
    except ValueError as e:
        raise UsageError(f"rada export: {' '.join(str(e).split())}") from None
    print(f"rada export: wrote {res['out']}: {res['rows']} rows, {len(res['columns'])} columns "
          f"({args.what})", file=sys.stderr)
    for note in res["notes"]:
        print(f"rada export: note: {' '.join(note.split())}", file=sys.stderr)
    return 0
