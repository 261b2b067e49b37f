"""Monte Carlo over the robot's uncertainty: the thesis's step test on N robots, and its summary.

A sweep (:class:`SweepSpec`) is one controller, designed on the nominal model as on the robot
(``registry.build(..., role="scenario")``, Table 4.5 by default), flying N robots drawn from an
uncertainty (``controllers.uncertainty``) through the step test of each axis (``StepScript``).
Robot ``k`` runs as rollout of the compiled batch (``rollout_batch``: its plant, camera delay,
camera noise stream 0 of its own seed, each axis's references) and its metrics are the ones
``run_step_test`` computes (``StepScript.metrics``). Every robot depends only on (spec, k), so
any split of ``range(N)`` into chunks, run in this process or on a cluster, gives the same rows
bit for bit (:func:`run_samples`).

A run that falls (or diverges) has no metrics; its row says when it fell. :func:`summarize`
gives the success rate, percentiles, sensitivities (Spearman's rank correlation, as MATLAB's
Sensitivity Analyzer ranks) and the worst runs.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from controllers import registry
from controllers.closed_loop import BatchRollout, rollout_batch
from controllers.metrics import METRIC_KEYS
from controllers.steptest import AXES, StepScript
from controllers.uncertainty import Robot, Uncertainty, robot_from_values
from rada_model.parameter_sets import parameter_set
from rada_model.parameters import Params
from rada_model.simulator import SimConfig

WORST_N = 5


@dataclass(frozen=True)
class SweepSpec:
    """What a sweep runs (everything a chunk on another machine needs; picklable).

    Attributes
    ----------
    uncertainty : Uncertainty
    controller : str
        A registry name with the ``scenario`` role.
    weights : dict, optional
        LQG weights or PID gains (``--weights``), default the thesis's.
    params : str
        The design model's parameter set (``--params``), also the robots' nominal.
    seed : int
        The sweep's seed: robot ``k`` has seed ``sample_seed(seed, k)``.
    axes : tuple of str
        The step test's axes.
    config : SimConfig
        The plant's integration: by default ``rada scenario``'s; ``rada sweep`` and the
        console's Monte Carlo take ``rada_model.simulator.BATCH_CONFIG``.
    camera_loss, camera_burst : float, float or None
        Every robot's camera link (``rada_model.camera_link``): loss rate and mean burst
        length (``None``: independent losses); the losses are the robot's seed's, stream 0.
    preview : int
        ``lqg-preview``'s preview [periods] (the other controllers ignore it).
    """

    uncertainty: Uncertainty
    controller: str = "lqg"
    weights: dict | None = None
    params: str = "table-4.5"
    seed: int = 0
    axes: tuple[str, ...] = AXES
    config: SimConfig = SimConfig()
    camera_loss: float = 0.0
    camera_burst: float | None = None
    preview: int = registry.DEFAULT_PREVIEW

    def validate(self) -> SweepSpec:
        registry.info(self.controller, "scenario")
        if not self.axes or any(a not in AXES for a in self.axes):
            raise ValueError(f"axes must be among {', '.join(AXES)}, got {self.axes!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        self.config.validate()
        from rada_model.camera_link import check_link
        check_link(self.camera_loss, self.camera_burst)
        self.build()  # a refused design fails here, before any chunk runs
        return self

    def nominal(self) -> Params:
        return parameter_set(self.params)

    def build(self):
        """The runtime controller, designed on the nominal model."""
        return registry.build(self.controller, self.nominal(), self.weights, role="scenario",
                              preview=self.preview)

    def camera_of(self, robot: Robot):
        """The camera robot ``robot`` flies with: its own, on the sweep's camera link."""
        if not self.camera_loss and self.camera_burst is None:
            return robot.camera
        return dataclasses.replace(robot.camera, loss=self.camera_loss, burst=self.camera_burst)

    def robot(self, k: int) -> Robot:
        return self.uncertainty.robot(self.nominal(), self.seed, k)

    def columns(self) -> list[str]:
        """The columns of a row, in order."""
        cols = ["sample", "seed", "fallen", *self.uncertainty.names]
        for a in self.axes:
            cols += [f"{a}.status", f"{a}.fall_s", *(f"{a}.{m}" for m in METRIC_KEYS)]
        return cols

    def to_meta(self) -> dict:
        """The spec as plain data (stored with the results, read by :meth:`from_meta`)."""
        c = self.config
        return {"controller": self.controller, "weights": self.weights, "params": self.params,
                "seed": self.seed, "axes": list(self.axes),
                "uncertainty": self.uncertainty.text, "uncertainty_source":
                    self.uncertainty.source,
                "config": {"dt": c.dt, "substeps": c.substeps, "integrator": c.integrator,
                           "fall_limit": c.fall_limit},
                "camera_link": {"loss": self.camera_loss, "burst": self.camera_burst},
                "preview": self.preview}

    @classmethod
    def from_meta(cls, meta: dict) -> SweepSpec:
        nominal = parameter_set(meta["params"])
        unc = Uncertainty.from_text(meta["uncertainty"], meta.get("uncertainty_source",
                                                                  "<sweep file>"), nominal)
        return cls(uncertainty=unc, controller=meta["controller"], weights=meta["weights"],
                   params=meta["params"], seed=int(meta["seed"]), axes=tuple(meta["axes"]),
                   config=SimConfig(**meta["config"]),
                   camera_loss=float(meta.get("camera_link", {}).get("loss", 0.0)),
                   camera_burst=meta.get("camera_link", {}).get("burst"),
                   preview=int(meta.get("preview", registry.DEFAULT_PREVIEW)))


