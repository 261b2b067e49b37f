"""What every benchmark prints first: the command that measures its figures again, the date and
the machine (``docs/measurements.md`` keeps figures with these three)."""

from __future__ import annotations

import datetime
import os
import platform
import shlex
import sys
from pathlib import Path


def command(argv: list[str] | None = None) -> str:
    """``python bench/NAME.py ARGS`` as run (the script's path from the project folder)."""
    argv = sys.argv if argv is None else argv
    script = Path(argv[0]).resolve()
    try:
        script = script.relative_to(Path(__file__).resolve().parent.parent)
    except ValueError:
        pass
    return shlex.join(["python", str(script), *argv[1:]])


def machine() -> str:
    """Cores, processor, memory, system and the load average now (a shared machine's figures
    depend on it)."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:
        mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
        mem_text = f", {mem:.0f} GB"
    except (ValueError, OSError, AttributeError):
        mem_text = ""
    try:
        load = ", load average " + " ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        load = ""
    return (f"{os.cpu_count()} cores of {cpu}{mem_text}, {platform.system()} "
            f"{platform.release()}{load}")


def announce(argv: list[str] | None = None) -> None:
    """Print the command, the date and the machine (on stderr with ``--json``, whose standard
    output is one JSON object)."""
    argv = sys.argv if argv is None else argv
    out = sys.stderr if "--json" in argv else sys.stdout
    today = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    print(f"command: {command(argv)}\ndate: {today}\nmachine: {machine()}", file=out,
          flush=True)
