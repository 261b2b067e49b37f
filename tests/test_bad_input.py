"""Every ``rada`` command given bad input: one line on stderr, exit 2, nothing written.

The table :data:`CASES` has, for every command of ``app.cli.COMMANDS``, the bad command lines
the commands must refuse before they start (a new command without cases fails
:func:`test_every_command_has_cases`). Each runs through ``app.cli.main`` in this process
(``tests/clirun.py``); the folder it may write into is compared before and after, and every
file it was given is unchanged.

A case is ``(id, argv, words)``: ``argv`` a function of the case's folder (:class:`Files`, its
inputs made there) returning the command line, ``words`` what the one line must say.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from controllers.preview import MAX_PREVIEW
from tests.clirun import rada
from tests.helpers import readline_within

ROOT = Path(__file__).resolve().parent.parent
WEIGHTS = (ROOT / "static/weights/thesis-lqg.toml").read_text()
PID = (ROOT / "static/weights/thesis-pid.toml").read_text()
PROFILE = (ROOT / "static/profiles/reality.toml").read_text()
TARGETS = (ROOT / "static/targets/thesis-real-robot.toml").read_text()
UNCERTAINTY = (ROOT / "static/uncertainty/thesis.toml").read_text()
SPEC = "[max]\nrise_s = 0.7\n"
TELEOP = "enable_button = 4\n"
EMU = ("robot-emulator", "--telemetry-to", "127.0.0.1:9", "--listen", "0")
HW = ("hardware", "--telemetry-port", "0", "--robot", "127.0.0.1:9", "--port", "0")


class Files:
    """The case's folder and the inputs made in it on demand (each once)."""

    def __init__(self, root: Path, recording: Path):
        self.root = root
        self._recording = recording
        self.sockets: list = []

    def taken_port(self) -> str:
        """A TCP port of 127.0.0.1 something listens on (until the case ends)."""
        import socket
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        s.listen()
        self.sockets.append(s)
        return str(s.getsockname()[1])

    def taken_udp_port(self) -> str:
        """A UDP port of 127.0.0.1 something receives on (until the case ends)."""
        import socket
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        self.sockets.append(s)
        return str(s.getsockname()[1])

    def __truediv__(self, name: str) -> str:
        return str(self.root / name)

    def text(self, name: str, text: str) -> str:
        p = self.root / name
        if not p.exists():
            p.write_text(text)
        return str(p)

    def binary(self, name: str) -> str:
        """A file that is not UTF-8 text."""
        p = self.root / name
        p.write_bytes(b"\xff\xfe\x00 not text\n")
        return str(p)

    def weights(self, name: str = "w.toml") -> str:
        return self.text(name, WEIGHTS)

    def key(self, name: str = "k.key") -> str:
        p = self.root / name
        if not p.exists():
            p.write_bytes(os.urandom(32))
            p.chmod(0o600)
        return str(p)

    def fifo(self, name: str = "fifo.toml") -> str:
        p = self.root / name
        if not p.exists():
            os.mkfifo(p)
        return str(p)

    def huge(self, name: str = "huge.toml") -> str:
        p = self.root / name
        if not p.exists():
            with open(p, "wb") as f:  # sparse: 2 GB that take no disk
                f.truncate(2_000_000_000)
        return str(p)

    def recording(self, name: str = "run.rrd") -> str:
        p = self.root / name
        if not p.exists():
            p.write_bytes(self._recording.read_bytes())
        return str(p)

    def hardlink(self, target: str, name: str) -> str:
        os.link(target, self.root / name)
        return str(self.root / name)

    def symlink(self, target: str, name: str) -> str:
        os.symlink(target, self.root / name)
        return str(self.root / name)


