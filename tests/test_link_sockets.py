"""The link on real loopback sockets (app/link/sockets.py) and the lossy network on demand
(app/link/impair.py): receivers, senders, garbage, floods, the heartbeat rule, a keyed link
across a restart."""

from __future__ import annotations

import math
import random
import socket
import threading
import time

import numpy as np
import pytest

from app.link.auth import Endpoint
from app.link.impair import DelayLine, Impairment
from app.link.protocol import (
    DROP_REASONS,
    SEQ_MAX,
    DecodeError,
    PacketType,
    Telemetry,
    commanded_refs,
    decode,
)
from app.link.sockets import CommandReceiver, CommandSender, TelemetryReceiver, TelemetrySender
from app.link.stats import LinkMonitor
from tests.helpers import wait_until
from tests.linkkit import (
    CMD,
    KEY,
    TEL,
    make_command,
    make_telemetry,
    patch,
    v1_datagram,
    wire,
)


# ---------------------------------------------------------------------------- lossy network
@pytest.mark.parametrize("p", [0.0, 0.02, 0.3, 0.5, 1.0])
def test_impairment_loses_a_binomial_fraction(p):
    n = 10_000
    imp = Impairment(loss=p, seed=11)
    lost = sum(imp.offer(k.to_bytes(4, "little"), now=0.0) is None for k in range(n))
    sd = math.sqrt(n * p * (1 - p))
    assert abs(lost - n * p) <= 4.5 * sd  # exact for p = 0 and 1
    assert (imp.offered, imp.lost, imp.pending) == (n, lost, n - lost)


def test_impairment_delays_lie_within_latency_and_jitter_and_release_on_time():
    imp = Impairment(latency_s=0.020, jitter_s=0.010, seed=4)
    due = {}
    for k in range(3000):  # one datagram per millisecond
        d = k.to_bytes(4, "little")
        due[d] = imp.offer(d, now=0.001 * k)
        assert 0.020 <= due[d] - 0.001 * k < 0.030
    delays = [due[k.to_bytes(4, "little")] - 0.001 * k for k in range(3000)]
    assert max(delays) - min(delays) > 0.0095  # the jitter is used
    released, order = {}, []
    for tick in range(3100):  # 1 ms ticks
        now = 0.001 * tick
        for d in imp.release(now):
            released[d] = now
            order.append(d)
    assert set(released) == set(due) and imp.pending == 0 and imp.next_release() is None
    for d, t in released.items():
        assert due[d] <= t < due[d] + 0.001 + 1e-12  # released at the first tick after its time
    assert order != sorted(order, key=lambda d: int.from_bytes(d, "little"))  # jitter reorders
    assert [due[d] for d in order] == sorted(due[d] for d in order)


def test_impairment_without_jitter_keeps_the_order():
    imp = Impairment(loss=0.2, latency_s=0.005, seed=1)
    kept = [k for k in range(500) if imp.offer(k.to_bytes(2, "little"), now=0.001 * k)]
    assert imp.next_release() == pytest.approx(0.001 * kept[0] + 0.005)
    assert imp.release(0.001 * kept[0] + 0.0049) == []
    out = imp.release(10.0)
    assert [int.from_bytes(d, "little") for d in out] == kept


def test_impairment_is_deterministic_for_a_seed():
    def fates(seed):
        imp = Impairment(loss=0.3, latency_s=0.01, jitter_s=0.02, seed=seed)
        return [imp.offer(b"x", now=0.0) for _ in range(200)]

    assert fates(7) == fates(7)
    assert fates(7) != fates(8)
    assert None in fates(7) and len(set(fates(7))) > 100


@pytest.mark.parametrize("kw, match", [
    (dict(loss=-0.1), "loss must be a probability"), (dict(loss=1.5), "loss must be"),
    (dict(loss=math.nan), "loss must be"), (dict(latency_s=-0.001), "latency must be"),
    (dict(latency_s=math.inf), "latency must be"), (dict(jitter_s=-1.0), "jitter must be"),
])
def test_impairment_rejects_bad_settings(kw, match):
    with pytest.raises(ValueError, match=match):
        Impairment(**kw)


