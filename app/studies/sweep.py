"""``rada sweep`` and ``rada scenario --replay``: Monte Carlo over the robot's uncertainty on the
command line, its results files, the replay of any robot and recordings of the worst.

The work is ``controllers.montecarlo``'s; the chunks run on ``app.studies.engine`` (this process,
or a Dask cluster with ``--scheduler``). A results file (``--out``) is Parquet or CSV: one row per
robot (``SweepSpec.columns``: its index, seed, fall, drawn values, and per axis status, fall time
and metrics; a metric never met is empty) and the sweep itself as metadata (Parquet: the schema's
``rada.sweep`` key; CSV: a first line ``# rada.sweep {...}``), so that
``rada scenario --replay FILE:K`` rebuilds robot ``K`` and its controller from the file alone.
"""

from __future__ import annotations

import io
import json
import math
import sys
from pathlib import Path

from app import argtypes
from controllers.metrics import METRIC_KEYS, METRIC_UNITS
from controllers.montecarlo import SweepSpec, chunks, robot_of_row, simulate_robots, summarize
from controllers.montecarlo import measure as measure_chunk
from controllers.steptest import AXES
from rada_model.simulator import INTEGRATION

META_KEY = "rada.sweep"
RECORD_GAP_S = 25.0
"""Simulated time between the runs of one recording (a run lasts 20 s)."""


# ---------------------------------------------------------------------------- files
def _schema(spec: SweepSpec):
    import pyarrow as pa
    fields = []
    for c in spec.columns():
        if c in ("sample", "seed", "camera.delay"):
            t = pa.int64()
        elif c == "fallen":
            t = pa.bool_()
        elif c.endswith(".status"):
            t = pa.string()
        else:
            t = pa.float64()
        fields.append(pa.field(c, t))
    return pa.schema(fields)


def write_results(path: str, spec: SweepSpec, rows: list[dict], info: dict) -> None:
    """Write rows and the sweep (``spec`` and ``info``) to ``path`` (.parquet or .csv)."""
    import pyarrow as pa
    schema = _schema(spec)
    rows = sorted(rows, key=lambda r: r["sample"])
    table = pa.table({f.name: pa.array([r[f.name] for r in rows], f.type) for f in schema},
                     schema=schema)
    meta = json.dumps({"spec": spec.to_meta(), **info}, allow_nan=False)
    p = Path(path)
    if p.suffix == ".parquet":
        import pyarrow.parquet as pq
        pq.write_table(table.replace_schema_metadata({META_KEY: meta}), p)
    else:
        import pyarrow.csv as pc
        buf = io.BytesIO()
        pc.write_csv(table, buf)
        p.write_bytes(f"# {META_KEY} {meta}\n".encode() + buf.getvalue())


def read_results(path: str) -> tuple[SweepSpec, list[dict], dict]:
    """(spec, rows, info) of a results file.

    Raises
    ------
    ValueError
        Not a file of ``rada sweep``, or unreadable.
    """
    import pyarrow as pa
    p = Path(path)
    try:
        if p.suffix == ".parquet":
            import pyarrow.parquet as pq
            table = pq.read_table(p)
            raw = (table.schema.metadata or {}).get(META_KEY.encode())
            meta = json.loads(raw) if raw else None
        elif p.suffix == ".csv":
            import pyarrow.csv as pc
            data = p.read_bytes()
            first, _, body = data.partition(b"\n")
            prefix = f"# {META_KEY} ".encode()
            meta = json.loads(first[len(prefix):]) if first.startswith(prefix) else None
            table = None
        else:
            raise ValueError(f"{path}: a sweep's results are .parquet or .csv")
        if meta is None:
            raise ValueError(f"{path} is not a results file of rada sweep (no {META_KEY})")
        spec = SweepSpec.from_meta(meta["spec"])
        if table is None:
            schema = _schema(spec)
            opts = pc.ConvertOptions(column_types={f.name: f.type for f in schema},
                                     strings_can_be_null=False)
            table = pc.read_csv(io.BytesIO(body), convert_options=opts)
    except OSError as e:
        raise ValueError(f"cannot read {path}: {e.strerror or e}") from None
    except (pa.ArrowInvalid, json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path} is not a readable results file of rada sweep: "
                         f"{' '.join(str(e).split())}") from None
    rows = table.to_pylist()
    info = {k: v for k, v in meta.items() if k != "spec"}
    return spec, rows, info


