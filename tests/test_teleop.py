"""Teleop, tick by tick with a made-up clock: targets, limits, the driver role, stop on
disconnect, the deadman (hold, release, lost heartbeats, re-arming), a stale link, the step
script."""

import math

import numpy as np
import pytest

from app.console import commands as cm
from app.console import teleop as tp
from controllers.steptest import StepScript
from rada_model.names import Output

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure

DT = 0.01
HB = 1.0 / tp.HOLD_HZ  # the browser's heartbeat period


class Clock:
    """Ticks a Teleop with the time advancing by one period per tick."""

    def __init__(self, teleop: tp.Teleop):
        self.tp = teleop
        self.now = 100.0  # any origin: nothing may depend on it
        self.messages: list[str] = []
        teleop._say = self.messages.append

    def tick(self, n: int = 1, heartbeat_client: int | None = None, hb_period: float = HB):
        """n ticks; with ``heartbeat_client``, a Hold every ``hb_period`` seconds."""
        refs = None
        for _ in range(n):
            if heartbeat_client is not None and (self.now + 1e-9) % hb_period < DT - 1e-9:
                self.tp.apply(cm.Hold(heartbeat_client), self.now)
            refs = self.tp.tick(self.now)
            self.now += DT
        return refs

    def apply(self, cmd) -> bool:
        return self.tp.apply(cmd, self.now)


@pytest.fixture
def clock():
    return Clock(tp.Teleop(DT))


@pytest.fixture
def deadman():
    return Clock(tp.Teleop(DT, deadman_required=True, scripts_need_deadman=True))


def test_targets_are_clamped_said_so_and_followed_at_the_rate_limits(clock):
    assert clock.apply(cm.SetReference(1, "x", 0.9))
    assert clock.tp.target[0] == tp.V_MAX and "clamped to 0.5" in clock.messages[-1]
    xs = [clock.tick()[Output.XDOT] for _ in range(80)]
    assert np.diff(xs).max() <= tp.ACCEL_LIMIT * DT + 1e-12
    assert xs[-1] == pytest.approx(0.5)
    clock.apply(cm.SetReference(1, "yaw", 10.0))
    assert clock.tp.target[2] == pytest.approx(math.pi)
    clock.apply(cm.SetReference(1, "x", float("nan")))
    assert clock.tp.target[0] == 0.0 and "not a number" in clock.messages[-1]
    ys = [clock.tick()[Output.XDOT] for _ in range(30)]
    drops = -np.diff([0.5] + ys)  # from the value in force before the stop
    assert drops.max() <= tp.STOP_DECEL * DT + 1e-12 and ys[-1] == 0.0
    assert drops.max() == pytest.approx(tp.STOP_DECEL * DT)  # and it does brake at the limit
    assert not clock.apply(cm.SetReference(1, "z", 1.0))


def test_one_client_drives_the_others_watch(clock):
    clock.apply(cm.SetReference(7, "x", 0.2))
    assert clock.tp.driver == 7
    assert not clock.apply(cm.SetReference(8, "x", -0.4))
    assert clock.tp.target[0] == 0.2 and "client 8 is watching" in clock.messages[-1]
    assert not clock.apply(cm.ReleaseDriver(8))  # only the driver can release
    assert clock.apply(cm.ReleaseDriver(7)) and clock.tp.target[0] == 0.0
    assert clock.apply(cm.SetReference(8, "x", -0.1)) and clock.tp.driver == 8


def test_the_driving_browser_disconnecting_stops_with_the_heading_held(clock):
    clock.apply(cm.SetReference(3, "x", 0.4))
    clock.apply(cm.SetReference(3, "yaw", 0.3))
    clock.tick(150)
    yaw = clock.tp.value[2]
    assert clock.apply(cm.ClientGone(3))
    assert clock.tp.driver is None and "disconnected" in clock.messages[-1]
    t0 = clock.now
    while clock.tick()[Output.XDOT] != 0.0:
        assert clock.now - t0 < 1.0
    assert clock.now - t0 <= 0.3
    assert clock.tp.value[2] == pytest.approx(yaw)
    # a late command from the client that has gone is ignored, whatever it is
    assert not clock.apply(cm.SetReference(3, "x", 0.2)) and not clock.apply(cm.Hold(3))
    assert clock.tp.driver is None and clock.tp.target[0] == 0.0
    clock.apply(cm.ClientGone(99))  # someone else leaving changes nothing
    assert clock.tp.target[2] == pytest.approx(yaw)


