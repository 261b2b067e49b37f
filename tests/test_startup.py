"""The command line starts without the heavy numerics for commands that need no design: `rada
--help`, `rada params`, `rada keygen FILE` and `rada export --help` import none of numba, scipy,
python-control, matplotlib, Arrow, Dask, viser, Rerun (checked on the modules a real process
holds at its end, not by timing); `rada params` reads the derived a_H and u_nom from the cache
on disk (derived once, then the same values to the bit)."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rada_model import parameter_sets as ps
from rada_model.parameters import Params

ROOT = Path(__file__).resolve().parent.parent
HEAVY = ("numba", "llvmlite", "scipy", "control", "matplotlib", "pyarrow", "dask",
         "distributed", "viser", "rerun", "cma", "joblib")

# The command run as `rada` runs it; at exit, the top-level packages it imported.
PROBE = """
import atexit, json, sys
out = sys.argv.pop(1)
atexit.register(lambda: open(out, "w").write(json.dumps(sorted({m.split(".")[0]
                                                                for m in sys.modules}))))
sys.argv[0] = "rada"
from app.cli import main
sys.exit(main())
"""


def run(args, tmp_path, cache) -> tuple[subprocess.CompletedProcess, set[str]]:
    out = tmp_path / "modules.json"
    env = {**os.environ, "RADA_CACHE_DIR": str(cache)}
    r = subprocess.run([sys.executable, "-c", PROBE, str(out), *args], capture_output=True,
                       text=True, cwd=tmp_path, env=env, timeout=300)
    return r, set(json.loads(out.read_text()))


def test_commands_that_need_no_design_import_no_heavy_module(tmp_path):
    cache = tmp_path / "cache"
    cold, mods = run(["params", "--json"], tmp_path, cache)  # derives a_H, u_nom: the model
    assert cold.returncode == 0 and {"numba", "scipy"} <= mods
    for args in (["params", "--json"], ["params"], ["--help"], ["keygen", "robot.key"],
                 ["export", "--help"]):
        r, mods = run(args, tmp_path, cache)
        assert r.returncode == 0, (args, r.stderr)
        assert not mods & set(HEAVY), (args, sorted(mods & set(HEAVY)))
        if args == ["params", "--json"]:
            assert json.loads(r.stdout) == json.loads(cold.stdout)
    assert (tmp_path / "robot.key").stat().st_size > 0
    r, mods = run(["sweep", "--samples", "0"], tmp_path, cache)  # a bad value: still no design
    assert r.returncode == 2 and "numba" in mods  # (its flags come from the study's modules)


def test_the_derived_values_are_kept_and_read_back_exactly(tmp_path, monkeypatch):
    base = Params()
    monkeypatch.setenv("RADA_CACHE_DIR", str(tmp_path))
    a_H = ps.derive_a_H(base)
    u_nom = ps.derive_u_nom(base.replace(a_H=a_H))
    assert ps.derived_values(base) == (a_H, u_nom)
    files = list((tmp_path / "derived").glob("*.json"))
    assert len(files) == 1

    def refuse(_):
        raise AssertionError("derived again")

    monkeypatch.setattr(ps, "derive_a_H", refuse)
    assert ps.derived_values(base) == (a_H, u_nom)  # read back, to the bit
    files[0].write_text("{not json")  # an unreadable entry is derived again and rewritten
    monkeypatch.undo()
    monkeypatch.setenv("RADA_CACHE_DIR", str(tmp_path))
    assert ps.derived_values(base) == (a_H, u_nom)
    assert json.loads(files[0].read_text()) == {"a_H": a_H, "u_nom": u_nom}
    other = base.replace(M=base.M + 0.1)  # another base set: another entry
    assert ps.derived_values(other)[0] == ps.derive_a_H(other)
    assert len(list((tmp_path / "derived").glob("*.json"))) == 2
    assert math.isfinite(a_H) and 0.0 < u_nom < base.u_max


def test_without_a_cache_the_values_are_derived_every_time(tmp_path, monkeypatch):
    monkeypatch.setenv("RADA_CACHE_DIR", "off")
    assert ps._cache_file(Params()) is None
    calls = []
    monkeypatch.setattr(ps, "derive_a_H", lambda p: calls.append(p) or 0.004)
    monkeypatch.setattr(ps, "derive_u_nom", lambda p: calls.append(p) or 20000.0)
    assert ps.derived_values(Params()) == (0.004, 20000.0)
    assert ps.derived_values(Params()) == (0.004, 20000.0)
    assert len(calls) == 4
    blocked = tmp_path / "file"
    blocked.write_text("")
    monkeypatch.setenv("RADA_CACHE_DIR", str(blocked))  # a folder that cannot be made
    assert ps.derived_values(Params()) == (0.004, 20000.0)


@pytest.mark.parametrize("args", [["--help"], ["params", "--help"], ["bogus"]])
def test_the_parser_of_one_command_answers_as_the_whole(args, capsys):
    """Each command's flags are added only when it runs: help and errors are those of the
    parser with every command's flags."""
    from app.cli import UsageError, build_parser
    outs = []
    for ap in (build_parser(args[0]), build_parser()):
        with pytest.raises((SystemExit, UsageError)) as e:
            ap.parse_args(args)
        outs.append((capsys.readouterr(), str(e.value)))
    assert outs[0] == outs[1]
