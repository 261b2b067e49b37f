"""The controller side of the mixing: eq. 3.37 for the LQGs, eq. 5.1 for the PID set.

The mixing math lives in ``rada_model.mixing`` (the linearisation needs it: B is taken through
eq. 3.37); this module is what a running controller calls to turn its command U into the eight
motor commands, with the nominal propeller command ``u_nom`` and the ``6656 sign(ref)`` offset
on u_x and u_y.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rada_model.mixing import mix, mixing_matrix  # noqa: F401  (re-exported)
from rada_model.names import Yo
from rada_model.parameters import Params
from rada_model.simulator import MIX_FULL, MIX_PID

MIXINGS = {"eq-3.37": MIX_FULL, "eq-5.1": MIX_PID}


@dataclass(frozen=True)
class Mixer:
    """Eq. 3.37 (``mode = MIX_FULL``, uses the measured yaw) or eq. 5.1 (``MIX_PID``)."""

    u_nom: float
    sign_offset: float
    mode: int = MIX_FULL

    @classmethod
    def for_params(cls, params: Params, mode: int = MIX_FULL) -> "Mixer":
        return cls(params.u_nom, params.u_sign_offset, mode)

    def __call__(self, U, y, y_ref) -> np.ndarray:
        """Eight motor commands for command ``U`` given measurement ``y`` and references."""
        psi = float(y[Yo.PSI]) if self.mode == MIX_FULL else 0.0
        return mix(U, psi, self.u_nom, self.sign_offset, float(y_ref[Yo.XDOT]),
                   float(y_ref[Yo.YDOT]))