def test_a_continuous_hold_drives_without_a_single_gap(deadman):
    """20 Hz heartbeats for 8 s: the reference in force rises once and stays up."""
    deadman.apply(cm.SetReference(1, "x", 0.2))
    xs = [deadman.tick(heartbeat_client=1)[Output.XDOT] for _ in range(800)]
    xs = np.array(xs)
    rises = np.count_nonzero((xs[1:] > 0.02) & (xs[:-1] <= 0.02))
    assert rises == 1 and xs[-1] == pytest.approx(0.2)
    assert np.all(np.diff(xs) >= 0.0)  # never ramped down
    assert deadman.tp.gate == "" and deadman.tp.held


def test_heartbeat_jitter_below_the_timeout_does_not_gate(deadman):
    """Gaps up to just under HOLD_TIMEOUT_S between heartbeats (a busy browser) never stop it."""
    deadman.apply(cm.SetReference(1, "x", 0.2))
    gap = tp.HOLD_TIMEOUT_S - 2 * DT
    xs = [deadman.tick(heartbeat_client=1, hb_period=gap)[Output.XDOT] for _ in range(600)]
    assert np.all(np.diff(xs) >= 0.0) and xs[-1] == pytest.approx(0.2)


def test_letting_go_stops_at_once_and_pressing_again_resumes(deadman):
    deadman.apply(cm.SetReference(1, "y", 0.5))
    deadman.tick(100, heartbeat_client=1)
    assert deadman.tp.value[1] == pytest.approx(0.5)
    assert deadman.apply(cm.HoldReleased(1))
    assert deadman.tick()[Output.YDOT] == 0.0  # at once, the next period
    assert deadman.tp.gate == tp.GATE_RELEASED
    assert deadman.tp.target[1] == 0.5  # the slider keeps the driver's target
    deadman.tick(50)
    assert deadman.tp.value[1] == 0.0  # without a hold nothing moves
    deadman.tick(20, heartbeat_client=1)
    assert deadman.tp.value[1] > 0.1 and deadman.tp.gate == ""


def test_heartbeats_that_stop_coming_end_the_hold_and_need_a_new_press(deadman):
    deadman.apply(cm.SetReference(1, "x", 0.5))
    deadman.tick(100, heartbeat_client=1)
    t_last = deadman.tp.last_heartbeat  # the page stops: no release event, no heartbeats
    while deadman.tick()[Output.XDOT] != 0.0:
        assert deadman.now - t_last < 2.0
    assert tp.HOLD_TIMEOUT_S <= deadman.now - t_last <= tp.HOLD_TIMEOUT_S + 2 * DT
    assert deadman.tp.gate == tp.GATE_LOST and "heartbeat lost" in " ".join(deadman.messages)
    # a throttled background tab still sends a heartbeat every second: it does not re-engage
    for _ in range(3):
        assert not deadman.apply(cm.Hold(1))
        deadman.tick(100)
        assert deadman.tp.value[0] == 0.0
    assert tp.HOLD_TIMEOUT_S < 1.0  # so such heartbeats could never have kept a hold alive
    # letting go and pressing again does
    deadman.apply(cm.HoldReleased(1))
    deadman.tick(30, heartbeat_client=1)
    assert deadman.tp.value[0] > 0.2


def test_a_lost_connection_ends_the_hold_at_once(deadman):
    deadman.apply(cm.SetReference(1, "x", 0.4))
    deadman.tick(60, heartbeat_client=1)
    assert deadman.tp.value[0] > 0.3
    assert not deadman.apply(cm.ClientLost(2))  # someone else's connection: nothing changes
    assert deadman.tp.held
    assert deadman.apply(cm.ClientLost(1))
    assert deadman.tick()[Output.XDOT] == 0.0 and deadman.tp.gate == tp.GATE_LOST
    assert "connection to the driving client 1 lost" in deadman.messages[-1]
    deadman.apply(cm.ClientBack(1))
    deadman.tick(20, heartbeat_client=1)  # late heartbeats do not re-engage it
    assert deadman.tp.value[0] == 0.0 and "press Hold to drive again" in " ".join(deadman.messages)
    deadman.apply(cm.HoldReleased(1))
    deadman.tick(30, heartbeat_client=1)
    assert deadman.tp.value[0] > 0.2


