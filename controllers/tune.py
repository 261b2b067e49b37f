"""LQG weights that meet time-domain specs on the thesis's step test, found by CMA-ES.

A spec file holds ``[max]`` and ``[min]`` tables of step-test metrics
(``controllers.metrics.METRIC_KEYS``)::

    [max]
    rise_s = 0.7            # the cart at 0.35 m/s within 0.7 s
    peak_accel_deg = 0.69   # at most 0.69 deg of pitch (roll) while accelerating
    reject_accel_s = 3.05
    [min]
    stop_s = 0.1

Every bound holds on every axis tested (x and y) and, with robots (``--robust N``), on every
robot: the worst case counts. :func:`tune` searches the base-10 logarithms of the full LQG's
diagonal weights from the thesis's, each generation one compiled batch (every candidate x robot
x axis one rollout), scoring each candidate by its worst run (the search and the score: its
Notes).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controllers import lqg, registry
from controllers.closed_loop import BatchRollout, rollout_batch
from controllers.metrics import METRIC_KEYS
from controllers.steptest import AXES, StepScript
from controllers.uncertainty import Robot
from controllers.weights import WEIGHT_KEYS, preset_data, read_toml
from rada_model.linearize import linearize
from rada_model.names import (
    INPUT_NAMES,
    LIN_STATE_NAMES,
    OUTPUT_NAMES,
    Input,
    LinState,
    Output,
)
from rada_model.parameters import Params
from rada_model.simulator import CameraConfig, SimConfig

MAX_VIOLATION = 10.0
FALL_PENALTY = 1.0e3
DESIGN_PENALTY = 1.0e4
DECADES = 3.0
"""How far (in decades) the search may move a weight from its start."""
SIGMA0 = 0.5
"""CMA-ES's initial step, in decades."""

_S, _U, _Y = LinState, Input, Output
PAIRS = (
    (("Q_x", _S.PHI), ("Q_x", _S.THETA)),
    (("Q_x", _S.XDOT), ("Q_x", _S.YDOT)),
    (("Q_x", _S.PHIDOT), ("Q_x", _S.THETADOT)),
    (("Q_I", _Y.PHI), ("Q_I", _Y.THETA)),
    (("Q_I", _Y.XDOT), ("Q_I", _Y.YDOT)),
    (("Q_u", _U.X), ("Q_u", _U.Y)),
)
"""The default search: x/y pairs of the entries the step test exercises, one value each."""
FIXED_R = ("Q_u", int(_U.PHI))
"""The R entry that stays fixed (with its pair partner u_theta in the default search)."""


