"""Tests of app.record (schema, writer): round trips through real .rrd files, rerun's verifier,
signals, a disk that fills, bad paths, the viewer launcher and the drawing-frame poses."""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections import namedtuple
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from app.record import writer as recmod
from app.record.schema import blueprint, poses
from app.record.writer import install_signal_flush, open_recorder
from app.review.viewer import review, review_command
from app.snapshot import Snapshot
from controllers.closed_loop import Sample, frozen
from rada_model.kinematics import (
    mast_top,
    quat_wxyz_from_matrix,
    rot_ep,
    rot_er,
    rotation_z_up,
    wxyz_to_xyzw,
)
from rada_model.names import INPUT_NAMES, MOTOR_NAMES, N_STATE, OUTPUT_NAMES, REF_NAMES, STATE_NAMES
from rada_model.parameter_sets import parameter_set
from rada_model.parameters import Params
from tests.helpers import readline_within

ROOT = Path(__file__).resolve().parents[1]
RERUN = str(Path(sys.executable).parent / "rerun")
DT = 0.01
TICKS = 300


@pytest.fixture(scope="module")
def params() -> Params:
    return parameter_set()


@pytest.fixture(autouse=True)
def strict_rerun():
    """Rerun raises on misuse instead of warning: any API mistake fails the recorder (and test)."""
    old = rr.strict_mode()
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(old)


def make_sample(k: int, source: str, seed: int = 0) -> Sample:
    """Deterministic, distinct data per tick and source."""
    rng = np.random.default_rng(1000 * seed + k + (0 if source == "sim" else 500_000))
    return Sample(t=k * DT, y=frozen(rng.normal(0, 0.1, 5)), positions=frozen(rng.normal(0, 1, 2)),
                  U=frozen(rng.normal(0, 1e3, 5)), motors=frozen(rng.normal(15000, 500, 8)),
                  state=frozen(rng.normal(0, 0.2, N_STATE)) if source == "sim" else None,
                  batteries=frozen([14.8 - 1e-3 * k, 7.4]))


def make_refs(k: int) -> np.ndarray:
    return frozen([0.0, 0.0, 0.0, 0.35 if k * DT >= 1.0 else 0.0, 0.01 * k])


def make_snapshot(k: int, mode: str) -> Snapshot:
    if mode == "hardware":
        return Snapshot(k=k, t=k * DT, mode="hardware", controller="lqg", refs=make_refs(k),
                        main=make_sample(k, "real"), shadow=make_sample(k, "sim"),
                        robot_time=500.0 + k * DT)
    return Snapshot(k=k, t=k * DT, mode="sim", controller="lqg", refs=make_refs(k),
                    main=make_sample(k, "sim"))


def read(path, index: str | None, contents):
    return (RrdReader(str(path)).stream().collect().reader(index=index, contents=contents)
            .to_pandas())


def scalars(df, path: str) -> np.ndarray:
    col = df[f"{path}:Scalars:scalars"].dropna()
    return np.array([float(v[0]) for v in col])


def times_s(df, index: str = "sim_time", path: str | None = None) -> np.ndarray:
    if path is not None:
        df = df[df[f"{path}:Scalars:scalars"].notna()]
    return df[index].to_numpy().astype("timedelta64[ns]").astype(np.int64) / 1e9


def step_held(df, path: str, t: np.ndarray) -> np.ndarray:
    """The values at times ``t`` of a signal logged on change: each row's value holds until the
    next row (every ``t`` must be at or after the first row)."""
    rows_t, values = times_s(df, path=path), scalars(df, path)
    i = np.searchsorted(rows_t, np.asarray(t) + 1e-9, side="right") - 1
    assert (i >= 0).all(), f"{path}: times before its first row"
    return values[i]