def _same_input_cases() -> list:
    """Outputs that are (or link to) an input, per command: the issue's examples first."""
    return [
        ("sim", "weights-as-record", lambda f: ["sim", "--weights", f.weights(), "--record",
                                                 f.weights()],
         "--record", "refusing to overwrite an input"),
        ("sim", "record-a-hard-link-of-the-weights",
         lambda f: ["sim", "--weights", f.weights(), "--record",
                    f.hardlink(f.weights(), "link.rrd")], "refusing to overwrite an input"),
        ("sim", "record-a-symlink-to-the-profile",
         lambda f: ["sim", "--profile", f.text("p.toml", PROFILE), "--record",
                    f.symlink(f.text("p.toml", PROFILE), "p.rrd")],
         "the profile of --profile: refusing"),
        ("scenario", "profile-as-record",
         lambda f: ["scenario", "--profile", f.text("p.toml", PROFILE), "--record",
                    f.text("p.toml", PROFILE)], "refusing to overwrite an input"),
        ("scenario", "weights-as-record",
         lambda f: ["scenario", "--weights", f.weights(), "--record", f.weights()],
         "the weights file of --weights"),
        ("hardware", "key-as-record",
         lambda f: [*HW, "--key-file", f.key(), "--record", f.key()],
         "the key file of --key-file: refusing"),
        ("tune", "spec-as-out",
         lambda f: ["tune", "--spec", f.text("s.toml", SPEC), "--out", f.text("s.toml", SPEC)],
         "--out", "the spec file of --spec"),
        ("tune", "weights-as-out",
         lambda f: ["tune", "--spec", f.text("s.toml", SPEC), "--weights", f.weights(), "--out",
                    f.weights()], "the weights file of --weights"),
        ("sweep", "uncertainty-as-out",
         lambda f: ["sweep", "--uncertainty", f.text("u.toml", UNCERTAINTY), "--out",
                    f.symlink(f.text("u.toml", UNCERTAINTY), "u.csv")],
         "the uncertainty file of --uncertainty"),
        ("sweep", "weights-as-record",
         lambda f: ["sweep", "--weights", f.weights(), "--record", f.weights()],
         "the weights file of --weights"),
        ("calibrate", "targets-as-out",
         lambda f: ["calibrate", "--targets", f.text("t.toml", TARGETS), "--out",
                    f.text("t.toml", TARGETS)], "the targets file of --targets"),
        ("calibrate", "log-as-out",
         lambda f: ["calibrate", f.recording(), "--out", f.recording()], "the log of LOG"),
        ("compare", "log-as-out",
         lambda f: ["compare", f.recording(), "--out", f.recording()], "the log of LOG"),
        ("compare", "plot-over-the-log",
         lambda f: ["compare", f.recording(), "--out", f / "c.rrd", "--plot",
                    f.hardlink(f.recording(), "fig.png")], "--plot"),
        ("compare", "out-and-plot-the-same",
         lambda f: ["compare", f.recording(), "--out", f / "c.rrd", "--plot", f / "c.rrd"],
         "give each output its own file"),
        ("export", "out-a-symlink-to-the-recording",
         lambda f: ["export", f.recording(), "--out", f.symlink(f.recording(), "t.csv")],
         "the recording of FILE.rrd"),
        ("sim", "teleop-as-record",
         lambda f: ["sim", "--light", "--port", "0", "--duration", "2", "--teleop",
                    f.text("t.toml", TELEOP), "--record", f.text("t.toml", TELEOP)],
         "--record", "the teleop settings file of --teleop: refusing"),
        ("hardware", "teleop-as-record",
         lambda f: [*HW, "--teleop", f.text("t.toml", TELEOP), "--record",
                    f.text("t.toml", TELEOP)], "the teleop settings file of --teleop"),
        ("hardware", "weights-as-record",
         lambda f: [*HW, "--scenario", "step-x", "--weights", f.weights(), "--record",
                    f.weights()], "the weights file of --weights: refusing"),
        ("study", "uncertainty-as-table",  # --out DIR writes DIR/preview.csv
         lambda f: ["study", "preview", "--uncertainty", f.text("preview.csv", UNCERTAINTY),
                    "--out", f / ""], "the uncertainty file of --uncertainty"),
        ("robot-emulator", "key-as-stats",
         lambda f: [*EMU, "--key-file", f.key(), "--stats-json", f.key()],
         "the key file of --key-file"),
        ("robot-emulator", "profile-as-stats",
         lambda f: [*EMU, "--profile", f.text("p.toml", PROFILE), "--stats-json",
                    f.text("p.toml", PROFILE)], "the profile of --profile"),
    ]


