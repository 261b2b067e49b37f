"""Several runs in one view: the recordings of ``rada review A.rrd B.rrd ...`` combined.

Rerun's viewer shows one recording at a time, so two runs (PID against LQG, before and after a
calibration, today against last week) cannot be put side by side there. :func:`combine` reads
each run (one ``.rrd``, or the parts of a split set, which share one recording id) and writes
one new recording in which

* every entity of run ``label`` is under ``/<label>/...`` (``/pid/real/theta``,
  ``/lqg/sim/xdot``, ``/lqg/ref/xdot_ref``, ``/pid/real/robot``, ...);
* ``sim_time`` is shifted so that the scripted step's start (the first velocity step of the
  references, :func:`app.review.steps.find_step`) is ``t = 0`` when every run has one;
  otherwise each run's own first row is ``t = 0`` (``robot_time``, one robot's clock, is left
  out: it does not line two runs up);
* each run's series get their own colour (the measured run solid and wide, its shadow
  simulation thinner and lighter, the references grey), and a name that says the run;
* the blueprint (:func:`multi_blueprint`) overlays the same signal of every run in one plot per
  axis: x velocity and its reference, pitch, y velocity and its reference, roll, yaw, the
  commands; real and shadow alike; the angles in degrees (each angle is also written again in
  degrees, ``/<label>/deg/...``: ``app.review.degrees``), no legend over the data (each plot's
  name says which colour is which run).

Runs are identified by their labels (:func:`run_labels`: given, or each file's stem).
"""

from __future__ import annotations

import os
import re
import uuid
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.record.schema import (
    ANGLE_NAMES,
    CMD_UNIT,
    DEG,
    EYE,
    GROUPS,
    MOCAP_NAMES,
    MOCAP_UNITS,
    OUTPUT_UNITS,
    SIM_TIME,
    degree_entity,
    degree_paths,
    entity,
)
from rada_model.names import INPUT_NAMES, OUTPUT_NAMES, REF_NAMES

REVIEW_APP_ID = "rada_review"
"""Application id of a combined recording (its own, so the viewer keeps its layout apart)."""
PLOTTED = OUTPUT_NAMES + INPUT_NAMES
"""The signals whose presence decides whether runs have something in common."""
RUN_COLORS = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14),
              (140, 86, 75), (227, 119, 194), (23, 190, 207))
"""One colour per run, in order (repeated after eight)."""
LABEL_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")
"""What a run label may be: it becomes one part of an entity path."""
SKIPPED = ("/__properties",)
"""Entities not copied into the combined recording (the recording's own properties)."""
UNITS = {**{n: u for _, names, units in GROUPS for n, u in zip(names, units, strict=False)},
         **dict(zip(REF_NAMES, OUTPUT_UNITS, strict=False)),
         **dict(zip(MOCAP_NAMES, MOCAP_UNITS, strict=False))}
"""Unit of each signal below its source (``theta``, ``motors/u1``, ``xdot_ref``, ...)."""


@dataclass
class Run:
    """One run of a combined review.

    Attributes
    ----------
    label : str
        Its prefix in the combined recording.
    files : list of str
        Its file, or the parts of its split set.
    offset_s : float
        The ``sim_time`` of the run that is ``t = 0`` in the combined recording [s].
    step_s : float or None
        ``sim_time`` of the first velocity step of its references [s] (``None``: none).
    signals : set of str
        The scalar entities the run has (``/real/theta``, ``/sim/xdot``, ``/ref/xdot_ref``...).
    start_s : float
        Its first ``sim_time`` [s].
    """

    label: str
    files: list[str]
    offset_s: float = 0.0
    step_s: float | None = None
    signals: set[str] = field(default_factory=set)
    start_s: float = 0.0


def recording_id(path: str) -> str:
    """The recording id of the first recording in ``path`` (checks the file).

    Raises
    ------
    ValueError
        A file that is not a complete Rerun recording (not one at all, empty, truncated, a
        blueprint without a recording); the message names the file and says why.
    """
    from rerun.chunk import RrdReader
    if os.path.isdir(path):
        raise ValueError(f"{path} is a directory, not a recording")
    with warnings.catch_warnings():  # a recording without a footer is fine
        warnings.simplefilter("ignore")
        try:
            recordings = RrdReader(path).recordings()
        except Exception as e:  # noqa: BLE001 - rerun raises assorted errors on bad files
            why = " ".join(str(e).split()).replace(f"Failed to read RRD file at {path}: ", "")
            raise ValueError(f"{path} is not a readable Rerun recording ({why})") from None
    if not recordings:
        raise ValueError(f"{path} holds no recording (only a blueprint?)")
    return recordings[0].recording_id