def verify(path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([RERUN, "rrd", "verify", *extra, str(path)], capture_output=True,
                          text=True, timeout=60)


def child_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


# ---------------------------------------------------------------------------- round trips
def test_sim_run_round_trip(tmp_path, params):
    path = tmp_path / "sim.rrd"
    with open_recorder(str(path), "sim", params) as rec:
        for k in range(TICKS):
            rec.log_snapshot(make_snapshot(k, "sim"))
        rec.log_metrics("lqg x", {"overshoot_deg": 1.25, "rise_time_s": 0.8, "status": "ok"})
        assert rec.status.startswith("recording: ") and rec.status.endswith(" MB")
    assert not rec.failed
    assert rec.rows_logged == {"sim": TICKS, "real": 0, "ref": TICKS}
    assert rec.status.startswith("recording closed: ")

    df = read(path, "sim_time", ["/sim/**"])
    t_expected = np.arange(TICKS) * DT
    for j, name in enumerate(OUTPUT_NAMES):
        got = scalars(df, f"/sim/{name}")
        assert got.size == TICKS
        np.testing.assert_array_equal(got, [make_sample(k, "sim").y[j] for k in range(TICKS)])
    np.testing.assert_allclose(times_s(df, path="/sim/theta"), t_expected, atol=1e-9)
    for j, name in enumerate(STATE_NAMES):
        np.testing.assert_array_equal(scalars(df, f"/sim/state/{name}"),
                                      [make_sample(k, "sim").state[j] for k in range(TICKS)])
    for j, name in enumerate(MOTOR_NAMES):
        np.testing.assert_array_equal(scalars(df, f"/sim/motors/{name}"),
                                      [make_sample(k, "sim").motors[j] for k in range(TICKS)])
    for name in INPUT_NAMES:
        assert scalars(df, f"/sim/{name}").size == TICKS
    np.testing.assert_array_equal(scalars(df, "/sim/x"),
                                  [make_sample(k, "sim").positions[0] for k in range(TICKS)])
    np.testing.assert_array_equal(scalars(df, "/sim/V_quad"), 14.8 - 1e-3 * np.arange(TICKS))
    # One pose per tick, and the SI unit in the series name.
    assert df["/sim/robot:Transform3D:translation"].notna().sum() == TICKS
    assert df["/sim/robot/mast:Transform3D:quaternion"].notna().sum() == TICKS
    assert df["/sim/theta:SeriesLines:names"].dropna().iloc[0][0] == "theta [rad] (sim)"
    assert df["/sim/xdot:SeriesLines:names"].dropna().iloc[0][0] == "xdot [m/s] (sim)"

    # The references are logged on change: every tick's value, held until the next row.
    ref = read(path, "sim_time", ["/ref/**"])
    for j, name in enumerate(REF_NAMES):
        np.testing.assert_array_equal(step_held(ref, f"/ref/{name}", t_expected),
                                      [make_refs(k)[j] for k in range(TICKS)])
    # Of each run of equal values the first and the last row: a step, drawn as a step.
    np.testing.assert_allclose(times_s(ref, path="/ref/xdot_ref"), [0.0, 0.99, 1.0, 2.99])
    np.testing.assert_allclose(times_s(ref, path="/ref/phi_ref"), [0.0, 2.99])
    assert scalars(ref, "/ref/ydot_ref").size == TICKS  # changes every tick
    static = read(path, None, ["/params", "/metrics/**"])
    params_doc = static["/params:TextDocument:text"].iloc[0][0]
    assert "| R_r | 0.1143 | m | Table 4.2 |" in params_doc
    metrics_doc = static["/metrics/lqg_x:TextDocument:text"].iloc[0][0]
    assert "| overshoot_deg | 1.25 |" in metrics_doc
    assert RrdReader(str(path)).blueprints(), "the default blueprint is stored in the file"
    assert not read(path, "sim_time", ["/real/**"]).filter(like="/real/").shape[1]

    res = verify(path)
    assert res.returncode == 0, res.stderr


def test_hardware_run_round_trip(tmp_path, params):
    path = tmp_path / "hw.rrd"
    rec = open_recorder(str(path), "hardware", params)
    for k in range(TICKS):
        rec.log_snapshot(make_snapshot(k, "hardware"))
    rec.close()
    rec.close()  # idempotent
    assert rec.rows_logged == {"sim": TICKS, "real": TICKS, "ref": TICKS}

    real = read(path, "sim_time", ["/real/**"])
    xdot = scalars(real, "/real/xdot")
    assert xdot.size == TICKS
    np.testing.assert_array_equal(xdot, [make_sample(k, "real").y[3] for k in range(TICKS)])
    assert not any(c.startswith("/real/state") for c in real.columns), "the robot has no state"
    assert real["/real/robot/cart:Transform3D:quaternion"].notna().sum() == TICKS
    # The robot's clock is a second timeline on /real.
    by_robot = read(path, "robot_time", ["/real/xdot"])
    np.testing.assert_allclose(times_s(by_robot, "robot_time", "/real/xdot"),
                               500.0 + np.arange(TICKS) * DT, atol=1e-9)
    np.testing.assert_array_equal(scalars(by_robot, "/real/xdot"), xdot)
    # The shadow simulation is /sim.
    sim = read(path, "sim_time", ["/sim/theta", "/sim/state/**"])
    np.testing.assert_array_equal(scalars(sim, "/sim/theta"),
                                  [make_sample(k, "sim").y[1] for k in range(TICKS)])
    assert scalars(sim, "/sim/state/omega1").size == TICKS

    res = verify(path)
    assert res.returncode == 0, res.stderr


def test_log_sample_scenario_hook_and_pause(tmp_path, params):
    path = tmp_path / "scenario.rrd"
    with open_recorder(str(path), "scenario", params, flush_period=0.05) as rec:
        hook = rec.scenario_hook()
        y = np.zeros(5)
        for k in range(50):
            y[1] = 0.001 * k  # the caller reuses its arrays: the recorder must copy
            hook(Sample(t=k * DT, y=y, positions=np.zeros(2), U=np.zeros(5), motors=np.zeros(8),
                        state=np.full(N_STATE, k * 1.0)), make_refs(k))
        rec.log_sample("sim", make_sample(50, "sim"), 50 * DT, refs=make_refs(50))
        rec.log_sample("sim", make_sample(50, "sim"), 50 * DT)  # a paused session: same instant
        with pytest.raises(ValueError):
            rec.log_sample("shadow", make_sample(0, "sim"), 0.0)
    assert rec.rows_logged["sim"] == 51 and rec.rows_skipped == 1
    df = read(path, "sim_time", ["/sim/theta", "/sim/state/psi"])
    np.testing.assert_allclose(scalars(df, "/sim/theta")[:50], 0.001 * np.arange(50))
    last_psi = make_sample(50, "sim").state[2]
    np.testing.assert_array_equal(scalars(df, "/sim/state/psi"), np.r_[np.arange(50.0), last_psi])


def views(container) -> dict:
    """``{view name: contents}`` of every view under a blueprint container (the name up to its
    colour key, ``x velocity [m/s]: robot orange, ...``)."""
    out = {}
    for child in getattr(container, "contents", ()):
        if hasattr(child, "origin"):
            out[child.name.split(":")[0]] = list(child.contents or [])
        else:
            out.update(views(child))
    return out


def test_blueprint_views_per_mode():
    hw = views(blueprint("hardware").root_container)
    sim = views(blueprint("sim").root_container)
    # one plot per axis pair, real against simulation against the reference in force
    assert hw["x velocity [m/s]"] == ["/real/xdot", "/sim/xdot", "/ref/xdot_ref"]
    assert hw["pitch theta [rad]"] == ["/real/theta", "/sim/theta", "/ref/theta_ref"]
    assert sim["y velocity [m/s]"] == ["/sim/ydot", "/ref/ydot_ref"]  # no /real in simulation
    assert not any("/real" in c for cs in sim.values() for c in cs)
    assert hw["robots"] == ["/real/robot/**", "/sim/robot/**", "/mocap/robot/**"]
    assert hw["link [packets]"] == ["/real/link/lost", "/real/link/dropped"]
    assert hw["mocap against the robot [m]"] == ["/real/x", "/real/y", "/mocap/x", "/mocap/y"]
    hardware_only = {"link [packets]", "mocap against the robot [m]"}
    assert set(sim) == set(hw) - hardware_only  # the same views, only the sources differ
    assert set(views(blueprint("scenario").root_container)) == set(sim)
    with pytest.raises(ValueError):
        blueprint("replay")


def test_footerless_recording_is_complete_and_verifies_without_the_footer_check(tmp_path,
                                                                               params):
    path = tmp_path / "nofooter.rrd"
    with open_recorder(str(path), "hardware", params, footer=False) as rec:
        for k in range(TICKS):
            rec.log_snapshot(make_snapshot(k, "hardware"))
    assert rec.rows_logged == {"sim": TICKS, "real": TICKS, "ref": TICKS}
    assert verify(path, "--check-footers", "false").returncode == 0
    assert verify(path).returncode != 0, "no footer was asked for"
    with pytest.warns(Warning, match="no footer"):
        df = read(path, "sim_time", ["/real/xdot"])
    np.testing.assert_array_equal(scalars(df, "/real/xdot"),
                                  [make_sample(k, "real").y[3] for k in range(TICKS)])


MEMORY_CHILD = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, sys.argv[3])
    from test_recorder import make_snapshot
    from app.record.writer import open_recorder
    from rada_model.parameters import Params

    def rss_mb():
        with open("/proc/self/status") as f:
            return next(int(l.split()[1]) for l in f if l.startswith("VmRSS:")) / 1024

    # One tick per batch: 43 chunks per snapshot, as many as 36 minutes of a session make.
    rec = open_recorder(sys.argv[1], "sim", Params(), footer=sys.argv[2] == "footer")
    marks = []
    for k in range(1400):
        rec.log_snapshot(make_snapshot(k, "sim"))
        rec.flush()
        if k in (199, 1399):
            marks.append((rss_mb(), rec.chunks_sent))
    rec.close()
    print(json.dumps({"mb": marks[1][0] - marks[0][0], "chunks": marks[1][1] - marks[0][1]}))
