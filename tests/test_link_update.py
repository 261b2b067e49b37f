"""Controller updates on the wire (app/link/update.py, the update and rollback packets of
app/link/protocol.py): chunks, the robot's record of a transfer, the console's senders that
resend until the telemetry acknowledges, tick by tick with made-up clocks; forged, replayed,
truncated, malformed and out-of-order chunks, each with what happens."""

from __future__ import annotations

import dataclasses
import struct

import pytest

from app.link.protocol import (
    UPDATE_CHUNK_SIZE,
    UPDATE_MAX_CHUNKS,
    RollbackRequest,
    Telemetry,
    UpdateState,
    decode,
    encode_rollback,
    encode_update,
    field_offsets,
)
from app.link.update import (
    RESEND_S,
    STALL_S,
    TIMEOUT_S,
    RollbackSender,
    UpdateRecord,
    UpdateSender,
    split,
)
from controllers.onboard import update_id
from tests.linkkit import KEY, OTHER_KEY, UPD, established, make_command, make_telemetry, reseal

BLOB = bytes(range(256)) * 13 + b"tail"  # 3332 bytes: 4 chunks


def telemetry(record: UpdateRecord, **kw) -> Telemetry:
    """The robot's telemetry carrying ``record``'s fields."""
    return make_telemetry(1, **{**record.fields(), **kw})


# ---------------------------------------------------------------------------- chunks
def test_split_cuts_a_blob_into_numbered_padded_chunks():
    chunks = split(BLOB, 7)
    assert [c.index for c in chunks] == [0, 1, 2, 3] and {c.count for c in chunks} == {4}
    assert {c.total for c in chunks} == {len(BLOB)} and {c.transfer for c in chunks} == {7}
    assert {c.update_id for c in chunks} == {update_id(BLOB)}
    assert b"".join(c.data for c in chunks) == BLOB
    assert len(chunks[-1].data) == len(BLOB) - 3 * UPDATE_CHUNK_SIZE
    d = encode_update(chunks[-1], session=1, challenge=2)
    off = field_offsets(UPD)["data"][0]
    assert d[off + len(chunks[-1].data):off + UPDATE_CHUNK_SIZE] == bytes(
        UPDATE_CHUNK_SIZE - len(chunks[-1].data))  # zero-padded on the wire
    assert decode(d) == dataclasses.replace(chunks[-1])  # trimmed at the blob's end again
    assert len(split(b"x", 1)) == 1 and len(split(bytes(UPDATE_CHUNK_SIZE * 16), 1)) == 16
    with pytest.raises(ValueError, match="1 .. 16384 bytes"):
        split(bytes(UPDATE_CHUNK_SIZE * UPDATE_MAX_CHUNKS + 1), 1)
    with pytest.raises(ValueError, match="1 .. 16384 bytes"):
        split(b"", 1)
    with pytest.raises(ValueError, match="transfer number"):
        split(BLOB, 0)


@pytest.mark.parametrize("field, value", [
    ("index", 4), ("count", 17), ("count", 0), ("total", 5000), ("total", 0),
    ("update_id", 0), ("transfer", 0)])
def test_a_chunk_with_inconsistent_fields_is_range(field, value):
    """Sealed correctly but meaningless: the decoder refuses it as ``range`` before it
    reaches the robot's record (index beyond its count, a count beyond 16, a length that does
    not make its count, the built-in controller's id 0, transfer 0)."""
    c = split(BLOB, 3)[2]
    d = encode_update(c, session=1, challenge=2)
    off, size = field_offsets(UPD)[field]
    fmt = {1: "B", 2: "H", 4: "I", 8: "Q"}[size]
    bad = reseal(d[:off] + struct.pack("<" + fmt, value) + d[off + size:])
    from tests.linkkit import reason_of
    assert reason_of(bad) == "range"


def test_nonzero_padding_after_the_blobs_end_is_range():
    c = split(BLOB, 3)[3]
    d = bytearray(encode_update(c, session=1, challenge=2))
    d[field_offsets(UPD)["data"][0] + UPDATE_CHUNK_SIZE - 1] = 1
    from tests.linkkit import reason_of
    assert reason_of(reseal(bytes(d))) == "range"


