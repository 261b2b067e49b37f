"""Damaged recordings: cut at any byte or with bytes overwritten mid-file, ``rada export``,
``compare``, ``calibrate`` (``load_log``) and ``review`` read everything outside the damage and
say in one line what was lost; ``rada verify`` tells a complete recording from a cut, damaged,
unclosed one or not a recording at all."""

from __future__ import annotations

import bisect
import math
import os
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from app.review.logs import load_log
from app.review.salvage import MAX_SKIPPED, read_file, salvaged_copy, verify
from app.vendor import rerun_private as rp
from rada_model.parameter_sets import parameter_set
from tests.clirun import rada
from tests.test_review import hardware_run

N = 1500
"""Telemetry packets in the recording (15 s: several 2 s batches)."""
DT = 0.01


@pytest.fixture(scope="module")
def whole(tmp_path_factory) -> Path:
    """A hardware recording of :data:`N` packets, closed by its writer."""
    return hardware_run(tmp_path_factory.mktemp("salvage") / "run.rrd", parameter_set(), n=N)


def cut(src: Path, dst: Path, n: int) -> Path:
    """``head -c n src > dst``."""
    dst.write_bytes(src.read_bytes()[:n])
    return dst


def damaged(src: Path, dst: Path, at: float, n: int = 64, seed: int = 1) -> Path:
    """``src`` with ``n`` random bytes written over the start of the payload of the message at
    the fraction ``at`` of its length.

    Not at the fraction itself: bytes changed inside a compressed block's literals decode to
    other values unnoticed (a recording holds no checksum), so no reader can tell that damage;
    the payload's start (its envelope and block header) is what decoding checks."""
    data = bytearray(src.read_bytes())
    offsets = [off for off, _, _ in rp.scan(str(src)).messages]
    i = offsets[bisect.bisect_right(offsets, int(len(data) * at)) - 1] + rp.MESSAGE_HEADER_BYTES
    data[i:i + n] = np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()
    dst.write_bytes(bytes(data))
    return dst


def test_the_whole_recording_reads_whole_and_verifies_complete(whole):
    chunks, loss = read_file(str(whole))
    assert not loss.damaged and loss.closed and chunks
    v = verify(str(whole))
    assert v.complete and ": complete: " in v.line and "sim_time 0.00-14.99 s" in v.line


def test_a_file_cut_inside_its_first_batch_is_one_clear_line(whole, tmp_path):
    f = cut(whole, tmp_path / "cut.rrd", int(whole.stat().st_size * 0.05))
    with pytest.raises(ValueError, match=r"cut.rrd: nothing of /real read from the damaged "
                                         r"recording \(cut.rrd: cut at byte"):
        load_log(str(f))
    r = rada("export", str(f), "--out", str(tmp_path / "cut.csv"), check=False)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "cut.csv").exists()


@pytest.mark.parametrize("fraction", [0.3, 0.5, 0.77, 0.999])
def test_a_file_cut_at_any_byte_reads_to_the_cut(whole, tmp_path, fraction):
    """Rerun's reader refuses the whole of such a file; ours gives every row before the cut
    (within one 2 s batch) and the line says where it was cut and up to when it reads."""
    size = int(rp.scan(str(whole)).data_end * fraction)  # of the messages (then the footer)
    f = cut(whole, tmp_path / "cut.rrd", size)
    log = load_log(str(f))  # what compare and calibrate read
    assert "damaged recording: cut.rrd: cut at byte" in log.notes[0]
    assert f"of {size:,}" in log.notes[0]
    # the rows are those of the start, on the 10 ms grid, as many as the fraction allows
    full = load_log(str(whole))
    n = len(log.t)
    assert n > 0
    for name in ("t", "y", "positions", "refs", "batteries", "U", "motors"):
        got, want = getattr(log, name), getattr(full, name)[:n]
        assert np.array_equal(got, want, equal_nan=True), name  # no stale, no missing value
    assert np.isfinite(log.U).all() and np.isfinite(log.motors).all()
    # a prefix of whole batches: up to the end of one of the /real/theta chunks of the file
    from app.review.salvage import _time_range
    ends = {round(r[1] / DT) + 1 for r in (_time_range(c) for c in read_file(str(whole))[0]
                                            if c.entity_path == "/real/theta") if r}
    assert n in ends, (n, sorted(ends))
    # and no batch short of it: the rows end at most one batch before the longest series read
    read = [round(r[1] / DT) + 1 for r in (_time_range(c) for c in read_file(str(f))[0]
                                           if c.entity_path.startswith("/real/")) if r]
    assert n >= max([e for e in ends if e < max(read)], default=0), (n, max(read))
    said = re.search(r"read to sim_time ([0-9.]+) s(?: \(some series to ([0-9.]+) s\))?",
                     log.notes[0])
    read_to = float(said.group(1))
    some_to = float(said.group(2) or read_to)
    # every series up to read_to, and the rows (the signals load_log reads) up to there or
    # beyond, never past the longest series: the batches' chunks are written in an order that
    # varies with the machine's load, so the series the cut leaves shortest may be one the rows
    # do not read; without such a series, the rows end where every series does
    assert read_to - 1e-9 <= (n - 1) * DT <= some_to + 1e-9, (read_to, (n - 1) * DT, some_to)
    if said.group(2) is None:
        assert read_to == pytest.approx((n - 1) * DT, abs=1e-9)
    # --what all: the same rows, none after the first series ends (no value held stale)
    r = rada("export", str(f), "--out", str(tmp_path / "all.csv"), "--what", "all")
    assert "damaged recording: cut.rrd: cut at byte" in r.stderr
    table = pd.read_csv(tmp_path / "all.csv", comment="#")
    assert table["sim_time"].max() == pytest.approx(read_to, abs=1e-8)  # the timeline: whole ns
    assert np.allclose(table["real_theta"].to_numpy()[:n], full.y[:n, 1], rtol=1e-6, atol=1e-9)
    assert np.diff(table["robot_time"].to_numpy()).min() > 0  # no repeated (stale) row
    v = verify(str(f))
    assert not v.complete and ": DAMAGED: cut at byte" in v.line


