"""Scripted runs on the robot link (``rada hardware --scenario``): the scripts, the hardware
core tick by tick against a scripted robot (no deadman only while the robot reports itself
simulated), the run's logic with a made-up clock, and end to end against the emulator as its
own process."""

import math
import threading
import time

import numpy as np
import pytest

from app.console import commands as cm
from app.console.hardware import HardwareCore
from app.console.scripted import (
    ABORTED,
    DONE,
    NO_TELEMETRY,
    REFUSED,
    SCRIPT_START_S,
    ScriptedRun,
)
from app.link.protocol import Flag, Telemetry
from app.link.sockets import TelemetrySender
from controllers.scripts import EXCITE_END_S, SCENARIOS, ExciteScript, scenario_script
from controllers.steptest import StepScript
from rada_model.names import Output
from tests.clirun import rada, scripted_against_emulator
from tests.helpers import free_udp_port
from tests.test_hardware import (
    FakeClock,
    ScriptedRobot,
    period,
    rig,  # noqa: F401 - the fixture
    rows,
)

SIM = Flag.ARMED | Flag.SIMULATED


def test_the_scripts():
    assert SCENARIOS == ("step-x", "step-y", "excite")
    assert scenario_script("step-y") == StepScript("y")
    e = scenario_script("excite")
    assert isinstance(e, ExciteScript) and e.periods == round(EXCITE_END_S / 0.01) == 6000
    refs = e.references()
    for col in (Output.XDOT, Output.YDOT):  # steps of both signs on x and y
        assert refs[:, col].max() == pytest.approx(0.25) and refs[:, col].min() < -0.1
    # along the diagonals: the thesis's 0.35 m/s, every wheel turning
    speed = np.hypot(refs[:, Output.XDOT], refs[:, Output.YDOT])
    assert speed.max() == pytest.approx(0.25 * math.sqrt(2.0))
    both = (refs[:, Output.XDOT] != 0) & (refs[:, Output.YDOT] != 0)
    assert both.sum() == 4 * 400 + 2 * 300  # the four 0.35 m/s steps and the two smaller
    assert refs[:, Output.PSI].max() == pytest.approx(math.radians(30))
    assert refs[:, Output.PSI].min() == pytest.approx(-math.radians(30))
    moving = np.abs(refs[:, [Output.XDOT, Output.YDOT]]).max(axis=1) > 0
    assert not np.any(moving & (refs[:, Output.PSI] != 0))  # never moving while turned
    assert not moving[:200].any() and not moving[-300:].any()  # rest at both ends
    assert not e.done(5999) and e.done(6000)
    with pytest.raises(ValueError, match="unknown scenario"):
        scenario_script("wiggle")


@pytest.fixture
def scripted_rig(params):
    """As test_hardware's rig (an open link the test chose: a robot without the SIMULATED flag
    is driven, gated by the deadman)."""
    clock = FakeClock()
    robot_port = free_udp_port()
    core = HardwareCore(params, 0, ("127.0.0.1", robot_port), clock=clock, scripted=True,
                        unauthenticated=True)
    robot = ScriptedRobot(core, robot_port)
    try:
        yield core, robot, clock
    finally:
        core.close()
        robot.close()


def test_a_simulated_robot_runs_the_script_without_the_deadman(scripted_rig):
    core, robot, clock = scripted_rig
    period(core, robot, clock, flags=SIM)
    core.apply(cm.RunScenario(None, "step-x"), clock.now)
    assert "waiting for the robot to settle" in core.message
    sent = [period(core, robot, clock, flags=SIM) for _ in range(100 + 150)]
    assert core.robot_simulated and not core.teleop.scripts_need_deadman
    assert sent[-1].xdot_ref == pytest.approx(0.35)  # started after 1 s at rest, 1 s of rest
    assert all(c.xdot_ref == 0.0 for c in sent[:150])
    assert core.teleop.gate == ""


def test_a_real_robot_gates_the_script_by_the_deadman(scripted_rig):
    """The same run against telemetry without the SIMULATED flag: the references stay at zero
    (the deadman rule of the real robot) and switch off the moment the flag disappears."""
    core, robot, clock = scripted_rig
    period(core, robot, clock)
    core.apply(cm.RunScenario(None, "step-x"), clock.now)
    sent = [period(core, robot, clock) for _ in range(300)]
    assert core.robot_simulated is False and core.teleop.scripts_need_deadman
    assert all(c.xdot_ref == 0.0 for c in sent) and core.teleop.gate == "deadman not held"
    core.apply(cm.RunScenario(None, "step-x"), clock.now)
    sent = [period(core, robot, clock, flags=SIM) for _ in range(250)]
    assert sent[-1].xdot_ref == pytest.approx(0.35)
    assert period(core, robot, clock).xdot_ref == 0.0  # the flag is gone: gated at once


