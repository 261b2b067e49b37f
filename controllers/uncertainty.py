"""The robot's uncertainty: distributions of plant parameters and camera settings, and the
robots drawn from them (Monte Carlo sweeps, robust tuning, the console's Robustness folder).

An uncertainty file is TOML with one table per uncertain quantity (``[params.V_bat]``,
``[camera.delay]``, ``[camera.noise]``: a distribution, or ``same_as`` another parameter; the
format: :class:`Uncertainty`); ``static/uncertainty/thesis.toml`` is the default, each range
justified. Parameters not named keep the design model's value.

Draws are reproducible one robot at a time: robot ``k`` of seed ``S`` has its own seed
(:func:`sample_seed`), each quantity its own generator from that seed and its name, and the
camera noise is stream 0 of that seed (what ``rada scenario --seed`` draws). So robot ``k`` does
not depend on how many robots are drawn, in what chunks, or on the other entries of the file.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from controllers.weights import read_toml
from rada_model.parameters import Params
from rada_model.profiles import MAX_DELAY
from rada_model.simulator import CAMERA_NOISE_TYPICAL, CameraConfig

DISTS = ("uniform", "normal", "choice")
MAX_NOISE_FACTOR = 100.0
"""The largest camera noise factor accepted (a hundred times the typical)."""
CAMERA_KEYS = ("delay", "noise")
"""The quantities of ``[camera.*]``: delay in periods, noise as a factor on the typical."""
DEFAULT_FILE = "thesis.toml"
_KEYS = {"uniform": {"low", "high"}, "normal": {"mean", "std"}, "choice": {"values"}}
_DERIVED = ("M_c", "M_p", "M_tot", "l_p", "h_top", "J_zz_R", "J_xx", "J_yy", "J_zz", "J_r")


def default_file():
    """The default uncertainty file, ``static/uncertainty/thesis.toml`` (an
    ``importlib.resources`` path: a file of the installed package)."""
    return resources.files("static").joinpath("uncertainty", DEFAULT_FILE)


def numeric_params() -> tuple[str, ...]:
    """The parameter names an uncertainty file may vary (every numeric field of ``Params``)."""
    return tuple(f.name for f in dataclasses.fields(Params)
                 if f.name not in ("rod_inertia", "name"))


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


NORMAL_REACH = 6.0
"""How many standard deviations of a normal spread must stay physical (see ``support``)."""

@dataclass(frozen=True)
class Entry:
    """One uncertain quantity.

    Attributes
    ----------
    name : str
        A parameter name (``"V_bat"``) or ``"camera.delay"``, ``"camera.noise"``.
    dist : str
        ``"uniform"``, ``"normal"``, ``"choice"`` or ``"same"`` (``same_as``).
    low, high, mean, std : float
        The distribution's numbers (those of its kind).
    values : tuple of float
        The choices.
    same_as : str
        For ``"same"``: the parameter whose value this one takes.
    """

    name: str
    dist: str
    low: float = 0.0
    high: float = 0.0
    mean: float = 0.0
    std: float = 0.0
    values: tuple = ()
    same_as: str = ""

    @property
    def integer(self) -> bool:
        return self.name == "camera.delay"

    @property
    def spread(self) -> float:
        """How far the draws spread: 0 for a quantity that never changes."""
        if self.dist == "uniform":
            return self.high - self.low
        if self.dist == "normal":
            return self.std
        if self.dist == "choice":
            return max(self.values) - min(self.values)
        return 0.0

    def support(self) -> tuple[float, ...]:
        """The values that bound the draws (the nominal checks them). For a normal, 6 standard
        deviations either side (a draw beyond: 2e-9): a spread that reaches a non-physical
        value is refused when the file is read, not found mid-sweep."""
        if self.dist == "uniform":
            return (self.low, self.high)
        if self.dist == "normal":
            return (self.mean - NORMAL_REACH * self.std, self.mean + NORMAL_REACH * self.std)
        return tuple(self.values)

    def draw(self, rng: np.random.Generator) -> float:
        """One value (an ``int`` for the camera delay)."""
        if self.dist == "uniform":
            if self.integer:
                return int(rng.integers(int(self.low), int(self.high) + 1))
            return self.low if self.low == self.high else float(rng.uniform(self.low, self.high))
        if self.dist == "normal":
            return self.mean if self.std == 0.0 else float(self.mean
                                                           + self.std * rng.standard_normal())
        v = self.values[int(rng.integers(len(self.values)))]
        return int(v) if self.integer else float(v)


@dataclass(frozen=True)
class Robot:
    """One robot drawn from an uncertainty: what a sweep runs and a replay rebuilds.

    Attributes
    ----------
    index : int
        Its number ``k`` in the sweep.
    seed : int
        Its own seed: its draws and (stream 0) its camera noise.
    values : dict
        The drawn value of every entry, by name (``"V_bat"``, ``"camera.delay"``).
    params : Params
        The plant.
    camera : CameraConfig
        Its camera (noise and delay).
    """

    index: int
    seed: int
    values: dict
    params: Params
    camera: CameraConfig


def sample_seed(seed: int, k: int) -> int:
    """The seed of robot ``k`` of a sweep with seed ``seed`` (63 bits, from NumPy's
    ``SeedSequence``: independent streams for neighbouring ``k``)."""
    ss = np.random.SeedSequence(int(seed), spawn_key=(int(k),))
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


def robot_from_values(nominal: Params, index: int, seed: int, values: dict) -> Robot:
    """The robot with these drawn ``values`` (what a sweep's output row holds)."""
    changes = {k: float(v) for k, v in values.items() if not k.startswith("camera.")}
    try:
        params = dataclasses.replace(nominal, **changes).validate() if changes else nominal
    except ValueError as e:
        raise ValueError(f"robot {index}: {e}") from None
    noise = float(values.get("camera.noise", 0.0))
    camera = CameraConfig(noise_std=tuple(noise * s for s in CAMERA_NOISE_TYPICAL),
                          delay=int(values.get("camera.delay", 0)))
    return Robot(index=int(index), seed=int(seed), values=dict(values), params=params,
                 camera=camera)


@dataclass(frozen=True)
class Uncertainty:
    """The uncertain quantities of a robot (an uncertainty file, checked).

    Attributes
    ----------
    entries : tuple of Entry
        In the file's order.
    source : str
        Where it came from (the file), for messages.
    text : str
        The file's TOML text (kept with a sweep's results, so that any robot can be drawn
        again).

    File format
    -----------
    An uncertainty file is TOML with one table per uncertain quantity::

        [params.V_bat]          # any parameter of `rada params --json`, in its units
        dist = "uniform"        # low <= high
        low = 6.8
        high = 8.2
        [params.x_cm]
        dist = "normal"         # mean, std >= 0
        mean = 0.0
        std = 0.003
        [params.K_Qw]
        same_as = "K_Vw"        # the value drawn for another parameter (one physical constant)
        [camera.delay]          # whole controller periods: "uniform" over the integers
        dist = "choice"         # low..high, or "choice"
        values = [0, 1, 2]
        [camera.noise]          # a factor on the typical camera noise (0: none, 1: typical)
        dist = "uniform"
        low = 0.5
        high = 2.0

    Parameters not named keep the design model's value (the thesis's Table 4.5); without
    ``[camera.noise]`` the camera is noiseless, as ``rada scenario`` without ``--noise``. A
    robot's battery voltages are its ``V_bat`` and ``V_quad``. ``static/uncertainty/thesis.toml`` is
    the default, each range justified.
    """

    entries: tuple[Entry, ...]
    source: str = "<uncertainty>"
    text: str = ""

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.entries)

    @property
    def varied(self) -> tuple[str, ...]:
        """The names drawn independently whose draws spread (what a sensitivity ranking ranks;
        a ``same_as`` entry shares its parameter's rank)."""
        return tuple(e.name for e in self.entries if e.dist != "same" and e.spread > 0.0)

    @classmethod
    def from_mapping(cls, data: dict, source: str = "<uncertainty>", text: str = "",
                     nominal: Params | None = None) -> Uncertainty:
        """Check a parsed uncertainty file (module docstring).

        Raises
        ------
        ValueError
            One line naming the file and the entry: an unknown name, section or key, an unknown
            distribution, a negative spread, ``low > high``, an empty choice, a value the
            parameter cannot take (checked against ``nominal``, default Table 4.5), a camera
            delay that is not a whole number.
        """
        nominal = nominal or Params()
        if not isinstance(data, dict):
            raise ValueError(f"{source}: an uncertainty file holds [params.NAME] and "
                             f"[camera.NAME] tables")
        unknown = sorted(set(data) - {"params", "camera"})
        if unknown:
            raise ValueError(f"{source}: unknown section [{unknown[0]}]; use [params.NAME] or "
                             f"[camera.{'|'.join(CAMERA_KEYS)}]")
        allowed = set(numeric_params())
        entries = []
        for section in ("params", "camera"):
            tables = data.get(section, {})
            if not isinstance(tables, dict):
                raise ValueError(f"{source}: [{section}] must hold tables [{section}.NAME]")
            for name, spec in tables.items():
                full = name if section == "params" else f"camera.{name}"
                where = f"{source}: [{section}.{name}]"
                if section == "params" and name not in allowed:
                    if name in _DERIVED:
                        raise ValueError(f"{where}: {name} is derived from other parameters; "
                                         f"vary those")
                    raise ValueError(f"{where}: unknown parameter {name!r} (see rada params)")
                if section == "camera" and name not in CAMERA_KEYS:
                    raise ValueError(f"{where}: unknown camera quantity {name!r}; choose "
                                     f"{' or '.join(CAMERA_KEYS)}")
                if not isinstance(spec, dict):
                    raise ValueError(f"{where}: must be a table with dist and its numbers")
                entries.append(_entry(full, spec, where))
        by_name = {e.name: e for e in entries}
        for e in entries:
            where = f"{source}: [{'params.' if '.' not in e.name else ''}{e.name}]"
            if e.dist == "same":
                other = by_name.get(e.same_as)
                if other is None or other.dist == "same" or other.name.startswith("camera."):
                    raise ValueError(f"{where}: same_as must name another parameter of the "
                                     f"file that has a dist, got {e.same_as!r}")
            elif not e.name.startswith("camera."):
                for v in e.support():
                    try:
                        dataclasses.replace(nominal, **{e.name: float(v)}).validate()
                    except ValueError as err:
                        raise ValueError(f"{where}: {err}") from None
        return cls(entries=tuple(entries), source=source, text=text)

    @classmethod
    def load(cls, path: str | Path | None = None, nominal: Params | None = None) -> Uncertainty:
        """The uncertainty file ``path`` (default ``static/uncertainty/thesis.toml``)."""
        if path is None:
            text = default_file().read_text(encoding="utf-8")
            return cls.from_text(text, f"static/uncertainty/{DEFAULT_FILE}", nominal)
        data = read_toml(path, what="uncertainty file")
        return cls.from_mapping(data, str(path), Path(path).read_text(encoding="utf-8"),
                                nominal)

    @classmethod
    def from_text(cls, text: str, source: str = "<uncertainty>",
                  nominal: Params | None = None) -> Uncertainty:
        """Parse and check an uncertainty file's text."""
        import tomllib
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"uncertainty file {source} is not valid TOML: {e}") from None
        return cls.from_mapping(data, source, text, nominal)

    def draw(self, seed: int, k: int) -> dict:
        """The values of robot ``k`` of seed ``seed``, by name."""
        s = sample_seed(seed, k)
        out: dict = {}
        for e in self.entries:
            if e.dist != "same":
                rng = np.random.default_rng([s, zlib.crc32(e.name.encode())])
                out[e.name] = e.draw(rng)
        for e in self.entries:
            if e.dist == "same":
                out[e.name] = out[e.same_as]
        return {e.name: out[e.name] for e in self.entries}

    def robot(self, nominal: Params, seed: int, k: int) -> Robot:
        """Robot ``k`` of seed ``seed`` around the design model ``nominal``."""
        return robot_from_values(nominal, k, sample_seed(seed, k), self.draw(seed, k))