""")


def test_footerless_recorder_memory_stays_flat(tmp_path):
    """Rerun keeps a footer manifest row per chunk until close (about 1.3 kB each); without the
    footer nothing the recorder or Rerun keeps may grow with the chunks written."""
    script = tmp_path / "child.py"
    script.write_text(MEMORY_CHILD)
    res = subprocess.run([sys.executable, str(script), str(tmp_path / "m.rrd"), "no-footer",
                          str(ROOT / "tests")], capture_output=True, text=True, env=child_env(),
                         cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report["chunks"] >= 1200 * 40  # 43 per tick (three references stay at zero)
    # 51,600 chunks: with the footer's manifest the process grows by about 65 MB (measured).
    assert report["mb"] < 10.0, report


# ---------------------------------------------------------------------------- signals
SIGNAL_CHILD = textwrap.dedent("""
    import json, sys, time
    import numpy as np
    from app.record.writer import install_signal_flush, open_recorder
    from app.snapshot import Snapshot
    from controllers.closed_loop import Sample, frozen
    from rada_model.parameters import Params

    rec = open_recorder(sys.argv[1], "sim", Params())
    install_signal_flush(rec)
    k = 0
    try:
        while True:
            s = Sample(t=k * 0.01, y=frozen([0, k, 0, 0, 0]), positions=frozen([0, 0]),
                       U=frozen(np.zeros(5)), motors=frozen(np.zeros(8)),
                       state=frozen(np.zeros(18)))
            rec.log_snapshot(Snapshot(k=k, t=k * 0.01, mode="sim", controller="pid",
                                      refs=frozen(np.zeros(5)), main=s))
            k += 1
            if k == 60:
                print("ready", flush=True)
            time.sleep(0.001)
    finally:
        print(json.dumps({"ticks": k, "rows": rec.rows_logged["sim"], "status": rec.status}),
              flush=True)