def test_chunks_over_the_keyed_link_forged_truncated_replayed_and_reordered():
    """What the robot's endpoint makes of each (the console's commands and chunks share one
    sequence space): a chunk with one bit changed or sealed with another key is ``bad_tag``,
    one cut short ``truncated``, a replay ``duplicate`` (``stale`` once older than 0.3 s), a
    chunk overtaken by a later command of the stream ``out_of_order`` (the sender resends it:
    the robot's record takes chunks in any index order, tested below)."""
    e = established()
    chunks = split(BLOB, 5)

    def seal(p):
        d = e.console.seal(dataclasses.replace(p, seq=e.cseq))
        e.cseq += 1
        return d

    first = seal(chunks[0])
    assert e.to_robot(first) == "accept"
    flipped = bytearray(seal(chunks[1]))
    flipped[100] ^= 4
    assert e.to_robot(bytes(flipped)) == "bad_tag"
    assert e.to_robot(encode_update(chunks[1], session=e.console.my_session, challenge=1,
                                    echo=e.console.peer_challenge, key=OTHER_KEY)) == "bad_tag"
    assert e.to_robot(seal(chunks[1])[:-1]) == "truncated"
    assert e.to_robot(first) == "duplicate"
    late = seal(chunks[2])
    assert e.to_robot(e.console.seal(make_command(1, seq=e.cseq))) == "accept"
    e.cseq += 1
    assert e.to_robot(late) == "out_of_order"
    assert e.to_robot(seal(chunks[2])) == "accept"  # resent: a new sequence number
    held = seal(RollbackRequest(update_id(BLOB), 9))
    e.advance(0.5)  # held back 0.5 s on the way
    e.to_console(e.tel())
    assert e.to_robot(first) == "stale" and e.to_robot(held) == "stale"
    assert e.to_robot(seal(RollbackRequest(update_id(BLOB), 9))) == "accept"  # a fresh one
    assert e.robot.open(encode_rollback(RollbackRequest(1, 9), key=KEY)).reason == "range"


# ---------------------------------------------------------------------------- the robot's record
def test_the_record_reassembles_chunks_in_any_order_once():
    r = UpdateRecord()
    chunks = split(BLOB, 11)
    assert r.fields() == {"update_id": 0, "update_transfer": 0, "update_state": UpdateState.NONE,
                          "update_reason": "none", "update_chunks": 0}
    assert r.chunk(chunks[2], 1.0) is None and r.chunks == 0b0100
    assert r.state is UpdateState.RECEIVING and r.transfer == 11
    assert r.chunk(chunks[2], 1.0) is None  # a repeat: nothing new
    assert r.chunk(chunks[0], 1.0) is None and r.chunk(chunks[3], 1.0) is None
    assert r.chunks == 0b1101
    assert r.chunk(chunks[1], 1.1) == BLOB  # complete: handed over once
    r.in_force()
    assert r.chunk(chunks[1], 1.2) is None and r.state is UpdateState.IN_FORCE  # a resend
    assert r.fields()["update_chunks"] == 0b1111


def test_another_transfer_abandons_the_one_being_received():
    r = UpdateRecord()
    a, b = split(BLOB, 1), split(BLOB[::-1], 2)
    r.chunk(a[0], 0.0)
    r.chunk(b[3], 0.1)
    assert (r.update_id, r.transfer, r.chunks) == (update_id(BLOB[::-1]), 2, 0b1000)
    for c in a[1:]:  # the abandoned transfer's chunks start it over
        assert r.chunk(c, 0.2) is None
    assert r.transfer == 1 and r.chunks == 0b1110


def test_the_same_transfer_disagreeing_on_its_size_is_refused():
    r = UpdateRecord()
    c = split(BLOB, 4)
    r.chunk(c[0], 0.0)
    r.chunk(dataclasses.replace(c[1], count=3, total=3000), 0.0)
    assert (r.state, r.reason) == (UpdateState.REFUSED, "format")


def test_a_stalled_transfer_is_abandoned_as_incomplete():
    r = UpdateRecord()
    r.chunk(split(BLOB, 4)[0], 10.0)
    r.tick(10.0 + STALL_S)
    assert r.state is UpdateState.RECEIVING
    r.tick(10.0 + STALL_S + 0.01)
    assert (r.state, r.reason) == (UpdateState.REFUSED, "incomplete")


def test_a_resent_rollback_request_is_not_acted_on_twice():
    r = UpdateRecord()
    req = RollbackRequest(77, 12)
    assert r.rollback(req)
    r.rolled_back("requested")
    assert not r.rollback(req)  # the same request again: nothing to do
    assert r.rollback(RollbackRequest(77, 13))  # a new request is new


# ---------------------------------------------------------------------------- the console's side
class FakeRobot:
    """The robot's record as the telemetry reports it."""

    def __init__(self):
        self.record = UpdateRecord()

    def deliver(self, packets, lose=()) -> bytes | None:
        blob = None
        for p in packets:
            if p.index in lose:
                continue
            got = self.record.chunk(p, 0.0)
            blob = blob or got
        return blob


