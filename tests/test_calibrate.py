"""``rada calibrate`` (controllers/calibrate.py, app/review/calibrate.py): known parameters
recovered from a synthetic log of a simulated robot, the delay found exactly, the JSON contract,
logs refused or cut with a message, an input never overwritten, the targets fit."""

import json
import math
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from app.review.calibrate import parse_free, prepare_run
from app.review.logs import RobotLog, load_log, log_of_run, write_csv
from controllers.calibrate import (
    BOOTSTRAP,
    BOUNDS,
    DEFAULT_FREE,
    Free,
    RunProblem,
    battery_line,
    noise_estimate,
    resolve_free,
    simulate_run,
)
from controllers.closed_loop import frozen
from controllers.scripts import ExciteScript
from rada_model.names import INPUT_NAMES, OUTPUT_NAMES
from rada_model.parameter_sets import parameter_set
from rada_model.profiles import load_profile
from rada_model.simulator import CAMERA_NOISE_TYPICAL, CameraConfig
from tests import clirun

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure

ROOT = Path(__file__).resolve().parent.parent
JSON_KEYS = {"params", "delay", "fit_before", "fit_after", "correlated", "simulations",
             "seconds", "unidentified", "interval"}
TARGET_KEYS = JSON_KEYS | {"metrics", "fit_error", "ideal_fit_error", "cross_prediction"}
TRUTH = dict(V_bat=7.1, u_dead=7000.0, mu_rx=0.2, mu_ry=0.15, mu_rpsi=0.12, x_cm=0.003,
             y_cm=-0.002)
TRUE_DELAY = 2
TOLERANCE = dict(V_bat=0.03, u_dead=0.05, mu_rx=0.05, mu_ry=0.05, mu_rpsi=0.05)
"""Relative tolerances of the recovered values (the offsets: 1.5 mm absolute)."""


rada = partial(clirun.rada, check=False)


def truth_profile():
    ideal = load_profile("ideal")
    return ideal.replace(name="truth", params=ideal.params.replace(**TRUTH),
                         camera=CameraConfig(noise_std=CAMERA_NOISE_TYPICAL, delay=TRUE_DELAY),
                         battery_sag=(0.1 / 60, 0.05 / 60), battery_noise_std=0.01)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """60 s of the excite sequence on a robot with known parameters, as a logger's CSV."""
    run, U = simulate_run(truth_profile(), parameter_set("table-4.5"), "lqg",
                          ExciteScript().references(), seed=1)
    path = tmp_path_factory.mktemp("cal") / "excite.csv"
    write_csv(path, log_of_run(run, U),
              comment="synthetic: the excite sequence on a known robot")
    return path


