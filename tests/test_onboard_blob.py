"""A controller as the robot runs it, in bytes (controllers/onboard.py): the LQGs and the PID
set written and read back exactly, named by their SHA-256, and every blob the robot must refuse
refused with its reason, in the documented order of the checks."""

from __future__ import annotations

import hashlib
import math
import struct

import numpy as np
import pytest

from app.link.protocol import UPDATE_MAX_BYTES, UPDATE_REASON_CODES
from controllers import registry
from controllers.mixing import Mixing
from controllers.onboard import (
    BOUNDS,
    CHECK_REASONS,
    HEADER_SIZE,
    MAX_STATES,
    ROLE_HELD,
    BlobError,
    StateSpaceRuntime,
    blob_for,
    blob_length,
    decode_blob,
    delay_lines,
    encode_blob,
    id_hex,
    load_blob,
    pivots_singular,
    power_norm_below_one,
    update_id,
)
from controllers.pid import PIDSet
from rada_model.names import Input

pytestmark = pytest.mark.pure

NAMES = ("lqg", "lqg-split", "lqg-preview", "pid")


@pytest.fixture(scope="module")
def blobs(params) -> dict[str, bytes]:
    return {n: blob_for(n, params) for n in NAMES}


def reason(blob: bytes, expected_id=None) -> str:
    with pytest.raises(BlobError) as ei:
        decode_blob(blob, expected_id)
    assert ei.value.reason in CHECK_REASONS
    return ei.value.reason


# ---------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("name", NAMES)
def test_a_blob_runs_exactly_the_design_it_was_made_from(params, blobs, name):
    """Decoded, the blob's controller gives the registry's design's commands bit for bit over
    200 periods of random references and measurements, starts bumplessly alike, and encodes
    to the same bytes again."""
    design = registry.build(name, params)
    blob = blobs[name]
    onboard = load_blob(blob, update_id(blob))
    assert type(onboard) is (PIDSet if name == "pid" else StateSpaceRuntime)
    assert onboard.mixer == design.mixer and onboard.Ts == design.Ts
    assert encode_blob(onboard) == blob
    rng = np.random.default_rng(4)
    z1, z2 = design.initial_state(), onboard.initial_state()
    for _ in range(200):
        r, y = rng.normal(0, 0.2, 5), rng.normal(0, 0.2, 5)
        (z1, u1), (z2, u2) = design.step(z1, r, y), onboard.step(z2, r, y)
        assert np.array_equal(u1, u2) and np.array_equal(z1, z2)
    x_hat, u_now = rng.normal(0, 0.1, 8), rng.normal(0, 3000, 5)
    r, y = rng.normal(0, 0.2, 5), x_hat[:5]
    np.testing.assert_allclose(onboard.bumpless_state(x_hat, u_now, r, y),
                               design.bumpless_state(x_hat, u_now, r, y), rtol=0, atol=1e-9)
    _, u_first = onboard.step(onboard.bumpless_state(x_hat, u_now, r, y), r, y)
    np.testing.assert_allclose(u_first, u_now, rtol=0, atol=1e-6)  # its first command: u_now


def test_sizes_ids_and_the_header(blobs):
    assert (len(blobs["lqg"]), len(blobs["lqg-split"]), len(blobs["pid"])) == (3368, 3368, 240)
    assert blob_length(1, MAX_STATES) <= UPDATE_MAX_BYTES  # the largest fits an update
    for b in blobs.values():
        uid = update_id(b)
        assert id_hex(uid) == hashlib.sha256(b).hexdigest()[:16] and len(id_hex(uid)) == 16
        assert b[:4] == b"RCTL" and b[4] == 1
    head = struct.unpack_from("<4sBBBBBBHHHddd", blobs["pid"])
    assert head[2:7] == (2, int(Mixing.ROBOT_FRAME), 1, 0, 0)  # pid, eq. 5.1, forward Euler
    assert head[7:10] == (10, 10, 5) and head[10] == 0.01
    head = struct.unpack_from("<4sBBBBBBHHHddd", blobs["lqg-split"])
    assert head[2:5] == (1, int(Mixing.YAW), 3) and head[7] == 13
    assert len({update_id(b) for b in blobs.values()}) == len(NAMES)