def group_runs(files: Sequence[str]) -> list[list[str]]:
    """``files`` grouped into runs: files of one recording id (the parts of a split set) are
    one run, in the order their first file is given. Every file is checked
    (:func:`recording_id`)."""
    groups: dict[str, list[str]] = {}
    for f in files:
        groups.setdefault(recording_id(f), []).append(f)
    return list(groups.values())


def run_labels(runs: Sequence[Sequence[str]], labels: Sequence[str] | None) -> list[str]:
    """The label of each run: ``labels`` (one per run), or each run's first file's stem (the
    part number of a split set's part taken off; a repeated stem gets ``-2``, ``-3``, ...).

    Raises
    ------
    ValueError
        Not one label per run, a label twice, or a label that cannot be an entity path part.
    """
    if labels:
        if len(labels) != len(runs):
            raise ValueError(f"{len(labels)} --label for {len(runs)} runs: give one per run, in "
                             "the order of the runs")
        out = list(labels)
        for name in out:
            if not LABEL_RE.match(name):
                raise ValueError(f"--label {name!r}: use letters, digits and _ . + - (it becomes "
                                 "the run's entity path prefix)")
        if len(set(out)) != len(out):
            raise ValueError(f"--label: every run needs its own label, got {', '.join(out)}")
        return out
    out = []
    for files in runs:
        stem = re.sub(r"-\d{4,}$", "", Path(files[0]).stem) if len(files) > 1 \
            else Path(files[0]).stem
        stem = re.sub(r"[^A-Za-z0-9_.+-]", "_", stem).lstrip("_.+-") or "run"
        name, k = stem, 2
        while name in out:
            name, k = f"{stem}-{k}", k + 1
        out.append(name)
    return out


# ---------------------------------------------------------------------------- reading
def _scan(run: Run) -> None:
    """Fill ``run.signals``, ``run.start_s`` and ``run.step_s`` from its files."""
    import pyarrow.compute as pc
    from rerun.chunk import ChunkStore, RrdReader

    from app.review.steps import find_step

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chunks = [c for f in run.files for c in RrdReader(f).stream().to_chunks()]
    scalar_paths = set()
    for c in chunks:
        if c.is_static or SIM_TIME not in c.timeline_names:
            continue
        if any(n.startswith("Scalars:") for n in c.to_record_batch().schema.names):
            scalar_paths.add(c.entity_path)
    run.signals = scalar_paths
    timed = [c for c in chunks if not c.is_static and SIM_TIME in c.timeline_names]
    if not timed:
        raise ValueError(f"{run.files[0]} has no data on the {SIM_TIME} timeline (not a "
                         "recording of the console)")
    starts = []
    for c in timed:
        col = c.to_record_batch().column(SIM_TIME)
        starts.append(int(pc.min(col.cast("int64")).as_py()))
    run.start_s = min(starts) / 1e9
    refs = [entity("ref", n) for n in REF_NAMES]
    anchors = [p for p in (entity("real", "xdot"), entity("sim", "xdot")) if p in scalar_paths]
    if not all(r in scalar_paths for r in refs[3:]) or not anchors:
        run.step_s = None
        return
    store = ChunkStore.from_chunks([c for c in timed if c.entity_path in set(refs + anchors)])
    table = store.reader(index=SIM_TIME, contents=refs + anchors,
                         fill_latest_at=True).to_arrow_table()
    t = table.column(SIM_TIME).cast("int64").to_numpy(zero_copy_only=False) / 1e9
    order = np.argsort(t, kind="stable")
    cols = []
    for path in refs:
        key = f"{path}:Scalars:scalars"
        if key not in table.column_names:
            cols.append(np.zeros(t.size))
            continue
        col = table.column(key)
        v = pc.list_element(col, 0).to_numpy(zero_copy_only=False).astype(float)
        cols.append(np.nan_to_num(v, nan=0.0))
    step, _ = find_step(np.column_stack(cols)[order], t[order] - t[order][0])
    run.step_s = None if step is None else float(t[order][step.k_step])


