"""Kinetic and potential energy of eq. 3.14 and 3.16, written from the thesis's matrices.

These are independent of the dynamics kernel (they use ``kinematics.p_ep`` built from the
element-wise derivatives of L_EP, eq. 3.4), so they serve as the check of the equations of motion:
energy is conserved in free motion, and the Lagrangian built from them gives the same
accelerations (``tests/test_dynamics.py``).
"""

from __future__ import annotations

import numpy as np

from rada_model.kinematics import a_pe, p_ep
from rada_model.names import State
from rada_model.parameters import Params


def _split(s):
    s = np.asarray(s, dtype=float)
    theta = s[[State.PHI, State.THETA, State.PSI]]
    theta_dot = s[[State.PHIDOT, State.THETADOT, State.PSIDOT]]
    x_dot = np.array([s[State.XDOT], s[State.YDOT], 0.0])
    return theta, theta_dot, x_dot


def mass_matrix(q, p: Params) -> np.ndarray:
    """The 5x5 mass matrix of eq. 3.14/3.23 in the order (phi, theta, psi, x, y)."""
    phi, theta, psi = q[0], q[1], q[2]
    c = np.array([p.x_cm, p.y_cm, -p.l_p])
    P = p_ep(phi, theta, psi, c)
    Ape = a_pe(phi, theta)
    J = np.array(p.J_tensor)
    m_tt = p.M_p * P.T @ P + Ape.T @ J @ Ape + np.diag([0.0, 0.0, p.J_zz_R])
    m_tx = p.M_p * P.T[:, :2]  # the z column is dropped: z is held at 0
    M = np.zeros((5, 5))
    M[:3, :3] = m_tt
    M[:3, 3:] = m_tx
    M[3:, :3] = m_tx.T
    M[3:, 3:] = (p.M_p + p.M_c) * np.eye(2)
    return M


def kinetic(s, p: Params) -> float:
    """KE of eq. 3.14 [J]."""
    theta, theta_dot, x_dot = _split(s)
    qd = np.concatenate([theta_dot, x_dot[:2]])
    return 0.5 * qd @ mass_matrix(theta, p) @ qd


def potential(s, p: Params) -> float:
    """PE of eq. 3.16 [J] (zero with the mast horizontal; M_p g l_p upright)."""
    phi, theta = s[State.PHI], s[State.THETA]
    row = np.array([np.sin(theta), -np.sin(phi) * np.cos(theta), -np.cos(phi) * np.cos(theta)])
    return p.M_p * p.g * row @ np.array([p.x_cm, p.y_cm, -p.l_p])


def total(s, p: Params) -> float:
    """KE + PE [J]."""
    return kinetic(s, p) + potential(s, p)
