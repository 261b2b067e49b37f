"""The RADA robot drawn in 3D with viser, every size derived from the parameters.

The model works in the thesis's earth frame E with z along gravity (down); viser draws in a z-up
world. ``rada_model.kinematics.point_z_up`` and ``rotation_z_up`` are the one place that conversion
happens (the recordings use them too): a model point ``(x, y, z)`` is drawn at ``(x, -y, -z)`` and
a rotation ``R`` as ``Rx(pi) R Rx(pi)^T`` (docs/conventions.md, "Viewers").

The scene tree of one robot (under ``prefix``, default ``/robot``: the cart, the mast, the
quadrotor cross, the velocity arrows, the trail) is :class:`RobotScene`'s, and every drawn size
is a multiple of a parameter (which: the same docstring). The pivot (model z = 0) is drawn at
viewer z = 0, so the floor lies ``pivot_height(params)`` below it; ``add_environment`` puts the
grid there.
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

import numpy as np

from rada_model.dynamics import omega_steady, pack
from rada_model.kinematics import (
    point_z_up,
    quat_wxyz_from_matrix,
    rot_ep,
    rot_er,
    rotation_z_up,
    wheel_positions,
)
from rada_model.names import N_STATE, Actuator, Output, State
from rada_model.parameters import Params

# ----------------------------------------------------------------------------- display constants
CART_DECK_WHEEL_RADII = 1.5
"""Cart deck thickness in wheel radii r_w."""
CART_GAP_WHEEL_RADII = 0.25
"""Gap between the wheels' tops and the deck's underside, in wheel radii."""
WHEEL_WIDTH_WHEEL_RADII = 0.8
"""Omni wheel width in wheel radii."""
MAST_RADIUS_FACTOR = 1.5
"""The drawn mast radius is this times r_rod (exaggerated for visibility)."""
ARM_LENGTH_LMOT = 4.0
"""Mast axis to propeller centre along an arm, in l_mot."""
PROP_RADIUS_LMOT = 2.0
"""Propeller radius in l_mot."""
SPIN_DISPLAY_FACTOR = 1.0 / 50.0
"""The drawn propeller spins at this fraction of its real speed."""
MAX_SPIN_STEP = math.pi / 4.0
"""Largest drawn blade rotation per update [rad], below the pi/2 aliasing limit of two blades."""
PROP_SPIN_SIGN = (1.0, -1.0, 1.0, -1.0)
"""Drawn spin sense of propellers 1..4 about their outward axis (alternating, as on a quadrotor;
the model only uses the speeds)."""
ARROW_SECONDS = 1.0
"""A velocity arrow is as long as the distance covered in this time [s]."""
MIN_ARROW_SPEED = 1e-3
"""Slower than this [m/s], an arrow is parked (see ``PARKED_LENGTH``)."""
PARKED_LENGTH = 1e-3
"""Length of a parked arrow or trail [m]: a speck under the cart's deck."""
TRAIL_SECONDS = 10.0
"""Length of the drawn path history [s]."""
TRAIL_PERIOD = 0.1
"""Trail sampling and redraw period [s] (10 Hz)."""
PROP_DISK_OPACITY = 0.45
"""Opacity of the swept propeller disks (times the robot's own opacity)."""

LIGHT_HEMISPHERE = 1.6
"""Intensity of the hemisphere light that replaces the environment map in light mode."""

CAMERA_DISTANCE_HEIGHTS = 1.1
"""Default camera distance from mid-height, in robot heights (fits a 75 degree field of view)."""

BACKGROUND = np.array([255.0, 255.0, 255.0])
COLORS: dict[str, tuple[int, int, int]] = {
    "deck": (70, 82, 100),
    "heading": (215, 55, 40),
    "wheel": (35, 35, 38),
    "spoke": (245, 200, 30),
    "motor": (150, 150, 158),
    "mast": (110, 116, 128),
    "pivot": (50, 50, 55),
    "hub": (45, 45, 55),
    "arm": (30, 30, 34),
    "prop_motor": (170, 170, 178),
    "blade": (25, 25, 25),
    "vel": (235, 120, 20),
    "vel_ref": (30, 110, 235),
    "trail": (60, 70, 190),
}
# Propeller disk colours: stopped, at the nominal speed (u_nom), at the maximum speed (u_max).
PROP_COLOR_STOPPED = np.array([120.0, 120.0, 120.0])
PROP_COLOR_NOMINAL = np.array([40.0, 190.0, 80.0])
PROP_COLOR_MAX = np.array([235.0, 45.0, 30.0])
PROP_COLOR_UNKNOWN = (200, 200, 200)

