"""``rada study preview`` and ``rada study camera-loss``: the two experiments chapter 8.1 proposes,
as sweeps on the compiled batch (``controllers.montecarlo``; in this process or on a Dask
cluster with ``--scheduler``), each a table and a figure (``--out DIR``: ``NAME.csv``,
``NAME.png``).

* ``preview``: ``lqg-preview`` against its preview N (``--max``, default 0..20 periods) and
  ``lqg-split`` beside it: the step test on the ideal plant (Table 4.5, the design model) per
  axis (peak angles accelerating and stopping, rejection and rise times), and the falls over
  ``--samples`` robots of the uncertainty file.
* ``camera-loss``: every scenario controller against the camera's loss rate (``--losses``,
  independent losses) and, at ``--burst-loss``, against the mean burst length (``--bursts``):
  the ideal plant's metrics and the share of the uncertainty file's robots that fall; the loss
  where each controller starts to fall is the first loss at which any robot falls.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

from app import argtypes

AXES = ("x", "y")
SHOWN = ("peak_accel_deg", "peak_stop_deg", "reject_accel_s", "reject_stop_s", "rise_s")


def add_arguments(sp) -> None:
    """The flags of ``rada study``."""
    from app.plants import loss_arg
    from rada_model.parameter_sets import PARAM_SETS
    sp.add_argument("study", choices=("preview", "camera-loss"))
    sp.add_argument("--params", choices=PARAM_SETS, default="table-4.5")
    sp.add_argument("--uncertainty", metavar="FILE.toml",
                    type=argtypes.input_file("uncertainty file"),
                    help="the robots (default static/uncertainty/thesis.toml)")
    sp.add_argument("--samples", type=_count, default=20, metavar="K",
                    help="robots of the uncertainty file per point, for the falls (default 20;"
                         " 0: the ideal plant only)")
    sp.add_argument("--seed", type=argtypes.seed, default=0, metavar="S")
    sp.add_argument("--max", type=_max_preview, default=20, metavar="N",
                    help="preview: N = 0 .. this (default 20)")
    sp.add_argument("--losses", type=_fractions, default=(0.0, 0.1, 0.2, 0.3, 0.4, 0.5),
                    metavar="P,P,...", help="camera-loss: the loss rates (default 0,0.1,...,0.5)")
    sp.add_argument("--bursts", type=_bursts, default=(1.0, 2.0, 5.0, 10.0), metavar="L,L,...",
                    help="camera-loss: the mean burst lengths (default 1,2,5,10)")
    sp.add_argument("--burst-loss", type=loss_arg, default=0.2, metavar="P",
                    help="camera-loss: the loss rate of the burst sweep (default 0.2)")
    sp.add_argument("--scheduler", metavar="ADDRESS", help="a Dask scheduler (default: here)")
    sp.add_argument("--out", metavar="DIR", help="write the table (.csv) and the figure (.png)")
    sp.add_argument("--json", action="store_true")


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 0, got {text!r}")
    return v


def _max_preview(text: str) -> int:
    from controllers.preview import MAX_PREVIEW
    v = _count(text)
    if v > MAX_PREVIEW:
        raise argparse.ArgumentTypeError(f"the preview must be in 0..{MAX_PREVIEW} (the step "
                                         f"test's time before its step), got {v}")
    return v


def _fractions(text: str) -> tuple[float, ...]:
    """``--losses``: loss rates, each as ``--camera-loss`` takes it, in increasing order (the
    first that fells a robot is the one reported)."""
    from app.plants import loss_arg
    return tuple(sorted(loss_arg(t) for t in text.split(",")))


def _bursts(text: str) -> tuple[float, ...]:
    """``--bursts``: mean burst lengths, each as ``--camera-burst`` takes it."""
    from app.plants import burst_arg
    return tuple(burst_arg(t) for t in text.split(","))


def files(args):
    """The files ``rada study`` reads without a flag naming them and those it writes
    (``app.argtypes.check_files``): the preset weights of its controllers and the default
    uncertainty file are inputs ``--out DIR``'s table and figure may not overwrite."""
    from app.filecheck import Named
    from app.studies.sweep import default_inputs
    from controllers import registry
    ctrls = (("lqg-preview", "lqg-split") if args.study == "preview"
             else registry.names("scenario"))
    outputs = []
    if args.out and Path(args.out).is_dir():  # a folder not there yet holds no input
        name = args.study.replace("-", "_")
        outputs = [Named("--out", str(Path(args.out) / f"{name}{ext}"), what)
                   for ext, what in ((".csv", "table"), (".png", "figure"))]
    return default_inputs(ctrls, uncertainty=not args.uncertainty), outputs


