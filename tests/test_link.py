"""The UDP wire protocol (app/link), version 2: layout, round trips, a decoder that trusts
nothing, the session binding and its handshake (pure logic on Endpoint objects), sequencing,
link statistics, key files, the lossy network, and the receivers and senders on real loopback
sockets.

The deterministic corpus of :func:`link_corpus` (the fuzz mutations below, as a stream of
datagrams to a robot endpoint) is shared with ``tests/test_c_link.py``, which feeds it to the C
decoder and checks it agrees with the Python one datagram by datagram.
"""

from __future__ import annotations

import hmac
import json
import math
import os
import random
import socket
import stat
import struct
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.link.auth import Endpoint, Reception
from app.link.impair import DelayLine, Impairment
from app.link.keys import KEY_FILE_MODE, read_key_file, write_key_file
from app.link.protocol import (
    COMMAND_SIZE,
    COMMAND_TAGGED_SIZE,
    DECODE_REASONS,
    DROP_REASONS,
    HEADER_SIZE,
    KEY_SIZE,
    MAGIC,
    PROTOCOL_VERSION,
    SEQ_MAX,
    SEQ_MOD,
    TAG_SIZE,
    TELEMETRY_SIZE,
    TELEMETRY_TAGGED_SIZE,
    Auth,
    CommandPacket,
    DecodeError,
    Flag,
    Header,
    PacketType,
    Telemetry,
    commanded_refs,
    decode,
    decode_frame,
    encode_command,
    encode_telemetry,
    field_offsets,
    header_table,
    layout_table,
    packet_fields,
    packet_size,
)
from app.link.sockets import (
    CommandReceiver,
    CommandSender,
    TelemetryReceiver,
    TelemetrySender,
    parse_hostport,
)
from app.link.stats import LinkMonitor, LinkStats, Sequencer, Verdict
from app.snapshot import Health
from controllers import registry
from controllers.closed_loop import Sample
from rada_model.names import INPUT_NAMES, MOTOR_NAMES, OUTPUT_NAMES, REF_NAMES

ROOT = Path(__file__).resolve().parent.parent
FAST = settings(max_examples=150, deadline=None)
TAU = 4 * math.pi  # the angle limit
KEY = bytes(range(KEY_SIZE))
OTHER_KEY = bytes(range(1, KEY_SIZE + 1))
TEL, CMD = PacketType.TELEMETRY, PacketType.COMMAND
U64 = 2**64 - 1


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


def reseal(data: bytes, key: bytes | None = None) -> bytes:
    """The datagram with its trailer recomputed: a CRC without a key, a tag with one (so a test
    reaches the checks after the trailer)."""
    if key is None:
        body = data[:-4]
        return body + struct.pack("<I", zlib.crc32(body))
    body = data[:-TAG_SIZE]
    return body + hmac.new(key, body, "sha256").digest()[:TAG_SIZE]


def patch(data: bytes, ptype: PacketType, name: str, value, seal: bool = True,
          key: bytes | None = None) -> bytes:
    """The datagram with field ``name`` overwritten with ``value`` (its own wire type)."""
    auth = Auth.TAG if key is not None else Auth.CRC
    code = dict((f[0], f[1]) for f in packet_fields(ptype, auth))[name]
    off, size = field_offsets(ptype, auth)[name]
    out = data[:off] + struct.pack("<" + code, value) + data[off + size:]
    return reseal(out, key) if seal else out


def reason_of(data, key: bytes | None = None, expects: PacketType | None = None) -> str:
    with pytest.raises(DecodeError) as ei:
        decode_frame(data, key, expects)
    assert ei.value.reason in DECODE_REASONS
    return ei.value.reason


def wait_until(pred, timeout: float = 5.0, step: float = 0.002) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return pred()


def splitmix64(seed: int):
    """A SplitMix64 generator as a ``random64`` for an :class:`Endpoint`: the same draws as the
    C library's ``rada_link_init_seeded(link, key, len, seed)``."""
    state = seed & U64

    def draw() -> int:
        nonlocal state
        state = (state + 0x9E3779B97F4A7C15) & U64
        z = state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & U64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & U64
        return z ^ (z >> 31)

    return draw


def v1_datagram(ptype: PacketType, seq: int = 1) -> bytes:
    """A valid protocol-version-1 datagram (20-byte header, same payload, CRC32)."""
    if ptype is TEL:
        payload = encode_telemetry(make_telemetry(seq))[HEADER_SIZE:-4]
        ts = make_telemetry(seq).timestamp
    else:
        payload = encode_command(make_command(seq))[HEADER_SIZE:-4]
        ts = make_command(seq).timestamp
    body = struct.pack("<4sHHId", MAGIC, 1, ptype, seq, ts) + payload
    return body + struct.pack("<I", zlib.crc32(body))


def seq_of(datagram: bytes) -> int:
    return struct.unpack_from("<I", datagram, 8)[0]


def session_of(datagram: bytes) -> int:
    return struct.unpack_from("<Q", datagram, 20)[0]


# ---------------------------------------------------------------------------- strategies
finite = st.floats(allow_nan=False, allow_infinity=False)
angle = st.floats(-TAU, TAU)
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
volt = st.floats(0.0, 60.0, width=32)
uint32 = st.integers(0, SEQ_MAX)
uint64 = st.integers(0, U64)
keys = st.sampled_from([None, KEY])


def vec(elem, n):
    return st.lists(elem, min_size=n, max_size=n)


telemetry_st = st.builds(
    Telemetry,
    y=st.tuples(angle, angle, angle, finite, finite), positions=vec(finite, 2),
    U=vec(finite, 5), motors=vec(f32, 8), refs=st.tuples(angle, angle, angle, finite, finite),
    batteries=vec(volt, 2),
    controller=st.sampled_from((registry.NO_CONTROLLER,) + registry.names()),
    flags=st.integers(0, 0xFFFF), last_command_seq=uint32, seq=uint32, timestamp=finite)
command_st = st.builds(CommandPacket, psi_ref=angle, xdot_ref=finite, ydot_ref=finite,
                       stop=st.booleans(), heartbeat=uint32, seq=uint32, timestamp=finite)


def _encode(packet, key=None, session=0, challenge=0, echo=0) -> bytes:
    enc = encode_telemetry if isinstance(packet, Telemetry) else encode_command
    return enc(packet, session=session, challenge=challenge, echo=echo, key=key)


