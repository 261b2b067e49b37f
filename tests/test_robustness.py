"""The console's Robustness folder: its state from the children's messages (latest request
wins, tuned weights only on accept), the children themselves (the sweep's rows, a tuning that
meets and one cancelled, at the lowest priority), and the console running a Monte Carlo after
a slider change."""

import os
import queue
import re
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from app.console import robustness as rb
from app.console.dashboard import weight_label
from controllers import registry
from controllers.montecarlo import SweepSpec, measure, simulate_robots
from controllers.uncertainty import Uncertainty
from controllers.weights import WEIGHT_KEYS, preset_data
from rada_model.simulator import BATCH_CONFIG
from tests.helpers import wait_until


def rows_of(params, n, controller="lqg", data=None):
    """What the Monte Carlo child computes, computed here."""
    unc = Uncertainty.load(None, params)
    spec = SweepSpec(unc, config=BATCH_CONFIG)
    robots = [unc.robot(params, rb.MC_SEED, k) for k in range(n)]
    ctrl = registry.build(controller, params, data)
    return spec, measure(spec, simulate_robots(spec, robots, ctrl))


def test_the_summary_histogram_and_texts(params):
    spec, rows = rows_of(params, 6)
    rows[2] = dict(rows[2], fallen=True, **{"x.status": "fallen", "x.rise_s": None})
    s = rb.mc_summary(rows, 10, 1.5, spec.axes)
    assert s["done"] == 6 and s["total"] == 10 and s["success_rate"] == 5 / 6
    assert s["falls"] == {"x": 1, "y": 0}
    v = [r["y.reject_accel_s"] for r in rows]
    assert s["p95"]["y"]["reject_accel_s"] == pytest.approx(np.percentile(v, 95), rel=1e-12)
    edges, cx, cy = rb.histogram(s["values"], "rise_s")
    assert sum(cx) / 2 == 5 and sum(cy) / 2 == 6  # the staircase counts every bin twice
    assert len(edges) == len(cx) == len(cy) == 2 * rb.HIST_BINS
    assert list(edges) == sorted(edges)
    text = rb.mc_text("lqg", s, "", None)
    assert "running: 6 of 10 robots" in text and "83.3 %" in text and "falls: x 1, y 0" in text
    assert "rejection time, accelerating [s]" in text
    assert "design refused" in rb.mc_text("lqg", None, "design refused: Q_u ...", None)


def test_a_running_tuning_waits_while_a_monte_carlo_answers(params):
    """By ticks: a request while a tuning runs pauses it; the answer (done or refused) resumes
    it, an older job's answer does not; a Monte Carlo that never answers holds it
    MAX_TUNE_PAUSE_S at most; cancelling resumes it at once; without a tuning nothing pauses."""
    thesis = {k: list(v) for k, v in preset_data("lqg").items() if k in WEIGHT_KEYS}
    panel = rb.RobustnessPanel(None, params, lambda w, cid: None, lambda: thesis, spawn=False)
    tune = panel.tune_proc
    spec, rows = rows_of(params, 3)
    done = rb.mc_summary(rows, 3, 0.2, spec.axes)
    panel.request("lqg", None, robots=3)
    assert not tune.paused  # nothing to pause
    t = panel.start_tune(rb.DEFAULT_SPEC, 30.0, 0)
    a = panel.request("lqg", thesis, robots=3)
    b = panel.request("lqg", thesis, robots=3)
    assert tune.paused
    panel.receive(("mc_done", a, done))  # superseded: still waiting for b
    assert tune.paused
    panel.receive(("mc_progress", b, rb.mc_summary(rows[:1], 3, 0.1, spec.axes)))
    assert tune.paused
    panel.receive(("mc_done", b, done))
    assert not tune.paused and panel.tune_paused_at is None
    c = panel.request("lqg", thesis, robots=3)
    panel.receive(("mc_error", c, "design refused: ..."))
    assert not tune.paused
    panel.request("lqg", thesis, robots=3)  # its child never answers
    t0 = panel.tune_paused_at
    panel.check_pause(t0 + rb.MAX_TUNE_PAUSE_S - 0.1)
    assert tune.paused
    panel.check_pause(t0 + rb.MAX_TUNE_PAUSE_S + 0.1)
    assert not tune.paused
    panel.request("lqg", thesis, robots=3)
    panel.cancel_tune()
    assert not tune.paused and panel.sent[-1] == ("cancel",)
    panel.receive(("tune_error", t, "cancelled"))
    panel.request("lqg", thesis, robots=3)
    assert not tune.paused  # the tuning has ended


