"""Designs made in the hardware console's folders and sent to the robot
(app/console/hardware.py's candidates, app/console/tuning.py's gate and files): a design is a
candidate (nothing reaches the robot) until the driver sends the revision that was checked;
the gate offers "Send to robot" only after a Monte Carlo of that very design reached the
threshold; design files round-trip and bad ones are one line. The core is ticked against an
emulated robot on loopback (tests/test_hardware_update.py's rig)."""

from __future__ import annotations

import numpy as np
import pytest

from app.console import commands as cm
from app.console.designer import design_runtime
from app.console.tuning import design_toml, read_design, send_gate, update_text
from controllers.onboard import encode_blob, id_hex, update_id
from controllers.weights import preset_data
from rada_model.linearize import linearize
from tests.test_hardware_update import Rig, rig  # noqa: F401 - the fixture

THESIS = {k: [float(x) for x in v] for k, v in preset_data("lqg").items() if k != "controller"}
THESIS_TOML = design_toml("lqg", THESIS).encode()
"""A good design file: its comment, its controller line, then the weights."""


def designed(params, data, name="lqg"):
    rt, info = design_runtime(params, linearize(params), name, data)
    return cm.SwapDesign(name=name, runtime=rt, info=info, requested_at=1.0, data=data), rt


def test_a_design_is_a_candidate_until_the_driver_sends_the_checked_revision(rig, params):  # noqa: F811
    data = {**THESIS, "Q_u": [2.0] * 5}
    swap, rt = designed(params, data)
    snap = rig.period([swap])
    info = snap.design_info["lqg"]
    assert info["rev"] == 1 and info["data"] == data
    assert info["id_hex"] == id_hex(update_id(encode_blob(rt)))
    assert rig.core.update is None and snap.controller_id == 0  # nothing reached the robot
    assert "not sent" in rig.core.message
    rig.period([cm.SendDesign(2, "lqg", 1)])  # client 2 watches
    assert rig.core.update is None and "only the driver" in rig.core.message
    rig.period([cm.SendDesign(1, "lqg", 0)])  # a revision that is not the candidate's
    assert rig.core.update is None and "changed since it was checked" in rig.core.message
    snap = rig.period([cm.SendDesign(1, "lqg", 1)])
    assert snap.update.state == "pending" and snap.update.label == "lqg design 1"
    for _ in range(20):
        snap = rig.period()
        if snap.update.state != "pending":
            break
    assert snap.update.state == "in force", snap.update
    assert snap.controller_id == update_id(encode_blob(rt))
    assert rig.core.designs[snap.controller_id]["data"] == data
    assert rig.core.shadow_swaps[-1] == (pytest.approx(snap.controller_since),
                                         snap.controller_id)
    assert "in force" in update_text(snap.update) and "after 0.01 s" in update_text(snap.update)


def test_a_lone_client_takes_the_driver_role_to_send_and_a_watcher_designs_nothing(params):
    """Nobody drives: a lone client's redesign makes a candidate without taking the role, its
    send is refused until it takes the role (Stop); once it drives, another client's redesign
    is refused, naming who drives, and reaches no designer."""
    r = Rig(params)
    try:
        r.run(5)
        r.core.post = [].append  # the designer's own result is not this test's
        r.period([cm.RequestDesign(3, "lqg", THESIS, 1.0)])
        assert r.core.teleop.driver is None and r.core.designer is not None
        swap, _ = designed(params, THESIS)
        r.period([swap])
        snap = r.period([cm.SendDesign(3, "lqg", 1)])
        assert snap.driver is None and snap.update is None
        assert r.core.message.startswith("only the driver may change the robot's controller")
        snap = r.period([cm.Stop(3), cm.SendDesign(3, "lqg", 1)])
        assert snap.driver == 3 and snap.update.state == "pending"
        assert r.run(20).update.state == "in force"
        asked = []
        r.core.designer.request = lambda *a: asked.append(a)
        r.period([cm.RequestDesign(4, "lqg", {**THESIS, "Q_u": [2.0] * 5}, 1.0)])
        assert r.core.message == "client 4 is watching: client 3 is driving" and asked == []
        assert r.core.design_info["lqg"]["rev"] == 1
    finally:
        r.close()


