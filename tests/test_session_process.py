"""The session in a process of its own (what ``rada sim`` runs): commands and designs cross the
pipe, every snapshot comes back, a refused design is reported, the child stops with its parent
and never leaves a recording half written."""

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

from app.console import commands as cm
from app.console.process import SessionProcess, SessionSpec
from controllers.weights import preset_data
from tests.helpers import readline_within, wait_until

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.realtime  # a child process running its loop on the wall clock


def wait_for(fn, timeout=20.0):
    return wait_until(fn, timeout, what="the session's state")


@pytest.fixture(scope="module")
def proc(params):
    p = SessionProcess(SessionSpec("sim", params))
    seen = []
    p.add_sink(seen.append)
    p.start()
    p.seen = seen
    yield p
    p.stop()


def test_snapshots_stream_back_at_the_loop_rate(proc):
    n0, t0 = len(proc.seen), proc.latest.t
    time.sleep(1.0)
    n, t = len(proc.seen) - n0, proc.latest.t - t0
    assert 0.8 < t < 1.2  # real time
    assert n == pytest.approx(t / 0.01, abs=3)  # every period's snapshot, none dropped
    ks = [s.k for s in proc.seen[n0:]]
    assert ks == list(range(ks[0], ks[0] + len(ks)))
    assert proc.k_total >= ks[-1]


def test_commands_cross_the_pipe(proc):
    proc.submit(cm.SetReference(1, "x", 0.2))
    wait_for(lambda: abs(proc.latest.refs[3] - 0.2) < 1e-9)
    proc.submit(cm.Stop(1))
    wait_for(lambda: proc.latest.refs[3] == 0.0)


def test_a_redesign_is_swapped_and_timed_and_a_refusal_is_reported(proc):
    base = {k: v for k, v in preset_data("lqg").items() if k != "controller"}
    swaps = proc.latest.swaps
    proc.request_design("lqg", dict(base, Q_x=[150.0] + base["Q_x"][1:]))
    wait_for(lambda: proc.latest.swaps == swaps + 1)
    assert 0.0 < proc.swap_latencies_ms[-1] < 2000.0
    assert math.isfinite(proc.latest.last_swap_ms)
    # its margins follow the swap (DesignAnalysis): the design in force is complete with them
    wait_for(lambda: proc.latest.design_info["lqg"].get("analysis") is not None)
    before = proc.latest.design_info["lqg"]
    proc.request_design("lqg", dict(base, Q_I=[800, 800, 0, 60000, 60000]))
    wait_for(lambda: "lqg" in (proc.latest.design_errors or {}))
    assert "not detectable" in proc.latest.design_errors["lqg"]
    assert proc.latest.design_info["lqg"] == before  # the running design stays
    proc.request_design("lqg", base)
    wait_for(lambda: not proc.latest.design_errors)


def test_stop_ends_the_child_and_later_commands_are_dropped(params):
    p = SessionProcess(SessionSpec("sim", params))
    p.start()
    pid = p.pid
    p.stop()
    assert not p.alive and not Path(f"/proc/{pid}").exists()
    p.submit(cm.Stop(1))  # no exception into a GUI callback
    p.stop()  # idempotent


PARENT = """
import sys, time
from app.console.process import SessionProcess, SessionSpec
from rada_model.parameter_sets import parameter_set
p = SessionProcess(SessionSpec("sim", parameter_set()))
p.start()
print(p.pid, flush=True)
time.sleep(120)
"""


def test_the_child_stops_when_its_parent_is_killed():
    parent = subprocess.Popen([sys.executable, "-c", PARENT], cwd=ROOT, stdout=subprocess.PIPE,
                              text=True)
    try:
        child = int(readline_within(parent.stdout))
        assert Path(f"/proc/{child}").exists()
        parent.kill()  # SIGKILL: no clean-up in the parent at all
        parent.wait(timeout=10)
        wait_for(lambda: not Path(f"/proc/{child}").exists()
                 or "Z" in Path(f"/proc/{child}/stat").read_text().rsplit(")", 1)[1][:3])
    finally:
        if parent.poll() is None:
            parent.kill()


def test_a_recording_it_cannot_open_is_a_clear_error(params, tmp_path):
    p = SessionProcess(SessionSpec("sim", params, record=str(tmp_path / "no" / "x.rrd")))
    with pytest.raises(ValueError, match="does not exist"):
        p.start()
    assert not p.alive


def test_rada_sim_records_every_period_and_closes_the_file_on_ctrl_c(tmp_path):
    """The recording is written by the session process; SIGINT to the whole process group (a
    terminal's Ctrl-C) reaches both, and the child still closes the file after the parent
    says so: the .rrd verifies and holds as many periods as the session ran."""
    rrd = tmp_path / "sim.rrd"
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "sim", "--light", "--port", "0",
                             "--record", str(rrd)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        line = ""
        end = time.monotonic() + 90
        while "recording to" not in line and time.monotonic() < end:
            line = readline_within(proc.stdout, max(0.1, end - time.monotonic()))
        time.sleep(2.0)
        os.killpg(proc.pid, 2)  # SIGINT to the group, as Ctrl-C in a terminal
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    df = RrdReader(str(rrd)).stream().collect().reader(
        index="sim_time", contents=["/sim/xdot"]).to_pandas()
    n = int(df["/sim/xdot:Scalars:scalars"].notna().sum())
    assert n > 150  # about 2 s at 100 Hz, every period logged
    t = df["sim_time"].dropna()
    assert t.max().total_seconds() == pytest.approx((n - 1) * 0.01, abs=0.02)
