"""Plant profiles as files (rada_model/profiles.py, static/profiles/): loading, writing back,
every bad-file case as one line naming the key (exit 2 through the command line), and
``--profile`` taken by every command that simulates a plant."""

import json
import math
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from rada_model.parameter_sets import parameter_set
from rada_model.profiles import (
    PROFILE_NAMES,
    Profile,
    load_profile,
    parse_profile,
    profile_of_params,
    profile_toml,
    read_profile,
)
from tests import clirun

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = """\
base = "table-4.6"
[params]
x_cm = 0.004
y_cm = -0.003
V_bat = 7.4
[camera]
delay = 1
angle_noise_deg = 0.05
position_noise_mm = 0.2
[batteries]
V_quad_sag_per_min = 0.1
V_bat_sag_per_min = 0.05
reported_noise_V = 0.01
"""


rada = partial(clirun.rada, check=False)


def test_the_issues_example_loads(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text(EXAMPLE)
    p = load_profile(str(f))
    assert p.name == "mine" and p.base == "table-4.6" and p.source == str(f)
    t46 = parameter_set("table-4.6")
    assert p.params.K_Vw == t46.K_Vw and p.params.mu_ry == t46.mu_ry
    assert (p.params.x_cm, p.params.y_cm, p.params.V_bat) == (0.004, -0.003, 7.4)
    assert p.camera.delay == 1
    np.testing.assert_allclose(p.camera.noise_std, [math.radians(0.05)] * 3 + [2e-4] * 2)
    np.testing.assert_allclose(p.battery_sag, [0.1 / 60, 0.05 / 60])
    assert p.battery_noise_std == 0.01
    np.testing.assert_allclose(p.batteries(600.0), [p.params.V_quad - 1.0, 6.9])
    np.testing.assert_allclose(p.battery_series(3, 30.0), [p.batteries(0), p.batteries(30),
                                                           p.batteries(60)])


def test_builtin_profiles_and_the_defaults_of_a_bare_file(tmp_path):
    for name in PROFILE_NAMES:
        p = load_profile(name)
        assert p.name == name and p.source == f"static/profiles/{name}.toml"
    ideal = load_profile("ideal")
    assert ideal.params == parameter_set("table-4.5")
    assert ideal.camera.delay == 0 and not any(ideal.camera.noise_std)
    assert ideal.battery_sag == (0.0, 0.0) and ideal.battery_noise_std == 0.0
    bare = tmp_path / "bare.toml"
    bare.write_text("")
    b = load_profile(bare)
    assert b.params == parameter_set("table-4.5") and b.camera.delay == 0
    assert profile_of_params(parameter_set("table-4.6")).params == parameter_set("table-4.6")


@pytest.mark.parametrize("name", PROFILE_NAMES + ("example",))
def test_a_written_profile_reads_back_equal(tmp_path, name):
    if name == "example":
        (tmp_path / "ex.toml").write_text(EXAMPLE)
        p = load_profile(tmp_path / "ex.toml")
    else:
        p = load_profile(name)
    out = tmp_path / "again.toml"
    out.write_text(profile_toml(p, header="made by a test\nsecond line",
                                comments={"V_bat": "batteries at the start"}))
    text = out.read_text()
    assert text.startswith("# made by a test\n# second line\n")
    q = read_profile(out, name=p.name)
    assert q.params == p.params and q.camera == p.camera and q.base == p.base
    np.testing.assert_allclose(q.battery_sag, p.battery_sag, rtol=1e-12)
    assert q.battery_noise_std == p.battery_noise_std


BAD = [
    ('colour = "red"', "unknown key 'colour'"),
    ('base = "table-4.7"', "base 'table-4.7' is not a parameter set"),
    ("base = 4.5", "base must be the name of a parameter set"),
    ("params = 3", "params must be a table"),
    ("[params]\nwheel_radius = 0.03", "params.wheel_radius is not a parameter"),
    ("[params]\nname = 'x'", "params.name is not a parameter"),
    ("[params]\nM_c = 3.0", "params.M_c is derived"),
    ('[params]\nV_bat = "7.4"', "params.V_bat must be a finite number"),
    ("[params]\nV_bat = true", "params.V_bat must be a finite number"),
    ("[params]\nV_bat = nan", "params.V_bat must be a finite number"),
    ("[params]\nV_bat = -7.4", "parameter V_bat must be positive"),
    ("[params]\nmu_rx = -0.1", "parameter mu_rx must not be negative"),
    ("[params]\neta_m = 1.2", "eta_m and eta_g are efficiencies"),
    ('[params]\nrod_inertia = "bent"', "params.rod_inertia must be one of"),
    ("[camera]\nlag = 1", "camera.lag is not a camera setting"),
    ("[camera]\ndelay = 1.5", "camera.delay must be an integer"),
    ("[camera]\ndelay = -1", "camera.delay must be an integer"),
    ("[camera]\ndelay = 500", "camera.delay must be an integer"),
    ("[camera]\nangle_noise_deg = -0.05", "camera.angle_noise_deg must be a non-negative"),
    ('[camera]\nposition_noise_mm = "0.2"', "camera.position_noise_mm must be a non-negative"),
    ("[batteries]\nV_bat_sag_per_min = -0.05", "batteries.V_bat_sag_per_min must be a non-neg"),
    ("[batteries]\nreported_noise = 0.01", "batteries.reported_noise is not a battery setting"),
    ("[params\nV_bat = 7.4", "is not valid TOML"),
]


@pytest.mark.parametrize("text,message", BAD)
def test_bad_files_are_refused_naming_the_key(tmp_path, text, message):
    f = tmp_path / "bad.toml"
    f.write_text(text + "\n")
    with pytest.raises(ValueError) as e:
        load_profile(f)
    assert message in str(e.value) and str(f) in str(e.value)
    assert "\n" not in str(e.value)


def test_unreadable_files_and_unknown_names(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        load_profile(tmp_path / "missing.toml")
    with pytest.raises(ValueError, match="unknown profile 'realistic'"):
        load_profile("realistic")
    with pytest.raises(ValueError, match="is a directory"):
        load_profile(str(tmp_path) + "/")
    (tmp_path / "latin.toml").write_bytes(b"description = '\xe9'\n")
    with pytest.raises(ValueError, match="not UTF-8"):
        load_profile(tmp_path / "latin.toml")
    with pytest.raises(ValueError, match="a profile is a TOML document"):
        parse_profile([1, 2])


def test_a_bad_profile_is_one_line_and_exit_2_for_every_command(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[camera]\ndelay = 1.5\n")
    runs = [("scenario", "--profile", str(f)),
            ("compare", str(ROOT / "tests/data/none.csv"), "--profile", str(f)),
            ("sim", "--profile", str(f), "--duration", "1"),
            ("hardware", "--telemetry-port", "0", "--robot", "127.0.0.1:9", "--profile", str(f),
             "--duration", "1"),
            ("robot-emulator", "--telemetry-to", "127.0.0.1:9", "--listen", "0", "--profile",
             str(f), "--duration", "1"),
            ("calibrate", str(ROOT / "tests/data/none.csv"), "--profile", str(f))]
    for args in runs:
        r = rada(*args)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "camera.delay" in lines[0] and str(f) in lines[0], (args,
                                                                                       r.stderr)


def test_scenario_flies_the_profile_with_the_nominal_design():
    """The profile changes the plant only: the controller stays designed on Table 4.5."""
    base = json.loads(rada("scenario", "--controller", "pid", "--json").stdout)
    ideal = json.loads(rada("scenario", "--controller", "pid", "--profile", "ideal",
                            "--json").stdout)
    real = json.loads(rada("scenario", "--controller", "pid", "--profile", "reality",
                           "--json").stdout)
    assert base["profile"] is None and ideal["profile"] == "ideal"
    assert real["profile"] == "reality"
    assert ideal["metrics"] == base["metrics"]
    assert real["metrics"] != base["metrics"]
    text = rada("scenario", "--controller", "pid", "--profile", "reality").stdout
    assert "design model table-4.5, plant reality" in text


def test_scenario_camera_and_plant_choices():
    from app.plants import plant_choices, scenario_camera
    from rada_model.simulator import CAMERA_NOISE_TYPICAL, CameraConfig
    real = load_profile("reality")
    assert scenario_camera(None, False) == CameraConfig()
    assert scenario_camera(None, True).noise_std == CAMERA_NOISE_TYPICAL
    assert scenario_camera(real, False) == real.camera
    ideal = load_profile("ideal")
    assert scenario_camera(ideal, True).noise_std == CAMERA_NOISE_TYPICAL
    choices, initial = plant_choices(parameter_set("table-4.5"), None)
    assert list(choices) == ["ideal", "reality"] and initial == "ideal"
    choices, initial = plant_choices(parameter_set("table-4.6"), None)
    assert initial == "model (table-4.6)" and choices[initial].params == parameter_set(
        "table-4.6")
    mine = Profile("mine", parameter_set("table-4.6").replace(x_cm=0.002))
    choices, initial = plant_choices(parameter_set("table-4.5"), mine)
    assert initial == "mine" and choices["mine"] is mine and len(choices) == 3


def test_the_simulator_session_switches_plants(params):
    """The console's "Plant" choice: a reset onto the other profile, its camera, ovality and
    batteries; the controllers stay designed on the thesis's model."""
    from app.console import commands as cm
    from app.console.simcore import SimCore
    from app.plants import plant_choices
    plants, initial = plant_choices(params, None)
    core = SimCore(params, plants=plants, plant=initial)
    try:
        snap = core.snapshot(None)
        assert snap.plant == "ideal" and snap.plants == ("ideal", "reality")
        assert not snap.noise and not snap.ovality
        assert core.loop.plant.params == params and core.loop.plant.camera.delay == 0
        core.apply(cm.SelectPlant(1, "reality"), 0.0)
        real = plants["reality"]
        assert core.plant_name == "reality" and "plant: reality" in core.message
        assert core.loop.plant.params == real.params and core.loop.plant.camera == real.camera
        assert core.noise_on == any(real.camera.noise_std)
        assert core.ovality_on == (real.params.wheel_ovality > 0)
        for k in range(100):
            core.step(k * 0.01)
        np.testing.assert_allclose(core.last.batteries, real.batteries(0.99))
        assert core.snapshot(None).plant == "reality"
        core.apply(cm.SetNoise(1, False), 0.0)
        assert not any(core.loop.plant.camera.noise_std)
        core.apply(cm.SelectPlant(1, "nonsense"), 0.0)
        assert core.plant_name == "reality" and "unknown plant" in core.message
        core.apply(cm.SelectPlant(1, "ideal"), 0.0)
        assert core.loop.plant.params == params and not core.noise_on
        assert core.bank["lqg"] is not None  # the same designs throughout
    finally:
        core.close()


def test_the_hardware_shadow_flies_the_profile(params):
    from app.console.hardware import HardwareCore
    from app.link.protocol import Telemetry
    from app.link.stats import LinkCounts
    real = load_profile("reality")
    core = HardwareCore(params, 0, ("127.0.0.1", 9), plant=real)
    try:
        pkt = Telemetry(y=np.zeros(5), positions=[0.1, 0.2], U=np.zeros(5), motors=np.zeros(8),
                        refs=np.zeros(5), batteries=[14.8, 7.4], controller="lqg", timestamp=1.0)
        core.inbox.append((pkt, 0.0, LinkCounts(1, 0, 0)))  # as the receiver hands it over
        core.step(0.0)
        assert core.shadow.plant.params == real.params
        assert core.shadow.plant.camera == real.camera
    finally:
        core.close()


def test_every_simulating_command_takes_profile():
    from app.cli import build_parser
    ap = build_parser()
    for argv in (["scenario"], ["sim"], ["compare", "x.csv"], ["calibrate", "x.csv"],
                 ["hardware", "--telemetry-port", "1", "--robot", "h:1"],
                 ["robot-emulator", "--telemetry-to", "h:1", "--listen", "1"]):
        args = ap.parse_args(argv + ["--profile", "reality"])
        assert args.profile == "reality", argv


def test_the_docstring_example_loads(tmp_path):
    # Profile's docstring and docs/profiles.md show the same file; it must load as shown
    doc = Profile.__doc__.split("in short::", 1)[1].split("\n\n", 2)[1]
    f = tmp_path / "doc.toml"
    f.write_text("\n".join(line.strip().replace('"..."', '"an example"') for line in
                           doc.splitlines()))
    p = load_profile(str(f))
    assert (p.params.x_cm, p.params.V_bat, p.params.wheel_lag) == (0.004, 7.4, 0.05)
    assert (p.camera.delay, p.camera.loss, p.camera.burst) == (1, 0.05, 3)
    md = (ROOT / "docs" / "profiles.md").read_text().split("```toml\n", 1)[1].split("```")[0]
    keys = {line.split("=")[0].strip() for line in md.splitlines() if "=" in line}
    assert keys == {line.split("=")[0].strip() for line in doc.splitlines() if "=" in line}