def _not_a_file_cases() -> list:
    """Inputs that are not regular files of a sane size, outputs that cannot be written."""
    return [
        ("design", "weights-a-fifo", lambda f: ["design", "--weights", f.fifo()],
         "--weights: weights file", "is a FIFO (named pipe), not a regular file"),
        ("design", "weights-dev-zero", lambda f: ["design", "--weights", "/dev/zero"],
         "/dev/zero is a character device"),
        ("design", "weights-a-directory", lambda f: ["design", "--weights", f / ""],
         "is a directory"),
        ("design", "weights-huge", lambda f: ["design", "--weights", f.huge()],
         "is 2.0 GB: too large for a weights file (at most 1.0 MB)"),
        ("sim", "weights-a-fifo", lambda f: ["sim", "--weights", f.fifo()], "FIFO"),
        ("scenario", "profile-a-fifo", lambda f: ["scenario", "--profile", f.fifo("p.toml")],
         "--profile: profile", "FIFO"),
        ("scenario", "replay-dev-zero", lambda f: ["scenario", "--replay", "/dev/zero:3"],
         "--replay: results file /dev/zero is a character device"),
        ("sim", "teleop-a-fifo", lambda f: ["sim", "--teleop", f.fifo("t.toml")],
         "--teleop: teleop settings file", "FIFO"),
        ("hardware", "teleop-a-fifo", lambda f: [*HW, "--teleop", f.fifo("t.toml")],
         "--teleop: teleop settings file", "FIFO"),
        ("hardware", "weights-a-fifo",
         lambda f: [*HW, "--scenario", "step-x", "--weights", f.fifo("w.toml")],
         "--weights: weights file", "FIFO"),
        ("study", "uncertainty-a-fifo",
         lambda f: ["study", "preview", "--uncertainty", f.fifo("u.toml")],
         "--uncertainty: uncertainty file", "FIFO"),
        ("hardware", "key-a-fifo", lambda f: [*HW, "--key-file", f.fifo("k.key")],
         "--key-file: key file", "FIFO"),
        ("hardware", "key-huge", lambda f: [*HW, "--key-file", f.huge("k.key")], "too large"),
        ("hardware", "mocap-replay-missing",
         lambda f: [*HW, "--mocap", f"replay:{f / 'missing.csv'}"],
         "--mocap: cannot read motion-capture replay file", "it does not exist"),
        ("robot-emulator", "key-dev-zero", lambda f: [*EMU, "--key-file", "/dev/zero"],
         "character device"),
        ("keygen", "a-directory", lambda f: ["keygen", f / ""], "it is a directory"),
        ("keygen", "no-folder", lambda f: ["keygen", f / "no/such/k.key"],
         "folder", "does not exist"),
        ("review", "a-fifo", lambda f: ["review", f.fifo("r.rrd")], "recording", "FIFO"),
        ("export", "a-fifo", lambda f: ["export", f.fifo("r.rrd"), "--out", f / "t.csv"],
         "FIFO"),
        ("compare", "a-fifo", lambda f: ["compare", f.fifo("r.csv")], "log", "FIFO"),
        ("verify", "a-fifo", lambda f: ["verify", f.recording(), f.fifo("r.rrd")], "FIFO"),
        ("verify", "missing", lambda f: ["verify", f / "nothere.rrd"],
         "rada verify: no recording at"),
        ("calibrate", "a-csv-dev-zero", lambda f: ["calibrate", f.symlink("/dev/zero", "z.csv")],
         "character device"),
        ("calibrate", "targets-huge", lambda f: ["calibrate", "--targets", f.huge()],
         "too large for a targets file"),
        ("calibrate", "out-read-only",
         lambda f: ["calibrate", "--targets", f.text("t.toml", TARGETS), "--out",
                    "/proc/p.toml"], "--out: profile /proc/p.toml cannot be written: folder "
                                     "/proc is not writable"),
        ("tune", "out-read-only",
         lambda f: ["tune", "--spec", f.text("s.toml", SPEC), "--out", "/proc/w.toml"],
         "--out: weights file /proc/w.toml cannot be written"),
        ("tune", "spec-a-fifo", lambda f: ["tune", "--spec", f.fifo("s.toml")], "FIFO"),
        ("sweep", "out-read-only", lambda f: ["sweep", "--out", "/proc/r.parquet"],
         "--out: results file /proc/r.parquet cannot be written"),
        ("sweep", "uncertainty-dev-zero", lambda f: ["sweep", "--uncertainty", "/dev/zero"],
         "--uncertainty: uncertainty file /dev/zero is a character device"),
    ]