def test_64_bytes_overwritten_mid_file_lose_only_their_part(whole, tmp_path):
    """The damaged message's span is lost and said, and exactly its rows are missing: every row
    of the whole file outside the span is read, and those inside it are not (the span itself
    depends on how the recorder's chunks fell, which varies with the machine's load)."""
    f = damaged(whole, tmp_path / "bad.rrd", 0.5)
    chunks, loss = read_file(str(f))
    assert loss.damaged and loss.cut_at is None and len(loss.skipped) >= 1, loss
    spans = [r for r in loss.lost if None not in r]
    assert len(spans) == 1, loss
    (t0, t1), = spans
    assert 0 < t0 < t1 < N * DT, loss
    r = rada("export", str(f), "--out", str(tmp_path / "bad.csv"), "--what", "all")
    notes = [ln for ln in r.stderr.splitlines() if "damaged recording" in ln]
    assert len(notes) == 1 and "bad.rrd: damaged at byte" in notes[0], r.stderr
    assert f"{t0:.2f}-{t1:.2f} s" in notes[0] and "the rest was read" in notes[0], notes
    assert rada("export", str(whole), "--out", str(tmp_path / "whole.csv"),
                "--what", "all").returncode == 0
    t = pd.read_csv(tmp_path / "bad.csv", comment="#")["sim_time"].to_numpy()
    every = pd.read_csv(tmp_path / "whole.csv", comment="#")["sim_time"].to_numpy()
    inside = (every >= t0) & (every <= t1)
    assert inside.any() and not inside.all(), (t0, t1)
    assert np.array_equal(t, every[~inside]), (t0, t1, len(t), len(every))  # only their part
    r = rada("compare", str(f), "--out", str(tmp_path / "bad.compare.rrd"))
    assert r.returncode == 0 and "damaged recording: bad.rrd: damaged at byte" in r.stdout, (
        r.stdout, r.stderr)
    assert not verify(str(f)).complete


def test_a_zeroed_block_mid_file_is_a_gap_not_the_end(whole, tmp_path):
    """8 KB of zero bytes read as a kind-0 (End) header of length 0: not the End (more than a
    trailer follows), so the walk goes on past it and reads every chunk but those it hit."""
    data = bytearray(whole.read_bytes())
    i = len(data) // 2
    data[i:i + 8192] = bytes(8192)
    f = tmp_path / "zero.rrd"
    f.write_bytes(bytes(data))
    fr = rp.scan(str(f))
    assert fr.closed and fr.end == rp.scan(str(whole)).end  # the real End, past the block
    assert any(a <= i + 8192 and b >= i + 8192 for a, b in fr.gaps), fr.gaps
    full, _ = read_file(str(whole))
    chunks, loss = read_file(str(f))
    assert len(full) - 3 <= len(chunks) < len(full)  # the block spans at most two messages
    assert "the rest was read" in loss.line() and not loss.gave_up
    assert not verify(str(f)).complete


