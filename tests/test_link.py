"""The UDP wire protocol (app/link): layout, round trips, a decoder that trusts nothing,
sequencing, link statistics, and the receivers and senders on real loopback sockets."""

from __future__ import annotations

import math
import random
import socket
import struct
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.link.protocol import (
    COMMAND_SIZE,
    DECODE_REASONS,
    DROP_REASONS,
    HEADER_SIZE,
    MAGIC,
    PROTOCOL_VERSION,
    SEQ_MAX,
    SEQ_MOD,
    TELEMETRY_SIZE,
    CommandPacket,
    DecodeError,
    Flag,
    PacketType,
    Telemetry,
    commanded_refs,
    decode,
    encode_command,
    encode_telemetry,
    field_offsets,
    layout_table,
    packet_fields,
)
from app.link.sockets import (
    CommandReceiver,
    CommandSender,
    TelemetryReceiver,
    TelemetrySender,
    parse_hostport,
)
from app.link.stats import LinkMonitor, Sequencer, Verdict
from app.snapshot import Health
from controllers import registry
from controllers.closed_loop import Sample
from rada_model.names import INPUT_NAMES, MOTOR_NAMES, OUTPUT_NAMES, REF_NAMES

ROOT = Path(__file__).resolve().parent.parent
FAST = settings(max_examples=150, deadline=None)
TAU = 4 * math.pi  # the angle limit


# ---------------------------------------------------------------------------- helpers
def make_telemetry(i: int = 0, **kw) -> Telemetry:
    """A valid packet whose float32 fields are exactly representable (exact round trips)."""
    base = dict(y=[0.01 * i, -0.02, 0.5 + i * 1e-3, 0.35, -0.1], positions=[1.25 + i, -2.5],
                U=[10.5, -20.25, 3.0, 100.0 * i, -7.0],
                motors=[15000.0, 15000.5, 14999.25, 16000.0, 6656.0, -6656.0, 0.0, 65535.0],
                refs=[0.0, 0.0, 0.25, 0.35, 0.0], batteries=[11.5, 12.25],
                controller="lqg", flags=Flag.ARMED | Flag.SIMULATED,
                last_command_seq=3 * i, seq=i, timestamp=100.0 + 0.01 * i)
    base.update(kw)
    return Telemetry(**base)


def make_command(i: int = 0, **kw) -> CommandPacket:
    base = dict(psi_ref=0.1 * i, xdot_ref=0.35, ydot_ref=-0.2, stop=False, heartbeat=i, seq=i,
                timestamp=50.0 + 0.05 * i)
    base.update(kw)
    return CommandPacket(**base)


def reseal(data: bytes) -> bytes:
    """The datagram with its CRC recomputed (so a test reaches the checks after the CRC)."""
    body = data[:-4]
    return body + struct.pack("<I", zlib.crc32(body))


def patch(data: bytes, ptype: PacketType, name: str, value, seal: bool = True) -> bytes:
    """The datagram with field ``name`` overwritten with ``value`` (its own wire type)."""
    code = dict((f[0], f[1]) for f in packet_fields(ptype))[name]
    off, size = field_offsets(ptype)[name]
    out = data[:off] + struct.pack("<" + code, value) + data[off + size:]
    return reseal(out) if seal else out


def reason_of(data) -> str:
    with pytest.raises(DecodeError) as ei:
        decode(data)
    assert ei.value.reason in DECODE_REASONS
    return ei.value.reason


def wait_until(pred, timeout: float = 5.0, step: float = 0.002) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return pred()


# ---------------------------------------------------------------------------- strategies
finite = st.floats(allow_nan=False, allow_infinity=False)
angle = st.floats(-TAU, TAU)
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
volt = st.floats(0.0, 60.0, width=32)
uint32 = st.integers(0, SEQ_MAX)


def vec(elem, n):
    return st.lists(elem, min_size=n, max_size=n)


telemetry_st = st.builds(
    Telemetry,
    y=st.tuples(angle, angle, angle, finite, finite), positions=vec(finite, 2),
    U=vec(finite, 5), motors=vec(f32, 8), refs=st.tuples(angle, angle, angle, finite, finite),
    batteries=vec(volt, 2), controller=st.sampled_from((registry.NO_CONTROLLER,) + registry.names()),
    flags=st.integers(0, 0xFFFF), last_command_seq=uint32, seq=uint32, timestamp=finite)