# (key, datagram): valid datagrams of either type and trailer, any session binding
framed_st = st.builds(lambda k, p, s, c, e: (k, _encode(p, k, s, c, e)), keys,
                      st.one_of(telemetry_st, command_st), uint64, uint64, uint64)


# ---------------------------------------------------------------------------- layout
def test_sizes_and_header_bytes():
    assert (HEADER_SIZE, TELEMETRY_SIZE, TELEMETRY_TAGGED_SIZE, COMMAND_SIZE,
            COMMAND_TAGGED_SIZE) == (44, 231, 243, 77, 89)
    assert [packet_size(t, a) for t in (TEL, CMD) for a in Auth] == [231, 243, 77, 89]
    t = make_telemetry(7)
    b = encode_telemetry(t, session=11, challenge=12, echo=13)
    assert len(b) == 231 and b[:4] == b"RADA"
    assert struct.unpack_from("<HBBIdQQQ", b, 4) == (2, 1, 0, 7, t.timestamp, 11, 12, 13)
    assert struct.unpack_from("<I", b, 227)[0] == zlib.crc32(b[:227])
    bk = encode_telemetry(t, session=11, challenge=12, echo=13, key=KEY)
    assert len(bk) == 243 and bk[7] == 1 and bk[:4] + bk[8:227] == b[:4] + b[8:227]
    assert bk[227:] == hmac.new(KEY, bk[:227], "sha256").digest()[:16]
    c = encode_command(make_command(3), session=U64, challenge=1, echo=2**63)
    assert len(c) == 77
    assert struct.unpack_from("<4sHBBIdQQQ", c, 0) == (b"RADA", 2, 2, 0, 3, 50.15, U64, 1, 2**63)
    assert struct.unpack_from("<dddBI", c, 44) == (0.1 * 3, 0.35, -0.2, 0, 3)
    ck = encode_command(make_command(3), key=KEY)
    assert len(ck) == 89 and ck[73:] == hmac.new(KEY, ck[:73], "sha256").digest()[:16]
    with pytest.raises(ValueError, match="cannot encode command"):
        encode_command(make_command(), session=-1)
    with pytest.raises(ValueError, match="key must be non-empty bytes"):
        encode_command(make_command(), key=b"")


def test_field_offsets_are_the_documented_ones():
    tel = field_offsets(TEL)
    assert tel["type"] == (6, 1) and tel["auth"] == (7, 1) and tel["seq"] == (8, 4)
    assert tel["session"] == (20, 8) and tel["challenge"] == (28, 8) and tel["echo"] == (36, 8)
    assert tel["phi"] == (44, 8) and tel["ydot"] == (76, 8)
    assert tel["x"] == (84, 8) and tel["y"] == (92, 8)
    assert tel["u_phi"] == (100, 8) and tel["u1"] == (140, 4) and tel["uw4"] == (168, 4)
    assert tel["phi_ref"] == (172, 8) and tel["V_quad"] == (212, 4) and tel["V_bat"] == (216, 4)
    assert tel["controller"] == (220, 1) and tel["flags"] == (221, 2)
    assert tel["last_command_seq"] == (223, 4) and tel["crc32"] == (227, 4)
    assert field_offsets(TEL, Auth.TAG)["tag"] == (227, 16)
    cmd = field_offsets(CMD)
    assert cmd["psi_ref"] == (44, 8) and cmd["stop"] == (68, 1)
    assert cmd["heartbeat"] == (69, 4) and cmd["crc32"] == (73, 4)
    assert field_offsets(CMD, Auth.TAG)["tag"] == (73, 16)
    # The bytes really are there.
    t = make_telemetry(2)
    b = encode_telemetry(t)
    assert struct.unpack_from("<d", b, tel["psi"][0])[0] == t.y[2]
    assert struct.unpack_from("<f", b, tel["uw4"][0])[0] == t.motors[7]
    assert b[tel["controller"][0]] == registry.code_of("lqg") == 2
    assert struct.unpack_from("<H", b, tel["flags"][0])[0] == 0b10001


def test_doc_page_shows_the_code_layout():
    doc = (ROOT / "docs" / "telemetry.md").read_text()
    assert header_table() in doc
    assert layout_table(TEL) in doc
    assert layout_table(CMD) in doc
    assert f"| telemetry (type 1) | robot -> console | 100 Hz | {TELEMETRY_SIZE} | " \
           f"{TELEMETRY_TAGGED_SIZE} |" in doc
    assert f"| command (type 2) | console -> robot | >= 20 Hz while a driver holds the " \
           f"deadman | {COMMAND_SIZE} | {COMMAND_TAGGED_SIZE} |" in doc
    for reason in DROP_REASONS:
        assert f"| `{reason}` |" in doc, reason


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
@given(telemetry_st, keys, uint64, uint64, uint64)
def test_telemetry_round_trip_is_exact(t, key, session, challenge, echo):
    data = encode_telemetry(t, session=session, challenge=challenge, echo=echo, key=key)
    assert len(data) == (TELEMETRY_SIZE if key is None else TELEMETRY_TAGGED_SIZE)
    header, d = decode_frame(data, key)
    assert header == Header(PROTOCOL_VERSION, TEL, Auth.CRC if key is None else Auth.TAG, t.seq,
                            t.timestamp, session, challenge, echo)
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
@given(command_st, keys, uint64, uint64, uint64)
def test_command_round_trip_is_exact(c, key, session, challenge, echo):
    header, d = decode_frame(_encode(c, key, session, challenge, echo), key)
    assert isinstance(d, CommandPacket) and d == c
    assert (header.type, header.auth, header.seq, header.session, header.challenge,
            header.echo) == (CMD, Auth(key is not None), c.seq, session, challenge, echo)


# ---------------------------------------------------------------------------- decoder fuzzing
@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=300), keys, st.sampled_from([None, TEL, CMD]))
def test_arbitrary_bytes_raise_only_decode_errors(data, key, expects):
    for alias in (data, bytearray(data), memoryview(data)):  # all behave the same
        try:
            decode_frame(alias, key, expects)
        except DecodeError as e:
            assert e.reason in DECODE_REASONS


