"""``rada verify FILE.rrd...``: whether each recording is complete, one line per file.

Complete means closed by its writer (its end marker and footer, as the recorder leaves every
file when its session ends) with every message decoded; otherwise the line says what is wrong:
cut (and up to when it reads), damaged (where, and the time lost), not closed (a recorder
killed or a power cut: readable, the end may be missing), or not a recording at all. Rerun's
``rerun rrd verify --check-footers false`` says none of this (it passes a cut file and one of
100 bytes). The check is :func:`app.review.salvage.verify`; a base name of a split set stands
for its parts.
"""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``FILE.rrd...``."""
    from app import argtypes
    parser.add_argument("file", metavar="FILE.rrd", nargs="+", type=argtypes.RecordingsArg(),
                        help="recordings; the base name of a split set (run.rrd, if no such "
                             "file exists) stands for its parts")


def run(args: argparse.Namespace) -> int:
    """Print one line per file; returns 0 if every file is a complete recording, else 1."""
    from app.argtypes import UsageError
    from app.record.sets import resolve_recordings
    from app.review.salvage import verify
    try:
        files = resolve_recordings(args.file)
    except ValueError as e:
        raise UsageError(f"rada verify: {' '.join(str(e).split())}") from None
    complete = True
    for f in files:
        v = verify(f)
        print(v.line, flush=True)
        complete = complete and v.complete
    return 0 if complete else 1
