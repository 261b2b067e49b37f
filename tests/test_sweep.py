"""Monte Carlo sweeps: robots independent of the chunking, the summary (success, percentiles,
sensitivities, worst), results files, the exact replay of any robot, and `rada sweep` on the
command line (p50 with every spread zero equals `rada scenario`; Ctrl-C keeps what was done)."""

import json
import math
from pathlib import Path

import pytest

from app.studies import engine as eng
from app.studies.sweep import read_results, write_results
from controllers.metrics import METRIC_KEYS
from controllers.montecarlo import (
    SweepSpec,
    ranks,
    robot_of_row,
    run_samples,
    simulate_robots,
    summarize,
)
from controllers.montecarlo import measure as measure_chunk
from controllers.uncertainty import Uncertainty
from tests import clirun
from tests.clirun import rada

ROOT = Path(__file__).resolve().parent.parent
ZERO = """
[params.V_bat]
dist = "uniform"
low = 7.4
high = 7.4
[params.x_cm]
dist = "normal"
mean = 0.0
std = 0.0
[camera.delay]
dist = "choice"
values = [0]
"""


@pytest.fixture(scope="module")
def thesis_spec(params):
    return SweepSpec(Uncertainty.load(nominal=params), seed=5).validate()


def test_chunks_give_the_rows_of_the_whole_bit_for_bit(thesis_spec):
    whole = run_samples(thesis_spec, range(9))
    parts = run_samples(thesis_spec, [0, 1, 2, 3]) + run_samples(thesis_spec, range(4, 9))
    assert whole == parts
    run = eng.run_chunks(eng.LocalEngine(), thesis_spec, [range(0, 2), range(2, 5),
                                                          range(5, 9)], progress=False)
    assert run.complete and [r for part in run.results for r in part] == whole
    assert len({r["seed"] for r in whole}) == 9  # every robot its own seed
    assert len({r["x.reject_accel_s"] for r in whole}) == 9  # and its own run


def test_the_summary_ranks_as_scipy_ranks_with_ties():
    import numpy as np
    from scipy.stats import rankdata
    rng = np.random.default_rng(3)
    cases = [rng.normal(size=200), rng.integers(0, 7, size=300).astype(float),
             np.round(rng.uniform(0, 2, size=500), 2), np.array([4.0]), np.array([1.0, 1.0]),
             np.array([3.0, -1.0, 3.0, 2.0, -1.0, 3.0])]
    for x in cases:
        assert np.array_equal(ranks(x), rankdata(x)), x  # exactly: halves and integers


def test_the_summary_ranks_the_parameter_that_matters(params):
    u = Uncertainty.from_text("""
[params.mu_rx]
dist = "uniform"
low = 0.08
high = 0.2
[params.y_cm]
dist = "normal"
mean = 0.0
std = 0.0005
[camera.delay]
dist = "choice"
values = [0]
""", nominal=params)
    spec = SweepSpec(u, axes=("x",)).validate()
    s = summarize(spec, run_samples(spec, range(40)))
    assert s["samples"] == 40 and s["success_rate"] == 1.0
    rise = s["sensitivity"]["x"]["rise_s"]
    assert rise[0][0] == "mu_rx" and rise[0][1] > 0.7  # more rolling resistance, slower cart
    assert {n for n, _ in rise} == {"mu_rx", "y_cm"}  # the delay does not spread: not ranked
    for m in METRIC_KEYS:
        p = s["percentiles"]["x"][m]
        assert p["p5"] <= p["p50"] <= p["p95"], m
    assert s["percentiles"]["x"]["rise_s"]["p95"] > s["percentiles"]["x"]["rise_s"]["p5"]


def test_falls_count_against_the_success_rate_and_lead_the_worst(params):
    u = Uncertainty.from_text('[camera.delay]\ndist = "choice"\nvalues = [0, 12]\n',
                              nominal=params)
    spec = SweepSpec(u, axes=("x",)).validate()
    rows = run_samples(spec, range(8))
    fell = [r for r in rows if r["fallen"]]
    assert 0 < len(fell) < 8 and all(r["camera.delay"] == 12 for r in fell)
    s = summarize(spec, rows)
    assert s["success_rate"] == pytest.approx(1 - len(fell) / 8, abs=1e-12)
    assert [w["status"] for w in s["worst"][:len(fell)]] == ["fallen"] * min(len(fell), 5)
    assert all(w["metrics"]["rise_s"] is None for w in s["worst"] if w["status"] != "ok")
    assert all(r["x.rise_s"] is None and r["x.fall_s"] > 1.0 for r in fell)


