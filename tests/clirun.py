"""Running ``rada ARGS`` from a test: in this process (the default) or as a process of its own.

Starting ``rada`` costs about 1.3 s of a core (Python, numpy, scipy, numba, the model), paid
by every test that started it, often several times in one test. A command that computes and
prints (``linearize``, ``design``, ``scenario``, ``params``, ``keygen``, the one-line errors of
every command) runs through :func:`app.cli.main` here instead: the same parser, the same error
handling, the same exit code that ``sys.exit`` would get. What needs a process of its own
(signals, Ctrl-C, a port that must be freed, a server, a loop on its thread, the exit status
seen by a shell) passes ``process=True``; ``tests/test_cli.py`` checks that the two ways give
the same answer. This is the suite's one way to run the command line from a test.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


IMPORTS_SET = {"KMP_INIT_AT_FORK"}
"""What a library sets in the environment when it is first imported, not a command: joblib's
``KMP_INIT_AT_FORK`` (a workaround of Intel's OpenMP runtime)."""


def rada(*args: str, check: bool = True, timeout: float = 300,
         process: bool = False) -> subprocess.CompletedProcess:
    """``rada ARGS``: its exit code, standard output and standard error.

    In this process, ``RADA_REALTIME=0`` holds for the call, so that nothing it runs can give
    the test's own thread real-time priority, and ``sys.argv`` is ``["rada", *args]``; an
    argparse error (``SystemExit``) gives its code.
    A command run in this process that leaves its environment changed fails the test (the
    tests after it share that environment, and so do the processes they start).
    With ``check``, a non-zero exit fails the test, showing the exit code, standard output
    and standard error. ``timeout`` [s]
    bounds a process of its own (in this process the command runs to its end): one still
    running then fails the test with the stack of each of its threads; both run with
    the same working directory only when the suite runs from the project folder, as
    ``./dev test`` does, so tests pass absolute paths.
    """
    argv = [str(a) for a in args]
    if process:
        r = _run_process(argv, timeout)
    else:
        from app import cli
        out, err = io.StringIO(), io.StringIO()
        saved, saved_argv = os.environ.get("RADA_REALTIME"), sys.argv
        environ = dict(os.environ)
        os.environ["RADA_REALTIME"] = "0"
        sys.argv = ["rada", *argv]  # as the entry point sees it (a report names its command)
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                try:
                    code = cli.main(argv)
                except SystemExit as e:  # argparse's usage errors, --help
                    code = e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
        finally:
            sys.argv = saved_argv
            if saved is None:
                os.environ.pop("RADA_REALTIME", None)
            else:
                os.environ["RADA_REALTIME"] = saved
        r = subprocess.CompletedProcess(["rada", *argv], code, out.getvalue(), err.getvalue())
        # a command leaves this process's environment as it found it (the tests after it, and
        # the processes they start, share it)
        changed = sorted(k for k in set(environ) | set(os.environ)
                         if environ.get(k) != os.environ.get(k) and k not in IMPORTS_SET)
        assert not changed, f"rada {' '.join(argv)} changed the environment: {changed}"
    if check:
        assert r.returncode == 0, (f"exit {r.returncode}\nstdout:\n{r.stdout}\n"
                                   f"stderr:\n{r.stderr}")
    return r


def _start(argv: list[str], stderr) -> subprocess.Popen:
    """``python -m app.cli ARGV`` from the project folder, its standard output a pipe, with
    Python's faulthandler on (SIGABRT prints every thread's stack to its standard error)."""
    return subprocess.Popen([sys.executable, "-m", "app.cli", *map(str, argv)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=stderr, text=True,
                            env={**os.environ, "PYTHONFAULTHANDLER": "1"})


def _run_process(argv: list[str], timeout: float) -> subprocess.CompletedProcess:
    """``rada ARGV`` as a process (:func:`_start`): if it is still running after ``timeout``
    it gets SIGABRT, and the test fails showing every thread's stack (a hang says where it
    hangs)."""
    proc = _start(argv, subprocess.PIPE)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)
        try:
            out, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
        raise AssertionError(f"rada {' '.join(argv)} still running after {timeout:g} s; its "
                             f"output:\n{out[-2000:]}\nits threads:\n{err[-8000:]}") from None
    return subprocess.CompletedProcess(["rada", *argv], proc.returncode, out, err)


class OnATerminal:
    """``rada ARGV`` as a process whose standard error is a terminal (a pseudo-terminal), as a
    user at a shell runs it: its progress bar shows, so a test can wait for the progress it
    needs (:meth:`wait_for`) instead of sleeping, then press Ctrl-C (:meth:`interrupt`).

    A thread reads the terminal to its end all along (a full terminal would block the
    command's writes)."""

    def __init__(self, argv: list[str]):
        import fcntl
        import pty
        import struct
        import termios
        import threading
        master, slave = pty.openpty()
        # 120 columns: room for the bar and its postfix (a new terminal says 0 x 0)
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))
        self.proc = _start(argv, slave)
        os.close(slave)
        self._master = master
        self._text = ""
        self._changed = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while True:
            try:
                data = os.read(self._master, 4096)
            except OSError:  # EIO: the command's end of the terminal is closed
                data = b""
            with self._changed:
                if not data:
                    self._changed.notify_all()
                    return
                self._text += data.decode(errors="replace")
                self._changed.notify_all()

    @property
    def stderr(self) -> str:
        """Everything written to the terminal so far (the bar's redraws included)."""
        with self._changed:
            return self._text

    def wait_for(self, pattern: str, timeout: float = 120.0):
        """The first match of the regular expression ``pattern`` in the terminal's text;
        fails the test (showing the text) if none within ``timeout`` s or once it has ended."""
        import re
        import time
        end = time.monotonic() + timeout
        with self._changed:
            while (m := re.search(pattern, self._text)) is None:
                left = end - time.monotonic()
                if left <= 0 or not self._reader.is_alive():
                    break
                self._changed.wait(min(left, 0.5))
        if m is None:  # the command is not left running after the test
            text = self.stderr
            self.proc.kill()
            self.interrupt()
            raise AssertionError(f"no {pattern!r} on the terminal of rada "
                                 f"{' '.join(self.proc.args[3:])} within {timeout:g} s:"
                                 f"\n{text[-2000:]}")
        return m

    def interrupt(self, timeout: float = 60.0) -> subprocess.CompletedProcess:
        """Ctrl-C (SIGINT), then its exit code, standard output and terminal text."""
        try:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGINT)
            out, _ = self.proc.communicate(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.communicate()
            self._reader.join(10)
            os.close(self._master)
        return subprocess.CompletedProcess(self.proc.args, self.proc.returncode, out,
                                           self.stderr)


def start_emulator(telemetry_port: int, listen_port: int, duration: float,
                   profile: str = "reality", controller: str = "lqg",
                   *extra: str) -> subprocess.Popen:
    """``rada robot-emulator`` as a process of its own, streaming to ``telemetry_port`` and
    listening on ``listen_port`` for ``duration`` seconds, once it has said that it runs."""
    from tests.helpers import readline_within
    p = subprocess.Popen([sys.executable, "-m", "app.cli", "robot-emulator", "--telemetry-to",
                          f"127.0.0.1:{telemetry_port}", "--listen", str(listen_port),
                          "--profile", profile, "--duration", str(duration),
                          "--controller", controller, *extra], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    line = readline_within(p.stdout)
    assert "RADA robot emulator" in line, p.stderr.read() if p.poll() is not None else line
    return p


def stale_stop(stdout: str) -> bool:
    """Whether a scripted run says that teleop's stale-link stop ended its script: stopped
    before its end, by teleop's stop ("telemetry stale: teleop disabled ...") or by the step
    test's gate ("... aborted after T of 20 s: the telemetry went stale")."""
    from app.console.teleop import GATE_STALE, GATE_WHY
    return "stopped before its end (" in stdout and (
        "(telemetry stale" in stdout or GATE_WHY[GATE_STALE] in stdout)


def scripted_against_emulator(args, emulator: dict, tries: int = 3,
                              timeout: float = 300) -> subprocess.CompletedProcess:
    """``rada hardware --telemetry-port T --robot 127.0.0.1:C ARGS`` as a process of its own
    (its loop at real-time priority, as a user runs it) against a fresh emulator
    (:func:`start_emulator` with ``emulator``'s keyword arguments), its answer unchecked.

    Tried again, up to ``tries`` in all, when teleop's stale-link stop ended the script
    (:func:`stale_stop`: a machine too loaded to run the 100 Hz loops, or the shared host's
    stalls, which no priority here prevents; the run says so and exits 1, as it must; once,
    in a slow hour, two tries in a row met it); any other answer is returned at once.
    ``args`` may hold ``{try}``, replaced by the try's number (0, 1, ...)."""
    from tests.helpers import free_udp_port, retried
    r = None
    for attempt in range(tries):
        tport, cport = free_udp_port(), free_udp_port()
        emu = start_emulator(tport, cport, **emulator)
        try:
            r = rada("hardware", "--telemetry-port", str(tport), "--robot",
                     f"127.0.0.1:{cport}", *(str(a).replace("{try}", str(attempt))
                                              for a in args),
                     check=False, timeout=timeout, process=True)
        finally:
            emu.terminate()
            emu.wait(timeout=20)
        if not (r.returncode == 1 and stale_stop(r.stdout) and attempt < tries - 1):
            break
        retried(attempt + 1, tries - 1, "teleop's stale-link stop ended the script")
    return r