def test_a_second_browser_cannot_hold_for_the_driver(deadman):
    deadman.apply(cm.SetReference(1, "x", 0.3))
    for _ in range(100):
        deadman.apply(cm.Hold(2)) if round(deadman.now / DT) % 5 == 0 else None
        deadman.tick()
    assert deadman.tp.value[0] == 0.0 and not deadman.tp.held
    assert "client 2 is watching" in deadman.messages[-1]
    assert not deadman.apply(cm.HoldReleased(2))


def test_a_stale_link_disables_teleop(deadman):
    deadman.apply(cm.SetReference(1, "x", 0.3))
    deadman.tick(80, heartbeat_client=1)
    assert deadman.tp.value[0] > 0.2
    deadman.tp.apply(cm.Hold(1), deadman.now)
    deadman.tp.tick(deadman.now, link_ok=False)
    assert deadman.tp.gate == tp.GATE_STALE and deadman.tp.target[0] == 0.0
    assert "telemetry stale" in deadman.messages[-1]


def test_the_step_script_plays_the_thesis_references(clock):
    clock.apply(cm.ThesisStep(1, "y"))
    refs = np.array([clock.tick()[Output.YDOT] for _ in range(2000)])
    assert np.array_equal(refs, StepScript("y").references()[:, Output.YDOT])
    assert clock.tp.finished is not None and clock.tp.finished.axis == "y"
    clock.tick()
    assert clock.tp.finished is None and clock.tp.script is None
    assert not clock.apply(cm.ThesisStep(1, "z")) and "unknown axis" in clock.messages[-1]


def test_a_waiting_script_starts_once_settled_and_a_real_robot_needs_the_deadman(deadman):
    t = deadman.tp
    deadman.apply(cm.Hold(1))
    t.start_script(StepScript("x"), wait_until_settled=True)
    for _ in range(50):  # not settled yet: the script waits, nothing moves
        t.apply(cm.Hold(1), deadman.now)
        t.tick(deadman.now, settled=False)
        deadman.now += DT
    assert t.script_waiting and t.script_k == 0 and t.value[0] == 0.0
    xs = []
    for _ in range(200):
        t.apply(cm.Hold(1), deadman.now)
        xs.append(t.tick(deadman.now, settled=True)[Output.XDOT])
        deadman.now += DT
    assert not t.script_waiting and "has settled" in " ".join(deadman.messages)
    assert xs[99] == 0.0 and xs[100] == 0.35  # the step at 1 s of the script
    t.apply(cm.HoldReleased(1), deadman.now)  # the real robot's script is gated too
    for _ in range(30):
        x = t.tick(deadman.now)[Output.XDOT]
        deadman.now += DT
    assert x == 0.0 and t.gate == tp.GATE_RELEASED


def test_the_targets_revision_changes_only_when_the_session_changed_them(clock):
    """A value a slider sent is in force as sent: no new revision, so the dashboard does not
    write it back (an echo of an older value would move the slider under the user). Everything
    else that changes the targets, or refuses a slider's value, is a new revision."""
    tp_ = clock.tp
    rev = tp_.revision
    for v in (0.01, 0.02, 0.03):  # a user moving the slider
        assert clock.apply(cm.SetReference(1, "x", v))
        clock.tick()
    assert tp_.revision == rev and tp_.target[0] == 0.03

    def bumped(what) -> bool:
        nonlocal rev
        what()
        changed, rev = tp_.revision != rev, tp_.revision
        return changed

    assert bumped(lambda: clock.apply(cm.SetReference(1, "x", 0.9)))  # clamped to 0.5
    assert bumped(lambda: clock.apply(cm.NudgeReference(1, "y", 0.05)))  # a hotkey
    assert bumped(lambda: clock.apply(cm.SetReference(2, "x", 0.1)))  # refused: not the driver
    assert tp_.target[0] == tp.V_MAX  # the refused value left the clamped one in force
    assert bumped(lambda: clock.apply(cm.Stop(1)))
    assert not bumped(lambda: clock.tick(5))  # nothing changed
    clock.apply(cm.SetReference(1, "x", 0.2))
    rev = tp_.revision
    assert bumped(lambda: tp_.tick(clock.now, link_ok=False))  # the stale link's stop
    assert tp_.target[0] == 0.0
    clock.apply(cm.SetReference(1, "x", 0.2))
    rev = tp_.revision
    assert bumped(lambda: clock.apply(cm.ThesisStep(1, "x")))  # from rest: the target zeroed
    assert bumped(lambda: clock.tick(120))  # the script's step (at 1 s)
    assert bumped(lambda: clock.apply(cm.ClientGone(1)))  # the driver gone: stopped


