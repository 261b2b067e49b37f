"""Controller updates from the hardware console (app/console/hardware.py): the console's core,
tick by tick on a made-up clock, against an emulated robot stepped by the test over loopback
sockets (keyed). Sending from the driver only, the robot's checks run first at the console, the
chunks resent until acknowledged, the status in the snapshot (pending, in force, refused,
rolled back, timed out; how long it took), the shadow swapping at the period the robot reports,
rollbacks, the watchdog, and the link lost in the middle of an update."""

from __future__ import annotations

import math
import struct

import pytest

from app.console import commands as cm
from app.console.hardware import HardwareCore
from app.link.auth import Endpoint
from app.link.protocol import PacketType, UpdateState
from app.link.sockets import CommandReceiver, TelemetrySender
from app.link.update import split
from app.robot.emulator import EmulatedRobot
from app.snapshot import Health
from controllers.onboard import blob_for, update_id
from tests.helpers import free_udp_port
from tests.test_hardware import DT, FakeClock, wait
from tests.test_onboard_swap import weak_pid

KEY = bytes(range(32))


class Rig:
    """A keyed console core and an emulated robot, both stepped by the test: each
    :meth:`period` runs one robot period (its telemetry goes out), lets the console take it and
    run its own period (its command, and any update chunks, go out), and waits until they
    arrived. ``link_up`` False: nothing gets through either way (a cable pulled)."""

    def __init__(self, params, profile="ideal", **robot_kw):
        self.clock = FakeClock()
        self.robot_now = 0.0
        port = free_udp_port()
        self.core = HardwareCore(params, 0, ("127.0.0.1", port), clock=self.clock, key=KEY,
                                 first_transfer=100)
        self.robot = EmulatedRobot(profile, "lqg", **robot_kw)
        self.endpoint = Endpoint(PacketType.COMMAND, KEY, clock=lambda: self.robot_now)
        self.rx = CommandReceiver(port, endpoint=self.endpoint, clock=lambda: self.robot_now,
                                  on_packet=self._on_packet)
        self.tx = TelemetrySender("127.0.0.1", self.core.telemetry_port, endpoint=self.endpoint)
        self.link_up = True
        self.chunks_left: int | None = None
        """Update chunks that still get through (``None``: all); then the link goes down."""
        self.telemetry = []
        self.snaps = []
        self._last = (None, None, None)

    def _on_packet(self, packet, t) -> None:
        if not self.link_up:
            return
        if self.chunks_left is not None and hasattr(packet, "index"):
            if self.chunks_left == 0:
                self.link_up = False  # the cable is pulled from here on
                return
            self.chunks_left -= 1
        self.robot.take(packet)

    def period(self, cmds=()):
        if self.link_up:
            self._last = self.rx.latest_packet()
        cmd, at, drawn = self._last
        t = self.robot.period(cmd, at, self.robot_now, drawn)
        self.telemetry.append(t)
        before = self.core.receiver.stats.received
        if self.link_up:
            self.tx.send(t)
            wait(lambda: self.core.receiver.stats.received > before, "telemetry did not arrive")
        for c in cmds:
            self.core.apply(c, self.clock.now)
        got = self.rx.stats.received
        sent = self.core.sender.sent
        self.core.step(self.clock.now)
        n = self.core.sender.sent - sent
        wait(lambda: self.rx.stats.received >= got + n, "the console's packets did not arrive")
        self.snaps.append(self.core.snapshot(Health()))
        self.clock.now += DT
        self.robot_now += DT
        return self.snaps[-1]

    def run(self, n, cmds=()):
        snap = self.period(cmds)
        for _ in range(n - 1):
            snap = self.period()
        return snap

    def drive(self):
        """Client 1 takes the driver role (and holds the deadman, heartbeats every period)."""
        return [cm.Hold(1)]

    def close(self):
        self.core.close()
        self.rx.close()
        self.tx.close()


@pytest.fixture
def rig(params):
    r = Rig(params)
    try:
        r.run(5)  # the handshake
        assert r.core.real is not None
        r.run(1, r.drive())
        yield r
    finally:
        r.close()


def test_the_driver_sends_a_controller_and_the_shadow_swaps_at_the_robots_period(rig, params):
    blob = blob_for("pid", params)
    snap = rig.period([cm.SendController(1, blob, "thesis PID")])
    assert snap.update.state == "pending" and snap.update.chunks_total == 1
    assert snap.update.id_hex == f"{update_id(blob):016x}" and snap.update.label == "thesis PID"
    for _ in range(10):
        snap = rig.period()
        if snap.update.state != "pending":
            break
    assert snap.update.state == "in force", snap.update
    assert snap.update.chunks_acked == 1 and snap.update.reason == ""
    assert snap.controller_id == update_id(blob) and snap.controller == "pid"
    swap = next(t for t in rig.telemetry if t.controller_id == update_id(blob))
    assert snap.controller_since == swap.swap_time == swap.timestamp
    # the console's clock: from the send to the telemetry that said so, one period here (the
    # chunk reaches the robot within the console's period, the robot swaps at the start of its
    # next one, whose telemetry reports it)
    assert snap.update.elapsed_s == pytest.approx(DT, abs=1e-9)
    assert snap.update.robot_time == swap.swap_time
    assert "in force on the robot" in rig.core.message
    # the shadow swapped before its period at the robot's swap time, bumpless like the robot
    assert rig.core.shadow_swaps == [(pytest.approx(swap.swap_time), update_id(blob))]
    assert rig.core.shadow.controller.name == "pid"
    assert rig.core.blobs[update_id(blob)] == blob