def _usage_cases() -> list:
    """Flags argparse refuses."""
    return [
        ("params", "unknown-set", lambda f: ["params", "--params", "table-9"],
         "argument --params: invalid choice: 'table-9'"),
        ("linearize", "unknown-subsystem", lambda f: ["linearize", "--subsystem", "wheels"],
         "invalid choice: 'wheels'"),
        ("linearize", "unknown-rod", lambda f: ["linearize", "--rod-inertia", "bent"],
         "invalid choice: 'bent'"),
        ("study", "unknown-study", lambda f: ["study", "wind"], "invalid choice: 'wind'"),
        ("study", "negative-preview", lambda f: ["study", "preview", "--max", "-1"],
         "--max: must be a whole number >= 0"),
        ("study", "preview-beyond-the-step",
         lambda f: ["study", "preview", "--max", str(MAX_PREVIEW + 1)],
         f"the preview must be in 0..{MAX_PREVIEW}"),
        ("study", "loss-of-one", lambda f: ["study", "camera-loss", "--losses", "0,1.0"],
         "loss must be a probability in [0, 1)"),
        ("study", "burst-below-one", lambda f: ["study", "camera-loss", "--bursts", "0.5"],
         "burst must be a mean burst length >= 1"),
        ("study", "bursts-too-short-for-the-loss",  # refused before the first point is flown
         lambda f: ["study", "camera-loss", "--burst-loss", "0.95", "--bursts", "2"],
         "--burst-loss 0.95 --bursts 2:", "cannot have bursts as short"),
        ("study", "out-not-writable", lambda f: ["study", "preview", "--out", "/proc/x"],
         "--out /proc/x", "cannot be written"),
        ("scenario", "negative-preview",
         lambda f: ["scenario", "--controller", "lqg-preview", "--preview", "-1"],
         f"--preview: must be a whole number of periods in 0..{MAX_PREVIEW}"),
        ("design", "preview-beyond-the-robot",  # its header is the robot's
         lambda f: ["design", "--controller", "lqg-preview", "--preview", "10", "--format", "cpp"],
         "lqg-preview with a preview of 10 periods has 33 states; the robot holds at most 32"),
        ("design", "weights-for-the-preview",
         lambda f: ["design", "--controller", "lqg-preview", "--weights",
                    f.text("w.toml", "Q_u = [1, 1]\n")], "--weights: lqg-preview takes no"),
        ("robot-emulator", "preview-beyond-the-robot",
         lambda f: [*EMU, "--controller", "lqg-preview", "--preview", "12"],
         "lqg-preview with a preview of 12 periods has 37 states; the robot holds at most 32"),
        ("hardware", "preview-beyond-the-robot",
         lambda f: ["hardware", "--telemetry-port", "0", "--robot", "127.0.0.1:9",
                    "--preview", "10"],
         "lqg-preview with a preview of 10 periods has 33 states; the robot holds at most 32"),
        ("calibrate", "negative-preview",
         lambda f: ["calibrate", "/nonexistent.csv", "--controller", "lqg-preview", "--preview",
                    "-1"], f"--preview: must be a whole number of periods in 0..{MAX_PREVIEW}"),
        ("scenario", "camera-loss-above-one", lambda f: ["scenario", "--camera-loss", "1.2"],
         "loss must be a probability in [0, 1)"),
        ("scenario", "camera-burst-below-one",
         lambda f: ["scenario", "--camera-loss", "0.1", "--camera-burst", "0.5"],
         "burst must be a mean burst length >= 1"),
    ]


