"""Uncertainty files: the default's ranges, reproducible draws one robot at a time, and every bad
entry refused in one line naming it (exit 2 on the command line)."""

import json

import numpy as np
import pytest

from controllers.uncertainty import Uncertainty, sample_seed
from rada_model.parameter_sets import TABLE_4_6
from tests.clirun import rada

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure


def test_the_default_file_spans_tables_4_5_and_4_6_batteries_offsets_and_the_camera(params):
    u = Uncertainty.load(nominal=params)
    e = {x.name: x for x in u.entries}
    for name in ("mu_rx", "mu_ry", "mu_rpsi", "K_Vw"):
        lo, hi = sorted((getattr(params, name), TABLE_4_6[name]))
        assert (e[name].low, e[name].high) == (lo, hi), name
    assert (e["V_bat"].low, e["V_bat"].high) == (6.8, 8.2)
    assert e["V_quad"].low < params.V_quad < e["V_quad"].high
    assert e["x_cm"].std == e["y_cm"].std == 0.003
    assert e["camera.delay"].values == (0.0, 1.0, 2.0)
    assert "K_Qw" not in u.varied and "K_Vw" in u.varied  # one constant, ranked once
    draws = [u.robot(params, 7, k) for k in range(300)]
    v = np.array([d.values["V_bat"] for d in draws])
    assert 6.8 <= v.min() and v.max() <= 8.2 and v.std() > 0.3
    assert all(d.params.K_Qw == d.params.K_Vw == d.values["K_Vw"] for d in draws)
    assert {d.camera.delay for d in draws} == {0, 1, 2}
    assert all(d.params.V_bat == d.values["V_bat"] for d in draws)


def test_a_robot_depends_on_its_index_and_seed_only(params):
    u = Uncertainty.load(nominal=params)
    assert u.draw(3, 41) == u.draw(3, 41)
    assert u.draw(3, 41) != u.draw(3, 42) and u.draw(3, 41) != u.draw(4, 41)
    assert sample_seed(3, 41) == u.robot(params, 3, 41).seed < 2**63
    # an entry's draws do not depend on the other entries of the file
    only = Uncertainty.from_text('[params.mu_rx]\ndist = "uniform"\nlow = 0.1\nhigh = 0.2\n'
                                 '[params.V_bat]\ndist = "uniform"\nlow = 6.8\nhigh = 8.2\n')
    both = Uncertainty.from_text('[params.V_bat]\ndist = "uniform"\nlow = 6.8\nhigh = 8.2\n')
    assert only.draw(0, 5)["V_bat"] == both.draw(0, 5)["V_bat"]


BAD = [
    ('[params.V_batt]\ndist = "uniform"\nlow = 1\nhigh = 2\n', "unknown parameter 'V_batt'"),
    ('[params.x_cm]\ndist = "normal"\nmean = 0\nstd = -0.001\n', "negative spread"),
    ('[params.V_bat]\ndist = "uniform"\nlow = 8.2\nhigh = 6.8\n', "low 8.2 > high 6.8"),
    ('[camera.delay]\ndist = "choice"\nvalues = []\n', "non-empty list"),
    ('[params.V_bat]\ndist = "beta"\n', "dist must be one of"),
    ('[params.V_bat]\ndist = "uniform"\nlow = 6\nhigh = 8\nmode = 7\n', "unknown key 'mode'"),
    ('[params.V_bat]\ndist = "uniform"\nlow = -1\nhigh = 8\n', "V_bat must be positive"),
    ('[camera.delay]\ndist = "uniform"\nlow = 0\nhigh = 1.5\n', "whole numbers"),
    ('[camera.fps]\ndist = "choice"\nvalues = [1]\n', "unknown camera quantity 'fps'"),
    ('[robot.mass]\ndist = "choice"\nvalues = [1]\n', "unknown section [robot]"),
    ('[params.M_c]\ndist = "choice"\nvalues = [3]\n', "M_c is derived"),
    ('[params.K_Qw]\nsame_as = "K_Vw"\n', "same_as must name another parameter"),
    # a normal spread that reaches negative friction within 6 std: refused now, not mid-sweep
    ('[params.mu_rx]\ndist = "normal"\nmean = 0.1\nstd = 0.1\n', "mu_rx"),
]


@pytest.mark.parametrize("text,words", BAD)
def test_bad_entries_are_refused_naming_them(text, words):
    with pytest.raises(ValueError) as e:
        Uncertainty.from_text(text, "u.toml")
    assert words in str(e.value) and "u.toml" in str(e.value)
    assert "\n" not in str(e.value)


def test_a_bad_file_is_one_line_and_exit_2_on_the_command_line(tmp_path):
    for i, (text, words) in enumerate(BAD[:3]):
        f = tmp_path / f"u{i}.toml"
        f.write_text(text)
        r = rada("sweep", "--uncertainty", str(f), "--samples", "2", check=False)
        assert r.returncode == 2, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and words in r.stderr, r.stderr
        assert str(f) in r.stderr and "Traceback" not in r.stderr


def test_the_default_file_names_only_parameters_of_rada_params():
    r = rada("params", "--json")
    known = set(json.loads(r.stdout))
    u = Uncertainty.load()
    assert {n for n in u.names if not n.startswith("camera.")} <= known
