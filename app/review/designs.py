"""The designs a recording holds (``/design``, ``app.record.writer.Recorder.log_design``): which
controller took effect where (``robot``, ``shadow``, ``sim``) and when, with its id and its
weights or gains. ``rada review`` lists them before the viewer opens; the rows come straight
from the ``/design`` chunks (the dataframe view would keep one row per instant)."""

from __future__ import annotations

import json
from dataclasses import dataclass


@dataclass(frozen=True)
class DesignRow:
    """One design taking effect."""

    where: str
    """``robot``, ``shadow`` or ``sim``."""
    name: str
    id_hex: str
    label: str
    data: dict | None
    """Its weights or gains (``None``: the thesis's)."""
    sim_time: float
    robot_time: float | None


def parse_design(text: str) -> tuple[str, str, str, str, dict | None]:
    """(where, name, id, label, data) of one ``/design`` text."""
    head, _, body = text.partition("\n")
    where, _, rest = head[len("design in force on "):].partition(": ")
    name, _, rest = rest.partition(" ")
    uid, _, label = rest.partition(" ")
    return where, name, uid, label, json.loads(body) if body else None


def read_designs(files: list[str]) -> list[DesignRow]:
    """Every ``/design`` row of ``files`` (a recording, or the parts of a set), in time order,
    the robot before the shadow at one instant (``[]`` for a recording without any)."""
    from app.record.schema import ROBOT_TIME, SIM_TIME
    from app.review.salvage import read_files
    rows: list[DesignRow] = []
    chunks, _ = read_files(files, ["/design"])  # a damaged file: the designs outside the damage
    for c in chunks:
        for row in c.to_record_batch().to_pylist():
            st, rt = row.get(SIM_TIME), row.get(ROBOT_TIME)
            for text in row.get("TextLog:text") or ():
                where, name, uid, label, data = parse_design(text)
                rows.append(DesignRow(where, name, uid, label, data,
                                      0.0 if st is None else int(st.value) / 1e9,
                                      None if rt is None else int(rt.value) / 1e9))
    order = {"robot": 0, "shadow": 1}  # at one instant: the robot's swap, then the shadow's
    rows.sort(key=lambda r: (r.sim_time, order.get(r.where, 2)))
    return rows


def designs_text(rows: list[DesignRow]) -> str:
    """One line per design for the terminal ('' without any)."""
    return "\n".join(
        f"  t = {r.sim_time:8.2f} s  {r.where:<6} {r.name} {r.id_hex[:8]}"
        + (f" ({r.label})" if r.label else "")
        + ("" if r.robot_time is None else f", robot time {r.robot_time:.2f} s")
        for r in rows)


def designs_blocks(parts: list[tuple[str | None, list[str]]]) -> list[str]:
    """What ``rada review`` prints of the designs (``[]`` without any): ``parts`` is one
    ``(label, files)`` per run (a label ``None`` for a single run); with several runs a block
    per run under its label (``designs of /pid:``), never mixed in one time order, as each
    run's clock is its own."""
    blocks = []
    for label, files in parts:
        shown = designs_text(read_designs(files))
        if shown:
            where = f" of /{label}" if label is not None else " in the recording"
            blocks.append(f"designs{where}:\n{shown}")
    return blocks


def steps_per_design(log, rows: list[DesignRow]) -> list[dict]:
    """The robot's step metrics under each design of a recording that holds several: the log
    (``app.review.logs.RobotLog``, timed by the robot's clock) cut at each ``robot`` row's
    robot time, the first step test found in each part (``app.review.steps.find_step``) and
    its metrics. ``[]`` with fewer than two robot designs."""
    import numpy as np

    from app.review.steps import find_step, step_test_metrics

    robot = [r for r in rows if r.where == "robot" and r.robot_time is not None]
    if len(robot) < 2:
        return []
    st = log.sim_time
    cuts = [int(np.searchsorted(log.t, r.robot_time - 1e-9)) for r in robot] + [log.n]
    out = []
    for r, a, b in zip(robot, cuts[:-1], cuts[1:], strict=False):
        step = find_step(log.refs[a:b], st[a:b])[0] if b - a > 1 else None
        out.append({"name": r.name, "id": r.id_hex, "label": r.label,
                    "from_s": float(st[min(a, log.n - 1)]), "to_s": float(st[b - 1]),
                    "axis": step.axis if step else None,
                    "metrics": step_test_metrics(st[a:b], log.y[a:b], step) if step
                    else None})
    return out


def per_design_text(parts: list[dict]) -> str:
    """``rada compare``'s section of :func:`steps_per_design`."""
    from app.numfmt import fixed
    from controllers.metrics import METRIC_UNITS
    lines = ["", "step metrics of the robot per design (the recording holds several):"]
    for p in parts:
        head = (f"  {p['name']} {p['id'][:8]}" + (f" ({p['label']})" if p["label"] else "")
                + f", sim_time {fixed(p['from_s'], 2)} to {fixed(p['to_s'], 2)} s: ")
        if p["metrics"] is None:
            lines.append(head + "no step test")
            continue
        lines.append(head + f"step test on {p['axis']}")
        for k, v in p["metrics"].items():
            lines.append(f"    {k:<16}{'never' if v is None else fixed(v, 3):>10}  "
                         f"{METRIC_UNITS.get(k, '')}")
    return "\n".join(lines)