def scan_runs(groups: Sequence[Sequence[str]], labels: Sequence[str] | None = None
              ) -> tuple[list[Run], str]:
    """The runs of ``groups`` (:func:`group_runs`), their labels, signals and time offsets.

    Returns
    -------
    runs : list of Run
    alignment : str
        How the runs are lined up, for the user ('the step' or why not).

    Raises
    ------
    ValueError
        Bad labels, a run without ``sim_time`` data, or runs without a common signal.
    """
    names = run_labels(groups, labels)
    runs = [Run(label, list(files)) for label, files in zip(names, groups, strict=False)]
    for run in runs:
        _scan(run)
    common = {n for n in PLOTTED
              if all(any(entity(s, n) in r.signals for s in ("real", "sim")) for r in runs)}
    if not common:
        have = "; ".join(f"{r.label}: " + (", ".join(n for n in PLOTTED if any(
            entity(s, n) in r.signals for s in ("real", "sim"))) or "none") for r in runs)
        raise ValueError(f"the runs have no common signal to put side by side (outputs and "
                         f"commands under /real or /sim: {have})")
    if all(r.step_s is not None for r in runs):
        for r in runs:
            r.offset_s = r.step_s
        alignment = "aligned on the step's start (t = 0 s)"
    else:
        for r in runs:
            r.offset_s = r.start_s
        without = ", ".join(r.label for r in runs if r.step_s is None)
        alignment = f"each run from its own start ({without}: no step in the references)"
    return runs, alignment


# ---------------------------------------------------------------------------- writing
def _tint(color: tuple[int, int, int], amount: float) -> tuple[int, int, int]:
    return tuple(int(round(c + (255 - c) * amount)) for c in color)