@pytest.mark.realtime
def test_a_paused_child_is_resumed_and_stops(params):
    """A real child paused (SIGSTOP) is stopped (state T) and still ends when the folder
    closes: it is resumed before it is asked to stop. A wall-clock test: the child, paused
    maybe in the middle of its imports and at the lowest priority beside the other tests, is
    given 60 s to read its stop (on a loaded machine 5 s once did not suffice); a child left
    paused never reads it, and is killed at the end of them."""
    import psutil
    proc = rb.JobProcess("tune", params, lambda m: None, "rada-tune-test")
    try:
        proc.pause()
        deadline = time.monotonic() + 10.0
        while psutil.Process(proc.pid).status() != psutil.STATUS_STOPPED:
            assert time.monotonic() < deadline, "the child never stopped"
            time.sleep(0.01)
        rb.stop_all([proc], timeout=60.0)
        assert not proc.alive and proc._proc.returncode == 0  # it read its stop, not killed
    finally:
        if proc.alive:
            proc._proc.kill()


@pytest.mark.realtime
def test_a_closing_folder_waits_for_its_children_no_longer_than_it_says(params):
    """Closed while both children are still starting (importing at the lowest priority, so
    neither can read its stop yet): both are gone within CLOSE_WAIT_S and the kill, not after
    the children's own start-up."""
    panel = rb.RobustnessPanel(None, params, lambda w, cid: None, lambda: {}, spawn=True)
    procs = [panel.mc_proc, panel.tune_proc]
    try:
        t0 = time.monotonic()
        panel.close()
        took = time.monotonic() - t0
        assert not any(p.alive for p in procs)
        assert took < rb.CLOSE_WAIT_S + 1.0, f"close took {took:.2f} s"
    finally:
        for p in procs:
            if p.alive:
                p._proc.kill()


ORPHAN = """
import os, queue
from rada_model.parameter_sets import parameter_set
from app.console import robustness as rb
q = queue.Queue()
child = rb.JobProcess("mc", parameter_set(), q.put, "orphan-test")
child.send(("mc", 1, "lqg", None, 2000))
while q.get(timeout=120)[0] != "mc_progress":
    pass
print(child.pid, flush=True)
os._exit(0)  # the console vanishes in the middle of the job
"""


@pytest.mark.realtime
def test_a_child_whose_console_vanishes_mid_job_ends_quietly():
    """The Monte Carlo child's next answer finds its console gone: it ends (status 0) and
    writes no traceback (its standard error is the console's: the test reads it to its end,
    which is when the child has ended too)."""
    r = subprocess.run([sys.executable, "-c", ORPHAN], capture_output=True, text=True,
                       timeout=180, cwd=Path(__file__).resolve().parent.parent)
    pid = int(r.stdout.split()[0])
    try:  # re-parented to this process (the suite is a subreaper): its exit status
        _, status = os.waitpid(pid, 0)
        assert os.waitstatus_to_exitcode(status) == 0
    except ChildProcessError:  # re-parented elsewhere: it has ended, as the pipe says
        pass
    assert "Traceback" not in r.stderr and "Error" not in r.stderr, r.stderr[-3000:]


