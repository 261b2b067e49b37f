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


@pytest.mark.parametrize("command", ["scenario", "sweep", "sim"])
@pytest.mark.parametrize("value", ["-1", "101", "2.5", "x"])
def test_bad_previews_are_one_line_and_exit_2(command, value):
    r = rada(command, "--controller", "lqg-preview", "--preview", value, check=False)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "0..100" in r.stderr, r.stderr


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