QX_TRUE = ("controller = \"lqg\"\nQ_x = [true, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n"
           "Q_u = [1, 1, 1, 1, 1]\nQ_I = [1, 1, 1, 1, 1]\n"
           "Q_w = [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\nQ_v = [1, 1, 1, 1, 1]\n")
PID_HUGE = "".join(f"[{n}]\nP = {'1e308' if n == 'pitch' else '1'}\nI = 0\n"
                   for n in ("roll", "pitch", "yaw", "x", "y"))


def _content_cases() -> list:
    """Files that parse but hold nonsense: one line naming the file and the key (they gave an
    AttributeError, a MemoryError, or were accepted: true read as 1.0, a gain of 1e308)."""
    return [
        ("design", "pid-loop-not-a-table",
         lambda f: ["design", "--controller", "pid", "--weights", f.text("w.toml", "roll = 5\n")],
         "weights file", "w.toml: roll = 5 must be a table of gains"),
        ("design", "true-is-not-a-number",
         lambda f: ["design", "--weights", f.text("w.toml", QX_TRUE)],
         "w.toml: Q_x: true is not a number"),
        ("design", "controller-not-a-name",
         lambda f: ["design", "--weights", f.text("w.toml", "controller = 5\n")],
         "w.toml: controller = 5 must be a controller's name"),
        ("design", "lqg-weights-for-pid",
         lambda f: ["design", "--controller", "pid", "--weights", f.text("w.toml", QX_TRUE)],
         "LQG weights (Q_x, ...) given to --controller pid"),
        ("scenario", "gain-1e308",
         lambda f: ["scenario", "--controller", "pid", "--weights", f.text("w.toml", PID_HUGE)],
         "w.toml: pitch.P: 1e+308 is beyond"),
        ("sim", "weights-not-utf8", lambda f: ["sim", "--weights", f.binary("w.toml")],
         "weights file", "w.toml is not UTF-8 text"),
        ("sim", "weights-incomplete",  # refused by the design, named by the file
         lambda f: ["sim", "--weights", f.text("w.toml", "Q_x = [1, 1, 1]\n")],
         "weights file", "w.toml: weights are missing Q_u, Q_I, Q_w, Q_v"),
        ("scenario", "wheel-ovality-50",
         lambda f: ["scenario", "--profile", f.text("p.toml", "[params]\nwheel_ovality = 50\n")],
         "p.toml: params: parameter wheel_ovality = 50.0 [N] is outside 0..5"),
        ("scenario", "v-bat-0.0001",
         lambda f: ["scenario", "--profile", f.text("p.toml", "[params]\nV_bat = 0.0001\n")],
         "parameter V_bat = 0.0001 [V] is outside 1..50"),
        ("sweep", "camera-delay-100000",
         lambda f: ["sweep", "--uncertainty", f.text("u.toml", "[camera.delay]\ndist = "
                                                     "\"choice\"\nvalues = [100000]\n")],
         "u.toml: [camera.delay]: a camera delay of 100000 periods is beyond 50"),
        ("sweep", "uncertainty-not-utf8", lambda f: ["sweep", "--uncertainty", f.binary("u.toml")],
         "uncertainty file", "u.toml is not UTF-8 text"),
        ("tune", "spec-not-utf8", lambda f: ["tune", "--spec", f.binary("s.toml")],
         "spec file", "s.toml is not UTF-8 text"),
        ("sweep", "scheduler-bogus", lambda f: ["sweep", "--scheduler", "bogus"],
         "--scheduler bogus: expected tcp://HOST:PORT"),
        ("sweep", "scheduler-unreachable",
         lambda f: ["sweep", "--scheduler", "tcp://127.0.0.1:9"],
         "cannot reach the Dask scheduler at tcp://127.0.0.1:9"),
        ("sweep", "samples-a-billion", lambda f: ["sweep", "--samples", "1000000000"],
         "--samples: at most 1,000,000"),
        ("tune", "robust-a-billion",
         lambda f: ["tune", "--spec", f.text("s.toml", SPEC), "--robust", "1000000000",
                    "--budget", "5"], "--robust: at most 1,000"),
        ("tune", "budget-beyond-a-week",
         lambda f: ["tune", "--spec", f.text("s.toml", SPEC), "--budget", "1e9"],
         "--budget: at most"),
    ]


