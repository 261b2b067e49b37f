"""A man in the middle on the keyed link who delays datagrams by seconds (a real UDP relay that
keeps every datagram and sends it on 8 s later), at both ends, against the robot emulator as a
process of its own: the commands it delays are all refused as stale when they arrive, the robot
stops at most HOLD_S + a period after the console sealed the last command that reached it, and
does not move again; the telemetry it delays is refused by the console. (Before protocol
version 3 every delayed command was accepted: ``docs/measurements.md``, "The robot link".)"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from app.link.auth import Endpoint
from app.link.keys import write_key_file
from app.link.protocol import HOLD_S, Flag, PacketType, decode_frame
from app.link.sockets import CommandSender, TelemetryReceiver
from tests.clirun import start_emulator
from tests.helpers import free_udp_port
from tests.linkkit import Relay

pytestmark = pytest.mark.realtime

PERIOD = 0.01
DELAY_S = 8.0


def drive(tx: CommandSender, seconds: float, xdot: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        tx.send(0.0, xdot, 0.0)
        time.sleep(PERIOD)


class Link:
    """The emulator (keyed, ideal plant) and a keyed console end, a relay on each path."""

    def __init__(self, tmp_path):
        key_file = write_key_file(tmp_path / "robot.key")
        self.key = key_file.read_bytes()
        self.stats_file = tmp_path / "emulator.json"
        self.console = Endpoint(PacketType.TELEMETRY, self.key)
        self.accepted: list[int] = []  # the sequence numbers of the telemetry the console took
        self.rx = TelemetryReceiver(0, endpoint=self.console,
                                    on_packet=lambda p, t: self.accepted.append(p.seq))
        cport = free_udp_port()
        self.tel_relay, self.cmd_relay = Relay(self.rx.port), Relay(cport)
        self.emu = start_emulator(self.tel_relay.port, cport, 60.0, "ideal", "lqg",
                                  "--key-file", str(key_file), "--stats-json",
                                  str(self.stats_file))
        self.tx = CommandSender("127.0.0.1", self.cmd_relay.port, endpoint=self.console,
                                first_seq=1)

    def telemetry(self):
        """(relay arrival time, packet) of everything the robot sent, read with the key."""
        return [(t, decode_frame(d, self.key, PacketType.TELEMETRY).packet)
                for t, d in list(self.tel_relay.seen)]

    def robot_stats(self) -> dict:
        self.emu.terminate()
        self.emu.communicate(timeout=30)
        assert self.emu.returncode == 0
        return json.loads(self.stats_file.read_text())

    def close(self):
        if self.emu.poll() is None:
            self.emu.kill()
            self.emu.wait()
        self.tx.close()
        self.rx.close()
        self.tel_relay.close()
        self.cmd_relay.close()


@pytest.fixture
def link(tmp_path):
    ln = Link(tmp_path)
    try:
        yield ln
    finally:
        ln.close()


def test_commands_delayed_8_s_are_stale_and_the_robot_stops_and_stays(link):
    drive(link.tx, 1.5, 0.0)  # the handshake, at rest
    drive(link.tx, 1.5, 0.3)  # driving at 0.3 m/s: the robot follows
    assert link.rx.stats.accepted > 200
    moving = link.telemetry()[-1][1]
    assert moving.refs[3] == 0.3 and abs(moving.y[3]) > 0.2
    start = link.cmd_relay.delay(DELAY_S)  # from now on every command arrives 8 s late
    drive(link.tx, 3.0, 0.35)  # a 0.35 m/s step for 3 s: 300 commands, all delayed
    time.sleep(0.2)  # the last ones through the relay's socket
    delayed = link.cmd_relay.delayed - start
    through = len(link.cmd_relay.seen) - delayed  # the commands that went straight on
    assert 200 < delayed < 320
    deadline = time.monotonic() + DELAY_S + 2.0  # the console is gone; the relay lets go
    while (link.cmd_relay.pending or len(link.cmd_relay.released) < delayed) and \
            time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)
    assert len(link.cmd_relay.released) == delayed
    tel = link.telemetry()
    stats = link.robot_stats()
    # none of the delayed commands accepted: no telemetry reports one as its last command
    late_seqs = {decode_frame(d, link.key, PacketType.COMMAND).packet.seq
                 for _, d in link.cmd_relay.seen[through:]}
    assert not late_seqs & {p.last_command_seq for _, p in tel}
    # each refused as stale; beyond them only a straight-on command the robot read more than
    # the age bound after the console drew the challenge it echoes (a stall of either process)
    assert delayed <= stats["dropped"]["stale"] <= delayed + 5, (stats, delayed)
    assert stats["accepted"] <= through and sum(stats["dropped"].values()) <= delayed + 10
    # the last command that got through and when the console sealed it (its timestamp: the
    # console's clock, the relay's too), then the robot's clock mapped onto it by the fastest
    # telemetry packet (loopback: within a fraction of a millisecond)
    sealed = max(decode_frame(d, link.key, PacketType.COMMAND).packet.timestamp
                 for _, d in link.cmd_relay.seen[:through])
    offset = min(t - p.timestamp for t, p in tel)
    zero = next(p for t, p in tel if p.timestamp + offset > sealed and p.refs[3] == 0.0)
    assert zero.timestamp + offset - sealed <= HOLD_S + PERIOD + 0.005, (
        zero.timestamp + offset - sealed)
    after = [p for t, p in tel if p.timestamp >= zero.timestamp]
    assert all(p.refs[3] == 0.0 and p.refs[4] == 0.0 for p in after)  # never again
    assert all(Flag.HEARTBEAT_LOST in p.flags for p in after)
    # once stopped (1.5 s to brake from 0.3 m/s) it stays: from then to the end, through the
    # release of every delayed command, it moves less than 2 cm
    settled = [p for p in after if p.timestamp > zero.timestamp + 1.5]
    released_robot_time = link.cmd_relay.released[-1][0] - offset
    assert settled[-1].timestamp > released_robot_time + 0.5  # we watched past the release
    xs = np.array([p.positions for p in settled])
    assert np.max(np.abs(xs - xs[0])) < 0.02, np.max(np.abs(xs - xs[0]))


def test_telemetry_delayed_8_s_is_stale_at_the_console(link):
    drive(link.tx, 1.5, 0.0)
    before = link.rx.stats
    assert before.accepted > 100
    start = link.tel_relay.delay(DELAY_S)  # from now on every telemetry packet arrives 8 s late
    drive(link.tx, 2.0, 0.0)  # the console keeps commanding (zero velocity, heading held)
    delayed = link.tel_relay.delay(None) - start  # exactly those put on the line meanwhile
    deadline = time.monotonic() + DELAY_S + 3.0
    while len(link.tel_relay.released) < delayed and time.monotonic() < deadline:
        drive(link.tx, 0.1, 0.0)
    time.sleep(0.2)
    got = link.rx.stats
    late = link.tel_relay.released[:delayed]
    assert len(late) == delayed > 150
    # the console took none of the delayed telemetry: each was refused (as stale: its echo is
    # 8 s old), and the telemetry that came straight on after it was accepted
    late_seqs = {decode_frame(d, link.key, PacketType.TELEMETRY).packet.seq for _, d in late}
    assert not late_seqs & set(link.accepted)
    stale = got.dropped["stale"] - before.dropped["stale"]
    # every delayed one stale; beyond them only a straight-on packet the console read more than
    # the age bound after drawing the challenge it echoes (a stall of either process), a few
    assert delayed <= stale <= delayed + 5, (stale, delayed)
    assert not {r for r, n in got.dropped.items() if n} - {"stale", "stale_session"}
    assert got.accepted > before.accepted + 500
