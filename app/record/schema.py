"""The recordings' schema: entity paths, units, timelines, the default blueprint, 3D poses.

This module is the contract between the recorder and everything that reads a recording
(``rada review``, ``rada compare``, ``rada export``, the tests): one entity per signal, named
with :mod:`rada_model.names` (``/<src>/theta``, ``/ref/xdot_ref``, ``/real/link/lost``, ...),
``sim_time`` on every row (and ``robot_time`` on the robot's), the data in SI with the unit in
each series' display name, and the references and batteries logged on change
(:data:`HELD_GROUPS`: a reader holds each value until the next row). The full table, the
timelines and the 3D frames are ``docs/recordings.md``. The 3D scene is drawn z-up from the
model's z-down earth frame (``rada_model.kinematics``), the simulator posed from its true state,
the robot from its measurements.
"""

from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from rada_model.kinematics import (
    point_z_up,
    quat_wxyz_from_matrices,
    rot_ep,
    rot_er,
    rotation_z_up,
    wheel_positions,
    wxyz_to_xyzw,
)
from rada_model.names import (
    BATTERY_NAMES,
    INPUT_NAMES,
    MOTOR_NAMES,
    N_STATE,
    OUTPUT_NAMES,
    POSITION_NAMES,
    REF_NAMES,
    STATE_NAMES,
    State,
)
from rada_model.parameters import Params

MODES = ("sim", "scenario", "hardware")
SOURCES = ("sim", "real")
APP_ID = "rada_console"
SIM_TIME = "sim_time"
ROBOT_TIME = "robot_time"

OUTPUT_UNITS = ("rad", "rad", "rad", "m/s", "m/s")
CMD_UNIT = "PWM"


def _state_unit(s: State) -> str:
    if s in (State.X, State.Y):
        return "m"
    if s in (State.XDOT, State.YDOT):
        return "m/s"
    if s in (State.PHIDOT, State.THETADOT, State.PSIDOT, State.OMEGA1, State.OMEGA2, State.OMEGA3,
             State.OMEGA4):
        return "rad/s"
    return "rad"


STATE_UNITS = tuple(_state_unit(s) for s in State)

MOCAP_NAMES = ("x", "y", "z", "phi", "theta", "psi")
"""A motion-capture pose (``/mocap/<name>``, hardware mode): earth-frame position [m] (z down)
and the Euler angles of ``L_EP`` [rad] of the rigid body followed."""
MOCAP_UNITS = ("m", "m", "m", "rad", "rad", "rad")

LINK_NAMES = ("link/lost", "link/dropped")
"""The robot's link counters beside each accepted telemetry packet: telemetry packets lost so
far (sequence numbers never accepted) and datagrams dropped so far (every reason)."""

# Sample groups: (group, entity sub-paths, units). The one table of what a source logs.
GROUPS: tuple[tuple[str, tuple[str, ...], tuple[str, ...]], ...] = (
    ("y", OUTPUT_NAMES, OUTPUT_UNITS),
    ("positions", POSITION_NAMES, ("m", "m")),
    ("U", INPUT_NAMES, (CMD_UNIT,) * len(INPUT_NAMES)),
    ("motors", tuple("motors/" + n for n in MOTOR_NAMES), (CMD_UNIT,) * len(MOTOR_NAMES)),
    ("batteries", BATTERY_NAMES, ("V", "V")),
    ("state", tuple("state/" + n for n in STATE_NAMES), STATE_UNITS),
    ("link", LINK_NAMES, ("packets", "packets")),
)
HELD_GROUPS = ("batteries",)
"""Groups logged on change, as the references are (see the module docstring)."""
GROUP_SIZES = {"y": len(OUTPUT_NAMES), "positions": 2, "U": len(INPUT_NAMES),
               "motors": len(MOTOR_NAMES), "batteries": 2, "state": N_STATE,
               "link": len(LINK_NAMES)}
ONLY_SOURCE = {"state": "sim", "link": "real"}
"""Groups only one source logs: the simulator's full state; the robot link's counters."""

COLORS = {"sim": (31, 119, 180), "real": (255, 127, 14), "ref": (110, 110, 110),
          "mocap": (44, 160, 44)}
