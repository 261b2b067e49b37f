"""Tests of split recordings (app.record.sets, the writer's split): the rule by duration and by
size driven with synthetic snapshots, rows contiguous across the files, every file valid on its
own, a full disk at a split, and the readers (review, compare) taking a set."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import threading
import warnings
from collections import namedtuple
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from app.record import writer as recmod
from app.record.sets import (
    MIN_SPLIT_BYTES,
    Split,
    missing_parts,
    parse_split,
    part_number,
    part_path,
    parts_of,
    recording_files,
    resolve_recordings,
)
from app.record.writer import open_recorder
from rada_model.names import REF_NAMES
from tests.test_recorder import (
    DT,
    child_env,
    make_refs,
    make_sample,
    make_snapshot,
    read,
    step_held,
    verify,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def strict_rerun():
    import rerun as rr
    old = rr.strict_mode()
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(old)


def rows_of(path, entity: str, index: str = "sim_time") -> tuple[np.ndarray, np.ndarray]:
    """(times [s], values) of every row of a scalar entity in one file, chunk by chunk (straight
    from the chunks: rows at a repeated time all count)."""
    import pyarrow as pa
    import pyarrow.compute as pc
    ts, vs = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # footerless files warn
        chunks = RrdReader(str(path)).stream().filter(content=[entity]).to_chunks()
    for c in chunks:
        if c.is_static or c.entity_path != entity:
            continue
        b = c.to_record_batch()
        if index not in b.schema.names or "Scalars:scalars" not in b.schema.names:
            continue
        ts.append(pc.cast(b.column(index), pa.int64()).to_numpy(zero_copy_only=False) / 1e9)
        vs.append(pc.list_element(b.column("Scalars:scalars"), 0).to_numpy(zero_copy_only=False))
    if not ts:
        return np.array([]), np.array([])
    return np.concatenate(ts), np.concatenate(vs)


def recording_id(path) -> str:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        (entry,) = RrdReader(str(path)).recordings()
        return entry.recording_id


# ---------------------------------------------------------------------------- values, names
@pytest.mark.parametrize("text,seconds,size", [
    ("1h", 3600.0, None), ("30min", 1800.0, None), ("90s", 90.0, None), ("1.5h", 5400.0, None),
    ("10s", 10.0, None), ("500MB", None, 500_000_000), ("2GB", None, 2_000_000_000),
    ("500mb", None, 500_000_000), ("1.5 GB", None, 1_500_000_000), ("1500kB", None, 1_500_000),
])
def test_split_values(text, seconds, size):
    s = parse_split(text)
    assert (s.seconds, s.max_bytes) == (seconds, size)


@pytest.mark.parametrize("text,why", [
    ("", "expected a duration"), ("1", "expected a duration"), ("h", "expected a duration"),
    ("-1h", "expected a duration"), ("1x", "unknown unit 'x'"), ("2 hours", "unknown unit"),
    ("1m", "unknown unit 'm'"), ("5s", "at least 10 s"), ("0h", "at least 10 s"),
    ("0.5MB", "at least 1 MB"), ("1H", "unknown unit 'H'"),
])
def test_bad_split_values_say_why_in_one_line(text, why):
    with pytest.raises(ValueError, match=why) as exc:
        parse_split(text)
    assert "\n" not in str(exc.value) and "--record-split" in str(exc.value)


def test_part_names_and_sets(tmp_path):
    base = tmp_path / "run.rrd"
    assert part_path(base, 1) == str(tmp_path / "run-0001.rrd")
    assert part_path(base, 10000) == str(tmp_path / "run-10000.rrd")
    assert part_path("day.2.rrd", 3) == "day.2-0003.rrd"
    assert part_number(tmp_path / "run-0042.rrd") == 42 and part_number(base) is None
    with pytest.raises(ValueError):
        part_path(base, 0)
    with pytest.raises(ValueError, match="no recording at"):
        recording_files(base)
    for n in (2, 1, 10, 3):
        Path(part_path(base, n)).write_bytes(b"x")
    (tmp_path / "run-12.rrd").write_bytes(b"x")  # too few digits: not a part
    (tmp_path / "runs-0001.rrd").write_bytes(b"x")  # another set
    expected = [part_path(base, n) for n in (1, 2, 3, 10)]
    assert parts_of(base) == expected
    assert recording_files(base) == expected  # the base name stands for its set
    assert missing_parts(expected) == list(range(4, 10))
    two_sets = [part_path(tmp_path / "a.rrd", 1), part_path(tmp_path / "a.rrd", 2),
                part_path(tmp_path / "b.rrd", 5)]
    assert missing_parts(two_sets) == []  # each set complete: a's 1-2, b's 5
    assert recording_files(part_path(base, 2)) == [part_path(base, 2)]  # one part
    assert resolve_recordings([part_path(base, 3), str(base)]) == [expected[2]] + [
        e for e in expected if e != expected[2]]
    base.write_bytes(b"x")  # a file of that name is itself
    assert recording_files(base) == [str(base)]
    assert Split(max_bytes=MIN_SPLIT_BYTES).describe() == "at 1 MB"
    assert parse_split("1h").describe() == "every 1 h of recorded time"


# ---------------------------------------------------------------------------- the split rule
def check_contiguous(files, entity: str, n: int, value_of) -> list[np.ndarray]:
    """Every tick 0..n-1 of ``entity`` exactly once over ``files``, in order: each file starts
    with the tick after the previous file's last. Returns the times per file."""
    per_file = []
    for f in files:
        t, v = rows_of(f, entity)
        assert t.size > 0, f"{f} has no {entity}"
        order = np.argsort(t, kind="stable")
        t, v = t[order], v[order]
        per_file.append(t)
        k = np.rint(t / DT).astype(int)
        np.testing.assert_array_equal(v, [value_of(i) for i in k])
    ks = np.rint(np.concatenate(per_file) / DT).astype(int)
    np.testing.assert_array_equal(ks, np.arange(n))  # no gap, no duplicate, in order
    return per_file