def test_a_refused_redesign_blocks_the_send_of_the_older_candidate(rig, params):  # noqa: F811
    swap, _ = designed(params, THESIS)
    rig.period([swap])
    snap = rig.period([cm.DesignFailed(name="lqg", reason="does not stabilise")])
    assert snap.design_errors == {"lqg": "does not stabilise"}
    rig.period([cm.SendDesign(1, "lqg", 1)])
    assert rig.core.update is None and "changed since it was checked" in rig.core.message


def _mc(job, done, total, rate):
    return {"done": done, "total": total, "success_rate": rate}


def test_the_gate_offers_send_only_after_a_passing_monte_carlo_of_this_design():
    data = {**THESIS, "Q_u": [2.0] * 5}
    info = {"lqg": {"rev": 3, "data": data, "max_pole": 0.99, "id_hex": "ab" * 8}}
    started = {"job": 7, "controller": "lqg", "data": data, "robots": 200}
    ok, text = send_gate(None, info, {}, None, None, "", 0, 100.0)
    assert not ok and "Change a weight" in text
    ok, text = send_gate(("lqg", 3), info, {}, {**started, "data": THESIS}, None, "", 0, 100)
    assert not ok and "waiting for its Monte Carlo" in text  # another design's Monte Carlo
    ok, text = send_gate(("lqg", 3), info, {}, started, _mc(7, 50, 200, 1.0), "", 7, 100)
    assert not ok and "running: 50 of 200" in text
    ok, text = send_gate(("lqg", 3), info, {}, started, _mc(7, 200, 200, 0.995), "", 7, 100)
    assert not ok and "failed the gate" in text and "99.5 % of 200" in text
    ok, text = send_gate(("lqg", 3), info, {}, started, _mc(7, 200, 200, 0.995), "", 7, 99.5)
    assert ok and "passed" in text
    ok, text = send_gate(("lqg", 3), info, {}, started, _mc(7, 200, 200, 1.0), "", 6, 100)
    assert not ok  # the summary is an older job's
    ok, text = send_gate(("lqg", 3), info, {"lqg": "unstable"}, started,
                         _mc(7, 200, 200, 1.0), "", 7, 100)
    assert not ok and "refused on the nominal model: unstable" in text
    ok, text = send_gate(("lqg", 3), info, {}, started, None, "design refused: x", 7, 100)
    assert not ok and "Monte Carlo failed: design refused: x" in text


@pytest.mark.parametrize("name", ["lqg", "pid"])
def test_a_design_file_round_trips_in_the_format_of_static_weights(name, params):
    data = preset_data(name)
    data = {k: v for k, v in data.items() if k != "controller"}
    if name == "lqg":
        data["Q_u"] = [1.5, 1.0, 1.0, 1.0, 1.0]
    else:
        data["x"] = {**data["x"], "P": 123456.0}
    text = design_toml(name, data)
    got_name, got = read_design("f.toml", text.encode())
    assert got_name == name
    if name == "lqg":
        assert all(np.allclose(got[k], data[k], rtol=1e-15) for k in data)
    else:
        assert got["x"]["P"] == 123456.0 and got["roll"] == data["roll"]
    # the file is what the command line reads (rada sim --weights, rada design --weights)
    import tomllib

    from controllers import registry
    registry.build(name, params, tomllib.loads(text))