SOURCE_WORDS = {"sim": "simulation", "real": "robot", "ref": "reference", "mocap": "mocap"}
SIGNAL_COLORS = {
    "u_phi": (214, 39, 40), "u_theta": (44, 160, 44), "u_psi": (148, 103, 189),
    "u_x": (140, 86, 75), "u_y": (227, 119, 194),
    "motors/u1": (31, 119, 180), "motors/u2": (23, 190, 207), "motors/u3": (57, 59, 121),
    "motors/u4": (107, 174, 214), "motors/uw1": (255, 127, 14), "motors/uw2": (214, 39, 40),
    "motors/uw3": (140, 86, 75), "motors/uw4": (188, 189, 34),
    "V_quad": (214, 39, 40), "V_bat": (44, 160, 44),
    "link/lost": (214, 39, 40), "link/dropped": (110, 110, 110),
}
"""The colour of a signal that shares a plot with others of its source (the commands, the
motors, the batteries, the link): the plots keep no legend over their data, their names say
which colour is which."""
WIDTHS = {"real": 2.0, "sim": 1.0, "ref": 1.0, "mocap": 1.5}
"""Line widths in a hardware recording: the robot wide, its shadow simulation thin."""
DEG = "deg"
"""The review's angle series in degrees live under ``/deg/<src>/<name>``
(``app.review.degrees``; never in a recording of the console)."""
ANGLE_NAMES = OUTPUT_NAMES[:3]
"""The angles a person reads in degrees: roll phi, pitch theta, yaw psi."""
EYE = {"position": (3.3, 2.5, 2.0), "look_target": (0.4, -0.4, 0.85)}
"""The 3D view's first eye (drawing frame, z up, metres): from the front right and above, far
enough to show the whole robot (its 1.9 m mast and the propellers) and the 3.5 m a step test
drives on either axis."""


# ---------------------------------------------------------------------------- paths, blueprint
def entity(source: str, name: str) -> str:
    """The entity path of signal ``name`` of ``source`` ('sim', 'real' or 'ref')."""
    return f"/{source}/{name}"


def sources_of(mode: str) -> tuple[str, ...]:
    return ("real", "sim") if mode == "hardware" else ("sim",)


def degree_entity(source: str, name: str) -> str:
    """The review's degree series of angle ``name`` of ``source`` (``/deg/sim/theta``)."""
    return f"/{DEG}/{source}/{name}"


def degree_paths() -> dict[str, str]:
    """Every angle the recordings log (in radians) -> its review series in degrees."""
    out = {}
    for src in ("sim", "real", "mocap"):
        for name in ANGLE_NAMES:
            out[entity(src, name)] = degree_entity(src, name)
    for name in REF_NAMES[:3]:
        out[entity("ref", name)] = degree_entity("ref", name)
    return out


def degree_style(source_path: str) -> rr.SeriesLines:
    """The style of the degree series of the recorded angle ``source_path``."""
    src, _, name = source_path.strip("/").partition("/")
    label = f"{name} [deg]" + ("" if src == "ref" else f" ({src})")
    return rr.SeriesLines(names=label, colors=[COLORS[src]], widths=[WIDTHS[src]])


def _key(sources) -> str:
    return ", ".join(f"{SOURCE_WORDS[s]} {c}" for s, c in
                     (("real", "orange"), ("sim", "blue"), ("mocap", "green"),
                      ("ref", "grey")) if s in sources)