command_st = st.builds(CommandPacket, psi_ref=angle, xdot_ref=finite, ydot_ref=finite,
                       stop=st.booleans(), heartbeat=uint32, seq=uint32, timestamp=finite)
datagram_st = st.one_of(telemetry_st.map(encode_telemetry), command_st.map(encode_command))


# ---------------------------------------------------------------------------- layout
def test_sizes_and_header_bytes():
    assert (HEADER_SIZE, TELEMETRY_SIZE, COMMAND_SIZE) == (20, 207, 53)
    t = make_telemetry(7)
    b = encode_telemetry(t)
    assert len(b) == 207
    assert b[:4] == b"RADA"
    assert struct.unpack_from("<HHId", b, 4) == (1, 1, 7, t.timestamp)
    assert struct.unpack_from("<I", b, 203)[0] == zlib.crc32(b[:203])
    c = encode_command(make_command(3))
    assert len(c) == 53
    assert struct.unpack_from("<4sHHId", c, 0) == (b"RADA", 1, 2, 3, 50.15)
    assert struct.unpack_from("<dddBI", c, 20) == (0.1 * 3, 0.35, -0.2, 0, 3)


def test_field_offsets_are_the_documented_ones():
    tel = field_offsets(PacketType.TELEMETRY)
    assert tel["phi"] == (20, 8) and tel["ydot"] == (52, 8)
    assert tel["x"] == (60, 8) and tel["y"] == (68, 8)
    assert tel["u_phi"] == (76, 8) and tel["u1"] == (116, 4) and tel["uw4"] == (144, 4)
    assert tel["phi_ref"] == (148, 8) and tel["V_quad"] == (188, 4) and tel["V_bat"] == (192, 4)
    assert tel["controller"] == (196, 1) and tel["flags"] == (197, 2)
    assert tel["last_command_seq"] == (199, 4) and tel["crc32"] == (203, 4)
    cmd = field_offsets(PacketType.COMMAND)
    assert cmd["psi_ref"] == (20, 8) and cmd["stop"] == (44, 1)
    assert cmd["heartbeat"] == (45, 4) and cmd["crc32"] == (49, 4)
    # The bytes really are there.
    t = make_telemetry(2)
    b = encode_telemetry(t)
    assert struct.unpack_from("<d", b, tel["psi"][0])[0] == t.y[2]
    assert struct.unpack_from("<f", b, tel["uw4"][0])[0] == t.motors[7]
    assert b[tel["controller"][0]] == registry.code_of("lqg") == 2
    assert struct.unpack_from("<H", b, tel["flags"][0])[0] == 0b10001


def test_doc_page_shows_the_code_layout():
    doc = (ROOT / "docs" / "telemetry.md").read_text()
    assert layout_table(PacketType.TELEMETRY) in doc
    assert layout_table(PacketType.COMMAND) in doc


def test_decoded_fields_carry_the_model_names():
    d = decode(encode_telemetry(make_telemetry(1)))
    assert list(d.as_dict()) == [*OUTPUT_NAMES, "x", "y", *INPUT_NAMES, *MOTOR_NAMES,
                                 *REF_NAMES, "V_quad", "V_bat"]
    assert d.as_dict()["psi"] == d.y[2] == 0.501
    assert d.as_dict()["uw1"] == 6656.0
    c = decode(encode_command(make_command(2)))
    assert list(c.as_dict()) == [REF_NAMES[2], REF_NAMES[3], REF_NAMES[4]]
    assert c.as_dict() == {"psi_ref": 0.2, "xdot_ref": 0.35, "ydot_ref": -0.2}


def test_packets_are_immutable():
    t = make_telemetry()
    with pytest.raises(AttributeError):
        t.seq = 3  # type: ignore[misc]
    with pytest.raises(ValueError):
        t.y[0] = 1.0
    src = np.zeros(5)
    t2 = make_telemetry(y=src)
    src[0] = 9.0
    assert t2.y[0] == 0.0
    with pytest.raises(ValueError, match="y must have 5 elements"):
        make_telemetry(y=[1, 2, 3])
    with pytest.raises(ValueError, match="uint32"):
        make_telemetry(seq=SEQ_MOD)


