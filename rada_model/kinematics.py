"""Frames and transforms of thesis chapter 2.2 and 3.1 (numpy, for energy, drawing and checks).

Earth frame E: x, y horizontal, z along gravity (down). Euler angles are resolved yaw, pitch,
roll (psi, theta, phi). ``rot_ep`` is L_EP of eq. 2.1 (pendulum body to earth), ``rot_er`` is L_ER
of eq. 2.2 (robot body to earth), ``a_pe`` is A_PE of eq. 2.5 (Euler rates to body rates).
The pendulum points along body -z: its top is at ``L_EP [0, 0, -(l + l_mot)] + X``.

The dynamics kernel (``rada_model.dynamics``) writes these transforms out in scalars for speed;
tests hold the two against each other and against the energies of eq. 3.14 and 3.16.
"""

from __future__ import annotations

import numpy as np


def rot_ep(phi: float, theta: float, psi: float) -> np.ndarray:
    """L_EP, eq. 2.1: pendulum body frame to earth frame (3x3)."""
    cf, sf, ct, st, cp, sp = (np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta),
                              np.cos(psi), np.sin(psi))
    return np.array([
        [ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
        [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
        [-st, sf * ct, cf * ct],
    ])


def rot_ep_partials(phi: float, theta: float, psi: float) -> tuple[np.ndarray, ...]:
    """Element-wise partial derivatives of L_EP by phi, theta and psi (each 3x3)."""
    cf, sf, ct, st, cp, sp = (np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta),
                              np.cos(psi), np.sin(psi))
    d_phi = np.array([
        [0.0, cf * st * cp + sf * sp, -sf * st * cp + cf * sp],
        [0.0, cf * st * sp - sf * cp, -sf * st * sp - cf * cp],
        [0.0, cf * ct, -sf * ct],
    ])
    d_theta = np.array([
        [-st * cp, sf * ct * cp, cf * ct * cp],
        [-st * sp, sf * ct * sp, cf * ct * sp],
        [-ct, -sf * st, -cf * st],
    ])
    d_psi = np.array([
        [-ct * sp, -sf * st * sp - cf * cp, -cf * st * sp + sf * cp],
        [ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
        [0.0, 0.0, 0.0],
    ])
    return d_phi, d_theta, d_psi


def rot_er(psi: float) -> np.ndarray:
    """L_ER, eq. 2.2: robot body frame to earth frame (3x3; ``(3, 3, n)`` for ``n`` angles, as
    :func:`rot_ep` gives them)."""
    c, s = np.cos(psi), np.sin(psi)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.array([[c, -s, z], [s, c, z], [z, z, o]])


def a_pe(phi: float, theta: float) -> np.ndarray:
    """A_PE, eq. 2.5: Euler-angle rates to pendulum body angular velocity (p, q, r)."""
    cf, sf, ct, st = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta)
    return np.array([[1.0, 0.0, -st], [0.0, cf, sf * ct], [0.0, -sf, cf * ct]])


def p_ep(phi: float, theta: float, psi: float, r_body) -> np.ndarray:
    """P_EP of eq. 3.4: d/dt(L_EP r) = P_EP Theta_dot for a body-fixed point r (3x3)."""
    r = np.asarray(r_body, dtype=float)
    return np.column_stack([d @ r for d in rot_ep_partials(phi, theta, psi)])


def mast_top(phi: float, theta: float, psi: float, x: float, y: float, length: float) -> np.ndarray:
    """Earth-frame position of the point ``length`` up the mast."""
    return rot_ep(phi, theta, psi) @ np.array([0.0, 0.0, -length]) + np.array([x, y, 0.0])


def quat_wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (the one place quaternions are made)."""
    m = np.asarray(R, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    return q / np.linalg.norm(q)


def quat_wxyz_from_matrices(R: np.ndarray) -> np.ndarray:
    """:func:`quat_wxyz_from_matrix` of a stack of rotation matrices ``(..., 3, 3)``, vectorised
    (the same branch for each matrix, so the same quaternion, not its negative): ``(..., 4)``."""
    m = np.asarray(R, dtype=float)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    d21, d02, d10 = (m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                     m[..., 1, 0] - m[..., 0, 1])
    a01, a02, a12 = (m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0],
                     m[..., 1, 2] + m[..., 2, 1])
    tr = m00 + m11 + m22
    b0 = tr > 0.0
    b1 = ~b0 & (m00 > m11) & (m00 > m22)
    b2 = ~b0 & ~b1 & (m11 > m22)
    with np.errstate(invalid="ignore", divide="ignore"):  # the branches not taken
        s0 = 2.0 * np.sqrt(tr + 1.0)
        s1 = 2.0 * np.sqrt(1.0 + m00 - m11 - m22)
        s2 = 2.0 * np.sqrt(1.0 + m11 - m00 - m22)
        s3 = 2.0 * np.sqrt(1.0 + m22 - m00 - m11)
        q0 = np.stack([0.25 * s0, d21 / s0, d02 / s0, d10 / s0], axis=-1)
        q1 = np.stack([d21 / s1, 0.25 * s1, a01 / s1, a02 / s1], axis=-1)
        q2 = np.stack([d02 / s2, a01 / s2, 0.25 * s2, a12 / s2], axis=-1)
        q3 = np.stack([d10 / s3, a02 / s3, a12 / s3, 0.25 * s3], axis=-1)
    q = np.where(b0[..., None], q0, np.where(b1[..., None], q1, np.where(b2[..., None], q2, q3)))
    return q / np.sqrt(np.sum(q * q, axis=-1, keepdims=True))


Z_UP_FLIP = np.diag([1.0, -1.0, -1.0])
"""Rx(pi): the model's z-down frames drawn z-up (viser's world, Rerun's ``RIGHT_HAND_Z_UP``)."""


def point_z_up(p) -> np.ndarray:
    """Model-frame point(s) ``(..., 3)`` drawn z-up: ``(x, y, z) -> (x, -y, -z)``."""
    return np.asarray(p, dtype=float) * np.diag(Z_UP_FLIP)


def rotation_z_up(R) -> np.ndarray:
    """A rotation between two z-down model frames (e.g. L_EP) drawn z-up: ``F R F``."""
    return Z_UP_FLIP @ np.asarray(R, dtype=float) @ Z_UP_FLIP


def wheel_positions(R_r: float) -> np.ndarray:
    """Robot-frame (x, y) of wheels 1..4 [m]: (0, -R_r), (-R_r, 0), (0, R_r), (R_r, 0)
    (eq. 3.25, ``docs/conventions.md``)."""
    return np.array([[0.0, -R_r], [-R_r, 0.0], [0.0, R_r], [R_r, 0.0]])


def wxyz_to_xyzw(q) -> np.ndarray:
    """viser uses (w, x, y, z), Rerun (x, y, z, w): convert here and nowhere else."""
    q = np.asarray(q, dtype=float)
    return q[..., [1, 2, 3, 0]]