def test_delay_line_delivers_late_and_drops_pending_on_close():
    got, arrived = [], threading.Event()

    def deliver(d):
        got.append((d, time.monotonic()))
        if len(got) == 20:
            arrived.set()
        if d == b"boom":
            raise RuntimeError("deliver failed")

    line = DelayLine(Impairment(latency_s=0.03, seed=1), deliver)
    sent = {}
    for k in range(20):
        d = bytes([k])
        sent[d] = time.monotonic()
        assert line.put(d) is True
    assert arrived.wait(3.0)
    assert [d for d, _ in got] == [bytes([k]) for k in range(20)]
    assert all(t - sent[d] >= 0.03 for d, t in got)
    line.put(b"boom")
    assert wait_until(lambda: line.errors == 1) and "deliver failed" in line.last_error
    line.impairment.latency_s = 60.0
    line.put(b"never")
    line.close()
    assert line.put(b"after") is False
    assert b"never" not in [d for d, _ in got]


def test_senders_and_receivers_through_a_lossy_network():
    """Seeded losses both ways over loopback: the receivers count exactly the lost datagrams
    (before the last one kept) as gaps."""
    with CommandReceiver(0) as rx:
        imp = Impairment(loss=0.3, latency_s=0.002, seed=5)
        kept = []
        with CommandSender("127.0.0.1", rx.port, impairment=imp, first_seq=1) as tx:
            for k in range(200):
                lost_before = imp.lost
                tx.send(0.0, 0.1, 0.0)
                if imp.lost == lost_before:
                    kept.append(k + 1)
                if k % 20 == 19:
                    want = len(kept)
                    wait_until(lambda want=want: rx.stats.received == want)
            assert tx.sent == 200 and tx.errors == 0
            assert wait_until(lambda: rx.stats.accepted == len(kept))
        s = rx.stats
    assert 200 - len(kept) == imp.lost and 30 < imp.lost < 90
    assert s.accepted == len(kept) and s.gaps == kept[-1] - kept[0] + 1 - len(kept)
    assert s.dropped_total == 0
    with TelemetryReceiver(0, impairment=Impairment(loss=0.5, seed=2)) as rx2, \
            TelemetrySender("127.0.0.1", rx2.port) as tx2:
        imp2 = rx2._delay.impairment
        for k in range(100):
            tx2.send(make_telemetry(k))
            if k % 20 == 19:
                wait_until(lambda k=k: imp2.offered == k + 1)
        assert wait_until(lambda: rx2.stats.accepted == imp2.offered - imp2.lost)
        assert imp2.offered == 100 and 25 < imp2.lost < 75
# ---------------------------------------------------------------------------- loopback
@pytest.fixture
def udp():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield s
    s.close()


class Collector:
    def __init__(self):
        self.packets: list[tuple[Telemetry, float]] = []
        self.arrived = threading.Event()

    def __call__(self, pkt, t):
        self.packets.append((pkt, t))
        self.arrived.set()


def send_paced(sock, rx, datagrams, batch: int = 20) -> None:
    """Send in batches, waiting for the receiver to take each (no loss to a full buffer)."""
    start = rx.stats.received
    for i in range(0, len(datagrams), batch):
        for d in datagrams[i:i + batch]:
            sock.sendto(d, ("127.0.0.1", rx.port))
        n = start + min(i + batch, len(datagrams))
        assert wait_until(lambda n=n: rx.stats.received >= n), "receiver did not keep up"