# ------------------------------------------------------------------ keyboard and gamepad
def keys(*held, client=1, seq=0):
    return cm.DriveInput(client, keys=tuple(held), seq=seq)


def pad(axes=(0.0, 0.0, 0.0, 0.0), buttons=(0.0,) * 8, client=1, name="pad"):
    return cm.DriveInput(client, pad=name, axes=tuple(axes), buttons=tuple(buttons))


def reports(clock, cmd, n: int, period: float = HB):
    """``n`` ticks with ``cmd`` reported every ``period`` (a page holding a key or button);
    returns the x, y references and the yaw target of every tick."""
    out = []
    for _ in range(n):
        if (clock.now + 1e-9) % period < DT - 1e-9:
            clock.tp.apply(cmd, clock.now)
        r = clock.tp.tick(clock.now)
        out.append((r[Output.XDOT], r[Output.YDOT], clock.tp.target[2]))
        clock.now += DT
    return np.array(out)


def test_a_key_held_drives_at_the_keyboard_speed_and_letting_go_stops(clock):
    """W held: the x target is the speed setting while held (ramped at the limit), zero at
    once when the report says it is up; D and W together: both axes; W and S: nothing."""
    speed = clock.tp.drive.speed_x
    xs = reports(clock, keys("KeyW"), 100)[:, 0]
    assert np.diff(xs).max() <= tp.ACCEL_LIMIT * DT + 1e-12 and xs[-1] == pytest.approx(speed)
    assert clock.tp.driver == 1 and clock.tp.input_active
    assert "driving with the keyboard" in clock.messages[-1]
    clock.apply(keys())  # let go
    assert clock.tp.target[0] == 0.0 and "let go" in clock.messages[-1]
    ys = [clock.tick()[Output.XDOT] for _ in range(int(0.3 / DT))]
    assert ys[-1] == 0.0  # zero within 0.3 s at the stop's rate
    both = reports(clock, keys("KeyW", "KeyD"), 100)
    assert both[-1, 0] == pytest.approx(speed) and both[-1, 1] == pytest.approx(speed)
    clock.apply(keys("KeyW", "KeyS"))
    assert clock.tp.target[0] == 0.0 and clock.tp.target[1] == 0.0
    clock.apply(keys("ArrowUp", "ShiftLeft"))  # the arrows and the turbo
    assert clock.tp.target[0] == pytest.approx(clock.tp.drive.turbo_x)


def test_the_heading_turns_at_the_rate_while_held_and_stays_when_let_go(clock):
    rate = math.radians(clock.tp.drive.turn_rate_deg)
    out = reports(clock, keys("KeyE"), 100)  # 1 s
    assert out[-1, 2] == pytest.approx(rate * 1.0, rel=0.02)
    assert clock.tp.value[2] == pytest.approx(out[-1, 2], abs=rate * 0.05)
    clock.apply(keys())
    yaw = clock.tp.target[2]
    clock.tick(50)
    assert clock.tp.target[2] == yaw  # kept where it was turned to
    out = reports(clock, keys("KeyQ"), 100)
    assert out[-1, 2] == pytest.approx(yaw - rate, rel=0.03, abs=0.01)
    t = tp.Teleop(DT)  # integrated up to the limit and no further
    t.apply(keys("KeyE"), 0.0)
    t.target[2] = tp.YAW_MAX - 0.001
    for k in range(10):
        t.apply(keys("KeyE", seq=k), k * DT)
        t.tick(k * DT)
    assert t.target[2] == tp.YAW_MAX