@FAST
@given(st.sampled_from(list(PacketType)), keys,
       st.binary(min_size=TELEMETRY_TAGGED_SIZE - 8, max_size=TELEMETRY_TAGGED_SIZE - 8))
def test_sealed_random_payloads_decode_or_fail_on_values(ptype, key, junk):
    """A header and trailer that pass, arbitrary bytes after them: only value checks can fail."""
    auth = Auth.CRC if key is None else Auth.TAG
    size = packet_size(ptype, auth)
    data = reseal(struct.pack("<4sHBB", MAGIC, PROTOCOL_VERSION, ptype, auth)
                  + junk[:size - 8], key)
    try:
        p = decode(data, key)
    except DecodeError as e:
        assert e.reason in ("nonfinite", "range")
    else:
        assert isinstance(p, Telemetry if ptype is TEL else CommandPacket)


def test_truncated_at_every_length():
    for key in (None, KEY):
        for data in (encode_telemetry(make_telemetry(5), key=key),
                     encode_command(make_command(5), key=key)):
            for n in range(len(data)):
                assert reason_of(data[:n], key) == "truncated", n


@FAST
@given(framed_st, st.data())
def test_truncated_valid_datagrams(framed, draw):
    key, data = framed
    n = draw.draw(st.integers(0, len(data) - 1))
    assert reason_of(data[:n], key) == "truncated"


@FAST
@given(framed_st, st.binary(min_size=1, max_size=200))
def test_extended_datagrams_are_oversized(framed, extra):
    key, data = framed
    assert reason_of(data + extra, key) == "oversized"
    t = 4 if key is None else TAG_SIZE
    assert reason_of(reseal(data[:-t] + extra + data[-t:], key), key) == "oversized"


@FAST
@given(framed_st, st.binary(min_size=4, max_size=4).filter(lambda m: m != MAGIC))
def test_corrupted_magic(framed, magic):
    key, data = framed
    assert reason_of(magic + data[4:], key) == "magic"
    assert reason_of(reseal(magic + data[4:], key), key) == "magic"


@FAST
@given(framed_st, st.integers(0, 0xFFFF).filter(lambda v: v != PROTOCOL_VERSION),
       st.booleans())
def test_wrong_version(framed, version, seal):
    key, data = framed
    bad = data[:4] + struct.pack("<H", version) + data[6:]
    assert reason_of(reseal(bad, key) if seal else bad, key) == "version"


@pytest.mark.parametrize("key", [None, KEY], ids=["unkeyed", "keyed"])
@pytest.mark.parametrize("ptype", [TEL, CMD])
def test_version_1_packets_are_dropped(key, ptype):
    old = v1_datagram(ptype)
    assert len(old) == (207 if ptype is TEL else 53)
    assert struct.unpack_from("<H", old, 4)[0] == 1
    assert reason_of(old, key) == "version"
    assert Endpoint(ptype, key).open(old).reason == "version"


@FAST
@given(framed_st, st.integers(0, 0xFF).filter(lambda v: v not in (1, 2)), st.booleans())
def test_wrong_type(framed, ptype, seal):
    key, data = framed
    bad = data[:6] + bytes([ptype]) + data[7:]
    assert reason_of(reseal(bad, key) if seal else bad, key) == "type"


@FAST
@given(framed_st, st.integers(2, 0xFF))
def test_wrong_auth_byte(framed, auth):
    key, data = framed
    assert reason_of(data[:7] + bytes([auth]) + data[8:], key) == "auth"


@FAST
@given(framed_st)
def test_the_other_type_is_unexpected_before_anything_else_is_checked(framed):
    key, data = framed
    ptype = PacketType(data[6])
    other = TEL if ptype is CMD else CMD
    assert reason_of(data, key, expects=other) == "unexpected_type"
    assert reason_of(data[:HEADER_SIZE] + b"\0", OTHER_KEY, expects=other) == "unexpected_type"
    assert decode_frame(data, key, expects=ptype).header.type is ptype


@FAST
@given(framed_st, st.data(), st.integers(1, 255))
def test_flipped_bytes_fail_the_trailer(framed, draw, xor):
    """Any byte after magic, version, type and auth (the session binding and the trailer
    included) changed: a wrong CRC without a key, a wrong tag with one."""
    key, data = framed
    i = draw.draw(st.integers(8, len(data) - 1))
    bad = bytearray(data)
    bad[i] ^= xor
    assert reason_of(bytes(bad), key) == ("crc" if key is None else "bad_tag")


@FAST
@given(framed_st, st.integers(0, 7), st.integers(1, 255))
def test_flipped_header_bytes_fail_an_earlier_check(framed, i, xor):
    key, data = framed
    bad = bytearray(data)
    bad[i] ^= xor
    assert reason_of(bytes(bad), key) in ("magic", "version", "type", "auth", "truncated",
                                          "oversized")


@FAST
@given(st.one_of(telemetry_st, command_st), uint64, uint64, uint64)
def test_the_key_decides_which_trailer_is_accepted(packet, session, challenge, echo):
    plain = _encode(packet, None, session, challenge, echo)
    tagged = _encode(packet, KEY, session, challenge, echo)
    assert reason_of(plain, KEY) == "unauthenticated"  # a keyed end refuses CRC packets
    assert reason_of(tagged, None) == "unexpected_tag"  # an unkeyed end cannot check a tag
    assert reason_of(tagged, OTHER_KEY) == "bad_tag"  # another key
    forged = bytearray(tagged)
    forged[7] = 0  # claim a CRC trailer: the length no longer fits
    assert reason_of(bytes(forged), KEY) == "oversized"
    assert decode(tagged, KEY) == decode(plain)


TELEMETRY_FLOATS = [f[0] for f in packet_fields(TEL) if f[1] in "fd"]


@pytest.mark.parametrize("name", TELEMETRY_FLOATS)
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_nonfinite_telemetry_fields(name, value):
    data = patch(encode_telemetry(make_telemetry()), TEL, name, value)
    with pytest.raises(DecodeError, match=name) as ei:
        decode(data)
    assert ei.value.reason == "nonfinite"


@pytest.mark.parametrize("key", [None, KEY], ids=["unkeyed", "keyed"])
@pytest.mark.parametrize("name", ["timestamp", "psi_ref", "xdot_ref", "ydot_ref"])
def test_nonfinite_command_fields(name, key):
    data = patch(encode_command(make_command(), key=key), CMD, name, math.nan, key=key)
    assert reason_of(data, key) == "nonfinite"
    assert reason_of(encode_command(make_command(**{name: math.inf}), key=key), key) == \
        "nonfinite"