def test_weights_change_the_content_and_the_id(params):
    tuned = registry.build("pid", params, {n: {"P": 1.0, "I": 0.5, "D": 0.2, "N": 16.0}
                                          for n in ("roll", "pitch", "yaw", "x", "y")})
    assert update_id(encode_blob(tuned)) != update_id(blob_for("pid", params))


def test_controllers_the_robot_cannot_run_from_a_blob_are_not_encoded(params):
    with pytest.raises(ValueError, match="feedforward"):
        encode_blob(registry.build("lqg-pendulum-openloop", params))
    pid = registry.build("pid", params)
    from dataclasses import replace
    with pytest.raises(ValueError, match="Ts = 0.02"):
        encode_blob(replace(pid, Ts=0.02))
    with pytest.raises(ValueError, match="cannot send controller"):
        encode_blob(replace(pid, name="other"))
    with pytest.raises(ValueError, match=r"^lqg-preview with a preview of 10 periods has 33 "
                                         r"states; the robot holds at most 32 "
                                         r"\(RADA_MAX_STATES\): --preview 0..9 on the robot$"):
        encode_blob(registry.build("lqg-preview", params, preview=10))


# ---------------------------------------------------------------------------- delay lines
@pytest.fixture(scope="module")
def previews(params) -> dict[int, tuple]:
    """N -> (the design, its blob) for the previews the robot holds at both ends and between."""
    out = {}
    for n in (1, 5, 9):
        rt = registry.build("lqg-preview", params, preview=n)
        out[n] = (rt, encode_blob(rt))
    return out


@pytest.mark.parametrize("n", [1, 5, 9])
def test_a_preview_blob_round_trips_with_its_delay_lines(previews, n):
    """The blob of ``lqg-preview --preview N`` decodes to the same matrices and roles (the
    buffer's states held commands of u_x and u_y, role 32 + j), its lines found from the blob
    alone (newest first: slot 0 .. slot N-1), and runs the design's numbers bit for bit."""
    rt, blob = previews[n]
    d = decode_blob(blob, update_id(blob))
    assert d.n_states == 13 + 2 * n and len(blob) == blob_length(1, 13 + 2 * n)
    for a, b in zip((d.A, d.B, d.C, d.D), rt.state_space(), strict=True):
        assert np.array_equal(a, b)
    roles = list(d.roles)
    assert roles[13:] == [ROLE_HELD + int(Input.X), ROLE_HELD + int(Input.Y)] * n
    assert [r for r in roles[:13] if r < ROLE_HELD] == roles[:13]
    lines = delay_lines(d.roles, d.A, d.B, d.C, d.D)
    assert lines == {int(Input.X): tuple(rt.buffer_index[0::2]),
                     int(Input.Y): tuple(rt.buffer_index[1::2])}
    onboard = load_blob(blob)
    assert onboard.held_index == rt.held_index and encode_blob(onboard) == blob
    rng = np.random.default_rng(n)
    z1, z2 = rt.initial_state(), onboard.initial_state()
    for _ in range(100):
        r, y = rng.normal(0, 0.2, 5), rng.normal(0, 0.2, 5)
        (z1, u1), (z2, u2) = rt.step(z1, r, y), onboard.step(z2, r, y)
        assert np.array_equal(u1, u2) and np.array_equal(z1, z2)


def _forge_rows(blob: bytes, n: int, rows: dict) -> bytes:
    """The blob with whole rows replaced: {("A" | "B" | "C" | "D", i): row}."""
    for (matrix, i), row in rows.items():
        for j, value in enumerate(row):
            blob = set_entry(blob, matrix, i, j, float(value), n)
    return blob


@pytest.mark.parametrize("case", ["two-newest", "cycle", "branch", "leaky", "fed", "output",
                                  "output-d", "other-input"])