@dataclass
class SimChunk:
    """The simulated half of a chunk: its robots and their batch (axis-major per robot)."""

    indices: list[int]
    robots: list[Robot]
    batch: BatchRollout


def simulate(spec: SweepSpec, indices, controller=None) -> SimChunk:
    """Run robots ``indices`` of the sweep through the step test of every axis, in one batch.

    ``controller`` is ``spec.build()`` when the caller has it already.
    """
    indices = [int(k) for k in indices]
    ctrl = spec.build() if controller is None else controller
    robots = [spec.robot(k) for k in indices]
    return simulate_robots(spec, robots, ctrl, indices)


def simulate_robots(spec: SweepSpec, robots: list[Robot], controller, indices=None) -> SimChunk:
    """:func:`simulate` for robots given (a replay, the console's own draws)."""
    scripts = [StepScript(a, spec.config.dt) for a in spec.axes]
    refs = [s.references() for s in scripts]
    plants, cams, seeds, which = [], [], [], []
    for rb in robots:
        for j in range(len(refs)):
            plants.append(rb.params)
            cams.append(spec.camera_of(rb))
            seeds.append(rb.seed)
            which.append(j)
    batch = rollout_batch(plants, controller, np.stack(refs), config=spec.config, camera=cams,
                          seed=seeds, streams=[0] * len(plants), ref_index=which)
    return SimChunk(list(indices if indices is not None else [rb.index for rb in robots]),
                    robots, batch)


def measure(spec: SweepSpec, chunk: SimChunk) -> list[dict]:
    """The rows of a simulated chunk: each robot's draws, and per axis its status, fall time and
    metrics (``StepScript.metrics``, as ``run_step_test``, computed for the chunk's runs of
    each axis at once: ``StepScript.metrics_batch``)."""
    scripts = [StepScript(a, spec.config.dt) for a in spec.axes]
    b = chunk.batch
    n_ax = len(scripts)
    metrics: dict[int, dict] = {}
    for j, sc in enumerate(scripts):
        ok = [i * n_ax + j for i in range(len(chunk.robots)) if b.status[i * n_ax + j] == "ok"]
        if ok:
            metrics.update(zip(ok, sc.metrics_batch(b.t, b.y[ok], b.periods[ok]), strict=True))
    rows = []
    for i, rb in enumerate(chunk.robots):
        row = {"sample": rb.index, "seed": rb.seed, "fallen": False, **rb.values}
        for j, sc in enumerate(scripts):
            r = i * n_ax + j
            k = int(b.periods[r])
            status = b.status[r]
            row[f"{sc.axis}.status"] = status
            row[f"{sc.axis}.fall_s"] = None if status == "ok" else k * spec.config.dt
            m = metrics.get(r) or dict.fromkeys(METRIC_KEYS)
            row["fallen"] = row["fallen"] or status != "ok"
            for key in METRIC_KEYS:
                row[f"{sc.axis}.{key}"] = m[key]
        rows.append(row)
    return rows


def run_samples(spec: SweepSpec, indices) -> list[dict]:
    """The rows of robots ``indices`` (the unit of work of every engine)."""
    return measure(spec, simulate(spec, indices))


def robot_of_row(spec: SweepSpec, row: dict) -> Robot:
    """The robot a row describes (a replay)."""
    values = {n: row[n] for n in spec.uncertainty.names}
    return robot_from_values(spec.nominal(), row["sample"], row["seed"], values)


def chunks(n: int, size: int) -> list[range]:
    """``range(n)`` in chunks of ``size``."""
    if size < 1:
        raise ValueError(f"chunk size must be a positive integer, got {size!r}")
    return [range(a, min(a + size, n)) for a in range(0, n, size)]


# ---------------------------------------------------------------------------- summary
def _finite(vals) -> np.ndarray:
    return np.array([v for v in vals if v is not None and math.isfinite(v)], dtype=float)


def percentiles(rows: list[dict], axes) -> dict:
    """{axis: {metric: {p5, p50, p95}}} over the runs that have the metric (None if none)."""
    out = {}
    for a in axes:
        out[a] = {}
        for m in METRIC_KEYS:
            v = _finite(r[f"{a}.{m}"] for r in rows)
            if v.size:
                p = np.percentile(v, [5.0, 50.0, 95.0])
                out[a][m] = {"p5": float(p[0]), "p50": float(p[1]), "p95": float(p[2])}
            else:
                out[a][m] = {"p5": None, "p50": None, "p95": None}
    return out


