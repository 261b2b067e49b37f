"""One definition of every state, input, output and disturbance name and index.

Everything else (model, linearisation, controllers, GUI labels, Rerun entity paths) takes its
names and indices from here; no bare index numbers elsewhere.

Conventions (see ``docs/conventions.md``): SI units inside (rad, m, s); the earth frame has its z
axis along gravity (down), as the thesis's chapter 2.2; Euler angles are resolved yaw, pitch, roll.
"""

from __future__ import annotations

from enum import IntEnum


class State(IntEnum):
    """Simulator state vector (18): generalised coordinates, their rates, motor speeds, wheel
    angles."""

    PHI = 0  # roll [rad]
    THETA = 1  # pitch [rad]
    PSI = 2  # yaw [rad]
    X = 3  # earth-frame cart position x [m]
    Y = 4  # earth-frame cart position y [m]
    PHIDOT = 5  # [rad/s]
    THETADOT = 6
    PSIDOT = 7
    XDOT = 8  # earth-frame cart velocity [m/s]
    YDOT = 9
    OMEGA1 = 10  # propeller speeds [rad/s], eq. 3.28
    OMEGA2 = 11
    OMEGA3 = 12
    OMEGA4 = 13
    ALPHA1 = 14  # wheel angles [rad] (rim travel / r_w), for the ovality disturbance and drawing
    ALPHA2 = 15
    ALPHA3 = 16
    ALPHA4 = 17


N_STATE = len(State)
STATE_NAMES = tuple(s.name.lower() for s in State)
POSITION_NAMES = (STATE_NAMES[State.X], STATE_NAMES[State.Y])
"""The measured earth-frame cart position (x, y) [m]."""


class Actuator(IntEnum):
    """Plant (actuator) input vector (12): raw motor commands after mixing, batteries, pushes."""

    U1 = 0  # propeller commands, 0..u_max after saturation (eq. 3.34)
    U2 = 1
    U3 = 2
    U4 = 3
    UW1 = 4  # wheel commands, +-u_w_max, then the dead zone (eq. 3.35-3.36)
    UW2 = 5
    UW3 = 6
    UW4 = 7
    V_QUAD = 8  # propeller battery voltage [V]
    V_BAT = 9  # wheel battery voltage [V]
    TAU_PHI = 10  # external torque pushing the mast in roll [N m]
    TAU_THETA = 11  # external torque pushing the mast in pitch [N m]


N_ACT = len(Actuator)
ACT_NAMES = ("u1", "u2", "u3", "u4", "uw1", "uw2", "uw3", "uw4", "V_quad", "V_bat",
             "tau_phi", "tau_theta")
MOTOR_NAMES = ACT_NAMES[:8]
BATTERY_NAMES = (ACT_NAMES[Actuator.V_QUAD], ACT_NAMES[Actuator.V_BAT])
"""The two battery voltages, propellers then wheels [V]."""


class LinState(IntEnum):
    """Linear design-model state Lambda of eq. 6.1 (8)."""

    PHI = 0
    THETA = 1
    PSI = 2
    XDOT = 3
    YDOT = 4
    PHIDOT = 5
    THETADOT = 6
    PSIDOT = 7


LIN_STATE_NAMES = ("phi", "theta", "psi", "xdot", "ydot", "phidot", "thetadot", "psidot")
# The simulator-state index of each linear state, in eq. 6.1's order.
LIN_FROM_SIM = (State.PHI, State.THETA, State.PSI, State.XDOT, State.YDOT, State.PHIDOT,
                State.THETADOT, State.PSIDOT)


class Input(IntEnum):
    """Controller command U of eq. 6.2 (5): the linear model's inputs, mixed by eq. 3.37."""

    PHI = 0
    THETA = 1
    PSI = 2
    X = 3
    Y = 4


INPUT_NAMES = ("u_phi", "u_theta", "u_psi", "u_x", "u_y")


class Disturbance(IntEnum):
    """Disturbance inputs w of eq. 6.3-6.4: the signs of the rolling-resistance velocities."""

    PSI = 0
    X = 1
    Y = 2


DIST_NAMES = ("w_psi", "w_x", "w_y")


class Output(IntEnum):
    """Measured outputs Y of eq. 6.10 (5)."""

    PHI = 0
    THETA = 1
    PSI = 2
    XDOT = 3
    YDOT = 4


OUTPUT_NAMES = ("phi", "theta", "psi", "xdot", "ydot")
REF_NAMES = tuple(n + "_ref" for n in OUTPUT_NAMES)
AXIS_COLUMNS = {"x": (Output.XDOT, Output.THETA), "y": (Output.YDOT, Output.PHI)}
"""Per axis of the step test: the velocity output and the mast angle of its metrics (pitch for
x, roll for y)."""

# Subsystems of chapter 7.1: indices into the full linear state / input / output.
PEN_STATES = (LinState.PHI, LinState.THETA, LinState.PHIDOT, LinState.THETADOT)  # eq. 7.2
PEN_INPUTS = (Input.PHI, Input.THETA)  # eq. 7.3
PEN_OUTPUTS = (Output.PHI, Output.THETA)  # eq. 7.6 (docs/model-notes.md 1.8)
BOT_STATES = (LinState.PSI, LinState.XDOT, LinState.YDOT, LinState.PSIDOT)  # eq. 7.9
BOT_INPUTS = (Input.PSI, Input.X, Input.Y)  # eq. 7.10
BOT_OUTPUTS = (Output.PSI, Output.XDOT, Output.YDOT)  # eq. 7.14