def test_sample_conversions():
    t = make_telemetry(4, flags=Flag.FALLEN)
    s = t.to_sample()
    assert isinstance(s, Sample) and s.status == "fallen" and s.t == t.timestamp
    np.testing.assert_array_equal(s.motors, t.motors)
    back = Telemetry.from_sample(s, refs=t.refs, controller="lqg", last_command_seq=12)
    assert back.controller == "lqg" and Flag.FALLEN in back.flags
    np.testing.assert_array_equal(back.y, t.y)
    assert back.last_command_seq == 12


# ---------------------------------------------------------------------------- round trips
@FAST
@given(telemetry_st)
def test_telemetry_round_trip_is_exact(t):
    d = decode(encode_telemetry(t))
    assert isinstance(d, Telemetry)
    assert not any(getattr(d, n).flags.writeable for n in ("y", "positions", "U", "motors",
                                                           "refs", "batteries"))
    for name in ("y", "positions", "U", "refs", "motors", "batteries"):
        np.testing.assert_array_equal(getattr(d, name), getattr(t, name), err_msg=name)
    assert (d.controller, d.flags, d.last_command_seq, d.seq, d.timestamp, d.version) == (
        t.controller, t.flags, t.last_command_seq, t.seq, t.timestamp, PROTOCOL_VERSION)
    assert d == t


def test_float32_fields_round_to_float32():
    motors = [0.1, 1 / 3, 29999.9, -65535.0, 1e-7, 2.0, 3.3, -4.4]
    t = make_telemetry(motors=motors, batteries=[11.1, 12.3])
    d = decode(encode_telemetry(t))
    np.testing.assert_array_equal(d.motors, np.float32(motors).astype(np.float64))
    np.testing.assert_array_equal(d.batteries, np.float32([11.1, 12.3]).astype(np.float64))
    assert np.all(np.abs(d.motors - motors) <= 2.0**-24 * np.abs(motors))
    np.testing.assert_array_equal(d.y, t.y)  # float64 fields stay exact
    with pytest.raises(ValueError, match="cannot encode telemetry"):
        encode_telemetry(make_telemetry(motors=[1e39] + [0.0] * 7))


@FAST
@given(command_st)
def test_command_round_trip_is_exact(c):
    d = decode(encode_command(c))
    assert isinstance(d, CommandPacket) and d == c


# ---------------------------------------------------------------------------- decoder fuzzing
@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_raise_only_decode_errors(data):
    try:
        decode(data)
    except DecodeError as e:
        assert e.reason in DECODE_REASONS
    # bytearray and memoryview inputs behave the same
    for alias in (bytearray(data), memoryview(data)):
        try:
            decode(alias)
        except DecodeError as e:
            assert e.reason in DECODE_REASONS


@FAST
@given(st.sampled_from(list(PacketType)), st.binary(min_size=TELEMETRY_SIZE - 8,
                                                    max_size=TELEMETRY_SIZE - 8))
def test_sealed_random_payloads_decode_or_fail_on_values(ptype, junk):
    """A header and CRC that pass, arbitrary payload bytes: only value checks can fail."""
    size = TELEMETRY_SIZE if ptype is PacketType.TELEMETRY else COMMAND_SIZE
    data = reseal(struct.pack("<4sHH", MAGIC, PROTOCOL_VERSION, ptype) + junk[:size - 8])
    try:
        p = decode(data)
    except DecodeError as e:
        assert e.reason in ("nonfinite", "range")
    else:
        assert isinstance(p, Telemetry if ptype is PacketType.TELEMETRY else CommandPacket)


def test_truncated_at_every_length():
    for data in (encode_telemetry(make_telemetry(5)), encode_command(make_command(5))):
        for n in range(len(data)):
            assert reason_of(data[:n]) == "truncated", n


@FAST
@given(datagram_st, st.data())
def test_truncated_valid_datagrams(data, draw):
    n = draw.draw(st.integers(0, len(data) - 1))
    assert reason_of(data[:n]) == "truncated"


