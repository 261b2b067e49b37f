"""The distributed engine on a real cluster on loopback (``dask scheduler`` and ``dask worker``
processes): the same rows as in process, bit for bit; workers warmed with their numba threads;
a worker killed mid-sweep costs its chunk a retry, not the sweep; an unreachable scheduler
fails within 10 s naming its address."""

import dataclasses
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.studies import engine as eng
from app.studies.sweep import read_results
from controllers.montecarlo import SweepSpec, chunks, run_samples
from controllers.uncertainty import Uncertainty
from rada_model.simulator import BATCH_CONFIG

ROOT = Path(__file__).resolve().parent.parent
DASK = str(Path(sys.executable).parent / "dask")


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)


def start_worker(address: str, name: str, log) -> subprocess.Popen:
    return subprocess.Popen([DASK, "worker", address, "--nthreads", "1", "--no-nanny",
                             "--no-dashboard", "--memory-limit", "0", "--name", name],
                            stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)


def wait_for_workers(address: str, n: int) -> None:
    from distributed import Client
    with Client(address, timeout=30, set_as_default=False) as c:
        c.wait_for_workers(n, timeout=90)


@pytest.mark.realtime
def test_an_unreachable_scheduler_fails_within_10_s_naming_it():
    """First in the module: before the cluster's processes load the machine."""
    t0 = time.monotonic()
    with pytest.raises(ValueError, match="tcp://127.0.0.1:9"):
        eng.DaskEngine("tcp://127.0.0.1:9")
    assert time.monotonic() - t0 < 5.0  # the engine's part: the connect timeout
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "app.cli", "sweep", "--samples", "2",
                        "--scheduler", "tcp://127.0.0.1:9"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    elapsed = time.monotonic() - t0  # the command's start-up included
    assert r.returncode == 2 and elapsed < 10.0, (elapsed, r.stderr)
    assert "tcp://127.0.0.1:9" in r.stderr and len(r.stderr.strip().splitlines()) == 1


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    d = tmp_path_factory.mktemp("dask")
    log = open(d / "cluster.log", "w")
    sched_file = d / "scheduler.json"
    procs = [subprocess.Popen([DASK, "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--scheduler-file", str(sched_file)],
                              stdout=log, stderr=subprocess.STDOUT, cwd=d)]
    try:
        deadline = time.monotonic() + 60
        address = None
        while address is None:
            assert time.monotonic() < deadline, "the scheduler did not start"
            assert procs[0].poll() is None, (d / "cluster.log").read_text()
            try:
                address = json.loads(sched_file.read_text())["address"]
            except (OSError, ValueError, KeyError):
                time.sleep(0.2)
        procs += [start_worker(address, f"w{i}", log) for i in range(2)]
        wait_for_workers(address, 2)
        yield {"address": address, "log": log, "procs": procs}
    finally:
        _stop(procs[::-1])
        log.close()


@pytest.fixture(scope="module")
def spec(params):
    # the sweep `rada sweep --seed 21` runs (its default integration)
    return SweepSpec(Uncertainty.load(nominal=params), seed=21, config=BATCH_CONFIG).validate()