def blueprint(mode: str, degrees: bool = False) -> rrb.Blueprint:
    """The default layout for a recording of ``mode`` ('sim', 'scenario' or 'hardware').

    Per axis pair, real against simulation against reference side by side: (x velocity, pitch),
    (y velocity, roll), (yaw, commands U); on the right the 3D scene, from an eye that shows
    the whole robot, and tabs with the motor commands, batteries, the link's counters
    (hardware), parameters and metrics. No plot draws a legend over its data: each plot's name
    says which colour is which (hovering names every series).

    Parameters
    ----------
    mode : str
        'sim', 'scenario' or 'hardware' (only hardware recordings have ``/real``).
    degrees : bool
        The angle plots draw the review's degree series (``/deg/...``,
        ``app.review.degrees``) instead of the recorded radians.

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    if mode not in MODES:
        raise ValueError(f"unknown recorder mode {mode!r}; choose one of {', '.join(MODES)}")
    srcs = sources_of(mode)
    hidden = rrb.PlotLegend(visible=False)

    def series(name: str, label: str) -> rrb.TimeSeriesView:
        col = OUTPUT_NAMES.index(name)
        if degrees and name in ANGLE_NAMES:
            contents = [degree_entity(s, name) for s in srcs] + [
                degree_entity("ref", REF_NAMES[col])]
            unit = "deg"
        else:
            contents = [entity(s, name) for s in srcs] + [entity("ref", REF_NAMES[col])]
            unit = OUTPUT_UNITS[col]
        return rrb.TimeSeriesView(name=f"{label} [{unit}]: {_key(list(srcs) + ['ref'])}",
                                  origin="/", contents=contents, plot_legend=hidden)

    def colours(names) -> str:
        return ", ".join(f"{n.split('/')[-1]} {_colour_word(SIGNAL_COLORS[n])}" for n in names)

    widths = "; robot wide, simulation thin" if "real" in srcs else ""
    x_pair = rrb.Horizontal(series("xdot", "x velocity"), series("theta", "pitch theta"))
    y_pair = rrb.Horizontal(series("ydot", "y velocity"), series("phi", "roll phi"))
    commands = rrb.TimeSeriesView(
        name=f"commands U [{CMD_UNIT}]: {colours(INPUT_NAMES)}{widths}", origin="/",
        contents=[entity(s, n) for s in srcs for n in INPUT_NAMES], plot_legend=hidden)
    yaw_pair = rrb.Horizontal(series("psi", "yaw psi"), commands)
    scene = rrb.Spatial3DView(name="robots: " + _key(list(srcs)
                                                      + (["mocap"] if "real" in srcs else [])),
                              origin="/",
                              contents=[entity(s, "robot/**") for s in srcs]
                              + ([entity("mocap", "robot/**")] if "real" in srcs else []),
                              line_grid=rrb.LineGrid3D(visible=True, spacing=0.5),
                              eye_controls=rrb.EyeControls3D(**EYE))
    motor_names = ["motors/" + n for n in MOTOR_NAMES]
    motors = rrb.TimeSeriesView(name=f"motors [{CMD_UNIT}]: {colours(motor_names)}{widths}",
                                origin="/", contents=[entity(s, "motors/**") for s in srcs],
                                plot_legend=hidden)
    batteries = rrb.TimeSeriesView(name=f"batteries [V]: {colours(BATTERY_NAMES)}{widths}",
                                   origin="/",
                                   contents=[entity(s, n) for s in srcs for n in BATTERY_NAMES],
                                   plot_legend=hidden)
    link = ([rrb.TimeSeriesView(name=f"link [packets]: {colours(LINK_NAMES)}", origin="/",
                                contents=[entity("real", n) for n in LINK_NAMES],
                                plot_legend=hidden),
             rrb.TimeSeriesView(name="mocap against the robot [m]: x, y; robot orange, mocap "
                                     "green (x the darker)", origin="/",
                                contents=[entity(s, n) for s in ("real", "mocap")
                                          for n in POSITION_NAMES], plot_legend=hidden)]
            if "real" in srcs else [])
    tabs = rrb.Tabs(motors, batteries, *link,
                    rrb.TextDocumentView(name="parameters", origin="/params"),
                    rrb.TextDocumentView(name="metrics", origin="/metrics"),
                    rrb.TextLogView(name="events", origin="/events"))
    root = rrb.Horizontal(rrb.Vertical(x_pair, y_pair, yaw_pair),
                          rrb.Vertical(scene, tabs, row_shares=[3, 2]),
                          column_shares=[3, 2])
    return rrb.Blueprint(root, rrb.TimePanel(timeline=SIM_TIME), collapse_panels=False)


COLOUR_WORDS = {(214, 39, 40): "red", (44, 160, 44): "green", (148, 103, 189): "purple",
                (140, 86, 75): "brown", (227, 119, 194): "pink", (31, 119, 180): "blue",
                (23, 190, 207): "cyan", (57, 59, 121): "navy", (107, 174, 214): "light blue",
                (255, 127, 14): "orange", (188, 189, 34): "olive", (110, 110, 110): "grey"}


def _colour_word(rgb) -> str:
    return COLOUR_WORDS[tuple(rgb)]


# ---------------------------------------------------------------------------- poses
def poses(angles: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drawing-frame (z-up) poses of the cart and mast for rows of (phi, theta, psi) and (x, y).

    Parameters
    ----------
    angles : (n, 3) array
        Roll, pitch, yaw [rad] per row.
    xy : (n, 2) array
        Earth-frame cart position [m] per row.

    Returns
    -------
    translation : (n, 3) array
        Cart position in the drawing frame ``(x, -y, 0)``.
    cart_q, mast_q : (n, 4) arrays
        xyzw quaternions of the cart (yaw) and of the mast (``L_EP``), in the drawing frame.
    """
    angles = np.asarray(angles, dtype=float)
    n = angles.shape[0]
    translation = point_z_up(np.column_stack([xy, np.zeros(n)]))
    phi, theta, psi = angles[:, 0], angles[:, 1], angles[:, 2]
    cart = rotation_z_up(np.moveaxis(rot_er(psi), -1, 0))  # (n, 3, 3), all rows at once
    mast = rotation_z_up(np.moveaxis(rot_ep(phi, theta, psi), -1, 0))
    return (translation, wxyz_to_xyzw(quat_wxyz_from_matrices(cart)),
            wxyz_to_xyzw(quat_wxyz_from_matrices(mast)))


def params_markdown(params: Params) -> str:
    lines = [f"# RADA parameters: set `{params.name}` (rod inertia: {params.rod_inertia})", "",
             "| name | value | unit | source |", "|---|---:|---|---|"]
    for name, value, unit, source in params.table():
        val = f"{value:.6g}" if isinstance(value, float) else str(value)
        lines.append(f"| {name} | {val} | {unit} | {source} |")
    return "\n".join(lines)


