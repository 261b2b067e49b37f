"""``rada keygen FILE``: a random key for the authenticated robot link (``app.link.keys``),
written with mode 0600 and never over an existing file."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``FILE``."""
    parser.add_argument("file", metavar="FILE", help="the key file to create (never overwritten)")


def run(args: argparse.Namespace) -> int:
    """Write the key and say how to use it; returns 0 (``ValueError``: it exists, or cannot
    be made)."""
    from app.link.keys import KEY_FILE_MODE, write_key_file
    from app.link.protocol import KEY_SIZE
    path = write_key_file(args.file)
    print(f"wrote a {KEY_SIZE}-byte key to {path} (mode {KEY_FILE_MODE:04o}): copy it to the "
          f"robot and give it to both ends with --key-file {path}")
    return 0
