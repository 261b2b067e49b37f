"""The fences around third-party internals (``app/vendor/``): the pinned versions pass; any other
version is refused with one line saying what to do, before anything starts (the console, a
recording), and nothing is left behind."""

from __future__ import annotations

import psutil
import pytest

from app.vendor import rerun_private, viser_private
from tests.clirun import rada


@pytest.fixture
def other_viser(monkeypatch):
    monkeypatch.setattr(viser_private, "installed_version", lambda: "1.2.0")
    monkeypatch.setattr(viser_private, "_checked", False)


@pytest.fixture
def other_rerun(monkeypatch):
    monkeypatch.setattr(rerun_private, "installed_version", lambda: "0.42.0")


def one_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_the_pinned_versions_are_the_ones_the_fences_were_written_for():
    assert viser_private.installed_version() in viser_private.WRITTEN_FOR
    assert rerun_private.installed_version() in rerun_private.WRITTEN_FOR
    assert viser_private.version_problem() is None and rerun_private.version_problem() is None
    viser_private.check()
    rerun_private.check()


def test_another_viser_is_refused_in_one_line_saying_what_to_do(other_viser):
    with pytest.raises(ValueError) as e:
        viser_private.check()
    line = one_line(str(e.value))
    assert "viser 1.2.0 is installed" in line and "viser 1.1.1" in line
    assert "app/vendor/viser_private.py" in line and "pip install -e ." in line
    with pytest.raises(ValueError):  # every private goes through the check
        viser_private.connections(object())


def test_another_viser_stops_the_console_before_anything_starts(other_viser, params):
    from app.console.process import SessionSpec
    from app.console.server import start_console
    before = psutil.Process().children(recursive=True)
    with pytest.raises(ValueError, match="viser 1.2.0 is installed"):
        start_console(SessionSpec("sim", params).validate(), port=0)
    assert psutil.Process().children(recursive=True) == before  # no session process
    r = rada("sim", "--duration", "1", check=False)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert one_line(r.stderr).startswith("rada: error: viser 1.2.0 is installed")


def test_another_rerun_refuses_a_recording_and_writes_nothing(other_rerun, params, tmp_path):
    from app.record.writer import check_recording_path, open_recorder
    out = tmp_path / "run.rrd"
    for call in (lambda: check_recording_path(str(out)),
                 lambda: open_recorder(str(out), "sim", params)):
        with pytest.raises(ValueError) as e:
            call()
        line = one_line(str(e.value))
        assert "rerun-sdk 0.42.0 is installed" in line and "rerun-sdk 0.41.0" in line
        assert "app/vendor/rerun_private.py" in line
    r = rada("scenario", "--record", str(out), check=False)
    assert r.returncode == 2 and "rerun-sdk 0.42.0 is installed" in one_line(r.stderr)
    assert not out.exists()
