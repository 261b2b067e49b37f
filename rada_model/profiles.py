"""Plant profiles: what a simulated robot is made of, as TOML files.

A profile is the true plant (a named parameter set with overrides), its camera (noise and delay)
and its batteries (voltages at the start, how fast they sag, how noisily they are reported).
``static/profiles/ideal.toml`` (the thesis's model itself) and ``static/profiles/reality.toml``
(the model fitted to the thesis's real-robot step tests: ``docs/reality.md``) are the
built-in ones; every command that simulates a plant takes ``--profile NAME|FILE.toml``. The
format is ``docs/profiles.md`` (and :class:`Profile`'s docstring). Every table and key is
optional; anything else is refused with a ``ValueError`` of one line that names the file and the
key.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from rada_model.parameter_sets import PARAM_SETS, parameter_set
from rada_model.parameters import MECHANISMS, Params
from rada_model.simulator import MAX_VELOCITY_SPAN, CameraConfig

PROFILE_NAMES = ("ideal", "reality")
"""The built-in profiles (``static/profiles/NAME.toml``)."""
MAX_DELAY = 50
"""The largest camera delay a profile may give [samples] (0.5 s: beyond it nothing flies)."""
TOP_KEYS = ("base", "description", "params", "mechanisms", "camera", "batteries")
CAMERA_KEYS = ("delay", "angle_noise_deg", "position_noise_mm", "velocity_samples", "loss",
               "burst")
BATTERY_KEYS = ("V_quad_sag_per_min", "V_bat_sag_per_min", "reported_noise_V")
STRING_PARAMS = {"rod_inertia": ("printed", "physical")}
"""Parameters whose values are words, with the words allowed."""


@dataclass(frozen=True)
class Profile:
    """A simulated robot: the true plant, its camera, its batteries.

    Attributes
    ----------
    name : str
        ``'ideal'``, ``'reality'`` or the file's stem.
    params : Params
        The true plant; ``V_quad`` and ``V_bat`` are the batteries at the start.
    camera : CameraConfig
        Noise standard deviations and delay of the camera.
    battery_sag : tuple of float
        How fast (V_quad, V_bat) fall [V/s].
    battery_noise_std : float
        Standard deviation of the reported voltages [V] (0: the true ones are reported).
    base : str
        The parameter set the overrides apply to.
    description : str
        One line of text (may be empty).
    source : str
        Where it was read from (a file, or ``static/profiles/NAME.toml``).

    File format
    -----------
    ``docs/profiles.md`` ("The file") is the full format; in short::

        base = "table-4.6"           # a parameter set of `rada params`
        description = "..."          # optional, one line of text
        [params]                     # overrides: any parameter of `rada params`, in its units
        x_cm = 0.004
        V_bat = 7.4                  # V_quad and V_bat: the batteries at the start
        [mechanisms]                 # candidate mechanisms (MECHANISMS), each 0 (off) unless set
        wheel_lag = 0.05
        [camera]
        delay = 1                    # samples of 10 ms (an integer, at most MAX_DELAY)
        angle_noise_deg = 0.05       # standard deviations (roll, pitch, yaw samples)
        position_noise_mm = 0.2      # (x, y samples)
        velocity_samples = 1         # velocities from positions this many samples apart
        loss = 0.05                  # probability a camera packet is lost, in [0, 1)
        burst = 3                    # mean burst of losses [periods] >= 1 (default independent)
        [batteries]
        V_quad_sag_per_min = 0.1     # V per minute, >= 0
        V_bat_sag_per_min = 0.05
        reported_noise_V = 0.01      # standard deviation of the reported voltages

    Every table and key is optional (a missing one is the base set's value, an ideal camera,
    batteries that do not sag). Anything else is refused with a ``ValueError`` of one line that
    names the file and the key: an unknown key, a value of the wrong type, a non-physical value
    (``Params.validate``'s rules, negative noise or sag), a base that does not exist.
    """

    name: str
    params: Params
    camera: CameraConfig = field(default_factory=CameraConfig)
    battery_sag: tuple[float, float] = (0.0, 0.0)
    battery_noise_std: float = 0.0
    base: str = "table-4.5"
    description: str = ""
    source: str = ""

    @property
    def battery_start(self) -> tuple[float, float]:
        """(V_quad, V_bat) at t = 0 [V]."""
        return (self.params.V_quad, self.params.V_bat)

    def batteries(self, t: float) -> np.ndarray:
        """The true (V_quad, V_bat) at time ``t`` [s] (never below 0 V)."""
        v = np.asarray(self.battery_start) - np.asarray(self.battery_sag) * max(0.0, t)
        return np.maximum(v, 0.0)

    def battery_series(self, periods: int, dt: float = 0.01) -> np.ndarray:
        """(periods, 2) true voltages of periods ``0 .. periods - 1`` (``dt`` apart)."""
        t = np.arange(periods)[:, None] * dt
        v = np.asarray(self.battery_start)[None, :] - np.asarray(self.battery_sag)[None, :] * t
        return np.maximum(v, 0.0)

    @property
    def overrides(self) -> dict:
        """``{name: value}`` of the parameters that differ from the base set."""
        ref = parameter_set(self.base, self.params.rod_inertia)
        out = {}
        for f in dataclasses.fields(Params):
            if f.name == "name":
                continue
            v = getattr(self.params, f.name)
            if v != getattr(ref, f.name) or f.name in ("V_quad", "V_bat"):
                out[f.name] = v
        if self.params.rod_inertia != "printed":
            out["rod_inertia"] = self.params.rod_inertia
        return out

    def replace(self, **changes) -> Profile:
        """A copy with fields changed."""
        return dataclasses.replace(self, **changes)


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _derived_names() -> dict[str, str]:
    """Derived quantities of ``rada params`` and the equation they come from."""
    return {n: s.replace(" (derived)", "") for n, _, _, s in Params().table()
            if s.endswith("(derived)")}


def parse_profile(data: dict, source: str = "profile", name: str = "profile") -> Profile:
    """Check a parsed profile mapping (module docstring).

    Parameters
    ----------
    data : dict
        The TOML document.
    source : str
        For messages: the file.
    name : str
        The profile's name.

    Returns
    -------
    Profile

    Raises
    ------
    ValueError
        One line naming ``source`` and the bad key.
    """
    if not isinstance(data, dict):
        raise ValueError(f"{source}: a profile is a TOML document of tables")
    for key in data:
        if key not in TOP_KEYS:
            raise ValueError(f"{source}: unknown key {key!r}; a profile has {', '.join(TOP_KEYS)}")
    base = data.get("base", "table-4.5")
    if not isinstance(base, str):
        raise ValueError(f"{source}: base must be the name of a parameter set "
                         f"({', '.join(PARAM_SETS)}), got {base!r}")
    if base not in PARAM_SETS:
        raise ValueError(f"{source}: base {base!r} is not a parameter set; choose one of "
                         f"{', '.join(PARAM_SETS)}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ValueError(f"{source}: description must be a string, got {description!r}")
    tables = {}
    for key in ("params", "mechanisms", "camera", "batteries"):
        t = data.get(key, {})
        if not isinstance(t, dict):
            raise ValueError(f"{source}: {key} must be a table ([{key}]), got {t!r}")
        tables[key] = t

    # [params]
    fields = {f.name: f for f in dataclasses.fields(Params)}
    derived = _derived_names()
    changes: dict = {}
    for key, value in tables["params"].items():
        where = f"{source}: params.{key}"
        if key in derived:
            raise ValueError(f"{where} is derived ({derived[key]}), not a parameter; set what it "
                             "is derived from")
        if key not in fields or key == "name":
            raise ValueError(f"{where} is not a parameter of `rada params`")
        if key in MECHANISMS:
            raise ValueError(f"{where} is a mechanism: set it in [mechanisms]")
        if key in STRING_PARAMS:
            if value not in STRING_PARAMS[key]:
                raise ValueError(f"{where} must be one of {', '.join(STRING_PARAMS[key])}, got "
                                 f"{value!r}")
            changes[key] = value
            continue
        if not _number(value):
            raise ValueError(f"{where} must be a finite number [{fields[key].metadata['unit']}], "
                             f"got {value!r}")
        changes[key] = float(value)
    for key, value in tables["mechanisms"].items():
        where = f"{source}: mechanisms.{key}"
        if key not in MECHANISMS:
            raise ValueError(f"{where} is not a mechanism; choose from {', '.join(MECHANISMS)}")
        if not _number(value) or value < 0:
            raise ValueError(f"{where} must be a non-negative number "
                             f"[{fields[key].metadata['unit']}] (0: off), got {value!r}")
        changes[key] = float(value)
    rod = changes.pop("rod_inertia", "printed")
    try:
        params = dataclasses.replace(parameter_set(base, rod), **changes).validate()
    except ValueError as e:
        raise ValueError(f"{source}: params: {e}") from None

    # [camera]
    cam = tables["camera"]
    for key in cam:
        if key not in CAMERA_KEYS:
            raise ValueError(f"{source}: camera.{key} is not a camera setting; choose from "
                             f"{', '.join(CAMERA_KEYS)}")
    delay = cam.get("delay", 0)
    if isinstance(delay, bool) or not isinstance(delay, int) or not 0 <= delay <= MAX_DELAY:
        raise ValueError(f"{source}: camera.delay must be an integer number of 10 ms samples in "
                         f"0..{MAX_DELAY}, got {delay!r}")
    noise = {}
    for key in ("angle_noise_deg", "position_noise_mm"):
        v = cam.get(key, 0.0)
        if not _number(v) or v < 0:
            raise ValueError(f"{source}: camera.{key} must be a non-negative number, got {v!r}")
        noise[key] = float(v)
    span = cam.get("velocity_samples", 1)
    if (isinstance(span, bool) or not isinstance(span, int)
            or not 1 <= span <= MAX_VELOCITY_SPAN):
        raise ValueError(f"{source}: camera.velocity_samples must be an integer number of "
                         f"samples in 1..{MAX_VELOCITY_SPAN}, got {span!r}")
    a, p = math.radians(noise["angle_noise_deg"]), noise["position_noise_mm"] * 1e-3
    loss, burst = cam.get("loss", 0.0), cam.get("burst")
    if not _number(loss) or (burst is not None and not _number(burst)):
        raise ValueError(f"{source}: camera.loss and camera.burst must be numbers, got "
                         f"{loss!r}, {burst!r}")
    try:
        from rada_model.camera_link import check_link
        loss, burst = check_link(float(loss), None if burst is None else float(burst))
    except ValueError as e:
        raise ValueError(f"{source}: {e}") from None
    camera = CameraConfig(noise_std=(a, a, a, p, p), delay=delay, velocity_span=span, loss=loss,
                          burst=burst)

    # [batteries]
    bat = tables["batteries"]
    for key in bat:
        if key not in BATTERY_KEYS:
            raise ValueError(f"{source}: batteries.{key} is not a battery setting; choose from "
                             f"{', '.join(BATTERY_KEYS)}")
    vals = {}
    for key in BATTERY_KEYS:
        v = bat.get(key, 0.0)
        if not _number(v) or v < 0:
            raise ValueError(f"{source}: batteries.{key} must be a non-negative number, got "
                             f"{v!r}")
        vals[key] = float(v)
    sag = (vals["V_quad_sag_per_min"] / 60.0, vals["V_bat_sag_per_min"] / 60.0)
    return Profile(name=name, params=params, camera=camera, battery_sag=sag,
                   battery_noise_std=vals["reported_noise_V"], base=base,
                   description=description, source=source)


def read_profile(path: str | Path, name: str | None = None) -> Profile:
    """The profile in a TOML file (named after the file's stem unless ``name`` is given).

    Raises
    ------
    ValueError
        The file cannot be read, is not TOML, or does not check (one line, naming the key).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"profile {path}: no such file (built-in profiles: "
                         f"{', '.join(PROFILE_NAMES)})") from None
    except IsADirectoryError:
        raise ValueError(f"profile {path}: it is a directory") from None
    except OSError as e:
        raise ValueError(f"cannot read profile {path}: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise ValueError(f"profile {path} is not UTF-8 text") from None
    return _parse_text(text, str(path), name or path.stem)


def _parse_text(text: str, source: str, name: str) -> Profile:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{source} is not valid TOML: {' '.join(str(e).split())}") from None
    return parse_profile(data, source, name)


def builtin_profile(name: str) -> Profile:
    """The built-in profile ``name`` (one of :data:`PROFILE_NAMES`)."""
    if name not in PROFILE_NAMES:
        raise ValueError(f"unknown profile {name!r}; choose one of {', '.join(PROFILE_NAMES)} "
                         "or give a FILE.toml")
    text = resources.files("static").joinpath("profiles", f"{name}.toml").read_text("utf-8")
    return _parse_text(text, f"static/profiles/{name}.toml", name)


def load_profile(spec: str | Path | Profile) -> Profile:
    """A profile by name (:data:`PROFILE_NAMES`) or from a ``.toml`` file.

    A word without a ``.toml`` suffix or a path separator is a built-in name; anything else is
    a file.

    Raises
    ------
    ValueError
        Unknown name, unreadable or bad file (one line naming the key).
    """
    if isinstance(spec, Profile):
        return spec
    s = str(spec)
    if not s.strip():
        raise ValueError("empty profile name; choose one of "
                         f"{', '.join(PROFILE_NAMES)} or give a FILE.toml")
    is_file = s.lower().endswith(".toml") or "/" in s or "\\" in s
    return read_profile(s) if is_file else builtin_profile(s)


def profile_of_params(params: Params, name: str | None = None) -> Profile:
    """The plant ``params`` as a profile: an ideal camera, batteries that do not sag."""
    params = params.validate()
    base = params.name if params.name in PARAM_SETS else "table-4.5"
    return Profile(name=name or params.name, params=params, base=base,
                   source=f"parameter set {params.name}")


def _toml_value(v, digits: int | None = None) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    s = repr(float(v) if digits is None else float(f"{float(v):.{digits}g}"))
    return s if any(c in s for c in ".en") else s + ".0"


def profile_toml(profile: Profile, header: str = "", comments: dict | None = None,
                 digits: int | None = None) -> str:
    """The profile as a TOML file that :func:`read_profile` reads back to an equal profile.

    Parameters
    ----------
    profile : Profile
    header : str
        Comment lines put first (each prefixed with ``# ``).
    comments : dict, optional
        ``{parameter: text}``: an end-of-line comment for some ``[params]`` keys.
    digits : int, optional
        Round every number to this many significant digits (default: exact).
    """
    def val(v):
        return _toml_value(v, digits)

    comments = comments or {}
    lines = [("# " + h).rstrip() for h in header.splitlines()] if header else []
    if lines:
        lines.append("")
    lines.append(f"base = {_toml_value(profile.base)}")
    if profile.description:
        lines.append(f"description = {_toml_value(profile.description)}")
    overrides = profile.overrides
    for table, keys in (("params", [k for k in overrides if k not in MECHANISMS]),
                        ("mechanisms", [k for k in overrides if k in MECHANISMS])):
        if table == "mechanisms" and not keys:
            continue
        lines += ["", f"[{table}]"]
        for k in keys:
            line = f"{k} = {val(overrides[k])}"
            if k in comments:
                line = f"{line:<28}# {comments[k]}"
            lines.append(line)
    cam = profile.camera
    std = np.asarray(cam.noise_std, dtype=float)
    lines += ["", "[camera]", f"delay = {int(cam.delay)}",
              f"angle_noise_deg = {val(math.degrees(float(std[0])))}",
              f"position_noise_mm = {val(float(std[3]) * 1e3)}",
              *([f"velocity_samples = {int(cam.velocity_span)}"]
                if cam.velocity_span != 1 else []),
              *([f"loss = {val(float(cam.loss))}"] if cam.loss else []),
              *([f"burst = {val(float(cam.burst))}"] if cam.burst is not None else []),
              "", "[batteries]",
              f"V_quad_sag_per_min = {val(profile.battery_sag[0] * 60.0)}",
              f"V_bat_sag_per_min = {val(profile.battery_sag[1] * 60.0)}",
              f"reported_noise_V = {val(profile.battery_noise_std)}", ""]
    return "\n".join(lines)


__all__ = ["MAX_DELAY", "PROFILE_NAMES", "Profile", "builtin_profile", "load_profile",
           "parse_profile", "profile_of_params", "profile_toml", "read_profile"]
