"""A command's files, checked before it starts: every input a regular file of a sane size, every
output's folder writable, and no output that is (or links to) one of the inputs.

A command that overwrote its own input would lose what the user gave it (``rada sim --weights
w.toml --record w.toml`` replaced the weights by a recording, ``--key-file k --record k`` the
key), and an input that is not a regular file can block or exhaust the command (a FIFO waits
for a writer for ever, ``/dev/zero`` never ends). So nothing is opened here: inputs are looked
at with ``stat`` only, and outputs are compared with every input by ``os.path.samefile`` (the
same inode: a symbolic or a hard link) and by their resolved paths (for files not there yet).
Commands name their files through the argparse types of :mod:`app.argtypes`; ``app.cli`` calls
:func:`check` once the command line is parsed, before the command runs. Every refusal is a
``ValueError`` of one line naming the flag and the file (exit 2).
"""

from __future__ import annotations

import os
import stat
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass

KB, MB, GB = 1_000, 1_000_000, 1_000_000_000
LIMITS = {"toml": 1 * MB, "key": 1 * KB, "csv": 4 * GB, "parquet": 4 * GB, "rrd": None}
"""The largest input of each kind [bytes] (``None``: no bound but a regular file). A weights,
gains, profile, uncertainty, spec or targets file is a few hundred bytes (1 MB is a thousand
times that); a key is 32 bytes; a CSV log of an hour at 100 Hz is about 70 MB and a sweep's
results 1 kB per robot; a recording grows with its session (700 MB an hour), its readers
stream it."""


@dataclass(frozen=True)
class Named:
    """A file named on the command line: its flag (``--weights``, or the positional's name),
    the path as given, what it is (``weights file``)."""

    flag: str
    path: str
    what: str = "file"


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _size(n: int) -> str:
    return f"{n / GB:.1f} GB" if n >= GB else f"{n / MB:.1f} MB" if n >= MB else f"{n} bytes"


def check_input(path: str, what: str = "file", limit: int | None = None) -> str:
    """``path`` if it is a regular file (a link to one) of at most ``limit`` bytes; never
    opened.

    Raises
    ------
    ValueError
        One line: missing, not readable, not a regular file (a directory, a FIFO, a device),
        too large.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ValueError(f"cannot read {what} {path}: it does not exist") from None
    except OSError as e:
        raise ValueError(f"cannot access {what} {path}: {e.strerror or e}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{what} {path} is {_kind(st.st_mode)}, not a regular file")
    if limit is not None and st.st_size > limit:
        raise ValueError(f"{what} {path} is {_size(st.st_size)}: too large for a {what} "
                         f"(at most {_size(limit)})")
    if not os.access(path, os.R_OK):
        raise ValueError(f"{what} {path} is not readable")
    return path


def check_output(path: str, what: str = "output") -> str:
    """``path`` if a file can be written there: its folder exists and is writable, and it is
    not a directory, a FIFO or a device, nor a file that cannot be written.

    Raises
    ------
    ValueError
        One line naming the file and why.
    """
    if not path:
        raise ValueError(f"{what}: an empty file name")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"{what} {path} cannot be written: folder {folder} does not exist")
    try:  # the folder's permissions do not say it all (root, a read-only or a full system)
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".rada-write-check-")
        os.close(fd)
        os.remove(probe)
    except OSError as e:
        raise ValueError(f"{what} {path} cannot be written: folder {folder} is not writable "
                         f"({e.strerror or e})") from None
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return path
    except OSError as e:
        raise ValueError(f"{what} {path} cannot be written: {e.strerror or e}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{what} {path} cannot be written: it is {_kind(st.st_mode)}")
    if not os.access(path, os.W_OK):
        raise ValueError(f"{what} {path} cannot be written: the file is not writable")
    return path


def same(a: str, b: str) -> bool:
    """``a`` and ``b`` are one file: the same inode (a symbolic or hard link, another name of
    it), or, for a file not there yet, the same resolved path."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def check(inputs: Iterable[Named], outputs: Iterable[Named]) -> None:
    """Every output checked (:func:`check_output`), none the same file as an input or as
    another output.

    Raises
    ------
    ValueError
        ``--record w.toml is the --weights file: refusing to overwrite an input`` and the like.
    """
    inputs, outputs = list(inputs), list(outputs)
    for i, out in enumerate(outputs):
        try:
            check_output(out.path, out.what)
        except ValueError as e:
            raise ValueError(f"{out.flag}: {e}" if out.flag.startswith("-") else str(e)
                             ) from None
        for src in inputs:
            if same(out.path, src.path):
                also = "" if out.path == src.path else f" {src.path},"
                raise ValueError(f"{out.flag} {out.path} is{also} the {src.what} of "
                                 f"{src.flag}: refusing to overwrite an input; write to "
                                 f"another file")
        for other in outputs[:i]:
            if same(out.path, other.path):
                raise ValueError(f"{out.flag} {out.path} is also the {other.flag} file: give "
                                 f"each output its own file")
