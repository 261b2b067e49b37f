"""The robot's side of a controller update (app/robot/onboard.py in the emulated robot, no
sockets, the robot's periods as ticks): checked before the swap, swapped bumpless at a period
boundary, refused with a reason and the running controller untouched, rolled back on request
and by the watchdog, everything reported in the telemetry."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from app.link.protocol import CommandPacket, RollbackRequest, UpdateState
from app.link.update import split
from app.robot.emulator import EmulatedRobot
from app.robot.onboard import WATCHDOG_DEG, Onboard
from controllers import registry
from controllers.mixing import Mixer, Mixing, continue_command
from controllers.onboard import blob_for, encode_blob, update_id
from controllers.weights import preset_data
from rada_model.names import State

pytestmark = pytest.mark.pure

DT = 0.01
STEP_TOL = 1e-3
"""How far the motor commands of a swap's period may be from those the old controller would
have given in it [PWM]: the robot's motor commands are whole PWM counts, so a difference below
one count is none; a thousandth shows the transfer is exact (rounding only), not merely
small."""
CRUISE = CommandPacket(0.0, 0.2, 0.0)


def weak_pid(params, scale=0.05) -> bytes:
    """The thesis's PID set with every P, I and D at ``scale``: it cannot hold the mast."""
    g = {k: dict(v) for k, v in preset_data("pid").items() if isinstance(v, dict)}
    for loop in g.values():
        for k in ("P", "I", "D"):
            loop[k] *= scale
    return encode_blob(registry.build("pid", params, g))


class Robot:
    """An emulated robot run period by period at 10 ms, cruising at 0.2 m/s."""

    def __init__(self, profile="ideal", builtin="lqg", **kw):
        self.r = EmulatedRobot(profile, builtin, **kw)
        self.k = 0
        self.tel = []

    @property
    def now(self) -> float:
        return DT * self.k

    def run(self, periods: int, command=CRUISE, packets=()):
        for p in packets:
            self.r.take(p)
        for _ in range(periods):
            self.tel.append(self.r.period(command, self.now, self.now))
            self.k += 1
        return self.tel[-1]

    def send(self, blob: bytes, transfer: int = 1, shuffled: bool = False):
        chunks = split(blob, transfer)
        return chunks[::-1] if shuffled else chunks

    def jump(self, k: int, ref: "Robot") -> float:
        """How far period ``k``'s motor commands are from ``ref``'s (the same run without the
        swap) [PWM]."""
        return float(np.max(np.abs(self.tel[k].motors - ref.tel[k].motors)))


# ---------------------------------------------------------------------------- swaps
@pytest.mark.parametrize("name", ["pid", "lqg-split", "lqg"])
def test_an_update_is_swapped_in_bumpless_at_the_period_it_completes(params, name):
    """The chunks (in any order) taken at the start of period 200: that very period runs the
    new controller, the telemetry says so (its id, the time of that period, in force), and
    its motor commands are those the old controller would have given. (``lqg``: the thesis's
    design itself, sent as an update, continues the built-in one's trajectory exactly.)"""
    blob = blob_for(name, params)
    rob, ref = Robot(), Robot()
    ref.run(301)
    rob.run(200)
    before = rob.tel[-1]
    assert (before.controller_id, before.update_state, before.swap_time) == (0, UpdateState.NONE,
                                                                            0.0)
    t = rob.run(1, packets=rob.send(blob, 5, shuffled=True))
    assert (t.controller_id, t.swap_time, t.update_id, t.update_transfer) == (
        update_id(blob), 2.0, update_id(blob), 5)
    assert (t.update_state, t.update_reason) == (UpdateState.IN_FORCE, "none")
    assert t.update_chunks == (1 << len(split(blob, 5))) - 1  # all of them (PID: 1, LQGs: 4)
    assert t.controller == name and rob.r.onboard.previous.uid == 0
    assert rob.jump(200, ref) < STEP_TOL  # the swap itself: no step
    rob.run(100)
    assert not rob.r.fallen and rob.tel[-1].controller_id == update_id(blob)
    if name == "lqg":  # the same matrices: the trajectory goes on as if nothing happened
        np.testing.assert_allclose([x.motors for x in rob.tel], [x.motors for x in ref.tel],
                                   rtol=0, atol=1e-6)