# ---------------------------------------------------------------------------- one point
class StudyStopped(Exception):
    """A point's robots did not all finish (a chunk failed for good on a cluster): the study
    stops, writes nothing, and says so in one line (exit 1)."""


def _point(spec, engine, samples: int) -> dict:
    """The ideal plant's metrics per axis, and the falls over ``samples`` robots."""
    from app.studies import engine as eng
    from controllers.montecarlo import chunks, measure, simulate_robots
    from controllers.uncertainty import Robot
    from rada_model.simulator import CameraConfig
    nominal = spec.nominal()
    ideal = Robot(index=0, seed=spec.seed, values={}, params=nominal, camera=CameraConfig())
    row = measure(spec, simulate_robots(spec, [ideal], spec.build()))[0]
    out = {f"{a}.{m}": row[f"{a}.{m}"] for a in spec.axes for m in SHOWN}
    out.update({f"{a}.status": row[f"{a}.status"] for a in spec.axes})
    falls = 0
    if samples:
        run = eng.run_chunks(engine, spec, chunks(samples, eng.LOCAL_CHUNK), progress=False)
        if run.interrupted:  # Ctrl-C stops the study, not only this point
            raise KeyboardInterrupt
        if not run.complete:  # a chunk lost for good: this point's falls would be short
            raise StudyStopped(f"the study stopped at a point after {run.done} of "
                               f"{run.total} robots: {run.error or 'robots missing'}")
        rows = [r for part in run.results for r in part]
        falls = sum(r["fallen"] for r in rows)
        out["robots"] = len(rows)
    else:
        out["robots"] = 0
    out["falls"] = falls
    return out


def _spec(args, controller: str, **kw):
    from controllers.montecarlo import SweepSpec
    from controllers.uncertainty import Uncertainty
    from rada_model.parameter_sets import parameter_set
    unc = Uncertainty.load(args.uncertainty, parameter_set(args.params))
    return SweepSpec(uncertainty=unc, controller=controller, params=args.params,
                     seed=args.seed, axes=AXES, **kw).validate()


def preview_study(args, engine) -> list[dict]:
    rows = []
    for n in range(args.max + 1):
        rows.append({"controller": "lqg-preview", "N": n,
                     **_point(_spec(args, "lqg-preview", preview=n), engine, args.samples)})
    rows.append({"controller": "lqg-split", "N": None,
                 **_point(_spec(args, "lqg-split"), engine, args.samples)})
    return rows


def camera_loss_study(args, engine) -> list[dict]:
    from controllers import registry
    rows = []
    for c in registry.names("scenario"):
        for p in args.losses:
            rows.append({"controller": c, "sweep": "loss", "loss": p, "burst": None,
                         **_point(_spec(args, c, camera_loss=p), engine, args.samples)})
        for b in args.bursts:
            rows.append({"controller": c, "sweep": "burst", "loss": args.burst_loss, "burst": b,
                         **_point(_spec(args, c, camera_loss=args.burst_loss, camera_burst=b),
                                  engine, args.samples)})
    return rows


def falls_from(rows: list[dict]) -> dict:
    """Per controller, the first loss rate (independent losses) at which a robot falls (or the
    ideal plant's run ends early on an axis: fallen or diverged, any status but "ok")."""
    out = {}
    for r in rows:
        if r.get("sweep") == "loss":
            c = r["controller"]
            if c not in out:
                out[c] = None
            if out[c] is None and (r["falls"] or any(r[f"{a}.status"] != "ok" for a in AXES
                                                     if f"{a}.status" in r)):
                out[c] = r["loss"]
    return out


# ---------------------------------------------------------------------------- output
def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.3f}"
    return str(v)


def table_text(rows: list[dict], keys: list[str]) -> str:
    head = "  ".join(f"{k:>16}" for k in keys)
    lines = [head]
    for r in rows:
        lines.append("  ".join(f"{_fmt(r.get(k)):>16}" for k in keys))
    return "\n".join(lines)


def _columns(study: str) -> list[str]:
    lead = ["controller", "N"] if study == "preview" else ["controller", "sweep", "loss",
                                                           "burst"]
    return lead + [f"{a}.{m}" for a in AXES for m in SHOWN] + ["robots", "falls"]


def write_csv(path: Path, rows: list[dict], keys: list[str]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys)
        for r in rows:
            w.writerow(["" if r.get(k) is None else r.get(k) for k in keys])


