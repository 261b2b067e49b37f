"""Every design in the recording (``/design``, app/record/writer.py's ``log_design``), both
modes: in hardware mode the robot's controller when it takes effect (its id, its weights or
gains, the robot's time of its first period) and the shadow's swap at that same period; in
simulation each redesign or switch that takes effect. Read back by app/review/designs.py, which
``rada review`` prints."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from app.console import commands as cm
from app.console.designer import design_runtime
from app.console.process import design_logger
from app.record.writer import open_recorder
from app.review.designs import designs_blocks, designs_text, read_designs
from controllers.onboard import encode_blob, id_hex, update_id
from controllers.weights import preset_data
from rada_model.linearize import linearize
from tests.test_hardware_update import Rig

THESIS = {k: [float(x) for x in v] for k, v in preset_data("lqg").items() if k != "controller"}


def test_the_robots_designs_and_the_shadows_swaps_are_recorded(params, tmp_path):
    path = tmp_path / "hw.rrd"
    r = Rig(params)
    rec = open_recorder(str(path), mode="hardware", params=params)
    r.core.recorder = rec
    try:
        r.run(5)
        r.run(1, r.drive())
        data = {**THESIS, "Q_u": [2.0] * 5}
        rt, info = design_runtime(params, linearize(params), "lqg", data)
        r.period([cm.SwapDesign(name="lqg", runtime=rt, info=info, requested_at=1.0,
                                data=data)])
        snap = r.run(20, [cm.SendDesign(1, "lqg", 1)])
        assert snap.update.state == "in force"
        since = snap.controller_since
    finally:
        r.close()
        rec.close()
    rows = read_designs([str(path)])
    uid = id_hex(update_id(encode_blob(rt)))
    assert [(x.where, x.id_hex) for x in rows] == [
        ("robot", "0" * 16), ("shadow", "0" * 16), ("robot", uid), ("shadow", uid)]
    robot, shadow = rows[2], rows[3]
    assert robot.data == data and robot.name == "lqg" and robot.label == "lqg design 1"
    assert robot.robot_time == pytest.approx(since, abs=1e-9)
    assert shadow.robot_time == pytest.approx(since, abs=1e-9)  # the same period
    assert rows[0].data is None and rows[0].label == "built-in"
    assert f"robot  lqg {uid[:8]} (lqg design 1)" in designs_text(rows)


def test_each_design_that_takes_effect_in_simulation_is_recorded(params, tmp_path):
    path = tmp_path / "sim.rrd"
    rec = open_recorder(str(path), mode="sim", params=params)
    sink = design_logger(rec)

    def snap(t, controller, rev, data=None, uid="ab" * 8):
        return SimpleNamespace(t=t, controller=controller, design_info={
            controller: {"rev": rev, "data": data, "id_hex": uid}})

    for s in (snap(0.0, "lqg", 0), snap(0.01, "lqg", 0), snap(1.5, "lqg", 1, THESIS, "cd" * 8),
              snap(2.0, "pid", 0, None, "ef" * 8), snap(2.01, "pid", 0, None, "ef" * 8)):
        sink(s)
    rec.close()
    rows = read_designs([str(path)])
    assert [(x.where, x.name, x.id_hex, x.sim_time) for x in rows] == [
        ("sim", "lqg", "ab" * 8, 0.0), ("sim", "lqg", "cd" * 8, 1.5),
        ("sim", "pid", "ef" * 8, 2.0)]
    assert rows[1].data == THESIS and rows[1].label == "design 1"


def test_compare_gives_the_step_metrics_of_each_design(params):
    """A log cut at each robot design: the first (built-in) without a step test, the second
    with the step on x, its metrics those of that part alone."""
    import numpy as np

    from app.review.designs import DesignRow, per_design_text, steps_per_design
    from app.review.steps import find_step, step_test_metrics
    n = 4000
    t = 100.0 + 0.01 * np.arange(n)
    refs = np.zeros((n, 5))
    refs[2500:3500, 3] = 0.35  # a step on x, 10 s, in the second design's part
    y = np.zeros((n, 5))
    y[:, 3] = np.convolve(refs[:, 3], np.ones(50) / 50, mode="full")[:n]  # a lagging follow
    log = SimpleNamespace(t=t, y=y, refs=refs, n=n, sim_time=t - t[0])
    rows = [DesignRow("robot", "lqg", "0" * 16, "built-in", None, 0.0, 100.0),
            DesignRow("shadow", "lqg", "0" * 16, "built-in", None, 0.0, 100.0),
            DesignRow("robot", "lqg", "ab" * 8, "tuned.toml", THESIS, 15.0, 115.0)]
    parts = steps_per_design(log, rows)
    assert [(p["label"], p["axis"]) for p in parts] == [("built-in", None), ("tuned.toml", "x")]
    assert parts[0]["from_s"] == 0.0 and parts[1]["from_s"] == pytest.approx(15.0, abs=1e-9)
    step = find_step(refs[1500:], log.sim_time[1500:])[0]
    assert parts[1]["metrics"] == step_test_metrics(log.sim_time[1500:], y[1500:], step)
    text = per_design_text(parts)
    assert "built-in), sim_time 0.00 to 14.99 s: no step test" in text
    assert "(tuned.toml), sim_time 15.00 to 39.99 s: step test on x" in text
    assert steps_per_design(log, rows[:2]) == []  # one design: nothing per design


def test_review_lists_each_runs_designs_under_its_label(params, tmp_path):
    """``rada review a.rrd b.rrd``: each run's designs in a block under its label, in its own
    time order; one run: one block "in the recording"; a run without designs: none."""
    paths = {}
    for name, at in (("pid", (0.0, 3.0)), ("lqg", (1.0,))):
        path = paths[name] = tmp_path / f"{name}.rrd"
        rec = open_recorder(str(path), mode="sim", params=params)
        sink = design_logger(rec)
        for rev, t in enumerate(at):
            sink(SimpleNamespace(t=t, controller=name, design_info={
                name: {"rev": rev, "data": None, "id_hex": f"{rev + 1:02x}" * 8}}))
        rec.close()
    bare = tmp_path / "bare.rrd"
    open_recorder(str(bare), mode="sim", params=params).close()
    blocks = designs_blocks([("pid", [str(paths["pid"])]), ("bare", [str(bare)]),
                             ("lqg", [str(paths["lqg"])])])
    assert len(blocks) == 2
    assert blocks[0].startswith("designs of /pid:\n") and blocks[1].startswith(
        "designs of /lqg:\n")
    assert blocks[0].count("\n") == 2 and " pid 01010101" in blocks[0]
    assert " pid 02020202" in blocks[0] and "lqg" not in blocks[0]
    assert blocks[1].count("\n") == 1 and " lqg 01010101" in blocks[1]
    one = designs_blocks([(None, [str(paths["lqg"])])])
    assert len(one) == 1 and one[0].startswith("designs in the recording:\n")