@FAST
@given(datagram_st, st.binary(min_size=1, max_size=200))
def test_extended_datagrams_are_oversized(data, extra):
    assert reason_of(data + extra) == "oversized"
    assert reason_of(reseal(data[:-4] + extra + data[-4:])) == "oversized"


@FAST
@given(datagram_st, st.binary(min_size=4, max_size=4).filter(lambda m: m != MAGIC))
def test_corrupted_magic(data, magic):
    assert reason_of(magic + data[4:]) == "magic"
    assert reason_of(reseal(magic + data[4:])) == "magic"


@FAST
@given(datagram_st, st.integers(0, 0xFFFF).filter(lambda v: v != PROTOCOL_VERSION),
       st.booleans())
def test_wrong_version(data, version, seal):
    bad = data[:4] + struct.pack("<H", version) + data[6:]
    assert reason_of(reseal(bad) if seal else bad) == "version"


@FAST
@given(datagram_st, st.integers(0, 0xFFFF).filter(lambda v: v not in (1, 2)), st.booleans())
def test_wrong_type(data, ptype, seal):
    bad = data[:6] + struct.pack("<H", ptype) + data[8:]
    assert reason_of(reseal(bad) if seal else bad) == "type"


@FAST
@given(datagram_st, st.data(), st.integers(1, 255))
def test_flipped_bytes_fail_the_crc(data, draw, xor):
    i = draw.draw(st.integers(8, len(data) - 1))  # after magic, version and type
    bad = bytearray(data)
    bad[i] ^= xor
    assert reason_of(bytes(bad)) == "crc"


@FAST
@given(datagram_st, st.integers(0, 7), st.integers(1, 255))
def test_flipped_header_bytes_fail_an_earlier_check(data, i, xor):
    bad = bytearray(data)
    bad[i] ^= xor
    assert reason_of(bytes(bad)) in ("magic", "version", "type", "truncated", "oversized")


TELEMETRY_FLOATS = [f[0] for f in packet_fields(PacketType.TELEMETRY) if f[1] in "fd"]


@pytest.mark.parametrize("name", TELEMETRY_FLOATS)
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_nonfinite_telemetry_fields(name, value):
    data = patch(encode_telemetry(make_telemetry()), PacketType.TELEMETRY, name, value)
    with pytest.raises(DecodeError, match=name) as ei:
        decode(data)
    assert ei.value.reason == "nonfinite"


@pytest.mark.parametrize("name", ["timestamp", "psi_ref", "xdot_ref", "ydot_ref"])
def test_nonfinite_command_fields(name):
    data = patch(encode_command(make_command()), PacketType.COMMAND, name, math.nan)
    assert reason_of(data) == "nonfinite"
    assert reason_of(encode_command(make_command(**{name: math.inf}))) == "nonfinite"


@pytest.mark.parametrize("name, bad, ok", [
    ("phi", TAU * (1 + 1e-12), TAU), ("theta", -13.0, -TAU), ("psi", 100.0, -12.0),
    ("phi_ref", 13.0, 0.0), ("theta_ref", -20.0, 1.0), ("psi_ref", 1e9, TAU),
    ("V_quad", -0.5, 0.0), ("V_bat", 60.5, 60.0), ("V_quad", 1e6, 59.0),
    ("controller", 5, 4), ("controller", 255, 0),
])
def test_telemetry_ranges(name, bad, ok):
    good = encode_telemetry(make_telemetry())
    assert reason_of(patch(good, PacketType.TELEMETRY, name, bad)) == "range"
    decode(patch(good, PacketType.TELEMETRY, name, ok))  # the limit itself passes


def test_command_ranges():
    good = encode_command(make_command())
    assert reason_of(patch(good, PacketType.COMMAND, "stop", 2)) == "range"
    assert reason_of(patch(good, PacketType.COMMAND, "psi_ref", -13.0)) == "range"
    assert decode(patch(good, PacketType.COMMAND, "stop", 1)).stop is True
    # references beyond any sane speed still decode: the robot clamps them (Flag.REFS_CLAMPED)
    assert decode(patch(good, PacketType.COMMAND, "xdot_ref", 1e6)).xdot_ref == 1e6