def test_the_keys_with_the_deadman_required_drive_only_while_space_is_held(deadman):
    """W held without Space: the target is set but nothing moves (and nothing adds up for
    later); Space and W: one rise of the reference; Space up: zero at once, W still down."""
    deadman.apply(keys("KeyW"))
    out = reports(deadman, keys("KeyW"), 100)
    assert np.all(out[:, 0] == 0.0) and deadman.tp.gate == tp.GATE_NOT_HELD
    assert "hold the deadman" in " ".join(deadman.messages)
    out = reports(deadman, keys("KeyW", "Space"), 300)
    assert br_rises(out[:, 0]) == 1 and out[-1, 0] == pytest.approx(0.2)
    assert deadman.tp.held and deadman.tp.gate == ""
    deadman.apply(keys("KeyW"))  # Space up
    assert deadman.tick()[Output.XDOT] == 0.0 and deadman.tp.gate == tp.GATE_RELEASED
    deadman.apply(keys())  # W up too: the target goes back to zero, nothing waits
    assert deadman.tp.target[0] == 0.0
    out = reports(deadman, keys("Space"), 100)  # the deadman alone moves nothing
    assert np.all(out[:, 0] == 0.0)


def br_rises(values, level: float = 0.02) -> int:
    v = np.asarray(values)
    return int(np.count_nonzero((v[1:] > level) & (v[:-1] <= level)))


def test_the_gamepad_scales_its_sticks_past_the_dead_band_and_its_enable_is_the_deadman(deadman):
    d = deadman.tp.drive
    enable = [0.0] * 8
    enable[d.enable_button] = 1.0
    turbo = list(enable)
    turbo[d.enable_turbo_button] = 1.0
    # inside the dead band (a stick at rest that drifts): nothing, not even a driver
    assert not deadman.apply(pad(axes=(0.05, -0.08, 0.09, 0.0)))
    assert deadman.tp.driver is None
    # left stick pushed up halfway, enable held: x at half the scale past the band
    stick = 0.5
    expect = (stick - d.dead_band) / (1 - d.dead_band) * d.speed_x
    out = reports(deadman, pad(axes=(0.0, -stick, 0.0, 0.0), buttons=enable), 100)
    assert out[-1, 0] == pytest.approx(expect) and deadman.tp.held
    assert deadman.tp.input_pad == "pad"
    out = reports(deadman, pad(axes=(0.0, -1.0, 0.0, 0.0), buttons=turbo), 100)
    assert out[-1, 0] == pytest.approx(d.turbo_x)
    out = reports(deadman, pad(axes=(1.0, 0.0, 0.0, 0.0), buttons=enable), 100)
    assert out[-1, 1] == pytest.approx(d.speed_y) and out[-1, 0] == 0.0
    # the right stick turns the heading; the enable button let go: released at once
    yaw0 = deadman.tp.target[2]
    reports(deadman, pad(axes=(0.0, 0.0, 1.0, 0.0), buttons=enable), 100)
    assert deadman.tp.target[2] - yaw0 == pytest.approx(math.radians(d.turn_rate_deg), rel=0.03)
    deadman.apply(pad(axes=(0.0, -1.0, 0.0, 0.0)))  # enable up, stick still pushed
    assert deadman.tick()[Output.XDOT] == 0.0 and deadman.tp.gate == tp.GATE_RELEASED
    yaw = deadman.tp.target[2]
    deadman.apply(pad(axes=(0.0, 0.0, 1.0, 0.0)))  # not held: the heading does not turn
    deadman.tick(50)
    assert deadman.tp.target[2] == yaw


def test_only_the_drivers_input_counts(deadman):
    deadman.apply(cm.SetReference(1, "x", 0.3))
    enable = [0.0] * 8
    enable[deadman.tp.drive.enable_button] = 1.0
    # another browser's gamepad: refused, and its enable button holds nothing
    assert not deadman.apply(pad(axes=(0.0, -1.0, 0.0, 0.0), buttons=enable, client=2))
    deadman.tick(10)
    assert not deadman.tp.held and deadman.tp.target[0] == 0.3
    assert "client 2 is watching" in deadman.messages[-1]
    n = len(deadman.messages)
    assert not deadman.apply(pad(client=2))  # an idle pad says nothing at all
    assert len(deadman.messages) == n


def test_input_reports_that_stop_coming_count_as_let_go(clock):
    """A page that stalled with W down (no key-up will come): the target goes to zero once
    its reports have been missing for HOLD_TIMEOUT_S; the deadman's hold ends the same way."""
    reports(clock, keys("KeyW"), 50)
    last = clock.tp.last_input
    while clock.tp.target[0] != 0.0:
        clock.tick()
        assert clock.now - last < 2.0
    assert tp.HOLD_TIMEOUT_S <= clock.now - last <= tp.HOLD_TIMEOUT_S + 2 * DT
    assert "stopped coming" in clock.messages[-1]