def _reference_summary(rows, axes, names):
    """The sensitivities and the worst runs' scores, a loop over the rows per figure."""
    import numpy as np
    from scipy.stats import rankdata
    sens, scores = {}, []
    for a in axes:
        for m in METRIC_KEYS:
            have = [r for r in rows if r[f"{a}.{m}"] is not None]
            y = rankdata(np.array([r[f"{a}.{m}"] for r in have], dtype=float))
            for n in names:
                x = rankdata(np.array([float(r[n]) for r in have]))
                if len(have) >= 3 and np.ptp(x) > 0 and np.ptp(y) > 0:
                    sens[(a, m, n)] = float(np.corrcoef(x, y)[0, 1])
        ok = [r for r in rows if r[f"{a}.status"] == "ok"]
        pct = {m: np.sort([r[f"{a}.{m}"] for r in ok if r[f"{a}.{m}"] is not None
                           and math.isfinite(r[f"{a}.{m}"])]) for m in METRIC_KEYS}
        for r in rows:
            if r[f"{a}.status"] != "ok":
                scores.append((2.0 + 1.0 / (1.0 + float(r[f"{a}.fall_s"])), r["sample"], a))
                continue
            ranks = [1.0 if r[f"{a}.{m}"] is None or pct[m].size == 0 else
                     float(np.searchsorted(pct[m], r[f"{a}.{m}"], side="right")) / pct[m].size
                     for m in METRIC_KEYS]
            scores.append((float(np.mean(ranks)), r["sample"], a))
    scores.sort(key=lambda e: (-e[0], e[1], e[2]))
    return sens, scores


def test_the_summary_is_the_loop_over_the_rows_to_the_bit(params):
    """Sensitivities and worst runs read column by column equal the loop over the rows: real
    rows with falls and metrics never met, then the same rows with holes punched at random."""
    import random
    u = Uncertainty.from_text('[camera.delay]\ndist = "choice"\nvalues = [0, 1, 12]\n'
                              '[params.mu_rx]\ndist = "uniform"\nlow = 0.08\nhigh = 0.2\n',
                              nominal=params)
    spec = SweepSpec(u).validate()
    rows = run_samples(spec, range(24))
    assert any(r["fallen"] for r in rows) and not all(r["fallen"] for r in rows)
    rng = random.Random(3)
    holed = [dict(r) for r in rows]
    for r in holed:
        for a in spec.axes:
            for m in METRIC_KEYS:
                if rng.random() < 0.2:
                    r[f"{a}.{m}"] = None
    for case in (rows, holed):
        s = summarize(spec, case, worst_n=len(case) * 2)
        sens, scores = _reference_summary(case, spec.axes, spec.uncertainty.varied)
        got = {(a, m, n): rho for a in spec.axes for m in METRIC_KEYS
               for n, rho in s["sensitivity"][a][m]}
        assert got == sens
        assert [(w["score"], w["sample"], w["axis"]) for w in s["worst"]] == scores


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_results_files_keep_rows_and_sweep_and_replay_exactly(tmp_path, thesis_spec, suffix):
    rows = run_samples(thesis_spec, range(3, 7))
    path = tmp_path / f"r{suffix}"
    write_results(str(path), thesis_spec, rows, {"complete": True})
    spec, back, info = read_results(str(path))
    assert back == rows and info["complete"] is True
    assert spec.to_meta() == thesis_spec.to_meta()
    row = back[2]
    robot = robot_of_row(spec, row)
    assert robot.seed == row["seed"] and robot.values == thesis_spec.robot(5).values
    again = measure_chunk(spec, simulate_robots(spec, [robot], spec.build()))[0]
    assert again == row  # bit for bit


def test_the_batch_integration_gives_rk4s_metrics_within_a_period(params):
    """``rada sweep``'s default integration (``BATCH_CONFIG``: SSPRK(4,3) at one 10 ms step)
    against ``rada scenario``'s (RK4 at 2 x 5 ms) on 40 robots of the thesis's uncertainty, both
    axes: the same runs fall (none), the peaks agree within 0.001 deg and the overshoot within
    1e-4 m/s, the times within two periods (over 200 robots the largest gaps were 3e-4 deg, 1e-5
    m/s, one period for the stop, 0.017 s for a fitted rejection time)."""
    from controllers.metrics import METRIC_UNITS
    from rada_model.simulator import BATCH_CONFIG, INTEGRATION
    assert INTEGRATION["ssprk43"] == BATCH_CONFIG and INTEGRATION["rk4"] == SweepSpec(
        Uncertainty.load(nominal=params)).config  # the scenario's
    unc = Uncertainty.load(nominal=params)
    fast = SweepSpec(unc, config=BATCH_CONFIG).validate()
    slow = SweepSpec(unc).validate()
    robots = [fast.robot(k) for k in range(40)]
    a = measure_chunk(fast, simulate_robots(fast, robots, fast.build()))
    b = measure_chunk(slow, simulate_robots(slow, robots, slow.build()))
    tol = {"deg": 1e-3, "m/s": 1e-4, "s": 0.02}
    differs = 0
    for ra, rb in zip(a, b, strict=True):
        for axis in fast.axes:
            assert ra[f"{axis}.status"] == rb[f"{axis}.status"] == "ok"
            for m in METRIC_KEYS:
                va, vb = ra[f"{axis}.{m}"], rb[f"{axis}.{m}"]
                assert (va is None) == (vb is None), (ra["sample"], axis, m)
                if va is not None:
                    assert abs(va - vb) <= tol[METRIC_UNITS[m]], (ra["sample"], axis, m, va, vb)
                    differs += va != vb
    assert differs > 0  # two integrations, not one twice


