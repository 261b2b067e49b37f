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
