"""The command line: the JSON contracts of the issues, readable output, one-line errors."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from tests.clirun import rada

ROOT = Path(__file__).resolve().parent.parent


def test_linearize_json_has_the_contract_keys():
    obj = json.loads(rada("linearize", "--json").stdout)
    for k in ("A", "B", "W", "C", "D_U", "D_w", "states", "inputs", "disturbances", "outputs",
              "u_nom", "G_B"):
        assert k in obj, k
    assert obj["states"] == ["phi", "theta", "psi", "xdot", "ydot", "phidot", "thetadot",
                             "psidot"]
    assert len(obj["A"]) == 8 and len(obj["B"][0]) == 5 and len(obj["W"][0]) == 3
    assert obj["A"][5][0] == pytest.approx(7.7252, abs=5e-5) and round(obj["G_B"]) == 8063
    bot = json.loads(rada("linearize", "--subsystem", "bot", "--params", "table-4.6",
                          "--json").stdout)
    assert bot["states"] == ["psi", "xdot", "ydot", "psidot"]


def test_linearize_is_readable_by_default():
    out = rada("linearize", "--subsystem", "pendulum").stdout
    assert "A (4x4)" in out and "thetadot" in out and "G_B" in out


@pytest.mark.parametrize("controller,n_states,n_in,n_out", [
    ("lqg", 13, 10, 5), ("lqg-pendulum", 6, 4, 2), ("lqg-bot", 7, 6, 3), ("pid", 10, 10, 5),
    ("lqg-preview", 13, 10, 5)])
def test_design_json_has_the_contract_keys(controller, n_states, n_in, n_out):
    obj = json.loads(rada("design", "--controller", controller, "--json").stdout)
    for k in ("Ts", "G_B", "A", "B", "C", "D", "states", "inputs", "outputs", "poles"):
        assert k in obj, k
    assert obj["Ts"] == 0.01
    assert len(obj["A"]) == n_states and len(obj["B"][0]) == n_in and len(obj["C"]) == n_out
    assert len(obj["states"]) == n_states and len(obj["inputs"]) == n_in
    assert max(abs(complex(*z)) for z in obj["poles"]) < 1.0
    if controller == "lqg":
        assert obj["states"][:8] == [s + "_hat" for s in ("phi", "theta", "psi", "xdot", "ydot",
                                                          "phidot", "thetadot", "psidot")]
        assert obj["states"][8:] == ["int_phi", "int_theta", "int_psi", "int_xdot", "int_ydot"]
        assert obj["inputs"][:5] == ["phi_ref", "theta_ref", "psi_ref", "xdot_ref", "ydot_ref"]
        assert obj["outputs"] == ["u_phi", "u_theta", "u_psi", "u_x", "u_y"]


def test_design_designs_the_preview_with_its_delay_lines():
    """``rada design --controller lqg-preview --preview 5``: the preview design (23 states, the
    last ten the held commands with the blob's roles), its header for the robot; a preview
    the robot cannot hold has no header (one line, exit 2) but is still designed."""
    from controllers import registry
    from controllers.onboard import encode_blob, roles_of
    from rada_model.parameter_sets import parameter_set
    obj = json.loads(rada("design", "--controller", "lqg-preview", "--preview", "5",
                          "--json").stdout)
    rt = registry.build("lqg-preview", parameter_set("table-4.5"), preview=5)
    assert obj["preview"] == 5 and len(obj["A"]) == 23 and obj["A"] == rt.A.tolist()
    assert obj["roles"] == list(roles_of(rt)) and obj["roles"][13:] == [35, 36] * 5
    assert obj["states"][13:15] == ["u_x[k-1]", "u_y[k-1]"] and obj["states"][-1] == "u_y[k-5]"
    assert max(abs(complex(*z)) for z in obj["poles"]) < 1.0
    assert encode_blob(rt)  # what the robot takes
    cpp = rada("design", "--controller", "lqg-preview", "--preview", "5", "--format",
               "cpp").stdout
    assert "namespace rada::lqg_preview" in cpp and "n_states = 23, n_inputs = 10" in cpp
    text = rada("design", "--controller", "lqg-preview", "--preview", "3").stdout
    assert "delayed 3 periods" in text and "19 states (6 held commands)" in text
    r = rada("design", "--controller", "lqg-preview", "--preview", "10", "--format", "cpp",
             check=False)
    assert r.returncode == 2 and r.stdout == "" and len(r.stderr.strip().splitlines()) == 1
    assert "33 states; the robot holds at most 32" in r.stderr
    assert len(json.loads(rada("design", "--controller", "lqg-preview", "--preview", "10",
                               "--json").stdout)["A"]) == 33
    r = rada("design", "--controller", "lqg-preview", "--weights", "/nonexistent.toml",
             check=False)
    assert r.returncode == 2 and "cannot read weights file" in r.stderr


def test_design_writes_a_cpp_header():
    out = rada("design", "--controller", "lqg-bot", "--format", "cpp").stdout
    assert "namespace rada::lqg_bot" in out and "inline void step(" in out


def test_scenario_json_has_the_contract_keys():
    obj = json.loads(rada("scenario", "--controller", "lqg", "--axis", "y", "--json").stdout)
    assert obj["controller"] == "lqg" and obj["axis"] == "y"
    assert set(obj["metrics"]) == {"rise_s", "stop_s", "overshoot_mps", "peak_accel_deg",
                                   "peak_stop_deg", "reject_accel_s", "reject_stop_s",
                                   # the band times' uncertainties (0 without noise)
                                   "rise_sd_s", "stop_sd_s", "reject_accel_sd_s",
                                   "reject_stop_sd_s"}
    assert all(obj["metrics"][k] == 0.0 for k in obj["metrics"] if "_sd_" in k)
    text = rada("scenario", "--controller", "lqg-pendulum-openloop", "--axis", "x").stdout
    assert "rise_s" in text and "thesis, on the real robot:" in text and "7.2.1" in text
    full = rada("scenario", "--controller", "lqg", "--axis", "x").stdout
    rise = next(line for line in full.splitlines() if line.split()[:1] == ["rise_s"])
    assert rise.split()[2] == "1.5" and "thesis 6.3" in full  # the real robot's figure, typed in
    for text in (full, rada("scenario", "--controller", "pid", "--axis", "x").stdout):
        assert "with" + "held" not in text  # (split: the layout test greps the sources)


def test_weights_file_is_used_and_bad_ones_are_one_line_errors(tmp_path):
    good = tmp_path / "w.toml"
    good.write_text((ROOT / "static/weights/thesis-lqg.toml").read_text()
                    .replace("Q_v = [10.0, 10.0,", "Q_v = [20.0, 20.0,"))
    a = json.loads(rada("design", "--json").stdout)
    b = json.loads(rada("design", "--weights", str(good), "--json").stdout)
    assert a["B"] != b["B"] and a["C"] == b["C"]  # Q_v changes the estimator only
    for text, words in (("Q_x = [1, 2,", "not valid TOML"),
                        ((ROOT / "static/weights/thesis-lqg.toml").read_text()
                         .replace("Q_u = [1.0,", "Q_u = [-1.0,"), "Q_u must be positive definite")):
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        r = rada("design", "--weights", str(bad), check=False)
        assert r.returncode != 0
        assert len(r.stderr.strip().splitlines()) == 1 and words in r.stderr
        assert "Traceback" not in r.stderr


@pytest.mark.parametrize("args,words", [
    (("linearize", "--params", "table-9"), "invalid choice"),
    (("linearize", "--subsystem", "wheels"), "invalid choice"),
    (("scenario", "--axis", "z"), "invalid choice"),
    (("sim", "--rate", "nan"), "positive number"),
    (("design", "--weights", "/nonexistent.toml"), "cannot read weights file"),
    (("nonsense",), "invalid choice"),
])
def test_bad_input_is_one_line_and_non_zero(args, words):
    r = rada(*args, check=False)
    assert r.returncode != 0
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert words in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("args", [("design", "--controller", "lqg-bot", "--json"),
                                  ("linearize", "--params", "table-9"),
                                  ("design", "--weights", "/nonexistent.toml")],
                         ids=["output", "usage error", "value error"])
def test_rada_as_a_process_answers_as_the_in_process_runs_of_these_tests(args):
    """The other tests run most commands through ``app.cli.main`` in the test's process
    (``tests/clirun.py``); the ``rada`` a shell starts gives the same code and the same text."""
    here, there = rada(*args, check=False), rada(*args, check=False, process=True)
    assert (here.returncode, here.stderr) == (there.returncode,
                                              there.stderr.replace("app.cli", "rada"))
    if here.stdout:  # the same design, up to the last bits of the linear algebra
        a, b = json.loads(here.stdout), json.loads(there.stdout)
        assert list(a) == list(b) and a["controller"] == b["controller"]
        for k in ("A", "B", "C", "D"):
            assert np.allclose(a[k], b[k], rtol=1e-9, atol=1e-12), k
    else:
        assert there.stdout == ""


# ---------------------------------------------------------------------------- key files
def test_keygen_writes_a_private_random_key_and_never_overwrites(tmp_path):
    key = tmp_path / "robot.key"
    out = rada("keygen", str(key)).stdout
    assert "32-byte key" in out and "--key-file" in out
    assert key.stat().st_mode & 0o777 == 0o600 and len(key.read_bytes()) == 32
    other = tmp_path / "other.key"
    rada("keygen", str(other))
    assert other.read_bytes() != key.read_bytes()
    before = key.read_bytes()
    r = rada("keygen", str(key), check=False)
    assert r.returncode == 2 and "already exists: refusing to overwrite it" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and key.read_bytes() == before


def bad_key_files(tmp_path) -> list[tuple[str, str]]:
    """(path, words of the error) for every kind of bad key file."""
    short = tmp_path / "short.key"
    short.write_bytes(b"k" * 16)
    short.chmod(0o600)
    long = tmp_path / "long.key"
    long.write_bytes(b"k" * 33)
    long.chmod(0o600)
    cases = [(str(tmp_path / "missing.key"), "does not exist"), (str(tmp_path), "a directory"),
             (str(short), "holds 16 bytes, a key is exactly 32 bytes"),
             (str(long), "holds 33 bytes")]
    if os.geteuid() == 0:  # root reads any file: one the kernel refuses to read
        cases.append(("/proc/self/mem", "is not readable"))
    else:
        locked = tmp_path / "locked.key"
        locked.write_bytes(b"k" * 32)
        locked.chmod(0)
        cases.append((str(locked), "is not readable"))
    return cases


@pytest.mark.parametrize("command", [
    ("hardware", "--telemetry-port", "0", "--robot", "127.0.0.1:9", "--port", "0"),
    ("robot-emulator", "--telemetry-to", "127.0.0.1:9", "--listen", "0")],
    ids=["hardware", "robot-emulator"])
def test_bad_key_files_are_one_line_and_exit_2(tmp_path, command):
    for path, words in bad_key_files(tmp_path):
        r = rada(*command, "--key-file", path, check=False)
        assert r.returncode == 2, (path, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert r.stderr.startswith("rada: error: --key-file: ") and words in r.stderr, r.stderr
        assert "Traceback" not in r.stderr and not r.stdout


def test_unauthenticated_and_a_key_file_contradict_each_other(tmp_path):
    key = tmp_path / "robot.key"
    rada("keygen", str(key))
    r = rada("hardware", "--telemetry-port", "0", "--robot", "127.0.0.1:9", "--port", "0",
             "--key-file", str(key), "--unauthenticated", check=False)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "--unauthenticated and --key-file contradict" in r.stderr and not r.stdout


@pytest.mark.parametrize("flags, words", [
    (("--loss", "1.5"), "--loss: a probability in [0, 1]"),
    (("--watchdog-deg", "0"), "--watchdog-deg: an angle in (0, 90]"),
    (("--watchdog-s", "-2"), "--watchdog-s: must be a finite number >= 0"),
    (("--loss", "x"), "--loss: not a number"),
    (("--latency", "-5"), "--latency: must be a finite number >= 0"),
    (("--jitter", "inf"), "--jitter: must be a finite number >= 0"),
    (("--stats-json", "/nonexistent/stats.json"), "--stats-json: stats file"),
])
def test_bad_network_and_stats_flags_are_one_line(flags, words):
    r = rada("robot-emulator", "--telemetry-to", "127.0.0.1:9", "--listen", "0", *flags,
             check=False)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert words in r.stderr and "Traceback" not in r.stderr


def test_a_loose_key_file_is_warned_about_and_the_stats_json_keys_are_exact(tmp_path):
    from app.link.protocol import DROP_REASONS
    key = tmp_path / "loose.key"
    rada("keygen", str(key))
    key.chmod(0o644)
    stats = tmp_path / "stats.json"
    r = rada("robot-emulator", "--telemetry-to", "127.0.0.1:9", "--listen", "0", "--duration",
             "0.3", "--key-file", str(key), "--stats-json", str(stats), process=True)
    warnings = [line for line in r.stderr.splitlines() if "warning" in line.lower()]
    assert len(warnings) == 1 and "accessible by its group or others (mode 0o644)" in warnings[0]
    assert f"chmod 600 {key}" in warnings[0] and "no --key-file" not in r.stderr
    obj = json.loads(stats.read_text())
    assert list(obj) == ["accepted", "dropped"] and obj["accepted"] == 0
    assert list(obj["dropped"]) == list(DROP_REASONS) and not any(obj["dropped"].values())
    assert "commands authenticated" in r.stdout


def test_the_unkeyed_emulator_says_anyone_can_drive_the_robot():
    r = rada("robot-emulator", "--telemetry-to", "127.0.0.1:9", "--listen", "0", "--duration",
             "0.2", process=True)
    warning = [line for line in r.stderr.splitlines() if line.startswith("WARNING")]
    assert len(warning) == 1 and "no --key-file" in warning[0]
    assert "can drive the robot" in warning[0] and "NOT authenticated" in r.stdout


FILE_METAVAR_EXCEPTIONS: dict[tuple[str, str], str] = {}
"""(command, flag) of a file-naming argument that is not a ``FileArg``, and why: none today."""


def _file_metavar(metavar) -> bool:
    import re
    return isinstance(metavar, str) and ("FILE" in metavar or bool(
        re.search(r"\.(toml|rrd|csv|parquet)\b", metavar)))


def test_every_argument_that_names_a_file_is_a_checked_file_argument():
    """An argument whose metavar names a file (``FILE``, ``.toml``, ``.rrd``, ``.csv``,
    ``.parquet``) has an ``app.argtypes.FileArg`` type: ``app.cli`` checks it before the
    command runs (a FIFO does not block it, an output does not overwrite it)."""
    import argparse

    from app import argtypes, cli
    ap = cli.build_parser()
    commands = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    seen, untyped = 0, []
    for name, sp in commands.choices.items():
        for action in sp._actions:
            if not _file_metavar(action.metavar):
                continue
            seen += 1
            flag = action.option_strings[-1] if action.option_strings else action.metavar
            if (name, flag) in FILE_METAVAR_EXCEPTIONS:
                continue
            if not isinstance(action.type, argtypes.FileArg):
                untyped.append(f"rada {name} {flag} {action.metavar}")
    assert seen >= 30  # the scan sees the commands' file arguments
    assert not untyped, f"file arguments without a FileArg type: {', '.join(untyped)}"