def test_a_swap_between_mixings_continues_the_wheel_commands(params):
    """From the LQG (eq. 3.37 at the yaw) to the PID set (eq. 5.1, robot frame) at a heading of
    0.6 rad: U's x and y change frame, the motor commands continue."""
    turned = CommandPacket(0.6, 0.2, 0.0)
    rob, ref = Robot(), Robot()
    ref.run(301, turned)
    rob.run(300, turned)
    assert abs(rob.r.sim.state[State.PSI] - 0.6) < 0.05
    rob.run(1, turned, rob.send(blob_for("pid", params)))
    assert rob.tel[-1].controller == "pid"
    assert rob.jump(300, ref) < STEP_TOL
    assert np.max(np.abs(rob.tel[-1].U - ref.tel[-1].U)) > 1000  # U did change frame


def test_continue_command_keeps_the_motor_commands():
    rng = np.random.default_rng(2)
    for _ in range(200):
        U, psi = rng.normal(0, 8000, 5), rng.uniform(-math.pi, math.pi)
        refs = np.array([0, 0, psi, *rng.normal(0, 0.3, 2)])
        old = Mixer(14494.0, 6656.0, Mixing(rng.integers(2)))
        new = Mixer(14494.0, float(rng.choice([6656.0, 0.0])), Mixing(rng.integers(2)))
        y = np.array([0, 0, psi, 0, 0])
        np.testing.assert_allclose(new(continue_command(U, old, new, psi, refs), y, refs),
                                   old(U, y, refs), rtol=0, atol=1e-8)


def test_an_update_of_the_controller_in_force_is_acknowledged_without_a_swap(params):
    blob = blob_for("pid", params)
    rob = Robot()
    rob.run(100)
    rob.run(1, packets=rob.send(blob, 1))
    swaps = rob.r.onboard.swaps
    t = rob.run(10, packets=rob.send(blob, 2))
    assert (t.update_transfer, t.update_state) == (2, UpdateState.IN_FORCE)
    assert rob.r.onboard.swaps == swaps and t.swap_time == 1.0  # the same activation


# ---------------------------------------------------------------------------- refusals
def corrupt(blob: bytes, offset: int, value: bytes) -> bytes:
    return blob[:offset] + value + blob[offset + len(value):]


@pytest.mark.parametrize("case, reason", [
    ("nan", "nonfinite"), ("huge", "bounds"), ("size", "size"), ("unstable", "unstable"),
    ("id", "id"), ("period", "period")])
def test_a_refused_update_leaves_the_running_controller_untouched(params, case, reason):
    """Each refused with its reason in the telemetry; the built-in controller goes on exactly
    as if nothing had been sent (the same motor commands, period by period)."""
    import struct
    good = blob_for("lqg", params)
    off_a = 40 + 16  # A[0, 0] of a 13-state blob
    blob = {"nan": corrupt(good, off_a, struct.pack("<d", math.nan)),
            "huge": corrupt(good, off_a, struct.pack("<d", 1e300)),
            "size": corrupt(good, 12, struct.pack("<H", 11)),
            "unstable": corrupt(good, off_a, struct.pack("<d", 40.0)),
            "id": good, "period": corrupt(good, 16, struct.pack("<d", 0.005))}[case]
    chunks = split(blob, 9)
    if case == "id":  # chunks that say another id than their content's
        chunks = [dataclasses.replace(c, update_id=update_id(good) ^ 0xFF) for c in chunks]
    rob, ref = Robot(), Robot()
    rob.run(100)
    ref.run(300)
    t = rob.run(200, packets=chunks)
    assert (t.update_state, t.update_reason, t.controller_id) == (UpdateState.REFUSED, reason, 0)
    np.testing.assert_array_equal([x.motors for x in rob.tel], [x.motors for x in ref.tel])
    assert rob.r.onboard.swaps == 0


def test_an_update_is_refused_once_the_mast_has_fallen(params):
    from rada_model.dynamics import equilibrium_state
    s0 = equilibrium_state(params)
    s0[State.PHI], s0[State.PHIDOT] = 0.45, 1.0  # 26 deg and falling: beyond recovery
    rob = Robot(initial_state=s0)
    rob.run(100)
    assert rob.r.fallen
    t = rob.run(2, packets=rob.send(blob_for("pid", params)))
    assert (t.update_state, t.update_reason, t.controller_id) == (UpdateState.REFUSED, "fallen", 0)