def _entry(name: str, spec: dict, where: str) -> Entry:
    if "same_as" in spec:
        extra = sorted(set(spec) - {"same_as"})
        if extra:
            raise ValueError(f"{where}: same_as takes no other key, got {extra[0]!r}")
        return Entry(name, "same", same_as=str(spec["same_as"]))
    dist = spec.get("dist")
    if dist not in DISTS:
        raise ValueError(f"{where}: dist must be one of {', '.join(DISTS)}, got {dist!r}")
    unknown = sorted(set(spec) - _KEYS[dist] - {"dist"})
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r} for dist {dist!r} (takes "
                         f"{', '.join(sorted(_KEYS[dist]))})")
    missing = sorted(_KEYS[dist] - set(spec))
    if missing:
        raise ValueError(f"{where}: dist {dist!r} needs {', '.join(missing)}")
    camera = name.startswith("camera.")
    if dist == "choice":
        values = spec["values"]
        if not isinstance(values, list) or not values:
            raise ValueError(f"{where}: values must be a non-empty list of numbers")
        if not all(_number(v) for v in values):
            raise ValueError(f"{where}: values must be finite numbers")
        e = Entry(name, dist, values=tuple(float(v) for v in values))
    else:
        nums = {k: spec[k] for k in _KEYS[dist]}
        bad = [k for k, v in nums.items() if not _number(v)]
        if bad:
            raise ValueError(f"{where}: {bad[0]} must be a finite number, got {nums[bad[0]]!r}")
        if dist == "uniform" and nums["low"] > nums["high"]:
            raise ValueError(f"{where}: low {nums['low']:g} > high {nums['high']:g}")
        if dist == "normal" and nums["std"] < 0:
            raise ValueError(f"{where}: negative spread, std = {nums['std']:g}")
        if dist == "normal" and camera:
            raise ValueError(f"{where}: a camera quantity takes dist uniform or choice")
        e = Entry(name, dist, **{k: float(v) for k, v in nums.items()})
    if camera:
        for v in e.support():
            if v < 0 or (e.integer and v != int(v)):
                what = "whole numbers of periods >= 0" if e.integer else "factors >= 0"
                raise ValueError(f"{where}: values must be {what}, got {v:g}")
            if e.integer and v > MAX_DELAY:  # as a profile's camera.delay
                raise ValueError(f"{where}: a camera delay of {v:g} periods is beyond "
                                 f"{MAX_DELAY} (0.5 s)")
            if not e.integer and v > MAX_NOISE_FACTOR:
                raise ValueError(f"{where}: a noise factor of {v:g} is beyond "
                                 f"{MAX_NOISE_FACTOR:g} times the typical")
    return e


__all__ = ["CAMERA_KEYS", "DISTS", "Entry", "Robot", "Uncertainty", "default_file",
           "numeric_params", "robot_from_values", "sample_seed"]