@pytest.mark.parametrize("name, bad, ok", [
    ("phi", TAU * (1 + 1e-12), TAU), ("theta", -13.0, -TAU), ("psi", 100.0, -12.0),
    ("phi_ref", 13.0, 0.0), ("theta_ref", -20.0, 1.0), ("psi_ref", 1e9, TAU),
    ("V_quad", -0.5, 0.0), ("V_bat", 60.5, 60.0), ("V_quad", 1e6, 59.0),
    ("controller", 5, 4), ("controller", 255, 0),
])
def test_telemetry_ranges(name, bad, ok):
    good = encode_telemetry(make_telemetry())
    assert reason_of(patch(good, TEL, name, bad)) == "range"
    decode(patch(good, TEL, name, ok))  # the limit itself passes


@pytest.mark.parametrize("key", [None, KEY], ids=["unkeyed", "keyed"])
def test_command_ranges(key):
    good = encode_command(make_command(), key=key)
    assert reason_of(patch(good, CMD, "stop", 2, key=key), key) == "range"
    assert reason_of(patch(good, CMD, "psi_ref", -13.0, key=key), key) == "range"
    assert decode(patch(good, CMD, "stop", 1, key=key), key).stop is True
    # references beyond any sane speed still decode: the robot clamps them (Flag.REFS_CLAMPED)
    assert decode(patch(good, CMD, "xdot_ref", 1e6, key=key), key).xdot_ref == 1e6


def test_reserved_flag_bits_are_kept():
    d = decode(patch(encode_telemetry(make_telemetry()), TEL, "flags", 0x8003))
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


# ---------------------------------------------------------------------------- endpoints
class Ends:
    """A robot and a console :class:`Endpoint` exchanging datagrams by hand (no sockets, no
    clocks): ``tel()`` / ``cmd()`` seal the next datagram, ``to_console`` / ``to_robot``
    deliver one and return the verdict (``"accept"`` or the drop reason)."""

    def __init__(self, key: bytes | None = KEY, seed: int = 1, robot_key="same",
                 console_key="same") -> None:
        self.rng = random.Random(seed)
        self.robot_key = key if robot_key == "same" else robot_key
        self.console_key = key if console_key == "same" else console_key
        self.restart_robot()
        self.restart_console()

    def _random64(self) -> int:
        return self.rng.getrandbits(64)

    def restart_robot(self) -> None:
        self.robot = Endpoint(CMD, self.robot_key, random64=self._random64)
        self.rseq = 0

    def restart_console(self) -> None:
        self.console = Endpoint(TEL, self.console_key, random64=self._random64)
        self.cseq = 1

    def tel(self) -> bytes:
        d = self.robot.seal(make_telemetry(self.rseq % 50), self.rseq)
        self.rseq = (self.rseq + 1) % SEQ_MOD
        return d

    def cmd(self) -> bytes:
        d = self.console.seal(make_command(self.cseq % 40, seq=self.cseq))
        self.cseq = (self.cseq + 1) % SEQ_MOD
        return d

    @staticmethod
    def _verdict(rec: Reception) -> str:
        return "accept" if rec.accepted else rec.reason

    def to_console(self, d: bytes) -> str:
        return self._verdict(self.console.open(d))

    def to_robot(self, d: bytes) -> str:
        return self._verdict(self.robot.open(d))

    def bound(self) -> bool:
        """Each end's peer is the other, and each echoes a challenge the other accepts."""
        r, c = self.robot, self.console
        return ((r.peer_session, c.peer_session) == (c.my_session, r.my_session)
                and r.peer_challenge in (c.my_challenge, c.prev_challenge)
                and c.peer_challenge in (r.my_challenge, r.prev_challenge))


def established(key: bytes | None = KEY, seed: int = 1) -> Ends:
    e = Ends(key, seed)
    e.to_console(e.tel())
    e.to_robot(e.cmd())
    e.to_console(e.tel())
    assert e.bound()
    return e


def test_endpoint_draws_nonzero_ids_and_keeps_its_session():
    draws = iter([0, 0, 5, 0, 6, 7, 8, 9])
    ep = Endpoint(CMD, KEY, random64=lambda: next(draws))
    assert (ep.my_session, ep.my_challenge, ep.prev_challenge) == (5, 6, 6)
    assert (ep.peer_session, ep.peer_challenge, ep.sequencer) == (None, None, None)
    a, b = Endpoint(CMD), Endpoint(CMD)  # the system's randomness
    assert a.my_session != b.my_session and 0 not in (a.my_session, a.my_challenge)
    e = established()
    session, challenges = e.robot.my_session, [e.robot.my_challenge]
    for _ in range(5):  # every new console session redraws the robot's challenge, not its id
        e.restart_console()
        for _ in range(3):
            e.to_robot(e.cmd())
            e.to_console(e.tel())
        assert e.bound() and e.robot.my_session == session
        challenges.append(e.robot.my_challenge)
    assert len(set(challenges)) == 6 and 0 not in challenges
    with pytest.raises(ValueError, match="random64 must return a uint64"):
        Endpoint(CMD, random64=lambda: -1)
    with pytest.raises(ValueError, match="key must be non-empty bytes"):
        Endpoint(CMD, "secret")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="cannot seal a bytes"):
        ep.seal(b"RADA")  # type: ignore[arg-type]


def test_handshake_robot_first():
    e = Ends()
    for _ in range(3):  # the robot talks before the console listens: its telemetry echoes 0
        assert e.robot.seal(make_telemetry())[36:44] == bytes(8)
    assert e.to_console(e.tel()) == "stale_session"  # the console learns the robot's challenge
    assert e.console.peer_challenge == e.robot.my_challenge and e.console.peer_session is None
    first = e.robot.my_challenge
    assert e.to_robot(e.cmd()) == "accept"  # echoes it: a new peer session for the robot
    assert e.robot.peer_session == e.console.my_session and e.robot.my_challenge != first
    assert e.robot.prev_challenge == first
    assert e.to_console(e.tel()) == "accept"  # echoes the console's challenge
    assert e.bound()
    for _ in range(20):
        assert (e.to_robot(e.cmd()), e.to_console(e.tel())) == ("accept", "accept")
    assert e.bound()