@pytest.mark.parametrize("footer", [True, False])
def test_duration_split_files_hold_consecutive_periods(tmp_path, params, footer):
    base = tmp_path / "run.rrd"
    n = 1000  # 10 s of 100 Hz data, split every 2 s of it
    rec = open_recorder(str(base), "hardware", params, flush_period=0.25, footer=footer,
                        split=Split(seconds=2.0))
    for k in range(n):
        rec.log_snapshot(make_snapshot(k, "hardware"))
    rec.close()
    assert not rec.failed and rec.rows_logged == {"sim": n, "real": n, "ref": n}
    assert rec.files == [part_path(base, i) for i in range(1, 6)] == parts_of(base)
    assert not base.exists()
    per_file = check_contiguous(rec.files, "/real/xdot", n, lambda k: make_sample(k, "real").y[3])
    for i, t in enumerate(per_file):  # exactly [2i, 2i + 2) s of recorded time each
        assert t[0] == pytest.approx(2.0 * i) and t[-1] == pytest.approx(2.0 * i + 1.99)
    check_contiguous(rec.files, "/sim/theta", n, lambda k: make_sample(k, "sim").y[1])
    ids = set()
    for f, t in zip(rec.files, per_file, strict=False):
        res = verify(f) if footer else verify(f, "--check-footers", "false")
        assert res.returncode == 0, res.stderr
        # Each file is a recording on its own: robot_time, the static entities, the blueprint,
        # the controller, and the references held from its first row.
        rt, _ = rows_of(f, "/real/xdot", "robot_time")
        np.testing.assert_allclose(rt, 500.0 + t, atol=1e-9)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            static = read(f, None, ["/params", "/sim/robot/**"])
            assert "| R_r | 0.1143 | m |" in static["/params:TextDocument:text"].iloc[0][0]
            assert RrdReader(str(f)).blueprints()
            events = [row.get("TextLog:text") for c in RrdReader(str(f)).stream().to_chunks()
                      if c.entity_path == "/events" for row in c.to_record_batch().to_pylist()]
            ref = read(f, "sim_time", ["/ref/**"])
        assert ["controller: lqg"] in events
        ticks = np.rint(t / DT).astype(int)
        for j, name in enumerate(REF_NAMES):  # xdot_ref steps at 1 s, ydot_ref every tick
            np.testing.assert_array_equal(step_held(ref, f"/ref/{name}", t),
                                          [make_refs(k)[j] for k in ticks])
        # A battery voltage that holds: the file's first and last row, nothing between.
        tb, vb = rows_of(f, "/real/V_bat")
        np.testing.assert_allclose(np.sort(tb), [t[0], t[-1]], atol=1e-9)
        np.testing.assert_array_equal(vb, [7.4, 7.4])
        ids.add(recording_id(f))
    assert len(ids) == 1  # one recording, shown as one by a viewer given the set


