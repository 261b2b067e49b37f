"""Tests of app.review (``rada compare``): logs of the simulator itself as the "real" robot, a
perfect copy, .rrd round trips through the recorder, irregular timestamps, bad input."""

from __future__ import annotations

import argparse
import csv
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from app.link.protocol import Telemetry, decode, encode_telemetry
from app.record.writer import open_recorder
from app.review.compare import (
    RMS_KEYS,
    add_arguments,
    compare,
    find_step,
)
from app.review.compare import run as run_command
from app.review.logs import CONTROLLERS, CSV_REQUIRED, DT, load_log
from app.snapshot import Snapshot
from controllers import registry
from controllers.closed_loop import ClosedLoop, Sample, frozen
from controllers.metrics import METRIC_KEYS, UNCERTAINTY_KEYS
from controllers.steptest import run_step_test
from rada_model.names import INPUT_NAMES, MOTOR_NAMES, N_STATE, OUTPUT_NAMES, REF_NAMES
from rada_model.parameter_sets import parameter_set
from rada_model.simulator import Simulator
from tests.clirun import rada

ROOT = Path(__file__).resolve().parents[1]
RERUN = str(Path(sys.executable).parent / "rerun")
COLUMNS = (("t",) + OUTPUT_NAMES + ("x", "y") + REF_NAMES + ("V_quad", "V_bat") + INPUT_NAMES
           + MOTOR_NAMES + ("controller",))


# ---------------------------------------------------------------------------- helpers
def step_run(axis: str, params) -> tuple:
    """run_step_test('lqg') and the camera positions it saw, per period."""
    pos = []
    r = run_step_test("lqg", axis, params, on_step=lambda s, refs: pos.append(s.positions.copy()))
    return r, np.array(pos)


def run_rows(r, pos, t_offset: float = 0.0) -> list[list[str]]:
    """The rows a robot's logger would write for run ``r`` (batteries nominal)."""
    p = parameter_set()
    rows = []
    for k in range(r.t.size):
        vals = [r.t[k] + t_offset, *r.y[k], *pos[k], *r.refs[k], p.V_quad, p.V_bat, *r.u[k],
                *r.motors[k]]
        rows.append([repr(float(v)) for v in vals] + [r.controller])
    return rows


def write_csv(path: Path, rows, columns=COLUMNS, drop: tuple[str, ...] = ()) -> Path:
    keep = [i for i, c in enumerate(columns) if c not in drop]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([columns[i] for i in keep])
        for row in rows:
            w.writerow([row[i] for i in keep] if drop else row)
    return path


def read_rrd(path, index, contents):
    store = RrdReader(str(path)).stream().collect()
    return store.reader(index=index, contents=contents).to_pandas()


def count(df, entity: str) -> int:
    return int(df[f"{entity}:Scalars:scalars"].notna().sum())


def scalars(df, entity: str) -> np.ndarray:
    return np.array([float(v[0]) for v in df[f"{entity}:Scalars:scalars"].dropna()])


@pytest.fixture(scope="module")
def model_x():
    """The thesis's model (Table 4.5) on the x step test: what the simulation must reproduce."""
    return step_run("x", parameter_set("table-4.5"))


@pytest.fixture(scope="module")
def other_robot_x():
    """A robot unlike the model: Table 4.6's wheels and a 4 mm centre-of-mass offset."""
    return step_run("x", parameter_set("table-4.6").replace(x_cm=0.004))


def test_controller_names_are_the_shadows():
    assert CONTROLLERS == registry.names("shadow")


