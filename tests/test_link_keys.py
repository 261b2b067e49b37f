"""Key files of the authenticated link (app/link/keys.py)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from app.link.keys import KEY_FILE_MODE, read_key_file, write_key_file
from app.link.protocol import KEY_SIZE


# ---------------------------------------------------------------------------- key files
def test_write_key_file_creates_a_private_random_key(tmp_path):
    p = write_key_file(tmp_path / "robot.key")
    data = p.read_bytes()
    assert p == tmp_path / "robot.key" and len(data) == KEY_SIZE == 32
    assert stat.S_IMODE(p.stat().st_mode) == KEY_FILE_MODE == 0o600
    assert read_key_file(p) == (data, None)
    assert write_key_file(tmp_path / "other.key").read_bytes() != data
    with pytest.raises(ValueError, match="already exists: refusing to overwrite"):
        write_key_file(p)
    assert p.read_bytes() == data  # untouched
    with pytest.raises(ValueError, match="cannot create key file"):
        write_key_file(tmp_path / "no-such-dir" / "k")


def test_read_key_file_refuses_missing_files_and_directories(tmp_path):
    with pytest.raises(ValueError, match=r"does not exist \(create one with `rada keygen"):
        read_key_file(tmp_path / "missing.key")
    with pytest.raises(ValueError, match="is a directory"):
        read_key_file(tmp_path)


def test_read_key_file_refuses_an_unreadable_file(tmp_path, monkeypatch):
    p = write_key_file(tmp_path / "k")
    if os.geteuid() == 0:  # root reads anything: make the open fail as it would for a user
        import app.link.keys as keys_module
        real_open = open

        def deny(path, *a, **kw):
            if Path(path) == p:
                raise PermissionError(13, "Permission denied")
            return real_open(path, *a, **kw)

        monkeypatch.setattr(keys_module, "open", deny, raising=False)
    else:
        p.chmod(0)
    with pytest.raises(ValueError, match="is not readable: Permission denied"):
        read_key_file(p)


@pytest.mark.parametrize("n", [0, 16, 31, 33, 64])
def test_read_key_file_refuses_a_wrong_length(tmp_path, n):
    p = tmp_path / "k"
    p.write_bytes(b"\x01" * n)
    p.chmod(0o600)
    with pytest.raises(ValueError, match=f"holds {n} bytes, a key is exactly 32 bytes"):
        read_key_file(p)


@pytest.mark.parametrize("mode, warns", [(0o600, False), (0o400, False), (0o640, True),
                                         (0o604, True), (0o660, True), (0o602, True)])
def test_read_key_file_warns_about_loose_permissions(tmp_path, mode, warns):
    p = write_key_file(tmp_path / "k")
    p.chmod(mode)
    key, warning = read_key_file(p)
    assert key == p.read_bytes()
    if warns:
        assert f"mode {mode:#o}" in warning and "group or others" in warning
        assert f"chmod 600 {p}" in warning
    else:
        assert warning is None
