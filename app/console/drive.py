"""Driving with the keyboard and a gamepad: the settings, and raw input turned into commands.

The page reports raw input only (``app.console.inputs``: the keys held and the gamepad's axes
and buttons); this module turns it into what the driver asks for, as ROS's
``teleop_twist_joy`` does with a joystick: an enable button held is the deadman, the sticks'
travel past a dead band is scaled to velocities (a turbo button held: the turbo scales), and
the right stick's travel is a heading rate. A key held counts as a stick pushed all the way.
:class:`app.console.teleop.Teleop` applies the result (rate limits, clamps, the hold, the
heading integrated period by period); nothing here has a clock or a state.

Keys (``KeyboardEvent.code``, the key's place on the keyboard whatever its layout): W/S or the
up/down arrows drive +x/-x, D/A or right/left drive +y/-y (earth frame, as the sliders), E/Q
turn the heading right/left, Shift is the turbo, Space the deadman.

Gamepads in the browser's standard mapping: axes 0 and 2 are the sticks' horizontals (right
positive), 1 and 3 their verticals, which the browser reports down positive and which are
turned around here, so that pushing a stick up or right is positive; buttons 4 and 5 are the
shoulder buttons LB and RB.

A settings file (``rada sim --teleop FILE.toml``, ``rada hardware --teleop FILE.toml``) uses
``teleop_twist_joy``'s names, every key optional::

    enable_button = 4              # held: the deadman (LB)
    enable_turbo_button = 5        # held: the turbo scales (RB)
    dead_band = 0.1                # stick travel ignored around the centre, 0..0.9
    axis_linear = {x = 1, y = 0}   # left stick: vertical -> x, horizontal -> y
    axis_angular = {yaw = 2}       # right stick horizontal -> heading rate
    scale_linear = {x = 0.2, y = 0.2}          # m/s at full travel (or a key held)
    scale_linear_turbo = {x = 0.5, y = 0.5}    # m/s
    scale_angular = {yaw = 45.0}               # deg/s
    scale_angular_turbo = {yaw = 90.0}         # deg/s
    keyboard = true                # the keys drive (false: they move the 3D view's camera)

A negative scale turns an axis around. Anything else (an unknown key, a value out of range)
is refused with one line naming it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

V_LIMIT = 0.5
"""The largest linear scale [m/s] (the teleop velocity limit, ``teleop.V_MAX``)."""
RATE_LIMIT_DEG = 90.0
"""The largest angular scale [deg/s] (the yaw reference's rate limit,
``teleop.YAW_RATE_LIMIT``)."""
MAX_BUTTON = 16
MAX_AXIS = 7
DEADMAN_KEY = "Space"
TURBO_KEYS = ("ShiftLeft", "ShiftRight")
KEYS_X = {"KeyW": 1.0, "ArrowUp": 1.0, "KeyS": -1.0, "ArrowDown": -1.0}
KEYS_Y = {"KeyD": 1.0, "ArrowRight": 1.0, "KeyA": -1.0, "ArrowLeft": -1.0}
KEYS_YAW = {"KeyE": 1.0, "KeyQ": -1.0}
DRIVE_KEYS = tuple(KEYS_X) + tuple(KEYS_Y) + tuple(KEYS_YAW)
"""The keys that drive (and that the page keeps from the 3D view's camera while they do)."""
PRESSED = 0.5
"""A button whose value is above this is pressed (analogue triggers report 0..1)."""


@dataclass(frozen=True)
class DriveConfig:
    """The keyboard's and the gamepad's settings (see the module docstring for each)."""

    enable_button: int = 4
    enable_turbo_button: int = 5
    dead_band: float = 0.1
    axis_x: int = 1
    axis_y: int = 0
    axis_yaw: int = 2
    speed_x: float = 0.2
    speed_y: float = 0.2
    turbo_x: float = 0.5
    turbo_y: float = 0.5
    turn_rate_deg: float = 45.0
    turbo_turn_rate_deg: float = 90.0
    keyboard: bool = True

    def validate(self, where: str = "teleop settings") -> DriveConfig:
        """The settings, or a ``ValueError`` naming the first one out of range."""
        for name in ("enable_button", "enable_turbo_button"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v <= MAX_BUTTON:
                raise ValueError(f"{where}: {name} must be a button number 0..{MAX_BUTTON}, "
                                 f"got {v!r}")
        for name in ("axis_x", "axis_y", "axis_yaw"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v <= MAX_AXIS:
                raise ValueError(f"{where}: {_toml_name(name)} must be an axis number "
                                 f"0..{MAX_AXIS}, got {v!r}")
        if not _number(self.dead_band) or not 0.0 <= self.dead_band <= 0.9:
            raise ValueError(f"{where}: dead_band must be between 0 and 0.9, got "
                             f"{self.dead_band!r}")
        for name in ("speed_x", "speed_y", "turbo_x", "turbo_y"):
            v = getattr(self, name)
            if not _number(v) or abs(v) > V_LIMIT:
                raise ValueError(f"{where}: {_toml_name(name)} must be within "
                                 f"+-{V_LIMIT:g} m/s, got {v!r}")
        for name in ("turn_rate_deg", "turbo_turn_rate_deg"):
            v = getattr(self, name)
            if not _number(v) or abs(v) > RATE_LIMIT_DEG:
                raise ValueError(f"{where}: {_toml_name(name)} must be within "
                                 f"+-{RATE_LIMIT_DEG:g} deg/s, got {v!r}")
        if not isinstance(self.keyboard, bool):
            raise ValueError(f"{where}: keyboard must be true or false, got {self.keyboard!r}")
        return self

    def with_values(self, **values) -> DriveConfig:
        """A copy with some settings changed, checked."""
        return replace(self, **values).validate()

    # ---------------------------------------------------------------- raw input -> command
    def stick(self, axes, i: int) -> float:
        """Axis ``i`` of the raw axes: up and right positive, the dead band taken out and the
        rest rescaled to 0..1 (so the command starts from zero at the band's edge)."""
        if i >= len(axes):
            return 0.0
        v = float(axes[i])
        if not math.isfinite(v):
            return 0.0
        v = max(-1.0, min(1.0, v))
        if i % 2 == 1:  # the standard mapping's verticals: down positive in the browser
            v = -v
        db = self.dead_band
        if abs(v) <= db:
            return 0.0
        return math.copysign((abs(v) - db) / (1.0 - db), v)

    @staticmethod
    def pressed(buttons, i: int) -> bool:
        return i < len(buttons) and float(buttons[i]) > PRESSED

    def command(self, keys=(), axes=(), buttons=()) -> Drive:
        """What raw input asks for: ``keys`` (codes held), a gamepad's ``axes`` and
        ``buttons`` (values; none without a gamepad)."""
        held = set(keys) if self.keyboard else ({DEADMAN_KEY} & set(keys))
        turbo = bool(held & set(TURBO_KEYS)) or self.pressed(buttons, self.enable_turbo_button)
        kx = _clip1(sum(v for k, v in KEYS_X.items() if k in held))
        ky = _clip1(sum(v for k, v in KEYS_Y.items() if k in held))
        kr = _clip1(sum(v for k, v in KEYS_YAW.items() if k in held))
        sx, sy, sr = (self.stick(axes, self.axis_x), self.stick(axes, self.axis_y),
                      self.stick(axes, self.axis_yaw))
        x = _clip1(kx + sx)
        y = _clip1(ky + sy)
        r = _clip1(kr + sr)
        speed_x = self.turbo_x if turbo else self.speed_x
        speed_y = self.turbo_y if turbo else self.speed_y
        rate = self.turbo_turn_rate_deg if turbo else self.turn_rate_deg
        source = ("gamepad" if (sx or sy or sr or self.pressed(buttons, self.enable_button))
                  else "keyboard")
        return Drive(vx=x * speed_x, vy=y * speed_y, rate=math.radians(r * rate),
                     hold=DEADMAN_KEY in held or self.pressed(buttons, self.enable_button),
                     turbo=turbo, source=source)


@dataclass(frozen=True)
class Drive:
    """What one report of raw input asks for."""

    vx: float = 0.0
    """x velocity [m/s, earth frame]."""
    vy: float = 0.0
    rate: float = 0.0
    """Heading rate [rad/s]."""
    hold: bool = False
    """The deadman (Space, the enable button) is held."""
    turbo: bool = False
    source: str = "keyboard"

    @property
    def moving(self) -> bool:
        return bool(self.vx or self.vy or self.rate)


def _clip1(v: float) -> float:
    return max(-1.0, min(1.0, v))


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


TOML_KEYS = {
    "enable_button": "enable_button", "enable_turbo_button": "enable_turbo_button",
    "dead_band": "dead_band", "keyboard": "keyboard",
    ("axis_linear", "x"): "axis_x", ("axis_linear", "y"): "axis_y",
    ("axis_angular", "yaw"): "axis_yaw",
    ("scale_linear", "x"): "speed_x", ("scale_linear", "y"): "speed_y",
    ("scale_linear_turbo", "x"): "turbo_x", ("scale_linear_turbo", "y"): "turbo_y",
    ("scale_angular", "yaw"): "turn_rate_deg",
    ("scale_angular_turbo", "yaw"): "turbo_turn_rate_deg",
}
"""The settings file's names (``teleop_twist_joy``'s) for each field."""


def _toml_name(field_name: str) -> str:
    for key, name in TOML_KEYS.items():
        if name == field_name:
            return key if isinstance(key, str) else f"{key[0]}.{key[1]}"
    return field_name


def from_mapping(data: dict, where: str = "teleop settings") -> DriveConfig:
    """The settings of a parsed file (module docstring), checked; ``ValueError`` names the
    first unknown key or bad value."""
    values = {}
    for key, value in data.items():
        if isinstance(value, dict):
            for sub, v in value.items():
                name = TOML_KEYS.get((key, sub))
                if name is None:
                    raise ValueError(f"{where}: unknown setting {key}.{sub}")
                values[name] = v
        else:
            name = TOML_KEYS.get(key)
            if name is None or not isinstance(key, str):
                known = sorted({k if isinstance(k, str) else k[0] for k in TOML_KEYS})
                raise ValueError(f"{where}: unknown setting {key!r} (known: "
                                 f"{', '.join(known)})")
            values[name] = value
    for name in ("speed_x", "speed_y", "turbo_x", "turbo_y", "turn_rate_deg",
                 "turbo_turn_rate_deg", "dead_band"):
        if name in values and _number(values[name]):
            values[name] = float(values[name])
    return DriveConfig(**values).validate(where)


def read_drive_config(path) -> DriveConfig:
    """The settings file ``path`` (``--teleop FILE.toml``), checked."""
    from controllers.weights import read_toml
    return from_mapping(read_toml(path, "teleop settings file"), f"teleop settings {path}")


FIELDS = tuple(f.name for f in fields(DriveConfig))