def test_damage_in_a_blueprint_message_loses_no_data(whole, tmp_path):
    """A damaged message that is not a recording chunk (here the first blueprint message,
    before any chunk): it alone is skipped, every chunk is read."""
    fr = rp.scan(str(whole))
    off = next(o for o, kind, _ in fr.messages if kind == rp.KIND_ARROW
               and rp.store_kind(str(whole), o) != rp.STORE_RECORDING)
    data = bytearray(whole.read_bytes())
    at = off + rp.MESSAGE_HEADER_BYTES + 40
    data[at:at + 64] = np.random.default_rng(1).integers(0, 256, 64, dtype=np.uint8).tobytes()
    f = tmp_path / "bp.rrd"
    f.write_bytes(bytes(data))
    full, _ = read_file(str(whole))
    chunks, loss = read_file(str(f))
    assert len(chunks) == len(full) and [s for s, _ in loss.skipped] == [off]
    assert "no recorded data lost" in loss.line() and "the rest was read" in loss.line()
    log, ref = load_log(str(f)), load_log(str(whole))
    assert np.array_equal(log.y, ref.y)


def test_many_damaged_parts_give_up_with_one_span_each(whole, tmp_path):
    """More damaged parts than :data:`MAX_SKIPPED`: read up to the last one skipped, each lost
    time range said once (merged: at most one per 2 s batch of the file). Bytes written at
    random places: some decode unnoticed (``damaged()``), so there are more than enough."""
    data = bytearray(whole.read_bytes())
    rng = np.random.default_rng(3)
    n = MAX_SKIPPED + 40
    for k in range(n):
        i = 100_000 + k * (len(data) - 200_000) // n
        data[i:i + 64] = rng.integers(0, 256, 64, dtype=np.uint8).tobytes()
    f = tmp_path / "many.rrd"
    f.write_bytes(bytes(data))
    _, loss = read_file(str(f))
    line = loss.line()
    assert loss.gave_up and "read up to the last one" in line and "the rest was read" not in line
    spans = re.search(r"data lost in sim_time (.*?); more than", line).group(1).split("; ")
    assert len(spans) == len(set(spans)) <= math.ceil(N * DT / 2.0), line
    starts = [float(s.split("-")[0]) for s in spans if not s.startswith("its start")]
    assert starts == sorted(starts), line


