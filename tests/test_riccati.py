"""The Riccati solutions of the designs with the thesis's weights, kept on disk
(``controllers.riccati``): a hit is what python-control returns and needs no python-control; other
weights and refusals are never kept; a missing, corrupt or unwritable cache costs only the time."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controllers import lqg, registry, riccati
from rada_model.linearize import linearize

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """An empty cache folder for this test (``RADA_CACHE_DIR``); the folder its entries go to."""
    monkeypatch.setenv(riccati.CACHE_ENV, str(tmp_path / "cache"))
    return tmp_path / "cache" / "riccati"


def entries(where: Path) -> list[Path]:
    return sorted(where.rglob("output.pkl")) if where.exists() else []


def equations(params, q_u_scale=1.0):
    """The eight matrices of the thesis's full LQG on ``params`` (``Q_u`` scaled)."""
    model = linearize(params)
    w = lqg.weights_for(model)
    plant = lqg.prepare(model)
    import scipy.linalg
    return (plant.A_aug, plant.B_aug, scipy.linalg.block_diag(w.Q_x, w.Q_I), w.Q_u * q_u_scale,
            plant.A_d, model.C, w.Q_w, w.Q_v)


def same(a, b):
    return len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=False))


def test_a_hit_is_what_python_control_returns_and_the_key_is_the_inputs(params, cache):
    eq = equations(params)
    fresh = riccati.solve(*eq)  # no cache
    assert not entries(cache)
    first = riccati.solve(*eq, cached=True)
    assert len(entries(cache)) == 1 and same(first, fresh)
    again = riccati.solve(*eq, cached=True)
    assert len(entries(cache)) == 1 and same(again, fresh)
    other = riccati.solve(*equations(params, 2.0), cached=True)  # other weights: another entry
    assert len(entries(cache)) == 2 and not np.array_equal(other[0], fresh[0])


def test_a_warm_cache_designs_without_python_control_in_a_fresh_process(params, cache,
                                                                        monkeypatch):
    """What the cache is for: a process that builds the thesis's controllers (a robot emulator,
    ``rada design``) finds their solutions and never imports python-control; its controller is
    exactly the one designed without the cache."""
    child = (
        "import json, sys\n"
        "from controllers import registry\n"
        "from rada_model.parameter_sets import parameter_set\n"
        "c = registry.build('lqg-split', parameter_set('table-4.5'), role='onboard')\n"
        "A, B, C, D = c.state_space()\n"
        "print(json.dumps({'control': 'control' in sys.modules, 'C': C.tolist()}))\n")
    outs = []
    for _ in range(2):  # the first fills the cache, the second reads it
        r = subprocess.run([sys.executable, "-c", child], cwd=ROOT, capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        outs.append(json.loads(r.stdout))
    assert outs[0]["control"] and not outs[1]["control"]
    assert len(entries(cache)) == 2  # the pendulum's and the bot's designs
    monkeypatch.setenv(riccati.CACHE_ENV, "off")  # here, solved again
    _, _, C, _ = registry.build("lqg-split", params, role="onboard").state_space()
    np.testing.assert_array_equal(np.array(outs[1]["C"]), C)


def test_other_weights_and_refusals_are_not_kept(params, cache):
    model = linearize(params)
    lqg.design_lqg(model, lqg.weights_for(model))  # a tuner's candidate: never cached
    from app.console.designer import design_runtime
    design_runtime(params, model, "lqg", lqg.preset_data("lqg"))  # a slider's redesign
    assert not entries(cache)
    with pytest.raises(ValueError, match="no stabilising solution"):
        riccati.solve(2 * np.eye(2), np.zeros((2, 1)), np.eye(2), np.eye(1), 2 * np.eye(2),
                      np.zeros((1, 2)), np.eye(2), np.eye(1), cached=True)
    assert not entries(cache)
    weights = dict(lqg.preset_data("lqg"))
    weights["Q_u"] = [2.0 * q for q in weights["Q_u"]]
    lqg.design(params, "lqg", weights)  # other weights (a Monte Carlo's, a weights file's)
    assert not entries(cache)
    lqg.design(params, "lqg")  # the thesis's, as registry.build makes it: kept
    assert len(entries(cache)) == 1
    design_runtime(params, model, "lqg")  # the session's start-up design: the same entry
    assert len(entries(cache)) == 1


def test_off_means_no_folder(params, tmp_path, monkeypatch):
    for value in ("off", ""):
        monkeypatch.setenv(riccati.CACHE_ENV, value)
        assert riccati.cache_dir() is None
        eq = equations(params)
        assert same(riccati.solve(*eq, cached=True), riccati.solve(*eq))
    monkeypatch.delenv(riccati.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert riccati.cache_dir() == tmp_path / "xdg" / "rada" / "riccati"


def test_a_corrupt_entry_is_solved_again_and_written_again(params, cache, capfd):
    eq = equations(params)
    fresh = riccati.solve(*eq, cached=True)
    (entry,) = entries(cache)
    entry.write_bytes(b"not a pickle")
    assert same(riccati.solve(*eq, cached=True), fresh)
    assert entry.read_bytes() != b"not a pickle"  # rewritten
    assert same(riccati.solve(*eq, cached=True), fresh)
    out, err = capfd.readouterr()
    assert out == "" and err == ""  # no traceback from joblib


def test_a_cache_that_cannot_be_made_or_written_costs_only_the_time(params, tmp_path,
                                                                     monkeypatch):
    eq = equations(params)
    fresh = riccati.solve(*eq)
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv(riccati.CACHE_ENV, str(blocker))  # its folder cannot be made
    assert same(riccati.solve(*eq, cached=True), fresh)
    monkeypatch.setenv(riccati.CACHE_ENV, str(tmp_path / "full"))
    import joblib.numpy_pickle

    def disk_full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(joblib.numpy_pickle, "dump", disk_full)
    assert same(riccati.solve(*eq, cached=True), fresh)
    assert not entries(tmp_path / "full" / "riccati")


def test_a_slow_write_says_nothing(params, cache, monkeypatch, recwarn):
    """joblib warns when keeping a call's inputs takes over 0.5 s (a loaded machine once made it
    0.7 s): the solution is still kept, and nothing is said."""
    import joblib.memory as jm
    keep = jm.MemorizedFunc._persist_input
    monkeypatch.setattr(jm.MemorizedFunc, "_persist_input", lambda self, *a, **k: keep(
        self, *a, **{**k, "this_duration_limit": -1.0}))  # every write counts as slow
    riccati.solve(*equations(params), cached=True)
    assert len(entries(cache)) == 1
    said = [str(w.message) for w in recwarn if issubclass(w.category, UserWarning)]
    assert not said, said