def test_held_states_that_are_not_a_delay_line_are_form(previews, case):
    """Forged from the N = 5 blob (states 13..22: slot k's u_x at 13 + 2 k, u_y at 14 + 2 k):
    each is refused as ``form`` naming its delay line."""
    rt, blob = previews[5]
    n = rt.n_states
    A = rt.A
    x = list(rt.buffer_index[0::2])  # u_x's line, newest first

    def unit(k):
        e = np.zeros(n)
        e[k] = 1.0
        return e
    forged = {
        "two-newest": {("A", x[2]): A[x[0]]},  # a second state computed, not copied
        "cycle": {("A", x[1]): unit(x[2])},  # x1 <- x2 <- x1: a loop beside the line
        "branch": {("A", x[2]): unit(x[0])},  # two states copy the newest
        "leaky": {("A", x[3]): 0.999 * unit(x[2])},  # not a copy: a second newest
        "fed": {("B", x[3]): np.eye(10)[7] * 1e-3},  # a copy fed by a measurement
        "output": {("C", int(Input.X)): unit(x[3])},  # U_x is not the oldest state
        "output-d": {("D", int(Input.X)): np.eye(10)[0]},  # U_x has a direct term
        "other-input": {("A", x[1]): unit(rt.buffer_index[1])},  # copies u_y's newest
    }[case]
    with pytest.raises(BlobError, match=r"^form: (input 3's held states .* are not a delay "
                                        r"line|U_3 is not its delay line's oldest state)") as ei:
        decode_blob(_forge_rows(blob, n, forged))
    assert ei.value.reason == "form"


def test_a_singular_bumpless_solve_with_delay_lines_is_form(previews):
    """With a delay line the solve's rows of u_x, u_y are the newest states' rows of A: with
    the integrators taken out of u_x's newest row (the entering command no longer depends on
    them) no start continues u_x, refused; C's rows alone were singular all along."""
    rt, blob = previews[5]
    ii = [zi for zi, _ in rt.integrator_index]
    assert pivots_singular(rt.C[:, ii])  # why the solve is not C's alone
    h = rt.buffer_index[0]
    forged = blob
    for i in ii:
        forged = set_entry(forged, "A", h, i, 0.0, 23)
    with pytest.raises(BlobError, match="^form: the bumpless start's solve on the integrators "
                                        r"\(C's rows, the delay lines' newest rows of A\) is "
                                        "singular$"):
        decode_blob(forged)
    assert decode_blob(blob).n_states == 23


def test_a_held_states_rows_are_bounded_as_commands(previews):
    """A held state's rows of A and B compute a command [PWM]: bounded as C is (1e9), the
    others as A is (1e4)."""
    rt, blob = previews[1]
    h = rt.buffer_index[0]
    assert np.abs(rt.A[h]).max() > BOUNDS["A"]  # the design's own regulator row
    assert decode_blob(set_entry(blob, "A", h, 0, 0.9 * BOUNDS["C"], 15)).n_states == 15
    assert reason(set_entry(blob, "A", h, 0, 1.1 * BOUNDS["C"], 15)) == "bounds"
    assert reason(set_entry(blob, "B", h, 0, 1.1 * BOUNDS["C"], 15)) == "bounds"
    assert reason(set_entry(blob, "A", 0, 0, 1.1 * BOUNDS["A"], 15)) == "bounds"


def test_every_check_reason_has_a_wire_code():
    assert set(CHECK_REASONS) | {"fallen", "incomplete"} <= set(UPDATE_REASON_CODES)
    assert CHECK_REASONS[0] == "id" and CHECK_REASONS[-1] == "unstable"


# ---------------------------------------------------------------------------- refusals
def patched(blob: bytes, fmt: str, offset: int, *values) -> bytes:
    return blob[:offset] + struct.pack("<" + fmt, *values) + blob[offset + struct.calcsize(
        "<" + fmt):]


def a_offset(n: int) -> int:
    return HEADER_SIZE + n + (-n % 8)


def set_entry(blob: bytes, matrix: str, i: int, j: int, value: float, n: int = 13) -> bytes:
    """The state-space blob with ``matrix[i, j] = value``."""
    sizes = {"A": (n, n), "B": (n, 10), "C": (5, n), "D": (5, 10)}
    off = a_offset(n)
    for name in "ABCD":
        r, c = sizes[name]
        if name == matrix:
            return patched(blob, "d", off + 8 * (i * c + j), value)
        off += 8 * r * c
    raise AssertionError(matrix)