def test_letting_go_of_space_after_a_lost_hold_re_arms_it(deadman):
    reports(deadman, keys("KeyW", "Space"), 100)
    deadman.tick(120)  # the page stalls: heartbeats lost
    assert deadman.tp.gate == tp.GATE_LOST
    out = reports(deadman, keys("KeyW", "Space"), 50)  # late reports do not re-engage
    assert np.all(out[:, 0] == 0.0)
    deadman.apply(keys("KeyW"))  # Space up, then down again
    out = reports(deadman, keys("KeyW", "Space"), 50)
    assert out[-1, 0] > 0.1


def test_settings_change_the_scales(clock):
    from app.console.drive import DriveConfig
    assert clock.apply(cm.SetDriveConfig(1, DriveConfig(speed_x=0.1)))
    reports(clock, keys("KeyW"), 50)
    assert clock.tp.target[0] == pytest.approx(0.1)
    assert clock.apply(cm.SetDriveConfig(1, DriveConfig(keyboard=False)))
    clock.apply(keys("KeyW", seq=1))
    assert clock.tp.target[0] == 0.0  # the keys no longer drive (they move the camera)
    assert not clock.apply(cm.SetDriveConfig(1, {"speed_x": 1.0}))


# ------------------------------------------------------------------ the script's truth
def test_a_script_the_deadman_interrupts_is_aborted_without_figures(deadman):
    """The real robot's step test: it waits for the robot to settle and the deadman; letting go
    while it runs aborts it (no ``finished``, so no metrics), and says when and why."""
    t = deadman.tp
    t.start_script(StepScript("x"), wait_until_settled=True)
    t.tick(deadman.now, settled=True)
    assert t.script_waiting and t.script_status.state == "waiting"
    assert "deadman" in t.script_status.reason
    for _ in range(300):
        t.apply(cm.Hold(1), deadman.now)
        t.tick(deadman.now, settled=True)
        deadman.now += DT
    assert t.script_status.state == "running"
    assert t.script_status.elapsed_s == pytest.approx(3.0, abs=0.02)
    assert t.script_status.total_s == pytest.approx(20.0)
    t.apply(cm.HoldReleased(1), deadman.now)
    t.tick(deadman.now, settled=True)
    st = t.script_status
    assert st.state == "aborted" and st.reason == "the deadman was released"
    assert t.script is None and t.finished is None
    assert "aborted after 3.0 of 20 s: the deadman was released" in deadman.messages[-1]


def test_a_script_stopped_or_overridden_is_aborted_and_one_run_to_its_end_is_done(clock):
    clock.apply(cm.ThesisStep(1, "y"))
    clock.tick(150)
    clock.apply(cm.Stop(1))
    assert clock.tp.script_status.state == "aborted"
    assert clock.tp.script_status.reason == "Stop was pressed"
    clock.apply(cm.ThesisStep(1, "x"))
    clock.tick(10)
    clock.apply(cm.SetReference(1, "y", 0.1))
    assert clock.tp.script_status.reason == "a reference was set by hand"
    clock.apply(cm.ThesisStep(1, "x"))
    clock.tick(50)
    reports(clock, keys("KeyD"), 1)
    assert clock.tp.script_status.reason == "the keyboard drove"
    clock.apply(cm.ThesisStep(1, "x"))
    clock.tick(2000)
    assert clock.tp.script_status.state == "done" and clock.tp.finished is not None


def test_the_message_never_says_stop_while_the_robot_is_driven_again(clock):
    """After Stop, a new reference (a slider, the keyboard) replaces the stop's message: the
    status line says what is being done now."""
    clock.apply(cm.SetReference(1, "x", 0.3))
    clock.tick(50)
    clock.apply(cm.Stop(1))
    assert clock.messages[-1].startswith("stop:")
    clock.apply(cm.SetReference(1, "x", 0.15))
    assert clock.messages[-1] == "x reference 0.15 m/s"
    clock.apply(cm.Stop(1))
    clock.apply(keys("KeyW"))
    assert clock.messages[-1] == "driving with the keyboard"
    clock.apply(cm.SetReference(1, "yaw", math.radians(30)))
    assert clock.messages[-1] == "yaw reference 30 deg"
