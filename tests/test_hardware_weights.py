"""``rada hardware --scenario ... --weights FILE.toml``: the design goes first and the script
waits until the robot reports it in force; a refusal by the robot, a design the Monte Carlo
gate refuses, or a file that is not a design ends the command with one line and exit 2. The run's
logic is ticked against an emulated robot on loopback (tests/test_hardware_update.py's rig); the
command runs end to end against the emulator as its own process."""

from __future__ import annotations

import pytest

from app.console.scripted import REFUSED, ScriptedRun
from controllers.onboard import blob_for, update_id
from controllers.weights import preset_data
from tests.clirun import ROOT, rada, scripted_against_emulator
from tests.helpers import free_udp_port, toml_of
from tests.test_hardware_update import Rig

THESIS = {k: [float(x) for x in v] for k, v in preset_data("lqg").items() if k != "controller"}


def tick(r: Rig, run: ScriptedRun, n: int, log: list | None = None):
    """``n`` periods of the rig, the run's commands applied in the period after their submit;
    ``log`` gets (command, the core's update state then) of every submit."""
    out: list = []

    def submit(cmd):
        out.append(cmd)
        if log is not None:
            log.append((type(cmd).__name__, r.core.update and r.core.update.state))

    run.submit = submit
    for _ in range(n):
        cmds, out[:] = list(out), []
        r.period(cmds)
        if run.check(r.clock.now):
            break
    return out


def test_the_script_waits_until_the_controller_is_in_force(params):
    r = Rig(params)
    try:
        r.core.scripted = True
        r.run(5)
        blob = blob_for("pid", params)
        run = ScriptedRun(r.core, "step-x", None, r.clock.now, blob, "pid.toml")
        log: list = []
        tick(r, run, 12, log)
        assert run.outcome is None and run.update_took_s == pytest.approx(0.01, abs=1e-9)
        assert r.core.real.controller_id == update_id(blob)
        # the scenario was requested once, and only after the robot reported the controller in
        # force
        assert log == [("SendController", None), ("RunScenario", "in force")]
        assert run.requested_at is not None
    finally:
        r.close()


def test_a_controller_the_robot_refuses_ends_the_run_with_its_reason(params):
    from rada_model.dynamics import equilibrium_state
    from rada_model.names import State
    s0 = equilibrium_state(params)
    s0[State.PHI], s0[State.PHIDOT] = 0.45, 1.0  # the mast goes down: the robot refuses updates
    r = Rig(params, initial_state=s0)
    try:
        r.core.scripted = True
        r.run(100)
        run = ScriptedRun(r.core, "step-x", None, r.clock.now, blob_for("pid", params), "p")
        tick(r, run, 20)
        assert run.outcome == REFUSED and run.exit_code == 2
        assert "the robot refused controller p" in run.reason and "fallen" in run.reason
        assert run.requested_at is None  # the script never started
    finally:
        r.close()


def test_a_controller_the_console_refuses_to_send_ends_the_run_at_once(params):
    """A blob the robot would refuse never leaves the console (no sender is made): the run ends
    at the next check with the console's reason, not by waiting for an answer."""
    r = Rig(params)
    try:
        r.core.scripted = True
        r.run(5)
        blob = bytearray(blob_for("pid", params))
        blob[-1] ^= 0xFF  # its checksum no longer matches
        run = ScriptedRun(r.core, "step-x", None, r.clock.now, bytes(blob), "bad.toml")
        tick(r, run, 3)
        assert r.core.update is None and run.outcome == REFUSED and run.exit_code == 2
        assert run.reason.startswith("controller not sent, the robot would refuse it: ")
        assert "\n" not in run.reason and run.requested_at is None
    finally:
        r.close()


@pytest.mark.realtime
def test_rada_hardware_weights_sends_the_design_then_flies_the_step_test(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text(toml_of({**THESIS, "Q_u": [2.0] * 5}))
    r = scripted_against_emulator(["--scenario", "step-x", "--weights", good],
                                  dict(duration=200.0, profile="ideal", controller="lqg"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "the Monte Carlo gate passed: all 200 robots held" in r.stdout
    assert "controller good.toml" in r.stdout and "in force on the robot" in r.stdout
    assert r.stdout.index("in force on the robot") < r.stdout.index("scripted run step-x done")
    assert "rise_s" in r.stdout


@pytest.mark.parametrize("body, why", [
    (toml_of({**THESIS, "Q_v": [1e5] * 5}), "198 of 200 robots"),
    ("Q_x = [1, 2", "not valid TOML"),
    (toml_of({**THESIS, "Q_I": [800.0, 800.0, 0.0, 60000.0, 60000.0]}), "not detectable"),
])
def test_a_design_the_gate_or_the_model_refuses_is_one_line_exit_2(tmp_path, body, why):
    f = tmp_path / "good.toml"
    f.write_text(body)
    port = free_udp_port()  # nothing listens: the refusal comes before anything binds
    r = rada("hardware", "--telemetry-port", str(port), "--robot", "127.0.0.1:9",
             "--scenario", "step-x", "--weights", str(f), timeout=300, check=False)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = [x for x in r.stderr.splitlines() if x.startswith("rada: error")]
    assert len(lines) == 1 and why in lines[0], r.stderr


def test_weights_without_a_scenario_and_no_gate_without_weights_are_refused(tmp_path):
    weights = tmp_path / "x.toml"  # a readable file: the flag's own check passes
    weights.write_text((ROOT / "static/weights/thesis-lqg.toml").read_text())
    for flags, why in ((["--weights", str(weights)], "--weights needs --scenario"),
                       (["--scenario", "step-x", "--no-gate"], "--no-gate goes with")):
        r = rada("hardware", "--telemetry-port", "9999", "--robot", "127.0.0.1:9", *flags,
                 check=False)
        assert r.returncode == 2 and why in r.stderr, r.stderr