# ---------------------------------------------------------------------------- comparisons
def test_a_different_robot_against_the_model(tmp_path, model_x, other_robot_x):
    r, pos = other_robot_x
    path = write_csv(tmp_path / "run.csv", run_rows(r, pos))
    log = load_log(path)
    n = r.t.size
    assert log.n == n and not log.resampled and log.controller == "lqg" and log.controller_from_log
    np.testing.assert_array_equal(log.y, r.y)
    np.testing.assert_array_equal(log.U, r.u)

    out = tmp_path / "run.compare.rrd"
    res = compare(log, parameter_set("table-4.5"), out_rrd=out)
    assert res.sim_status == "ok" and not res.recording_failed
    assert res.rows_logged == {"sim": n, "real": n, "ref": n}

    # The .rrd: exactly N rows of each source, /real on both timelines.
    df = read_rrd(out, "sim_time", ["/real/xdot", "/sim/xdot", "/ref/xdot_ref"])
    assert count(df, "/real/xdot") == n and count(df, "/sim/xdot") == n
    np.testing.assert_array_equal(scalars(df, "/real/xdot"), r.y[:, 3])
    np.testing.assert_allclose(scalars(df, "/sim/xdot"), model_x[0].y[:, 3], atol=1e-12)
    by_robot = read_rrd(out, "robot_time", ["/real/theta"])
    assert count(by_robot, "/real/theta") == n
    verified = subprocess.run([RERUN, "rrd", "verify", str(out)], capture_output=True, text=True,
                              timeout=60)
    assert verified.returncode == 0, verified.stderr
    static = read_rrd(out, None, ["/metrics/**"])
    assert "| rise_s |" in static["/metrics/real_lqg_x:TextDocument:text"].iloc[0][0]
    assert "| rise_s |" in static["/metrics/sim_lqg_x:TextDocument:text"].iloc[0][0]

    # The step test is found; both metric tables are complete.
    s = res.step
    assert (s.axis, s.v_ref) == ("x", 0.35)
    assert s.t_step == pytest.approx(1.0) and s.t_stop == pytest.approx(11.0)
    assert set(res.real_metrics) == set(res.sim_metrics) == set(METRIC_KEYS) | set(
        UNCERTAINTY_KEYS.values())
    assert all(v is not None for v in (*res.real_metrics.values(), *res.sim_metrics.values()))
    # The simulated side is the thesis's model on the thesis's test.
    for k in METRIC_KEYS:
        assert res.sim_metrics[k] == pytest.approx(model_x[0].metrics[k], abs=1e-9), k
        assert res.real_metrics[k] == pytest.approx(r.metrics[k], abs=1e-9), k
    # The robots differ: non-zero but bounded differences.
    d = res.difference
    assert max(abs(v) for v in d.values()) > 1e-3
    assert abs(d["rise_s"]) < 0.3 and abs(d["stop_s"]) < 0.3
    assert abs(d["peak_accel_deg"]) < 0.5 and abs(d["peak_stop_deg"]) < 0.5
    assert 1e-4 < res.rms["xdot_mps"] < 0.05 and 1e-3 < res.rms["theta_deg"] < 0.5
    assert set(res.rms) == set(RMS_KEYS)

    # The comparison recording is itself a hardware recording: it loads back to the same log.
    again = load_log(out)
    assert again.controller == "lqg" and again.controller_from_log and again.n == n
    np.testing.assert_allclose(again.t, log.t, atol=1e-8)  # robot_time is stored in ns
    for name in ("y", "positions", "refs", "batteries", "U", "motors"):
        np.testing.assert_array_equal(getattr(again, name), getattr(log, name), err_msg=name)


@pytest.mark.parametrize("axis", ["x", "y"])
def test_a_perfect_copy_compares_equal(tmp_path, axis):
    params = parameter_set("table-4.5")
    r, pos = step_run(axis, params)
    path = write_csv(tmp_path / "copy.csv", run_rows(r, pos, t_offset=500.0))  # a robot clock
    log = load_log(path)
    assert log.t[0] == 500.0 and not log.resampled
    res = compare(log, params)
    assert res.step.axis == axis and res.out is None
    for k in METRIC_KEYS:
        assert res.real_metrics[k] == pytest.approx(res.sim_metrics[k], abs=1e-12), k
        assert res.difference[k] == pytest.approx(0.0, abs=1e-12)
    assert max(res.rms.values()) < 1e-12
    np.testing.assert_allclose(res.sim.y, log.y, atol=1e-12)
    np.testing.assert_allclose(res.sim.U, log.U, atol=1e-9)
    assert set(res.fit) == set(OUTPUT_NAMES)
    moved = ("xdot", "theta") if axis == "x" else ("ydot", "phi")
    assert all(res.fit[n] == pytest.approx(100.0, abs=1e-6) for n in moved)