@pytest.mark.parametrize("content, why", [
    (b"Q_x = [1, 2", "not valid TOML"),
    (b"\xff\xfe", "not a text file"),
    (b"speed = 3\n", "neither LQG weights"),
    (b'controller = "lqg"\nQ_x = [1.0]\n', "weights are missing"),
    (b'Q_x = [1,1,1,1,1,1,1,1]\nQ_u = [1,1,1,1,0]\nQ_I = [1,1,1,1,1]\nQ_w = [1,1,1,1,1,1,1,1]'
     b'\nQ_v = [1,1,1,1,1]\n', "Q_u must be positive definite"),
    (b'controller = "pid"\n[roll]\nP = 1.0\n', "missing"),
    # the checks of a file on the command line (controllers.weights.check_data)
    (THESIS_TOML.replace(b"Q_x = [", b"Q_x = [true, "), "Q_x: true is not a number"),
    (THESIS_TOML.replace(b"Q_u = [", b"Q_u = [1e308, "), "Q_u: 1e+308 is beyond 1e+12"),
    (b"controller = 5\n" + THESIS_TOML.split(b"\n", 2)[2], "controller = 5 must be"),
    (b"[roll]\nP = true\n", "roll.P: true is not a number"),
    (b'controller = "pid"\n' + THESIS_TOML.split(b"\n", 2)[2],
     'controller = "pid" but the file holds LQG weights'),
    (b'controller = "lqg-bot"\n' + THESIS_TOML.split(b"\n", 2)[2],
     'controller = "lqg-bot" but the file holds LQG weights'),
])
def test_a_bad_design_file_is_one_line_naming_the_file(content, why):
    with pytest.raises(ValueError) as e:
        read_design("bad.toml", content)
    assert why in str(e.value) and str(e.value).startswith("bad.toml: ")
    assert "\n" not in str(e.value)


class _Handle:
    def __init__(self, kind, label, log):
        self.kind, self.label, self.log = kind, label, log
        self.content, self.disabled, self.value, self._cb = "", False, 100.0, None

    def on_click(self, fn):
        self._cb = fn
        return fn

    def click(self, client):
        self._cb(type("E", (), {"client": client, "client_id": client.client_id})())

    def close(self):
        self.log.append(("closed", self.label))

    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


class _Gui:
    """Just enough of viser's GUI API for the folder: every handle by its label."""

    def __init__(self):
        self.log, self.handles = [], {}

    def _add(self, kind, label, **kw):
        h = _Handle(kind, label, self.log)
        self.handles[label] = h
        self.log.append((kind, label))
        return h

    def add_folder(self, label, **kw):
        return self._add("folder", label)

    def add_modal(self, label, **kw):
        return self._add("modal", label)

    def add_markdown(self, text, **kw):
        return self._add("markdown", text)

    def add_button(self, label, **kw):
        return self._add("button", label)

    def add_number(self, label, value, **kw):
        return self._add("number", label)


class _Session:
    def __init__(self, held):
        self.sent, self.latest = [], type("S", (), {"deadman_held": held, "driver": 1})()

    def submit(self, c):
        self.sent.append(c)


@pytest.mark.parametrize("held", [False, True], ids=["released", "deadman held"])
def test_sending_while_the_driver_holds_the_deadman_asks_first(held):
    from app.console.tuning import SendPanel
    session, gui = _Session(held), _Gui()
    panel = SendPanel(gui, session, lambda: (True, "ready"))
    panel.candidate = ("lqg", 4)
    client = type("C", (), {"client_id": 1, "gui": _Gui()})()
    gui.handles["Send to robot"].click(client)
    if not held:
        assert session.sent == [cm.SendDesign(1, "lqg", 4)] and client.gui.log == []
        return
    assert session.sent == [] and ("modal", "Send to robot while driving?") in client.gui.log
    client.gui.handles["Cancel"].click(client)
    assert session.sent == [] and ("closed", "Send to robot while driving?") in client.gui.log
    gui.handles["Send to robot"].click(client)
    client.gui.handles["Send now"].click(client)
    assert session.sent == [cm.SendDesign(1, "lqg", 4)]


def test_a_click_on_send_while_the_gate_is_closed_sends_nothing():
    from app.console.tuning import SendPanel
    session, gui = _Session(False), _Gui()
    panel = SendPanel(gui, session, lambda: (False, "Monte Carlo running"))
    panel.candidate = ("lqg", 4)
    gui.handles["Send to robot"].click(type("C", (), {"client_id": 1, "gui": _Gui()})())
    assert session.sent == []
