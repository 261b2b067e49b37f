"""Link statistics (app/link/stats.py): the sequencer, the link monitor's rates, loss, latency and
drops, and the parsing of HOST:PORT addresses."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.link.auth import Reception
from app.link.protocol import DROP_REASONS, SEQ_MAX, SEQ_MOD, Auth, Header
from app.link.sockets import parse_hostport
from app.link.stats import LinkMonitor, LinkStats, Sequencer, Verdict
from app.snapshot import Health
from tests.linkkit import CMD, FAST, make_command, uint32


# ---------------------------------------------------------------------------- sequencer
def run(seqs, **kw) -> tuple[Sequencer, list[str]]:
    sq = Sequencer(**kw)
    return sq, [sq.check(s).value for s in seqs]


def test_sequencer_in_order_and_gaps():
    sq, v = run([0, 1, 2, 5, 6, 10])
    assert v == ["accept"] * 6
    assert (sq.accepted, sq.gaps, sq.duplicates, sq.out_of_order) == (6, 2 + 3, 0, 0)
    assert sq.newest == 10


def test_sequencer_duplicates():
    sq, v = run([0, 1, 1, 2, 2, 2, 0])
    assert v == ["accept", "accept", "duplicate", "accept", "duplicate", "duplicate",
                 "duplicate"]
    assert (sq.accepted, sq.duplicates, sq.out_of_order, sq.gaps) == (3, 4, 0, 0)


def test_sequencer_out_of_order():
    sq, v = run([0, 1, 3, 2, 4, 2, 100, 30])
    assert v == ["accept", "accept", "accept", "out_of_order", "accept", "duplicate",
                 "accept", "out_of_order"]
    # 2 arrived too late (lost to the consumer), 5..99 never arrived
    assert (sq.accepted, sq.duplicates, sq.out_of_order, sq.gaps) == (5, 1, 2, 1 + 95)


def test_sequencer_wraps_at_2_32():
    sq, v = run([SEQ_MAX - 2, SEQ_MAX - 1, SEQ_MAX, 0, 1, SEQ_MAX, 0, 3])
    assert v == ["accept"] * 5 + ["duplicate", "duplicate", "accept"]
    assert (sq.gaps, sq.newest) == (1, 3)
    sq, v = run([SEQ_MAX - 1, 1, 0, SEQ_MAX])  # a gap across the wrap, then late packets
    assert v == ["accept", "accept", "out_of_order", "out_of_order"]
    assert sq.gaps == 2
    sq, v = run([5, 5 + 2**31 - 1])  # ahead by 2**31 - 1 is newer...
    assert v == ["accept", "accept"]
    sq, v = run([5, (5 + 2**31) % SEQ_MOD])  # ...ahead by 2**31 is not
    assert v == ["accept", "out_of_order"]


def test_sequencer_detects_sender_restart():
    sq, v = run([50_000, 50_001] + list(range(10)))
    assert v == ["accept"] * 2 + ["out_of_order"] * 7 + ["accept"] * 3
    assert (sq.resyncs, sq.newest, sq.out_of_order) == (1, 9, 7)
    sq, v = run([0, 1, 10**6, 10**6 + 1])  # a jump ahead beyond max_gap: restart, not loss
    assert v == ["accept"] * 4 and (sq.gaps, sq.resyncs) == (0, 1)


def test_sequencer_stray_old_packets_do_not_resync():
    seqs = [s for k in range(20) for s in (1000 + k, 3 + k)]  # old ones interleaved
    sq, v = run(seqs)
    assert v == ["accept", "out_of_order"] * 20 and sq.resyncs == 0 and sq.newest == 1019


def test_sequencer_without_resync_never_accepts_old_packets():
    """An endpoint's sequencer (resync_after=None): a run of old packets, however long, is never
    taken for a restarted sender (the session id says that), so replays stay dropped."""
    sq, v = run([50_000, 50_001] + list(range(40)), resync_after=None)
    assert v == ["accept"] * 2 + ["out_of_order"] * 40
    assert (sq.resyncs, sq.newest, sq.accepted) == (0, 50_001, 2)
    with pytest.raises(ValueError, match="resync_after"):
        Sequencer(resync_after=0)


def test_sequencer_rejects_non_uint32():
    with pytest.raises(ValueError, match="uint32"):
        Sequencer().check(-1)
    with pytest.raises(ValueError, match="uint32"):
        Sequencer().check(SEQ_MOD)


@FAST
@given(uint32, st.lists(st.integers(0, 60), min_size=1, max_size=80))
def test_sequencer_matches_a_reference_model(base, offsets):
    """Offsets near any base (wrap included) against an unwrapped model of the rules."""
    sq = Sequencer()
    high, seen, accepted, gaps = None, set(), 0, 0
    for off in offsets:
        got = sq.check((base + off) % SEQ_MOD)
        if high is None or off > high:
            want = Verdict.ACCEPT
            gaps += 0 if high is None else off - high - 1
            high, accepted = off, accepted + 1
        else:
            want = Verdict.DUPLICATE if off in seen else Verdict.OUT_OF_ORDER
        seen.add(off)
        assert got is want
    assert (sq.accepted, sq.gaps) == (accepted, gaps)
    assert sq.accepted + sq.duplicates + sq.out_of_order == len(offsets)


# ---------------------------------------------------------------------------- link monitor
def test_monitor_rate_loss_latency_and_staleness():
    mon = LinkMonitor(clock=lambda: pytest.fail("uses the given times"))
    s0 = mon.stats(now=0.0)
    assert s0.stale and s0.age_s == math.inf and s0.accepted == 0 and math.isnan(s0.latency_ms)
    for k in range(200):  # 100 Hz for 2 s; every 10th packet lost; two packets 5 ms late
        if k % 10 == 9:
            continue
        t = 0.01 * k
        delay = 0.005 if k % 50 == 25 else 0.0
        assert mon.packet(k, sender_time=t - 7.0, now=t + delay) is Verdict.ACCEPT
    mon.packet(150, sender_time=0.0, now=1.985)  # a duplicate
    mon.drop("crc")
    s = mon.stats(now=1.985)
    assert s.received == 182 and s.accepted == 180 and s.gaps == 19
    assert s.dropped["duplicate"] == 1 and s.dropped["crc"] == 1 and s.duplicates == 1
    assert s.received == s.accepted + s.dropped_total
    assert set(s.dropped) == set(DROP_REASONS)
    assert s.rate_hz == 90.0  # k = 99..198 minus the lost ones: window (0.985, 1.985]
    assert s.loss == pytest.approx(10 / 100)
    assert s.loss_total == pytest.approx(19 / 199)
    assert s.latency_ms == pytest.approx(2 * 5.0 / 90, abs=1e-6)  # k = 125 and 175
    assert s.latency_max_ms == pytest.approx(5.0, abs=1e-6)
    assert s.last_seq == 198 and s.age_s == pytest.approx(0.005) and not s.stale
    assert mon.stats(now=1.98 + 0.099).stale is False
    assert mon.stats(now=1.98 + 0.101).stale is True
    assert mon.stats(now=5.0).rate_hz == 0.0
    assert s.health_fields() == {"packet_rate": 90.0, "packet_loss": s.loss,
                                 "latency_ms": s.latency_ms, "stale": False, "dropped": 2,
                                 "lost": 19, "dropped_by": (("crc", 1), ("duplicate", 1))}
    assert mon.counts() == (180, 19, 2)
    with pytest.raises(TypeError):
        s.dropped["crc"] = 5  # type: ignore[index]


def test_monitor_latency_is_relative_to_a_windowed_minimum():
    mon = LinkMonitor(offset_window=10.0)
    for k in range(100):  # constant 3 s clock offset: relative latency 0
        mon.packet(k, sender_time=0.01 * k - 3.0, now=0.01 * k)
    assert mon.stats(now=0.995).latency_ms == pytest.approx(0.0, abs=1e-9)
    for k in range(100, 1200):  # the network gets 40 ms slower, for good
        mon.packet(k, sender_time=0.01 * k - 3.0, now=0.01 * k + 0.04)
        if k == 200:
            s = mon.stats(now=2.04)
            assert s.latency_ms == pytest.approx(40.0, abs=1e-6)
            assert s.latency_max_ms == pytest.approx(40.0, abs=1e-6)
    # once the offset window has forgotten the faster packets the new delay is the baseline
    assert mon.stats(now=11.99 + 0.04).latency_ms == pytest.approx(0.0, abs=1e-6)


def test_health_fields_build_a_health():
    mon = LinkMonitor()
    mon.packet(0, 0.0, now=0.0)
    h = Health(**mon.stats(now=0.01).health_fields())
    assert (h.packet_rate, h.packet_loss, h.stale, h.dropped) == (1.0, 0.0, False, 0)


def test_monitor_records_endpoint_verdicts_and_sessions():
    mon = LinkMonitor(clock=lambda: pytest.fail("uses the given times"))
    h = Header(2, CMD, Auth.TAG, 7, 1.0, 99, 5, 6)
    assert mon.record(Reception(None, h, make_command(7), new_session=True), now=1.0) is True
    assert mon.record(Reception(None, h._replace(seq=10), make_command(10), gap=2), now=1.01)
    assert mon.record(Reception("stale_session", h), now=1.02) is False
    assert mon.record(Reception("truncated"), now=1.03) is False
    assert mon.record(Reception("duplicate", h), now=1.04) is False
    s = mon.stats(now=1.05)
    assert (s.received, s.accepted, s.gaps, s.sessions, s.last_seq) == (5, 2, 2, 1, 10)
    assert s.dropped["stale_session"] == 1 and s.dropped["truncated"] == 1
    assert s.duplicates == 1 and s.received == s.accepted + s.dropped_total
    assert s.loss_total == pytest.approx(2 / 4)
    with pytest.raises(ValueError, match="unknown drop reason"):
        mon.record(Reception("gremlins"), now=1.1)


def test_stats_to_json_lists_every_reason():
    mon = LinkMonitor()
    for k in range(3):
        mon.packet(k, 0.0, now=0.0)
    mon.packet(1, 0.0, now=0.0)
    mon.drop("bad_tag")
    mon.drop("bad_tag")
    obj = mon.stats(now=0.0).to_json()
    assert obj == {"accepted": 3, "dropped": {r: {"bad_tag": 2, "duplicate": 1}.get(r, 0)
                                              for r in DROP_REASONS}}
    assert list(obj["dropped"]) == list(DROP_REASONS)
    assert json.loads(json.dumps(obj)) == obj
    assert LinkStats().to_json() == {"accepted": 0, "dropped": dict.fromkeys(DROP_REASONS, 0)}


# ---------------------------------------------------------------------------- addresses
@pytest.mark.parametrize("text, want", [
    ("127.0.0.1:9000", ("127.0.0.1", 9000)), ("robot.local:1", ("robot.local", 1)),
    (" 10.0.0.2:65535 ", ("10.0.0.2", 65535)), ("[::1]:9000", ("::1", 9000)),
])
def test_parse_hostport(text, want):
    assert parse_hostport(text) == want


@pytest.mark.parametrize("text, match", [
    ("127.0.0.1", "expected HOST:PORT"), (":9000", "empty or blank host"),
    ("host:", "not a number"), ("host:90a", "not a number"), ("host:-1", "not a number"),
    ("host:0", "outside 1..65535"), ("host:65536", "outside 1..65535"),
    ("::1:9000", "brackets"), ("[::1]9000", r"\[IPV6\]:PORT"), ("a b:1", "blank host"),
    ("host:٣", "not a number"),
])
def test_parse_hostport_rejects(text, match):
    with pytest.raises(ValueError, match=match):
        parse_hostport(text)


def test_parse_hostport_port_zero_on_request():
    assert parse_hostport("127.0.0.1:0", allow_port_zero=True) == ("127.0.0.1", 0)