# ---------------------------------------------------------------------------- the spec
@dataclass(frozen=True)
class TuneSpec:
    """Bounds on step-test metrics (module docstring).

    Attributes
    ----------
    max, min : dict
        Metric name -> bound.
    source : str
        Where it came from, for messages.
    """

    max: dict = field(default_factory=dict)
    min: dict = field(default_factory=dict)
    source: str = "<spec>"

    @classmethod
    def from_mapping(cls, data: dict, source: str = "<spec>") -> TuneSpec:
        """Check a parsed spec.

        Raises
        ------
        ValueError
            One line naming the file and the entry: an unknown section or metric, a bound that
            is not a finite number, a metric bounded below by more than above, no bound at all.
        """
        if not isinstance(data, dict):
            raise ValueError(f"{source}: a spec holds [max] and [min] tables of metrics")
        unknown = sorted(set(data) - {"max", "min"})
        if unknown:
            raise ValueError(f"{source}: unknown section [{unknown[0]}]; use [max] and [min]")
        tables = {}
        for kind in ("max", "min"):
            t = data.get(kind, {})
            if not isinstance(t, dict):
                raise ValueError(f"{source}: [{kind}] must be a table of metric = bound")
            for name, v in t.items():
                if name not in METRIC_KEYS:
                    raise ValueError(f"{source}: [{kind}] unknown metric {name!r}; choose from "
                                     f"{', '.join(METRIC_KEYS)}")
                if (isinstance(v, bool) or not isinstance(v, (int, float))
                        or not math.isfinite(v)):
                    raise ValueError(f"{source}: [{kind}] {name} must be a finite number, "
                                     f"got {v!r}")
            tables[kind] = {k: float(v) for k, v in t.items()}
        for name, lo in tables["min"].items():
            hi = tables["max"].get(name)
            if hi is not None and lo > hi:
                raise ValueError(f"{source}: {name} has min {lo:g} > max {hi:g}")
        if not tables["max"] and not tables["min"]:
            raise ValueError(f"{source}: the spec bounds no metric ([max] or [min])")
        return cls(max=tables["max"], min=tables["min"], source=source)

    @classmethod
    def load(cls, path: str | Path) -> TuneSpec:
        return cls.from_mapping(read_toml(path, what="spec file"), str(path))

    @property
    def metrics(self) -> tuple[str, ...]:
        """The bounded metrics, in ``METRIC_KEYS`` order."""
        return tuple(m for m in METRIC_KEYS if m in self.max or m in self.min)

    def violation(self, metrics: dict) -> float:
        """Sum of the relative violations of one run's metrics (0: met)."""
        total = 0.0
        for kind, table in (("max", self.max), ("min", self.min)):
            for name, bound in table.items():
                v = metrics.get(name)
                if v is None:
                    total += MAX_VIOLATION
                    continue
                over = (v - bound) if kind == "max" else (bound - v)
                if over > 0:
                    rel = over / max(abs(bound), 1e-9)
                    total += rel / (1.0 + rel / MAX_VIOLATION)  # increasing, below the max
        return total

    def worst(self, runs: list[dict]) -> dict:
        """Per metric, the worst value over ``runs`` (largest, or smallest for a metric with
        only a lower bound); None if any run never met it."""
        out = {}
        for m in METRIC_KEYS:
            vals = [r.get(m) for r in runs]
            if any(v is None for v in vals) or not vals:
                out[m] = None
            else:
                lower_only = m in self.min and m not in self.max
                out[m] = float(min(vals) if lower_only else max(vals))
        return out

    def to_toml(self) -> str:
        lines = []
        for kind, table in (("max", self.max), ("min", self.min)):
            if table:
                lines.append(f"[{kind}]")
                lines += [f"{k} = {v!r}" for k, v in table.items()]
        return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------- the space
@dataclass(frozen=True)
class Space:
    """Log-scale diagonal weights around a start (module docstring).

    Attributes
    ----------
    start : dict
        The start's diagonals ``{key: [values]}`` (all five keys).
    groups : tuple
        Each a tuple of (key, index) entries sharing one searched value.
    """

    start: dict
    groups: tuple

    @classmethod
    def around(cls, start: dict | None = None, independent: bool = False) -> Space:
        """The search around ``start`` (a weights mapping; default the thesis's)."""
        data = preset_data("lqg") if start is None else start
        base = {}
        for k in WEIGHT_KEYS:  # a full matrix contributes its diagonal
            arr = np.array(data[k], dtype=float)
            base[k] = [float(v) for v in (np.diag(arr) if arr.ndim == 2 else arr)]
        if independent:
            groups = tuple(((k, i),) for k in ("Q_x", "Q_I", "Q_u")
                           for i, v in enumerate(base[k]) if v > 0 and (k, i) != FIXED_R)
        else:
            groups = tuple(tuple((k, int(i)) for k, i in pair) for pair in PAIRS
                           if all(base[k][int(i)] > 0 for k, i in pair))
        return cls(start=base, groups=groups)

    @property
    def names(self) -> tuple[str, ...]:
        """Each searched value's entries, e.g. ``Q_x[phi]/Q_x[theta]``."""
        label = {"Q_x": LIN_STATE_NAMES, "Q_I": OUTPUT_NAMES, "Q_u": INPUT_NAMES}
        return tuple("/".join(f"{k}[{label[k][i]}]" for k, i in g) for g in self.groups)

    def x0(self) -> np.ndarray:
        return np.array([math.log10(self.start[g[0][0]][g[0][1]]) for g in self.groups])

    def weights(self, x) -> dict:
        """The weights mapping (diagonals) of a point."""
        w = {k: list(v) for k, v in self.start.items()}
        for g, v in zip(self.groups, x, strict=False):
            for k, i in g:
                w[k][i] = float(10.0 ** float(v))
        return w