""")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_mid_run_leaves_a_verified_complete_file(tmp_path, signum):
    path = tmp_path / "signalled.rrd"
    script = tmp_path / "child.py"
    script.write_text(SIGNAL_CHILD)
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=child_env(), cwd=ROOT)
    assert readline_within(proc.stdout).strip() == "ready"
    time.sleep(0.3)  # mid-run, with rows buffered and not yet flushed
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=30)
    report = json.loads(out.strip().splitlines()[-1])
    expected_rc = 128 + signal.SIGTERM if signum == signal.SIGTERM else None
    if expected_rc is not None:
        assert proc.returncode == expected_rc, err
    else:
        assert proc.returncode != 0 and "KeyboardInterrupt" in err
    assert report["status"].startswith("recording closed"), report
    assert report["rows"] in (report["ticks"], report["ticks"] + 1) and report["ticks"] > 60
    res = verify(path)
    assert res.returncode == 0, res.stderr
    df = read(path, "sim_time", ["/sim/theta"])
    theta = scalars(df, "/sim/theta")
    assert theta.size == report["rows"], "every tick logged before the signal is in the file"
    np.testing.assert_array_equal(theta, np.arange(report["rows"]))


# ---------------------------------------------------------------------------- disk full
def test_disk_full_margin_stops_cleanly(tmp_path, params, monkeypatch):
    path = tmp_path / "full.rrd"
    rec = open_recorder(str(path), "hardware", params, flush_period=0.25)
    for k in range(100):
        rec.log_snapshot(make_snapshot(k, "hardware"))
    rec.flush()
    kept = rec.rows_logged["real"]
    assert kept == 100
    Usage = namedtuple("Usage", "total used free")
    monkeypatch.setattr(recmod.shutil, "disk_usage", lambda p: Usage(10**9, 10**9 - 10**6, 10**6))
    for k in range(100, 200):
        rec.log_snapshot(make_snapshot(k, "hardware"))  # must not raise
    assert rec.failed
    assert rec.status.startswith("recording stopped: disk full"), rec.status
    rec.log_metrics("after", {"a": 1.0})  # still no-ops, no exceptions
    rec.close()
    assert rec.rows_logged["real"] == kept and rec.rows_dropped > 0
    res = verify(path)
    assert res.returncode == 0, res.stderr
    assert scalars(read(path, "sim_time", ["/real/xdot"]), "/real/xdot").size == kept


def test_logging_calls_do_not_wait_for_a_slow_disk(tmp_path, params):
    """While the recorder's thread waits for a slow disk to confirm a batch, logging goes on:
    calls begin and end inside one confirmation. (Counted, not timed: this run may wait for
    the CPU at the lowest priority, and a call then takes as long as the wait.)"""
    path = tmp_path / "slow.rrd"
    rec = open_recorder(str(path), "hardware", params, flush_period=0.25)  # 8 batches in 2 s
    real_flush = rec._rec.flush
    confirming = []  # one entry per confirmation: true while it is under way

    def slow_flush(**kw):  # a disk that takes 0.3 s to confirm each batch
        confirming.append(True)
        time.sleep(0.3)
        real_flush(**kw)
        confirming[-1] = False

    rec._rec.flush = slow_flush
    # at least 200 rows, and on until 20 calls began and ended inside one confirmation (the
    # recorder's thread confirms every 0.25 s, later on a loaded machine)
    inside, k = 0, 0
    deadline = time.monotonic() + 60.0
    while k < 200 or inside < 20:
        assert time.monotonic() < deadline, \
            f"{inside} calls inside a confirmation, {len(confirming)} confirmations in 60 s"
        n, under_way = len(confirming), bool(confirming) and confirming[-1]
        rec.log_snapshot(make_snapshot(k, "hardware"))
        k += 1
        inside += under_way and len(confirming) == n and confirming[-1]
        if k % 10 == 0:
            time.sleep(0.01)  # at most about 1000 rows a second, however long this takes
    rec.close()
    assert not rec.failed and rec.rows_logged == {"sim": k, "real": k, "ref": k}
    assert verify(path).returncode == 0
    assert scalars(read(path, "sim_time", ["/real/theta"]), "/real/theta").size == k


WRITE_FAIL_CHILD = textwrap.dedent("""
    import json, resource, signal, sys
    import numpy as np
    from app.record.writer import open_recorder
    from app.snapshot import Snapshot
    from controllers.closed_loop import Sample, frozen
    from rada_model.parameters import Params

    rec = open_recorder(sys.argv[1], "sim", Params(), flush_period=0.25, flush_timeout=5.0,
                        close_timeout=5.0)
    # Writes past 250 kB fail with EFBIG in rerun's writer thread, like a disk that just filled.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (250_000, resource.RLIM_INFINITY))
    for k in range(1000):
        s = Sample(t=k * 0.01, y=frozen([0, k, 0, 0, 0]), positions=frozen([0, 0]),
                   U=frozen(np.zeros(5)), motors=frozen(np.zeros(8)), state=frozen(np.zeros(18)))
        rec.log_snapshot(Snapshot(k=k, t=k * 0.01, mode="sim", controller="pid",
                                  refs=frozen(np.zeros(5)), main=s))
    rec.close()
    print(json.dumps({"rows": rec.rows_logged["sim"], "failed": rec.failed,
                      "status": rec.status}), flush=True)
