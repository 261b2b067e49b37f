"""Review anywhere (``rada review``, ``rada compare`` of several runs and ``--plot``, ``rada
export``): files refused before anything starts, the web viewer without a display and its end
on SIGTERM, several runs in one recording, tables that compare like their recording, figures of
the requested size."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import psutil
import pyarrow.parquet as pq
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from app.record.writer import open_recorder
from app.review import viewer as viewer_mod
from app.review.runs import group_runs, multi_blueprint, run_labels, scan_runs
from app.review.viewer import has_display, viewer_url_line
from app.snapshot import Snapshot
from controllers.closed_loop import Sample, frozen
from controllers.metrics import METRIC_KEYS
from rada_model.names import N_STATE
from tests.clirun import rada
from tests.helpers import readline_within, wait_until
from tests.test_compare import (  # noqa: F401 - model_x, other_robot_x are fixtures
    DT,
    model_x,
    other_robot_x,
    read_rrd,
    run_rows,
    scalars,
    telemetry_sample,
    write_csv,
)
from tests.test_recorder import _listeners, child_env

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------- helpers
def hardware_run(path: Path, params, shift: int = 0, n: int = 200, controller: str = "pid"
                 ) -> Path:
    """A hardware recording of ``n`` telemetry packets (an x step at rows 100..150), its
    session clock starting ``shift`` periods late: the step at ``(100 + shift) * DT`` s."""
    shadow = Sample(t=0.0, y=frozen(np.full(5, 0.5)), positions=frozen(np.zeros(2)),
                    U=frozen(np.zeros(5)), motors=frozen(np.zeros(8)),
                    state=frozen(np.zeros(N_STATE)), batteries=frozen([14.8, 7.4]))
    with open_recorder(str(path), "hardware", params) as rec:
        for k in range(n):
            pkt, real = telemetry_sample(k)
            rec.log_snapshot(Snapshot(k=k, t=(k + shift) * DT, mode="hardware",
                                      controller=controller, refs=pkt.refs, main=real,
                                      shadow=shadow, robot_time=real.t))
    return path


def group_alive(pgid: int) -> list[int]:
    """Processes of group ``pgid`` still running; zombies (the ``BROWSER=true`` child that
    rerun never reaps, re-parented to this test process as the subreaper) are reaped here."""
    alive = []
    for p in psutil.process_iter():
        try:
            if os.getpgid(p.pid) != pgid:
                continue
            if p.status() == psutil.STATUS_ZOMBIE:
                if p.ppid() == os.getpid():
                    os.waitpid(p.pid, os.WNOHANG)
                continue
            alive.append(p.pid)
        except (psutil.Error, ProcessLookupError, ChildProcessError):
            continue
    return alive


def cli(argv: list[str]) -> tuple[int, str, str]:
    """``rada ARGV`` in this process: (exit code, standard output, standard error)."""
    r = rada(*argv, check=False)
    return r.returncode, r.stdout, r.stderr


def one_line_exit_2(code: int, out: str, err: str, prefix: str) -> str:
    lines = err.strip().splitlines()
    assert code == 2 and out == "", (code, out, err)
    assert len(lines) == 1 and lines[0].startswith(prefix) and "Traceback" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """Two hardware runs whose steps start 1.0 s and 1.3 s into their sessions."""
    from rada_model.parameter_sets import parameter_set
    d = tmp_path_factory.mktemp("runs")
    p = parameter_set()
    return hardware_run(d / "pid.rrd", p), hardware_run(d / "lqg.rrd", p, shift=30,
                                                        controller="lqg")


@pytest.fixture(scope="module")
def logs(tmp_path_factory, model_x, other_robot_x):  # noqa: F811 - the fixtures
    """The model's own x step test and another robot's, as robot logger CSVs."""
    d = tmp_path_factory.mktemp("logs")
    return (write_csv(d / "model.csv", run_rows(*model_x)),
            write_csv(d / "robot.csv", run_rows(*other_robot_x)))


@pytest.fixture(scope="module")
def robot_rrd(logs):
    """``rada compare robot.csv``: a hardware recording of a robot unlike the model, with its
    JSON report."""
    out = logs[1].with_name("robot-recording.rrd")
    res = subprocess.run([sys.executable, "-m", "app.cli", "compare", str(logs[1]), "--json",
                          "--out", str(out)], capture_output=True, text=True, cwd=ROOT,
                         env=child_env(), timeout=120)
    assert res.returncode == 0, res.stderr
    return out, json.loads(res.stdout)


# ---------------------------------------------------------------------------- review: bad files
def bad_file(tmp_path: Path, case: str, params) -> Path:
    if case == "readme":
        return ROOT / "README.md"
    if case == "directory":
        (tmp_path / "dir.rrd").mkdir()
        return tmp_path / "dir.rrd"
    path = tmp_path / f"{case}.rrd"
    if case == "empty":
        path.write_bytes(b"")
    elif case == "header_only":
        path.write_bytes(b"RRF2")
    elif case == "truncated":
        good = hardware_run(tmp_path / "good.rrd", params, n=50)
        data = good.read_bytes()
        path.write_bytes(data[:len(data) // 2])
    return path


@pytest.mark.parametrize("case,why", [
    ("readme", "is not a readable Rerun recording (no RRF2 header)"),
    ("empty", "is not a readable Rerun recording (empty)"),
    ("header_only", "is not a readable Rerun recording (only 4 bytes)"),
    ("directory", "is a directory, not a recording"),
    ("missing", "no recording at"),
])
def test_review_refuses_what_is_not_a_recording_before_anything_starts(
        tmp_path, monkeypatch, params, case, why):
    def no_viewer(*a, **k):
        raise AssertionError("the viewer was started")

    monkeypatch.setattr(viewer_mod.subprocess, "Popen", no_viewer)
    path = bad_file(tmp_path, case, params)
    good = hardware_run(tmp_path / "ok.rrd", params, n=20)
    for argv in ([str(path)], [str(good), str(path)]):  # alone, and after a good one
        line = one_line_exit_2(*cli(["review", *argv]), "rada review: ")
        assert why in line and str(path.name) in line, line


def test_display_detection_and_the_url_line():
    assert not has_display({})
    assert not has_display({"DISPLAY": "", "WAYLAND_DISPLAY": ""})
    if sys.platform.startswith("linux"):
        assert has_display({"DISPLAY": ":0"}) and has_display({"WAYLAND_DISPLAY": "wayland-0"})
        assert has_display({"WAYLAND_SOCKET": "3"})
    line = viewer_url_line("http://127.0.0.1:41275?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A40727"
                           "%2Fproxy")
    assert line.startswith("rada review: open http://127.0.0.1:41275?url=rerun%2Bhttp") and \
        "\n" not in line
    assert "ssh -L 41275:127.0.0.1:41275 -L 40727:127.0.0.1:40727" in line


# ---------------------------------------------------------------------------- several runs
def test_labels():
    assert run_labels([["a/run.rrd"], ["b/run.rrd"], ["c/run.rrd"]], None) == [
        "run", "run-2", "run-3"]
    assert run_labels([["x/day-0001.rrd", "x/day-0002.rrd"], ["y/pid.rrd"]], None) == [
        "day", "pid"]
    assert run_labels([["a.rrd"], ["b.rrd"]], ["before", "after"]) == ["before", "after"]
    for labels, why in ((["one"], "1 --label for 2 runs"), (["a", "a"], "its own label"),
                        (["a/b", "c"], "use letters")):
        with pytest.raises(ValueError, match=why):
            run_labels([["a.rrd"], ["b.rrd"]], labels)


def test_several_runs_become_one_recording_aligned_on_the_step(tmp_path, two_runs):
    from app.review.runs import combine
    a, b = map(str, two_runs)
    groups = group_runs([a, b])
    assert groups == [[a], [b]]
    runs, alignment = scan_runs(groups, ["pid", "lqg"])
    assert [r.step_s for r in runs] == [pytest.approx(1.0, abs=1e-9),
                                        pytest.approx(1.3, abs=1e-9)]
    assert "aligned on the step" in alignment
    out = tmp_path / "both.rrd"
    combine(runs, out)
    reader = RrdReader(str(out))
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    df = read_rrd(out, "sim_time", ["/pid/real/xdot", "/lqg/real/xdot", "/lqg/ref/xdot_ref",
                                    "/pid/sim/xdot"])
    for label in ("pid", "lqg"):  # every row of each run, its step at t = 0
        rows = df[df[f"/{label}/real/xdot:Scalars:scalars"].notna()]
        t = rows["sim_time"].to_numpy().astype("timedelta64[ns]").astype(np.int64) / 1e9
        assert t.size == 200
        np.testing.assert_allclose(t, (np.arange(200) - 100) * DT, atol=1e-9)
    np.testing.assert_array_equal(scalars(df, "/pid/real/xdot"), scalars(df, "/lqg/real/xdot"))
    np.testing.assert_array_equal(scalars(df, "/pid/sim/xdot"), np.full(200, 0.5))
    assert "robot_time" not in df.columns  # one robot's clock does not line two runs up
    static = read_rrd(out, None, ["/pid/real/xdot", "/lqg/sim/theta", "/lqg/metrics/**"])
    assert static["/pid/real/xdot:SeriesLines:names"].iloc[0][0] == "xdot [m/s] (pid real)"
    assert static["/lqg/sim/theta:SeriesLines:names"].iloc[0][0] == \
        "theta [rad] (lqg shadow sim)"
    # the angles again in degrees, each run's
    deg = read_rrd(out, "sim_time", ["/lqg/deg/sim/theta", "/lqg/sim/theta"])
    np.testing.assert_allclose(scalars(deg, "/lqg/deg/sim/theta"),
                               np.degrees(scalars(deg, "/lqg/sim/theta")), rtol=1e-12)
    static = read_rrd(out, None, ["/lqg/deg/sim/theta"])
    assert static["/lqg/deg/sim/theta:SeriesLines:names"].iloc[0][0] == \
        "theta [deg] (lqg shadow sim)"
    # The layout: one plot per signal with every run in it, no legend over the data.
    left = multi_blueprint(["pid", "lqg"]).root_container.contents[0]
    views = {v.name.split(":")[0]: list(v.contents) for pair in left.contents
             for v in pair.contents}
    assert views["x velocity [m/s], every run"] == [
        "/pid/real/xdot", "/pid/sim/xdot", "/pid/ref/xdot_ref",
        "/lqg/real/xdot", "/lqg/sim/xdot", "/lqg/ref/xdot_ref"]
    assert views["pitch theta [deg], every run"][:3] == [
        "/pid/deg/real/theta", "/pid/deg/sim/theta", "/pid/deg/ref/theta_ref"]
    assert set(views) == {"x velocity [m/s], every run", "pitch theta [deg], every run",
                          "y velocity [m/s], every run", "roll phi [deg], every run",
                          "yaw psi [deg], every run", "commands U [PWM], every run"}
    assert len(views["commands U [PWM], every run"]) == 2 * 2 * 5
    names = [v.name for pair in left.contents for v in pair.contents]
    assert all("pid blue; lqg red" in n for n in names), names


def test_runs_without_a_step_start_at_their_own_start(tmp_path, two_runs, params):
    flat = tmp_path / "flat.rrd"
    with open_recorder(str(flat), "sim", params) as rec:
        for k in range(50):
            rec.log_snapshot(Snapshot(k=k, t=5.0 + k * DT, mode="sim", controller="lqg",
                                      refs=frozen(np.zeros(5)), main=telemetry_sample(k)[1]))
    runs, alignment = scan_runs([[str(two_runs[0])], [str(flat)]])
    assert [r.label for r in runs] == ["pid", "flat"]
    assert [r.offset_s for r in runs] == [pytest.approx(0.0), pytest.approx(5.0)]
    assert "own start" in alignment and "flat: no step" in alignment


def test_runs_with_no_common_signal_are_refused(tmp_path, two_runs, monkeypatch):
    foreign = tmp_path / "points.rrd"
    rec = rr.RecordingStream("someone_else")
    rec.save(str(foreign))
    for k in range(5):
        rec.set_time("sim_time", duration=k * 0.1)
        rec.log("/points", rr.Points3D([[k, 0, 0]]))
        rec.log("/scalar", rr.Scalars(float(k)))
    rec.disconnect()
    monkeypatch.setattr(viewer_mod.subprocess, "Popen", None)  # never reached
    line = one_line_exit_2(*cli(["review", str(two_runs[0]), str(foreign)]),
                           "rada review: ")
    assert "no common signal" in line and "points: none" in line


@pytest.mark.realtime
def test_review_without_a_display_serves_the_web_viewer_and_sigterm_ends_it(two_runs):
    """``rada review A B`` with no display: the web viewer on 127.0.0.1, one line with its URL;
    SIGTERM ends it, its process group, its ports and the combined temporary recording.
    The user's ``RUST_LOG`` here keeps only rerun's warnings: the URL, an ``INFO`` line of
    rerun's, is printed all the same (the other web-viewer test runs with no ``RUST_LOG``)."""
    env = {k: v for k, v in child_env().items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET", "BROWSER")}
    env["RUST_LOG"] = "warn"
    earlier = set(Path(tempfile.gettempdir()).glob("rada-review-*"))
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "review", *map(str, two_runs),
                             "--label", "pid", "--label", "lqg", "--port", "0",
                             "--grpc-port", "0"], cwd=ROOT, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    try:
        line = readline_within(proc.stdout)  # the URL line is the first thing on stdout
        m = re.match(r"rada review: open (http://127\.0\.0\.1:(\d+)\?url=\S+%3A(\d+)%2Fproxy) "
                     r"in a browser .*ssh -L (\d+):127\.0\.0\.1:\d+ -L (\d+):", line)
        assert m, line
        http, grpc = int(m.group(2)), int(m.group(3))
        assert (int(m.group(4)), int(m.group(5))) == (http, grpc)
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        assert len(children) == 1
        viewer = int(children[0])
        assert os.getpgid(viewer) == viewer != os.getpgid(proc.pid)  # its own group
        cmd = Path(f"/proc/{viewer}/cmdline").read_bytes().split(b"\0")
        assert "--web-viewer" in [c.decode() for c in cmd]
        # the combined recording, which review sends the viewer (app.review.viewer._push)
        made = [p / "pid+lqg.rrd" for p in set(Path(tempfile.gettempdir()).glob("rada-review-*"))
                - earlier]
        assert len(made) == 1 and made[0].is_file(), made
        combined = made[0]
        listening = _listeners()
        assert {("127.0.0.1", http), ("127.0.0.1", grpc)} <= listening
        assert not {("0.0.0.0", http), ("0.0.0.0", grpc)} & listening
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 130
        assert group_alive(viewer) == []  # nothing left running in the viewer's group
        assert not {("127.0.0.1", http), ("127.0.0.1", grpc)} & _listeners()
        assert not combined.parent.exists()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.realtime