def test_the_latest_request_wins_and_weights_load_only_on_accept(params):
    accepted = []
    thesis = {k: list(v) for k, v in preset_data("lqg").items() if k in WEIGHT_KEYS}
    panel = rb.RobustnessPanel(None, params, lambda w, cid: accepted.append(w), lambda: thesis,
                               spawn=False)
    spec, rows = rows_of(params, 3)
    a = panel.request("lqg", None, robots=3)
    b = panel.request("lqg", thesis, robots=3)
    assert [m[:2] for m in panel.sent] == [("mc", a), ("mc", b)]
    done = rb.mc_summary(rows, 3, 0.2, spec.axes)
    panel.receive(("mc_done", a, done))  # the older job's answer: not shown
    assert panel.mc is None and panel.mc_done_jobs == 0
    panel.receive(("mc_progress", b, rb.mc_summary(rows[:1], 3, 0.1, spec.axes)))
    assert panel.mc["done"] == 1 and panel.mc_latency_s is None
    panel.receive(("mc_done", b, done))
    assert panel.mc_done_jobs == 1 and panel.mc_latency_s >= 0 and panel.mc["done"] == 3
    t = panel.start_tune(rb.DEFAULT_SPEC, 30.0, 0)
    assert panel.sent[-1] == ("tune", t, rb.DEFAULT_SPEC, 30.0, 0, thesis)
    panel.receive(("tune_progress", t, {"generation": 2, "seconds": 1.0, "budget": 30.0,
                                        "evaluations": 19, "score": 0.2}))
    assert "generation 2" in rb.tune_text(panel.tune_state, panel.tune_result, "")
    tuned = dict(thesis, Q_x=[10.0] * 7 + [0.0])
    panel.receive(("tune_done", t, {"weights": {"controller": "lqg", **tuned}, "met": True,
                                    "score": 0.0, "metrics": {"x": {}, "y": {}},
                                    "evaluations": 28, "generations": 3, "seconds": 1.2,
                                    "stopped": "met", "spec": {"max": {}, "min": {}}}))
    assert accepted == [] and panel.tune_result is not None  # shown, not loaded
    assert panel.accept() and accepted == [tuned] and not panel.accept()
    panel.receive(("tune_done", t, {"weights": tuned}))
    panel.discard()
    assert panel.tune_result is None and not panel.accept() and len(accepted) == 1


def collect(q, until, timeout=120.0):
    out = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            msg = q.get(timeout=1.0)
        except queue.Empty:
            continue
        out.append(msg)
        if until(msg):
            return out
    raise AssertionError(f"no answer in {timeout} s: {[m[:2] for m in out]}")


@pytest.mark.realtime
def test_the_monte_carlo_child_gives_the_sweep_rows_and_drops_a_replaced_job(params):
    q = queue.Queue()
    proc = rb.JobProcess("mc", params, q.put, "test-montecarlo")
    try:
        prio = rb_priority(proc.pid)
        proc.send(("mc", 1, "lqg", None, 150))
        proc.send(("mc", 2, "pid", None, 30))
        msgs = collect(q, lambda m: m[0] == "mc_done" and m[1] == 2)
        assert not any(m[0] == "mc_done" and m[1] == 1 for m in msgs)
        spec, rows = rows_of(params, 30, "pid")
        want = rb.mc_summary(rows, 30, 0.0, spec.axes)
        got = msgs[-1][2]
        assert got["values"] == want["values"] and got["success_rate"] == want["success_rate"]
        assert [m[2]["done"] for m in msgs if m[1] == 2] == [25, 30]
        proc.send(("mc", 3, "lqg", {"Q_x": [1.0]}, 10))
        err = collect(q, lambda m: m[1] == 3)[-1]
        assert err[0] == "mc_error" and "design refused" in err[2]
    finally:
        proc.stop()
    assert prio == (19, 19)


def autogroup_nice(pid):
    """A process's autogroup nice, or 19 where the kernel has no autogroup scheduling (the file
    is missing or empty: the thread nice is then all that ranks the child)."""
    try:
        with open(f"/proc/{pid}/autogroup") as f:
            text = f.read()
    except OSError:
        return 19
    return int(text.split("nice")[-1]) if "nice" in text else 19


def rb_priority(pid):
    """(thread nice, autogroup nice) of a child."""
    deadline = time.monotonic() + 30
    while True:  # the child renices itself once it runs
        nice, group = os.getpriority(os.PRIO_PROCESS, pid), autogroup_nice(pid)
        if (nice, group) == (19, 19) or time.monotonic() > deadline:
            return nice, group
        time.sleep(0.1)


