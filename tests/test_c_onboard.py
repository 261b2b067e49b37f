"""The robot's controllers in C (static/c/rada_link.c: rada_controller_*, rada_onboard_*)
against the Python robot's (controllers/onboard.py, app/robot/onboard.py): the same verdict on
every blob of the refusal corpus, and, fed the same packets and measurements period by period,
the same commands, motor commands and telemetry fields through updates, refusals, rollbacks,
a stalled transfer, a fall and the watchdog; and the onboard example taking an update from the
Python console over loopback and flying it."""

from __future__ import annotations

import math
import struct
import subprocess
import time
from dataclasses import dataclass

import numpy as np
import pytest

from app.link.protocol import UPDATE_REASON_CODES, RollbackRequest, UpdateChunk
from app.link.update import split
from app.robot.onboard import Onboard
from controllers import registry
from controllers.closed_loop import ClosedLoop
from controllers.onboard import (
    BlobError,
    blob_for,
    decode_blob,
    encode_blob,
    load_blob,
    update_id,
)
from tests.test_c_link import BUILDS, CC, HARNESS, LIB, compile_c, run_batch
from tests.test_onboard_swap import weak_pid

pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler (cc) on PATH")


@pytest.fixture(scope="module")
def harness(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("c_onboard")
    return {name: compile_c(d / f"harness_{name}", [HARNESS, LIB], flags)
            for name, flags in BUILDS.items()}


# ---------------------------------------------------------------------------- the checks
def blob_corpus(params) -> list[tuple[str, bytes, int | None]]:
    """(name, blob, id to check or None): good ones and one of every refusal."""
    good = {n: blob_for(n, params) for n in ("lqg", "lqg-split", "lqg-preview", "pid")}
    lqg, pid = good["lqg"], good["pid"]

    def at(b, off, fmt, v):
        return b[:off] + struct.pack("<" + fmt, v) + b[off + struct.calcsize("<" + fmt):]

    a = 56  # A[0, 0] of a 13-state blob
    out = [(n, b, update_id(b)) for n, b in good.items()]
    out += [("id", lqg, update_id(lqg) ^ 1), ("magic", b"X" + lqg[1:], None),
            ("short", lqg[:-8], None), ("header", lqg[:30], None),
            ("kind", at(lqg, 5, "B", 9), None), ("code", at(lqg, 7, "B", 1), None),
            ("code_openloop", at(lqg, 7, "B", 4), None), ("code_6", at(lqg, 7, "B", 6), None),
            ("role", at(lqg, 40, "B", 99), None), ("n_in", at(lqg, 12, "H", 11), None),
            ("n", at(lqg, 10, "H", 33), None), ("pid_n", at(pid, 10, "H", 9), None),
            ("period", at(lqg, 16, "d", 0.02), None), ("nan", at(lqg, a, "d", math.nan), None),
            ("inf_c", at(lqg, a + 8 * (169 + 130) + 24, "d", math.inf), None),
            ("huge", at(lqg, a, "d", 1e5), None), ("u_nom", at(lqg, 24, "d", -1.0), None),
            ("leaky", at(lqg, a + 8 * (8 * 13 + 8), "d", 1.01), None),
            ("unstable", at(lqg, a, "d", 40.0), None),
            ("pid_gain", at(pid, 40, "d", -3.0), None),
            ("pid_filter", at(pid, 40 + 24, "d", 300.0), None),
            ("pid_no_n", at(pid, 40 + 8 * 7, "d", 0.0), None),
            ("pid_limit", at(pid, 40 + 160, "d", 0.0), None),
            ("pid_nan", at(pid, 32, "d", math.nan), None)]
    out += preview_corpus(params)
    return out


def preview_corpus(params) -> list[tuple[str, bytes, None]]:
    """The N = 5 preview (23 states, its delay lines at 13..22) and forgeries of it: held
    states that are not a delay line, a singular bumpless solve, a held row out of bounds,
    an unknown held role."""
    from controllers.onboard import HEADER_SIZE
    from tests.test_onboard_blob import set_entry
    rt = registry.build("lqg-preview", params, preview=5)
    good = encode_blob(rt)
    n, x = rt.n_states, list(rt.buffer_index[0::2])
    ii = [zi for zi, _ in rt.integrator_index]

    def entry(b, matrix, i, j, v):
        return set_entry(b, matrix, i, j, v, n)

    def row(b, matrix, i, values):
        for j, v in enumerate(values):
            b = entry(b, matrix, i, j, float(v))
        return b

    unit = np.eye(n)
    singular = good
    for i in ii:
        singular = entry(singular, "A", x[0], i, 0.0)
    return [("preview5", good, None),
            ("held_two_newest", row(good, "A", x[2], rt.A[x[0]]), None),
            ("held_cycle", row(good, "A", x[1], unit[x[2]]), None),
            ("held_branch", row(good, "A", x[2], unit[x[0]]), None),
            ("held_fed", entry(good, "B", x[3], 7, 1e-3), None),
            ("held_output", row(good, "C", 3, unit[x[3]]), None),
            ("held_output_d", entry(good, "D", 3, 0, 1.0), None),
            ("held_other_input", row(good, "A", x[1], unit[rt.buffer_index[1]]), None),
            ("held_singular", singular, None),
            ("held_bound_ok", entry(good, "A", x[0], 0, 9e8), None),
            ("held_bound", entry(good, "B", x[0], 0, 2e9), None),
            ("held_role", good[:HEADER_SIZE + x[0]] + bytes([37]) + good[HEADER_SIZE + x[0] + 1:],
             None)]


def python_verdict(blob: bytes, uid) -> int:
    try:
        decode_blob(blob, uid)
    except BlobError as e:
        return UPDATE_REASON_CODES[e.reason]
    return 0


@pytest.mark.parametrize("build", list(BUILDS))
def test_the_c_checks_agree_with_python_on_every_blob(params, harness, build):
    corpus = blob_corpus(params)
    lines = [f"parse {b.hex()} {int(uid is not None)} {uid or 0}" for _, b, uid in corpus]
    out = run_batch(harness[build], lines)
    verdicts = {name: python_verdict(b, uid) for name, b, uid in corpus}
    assert dict(zip(verdicts, (int(a.split()[1]) for a in out), strict=True)) == verdicts
    reasons = {UPDATE_REASON_CODES[r] for r in ("id", "format", "size", "period", "nonfinite",
                                                "bounds", "form", "unstable")}
    assert set(verdicts.values()) == reasons | {0}  # every check exercised, both ways
    assert verdicts["preview5"] == verdicts["held_bound_ok"] == 0
    for name, v in verdicts.items():
        if name.startswith("held_") and name != "held_bound_ok":
            want = {"held_bound": "bounds", "held_role": "format"}.get(name, "form")
            assert v == UPDATE_REASON_CODES[want], (name, v)


# ---------------------------------------------------------------------------- period by period
class ReplayPlant:
    """A plant stand-in for ``ClosedLoop`` whose measurement the test sets each period."""

    def __init__(self, params, y):
        self.params = params
        self.y = np.array(y, dtype=float)
        self.t = 0.0
        self.positions = np.zeros(2)
        self.state = np.zeros(18)
        self.status = "ok"

        @dataclass
        class Config:
            dt: float = 0.01

        self.config = Config()

    def step(self, motors, V_quad=None, V_bat=None):
        self.t += 0.01


def measurements(n: int) -> np.ndarray:
    """A smooth, busy measurement history (no plant: the same numbers for both)."""
    k = np.arange(n)[:, None]
    f = np.array([[0.7, 1.1, 0.3, 0.5, 0.9]])
    amp = np.array([[0.02, 0.03, 0.4, 0.2, 0.15]])
    y = amp * np.sin(0.01 * k * 2 * np.pi * f + np.array([[0.1, 0.7, 1.3, 0.2, 2.0]]))
    y[300:330, 1] = np.linspace(0.0, 0.25, 30)  # a lean past 6 deg: the watchdog's turn
    return y


def scenario(params) -> dict[int, list]:
    """Packets by period: updates (one refused), a rollback, a resend, a stalled transfer, a
    controller that leans the mast (the watchdog), requests that are refused."""
    pid, split_b, weak = blob_for("pid", params), blob_for("lqg-split", params), weak_pid(params)
    bad = bytearray(blob_for("lqg", params))
    bad[56:64] = struct.pack("<d", math.nan)
    ev: dict[int, list] = {}
    ev[20] = split(pid, 1)
    ev[80] = [RollbackRequest(update_id(pid), 2)]
    ev[85] = [RollbackRequest(update_id(pid), 2)]  # a resend: nothing
    ev[100] = split(bytes(bad), 3)
    ev[140] = split(split_b, 4)[::-1]  # in any order
    ev[200] = split(pid, 5)  # LQG split -> PID
    ev[260] = [RollbackRequest(12345, 6)]  # not in force
    ev[290] = split(weak, 7)  # then the lean at 300: the watchdog
    ev[360] = split(split_b, 8)[:2]  # stalls: incomplete after 5 s
    ev[900] = split(pid, 9)  # while fallen (periods 880..)
    ev[960] = [RollbackRequest(update_id(pid), 10)]  # the watchdog left no previous one
    return ev


def python_run(params, ys, events, fallen, builtin="lqg") -> list[tuple]:
    plant = ReplayPlant(params, ys[0])
    loop = ClosedLoop(load_blob(blob_for(builtin, params)), plant)
    ob = Onboard(loop, builtin)
    rows = []
    for k, y in enumerate(ys):
        plant.y = np.array(y)
        plant.status = "fallen" if fallen(k) else "ok"
        refs = np.array([0, 0, 0.3, 0.1, -0.05])
        for p in events.get(k, []):
            ob.take(p)
        ob.begin_period(0.01 * k, refs)
        s = loop.step(refs)
        f = ob.fields()
        rows.append((*s.U, *s.motors, f))
    return rows


@pytest.mark.parametrize("build", list(BUILDS))
def test_the_c_robot_runs_the_same_controllers_period_by_period(params, harness, build):
    ys = measurements(1000)
    events = scenario(params)
    def fallen(k: int) -> bool:
        return 880 <= k < 920
    lines = [f"obinit {blob_for('lqg', params).hex()} 6 10"]
    for k, y in enumerate(ys):
        for p in events.get(k, []):
            if isinstance(p, UpdateChunk):
                lines.append(f"obchunk {p.update_id} {p.transfer} {p.index} {p.count} "
                             f"{p.total} {p.data.hex()}")
            else:
                lines.append(f"obroll {p.from_id} {p.transfer}")
        lines.append(f"obperiod {0.01 * k!r} {int(fallen(k))} 0 0 0.3 0.1 -0.05 "
                     + " ".join(map(repr, map(float, y))))
    out = [a for a in run_batch(harness[build], lines) if a.startswith("period")]
    py = python_run(params, ys, events, fallen)
    assert len(out) == len(py) == 1000
    codes = {"pid": 1, "lqg": 2, "lqg-split": 3}
    family = {update_id(blob_for(n, params)): n for n in ("pid", "lqg-split")}
    family[update_id(weak_pid(params))] = "pid"
    states = []
    for k, (a, p) in enumerate(zip(out, py, strict=True)):
        w = a.split()[1:]
        c_cmd = np.array(list(map(float, w[:13])))
        np.testing.assert_allclose(c_cmd, np.array(p[:13], dtype=float), rtol=1e-9, atol=1e-6,
                                   err_msg=f"period {k}")
        f = p[13]
        want = [str(codes[family.get(f["controller_id"], "lqg")]), str(f["controller_id"]),
                repr(float(f["swap_time"])), str(f["update_id"]), str(f["update_transfer"]),
                str(int(f["update_state"])), str(UPDATE_REASON_CODES[f["update_reason"]]),
                str(f["update_chunks"])]
        got = w[13:]
        assert got[:2] == want[:2] and float(got[2]) == float(want[2]) and got[3:] == want[3:], (
            k, got, want)
        states.append((int(got[5]), int(got[6])))
    seen = {(s, r) for s, r in states}
    for want in ((3, 0), (4, 16), (2, 4), (4, 17), (1, 0), (2, 10), (2, 9), (2, 19), (2, 18)):
        assert want in seen, want  # every turn of the scenario was reached


@pytest.mark.parametrize("build", list(BUILDS))
def test_the_c_robot_swaps_to_a_preview_as_python_does(params, harness, build):
    """From the split LQG (built in) to ``lqg-preview --preview 5`` sent as an update at period
    150: the C robot's bumpless start and its steps give Python's commands and motor commands
    period by period (1e-9 relative), and its wheel command u_x, u_y is the split LQG's of the
    swap period for the N + 1 periods the delay line holds it."""
    N = 5
    ys = measurements(400)
    split_b = blob_for("lqg-split", params)
    prev_b = encode_blob(registry.build("lqg-preview", params, preview=N))
    events = {150: split(prev_b, 3)}
    lines = [f"obinit {split_b.hex()} 6 10"]
    for k, y in enumerate(ys):
        for p in events.get(k, []):
            lines.append(f"obchunk {p.update_id} {p.transfer} {p.index} {p.count} "
                         f"{p.total} {p.data.hex()}")
        lines.append(f"obperiod {0.01 * k!r} 0 0 0 0.3 0.1 -0.05 "
                     + " ".join(map(repr, map(float, y))))
    out = [a for a in run_batch(harness[build], lines) if a.startswith("period")]
    py = python_run(params, ys, events, lambda k: False, builtin="lqg-split")
    c = np.array([list(map(float, a.split()[1:14])) for a in out])
    p = np.array([row[:13] for row in py], dtype=float)
    np.testing.assert_allclose(c, p, rtol=1e-9, atol=1e-6)
    assert [a.split()[14] for a in out[149:152]] == ["3", "5", "5"]  # the swap at 150
    ref = python_run(params, ys, {}, lambda k: False, builtin="lqg-split")
    u_split = np.array(ref[150][3:5], dtype=float)  # what lqg-split would have commanded
    np.testing.assert_allclose(c[150:151 + N, 3:5], np.broadcast_to(u_split, (N + 1, 2)),
                               rtol=1e-9, atol=1e-6)
    assert np.abs(c[151 + N:160, 3:5] - u_split).max() > 1.0  # then its own commands


# ---------------------------------------------------------------------------- the onboard example
@pytest.mark.realtime
def test_the_onboard_example_takes_updates_from_the_console(params, tmp_path):
    """The console's session (keyed) sends the split LQG (state-space), then the PID set, then
    asks for a rollback: the C robot checks each, swaps it in (its telemetry names it, its
    commands change), and returns to the split LQG; a blob it must refuse it refuses."""
    from app.console import commands as cm
    from app.console.hardware import HardwareCore
    from app.console.loop import Session
    from app.link.keys import write_key_file
    from app.link.update import UpdateSender
    from controllers import lqg
    from controllers.export import cpp_header
    from tests.helpers import free_udp_port, wait_until
    from tests.test_c_link import C_DIR, STRICT

    @dataclass(frozen=True)
    class SendUnchecked(cm.Command):
        blob: bytes = b""
        label: str = ""

    class Console(HardwareCore):
        """The hardware console, and a command that sends a blob without the console's own
        check (applied on the session's thread, as every command): the robot decides."""

        def apply(self, cmd, now):
            if isinstance(cmd, SendUnchecked):
                self.update = UpdateSender(cmd.blob, self._next_transfer(), now, cmd.label)
            else:
                super().apply(cmd, now)

    d = lqg.design(params, "lqg")
    (tmp_path / "lqg.h").write_text(cpp_header("lqg", d.A_lqg, d.B_lqg, d.C_lqg, d.D_lqg, d.Ts,
                                               d.states, d.inputs, d.outputs))
    exe = compile_c(tmp_path / "onboard", [C_DIR / "onboard_example.c", LIB], STRICT,
                    extra=["-I", str(tmp_path)])
    key_file = write_key_file(tmp_path / "robot.key")
    tport, cport = free_udp_port(), free_udp_port()
    proc = subprocess.Popen([str(exe), "--listen", f"127.0.0.1:{cport}", "--console",
                             f"127.0.0.1:{tport}", "--key-file", str(key_file), "--duration",
                             "30"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    s = Session(Console(params, tport, ("127.0.0.1", cport), key=key_file.read_bytes()),
                clock=time.monotonic)
    s.start()

    def outcome(what):
        """The snapshot that reports the outcome of the transfer ``what`` (kind, label)."""
        def done():
            snap = s.latest
            u = snap.update
            return snap if u is not None and u.state != "pending" and (
                u.kind, u.label) == what else None
        return wait_until(done, timeout=5.0, interval=0.01, what=f"the outcome of {what}")

    def running(name, uid):
        wait_until(lambda: (s.latest.controller, s.latest.controller_id) == (name, uid),
                   timeout=2.0, interval=0.01, what=f"{name} ({uid:#x}) in the telemetry")

    try:
        wait_until(lambda: s.latest.robot_time is not None, timeout=10.0,
                   what="telemetry from the onboard example")
        assert s.latest.controller == "lqg" and s.latest.controller_id == 0
        split_b, pid = blob_for("lqg-split", params), blob_for("pid", params)
        s.submit(cm.SendController(None, split_b, "split"))
        snap = outcome(("update", "split"))
        assert snap.update.state == "in force" and snap.update.chunks_acked == 4
        running("lqg-split", update_id(split_b))
        s.submit(cm.SendController(None, pid, "pid"))
        assert outcome(("update", "pid")).update.state == "in force"
        running("pid", update_id(pid))
        s.submit(cm.RollbackController(None))
        snap = outcome(("rollback", ""))
        assert (snap.update.state, snap.update.reason) == ("rolled back", "requested")
        running("lqg-split", update_id(split_b))
        bad = bytearray(weak_pid(params))
        bad[40 + 24:40 + 32] = struct.pack("<d", 300.0)  # N = 300: an unstable filter
        s.submit(SendUnchecked(None, bytes(bad), "bad"))
        snap = outcome(("update", "bad"))
        assert (snap.update.state, snap.update.reason) == ("refused", "unstable")
        assert s.latest.controller_id == update_id(split_b)  # untouched
    finally:
        s.stop()
        proc.terminate()
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "3 controller swaps, 0 update packets dropped" in err, err
