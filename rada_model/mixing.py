"""The mixing of eq. 3.37 (with yaw) and eq. 5.1 (the PIDs' simplified mixing, psi = 0).

``U = (u_phi, u_theta, u_psi, u_x, u_y)`` (eq. 6.2) becomes the eight motor commands
``(u_1..u_4, u_w1..u_w4)``. Both forms add the sign offset ``6656 sign(ref)`` to u_x and u_y
(dead-zone and rolling-resistance compensation) and ``u_nom`` to every propeller. The yaw-dependent
wheel rows of eq. 3.37 turn earth-frame u_x, u_y into robot-frame wheel commands, so the LQG's
x/y commands and velocities are earth-frame; eq. 5.1 is eq. 3.37 at psi = 0, for the PIDs, whose
velocity loops already work in the robot frame.
"""

from __future__ import annotations

import numpy as np

from rada_model.names import Input


def mixing_matrix(psi: float) -> np.ndarray:
    """The 8x5 matrix of eq. 3.37 at yaw ``psi`` (eq. 5.1 is ``mixing_matrix(0)``)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.array([
        [0.0, 1.0, 0.0, 0.0, 0.0],
        [-1.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, -1.0, 0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, -1.0, -c, -s],
        [0.0, 0.0, -1.0, -s, c],
        [0.0, 0.0, -1.0, c, s],
        [0.0, 0.0, -1.0, s, -c],
    ])


def mix(u, psi: float, u_nom: float, sign_offset: float = 0.0, ref_xdot: float = 0.0,
        ref_ydot: float = 0.0) -> np.ndarray:
    """Eq. 3.37: the eight motor commands for command ``u`` at yaw ``psi``.

    ``sign_offset`` (6656 in the thesis) is added to u_x and u_y with the sign of the velocity
    references; pass ``psi = 0`` for eq. 5.1.
    """
    v = np.array(u, dtype=float)
    v[Input.X] += sign_offset * np.sign(ref_xdot)
    v[Input.Y] += sign_offset * np.sign(ref_ydot)
    out = mixing_matrix(psi) @ v
    out[:4] += u_nom
    return out