def test_the_console_takes_no_scripted_runs(rig):  # noqa: F811 - the fixture imported above
    core, robot, clock = rig
    period(core, robot, clock, flags=SIM)
    core.apply(cm.RunScenario(None, "excite"), clock.now)
    assert core.teleop.script is None and "rada hardware --scenario" in core.message


def test_the_excite_script_plays_all_axes(scripted_rig):
    core, robot, clock = scripted_rig
    period(core, robot, clock, flags=SIM)
    core.apply(cm.RunScenario(None, "excite"), clock.now)
    for _ in range(100):
        period(core, robot, clock, flags=SIM)
    k0 = core.teleop.script_k  # periods of the script played already
    assert 0 < k0 < 10 and not core.teleop.script_waiting
    seen = np.array([core.teleop.tick(clock.now + 0.01 * k)[[Output.XDOT, Output.YDOT,
                                                               Output.PSI]]
                     for k in range(6000 - k0)])
    ref = ExciteScript().references()[k0:, [Output.XDOT, Output.YDOT, Output.PSI]]
    np.testing.assert_allclose(seen[:, :2], ref[:, :2], atol=1e-12)
    assert np.max(np.abs(seen[:, 2] - ref[:, 2])) <= math.radians(30) + 1e-9  # rate-limited yaw
    assert seen[3300 - k0, 2] == pytest.approx(math.radians(30))
    assert core.teleop.finished is not None


def _packet(flags, timestamp=0.0) -> Telemetry:
    return Telemetry(y=np.zeros(5), positions=np.zeros(2), U=np.zeros(5), motors=np.zeros(8),
                     refs=np.zeros(5), batteries=[14.8, 7.4], controller="lqg", flags=flags,
                     timestamp=timestamp)


class StubCore:
    """What ScriptedRun reads of a hardware core."""

    def __init__(self):
        self.real = None
        self.robot_simulated = None
        self.scripts_done = 0
        self.dt = 0.01
        self.metrics = None
        self.metrics_axis = None
        self.controller_name = "lqg"
        self.message = ""
        self.refused = ""

        class Stats:
            stale = False

        class Receiver:
            stats = Stats()

        class Teleop:
            script = None
            script_waiting = False

        self.receiver, self.teleop = Receiver(), Teleop()


def test_the_run_logic_by_ticks():
    core, sent = StubCore(), []
    run = ScriptedRun(core, "step-x", sent.append, start=0.0)
    assert not run.check(5.0) and not sent
    core.real = _packet(SIM)
    core.robot_simulated = True
    assert not run.check(5.1) and isinstance(sent[0], cm.RunScenario)
    core.teleop.script = "step-x"  # the core has started it
    assert not run.check(5.11) and not run.check(20.0)
    core.teleop.script, core.scripts_done = None, 1
    assert run.check(21.0) and run.outcome == DONE and run.exit_code == 0
    # a real robot: refused before anything is requested
    core, sent = StubCore(), []
    run = ScriptedRun(core, "excite", sent.append, start=0.0)
    core.real, core.robot_simulated = _packet(Flag.ARMED), False
    assert run.check(0.5) and run.outcome == REFUSED and run.exit_code == 2 and not sent
    assert "needs the deadman" in run.reason
    # no telemetry at all
    run = ScriptedRun(StubCore(), "step-y", sent.append, start=0.0)
    assert not run.check(9.9) and run.check(10.1) and run.outcome == NO_TELEMETRY


def test_a_script_teleop_stopped_ends_the_run_instead_of_waiting_for_ever():
    """Teleop's safety stops (a stale link's above all) end the script: the run is then over
    with the reason, not waiting for a script that will never finish; a script that never
    starts ends it after SCRIPT_START_S."""
    core, sent = StubCore(), []
    run = ScriptedRun(core, "step-x", sent.append, start=0.0)
    core.real, core.robot_simulated = _packet(SIM), True
    assert not run.check(1.0) and sent
    core.teleop.script = "step-x"
    core.teleop.script_waiting = True
    assert not run.check(1.01)
    core.teleop.script_waiting = False
    assert not run.check(3.0)
    core.teleop.script = None  # teleop's stale-link stop
    core.message = "telemetry stale: teleop disabled until packets return"
    assert run.check(3.01) and run.outcome == ABORTED and run.exit_code == 1
    assert "stopped before its end (telemetry stale" in run.reason
    # requested, never started
    core, sent = StubCore(), []
    run = ScriptedRun(core, "excite", sent.append, start=0.0)
    core.real, core.robot_simulated = _packet(SIM), True
    assert not run.check(1.0)
    assert not run.check(1.0 + SCRIPT_START_S - 0.01)
    assert run.check(1.0 + SCRIPT_START_S + 0.01) and run.outcome == ABORTED
    assert f"did not start within {SCRIPT_START_S:g} s" in run.reason