def test_a_stalled_transfer_is_abandoned_and_the_old_controller_runs_on(params):
    rob = Robot()
    chunks = rob.send(blob_for("lqg-split", params))
    t = rob.run(100, packets=chunks[:2])  # the link went after two chunks
    assert (t.update_state, t.update_chunks, t.controller_id) == (UpdateState.RECEIVING, 0b11, 0)
    t = rob.run(500)
    assert (t.update_state, t.update_reason, t.controller_id) == (UpdateState.REFUSED,
                                                                 "incomplete", 0)


# ---------------------------------------------------------------------------- rollback
def test_a_rollback_returns_to_the_previous_controller_bumpless_once(params):
    blob = blob_for("pid", params)
    uid = update_id(blob)
    rob = Robot()
    rob.run(100)
    rob.run(100, packets=rob.send(blob, 1))
    stay = Robot()  # the same, staying on the update: what its last period would have been
    stay.run(100)
    stay.run(101, packets=stay.send(blob, 1))
    t = rob.run(1, packets=[RollbackRequest(uid, 2)])
    assert (t.controller_id, t.controller, t.swap_time) == (0, "lqg", 2.0)
    assert (t.update_id, t.update_transfer, t.update_state, t.update_reason) == (
        uid, 2, UpdateState.ROLLED_BACK, "requested")
    assert rob.jump(200, stay) < STEP_TOL
    swaps = rob.r.onboard.swaps
    t = rob.run(10, packets=[RollbackRequest(uid, 2)] * 3)  # resent: nothing more happens
    assert rob.r.onboard.swaps == swaps and t.update_state is UpdateState.ROLLED_BACK
    t = rob.run(1, packets=[RollbackRequest(0, 3)])  # the built-in: no previous one now
    assert (t.update_state, t.update_reason, t.controller_id) == (UpdateState.REFUSED,
                                                                 "no_previous", 0)
    t = rob.run(1, packets=[RollbackRequest(uid, 4)])  # not the one in force
    assert (t.update_state, t.update_reason) == (UpdateState.REFUSED, "not_in_force")


def test_two_updates_then_a_rollback_returns_to_the_first(params):
    a, b = blob_for("pid", params), blob_for("lqg-split", params)
    rob = Robot()
    rob.run(100, packets=rob.send(a, 1))
    rob.run(100, packets=rob.send(b, 2))
    t = rob.run(100, packets=[RollbackRequest(update_id(b), 3)])
    assert t.controller_id == update_id(a) and t.controller == "pid" and not rob.r.fallen


# ---------------------------------------------------------------------------- watchdog
def test_the_watchdog_rolls_back_a_controller_that_cannot_hold_the_mast(params):
    """A PID set at 5 % of the thesis's gains: the mast leans past 6 deg a second or so after
    the swap, the robot goes back to the previous controller by itself in that very period and
    says so (rolled back, watchdog, the undone update's id and transfer), and recovers."""
    blob = weak_pid(params)
    rob = Robot("reality")
    rob.run(200)
    rob.run(1, packets=rob.send(blob, 4))
    assert rob.tel[-1].controller_id == update_id(blob)
    for _ in range(600):
        t = rob.run(1)
        if t.update_state is UpdateState.ROLLED_BACK:
            break
    assert (t.update_id, t.update_transfer, t.update_reason) == (update_id(blob), 4,
                                                                "watchdog")
    assert t.controller_id == 0 and t.controller == "lqg"
    angle = max(abs(rob.tel[-2].y[0]), abs(rob.tel[-2].y[1]))
    assert angle <= math.radians(WATCHDOG_DEG) < max(abs(t.y[0]), abs(t.y[1]))
    reaction = t.timestamp - 2.0
    assert 0.2 < reaction < 5.0, reaction
    assert rob.r.onboard.events[-1] == (t.timestamp, "watchdog", 0)
    rob.run(500)
    assert not rob.r.fallen and max(abs(rob.tel[-1].y[:2])) < math.radians(1)