@pytest.mark.realtime
def test_the_tuning_child_meets_a_spec_and_can_be_cancelled(params):
    q = queue.Queue()
    proc = rb.JobProcess("tune", params, q.put, "test-tune")
    try:
        proc.send(("tune", 1, rb.DEFAULT_SPEC, 120.0, 0, None))
        done = collect(q, lambda m: m[0] == "tune_done")[-1][2]
        assert done["met"] is True and done["weights"]["Q_u"][0] == 1.0
        proc.send(("tune", 2, "[max]\npeak_accel_deg = 0.01\n", 120.0, 0, None))
        collect(q, lambda m: m[0] == "tune_progress" and m[1] == 2)
        t0 = time.monotonic()
        proc.send(("cancel",))
        last = collect(q, lambda m: m[0] == "tune_done" and m[1] == 2)[-1][2]
        assert last["stopped"] == "asked" and time.monotonic() - t0 < 30
        proc.send(("tune", 3, "[max]\nrise = 1\n", 10.0, 0, None))
        err = collect(q, lambda m: m[1] == 3)[-1]
        assert err[0] == "tune_error" and "unknown metric 'rise'" in err[2]
    finally:
        proc.stop()


@pytest.mark.realtime
def test_the_console_runs_a_monte_carlo_after_a_slider_change(params):
    from app.console.process import SessionSpec
    from app.console.server import start_console
    console = start_console(SessionSpec("sim", params), port=0, light=True)
    try:
        d = console.dashboard
        panel = d.robust
        end = time.monotonic() + 180
        while panel.mc_done_jobs < 1:  # the thesis's weights at start
            assert time.monotonic() < end, panel.mc_error
            time.sleep(0.1)
        first = panel.mc
        slider = d.weight_sliders[("Q_x", 0)]
        slider.handle.value = 20.0  # as the browser moves it; then viser's callback:
        d._weight_cb("Q_x", 0, slider)(SimpleNamespace(client=object(), client_id=1))
        n = panel.mc_done_jobs
        end = time.monotonic() + 180
        while panel.mc_done_jobs == n:
            assert time.monotonic() < end, panel.mc_error
            time.sleep(0.05)
        assert panel.mc["total"] == rb.MC_ROBOTS == panel.mc["done"]
        assert panel.mc["values"] != first["values"]  # the new design flew the same robots
        wait_until(lambda: f"{rb.MC_ROBOTS} robots in" in panel.handles["summary"].content,
                   timeout=10, what="the summary (the GUI's 10 Hz update)")
        print(f"Monte Carlo of {rb.MC_ROBOTS} robots: {panel.mc_latency_s:.2f} s after the "
              f"change (first chunk {panel.mc_first_s:.2f} s)")
    finally:
        console.close()


@pytest.mark.browser
def test_in_a_browser_the_folder_follows_a_slider_and_loads_a_tuning_on_accept(params,
                                                                                artifacts):
    import re

    from app.console.process import SessionSpec
    from app.console.server import start_console
    from tests import browser as br
    pw_mod = pytest.importorskip("playwright.sync_api")
    if not Path(br.CHROMIUM).exists():
        pytest.fail("Debian's chromium is not installed (./dev test installs it)")
    console = start_console(SessionSpec("sim", params), port=0, light=True)
    panel = console.dashboard.robust
    try:
        with pw_mod.sync_playwright() as pw:
            b = br.launch(pw)
            page = br.open_console(b, console.url, timeout_s=120)
            br.expand_folder(page, "Robustness")
            found = page.get_by_text(re.compile(r"success \d"))

            def summary() -> str:  # the folder's summary as the user reads it ('' before)
                return found.first.inner_text() if found.count() else ""

            br.wait_until(lambda: f"{rb.MC_ROBOTS} robots in" in summary(), 240)
            before, done = summary(), panel.mc_done_jobs
            br.expand_folder(page, "LQG weights")
            br.press_slider(page, weight_label("Q_x", "phi"), "End")  # a heavy roll weight
            br.wait_until(lambda: panel.mc_done_jobs > done, 240)
            br.wait_until(lambda: summary() != before
                          and f"{rb.MC_ROBOTS} robots in" in summary(), 20)
            br.expand_folder(page, "Tune")
            page.get_by_role("button", name="Start tuning").click()
            accept = page.get_by_role("button", name="Accept tuned weights")
            br.wait_until(lambda: accept.is_enabled(), 240)
            shown = br.slider_box(page, weight_label("Q_x", "phi"))
            assert console.dashboard.weights["Q_x"][0] == pytest.approx(shown, rel=1e-3)
            tuned = panel.tune_result["weights"]["Q_x"][0]
            accept.click()
            br.wait_until(lambda: br.slider_box(page, weight_label("Q_x", "phi")) == pytest.approx(
                tuned, rel=1e-3), 20)
            assert console.dashboard.weights["Q_x"][0] == tuned
            page.screenshot(path=str(artifacts / "console-robustness.png"), full_page=True)
            b.close()
    finally:
        console.close()