# ---------------------------------------------------------------------------- recordings
def record_runs(path: str, spec: SweepSpec, runs: list[tuple[dict, str, str]]) -> None:
    """Record ``runs`` ((row, axis, title) each) one after the other in one Rerun file, each
    run of the Python-stepped loop (``run_step_test``, as ``rada scenario --record``) starting
    :data:`RECORD_GAP_S` after the previous one; each run's metrics are logged under its title.
    """
    from app.record.writer import install_signal_flush, open_recorder
    from controllers.steptest import run_step_test
    nominal = spec.nominal()
    ctrl = spec.build()  # the sweep's controller: its weights and its preview N
    recorder = open_recorder(path, mode="scenario", params=nominal)
    restore = install_signal_flush(recorder)
    try:
        for i, (row, axis, title) in enumerate(runs):
            robot = robot_of_row(spec, row)
            offset = i * RECORD_GAP_S

            def on_step(sample, refs, offset=offset):
                recorder.log_sample("sim", sample, sample.t + offset, refs)

            r = run_step_test(ctrl, axis, nominal, spec.config, spec.camera_of(robot),
                              robot.seed, on_step=on_step, plant=robot.params)
            recorder.log_metrics(f"{title} at {offset:g} s", r.metrics)
    finally:
        recorder.close()
        restore()


# ---------------------------------------------------------------------------- rada sweep
def add_arguments(sp) -> None:
    """The flags of ``rada sweep``."""
    from controllers import registry
    from rada_model.parameter_sets import PARAM_SETS
    sp.add_argument("--params", choices=PARAM_SETS, default="table-4.5",
                    help="design model and the robots' nominal (default table-4.5)")
    sp.add_argument("--controller", choices=registry.names("scenario"), default="lqg")
    sp.add_argument("--weights", metavar="FILE.toml", type=argtypes.input_file("weights file"),
                    help="LQG weights or PID gains file")
    sp.add_argument("--uncertainty", metavar="FILE.toml",
                    type=argtypes.input_file("uncertainty file"),
                    help="the robot's uncertainty (default static/uncertainty/thesis.toml)")
    sp.add_argument("--samples", type=argtypes.at_most(
                        argtypes.positive_int, MAX_SAMPLES, "robots of one sweep; split a "
                        "larger study by --seed"), default=1000, metavar="N",
                    help=f"robots to draw (default 1000, at most {MAX_SAMPLES:,})")
    sp.add_argument("--seed", type=argtypes.seed, default=0, metavar="S")
    sp.add_argument("--axis", choices=(*AXES, "both"), default="both")
    sp.add_argument("--scheduler", metavar="ADDRESS",
                    help="run on a Dask cluster, e.g. tcp://10.0.0.5:8786 (default: in process)")
    sp.add_argument("--chunk", type=argtypes.positive_int, metavar="N",
                    help="robots per chunk (default 50 in process, 100 a Dask task)")
    sp.add_argument("--out", metavar="FILE.parquet|FILE.csv",
                    type=argtypes.output_file("results file"), help="write every robot's row")
    sp.add_argument("--record", metavar="FILE.rrd", type=argtypes.RecordArg(),
                    help="record the worst five runs")
    sp.add_argument("--integrator", choices=tuple(INTEGRATION), default="ssprk43",
                    help="the plant's integration: ssprk43, SSPRK(4,3) at one 10 ms step "
                         "(default, as the console's Monte Carlo; half the work of rk4), or "
                         "rk4, RK4 at 2 x 5 ms as rada scenario (a results file keeps it, and "
                         "rada scenario --replay follows it)")
    sp.add_argument("--json", action="store_true")
    from app.experiment_args import add_preview_argument
    from app.plants import add_camera_link_arguments
    add_camera_link_arguments(sp)
    add_preview_argument(sp)


def files(args):
    """The files ``rada sweep`` reads without a flag naming them (``app.argtypes.check_files``):
    the default uncertainty file and the controller's preset weights, which no output may
    overwrite."""
    return default_inputs([] if args.weights else [args.controller],
                          uncertainty=not args.uncertainty), []


def default_inputs(controllers, uncertainty: bool) -> list:
    """``app.filecheck.Named`` of the default files a study reads: the preset weights each of
    ``controllers`` is designed from (``controllers.registry.presets``) and, with
    ``uncertainty``, the default uncertainty file."""
    from app.filecheck import Named
    from controllers.registry import presets
    from controllers.uncertainty import default_file
    from controllers.weights import preset_file
    out = [Named("--weights (default)", str(preset_file(p)), "preset weights")
           for p in dict.fromkeys(p for c in controllers for p in presets(c))]
    if uncertainty:
        out.append(Named("--uncertainty (default)", str(default_file()), "uncertainty file"))
    return out