def test_handshake_console_first():
    e = Ends()
    assert e.to_robot(e.cmd()) == "stale_session"  # echoes 0; the robot learns its challenge
    assert e.robot.peer_challenge == e.console.my_challenge and e.robot.peer_session is None
    assert e.to_console(e.tel()) == "accept"
    assert e.to_robot(e.cmd()) == "accept"
    assert e.to_console(e.tel()) == "accept" and e.bound()


@pytest.mark.parametrize("key", [KEY, None], ids=["keyed", "unkeyed"])
@pytest.mark.parametrize("first", ["robot", "console"])
@pytest.mark.parametrize("seed", range(5))
def test_handshake_converges_in_two_rounds_in_either_order(key, first, seed):
    e = Ends(key, seed)
    rounds = []
    for _ in range(6):
        pair = ((e.to_console(e.tel()), e.to_robot(e.cmd())) if first == "robot" else
                (e.to_robot(e.cmd()), e.to_console(e.tel())))
        rounds.append(pair)
    want_first = ("stale_session", "accept") if key else ("accept", "accept")
    assert rounds == [want_first] + [("accept", "accept")] * 5
    assert e.bound()


def test_a_robot_restart_reconnects_and_no_replay_is_accepted():
    e = established()
    old_tel = [e.tel() for _ in range(5)]
    old_cmd = [e.cmd() for _ in range(5)]
    for t, c in zip(old_tel, old_cmd):
        assert (e.to_console(t), e.to_robot(c)) == ("accept", "accept")
    learned = e.console.peer_challenge
    e.restart_robot()
    assert e.to_console(e.tel()) == "stale_session"  # the new robot echoes 0
    assert e.console.peer_challenge == learned  # no bootstrap once a peer was accepted
    assert e.to_robot(e.cmd()) == "stale_session"  # echoes the old robot's challenge; learned
    assert e.to_console(e.tel()) == "accept"  # echoes the console's: a new peer session
    assert e.to_robot(e.cmd()) == "accept"
    assert e.bound()
    # everything recorded in the old robot's session, in both directions, is refused
    for d in old_cmd:  # the console's own session, but echoing the old robot's challenges
        assert e.to_robot(d) == "stale_session"
    for d in old_tel:  # the old robot's session
        assert e.to_console(d) == "stale_session"
    assert (e.to_robot(e.cmd()), e.to_console(e.tel())) == ("accept", "accept")


def test_a_console_restart_reconnects_and_no_replay_is_accepted():
    e = established()
    old_cmd = [e.cmd() for _ in range(5)]
    old_tel = [e.tel() for _ in range(5)]
    for c, t in zip(old_cmd, old_tel):
        assert (e.to_robot(c), e.to_console(t)) == ("accept", "accept")
    e.restart_console()
    assert e.to_robot(e.cmd()) == "stale_session"  # echoes 0; the robot keeps its peer
    assert e.robot.peer_challenge != e.console.my_challenge  # no bootstrap once bound
    assert e.to_console(e.tel()) == "stale_session"  # the new console bootstraps
    assert e.to_robot(e.cmd()) == "accept"  # a new peer session: the robot redraws
    assert e.to_console(e.tel()) == "accept" and e.bound()
    for d in old_cmd:  # the old console's session: echoes a challenge no longer current
        assert e.to_robot(d) == "stale_session"
    for d in old_tel:  # the robot's session, echoing the old console's challenge
        assert e.to_console(d) == "stale_session"
    assert (e.to_robot(e.cmd()), e.to_console(e.tel())) == ("accept", "accept")


def test_replays_within_a_session_are_duplicates_or_out_of_order():
    e = established()
    sent = [e.cmd() for _ in range(100)]
    assert [e.to_robot(d) for d in sent] == ["accept"] * 100
    assert e.to_robot(sent[-1]) == "duplicate"
    assert e.to_robot(sent[-10]) == "duplicate"  # within the 64-packet window
    assert e.to_robot(sent[20]) == "out_of_order"  # beyond it
    # a long run of old, consecutive packets is never taken for a restarted sender
    assert [e.to_robot(d) for d in sent[:30]] == ["out_of_order"] * 30
    late, newer = e.cmd(), e.cmd()
    assert (e.to_robot(newer), e.to_robot(late)) == ("accept", "out_of_order")
    assert e.to_robot(late) == "duplicate"
    assert e.robot.sequencer.newest == seq_of(newer)


def test_packets_in_flight_during_the_handshake_echo_the_previous_challenge():
    e = Ends()
    assert e.to_robot(e.cmd()) == "stale_session"
    assert e.to_console(e.tel()) == "accept"  # the console knows r1 now
    in_flight = [e.cmd() for _ in range(3)]  # all echo r1
    old_tel = e.tel()  # carries r1
    r1 = e.robot.my_challenge
    assert e.to_robot(in_flight[0]) == "accept"  # new session: the robot draws r2
    assert (e.robot.prev_challenge, e.robot.my_challenge != r1) == (r1, True)
    assert [e.to_robot(d) for d in in_flight[1:]] == ["accept", "accept"]  # r1 = previous
    # another console (with the key) that learned r1 is too late: a new session must echo
    # the current challenge, not the previous one
    other = Endpoint(TEL, KEY, random64=e._random64)
    assert other.open(old_tel).reason == "stale_session" and other.peer_challenge == r1
    assert e.robot.open(other.seal(make_command(1, seq=1))).reason == "stale_session"
    assert e.robot.peer_session == e.console.my_session


def test_forged_and_modified_packets_are_bad_tags():
    e = established()
    good = e.cmd()
    state = (e.robot.peer_session, e.robot.peer_challenge, e.robot.my_challenge,
             e.robot.prev_challenge, e.robot.sequencer.newest)
    for i in range(8, len(good)):  # every byte after magic, version, type, auth
        bad = bytearray(good)
        bad[i] ^= 0x01
        assert e.to_robot(bytes(bad)) == "bad_tag", i
    # an attacker sees the robot's challenge on the wire; without the key it cannot use it
    forged = CommandPacket(0.0, 2.0, 0.0, seq=1, timestamp=0.0)
    binding = dict(session=1234, challenge=1, echo=e.robot.my_challenge)
    assert e.to_robot(encode_command(forged, **binding)) == "unauthenticated"
    assert e.to_robot(encode_command(forged, key=OTHER_KEY, **binding)) == "bad_tag"
    plain = encode_command(forged, **binding)
    assert e.to_robot(plain[:7] + b"\x01" + plain[8:-4] + bytes(16)) == "bad_tag"  # a guess
    assert (e.robot.peer_session, e.robot.peer_challenge, e.robot.my_challenge,
            e.robot.prev_challenge, e.robot.sequencer.newest) == state
    assert e.to_robot(good) == "accept"