def test_every_slow_action_says_it_started_how_far_it_is_and_how_it_ended(params):
    """The Monte Carlo: started at once (not the old result), the design it flies named; the
    tuning: started, its generations, a result that says met once, the spec and the weights,
    why it stopped; Cancel with nothing running sends nothing; Accept and Discard say so."""
    thesis = {k: list(v) for k, v in preset_data("lqg").items() if k in WEIGHT_KEYS}
    accepted = []
    panel = rb.RobustnessPanel(None, params, lambda w, cid: accepted.append(w), lambda: thesis,
                               spawn=False)
    spec, rows = rows_of(params, 3)
    panel.in_force("pid", {"x": {"P": 1.0}})
    job = panel.request(*panel._in_force, robots=3, what="the design in force")
    assert panel.sent[-1] == ("mc", job, "pid", {"x": {"P": 1.0}}, 3)
    text = rb.mc_text(panel.mc_controller, panel.mc, panel.mc_error, None, panel.mc_started,
                      panel.mc_previous, panel.mc_started["at"] + 12.0)
    assert "Monte Carlo of **pid** (the design in force): **started**, 12 s ago" in text
    assert "0 of 3 robots" in text
    panel.receive(("mc_done", job, rb.mc_summary(rows, 3, 0.2, spec.axes)))
    again = panel.request("pid", None, robots=3)
    assert panel.mc is None and panel.mc_previous.startswith("previous: pid")
    panel.receive(("mc_error", again, "design refused: Q_u ..."))
    assert "**failed**: design refused" in rb.mc_text("pid", None, panel.mc_error, None)
    n = len(panel.sent)
    panel.cancel_tune()  # nothing runs
    assert len(panel.sent) == n
    t = panel.start_tune(rb.DEFAULT_SPEC, 60.0, 0)
    assert "**started** 3 s ago" in rb.tune_text(panel.tune_state, None, "", 3.0)
    panel.receive(("tune_progress", t, {"generation": 4, "seconds": 7.0, "budget": 60.0,
                                        "evaluations": 37, "score": 0.02}))
    assert "generation 4, 37 designs, 7 of 60 s" in rb.tune_text(panel.tune_state, None, "")
    panel.cancel_tune()
    assert panel.sent[-1] == ("cancel",) and "cancelling" in rb.tune_text(
        panel.tune_state, None, "")
    result = {"weights": {"controller": "lqg", **thesis}, "met": True, "score": 0.0,
              "metrics": {"x": {"rise_s": 0.61}, "y": {"rise_s": 0.64}}, "evaluations": 37,
              "generations": 4, "seconds": 34.1, "stopped": "met",
              "spec": {"max": {"rise_s": 0.7}, "min": {}}}
    text = rb.tune_text(None, result, "")
    assert len(re.findall(r"\bmet\b", text)) == 1 and "after 37 designs in 34.1 s." in text
    assert "| velocity rise time [s] | ≤ 0.7 | 0.61 | 0.64 |" in text
    assert "Q_I = diag(800, 800, 500, 60 000, 60 000)".replace(" 0", "\u202f0") in text
    spent = rb.tune_text(None, dict(result, met=False, score=0.4, stopped="budget"), "")
    assert "did **not** meet the spec" in spent and "the time budget was spent" in spent
    panel.receive(("tune_done", t, result))
    assert panel.accept() and "Accepted at" in panel.accepted_note
    assert "Accepted at" in rb.tune_text(None, None, "", note=panel.accepted_note)