def test_a_cut_file_through_export_and_compare_exits_0_and_says_what_was_lost(whole, tmp_path):
    f = cut(whole, tmp_path / "cut.rrd", 2_000_000 if whole.stat().st_size > 2_500_000
            else whole.stat().st_size // 2)
    r = rada("export", str(f), "--out", str(tmp_path / "cut.csv"))
    assert r.returncode == 0
    notes = [ln for ln in r.stderr.splitlines() if "note:" in ln]
    damage = [ln for ln in notes if "damaged recording" in ln]
    assert len(damage) == 1 and "anything recorded after it is lost" in damage[0], notes
    # beside it at most the rows the cut part held some signals of: whether the cut lands inside
    # such a part depends on when the writer flushed its chunks
    assert all(ln in damage or "rows left out: a damaged part held some of their signals" in ln
               for ln in notes), notes
    r = rada("compare", str(f), "--out", str(tmp_path / "cut.compare.rrd"), "--json")
    assert r.returncode == 0, r.stderr


def test_review_is_given_a_readable_copy_of_a_damaged_file(whole, tmp_path, capsys):
    from app.review.viewer import salvaged
    f = damaged(whole, tmp_path / "bad.rrd", 0.4)
    (copy,) = salvaged([str(f)], str(tmp_path / "tmp"))
    assert copy != str(f) and os.path.basename(copy) == "bad.rrd"
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "rada review: note: damaged recording: bad.rrd" in err
    chunks, loss = read_file(copy)
    assert not loss.damaged and chunks
    assert salvaged([str(whole)], str(tmp_path / "tmp2")) == [str(whole)]


def test_verify_tells_each_kind_apart(whole, tmp_path):
    """One line per file; exit 0 only if every file is complete; a missing file is bad input
    (exit 2)."""
    unclosed = tmp_path / "unclosed.rrd"
    fr = rp.scan(str(whole))
    rp.write_messages(str(whole), str(unclosed), fr.messages)  # no End: as if killed
    tiny = cut(whole, tmp_path / "tiny.rrd", 100)
    text = tmp_path / "notes.rrd"
    text.write_text("not a recording\n")
    cases = [(whole, "complete"), (unclosed, "NOT CLOSED"), (tiny, "NOT A RECORDING"),
             (text, "NOT A RECORDING"), (damaged(whole, tmp_path / "bad.rrd", 0.6), "DAMAGED"),
             (cut(whole, tmp_path / "cut.rrd", whole.stat().st_size - 1000), "DAMAGED")]
    r = rada("verify", *(str(p) for p, _ in cases), check=False)
    assert r.returncode == 1, r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == len(cases)
    for line, (p, word) in zip(lines, cases, strict=True):
        assert line.startswith(f"{p}: {word}"), line
    assert rada("verify", str(whole)).returncode == 0
    r = rada("verify", str(tmp_path / "nothere.rrd"), check=False)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1


def test_a_file_cut_inside_its_end_marker_loses_only_the_footer(whole, tmp_path):
    fr = rp.scan(str(whole))
    f = cut(whole, tmp_path / "cut.rrd", fr.end[0] + rp.MESSAGE_HEADER_BYTES + 3)
    log = load_log(str(f))
    assert "inside its end marker: every message was read" in log.notes[0]
    assert len(log.t) == N
    assert not verify(str(f)).complete


def test_salvaged_copy_of_a_cut_file_is_what_rerun_reads_as_unclosed(whole, tmp_path):
    f = cut(whole, tmp_path / "cut.rrd", whole.stat().st_size // 3)
    (tmp_path / "out").mkdir()
    copy, loss = salvaged_copy(str(f), str(tmp_path / "out"))
    assert loss.cut_at is not None
    v = verify(copy)
    assert ": NOT CLOSED: " in v.line  # readable, no end marker


# ---------------------------------------------------------------------------- the footer at close
def test_a_file_recorded_without_footer_is_finished_with_the_same_rows(tmp_path):
    """``app.record.finish``: a console's file (no footer: Rerun would hold the manifest in
    memory all session) gets it after the close; rada verify then finds it complete, and it
    holds the same rows (the finisher checks that before it renames)."""
    from app.record.finish import _rows, finish
    from app.record.writer import open_recorder
    from app.snapshot import Snapshot
    from tests.test_compare import telemetry_sample
    path = tmp_path / "run.rrd"
    with open_recorder(str(path), "hardware", parameter_set(), footer=False) as rec:
        for k in range(600):
            pkt, real = telemetry_sample(k)
            rec.log_snapshot(Snapshot(k=k, t=k * DT, mode="hardware", controller="pid",
                                      refs=pkt.refs, main=real, robot_time=real.t))
    assert ": NOT CLOSED: " in verify(str(path)).line
    before = _rows(str(path))
    mode = path.stat().st_mode
    assert finish(str(path)) == ""
    assert verify(str(path)).complete and _rows(str(path)) == before
    assert path.stat().st_mode == mode
    assert not [p for p in tmp_path.iterdir() if p.name != "run.rrd"]  # no copy left
    assert finish(str(path)) == ""  # already finished: left as it is


def test_a_finishing_that_fails_says_why_and_leaves_the_file(tmp_path, caplog):
    """The finisher's child ends with one line of why; the recorder's close logs it (a
    warning naming the file), and the file is as it was."""
    from app.record import finish
    from app.record.writer import open_recorder
    bad = tmp_path / "notes.rrd"
    bad.write_text("not a recording\n")
    f = finish.start(str(bad))
    assert f.wait(60)
    assert f.failed and f.status.startswith("left without its index: ") and (
        "not a" in f.status and "Traceback" not in f.status), f.status
    assert bad.read_text() == "not a recording\n"
    big = finish.Finisher(str(bad), None, "left without its index (2.0 GB: over 1.5 GB)")
    assert big.failed and big.status == big.note
    path = tmp_path / "run.rrd"
    with caplog.at_level("WARNING", logger="app.record.writer"):
        with open_recorder(str(path), "hardware", parameter_set(), footer=False,
                           finish=True) as rec:
            rec.finishers.append(f)  # as a split set's earlier part that failed
    warned = [r.getMessage() for r in caplog.records if "left without its index" in r.message]
    assert f"recorder {bad}: {f.status}" in warned, caplog.text  # (its own file's is aside)


@pytest.mark.realtime
def test_the_consoles_recordings_are_complete_when_the_session_ends(tmp_path):
    """``rada sim --record`` (a split set too): every file closed is finished, and no Rerun
    warning about the footer is printed."""
    for args, files in ((["--record", str(tmp_path / "a.rrd")], ["a.rrd"]),
                        (["--record", str(tmp_path / "b.rrd"), "--record-split", "10s"],
                         None)):
        seconds = "4" if files else "13"  # a split set: two parts of 10 s at least
        r = rada("sim", "--light", "--port", "0", "--duration", seconds, *args, process=True,
                 timeout=180)
        assert "footer" not in r.stdout + r.stderr and "WARN" not in r.stderr, r.stderr
        got = files or sorted(p.name for p in tmp_path.glob("b-*.rrd"))
        assert files or len(got) >= 2, got
        v = rada("verify", *(str(tmp_path / f) for f in got), check=False)
        assert v.returncode == 0, v.stdout
