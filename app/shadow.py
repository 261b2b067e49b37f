"""The shadow simulation: the nonlinear model run beside the real robot (thesis 5.5.1, automated).

It takes, period by period, what the robot reports: the references in force and both battery
voltages, and runs the same controller on the thesis's model (Table 4.5, as designed). Used live
by ``rada hardware`` and offline by ``rada compare``.
"""

from __future__ import annotations

import numpy as np

from app.snapshot import Sample, frozen
from controllers.mixing import Mixer
from controllers.steptest import build_controller, open_loop_feedforward
from rada_model.parameters import Params
from rada_model.simulator import CameraConfig, SimConfig, Simulator

SHADOW_CONTROLLERS = ("pid", "lqg", "lqg-split", "lqg-pendulum-openloop")


class ShadowSim:
    """One simulated robot driven by another's references and batteries."""

    def __init__(self, params: Params, controller: str = "lqg",
                 config: SimConfig = SimConfig(), camera: CameraConfig = CameraConfig(),
                 state0=None):
        if controller not in SHADOW_CONTROLLERS:
            raise ValueError(f"unknown controller {controller!r} for the shadow simulation")
        self.params = params
        self.controller_name = controller
        self.ctrl = build_controller(controller, params)
        self.mixer = Mixer.for_params(params, self.ctrl.mixing)
        self.sim = Simulator(params, config, camera, state0=state0)
        self.z = self.ctrl.initial_state()
        self.U = np.zeros(5)
        self.motors = self.mixer(self.U, self.sim.y, np.zeros(5))
        self.batteries = np.array([params.V_quad, params.V_bat])

    @property
    def t(self) -> float:
        return self.sim.t

    def step(self, refs, batteries=None) -> Sample:
        """One controller period with references ``refs`` (5) and ``batteries`` (V_quad, V_bat).

        Returns the period's sample: the measurement and state at its start with the commands
        computed from them and held during it (the pairing the step tests and the robot's
        telemetry use).
        """
        refs = np.asarray(refs, dtype=float)
        if batteries is not None:
            b = np.asarray(batteries, dtype=float)
            if b.shape == (2,) and np.all(np.isfinite(b)) and np.all(b > 0):
                self.batteries = b
        y = self.sim.y
        self.z, U = self.ctrl.step(self.z, refs, y)
        if self.controller_name == "lqg-pendulum-openloop":
            U = U + open_loop_feedforward(refs[None, :], self.params)[0]
        self.U = U
        self.motors = self.mixer(U, y, refs)
        period = self.sample()
        self.sim.step(self.motors, V_quad=self.batteries[0], V_bat=self.batteries[1])
        return period

    def sample(self) -> Sample:
        s = self.sim
        return Sample(t=s.t, y=frozen(s.y), positions=frozen(s.positions), U=frozen(self.U),
                      motors=frozen(self.motors), state=frozen(s.state),
                      batteries=frozen(self.batteries), status=s.status)