def test_size_split_keeps_files_below_the_limit(tmp_path, params):
    base = tmp_path / "size.rrd"
    limit = 1_000_000
    n = 2000
    rec = open_recorder(str(base), "hardware", params, flush_period=0.25, footer=False,
                        split=Split(max_bytes=limit))
    sizes_seen = []
    for k in range(n):
        rec.log_snapshot(make_snapshot(k, "hardware"))
        if (k + 1) % 25 == 0:  # batches of 25 ticks, whatever the machine's speed
            rec.flush()
            sizes_seen.append(rec.size_bytes)
    rec.close()
    assert not rec.failed and rec.rows_logged["real"] == n
    batch = max(np.diff(sizes_seen).max(), 1)
    assert 50_000 < batch < 300_000  # sanity: a quarter second of hardware data
    sizes = [os.path.getsize(f) for f in rec.files]
    assert len(sizes) >= 3
    for s in sizes:
        assert s <= limit, sizes
    for s in sizes[:-1]:  # ended within three batches of the limit, not far before it
        assert s >= limit - 3 * batch, (sizes, batch)
    check_contiguous(rec.files, "/real/xdot", n, lambda k: make_sample(k, "real").y[3])
    for f in rec.files:
        assert verify(f, "--check-footers", "false").returncode == 0


def events_of(path) -> list[tuple[float, str]]:
    """(sim_time [s], text) of every ``/events`` row of a file, in time order."""
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chunks = RrdReader(str(path)).stream().filter(content=["/events"]).to_chunks()
    for c in chunks:
        if c.entity_path == "/events":
            for row in c.to_record_batch().to_pylist():
                for text in row.get("TextLog:text") or ():
                    out.append((row["sim_time"].total_seconds(), text))
    return sorted(out)


def test_each_part_starts_with_the_controller_in_force(tmp_path, params):
    """A part read alone says which controller ran from its first row, even when the
    controller changes soon after the split (before the part's first batch is written)."""
    from dataclasses import replace
    rec = open_recorder(str(tmp_path / "ctl.rrd"), "sim", params, flush_period=2.0,
                        split=Split(seconds=1.0))
    for k in range(300):
        snap = make_snapshot(k, "sim")
        rec.log_snapshot(replace(snap, controller="pid") if k >= 105 else snap)
    rec.close()
    assert len(rec.files) == 3
    first, second, third = (events_of(f) for f in rec.files)
    assert first == [(0.0, "controller: lqg")]
    assert second == [(1.0, "controller: lqg"), (pytest.approx(1.05), "controller: pid")]
    assert third == [(2.0, "controller: pid")]


def test_a_set_replaces_what_an_earlier_recording_of_that_name_left(tmp_path, params):
    base = tmp_path / "run.rrd"
    base.write_bytes(b"old")
    for i in (1, 2, 3, 7):
        Path(part_path(base, i)).write_bytes(b"old")
    (tmp_path / "other-0001.rrd").write_bytes(b"keep")
    with open_recorder(str(base), "sim", params, flush_period=0.25,
                       split=Split(seconds=1.0)) as rec:
        for k in range(150):
            rec.log_snapshot(make_snapshot(k, "sim"))
    assert parts_of(base) == rec.files == [part_path(base, 1), part_path(base, 2)]
    assert not base.exists() and (tmp_path / "other-0001.rrd").read_bytes() == b"keep"


