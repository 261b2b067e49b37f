"""SIGTERM and SIGINT (Ctrl-C) close a recording before the process exits, so an interrupted
command leaves a file that verifies (``rerun rrd verify``; ``tests/test_recorder.py`` sends the
real signals). A SIGKILL or a power cut loses the footer and the batches in flight; such a file
still loads (``rerun rrd verify --check-footers false``)."""

from __future__ import annotations

import signal
from collections.abc import Callable, Sequence
from typing import Any


def install_signal_flush(recorder, signals: Sequence[int] = (signal.SIGTERM, signal.SIGINT)
                         ) -> Callable[[], None]:
    """Make SIGTERM and SIGINT close ``recorder`` (flush + footer) before the process exits.

    The handler closes the file (:meth:`app.record.writer.Recorder.close_on_signal`) and then
    does what the previous handler would have done: calls it if it was a Python function
    (SIGINT's default raises ``KeyboardInterrupt``), does nothing if it was ``SIG_IGN``, and
    otherwise raises ``SystemExit(128 + signum)``. If the signal interrupts a recorder method on
    the main thread, the close runs as that method returns. The resulting file passes
    ``rerun rrd verify FILE``.

    Must be called from the main thread (Python delivers signals there).

    Parameters
    ----------
    recorder : app.record.writer.Recorder
    signals : sequence of int
        The signals to handle.

    Returns
    -------
    callable
        Restores the previous handlers.
    """
    previous = {s: signal.getsignal(s) for s in signals}

    def chain(signum: int, frame: Any) -> None:
        prev = previous.get(signum)
        if callable(prev):
            prev(signum, frame)
        elif prev == signal.SIG_IGN:
            return
        else:
            raise SystemExit(128 + signum)

    def handler(signum: int, frame: Any) -> None:
        recorder.close_on_signal(signum, frame, chain)

    for s in signals:
        signal.signal(s, handler)

    def restore() -> None:
        for s, h in previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)

    return restore