def test_calibrate_recovers_known_parameters(synthetic, tmp_path):
    out = tmp_path / "fitted.toml"
    r = rada("calibrate", str(synthetic), "--json", "--out", str(out))
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    assert set(obj) == JSON_KEYS
    assert obj["delay"] == TRUE_DELAY  # searched, found exactly
    assert set(obj["params"]) == set(DEFAULT_FREE) - {"delay"}
    from scipy.stats import t as student
    q = float(student.ppf(0.975, BOOTSTRAP - 1))
    assert obj["interval"] == {"method": "parametric bootstrap", "replicates": BOOTSTRAP}
    assert obj["unidentified"] == []
    for name, truth in TRUTH.items():
        p = obj["params"][name]
        assert set(p) == {"value", "stderr", "ci95", "identified", "bias"}
        v, se, (lo, hi) = p["value"], p["stderr"], p["ci95"]
        if name in TOLERANCE:
            assert abs(v - truth) <= TOLERANCE[name] * abs(truth), (name, v)
        else:
            assert abs(v - truth) <= 0.5e-3, (name, v)  # the offsets: from the commands
        assert p["identified"] and 0 < se and lo < truth < hi, (name, v, se, lo, hi)
        # the fit and the fit less the bootstrap's bias, each +- t se
        b = p["bias"]
        assert lo == pytest.approx(min(v, v - b) - q * se, rel=1e-9, abs=1e-12)
        assert hi == pytest.approx(max(v, v - b) + q * se, rel=1e-9, abs=1e-12)
    assert set(obj["fit_before"]) == set(obj["fit_after"]) == set(OUTPUT_NAMES) | set(
        INPUT_NAMES)
    for name in OUTPUT_NAMES:
        assert obj["fit_after"][name] >= obj["fit_before"][name] - 0.1, name
    assert obj["fit_after"]["theta"] > 70 and obj["fit_before"]["theta"] < 50
    assert obj["simulations"] > 0 and obj["seconds"] > 0
    assert all(len(c) == 3 and abs(c[2]) > 0.95 for c in obj["correlated"])
    # the written profile is one every command takes, with the log's camera and batteries
    fitted = load_profile(out)
    assert fitted.camera.delay == TRUE_DELAY
    assert math.degrees(fitted.camera.noise_std[0]) == pytest.approx(0.05, rel=0.1)
    assert fitted.camera.noise_std[3] == pytest.approx(2e-4, rel=0.1)
    assert fitted.battery_sag[1] * 60 == pytest.approx(0.05, rel=0.2)
    assert fitted.battery_noise_std == pytest.approx(0.01, rel=0.2)
    assert fitted.params.u_dead == pytest.approx(obj["params"]["u_dead"]["value"], rel=1e-5)
    assert out.read_text().startswith("# Made by: rada calibrate ")
    s = rada("scenario", "--profile", str(out), "--json")
    assert s.returncode == 0 and json.loads(s.stdout)["profile"] == "fitted"


def test_the_text_report(synthetic):
    r = rada("calibrate", str(synthetic), "--free", "u_dead", "--profile",
             str(ROOT / "static/profiles/ideal.toml"))
    assert r.returncode == 0, r.stderr
    for text in ("camera delay: 0", "u_dead", "95 % interval", "fit [%]", "before", "after",
                 "closed-loop simulations in"):
        assert text in r.stdout, text


def test_short_still_and_unparseable_logs_are_one_line_exit_2(synthetic, tmp_path):
    lines = synthetic.read_text().splitlines()
    short = tmp_path / "short.csv"
    short.write_text("\n".join(lines[:300]) + "\n")
    header = lines[1].split(",")
    still = tmp_path / "still.csv"
    rows = []
    for line in lines[2:]:
        cells = line.split(",")
        for c in ("xdot_ref", "ydot_ref", "psi_ref"):
            cells[header.index(c)] = "0"
        rows.append(",".join(cells))
    still.write_text("\n".join(lines[:2] + rows) + "\n")
    standing = tmp_path / "standing.csv"  # references that move, a robot that stands still
    rows = []
    for line in lines[2:]:
        cells = line.split(",")
        for c in ("xdot", "ydot", "psi", "x", "y"):
            cells[header.index(c)] = "0"
        rows.append(",".join(cells))
    standing.write_text("\n".join(lines[:2] + rows) + "\n")
    late = tmp_path / "late.csv"  # the first reference change 0.99 s before the last row
    rows = []
    for i, line in enumerate(lines[2:802]):
        cells = line.split(",")
        if i < 700:
            for c in ("xdot_ref", "ydot_ref", "psi_ref"):
                cells[header.index(c)] = "0"
        else:
            cells[header.index("xdot_ref")] = "0.35"
        rows.append(",".join(cells))
    late.write_text("\n".join(lines[:2] + rows) + "\n")
    bad = tmp_path / "bad.csv"
    bad.write_text(lines[1] + "\n" + lines[2].replace(lines[2].split(",")[1], "nan", 1) + "\n")
    garbage = tmp_path / "garbage.rrd"
    garbage.write_bytes(b"not a recording")
    out = tmp_path / "never-written.toml"
    for path, message in ((short, "too short to calibrate on"), (still, "no excitation"),
                          (standing, "no excitation: the robot stood still"),
                          (late, "too short for the camera-delay search: 0.99 s of rows after "
                                 "the first reference change"),
                          (bad, "not a finite number"), (garbage, "cannot read"),
                          (tmp_path / "missing.csv", "no such file")):
        r = rada("calibrate", str(path), "--out", str(out))
        assert r.returncode == 2, (path, r.stderr)
        err = r.stderr.strip().splitlines()
        assert len(err) == 1 and message in err[0], (path, r.stderr)
        assert not out.exists()  # nothing written