def _listen_cases() -> list:
    """Where a console or viewer cannot listen: refused before anything starts (viser's server
    thread died on such a host and the console waited for ever; it moved to the next port)."""
    sim = ("sim", "--light", "--duration", "1")
    return [
        ("sim", "host-not-of-this-machine", lambda f: [*sim, "--host", "8.8.8.8"],
         "--host 8.8.8.8: 8.8.8.8 is not an address of this machine"),
        ("sim", "host-does-not-resolve", lambda f: [*sim, "--host", "no.such.host.invalid"],
         "--host no.such.host.invalid does not resolve"),
        ("sim", "port-taken", lambda f: [*sim, "--port", f.taken_port()],
         "is taken on 127.0.0.1", "--port 0 for any free one"),
        ("hardware", "host-not-of-this-machine",
         lambda f: [*HW[:-2], "--host", "8.8.8.8"], "is not an address of this machine"),
        ("hardware", "host-does-not-resolve",
         lambda f: [*HW[:-2], "--host", "no.such.host.invalid"], "does not resolve"),
        ("hardware", "port-taken", lambda f: [*HW[:-2], "--port", f.taken_port()],
         "is taken"),
        ("hardware", "robot-does-not-resolve",
         lambda f: [*HW[:-4], "--robot", "no.such.host.invalid:9000", "--port", "0"],
         "--robot no.such.host.invalid does not resolve"),
        ("hardware", "telemetry-port-taken",
         lambda f: ["hardware", *HW[3:], "--telemetry-port", f.taken_udp_port()],
         "is taken on 127.0.0.1", "--telemetry-port 0 for any free one"),
        ("hardware", "telemetry-port-is-the-robots",
         lambda f: ["hardware", "--telemetry-port", "9000", "--robot", "127.0.0.1:9000"],
         "--telemetry-port 9000 is the robot's own command port"),
        ("review", "port-taken",
         lambda f: ["review", "--web", "--port", f.taken_port(), "--grpc-port", "0",
                    f.recording()], "rada review: --port", "is taken"),
        ("review", "grpc-port-taken",
         lambda f: ["review", "--web", "--port", "0", "--grpc-port", f.taken_port(),
                    f.recording()], "--grpc-port", "is taken"),
    ]


CASES = (_same_input_cases() + _not_a_file_cases() + _usage_cases() + _content_cases()
         + _listen_cases())
"""(command, id, argv(files), *words) for every command."""


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A short hardware recording (its /real, /sim and /ref rows), as the console writes one."""
    from app.link.protocol import Telemetry, decode, encode_telemetry
    from app.record.writer import open_recorder
    from app.snapshot import Snapshot
    from controllers.closed_loop import Sample, frozen
    from rada_model.names import N_STATE
    from rada_model.parameter_sets import parameter_set
    path = tmp_path_factory.mktemp("recording") / "run.rrd"
    shadow = Sample(t=0.0, y=frozen(np.zeros(5)), positions=frozen(np.zeros(2)),
                    U=frozen(np.zeros(5)), motors=frozen(np.zeros(8)),
                    state=frozen(np.zeros(N_STATE)), batteries=frozen([14.8, 7.4]))
    with open_recorder(str(path), "hardware", parameter_set()) as rec:
        for k in range(300):
            pkt = Telemetry(y=np.zeros(5), positions=np.zeros(2), U=np.zeros(5),
                            motors=np.full(8, 5000.0), refs=[0, 0, 0, 0.35 if k >= 100 else 0, 0],
                            batteries=[14.8, 7.4], controller="lqg", seq=k,
                            timestamp=100.0 + 0.01 * k)
            real = decode(encode_telemetry(pkt)).to_sample()
            rec.log_snapshot(Snapshot(k=k, t=0.01 * k, mode="hardware", controller="lqg",
                                      refs=pkt.refs, main=real, shadow=shadow,
                                      robot_time=real.t))
    return path


def tree(root: Path) -> dict[str, tuple[int, bytes | None]]:
    """Every entry under ``root``: its type and, for a regular file, its bytes (a FIFO, a link
    as it is)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_symlink():
            out[str(p)] = ("link", os.readlink(p))
        elif p.is_fifo():
            out[str(p)] = ("fifo", None)
        elif p.is_file():
            out[str(p)] = ("file", p.read_bytes() if p.stat().st_size < 10_000_000 else
                           p.stat().st_size)
        else:
            out[str(p)] = ("dir", None)
    return out


