"""Controller redesigns off the session loop: the latest request wins, results come back as
commands (:class:`~app.console.commands.SwapDesign` or :class:`~app.console.commands.DesignFailed`).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from app.console import commands as cm
from controllers import lqg, registry
from rada_model.linearize import LinearModel, linearize
from rada_model.names import INPUT_NAMES
from rada_model.parameters import Params


def design_runtime(params: Params, model: LinearModel, name: str, data: dict | None = None,
                   plant: lqg.DesignPlant | None = None):
    """(runtime controller, info) for a console controller, with optional weights or gains.

    Parameters
    ----------
    params : Params
        The design model.
    model : LinearModel
        ``linearize(params)``: weights change at slider speed, the model does not.
    name : str
        A registry name with the ``console`` role.
    data : dict, optional
        LQG weights (``lqg``) or PID gains (``pid``).
    plant : DesignPlant, optional
        ``lqg.prepare(model)``: what every design on the model shares.

    Returns
    -------
    runtime, dict
        The controller and ``{"max_pole": largest |z| of the linear closed loop on the full
        plant, "design_ms": design time}``.

    Raises
    ------
    ValueError
        A refused design, or a controller that does not stabilise the linear model.
    """
    t0 = time.perf_counter()
    registry.info(name, "console")
    # with the thesis's weights (``data`` None) the Riccati solutions may come from the cache on
    # disk (``controllers.riccati``), as they do for every ``lqg.design``
    if name == "lqg":  # the designer's hot path: the prepared plant saves a third of the time
        rt = lqg.runtime(lqg.design_lqg(model, lqg.weights_for(model, data, "lqg"), name="lqg",
                                        plant=plant, cached=data is None),
                         mixer=registry.build_mixer(params, "lqg"))
    else:
        rt = registry.build(name, params, data, role="console")
    A, B, C, D = rt.state_space()
    max_pole = float(np.max(np.abs(lqg.plant_loop_poles(model, A, B, C, D, rt.Ts, plant))))
    if not max_pole < 1.0:
        raise ValueError(f"this {name} controller does not stabilise the linear model "
                         f"(largest |z| = {max_pole:.4f})")
    return rt, {"max_pole": max_pole, "design_ms": (time.perf_counter() - t0) * 1e3}


def design_analysis(model: LinearModel, plant: lqg.DesignPlant, rt) -> dict:
    """The margins at each input, the Bode data of the weakest loop and the pole table of a
    runtime controller on the design model (``controllers.margins.analyse``); the Bode data as
    the bytes of a (3, n) float32 array (frequency [Hz], magnitude [dB], phase [deg])."""
    from controllers.margins import analyse
    out = analyse(plant.A_d, plant.B_d, model.C, rt.state_space(), rt.Ts, INPUT_NAMES)
    # bytes: every snapshot carries it, cheap to pickle, and two analyses compare with ==
    out["bode"] = np.asarray(out["bode"], dtype=np.float32).tobytes()
    return out


class Designer:
    """A thread that runs requested designs; ``post(command)`` receives each result.

    Parameters
    ----------
    params : Params
        The design model.
    post : callable
        Called (on the designer thread) with a ``SwapDesign`` or ``DesignFailed``.
    background : bool
        Linearize the model and import python-control on the designer's thread (the hardware
        console: its caller reads commands and must not wait seconds); requests wait for it there,
        and :meth:`design` on the caller's thread waits too. Default: in the constructor (the
        simulator designs its start-up controllers at once).
    """

    def __init__(self, params: Params, post: Callable[[cm.Command], None],
                 background: bool = False):
        self.params = params
        self._post = post
        self._pending: dict[str, tuple[object, float]] = {}
        self._cv = threading.Condition()
        self._stop = False
        self._ready = threading.Event()
        self._failed = ""
        if not background:
            self._prepare()
        self._thread = threading.Thread(target=self._run, name="rada-designer", daemon=True)
        self._thread.start()

    def _prepare(self) -> None:
        self.model = linearize(self.params)
        self.plant = lqg.prepare(self.model)  # shared by every redesign on this model
        # Redesigns solve their equations with python-control: imported now, at the start (the
        # start-up designs may not need it, their solutions on disk), not by the first slider
        # move, which would wait for its import, or during the loop.
        import control  # noqa: F401 - imported for its cost now, as said above
        self._ready.set()

    def _prepare_here(self) -> None:
        """:meth:`_prepare` on the designer thread: a failure refuses every design, saying
        why (the console goes on)."""
        try:
            self._prepare()
        except Exception as e:  # noqa: BLE001 - no designs: no reason to stop the console
            self._failed = f"the designer could not start: {type(e).__name__}: {e}"
        self._ready.set()

    def request(self, name: str, data, requested_at: float | None = None) -> None:
        """Design ``name`` ('lqg' with a weights mapping, 'pid' with a gains mapping).

        ``requested_at`` (``time.perf_counter()``, default now) starts the swap latency.
        """
        with self._cv:
            self._pending[name] = (data, time.perf_counter() if requested_at is None
                                   else requested_at)
            self._cv.notify()

    def design(self, name: str, data=None):
        """Design now, on the caller's thread (the session's start-up designs)."""
        self._ready.wait()
        if self._failed:
            raise ValueError(self._failed)
        return design_runtime(self.params, self.model, name, data, self.plant)

    @property
    def ready(self) -> bool:
        """The model is linearized (designs no longer wait for it)."""
        return self._ready.is_set()

    def _run(self) -> None:
        if not self._ready.is_set():
            self._prepare_here()
        while True:
            with self._cv:
                while not self._pending and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                name, (data, t_req) = self._pending.popitem()
            try:
                rt, info = self.design(name, data)
                self._post(cm.SwapDesign(name=name, runtime=rt, info=info, requested_at=t_req,
                                         data=data))
            except ValueError as e:
                self._post(cm.DesignFailed(name=name, reason=str(e)))
                continue
            except Exception as e:  # noqa: BLE001 - a design must never take the console down
                self._post(cm.DesignFailed(name=name, reason=f"design error: {e}"))
                continue
            with self._cv:
                newer = name in self._pending  # a newer design comes: its analysis counts
            if not newer:  # after the swap: the margins never delay a controller
                try:
                    analysis = self.analyse(rt)
                except Exception as e:  # noqa: BLE001 - no margins: no reason to stop designing
                    analysis = {"error": f"{type(e).__name__}: {e}"}
                self._post(cm.DesignAnalysis(name=name, requested_at=t_req, analysis=analysis))

    def analyse(self, rt) -> dict:
        """:func:`design_analysis` of ``rt`` on this designer's model."""
        return design_analysis(self.model, self.plant, rt)

    def close(self) -> None:
        """Stop the thread (a design in progress finishes first)."""
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=2.0)