def test_the_sender_resends_only_unacknowledged_chunks_every_50_ms():
    s = UpdateSender(BLOB, 21, now=100.0, label="tuned")
    robot = FakeRobot()
    first = s.due(100.0)
    assert [c.index for c in first] == [0, 1, 2, 3] and s.due(100.01) == []
    robot.deliver(first, lose={1, 3})  # two lost on the way
    s.on_telemetry(telemetry(robot.record), 100.02)
    assert s.status(100.02).chunks_acked == 2 and s.state == "pending"
    assert s.due(100.03) == [] and s.due(100.0 + RESEND_S - 0.001) == []
    again = s.due(100.0 + RESEND_S)
    assert [c.index for c in again] == [1, 3]  # only the missing ones
    assert robot.deliver(again) == BLOB
    robot.record.in_force()
    s.on_telemetry(telemetry(robot.record, swap_time=55.5), 100.08)
    st = s.status(101.0)
    assert (st.state, st.reason, st.chunks_acked, st.chunks_total) == ("in force", "", 4, 4)
    assert st.elapsed_s == pytest.approx(0.08) and st.robot_time == 55.5
    assert st.message == f"controller tuned {st.id_hex} in force on the robot"
    assert s.done and s.due(101.0) == []
    assert s.sends == 6


def test_the_sender_ignores_the_telemetry_of_other_transfers():
    s = UpdateSender(BLOB, 21, now=0.0)
    other = FakeRobot()
    other.deliver(split(BLOB, 20))  # the same content, an earlier transfer: not this one
    other.record.in_force()
    s.on_telemetry(telemetry(other.record), 0.01)
    assert s.state == "pending" and s.acked == 0


@pytest.mark.parametrize("state, reason, want", [
    (UpdateState.REFUSED, "unstable", "refused"),
    (UpdateState.ROLLED_BACK, "watchdog", "rolled back")])
def test_the_sender_reports_a_refusal_or_a_rollback(state, reason, want):
    s = UpdateSender(BLOB, 3, now=0.0)
    robot = FakeRobot()
    robot.deliver(s.due(0.0))
    robot.record.state, robot.record.reason = state, reason
    s.on_telemetry(telemetry(robot.record), 0.2)
    st = s.status(0.3)
    assert (st.state, st.reason) == (want, reason) and s.done and st.elapsed_s == 0.2
    assert reason in st.message


def test_a_link_lost_mid_update_times_out_with_one_line():
    s = UpdateSender(BLOB, 3, now=0.0, label="tuned")
    robot = FakeRobot()
    robot.deliver(s.due(0.0), lose={2})
    s.on_telemetry(telemetry(robot.record), 0.02)
    t = 0.0
    while t < TIMEOUT_S - 0.01:  # the link goes: nothing more is acknowledged
        t += 0.01
        for c in s.due(t):
            assert c.index == 2
    assert s.state == "pending"
    assert s.due(TIMEOUT_S + 0.01) == [] and s.state == "timed out"
    st = s.status(TIMEOUT_S + 1.0)
    assert st.elapsed_s == pytest.approx(TIMEOUT_S + 0.01)
    assert "\n" not in st.message and "link lost mid-update" in st.message
    assert "3 of 4 chunks" in st.message and "keeps its controller" in st.message
    robot.deliver(split(BLOB, 3))  # it arrives after all (a resend in flight): the truth wins
    robot.record.in_force()
    s.on_telemetry(telemetry(robot.record, swap_time=42.5), TIMEOUT_S + 2.0)
    st = s.status(TIMEOUT_S + 3.0)
    assert (st.state, st.robot_time) == ("in force", 42.5)
    assert st.elapsed_s == pytest.approx(TIMEOUT_S + 2.0)  # the late result's time
    assert "in force on the robot" in st.message


def test_the_rollback_sender():
    s = RollbackSender(update_id(BLOB), 30, now=0.0)
    assert s.due(0.0) == [RollbackRequest(update_id(BLOB), 30)]
    assert s.due(0.02) == [] and len(s.due(RESEND_S)) == 1
    record = UpdateRecord()
    record.rollback(s.due(2 * RESEND_S)[0])
    record.rolled_back("requested")
    s.on_telemetry(telemetry(record, timestamp=77.0), 0.2)
    st = s.status(0.3)
    assert (st.kind, st.state, st.reason, st.robot_time) == ("rollback", "rolled back",
                                                            "requested", 77.0)
    refused = RollbackSender(5, 31, now=0.0)
    record.rollback(refused.due(0.0)[0])
    record.refuse("no_previous")
    refused.on_telemetry(telemetry(record), 0.1)
    assert refused.state == "refused" and "no_previous" in refused.status(0.1).message