def test_reserved_flag_bits_are_kept():
    d = decode(patch(encode_telemetry(make_telemetry()), PacketType.TELEMETRY, "flags", 0x8003))
    assert int(d.flags) == 0x8003 and Flag.ARMED in d.flags and Flag.FALLEN in d.flags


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
    h = Health(**s.health_fields())
    assert (h.packet_rate, h.packet_loss, h.stale, h.dropped) == (90.0, s.loss, False, 2)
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
        assert wait_until(lambda: rx.stats.received >= n), "receiver did not keep up"


def test_receiver_end_to_end_with_garbage_duplicates_and_late_packets(udp):
    rng = random.Random(1)
    good = {k: make_telemetry(k) for k in range(60)}
    enc = {k: encode_telemetry(t) for k, t in good.items()}
    ref = enc[0]
    garbage = [  # (datagram, reason)
        (bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))), None),
        (ref[:100], "truncated"), (ref + b"\0", "oversized"), (b"ADAR" + ref[4:], "magic"),
        (patch(ref, PacketType.TELEMETRY, "version", 2), "version"),
        (patch(ref, PacketType.TELEMETRY, "type", 9), "type"),
        (ref[:50] + bytes([ref[50] ^ 1]) + ref[51:], "crc"),
        (patch(ref, PacketType.TELEMETRY, "xdot", math.nan), "nonfinite"),
        (patch(ref, PacketType.TELEMETRY, "V_bat", 99.0), "range"),
        (encode_command(make_command(1)), "unexpected_type"),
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


def test_receiver_goes_stale_100_ms_after_the_sender_stops(udp):
    got = Collector()
    with TelemetryReceiver(0, on_packet=got) as rx:
        assert rx.stats.stale  # nothing received yet
        for k in range(5):
            got.arrived.clear()
            udp.sendto(encode_telemetry(make_telemetry(k)), ("127.0.0.1", rx.port))
            assert got.arrived.wait(2.0)
            time.sleep(0.02)
        s = rx.stats
        t_last = got.packets[-1][1]
        assert not s.stale and s.age_s < 0.1 and s.rate_hz == 5.0
        assert wait_until(lambda: rx.stats.stale, timeout=2.0, step=0.001)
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
        send_paced(udp, rx, [encode_telemetry(make_telemetry(k)) for k in range(10)])
        assert wait_until(lambda: rx.stats.callback_errors == 6)
        assert rx.alive
        send_paced(udp, rx, [encode_telemetry(make_telemetry(11))])
        assert wait_until(lambda: rx.stats.accepted == 11)
        s = rx.stats
    assert calls == list(range(10)) + [11]
    assert s.callback_errors == 6 and "RuntimeError: boom" in s.last_error


def test_receiver_survives_a_flood(udp):
    """A burst far above 10x the telemetry rate: nothing stalls, every seq is accounted for."""
    n = 2000
    data = [encode_telemetry(make_telemetry(k % 50, seq=k)) for k in range(n + 1)]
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

        assert wait_until(drained, timeout=5.0, step=0.05)
        udp.sendto(data[n], ("127.0.0.1", rx.port))
        assert wait_until(lambda: rx.stats.last_seq == n)
        elapsed = time.perf_counter() - t0
        s = rx.stats
        assert rx.alive
    assert s.accepted + s.gaps == n + 1  # each seq accepted or counted lost (kernel drops)
    assert s.accepted == count[0] == s.received and s.accepted > n // 2
    assert s.accepted / elapsed > 1000.0


def test_decode_rate_exceeds_1000_per_second():
    data = [encode_telemetry(make_telemetry(k % 50, seq=k)) for k in range(3000)]
    mon = LinkMonitor()
    t0 = time.perf_counter()
    for d in data:
        p = decode(d)
        mon.packet(p.seq, p.timestamp)
    rate = len(data) / (time.perf_counter() - t0)
    assert mon.stats().accepted == 3000
    assert rate > 1000.0, f"{rate:.0f} packets/s"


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
    udp.sendto(encode_telemetry(make_telemetry()), ("127.0.0.1", rx.port))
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
        refs, lost = rx.refs_in_force()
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
        refs, lost = rx.refs_in_force()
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