def test_sweep_on_the_command_line_p50_equals_scenario_and_replay(tmp_path):
    zero = tmp_path / "zero.toml"
    zero.write_text(ZERO)
    out, worst = tmp_path / "z.parquet", tmp_path / "worst.rrd"
    s = json.loads(rada("sweep", "--uncertainty", str(zero), "--samples", "3", "--out",
                        str(out), "--record", str(worst), "--integrator", "rk4",
                        "--json").stdout)
    assert s["integrator"] == "rk4"  # rada scenario's integration, so its figures to the bit
    assert worst.stat().st_size > 10_000 and len(s["worst"]) == 5  # 3 robots x 2 axes
    for k in ("samples", "success_rate", "percentiles", "sensitivity", "worst", "seconds"):
        assert k in s, k
    assert s["samples"] == 3 and s["success_rate"] == 1.0 and s["seconds"] > 0
    assert set(s["percentiles"]) == {"x", "y"} and s["sensitivity"]["x"]["rise_s"] == []
    assert set(s["worst"][0]) >= {"sample", "seed", "axis", "metrics"}
    for axis in ("x", "y"):
        sc = json.loads(rada("scenario", "--axis", axis, "--json").stdout)["metrics"]
        for m in METRIC_KEYS:
            p = s["percentiles"][axis][m]
            assert p["p5"] == p["p50"] == p["p95"]  # three identical robots
            # the compiled batch against the Python-stepped loop: equal to ~1e-11
            assert math.isclose(p["p50"], sc[m], rel_tol=1e-9, abs_tol=1e-12), (axis, m)
            if m.endswith("_s"):
                assert p["p50"] == sc[m]  # times are whole samples (or fitted): identical
    rec = tmp_path / "replay.rrd"
    r = json.loads(rada("scenario", "--replay", f"{out}:1", "--record", str(rec),
                        "--json").stdout)
    assert r["identical"] is True and r["sample"] == 1 and rec.stat().st_size > 10_000
    bad = rada("scenario", "--replay", f"{out}:7", check=False)
    assert bad.returncode == 2 and "robot 7 is not in" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


def test_a_default_sweep_keeps_its_integration_and_the_replay_follows_it(tmp_path):
    out = tmp_path / "d.csv"
    s = json.loads(rada("sweep", "--samples", "2", "--out", str(out), "--json").stdout)
    assert s["integrator"] == "ssprk43"
    spec, _, _ = read_results(str(out))
    assert (spec.config.integrator, spec.config.substeps) == ("ssprk43", 1)
    r = rada("scenario", "--replay", f"{out}:1")
    assert "SSPRK(4,3) at 1 x 10 ms" in r.stdout.splitlines()[0]
    assert "identical to the sweep's row, bit for bit" in r.stdout
    text = rada("sweep", "--samples", "1", "--integrator", "rk4").stdout
    assert "(RK4 at 2 x 5 ms)" in text.splitlines()[0]


@pytest.mark.realtime
def test_ctrl_c_stops_a_sweep_and_keeps_what_was_done(tmp_path):
    out = tmp_path / "part.csv"
    run = clirun.OnATerminal(["sweep", "--samples", "4000", "--chunk", "20", "--out", out,
                              "--json"])
    run.wait_for(r" ([6-9]\d|[1-9]\d\d+)/4000 ")  # the bar: 60 or more robots done
    p = run.interrupt()
    assert p.returncode == 130, p.stderr
    s = json.loads(p.stdout)
    assert 0 < s["samples"] < 4000 and s["complete"] is False
    spec, rows, info = read_results(str(out))
    assert len(rows) == s["samples"] and info["complete"] is False
    assert [r["sample"] for r in rows] == list(range(len(rows)))  # whole chunks, in order


def test_recorded_runs_fly_the_sweeps_own_controller(tmp_path, params, monkeypatch):
    # lqg-preview at N = 3, not the default N: each recorded run's metrics are the row's
    from app.studies.sweep import record_runs
    from controllers import steptest
    spec = SweepSpec(uncertainty=Uncertainty.load(None, params), controller="lqg-preview",
                     seed=4, axes=("y",), preview=3).validate()
    row = measure_chunk(spec, simulate_robots(spec, [spec.robot(1)], spec.build()))[0]
    flown = []
    real = steptest.run_step_test

    def spy(controller, *a, **kw):
        flown.append(r := real(controller, *a, **kw))
        return r

    monkeypatch.setattr(steptest, "run_step_test", spy)
    record_runs(str(tmp_path / "w.rrd"), spec, [(row, "y", "robot 1 y")])
    assert len(flown) == 1 and (tmp_path / "w.rrd").stat().st_size > 10_000
    for m in METRIC_KEYS:
        want = row[f"y.{m}"]  # None: not met within the test, in both
        assert flown[0].metrics[m] == (None if want is None else pytest.approx(
            want, rel=1e-9, abs=1e-12)), m