""")


def test_write_error_in_rerun_thread_does_not_raise_or_hang(tmp_path):
    path = tmp_path / "efbig.rrd"
    script = tmp_path / "child.py"
    script.write_text(WRITE_FAIL_CHILD)
    res = subprocess.run([sys.executable, str(script), str(path)], capture_output=True, text=True,
                         env=child_env(), cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report["failed"] and report["status"].startswith("recording stopped: write error")
    assert 0 < report["rows"] < 1000
    # Cut back to the last confirmed batch: readable, verifies apart from the missing footer.
    assert os.path.getsize(path) <= 250_000
    res = verify(path, "--check-footers", "false")
    assert res.returncode == 0, res.stderr
    with pytest.warns(Warning, match="no footer"):
        theta = scalars(read(path, "sim_time", ["/sim/theta"]), "/sim/theta")
    np.testing.assert_array_equal(theta, np.arange(report["rows"]))


# ---------------------------------------------------------------------------- paths, review
def test_bad_paths_are_refused(tmp_path, params):
    with pytest.raises(ValueError, match="does not exist"):
        open_recorder(str(tmp_path / "missing" / "a.rrd"), "sim", params)
    with pytest.raises(ValueError, match="is a directory"):
        open_recorder(str(tmp_path), "sim", params)
    not_a_dir = tmp_path / "file.txt"
    not_a_dir.write_text("x")
    with pytest.raises(ValueError, match="does not exist"):
        open_recorder(str(not_a_dir / "a.rrd"), "sim", params)
    with pytest.raises(ValueError, match="unknown recorder mode"):
        open_recorder(str(tmp_path / "a.rrd"), "replay", params)
    with pytest.raises(ValueError, match="MB free"):
        open_recorder(str(tmp_path / "a.rrd"), "sim", params, min_free_mb=1e12)
    if os.geteuid() != 0:  # root may write anywhere
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        with pytest.raises(ValueError, match="not writable"):
            open_recorder(str(ro / "a.rrd"), "sim", params)
    with pytest.raises(ValueError, match="no recording"):
        review(str(tmp_path / "nothing.rrd"))


def test_review_command_binds_localhost(tmp_path):
    f = tmp_path / "r.rrd"
    f.write_bytes(b"RRF2")
    cmd = review_command(str(f), web=True, port=0)
    assert cmd[0].endswith("rerun") and not cmd[0].endswith(os.path.join("bin", "rerun"))
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1" and "--web-viewer" in cmd
    assert review_command(str(f)) == [cmd[0], str(f)]
    with pytest.raises(ValueError):
        review_command(str(f), web=True, port=70000)


def _listeners() -> set[tuple[str, int]]:
    out = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        if state == "0A":  # LISTEN
            ip_hex, port_hex = local.split(":")
            ip = ".".join(str(int(ip_hex[i:i + 2], 16)) for i in (6, 4, 2, 0))
            out.add((ip, int(port_hex, 16)))
    return out


def test_review_web_serves_on_localhost_and_ctrl_c_ends_the_viewer(tmp_path, params):
    path = tmp_path / "review.rrd"
    with open_recorder(str(path), "sim", params) as rec:
        for k in range(10):
            rec.log_snapshot(make_snapshot(k, "sim"))
    code = ("import sys; from app.review.viewer import review; "
            "sys.exit(review(sys.argv[1], web=True, port=0, grpc_port=0, open_browser=False))")
    proc = subprocess.Popen([sys.executable, "-c", code, str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=child_env(), cwd=ROOT)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    try:
        url = None
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline:
            try:
                line = lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            m = re.search(r"rada review: open http://([\d.]+):(\d+)", line)
            if m:
                url = (m.group(1), int(m.group(2)))
        assert url is not None and url[0] == "127.0.0.1", "no URL line within 60 s"
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        assert len(children) == 1
        viewer = int(children[0])
        listening = _listeners()
        assert url in listening
        assert ("0.0.0.0", url[1]) not in listening
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=15) == 130
        assert not Path(f"/proc/{viewer}").exists(), "the viewer outlived review()"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# ---------------------------------------------------------------------------- frames
def _rotate(q_xyzw: np.ndarray, v) -> np.ndarray:
    x, y, z, w = q_xyzw
    u = np.array([x, y, z])
    v = np.asarray(v, dtype=float)
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def test_poses_draw_the_model_z_up():
    mast = 1.8288
    cases = np.array([[0.0, 0.0, 0.0], [0.0, 0.2, 0.0], [0.2, 0.0, 0.0], [0.1, -0.15, 0.7]])
    xy = np.array([[1.0, 2.0]] * len(cases))
    translation, cart_q, mast_q = poses(cases, xy)
    np.testing.assert_allclose(translation, [[1.0, -2.0, 0.0]] * len(cases))
    np.testing.assert_allclose(mast_q[0], [0, 0, 0, 1], atol=1e-12)
    for (phi, theta, psi), tr, q in zip(cases, translation, mast_q, strict=False):
        top_model = mast_top(phi, theta, psi, 1.0, 2.0, mast)  # z down
        top_drawn = tr + _rotate(q, [0.0, 0.0, mast])  # the mast drawn along +z
        np.testing.assert_allclose(top_drawn, top_model * [1, -1, -1], atol=1e-12)
    assert _rotate(mast_q[1], [0, 0, mast])[0] < 0  # positive pitch: top toward -x
    assert _rotate(mast_q[2], [0, 0, mast])[1] < 0  # positive roll: top toward model +y = drawn -y
    heading = _rotate(cart_q[3], [1.0, 0.0, 0.0])  # yaw 0.7: +x turns toward model +y
    np.testing.assert_allclose(heading, [np.cos(0.7), -np.sin(0.7), 0.0], atol=1e-12)


def test_poses_of_many_rows_equal_the_one_matrix_formulas():
    """The vectorised poses are the scalar kinematics row by row, every quaternion branch
    (trace > 0 and each largest diagonal) and the same sign."""
    rng = np.random.default_rng(5)
    angles = np.r_[rng.normal(0, 0.1, (200, 3)), rng.uniform(-np.pi, np.pi, (200, 3)),
                   [[0, 0, np.pi], [np.pi, 0, 0], [0, np.pi, 0], [np.pi, 0, np.pi / 2]]]
    xy = rng.normal(0, 1, (len(angles), 2))
    _, cart_q, mast_q = poses(angles, xy)
    for (phi, theta, psi), cq, mq in zip(angles, cart_q, mast_q, strict=False):
        np.testing.assert_allclose(
            cq, wxyz_to_xyzw(quat_wxyz_from_matrix(rotation_z_up(rot_er(psi)))), atol=1e-15)
        np.testing.assert_allclose(
            mq, wxyz_to_xyzw(quat_wxyz_from_matrix(rotation_z_up(rot_ep(phi, theta, psi)))),
            atol=1e-15)
    branches = {int(np.argmax([np.trace(m) > 0, *(np.diag(m) == np.diag(m).max())]))
                for m in (rotation_z_up(rot_ep(*a)) for a in angles)}
    assert branches == {0, 1, 2, 3}


def test_signal_between_ticks_closes_then_exits_and_handlers_restore(tmp_path, params):
    before = signal.getsignal(signal.SIGTERM)
    path = tmp_path / "h.rrd"
    rec = open_recorder(str(path), "sim", params)
    for k in range(7):  # buffered, not yet flushed
        rec.log_snapshot(make_snapshot(k, "sim"))
    restore = install_signal_flush(rec)
    try:
        assert signal.getsignal(signal.SIGTERM) is not before
        with pytest.raises(SystemExit) as exc:
            os.kill(os.getpid(), signal.SIGTERM)  # handled here, outside any recorder call
            time.sleep(1.0)
        assert exc.value.code == 128 + signal.SIGTERM
        assert rec.closed and not rec.failed and rec.rows_logged["sim"] == 7
    finally:
        restore()
    assert signal.getsignal(signal.SIGTERM) == before
    assert verify(path).returncode == 0
    assert scalars(read(path, "sim_time", ["/sim/phi"]), "/sim/phi").size == 7
