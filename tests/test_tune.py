"""Weight tuning: spec files, the log-scale search space with one R entry fixed, finite
penalties, a generation per batch, budget and determinism on an injected clock, and `rada tune`
writing weights that `rada design` and `rada scenario` load."""

import json
import math
from pathlib import Path

import pytest

from controllers import tune as tn
from controllers.tune import DESIGN_PENALTY, FALL_PENALTY, Evaluator, Space, TuneSpec, tune
from controllers.uncertainty import Uncertainty
from controllers.weights import preset_data
from tests import clirun
from tests.clirun import rada

ROOT = Path(__file__).resolve().parent.parent
BENCH = {"max": {"rise_s": 0.7, "peak_accel_deg": 0.69, "reject_accel_s": 3.05}}


@pytest.mark.parametrize("text,words", [
    ("[max]\nrise_time = 0.6\n", "unknown metric 'rise_time'"),
    ("[max]\nrise_s = 0.6\n[min]\nrise_s = 0.8\n", "min 0.8 > max 0.6"),
    ('[max]\nrise_s = "fast"\n', "must be a finite number"),
    ("[most]\nrise_s = 0.6\n", "unknown section [most]"),
    ("[max]\n", "bounds no metric"),
])
def test_bad_specs_are_one_line_naming_the_entry(text, words):
    with pytest.raises(ValueError) as e:
        TuneSpec.from_mapping(__import__("tomllib").loads(text), "s.toml")
    assert words in str(e.value) and "s.toml" in str(e.value) and "\n" not in str(e.value)


def test_a_bad_spec_is_exit_2_on_the_command_line(tmp_path):
    f = tmp_path / "spec.toml"
    f.write_text("[max]\npeak_deg = 0.5\n")
    r = rada("tune", "--spec", str(f), check=False)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "unknown metric 'peak_deg'" in r.stderr and "Traceback" not in r.stderr


def test_the_space_is_log_scale_with_pairs_zeros_and_one_r_entry_fixed():
    thesis = preset_data("lqg")
    for independent in (False, True):
        sp = Space.around(None, independent)
        assert sp.weights(sp.x0()) == {k: pytest.approx(thesis[k], rel=1e-12)
                                       for k in sp.weights(sp.x0())}
        moved = sp.weights(sp.x0() + 1.0)  # every searched value ten times larger
        assert moved["Q_u"][0] == 1.0 and moved["Q_x"][7] == 0.0  # fixed R, zero stays zero
        assert moved["Q_w"] == thesis["Q_w"] and moved["Q_v"] == thesis["Q_v"]
        assert moved["Q_x"][3] == pytest.approx(10 * thesis["Q_x"][3], rel=1e-12)
    pairs, free = Space.around(), Space.around(None, True)
    assert len(pairs.groups) == 6 and len(free.groups) == 7 + 5 + 4
    assert all(("Q_u", 0) not in g for g in free.groups + pairs.groups)
    w = pairs.weights(pairs.x0() + 0.5)
    assert w["Q_x"][0] == w["Q_x"][1] and w["Q_I"][3] == w["Q_I"][4]  # x/y pairs tied


def test_penalties_are_finite_and_ordered(params, monkeypatch):
    spec = TuneSpec.from_mapping(BENCH)
    calls = []
    real = tn.rollout_batch
    monkeypatch.setattr(tn, "rollout_batch", lambda *a, **k: calls.append(1) or real(*a, **k))
    ev = Evaluator(params, spec)
    thesis = preset_data("lqg")
    blind = dict(thesis, Q_x=[0.0] * 8, Q_I=[0.0] * 5)  # nothing weighted: refused
    a, b = ev.evaluate([thesis, blind])
    assert len(calls) == 1  # the generation is one batch
    assert 0 < a.score < 1 and a.metrics["x"]["peak_accel_deg"] > 0.69  # the thesis misses
    assert b.score == DESIGN_PENALTY and "detectable" in b.reason and b.metrics is None
    delayed = Uncertainty.from_text('[camera.delay]\ndist = "choice"\nvalues = [12]\n')
    falls = Evaluator(params, spec, [delayed.robot(params, 0, 0)], axes=("x",))
    c = falls.evaluate([thesis])[0]
    assert FALL_PENALTY <= c.score < DESIGN_PENALTY and "fell" in c.reason
    assert all(math.isfinite(e.score) for e in (a, b, c))


def test_the_budget_and_the_seed_on_an_injected_clock(params):
    impossible = TuneSpec.from_mapping({"max": {"peak_accel_deg": 0.01}})

    def runs(seed):
        t = [0.0]

        def clock():
            t[0] += 1.0
            return t[0]
        return tune(params, impossible, budget_s=10.0, seed=seed, clock=clock, popsize=4)

    a, b, c = runs(3), runs(3), runs(4)
    assert a.stopped == "budget" and not a.met and 1 <= a.generations <= 5
    assert a.weights == b.weights and a.evaluations == b.evaluations == 1 + 4 * a.generations
    assert c.weights != a.weights
    stop = tune(params, impossible, budget_s=100.0, popsize=4, should_stop=lambda: True)
    assert stop.stopped == "asked" and stop.generations == 0
    # the start's evaluation took 2 s: a generation of 4 would end at 10 s, past the 6 s budget,
    # so none is begun (a large --robust with a short --budget ends within the budget)
    ticks = iter([0.0, 0.0, 2.0] + [2.0] * 10)
    slow = tune(params, impossible, budget_s=6.0, popsize=4, clock=lambda: next(ticks))
    assert slow.stopped == "budget" and slow.generations == 0 and slow.evaluations == 1


