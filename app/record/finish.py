"""A finished recording rewritten with Rerun's footer, in a process of its own, so that review
loads it fast while the session that wrote it never held the footer's manifest.

The consoles record without a footer (Rerun keeps its manifest in memory until the file
closes: the session's memory would grow for as long as it runs), and such a file has no end
marker: ``rada verify`` cannot tell it from one whose writer was killed, and viewers read it as
a stream of small chunks. When a file is finished (the session closed it, or a split set moved
on to its next part) :func:`start` runs ``python -m app.record.finish FILE`` at the lowest
priority in a session of its own: ``rerun rrd optimize --profile live`` writes a copy beside the
file (its chunks merged, about ten times fewer, and its footer), the copy is checked (closed,
the same recording, as many rows on the session's clock) and renamed over the file unless the
file changed meanwhile. The file is complete and readable all along; a failure leaves it as it
was. The recorder waits a few seconds for it (:data:`WAIT_S`: a recording of some minutes is
done by then) and otherwise leaves it to end in the background, a process that outlives the
console on purpose. Its memory is about twice the file's, hence :data:`MAX_BYTES`.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import warnings
from pathlib import Path

MAX_BYTES = 1_500_000_000
"""Files larger are left without their footer (optimizing one takes about twice its size in
memory); ``--record-split 1h`` keeps each file well below (an hour is 400-700 MB)."""
WAIT_S = 3.0
"""How long closing a recording waits for its finishing [s] before leaving it to run on."""
NICE = 19


class Finisher:
    """The finishing of one file, started by :func:`start`."""

    def __init__(self, path: str, proc: subprocess.Popen | None, note: str = "") -> None:
        self.path = path
        self.proc = proc
        self.note = note
        self._why: str | None = None

    def wait(self, timeout: float) -> bool:
        """Wait at most ``timeout`` seconds; whether it has ended."""
        if self.proc is None:
            return True
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return False
        return True

    @property
    def status(self) -> str:
        """``indexed``, ``indexing in the background (pid N)``, or why not."""
        if self.proc is None:
            return self.note
        code = self.proc.poll()
        if code is None:
            return f"indexing in the background (pid {self.proc.pid})"
        self._reap()
        if code == 0:
            return "indexed"
        return (f"left without its index: {self._why or f'exit code {code}'} (the file is "
                "readable as it is)")

    @property
    def failed(self) -> bool:
        """It ended without giving the file its footer."""
        if self.proc is not None and self.proc.poll() is not None:
            self._reap()
        return self.proc is None or self.proc.poll() not in (None, 0)

    def _reap(self) -> None:
        """The ended child's one line, read once, and its pipe closed."""
        if self._why is None and self.proc.stderr is not None:
            with contextlib.suppress(OSError, ValueError):
                self._why = " ".join(self.proc.stderr.read().split()).removeprefix("rada: ")
                self.proc.stderr.close()


def start(path: str) -> Finisher:
    """Start finishing ``path`` (see the module); never raises."""
    try:
        size = os.path.getsize(path)
    except OSError as e:
        return Finisher(path, None, f"not indexed: {e.strerror or e}")
    if size > MAX_BYTES:
        return Finisher(path, None, f"left without its index ({size / 1e9:.1f} GB: over "
                                    f"{MAX_BYTES / 1e9:.1f} GB; --record-split keeps files "
                                    "smaller)")
    root = str(Path(__file__).resolve().parent.parent.parent)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    try:
        proc = subprocess.Popen([sys.executable, "-m", "app.record.finish", path],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, start_new_session=True, env=env,
                                text=True, errors="replace")
    except OSError as e:
        return Finisher(path, None, f"not indexed: {e.strerror or e}")
    return Finisher(path, proc)


def _lowest_priority() -> None:
    """Lower this process to the lowest priority (the child does it itself: a ``preexec_fn``
    is not safe in the console's threaded process)."""
    with contextlib.suppress(OSError):
        os.nice(NICE)
    with contextlib.suppress(OSError, AttributeError):  # the console's loop keeps its cores
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))


def _rows(path: str) -> tuple[str, int]:
    """The recording id and the rows on ``sim_time`` of ``path``."""
    from rerun.chunk import RrdReader

    from app.record.schema import SIM_TIME
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = RrdReader(path)
        rid = reader.recordings()[0].recording_id
        rows = sum(c.num_rows for c in reader.stream()
                   if not c.is_static and SIM_TIME in c.timeline_names)
    return rid, rows


SETTLE_S = 0.5
"""How long a file must stay unchanged before it is finished [s]: Rerun's file sink may still
be writing its last messages just after the recorder disconnected it."""


def _settled(path: str, limit: float = 30.0) -> os.stat_result:
    """``os.stat(path)`` once it has not changed for :data:`SETTLE_S` (at most ``limit`` s)."""
    import time
    end = time.monotonic() + limit
    last = os.stat(path)
    while time.monotonic() < end:
        time.sleep(SETTLE_S)
        now = os.stat(path)
        if (now.st_size, now.st_mtime_ns) == (last.st_size, last.st_mtime_ns):
            return now
        last = now
    return last


def finish(path: str) -> str:
    """Rewrite ``path`` with its footer (see the module); returns '' or why not."""
    from app.review.viewer import rerun_executable
    from app.vendor import rerun_private as rp
    try:
        before = _settled(path)
    except OSError as e:
        return f"{path}: {e.strerror or e}"
    tmp = os.path.join(os.path.dirname(os.path.abspath(path)),
                       f".{os.path.basename(path)}.finishing-{os.getpid()}.rrd")
    try:
        if rp.scan(path).closed:
            tmp = None
            return ""  # already has its footer
        r = subprocess.run([rerun_executable(), "rrd", "optimize", "--profile", "live", path,
                            "-o", tmp], stdin=subprocess.DEVNULL, capture_output=True,
                           text=True, errors="replace")
        if r.returncode != 0 or not os.path.exists(tmp):
            return f"{path}: rerun rrd optimize failed: {r.stderr.strip()[-300:]}"
        if not rp.scan(tmp).closed:
            return f"{path}: the optimized copy has no footer"
        if _rows(tmp) != _rows(path):
            return f"{path}: the optimized copy does not hold the same rows"
        now = os.stat(path)
        if (now.st_ino, now.st_size, now.st_mtime_ns) != (before.st_ino, before.st_size,
                                                           before.st_mtime_ns):
            return f"{path}: the file changed while it was being finished"
        os.chmod(tmp, before.st_mode & 0o7777)
        os.replace(tmp, path)
        tmp = None
        return ""
    except Exception as e:  # noqa: BLE001 - never lose the file, say why
        return f"{path}: {type(e).__name__}: {e}"
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.remove(tmp)


if __name__ == "__main__":
    from app import runtime
    _lowest_priority()
    runtime.setup()
    why = finish(sys.argv[1])
    if why:
        print(f"rada: {why}", file=sys.stderr)
    sys.exit(1 if why else 0)