MAX_SAMPLES = 1_000_000
"""The most robots one sweep draws: every robot's row is kept in memory until the end (a
larger study is several sweeps, by ``--seed``)."""


def spec_from_args(args) -> SweepSpec:
    """The sweep ``args`` ask for (files read and checked)."""
    from controllers.uncertainty import Uncertainty
    from controllers.weights import read_toml
    from rada_model.parameter_sets import parameter_set
    nominal = parameter_set(args.params)
    unc = Uncertainty.load(args.uncertainty, nominal)
    weights = read_toml(args.weights) if args.weights else None
    axes = AXES if args.axis == "both" else (args.axis,)
    return SweepSpec(uncertainty=unc, controller=args.controller, weights=weights,
                     params=args.params, seed=args.seed, axes=axes,
                     config=INTEGRATION[args.integrator],
                     camera_loss=getattr(args, "camera_loss", None) or 0.0,
                     camera_burst=getattr(args, "camera_burst", None),
                     preview=args.preview).validate()


def run(args) -> int:
    """``rada sweep``."""
    from app.studies import engine as eng
    for flag, value, suffixes in (("--out", args.out, (".parquet", ".csv")),
                                  ("--record", args.record, (".rrd",))):
        if value and Path(value).suffix not in suffixes:
            raise ValueError(f"{flag} must name a {' or '.join(suffixes)} file, got {value}")
    if args.record:
        from app.record.writer import check_recording_path
        check_recording_path(args.record)
    engine = eng.engine_for(args.scheduler)  # an unreachable scheduler fails first, fast
    try:
        spec = spec_from_args(args)
    except BaseException:
        engine.close()
        raise
    try:
        size = args.chunk or (eng.DASK_CHUNK if args.scheduler else eng.LOCAL_CHUNK)
        run = eng.run_chunks(engine, spec, chunks(args.samples, size))
    finally:
        engine.close()
    rows = sorted((r for part in run.results for r in part), key=lambda r: r["sample"])
    summary = summarize(spec, rows)
    summary["seconds"] = run.seconds
    summary["engine"] = engine.name
    summary["complete"] = run.complete
    summary["integrator"] = spec.config.integrator
    if args.out:
        write_results(args.out, spec, rows, {"samples_requested": args.samples,
                                             "complete": run.complete,
                                             "seconds": run.seconds, "engine": engine.name})
    if args.record and rows:
        by_sample = {r["sample"]: r for r in rows}
        runs = [(by_sample[w["sample"]], w["axis"],
                 f"worst {i + 1} robot {w['sample']} {w['axis']}")
                for i, w in enumerate(summary["worst"])]
        record_runs(args.record, spec, runs)
    if args.json:
        print(json.dumps(summary, allow_nan=False))
    else:
        print(sweep_text(spec, summary, args))
    if run.error:
        print(f"rada: error: the sweep stopped after {run.done} of {run.total} robots: "
              f"{run.error}", file=sys.stderr)
        return 1
    return 130 if run.interrupted else 0


def _fmt(v, unit: str = "") -> str:
    if v is None:
        return "never"
    return f"{v:.2f}" if unit == "deg" else f"{v:.3f}" if unit in ("s", "") else f"{v:.4f}"