_UP = np.array([0.0, 0.0, 1.0])


# ----------------------------------------------------------------------------- conversions
def rotation_about_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _frame_along(axis: np.ndarray) -> np.ndarray:
    """A rotation whose local z is ``axis`` (horizontal) and local x is the viewer's up."""
    z = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    x = _UP - (_UP @ z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


# ----------------------------------------------------------------------------- geometry
def pivot_height(params: Params) -> float:
    """Height of the mast's pivot (model z = 0, viewer z = 0) above the floor [m].

    Wheel diameter, the gap above the wheels and the deck: ``(2 + gap + deck) r_w``.
    """
    return (2.0 + CART_GAP_WHEEL_RADII + CART_DECK_WHEEL_RADII) * params.r_w


def floor_z(params: Params) -> float:
    """Viewer z of the floor [m] (negative: the floor lies below the pivot)."""
    return -pivot_height(params)


def wheel_positions_robot(params: Params) -> np.ndarray:
    """Wheel contact-plane positions in the robot frame R (model, z down), rows wheels 1..4 [m].

    Wheel 1 at (0, -R_r), 2 at (-R_r, 0), 3 at (0, +R_r), 4 at (+R_r, 0) (eq. 3.25); z is the
    wheel centre's depth below the pivot, ``pivot_height - r_w``.
    """
    z = pivot_height(params) - params.r_w
    return np.column_stack([wheel_positions(params.R_r), np.full(4, z)])


WHEEL_DRIVE_ROBOT = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Drive direction of wheels 1..4 in the robot frame (docs/conventions.md, "Actuators")."""

PROP_ARM_PENDULUM = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0],
                              [0.0, -1.0, 0.0]])
"""Arm direction of propellers 1..4 in the pendulum frame P: 1 on +x, 2 on +y, 3 on -x, 4 on -y."""


def wheel_axle_viewer(i: int) -> np.ndarray:
    """Axle (spin axis) of wheel ``i`` (0-based) in the viewer's robot frame.

    A wheel rolling along its drive direction ``d`` on a z-up floor turns about ``up x d``, so a
    positive wheel angle (rim travel along ``d``) is a positive rotation about this axis. All four
    axles point at the cart's centre.
    """
    return np.cross(_UP, point_z_up(WHEEL_DRIVE_ROBOT[i]))


def propeller_omega_nominal(params: Params) -> tuple[float, float]:
    """Steady propeller speeds at u_nom and at u_max, eq. 3.29 [rad/s]."""
    pk = pack(params)
    return (float(omega_steady(params.u_nom, params.V_quad, pk)),
            float(omega_steady(params.u_max, params.V_quad, pk)))


def propeller_color(omega: float, omega_nom: float, omega_max: float) -> tuple[int, int, int]:
    """Disk colour for a speed: grey at rest, green at ``omega_nom``, red at ``omega_max``.

    Parameters
    ----------
    omega, omega_nom, omega_max : float
        Speed, nominal speed and maximum speed [rad/s].

    Returns
    -------
    tuple of int
        RGB, 0..255.
    """
    w = max(0.0, float(omega))
    if w <= omega_nom:
        c = PROP_COLOR_STOPPED + (PROP_COLOR_NOMINAL - PROP_COLOR_STOPPED) * (w / omega_nom)
    else:
        f = min(1.0, (w - omega_nom) / max(omega_max - omega_nom, 1e-9))
        c = PROP_COLOR_NOMINAL + (PROP_COLOR_MAX - PROP_COLOR_NOMINAL) * f
    return tuple(int(round(v)) for v in c)


def initial_camera_pose(params: Params) -> tuple[np.ndarray, np.ndarray]:
    """A camera (position, look_at) in viewer coordinates that shows the whole robot.

    Looks at mid-height of the pendulum from the front-right, at a distance that fits the robot
    (floor to propellers, plus the floor arrows) into viser's default 75 degree field of view.
    """
    height = params.l + params.l_mot + pivot_height(params)
    look_at = np.array([0.0, 0.0, floor_z(params) + 0.5 * height])
    direction = np.array([1.0, -1.3, 0.45])
    position = look_at + direction / np.linalg.norm(direction) * CAMERA_DISTANCE_HEIGHTS * height
    return position, look_at


# ----------------------------------------------------------------------------- environment
def add_environment(scene: Any, params: Params, light: bool = False) -> Any:
    """Add the floor grid under the robots (once, for the main robot's scene).

    Parameters
    ----------
    scene : viser.SceneApi
        ``server.scene``.
    params : Params
        Sets the floor height (``pivot_height``).
    light : bool
        Light rendering for software WebGL: no environment map, default lights without shadows.

    Returns
    -------
    viser.GridHandle
        The floor grid.
    """
    if light:
        # Without the environment map the default lights alone leave the parts nearly black: a
        # hemisphere light (cheap, no shadows) gives the ambient term back.
        scene.configure_environment_map(None)
        scene.configure_default_lights(cast_shadow=False)
        scene.add_light_hemisphere("/light/hemisphere", sky_color=(255, 255, 255),
                                   ground_color=(150, 150, 160), intensity=LIGHT_HEMISPHERE)
    return scene.add_grid("/floor", width=10.0, height=10.0, plane="xy", cell_size=0.25,
                          section_size=1.0, position=(0.0, 0.0, floor_z(params)),
                          shadow_opacity=0.0 if light else 0.125)


# ----------------------------------------------------------------------------- the robot
class RobotScene:
    """One RADA robot in a viser scene: cart, wheels, mast, quadrotor cross, arrows and trail.

    All nodes are created once here; ``update`` and ``update_measured`` only move them (and
    change a few colours and line points). Call them inside ``with server.atomic():``.

    Drawing choices (display constants below, each a multiple of a parameter):

    * cart deck: a cylinder of radius ``R_r``, ``CART_DECK_WHEEL_RADII * r_w`` thick, its underside
      ``CART_GAP_WHEEL_RADII * r_w`` above the wheels' tops; the pivot sits on the deck's top;
    * wheels: radius ``r_w``, width ``WHEEL_WIDTH_WHEEL_RADII * r_w``, centred ``R_r`` from the
      cart's centre, axle along the wheel's position vector (wheel 1 at robot (0, -R_r) drives along
      x, so its axle is along y); a spoke across the diameter makes ``ALPHA_i`` visible;
    * mast: radius ``MAST_RADIUS_FACTOR * r_rod`` (exaggerated x1.5 to stay visible from a few
      metres);
    * quadrotor: the hub is ``l_quad`` high; the arms sit at the propeller centre ``l_mot`` above
      the rod's top (where f_x, f_y act, eq. 3.18); each arm reaches ``ARM_LENGTH_LMOT * l_mot``
      from the mast and carries a propeller of radius ``PROP_RADIUS_LMOT * l_mot`` (the thesis gives
      no propeller size; 2 l_mot = 83 mm is a 6.5 inch propeller, and at 4 l_mot the disks clear the
      hub and each other);
    * propeller spin: the displayed blade angle advances by ``SPIN_DISPLAY_FACTOR * omega_i * dt``
      (1/50 of the real speed: about 11 rad/s at the nominal 530 rad/s), each step clamped to
      ``MAX_SPIN_STEP`` (pi/4, half of the pi/2 Nyquist limit of a two-bladed propeller) so a slow
      redraw never aliases; the disk's colour runs grey (stopped), green (nominal speed for u_nom,
      eq. 3.29), red (speed for u_max);
    * velocity arrows: length = velocity times ``ARROW_SECONDS`` (the distance covered in 1 s);
    * trail: a sample every ``TRAIL_PERIOD`` (10 Hz), the last ``TRAIL_SECONDS``; line segments
      can't be transparent per vertex, so old segments fade towards the white background instead.

    Parameters
    ----------
    scene : viser.SceneApi
        ``server.scene`` (or a client's ``client.scene``).
    params : Params
        Every drawn length comes from here (R_r, r_w, l, r_rod, l_mot, l_quad) and the propeller
        colour scale from u_nom and u_max (eq. 3.29).
    prefix : str
        Root of this robot's scene tree; use different prefixes for the robot and its ghost.
    opacity : float
        1 for the robot; below 1 for a translucent ghost (the shadow simulation).
    color : tuple of int, optional
        One RGB colour for every structural part of a ghost; ``None`` keeps the normal colours.
    light : bool
        Cheaper geometry for software rendering: fewer segments and no shadows.
    label : str, optional
        A name drawn above the robot (``"robot"``, ``"shadow"``: which is which in hardware
        mode), following it; ``None`` draws none.

    Attributes
    ----------
    prop_angle : numpy.ndarray, shape (4,)
        Drawn blade angles of propellers 1..4 [rad].
    state : numpy.ndarray, shape (18,)
        The last drawn state.

    Scene tree
    ----------
    Scene tree of one robot (``prefix`` defaults to ``/robot``)::

        {prefix}                 root frame (identity; move it to offset a whole robot)
        {prefix}/cart            robot frame R at the pivot: position (x, y, 0), yaw psi
            deck, heading        the cart body (radius R_r) and a marker along robot +x
            wheel_i/...          omni wheel i (axle per conventions), spun by ALPHA_i
            wheel_motor_i        the wheel's motor housing along its axle
        {prefix}/mast            pendulum frame P at the pivot, pose L_EP (roll, pitch, yaw)
            rod, pivot           the rod (length l) and its universal joint
        {prefix}/top             pendulum frame P moved up to the rod's top, [0, 0, -l] in P
            hub, arm_x, arm_y    the quadrotor cross at the propeller height l_mot above the top
            prop_i/...           propeller i on its arm, disk facing outward, blade spun by omega_i
        {prefix}/vel, vel_ref    actual and commanded earth-frame velocity arrows on the floor
        {prefix}/trail           the last ``TRAIL_SECONDS`` of the cart's path, fading with age
    """

    def __init__(self, scene: Any, params: Params, prefix: str = "/robot", opacity: float = 1.0,
                 color: tuple[int, int, int] | None = None, light: bool = False,
                 label: str | None = None) -> None:
        if not 0.0 < opacity <= 1.0:
            raise ValueError(f"opacity must lie in (0, 1], got {opacity!r}")
        self.scene = scene
        self.params = params
        self.prefix = prefix.rstrip("/")
        self.opacity = float(opacity)
        self.color = None if color is None else tuple(int(c) for c in color)
        self.light = bool(light)
        self.omega_nom, self.omega_max = propeller_omega_nominal(params)
        self.prop_angle = np.zeros(4)
        self.state = np.zeros(N_STATE)
        self.meshes: list[Any] = []
        """Every solid (box or cylinder) handle, for opacity and colour checks."""
        self._t_prev: float | None = None
        self._trail: deque[tuple[float, float, float]] = deque()
        self._trail_t_last: float | None = None
        self._prop_colors: list[tuple[int, int, int] | None] = [None] * 4

        p = params
        r_w = p.r_w
        segments = 16 if light else 32
        solid = dict(cast_shadow=not light, receive_shadow=not light)
        self._solid = solid
        self._segments = segments
        name = self.prefix

        self.root = scene.add_frame(name, show_axes=False)

        # --- cart: robot frame at the pivot -------------------------------------------------
        self.cart = scene.add_frame(f"{name}/cart", show_axes=False)
        deck_h = CART_DECK_WHEEL_RADII * r_w
        self.deck = self._cylinder(f"{name}/cart/deck", p.R_r, deck_h, "deck",
                                   position=(0.0, 0.0, -0.5 * deck_h))
        marker_len = 0.6 * p.R_r
        self.heading = self._box(f"{name}/cart/heading", (marker_len, 0.6 * r_w, 0.2 * r_w),
                                 "heading", position=(p.R_r - 0.5 * marker_len, 0.0, 0.1 * r_w))
        wheel_w = WHEEL_WIDTH_WHEEL_RADII * r_w
        motor_len = 0.4 * p.R_r
        self._wheel_base: list[np.ndarray] = []
        self.wheels: list[Any] = []
        for i, pos in enumerate(wheel_positions_robot(p)):
            base = _frame_along(wheel_axle_viewer(i))
            self._wheel_base.append(base)
            centre = point_z_up(pos)
            q = quat_wxyz_from_matrix(base)
            frame = scene.add_frame(f"{name}/cart/wheel_{i + 1}", show_axes=False,
                                    position=centre, wxyz=q)
            self._cylinder(f"{name}/cart/wheel_{i + 1}/tyre", r_w, wheel_w, "wheel")
            self._box(f"{name}/cart/wheel_{i + 1}/spoke",
                      (1.9 * r_w, 0.3 * r_w, 1.15 * wheel_w), "spoke")
            self.wheels.append(frame)
            axle = wheel_axle_viewer(i)  # points at the cart's centre
            self._cylinder(f"{name}/cart/wheel_motor_{i + 1}", 0.45 * r_w, motor_len, "motor",
                           position=centre + axle * (0.5 * wheel_w + 0.5 * motor_len), wxyz=q)

        # --- mast: pendulum frame at the pivot ---------------------------------------------
        rod_r = MAST_RADIUS_FACTOR * p.r_rod
        self.mast = scene.add_frame(f"{name}/mast", show_axes=False)
        self.rod = self._cylinder(f"{name}/mast/rod", rod_r, p.l, "mast",
                                  position=point_z_up((0.0, 0.0, -0.5 * p.l)))
        self._box(f"{name}/mast/pivot", (3.0 * rod_r, 3.0 * rod_r, 3.0 * rod_r), "pivot")

        # --- quadrotor cross: pendulum frame at the rod's top ------------------------------
        self.top = scene.add_frame(f"{name}/top", show_axes=False,
                                   position=point_z_up((0.0, 0.0, -p.l)))
        arm = ARM_LENGTH_LMOT * p.l_mot
        prop_r = PROP_RADIUS_LMOT * p.l_mot
        arm_t = 0.25 * p.l_quad
        z_prop = p.l_mot  # propeller centre above the rod's top (viewer z up)
        hub = 2.0 * p.l_mot
        self._box(f"{name}/top/hub", (hub, hub, p.l_quad), "hub",
                  position=(0.0, 0.0, 0.5 * p.l_quad))
        self._box(f"{name}/top/arm_x", (2.0 * arm, arm_t, arm_t), "arm",
                  position=(0.0, 0.0, z_prop))
        self._box(f"{name}/top/arm_y", (arm_t, 2.0 * arm, arm_t), "arm",
                  position=(0.0, 0.0, z_prop))
        self.props: list[Any] = []
        self.blades: list[Any] = []
        self.disks: list[Any] = []
        can_r, can_h = 0.45 * p.l_mot, 0.9 * p.l_mot
        disk_z = 0.5 * can_h + 0.1 * p.l_mot
        for i, e in enumerate(PROP_ARM_PENDULUM):
            out = point_z_up(e)
            q = quat_wxyz_from_matrix(_frame_along(out))
            base = f"{name}/top/prop_{i + 1}"
            frame = scene.add_frame(base, show_axes=False, position=out * arm + (0.0, 0.0, z_prop),
                                    wxyz=q)
            self._cylinder(f"{base}/motor", can_r, can_h, "prop_motor")
            spin = scene.add_frame(f"{base}/spin", show_axes=False, position=(0.0, 0.0, disk_z))
            self._box(f"{base}/spin/blade", (1.9 * prop_r, 0.3 * p.l_mot, 0.08 * p.l_mot), "blade")
            disk = self._cylinder(f"{base}/spin/disk", prop_r, 0.04 * p.l_mot, None,
                                  rgb=PROP_COLOR_UNKNOWN,
                                  opacity=PROP_DISK_OPACITY * self.opacity)
            self.props.append(frame)
            self.blades.append(spin)
            self.disks.append(disk)

        self.label = None
        if label is not None:  # above the propellers, on the cart's frame: it follows the robot
            self.label = scene.add_label(f"{name}/cart/label", label, anchor="bottom-center",
                                         position=(0.0, 0.0, p.l + 2.0 * p.l_mot + 0.05))

        # --- floor: velocity arrows and the trail ------------------------------------------
        fz = floor_z(p)
        self._arrow_head = 1.5 * r_w
        self._arrow_z = fz + 0.5 * r_w
        self._trail_z = fz + 0.05 * r_w
        # The arrows and the trail are never hidden, only parked: a speck under the cart's deck
        # when there is nothing to show. A browser that renders in software compiles a node's
        # shaders the first time it is drawn, a stall of a few hundred ms; parked nodes are
        # compiled when the page loads instead of when the robot starts moving (which is when
        # the driver holds the deadman, whose heartbeats such a stall delays).
        parked = self._parked(0.0, 0.0)
        self.vel = scene.add_arrows(f"{name}/vel", parked, self._rgb("vel"),
                                    shaft_radius=0.25 * r_w, head_radius=0.5 * r_w,
                                    head_length=PARKED_LENGTH)
        self.vel_ref = scene.add_arrows(f"{name}/vel_ref", parked, self._rgb("vel_ref"),
                                        shaft_radius=0.18 * r_w, head_radius=0.42 * r_w,
                                        head_length=PARKED_LENGTH)
        self.trail = scene.add_line_segments(f"{name}/trail", parked, self._rgb("trail"),
                                             thickness=0.3 * r_w)

    # ------------------------------------------------------------------------ node helpers
    def _rgb(self, part: str) -> tuple[int, int, int]:
        """A part's colour: the ghost's colour when one was given (its commanded-velocity arrow
        halfway to white, to tell it from the actual one: arrows have no opacity)."""
        if self.color is None:
            return COLORS[part]
        if part == "vel_ref":
            return tuple(int(round(0.5 * (c + 255))) for c in self.color)
        return self.color

    def _opacity(self, value: float | None = None) -> float | None:
        v = self.opacity if value is None else value
        return None if v >= 1.0 else v

    def _cylinder(self, node: str, radius: float, height: float, part: str | None,
                  rgb: tuple[int, int, int] | None = None, opacity: float | None = None,
                  **pose: Any) -> Any:
        h = self.scene.add_cylinder(node, radius=radius, height=height,
                                    color=rgb if part is None else self._rgb(part),
                                    radial_segments=self._segments, opacity=self._opacity(opacity),
                                    **self._solid, **pose)
        self.meshes.append(h)
        return h

    def _box(self, node: str, dims: tuple[float, float, float], part: str, **pose: Any) -> Any:
        h = self.scene.add_box(node, color=self._rgb(part), dimensions=dims,
                               opacity=self._opacity(), **self._solid, **pose)
        self.meshes.append(h)
        return h

    # ------------------------------------------------------------------------ updates
    def update(self, state: np.ndarray, refs: np.ndarray | None = None,
               t: float | None = None) -> None:
        """Draw a simulator state.

        Parameters
        ----------
        state : numpy.ndarray, shape (18,)
            The state of ``rada_model.names.State`` (angles [rad], positions [m], earth-frame
            velocities [m/s], propeller speeds [rad/s], wheel angles [rad]).
        refs : numpy.ndarray, shape (5,), optional
            References (phi, theta, psi [rad], xdot, ydot [m/s]); draws the commanded velocity
            arrow from xdot_ref, ydot_ref. ``None`` hides it.
        t : float, optional
            Time of the state [s] (simulation time); the propeller spin and the trail use its
            increments. ``None`` uses the wall clock.
        """
        s = np.asarray(state, dtype=float)
        if s.shape != (N_STATE,):
            raise ValueError(f"state must have shape ({N_STATE},), got {s.shape}")
        self._draw(s, refs, t, spin_known=True)

    def update_measured(self, y: np.ndarray, positions: np.ndarray,
                        motors: np.ndarray | None = None, refs: np.ndarray | None = None,
                        t: float | None = None) -> None:
        """Draw the real robot from what it measures.

        Parameters
        ----------
        y : numpy.ndarray, shape (5,)
            Measured (phi, theta, psi [rad], xdot, ydot [m/s]), eq. 6.10.
        positions : numpy.ndarray, shape (2,)
            Measured x, y [m].
        motors : numpy.ndarray, shape (8,), optional
            Motor commands (u1..u4, uw1..uw4). The propellers then spin at the steady speed of
            their command at the nominal battery voltage (eq. 3.29); without them the blades stay
            still and the disks neutral. Wheels never turn (their angles are not measured).
        refs : numpy.ndarray, shape (5,), optional
            References, as in ``update``.
        t : float, optional
            Time [s], as in ``update``.
        """
        yv = np.asarray(y, dtype=float)
        pos = np.asarray(positions, dtype=float)
        s = self.state.copy()
        s[[State.PHI, State.THETA, State.PSI]] = yv[[Output.PHI, Output.THETA, Output.PSI]]
        s[[State.XDOT, State.YDOT]] = yv[[Output.XDOT, Output.YDOT]]
        s[[State.X, State.Y]] = pos[:2]
        s[[State.PHIDOT, State.THETADOT, State.PSIDOT]] = 0.0
        if motors is None:
            s[State.OMEGA1:State.OMEGA4 + 1] = 0.0
        else:
            m = np.asarray(motors, dtype=float)
            pk = pack(self.params)
            for si, ai in zip(range(State.OMEGA1, State.OMEGA4 + 1),
                              range(Actuator.U1, Actuator.U4 + 1), strict=False):
                u = min(max(float(m[ai]), 0.0), self.params.u_max)
                s[si] = omega_steady(u, self.params.V_quad, pk)
        self._draw(s, refs, t, spin_known=motors is not None)

    def _draw(self, s: np.ndarray, refs: np.ndarray | None, t: float | None,
              spin_known: bool) -> None:
        p = self.params
        now = time.monotonic() if t is None else float(t)
        dt = 0.0 if self._t_prev is None else max(0.0, now - self._t_prev)
        self._t_prev = now
        phi, theta, psi, x, y = (float(s[State.PHI]), float(s[State.THETA]), float(s[State.PSI]),
                                 float(s[State.X]), float(s[State.Y]))
        pivot = point_z_up((x, y, 0.0))

        # cart and wheels
        self.cart.position = pivot
        self.cart.wxyz = quat_wxyz_from_matrix(rotation_z_up(rot_er(psi)))
        for i, wheel in enumerate(self.wheels):
            alpha = float(s[State.ALPHA1 + i])
            wheel.wxyz = quat_wxyz_from_matrix(self._wheel_base[i] @ rotation_about_z(alpha))

        # mast and quadrotor cross
        L_v = rotation_z_up(rot_ep(phi, theta, psi))
        q = quat_wxyz_from_matrix(L_v)
        self.mast.position = pivot
        self.mast.wxyz = q
        self.top.position = pivot + L_v @ point_z_up((0.0, 0.0, -p.l))
        self.top.wxyz = q

        # propellers
        for i in range(4):
            w = float(s[State.OMEGA1 + i])
            if spin_known:
                step = min(SPIN_DISPLAY_FACTOR * max(w, 0.0) * dt, MAX_SPIN_STEP)
                self.prop_angle[i] = (self.prop_angle[i] + PROP_SPIN_SIGN[i] * step) % (2 * math.pi)
                rgb = propeller_color(w, self.omega_nom, self.omega_max)
            else:
                rgb = PROP_COLOR_UNKNOWN
            self.blades[i].wxyz = quat_wxyz_from_matrix(rotation_about_z(float(self.prop_angle[i])))
            if rgb != self._prop_colors[i]:
                self.disks[i].color = rgb
                self._prop_colors[i] = rgb

        # arrows on the floor
        self._set_arrow(self.vel, x, y, float(s[State.XDOT]), float(s[State.YDOT]))
        if refs is None:
            self.vel_ref.visible = False
        else:
            r = np.asarray(refs, dtype=float)
            self._set_arrow(self.vel_ref, x, y, float(r[Output.XDOT]), float(r[Output.YDOT]))

        self._update_trail(now, x, y)
        self.state = s.copy()

    def _parked(self, x: float, y: float) -> np.ndarray:
        """A speck of a segment at the cart's centre on the floor (hidden by the deck)."""
        start = point_z_up((x, y, 0.0))
        start[2] = self._trail_z
        return np.array([[start, start + (PARKED_LENGTH, 0.0, 0.0)]])

    def _set_arrow(self, handle: Any, x: float, y: float, vx: float, vy: float) -> None:
        speed = math.hypot(vx, vy)
        if speed < MIN_ARROW_SPEED:
            handle.points = self._parked(x, y)
            handle.head_length = PARKED_LENGTH
            handle.visible = True
            return
        start = point_z_up((x, y, 0.0))
        start[2] = self._arrow_z
        end = start + point_z_up((vx, vy, 0.0)) * ARROW_SECONDS
        handle.points = np.array([[start, end]])
        handle.head_length = min(self._arrow_head, 0.5 * speed * ARROW_SECONDS)
        handle.visible = True

    def _update_trail(self, t: float, x: float, y: float) -> None:
        if self._trail_t_last is not None and t < self._trail_t_last:
            self._trail.clear()  # time went back: a reset
        elif (self._trail_t_last is not None
              and t - self._trail_t_last < TRAIL_PERIOD - 1e-9):  # 1e-9: float sums of dt
            return
        self._trail_t_last = t
        self._trail.append((t, x, y))
        while self._trail and t - self._trail[0][0] > TRAIL_SECONDS:
            self._trail.popleft()
        if len(self._trail) < 2:
            self.trail.points = self._parked(x, y)
            return
        pts = np.array([(xx, yy, 0.0) for _, xx, yy in self._trail])
        pts = point_z_up(pts)
        pts[:, 2] = self._trail_z
        ages = t - np.array([tt for tt, _, _ in self._trail])
        fresh = np.clip(1.0 - ages / TRAIL_SECONDS, 0.0, 1.0)[:, None]
        col = BACKGROUND + (np.array(self._rgb("trail"), dtype=float) - BACKGROUND) * fresh
        self.trail.points = np.stack([pts[:-1], pts[1:]], axis=1)
        self.trail.colors = np.stack([col[:-1], col[1:]], axis=1).round().astype(np.uint8)
        self.trail.visible = True

    def trail_points(self) -> np.ndarray:
        """The stored trail samples, rows (t [s], x [m], y [m]), oldest first."""
        return np.array(list(self._trail)).reshape(-1, 3)

    def clear_trail(self) -> None:
        """Forget the path history (for example after a reset)."""
        self._trail.clear()
        self._trail_t_last = None
        self.trail.points = self._parked(float(self.state[State.X]), float(self.state[State.Y]))


def follow_camera(client: Any, state: np.ndarray) -> None:
    """Point a client's camera at the robot, keeping the current viewing offset.

    The look-at point moves horizontally to the cart (its height is kept, so the user's choice of
    looking at the mast or the floor stays) and the camera moves by the same amount.

    Parameters
    ----------
    client : viser.ClientHandle
        The client whose camera follows.
    state : numpy.ndarray, shape (18,) or (2,)
        The robot's state (``rada_model.names.State``), or just its (x, y) position [m].
    """
    s = np.asarray(state, dtype=float)
    x, y = (s[0], s[1]) if s.shape == (2,) else (s[State.X], s[State.Y])
    cam = client.camera
    look = np.array(cam.look_at, dtype=float)
    target = point_z_up((x, y, 0.0))
    target[2] = look[2]
    offset = np.array(cam.position, dtype=float) - look
    with client.atomic():
        cam.position = target + offset  # moves look_at by the same shift
        cam.look_at = target


class MocapOutline:
    """A motion-capture pose drawn as an outline: the cart's rim and the mast, thin lines at the
    measured position and attitude (``rada hardware --mocap``), hidden until a pose arrives.

    Parameters
    ----------
    scene : viser.SceneApi
    params : Params
        The rim's radius (R_r) and the mast's length (l).
    name : str
        The scene node.
    color : tuple of int
    """

    def __init__(self, scene: Any, params: Params, name: str = "/mocap",
                 color: tuple[int, int, int] = (44, 160, 44)) -> None:
        a = np.linspace(0.0, 2.0 * math.pi, 33)
        rim = np.column_stack([params.R_r * np.cos(a), params.R_r * np.sin(a), np.zeros_like(a)])
        self._rim = np.stack([rim[:-1], rim[1:]], axis=1)  # (32, 2, 3) in the body frame
        self._mast = np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, params.l]]])  # up, drawing frame
        self.lines = scene.add_line_segments(name, np.concatenate([self._rim, self._mast]),
                                             color, thickness=0.01, visible=False)
        self.pose: np.ndarray | None = None

    def update(self, pose) -> None:
        """Draw ``pose`` (earth-frame x, y, z, phi, theta, psi; ``app.mocap.source``), or hide
        the outline for ``None``."""
        if pose is None:
            if self.lines.visible:
                self.lines.visible = False
            return
        x, y, _z, phi, theta, psi = (float(v) for v in pose)
        cart = rotation_z_up(rot_er(psi))
        mast = rotation_z_up(rot_ep(phi, theta, psi))
        rim = self._rim @ cart.T
        top = self._mast @ mast.T  # as the robot's mast: L_v (0, 0, l) in the drawing frame
        pts = np.concatenate([rim, top]) + point_z_up((x, y, 0.0))
        self.lines.points = pts
        if not self.lines.visible:
            self.lines.visible = True
        self.pose = np.asarray(pose, dtype=float)
