"""The robot emulator (app/robot/emulator.py): the model part without sockets, then the real thing
on loopback (in a thread and as a subprocess) with a real TelemetryReceiver and CommandSender."""

from __future__ import annotations

import argparse
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from app import runtime
from app.link.protocol import (
    HEARTBEAT_DEADLINE_S,
    HEARTBEAT_TIMEOUT_S,
    CommandPacket,
    Flag,
    Telemetry,
    encode_telemetry,
)
from app.link.sockets import CommandSender, TelemetryReceiver
from app.robot.emulator import (
    EMULATOR_CONTROLLERS,
    VELOCITY_LIMIT,
    EmulatedRobot,
    EmulatorConfig,
    add_arguments,
    config_from_args,
    make_profile,
    run_emulator,
)
from app.robot.emulator import run as run_command
from rada_model.names import Output, State
from tests.helpers import readline_within, wait_until

ROOT = Path(__file__).resolve().parent.parent
READY = re.compile(rf"^RADA robot emulator \((ideal|reality), ({'|'.join(EMULATOR_CONTROLLERS)})"
                   r"\): telemetry to 127\.0\.0\.1:(\d+), commands on 127\.0\.0\.1:(\d+)$")
BASE_FLAGS = Flag.ARMED | Flag.SIMULATED


# ---------------------------------------------------------------------------- helpers
class Rig:
    """An emulator in a thread, the console's receiver and sender on loopback."""

    def __init__(self, emulator, receiver, packets, lock):
        self.emulator = emulator
        self.receiver = receiver
        self.sender = CommandSender("127.0.0.1", emulator.listen_port, first_seq=1)  # 0: none yet
        self._packets, self._lock = packets, lock

    def packets(self) -> list[tuple[Telemetry, float]]:
        """(telemetry, local receive time) so far."""
        with self._lock:
            return list(self._packets)

    def wait_for(self, pred, timeout: float = 3.0) -> Telemetry:
        """The first packet (from now on) satisfying ``pred``."""
        start = len(self.packets())
        return wait_until(lambda: next((p for p, _ in self.packets()[start:] if pred(p)), None),
                          timeout, 0.01, "a telemetry packet satisfying the condition")

    def drive(self, seconds: float, psi=0.0, xdot=0.0, ydot=0.0, stop=False,
              rate_hz: float = 50.0) -> list[int]:
        """Send commands at ``rate_hz`` for ``seconds``; their sequence numbers.

        The commands go from a thread at the loops' priority (``runtime.realtime_thread``), as
        a console sends them: the test's own thread, stalled past the robot's heartbeat
        timeout on a loaded machine, would trip the heartbeat rule the tests check."""
        seqs: list[int] = []
        failed: list[str] = []

        def send() -> None:
            runtime.realtime_thread()
            period = 1.0 / rate_hz
            t_next = time.monotonic()
            end = t_next + seconds
            while time.monotonic() < end:
                cmd = self.sender.send(psi, xdot, ydot, stop=stop)
                if cmd is None:
                    failed.append(str(self.sender.last_error))
                    return
                seqs.append(cmd.seq)
                t_next += period
                time.sleep(max(0.0, t_next - time.monotonic()))

        t = threading.Thread(target=send, name="test-drive")
        t.start()
        t.join()
        assert not failed, failed[0]
        return seqs


@contextmanager
def emulator_rig(**kw):
    packets: list = []
    lock = threading.Lock()

    def on_packet(p, t):
        with lock:
            packets.append((p, t))

    receiver = TelemetryReceiver(0, on_packet=on_packet)
    stop = threading.Event()
    ready = threading.Event()
    box: dict = {}

    def on_ready(em):
        box["emulator"] = em
        ready.set()

    def target():
        try:
            box["rc"] = run_emulator(("127.0.0.1", receiver.port), 0, stop_event=stop,
                                     on_ready=on_ready, quiet=True, **kw)
        except BaseException as e:  # noqa: BLE001 - surfaced below, on the test's thread
            box["error"] = e
            ready.set()

    thread = threading.Thread(target=target, name="emulator", daemon=True)
    thread.start()
    try:
        assert ready.wait(20.0), "the emulator did not get ready"
        if "error" in box:
            raise box["error"]
        rig = Rig(box["emulator"], receiver, packets, lock)
        rig.wait_for(lambda p: True)
        yield rig
    finally:
        stop.set()
        thread.join(5.0)
        receiver.close()
    assert not thread.is_alive()
    assert "error" not in box, box.get("error")
    assert box["rc"] == 0
    rig.sender.close()