# ---------------------------------------------------------------------------- evaluation
@dataclass
class Evaluation:
    """One candidate's verdict.

    Attributes
    ----------
    score : float
        0 meets the spec (module docstring).
    metrics : dict or None
        ``{axis: {metric: worst value over the robots}}``; None for a refused design.
    reason : str
        Why it scored a penalty ('' if it did not).
    """

    score: float
    metrics: dict | None
    reason: str = ""

    @property
    def met(self) -> bool:
        return self.score == 0.0


@dataclass
class Generation:
    """A generation being scored (:meth:`Evaluator.designs`): the verdicts so far (``None``
    until judged) and the batch's rollouts, ``owner`` naming each one's (candidate, robot,
    axis)."""

    out: list
    ctrls: list = field(default_factory=list)
    plants: list = field(default_factory=list)
    cams: list = field(default_factory=list)
    seeds: list = field(default_factory=list)
    refs: list = field(default_factory=list)
    """Each rollout's reference sequence: its index into the evaluator's ``refs`` (an axis)."""
    owner: list = field(default_factory=list)


class Evaluator:
    """Scores weight candidates on the step test, a generation per compiled batch.

    Parameters
    ----------
    params : Params
        The design model (and the nominal robot).
    spec : TuneSpec
    robots : list of Robot, optional
        The robots of the worst case (``--robust N``); default the nominal robot, noiseless.
    config : SimConfig
    axes : tuple of str
    """

    def __init__(self, params: Params, spec: TuneSpec, robots: list[Robot] | None = None,
                 config: SimConfig = SimConfig(), axes: tuple[str, ...] = AXES):
        self.params = params.validate()
        self.spec = spec
        self.robots = robots or [Robot(0, 0, {}, self.params, CameraConfig())]
        self.config = config.validate()
        self.axes = tuple(axes)
        self.model = linearize(self.params)
        self.plant = lqg.prepare(self.model)
        self.mixer = registry.build_mixer(self.params, "lqg")
        self.scripts = [StepScript(a, self.config.dt) for a in self.axes]
        self.refs = [s.references() for s in self.scripts]
        self.evaluations = 0

    def design(self, weights: dict):
        """The runtime controller of ``weights`` (``ValueError`` if refused or unstable)."""
        d = lqg.design_lqg(self.model, lqg.weights_for(self.model, weights, "lqg"),
                           name="lqg", plant=self.plant)
        return lqg.runtime(d, mixer=self.mixer)

    def evaluate(self, candidates: list[dict]) -> list[Evaluation]:
        """Score every candidate (a weights mapping each): designs, then one batch."""
        gen = self.designs(candidates)
        if gen.owner:
            self.judge(gen, self.simulate(gen))
        return gen.out  # type: ignore[return-value]

    def designs(self, candidates: list[dict]) -> Generation:
        """A generation's designs and the batch they fly: each candidate's controller on every
        robot and axis (a refused design scores :data:`DESIGN_PENALTY` already)."""
        self.evaluations += len(candidates)
        gen = Generation([None] * len(candidates))
        for c, w in enumerate(candidates):
            try:
                rt = self.design(w)
            except ValueError as e:
                gen.out[c] = Evaluation(DESIGN_PENALTY, None, f"design refused: {e}")
                continue
            for rb in self.robots:
                for j in range(len(self.axes)):
                    gen.ctrls.append(rt)
                    gen.plants.append(rb.params)
                    gen.cams.append(rb.camera)
                    gen.seeds.append(rb.seed)
                    gen.refs.append(j)
                    gen.owner.append((c, rb.index, j))
        return gen

    def simulate(self, gen: Generation) -> BatchRollout:
        """The generation's step tests, one compiled batch."""
        return rollout_batch(gen.plants, gen.ctrls, np.stack(self.refs), config=self.config,
                             camera=gen.cams, seed=gen.seeds, streams=[0] * len(gen.ctrls),
                             ref_index=gen.refs)

    def judge(self, gen: Generation, b: BatchRollout) -> None:
        """Each designed candidate's verdict from the batch: the metrics of each axis's runs
        that stood, measured at once (``StepScript.metrics_batch``)."""
        metrics: dict[int, dict] = {}
        for j, sc in enumerate(self.scripts):
            ok = [r for r, (_, _, jr) in enumerate(gen.owner) if jr == j and b.status[r] == "ok"]
            if ok:
                metrics.update(zip(ok, sc.metrics_batch(b.t, b.y[ok], b.periods[ok]), strict=True))
        runs: dict[int, list] = {}
        for r, (c, _, j) in enumerate(gen.owner):
            runs.setdefault(c, []).append((j, metrics.get(r)))
        for c, lst in runs.items():
            gen.out[c] = self._verdict(lst)

    def _verdict(self, runs: list[tuple[int, dict | None]]) -> Evaluation:
        fell = sum(m is None for _, m in runs)
        ok = [(j, m) for j, m in runs if m is not None]
        metrics = {a: self.spec.worst([m for j, m in ok if j == i])
                   for i, a in enumerate(self.axes)}
        if fell:
            return Evaluation(FALL_PENALTY * (1.0 + fell / len(runs)), metrics,
                              f"{fell} of {len(runs)} runs fell")
        return Evaluation(max(self.spec.violation(m) for _, m in ok), metrics)


