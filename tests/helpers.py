"""What the tests share for waiting, ports, retries and design files.

* :func:`wait_until`: poll a predicate until it holds, or fail the test saying what was awaited
  and the last value seen;
* :func:`free_port`: a port nothing listens on now (TCP or UDP);
* :func:`retried`: a test that tries a timing-sensitive step again says so, as a
  :class:`Retry` warning that pytest's report shows and ``tests/conftest.py`` counts: a retry is
  a flake made visible, never hidden;
* :func:`toml_of`: an LQG weights file's text (as ``--weights`` and "Load design" read it).
"""

from __future__ import annotations

import socket
import time
import warnings
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def wait_until(predicate: Callable[[], T], timeout: float = 10.0, interval: float = 0.02,
               what: str = "the condition") -> T:
    """Call ``predicate`` every ``interval`` seconds until it returns something true; return it.

    Parameters
    ----------
    predicate : callable
        Returns a value; a true one ends the wait.
    timeout : float
        Seconds to wait at most (the predicate is called once more at the end).
    interval : float
        Seconds between calls.
    what : str
        What is awaited, for the failure message.

    Raises
    ------
    AssertionError
        ``"<what> not met within <timeout> s (last value: ...)"``.
    """
    end = time.monotonic() + timeout
    while True:
        last = predicate()
        if last:
            return last
        if time.monotonic() >= end:
            raise AssertionError(f"{what} not met within {timeout:g} s (last value: {last!r})")
        time.sleep(interval)


def readline_within(stream, timeout: float = 60.0) -> str:
    """The next line of a child's pipe; ``AssertionError`` if none comes within ``timeout``
    seconds (a child that hangs fails its test instead of stopping the run). The reading
    thread ends when the test kills the child (its pipe's end)."""
    import threading
    got: list[str] = []
    reader = threading.Thread(target=lambda: got.append(stream.readline()), daemon=True,
                              name="test-readline")
    reader.start()
    reader.join(timeout)
    if not got:
        raise AssertionError(f"the child wrote no line within {timeout:g} s")
    return got[0]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 that nothing is bound to now (``socket.SOCK_DGRAM``: a UDP port)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    """:func:`free_port` for UDP."""
    return free_port(socket.SOCK_DGRAM)


class Retry(UserWarning):
    """A test tried a step again (``tests/conftest.py`` counts these in the report)."""


def retried(attempt: int, of: int, reason: str) -> None:
    """Say that a test tries again: attempt ``attempt`` (1 for the first retry) of ``of`` more,
    because of ``reason``. Shown in pytest's warnings summary and counted at the end."""
    warnings.warn(Retry(f"retry {attempt} of {of}: {reason}"), stacklevel=2)


def toml_of(data: dict) -> str:
    """The text of an LQG weights file holding ``data`` (key: list of diagonal entries)."""
    return 'controller = "lqg"\n' + "".join(
        f"{k} = [{', '.join(repr(x) for x in v)}]\n" for k, v in data.items())
