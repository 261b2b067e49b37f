r"""What each controller does in a period whose camera packet was lost (``rada_model.camera_link``).

A controller runs every period whether a measurement came or not; in a lost period it is given
a substitute measurement ``y~`` in place of ``y``, output by output:

* an output an LQG's Kalman predictor estimates gets its prediction ``C x^[k]``: the
  innovation ``y - C x^`` is then zero, so the predictor's update
  ``x^[k+1] = A_d x^ + B_d u + L (y - C x^)`` becomes the pure prediction
  ``x^[k+1] = A_d x^ + B_d u``: the Kalman filter with intermittent observations of Sinopoli et
  al. (2004), here with the steady-state gain ``L`` of the design (the onboard code has no
  covariance recursion); the LQG's reference there is the prediction too, so its integrators
  of ``r - y`` stand still (integrating ``r - C x^`` would bias the velocity by the loss rate:
  the mean of the error over the received periods is what they drive to zero);
* every other output (all of the PID set's, an output no estimator sees) holds the last
  measurement received (zero before the first).

:func:`substitution` gives the rule as ``(H, hold)`` per output: ``hold`` :data:`PREDICT`
``y~ = H x_c``; :data:`HOLD` the last received ``y``; :data:`PREDICT_BOTH` ``y~ = r~ = H x_c``.
The compiled loop and :class:`controllers.closed_loop.ClosedLoop` both apply it, so they stay
equal. A controller may define its own ``measurement_prediction()`` returning ``(H, hold)``
(the preview LQG does).
"""

from __future__ import annotations

import numpy as np

from rada_model.names import BOT_OUTPUTS, PEN_OUTPUTS

PREDICT, HOLD, PREDICT_BOTH = 0, 1, 2
_SUBSYSTEM_OUTPUTS = {"full": tuple(range(5)), "pendulum": PEN_OUTPUTS, "bot": BOT_OUTPUTS}


def substitution(controller) -> tuple[np.ndarray, np.ndarray]:
    """``(H, hold)`` of a runtime controller: H (5, n_states), hold (5,) uint8 codes (module
    docstring)."""
    own = getattr(controller, "measurement_prediction", None)
    if own is not None:
        H, hold = own()
        return np.ascontiguousarray(H, dtype=float), np.asarray(hold, dtype=np.uint8)
    nc = controller.state_space()[0].shape[0]
    H = np.zeros((5, nc))
    hold = np.full(5, HOLD, dtype=np.uint8)
    offset = 0
    for d in getattr(controller, "designs", ()):
        n = len(d.model.states)
        for j, yi in enumerate(_SUBSYSTEM_OUTPUTS[d.model.subsystem]):
            H[yi, offset:offset + n] = d.model.C[j]
            hold[yi] = PREDICT_BOTH
        offset += d.A_lqg.shape[0]
    return H, hold


def substitute(H: np.ndarray, hold: np.ndarray, z: np.ndarray, last_y: np.ndarray,
               refs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The substitute measurement and references of a lost period from controller state ``z``."""
    pred = H @ z
    return (np.where(hold == HOLD, last_y, pred),
            np.where(hold == PREDICT_BOTH, pred, np.asarray(refs, dtype=float)))


__all__ = ["HOLD", "PREDICT", "PREDICT_BOTH", "substitute", "substitution"]