@pytest.mark.realtime
def test_a_sweep_on_the_cluster_equals_the_in_process_one_bit_for_bit(cluster, spec, tmp_path):
    out = tmp_path / "dask.parquet"
    r = subprocess.run([sys.executable, "-m", "app.cli", "sweep", "--samples", "90", "--seed",
                        "21", "--chunk", "30", "--scheduler", cluster["address"], "--out",
                        str(out), "--json"], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    _, rows, info = read_results(str(out))
    assert info["engine"] == "dask" and info["complete"] is True
    local = run_samples(spec, range(90))
    assert rows == local  # every column of every robot, bit for bit
    s = json.loads(r.stdout)
    local_run = eng.run_chunks(eng.LocalEngine(), spec, chunks(90, 50), progress=False)
    from controllers.montecarlo import summarize
    expect = summarize(spec, [x for part in local_run.results for x in part])
    assert {k: s[k] for k in expect} == json.loads(json.dumps(expect))
    e = eng.DaskEngine(cluster["address"])
    try:
        states = e.workers()
        deadline = time.monotonic() + 60
        while not all(w["warmed"] for w in states.values()):
            assert time.monotonic() < deadline
            time.sleep(0.5)
            states = e.workers()
    finally:
        e.close()
    # two workers on this host: the host's cores shared between them
    share = max(1, (os.cpu_count() or 1) // 2)
    assert [w["threads"] for w in states.values()] == [share, share]
    assert all(w["numba_max_threads"] == share for w in states.values())


@pytest.mark.realtime
def test_a_worker_killed_mid_sweep_costs_its_chunk_a_retry(cluster, spec):
    extra = start_worker(cluster["address"], "doomed", cluster["log"])
    try:
        wait_for_workers(cluster["address"], 3)
        e = eng.DaskEngine(cluster["address"])
        doomed = next(a for a, w in e.client.scheduler_info(n_workers=-1)["workers"].items()
                      if w.get("name") == "doomed")
        seen = {}

        def kill_at_first(rows):  # after the first chunk, while the doomed one holds one
            if not seen:
                deadline = time.monotonic() + 10
                while not e.client.processing().get(doomed) and time.monotonic() < deadline:
                    time.sleep(0.01)
                seen["processing"] = list(e.client.processing().get(doomed, ()))
                extra.kill()
                extra.wait(timeout=10)

        try:
            run = eng.run_chunks(e, spec, chunks(160, 20), progress=False,
                                 on_result=kill_at_first)
        finally:
            e.close()
        assert seen["processing"], "the killed worker had no chunk: nothing was retried"
        assert extra.returncode is not None and run.complete
        rows = sorted((r for part in run.results for r in part), key=lambda r: r["sample"])
        assert rows == run_samples(spec, range(160))
    finally:
        _stop([extra])


def test_the_progress_bar_counts_robots(params, monkeypatch):
    spec = SweepSpec(Uncertainty.from_text("", nominal=params), axes=("x",)).validate()
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    run = eng.run_chunks(eng.LocalEngine(), spec, chunks(3, 2), progress=True)
    assert run.complete and run.done == 3
    assert "3/3" in err.getvalue() and "robot" in err.getvalue()


class Broken:
    """An engine whose second chunk fails with ``error`` (by default: for good)."""

    name = "broken"

    def __init__(self, error: Exception | None = None):
        self.error = error or RuntimeError("KilledWorker: chunk 1 lost three workers")

    def map(self, spec, chunks):
        yield eng.LocalEngine().map(spec, chunks[:1]).__next__()
        raise self.error


def test_a_chunk_that_fails_for_good_stops_the_sweep_keeping_what_was_done(params):
    spec = SweepSpec(Uncertainty.from_text("", nominal=params), axes=("x",)).validate()
    run = eng.run_chunks(Broken(), spec, chunks(4, 2), progress=False)
    assert run.done == 2 and not run.complete and "KilledWorker" in run.error
    with pytest.raises(ValueError, match=r"\[params.V_bat\].*positive"):  # refused when read
        Uncertainty.from_text('[params.V_bat]\ndist = "normal"\nmean = 0.5\nstd = 1.0\n',
                              nominal=params)
    # a robot its parameters cannot be: bad input, raised, not kept as a chunk's error
    bad = Broken(ValueError("robot 3: parameter V_bat must be positive, got -0.1 [V]"))
    with pytest.raises(ValueError, match="robot 3"):
        eng.run_chunks(bad, spec, chunks(4, 2), progress=False)


@pytest.mark.realtime
def test_a_lossy_preview_sweep_on_the_cluster_equals_the_in_process_one(cluster, params):
    """The camera link's losses and lqg-preview travel with the spec: the cluster's rows are
    this process's, bit for bit."""
    spec = SweepSpec(Uncertainty.load(nominal=params), controller="lqg-preview", preview=3,
                     seed=5, axes=("x",), camera_loss=0.3, camera_burst=2.0).validate()
    e = eng.DaskEngine(cluster["address"])
    try:
        run = eng.run_chunks(e, spec, chunks(6, 3), progress=False)
    finally:
        e.close()
    rows = sorted((r for part in run.results for r in part), key=lambda r: r["sample"])
    assert run.complete and rows == run_samples(spec, range(6))
    lossless = dataclasses.replace(spec, camera_loss=0.0, camera_burst=None)
    assert rows != run_samples(lossless, range(6))