def test_receiver_end_to_end_with_garbage_duplicates_and_late_packets(udp):
    rng = random.Random(1)
    good = {k: make_telemetry(k) for k in range(60)}
    enc = {k: wire(t) for k, t in good.items()}
    ref = enc[0]
    garbage = [  # (datagram, reason)
        (bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))), None),
        (ref[:100], "truncated"), (ref + b"\0", "oversized"), (b"ADAR" + ref[4:], "magic"),
        (patch(ref, PacketType.TELEMETRY, "version", 1), "version"),
        (patch(ref, PacketType.TELEMETRY, "type", 9), "type"),
        (ref[:50] + bytes([ref[50] ^ 1]) + ref[51:], "crc"),
        (patch(ref, PacketType.TELEMETRY, "auth", 7), "auth"),
        (wire(make_telemetry(1), key=KEY), "unexpected_tag"),
        (v1_datagram(TEL), "version"),
        (patch(ref, PacketType.TELEMETRY, "xdot", math.nan), "nonfinite"),
        (patch(ref, PacketType.TELEMETRY, "V_bat", 99.0), "range"),
        (wire(make_command(1)), "unexpected_type"),
        (b"", "truncated"),
    ]
    plan, want_drops = [], dict.fromkeys(DROP_REASONS, 0)
    for k in range(60):
        if k != 20:  # 20 comes late, after 21
            plan.append(enc[k])
        if k == 21:
            plan.append(enc[20])
            want_drops["out_of_order"] += 1
        if k % 5 == 0:
            g, why = garbage[(k // 5) % len(garbage)]
            plan.append(g)
            if why is None:
                with pytest.raises(DecodeError) as ei:
                    decode(g)
                why = ei.value.reason
            want_drops[why] += 1
        if k % 7 == 3:
            plan.append(enc[k])
            want_drops["duplicate"] += 1
        if k == 40:
            plan.append(enc[15])  # old and already seen
            want_drops["duplicate"] += 1
    got = Collector()
    with TelemetryReceiver(0, on_packet=got) as rx:
        assert rx.port > 0 and rx.alive
        send_paced(udp, rx, plan)
        assert wait_until(lambda: len(got.packets) == 59)
        s = rx.stats
    assert [p.seq for p, _ in got.packets] == [k for k in range(60) if k != 20]
    for p, _ in got.packets:
        assert p == good[p.seq]
    times = [t for _, t in got.packets]
    assert times == sorted(times)
    assert s.received == len(plan)
    assert dict(s.dropped) == want_drops
    assert s.accepted == 59 and s.gaps == 1 and s.out_of_order == 1
    assert s.duplicates == want_drops["duplicate"] == 10
    assert s.received == s.accepted + s.dropped_total
    assert s.callback_errors == 0 and s.dropped["internal"] == 0 and s.last_seq == 59
    assert not rx.alive


@pytest.mark.realtime
def test_receiver_goes_stale_100_ms_after_the_sender_stops(udp):
    got = Collector()
    with TelemetryReceiver(0, on_packet=got) as rx:
        assert rx.stats.stale  # nothing received yet
        for k in range(5):
            got.arrived.clear()
            udp.sendto(wire(make_telemetry(k)), ("127.0.0.1", rx.port))
            assert got.arrived.wait(2.0)
            if k < 4:
                time.sleep(0.02)
        s = rx.stats
        t_read = time.monotonic()
        t_last = got.packets[-1][1]
        assert s.rate_hz == 5.0 and s.stale == (s.age_s > 0.1)
        assert 0.0 <= s.age_s <= t_read - t_last + 0.005  # the age since the last packet
        if t_read - t_last < 0.1:  # read before the threshold (a stall of this thread aside)
            assert not s.stale
        assert wait_until(lambda: rx.stats.stale, timeout=2.0, interval=0.001)
        became = time.monotonic() - t_last
        assert 0.1 <= became < 0.35
        assert rx.stats.age_s > 0.1


def test_a_raising_callback_does_not_stop_the_receiver(udp):
    calls = []

    def bad(pkt, t):
        calls.append(pkt.seq)
        if pkt.seq % 2 == 0:
            raise RuntimeError(f"boom {pkt.seq}")
        if pkt.seq == 5:
            raise SystemExit(1)  # would end a thread that did not catch it

    with TelemetryReceiver(0, on_packet=bad) as rx:
        send_paced(udp, rx, [wire(make_telemetry(k)) for k in range(10)])
        assert wait_until(lambda: rx.stats.callback_errors == 6)
        assert rx.alive
        send_paced(udp, rx, [wire(make_telemetry(11))])
        assert wait_until(lambda: rx.stats.accepted == 11)
        s = rx.stats
    assert calls == list(range(10)) + [11]
    assert s.callback_errors == 6 and "RuntimeError: boom" in s.last_error


@pytest.mark.realtime  # a rate on the wall clock, of a receiving thread
def test_receiver_survives_a_flood(udp):
    """A burst far above 10x the telemetry rate: nothing stalls, every seq is accounted for."""
    n = 2000
    data = [wire(make_telemetry(k % 50, seq=k)) for k in range(n + 1)]
    count = [0]
    with TelemetryReceiver(0, on_packet=lambda p, t: count.__setitem__(0, count[0] + 1)) as rx:
        t0 = time.perf_counter()
        for d in data[:n]:
            udp.sendto(d, ("127.0.0.1", rx.port))
        # wait until the receiver has drained the socket (the kernel may drop some of a burst)
        last = [-1]

        def drained():
            r, last[0] = last[0], rx.stats.received
            return r == last[0]

        assert wait_until(drained, timeout=5.0, interval=0.05)
        udp.sendto(data[n], ("127.0.0.1", rx.port))
        assert wait_until(lambda: rx.stats.last_seq == n)
        elapsed = time.perf_counter() - t0
        s = rx.stats
        assert rx.alive
    assert s.accepted + s.gaps == n + 1  # each seq accepted or counted lost (kernel drops)
    assert s.accepted == count[0] == s.received and s.accepted > n // 2
    assert s.accepted / elapsed > 1000.0


@pytest.mark.parametrize("key", [None, KEY], ids=["unkeyed", "keyed"])
def test_decode_rate_exceeds_1000_per_second(key):
    still = lambda: 5.0  # noqa: E731  (one instant: the rate, not the age, is measured)
    robot = Endpoint(CMD, key, clock=still)
    console = Endpoint(TEL, key, clock=still)
    console.open(robot.seal(make_telemetry(), 0))  # bootstrap (keyed) or the first packet
    robot.peer_challenge = console.my_challenge  # as if the console's command had arrived
    data = [robot.seal(make_telemetry(k % 50), k) for k in range(1, 3001)]
    mon = LinkMonitor()
    # the thread's own CPU time, not the wall clock: the rate of the code, however busy the
    # machine (bench/link.py measures the cost per packet)
    t0 = time.thread_time()
    for d in data:
        mon.record(console.open(d))
    rate = len(data) / max(time.thread_time() - t0, 1e-9)
    assert mon.stats().accepted == 3000, dict(mon.stats().dropped)
    assert rate > 1000.0, f"{rate:.0f} packets per second of CPU"


def test_close_joins_and_is_idempotent(udp):
    rx = TelemetryReceiver(0)
    port = rx.port
    rx.close()
    assert not rx.alive
    rx.close()
    with TelemetryReceiver(port) as again:  # the port is free again
        assert again.port == port
    # closing from inside the callback ends the thread without deadlock
    box = []
    rx = TelemetryReceiver(0, on_packet=lambda p, t: box[0].close())
    box.append(rx)
    udp.sendto(wire(make_telemetry()), ("127.0.0.1", rx.port))
    assert wait_until(lambda: not rx.alive, timeout=3.0)
    assert rx.stats.callback_errors == 0


def test_command_link_and_heartbeat_rule():
    now = [10.0]
    with CommandReceiver(0) as rx, CommandSender("127.0.0.1", rx.port,
                                                 clock=lambda: now[0]) as tx:
        assert rx.latest() == (None, None)
        assert rx.refs_in_force()[1] is True  # no command yet: heartbeat lost
        sent = []
        for k in range(5):
            now[0] += 0.05
            sent.append(tx.send(0.1 * k, 0.35, -0.1))
        assert [c.seq for c in sent] == [0, 1, 2, 3, 4]
        assert [c.heartbeat for c in sent] == [0, 1, 2, 3, 4]
        assert wait_until(lambda: rx.stats.accepted == 5)
        cmd, t_arr = rx.latest()
        assert cmd == sent[-1] and cmd.timestamp == pytest.approx(10.25)
        refs, lost = rx.refs_in_force(now=t_arr)  # at its arrival: no wall-clock race
        assert not lost and refs.tolist() == [0.4, 0.35, -0.1]
        np.testing.assert_array_equal(cmd.references(), [0, 0, 0.4, 0.35, -0.1])
        # the heartbeat rule: refs zero once the commands stop for the timeout
        refs, lost = commanded_refs(cmd, t_arr, t_arr + 0.26)
        assert lost and refs.tolist() == [0.0, 0.0, 0.0]
        assert commanded_refs(cmd, t_arr, t_arr + 0.2)[1] is False
        tx.engage()
        stop = tx.send(0.3, 0.2, 0.2, stop=True)
        assert stop.heartbeat == 0 and stop.seq == 5
        assert wait_until(lambda: rx.latest()[0].seq == 5)
        refs, lost = rx.refs_in_force(now=rx.latest()[1])  # at its arrival: no clock race
        assert not lost and refs.tolist() == [0.0, 0.0, 0.0]
        with pytest.raises(ValueError, match="xdot_ref must be finite"):
            tx.send(0.0, math.nan, 0.0)
        with pytest.raises(ValueError, match="psi_ref"):
            tx.send(20.0, 0.0, 0.0)
        # telemetry sent to the command port is counted, not accepted
        with TelemetrySender("127.0.0.1", rx.port) as wrong:
            wrong.send(make_telemetry())
        assert wait_until(lambda: rx.stats.dropped["unexpected_type"] == 1)
        assert rx.stats.accepted == 6


def test_telemetry_sender_numbers_its_packets():
    got = Collector()
    with TelemetryReceiver(0, on_packet=got) as rx, \
            TelemetrySender("127.0.0.1", rx.port, first_seq=SEQ_MAX - 1) as tx:
        seqs = [tx.send(make_telemetry(k, seq=1234)) for k in range(4)]
        assert seqs == [SEQ_MAX - 1, SEQ_MAX, 0, 1] and tx.sent == 4
        assert wait_until(lambda: len(got.packets) == 4)
        assert rx.stats.gaps == 0
    assert [p.seq for p, _ in got.packets] == seqs
    assert [p.timestamp for p, _ in got.packets] == [make_telemetry(k).timestamp
                                                     for k in range(4)]


def test_sender_errors_are_counted_not_raised():
    with TelemetrySender("255.255.255.255", 9) as tx:  # broadcast without SO_BROADCAST
        assert tx.send(make_telemetry()) is None
        assert tx.errors == 1 and tx.sent == 0 and tx.last_error
        assert tx.send(make_telemetry()) is None  # the sequence number still advanced
        assert tx._seq == 2
    with pytest.raises(ValueError, match="port"):
        CommandSender("127.0.0.1", 0)
    with pytest.raises(ValueError, match="cannot resolve"):
        CommandSender("no-such-host.invalid", 9000)


def test_an_end_shares_one_endpoint_of_the_right_kind():
    robot, console = Endpoint(CMD, KEY), Endpoint(TEL, KEY)
    with pytest.raises(ValueError, match="needs the endpoint that receives telemetry packets"):
        TelemetryReceiver(0, endpoint=robot)
    with pytest.raises(ValueError, match="needs the endpoint that receives command packets"):
        CommandReceiver(0, endpoint=console)
    with pytest.raises(ValueError, match="needs the endpoint that receives telemetry"):
        CommandSender("127.0.0.1", 9, endpoint=robot)
    with pytest.raises(ValueError, match="needs the endpoint that receives command"):
        TelemetrySender("127.0.0.1", 9, endpoint=console)
    with pytest.raises(ValueError, match="endpoint must be an Endpoint"):
        TelemetrySender("127.0.0.1", 9, endpoint=KEY)
    with CommandReceiver(0, endpoint=robot) as rx, TelemetrySender("127.0.0.1", 9,
                                                                  endpoint=robot) as tx:
        assert rx.endpoint is tx.endpoint is robot
    with TelemetryReceiver(0) as rx, CommandSender("127.0.0.1", 9) as tx:
        assert rx.endpoint.key is None and tx.endpoint.key is None
        assert rx.endpoint is not tx.endpoint


class End:
    """One end over real sockets: a receiver and a sender sharing a keyed endpoint."""

    def __init__(self, robot: bool, port: int, peer_port: int, key: bytes) -> None:
        self.endpoint = Endpoint(CMD if robot else TEL, key)
        if robot:
            self.rx = CommandReceiver(port, endpoint=self.endpoint)
            self.tx = TelemetrySender("127.0.0.1", peer_port, endpoint=self.endpoint)
        else:
            self.rx = TelemetryReceiver(port, endpoint=self.endpoint)
            self.tx = CommandSender("127.0.0.1", peer_port, endpoint=self.endpoint, first_seq=1)
        self.robot = robot
        self.k = 0

    def send(self) -> None:
        self.k += 1
        if self.robot:
            self.tx.send(make_telemetry(self.k % 50))
        else:
            self.tx.send(0.0, 0.2, 0.0)

    def close(self) -> None:
        self.rx.close()
        self.tx.close()


def _exchange(a: End, b: End) -> tuple[str, str]:
    """a sends one datagram to b, then b one to a; the verdicts b and a reached."""
    out = []
    for src, dst in ((a, b), (b, a)):
        before = dst.rx.stats
        src.send()
        assert wait_until(lambda d=dst, n=before.received + 1: d.rx.stats.received == n)
        after = dst.rx.stats
        if after.accepted > before.accepted:
            out.append("accept")
        else:
            out.append(next(r for r in DROP_REASONS if after.dropped[r] > before.dropped[r]))
    return tuple(out)


@pytest.mark.realtime  # each packet must arrive within the link's 0.3 s age bound
def test_keyed_link_over_loopback_handshakes_and_survives_a_robot_restart(udp):
    probe = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    for s in probe:
        s.bind(("127.0.0.1", 0))
    rport, cport = (s.getsockname()[1] for s in probe)
    for s in probe:
        s.close()
    robot, console = End(True, rport, cport, KEY), End(False, cport, rport, KEY)
    try:
        assert _exchange(robot, console) == ("stale_session", "accept")  # console bootstraps
        for _ in range(5):
            assert _exchange(robot, console) == ("accept", "accept")
        recorded = robot.endpoint.seal(make_telemetry(3), 10**6)  # the old robot's session
        robot.close()
        robot = End(True, rport, cport, KEY)  # restarted: a new session id, same port
        assert _exchange(robot, console) == ("stale_session", "stale_session")
        for _ in range(5):
            assert _exchange(robot, console) == ("accept", "accept")
        before = console.rx.stats.dropped["stale_session"]
        udp.sendto(recorded, ("127.0.0.1", cport))  # a replay of the old session
        assert wait_until(lambda: console.rx.stats.dropped["stale_session"] == before + 1)
        cs, rs = console.rx.stats, robot.rx.stats
        assert cs.sessions == 2 and rs.sessions == 1
        assert cs.received == cs.accepted + cs.dropped_total == 13
        assert (cs.accepted, rs.accepted, rs.received) == (10, 5, 6)
        cmd, t_arr = robot.rx.latest()
        assert cmd.xdot_ref == 0.2 and robot.rx.refs_in_force(now=t_arr)[1] is False
    finally:
        robot.close()
        console.close()