def test_without_the_watchdog_the_same_controller_drops_the_mast(params):
    rob = Robot("reality", watchdog_s=0.0)
    rob.run(200)
    rob.run(800, packets=rob.send(weak_pid(params)))
    assert rob.r.fallen and rob.tel[-1].update_state is UpdateState.IN_FORCE


def test_the_watchdog_watches_only_its_window(params):
    """After the window a lean beyond the limit is the driver's business (no rollback)."""
    rob = Robot("ideal", watchdog_s=1.0)
    rob.run(10, packets=rob.send(blob_for("pid", params)))
    rob.run(100)
    assert not rob.r.onboard.watching
    o = rob.r.onboard
    o.watch_until = None
    rob.r.sim.state[State.THETA] = math.radians(12)  # a push, long after the swap
    t = rob.run(1)
    assert t.update_state is UpdateState.IN_FORCE and t.controller == "pid"


def test_watchdog_settings_are_checked(params):
    loop = EmulatedRobot("ideal").loop
    for deg, s in ((0.0, 5.0), (-1.0, 5.0), (math.nan, 5.0), (91.0, 5.0), (True, 5.0),
                   (8.0, -1.0), (8.0, math.inf), (8.0, "5")):
        what = "watchdog limit: an angle in (0, 90]" if s == 5.0 else "watchdog time: must be"
        with pytest.raises(ValueError, match=re.escape(what)):
            Onboard(loop, "lqg", deg, s)
    Onboard(loop, "lqg", 90.0, 0.0)  # the largest limit; no watchdog


# ---------------------------------------------------------------------------- a delay line
STAND = CommandPacket(0.0, 0.0, 0.0)


def quiet_reality():
    """The reality profile without camera noise: standing, its integrators hold a trim (the
    centre of mass off the axis, the dead zone) and the commands creep smoothly, so a bump of
    the swap stands out of what the controller does by itself."""
    from rada_model.profiles import load_profile
    p = load_profile("reality")
    return dataclasses.replace(p, camera=dataclasses.replace(p.camera, noise_std=(0.0,) * 5))


def wheel_steps(blob: bytes, k0: int, periods: int) -> tuple[np.ndarray, list]:
    """The largest change of a wheel's motor command from each period to the next [PWM] of
    a robot standing on :func:`quiet_reality` under lqg-split, ``blob`` sent at period
    ``k0``; and the telemetry."""
    rob = Robot(quiet_reality(), "lqg-split")
    rob.run(k0, STAND)
    rob.run(periods, STAND, packets=rob.send(blob))
    wheels = np.array([t.motors[4:] for t in rob.tel])
    return np.abs(np.diff(wheels, axis=0)).max(axis=1), rob.tel


def test_a_swap_to_a_preview_bumps_the_wheels_neither_at_once_nor_n_periods_later(params):
    """Standing, from lqg-split to ``lqg-preview --preview 5`` (its blob, the robot's
    bumpless start with the delay line): at the swap and when the first command computed
    after it reaches the wheels (N + 1 periods on) the wheels' commands change no more from
    one period to the next than under lqg-split swapped to lqg-split (whose commands only
    creep); the wheels get the swap period's u_x, u_y for those N + 1 periods."""
    n, k0 = 5, 300
    ref, _ = wheel_steps(blob_for("lqg-split", params), k0, 40)
    got, tel = wheel_steps(encode_blob(registry.build("lqg-preview", params, preview=n)), k0,
                           40)
    assert (tel[k0 - 1].controller, tel[k0].controller) == ("lqg-split", "lqg-preview")
    window = slice(k0 - 2, k0 + n + 10)  # steps into k0 - 1 .. k0 + n + 10
    bound = max(2.0 * ref[window].max(), STEP_TOL)
    assert ref[window].max() < 2.0  # the creep: the bound is tight
    assert got[window].max() < bound, (got[window], bound)
    held = np.array([t.U[3:5] for t in tel[k0:k0 + n + 1]])
    np.testing.assert_allclose(held, np.broadcast_to(held[0], held.shape), rtol=0, atol=1e-9)
    assert np.abs(held[0]).max() > 1.0  # a command worth holding (the trim)
