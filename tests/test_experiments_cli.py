"""The experiments on the command line: ``--camera-loss``/``--camera-burst`` reach the run
(scenario, sweep, a profile's ``[camera]``), loss 0 is the run without them, and bad values are
one line and exit 2."""

import json

import pytest

from tests.clirun import rada


def _metrics(*args):
    r = rada("scenario", "--controller", "lqg", "--json", *args)
    return json.loads(r.stdout)["metrics"]


def test_scenario_loss_zero_is_the_plain_run_and_loss_changes_it(tmp_path):
    plain = _metrics()
    assert _metrics("--camera-loss", "0") == plain
    lossy = _metrics("--camera-loss", "0.4", "--camera-burst", "3")
    assert lossy["rise_s"] > plain["rise_s"] + 0.05
    prof = tmp_path / "lossy.toml"
    prof.write_text('base = "table-4.5"\n[camera]\nloss = 0.4\nburst = 3\n')
    assert _metrics("--profile", str(prof)) == lossy
    assert _metrics("--profile", str(prof), "--camera-loss", "0") == plain


def test_sweep_takes_the_camera_link(tmp_path):
    out = tmp_path / "s.csv"
    r = rada("sweep", "--samples", "2", "--axis", "x", "--controller", "pid",
             "--camera-loss", "0.2", "--out", str(out), "--json")
    again = rada("scenario", "--replay", f"{out}:1", "--json")
    assert json.loads(again.stdout)["identical"] is True
    assert json.loads(r.stdout)["samples"] == 2


@pytest.mark.parametrize("command", ["scenario", "sweep", "sim"])
@pytest.mark.parametrize("flags, words", [
    (["--camera-loss", "1"], "[0, 1)"), (["--camera-loss", "-0.1"], "[0, 1)"),
    (["--camera-loss", "x"], "[0, 1)"), (["--camera-burst", "0.5"], ">= 1"),
    (["--camera-loss", "0.95", "--camera-burst", "2"], "cannot have bursts as short")])
def test_bad_camera_links_are_one_line_and_exit_2(command, flags, words):
    r = rada(command, *flags, check=False)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and words in r.stderr, r.stderr


def test_a_bad_profile_link_is_one_line(tmp_path):
    prof = tmp_path / "bad.toml"
    prof.write_text('[camera]\nloss = 1.5\n')
    r = rada("scenario", "--profile", str(prof), check=False)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "camera loss" in r.stderr


@pytest.mark.parametrize("command", ["scenario", "sweep", "sim", "compare", "design",
                                     "robot-emulator"])
@pytest.mark.parametrize("value", ["-1", "101", "2.5", "x"])
def test_bad_previews_are_one_line_and_exit_2(command, value):
    r = rada(command, "--controller", "lqg-preview", "--preview", value, check=False)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "0..100" in r.stderr, r.stderr


def test_the_robot_emulator_refuses_a_preview_it_cannot_hold_in_one_line():
    r = rada("robot-emulator", "--telemetry-to", "127.0.0.1:9", "--listen", "0",
             "--controller", "lqg-preview", "--preview", "10", "--duration", "0.1", check=False)
    assert r.returncode == 2 and r.stdout == "", r.stdout
    assert r.stderr.strip() == ("rada: error: lqg-preview with a preview of 10 periods has 33 "
                                "states; the robot holds at most 32 (RADA_MAX_STATES): "
                                "--preview 0..9 on the robot"), r.stderr


def test_scenario_runs_lqg_preview_with_its_preview():
    a = _metrics_of("lqg-preview", "--preview", "0")
    b = _metrics_of("lqg-preview", "--preview", "5")
    assert a["peak_stop_deg"] > b["peak_stop_deg"] + 0.2


def _metrics_of(controller, *args):
    r = rada("scenario", "--controller", controller, "--axis", "y", "--json", *args)
    return json.loads(r.stdout)["metrics"]


def test_the_studies_write_a_table_and_a_figure(tmp_path):
    r = rada("study", "preview", "--max", "1", "--samples", "0", "--out", str(tmp_path),
             "--json")
    obj = json.loads(r.stdout)
    assert [row["N"] for row in obj["rows"]] == [0, 1, None]
    lines = (tmp_path / "preview.csv").read_text().splitlines()
    assert len(lines) == 4 and lines[0].startswith("controller,N,x.peak_accel_deg")
    assert (tmp_path / "preview.png").read_bytes()[:4] == b"\x89PNG"
    r = rada("study", "camera-loss", "--losses", "0,0.4", "--bursts", "3", "--samples", "0",
             "--out", str(tmp_path), "--json")
    obj = json.loads(r.stdout)
    pid = [row for row in obj["rows"] if row["controller"] == "pid"]
    assert [(row["sweep"], row["loss"], row["burst"]) for row in pid] == [
        ("loss", 0.0, None), ("loss", 0.4, None), ("burst", 0.2, 3.0)]
    assert set(obj["first_fall_loss"]) >= {"pid", "lqg", "lqg-split", "lqg-preview"}
    assert (tmp_path / "camera_loss.png").exists()


