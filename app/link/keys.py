"""Key files of the authenticated link: 32 random bytes, raw, readable by the owner only.

``rada keygen FILE`` calls :func:`write_key_file`; the console and the robot (or its emulator)
load the same file with :func:`read_key_file` and pass the key to their
:class:`~app.link.auth.Endpoint`. The C robot reads the same raw bytes
(``static/c/onboard_example.c``).
"""

from __future__ import annotations

import os
import secrets
import stat
import sys
from pathlib import Path

from app.link.protocol import KEY_SIZE

KEY_FILE_MODE = 0o600
"""A key file's permissions: read and write by its owner only."""


def write_key_file(path: str | os.PathLike) -> Path:
    """Create a key file: :data:`KEY_SIZE` bytes of :func:`secrets.token_bytes`, mode 0o600.

    The file is created with ``O_CREAT | O_EXCL`` and mode 0o600, so it never exists with wider
    permissions (the umask can only narrow them) and an existing file is never overwritten.

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    ValueError
        If the file already exists or cannot be created.
    """
    p = Path(path)
    try:
        fd = os.open(p, os.O_CREAT | os.O_EXCL | os.O_WRONLY, KEY_FILE_MODE)
    except FileExistsError:
        raise ValueError(f"key file {p} already exists: refusing to overwrite it") from None
    except OSError as e:
        raise ValueError(f"cannot create key file {p}: {e.strerror}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(secrets.token_bytes(KEY_SIZE))
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        try:
            p.unlink()  # no half-written key left behind
        except OSError:
            pass
        raise ValueError(f"cannot write key file {p}: {e.strerror}") from None
    return p


def read_key_file(path: str | os.PathLike) -> tuple[bytes, str | None]:
    """Load a key file.

    Returns
    -------
    key : bytes
        The :data:`KEY_SIZE` bytes.
    warning : str or None
        A message if the file is readable or writable by its group or others (the key is then
        not secret; ``chmod 600`` it), else ``None``.

    Raises
    ------
    ValueError
        One line naming the problem: a missing file, a directory, an unreadable file, a length
        other than :data:`KEY_SIZE` bytes.
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise ValueError(f"key file {p} does not exist (create one with `rada keygen {p}`)"
                         ) from None
    except OSError as e:
        raise ValueError(f"cannot access key file {p}: {e.strerror}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ValueError(f"key file {p} is a directory, not a file")
    try:
        with open(p, "rb") as f:
            key = f.read(KEY_SIZE + 1)
    except OSError as e:
        raise ValueError(f"key file {p} is not readable: {e.strerror}") from None
    if len(key) != KEY_SIZE:
        size = f"{st.st_size} bytes" if len(key) > KEY_SIZE else f"{len(key)} bytes"
        raise ValueError(f"key file {p} holds {size}, a key is exactly {KEY_SIZE} bytes")
    mode = stat.S_IMODE(st.st_mode)
    warning = None
    if mode & 0o077:
        warning = (f"key file {p} is accessible by its group or others (mode {mode:#o}): "
                   f"run `chmod 600 {p}`")
    return key, warning


def load_key(path: str | os.PathLike | None, flag: str = "--key-file") -> bytes | None:
    """The key of a key file named on the command line (``None`` for ``None``: no key); a loose
    permission is warned about on stderr, in one line, and the key is used.

    Raises
    ------
    ValueError
        One line naming the flag and the problem (missing, unreadable, a folder, a wrong
        length).
    """
    if path is None:
        return None
    try:
        key, warning = read_key_file(path)
    except ValueError as e:
        raise ValueError(f"{flag}: {e}") from None
    if warning:
        print(f"rada: warning: {warning}", file=sys.stderr, flush=True)
    return key
