"""``rada review``: the Rerun viewer on a recording, or on several (a split set together).

The names given may be files or the base name of a split set (``run.rrd`` when no file of that
name exists stands for ``run-0001.rrd``, ``run-0002.rrd``, ...; :mod:`app.record.sets`); the
viewer gets every file, and shows the parts of a set, which share one recording id, as one
recording.

:func:`review` runs the ``rerun`` binary itself in its own process group (the ``.venv/bin/rerun``
entry point is a Python wrapper whose child survives killing it), so Ctrl-C or SIGTERM ends the
viewer and anything it started.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from app.record.sets import missing_parts, resolve_recordings


# ---------------------------------------------------------------------------- review
def rerun_executable() -> str:
    """Path of the ``rerun`` viewer binary shipped in the wheel (not the Python wrapper).

    The ``.venv/bin/rerun`` entry point is a Python wrapper that runs this binary as a child;
    killing the wrapper leaves the child running, so :func:`review` starts the binary directly.
    """
    try:
        import rerun_cli
        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("the rerun viewer binary was not found (pip install rerun-sdk)")
    return found


def review_command(path: str | Sequence[str], web: bool = False, port: int | None = None,
                   grpc_port: int | None = None) -> list[str]:
    """The viewer command line for :func:`review` (checks the files).

    Parameters
    ----------
    path : str or sequence of str
        ``.rrd`` files, or base names of split sets (each stands for its parts).
    web : bool
        Serve the web viewer (HTTP on 127.0.0.1 only) instead of a native window.
    port : int, optional
        The web viewer's HTTP port (default 9090; 0 picks a free one).
    grpc_port : int, optional
        The port of the gRPC server the web viewer reads the file from (default 9876; 0 picks a
        free one). Tunnel both ports to reach them from another machine.

    Returns
    -------
    list of str

    Raises
    ------
    ValueError
        A name that is neither a file nor the base name of a set, an unreadable file, or a bad
        port.
    """
    names = [path] if isinstance(path, (str, os.PathLike)) else list(path)
    files = []
    for f in resolve_recordings(names):
        p = os.path.abspath(os.fspath(f))
        if not os.path.isfile(p):
            raise ValueError(f"no recording at {f}")
        try:
            with open(p, "rb") as fh:
                fh.read(4)
        except OSError as exc:
            raise ValueError(f"cannot read {f}: {exc}") from exc
        files.append(p)
    cmd = [rerun_executable(), *files]
    if web:
        for name, value in (("port", port), ("grpc_port", grpc_port)):
            if value is not None and not (0 <= int(value) <= 65535):
                raise ValueError(f"{name} must be in 0..65535, got {value}")
        cmd += ["--web-viewer", "--bind", "127.0.0.1",
                "--web-viewer-port", str(9090 if port is None else int(port)),
                "--port", str(9876 if grpc_port is None else int(grpc_port))]
    return cmd


def _end_process_group(proc: subprocess.Popen) -> None:
    for sig, wait in ((signal.SIGINT, 3.0), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
        if proc.poll() is not None:
            break
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(wait)
    with contextlib.suppress(ProcessLookupError):  # anything it left in its group
        os.killpg(proc.pid, signal.SIGKILL)


def review(path: str | Sequence[str], web: bool = False, port: int | None = None, *,
           grpc_port: int | None = None, open_browser: bool = True) -> int:
    """Open the Rerun viewer on a recording (or several) and wait until it ends.

    The native viewer runs in a window; ``web=True`` serves the web viewer on 127.0.0.1 only
    (rerun prints the URL). The viewer runs in its own process group: Ctrl-C or SIGTERM here ends
    it and everything it started (``rerun --web-viewer`` may start a browser, which is then ended
    too).

    Parameters
    ----------
    path : str or sequence of str
        The ``.rrd`` files, or base names of split sets.
    web : bool
        Serve the web viewer instead of opening a window.
    port : int, optional
        Web viewer HTTP port (default 9090, 0 = any free port).
    grpc_port : int, optional
        Web mode: the gRPC port the viewer loads the data from (default 9876, 0 = any).
    open_browser : bool
        Web mode: let rerun open a browser on the page (False sets ``BROWSER=true``).

    Returns
    -------
    int
        The viewer's exit code (130 after Ctrl-C).

    Raises
    ------
    ValueError
        Missing or unreadable file.
    """
    cmd = review_command(path, web, port, grpc_port)
    gaps = missing_parts(cmd[1:cmd.index("--web-viewer")] if web else cmd[1:])
    if gaps:
        print(f"rada review: note: parts {', '.join(map(str, gaps))} of the set are missing",
              file=sys.stderr, flush=True)
    env = dict(os.environ)
    if web and not open_browser:
        env["BROWSER"] = "true"
    on_main = threading.current_thread() is threading.main_thread()
    prev = signal.getsignal(signal.SIGTERM) if on_main else None

    def on_term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    if on_main:  # SIGTERM here ends the viewer too, like Ctrl-C
        signal.signal(signal.SIGTERM, on_term)
    proc: subprocess.Popen | None = None
    try:
        proc = subprocess.Popen(cmd, env=env, start_new_session=True)
        return proc.wait()
    except KeyboardInterrupt:
        if proc is not None:
            _end_process_group(proc)
        return 130
    finally:
        if proc is not None and proc.poll() is None:
            _end_process_group(proc)
        if on_main:
            signal.signal(signal.SIGTERM, prev if prev is not None else signal.SIG_DFL)
