"""The suite's shared helpers (``tests/helpers.py``): waiting says what it waited for, free ports
are free, a retry is reported."""

from __future__ import annotations

import socket

import pytest

from tests.helpers import Retry, free_port, free_udp_port, retried, wait_until


def test_wait_until_returns_the_first_true_value():
    values = iter([0, None, "", 7, 8])
    assert wait_until(lambda: next(values), timeout=5.0, interval=0.0) == 7


def test_wait_until_fails_saying_what_and_the_last_value():
    with pytest.raises(AssertionError, match=r"^the robot's telemetry not met within 0.05 s "
                                             r"\(last value: \[\]\)$"):
        wait_until(lambda: [], timeout=0.05, interval=0.01, what="the robot's telemetry")


@pytest.mark.parametrize("kind", [socket.SOCK_STREAM, socket.SOCK_DGRAM])
def test_a_free_port_can_be_bound(kind):
    port = free_udp_port() if kind == socket.SOCK_DGRAM else free_port()
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", port))
        assert s.getsockname()[1] == port


def test_a_retry_is_a_warning_naming_its_reason():
    with pytest.warns(Retry, match=r"^retry 1 of 2: the link went stale$"):
        retried(1, 2, "the link went stale")


def test_a_scripted_runs_stale_stop_is_told_from_its_other_ends():
    """``tests.clirun.stale_stop``, which decides whether a scripted run is tried again: the
    stale-link stop in both of teleop's wordings, and no other end."""
    from app.console.teleop import GATE_NOT_HELD, GATE_STALE, GATE_WHY
    from tests.clirun import stale_stop
    head = "RADA scripted run step-x: scripted run step-x stopped before its end ("
    assert stale_stop(head + "thesis step test on x aborted after 11.2 of 20 s: "
                      + GATE_WHY[GATE_STALE] + " (no figures))")
    assert stale_stop(head + "telemetry stale: teleop disabled until packets return)")
    assert not stale_stop(head + "thesis step test on x aborted after 3.0 of 20 s: "
                          + GATE_WHY[GATE_NOT_HELD] + " (no figures))")
    assert not stale_stop("RADA scripted run step-x: the robot reports the mast fell")
    assert not stale_stop("RADA scripted run step-x: " + GATE_WHY[GATE_STALE])  # not a stop