def ranks(x: np.ndarray) -> np.ndarray:
    """The average ranks of ``x`` (1 to n, a tie sharing the mean of its ranks), as
    ``scipy.stats.rankdata(x)`` gives them for finite values (tested equal): the summary's only
    use of scipy.stats, whose import is a large share of a fresh ``rada sweep``
    (``docs/measurements.md``)."""
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    return ((ends - counts + 1 + ends) / 2.0)[inverse]


def _column(rows: list[dict], key: str) -> np.ndarray:
    """``key`` of every row as floats, NaN for ``None``."""
    return np.array([math.nan if r[key] is None else r[key] for r in rows], dtype=float)


def sensitivity(rows: list[dict], axes, names) -> dict:
    """{axis: {metric: [[name, rho], ...]}}: Spearman's rank correlation of each quantity that
    spreads with each metric, largest |rho| first (module docstring). Each column is read out
    of the rows once (the arrays of the runs that have a metric are those a loop over the rows
    would build)."""
    cols = {n: np.array([float(r[n]) for r in rows]) for n in names}
    out = {}
    for a in axes:
        out[a] = {}
        for m in METRIC_KEYS:
            key = f"{a}.{m}"
            have = np.array([r[key] is not None for r in rows], dtype=bool)
            ranking = []
            if int(have.sum()) >= 3:
                y = ranks(_column(rows, key)[have])
                for n in names:
                    x = ranks(cols[n][have])
                    if np.ptp(x) > 0 and np.ptp(y) > 0:
                        rho = float(np.corrcoef(x, y)[0, 1])
                        ranking.append([n, rho])
            ranking.sort(key=lambda e: (-abs(e[1]), e[0]))
            out[a][m] = ranking
    return out


def worst(rows: list[dict], axes, n: int = WORST_N) -> list[dict]:
    """The ``n`` worst runs (module docstring): [{sample, seed, axis, status, score, metrics}].
    The percentile ranks of all runs at once: the same floats, summed over the metrics in
    their order and divided by their count, as ``numpy.mean`` of each run's seven."""
    runs = []
    for a in axes:
        ok = np.array([r[f"{a}.status"] == "ok" for r in rows], dtype=bool)
        total = np.zeros(len(rows))
        for m in METRIC_KEYS:
            v = _column(rows, f"{a}.{m}")
            s = np.sort(v[ok & np.isfinite(v)])
            rank = (np.ones(len(rows)) if s.size == 0 else
                    np.where(np.isnan(v), 1.0,
                             np.searchsorted(s, v, side="right").astype(float) / s.size))
            total = total + rank
        score = total / len(METRIC_KEYS)
        for i, r in enumerate(rows):
            if ok[i]:
                runs.append((float(score[i]), r, a))
            else:
                runs.append((2.0 + 1.0 / (1.0 + float(r[f"{a}.fall_s"])), r, a))  # earlier
                # falls worse
    runs.sort(key=lambda e: (-e[0], e[1]["sample"], e[2]))
    return [{"sample": int(r["sample"]), "seed": int(r["seed"]), "axis": a,
             "status": r[f"{a}.status"], "score": score,
             "metrics": {m: r[f"{a}.{m}"] for m in METRIC_KEYS}} for score, r, a in runs[:n]]


def summarize(spec: SweepSpec, rows: list[dict], worst_n: int = WORST_N) -> dict:
    """The summary of a sweep's rows (module docstring); ``seconds`` is the caller's.

    Notes
    -----
    The summary's keys:

    * ``success_rate``: robots that fell on no axis, over robots;
    * ``percentiles``: p5, p50, p95 of each metric per axis over the runs that have it (linear
      interpolation, ``numpy.percentile``);
    * ``sensitivity``: per axis and metric, the parameters ranked by Spearman's rank correlation of
      parameter and metric over the runs (the "correlation" ranking of MATLAB's Sensitivity
      Analyzer, robust to monotonic non-linearity): ``[[name, rho], ...]``, largest ``|rho|`` first;
      only quantities that spread (a ``same_as`` parameter shares its parameter's rank);
    * ``worst``: the runs with the worst scores: falls first (earliest first), then the mean, over
      the seven metrics, of the run's percentile rank among its axis's runs (a metric never met
      counts as the worst); every metric is better smaller.
    """
    rows = sorted(rows, key=lambda r: r["sample"])
    n = len(rows)
    return {
        "samples": n,
        "success_rate": (sum(not r["fallen"] for r in rows) / n) if n else None,
        "falls": {a: sum(r[f"{a}.status"] != "ok" for r in rows) for a in spec.axes},
        "percentiles": percentiles(rows, spec.axes),
        "sensitivity": sensitivity(rows, spec.axes, spec.uncertainty.varied),
        "worst": worst(rows, spec.axes, worst_n),
    }


__all__ = ["SimChunk", "SweepSpec", "chunks", "measure", "percentiles",
           "robot_of_row", "run_samples", "sensitivity", "simulate", "simulate_robots",
           "summarize", "worst"]