def test_the_id_must_match_the_content(blobs):
    b = blobs["lqg"]
    assert decode_blob(b, update_id(b)).name == "lqg"
    assert reason(b, update_id(b) ^ 1) == "id"
    assert reason(b[:-1] + bytes([b[-1] ^ 1]), update_id(b)) == "id"  # one bit of content


@pytest.mark.parametrize("mutate", [
    lambda b: b"XCTL" + b[4:],  # magic
    lambda b: b[:4] + b"\x02" + b[5:],  # format number
    lambda b: b[:5] + b"\x07" + b[6:],  # kind
    lambda b: b[:6] + b"\x05" + b[7:],  # mixing
    lambda b: b[:7] + b"\x04" + b[8:],  # controller 4 (open loop) cannot be sent
    lambda b: b[:7] + b"\x01" + b[8:],  # pid in a state-space blob
    lambda b: b[:8] + b"\x01" + b[9:],  # a discretisation on a state-space blob
    lambda b: b[:-1],  # one byte short
    lambda b: b + b"\x00" * 8,  # one value too many
    lambda b: b[:HEADER_SIZE] + b"\x63" + b[HEADER_SIZE + 1:],  # an unknown state role
    lambda b: b[:HEADER_SIZE + 13] + b"\x01" + b[HEADER_SIZE + 14:],  # nonzero role padding
    lambda b: b[:20],  # shorter than the header
], ids=["magic", "format", "kind", "mixing", "code", "code-kind", "discretization", "short",
        "long", "role", "padding", "header"])
def test_malformed_blobs_are_format(blobs, mutate):
    assert reason(mutate(blobs["lqg"])) == "format"


@pytest.mark.parametrize("field, value", [("n_in", 12), ("n_out", 4), ("n", 0), ("n", 33)])
def test_sizes_other_than_the_robots_are_size(blobs, field, value):
    b = blobs["lqg"]
    off = {"n": 10, "n_in": 12, "n_out": 14}[field]
    assert reason(patched(b, "H", off, value)) == "size"
    assert reason(patched(blobs["pid"], "H", 10, 9)) == "size"  # a PID set has 10 states


@pytest.mark.parametrize("ts", [0.02, 0.0100001, math.nan, math.inf])
def test_another_period_is_period(blobs, ts):
    for name in NAMES:
        assert reason(patched(blobs[name], "d", 16, ts)) == "period"


def test_the_checks_come_in_their_order(blobs):
    b = set_entry(patched(blobs["lqg"], "d", 16, 0.02), "A", 0, 0, math.nan)
    assert reason(b) == "period"  # before the NaN
    b = set_entry(set_entry(blobs["lqg"], "A", 0, 0, 1e300), "C", 0, 0, math.nan)
    assert reason(b) == "nonfinite"  # before the bound
    b = set_entry(set_entry(blobs["lqg"], "A", 0, 0, 1e5), "A", 8, 8, 0.5)
    assert reason(b) == "bounds"  # before the form


@pytest.mark.parametrize("matrix", "ABCD")
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_nonfinite_entries_are_nonfinite(blobs, matrix, value):
    assert reason(set_entry(blobs["lqg"], matrix, 2, 3, value)) == "nonfinite"


@pytest.mark.parametrize("off, value", [(24, math.nan), (32, math.inf)])
def test_a_nonfinite_mixer_is_nonfinite(blobs, off, value):
    assert reason(patched(blobs["pid"], "d", off, value)) == "nonfinite"


@pytest.mark.parametrize("matrix, value", [("A", 2e4), ("B", -1.5e4), ("C", 2e9), ("D", -1e10),
                                           ("A", 1e308)])
def test_huge_entries_are_bounds(blobs, matrix, value):
    assert reason(set_entry(blobs["lqg"], matrix, 1, 2, value)) == "bounds"


@pytest.mark.parametrize("off, value", [(24, -1.0), (24, 30001.0), (32, 70000.0)])
def test_a_mixer_out_of_bounds_is_bounds(blobs, off, value):
    assert reason(patched(blobs["lqg"], "d", off, value)) == "bounds"


