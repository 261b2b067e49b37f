"""The controller side of the mixing: eq. 3.37 for the LQGs, eq. 5.1 for the PID set, and the
open-loop wheel feedforward of chapter 7.2.1.

The mixing math lives in ``rada_model.mixing`` (the linearisation takes B through eq. 3.37);
this module is what a running controller carries to turn its command U into the eight motor
commands: the nominal propeller command ``u_nom`` and the ``6656 sign(ref)`` offset on u_x and
u_y of the model it was designed on, and the mixing mode.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from rada_model.mixing import mix
from rada_model.names import Input, Output
from rada_model.parameters import Params


class Mixing(IntEnum):
    """How a controller's command U becomes motor commands (the compiled loop reads the code)."""

    YAW = 0
    """Eq. 3.37 at the measured yaw: earth-frame u_x, u_y (the LQGs)."""
    ROBOT_FRAME = 1
    """Eq. 5.1, eq. 3.37 at yaw 0: robot-frame u_x, u_y (the PID set)."""


MIXING_EQUATIONS = {"eq-3.37": Mixing.YAW, "eq-5.1": Mixing.ROBOT_FRAME}
"""The thesis's name of each mixing mode."""


@dataclass(frozen=True)
class Mixer:
    """Eq. 3.37 (``Mixing.YAW``, uses the measured yaw) or eq. 5.1 (``Mixing.ROBOT_FRAME``).

    Attributes
    ----------
    u_nom : float
        Nominal propeller command of the design model (eq. 3.37).
    sign_offset : float
        Added to u_x and u_y with the sign of the velocity references (6656 in the thesis).
    mode : Mixing
    """

    u_nom: float
    sign_offset: float
    mode: Mixing = Mixing.YAW

    @classmethod
    def for_params(cls, params: Params, mode: Mixing = Mixing.YAW) -> Mixer:
        """The mixer of a controller designed on ``params``."""
        return cls(params.u_nom, params.u_sign_offset, Mixing(mode))

    def __call__(self, U, y, y_ref) -> np.ndarray:
        """Eight motor commands for command ``U`` given measurement ``y`` and references.

        Parameters
        ----------
        U : array_like, shape (5,)
            Command of eq. 6.2.
        y : array_like, shape (5,)
            Measured outputs (the yaw is used by ``Mixing.YAW``).
        y_ref : array_like, shape (5,)
            References in force (their velocity signs select the offset).

        Returns
        -------
        ndarray, shape (8,)
        """
        psi = float(y[Output.PSI]) if self.mode == Mixing.YAW else 0.0
        return mix(U, psi, self.u_nom, self.sign_offset, float(y_ref[Output.XDOT]),
                   float(y_ref[Output.YDOT]))


def continue_command(U, old: Mixer, new: Mixer, psi: float, y_ref) -> np.ndarray:
    """The command U for mixer ``new`` that gives the wheels the commands ``U`` gives them
    through mixer ``old`` (at yaw ``psi``, with the references' sign offsets): what a bumpless
    swap between controllers of different mixings aims the new one's first command at.

    Eq. 3.37 takes earth-frame u_x, u_y and rotates them by the yaw; eq. 5.1 takes them in the
    robot frame; each adds its sign offset in its own frame. ``u_phi``, ``u_theta`` and
    ``u_psi`` are kept (the propellers' operating point is each mixer's ``u_nom``).
    """
    u = np.array(U, dtype=float)
    r = np.asarray(y_ref, dtype=float)
    sgn = np.array([np.sign(r[Output.XDOT]), np.sign(r[Output.YDOT])])
    xy = u[[Input.X, Input.Y]] + old.sign_offset * sgn
    c, s = np.cos(psi), np.sin(psi)
    to_robot = np.array([[c, s], [-s, c]])  # earth-frame (u_x, u_y) -> robot frame
    if old.mode == Mixing.YAW:
        xy = to_robot @ xy  # what the wheels got, in the robot frame
    if new.mode == Mixing.YAW:
        xy = to_robot.T @ xy
    u[[Input.X, Input.Y]] = xy - new.sign_offset * sgn
    return u


OPEN_LOOP_WHEEL = 26880.0
"""The open-loop wheel command of chapter 7.2.1 [PWM]."""


@dataclass(frozen=True)
class OpenLoopWheel:
    """Chapter 7.2.1's open-loop cart: while a velocity reference is non-zero, every wheel of
    that axis gets +-``command`` after the eq. 3.37 mixing (whose sign offset adds
    ``sign_offset sign(ref)``, so the feedforward on U is ``command - sign_offset``).

    Attributes
    ----------
    command : float
        Wheel command while moving [PWM].
    sign_offset : float
        The mixer's sign offset [PWM].
    """

    command: float = OPEN_LOOP_WHEEL
    sign_offset: float = 6656.0

    def __call__(self, y_ref) -> np.ndarray:
        """The feedforward on U for one period's references (5,)."""
        return self.batch(np.asarray(y_ref, dtype=float)[None, :])[0]

    def batch(self, refs: np.ndarray) -> np.ndarray:
        """The feedforward on U for (periods, 5) references: (periods, 5)."""
        refs = np.asarray(refs, dtype=float)
        uff = np.zeros_like(refs)
        for col, ucol in ((Output.XDOT, Input.X), (Output.YDOT, Input.Y)):
            uff[:, ucol] = np.sign(refs[:, col]) * (self.command - self.sign_offset)
        return uff