@pytest.mark.realtime
def test_rada_tune_meets_the_benchmark_spec_and_writes_loadable_weights(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(TuneSpec.from_mapping(BENCH).to_toml())
    out = tmp_path / "tuned.toml"
    o = json.loads(rada("tune", "--spec", str(spec), "--budget", "120", "--out", str(out),
                        "--json").stdout)
    for k in ("weights", "metrics", "met", "evaluations", "seconds"):
        assert k in o, k
    assert o["met"] is True and o["seconds"] < 120 and o["evaluations"] > 1
    assert o["weights"]["controller"] == "lqg" and o["weights"]["Q_u"][0] == 1.0
    for axis in ("x", "y"):
        for m, bound in BENCH["max"].items():
            assert o["metrics"][axis][m] <= bound
    design = json.loads(rada("design", "--weights", str(out), "--json").stdout)
    assert max(abs(complex(*z)) for z in design["poles"]) < 1.0
    sc = json.loads(rada("scenario", "--weights", str(out), "--axis", "y", "--json").stdout)
    for m in BENCH["max"]:
        assert math.isclose(sc["metrics"][m], o["metrics"]["y"][m], rel_tol=1e-9), m


def test_tuned_weights_start_the_console_and_its_sliders(params, tmp_path):
    """`rada sim --weights`: the session's LQG is designed with them and the sliders show them
    (a refused file is one line, exit 2, before anything starts)."""
    from types import SimpleNamespace

    import numpy as np

    from app.console.dashboard import initial_tuning, thesis_weights
    from app.console.simcore import SessionConfig, SimCore
    from controllers import registry
    sp = Space.around()
    tuned = {"controller": "lqg", **sp.weights(sp.x0() + 0.3)}
    core = SimCore(params, SessionConfig(weights=tuned))
    try:
        want = registry.build("lqg", params, tuned).state_space()
        for a, b in zip(core.bank["lqg"].state_space(), want, strict=False):
            assert np.array_equal(a, b)
        thesis = registry.build("lqg", params).state_space()
        assert not np.array_equal(core.bank["lqg"].state_space()[2], thesis[2])
    finally:
        core.close()
    session = SimpleNamespace(spec=SimpleNamespace(config=SessionConfig(weights=tuned)))
    weights, _ = initial_tuning(session)
    assert weights["Q_x"] == tuned["Q_x"] and weights["Q_I"] == tuned["Q_I"]
    assert initial_tuning(SimpleNamespace())[0] == thesis_weights()
    bad = tmp_path / "bad.toml"
    bad.write_text((ROOT / "static/weights/thesis-lqg.toml").read_text()
                   .replace("Q_u = [1.0,", "Q_u = [-1.0,"))
    r = rada("sim", "--weights", str(bad), "--port", "0", "--duration", "1", check=False)
    assert r.returncode == 2 and "Q_u must be positive definite" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


@pytest.mark.realtime
def test_ctrl_c_stops_rada_tune_and_keeps_the_best_weights(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text("[max]\npeak_accel_deg = 0.01\n")  # never met: runs to the budget
    out = tmp_path / "best.toml"
    run = clirun.OnATerminal(["tune", "--spec", spec, "--budget", "300", "--out", out,
                              "--json"])
    # the bar (redrawn at most every 0.1 s, so it may skip one): two generations done
    run.wait_for(r"gen ([2-9]|\d\d+), \d+ designs")
    p = run.interrupt()
    assert p.returncode == 130, p.stderr
    o = json.loads(p.stdout)
    assert o["stopped"] == "asked" and o["met"] is False and o["seconds"] < 100
    assert o["generations"] >= 2 and o["evaluations"] > 2
    design = json.loads(rada("design", "--weights", str(out), "--json").stdout)
    assert max(abs(complex(*z)) for z in design["poles"]) < 1.0


def test_a_metric_bounded_both_ways_prints_both_bounds():
    from app.studies.tune import tune_text
    spec = TuneSpec.from_mapping({"max": {"rise_s": 0.7}, "min": {"rise_s": 0.1}}, "spec")
    obj = {"met": True, "evaluations": 1, "generations": 1, "seconds": 0.1, "stopped": "met",
           "metrics": {"x": {"rise_s": 0.5}}, "start": {"metrics": {"x": {"rise_s": 0.6}}},
           "weights": {k: preset_data("lqg")[k] for k in ("Q_x", "Q_u", "Q_I", "Q_w", "Q_v")}}
    row = next(line for line in tune_text(obj, spec, None, "nominal").splitlines()
               if line.split()[:1] == ["rise_s"])
    assert row.endswith("<= 0.7 >= 0.1")
    text = tune_text(obj, spec, None, "nominal")
    assert "Q_I = diag(800, 800, 500, 60 000, 60 000)" in text and "e+" not in text, text


def test_robust_robots_of_a_profile_keep_its_camera_spread_around_it():
    """``rada tune --profile F --robust N``: each drawn robot's camera is the profile's with the
    draw's delay added and its noise added in quadrature (the profile's link kept)."""
    from app.studies.tune import camera_around
    from rada_model.simulator import CameraConfig
    profile = CameraConfig(noise_std=(3e-4, 4e-4, 0.0, 0.0, 0.0), delay=1, loss=0.1)
    drawn = CameraConfig(noise_std=(4e-4, 3e-4, 1e-3, 0.0, 0.0), delay=2)
    cam = camera_around(profile, drawn)
    assert cam.delay == 3 and cam.loss == 0.1
    assert cam.noise_std == pytest.approx((5e-4, 5e-4, 1e-3, 0.0, 0.0), rel=1e-12)
    assert camera_around(profile, CameraConfig()) == profile