def test_the_json_fit_and_a_profile_as_the_plant(tmp_path, capsys, other_robot_x):
    """``fit_percent`` per output in ``--json``; ``--profile`` flies another plant with the
    same nominal design."""
    r, pos = other_robot_x
    path = write_csv(tmp_path / "run.csv", run_rows(r, pos))
    assert run_command(parse(["--json", str(path), "--out", str(tmp_path / "a.rrd")])) == 0
    obj = json.loads(capsys.readouterr().out)
    assert set(obj["fit_percent"]) == set(OUTPUT_NAMES) and obj["profile"] is None
    assert 0.0 < obj["fit_percent"]["xdot"] < 100.0
    assert run_command(parse(["--json", str(path), "--out", str(tmp_path / "b.rrd"),
                                "--profile", "reality"])) == 0
    other = json.loads(capsys.readouterr().out)
    assert other["profile"] == "reality" and other["params"] == "table-4.5"
    assert other["fit_percent"] != obj["fit_percent"]


def test_no_step_still_records_and_reports_rms(tmp_path, capsys):
    r, pos = step_run("x", parameter_set("table-4.5"))
    rows = run_rows(r, pos)[:300]
    ramp = COLUMNS.index("xdot_ref")
    for k, row in enumerate(rows):  # a ramp, not a step
        row[ramp] = repr(0.001 * k)
    path = write_csv(tmp_path / "ramp.csv", rows)
    assert run_command(parse(["--json", str(path)])) == 0  # no --out: no recording
    plain = json.loads(capsys.readouterr().out)
    assert plain["out"] is None and plain["recording"] == "" and list(tmp_path.iterdir()) == [path]
    args = parse(["--json", str(path), "--out", str(tmp_path / "ramp.compare.rrd")])
    assert run_command(args) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["axis"] is None and obj["real"] is None and obj["sim"] is None
    assert set(obj["rms"]) == set(RMS_KEYS) and obj["rms"]["xdot_mps"] > 0
    assert any("no step test found" in n and "never returns" in n for n in obj["notes"])
    out = Path(obj["out"])
    assert out == tmp_path / "ramp.compare.rrd" and out.exists()
    df = read_rrd(out, "sim_time", ["/real/xdot", "/sim/xdot"])
    assert count(df, "/real/xdot") == 300 and count(df, "/sim/xdot") == 300


def test_find_step_cases():
    t = np.arange(1000) * DT
    refs = np.zeros((1000, 5))
    refs[100:400, 4] = -0.2  # a y step
    refs[600:700, 3] = 0.35  # then an x step: the y window ends there
    step, notes = find_step(refs, t)
    assert (step.axis, step.v_ref, step.k_step, step.k_stop, step.k_end) == ("y", -0.2, 100, 400,
                                                                             600)
    assert any("window ends" in n for n in notes)
    refs[200, 4] = -0.1  # no longer a step: the x one is next
    step, _ = find_step(refs, t)
    assert (step.axis, step.k_step) == ("x", 600)
    step, notes = find_step(np.zeros((50, 5)), t[:50])
    assert step is None and notes == ["no velocity reference leaves 0"]


# ---------------------------------------------------------------------------- .rrd input
def telemetry_sample(k: int) -> tuple[Telemetry, Sample]:
    """A realistic telemetry packet of period k, and what the console makes of it."""
    rng = np.random.default_rng(k)
    pkt = Telemetry(y=rng.normal(0, 0.02, 5), positions=rng.normal(0, 1, 2),
                    U=rng.normal(0, 500, 5), motors=rng.normal(15000, 300, 8) / 3.0,
                    refs=[0, 0, 0, 0.35 if 100 <= k < 150 else 0.0, 0],
                    batteries=[14.8 - 1e-4 * k / 3.0, 7.4], controller="pid",
                    seq=k, timestamp=1234.5 + k * DT)
    return pkt, decode(encode_telemetry(pkt)).to_sample()


