"""``rada review``: the Rerun viewer on a recording, or several runs side by side.

The names given may be files or the base name of a split set (``run.rrd`` when no file of that
name exists stands for ``run-0001.rrd``, ``run-0002.rrd``, ...; :mod:`app.record.sets`). Every
file is checked before anything starts: one that is not a readable Rerun recording (another
kind of file, an empty or truncated one) is refused with one line. Files that share one
recording id (the parts of a set) are one run; one run is opened as it is, several are combined
into one temporary recording with each run under its own prefix and plots that overlay the runs
(:mod:`app.review.runs`), removed when the viewer ends.

Without a display (no ``DISPLAY``, ``WAYLAND_DISPLAY`` or ``WAYLAND_SOCKET`` on Linux: a lab
server, a container, an SSH session) the web viewer is served on 127.0.0.1 instead of a
window, and one line says which URL to open and which ports to tunnel. Of the viewer's own
log only its warnings and errors are shown, without colour codes (its start-up lines are not
the user's business).

:func:`review` runs the ``rerun`` binary itself in its own process group (the ``.venv/bin/rerun``
entry point is a Python wrapper whose child survives killing it), so Ctrl-C or SIGTERM ends the
viewer and anything it started. The web viewer is given the files by this process, as a client
of its gRPC server (:func:`_run_viewer` says why: it then sits idle with nobody watching).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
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


def has_display(environ: dict | None = None) -> bool:
    """Whether a native window can be opened: always off Linux and the BSDs; there, only with
    ``DISPLAY``, ``WAYLAND_DISPLAY`` or ``WAYLAND_SOCKET`` set (non-empty)."""
    env = os.environ if environ is None else environ
    if sys.platform == "darwin" or sys.platform.startswith("win"):
        return True
    return any(env.get(k) for k in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"))


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_HOSTING = re.compile(r"Hosting a web-viewer at http://\S+ - connect at (http://\S+)")


def viewer_url_line(url: str) -> str:
    """The one line ``rada review`` prints for the web viewer: the URL rerun serves, and the
    SSH tunnel of its two ports (the page's and, in its ``url=`` query, the gRPC server's)
    that reaches it from another machine."""
    from urllib.parse import parse_qs, unquote, urlsplit
    parts = urlsplit(url)
    ports = [parts.port] if parts.port else []
    for inner in parse_qs(parts.query).get("url", []):
        m = re.search(r"://[^/:]+:(\d+)", unquote(inner))
        if m:
            ports.append(int(m.group(1)))
    tunnel = " ".join(f"-L {p}:127.0.0.1:{p}" for p in ports)
    return (f"rada review: open {url} in a browser (served on 127.0.0.1 only; from another "
            f"machine tunnel the ports first: ssh {tunnel} THIS_HOST, then open the same URL)")


_LOG_LINE = re.compile(r"^\S+Z\s+(TRACE|DEBUG|INFO|WARN|ERROR)\s+(\S+?):\s?(.*)$")


def viewer_log_line(line: str) -> str | None:
    """What ``rada review`` shows of one line of the viewer's log: nothing of its ``INFO`` and
    finer lines (its start-up chatter), the others as ``rerun: LEVEL message`` without its
    colour codes and time stamp; a line that is not a log line (a panic) as it is, without
    colour codes."""
    plain = _ANSI.sub("", line).rstrip("\n")
    m = _LOG_LINE.match(plain)
    if m is None:
        return plain if plain.strip() else None
    level, _module, message = m.groups()
    if level in ("TRACE", "DEBUG", "INFO"):
        return None
    return f"rerun: {level.lower()}: {message}"


HOSTING_TARGET = "re_sdk::web_viewer"
"""The module of rerun's log whose ``INFO`` line names the web viewer's URL (``_HOSTING``)."""


def viewer_log_filter(user: str) -> str:
    """The web viewer's ``RUST_LOG`` when the user sets one: the user's filter with
    :data:`HOSTING_TARGET` at ``info`` after it (a later directive for a module wins), so that
    a filter such as ``warn`` does not hide the URL line ``rada review`` waits for. (Unset,
    rerun's own default shows ``INFO``.)"""
    return f"{user.strip().rstrip(',')},{HOSTING_TARGET}=info"


def _forward(stream, hosted: list | None = None, ready: threading.Event | None = None) -> None:
    """The viewer's stderr: print the URL line once rerun names it (and put the URL in
    ``hosted``, setting ``ready``), and its warnings and errors (:func:`viewer_log_line`)."""
    for line in stream:
        h = _HOSTING.search(_ANSI.sub("", line))
        if h:
            with contextlib.suppress(OSError, ValueError):
                print(viewer_url_line(h.group(1)), flush=True)
            if hosted is not None:
                hosted.append(h.group(1))
            if ready is not None:
                ready.set()
            continue
        shown = viewer_log_line(line)
        if shown is not None:
            with contextlib.suppress(OSError, ValueError):
                sys.stderr.write(shown + "\n")
                sys.stderr.flush()
    if ready is not None:
        ready.set()  # the viewer ended without serving


def grpc_url(viewer_url: str) -> str | None:
    """The gRPC server a web viewer's URL points at (its ``url=`` query), or None."""
    from urllib.parse import parse_qs, unquote, urlsplit
    inner = parse_qs(urlsplit(viewer_url).query).get("url", [])
    return unquote(inner[0]) if inner else None


def _push(files: Sequence[str], url: str) -> list:
    """Send the recordings ``files`` to the viewer's server at ``url`` as the Rerun SDK's
    client would: one stream per recording (its application and recording id, so the viewer
    shows the file's recording, no other), connected until the viewer ends (returned)."""
    import warnings

    import rerun as rr
    from rerun.chunk import RrdReader
    streams: dict[tuple[str, str], rr.RecordingStream] = {}
    for f in files:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader = RrdReader(f)
            store = (reader.recordings() or reader.blueprints())[0]
        key = (store.application_id, store.recording_id) if not f.endswith(".rbl") else (
            next(iter(streams)) if streams else (store.application_id, store.recording_id))
        if key not in streams:
            rec = rr.RecordingStream(key[0], recording_id=key[1], send_properties=False)
            rec.connect_grpc(url)
            streams[key] = rec
        streams[key].log_file_from_path(f)
    return list(streams.values())


def _disconnect(streams: list) -> None:
    """End the pushing streams, bounded (the viewer may be gone)."""
    def end() -> None:
        for rec in streams:
            with contextlib.suppress(Exception):
                rec.disconnect()
    worker = threading.Thread(target=end, name="rada-review-disconnect", daemon=True)
    worker.start()
    worker.join(3.0)


def review(path: str | Sequence[str], web: bool = False, port: int | None = None, *,
           grpc_port: int | None = None, open_browser: bool = True,
           labels: Sequence[str] | None = None) -> int:
    """Open the Rerun viewer on a recording (or several runs side by side); wait until it ends.

    Every file is checked first (:func:`app.review.runs.recording_id`). One run (one file, or
    the parts of a split set) is opened as it is; several are combined into one temporary
    recording (:func:`app.review.runs.combine`: each run under ``/<label>``, the runs lined up
    on the step's start when every run has one, plots that overlay the runs), removed when the
    viewer ends.

    The native viewer runs in a window; ``web=True``, or no display (:func:`has_display`),
    serves the web viewer on 127.0.0.1 only and prints one line with the URL to open and the
    ports to tunnel. The viewer runs in its own process group: Ctrl-C or SIGTERM here ends it
    and everything it started (``rerun --web-viewer`` may start a browser, which is then ended
    too), and so frees its ports.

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
        Web mode with a display: let rerun open a browser on the page (False, or no display,
        sets ``BROWSER=true``).
    labels : sequence of str, optional
        Several runs: each run's prefix, in the order of the runs (default: each file's stem).

    Returns
    -------
    int
        The viewer's exit code (130 after Ctrl-C or SIGTERM).

    Raises
    ------
    ValueError
        A missing file, one that is not a readable recording, bad labels, runs without a
        common signal, a bad port. A damaged recording is read up to (and past) the damage,
        one line saying what was lost.
    """
    names = [path] if isinstance(path, (str, os.PathLike)) else list(path)
    files = review_command(names)[1:]  # checks that each name is there
    review_command(files[:1], True, port, grpc_port)  # and the ports
    tmp = tempfile.mkdtemp(prefix="rada-review-")
    try:
        return _review(files, tmp, web, port, grpc_port, open_browser, labels)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def salvaged(files: Sequence[str], folder: str) -> list[str]:
    """``files``, each damaged one replaced by a copy in ``folder`` of what it holds up to (and
    past) the damage (``app.review.salvage``), one line on stderr saying what was lost."""
    from app.review.salvage import salvaged_copy
    out = []
    for i, f in enumerate(files):
        sub = os.path.join(folder, f"salvaged-{i}")
        os.makedirs(sub, exist_ok=True)
        copy, loss = salvaged_copy(f, sub)
        if loss.damaged:
            print(f"rada review: note: damaged recording: {loss.line()}", file=sys.stderr,
                  flush=True)
        out.append(copy)
    return out


def _review(files: list[str], tmp: str, web: bool, port, grpc_port, open_browser: bool,
            labels) -> int:
    """:func:`review` once the names are checked; ``tmp`` is removed by the caller."""
    from app.review.runs import combine, group_runs, scan_runs

    gaps = missing_parts(files)
    files = salvaged(files, tmp)
    groups = group_runs(files)  # checks that each is a readable recording
    if labels and len(groups) == 1 and len(labels) != 1:
        raise ValueError(f"{len(labels)} --label for 1 run: give one per run")
    runs, alignment = scan_runs(groups, labels) if len(groups) > 1 else (None, "")
    # Everything is checked: from here on the viewer starts.
    display = has_display()
    if not web and not display:
        print("rada review: no display (DISPLAY, WAYLAND_DISPLAY and WAYLAND_SOCKET are unset): "
              "serving the web viewer on 127.0.0.1 instead of a window", file=sys.stderr,
              flush=True)
        web = True
    if web:  # a taken port: one line before anything starts (rerun would fail after its log)
        from app.argtypes import check_listen
        for flag, value, default in (("--port", port, 9090), ("--grpc-port", grpc_port, 9876)):
            check_listen("127.0.0.1", default if value is None else int(value),
                         port_flag=flag)
    from app.review.designs import designs_blocks
    for shown in designs_blocks([(r.label, list(r.files)) for r in runs] if runs is not None
                                else [(None, files)]):  # which design ran when (/design rows)
        print(f"rada review: {shown}", file=sys.stderr, flush=True)
    if gaps:
        print(f"rada review: note: parts {', '.join(map(str, gaps))} of the set are missing",
              file=sys.stderr, flush=True)
    if runs is not None:
        combined = os.path.join(tmp, "+".join(r.label for r in runs)[:120] + ".rrd")
        print(f"rada review: {len(runs)} runs side by side "
              f"({', '.join(f'/{r.label} = {r.files[0]}' for r in runs)}), {alignment}",
              file=sys.stderr, flush=True)
        combine(runs, combined)
        files = [combined]
    else:
        files = files + with_degrees(files, tmp)
    cmd = review_command(files, web, port, grpc_port)
    pushed: list[str] = []
    if web:  # the files go to the viewer's server from here (_push), in this order (the
        pushed = list(files)  # degree blueprint last, active), not on its command line
        cmd = [cmd[0], *cmd[1 + len(files):]]
    return _run_viewer(cmd, web, open_browser and display, pushed)


def with_degrees(files: list[str], folder: str) -> list[str]:
    """The companion of one run's ``files`` with its angles in degrees and the blueprint that
    draws them (``app.review.degrees``), written in ``folder``: the files to open beside the
    run's. A run whose angles cannot be read again is opened as it is, in radians, saying so."""
    from app.review.degrees import write_blueprint, write_companion
    companion = os.path.join(folder, "degrees.rrd")
    blueprint = os.path.join(folder, "review.rbl")

    def progress(text: str) -> None:
        print(f"rada review: the angles in degrees: {text}", file=sys.stderr, flush=True) \
            if text != "100 %" else None

    try:
        info = write_companion(files, companion, progress)
        write_blueprint(blueprint, info["mode"], info["application_id"])
    except ValueError as e:
        print(f"rada review: note: the angles stay in radians ({e})", file=sys.stderr,
              flush=True)
        return []
    print(f"rada review: the angles in degrees ({info['series']} series, "
          f"{info['seconds']:.1f} s; the recording stays in radians)", file=sys.stderr,
          flush=True)
    return [companion, blueprint]


def _run_viewer(cmd: list[str], web: bool, open_browser: bool,
                files: Sequence[str] = ()) -> int:
    """Run the viewer ``cmd`` in its own process group until it ends, Ctrl-C or SIGTERM.

    The web viewer gets ``files`` from this process (:func:`_push`), over its gRPC server,
    not on its command line: once rerun 0.41's server has read a file it names, it polls the
    finished source without rest (most of a core, with no browser connected); data a client
    sends and a client still connected leave it idle."""
    env = dict(os.environ)
    if web and not open_browser:
        env["BROWSER"] = "true"
    if web and env.get("RUST_LOG", "").strip():  # its URL line is an INFO line: shown
        env["RUST_LOG"] = viewer_log_filter(env["RUST_LOG"])  # whatever the user's filter
    on_main = threading.current_thread() is threading.main_thread()
    prev = signal.getsignal(signal.SIGTERM) if on_main else None

    def on_term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    if on_main:  # SIGTERM here ends the viewer too, like Ctrl-C
        signal.signal(signal.SIGTERM, on_term)
    proc: subprocess.Popen | None = None
    reader: threading.Thread | None = None
    streams: list = []
    try:
        proc = subprocess.Popen(cmd, env=env, start_new_session=True,
                                stderr=subprocess.PIPE, text=True, errors="replace")
        hosted: list[str] = []
        ready = threading.Event()
        reader = threading.Thread(target=_forward, args=(proc.stderr, hosted, ready),
                                  name="rada-review-stderr", daemon=True)
        reader.start()
        if web and files:
            while not ready.wait(0.2) and proc.poll() is None:
                pass
            url = grpc_url(hosted[0]) if hosted else None
            if url and proc.poll() is None:
                streams = _push(files, url)
        return proc.wait()
    except KeyboardInterrupt:
        if proc is not None:
            _end_process_group(proc)
        return 130
    finally:
        if proc is not None and proc.poll() is None:
            _end_process_group(proc)
        if streams:
            _disconnect(streams)
        if reader is not None:
            reader.join(2.0)
        if on_main:
            signal.signal(signal.SIGTERM, prev if prev is not None else signal.SIG_DFL)


# ---------------------------------------------------------------------------- command line
def add_arguments(parser) -> None:
    """``FILE.rrd...``, ``--label``, ``--web``, ``--port``, ``--grpc-port``."""
    from app import argtypes
    parser.add_argument("file", metavar="FILE.rrd", nargs="+", type=argtypes.RecordingsArg(),
                        help="recordings; the base name of a split set (run.rrd, if no such "
                             "file exists) stands for its parts run-0001.rrd, run-0002.rrd, "
                             "...; several runs are shown side by side, each under its label, "
                             "lined up on the step's start when every run has one")
    parser.add_argument("--label", metavar="NAME", action="append", default=None,
                        help="a run's label and prefix (once per run, in the order of the "
                             "runs; default: each file's stem)")
    parser.add_argument("--web", action="store_true",
                        help="the web viewer on 127.0.0.1 (the default without a display); "
                             "prints the URL to open")
    parser.add_argument("--port", type=argtypes.port, default=None,
                        help="web viewer HTTP port (default 9090; 0: any free port)")
    parser.add_argument("--grpc-port", type=argtypes.port, default=None,
                        help="web viewer: the gRPC port it loads the data from (default 9876; "
                             "0: any free port); tunnel both ports to view from another "
                             "machine")


def run(args) -> int:
    """Run ``rada review``: the viewer until it ends; returns its exit code (a file refused
    before anything starts: ``UsageError``, one line, exit 2)."""
    from app.argtypes import UsageError
    try:
        return int(review(args.file, web=args.web, port=args.port, grpc_port=args.grpc_port,
                          labels=args.label) or 0)
    except ValueError as e:
        raise UsageError(f"rada review: {' '.join(str(e).split())}") from None
