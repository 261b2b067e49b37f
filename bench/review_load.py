"""How long Rerun's web viewer takes to receive a recording, in headless Chromium.

    .venv/bin/python bench/review_load.py RUN.rrd [OTHER.rrd ...] [--timeout S]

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
optimize``, fewer and larger chunks) is the comparison this is for.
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

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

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


def measure(path: str, timeout: float) -> dict:
    from playwright.sync_api import sync_playwright
    http, grpc = free_port(), free_port()
    viewer = subprocess.Popen([rerun_executable(), path, "--web-viewer", "--bind", "127.0.0.1",
                               "--web-viewer-port", str(http), "--port", str(grpc)],
                              env=dict(os.environ, BROWSER="true"), start_new_session=True,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", http)) == 0:
                    break
            time.sleep(0.2)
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
    finally:
        os.killpg(viewer.pid, signal.SIGKILL)
        viewer.wait(10)
    final = samples[-1][1] if samples else 0
    t99 = next((t for t, n in samples if n >= 0.99 * final), None) if final else None
    return {"file": path, "mb": os.path.getsize(path) / 1e6, "sent_mb": final / 1e6,
            "t99_s": t99, "finished": samples and time.monotonic() - last_growth > QUIET_S}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+")
    ap.add_argument("--timeout", type=float, default=900.0)
    args = ap.parse_args()
    rows = [measure(f, args.timeout) for f in args.files]
    for r in rows:
        t = "never" if r["t99_s"] is None else f"{r['t99_s']:.1f} s"
        print(f"{r['file']}: {r['mb']:.1f} MB on disk, {r['sent_mb']:.1f} MB sent, 99 % of it "
              f"in the page after {t}{'' if r['finished'] else ' (still growing at the timeout)'}")
    if len(rows) > 1 and all(r["t99_s"] for r in rows):
        print(f"ratio {rows[1]['file']} / {rows[0]['file']}: "
              f"{rows[1]['t99_s'] / rows[0]['t99_s']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