def test_a_split_shorter_than_a_batch_still_keeps_every_period(tmp_path, params):
    """Cuts closer together than the batches: each cut still ends its file where it falls."""
    rec = open_recorder(str(tmp_path / "short.rrd"), "sim", params, flush_period=2.0,
                        split=Split(seconds=0.3))
    for k in range(100):
        rec.log_snapshot(make_snapshot(k, "sim"))
    rec.close()
    assert len(rec.files) == 4 and rec.rows_logged["sim"] == 100
    per_file = check_contiguous(rec.files, "/sim/phi", 100, lambda k: make_sample(k, "sim").y[0])
    assert [round(t[0], 2) for t in per_file] == [0.0, 0.3, 0.6, 0.9]


def test_paused_or_reset_time_does_not_count_toward_a_duration(tmp_path, params):
    """Recorded time is the sum of sim_time's forward steps: a clock reset (a robot restarting
    its clock) neither cuts nor delays the cut."""
    rec = open_recorder(str(tmp_path / "reset.rrd"), "sim", params, flush_period=0.25,
                        split=Split(seconds=1.0))
    for k in list(range(60)) + list(range(60)):  # 0.6 s, then the clock starts again at 0
        rec.log_sample("sim", make_sample(k, "sim"), k * DT)
    rec.close()
    assert rec.rows_logged["sim"] == 120
    # 0.59 s, then the step back adds nothing, then 0.59 s again: one cut, where 1.0 s of
    # recorded time is reached (0.59 + 0.41).
    assert len(rec.files) == 2
    t1, _ = rows_of(rec.files[0], "/sim/phi")
    t2, _ = rows_of(rec.files[1], "/sim/phi")
    np.testing.assert_allclose(np.sort(t1), np.sort(np.r_[np.arange(60), np.arange(41)]) * DT,
                               atol=1e-9)
    np.testing.assert_allclose(t2, np.arange(41, 60) * DT, atol=1e-9)


PARTS_MEMORY_CHILD = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, sys.argv[2])
    from test_recorder import make_snapshot
    from app.record.sets import Split
    from app.record.writer import open_recorder
    from rada_model.parameters import Params

    def rss_mb():
        with open("/proc/self/status") as f:
            return next(int(l.split()[1]) for l in f if l.startswith("VmRSS:")) / 1024

    rec = open_recorder(sys.argv[1], "sim", Params(), flush_period=0.25, footer=False,
                        split=Split(seconds=0.5))
    marks = []
    for k in range(4000):
        rec.log_snapshot(make_snapshot(k, "sim"))
        if (k + 1) % 25 == 0:
            rec.flush()
        if k + 1 in (500, 4000):
            marks.append((rss_mb(), len(rec.files)))
    rec.close()
    print(json.dumps({"mb": marks[1][0] - marks[0][0], "parts": marks[1][1] - marks[0][1]}))