def test_a_missing_key_on_one_side_is_refused_both_ways():
    e = Ends(robot_key=KEY, console_key=None)
    for _ in range(5):
        assert e.to_robot(e.cmd()) == "unauthenticated"
        assert e.to_console(e.tel()) == "unexpected_tag"
    assert e.robot.peer_session is None and e.console.peer_session is None
    e = Ends(robot_key=None, console_key=KEY)
    assert (e.to_robot(e.cmd()), e.to_console(e.tel())) == ("unexpected_tag", "unauthenticated")


def test_bootstrap_learns_only_until_a_peer_is_accepted():
    e = Ends()
    intruder = Endpoint(TEL, KEY, random64=e._random64)  # has the key, wrong challenge
    assert e.robot.open(intruder.seal(make_command(0))).reason == "stale_session"
    assert e.robot.peer_challenge == intruder.my_challenge  # learned: answer whoever is there
    assert e.to_robot(e.cmd()) == "stale_session"
    assert e.robot.peer_challenge == e.console.my_challenge  # the latest one wins
    assert e.to_console(e.tel()) == "accept"
    assert e.to_robot(e.cmd()) == "accept"
    assert e.robot.open(intruder.seal(make_command(1, seq=1))).reason == "stale_session"
    assert e.robot.peer_challenge == e.console.my_challenge  # bound: nothing learned


def test_unkeyed_endpoints_take_a_new_session_id_as_a_restart():
    e = established(key=None)
    for _ in range(5000):
        e.cmd()
    assert e.to_robot(e.cmd()) == "accept"  # seq ~5000
    e.restart_console()  # seq back to 1, a new session id
    assert e.to_robot(e.cmd()) == "accept"  # at once: a fresh sequencer, no resync needed
    d = e.cmd()
    assert (e.to_robot(d), e.to_robot(d)) == ("accept", "duplicate")
    # no echo rule without a key: anyone can forge anything anyway
    c = encode_command(make_command(9, seq=e.cseq), session=e.console.my_session, challenge=3,
                       echo=12345)
    assert e.to_robot(c) == "accept"
    assert e.to_robot(encode_command(make_command(), key=KEY)) == "unexpected_tag"


ACTIONS = ("tel", "cmd", "tel", "cmd", "lose_tel", "lose_cmd", "replay", "replay", "reflect",
           "restart_robot", "restart_console")


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(ACTIONS), st.integers(0, 10**6)), max_size=60),
       st.integers(0, 2**32))
def test_no_datagram_is_accepted_twice_or_after_its_session_was_replaced(actions, seed):
    """Random traffic, losses, replays of anything recorded, reflections and restarts of
    either end: no datagram is accepted twice, none from a peer session its receiver has
    replaced; a few clean rounds always reconnect."""
    e = Ends(seed=seed)
    recorded: list[tuple[str, bytes]] = []
    accepted: set[bytes] = set()
    replaced = {"robot": set(), "console": set()}  # peer sessions each receiver moved on from

    def deliver(to: str, d: bytes) -> str:
        ep = e.robot if to == "robot" else e.console
        before = ep.peer_session
        rec = ep.open(d)
        if rec.accepted:
            assert d not in accepted, "a datagram accepted twice"
            assert session_of(d) not in replaced[to], "a replaced session accepted"
            accepted.add(d)
            if rec.new_session and before is not None:
                replaced[to].add(before)
        return "accept" if rec.accepted else rec.reason

    for action, r in actions:
        if action in ("tel", "lose_tel"):
            d = e.tel()
            recorded.append(("console", d))
            if action == "tel":
                deliver("console", d)
        elif action in ("cmd", "lose_cmd"):
            d = e.cmd()
            recorded.append(("robot", d))
            if action == "cmd":
                deliver("robot", d)
        elif action == "replay" and recorded:
            deliver(*recorded[r % len(recorded)])
        elif action == "reflect" and recorded:
            to, d = recorded[r % len(recorded)]
            assert deliver("robot" if to == "console" else "console", d) == "unexpected_type"
        elif action == "restart_robot":
            e.restart_robot()
        elif action == "restart_console":
            e.restart_console()
    verdicts = [(deliver("robot", e.cmd()), deliver("console", e.tel())) for _ in range(4)]
    assert verdicts[2:] == [("accept", "accept")] * 2, verdicts
    assert e.bound()
# ---------------------------------------------------------------------------- the corpus
CORPUS_KEY = bytes(range(0xA0, 0xA0 + KEY_SIZE))
GARBAGE = "garbage"
"""Intent of random bytes: any drop reason."""
HEADER_REASONS = ("magic", "version", "type", "unexpected_type", "auth", "truncated",
                  "oversized")
_OPS = (["good"] * 30 + ["truncate", "extend", "bitflip", "header_flip", "random",
                         "random_header", "sealed_junk", "version", "v1", "auth", "nonfinite",
                         "range",
                         "wrong_key", "untagged", "telemetry", "replay_recent", "replay_recent",
                         "replay_run", "reorder", "replay_old", "replay_old"] * 2
        + ["restart_console", "restart_robot"])


