"""How long Rerun's web viewer takes to receive a recording, in headless Chromium.

    .venv/bin/python bench/review_load.py RUN.rrd [OTHER.rrd ...] [--timeout S] [--review]

For each file: ``rerun FILE --web-viewer`` on free ports (the viewer reading the file itself;
``rada review --web`` instead starts the viewer empty and sends it the file over its gRPC server,
``app.review.viewer._push``, which this does not measure), a headless Chromium page on its URL, and
the bytes the viewer's gRPC server has sent that the page has acknowledged (``ss -tin``'s
``bytes_acked`` of the server's connections), polled every 0.5 s from the page's navigation until
they have not grown for QUIET_S (30 s) (or ``--timeout``). The figure is the time to 99 % of the
final count: the recording is then in the page (its wasm ingests as it reads, the socket's window
holds back what it has not taken). What the page draws meanwhile is not
measured (its software rendering of the viewer takes 5-40 s a frame here). Each file is measured
after the previous, in one process; a ratio of two files (say one optimised with ``rerun rrd
optimize``, fewer and larger chunks), or with ``--review`` of the two ways of serving one file
(``rerun`` reading it, ``rada review --web`` sending it and its companion in degrees), is the
comparison this is for; the seconds until the viewer's page answers (``rada review`` writes the
companion first) are printed beside.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app.review.viewer import rerun_executable
from bench import browser as br

QUIET_S = 30.0
"""No growth this long: the page has it all [s]."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def acked(port: int) -> int:
    """Bytes acknowledged on every connection from local ``port``."""
    out = subprocess.run(["ss", "-tinH", f"sport = :{port}"], capture_output=True,
                         text=True).stdout
    return sum(int(m) for m in re.findall(r"bytes_acked:(\d+)", out))


def start_viewer(path: str, review: bool, http: int, grpc: int) -> tuple[subprocess.Popen, float]:
    """The viewer serving ``path`` on ``http`` and ``grpc``, once its page answers: ``rerun
    FILE --web-viewer``, or with ``review`` ``rada review FILE --web`` (which first writes the
    degrees companion, then starts the viewer empty and sends it the files); and the seconds
    from the start to its page answering."""
    t0 = time.monotonic()
    if review:
        env = {k: v for k, v in os.environ.items()
               if k not in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")}
        cmd = [sys.executable, "-m", "app.cli", "review", path, "--web", "--port", str(http),
               "--grpc-port", str(grpc)]
    else:
        env = dict(os.environ, BROWSER="true")
        cmd = [rerun_executable(), path, "--web-viewer", "--bind", "127.0.0.1",
               "--web-viewer-port", str(http), "--port", str(grpc)]
    viewer = subprocess.Popen(cmd, env=env, start_new_session=True, cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    end = time.monotonic() + 300
    while time.monotonic() < end and viewer.poll() is None:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", http)) == 0:
                break
        time.sleep(0.2)
    return viewer, time.monotonic() - t0


def measure(path: str, timeout: float, review: bool = False) -> dict:
    from playwright.sync_api import sync_playwright
    http, grpc = free_port(), free_port()
    viewer, start_s = start_viewer(path, review, http, grpc)
    try:
        with sync_playwright() as pw:
            b = br.launch(pw)
            page = b.new_page(viewport={"width": 1280, "height": 800})
            t0 = time.monotonic()
            page.goto(f"http://127.0.0.1:{http}/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A{grpc}"
                      "%2Fproxy", wait_until="commit")
            samples = []
            last_growth = time.monotonic()
            while time.monotonic() - t0 < timeout:
                n = acked(grpc)
                if not samples or n > samples[-1][1]:
                    last_growth = time.monotonic()
                samples.append((time.monotonic() - t0, n))
                if n > 0 and time.monotonic() - last_growth > QUIET_S:
                    break
                time.sleep(0.5)
            b.close()
    finally:  # rada review ends its viewer (a group of its own) on SIGTERM
        os.killpg(viewer.pid, signal.SIGTERM if review else signal.SIGKILL)
        try:
            viewer.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(viewer.pid, signal.SIGKILL)
            viewer.wait(10)
    final = samples[-1][1] if samples else 0
    t99 = next((t for t, n in samples if n >= 0.99 * final), None) if final else None
    return {"file": path, "via": "rada review --web" if review else "rerun FILE --web-viewer",
            "mb": os.path.getsize(path) / 1e6, "sent_mb": final / 1e6, "start_s": start_s,
            "t99_s": t99, "finished": samples and time.monotonic() - last_growth > QUIET_S}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+")
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--review", action="store_true",
                    help="also each file through rada review --web, after rerun's own reading")
    args = ap.parse_args()
    rows = [measure(f, args.timeout, review) for f in args.files
            for review in ((False, True) if args.review else (False,))]
    for r in rows:
        t = "never" if r["t99_s"] is None else f"{r['t99_s']:.1f} s"
        print(f"{r['file']} ({r['via']}): {r['mb']:.1f} MB on disk; its page answered "
              f"{r['start_s']:.1f} s after the start; {r['sent_mb']:.1f} MB sent, 99 % of it "
              f"in the page {t} after it opened"
              f"{'' if r['finished'] else ' (still growing at the timeout)'}")
    if len(rows) > 1 and all(r["t99_s"] for r in rows):
        print(f"ratio {rows[1]['file']} ({rows[1]['via']}) / {rows[0]['file']} "
              f"({rows[0]['via']}): "
              f"{rows[1]['t99_s'] / rows[0]['t99_s']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