@pytest.mark.parametrize("flags, words", [
    (["camera-loss", "--losses", "0,1"], "[0, 1)"), (["camera-loss", "--bursts", "0.5"], ">= 1"),
    (["camera-loss", "--burst-loss", "-1"], "[0, 1)"), (["preview", "--max", "-2"], ">= 0"),
    (["preview", "--max", "101"], "0..100")])
def test_bad_study_flags_are_one_line_and_exit_2(flags, words):
    r = rada("study", *flags, check=False)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert words in r.stderr, r.stderr


def test_the_console_sets_the_camera_loss_and_designs_the_preview(params):
    from app.console import commands as cm
    from app.console.simcore import SessionConfig, SimCore
    core = SimCore(params, SessionConfig(controller="lqg-preview", preview=4))
    try:
        assert core.bank["lqg-preview"].preview == 4
        assert core.design_info["lqg-preview"]["data"] == {"preview": 4}
        assert core.snapshot(None).camera_loss == 0.0
        core.apply(cm.SetCameraLoss(1, 0.3), 0.0)
        assert core.loop.plant.camera.loss == 0.3 and "30 %" in core.message
        assert core.snapshot(None).camera_loss == 0.3
        for k in range(200):
            core.step(k * 0.01)
        assert core.loop.plant.status == "ok" and core.loop._link.lost_count > 30
        core.apply(cm.SetCameraLoss(1, 1.5), 0.0)
        assert core.loop.plant.camera.loss == 0.3 and "[0, 1)" in core.message
        rt, info = core.designer.design("lqg-preview", {"preview": 7})
        assert rt.preview == 7 and info["max_pole"] < 1.0
    finally:
        core.close()


class _FailingEngine:
    """An engine whose chunks fail: for good (a cluster lost) or by Ctrl-C."""

    name = "failing"

    def __init__(self, exc):
        self.exc, self.closed = exc, False

    def map(self, spec, chunks):
        raise self.exc
        yield  # a generator, as the real engines' maps are

    def close(self):
        self.closed = True


def _study_args(*argv):
    from app.cli import build_parser
    return build_parser("study").parse_args(["study", *argv])


@pytest.mark.parametrize("exc, code, words", [
    (RuntimeError("cluster lost"), 1, "rada: error: the study stopped at a point after 0 of 2"),
    (KeyboardInterrupt(), 130, "rada study preview: interrupted; nothing written")])
def test_a_study_whose_robots_do_not_finish_writes_nothing_and_says_so(
        tmp_path, monkeypatch, capsys, exc, code, words):
    from app.studies import engine as eng
    from app.studies import experiments
    fake = _FailingEngine(exc)
    monkeypatch.setattr(eng, "engine_for", lambda scheduler: fake)
    out = tmp_path / "out"
    args = _study_args("preview", "--max", "0", "--samples", "2", "--out", str(out))
    assert experiments.run(args) == code
    err = capsys.readouterr()
    assert err.out == "" and len(err.err.strip().splitlines()) == 1 and words in err.err, err
    assert fake.closed and not out.exists()


def test_a_diverged_ideal_run_counts_as_the_first_fall():
    from app.studies.experiments import falls_from
    rows = [{"controller": "c", "sweep": "loss", "loss": p, "falls": 0, "x.status": s,
             "y.status": "ok"} for p, s in ((0.0, "ok"), (0.1, "diverged"), (0.2, "fallen"))]
    rows.append({"controller": "d", "sweep": "loss", "loss": 0.0, "falls": 0, "x.status": "ok",
                 "y.status": "ok"})
    assert falls_from(rows) == {"c": 0.1, "d": None}


def test_the_study_checks_its_uncertainty_file_first(tmp_path):
    r = rada("study", "preview", "--uncertainty", str(tmp_path), check=False)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "--uncertainty" in r.stderr and "directory" in r.stderr, r.stderr


def _file_check(*argv):
    """The one-line refusal ``app.cli`` would print before running ``argv`` (never run: the
    files are only looked at)."""
    from app import argtypes
    from app.cli import build_parser
    args = build_parser(argv[0]).parse_args(list(argv))
    with pytest.raises(ValueError) as e:
        argtypes.check_files(args, *args.rada_files)
    return str(e.value)


def test_no_output_may_overwrite_a_default_input(tmp_path):
    from controllers.uncertainty import default_file
    from controllers.weights import preset_file
    spec = tmp_path / "spec.toml"
    spec.write_text("[max]\npeak_accel_deg = 3\n")
    err = _file_check("tune", "--spec", str(spec), "--out", str(preset_file("lqg")))
    assert err.startswith("--out") and "thesis-lqg.toml" in err and "preset weights" in err
    link = tmp_path / "u.toml"
    link.symlink_to(default_file())
    err = _file_check("tune", "--spec", str(spec), "--robust", "2", "--out", str(link))
    assert "uncertainty file" in err, err
    (tmp_path / "camera_loss.csv").symlink_to(default_file())
    err = _file_check("study", "camera-loss", "--out", str(tmp_path))
    assert "camera_loss.csv" in err and "uncertainty file" in err, err
    (tmp_path / "preview.png").symlink_to(preset_file("lqg-bot"))
    err = _file_check("study", "preview", "--out", str(tmp_path))
    assert "preview.png" in err and "preset weights" in err, err
