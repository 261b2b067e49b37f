"""Step-test metric targets per controller and axis, as TOML files.

The format (``static/targets/thesis-real-robot.toml`` is the thesis's real robot): one table per
controller of ``controllers.registry``; in it, ``axes`` (a list of ``"x"``, ``"y"``; default both)
says which axes the figures hold for, ``section`` (optional text) where they come from, and every
other key is a metric of :data:`controllers.metrics.METRIC_KEYS` with its target in that metric's
unit (``controllers.metrics.METRIC_UNITS``). Anything else is refused with a ``ValueError`` that
names the key.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from controllers import registry
from controllers.metrics import METRIC_KEYS
from controllers.steptest import AXES

THESIS_REAL_ROBOT = "thesis-real-robot.toml"
"""The thesis's real-robot figures (PID set, section 5.5.2; full LQG, section 6.3)."""


@dataclass(frozen=True)
class Targets:
    """Targets by controller, axis and metric.

    Attributes
    ----------
    values : dict
        ``{controller: {axis: {metric: value}}}``.
    sections : dict
        ``{controller: section}`` where the file says where the figures come from.
    source : str
        The file.
    """

    values: dict
    sections: dict
    source: str

    def for_controller(self, controller: str, axis: str) -> dict:
        """``{metric: value}`` of ``controller`` on ``axis`` (empty if none)."""
        return dict(self.values.get(controller, {}).get(axis, {}))

    def count(self) -> int:
        """The number of (controller, metric) figures, counting both axes' copies once."""
        return sum(len(set().union(*[set(m) for m in axes.values()]))
                   for axes in self.values.values())


def parse_targets(data: dict, source: str = "targets") -> Targets:
    """Check a parsed targets mapping; ``ValueError`` naming the first bad key."""
    values: dict = {}
    sections: dict = {}
    for controller, table in data.items():
        try:
            registry.info(controller)
        except ValueError:
            raise ValueError(f"{source}: unknown controller {controller!r}; choose one of "
                             f"{', '.join(registry.names())}") from None
        if not isinstance(table, dict):
            raise ValueError(f"{source}: [{controller}] must be a table of metrics")
        axes = table.get("axes", list(AXES))
        if (not isinstance(axes, list) or not axes
                or any(a not in AXES for a in axes) or len(set(axes)) != len(axes)):
            raise ValueError(f"{source}: {controller}.axes must be a list of 'x' and 'y', got "
                             f"{axes!r}")
        metrics = {}
        for key, value in table.items():
            if key in ("axes", "section"):
                continue
            if key not in METRIC_KEYS:
                raise ValueError(f"{source}: {controller}.{key} is not a metric; choose from "
                                 f"{', '.join(METRIC_KEYS)}")
            if isinstance(value, str) and value.strip().lower() == "never":
                raise ValueError(f"{source}: {controller}.{key} = \"never\" is no target: a "
                                 "figure the controller does not produce has nothing to fit; "
                                 "leave the key out")
            if (isinstance(value, bool) or not isinstance(value, (int, float))
                    or not math.isfinite(value) or value <= 0):
                raise ValueError(f"{source}: {controller}.{key} must be a positive number, "
                                 f"got {value!r}")
            metrics[key] = float(value)
        if not metrics:
            raise ValueError(f"{source}: [{controller}] has no metric targets")
        values[controller] = {a: dict(metrics) for a in axes}
        if "section" in table:
            sections[controller] = str(table["section"])
    if not values:
        raise ValueError(f"{source}: no targets")
    return Targets(values, sections, source)


def read_targets(path: str | Path) -> Targets:
    """The targets in a TOML file; ``ValueError`` for a file that cannot be read or checked."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ValueError(f"cannot read targets file {path}: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise ValueError(f"targets file {path} is not UTF-8 text") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"targets file {path} is not valid TOML: {e}") from None
    return parse_targets(data, str(path))


def thesis_real_robot() -> Targets:
    """The thesis's real-robot step-test figures (``static/targets``)."""
    text = resources.files("static").joinpath("targets", THESIS_REAL_ROBOT).read_text("utf-8")
    return parse_targets(tomllib.loads(text), f"static/targets/{THESIS_REAL_ROBOT}")