@pytest.mark.parametrize("loop, k, value, why", [
    (0, 0, -1.0, "bounds"), (4, 1, 2e7, "bounds"), (2, 3, 2e4, "bounds"),
    (1, 3, 0.0, "form"),  # D > 0 and no filter
    (0, 3, 250.0, "unstable"),  # forward Euler: N T = 2.5, the filter's pole at -1.5
    (0, 0, math.nan, "nonfinite")])
def test_pid_gains_the_robot_refuses(blobs, loop, k, value, why):
    assert reason(patched(blobs["pid"], "d", HEADER_SIZE + 8 * (4 * loop + k), value)) == why


@pytest.mark.parametrize("limit", [0.0, -5.0, 70000.0])
def test_pid_limits_out_of_bounds(blobs, limit):
    assert reason(patched(blobs["pid"], "d", HEADER_SIZE + 8 * 20 + 16, limit)) == "bounds"


def test_integrators_must_be_eq_6_21s(blobs):
    b = blobs["lqg"]  # states 8..12 integrate outputs 0..4
    assert reason(set_entry(b, "A", 9, 9, 1.001)) == "form"  # a leaky integrator
    assert reason(set_entry(b, "A", 9, 2, 0.01)) == "form"  # fed by an estimate
    assert reason(set_entry(b, "B", 9, 1, 0.02)) == "form"  # another gain on the error
    assert reason(set_entry(b, "B", 9, 7, 0.01)) == "form"  # another output's error
    roles = bytearray(b)
    roles[HEADER_SIZE + 9] = roles[HEADER_SIZE + 8]  # two integrators of output 0
    assert reason(bytes(roles)) == "form"
    roles = bytearray(b)
    roles[HEADER_SIZE + 9] = 255  # output 1 not integrated
    assert reason(bytes(roles)) == "form"
    singular = b
    for i in range(5):
        singular = set_entry(singular, "C", i, 9, 0.0)  # no integrator drives any command
    assert reason(singular) == "form"
    tiny = set_entry(b, "B", 9, 1, 0.01 + 1e-13)  # within the tolerance: the same integrator
    assert decode_blob(tiny).name == "lqg"


def test_unstable_own_dynamics_are_unstable(params, blobs):
    """The estimator-regulator block (A without its integrators) must decay; scaled until its
    spectral radius passes 1 the blob is refused, just below it taken."""
    design = registry.build("lqg", params)
    A = design.A.copy()
    est = list(range(8))
    rho = max(abs(np.linalg.eigvals(A[np.ix_(est, est)])))
    assert 0.5 < rho < 0.9  # the thesis's design: 0.835
    for factor, ok in ((0.99 / rho, True), (1.02 / rho, False), (3.0, False)):
        b = blobs["lqg"]
        scaled = A[np.ix_(est, est)] * factor
        for i in est:
            for j in est:
                b = set_entry(b, "A", i, j, scaled[i, j])
        if ok:
            assert decode_blob(b).n_states == 13, factor
        else:
            assert reason(b) == "unstable", factor


def test_the_stability_test_agrees_with_the_eigenvalues():
    rng = np.random.default_rng(7)
    for _ in range(300):
        n = int(rng.integers(1, 14))
        M = rng.normal(size=(n, n))
        M *= rng.uniform(0.2, 1.5) / max(abs(np.linalg.eigvals(M)))
        rho = max(abs(np.linalg.eigvals(M)))
        got = power_norm_below_one(M)
        if rho >= 1.0:
            assert not got, rho  # never passes an unstable matrix
        elif rho < 0.97:
            assert got, rho  # and passes anything clearly stable
    assert not power_norm_below_one(np.array([[1e200]]))  # overflow: not stable
    assert power_norm_below_one(np.zeros((3, 3)))


def test_the_singularity_test():
    assert not pivots_singular(np.eye(5)) and pivots_singular(np.zeros((5, 5)))
    m = np.eye(5)
    m[4] = m[3]
    assert pivots_singular(m) and pivots_singular(np.ones((5, 4)))


def test_the_bounds_are_documented():
    from pathlib import Path
    doc = (Path(__file__).resolve().parent.parent / "docs" / "telemetry.md").read_text()
    for key in BOUNDS:
        assert f"`{key}`" in doc, key
    for r in CHECK_REASONS:
        assert f"| `{r}` |" in doc, r