def _command_env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _spawn(*args):
    return subprocess.Popen([sys.executable, "-m", "app.cli", "robot-emulator", *args], cwd=ROOT,
                            env=_command_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _parse(argv):
    return add_arguments(argparse.ArgumentParser()).parse_args(argv)


# ---------------------------------------------------------------------------- model, no sockets
def test_profiles():
    """The emulator's profiles are the files of static/profiles (rada_model.profiles)."""
    from rada_model.profiles import load_profile
    ideal, real = make_profile("ideal"), make_profile("reality")
    assert ideal == load_profile("ideal") and real == load_profile("reality")
    assert ideal.params.name == "table-4.5"
    assert (ideal.params.x_cm, ideal.params.y_cm, ideal.params.wheel_ovality) == (0, 0, 0)
    assert ideal.camera.delay == 0 and not any(ideal.camera.noise_std)
    assert all(s > 0 for s in real.camera.noise_std) and real.battery_noise_std > 0
    v0 = np.array(real.battery_start)
    np.testing.assert_allclose(real.batteries(0.0), v0)
    np.testing.assert_allclose(real.batteries(60.0), v0 - np.array(real.battery_sag) * 60.0)
    assert all(s > 0 for s in real.battery_sag)
    np.testing.assert_allclose(ideal.batteries(600.0), [14.8, 7.4])
    with pytest.raises(ValueError, match="unknown profile"):
        make_profile("realistic")


def test_deterministic_for_a_seed():
    cmd = CommandPacket(0.1, 0.3, -0.2, seq=5)

    def run(seed):
        robot = EmulatedRobot("reality", "lqg", seed)
        return [robot.period(cmd, 0.01 * k, 0.01 * k) for k in range(150)]

    a, b, c = run(3), run(3), run(4)
    assert all(p == q for p, q in zip(a, b, strict=False))
    assert not all(np.array_equal(p.y, q.y) for p, q in zip(a, c, strict=False))
    assert a[-1].last_command_seq == 5 and a[-1].controller == "lqg"


def test_ideal_profile_is_noise_free_and_reality_is_not():
    ideal, real = EmulatedRobot("ideal"), EmulatedRobot("reality", seed=1)
    pi = [ideal.period(None, None, 0.01 * k) for k in range(200)]
    pr = [real.period(None, None, 0.01 * k) for k in range(200)]
    assert max(np.abs(p.y).max() for p in pi) < 1e-12
    assert all(np.array_equal(p.batteries, [14.8, 7.4]) for p in pi)
    vel = np.array([p.y[Output.XDOT] for p in pr[50:]])
    assert 0.005 < vel.std() < 0.1  # differenced camera noise
    bat = np.array([p.batteries for p in pr], dtype=float)
    noise = real.profile.battery_noise_std
    assert 0.3 * noise < bat[:, 0].std() < 3 * noise
    np.testing.assert_allclose(bat.mean(axis=0), real.profile.battery_start, atol=0.01)
    # the onboard controller flies the real plant at rest: mast upright
    assert max(abs(p.y[Output.PHI]) + abs(p.y[Output.THETA]) for p in pr) < math.radians(2)


def test_the_emulator_flies_lqg_preview_from_its_blob():
    """``--controller lqg-preview`` (its preview N = 0, what the robot takes): the onboard
    controller is the blob's, reported as lqg-preview, and a 0.35 m/s step on the ideal plant
    reaches its speed with a smaller peak pitch than lqg-split's (as the study found, docs/
    experiments.md)."""
    peaks = {}
    for name in ("lqg-preview", "lqg-split"):
        robot = EmulatedRobot("ideal", name, 0)
        ref = np.array([0.0, 0.0, 0.0, 0.35, 0.0])
        ys = np.array([robot.loop.step(ref).y for _ in range(500)])
        assert robot.period(None, None, 5.0).controller == name
        assert abs(ys[-100:, Output.XDOT].mean() - 0.35) < 1e-3
        peaks[name] = math.degrees(np.abs(ys[:, Output.THETA]).max())
    assert 1.0 < peaks["lqg-preview"] < peaks["lqg-split"] - 0.1, peaks


def _step_peaks(robot, axis: int) -> tuple[float, float]:
    """(accelerating, stopping) peak angle [deg] of a 0.35 m/s step on ``axis`` held 5 s,
    then back to 0 for 5 s, run by ticks."""
    angle = Output.THETA if axis == Output.XDOT else Output.PHI
    ref = np.zeros(5)
    ref[axis] = 0.35
    go = np.array([robot.loop.step(ref).y for _ in range(500)])
    assert abs(go[-100:, axis].mean() - 0.35) < 1e-3
    stop = np.array([robot.loop.step(np.zeros(5)).y for _ in range(500)])
    assert abs(stop[-100:, axis]).max() < 0.01  # stopped (the preview's slow tail: mm/s)
    return (math.degrees(np.abs(go[:, angle]).max()),
            math.degrees(np.abs(stop[:, angle]).max()))


def test_the_emulator_flies_lqg_preview_with_a_preview():
    """``--controller lqg-preview --preview 5``: its delay line on board (23 states), and the
    0.35 m/s step on the ideal plant peaks below lqg-split's accelerating on y and stopping on
    both axes; accelerating on x it peaks above (the trade a longer preview makes, docs/
    experiments.md: the mast leans into the coming acceleration)."""
    split = {a: _step_peaks(EmulatedRobot("ideal", "lqg-split", 0), a)
             for a in (Output.XDOT, Output.YDOT)}
    robot = EmulatedRobot("ideal", "lqg-preview", 0, preview=5)
    assert robot.loop.controller.n_states == 23 and robot.loop.controller.preview == 5
    prev = {a: _step_peaks(EmulatedRobot("ideal", "lqg-preview", 0, preview=5), a)
            for a in (Output.XDOT, Output.YDOT)}
    assert prev[Output.YDOT][0] < split[Output.YDOT][0] - 0.3, (prev, split)
    for a in (Output.XDOT, Output.YDOT):
        assert prev[a][1] < split[a][1] - 0.3, (a, prev, split)
    assert prev[Output.XDOT][0] > split[Output.XDOT][0], (prev, split)


@pytest.mark.parametrize("preview, words", [(10, "has 33 states; the robot holds at most 32"),
                                            (-1, "0..100"), (101, "0..100")])
def test_a_preview_the_robot_cannot_hold_is_refused(preview, words):
    with pytest.raises(ValueError, match=words):
        EmulatedRobot("ideal", "lqg-preview", 0, preview=preview)
    with pytest.raises(ValueError, match=words):
        EmulatorConfig(("127.0.0.1", 9), 0, controller="lqg-preview", preview=preview).validate()
    EmulatedRobot("ideal", "lqg", 0, preview=10)  # the other controllers ignore it


def test_reference_rules_without_sockets():
    robot = EmulatedRobot("ideal")
    refs, flags = robot.references(None, None, 0.5)  # at start-up: no command yet
    np.testing.assert_array_equal(refs, np.zeros(5))
    assert flags == Flag.HEARTBEAT_LOST  # and not COMMANDED: last_command_seq means nothing
    cmd = CommandPacket(0.4, 0.2, -0.1, seq=7)
    refs, flags = robot.references(cmd, 1.0, 1.0 + HEARTBEAT_TIMEOUT_S)
    np.testing.assert_array_equal(refs, [0, 0, 0.4, 0.2, -0.1])
    assert flags == Flag.COMMANDED
    refs, flags = robot.references(cmd, 1.0, 1.0 + HEARTBEAT_TIMEOUT_S + 0.01)
    np.testing.assert_array_equal(refs, [0, 0, 0.4, 0, 0])  # heading held, velocities zero
    assert flags == Flag.HEARTBEAT_LOST | Flag.COMMANDED
    # keyed: the command holds at most HOLD_S after the robot drew the challenge it echoes
    refs, flags = robot.references(cmd, 1.0, 1.2, drawn_at=1.2 - 0.34)  # drawn 0.34 s ago
    assert flags == Flag.COMMANDED and refs[3] == 0.2
    refs, flags = robot.references(cmd, 1.0, 1.2, drawn_at=1.2 - 0.36)  # 0.36 s: no longer
    assert flags == Flag.HEARTBEAT_LOST | Flag.COMMANDED and refs[3] == 0.0
    refs, flags = robot.references(CommandPacket(0.1, 0.9, -0.6), 2.0, 2.0)
    np.testing.assert_array_equal(refs, [0, 0, 0.1, VELOCITY_LIMIT, -VELOCITY_LIMIT])
    assert flags == Flag.REFS_CLAMPED | Flag.COMMANDED
    refs, flags = robot.references(CommandPacket(4.0, 0.1, 0.0), 2.0, 2.0)  # yaw: +-pi
    np.testing.assert_array_equal(refs, [0, 0, math.pi, 0.1, 0.0])
    assert flags == Flag.REFS_CLAMPED | Flag.COMMANDED
    refs, flags = robot.references(CommandPacket(-math.pi, 0.1, 0.0), 2.0, 2.0)  # at the limit
    assert refs[2] == -math.pi and flags == Flag.COMMANDED
    refs, flags = robot.references(CommandPacket(0.3, 0.4, 0.1, stop=True), 3.0, 3.0)
    np.testing.assert_array_equal(refs, np.zeros(5))  # stop: everything zero, yaw included
    assert flags == Flag.COMMANDED
    refs, flags = robot.references(cmd, 1.0, 4.0)
    np.testing.assert_array_equal(refs, np.zeros(5))  # held heading is the stop's 0
    assert flags == Flag.HEARTBEAT_LOST | Flag.COMMANDED


# ---------------------------------------------------------------------------- live, in a thread
@pytest.mark.realtime
def test_telemetry_rate_flags_and_values():
    with emulator_rig() as rig:
        time.sleep(0.3)
        t_a = time.monotonic()
        missed_a, periods_a = rig.emulator.missed, rig.emulator.periods  # start-up's aside
        time.sleep(2.0)
        t_b = t_a + 2.0
        window = [p for p, t in rig.packets() if t_a <= t < t_b]
        stats = rig.receiver.stats
        missed, periods = rig.emulator.missed - missed_a, rig.emulator.periods - periods_a
    rate = len(window) / 2.0
    assert 80.0 <= rate <= 110.0, rate
    assert stats.gaps == 0 and stats.dropped_total == 0
    assert periods >= 150 and missed <= 0.05 * periods, (missed, periods)
    ts = np.array([p.timestamp for p in window])
    assert np.all(np.diff(ts) > 0)
    assert abs(np.median(np.diff(ts)) - 0.01) < 0.002
    for p in window:
        assert p.flags & BASE_FLAGS == BASE_FLAGS
        assert Flag.HEARTBEAT_LOST in p.flags  # no command yet
        assert Flag.FALLEN not in p.flags and Flag.REFS_CLAMPED not in p.flags
        assert p.controller == "lqg" and p.last_command_seq == 0
        np.testing.assert_array_equal(p.refs, np.zeros(5))
        assert abs(p.y[Output.PHI]) < 0.03 and abs(p.y[Output.THETA]) < 0.03
        assert abs(p.y[Output.XDOT]) < 0.2 and abs(p.y[Output.YDOT]) < 0.2
        assert np.all(np.abs(p.positions) < 0.2)
        assert np.all((p.motors[:4] > 5000) & (p.motors[:4] < 25000))  # near u_nom
        np.testing.assert_allclose(p.batteries, make_profile("reality").battery_start, atol=0.1)
        assert all(math.isfinite(v) for v in p.as_dict().values())


def _profile_yaw(profile: str) -> float:
    """The mean yaw 2.5-3.9 s after the references (yaw 0.2 rad, 0.3 m/s along x) are set,
    flown in-process by the emulator's plant and onboard controller (no sockets, no clock)."""
    robot = EmulatedRobot(profile, "lqg", 0)
    ys = [robot.loop.step(np.array([0.0, 0.0, 0.2, 0.3, 0.0])).y[Output.PSI]
          for _ in range(390)]
    return float(np.mean(ys[250:]))


def _profile_yaw_after_stop(profile: str, n_move: int, n_stop: int) -> float:
    """The mean yaw of the last 10 periods of ``n_move`` periods at (yaw 0.2 rad, 0.3 m/s along
    x) and then ``n_stop`` stopped with the heading held, flown in-process as
    :func:`_profile_yaw` flies them."""
    robot = EmulatedRobot(profile, "lqg", 0)
    for _ in range(n_move):
        robot.loop.step(np.array([0.0, 0.0, 0.2, 0.3, 0.0]))
    ys = [robot.loop.step(np.array([0.0, 0.0, 0.2, 0.0, 0.0])).y[Output.PSI]
          for _ in range(n_stop)]
    return float(np.mean(ys[-10:]))


def test_the_profiles_yaw_overshoot_while_moving():
    """What the tracking test below compares the emulator with: the yaw loop overshoots the
    0.2 rad reference while the cart moves, on the ideal plant and more on the reality one."""
    ideal, real = _profile_yaw("ideal"), _profile_yaw("reality")
    assert 0.2 < ideal < 0.26 and ideal < real < 0.3


@pytest.mark.realtime
def test_velocity_tracking_then_heartbeat_loss_holds_heading():
    with emulator_rig(profile="reality") as rig:
        seqs = rig.drive(4.0, psi=0.2, xdot=0.3)
        time.sleep(0.6)
        pk = [p for p, _ in rig.packets()]
    # tracking: the reported xdot approaches 0.3 within ~4 s (noisy: averaged)
    i0 = next(i for i, p in enumerate(pk) if p.refs[Output.XDOT] == 0.3)
    t_on = pk[i0].timestamp
    driving = [p for p in pk if p.last_command_seq in set(seqs[:-1])]  # the last one expires
    assert all(Flag.HEARTBEAT_LOST not in p.flags for p in driving)
    assert all(np.array_equal(p.refs, [0, 0, 0.2, 0.3, 0]) for p in driving)
    late = [p for p in driving if t_on + 2.5 <= p.timestamp < t_on + 3.9]
    assert len(late) > 100
    assert abs(np.mean([p.y[Output.XDOT] for p in late]) - 0.3) < 0.03
    assert abs(np.mean([p.y[Output.YDOT] for p in late])) < 0.03
    # the yaw loop is slow and overshoots while the cart moves (ideal profile too): as far as
    # the profile's own closed loop, run in-process, overshoots
    moving = _profile_yaw("reality")
    assert abs(np.mean([p.y[Output.PSI] for p in late]) - moving) < 0.03
    # heartbeat loss, on the emulator's clock: the last command arrived after pk[i - 1]
    last = seqs[-1]
    i = next(k for k, p in enumerate(pk) if p.last_command_seq == last)
    t_before = pk[i - 1].timestamp
    j = next(k for k in range(i, len(pk)) if Flag.HEARTBEAT_LOST in pk[k].flags)
    lost = pk[j:]
    assert HEARTBEAT_TIMEOUT_S < lost[0].timestamp - t_before <= HEARTBEAT_DEADLINE_S
    assert len(lost) > 20
    for p in lost:
        assert Flag.HEARTBEAT_LOST in p.flags
        np.testing.assert_array_equal(p.refs, [0, 0, 0.2, 0, 0])  # heading held at 0.2
    # the robot keeps its heading: its yaw over the last tenth of a second (still on its way
    # back from the overshoot of the move) is the profile's own closed loop's, run in-process
    # through the same references for as long (moving until the loss, then stopped with the
    # heading held); a robot that turned anywhere else would be off by more than the bound
    n_move = lost[0].seq - pk[i0].seq  # the robot's periods (a packet each), not wall time
    n_stop = lost[-1].seq - lost[0].seq + 1
    held = _profile_yaw_after_stop("reality", n_move, n_stop)
    assert abs(np.mean([p.y[Output.PSI] for p in lost[-10:]]) - held) < 0.01, held


def quiet_reality_file(tmp_path) -> str:
    """The reality profile's file without its camera noise (``tests/test_onboard_swap.py``'s
    ``quiet_reality``, as a file the emulator's ``--profile`` takes)."""
    text = (ROOT / "static" / "profiles" / "reality.toml").read_text()
    quiet, n = re.subn(r"(?m)^(angle_noise_deg|position_noise_mm) = [0-9.]+", r"\1 = 0.0", text)
    assert n == 2
    path = tmp_path / "quiet.toml"
    path.write_text(quiet)
    return str(path)


@pytest.mark.realtime
def test_a_preview_sent_over_the_link_is_swapped_in_without_a_bump(params, tmp_path):
    """Standing under lqg-split, the robot is sent ``lqg-preview --preview 5`` over the UDP
    link: from the telemetry, its wheels' motor commands change from one period to the next
    no more at the swap nor N + 1 periods on (when the first command computed after it reaches
    them) than lqg-split's did by themselves in the second before it (2x), and its u_x, u_y
    stay the swap period's for those N + 1 periods."""
    from app.link.update import split
    from controllers import registry
    from controllers.onboard import encode_blob, update_id
    n = 5
    blob = encode_blob(registry.build("lqg-preview", params, preview=n))
    with emulator_rig(profile=quiet_reality_file(tmp_path), controller="lqg-split") as rig:
        rig.wait_for(lambda p: p.timestamp > 3.0, timeout=10.0)  # standing, settled
        for chunk in split(blob, 7):
            assert rig.sender.send_packet(chunk) is not None, rig.sender.last_error
        swap = rig.wait_for(lambda p: p.controller_id == update_id(blob), timeout=3.0)
        rig.wait_for(lambda p: p.seq > swap.seq + n + 20, timeout=3.0)
        pk = {p.seq: p for p, _ in rig.packets()}
    assert swap.controller == "lqg-preview" and swap.timestamp == swap.swap_time
    seqs = range(swap.seq - 100, swap.seq + n + 12)
    assert all(s in pk for s in seqs)  # loopback: every period's telemetry, in order
    wheels = np.array([pk[s].motors[4:] for s in seqs])
    steps = np.abs(np.diff(wheels, axis=0)).max(axis=1)  # steps[i]: into seqs[i + 1]
    before, around = steps[:98], steps[98:]  # into swap - 1 and on
    assert pk[swap.seq - 1].controller == "lqg-split" and before.max() < 2.0
    assert around.max() < max(2.0 * before.max(), 1e-3), (around, before.max())
    held = np.array([pk[s].U[3:5] for s in range(swap.seq, swap.seq + n + 1)])
    np.testing.assert_allclose(held, np.broadcast_to(held[0], held.shape), rtol=0, atol=1e-9)


@pytest.mark.realtime
def test_clamping_and_stop():
    with emulator_rig() as rig:
        s_clamp_x = set(rig.drive(0.3, xdot=0.8))
        s_clamp_y = set(rig.drive(0.3, psi=0.1, xdot=0.1, ydot=-0.9))
        s_free = set(rig.drive(0.3, xdot=0.2, ydot=0.1))
        s_stop = set(rig.drive(0.3, psi=0.3, xdot=0.4, ydot=0.4, stop=True))
        time.sleep(0.05)
        pk = [p for p, _ in rig.packets()]

    def phase(seqs):
        out = [p for p in pk if p.last_command_seq in seqs]
        assert len(out) >= 15
        return out

    for p in phase(s_clamp_x):
        assert Flag.REFS_CLAMPED in p.flags
        np.testing.assert_array_equal(p.refs, [0, 0, 0, VELOCITY_LIMIT, 0])
    for p in phase(s_clamp_y):
        assert Flag.REFS_CLAMPED in p.flags
        np.testing.assert_array_equal(p.refs, [0, 0, 0.1, 0.1, -VELOCITY_LIMIT])
    for p in phase(s_free):
        assert Flag.REFS_CLAMPED not in p.flags
        np.testing.assert_array_equal(p.refs, [0, 0, 0, 0.2, 0.1])
    # the last stop command's packets aside: after it nothing more is sent, and the heartbeat
    # rule may rightly trip before the packets are read
    for p in phase(s_stop - {max(s_stop)}):
        assert p.flags & (Flag.REFS_CLAMPED | Flag.HEARTBEAT_LOST) == Flag(0)
        np.testing.assert_array_equal(p.refs, np.zeros(5))


@pytest.mark.realtime
def test_mast_started_tilted_far_falls_and_motors_stop():
    from rada_model import dynamics
    from rada_model.parameter_sets import parameter_set
    s0 = dynamics.equilibrium_state(parameter_set("table-4.5"))
    s0[State.PHI], s0[State.PHIDOT] = 0.45, 1.0  # 26 deg and falling: beyond recovery
    with emulator_rig(profile="ideal", initial_state=s0) as rig:
        rig.wait_for(lambda p: Flag.FALLEN in p.flags)
        time.sleep(0.3)
        pk = [p for p, _ in rig.packets()]
        assert rig.emulator.robot.fallen
    k = next(i for i, p in enumerate(pk) if Flag.FALLEN in p.flags)
    assert k >= 1 and np.any(pk[k - 1].motors != 0)  # was flying, then fell
    fallen = pk[k:]
    assert len(fallen) >= 20  # telemetry goes on
    for p in fallen:
        assert p.flags & (BASE_FLAGS | Flag.FALLEN) == BASE_FLAGS | Flag.FALLEN
        np.testing.assert_array_equal(p.motors, np.zeros(8))
        np.testing.assert_array_equal(p.U, np.zeros(5))
        np.testing.assert_array_equal(p.y, fallen[0].y)  # the last measured state
        np.testing.assert_array_equal(p.positions, fallen[0].positions)
    assert 0.45 < abs(fallen[0].y[Output.PHI]) < math.radians(30)
    assert Telemetry.to_sample(fallen[-1]).status == "fallen"


@pytest.mark.realtime
def test_garbage_on_the_command_port_is_survived():
    with emulator_rig(controller="pid") as rig:
        port = rig.emulator.listen_port
        tele = encode_telemetry(rig.packets()[0][0])
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            rng = np.random.default_rng(0)
            for n in (0, 1, 19, 20, 53, 54, 207, 1000):
                s.sendto(rng.bytes(n), ("127.0.0.1", port))
            s.sendto(b"RADA" + bytes(49), ("127.0.0.1", port))
            s.sendto(tele, ("127.0.0.1", port))  # a valid packet of the other type
        seqs = rig.drive(0.2, xdot=0.1)
        p = rig.wait_for(lambda p: p.last_command_seq == seqs[-1])
        stats = rig.emulator.receiver.stats
        assert rig.emulator.receiver.alive
    assert p.controller == "pid" and p.refs[Output.XDOT] == 0.1
    assert stats.dropped_total == 10 and stats.dropped["unexpected_type"] == 1
    assert stats.accepted == len(seqs) and stats.dropped["internal"] == 0


# ---------------------------------------------------------------------------- subprocess
@pytest.mark.realtime
def test_subprocess_duration_exits_zero_by_itself():
    with TelemetryReceiver(0) as rx:
        t0 = time.monotonic()
        proc = _spawn("--telemetry-to", f"127.0.0.1:{rx.port}", "--listen", "0",
                      "--duration", "1.5", "--profile", "ideal", "--seed", "2")
        try:
            out, err = proc.communicate(timeout=30)
        finally:
            proc.kill()
        elapsed = time.monotonic() - t0
        stats = rx.stats
    assert proc.returncode == 0, err
    lines = out.splitlines()
    m = READY.match(lines[0])
    assert m and m.group(1, 2, 3) == ("ideal", "lqg", str(rx.port)), lines[0]
    assert int(m.group(4)) > 0  # the picked command port is named
    # the time it reports is its own clock's at the end: the duration at least, and no more
    # than this process saw pass from before its start to after its exit (a loaded machine
    # ends the last period late)
    stopped = re.match(r"RADA robot emulator stopped after (\d+\.\d) s: ", lines[-1])
    assert stopped, lines[-1]
    assert 1.5 <= float(stopped.group(1)) <= round(elapsed, 1), (lines[-1], elapsed)
    assert elapsed < 20
    assert 130 <= stats.accepted <= 160, stats.accepted
    assert lines[1] == ("RADA robot emulator link: NOT authenticated (no --key-file); "
                        "no impairment")
    assert err.startswith("WARNING: no --key-file") and len(err.splitlines()) == 1, err


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
@pytest.mark.realtime
def test_subprocess_signal_exits_zero_quickly(sig):
    with TelemetryReceiver(0) as rx:
        proc = _spawn("--telemetry-to", f"127.0.0.1:{rx.port}", "--listen", "0")
        try:
            watchdog = threading.Timer(30.0, proc.kill)
            watchdog.start()
            ready = readline_within(proc.stdout).rstrip("\n")
            watchdog.cancel()
            assert READY.match(ready), ready
            time.sleep(0.3)
            assert proc.poll() is None  # runs until told
            got = rx.stats.accepted
            t0 = time.monotonic()
            proc.send_signal(sig)
            rc = proc.wait(timeout=5)
            took = time.monotonic() - t0
            out, err = proc.communicate(timeout=5)
        finally:
            proc.kill()
    assert rc == 0, err
    # the loop stops within a period; most of this is the interpreter's teardown of scipy,
    # control and numba (some 0.3-0.5 s on a shared core)
    assert took < 2.0, took
    assert got >= 15
    # (the link line after the ready line may sit in the buffer readline filled)
    assert out.splitlines()[-1].startswith("RADA robot emulator stopped")
    assert "Traceback" not in err


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("argv, match", [
    (["--telemetry-to", "nohost", "--listen", "9101"], "--telemetry-to: bad address 'nohost'"),
    (["--telemetry-to", "1.2.3.4:99999", "--listen", "9101"], "port 99999 outside"),
    (["--telemetry-to", "1.2.3.4:0", "--listen", "9101"], "port 0 outside"),
    (["--telemetry-to", "host:abc", "--listen", "9101"], "not a number"),
    (["--telemetry-to", "127.0.0.1:9100", "--listen", "70000"], "--listen: port 70000"),
    (["--telemetry-to", "127.0.0.1:9100", "--listen", "x"], "--listen"),
    (["--telemetry-to", "127.0.0.1:9100", "--listen", "0", "--duration", "-1"], "--duration"),
    (["--telemetry-to", "127.0.0.1:9100", "--listen", "0", "--duration", "nan"], "--duration"),
    (["--telemetry-to", "127.0.0.1:9100", "--listen", "0", "--seed", "1.5"], "--seed"),
    (["--telemetry-to", "127.0.0.1:9100", "--listen", "0", "--watchdog-deg", "0"],
     "--watchdog-deg: an angle in (0, 90]"),
    (["--telemetry-to", "127.0.0.1:9100", "--listen", "0", "--watchdog-deg", "120"],
     "--watchdog-deg: an angle in (0, 90]"),
    (["--telemetry-to", "127.0.0.1:9100", "--listen", "0", "--watchdog-deg", "x"],
     "--watchdog-deg: not a number"),
    (["--telemetry-to", "127.0.0.1:9100", "--listen", "0", "--watchdog-s", "-1"],
     "--watchdog-s: must be a finite number >= 0"),
    (["--telemetry-to", "127.0.0.1:9100", "--listen", "0", "--watchdog-s", "inf"],
     "--watchdog-s: must be a finite number >= 0"),
])
def test_bad_flags_raise_value_error(argv, match):
    args = _parse(argv)
    with pytest.raises(ValueError, match=re.escape(match)):
        config_from_args(args)
    with pytest.raises(ValueError):
        run_command(args)


def test_good_flags_and_config():
    c = config_from_args(_parse(["--telemetry-to", "[::1]:9100", "--listen", "9101",
                                 "--profile", "ideal", "--seed", "3", "--duration", "2.5",
                                 "--controller", "lqg-split"]))
    assert c == EmulatorConfig(("::1", 9100), 9101, "ideal", 3, 2.5, "127.0.0.1", "lqg-split")
    c = config_from_args(_parse(["--telemetry-to", "h:1", "--listen", "0.0.0.0:9101"]))
    assert (c.listen_host, c.listen_port, c.profile, c.controller, c.duration) == (
        "0.0.0.0", 9101, "reality", "lqg", None)
    assert c.key is None and not c.impaired and c.impairments() == (None, None)
    assert (c.watchdog_deg, c.watchdog_s) == (6.0, 10.0)  # the documented defaults
    c = config_from_args(_parse(["--telemetry-to", "h:1", "--listen", "0", "--watchdog-deg",
                                 "12.5", "--watchdog-s", "0"]))
    assert (c.watchdog_deg, c.watchdog_s) == (12.5, 0.0)
    for bad in (dict(profile="real"), dict(controller="lqr"), dict(listen_port=-1),
                dict(telemetry_to=("h", 0)), dict(telemetry_to="h:1"), dict(duration=0.0),
                dict(seed=-1), dict(key=b""), dict(key="k" * 32), dict(loss=1.5),
                dict(latency_s=-0.001), dict(jitter_s=math.nan),
                dict(stats_json="/nonexistent/s.json"), dict(watchdog_deg=0.0),
                dict(watchdog_deg=91.0), dict(watchdog_s=-1.0), dict(watchdog_s=math.nan)):
        kw = dict(telemetry_to=("127.0.0.1", 9100), listen_port=0) | bad
        with pytest.raises(ValueError):
            EmulatorConfig(**kw).validate()
        with pytest.raises(ValueError):
            run_emulator(**kw, quiet=True)


def test_key_network_and_stats_flags(tmp_path):
    from app.link.keys import write_key_file
    key = write_key_file(tmp_path / "k.key")
    c = config_from_args(_parse(["--telemetry-to", "127.0.0.1:9100", "--listen", "9101",
                                 "--seed", "4", "--key-file", str(key), "--loss", "0.2",
                                 "--latency", "5", "--jitter", "2.5", "--stats-json",
                                 str(tmp_path / "s.json")]))
    assert c.key == key.read_bytes() and key.read_bytes().hex() not in repr(c)
    assert (c.loss, c.latency_s, c.jitter_s) == (0.2, 0.005, 0.0025) and c.impaired
    assert c.stats_json == str(tmp_path / "s.json")
    tel, cmd = c.impairments()  # each direction its own seeded stream: 2 seed, 2 seed + 1
    fates = [[imp.offer(b"x", 0.0) is None for _ in range(200)] for imp in (tel, cmd)]
    assert fates[0] != fates[1]
    from app.link.impair import Impairment
    for seed, fate in zip((8, 9), fates, strict=False):
        again = Impairment(0.2, 0.005, 0.0025, seed=seed)
        assert [again.offer(b"x", 0.0) is None for _ in range(200)] == fate


def test_busy_command_port_is_a_value_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        with pytest.raises(ValueError, match="cannot listen on 127.0.0.1"):
            run_emulator(("127.0.0.1", 9), s.getsockname()[1], duration=0.1, quiet=True)


def test_subprocess_bad_address_is_one_line():
    for argv in (["--telemetry-to", "nohost", "--listen", "0"],
                 ["--telemetry-to", "1.2.3.4:99999", "--listen", "0"],
                 ["--telemetry-to", "1.2.3.4:9", "--listen", "0", "--profile", "real"]):
        proc = _spawn(*argv)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == 2, (argv, err)
        assert out == "" and len(err.strip().splitlines()) == 1, err
        assert err.startswith("rada"), err  # "rada: error: ..." or "rada robot-emulator: ..."