# ---------------------------------------------------------------------------- the search
@dataclass
class TuneResult:
    """What :func:`tune` found.

    Attributes
    ----------
    weights : dict
        The best candidate's weights mapping (``controller`` and the five diagonals).
    evaluation : Evaluation
        Its verdict.
    evaluations : int
        Candidates evaluated.
    generations : int
    seconds : float
    stopped : str
        ``'met'``, ``'budget'``, ``'cma'`` (CMA-ES's own stop) or ``'asked'``.
    start : Evaluation
        The start's verdict (the thesis's weights by default).
    """

    weights: dict
    evaluation: Evaluation
    evaluations: int
    generations: int
    seconds: float
    stopped: str
    start: Evaluation

    @property
    def met(self) -> bool:
        return self.evaluation.met


def tune(params: Params, spec: TuneSpec, budget_s: float = 120.0, seed: int = 0,
         robots: list[Robot] | None = None, start: dict | None = None,
         independent: bool = False, popsize: int | None = None,
         on_generation: Callable[[int, float, TuneResult], None] | None = None,
         should_stop: Callable[[], bool] | None = None,
         clock: Callable[[], float] = time.perf_counter,
         config: SimConfig = SimConfig(), axes: tuple[str, ...] = AXES) -> TuneResult:
    """Search LQG weights that meet ``spec`` (module docstring).

    Parameters
    ----------
    params : Params
        The design model.
    spec : TuneSpec
    budget_s : float
        Seconds of search, on ``clock``: a generation is begun only if it ends within the
        budget at the last one's pace (the first: at the start's evaluation's, per candidate).
    seed : int
        CMA-ES's seed: the same seed and number of generations give the same result.
    robots : list of Robot, optional
        The worst case over these robots; default the nominal robot.
    start : dict, optional
        The start weights (default the thesis's).
    independent : bool
        Every non-zero entry on its own instead of x/y pairs.
    popsize : int, optional
        Candidates per generation (default CMA-ES's, 4 + 3 ln n).
    on_generation : callable, optional
        ``on_generation(generation, elapsed_s, best_so_far)`` after each generation.
    should_stop : callable, optional
        Polled between generations (Ctrl-C, the console's Cancel).
    clock : callable
        Seconds (injected by tests).

    Notes
    -----
    The search (:func:`tune`) is CMA-ES (pycma) over the base-10 logarithms of diagonal weights of
    the full LQG (eq. 6.16-6.18), starting from the thesis's: by default the entries the step test
    exercises, each x/y pair sharing one value as in the thesis (roll and pitch angles and rates,
    x and y velocities and their integrators, the u_x and u_y commands); with ``independent`` every
    non-zero entry of Q_x, Q_I and Q_u on its own. The first R entry (u_phi) stays fixed: scaling Q
    and R together does not change the gains. Zero entries stay zero; the estimator's Q_w and Q_v
    and, by default, the yaw weights (the step test does not excite yaw) keep their start values.
    The search stays within :data:`DECADES` of the start.

    Each generation is one compiled batch: every candidate designed (``lqg.design_lqg`` on the
    prepared plant), then every candidate x robot x axis as one rollout of ``rollout_batch`` (a
    controller and references per rollout), then the metrics of the runs that stood, per axis at
    once (``StepScript.metrics_batch``). The score of a candidate is the worst, over its runs, of
    the sum over the bounds of the relative violations (each ``r / (1 + r / MAX_VIOLATION)``:
    increasing, so that far from the spec CMA-ES still sees a slope, and below
    :data:`MAX_VIOLATION`, which a metric never met counts); a candidate some of whose runs fall
    scores :data:`FALL_PENALTY` times one plus the share that fell, a design refused or unstable
    :data:`DESIGN_PENALTY`: large, finite numbers, so CMA-ES ranks everything. A score of 0
    meets the spec; the search stops then, at the time budget, when CMA-ES stops, or when asked
    to.
    """
    import cma
    if not (math.isfinite(budget_s) and budget_s > 0):
        raise ValueError(f"budget must be a positive number of seconds, got {budget_s!r}")
    t0 = clock()
    space = Space.around(start, independent)
    ev = Evaluator(params, spec, robots, config, axes)
    x0 = space.x0()
    opts = {"seed": int(seed) + 1, "bounds": [list(x0 - DECADES), list(x0 + DECADES)],
            "verbose": -9}
    if popsize:
        opts["popsize"] = int(popsize)
    es = cma.CMAEvolutionStrategy(x0, SIGMA0, opts)
    t_start = clock()
    first = ev.evaluate([space.weights(x0)])[0]
    best_x, best = x0, first
    # what the next generation will take: the start's evaluation times the population, then
    # the last generation's own time; a generation that would end past the budget is not begun
    next_s = (clock() - t_start) * es.popsize

    def result(stopped: str, gen: int) -> TuneResult:
        return TuneResult(weights={"controller": "lqg", **space.weights(best_x)},
                          evaluation=best, evaluations=ev.evaluations, generations=gen,
                          seconds=clock() - t0, stopped=stopped, start=first)

    gen = 0
    stopped = "met" if best.met else ""
    while not stopped:
        t_gen = clock()
        if t_gen - t0 + next_s > budget_s:
            stopped = "budget"
            break
        if should_stop is not None and should_stop():
            stopped = "asked"
            break
        if es.stop():
            stopped = "cma"
            break
        X = es.ask()
        evals = ev.evaluate([space.weights(x) for x in X])
        es.tell(X, [e.score for e in evals])
        gen += 1
        next_s = clock() - t_gen
        i = int(np.argmin([e.score for e in evals]))
        if evals[i].score < best.score:
            best_x, best = np.array(X[i]), evals[i]
        if best.met:
            stopped = "met"
        if on_generation is not None:
            on_generation(gen, clock() - t0, result(stopped or "running", gen))
    return result(stopped, gen)


