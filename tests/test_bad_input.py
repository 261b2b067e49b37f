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

from tests.clirun import rada

ROOT = Path(__file__).resolve().parent.parent
WEIGHTS = (ROOT / "static/weights/thesis-lqg.toml").read_text()
PID = (ROOT / "static/weights/thesis-pid.toml").read_text()
PROFILE = (ROOT / "static/profiles/reality.toml").read_text()
TARGETS = (ROOT / "static/targets/thesis-real-robot.toml").read_text()
UNCERTAINTY = (ROOT / "static/uncertainty/thesis.toml").read_text()
SPEC = "[max]\nrise_s = 0.7\n"
EMU = ("robot-emulator", "--telemetry-to", "127.0.0.1:9", "--listen", "0")
HW = ("hardware", "--telemetry-port", "0", "--robot", "127.0.0.1:9", "--port", "0")


class Files:
    """The case's folder and the inputs made in it on demand (each once)."""

    def __init__(self, root: Path, recording: Path):
        self.root = root
        self._recording = recording

    def __truediv__(self, name: str) -> str:
        return str(self.root / name)

    def text(self, name: str, text: str) -> str:
        p = self.root / name
        if not p.exists():
            p.write_text(text)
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
    ]


CASES = _same_input_cases() + _not_a_file_cases() + _usage_cases()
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
    r = rada(*args, check=False)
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