@pytest.mark.parametrize("command,case,argv,words", [(c[0], c[1], c[2], c[3:]) for c in CASES],
                         ids=[f"{c[0]}-{c[1]}" for c in CASES])
def test_bad_input_is_one_line_exit_2_and_nothing_written(tmp_path, recording, command, case,
                                                           argv, words):
    files = Files(tmp_path, recording)
    args = argv(files)
    assert args[0] == command
    before = tree(tmp_path)
    try:
        r = rada(*args, check=False)
    finally:
        for sock in files.sockets:
            sock.close()
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, (args, r.returncode, r.stderr)
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert tree(tmp_path) == before  # nothing written, nothing replaced


def test_every_command_has_cases():
    """A command added to ``app.cli.COMMANDS`` joins this suite: it must have cases."""
    from app import cli
    have = {c[0] for c in CASES}
    missing = [name for name, _, _ in cli.COMMANDS if name not in have]
    assert not missing, f"no bad-input cases for: {', '.join(missing)}"


# ---------------------------------------------------------------------------- as processes
STOP_BOUND_S = 15.0
"""A signalled command must have ended within this [s]: ``app.runtime.STOP_GRACE_S`` (10 s,
the hard bound) and a start-up's slack on a loaded machine."""

RUNNING = [
    # (id, argv(files), a line that says it is running, or None: signalled at once)
    ("sim", lambda f: ["sim", "--light", "--port", "0"], "RADA console"),
    ("sim-starting", lambda f: ["sim", "--light", "--port", "0"], None),
    ("hardware", lambda f: [*HW, "--light"], "RADA console"),
    ("robot-emulator", lambda f: list(EMU), "RADA robot emulator"),
    ("review-web", lambda f: ["review", "--web", "--port", "0", "--grpc-port", "0",
                              f.recording()], "rada review: open"),
    ("tune", lambda f: ["tune", "--spec", f.text("s.toml", "[max]\nrise_s = 0.01\n"),
                        "--budget", "600"], None),
    ("sweep", lambda f: ["sweep", "--samples", "100000"], None),
]


def _start(argv: list[str]):
    import subprocess
    import sys
    return subprocess.Popen([sys.executable, "-m", "app.cli", *argv], cwd=ROOT,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1",
                                 "PYTHONFAULTHANDLER": "1"})


def _wait_for(proc, words: str, timeout: float = 120.0) -> str:
    """The output up to the first line with ``words`` (a thread reads it, so a command that
    says nothing cannot block the test)."""
    import queue
    import threading
    import time
    lines: queue.SimpleQueue = queue.SimpleQueue()
    seen: list[str] = []

    def read():
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=read, daemon=True).start()
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            line = lines.get(timeout=0.5)
        except queue.Empty:
            continue
        if line is None:
            break
        seen.append(line)
        if words in line:
            return "".join(seen)
    raise AssertionError(f"no {words!r} within {timeout:g} s:\n{''.join(seen)[-2000:]}")