def link_corpus(seed: int, key: bytes | None, n: int = 600) -> list[tuple]:
    """A deterministic stream of datagrams to a robot's endpoint, from a console that talks to
    it, with the mutations of the fuzz tests above, replays, reordering and restarts.

    Entries are ``("init", robot_seed)``, a (re)started robot (an ``Endpoint(COMMAND, key,
    random64=splitmix64(robot_seed))``, the C ``rada_link_init_seeded(link, key, 32,
    robot_seed)``), or ``("dgram", datagram, intent)`` with ``intent`` ``None`` (accepted), a
    drop reason, a tuple of the reasons allowed, or :data:`GARBAGE` (any drop). The intents are
    worked out from the mutations, not from a decoder. The console learns the robot's
    challenges from the telemetry of a Python robot that receives the same datagrams.
    """
    rng = random.Random(seed)
    keyed = key is not None
    out: list[tuple] = []
    s = {"cseq": 0, "rseq": 0, "peer": None}
    history: list[bytes] = []  # accepted commands of the current console session and robot
    old: list[bytes] = []  # accepted commands of replaced sessions
    ends: dict[str, Endpoint] = {}

    def feed(d: bytes, intent) -> None:
        out.append(("dgram", d, intent))
        ends["robot"].open(d)  # the robot whose telemetry teaches the console its challenges
        if intent is None:
            s["peer"] = session_of(d)

    def telemetry() -> None:
        ends["console"].open(ends["robot"].seal(make_telemetry(s["rseq"] % 50), s["rseq"]))
        s["rseq"] = (s["rseq"] + 1) % SEQ_MOD

    def command(**kw) -> CommandPacket:
        c = make_command(s["cseq"] % 40, seq=s["cseq"], **kw)
        s["cseq"] = (s["cseq"] + 1) % SEQ_MOD
        return c

    def binding() -> dict:
        c = ends["console"]
        return dict(session=c.my_session, challenge=c.my_challenge, echo=c.peer_challenge or 0)

    def good() -> bytes:
        d = ends["console"].seal(command())
        feed(d, None)
        history.append(d)
        return d

    def start_robot() -> None:
        rs = rng.getrandbits(64)
        out.append(("init", rs))
        ends["robot"] = Endpoint(CMD, key, random64=splitmix64(rs))
        s["peer"] = None

    def start_console() -> None:
        ends["console"] = Endpoint(TEL, key, random64=lambda: rng.getrandbits(64))
        s["cseq"] = rng.choice([0, 1, SEQ_MAX - 3, rng.randrange(SEQ_MOD)])

    def console_handshake() -> None:
        if keyed:  # echoes 0 (or nothing current): refused; then it bootstraps
            feed(ends["console"].seal(command()), "stale_session")
            telemetry()
        good()  # echoes the robot's current challenge: a new peer session
        telemetry()

    start_robot()
    start_console()
    console_handshake()
    for _ in range(n):
        op = rng.choice(_OPS)
        c = ends["console"]
        if op == "good":
            good()
        elif op == "truncate":
            d = c.seal(command())
            feed(d[:rng.randrange(len(d))], "truncated")
        elif op == "extend":
            feed(c.seal(command()) + rng.randbytes(rng.randint(1, 40)), "oversized")
        elif op == "bitflip":
            d = bytearray(c.seal(command()))
            d[rng.randrange(8, len(d))] ^= 1 << rng.randrange(8)
            feed(bytes(d), "bad_tag" if keyed else "crc")
        elif op == "header_flip":
            d = bytearray(c.seal(command()))
            d[rng.randrange(8)] ^= rng.randint(1, 255)
            feed(bytes(d), HEADER_REASONS)
        elif op == "random":
            feed(rng.randbytes(rng.randrange(120)), GARBAGE)
        elif op == "random_header":
            auth = rng.randrange(2)
            size = packet_size(CMD, Auth(auth))
            d = struct.pack("<4sHBB", MAGIC, PROTOCOL_VERSION, CMD, auth)
            feed(d + rng.randbytes(size - len(d)),
                 ("bad_tag" if auth else "unauthenticated") if keyed else
                 ("unexpected_tag" if auth else "crc"))
        elif op == "sealed_junk":  # a valid, sealed header; random payload; stop byte >= 2
            d = bytearray(c.seal(command()))
            d[44:68] = rng.randbytes(24)
            d[68] = rng.randint(2, 255)
            feed(reseal(bytes(d), key), ("nonfinite", "range"))
        elif op == "version":
            v = rng.choice([0, 1, 3, 0xFFFF])
            d = c.seal(command())
            feed(reseal(d[:4] + struct.pack("<H", v) + d[6:], key), "version")
        elif op == "v1":
            feed(v1_datagram(CMD, rng.randrange(100)), "version")
        elif op == "auth":
            d = c.seal(command())
            feed(d[:7] + bytes([rng.randint(2, 255)]) + d[8:], "auth")
        elif op == "nonfinite":
            name = rng.choice(["timestamp", "psi_ref", "xdot_ref", "ydot_ref"])
            feed(c.seal(command(**{name: rng.choice([math.nan, math.inf, -math.inf])})),
                 "nonfinite")
        elif op == "range":
            if rng.random() < 0.5:
                feed(c.seal(command(psi_ref=rng.choice([13.0, -1e9]))), "range")
            else:
                feed(patch(c.seal(command()), CMD, "stop", rng.randint(2, 255), key=key),
                     "range")
        elif op == "wrong_key":
            feed(encode_command(command(), key=OTHER_KEY if keyed else KEY, **binding()),
                 "bad_tag" if keyed else "unexpected_tag")
        elif op == "untagged":
            if keyed:
                feed(encode_command(command(), **binding()), "unauthenticated")
        elif op == "telemetry":  # the robot's own telemetry reflected to its command port
            feed(ends["robot"].seal(make_telemetry(1), rng.randrange(SEQ_MOD)),
                 "unexpected_type")
        elif op == "replay_recent" and history and s["peer"] == c.my_session:
            d = history[-rng.randint(1, min(len(history), 70))]
            back = (seq_of(history[-1]) - seq_of(d)) % SEQ_MOD
            feed(d, "duplicate" if back < 64 else "out_of_order")
        elif op == "replay_run" and len(history) > 80 and s["peer"] == c.my_session:
            i = rng.randrange(len(history) - 80)
            for d in history[i:i + 10]:
                feed(d, "out_of_order")
        elif op == "reorder":
            late, d = c.seal(command()), c.seal(command())
            feed(d, None)
            feed(late, "out_of_order")
            history.append(d)
        elif op == "replay_old" and old:
            d = rng.choice(old)
            if keyed:
                feed(d, "stale_session")
            elif session_of(d) != s["peer"]:  # unkeyed: taken for a new session
                feed(d, None)
                history.clear()
        elif op == "restart_console":
            old.extend(history)
            history.clear()
            start_console()
            console_handshake()
        elif op == "restart_robot":
            if keyed:  # unkeyed, the console's session continues: those are in-session replays
                old.extend(history)
            history.clear()
            start_robot()
            if keyed:  # echoes the old robot's challenge: refused, the new robot bootstraps
                feed(ends["console"].seal(command()), "stale_session")
                telemetry()  # echoes the console's challenge: a new session for the console
            good()
            telemetry()
        if rng.random() < 0.3:
            telemetry()
    return out


