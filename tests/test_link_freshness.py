"""The bounded age of protocol version 3 (app/link/auth.py), pure logic on two Endpoints and one
made-up clock: challenges redrawn every 0.1 s and remembered for 12.8 s, packets echoing a
challenge older than 0.3 s refused as ``stale`` (forgotten ones as ``stale_session``), the
recovery after a silence, new sessions, ids of 0, and the deadman rule that follows: with a key
the references are zero at most HOLD_S + a period after the console sealed its last command,
however long the network holds it back."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.link.auth import Endpoint
from app.link.protocol import (
    AGE_BOUND_S,
    CHALLENGE_MEMORY,
    CHALLENGE_PERIOD_S,
    HOLD_S,
    TELEMETRY_RATE_HZ,
    commanded_refs,
    encode_command,
)
from tests.linkkit import (
    CMD,
    KEY,
    TEL,
    Ends,
    established,
    make_command,
    make_telemetry,
    previous_challenge,
)

PERIOD = 0.01


def test_challenges_are_redrawn_every_period_on_the_endpoints_clock():
    now = [10.0]
    ep = Endpoint(CMD, KEY, clock=lambda: now[0])
    first = ep.my_challenge
    now[0] += CHALLENGE_PERIOD_S - 1e-9
    ep.tick()
    assert ep.my_challenge == first and len(ep.challenges()) == 1
    now[0] += 2e-9
    ep.tick()
    assert ep.my_challenge != first and previous_challenge(ep) == first
    assert ep.challenges() == ((first, 10.0), (ep.my_challenge, now[0]))
    now[0] += 100.0  # however long since: one draw
    ep.seal(make_telemetry(), 0)  # sealing ticks too
    assert len(ep.challenges()) == 3 and ep.drawn_at == now[0]
    for k in range(2 * CHALLENGE_MEMORY):  # the memory is a fixed ring
        ep.tick(now[0] + 0.125 * (k + 1))
    got = ep.challenges()
    assert len(got) == CHALLENGE_MEMORY and got[-1][0] == ep.my_challenge
    assert all(b[1] - a[1] == pytest.approx(0.125) for a, b in zip(got, got[1:], strict=False))
    assert len({c for c, _ in got}) == CHALLENGE_MEMORY and 0 not in {c for c, _ in got}


def run(e: Ends, seconds: float, commands: bool = True, telemetry: bool = True,
        delayed: list | None = None) -> list[tuple[str, str]]:
    """``seconds`` of 100 Hz traffic both ways on ``e``'s clock; commands the console seals go
    into ``delayed`` instead of to the robot when it is given (a man in the middle). The
    verdicts (robot's on the command, console's on the telemetry) of every period."""
    out = []
    for _ in range(round(seconds / PERIOD)):
        e.advance(PERIOD)
        c = t = "-"
        if commands:
            d = e.cmd()
            if delayed is not None:
                delayed.append(d)
            else:
                c = e.to_robot(d)
        if telemetry:
            t = e.to_console(e.tel())
        out.append((c, t))
    return out


@pytest.mark.parametrize("held_s", [0.5, 8.0])
def test_delayed_commands_are_stale_when_released_and_the_link_recovers(held_s):
    """A man in the middle holds back every command the console sends for ``held_s`` while the
    telemetry flows, then (0.4 s after the last) releases them all: every one is refused as
    stale (still remembered after 8 s: 12.8 s of challenges), none moves the robot's
    sequencer, and the next live command is accepted."""
    e = established()
    assert set(run(e, 1.0)) == {("accept", "accept")}
    newest = e.robot.sequencer.newest
    held: list[bytes] = []
    verdicts = run(e, held_s, delayed=held)
    # the console's telemetry: accepted while the robot still echoes a fresh console challenge
    assert {t for _, t in verdicts} == {"accept", "stale"}
    assert len(held) == round(held_s / PERIOD)
    run(e, 0.4, commands=False)
    released = [e.to_robot(d) for d in held]
    assert released == ["stale"] * len(held), set(released)
    assert e.robot.sequencer.newest == newest  # none of them was taken
    # the next exchange finds each other again: the console learned the robot's challenge
    # from the telemetry it refused, the robot the console's from the stale commands
    after = run(e, 0.05)
    assert after[0][0] == "accept" and set(after[1:]) == {("accept", "accept")}, after[:3]
    assert e.bound()


def test_a_command_held_back_less_than_the_bound_is_accepted():
    e = established()
    run(e, 0.5)
    d = e.cmd()
    run(e, 0.15, commands=False)  # 0.15 s on the way (and the echoed challenge a bit older)
    assert e.to_robot(d) == "accept"


def test_a_forgotten_challenge_is_stale_session():
    e = established()
    d = e.cmd()
    # the robot keeps drawing (its telemetry goes out) for longer than it remembers
    for _ in range(CHALLENGE_MEMORY + 1):
        e.advance(CHALLENGE_PERIOD_S)
        e.tel()
    assert e.to_robot(d) == "stale_session"


def test_the_age_bound_is_the_draw_time_not_the_arrival_or_the_timestamp():
    """Accepted at 0.3 s after the draw of the echoed challenge, refused just after, whatever
    the packet's own timestamp says (the sender's clock is never trusted)."""
    e = established()
    e.advance(1.0)
    e.to_console(e.tel())  # the console learns the robot's current challenge
    drawn = e.robot.drawn_at
    d_late = e.console.seal(make_command(1, seq=e.cseq, timestamp=1e9))  # a lying timestamp
    d_ok = e.console.seal(make_command(2, seq=e.cseq + 1))
    e.cseq += 2
    e.now = drawn + AGE_BOUND_S  # exactly the bound: accepted
    assert e.to_robot(d_ok) == "accept"
    e.now = drawn + AGE_BOUND_S + 1e-6
    e.robot.tick(drawn + 0.05)  # (no redraw changes what d_late echoes)
    assert e.to_robot(d_late) == "stale"


def test_both_ends_silent_for_seconds_find_each_other_within_a_round_trip():
    e = established()
    run(e, 0.5)
    e.advance(5.0)  # nothing either way: every echo is now too old at both ends
    assert e.to_robot(e.cmd()) == "stale"  # the robot learns the console's latest from it
    assert e.to_console(e.tel()) == "accept"  # ... so its telemetry is fresh for the console
    assert e.to_robot(e.cmd()) == "accept" and e.bound()


def test_a_stale_replay_teaches_nothing():
    """Only the newest packet of the peer's session teaches its challenge: replayed old ones
    do not make an end echo an old challenge."""
    e = established()
    old = [e.cmd() for _ in range(3)]
    run(e, 1.0)
    learned = e.robot.peer_challenge
    for d in old:
        assert e.to_robot(d) == "stale"
    assert e.robot.peer_challenge == learned


def test_a_new_session_echoes_a_challenge_drawn_since_the_last_one_and_within_the_bound():
    """A restarted console may echo any robot challenge drawn since the robot accepted its
    current peer and at most 0.3 s ago (the robot redraws every 0.1 s: a round trip longer
    than a period still connects); one drawn before that acceptance is stale_session."""
    e = established()
    run(e, 1.0)
    before = e.robot.my_challenge  # drawn before the next acceptance
    e.restart_console()
    assert e.to_robot(e.cmd()) == "stale_session"  # echo 0
    e.to_console(e.tel())  # the new console bootstraps: it learns the current challenge
    echoing_current = e.cmd()
    e.advance(0.25)  # a slow round trip: the robot redraws twice meanwhile
    e.tel(), e.advance(0.0)
    e.robot.tick(e.now)
    assert e.robot.my_challenge != before
    assert e.to_robot(echoing_current) == "accept"  # not current, but drawn within the bound
    other = Endpoint(TEL, KEY, clock=e.clock)  # has the key, echoes a pre-acceptance challenge
    d = encode_command(make_command(1, seq=1), session=other.my_session, challenge=5,
                       echo=before, key=KEY)
    assert e.to_robot(d) == "stale_session"
    e.restart_console()
    e.to_console(e.tel())
    late = e.cmd()
    e.advance(AGE_BOUND_S + 0.05)
    assert e.to_robot(late) == "stale"  # drawn since, but too long ago


@pytest.mark.parametrize("key", [KEY, None], ids=["keyed", "unkeyed"])
@pytest.mark.parametrize("field", ["session", "challenge"])
def test_a_session_id_or_challenge_of_zero_is_range(key, field):
    e = established(key)
    b = {"session": e.console.my_session, "challenge": e.console.my_challenge,
         "echo": e.console.peer_challenge, field: 0}
    assert e.to_robot(encode_command(make_command(1, seq=e.cseq), key=key, **b)) == "range"
    assert e.to_robot(e.cmd()) == "accept"  # nothing of the session changed


def test_without_a_key_nothing_bounds_the_age():
    """The unkeyed link's documented limit: a command held back 8 s is accepted (anyone can
    forge a fresh one anyway)."""
    e = established(key=None)
    held = e.cmd()
    run(e, 8.0, commands=False)
    assert e.to_robot(held) == "accept"


@pytest.mark.parametrize("delay_s", [0.15, 0.5, 8.0])
def test_the_deadman_holds_at_most_hold_s_after_the_console_sealed_its_last_command(delay_s):
    """Tick by tick at 100 Hz: the console drives at 0.3 m/s; from t = 1 s a man in the middle
    delays every command by ``delay_s``. With a key the robot's references are zero at most
    HOLD_S + a period after the console sealed the last command it accepted, and a delayed
    command moves the robot again only if it is fresh (0.15 s on the way: yes, within the
    bound; 0.5 s and 8 s: never). The arrival alone would have held them 0.25 s after every
    late arrival, for as long as the delay line delivers."""
    e = established()
    t0 = e.now
    state = {"cmd": None, "at": None, "drawn": None}
    line: list[tuple[float, bytes, float]] = []  # (due, datagram, sealed at)
    accepted_sealed: list[float] = []
    moving: list[tuple[float, bool]] = []
    for _ in range(int((1.0 + delay_s + 1.0) / PERIOD)):
        e.advance(PERIOD)
        d = e.console.seal(make_command(1, seq=e.cseq, xdot_ref=0.3))
        e.cseq += 1
        line.append((e.now + (delay_s if e.now - t0 >= 1.0 else 0.0), d, e.now))
        for due, dg, sealed in [x for x in line if x[0] <= e.now + 1e-9]:
            line.remove((due, dg, sealed))
            rec = e.robot.open(dg)
            if rec.accepted:
                state.update(cmd=rec.packet, at=e.now, drawn=rec.echo_drawn_at)
                accepted_sealed.append(sealed)
        e.to_console(e.tel())
        refs, lost = commanded_refs(state["cmd"], state["at"], e.now, drawn_at=state["drawn"])
        moving.append((e.now, refs[1] == 0.3))
        # the bound: never moving later than HOLD_S + a period after the last sealed command
        # the robot accepted
        if refs[1] == 0.3:
            assert e.now - accepted_sealed[-1] <= HOLD_S + PERIOD + 1e-9, (e.now, delay_s)
    before = [s for s in accepted_sealed if s - t0 < 1.0]
    late = [s for s in accepted_sealed if s - t0 >= 1.0]
    if delay_s + CHALLENGE_PERIOD_S + 2 * PERIOD < AGE_BOUND_S:
        assert len(late) >= 95  # fresh enough: the robot follows, 0.15 s behind
        return
    stopped = next(t for t, m in moving if t > before[-1] and not m)
    assert stopped - before[-1] <= HOLD_S + PERIOD + 1e-9
    assert not late and not any(m for t, m in moving if t > stopped)


def test_commanded_refs_takes_the_earlier_of_the_two_deadlines():
    cmd = make_command(1, xdot_ref=0.3)
    for drawn, expires in ((None, 0.25), (0.0, 0.25), (-0.05, 0.25), (-0.2, 0.15),
                           (-0.34, 0.01)):
        for t in np.arange(0.0005, 0.4, 0.001):  # (never on a deadline itself)
            refs, lost = commanded_refs(cmd, 0.0, float(t), drawn_at=drawn)
            assert lost == (t > expires + 1e-12), (drawn, t)
    assert math.isclose(HOLD_S, 0.35) and math.isclose(AGE_BOUND_S, 0.3)


def test_the_hold_is_the_age_bound_and_five_periods():
    """A command the age bound only just lets in (its echo drawn AGE_BOUND_S before it arrived)
    holds the references for five control periods and no longer: HOLD_S exceeds the age bound
    by five periods, so no command the robot accepts is dead on arrival."""
    period = 1.0 / TELEMETRY_RATE_HZ
    cmd = make_command(1, xdot_ref=0.3)
    arrival = 10.0
    held = [not commanded_refs(cmd, arrival, arrival + (k + 0.5) * period,
                               drawn_at=arrival - AGE_BOUND_S)[1] for k in range(10)]
    assert held == [True] * 5 + [False] * 5  # (mid-period times: never on the deadline)