def figure(path: Path, study: str, rows: list[dict]) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    if study == "preview":
        prev = [r for r in rows if r["controller"] == "lqg-preview"]
        split = next(r for r in rows if r["controller"] == "lqg-split")
        N = [r["N"] for r in prev]
        fig, axs = plt.subplots(1, 3, figsize=(13, 3.8))
        for ax, ms, unit in ((axs[0], ("peak_accel_deg", "peak_stop_deg"), "peak angle [deg]"),
                             (axs[1], ("reject_accel_s", "reject_stop_s"), "rejection [s]"),
                             (axs[2], ("rise_s",), "rise time [s]")):
            for a in AXES:
                for m in ms:
                    line, = ax.plot(N, [r[f"{a}.{m}"] if r[f"{a}.{m}"] is not None
                                        else float("nan") for r in prev], marker=".",
                                    label=f"{a} {m.split('_')[1] if '_' in m else m}")
                    if split[f"{a}.{m}"] is not None:
                        ax.axhline(split[f"{a}.{m}"], color=line.get_color(), ls=":", lw=1)
            ax.set_xlabel("preview N [periods of 10 ms]")
            ax.set_ylabel(unit)
            ax.legend(fontsize=7)
        fig.suptitle("lqg-preview on the ideal plant (dotted: lqg-split)")
    else:
        ctrls = list(dict.fromkeys(r["controller"] for r in rows))
        fig, axs = plt.subplots(1, 3, figsize=(13, 3.8))
        for c in ctrls:
            lr = [r for r in rows if r["controller"] == c and r["sweep"] == "loss"]
            br = [r for r in rows if r["controller"] == c and r["sweep"] == "burst"]
            x = [100 * r["loss"] for r in lr]
            axs[0].plot(x, [_worst_peak(r) for r in lr], marker=".", label=c)
            axs[1].plot(x, [100 * r["falls"] / r["robots"] if r["robots"] else float("nan")
                            for r in lr], marker=".", label=c)
            axs[2].plot([r["burst"] for r in br], [_worst_peak(r) for r in br], marker=".",
                        label=c)
        axs[0].set(xlabel="camera loss [%] (independent)", ylabel="largest peak angle [deg]")
        axs[1].set(xlabel="camera loss [%] (independent)", ylabel="robots fallen [%]")
        axs[2].set(xlabel="mean burst length [periods]", ylabel="largest peak angle [deg]",
                   xscale="log")
        for ax in axs:
            ax.legend(fontsize=7)
        fig.suptitle("the step test over a lossy camera link (ideal plant; falls over the "
                     "uncertainty file's robots)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _worst_peak(r: dict) -> float:
    v = [r[f"{a}.{m}"] for a in AXES for m in ("peak_accel_deg", "peak_stop_deg")]
    return float("nan") if any(x is None for x in v) else max(v)


def run(args) -> int:
    """``rada study``."""
    from app.studies import engine as eng
    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and not out.is_dir():
        raise ValueError(f"--out must name a directory, got the file {out}")
    if out is not None:  # before the work: a folder it cannot write is one line, now
        from app.filecheck import check_output
        base = out
        while not base.exists() and base != base.parent:
            base = base.parent  # the folder --out will be made in
        check_output(str(base / ".rada-study"), f"--out {out}:")
    if args.study == "camera-loss":  # every burst with the burst loss, before any work
        from rada_model.camera_link import check_link
        for b in args.bursts:
            try:
                check_link(args.burst_loss, b)
            except ValueError as e:
                raise ValueError(f"--burst-loss {args.burst_loss:g} --bursts {b:g}: {e}") from None
    engine = eng.engine_for(args.scheduler)
    try:
        rows = (preview_study if args.study == "preview" else camera_loss_study)(args, engine)
    except KeyboardInterrupt:
        print(f"rada study {args.study}: interrupted; nothing written", file=sys.stderr)
        return 130
    except StudyStopped as e:
        print(f"rada: error: {e}; nothing written", file=sys.stderr)
        return 1
    finally:
        engine.close()
    keys = _columns(args.study)
    name = args.study.replace("-", "_")
    result = {"study": args.study, "rows": rows}
    if args.study == "camera-loss":
        result["first_fall_loss"] = falls_from(rows)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_csv(out / f"{name}.csv", rows, keys)
        figure(out / f"{name}.png", args.study, rows)
    if args.json:
        print(json.dumps(result, allow_nan=False, default=str))
    else:
        print(f"RADA study {args.study}: {args.samples} robots per point of "
              f"{args.uncertainty or 'static/uncertainty/thesis.toml'}, seed {args.seed}")
        print(table_text(rows, keys))
        if args.study == "camera-loss":
            print("\nfirst loss at which a robot falls: " + ", ".join(
                f"{c} {'none' if p is None else f'{100 * p:g} %'}"
                for c, p in result["first_fall_loss"].items()))
        if out is not None:
            print(f"\nwrote {out / (name + '.csv')} and {out / (name + '.png')}")
    return 0


__all__ = ["StudyStopped", "add_arguments", "camera_loss_study", "falls_from", "files",
           "preview_study", "run"]