def test_gaps_and_a_changed_controller_are_cut_with_a_message(synthetic):
    run = load_log(synthetic)
    t = np.array(run.t)
    t[3000:] += 0.3  # 0.3 s of lost telemetry at 30 s
    gap = RobotLog(t=frozen(t), y=run.y, positions=run.positions, refs=run.refs,
                   batteries=run.batteries, U=run.U, motors=run.motors, source="gappy",
                   gaps=((float(t[2999]), float(t[3000])),))
    r, notes = prepare_run(gap)
    assert r.n == 3000 and any("a gap of 0.310 s" in n and "using the 3000 rows" in n
                               for n in notes)
    changed = RobotLog(t=run.t, y=run.y, positions=run.positions, refs=run.refs,
                       batteries=run.batteries, U=run.U, motors=run.motors, source="switch",
                       controller="lqg", controller_from_log=True,
                       controller_change_t=float(run.t[4500]))
    r, notes = prepare_run(changed)
    assert r.n == 4500 and any("the controller changes at t = 45.000 s" in n for n in notes)
    early = RobotLog(t=run.t, y=run.y, positions=run.positions, refs=run.refs,
                     batteries=run.batteries, U=run.U, motors=run.motors, source="early",
                     controller_change_t=float(run.t[300]))
    with pytest.raises(ValueError, match="too short to calibrate on: 2.99 s of rows before"):
        prepare_run(early)


def test_the_loader_sees_gaps_and_controller_changes(synthetic, tmp_path):
    lines = synthetic.read_text().splitlines()
    rows = lines[2:]
    kept = rows[:3000] + rows[3030:]
    kept = [r if i < 4000 else r.rsplit(",", 1)[0] + ",pid" for i, r in enumerate(kept)]
    path = tmp_path / "both.csv"
    path.write_text("\n".join(lines[:2] + kept) + "\n")
    log = load_log(path)
    assert log.gaps == ((pytest.approx(29.99), pytest.approx(30.3)),)
    assert log.controller == "lqg" and log.controller_change_t == pytest.approx(40.3)
    r = rada("calibrate", str(path), "--free", "V_bat", "--json")
    assert r.returncode == 0, r.stderr
    assert "a gap of 0.310 s in the timestamps after t = 29.990 s: using the 3000 rows" in r.stderr
    assert set(json.loads(r.stdout)) == JSON_KEYS