def test_hardware_recording_loads_back(tmp_path):
    path = tmp_path / "hw.rrd"
    n = 200
    pkts, real = zip(*(telemetry_sample(k) for k in range(n)), strict=False)
    shadow = Sample(t=0.0, y=frozen(np.ones(5)), positions=frozen(np.zeros(2)),
                    U=frozen(np.zeros(5)), motors=frozen(np.zeros(8)),
                    state=frozen(np.zeros(N_STATE)), batteries=frozen([14.8, 7.4]))
    with open_recorder(str(path), "hardware", parameter_set()) as rec:
        for k in range(n):
            rec.log_snapshot(Snapshot(k=k, t=k * DT, mode="hardware", controller="pid",
                                      refs=pkts[k].refs, main=real[k], shadow=shadow,
                                      robot_time=real[k].t))
    log = load_log(path)
    assert log.n == n and log.controller == "pid" and log.controller_from_log
    assert not log.resampled and log.notes == ()
    np.testing.assert_allclose(log.t, 1234.5 + np.arange(n) * DT, atol=1e-8)
    for name, attr in (("y", "y"), ("positions", "positions"), ("U", "U"), ("motors", "motors"),
                       ("batteries", "batteries")):
        decoded = np.array([getattr(s, attr) for s in real])
        sent = np.array([getattr(p, attr) for p in pkts])
        np.testing.assert_array_equal(getattr(log, name), decoded, err_msg=name)
        # motors and batteries travel as float32: equal to float32 precision
        np.testing.assert_allclose(getattr(log, name), sent, rtol=1e-7, atol=0, err_msg=name)
    np.testing.assert_array_equal(log.refs, np.array([p.refs for p in pkts]))
    step, _ = find_step(log.refs, log.sim_time)
    assert (step.axis, step.k_step, step.k_stop) == ("x", 100, 150)