def test_only_the_driver_sends_and_one_transfer_at_a_time(rig, params):
    blob = blob_for("lqg-split", params)
    rig.period([cm.SendController(2, blob)])  # client 2 watches; client 1 drives
    assert rig.core.update is None and "only the driver" in rig.core.message
    rig.period([cm.SendController(1, blob), cm.SendController(1, blob_for("pid", params))])
    assert "wait: sending controller" in rig.core.message
    assert rig.core.update.update_id == update_id(blob)
    rig.run(10)
    assert rig.core.update.state == "in force"
    rig.period([cm.RollbackController(2)])
    assert "only the driver" in rig.core.message and rig.core.update.kind == "update"


def test_a_blob_the_robot_would_refuse_is_not_sent(rig, params):
    bad = bytearray(blob_for("lqg", params))
    bad[56:64] = struct.pack("<d", math.nan)
    sent = rig.core.sender.sent
    rig.period([cm.SendController(1, bytes(bad))])
    assert rig.core.update is None and "would refuse it: nonfinite" in rig.core.message
    assert rig.core.sender.sent == sent + 1  # the period's command only


def test_a_refusal_by_the_robot_is_reported_with_its_reason(params):
    """The console's own check passes; the robot refuses (here: the mast is down) and says
    why; the status says refused, the robot's controller is unchanged."""
    from rada_model.dynamics import equilibrium_state
    from rada_model.names import State
    s0 = equilibrium_state(params)
    s0[State.PHI], s0[State.PHIDOT] = 0.45, 1.0
    r = Rig(params, initial_state=s0)
    try:
        r.run(100, r.drive())
        assert r.robot.fallen
        snap = r.run(10, [cm.SendController(1, blob_for("pid", params))])
        assert (snap.update.state, snap.update.reason) == ("refused", "fallen")
        assert snap.controller_id == 0 and "refused controller" in snap.update.message
        assert r.core.shadow_swaps == []
    finally:
        r.close()


def test_a_rollback_goes_back_and_the_shadow_follows(rig, params):
    blob = blob_for("pid", params)
    rig.run(10, [cm.SendController(1, blob)])
    assert rig.core.update.state == "in force"
    snap = rig.run(10, [cm.RollbackController(1)])
    assert (snap.update.kind, snap.update.state, snap.update.reason) == ("rollback",
                                                                         "rolled back",
                                                                         "requested")
    assert snap.controller_id == 0 and snap.controller == "lqg"
    back = next(t for t in rig.telemetry if t.update_state is UpdateState.ROLLED_BACK)
    assert rig.core.shadow_swaps[-1] == (pytest.approx(back.swap_time), 0)
    assert rig.core.shadow.controller.name == "lqg"
    transfer = snap.update.transfer
    snap = rig.period([cm.RollbackController(1)])  # the built-in is in force: nothing to undo
    assert "nothing to roll back to" in snap.message
    assert (snap.update.kind, snap.update.transfer, snap.update.state) == ("rollback", transfer,
                                                                           "rolled back")


def test_the_watchdogs_rollback_is_reported(params):
    r = Rig(params, profile="reality")
    try:
        r.run(100, r.drive())
        r.run(10, [cm.SendController(1, weak_pid(params), "weak")])
        assert r.core.update.state == "in force"
        for _ in range(500):
            snap = r.period([cm.Hold(1)] if len(r.snaps) % 5 == 0 else [])
            if snap.update.state == "rolled back":
                break
        assert (snap.update.state, snap.update.reason) == ("rolled back", "watchdog")
        assert snap.controller_id == 0 and "rolled controller weak" in r.core.message
        assert "(watchdog)" in r.core.message
        assert r.core.shadow_swaps[-1][1] == 0  # the shadow went back too
    finally:
        r.close()


def test_the_link_lost_mid_update_leaves_the_old_controller_and_times_out(rig, params):
    """Two chunks of four arrive, then nothing gets through either way: after 5 s the console
    gives up with one line, the robot has run its old controller throughout (and abandoned the
    transfer); when the link is back the status shows what the robot did."""
    blob = blob_for("lqg-split", params)
    rig.chunks_left = 2
    rig.period([cm.SendController(1, blob)])
    assert not rig.link_up
    for _ in range(520):
        snap = rig.period()
    assert snap.update.state == "timed out", snap.update
    assert "link lost mid-update" in snap.update.message and "\n" not in snap.update.message
    assert snap.update.elapsed_s == pytest.approx(5.0, abs=0.02)
    assert all(t.controller_id == 0 for t in rig.telemetry)
    stalled = rig.telemetry[-1]
    assert (stalled.update_state, stalled.update_reason) == (UpdateState.REFUSED, "incomplete")
    assert stalled.update_chunks == 0b0011 and not rig.robot.fallen
    rig.chunks_left, rig.link_up = None, True
    snap = rig.run(60)
    assert snap.controller_id == 0  # the robot never had it all
    assert (snap.update.state, snap.update.reason) == ("refused", "incomplete")


def test_commands_and_chunks_share_one_sequence(rig, params):
    seqs_before = rig.core.sender._seq
    blob, periods = blob_for("lqg", params), 3
    rig.run(periods, [cm.SendController(1, blob)])
    st = rig.rx.stats
    assert st.dropped_total == 0 and st.gaps == 0  # one stream, no gap between the types
    chunks = len(split(blob, 1))  # each sent once: the periods are shorter than RESEND_S
    assert rig.core.sender._seq - seqs_before == periods + chunks  # a command every period