def test_out_never_overwrites_an_input(synthetic, tmp_path):
    start = tmp_path / "start.toml"
    builtin = ROOT / "static/profiles/ideal.toml"
    kept = builtin.read_text()
    start.write_text(kept)
    before = start.read_text()
    targets = tmp_path / "targets.toml"
    targets.write_text((ROOT / "static/targets/thesis-real-robot.toml").read_text())
    for args in ((str(synthetic), "--profile", str(start), "--out", str(start)),
                 ("--targets", str(targets), "--out", str(targets)),
                 ("--targets", str(targets), "--profile", "ideal", "--free", "V_quad",
                  "--out", str(builtin))):
        try:
            r = rada("calibrate", *args)
        finally:
            if builtin.read_text() != kept:  # never expected: put the built-in back
                builtin.write_text(kept)
                pytest.fail("the built-in profile was overwritten")
        assert r.returncode == 2, (args, r.stderr)
        assert ("never writes over an input" in r.stderr  # the built-in profile, by its name
                or "refusing to overwrite an input" in r.stderr), (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1
    assert start.read_text() == before
    r = rada("calibrate", str(synthetic), "--out", str(tmp_path / "fit.txt"))
    assert r.returncode == 2 and "a profile is a .toml file" in r.stderr


def test_targets_fit_keys_and_table(tmp_path):
    figures = tmp_path / "figures.toml"
    figures.write_text('[pid]\naxes = ["x"]\nrise_s = 0.6\npeak_accel_deg = 1.5\n')
    out = tmp_path / "t.toml"
    r = rada("calibrate", "--targets", str(figures), "--profile", "ideal", "--free",
             "V_bat,u_dead", "--json", "--out", str(out))
    assert r.returncode == 0, r.stderr
    obj = json.loads(r.stdout)
    assert set(obj) == TARGET_KEYS and obj["delay"] == 0
    assert obj["cross_prediction"] is None  # the figures of one controller
    assert 0 <= obj["fit_error"] < obj["ideal_fit_error"]
    cells = obj["metrics"]["pid"]["x"]
    assert set(cells) == {"rise_s", "peak_accel_deg"}
    assert set(cells["rise_s"]) == {"target", "before", "after"}
    before = sum(abs(c["before"] - c["target"]) / c["target"] for c in cells.values())
    after = sum(abs(c["after"] - c["target"]) / c["target"] for c in cells.values())
    assert after < before
    assert set(obj["fit_after"]) == {"pid x rise_s", "pid x peak_accel_deg"}
    assert load_profile(out).params.V_bat == pytest.approx(obj["params"]["V_bat"]["value"],
                                                           rel=1e-5)
    r = rada("calibrate", "--targets", str(figures), str(out))
    assert r.returncode == 2 and "not both" in r.stderr


def test_cross_prediction_judges_a_fit_where_it_was_not_fitted(tmp_path, params):
    """Two controllers' figures: each fold fits one controller's and predicts the other's; the
    ideal model's error on the same figures beside it is the ideal profile's own (text and
    --json alike)."""
    from controllers.calibrate import figure_errors
    from controllers.targets import read_targets
    figures = tmp_path / "two.toml"
    figures.write_text('[pid]\naxes = ["x"]\nrise_s = 0.7\npeak_accel_deg = 1.5\n'
                       '[lqg]\naxes = ["x"]\nrise_s = 0.8\npeak_accel_deg = 0.9\n')
    r = rada("calibrate", "--targets", str(figures), "--profile", "ideal", "--free",
             "V_bat,mu_rx", "--json")
    assert r.returncode == 0, r.stderr
    cp = json.loads(r.stdout)["cross_prediction"]
    assert set(cp) == {"measure", "folds", "error", "ideal_error", "better_than_ideal"}
    assert [f["fitted_on"] for f in cp["folds"]] == ["pid", "lqg"]
    targets = read_targets(figures)
    ideal = load_profile("ideal")
    for fold in cp["folds"]:
        assert set(fold) == {"fitted_on", "predicted", "fit_error", "error", "ideal_error",
                             "delay", "params", "figures"}
        other = fold["predicted"][0]
        assert fold["predicted"] == [other] and other != fold["fitted_on"]
        assert set(fold["figures"]) == {f"{other} x rise_s", f"{other} x peak_accel_deg"}
        from controllers.calibrate import _subset
        assert fold["ideal_error"] == pytest.approx(
            figure_errors(ideal, _subset(targets, [other]), params)["error"], rel=1e-12)
        for cell in fold["figures"].values():
            assert set(cell) == {"target", "predicted", "ideal"}
        err = np.mean([abs(c["predicted"] - c["target"]) / c["target"]
                       for c in fold["figures"].values()])
        assert fold["error"] == pytest.approx(err, rel=1e-12)
    assert cp["error"] == pytest.approx(np.mean([f["error"] for f in cp["folds"]]))
    assert cp["better_than_ideal"] == (cp["error"] < cp["ideal_error"])
    text = rada("calibrate", "--targets", str(figures), "--profile", "ideal", "--free",
                "V_bat,mu_rx").stdout
    assert "judged by what it predicts" in text and "fitted on" in text
    assert ("predicts better than the ideal model" in text) == cp["better_than_ideal"]


def test_targets_with_a_figure_never_produced_are_one_line_exit_2(tmp_path):
    """A target of "never" (rada scenario's word for a figure not met), or a figure the start
    profile does not produce (an open-loop cart that never reaches the band): one line, exit
    2, nothing written."""
    out = tmp_path / "fit.toml"
    never = tmp_path / "never.toml"
    never.write_text('[lqg]\naxes = ["x"]\nrise_s = "never"\n')
    weak = tmp_path / "weak.toml"  # the wheels so weak the open-loop command falls short
    weak.write_text('base = "table-4.6"\n[params]\nu_dead = 11264.0\nmu_rx = 0.35\n'
                    'mu_ry = 0.35\n')
    figures = tmp_path / "openloop.toml"
    figures.write_text('[lqg-pendulum-openloop]\naxes = ["x"]\nrise_s = 0.8\n'
                       'peak_accel_deg = 1.8\n')
    for args, message in (
            (("--targets", str(never)), 'lqg.rise_s = "never" is no target'),
            (("--targets", str(figures), "--profile", str(weak), "--free", "V_bat"),
             "the start profile never produces lqg-pendulum-openloop x rise_s")):
        r = rada("calibrate", *args, "--out", str(out))
        assert r.returncode == 2, (args, r.stderr)
        err = r.stderr.strip().splitlines()
        assert len(err) == 1 and message in err[0], (args, r.stderr)
        assert not out.exists()


def test_free_sets_and_bounds():
    p = parameter_set("table-4.5")
    free, delay = resolve_free(DEFAULT_FREE, p)
    assert delay and [f.name for f in free] == list(DEFAULT_FREE[:-1])
    assert all((f.lo, f.hi) == BOUNDS[f.name] for f in free)
    (k,), delay = resolve_free(["K_T"], p)
    assert not delay and (k.lo, k.hi) == (p.K_T / 2, p.K_T * 2)
    (w,), _ = resolve_free([("wheel_ovality", 0.0, 2.0)], p)
    assert w == Free("wheel_ovality", 0.0, 2.0) and w.value(w.z(0.5)) == pytest.approx(0.5)
    for bad, message in ((["nonsense"], "not a parameter"), (["V_bat", "V_bat"], "twice"),
                         ([("V_bat", 8.0, 7.0)], "LO < HI"), ([("V_bat", -1.0, 7.0)],
                                                              "not physical"),
                         ([("delay", 0, 3)], "takes no bounds"), ([], "nothing to fit")):
        with pytest.raises(ValueError, match=message):
            resolve_free(bad, p)
    assert parse_free("V_bat, u_dead=3000:9000,delay", ()) == ["V_bat", ("u_dead", 3000.0,
                                                                       9000.0), "delay"]
    assert parse_free(None, ("a",)) == ["a"]
    for bad in ("u_dead=3000", "u_dead=a:b", ","):
        with pytest.raises(ValueError, match="--free"):
            parse_free(bad, ())


def test_a_preview_log_is_replayed_at_its_preview(tmp_path):
    """``rada calibrate --controller lqg-preview --preview N``: the replay flies the preview the
    robot flew. On a noise-free log of N = 5 the replay of the true robot at N = 5 follows it
    (its residuals a few thousandths of the signals' spread); at N = 0 (what a replay without
    ``--preview`` flies) it does not."""
    ideal = load_profile("ideal")
    truth = ideal.replace(name="truth", params=ideal.params.replace(**TRUTH))
    design = parameter_set("table-4.5")
    refs = ExciteScript().references()[:1500]
    run, U = simulate_run(truth, design, "lqg-preview", refs, seed=0, preview=5)
    assert run.preview == 5
    path = tmp_path / "preview.csv"
    write_csv(path, log_of_run(run, U, controller="lqg-preview"))
    cost = {}
    for n in (5, 0):
        fit_run, _ = prepare_run(load_log(str(path)), "lqg-preview", preview=n)
        assert fit_run.preview == n
        free, _ = resolve_free(DEFAULT_FREE, ideal.params)
        prob = RunProblem([fit_run], design, ideal, free)
        z = prob.z0.copy()
        for i, f in enumerate(prob.free):
            z[i] = f.z(TRUTH[f.name]) if f.name in TRUTH else 0.5  # the rates: none
        r = prob.residuals(z[None, :], 0)[0].reshape(fit_run.n, -1)
        # after the first second: the replay's start (the plant's state as the first samples
        # show it) settles within it, for every controller
        cost[n] = float(np.sqrt(np.mean(r[100:] ** 2)))
    assert cost[5] < 5e-3 and cost[0] > 30 * cost[5], cost
    prepared, _ = prepare_run(load_log(str(path)), "lqg", preview=5)
    assert prepared.preview == 0  # the other controllers ignore it


def test_battery_and_noise_estimates():
    t = np.arange(1000) * 0.01
    rng = np.random.default_rng(0)
    a, b, sd = battery_line(t, 7.4 - 0.001 * t + rng.normal(0, 0.01, t.size))
    assert a == pytest.approx(7.4, abs=0.003) and b == pytest.approx(-0.001, abs=5e-4)
    assert sd == pytest.approx(0.01, rel=0.1)
    assert battery_line(t, np.full(t.size, np.nan)) is None
    run, _ = simulate_run(truth_profile(), parameter_set("table-4.5"), "lqg",
                          ExciteScript().references()[:2000], seed=3)
    ang, pos = noise_estimate([run])
    assert math.degrees(ang) == pytest.approx(0.05, rel=0.1) and pos == pytest.approx(2e-4,
                                                                                      rel=0.1)


def test_a_noise_free_replicate_log_is_the_fits_replay_of_the_log():
    """The bootstrap's replicate logs start where the fit's replay of the log starts (the
    log's angles, the fitted rates, the controller's state from the commands): without noise a
    replicate is that replay."""
    quiet = truth_profile().replace(battery_noise_std=0.0)
    design, start = parameter_set("table-4.5"), load_profile("ideal")
    run, _ = simulate_run(quiet, design, "lqg", ExciteScript().references()[:1500], seed=2)
    free, _ = resolve_free(DEFAULT_FREE, start.params)
    prob = RunProblem([run], design, start, free)
    prob.noise = (0.0,) * 5
    z = prob.z0.copy()
    z[-3:] = [0.45, 0.55, 0.52]  # some start rates: the replicate starts with them too
    (log,), = prob.replicate_logs(z, TRUE_DELAY, 1, seed=7)
    (y, u), = prob.simulate(z[None, :], TRUE_DELAY)
    assert np.max(np.abs(log.y - y[0])) < 1e-9
    assert np.max(np.abs(log.U - u[0])) < 1e-6  # PWM
    assert np.max(np.abs(log.y - run.y)) > 1e-4  # the start profile is not the truth


def test_the_reality_profile_predicts_what_its_comments_say(params):
    """static/profiles/reality.toml's error on the twenty figures it was fitted to, and the
    ideal model's on the same figures, are those its comments and docs/reality.md give
    (noise-free, each profile's camera delay); the fit's cross-prediction figures are the
    report of the command in its comments (docs/reality.md)."""
    from controllers.calibrate import figure_errors
    from controllers.targets import read_targets
    targets = read_targets(ROOT / "static/targets/thesis-real-robot.toml")
    shipped, ideal = load_profile("reality"), load_profile("ideal")
    text = (ROOT / "static/profiles/reality.toml").read_text()
    got = figure_errors(shipped, targets, params)
    assert len(got["figures"]) == 20
    assert got["error"] == pytest.approx(0.106, abs=0.0005)
    assert figure_errors(ideal, targets, params)["error"] == pytest.approx(0.272, abs=0.0005)
    assert "0.106   (the ideal model: 0.272)" in text
    assert shipped.camera.delay == 2 and shipped.params.wheel_ovality == 0.0
    from app.robot.emulator import REALITY_CROSS  # what rada robot-emulator --help says
    assert (f"cross-prediction, the two folds' mean:    {REALITY_CROSS[0]:.3f}   (the ideal "
            f"model: {REALITY_CROSS[1]:.3f}): better") in text