def test_recording_without_robot_clock_uses_sim_time(tmp_path):
    path = tmp_path / "norobot.rrd"
    with open_recorder(str(path), "hardware", parameter_set()) as rec:
        for k in range(50):
            _, s = telemetry_sample(k)
            # references only every other row: the missing ones hold the previous value
            rec.log_sample("real", s, 10.0 + k * DT, refs=[0, 0, 0, 0.01 * k, 0] if k % 2 == 0
                           else None)
    log = load_log(path, controller="lqg-split")
    np.testing.assert_allclose(log.t, 10.0 + np.arange(50) * DT, atol=1e-8)
    assert log.controller == "lqg-split" and not log.controller_from_log
    np.testing.assert_allclose(log.refs[:, 3], 0.01 * (np.arange(50) // 2 * 2))


def test_live_hardware_recording_pattern(tmp_path):
    """Per-packet `log_sample` logging (real with robot_time, the shadow's sample on its own
    clock) writes no controller event, so the default (or --controller) applies."""
    path = tmp_path / "live.rrd"
    shadow = ClosedLoop(registry.build("lqg", parameter_set()), Simulator(parameter_set()))
    n = 200
    with open_recorder(str(path), "hardware", parameter_set()) as rec:
        for k in range(n):
            pkt, real = telemetry_sample(k)
            shadow.step(pkt.refs, pkt.batteries)
            rec.log_sample("real", real, t=k * DT, refs=pkt.refs, robot_time=pkt.timestamp)
            rec.log_sample("sim", shadow.sample(), t=shadow.t)
    log = load_log(path, controller="pid")
    assert log.n == n and log.controller == "pid" and not log.controller_from_log
    np.testing.assert_array_equal(log.y, np.array([telemetry_sample(k)[1].y for k in range(n)]))
    res = compare(log, parameter_set(), controller="lqg")
    assert res.controller == "lqg" and res.step.axis == "x" and res.step.k_step == 100


def test_a_sim_recording_is_refused(tmp_path):
    path = tmp_path / "sim.rrd"
    with open_recorder(str(path), "sim", parameter_set()) as rec:
        rec.log_snapshot(Snapshot(k=0, t=0.0, mode="sim", controller="lqg",
                                  refs=frozen(np.zeros(5)), main=telemetry_sample(0)[1]))
    with pytest.raises(ValueError, match="no /real data"):
        load_log(path)
    bad = tmp_path / "junk.rrd"
    bad.write_bytes(b"not a recording at all")
    with pytest.raises(ValueError, match="cannot read .*junk.rrd as a Rerun recording"):
        load_log(bad)


# ---------------------------------------------------------------------------- irregular logs
def test_irregular_timestamps_are_resampled(tmp_path):
    rng = np.random.default_rng(3)
    n = 400
    t = 7.0 + np.arange(n) * DT + rng.uniform(-3e-3, 3e-3, n)
    t[250:] += 0.2  # a 0.2 s gap (lost packets)
    rows = []
    for k, tk in enumerate(t):
        y = [0.01 * tk, -0.02 * tk, 0.5, 0.1 * tk, 0.0]
        refs = [0, 0, 0, 0.35 if 50 <= k < 150 else 0.0, 0]
        rows.append([repr(float(v)) for v in [tk, *y, tk, 2 * tk, *refs, 14.0, 7.0]])
    path = write_csv(tmp_path / "jitter.csv", rows, CSV_REQUIRED)
    log = load_log(path)
    assert log.resampled and any("resampled onto a 10 ms grid" in n for n in log.notes)
    assert any("gap" in n for n in log.notes)
    grid = t[0] + np.arange(int((t[-1] - t[0]) / DT + 1e-9) + 1) * DT
    np.testing.assert_allclose(log.t, grid, atol=1e-12)
    np.testing.assert_allclose(log.y[:, 3], 0.1 * grid, atol=1e-12)  # linear: exact
    np.testing.assert_allclose(log.positions[:, 1], 2 * grid, atol=1e-12)
    held = np.array([0.35 if 50 <= np.searchsorted(t, g, side="right") - 1 < 150 else 0.0
                     for g in grid])
    np.testing.assert_array_equal(log.refs[:, 3], held)  # zero-order hold
    assert np.isnan(log.U).all() and np.isnan(log.motors).all()  # not logged
    assert log.controller == "lqg" and not log.controller_from_log
    res = compare(log, parameter_set())
    assert res.step.axis == "x" and res.sim_status == "ok"


# ---------------------------------------------------------------------------- bad input
def good_rows(n: int = 20) -> list[list[str]]:
    return [[repr(k * DT)] + ["0.0"] * (len(CSV_REQUIRED) - 3) + ["14.8", "7.4"]
            for k in range(n)]


def bad_case(tmp_path: Path, case: str) -> Path:
    path = tmp_path / f"{case}.csv"
    rows = good_rows()
    col = {c: i for i, c in enumerate(CSV_REQUIRED)}
    if case == "missing":
        return write_csv(path, rows, CSV_REQUIRED, drop=("theta", "V_bat"))
    if case == "not_a_number":
        rows[2][col["xdot"]] = "abc"
    elif case == "empty_cell":
        rows[4][col["psi_ref"]] = ""
    elif case == "nan":
        rows[1][col["phi"]] = "nan"
    elif case == "inf":
        rows[5][col["V_quad"]] = "-inf"
    elif case == "t_not_increasing":
        rows[3][0] = rows[2][0]
    elif case == "short_row":
        rows[6] = rows[6][:-1]
    elif case == "milliseconds":
        for k, row in enumerate(rows):
            row[0] = str(10 * k)
    elif case == "controller":
        write_csv(path, [r + ["lqr"] for r in rows], CSV_REQUIRED + ("controller",))
        return path
    elif case == "header_only":
        rows = []
    elif case == "empty_file":
        path.write_text("")
        return path
    return write_csv(path, rows, CSV_REQUIRED)


BAD = {
    "missing": r"missing columns theta, V_bat",
    "not_a_number": r"row 3 \(line 4\), column xdot is not a number: 'abc'",
    "empty_cell": r"row 5 \(line 6\), column psi_ref is empty",
    "nan": r"row 2 \(line 3\), column phi is 'nan', not a finite number",
    "inf": r"row 6 \(line 7\), column V_quad is '-inf', not a finite number",
    "t_not_increasing": r"row 4 \(line 5\): t = 0.02 s is not after the previous row's 0.02 s",
    "short_row": r"row 7 \(line 8\) has 14 cells, the header has 15",
    "milliseconds": r"10000 ms apart .* t in seconds",
    "controller": r"row 1 \(line 2\), column controller: unknown controller 'lqr'",
    "header_only": r"empty log: a header but no data rows",
    "empty_file": r"empty log: no header row",
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_csv_is_a_value_error_naming_the_problem(tmp_path, case):
    with pytest.raises(ValueError, match=BAD[case]):
        load_log(bad_case(tmp_path, case))


def test_bad_paths(tmp_path):
    with pytest.raises(ValueError, match="unknown log type '.txt'"):
        load_log(tmp_path / "log.txt")
    with pytest.raises(ValueError, match="no such file"):
        load_log(tmp_path / "missing.csv")
    (tmp_path / "dir.csv").mkdir()
    with pytest.raises(ValueError, match="is a directory"):
        load_log(tmp_path / "dir.csv")
    binary = tmp_path / "bin.csv"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match="not a UTF-8 text file"):
        load_log(binary)
    with pytest.raises(ValueError, match="unknown controller"):
        load_log(bad_case(tmp_path, "nan"), controller="lqr")


def parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="rada compare")
    add_arguments(ap)
    return ap.parse_args(argv)


def cli(argv: list[str]):
    """``rada compare ...`` through the command line's own error handling, in this process."""
    return rada("compare", *argv, check=False)


@pytest.mark.parametrize("case", ["nan", "t_not_increasing", "missing", "empty_file"])
def test_cli_prints_one_line_and_exits_non_zero(tmp_path, case):
    path = bad_case(tmp_path, case)
    r = cli([str(path)])
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rada: error: ") and r.stdout == ""
    assert path.name in lines[0]
    assert not Path(path).with_suffix(".compare.rrd").exists()


def test_cli_refuses_to_overwrite_the_log(tmp_path):
    path = write_csv(tmp_path / "a.csv", good_rows(), CSV_REQUIRED)
    r = cli(["--out", str(path), str(path)])
    assert r.returncode == 2 and "is the log itself" in r.stderr


def test_module_entry_point_has_no_traceback(tmp_path):
    path = bad_case(tmp_path, "not_a_number")
    res = rada("compare", str(path), check=False, process=True)
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and "Traceback" not in res.stderr
    assert "column xdot is not a number" in res.stderr


def test_cli_text_report(tmp_path):
    r, pos = step_run("y", parameter_set("table-4.5"))
    path = write_csv(tmp_path / "y.csv", run_rows(r, pos))
    out = tmp_path / "custom.rrd"
    res = cli(["--params", "table-4.6", "--controller", "lqg", "--out", str(out), str(path)])
    assert res.returncode == 0, res.stderr
    text = res.stdout
    assert "step test: y axis, 0 -> 0.350 m/s at 1.000 s" in text
    assert "metric" in text and "real" in text and "simulated" in text and "real - sim" in text
    assert "model table-4.6" in text and out.exists()
    for k in METRIC_KEYS:
        assert k in text
    assert not re.search(r"\de[+-]\d", text) and "-0.0 " not in text and "-0.000" not in text


def test_the_report_writes_numbers_a_person_reads():
    """A fit of -0.0 % (a simulation no better than the mean, rounded), an RMS of 3e-5 and a
    tiny metric: none as Python writes them."""
    from app.review.compare import _fmt
    assert _fmt(-0.0004) == "-4·10⁻⁴".rjust(11) and _fmt(-0.00001, 8) == "-1·10⁻⁵".rjust(8)
    assert _fmt(-0.0) == "0.000".rjust(11) and _fmt(12345.6789) == "12 345.679".rjust(11)
    assert _fmt(None) == "never".rjust(11)