""")


def test_many_parts_do_not_grow_the_process(tmp_path):
    """Rerun keeps every stream made from Python until exit (0.26 MB each) and a new blueprint
    stream per ``save(default_blueprint=...)`` (0.63 MB): the writer reuses one of each, so 70
    parts cost next to nothing (about 90 MB made the other way)."""
    script = tmp_path / "child.py"
    script.write_text(PARTS_MEMORY_CHILD)
    res = subprocess.run([sys.executable, str(script), str(tmp_path / "p.rrd"),
                          str(ROOT / "tests")], capture_output=True, text=True, env=child_env(),
                         cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report["parts"] == 70
    assert report["mb"] < 8.0, report
    assert len(parts_of(tmp_path / "p.rrd")) == 80
    for f in parts_of(tmp_path / "p.rrd")[-3:]:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # footerless
            assert RrdReader(f).blueprints(), f"{f} has no blueprint"


# ---------------------------------------------------------------------------- disk full
def test_disk_full_at_a_split_stops_cleanly_and_keeps_the_files_written(tmp_path, params,
                                                                        monkeypatch):
    base = tmp_path / "full.rrd"
    rec = open_recorder(str(base), "hardware", params, flush_period=0.25,
                        split=Split(seconds=1.0))
    real_usage = recmod.shutil.disk_usage
    Usage = namedtuple("Usage", "total used free")

    def usage(path):  # the disk is full when the next part is about to be opened
        if threading.current_thread().name == "rada-recorder-confirm" and len(rec.files) == 2:
            return Usage(10**9, 10**9 - 10**6, 10**6)
        return real_usage(path)

    monkeypatch.setattr(recmod.shutil, "disk_usage", usage)
    for k in range(350):
        rec.log_snapshot(make_snapshot(k, "hardware"))  # must not raise
    rec.close()
    assert rec.failed and rec.status.startswith("recording stopped: disk full"), rec.status
    assert "before full-0003.rrd" in rec.message
    assert rec.files == parts_of(base) == [part_path(base, 1), part_path(base, 2)]
    assert rec.rows_logged["real"] == 200 and rec.rows_dropped >= 150
    check_contiguous(rec.files, "/real/xdot", 200, lambda k: make_sample(k, "real").y[3])
    for f in rec.files:
        res = verify(f)
        assert res.returncode == 0, res.stderr


SPLIT_WRITE_FAIL_CHILD = textwrap.dedent("""
    import json, resource, signal, sys
    sys.path.insert(0, sys.argv[2])
    from test_recorder import make_snapshot
    from app.record.sets import Split
    from app.record.writer import open_recorder
    from rada_model.parameters import Params

    rec = open_recorder(sys.argv[1], "sim", Params(), flush_period=0.25, flush_timeout=5.0,
                        close_timeout=5.0, footer=False, split=Split(seconds=1.0))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    limit = None
    for k in range(600):
        if k == 150:  # the first part is closed: the second may grow by 60 kB, then writes
            rec.flush()  # fail, as on a disk that just filled
            limit = rec.size_bytes + 60_000
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
        rec.log_snapshot(make_snapshot(k, "sim"))
    rec.close()
    print(json.dumps({"rows": rec.rows_logged["sim"], "failed": rec.failed, "limit": limit,
                      "status": rec.status, "files": rec.files}), flush=True)