def metrics_markdown(name: str, metrics: dict) -> str:
    lines = [f"# {name}", "", "| metric | value |", "|---|---:|"]
    for key, value in metrics.items():
        if isinstance(value, float):
            val = f"{value:.6g}"
        elif isinstance(value, (list, tuple, np.ndarray)):
            val = ", ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in value)
        else:
            val = str(value)
        lines.append(f"| {key} | {val} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- static entities
def log_static_scene(rec: rr.RecordingStream, source: str, params: Params) -> None:
    color = COLORS[source]
    cart_h = 0.02
    rec.log(entity(source, "robot/cart"),
            rr.Cylinders3D(lengths=[cart_h], radii=[params.R_r], centers=[[0.0, 0.0, -params.r_w]],
                           colors=[color], fill_mode="solid"), static=True)
    wheel_xy = point_z_up(np.column_stack([wheel_positions(params.R_r), np.zeros(4)]))[:, :2]
    axes = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    rec.log(entity(source, "robot/cart/wheels"),
            rr.Cylinders3D(lengths=[0.02] * 4, radii=[params.r_w] * 4,
                           centers=[[x, y, -params.r_w] for x, y in wheel_xy],
                           rotation_axis_angles=[rr.RotationAxisAngle(axis=a, degrees=90.0)
                                                 for a in axes],
                           colors=[(60, 60, 60)] * 4), static=True)
    rec.log(entity(source, "robot/mast"),
            rr.LineStrips3D([[[0.0, 0.0, 0.0], [0.0, 0.0, params.l]]], radii=[params.r_rod],
                            colors=[color], labels=[source], show_labels=False), static=True)
    half = 0.12
    rec.log(entity(source, "robot/mast/quad"),
            rr.Boxes3D(centers=[[0.0, 0.0, params.l + params.l_quad / 2.0]],
                       half_sizes=[[half, half, params.l_quad / 2.0]], colors=[color],
                       fill_mode="solid"), static=True)
    rec.log(entity(source, "robot/mast/propellers"),
            rr.Points3D([[half, 0, params.h_top], [0, -half, params.h_top],
                         [-half, 0, params.h_top], [0, half, params.h_top]],
                        radii=[0.02], labels=["1", "2", "3", "4"], colors=[color]), static=True)


def log_static_outline(rec: rr.RecordingStream, source: str, params: Params) -> None:
    """The outline a pose without a full robot is drawn as: the cart's rim and the mast."""
    color = COLORS[source]
    a = np.linspace(0.0, 2.0 * np.pi, 49)
    rim = np.column_stack([params.R_r * np.cos(a), params.R_r * np.sin(a), np.zeros_like(a)])
    rec.log(entity(source, "robot/cart"), rr.LineStrips3D([rim], colors=[color], radii=[0.005]),
            static=True)
    rec.log(entity(source, "robot/mast"),
            rr.LineStrips3D([[[0.0, 0.0, 0.0], [0.0, 0.0, params.l]]], colors=[color],
                            radii=[0.005], labels=[source], show_labels=False), static=True)


def series_style(source: str, name: str, unit: str, mode: str) -> rr.SeriesLines:
    """A recorded series' name and line: the source's colour (a signal that shares its plot
    with others of its source its own, :data:`SIGNAL_COLORS`), the robot wide in a hardware
    recording."""
    label = name.split("/")[-1]
    color = SIGNAL_COLORS.get(name, COLORS[source])
    if source == "mocap" or name in POSITION_NAMES:
        color = COLORS[source] if name != "y" else tuple(
            int(round(c + (255 - c) * 0.45)) for c in COLORS[source])
    width = WIDTHS[source] if mode == "hardware" else 1.5
    return rr.SeriesLines(names=f"{label} [{unit}] ({source})", colors=[color], widths=[width])


def log_static_styling(rec: rr.RecordingStream, mode: str) -> None:
    for source in sources_of(mode):
        for group, names, units in GROUPS:
            if ONLY_SOURCE.get(group, source) != source:
                continue
            for name, unit in zip(names, units, strict=False):
                rec.log(entity(source, name), series_style(source, name, unit, mode),
                        static=True)
    if mode == "hardware":
        for name, unit in zip(MOCAP_NAMES, MOCAP_UNITS, strict=False):
            rec.log(entity("mocap", name), series_style("mocap", name, unit, mode), static=True)
    for name, unit in zip(REF_NAMES, OUTPUT_UNITS, strict=False):
        rec.log(entity("ref", name), rr.SeriesLines(names=f"{name} [{unit}]",
                                                    colors=[COLORS["ref"]], widths=[1.0]),
                static=True)
