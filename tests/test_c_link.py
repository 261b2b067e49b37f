"""The robot's end in C (static/c/rada_link.c): strict C99 builds and sanitizer builds, SHA-256
and HMAC-SHA256 against the FIPS 180-4 and RFC 4231 vectors, datagrams exchanged with the Python
end both ways (keyed and unkeyed, the session handshake included), the Python fuzz corpus fed to
the C decoder with identical verdicts and no sanitizer report, and the onboard example run
against the Python console over loopback.

The harness ``tests/c/link_harness.c`` answers one line per command line (see its header).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import random
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from app.link.auth import Endpoint
from app.link.protocol import (
    AGE_BOUND_S,
    CHALLENGE_PERIOD_S,
    DROP_REASONS,
    HEARTBEAT_TIMEOUT_S,
    HOLD_S,
    KEY_SIZE,
    SEQ_MOD,
    TELEMETRY_RATE_HZ,
    TELEMETRY_SIZE,
    TELEMETRY_TAGGED_SIZE,
    UPDATE_REASON_CODES,
    UPDATE_REASONS,
    CommandPacket,
    Flag,
    PacketType,
    RollbackRequest,
    Telemetry,
    UpdateChunk,
    commanded_refs,
    decode_frame,
)
from app.link.sockets import CommandSender, TelemetryReceiver
from controllers import registry
from tests.helpers import free_udp_port
from tests.linkkit import (
    CORPUS_KEY,
    KEY,
    Relay,
    link_corpus,
    make_command,
    make_telemetry,
    previous_challenge,
    run_corpus,
    splitmix64,
)

ROOT = Path(__file__).resolve().parent.parent
C_DIR = ROOT / "static" / "c"
LIB = C_DIR / "rada_link.c"
HARNESS = ROOT / "tests" / "c" / "link_harness.c"
CC = shutil.which("cc") or shutil.which("gcc")
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler (cc) on PATH; "
                                                   "./dev test installs Debian's")
STRICT = ["-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-O2"]
SANITIZED = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-O1", "-g",
             "-fsanitize=address,undefined", "-fno-omit-frame-pointer",
             "-fno-sanitize-recover=all"]
BUILDS = {"strict": STRICT, "sanitized": SANITIZED}
SAN_ENV = {"ASAN_OPTIONS": "halt_on_error=1:detect_leaks=1:abort_on_error=0",
           "UBSAN_OPTIONS": "halt_on_error=1:print_stacktrace=1"}
TEL, CMD = PacketType.TELEMETRY, PacketType.COMMAND
SAN_MARKS = ("AddressSanitizer", "runtime error", "LeakSanitizer", "UndefinedBehavior")


def compile_c(out: Path, sources, flags, extra=()) -> Path:
    r = subprocess.run([CC, *flags, "-I", str(C_DIR), *extra, "-o", str(out),
                        *map(str, sources), "-lm"], capture_output=True, text=True)
    assert r.returncode == 0 and not r.stderr, r.stderr
    return out


@pytest.fixture(scope="module")
def harness(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("c")
    return {name: compile_c(d / f"harness_{name}", [HARNESS, LIB], flags)
            for name, flags in BUILDS.items()}


def _env() -> dict:
    return {**os.environ, **SAN_ENV}


def run_batch(exe: Path, lines: list[str]) -> list[str]:
    """Run the harness on ``lines``; its answers (no sanitizer report, exit 0)."""
    r = subprocess.run([str(exe)], input="\n".join(lines) + "\n", capture_output=True,
                       text=True, env=_env(), timeout=300)
    assert not any(m in r.stderr for m in SAN_MARKS), r.stderr[-3000:]
    assert r.returncode == 0, (r.returncode, r.stderr[-3000:])
    out = r.stdout.splitlines()
    assert len(out) == len(lines), (len(out), len(lines), out[-3:])
    return out


class Harness:
    """The harness as a live process: :meth:`ask` one line, get one line."""

    def __init__(self, exe: Path) -> None:
        self.p = subprocess.Popen([str(exe)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True, bufsize=1, env=_env())

    def ask(self, line: str) -> str:
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()
        answer = self.p.stdout.readline().rstrip("\n")
        assert answer and not answer.startswith("error"), (line[:80], answer,
                                                           self.p.stderr.read()[-2000:]
                                                           if not answer else "")
        return answer

    def close(self) -> None:
        self.p.stdin.close()
        err = self.p.stderr.read()
        assert self.p.wait(timeout=30) == 0 and not any(m in err for m in SAN_MARKS), err

    # -- the robot's side, at the robot's time :attr:`now` (still unless a test moves it)
    now = 1000.0

    def clock(self) -> float:
        return self.now

    def init(self, key: bytes | None, seed: int | None) -> None:
        assert self.ask(f"init {key.hex() if key else '-'} "
                        f"{seed if seed is not None else '-'} {self.now!r}") == "ok"

    def command(self, datagram: bytes) -> str:
        """``"accept"`` or the drop reason."""
        a = self.ask(f"pkt {datagram.hex() or '-'} {self.now!r}").split()
        return "accept" if a[0] == "accept" else a[1]

    def command_fields(self, datagram: bytes) -> list[str]:
        """``accept command seq timestamp psi xdot ydot stop heartbeat drawn_at`` (the first
        word dropped: ``command ...``) or ``drop REASON``."""
        a = self.ask(f"pkt {datagram.hex() or '-'} {self.now!r}").split()
        return ["accept", *a[2:]] if a[0] == "accept" else a

    def telemetry(self, t: Telemetry) -> bytes:
        vals = [t.timestamp, *t.y, *t.positions, *t.U, *t.motors, *t.refs, *t.batteries]
        line = " ".join(["tel", repr(self.now), *map(repr, map(float, vals)),
                         str(registry.code_of(t.controller)), str(int(t.flags)),
                         str(t.last_command_seq), str(t.controller_id), repr(t.swap_time),
                         str(t.update_id), str(t.update_transfer), str(int(t.update_state)),
                         str(UPDATE_REASON_CODES[t.update_reason]), str(t.update_chunks)])
        return bytes.fromhex(self.ask(line).split()[1])

    def state(self) -> dict:
        f = self.ask("state").split()[1:]
        names = ["my_session", "my_challenge", "previous_challenge", "has_peer", "peer_session",
                 "peer_challenge", "tx_seq", "accepted"]
        out = dict(zip(names, map(int, f[:8]), strict=False))
        out["dropped"] = dict(zip(DROP_REASONS, map(int, f[8:]), strict=False))
        return out


@pytest.fixture(params=list(BUILDS))
def c_robot(request, harness):
    h = Harness(harness[request.param])
    yield h
    h.close()


# ---------------------------------------------------------------------------- builds
def test_the_library_is_strict_c99_without_mutable_globals_or_allocation(tmp_path):
    obj = tmp_path / "rada_link.o"
    r = subprocess.run([CC, *STRICT, "-Wconversion", "-Wshadow", "-Wstrict-prototypes",
                        "-Wmissing-prototypes", "-Wcast-qual", "-c", "-o", str(obj), str(LIB)],
                       capture_output=True, text=True)
    assert r.returncode == 0 and not r.stderr, r.stderr
    sections = subprocess.run(["size", "-A", str(obj)], capture_output=True, text=True,
                              check=True).stdout
    writable = {w[0]: int(w[1]) for w in map(str.split, sections.splitlines()[2:])
                if len(w) == 3 and (w[0].startswith((".data", ".bss", ".tbss", ".tdata"))
                                    and not w[0].startswith(".data.rel.ro"))}
    assert writable and not any(writable.values()), sections  # no mutable globals
    nm = subprocess.run(["nm", str(obj)], capture_output=True, text=True, check=True).stdout
    undefined = {line.split()[-1] for line in nm.splitlines() if line.split()[0] == "U"}
    assert not undefined & {"malloc", "calloc", "realloc", "free"}, undefined
    assert undefined <= {"memcpy", "memset", "memcmp", "memmove", "fopen", "fread", "fclose",
                         "time", "clock", "fabs", "cos", "sin", "sincos",  # (libm: PID, mixing)
                         "__stack_chk_fail"}, undefined
    # the header is usable from C++ too
    r = subprocess.run(["g++", "-std=c++17", "-Wall", "-Wextra", "-Werror", "-fsyntax-only",
                        "-x", "c++", "-I", str(C_DIR), "-"], input='#include "rada_link.h"\n',
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_drop_codes_name_the_python_reasons(c_robot):
    assert c_robot.ask("name 0") == "name accepted"
    for i, reason in enumerate(DROP_REASONS, start=1):
        assert c_robot.ask(f"name {-i}") == f"name {reason}"
    assert c_robot.ask(f"name {-len(DROP_REASONS) - 1}") == "name unknown"
    assert c_robot.ask("name 1") == "name unknown"


# ---------------------------------------------------------------------------- SHA-256, HMAC
FIPS = [  # FIPS 180-4 / NIST CSRC examples for SHA-256
    (b"abc", "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"),
    (b"abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq",
     "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1"),
    (b"abcdefghbcdefghicdefghijdefghijkefghijklfghijklmghijklmnhijklmnoijklmnopjklmnopqklmnopqr"
     b"lmnopqrsmnopqrstnopqrstu",
     "cf5b16a778af8380036ce59e7b0492370b249b11e8f07a51afac45037afee9d1"),
    (b"", "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855"),
]
RFC4231 = [  # (key, data, HMAC-SHA-256; case 5 truncated to 128 bits)
    (b"\x0b" * 20, b"Hi There",
     "b0344c61d8db38535ca8afceaf0bf12b881dc200c9833da726e9376c2e32cff7"),
    (b"Jefe", b"what do ya want for nothing?",
     "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"),
    (b"\xaa" * 20, b"\xdd" * 50,
     "773ea91e36800e46854db8ebd09181a72959098b3ef8c122d9635514ced565fe"),
    (bytes(range(1, 26)), b"\xcd" * 50,
     "82558a389a443c0ea4cc819899f2083a85f0faa3e578f8077a2e3ff46729665b"),
    (b"\x0c" * 20, b"Test With Truncation", "a3b6167473100ee06e0c796c2955552b"),
    (b"\xaa" * 131, b"Test Using Larger Than Block-Size Key - Hash Key First",
     "60e431591ee0b67f0d8a26aacbf5b77f8e0bc6213728c5140546040f0ee37f54"),
    (b"\xaa" * 131, b"This is a test using a larger than block-size key and a larger than "
                    b"block-size data. The key needs to be hashed before being used by the "
                    b"HMAC algorithm.",
     "9b09ffa71b942fcb27635fbcd5b0e944bfdc63644f0713938a7f51535c3a35e2"),
]


def test_sha256_matches_the_fips_180_4_examples(c_robot):
    for msg, digest in FIPS:
        assert c_robot.ask(f"sha {msg.hex() or '-'}") == f"sha {digest}"
        assert hashlib.sha256(msg).hexdigest() == digest
    million = "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0"
    assert c_robot.ask("sharep 61 1000000") == f"sha {million}"  # fed 1 byte at a time
    assert c_robot.ask(f"sharep {(b'a' * 1000).hex()} 1000") == f"sha {million}"
    rng = random.Random(3)  # every length around the block and padding boundaries
    for n in [*range(130), 1000, 4096]:
        msg = rng.randbytes(n)
        assert c_robot.ask(f"sha {msg.hex() or '-'}") == f"sha {hashlib.sha256(msg).hexdigest()}"


@pytest.mark.parametrize("case", range(1, 8))
def test_hmac_sha256_matches_rfc_4231(c_robot, case):
    key, data, want = RFC4231[case - 1]
    got = c_robot.ask(f"hmac {key.hex()} {data.hex()}").split()[1]
    assert got[:len(want)] == want


# ---------------------------------------------------------------------------- packets
WIRE_CODES = (0,) + tuple(registry.code_of(n) for n in registry.names("onboard"))
"""The controller codes a robot may report (0: none; its onboard controllers)."""


def random_telemetry(rng: random.Random, k: int) -> Telemetry:
    def f32(x):
        return float(np.float32(x))

    return Telemetry(
        y=[rng.uniform(-12, 12), rng.uniform(-12, 12), rng.uniform(-12, 12),
           rng.gauss(0, 100), rng.gauss(0, 1e-9)],
        positions=[rng.gauss(0, 1e6), -0.0], U=[rng.gauss(0, 1e4) for _ in range(5)],
        motors=[f32(rng.uniform(-65535, 65535)) for _ in range(8)],
        refs=[rng.uniform(-12, 12) for _ in range(3)] + [rng.gauss(0, 1), 5e-324],
        batteries=[f32(rng.uniform(0, 60)), 60.0], controller=rng.choice(WIRE_CODES),
        flags=rng.randrange(1 << 16), last_command_seq=rng.randrange(SEQ_MOD),
        timestamp=rng.uniform(0, 1e9) + k, controller_id=rng.getrandbits(64),
        swap_time=rng.uniform(-1e6, 1e9), update_id=rng.getrandbits(64),
        update_transfer=rng.randrange(SEQ_MOD), update_state=rng.randrange(5),
        update_reason=rng.choice(list(UPDATE_REASONS)), update_chunks=rng.randrange(1 << 16))


@pytest.mark.parametrize("key", [KEY, None], ids=["keyed", "unkeyed"])
def test_c_telemetry_is_byte_identical_to_python_and_decodes(c_robot, key):
    c_robot.init(key, 42)
    st = c_robot.state()
    robot = Endpoint(CMD, key, random64=splitmix64(42), clock=c_robot.clock)  # the same draws
    assert (robot.my_session, robot.my_challenge) == (st["my_session"], st["my_challenge"])
    rng = random.Random(5)
    for k in range(200):
        t = random_telemetry(rng, k)
        data = c_robot.telemetry(t)
        assert len(data) == (TELEMETRY_TAGGED_SIZE if key else TELEMETRY_SIZE)
        assert data == robot.seal(t, k)  # same header, payload and trailer, byte for byte
        header, d = decode_frame(data, key, TEL)
        assert d == Telemetry(**{**_fields(t), "seq": k})
        assert (header.seq, header.session, header.challenge, header.echo) == (
            k, st["my_session"], st["my_challenge"], 0)
    assert c_robot.state()["tx_seq"] == 200


def _fields(t: Telemetry) -> dict:
    return dict(y=t.y, positions=t.positions, U=t.U, motors=t.motors, refs=t.refs,
                batteries=t.batteries, controller=t.controller, flags=t.flags,
                last_command_seq=t.last_command_seq, timestamp=t.timestamp,
                controller_id=t.controller_id, swap_time=t.swap_time, update_id=t.update_id,
                update_transfer=t.update_transfer, update_state=t.update_state,
                update_reason=t.update_reason, update_chunks=t.update_chunks)


@pytest.mark.parametrize("key", [KEY, None], ids=["keyed", "unkeyed"])
def test_python_console_and_c_robot_handshake_and_exchange_commands(c_robot, key):
    """A Python console Endpoint and the C rada_link: the handshake in both orders, commands
    with identical fields, restarts of either end, and replays refused."""
    rng = random.Random(9)
    console = Endpoint(TEL, key, random64=lambda: rng.getrandbits(64), clock=c_robot.clock)
    c_robot.init(key, None)  # seeded from /dev/urandom
    seq = [1]

    def cmd(**kw) -> bytes:
        d = console.seal(make_command(seq[0] % 40, seq=seq[0], **kw))
        seq[0] += 1
        return d

    def tel() -> str:
        r = console.open(c_robot.telemetry(make_telemetry(seq[0] % 50)))
        return "accept" if r.accepted else r.reason

    stale = "stale_session" if key else "accept"
    # the console speaks first: its command echoes 0
    assert (c_robot.command(cmd()), tel(), c_robot.command(cmd())) == (stale, "accept",
                                                                        "accept")
    recorded = []
    for k in range(30):
        c = make_command(k, seq=seq[0], psi_ref=0.01 * k, xdot_ref=-0.5 + k / 7, stop=k == 7)
        d = console.seal(c)
        seq[0] += 1
        recorded.append(d)
        fields = c_robot.command_fields(d)
        assert fields[0] == "accept"
        assert [int(fields[1]), float(fields[2]), float(fields[3]), float(fields[4]),
                float(fields[5]), bool(int(fields[6])), int(fields[7]), float(fields[8])] == [
            c.seq, c.timestamp, c.psi_ref, c.xdot_ref, c.ydot_ref, c.stop, c.heartbeat,
            c_robot.now]  # keyed: drawn at this still instant; unkeyed: the arrival
        assert tel() == "accept"
    st = c_robot.state()
    assert (st["has_peer"], st["peer_session"]) == (1, console.my_session)
    assert st["peer_challenge"] == console.my_challenge
    assert console.peer_session == st["my_session"]
    assert [c_robot.command(d) for d in recorded[-3:]] == ["duplicate"] * 3
    # the C robot restarts (new session id and challenges)
    c_robot.init(key, None)
    if key:
        assert tel() == "stale_session"  # echo 0; the console keeps its peer
        assert c_robot.command(cmd()) == "stale_session"  # the robot bootstraps
    assert tel() == "accept" and c_robot.command(cmd()) == "accept" and tel() == "accept"
    if key:
        assert [c_robot.command(d) for d in recorded] == ["stale_session"] * 30
    # the Python console restarts
    old = console
    console = Endpoint(TEL, key, random64=lambda: rng.getrandbits(64), clock=c_robot.clock)
    if key:
        assert (c_robot.command(cmd()), tel()) == ("stale_session", "stale_session")
    assert (c_robot.command(cmd()), tel(), c_robot.command(cmd())) == ("accept",) * 3
    if key:
        replay = old.seal(make_command(1, seq=10**6))
        assert c_robot.command(replay) == "stale_session"
    assert c_robot.state()["dropped"]["bad_tag"] == 0


def test_the_c_robot_starts_first_too(c_robot):
    console = Endpoint(TEL, KEY, clock=c_robot.clock)
    c_robot.init(KEY, 7)
    def tel():
        return console.open(c_robot.telemetry(make_telemetry(1))).reason

    assert tel() == "stale_session"  # echo 0: the console bootstraps
    assert c_robot.command(console.seal(make_command(1, seq=1))) == "accept"
    assert tel() is None
    assert c_robot.command(console.seal(make_command(2, seq=2))) == "accept"
    # the key decides: an unkeyed console and the keyed robot refuse each other
    plain = Endpoint(TEL, None, clock=c_robot.clock)
    assert c_robot.command(plain.seal(make_command(3, seq=3))) == "unauthenticated"
    assert plain.open(c_robot.telemetry(make_telemetry(2))).reason == "unexpected_tag"
    c_robot.init(None, 7)
    assert c_robot.command(console.seal(make_command(4, seq=4))) == "unexpected_tag"


# ---------------------------------------------------------------------------- the corpus
def corpus_lines(entries: list[tuple], key: bytes | None) -> list[str]:
    k = key.hex() if key else "-"
    out = []
    for e in entries:
        if e[0] == "init":
            out.append(f"init {k} {e[1]} {e[2]!r}")
        elif e[0] == "tick":
            out.append(f"tick {e[1]!r}")
        else:
            out.append(f"pkt {e[1].hex() or '-'} {e[3]!r}")
    return out + ["state"]


def packet_words(rec, now: float) -> list:
    """What the harness prints for an accepted packet, from the Python verdict (``drawn_at``:
    the echoed challenge's draw time, or the arrival without a key)."""
    p = rec.packet
    if isinstance(p, CommandPacket):
        drawn = rec.echo_drawn_at if rec.echo_drawn_at is not None else now
        return ["accept", "command", p.seq, p.timestamp, p.psi_ref, p.xdot_ref, p.ydot_ref,
                int(p.stop), p.heartbeat, drawn]
    if isinstance(p, UpdateChunk):
        return ["accept", "update", p.seq, p.timestamp, p.update_id, p.transfer, p.index,
                p.count, p.total, len(p.data), p.data.hex() or "-"]
    return ["accept", "rollback", p.seq, p.timestamp, p.from_id, p.transfer]


def parse_words(line: str) -> list:
    w = line.split()
    if w[0] != "accept":
        return w
    conv = {"command": (int, float, float, float, float, int, int, float),
            "update": (int, float, int, int, int, int, int, int, str),
            "rollback": (int, float, int, int)}[w[1]]
    return w[:2] + [f(x) for f, x in zip(conv, w[2:], strict=True)]


@pytest.mark.parametrize("build", list(BUILDS))
@pytest.mark.parametrize("key", [CORPUS_KEY, None], ids=["keyed", "unkeyed"])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_c_decoder_agrees_with_python_on_the_fuzz_corpus(harness, build, key, seed):
    """The same datagrams at the same robot times, the same challenge draws: the same verdict
    for every one (stale and held back ones included) and the same session state after."""
    entries = link_corpus(seed, key)
    out = run_batch(harness[build], corpus_lines(entries, key))
    recs, robot = run_corpus(entries, key)
    answers = iter(out)
    i = 0
    since_init = []
    for entry in entries:
        a = next(answers)
        if entry[0] in ("init", "tick"):
            assert a == "ok"
            if entry[0] == "init":
                since_init = []
            continue
        rec = recs[i]
        i += 1
        since_init.append(rec)
        if rec.accepted:
            assert parse_words(a) == packet_words(rec, entry[3]), (i, a)
        else:
            assert a.split() == ["drop", rec.reason], (i, a, rec.reason)
    assert {r.reason for r in recs} >= ({"stale", "stale_session"} if key else {None})
    kinds = {type(r.packet) for r in recs if r.accepted}
    assert kinds == {CommandPacket, UpdateChunk, RollbackRequest}  # all three were compared
    st = next(answers).split()[1:]
    dropped = {r: sum(x.reason == r for x in since_init) for r in DROP_REASONS}
    assert list(map(int, st)) == [
        robot.my_session, robot.my_challenge, previous_challenge(robot),
        int(robot.peer_session is not None), robot.peer_session or 0, robot.peer_challenge or 0,
        0, sum(x.accepted for x in since_init), *dropped.values()]


def test_random_datagrams_under_the_sanitizers(harness):
    out = run_batch(harness["sanitized"], [f"init {KEY.hex()} 1 0", "fuzz 11 200000",
                                           "init - 2 0", "fuzz 12 200000", "edges",
                                           f"init {KEY.hex()} 3 0", "edges", "telcap 0",
                                           f"telcap {TELEMETRY_TAGGED_SIZE - 1}",
                                           f"telcap {TELEMETRY_TAGGED_SIZE}"])
    assert out == ["ok", "fuzz 0 0", "ok", "fuzz 0 0", "edges OK", "ok", "edges OK", "size 0",
                   "size 0", f"size {TELEMETRY_TAGGED_SIZE}"]


# ---------------------------------------------------------------------------- heartbeat rule
def test_the_c_headers_times_are_pythons(c_robot):
    """The rate, the heartbeat timeout, the hold, the challenge period and the age bound: the
    same doubles at both ends (the hold derived from the age bound the same way)."""
    got = [float(x) for x in c_robot.ask("times").split()[1:]]
    assert got == [TELEMETRY_RATE_HZ, HEARTBEAT_TIMEOUT_S, HOLD_S, CHALLENGE_PERIOD_S,
                   AGE_BOUND_S]


@pytest.mark.parametrize("drawn", [None, 5.0, 4.95, 4.75], ids=["unkeyed", "fresh", "aged",
                                                                   "old"])
def test_the_c_heartbeat_rule_matches_python_tick_by_tick(c_robot, drawn):
    """The references hold HEARTBEAT_TIMEOUT_S after the arrival (at 5 s), and keyed at most
    HOLD_S after the robot drew the challenge the command echoes: whichever comes first."""
    cmd = make_command(3, psi_ref=0.4, xdot_ref=0.3, ydot_ref=-0.2)
    c_drawn = 5.0 if drawn is None else drawn  # the C library's unkeyed drawn_at: the arrival
    timeout, hold = HEARTBEAT_TIMEOUT_S, HOLD_S
    for command, stop in ((cmd, 0), (make_command(3, stop=True), 1)):
        for k in range(40):  # 10 ms ticks from the arrival at t = 5 s
            now = 5.0 + 0.01 * k
            refs, lost = commanded_refs(command, 5.0, now, timeout=timeout, drawn_at=drawn,
                                        hold=hold)
            a = c_robot.ask(f"refs 1 {command.psi_ref!r} {command.xdot_ref!r} "
                            f"{command.ydot_ref!r} {stop} 5.0 {now!r} {timeout!r} "
                            f"{c_drawn!r} {hold!r}").split()
            assert (bool(int(a[1])), [float(x) for x in a[2:]]) == (lost, refs.tolist()), k
            assert lost == (now - 5.0 > timeout or now - c_drawn > hold)
    assert c_robot.ask(f"refs 0 1 1 1 0 0 0 {timeout!r} 0 {hold!r}") == "refs 1 0 0 0"


# ---------------------------------------------------------------------------- onboard example
@pytest.fixture(scope="module")
def onboard(tmp_path_factory, params) -> dict[str, Path]:
    from controllers import lqg
    from controllers.export import cpp_header
    d = tmp_path_factory.mktemp("onboard")
    design = lqg.design(params, "lqg")
    (d / "lqg.h").write_text(cpp_header("lqg", design.A_lqg, design.B_lqg, design.C_lqg,
                                        design.D_lqg, design.Ts, design.states, design.inputs,
                                        design.outputs))
    return {name: compile_c(d / f"onboard_{name}", [C_DIR / "onboard_example.c", LIB], flags,
                            extra=["-I", str(d)])
            for name, flags in BUILDS.items()}


@pytest.mark.realtime
@pytest.mark.parametrize("build, keyed", [("strict", True), ("strict", False),
                                          ("sanitized", True)])
def test_the_onboard_example_follows_commands_and_falls_back_without_them(onboard, tmp_path,
                                                                          build, keyed):
    """Commands for 1 s, then none: the robot follows, then zeroes the velocities within
    0.25 s + a period, heading held. Its telemetry is read from a relay on the way (with the
    key): after the console's last command the console itself refuses it once the challenge
    the robot echoes is older than 0.3 s (stale), which is the bound at work, not a fault."""
    key_args, key = [], None
    if keyed:
        key = os.urandom(KEY_SIZE)
        kf = tmp_path / "robot.key"
        kf.write_bytes(key)
        kf.chmod(0o600)
        key_args = ["--key-file", str(kf)]
    console = Endpoint(TEL, key)
    with TelemetryReceiver(0, endpoint=console) as rx, Relay(rx.port) as relay:
        cmd_port = free_udp_port()
        proc = subprocess.Popen([str(onboard[build]), "--listen", f"127.0.0.1:{cmd_port}",
                                 "--console", f"127.0.0.1:{relay.port}", *key_args,
                                 "--duration", "3.0"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=_env())
        try:
            deadline = time.monotonic() + 5.0  # the robot talks first
            while rx.stats.received == 0 and time.monotonic() < deadline:
                time.sleep(0.005)
            assert rx.stats.received > 0, "no telemetry"
            sent = []
            with CommandSender("127.0.0.1", cmd_port, endpoint=console, first_seq=1) as tx:
                t_end = time.monotonic() + 1.0
                while time.monotonic() < t_end:
                    t_send = time.monotonic()  # before: the robot receives after it
                    sent.append((tx.send(0.5, 0.3, -0.1), t_send))
                    time.sleep(0.02)
            t_last = sent[-1][1]
            out, err = proc.communicate(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        s = rx.stats
        datagrams = relay.datagrams()
    assert proc.returncode == 0 and not any(m in err for m in SAN_MARKS), err
    robot_stats = json.loads(out)
    # every command taken; keyed, a stall of this process past the age bound can make a few
    # echo a challenge too old, which the robot rightly refuses as stale (and nothing else)
    stale = robot_stats["dropped"].get("stale", 0) if keyed else 0
    assert stale <= 5 and robot_stats == {
        "accepted": len(sent) - stale,
        "dropped": {**dict.fromkeys(DROP_REASONS, 0), "stale": stale}}, (len(sent), robot_stats)
    assert s.accepted >= 50 and s.dropped["bad_tag"] == 0 and s.dropped["crc"] == 0
    # the bootstrap (keyed), and the telemetry after the console fell silent (keyed)
    assert s.dropped_total == s.dropped["stale_session"] + s.dropped["stale"]
    assert (s.dropped["stale_session"] > 0) == keyed and (s.dropped["stale"] > 100) == keyed
    pkts = [decode_frame(d, key, TEL).packet for d in datagrams]
    assert len(pkts) > 250
    assert all(Flag.SIMULATED in p.flags and p.controller == "lqg" for p in pkts)
    following = [p for p in pkts if Flag.HEARTBEAT_LOST not in p.flags]
    assert following and all(p.refs.tolist() == [0.0, 0.0, 0.5, 0.3, -0.1] for p in following)
    assert all(Flag.COMMANDED in p.flags for p in following)
    assert not any(Flag.REFS_CLAMPED in p.flags for p in pkts)  # within the robot's limits
    assert {p.last_command_seq for p in following} <= {c.seq for c, _ in sent}
    assert following[-1].y[3] > 0.25, following[-1].y  # the stand-in followed xdot_ref = 0.3
    late = [p for p in pkts if p.timestamp > t_last]
    lost = [p for p in late if Flag.HEARTBEAT_LOST in p.flags]
    assert lost and lost[-1] is pkts[-1], (len(late), len(lost))
    assert all(Flag.HEARTBEAT_LOST in p.flags for p in late[late.index(lost[0]):])
    # robot and console share CLOCK_MONOTONIC here: the fallback came after 0.25 s (keyed: or
    # 0.35 s after the robot drew the challenge the last command echoed, at most 0.1 s + a
    # period before it was sent, whichever is first)
    fallback = lost[0].timestamp - t_last
    assert (0.2 if keyed else 0.25) < fallback < 1.0, fallback
    assert all(p.refs.tolist() == [0.0, 0.0, 0.5, 0.0, 0.0] for p in lost)  # heading held
    assert abs(pkts[-1].y[3]) < 0.3 * math.exp(-0.5 / 0.2) + 0.05  # decaying to zero


@pytest.mark.realtime
def test_the_onboard_example_clamps_the_references_it_applies(onboard):
    """A yaw beyond pi and velocities beyond 0.5 m/s: the robot applies them clamped (yaw to
    +-pi, velocities to +-0.5 m/s) and says so (REFS_CLAMPED); within the limits, no flag."""
    packets = []
    with TelemetryReceiver(0, on_packet=lambda p, t: packets.append(p)) as rx:
        cmd_port = free_udp_port()
        proc = subprocess.Popen([str(onboard["strict"]), "--listen", f"127.0.0.1:{cmd_port}",
                                 "--console", f"127.0.0.1:{rx.port}", "--duration", "2.0"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 5.0  # the robot talks first: its port is bound
            while rx.stats.received == 0 and time.monotonic() < deadline:
                time.sleep(0.005)
            with CommandSender("127.0.0.1", cmd_port, first_seq=0) as tx:
                for refs in ((4.0, 0.8, -0.9), (-7.0, 0.2, -0.3), (1.0, 0.2, 0.1)):
                    t_end = time.monotonic() + 0.4
                    while time.monotonic() < t_end:
                        tx.send(*refs)
                        time.sleep(0.02)
            proc.communicate(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    seen = {(tuple(p.refs.tolist()), Flag.REFS_CLAMPED in p.flags) for p in packets
            if Flag.HEARTBEAT_LOST not in p.flags}
    assert seen == {((0.0, 0.0, math.pi, 0.5, -0.5), True), ((0.0, 0.0, -math.pi, 0.2, -0.3),
                                                            True),
                    ((0.0, 0.0, 1.0, 0.2, 0.1), False)}, seen
    # before the first command: no COMMANDED; then seq 0 (the first command) reads as one
    assert Flag.COMMANDED not in packets[0].flags and packets[0].last_command_seq == 0
    assert any(Flag.COMMANDED in p.flags and p.last_command_seq == 0 for p in packets)


def test_a_keyed_robot_without_entropy_refuses_every_command(tmp_path):
    """Built with an entropy file that does not exist: keyed, no command gets in (ids a restart
    may repeat would let an earlier boot's commands in); unkeyed, it still works."""
    exe = compile_c(tmp_path / "harness_noentropy", [HARNESS, LIB], STRICT,
                    ['-DRADA_LINK_ENTROPY_FILE="/nonexistent/entropy"'])
    robot = Harness(exe)
    try:
        console = Endpoint(TEL, KEY)
        robot.init(KEY, None)
        assert [robot.command(console.seal(make_command(1, seq=s))) for s in (1, 2, 3)] == [
            "internal"] * 3
        plain = Endpoint(TEL, None)
        robot.init(None, None)
        assert robot.command(plain.seal(make_command(1, seq=1))) == "accept"
    finally:
        robot.close()