def test_the_web_viewer_serves_the_whole_recording_and_idles_with_nobody_watching(two_runs,
                                                                                   tmp_path):
    """``rada review --web``: the viewer's server holds every chunk of the recording and of
    its companion in degrees (a client saving what it serves gets them all, with the
    blueprint), and with no browser connected the
    viewer takes no CPU to speak of (rerun given the file on its command line does:
    ``bench/review_idle.py``, figures in docs/measurements.md)."""
    from app.review.viewer import rerun_executable
    env = {k: v for k, v in child_env().items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET", "RUST_LOG")}
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "review", str(two_runs[0]),
                             "--web", "--port", "0", "--grpc-port", "0"], cwd=ROOT, env=env,
                            text=True, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    saver = None
    try:
        line = readline_within(proc.stdout)
        grpc = int(re.search(r"%3A(\d+)%2Fproxy", line).group(1))
        viewer = psutil.Process(int(Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
                                    .read_text().split()[0]))
        got = tmp_path / "served.rrd"
        saver = subprocess.Popen([rerun_executable(), "--connect",
                                  f"rerun+http://127.0.0.1:{grpc}/proxy", "--save", str(got),
                                  "--bind", "127.0.0.1", "--port", "0"],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        from app.review.degrees import write_companion
        companion = tmp_path / "degrees.rrd"  # what review sends beside the run
        write_companion([str(two_runs[0])], str(companion))
        want = sum(1 for f in (two_runs[0], companion) for _ in RrdReader(str(f)).stream())

        def served():
            """(chunks, blueprints) saved so far; None while a read meets the saver mid-write
            (it raises then: not yet, never a count)."""
            with contextlib.suppress(Exception):
                return (sum(1 for _ in RrdReader(str(got)).stream()),
                        len(RrdReader(str(got)).blueprints()))
            return None

        n, blueprints = wait_until(lambda: (c := served()) is not None and c[0] >= want and c,
                                   timeout=30, interval=0.5, what="every chunk served")
        assert n == want
        assert blueprints == 2  # the file's, and the degrees one
        saver.terminate()
        saver.wait(10)
        viewer.cpu_percent()  # nobody connected now
        time.sleep(5.0)
        assert viewer.cpu_percent() < 10.0  # percent of one core
    finally:
        for p in (saver, proc):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(20)
                if p.poll() is None:
                    p.kill()
                    p.wait()


# ---------------------------------------------------------------------------- compare, several
def test_compare_several_runs_side_by_side(tmp_path, logs):
    model, robot = logs
    code, out, _ = cli(["compare", str(model), str(robot), "--json"])
    assert code == 0
    runs = json.loads(out)["runs"]
    assert [r["label"] for r in runs] == ["model", "robot"]
    assert [r["file"] for r in runs] == [str(model), str(robot)]
    assert all(r["out"] is None and r["recording"] == "" for r in runs)  # none unless asked
    code, single, _ = cli(["compare", str(robot), "--json"])  # the one-log object
    one = json.loads(single)
    assert code == 0 and one == {k: v for k, v in runs[1].items() if k not in ("label", "file")}
    code, out, _ = cli(["compare", str(model), str(robot), "--json", "--out",
                        str(tmp_path / "m.rrd"), "--out", str(tmp_path / "r.rrd")])
    assert code == 0 and [r["out"] for r in json.loads(out)["runs"]] == [
        str(tmp_path / "m.rrd"), str(tmp_path / "r.rrd")]
    assert (tmp_path / "m.rrd").exists() and (tmp_path / "r.rrd").exists()
    for k in METRIC_KEYS:  # the model compared with itself: equal; the other robot: not
        assert runs[0]["real"][k] == pytest.approx(runs[0]["sim"][k], abs=1e-12), k
    assert runs[1]["real"]["rise_s"] - runs[1]["sim"]["rise_s"] == pytest.approx(0.07,
                                                                                 abs=0.02)
    code, text, _ = cli(["compare", str(model), str(robot), "--label", "before", "--label",
                         "after"])
    assert code == 0 and "before real" in text and "after sim" in text and "rise_s" in text


def test_compare_runs_with_no_common_signal_are_refused(tmp_path, logs):
    rows = run_rows(*_swap_axes())
    y_run = write_csv(tmp_path / "y.csv", rows)
    line = one_line_exit_2(*cli(["compare", str(logs[0]), str(y_run)]), "rada: error:")
    assert "no common signal" in line and "model: x, y: y" in line
    assert not (tmp_path / "y.compare.rrd").exists()  # refused before anything is written
    line = one_line_exit_2(*cli(["compare", str(logs[0]), str(y_run), "--out", "o.rrd"]),
                           "rada: error:")
    assert "--out: once per log (2 logs, 1 --out)" in line


def _swap_axes():
    """A y step test's rows (run_rows' input): the mast still, the y reference 0.35 m/s from
    1 to 2 s."""
    n = 300
    refs = np.zeros((n, 5))
    refs[100:200, 4] = 0.35
    run = SimpleNamespace(t=np.arange(n) * DT, y=np.zeros((n, 5)), refs=refs,
                          u=np.zeros((n, 5)), motors=np.zeros((n, 8)), controller="lqg")
    return run, np.zeros((n, 2))


# ---------------------------------------------------------------------------- export
def test_an_exported_log_compares_like_its_recording(tmp_path, robot_rrd):
    rrd, report = robot_rrd
    csv_out, parquet_out = tmp_path / "robot.csv", tmp_path / "robot.parquet"
    assert cli(["export", str(rrd), "--out", str(csv_out)])[0] == 0
    code, out, _ = cli(["compare", str(csv_out), "--json", "--out", str(tmp_path / "a.rrd")])
    again = json.loads(out)
    assert code == 0 and again["rows"] == report["rows"] == 2000
    for side in ("real", "sim", "difference"):
        for k in METRIC_KEYS:
            assert again[side][k] == pytest.approx(report[side][k], abs=1e-9), (side, k)
    for k, v in report["rms"].items():
        assert again["rms"][k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
    # Parquet: the same table.
    assert cli(["export", str(rrd), "--out", str(parquet_out)])[0] == 0
    table = pq.read_table(parquet_out).to_pandas()
    from app.review.logs import load_log
    log = load_log(csv_out)
    assert list(table.columns)[:5] == ["t", "phi", "theta", "psi", "xdot"]
    np.testing.assert_array_equal(table["theta"].to_numpy(), log.y[:, 1])
    np.testing.assert_array_equal(table["t"].to_numpy(), log.t)
    assert set(table["controller"]) == {"lqg"}


def test_export_sim_ref_and_all(tmp_path, robot_rrd):
    rrd, report = robot_rrd
    sim_csv = tmp_path / "sim.csv"
    assert cli(["export", str(rrd), "--out", str(sim_csv), "--what", "sim"])[0] == 0
    code, out, _ = cli(["compare", str(sim_csv), "--json", "--out", str(tmp_path / "s.rrd")])
    as_real = json.loads(out)  # the shadow simulation as the "robot": the model's own metrics
    for k in METRIC_KEYS:
        assert as_real["real"][k] == pytest.approx(report["sim"][k], abs=1e-9), k
    ref_csv = tmp_path / "ref.csv"
    assert cli(["export", str(rrd), "--out", str(ref_csv), "--what", "ref"])[0] == 0
    ref = pd.read_csv(ref_csv, comment="#")
    assert list(ref.columns) == ["t", "phi_ref", "theta_ref", "psi_ref", "xdot_ref", "ydot_ref"]
    assert len(ref) == 2000 and np.count_nonzero(ref["xdot_ref"] == 0.35) == 1000
    everything = tmp_path / "all.parquet"
    assert cli(["export", str(rrd), "--out", str(everything), "--what", "all"])[0] == 0
    table = pq.read_table(everything).to_pandas()
    assert {"sim_time", "robot_time", "real_theta", "sim_theta", "sim_state_omega1",
            "real_motors_uw4", "ref_xdot_ref", "real_V_quad"} <= set(table.columns)
    assert len(table) == 2000
    np.testing.assert_array_equal(table["ref_xdot_ref"].to_numpy(), ref["xdot_ref"].to_numpy())
    sim = pd.read_csv(sim_csv, comment="#")
    np.testing.assert_array_equal(table["sim_theta"].to_numpy(), sim["theta"].to_numpy())


@pytest.mark.parametrize("case,why", [
    ("format", "unknown table format '.txt'"),
    ("not_rrd", "not a recording (.rrd)"),
    ("truncated", "(damaged recording: truncated.rrd: cut at byte"),
    ("itself", "the recording of FILE.rrd: refusing to overwrite an input"),
    ("no_dir", "does not exist"),
    ("sim_recording", "no /real data"),
])
def test_export_bad_input_is_one_line_and_writes_nothing(tmp_path, params, case, why,
                                                         two_runs):
    rrd, out = two_runs[0], tmp_path / "out.csv"
    if case == "format":
        out = tmp_path / "out.txt"
    elif case == "not_rrd":
        rrd = ROOT / "README.md"
    elif case == "truncated":
        rrd = bad_file(tmp_path, "truncated", params)
    elif case == "itself":
        copy = tmp_path / "copy.rrd"
        shutil.copy(two_runs[0], copy)
        out.symlink_to(copy)  # out.csv is the recording under another name
        rrd = copy
    elif case == "no_dir":
        out = tmp_path / "nowhere" / "out.csv"
    elif case == "sim_recording":
        rrd = tmp_path / "sim.rrd"
        with open_recorder(str(rrd), "sim", params) as rec:
            rec.log_snapshot(Snapshot(k=0, t=0.0, mode="sim", controller="lqg",
                                      refs=frozen(np.zeros(5)), main=telemetry_sample(0)[1]))
    before = sorted(p.name for p in tmp_path.rglob("*"))
    size = Path(rrd).stat().st_size if Path(rrd).exists() else None
    # The files are checked before the command starts (app.filecheck): "rada: error: ".
    line = one_line_exit_2(*cli(["export", str(rrd), "--out", str(out)]),
                           "rada: error: " if case in ("itself", "no_dir") else "rada export: ")
    assert why in line, line
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing (half-)written
    if size is not None:
        assert Path(rrd).stat().st_size == size


# ---------------------------------------------------------------------------- the figure
def test_compare_plot_png_and_svg_of_the_requested_size(tmp_path, logs):
    import matplotlib.image as mpimg
    png, svg = tmp_path / "fig.png", tmp_path / "fig.svg"
    code, _, err = cli(["compare", str(logs[1]), "--out", str(tmp_path / "c.rrd"), "--plot",
                        str(png), "--plot-size", "8x5", "--plot-dpi", "100"])
    assert code == 0 and f"figure {png}" in err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(png)
    assert img.shape[:2] == (500, 800)
    ink = np.mean(np.any(img[:, :, :3] < 0.9, axis=2))  # share of pixels that are not white
    assert 0.02 < ink < 0.5, ink
    code, _, _ = cli(["compare", str(logs[0]), str(logs[1]), "--plot", str(svg)])
    assert code == 0
    root = ET.parse(svg).getroot()
    assert root.tag.endswith("svg") and (root.get("width"), root.get("height")) == (
        "720pt", "432pt")  # the default 10 x 6 in at 72 pt per inch
    text = svg.read_text()
    for label in ("[m/s]", "[deg]", "time t - t0 [s]", "x axis", "y axis", "model: real",
                  "robot: simulated", "reference"):
        assert label in text, label
    assert not list(tmp_path.glob(".fig*"))  # no temporary file left


@pytest.mark.parametrize("argv,why", [
    (["--plot", "fig.jpg"], "unknown figure format '.jpg'"),
    (["--plot", "fig.png", "--plot-size", "0x5"], "more than 0"),
    (["--plot", "fig.png", "--plot-size", "big"], "expected WxH"),
    (["--plot", "fig.png", "--plot-dpi", "5"], "expected 10..1200"),
    (["--plot", "nowhere/fig.png"], "does not exist"),
])
def test_bad_plot_options_are_one_line_before_anything_runs(tmp_path, logs, argv, why,
                                                            monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "c.rrd"
    line = one_line_exit_2(*cli(["compare", str(logs[0]), "--out", str(out), *argv]),
                           "rada: error:")
    assert why in line, line
    assert list(tmp_path.iterdir()) == []  # neither the recording nor a figure


def test_help_names_the_new_commands():
    code, text, _ = cli(["--help"])
    assert code == 0
    assert "export" in text and "review" in text and "compare" in text


def test_the_viewers_log_shows_only_its_warnings_and_errors_without_colour_codes():
    from app.review.viewer import viewer_log_line
    info = ("\x1b[2m2026-12-23T17:20:45.449686Z\x1b[0m \x1b[32m INFO\x1b[0m "
            "\x1b[2mre_importer::import_file\x1b[0m\x1b[2m:\x1b[0m Loading \"run.rrd\"\n")
    warn = ("\x1b[2m2026-12-23T17:20:45.5Z\x1b[0m \x1b[33m WARN\x1b[0m "
            "\x1b[2mre_viewer\x1b[0m\x1b[2m:\x1b[0m something odd\n")
    assert viewer_log_line(info) is None
    assert viewer_log_line(warn) == "rerun: warn: something odd"
    assert viewer_log_line("\x1b[31mthread 'main' panicked\x1b[0m\n") == "thread 'main' panicked"
    assert viewer_log_line("\n") is None


def test_the_review_blueprint_draws_degrees_without_legends_and_an_eye_on_the_whole_robot():
    """The degree blueprint's angle plots draw the /deg series, the velocities stay in m/s;
    no time series draws a legend (each name says its colours); the 3D view's eye looks at
    the robot from far enough to hold its 1.9 m mast."""
    import math

    from app.record.schema import EYE, blueprint

    def leaves(container):
        for child in getattr(container, "contents", ()):
            if hasattr(child, "origin"):
                yield child
            else:
                yield from leaves(child)

    for mode, sources in (("hardware", ("real", "sim")), ("sim", ("sim",))):
        views = {v.name.split(":")[0]: v for v in leaves(blueprint(mode, degrees=True)
                                                         .root_container)}
        assert list(views["pitch theta [deg]"].contents) == [
            f"/deg/{s}/theta" for s in sources] + ["/deg/ref/theta_ref"]
        assert list(views["x velocity [m/s]"].contents) == [
            f"/{s}/xdot" for s in sources] + ["/ref/xdot_ref"]
        for v in views.values():
            if type(v).__name__ == "TimeSeriesView":
                assert ":" in v.name, v.name  # the colour key
                legend = [p for p in v.properties.values() if type(p).__name__ == "PlotLegend"]
                assert legend and legend[0].visible.as_arrow_array().to_pylist() == [False]
    eye, target = EYE["position"], EYE["look_target"]
    distance = math.dist(eye, target)
    assert distance > 3.0  # a 75-degree view 3 m away holds 4.6 m: the mast and its travel


def test_one_run_opens_with_its_angles_in_degrees_and_the_file_untouched(tmp_path, two_runs,
                                                                         monkeypatch):
    """``rada review run.rrd`` opens the run, a companion of the same recording with every
    angle in degrees, and the degree blueprint; the run's file is not changed; they go in a
    temporary folder that is removed when the viewer ends. The web viewer is given the
    files over its gRPC server (``app.review.viewer._push``), not on its command line, the
    degree blueprint last."""
    run = two_runs[0]
    before = run.read_bytes()
    seen = {}

    def viewer(cmd, web, open_browser, files=()):
        seen["cmd"], seen["files"] = list(cmd), list(files)
        seen["exist"] = [Path(c).is_file() for c in files]
        seen["companion"] = read_rrd(Path(files[1]), "sim_time",
                                     ["/deg/real/theta", "/deg/ref/theta_ref"])
        seen["ids"] = [r.recording_id for r in RrdReader(files[1]).recordings()] + \
            [r.recording_id for r in RrdReader(str(run)).recordings()]
        return 0

    monkeypatch.setattr(viewer_mod, "_run_viewer", viewer)
    assert viewer_mod.review(str(run), web=True, port=0, grpc_port=0, open_browser=False) == 0
    cmd, files = seen["cmd"], seen["files"]
    assert files[0] == str(run) and files[1].endswith("degrees.rrd") and files[2].endswith(
        ".rbl") and len(files) == 3  # the degree blueprint last: the active one
    assert "--web-viewer" in cmd and not [c for c in cmd if c.endswith((".rrd", ".rbl"))]
    assert all(seen["exist"]) and not Path(files[1]).exists()  # removed after the viewer
    assert seen["ids"][0] == seen["ids"][1]  # one recording in the viewer
    theta = read_rrd(run, "sim_time", ["/real/theta"])
    np.testing.assert_allclose(scalars(seen["companion"], "/deg/real/theta"),
                               np.degrees(scalars(theta, "/real/theta")), rtol=1e-12)
    assert run.read_bytes() == before