@pytest.mark.realtime
@pytest.mark.parametrize("signum", ["SIGTERM", "SIGINT"])
@pytest.mark.parametrize("case,argv,running", RUNNING, ids=[c[0] for c in RUNNING])
def test_every_long_command_ends_soon_on_a_signal(tmp_path, recording, case, argv, running,
                                                  signum):
    """SIGTERM or Ctrl-C ends a command within :data:`STOP_BOUND_S`, in whatever state: just
    started (importing, compiling, starting its session) or running."""
    import signal
    import subprocess
    import time
    proc = _start(argv(Files(tmp_path, recording)))
    try:
        if running:
            _wait_for(proc, running)
        else:
            time.sleep(1.0)  # mid start-up
        assert proc.poll() is None, f"rada {case} ended before the signal:\n{proc.stdout.read()}"
        t0 = time.monotonic()
        proc.send_signal(getattr(signal, signum))
        try:
            proc.wait(STOP_BOUND_S)
        except subprocess.TimeoutExpired:
            # where it hangs: faulthandler (PYTHONFAULTHANDLER) prints every thread's stack on
            # SIGABRT; the output is ours to read unless a reader thread took it (``running``)
            proc.send_signal(signal.SIGABRT)
            out = "" if running else proc.communicate(timeout=30)[0][-6000:]
            raise AssertionError(f"rada {case} still running {STOP_BOUND_S:g} s after "
                                 f"{signum}:\n{out}") from None
        assert time.monotonic() - t0 < STOP_BOUND_S
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        else:
            import contextlib
            with contextlib.suppress(ProcessLookupError):  # nothing left in its group
                os.killpg(proc.pid, signal.SIGKILL)


def _signalled(script: str, args: list[str], signals: list[int]):
    """``script`` (grace 1.5 s, then ``args``) as a child; once it prints "ready", ``signals``
    0.2 s apart. Returns its exit code, the rest of its output and its error output, and the
    seconds from the first signal to its exit (a child still running 20 s on fails)."""
    import subprocess
    import sys
    import time
    proc = subprocess.Popen([sys.executable, "-c", script, "1.5", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert readline_within(proc.stdout).strip() == "ready"
        t0 = time.monotonic()
        for i, sig in enumerate(signals):
            if i:
                time.sleep(0.2)
            proc.send_signal(sig)
        out, err = proc.communicate(timeout=20)
        return proc.returncode, out, err, time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


INTERRUPTED = """
import sys, time
from app import runtime
runtime.bound_interrupts(grace=float(sys.argv[1]))
try:  # the signal can come while "ready" is still being printed
    print("ready", flush=True)
    while True:
        time.sleep(0.02)
except KeyboardInterrupt:
    print("interrupted", flush=True)
    if sys.argv[2] == "hangs":
        while True:  # what follows the interrupt never ends
            time.sleep(0.02)
"""


@pytest.mark.realtime
@pytest.mark.parametrize("after", ["hangs", "ends"])
def test_ctrl_c_of_a_whole_command_is_bounded(after):
    """``app.runtime.bound_interrupts`` (the ``rada`` entry point's): Ctrl-C raises
    ``KeyboardInterrupt`` as Python's default does, and a process still running ``grace`` s
    after it (here its handling never ends) exits 130 saying so in one line; one that ends
    by itself says nothing more."""
    import signal
    code, out, err, took = _signalled(INTERRUPTED, [after], [signal.SIGINT])
    assert out.strip() == "interrupted"
    if after == "hangs":
        assert code == 130 and 1.4 < took < 6.0, (code, took)
        assert err.strip() == "rada: still running 1.5 s after SIGINT: exiting now"
    else:
        assert code == 0 and took < 1.4 and err == "", (code, took, err)


WEDGED = """
import sys, threading, time
from app import runtime
with runtime.stop_on_signals(grace=float(sys.argv[1])) as stop:
    print("ready", flush=True)
    stop.wait()
    threading.Event().wait()  # a close that never ends
"""


@pytest.mark.realtime
@pytest.mark.parametrize("second", [False, True], ids=["grace", "second-signal"])
def test_a_stop_that_hangs_is_cut_short(second):
    """``app.runtime.stop_on_signals`` bounds the stop: a process whose close hangs exits
    ``grace`` s after the signal, or at a second signal at once, saying so in one line."""
    import signal
    code, _, err, took = _signalled(WEDGED, [], [signal.SIGTERM, signal.SIGINT] if second
                                    else [signal.SIGTERM])
    if second:
        assert code == 128 + signal.SIGINT and took < 1.4, (code, took)
        assert err.strip() == "rada: a second SIGINT: exiting now"
    else:
        assert code == 128 + signal.SIGTERM and 1.4 < took < 6.0, took
        assert err.strip() == "rada: still running 1.5 s after SIGTERM: exiting now"