def weights_toml(result: TuneResult, spec: TuneSpec, note: str = "") -> str:
    """The weights file of a result (``controllers.weights`` format, loads in ``--weights``),
    with the spec and the verdict as comments."""
    from controllers.weights import LQGWeights
    w = result.weights
    n = {k: len(w[k]) for k in WEIGHT_KEYS}
    lw = LQGWeights.from_mapping(w, n["Q_x"], n["Q_u"], n["Q_I"])
    head = [f"# LQG weights tuned by rada tune (CMA-ES, {result.evaluations} evaluations, "
            f"{result.seconds:.1f} s){': ' + note if note else ''}",
            f"# spec {spec.source}: " + ", ".join(
                [f"{k} <= {v:g}" for k, v in spec.max.items()]
                + [f"{k} >= {v:g}" for k, v in spec.min.items()]),
            f"# met: {'yes' if result.met else 'no'} (score {result.evaluation.score:.4g})"]
    for axis, m in (result.evaluation.metrics or {}).items():
        head.append(f"# {axis}: " + ", ".join(
            f"{k} {'never' if m[k] is None else f'{m[k]:.4g}'}" for k in spec.metrics))
    return "\n".join(head) + "\n" + lw.to_toml("lqg")


__all__ = ["DESIGN_PENALTY", "Evaluation", "Evaluator", "FALL_PENALTY", "Generation", "Space",
           "TuneResult", "TuneSpec", "tune", "weights_toml"]
