"""The whole loop of docs/workflow.md on a robot the console has never seen, end to end: the
robot emulator (its own process) flies tests/data/unseen-robot.toml, which nothing else reads;
``rada hardware --scenario excite`` logs it, ``rada calibrate`` fits a profile to the log,
``rada tune --profile`` tunes on the fitted profile (a small budget), ``rada hardware
--scenario step-x --weights`` sends the tuned design through the Monte Carlo gate and flies the
step test, and ``rada compare`` reads the flight, which holds both designs. Most of its time is
the 60 s excitation and the 20 s step test, flown in real time."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from app.review.designs import read_designs
from tests.clirun import rada, scripted_against_emulator

pytestmark = pytest.mark.realtime

UNSEEN = Path(__file__).resolve().parent / "data" / "unseen-robot.toml"
SPEC = "[max]\nrise_s = 0.9\npeak_accel_deg = 1.0\n"


def test_tune_fly_compare_on_a_robot_never_seen(tmp_path):
    # each flight a process of its own against a fresh emulator of the unseen robot, tried
    # again only when teleop's stale-link stop ended it (a loaded machine's stall: the run
    # says so and exits 1, as it must): tests.clirun.scripted_against_emulator
    robot = dict(duration=600.0, profile=str(UNSEEN), controller="lqg")
    fitted = tmp_path / "fitted.toml"
    r = scripted_against_emulator(["--scenario", "excite", "--record",
                                   tmp_path / "excite-{try}.rrd"], robot, timeout=240)
    assert r.returncode == 0 and "scripted run excite done" in r.stdout, _tail(r)
    excite = sorted(tmp_path.glob("excite-*.rrd"))[-1]
    r = rada("calibrate", str(excite), "--out", str(fitted), timeout=300)
    profile = tomllib.loads(fitted.read_text())
    assert "params" in profile
    spec, tuned = tmp_path / "spec.toml", tmp_path / "tuned.toml"
    spec.write_text(SPEC)
    r = rada("tune", "--spec", str(spec), "--profile", str(fitted), "--budget", "8",
             "--out", str(tuned), timeout=300)
    assert "profile" in tuned.read_text()
    r = scripted_against_emulator(["--scenario", "step-x", "--weights", tuned, "--record",
                                   tmp_path / "step-{try}.rrd"], robot, timeout=300)
    assert r.returncode == 0, _tail(r)
    assert "the Monte Carlo gate passed" in r.stdout and "in force on the robot" in r.stdout
    assert "scripted run step-x done" in r.stdout
    step = sorted(tmp_path.glob("step-*.rrd"))[-1]
    rows = read_designs([str(step)])
    assert [x.where for x in rows][:2] == ["robot", "shadow"] and rows[0].label == "built-in"
    assert any(x.where == "robot" and x.label == "tuned.toml" for x in rows)
    tuned_data = {k: v for k, v in tomllib.loads(tuned.read_text()).items()
                  if k != "controller"}
    sent = next(x for x in rows if x.label == "tuned.toml")
    assert sent.data == tuned_data
    r = rada("compare", str(step), timeout=300)
    assert r.returncode == 0 and "step test: x axis" in r.stdout
    # the flight holds two designs: the robot's built-in one (no step test under it) and the
    # tuned one, under which the step test flew
    assert "step metrics of the robot per design" in r.stdout
    assert "(built-in)" in r.stdout and "no step test" in r.stdout
    assert "(tuned.toml), " in r.stdout and ": step test on x" in r.stdout


def _tail(r) -> str:
    """A run's exit code and the ends of its output, where a scripted run says why it ended."""
    return f"exit {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
