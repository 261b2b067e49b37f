"""The UDP wire protocol's codec (app/link/protocol.py): layout and the documented tables, exact
round trips, and a decoder that trusts nothing (every mutation refused with its reason)."""

from __future__ import annotations

import hmac
import math
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.link.auth import Endpoint
from app.link.protocol import (
    COMMAND_SIZE,
    COMMAND_TAGGED_SIZE,
    DECODE_REASONS,
    DROP_REASONS,
    HEADER_SIZE,
    MAGIC,
    MAX_PACKET_SIZE,
    PACKET_TYPE,
    PROTOCOL_VERSION,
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
from controllers import registry
from controllers.closed_loop import Sample
from rada_model.names import INPUT_NAMES, MOTOR_NAMES, OUTPUT_NAMES, REF_NAMES
from tests.linkkit import (
    CMD,
    FAST,
    KEY,
    OTHER_KEY,
    ROLL,
    ROOT,
    TAU,
    TEL,
    U64,
    UPD,
    command_st,
    encode_any,
    framed_st,
    keys,
    make_command,
    make_telemetry,
    patch,
    reason_of,
    reseal,
    telemetry_st,
    uint64,
    v1_datagram,
    v2_datagram,
)


# ---------------------------------------------------------------------------- layout
def test_sizes_and_header_bytes():
    assert (HEADER_SIZE, TELEMETRY_SIZE, TELEMETRY_TAGGED_SIZE, COMMAND_SIZE,
            COMMAND_TAGGED_SIZE, MAX_PACKET_SIZE) == (44, 263, 275, 77, 89, 1104)
    assert [packet_size(t, a) for t in PacketType for a in Auth] == [
        263, 275, 77, 89, 1092, 1104, 60, 72]
    assert MAX_PACKET_SIZE < 1400  # one datagram of any type fits a 1500-byte Ethernet frame
    t = make_telemetry(7)
    b = encode_telemetry(t, session=11, challenge=12, echo=13)
    assert len(b) == 263 and b[:4] == b"RADA"
    assert struct.unpack_from("<HBBIdQQQ", b, 4) == (3, 1, 0, 7, t.timestamp, 11, 12, 13)
    assert struct.unpack_from("<I", b, 259)[0] == zlib.crc32(b[:259])
    bk = encode_telemetry(t, session=11, challenge=12, echo=13, key=KEY)
    assert len(bk) == 275 and bk[7] == 1 and bk[:4] + bk[8:259] == b[:4] + b[8:259]
    assert bk[259:] == hmac.new(KEY, bk[:259], "sha256").digest()[:16]
    c = encode_command(make_command(3), session=U64, challenge=1, echo=2**63)
    assert len(c) == 77
    assert struct.unpack_from("<4sHBBIdQQQ", c, 0) == (b"RADA", 3, 2, 0, 3, 50.15, U64, 1, 2**63)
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
    assert tel["last_command_seq"] == (223, 4) and tel["controller_id"] == (227, 8)
    assert tel["swap_time"] == (235, 8) and tel["update_id"] == (243, 8)
    assert tel["update_transfer"] == (251, 4) and tel["update_state"] == (255, 1)
    assert tel["update_reason"] == (256, 1) and tel["update_chunks"] == (257, 2)
    assert tel["crc32"] == (259, 4) and field_offsets(TEL, Auth.TAG)["tag"] == (259, 16)
    cmd = field_offsets(CMD)
    assert cmd["psi_ref"] == (44, 8) and cmd["stop"] == (68, 1)
    assert cmd["heartbeat"] == (69, 4) and cmd["crc32"] == (73, 4)
    assert field_offsets(CMD, Auth.TAG)["tag"] == (73, 16)
    up = field_offsets(UPD)
    assert (up["update_id"], up["transfer"], up["index"], up["count"], up["total"]) == (
        (44, 8), (52, 4), (56, 2), (58, 2), (60, 4))
    assert up["data"] == (64, 1024) and up["crc32"] == (1088, 4)
    rb = field_offsets(ROLL)
    assert rb["from_id"] == (44, 8) and rb["transfer"] == (52, 4) and rb["crc32"] == (56, 4)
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
    for ptype in PacketType:
        assert layout_table(ptype) in doc, ptype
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
    header, d = decode_frame(encode_any(c, key, session, challenge, echo), key)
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
       st.binary(min_size=MAX_PACKET_SIZE - 8, max_size=MAX_PACKET_SIZE - 8))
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
        assert PACKET_TYPE[type(p)] is ptype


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
def test_version_1_and_2_packets_are_dropped(key, ptype):
    old = v1_datagram(ptype)
    assert len(old) == (207 if ptype is TEL else 53)
    assert struct.unpack_from("<H", old, 4)[0] == 1
    assert reason_of(old, key) == "version"
    assert Endpoint(ptype, key).open(old).reason == "version"
    v2 = v2_datagram(ptype, key)
    assert len(v2) == {(TEL, None): 231, (TEL, KEY): 243, (CMD, None): 77, (CMD, KEY): 89}[
        ptype, key]
    assert reason_of(v2, key) == "version"
    assert Endpoint(ptype, key).open(v2).reason == "version"


@FAST
@given(framed_st, st.integers(0, 0xFF).filter(lambda v: v not in (1, 2, 3, 4)), st.booleans())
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
    plain = encode_any(packet, None, session, challenge, echo)
    tagged = encode_any(packet, KEY, session, challenge, echo)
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
    ("controller", registry.code_of("lqg-pendulum-openloop"), 0),  # a scenario's alone
    ("controller", max(c.code for c in registry.CONTROLLERS) + 1,
     max(c.code for c in registry.CONTROLLERS)), ("controller", 255, 0),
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
