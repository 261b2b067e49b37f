"""The keyboard's and gamepad's settings (app/console/drive.py): the file's names, its checks,
and raw input turned into what the driver asks for."""

import math

import pytest

from app.console.drive import DriveConfig, from_mapping, read_drive_config

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure

FILE = """
enable_button = 6
enable_turbo_button = 7
dead_band = 0.2
keyboard = false
axis_linear = {x = 3, y = 2}
axis_angular = {yaw = 0}
scale_linear = {x = 0.3, y = -0.25}
scale_linear_turbo = {x = 0.5, y = 0.5}
scale_angular = {yaw = 30}
scale_angular_turbo = {yaw = 60.0}
"""


def test_a_settings_file_uses_teleop_twist_joys_names(tmp_path):
    f = tmp_path / "pad.toml"
    f.write_text(FILE)
    c = read_drive_config(f)
    assert (c.enable_button, c.enable_turbo_button, c.dead_band, c.keyboard) == (6, 7, 0.2, False)
    assert (c.axis_x, c.axis_y, c.axis_yaw) == (3, 2, 0)
    assert (c.speed_x, c.speed_y, c.turbo_x, c.turn_rate_deg, c.turbo_turn_rate_deg) == \
        (0.3, -0.25, 0.5, 30.0, 60.0)
    assert read_drive_config(_write(tmp_path, "")) == DriveConfig()  # every key optional


def _write(tmp_path, text):
    f = tmp_path / "x.toml"
    f.write_text(text)
    return f


@pytest.mark.parametrize("text, words", [
    ("enable_button = 20", "enable_button must be a button number 0..16"),
    ("enable_button = 1.5", "enable_button must be a button number"),
    ("dead_band = 0.95", "dead_band must be between 0 and 0.9"),
    ("scale_linear = {x = 0.8}", "scale_linear.x must be within +-0.5 m/s"),
    ("scale_angular_turbo = {yaw = 120}", "scale_angular_turbo.yaw must be within +-90 deg/s"),
    ("axis_linear = {x = 9}", "axis_linear.x must be an axis number 0..7"),
    ("axis_linear = {z = 1}", "unknown setting axis_linear.z"),
    ("turbo = 5", "unknown setting 'turbo'"),
    ("keyboard = 1", "keyboard must be true or false"),
    ("scale_linear = {x = 0.2", "is not valid TOML"),
])
def test_a_bad_setting_is_one_line_naming_it(tmp_path, text, words):
    with pytest.raises(ValueError, match=None) as e:
        read_drive_config(_write(tmp_path, text))
    msg = str(e.value)
    assert words in msg and "\n" not in msg.strip(), msg
    assert "x.toml" in msg


def test_a_missing_file_is_one_line(tmp_path):
    with pytest.raises(ValueError, match="cannot read teleop settings file"):
        read_drive_config(tmp_path / "none.toml")


def test_raw_input_to_a_command():
    c = DriveConfig()
    assert c.command(("KeyW",)).vx == c.speed_x and c.command(("KeyS",)).vx == -c.speed_x
    assert c.command(("KeyA",)).vy == -c.speed_y and c.command(("ArrowRight",)).vy == c.speed_y
    assert c.command(("KeyE",)).rate == pytest.approx(math.radians(c.turn_rate_deg))
    assert c.command(("KeyQ", "ShiftRight")).rate == pytest.approx(
        -math.radians(c.turbo_turn_rate_deg))
    assert c.command(("Space",)).hold and not c.command(("KeyW",)).hold
    assert not c.command(("KeyW", "KeyS")).moving
    # the browser's verticals are down positive: up on the left stick is +x
    assert c.command(axes=(0.0, -1.0)).vx == pytest.approx(c.speed_x)
    assert c.command(axes=(0.0, 0.0999)).vx == 0.0  # inside the band
    assert c.command(axes=(0.0, -0.55)).vx == pytest.approx(0.5 * c.speed_x)  # past it
    assert c.command(axes=(float("nan"), 2.0)).vx == -c.speed_x  # clipped; NaN is rest
    buttons = [0.0] * 6
    buttons[c.enable_button] = 0.9
    d = c.command(axes=(0.0, -1.0), buttons=buttons)
    assert d.hold and d.source == "gamepad" and not d.turbo
    buttons[c.enable_turbo_button] = 1.0
    assert c.command(axes=(0.0, -1.0), buttons=buttons).vx == pytest.approx(c.turbo_x)
    off = DriveConfig(keyboard=False)
    assert not off.command(("KeyW",)).moving and off.command(("Space",)).hold
    inverted = from_mapping({"scale_linear": {"x": -0.2}})
    assert inverted.command(("KeyW",)).vx == pytest.approx(-0.2)
