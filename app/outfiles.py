"""Output files written whole or not at all: a temporary file beside the target, renamed over it
once complete (``os.replace`` is atomic within a folder), removed if anything fails. The file
gets the mode an ``open`` would give it (the umask's usual ``0644``, or the mode of the file
it replaces), not the temporary file's private ``0600``."""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def replaced(target: str | os.PathLike, what: str = "", suffix: str = ".part") -> Iterator[str]:
    """A temporary path beside ``target`` for the block to write; renamed over ``target`` when
    the block ends without an error, removed otherwise.

    Parameters
    ----------
    target : path
        The file to write.
    what : str
        Names the file in the error (``"stats file "`` gives "cannot write stats file F: ...").
    suffix : str
        The temporary file's suffix (a writer that picks the format by extension needs it).

    Yields
    ------
    str
        The temporary file's path (it exists, empty).

    Raises
    ------
    ValueError
        One line, if the folder or the file cannot be written (an ``OSError`` of the block
        too); ``target`` is then as it was.
    """
    target = os.fspath(target)
    folder = os.path.dirname(os.path.abspath(target))
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{Path(target).name}.", suffix=suffix)
        os.close(fd)
        yield tmp
        os.chmod(tmp, _mode_for(target))  # mkstemp's 0600 would make a table private
        os.replace(tmp, target)
        tmp = None
    except OSError as e:
        raise ValueError(f"cannot write {what}{target}: {e.strerror or e}") from None
    finally:
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.remove(tmp)


def _mode_for(target: str) -> int:
    """The mode of the file ``target`` replaces, or a new file's under the umask."""
    try:
        return stat.S_IMODE(os.stat(target).st_mode)
    except OSError:
        pass
    mask = os.umask(0o022)  # read the umask (setting it is the only way), put it back
    os.umask(mask)
    return 0o666 & ~mask