""")


def test_write_error_in_a_later_part_keeps_the_earlier_parts_whole(tmp_path):
    script = tmp_path / "child.py"
    script.write_text(SPLIT_WRITE_FAIL_CHILD)
    res = subprocess.run([sys.executable, str(script), str(tmp_path / "efbig.rrd"),
                          str(ROOT / "tests")], capture_output=True, text=True, env=child_env(),
                         cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report["failed"] and "write error" in report["status"], report
    assert len(report["files"]) == 2
    first, second = report["files"]
    assert os.path.getsize(second) <= report["limit"]  # cut back to its last confirmed batch
    for f in report["files"]:
        assert verify(f, "--check-footers", "false").returncode == 0
    t1, _ = rows_of(first, "/sim/phi")
    t2, _ = rows_of(second, "/sim/phi")
    assert t1.size == 100 and t2.size >= 50  # the first part whole, the second up to the cut
    assert t1.size + t2.size == report["rows"]
    np.testing.assert_array_equal(np.rint(np.r_[t1, t2] / DT), np.arange(report["rows"]))


# ---------------------------------------------------------------------------- readers
def record_set(path, params, n: int, mode: str = "hardware", seconds: float = 1.0,
               footer: bool = False) -> list[str]:
    rec = open_recorder(str(path), mode, params, flush_period=0.25, footer=footer,
                        split=None if seconds is None else Split(seconds=seconds))
    for k in range(n):
        rec.log_snapshot(make_snapshot(k, mode))
    rec.close()
    assert not rec.failed
    return rec.files


def test_review_takes_a_set_by_its_base_name_or_its_files(tmp_path, params, capsys):
    from app.review.viewer import review_command
    base = tmp_path / "run.rrd"
    files = record_set(base, params, 250, mode="sim")
    assert len(files) == 3
    exe = review_command(files[0])[0]
    assert review_command(str(base)) == [exe, *files]  # the set, in order
    assert review_command(files[::-1]) == [exe, *files[::-1]]  # the files given
    assert review_command([files[1], str(base)]) == [exe, files[1], files[0], files[2]]
    with pytest.raises(ValueError, match="no recording at"):
        review_command(str(tmp_path / "other.rrd"))


def test_compare_reads_one_part_or_the_whole_set(tmp_path, params):
    from app.review.logs import load_log
    files = record_set(tmp_path / "hw.rrd", params, 350)
    whole = load_log(record_set(tmp_path / "single.rrd", params, 350, seconds=None)[0])
    assert len(files) == 4
    joined = load_log(str(tmp_path / "hw.rrd"))
    assert joined.n == whole.n == 350
    for key in ("t", "y", "positions", "refs", "batteries", "U", "motors"):
        np.testing.assert_array_equal(getattr(joined, key), getattr(whole, key))
    assert joined.notes[0].startswith("a split set of 4 files (hw-0001.rrd .. hw-0004.rrd)")
    part = load_log(files[2])  # one part alone: 2.0 .. 2.99 s, complete
    assert part.n == 100 and part.controller_from_log and part.controller == "lqg"
    np.testing.assert_allclose(part.t, 500.0 + np.arange(200, 300) * DT, atol=1e-9)
    np.testing.assert_array_equal(part.refs, whole.refs[200:300])
    np.testing.assert_array_equal(part.batteries, whole.batteries[200:300])


def test_rada_compare_takes_a_part_and_the_set(tmp_path, params, capsys):
    from app.cli import main
    files = record_set(tmp_path / "hw.rrd", params, 250)
    for log, rows in ((files[1], 100), (str(tmp_path / "hw.rrd"), 250)):
        out = tmp_path / "cmp.rrd"
        assert main(["compare", log, "--out", str(out), "--json"]) == 0
        res = json.loads(capsys.readouterr().out)
        assert res["rows"] == rows and res["controller"] == "lqg", res
        assert verify(out).returncode == 0


@pytest.mark.parametrize("argv,why", [
    (["sim", "--record", "x.rrd", "--record-split", "5x"], "unknown unit 'x'"),
    (["sim", "--record", "x.rrd", "--record-split", "3s"], "at least 10 s"),
    (["sim", "--record", "x.rrd", "--record-split", "500"], "expected a duration"),
    (["hardware", "--telemetry-port", "9", "--robot", "127.0.0.1:9", "--record", "x.rrd",
      "--record-split", "0.1MB"], "at least 1 MB"),
    (["sim", "--record-split", "1h"], "--record-split needs --record"),
    (["hardware", "--telemetry-port", "9", "--robot", "127.0.0.1:10", "--record-split", "1h"],
     "--record-split needs --record"),
])
def test_bad_record_split_is_one_line_and_exit_2(argv, why, capsys):
    from app.cli import main
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert why in err and err.count("\n") == 1, err


@pytest.mark.realtime
def test_rada_sim_records_a_split_set_with_every_period(tmp_path):
    """The session process writes the set: parts of 10 s of recorded time each, every period
    exactly once across them, each part a valid (footerless) recording."""
    base = tmp_path / "run.rrd"
    res = subprocess.run([sys.executable, "-m", "app.cli", "sim", "--light", "--port", "0",
                          "--rate", "5", "--duration", "8", "--record", str(base),
                          "--record-split", "10s"], cwd=ROOT, capture_output=True, text=True,
                         timeout=300, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert res.returncode == 0, res.stderr
    assert (f"recording to {part_path(base, 1)}, {part_path(base, 2)}, ... (a new file every "
            "10 s of recorded time)") in res.stdout
    files = parts_of(base)
    assert len(files) >= 3, files  # about 40 s recorded at rate 5 (less on a busy machine)
    ticks = []
    for i, f in enumerate(files):
        assert verify(f, "--check-footers", "false").returncode == 0, f
        t, _ = rows_of(f, "/sim/xdot")
        k = np.rint(np.sort(t) / DT).astype(int)
        ticks.append(k)
        if i < len(files) - 1:  # exactly 10 s of periods, each part from its multiple of 10 s
            assert k.size == 1000 and k[0] == ticks[0][0] + 1000 * i, (f, k[0], k.size)
    ks = np.concatenate(ticks)
    np.testing.assert_array_equal(ks, np.arange(ks[0], ks[0] + ks.size))  # no gap, no repeat