def test_the_scripted_loop_runs_as_a_real_time_loop(monkeypatch, params, capsys):
    """``run_scripted`` runs the session's loop in its own thread as the session process runs its
    loop: that thread asks for real-time priority, and while the loop runs the switch interval is
    short and the start-up objects are frozen out of the collector's sight (before, a full
    collection held the GIL for 0.1-0.15 s on a loaded machine, the receiver waited for it, and
    the telemetry went stale). Afterwards both are as they were."""
    import gc
    import sys

    from app import runtime
    from app.console import process, scripted
    seen = {}

    class StandIn:
        core = StubCore()
        core.telemetry_port = 9

        def submit(self, cmd):
            pass

        def run(self, until):
            seen.update(frozen=gc.get_freeze_count(), switch=sys.getswitchinterval(),
                        asked=list(asked), done=until())

        def stop(self):
            seen["stopped"] = True

    asked = []
    monkeypatch.setattr(runtime, "realtime_thread", lambda: asked.append("rt") or "fifo")
    monkeypatch.setattr(process, "build_session", lambda spec: (StandIn(), None))
    switch, frozen = sys.getswitchinterval(), gc.get_freeze_count()
    spec = process.SessionSpec("hardware", params, robot=("127.0.0.1", 9))
    assert scripted.run_scripted(spec, "step-x") == 130  # the stand-in returns: "a signal"
    assert seen["asked"] == ["rt"] and seen["frozen"] > frozen + 1000 and seen["stopped"]
    assert seen["switch"] == runtime.SWITCH_INTERVAL_S and seen["done"] is False
    assert gc.get_freeze_count() == 0 and sys.getswitchinterval() == switch  # unfrozen
    assert "stopped by a signal" in capsys.readouterr().out


@pytest.mark.realtime
def test_scenario_against_the_emulator_process_exits_by_itself(tmp_path):
    """``rada hardware --scenario step-x`` against the emulator process exits 0 by itself with
    the step test's metrics and a recording of the run (tried again on teleop's stale-link
    stop only: :func:`tests.clirun.scripted_against_emulator`)."""
    from app.review.logs import load_log
    r = scripted_against_emulator(["--scenario", "step-x", "--record", tmp_path / "step-{try}.rrd"],
                                  dict(duration=120.0, profile="reality"), timeout=120)
    out = sorted(tmp_path.glob("step-*.rrd"))[-1]
    assert r.returncode == 0, r.stdout + r.stderr
    assert "scripted run step-x done" in r.stdout and "rise_s" in r.stdout
    assert rows(out, "/real/xdot") > 2000
    log = load_log(out)
    assert log.refs[:, Output.XDOT].max() == pytest.approx(0.35)


@pytest.mark.realtime
def test_scenario_refuses_a_robot_that_is_not_simulated():
    """A 'robot' whose telemetry lacks the SIMULATED flag: one line, exit 2, and nothing but
    zero velocities sent."""
    from app.link.sockets import CommandReceiver
    tport, cport = free_udp_port(), free_udp_port()
    commands = CommandReceiver(cport)
    sender = TelemetrySender("127.0.0.1", tport)
    stop = threading.Event()

    def robot():
        k = 0
        while not stop.is_set():
            k += 1
            sender.send(_packet(Flag.ARMED, 0.01 * k))
            time.sleep(0.01)

    th = threading.Thread(target=robot, daemon=True)
    th.start()
    try:
        r = rada("hardware", "--telemetry-port", tport, "--robot", f"127.0.0.1:{cport}",
                 "--scenario", "step-x", check=False, timeout=120, process=True)
    finally:
        stop.set()
        th.join(timeout=5)
        sender.close()
    latest = commands.latest()[0]
    commands.close()
    assert r.returncode == 2, r.stderr
    lines = [x for x in r.stderr.strip().splitlines() if not x.startswith("WARNING: no --key-file")]
    assert len(lines) == 1 and "does not report itself simulated" in lines[0]  # the one error
    assert latest is None or (latest.xdot_ref == 0.0 and latest.ydot_ref == 0.0)