def multi_blueprint(labels: Sequence[str]):
    """The layout of a combined recording: one plot per signal with every run in it.

    Left, per axis: x velocity and its references, pitch theta; y velocity and its references,
    roll phi; yaw psi, the commands U. Right: the 3D scene of every run, and tabs with each
    run's motors, batteries, metrics and events.

    Parameters
    ----------
    labels : sequence of str
        The runs' prefixes.

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    import rerun.blueprint as rrb

    def series(name: str, label: str) -> rrb.TimeSeriesView:
        col = OUTPUT_NAMES.index(name)
        angle = name in ANGLE_NAMES
        path = degree_entity if angle else entity
        contents = []
        for run in labels:
            contents += [f"/{run}{path(s, name)}" for s in ("real", "sim")]
            contents.append(f"/{run}{path('ref', REF_NAMES[col])}")
        unit = "deg" if angle else OUTPUT_UNITS[col]
        return rrb.TimeSeriesView(name=f"{label} [{unit}], every run: {key}", origin="/",
                                  contents=contents, plot_legend=rrb.PlotLegend(visible=False))

    key = "; ".join(f"{run} {_colour_name(RUN_COLORS[i % len(RUN_COLORS)])}"
                    for i, run in enumerate(labels)) + " (robot wide, shadow light, reference "\
        "grey)"
    commands = rrb.TimeSeriesView(
        name=f"commands U [{CMD_UNIT}], every run: {key}", origin="/",
        contents=[f"/{run}{entity(s, n)}" for run in labels for s in ("real", "sim")
                  for n in INPUT_NAMES], plot_legend=rrb.PlotLegend(visible=False))
    left = rrb.Vertical(rrb.Horizontal(series("xdot", "x velocity"),
                                       series("theta", "pitch theta")),
                        rrb.Horizontal(series("ydot", "y velocity"), series("phi", "roll phi")),
                        rrb.Horizontal(series("psi", "yaw psi"), commands))
    scene = rrb.Spatial3DView(name="robots", origin="/",
                              contents=[f"/{run}/{s}/robot/**" for run in labels
                                        for s in ("real", "sim", "mocap")],
                              line_grid=rrb.LineGrid3D(visible=True, spacing=0.5),
                              eye_controls=rrb.EyeControls3D(**EYE))
    tabs = []
    for run in labels:
        tabs += [rrb.TimeSeriesView(name=f"{run}: motors [{CMD_UNIT}]", origin=f"/{run}",
                                    contents=[f"/{run}/{s}/motors/**" for s in ("real", "sim")]),
                 rrb.TimeSeriesView(name=f"{run}: batteries [V]", origin=f"/{run}",
                                    contents=[f"/{run}/{s}/V_*" for s in ("real", "sim")]),
                 rrb.TextDocumentView(name=f"{run}: metrics", origin=f"/{run}/metrics"),
                 rrb.TextLogView(name=f"{run}: events", origin=f"/{run}/events")]
    root = rrb.Horizontal(left, rrb.Vertical(scene, rrb.Tabs(*tabs), row_shares=[3, 2]),
                          column_shares=[3, 2])
    return rrb.Blueprint(root, rrb.TimePanel(timeline=SIM_TIME), collapse_panels=False)


RUN_COLOUR_NAMES = ("blue", "red", "green", "purple", "orange", "brown", "pink", "cyan")


def _colour_name(rgb) -> str:
    return RUN_COLOUR_NAMES[RUN_COLORS.index(tuple(rgb))]


def _shifted(chunk, label: str, offset_ns: int):
    """``chunk`` under ``/<label>`` with ``sim_time`` shifted by ``-offset_ns`` and without
    ``robot_time`` (``None`` for a chunk without ``sim_time``)."""
    import pyarrow as pa
    from rerun.chunk import Chunk

    path = f"/{label}" + ("" if chunk.entity_path == "/" else chunk.entity_path)
    if chunk.is_static:
        return chunk.with_entity_path(path)
    if SIM_TIME not in chunk.timeline_names:
        return None
    rb = chunk.to_record_batch()
    for name in [n for n in chunk.timeline_names if n != SIM_TIME]:
        rb = rb.drop_columns([name])
    i = rb.schema.get_field_index(SIM_TIME)
    ns = rb.column(i).cast(pa.int64()).to_numpy(zero_copy_only=False) - offset_ns
    rb = rb.set_column(i, rb.schema.field(i), pa.array(ns, type=pa.duration("ns")))
    (out,) = Chunk.from_record_batch(rb)
    return out.with_entity_path(path)


def combine(runs: Sequence[Run], out: str | os.PathLike) -> None:
    """Write the combined recording of ``runs`` (:func:`scan_runs`) to ``out``.

    Each run's entities under ``/<label>``, ``sim_time`` less the run's ``offset_s``, every
    scalar series styled per run, the blueprint :func:`multi_blueprint`.

    Raises
    ------
    ValueError
        A run that cannot be read again, or ``out`` that cannot be written.
    """
    import rerun as rr
    from rerun.chunk import RrdReader

    from app.review.degrees import send_degrees
    degrees = degree_paths()
    rec = rr.RecordingStream(REVIEW_APP_ID, recording_id=str(uuid.uuid4()))
    try:
        rec.save(os.fspath(out), default_blueprint=multi_blueprint([r.label for r in runs]))
    except Exception as e:  # noqa: BLE001 - rerun raises assorted errors on a file it cannot write
        raise ValueError(f"cannot write the combined recording {out}: {e}") from None
    try:
        for i, run in enumerate(runs):
            offset_ns = int(round(run.offset_s * 1e9))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                for f in run.files:
                    chunks = []
                    for c in RrdReader(f).stream():
                        if c.entity_path in SKIPPED or (
                                c.is_static and any(n.startswith("SeriesLines:")
                                                    for n in c.to_record_batch().schema.names)):
                            continue  # the run's own styling: replaced below
                        moved = _shifted(c, run.label, offset_ns)
                        if moved is not None:
                            chunks.append(moved)
                            target = degrees.get(c.entity_path)
                            if target is not None:  # the angle again, in degrees
                                send_degrees(rec, moved, f"/{run.label}{target}")
                    rr.send_chunks(chunks, recording=rec)
            color = RUN_COLORS[i % len(RUN_COLORS)]
            angles = {degrees[p] for p in run.signals if p in degrees}
            for path in sorted(run.signals) + sorted(angles):
                src, _, name = path.strip("/").partition("/")
                unit = UNITS.get(name, "-")
                if src == DEG:  # /deg/<src>/<name>: the degree series
                    src, _, name = name.partition("/")
                    unit = "deg"
                if src == "ref":
                    style = rr.SeriesLines(names=f"{name} [{unit}] ({run.label})",
                                           colors=[_tint((110, 110, 110), 0.4 * (i > 0))],
                                           widths=[1.0])
                elif src == "sim":
                    style = rr.SeriesLines(names=f"{name} [{unit}] ({run.label} shadow sim)",
                                           colors=[_tint(color, 0.45)], widths=[1.0])
                else:
                    style = rr.SeriesLines(names=f"{name} [{unit}] ({run.label} {src})",
                                           colors=[color], widths=[2.0])
                rec.log(f"/{run.label}{path}", style, static=True)
        rec.flush()
    except ValueError:
        raise
    except Exception as e:  # noqa: BLE001 - rerun's assorted errors
        raise ValueError(f"cannot combine the runs: {' '.join(str(e).split())}") from None
    finally:
        rec.disconnect()