def sweep_text(spec: SweepSpec, s: dict, args=None) -> str:
    """The readable summary of ``rada sweep``."""
    axes_txt = " and ".join(spec.axes)
    head = (f"RADA sweep: {spec.controller} (designed on {spec.params}) on {s['samples']} robots "
            f"of {spec.uncertainty.source}, seed {spec.seed}, step test on {axes_txt} "
            f"({spec.config.describe()}); "
            f"{s['engine']}, {s['seconds']:.1f} s"
            + ("" if s["complete"] else " (interrupted: the robots finished so far)"))
    if not s["samples"]:
        return head + "\n\nno robot finished"
    falls = ", ".join(f"{a} {n}" for a, n in s["falls"].items())
    lines = [head, "", f"success rate (no fall): {100 * s['success_rate']:.1f} % "
                       f"(falls: {falls})"]
    for a in spec.axes:
        lines += ["", f"  axis {a:<15}{'p5':>9}{'p50':>9}{'p95':>9}  unit  most sensitive to "
                      f"(Spearman's rho)"]
        for m in METRIC_KEYS:
            p, u = s["percentiles"][a][m], METRIC_UNITS[m]
            sens = ", ".join(f"{n} {rho:+.2f}" for n, rho in s["sensitivity"][a][m][:3])
            lines.append(f"  {m:<20}{_fmt(p['p5'], u):>9}{_fmt(p['p50'], u):>9}"
                         f"{_fmt(p['p95'], u):>9}  {u:<5} {sens}")
    out = getattr(args, "out", None)
    lines += ["", "worst runs" + (f" (replay: rada scenario --replay {out}:K)" if out else
                                  " (--out FILE.parquet keeps them for a replay)")]
    for w in s["worst"]:
        m = w["metrics"]
        what = (f"{w['status']}" if w["status"] != "ok" else
                ", ".join(f"{k} {_fmt(m[k], METRIC_UNITS[k])}" for k in
                          ("rise_s", "peak_accel_deg", "reject_accel_s", "reject_stop_s")))
        lines.append(f"  robot {w['sample']:<6} axis {w['axis']}  seed {w['seed']:<20} {what}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- replay
def parse_replay(text: str) -> tuple[str, int]:
    """``FILE:K`` as (file, K)."""
    path, sep, k = text.rpartition(":")
    if not sep or not path:
        raise ValueError(f"--replay takes FILE.parquet:K (a results file and a robot), got "
                         f"{text!r}")
    try:
        return path, int(k)
    except ValueError:
        raise ValueError(f"--replay: robot {k!r} is not a whole number") from None


def replay(args) -> int:
    """``rada scenario --replay FILE:K``: robot K again, its metrics against the file's."""
    path, k = parse_replay(args.replay)
    spec, rows, _ = read_results(path)
    row = next((r for r in rows if r["sample"] == k), None)
    if row is None:
        have = sorted(r["sample"] for r in rows)
        span = f"{have[0]}..{have[-1]}" if have else "none"
        raise ValueError(f"robot {k} is not in {path} (robots {span})")
    robot = robot_of_row(spec, row)
    again = measure_chunk(spec, simulate_robots(spec, [robot], spec.build()))[0]
    cols = [c for c in spec.columns() if c.split(".", 1)[0] in spec.axes]
    identical = all(_same(again[c], row[c]) for c in cols)
    if getattr(args, "record", None):
        record_runs(args.record, spec, [(row, a, f"robot {k} {a}") for a in spec.axes])
    obj = {"sample": k, "seed": robot.seed, "file": path, "controller": spec.controller,
           "integrator": spec.config.integrator,
           "values": robot.values, "identical": identical,
           "axes": {a: {"status": again[f"{a}.status"],
                        "metrics": {m: again[f"{a}.{m}"] for m in METRIC_KEYS}}
                    for a in spec.axes}}
    if args.json:
        print(json.dumps(obj, allow_nan=False))
    else:
        print(replay_text(obj, row, spec))
    fell = any(again[f"{a}.status"] != "ok" for a in spec.axes)
    return 0 if identical and not fell else 1


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b


def replay_text(obj: dict, row: dict, spec: SweepSpec) -> str:
    vals = ", ".join(f"{n} = {v:.6g}" for n, v in obj["values"].items())
    lines = [f"RADA replay: robot {obj['sample']} of {obj['file']} (seed {obj['seed']}), "
             f"{spec.controller} designed on {spec.params}, {spec.config.describe()}",
             f"  {vals}"]
    for a, res in obj["axes"].items():
        lines += ["", f"  axis {a}: run {res['status']}",
                  f"  {'metric':<18}{'replayed':>11}{'in the file':>13}  unit"]
        for m in METRIC_KEYS:
            u = METRIC_UNITS[m]
            lines.append(f"  {m:<18}{_fmt(res['metrics'][m], u):>11}"
                         f"{_fmt(row[f'{a}.{m}'], u):>13}  {u}")
    lines += ["", "identical to the sweep's row, bit for bit" if obj["identical"] else
              "NOT identical to the sweep's row (a different machine or version?)"]
    return "\n".join(lines)


__all__ = ["add_arguments", "default_inputs", "files", "parse_replay", "read_results",
           "record_runs", "replay", "run", "spec_from_args", "sweep_text", "write_results"]
