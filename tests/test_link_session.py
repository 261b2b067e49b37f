"""The session binding (app/link/auth.py Endpoint), pure logic on datagrams: session ids and
challenges, the handshake in either order, restarts, replays, forgeries, and the corpus's intended
verdicts (the same corpus the C decoder is checked on)."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.link.auth import Endpoint
from app.link.protocol import DROP_REASONS, CommandPacket, encode_command
from tests.linkkit import (
    CMD,
    CORPUS_KEY,
    GARBAGE,
    KEY,
    OTHER_KEY,
    TEL,
    Ends,
    established,
    link_corpus,
    make_command,
    make_telemetry,
    previous_challenge,
    run_corpus,
    seq_of,
    session_of,
)


def test_endpoint_draws_nonzero_ids_and_keeps_its_session():
    draws = iter([0, 0, 5, 0, 6, 7, 8, 9])
    ep = Endpoint(CMD, KEY, random64=lambda: next(draws))
    assert (ep.my_session, ep.my_challenge, previous_challenge(ep)) == (5, 6, 6)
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
    assert previous_challenge(e.robot) == first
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
    for t, c in zip(old_tel, old_cmd, strict=True):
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
    for c, t in zip(old_cmd, old_tel, strict=True):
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
    assert (previous_challenge(e.robot), e.robot.my_challenge != r1) == (r1, True)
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
             previous_challenge(e.robot), e.robot.sequencer.newest)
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
            previous_challenge(e.robot), e.robot.sequencer.newest) == state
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


@pytest.mark.parametrize("key", [CORPUS_KEY, None], ids=["keyed", "unkeyed"])
@pytest.mark.parametrize("seed", [1, 2])
def test_the_corpus_verdicts_are_the_intended_ones(key, seed):
    entries = link_corpus(seed, key)
    assert entries == link_corpus(seed, key)  # deterministic
    recs, _ = run_corpus(entries, key)
    dgrams = [e for e in entries if e[0] == "dgram"]
    assert len(recs) == len(dgrams) > 500
    for i, ((_, _d, intent, _), rec) in enumerate(zip(dgrams, recs, strict=True)):
        if intent == GARBAGE:
            assert not rec.accepted, i
        elif isinstance(intent, tuple):
            assert rec.reason in intent, (i, rec.reason, intent)
        else:
            assert rec.reason == intent, (i, rec.reason, intent)
    seen = {rec.reason for rec in recs}
    never = {"internal"} | ({"crc", "unexpected_tag"} if key else
                            {"unauthenticated", "bad_tag", "stale_session", "stale"})
    assert seen == ({None} | set(DROP_REASONS)) - never
    assert sum(e[0] == "init" for e in entries) >= 2  # the robot restarted at least once