def run_corpus(entries: list[tuple], key: bytes | None) -> tuple[list[Reception], Endpoint]:
    """A fresh Python robot's verdicts on a :func:`link_corpus`, and that robot."""
    robot, recs = None, []
    for entry in entries:
        if entry[0] == "init":
            robot = Endpoint(CMD, key, random64=splitmix64(entry[1]))
        else:
            recs.append(robot.open(entry[1]))
    return recs, robot


@pytest.mark.parametrize("key", [CORPUS_KEY, None], ids=["keyed", "unkeyed"])
@pytest.mark.parametrize("seed", [1, 2])
def test_the_corpus_verdicts_are_the_intended_ones(key, seed):
    entries = link_corpus(seed, key)
    assert entries == link_corpus(seed, key)  # deterministic
    recs, _ = run_corpus(entries, key)
    dgrams = [e for e in entries if e[0] == "dgram"]
    assert len(recs) == len(dgrams) > 500
    for i, ((_, d, intent), rec) in enumerate(zip(dgrams, recs)):
        if intent == GARBAGE:
            assert not rec.accepted, i
        elif isinstance(intent, tuple):
            assert rec.reason in intent, (i, rec.reason, intent)
        else:
            assert rec.reason == intent, (i, rec.reason, intent)
    seen = {rec.reason for rec in recs}
    never = {"internal"} | ({"crc", "unexpected_tag"} if key else
                            {"unauthenticated", "bad_tag", "stale_session"})
    assert seen == ({None} | set(DROP_REASONS)) - never
    assert sum(e[0] == "init" for e in entries) >= 2  # the robot restarted at least once
# ---------------------------------------------------------------------------- key files
def test_write_key_file_creates_a_private_random_key(tmp_path):
    p = write_key_file(tmp_path / "robot.key")
    data = p.read_bytes()
    assert p == tmp_path / "robot.key" and len(data) == KEY_SIZE == 32
    assert stat.S_IMODE(p.stat().st_mode) == KEY_FILE_MODE == 0o600
    assert read_key_file(p) == (data, None)
    assert write_key_file(tmp_path / "other.key").read_bytes() != data
    with pytest.raises(ValueError, match="already exists: refusing to overwrite"):
        write_key_file(p)
    assert p.read_bytes() == data  # untouched
    with pytest.raises(ValueError, match="cannot create key file"):
        write_key_file(tmp_path / "no-such-dir" / "k")


def test_read_key_file_refuses_missing_files_and_directories(tmp_path):
    with pytest.raises(ValueError, match=r"does not exist \(create one with `rada keygen"):
        read_key_file(tmp_path / "missing.key")
    with pytest.raises(ValueError, match="is a directory"):
        read_key_file(tmp_path)


def test_read_key_file_refuses_an_unreadable_file(tmp_path, monkeypatch):
    p = write_key_file(tmp_path / "k")
    if os.geteuid() == 0:  # root reads anything: make the open fail as it would for a user
        import app.link.keys as keys_module
        real_open = open

        def deny(path, *a, **kw):
            if Path(path) == p:
                raise PermissionError(13, "Permission denied")
            return real_open(path, *a, **kw)

        monkeypatch.setattr(keys_module, "open", deny, raising=False)
    else:
        p.chmod(0)
    with pytest.raises(ValueError, match="is not readable: Permission denied"):
        read_key_file(p)


@pytest.mark.parametrize("n", [0, 16, 31, 33, 64])
def test_read_key_file_refuses_a_wrong_length(tmp_path, n):
    p = tmp_path / "k"
    p.write_bytes(b"\x01" * n)
    p.chmod(0o600)
    with pytest.raises(ValueError, match=f"holds {n} bytes, a key is exactly 32 bytes"):
        read_key_file(p)


@pytest.mark.parametrize("mode, warns", [(0o600, False), (0o400, False), (0o640, True),
                                         (0o604, True), (0o660, True), (0o602, True)])
def test_read_key_file_warns_about_loose_permissions(tmp_path, mode, warns):
    p = write_key_file(tmp_path / "k")
    p.chmod(mode)
    key, warning = read_key_file(p)
    assert key == p.read_bytes()
    if warns:
        assert f"mode {mode:#o}" in warning and "group or others" in warning
        assert f"chmod 600 {p}" in warning
    else:
        assert warning is None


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
                    wait_until(lambda n=len(kept): rx.stats.received == n)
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
        assert wait_until(lambda: rx.stats.received >= n), "receiver did not keep up"


def test_receiver_end_to_end_with_garbage_duplicates_and_late_packets(udp):
    rng = random.Random(1)
    good = {k: make_telemetry(k) for k in range(60)}
    enc = {k: encode_telemetry(t) for k, t in good.items()}
    ref = enc[0]
    garbage = [  # (datagram, reason)
        (bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))), None),
        (ref[:100], "truncated"), (ref + b"\0", "oversized"), (b"ADAR" + ref[4:], "magic"),
        (patch(ref, PacketType.TELEMETRY, "version", 1), "version"),
        (patch(ref, PacketType.TELEMETRY, "type", 9), "type"),
        (ref[:50] + bytes([ref[50] ^ 1]) + ref[51:], "crc"),
        (patch(ref, PacketType.TELEMETRY, "auth", 7), "auth"),
        (encode_telemetry(make_telemetry(1), key=KEY), "unexpected_tag"),
        (v1_datagram(TEL), "version"),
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


@pytest.mark.realtime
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


@pytest.mark.realtime  # a rate on the wall clock, of a receiving thread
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


@pytest.mark.parametrize("key", [None, KEY], ids=["unkeyed", "keyed"])
def test_decode_rate_exceeds_1000_per_second(key):
    robot = Endpoint(CMD, key)
    console = Endpoint(TEL, key)
    data = [robot.seal(make_telemetry(k % 50), k) for k in range(3000)]
    console.peer_challenge = None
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
