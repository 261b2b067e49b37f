r"""The closed loop: controller, feedforward, mixing and plant for one period, wired here only.

Every user of a simulated robot goes through this module: the step test, the console's session,
the shadow simulation beside the real robot, the robot emulator's onboard loop, ``rada
compare``, sweeps and calibration. One period ``k`` is

.. math::

   (z_{k+1}, U_k) = \mathrm{controller}(z_k, r_k, y_k), \quad
   U_k \mathrel{+}= \mathrm{ff}(r_k), \quad
   m_k = \mathrm{mixer}(U_k, y_k, r_k), \quad
   x_{k+1} = \mathrm{plant}(x_k, m_k, V_k)

with ``y_k`` the camera measurement at the period's start, ``r_k`` the references, ``m_k`` the
eight motor commands held during the period and ``V_k`` the battery voltages; a :class:`Sample`
pairs ``y_k`` with the commands computed from it, as the robot's telemetry does. Two forms of
the same loop (``tests/test_closed_loop.py`` holds them equal to 1e-11): :class:`ClosedLoop`,
stepped from Python for any controller, and :func:`rollout` / :func:`rollout_batch`, compiled
with numba for linear state-space controllers, N rollouts at once over all cores, each with its
own plant, camera, noise, batteries, controller and references. A fall stops the motors.

The compiled form flies its rollouts in blocks of ``rada_model.dynamics.LANES`` side by side,
period by period: each rollout's controller, noise and camera on its own, their plants in one
block whose arithmetic the compiler vectorises across them (``dynamics.plant_period_lanes``).
A single :func:`rollout` is a batch of one; a rollout's result is the same to the bit
whatever block and lane it lands in, and whatever its neighbours.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from controllers.mixing import Mixer, Mixing, continue_command
from controllers.sample import Sample, frozen
from rada_model import dynamics as dyn
from rada_model import noise as nz
from rada_model.names import N_ACT, N_STATE, Actuator, Input, LinState, Output
from rada_model.parameters import Params
from rada_model.simulator import (
    DIVERGED,
    N_CAM,
    N_MEAS,
    OK,
    STATUS,
    CameraConfig,
    SimConfig,
    Simulator,
    camera_sample,
    new_camera_state,
    plant_status,
)
from rada_model.simulator import compile_kernels as compile_plant_kernels


# ---------------------------------------------------------------------------- one period
class ClosedLoop:
    """One controller flying one simulated plant, a period per :meth:`step`.

    Parameters
    ----------
    controller
        A runtime controller of ``controllers.registry.build`` (its ``step``, ``mixer``,
        ``feedforward``, ``initial_state``, ``bumpless_state``).
    plant : Simulator
        The simulated robot (``rada_model.simulator.Simulator``); its parameters may differ
        from the controller's design model (the shadow simulation, the emulator's reality).
    """

    def __init__(self, controller, plant: Simulator):
        self.controller = controller
        self.plant = plant
        self.z = controller.initial_state()
        self.U = np.zeros(5)
        self.motors = controller.mixer(self.U, plant.y, np.zeros(5))
        self.batteries = np.array([plant.params.V_quad, plant.params.V_bat])
        self.prev_y = plant.y
        self._link = None  # the camera link's LossChannel, made when the camera loses packets
        self._link_key = (0.0, None)
        self._last_y = np.zeros(5)
        self.lost = False
        """Whether the last period's camera packet was lost."""

    def _received(self, y: np.ndarray, refs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """What the controller gets this period: ``y``, or in a lost period the substitute of
        ``controllers.camera_loss`` (the camera link of the plant's camera and seed, stream 0:
        the compiled :func:`rollout` of the same seed loses the same periods)."""
        cam = getattr(self.plant, "camera", None)  # a replayed plant has none: nothing lost
        key = (cam.loss, cam.burst) if cam is not None else (0.0, None)
        if key != self._link_key:
            from rada_model.camera_link import LossChannel
            self._link_key = key
            self._link = (LossChannel(cam.loss, cam.burst, self.plant.seed) if key[0] else
                          None)
        self.lost = self._link is not None and self._link.lost()
        if not self.lost:
            self._last_y = y
            return y, refs
        from controllers.camera_loss import substitute, substitution
        H, hold = substitution(self.controller)
        return substitute(H, hold, self.z, self._last_y, refs)

    @property
    def t(self) -> float:
        """The plant's time [s] (the start of the next period)."""
        return self.plant.t

    @property
    def ok(self) -> bool:
        """The mast is up and the state finite."""
        return self.plant.status == "ok"

    def step(self, refs, batteries=None) -> Sample:
        """Run one period with references ``refs`` (5) and ``batteries`` (V_quad, V_bat).

        Battery voltages that are missing, not finite or not positive keep the previous ones
        (the plant's nominal voltages at first).

        Returns
        -------
        Sample
            The period: the measurement and state at its start, the commands computed from
            them and held during it, the batteries it ran on.
        """
        refs = np.asarray(refs, dtype=float)
        if batteries is not None:
            b = np.asarray(batteries, dtype=float)
            if b.shape == (2,) and np.all(np.isfinite(b)) and np.all(b > 0):
                self.batteries = b.copy()
        plant = self.plant
        y = plant.y
        if self.ok:
            ctrl = self.controller
            y_in, r_in = self._received(y, refs)
            self.z, U = ctrl.step(self.z, r_in, y_in)
            if ctrl.feedforward is not None:
                U = U + ctrl.feedforward(refs)
            self.U = U
            self.motors = ctrl.mixer(U, y_in, refs)
        else:  # the mast fell: motors stopped
            self.U = np.zeros(5)
            self.motors = np.zeros(8)
        period = Sample(t=plant.t, y=frozen(y), positions=frozen(plant.positions),
                        U=frozen(self.U), motors=frozen(self.motors), state=frozen(plant.state),
                        batteries=frozen(self.batteries), status=plant.status)
        self.prev_y = y
        plant.step(self.motors, V_quad=self.batteries[0], V_bat=self.batteries[1])
        return period

    def sample(self) -> Sample:
        """The current instant: the latest measurement with the commands now held."""
        p = self.plant
        return Sample(t=p.t, y=frozen(p.y), positions=frozen(p.positions), U=frozen(self.U),
                      motors=frozen(self.motors), state=frozen(p.state),
                      batteries=frozen(self.batteries), status=p.status)

    def state_estimate(self) -> np.ndarray:
        """Eq. 6.1's state for a bumpless swap: the running LQG's estimates where it has them,
        else the measurements, with the angle rates from the last two samples."""
        x_hat = np.zeros(8)
        y, y0 = self.plant.y, self.prev_y
        dt = self.plant.config.dt
        x_hat[[LinState.PHI, LinState.THETA, LinState.PSI, LinState.XDOT, LinState.YDOT]] = y
        x_hat[[LinState.PHIDOT, LinState.THETADOT, LinState.PSIDOT]] = (y[:3] - y0[:3]) / dt
        for zi, xi in getattr(self.controller, "estimate_index", ()):
            x_hat[xi] = self.z[zi]
        return x_hat

    def swap(self, controller, refs) -> None:
        """Continue with ``controller`` from this period on, bumpless: its state is set so its
        first command gives the motors what the running controller would have given them this
        period (the running one's command for this period's measurement and references, through
        ``controllers.mixing.continue_command``: the same U when both mix alike; u_x, u_y
        rotated by the yaw and the sign offsets moved when one mixes by eq. 3.37 and the other
        by eq. 5.1; net of the new one's feedforward), from the running one's state estimate.
        The robot's swap of a controller update, and the shadow simulation's beside it; a swap
        to the same matrices changes nothing at all."""
        refs = np.asarray(refs, dtype=float)
        y = self.plant.y
        old = self.controller
        _, u = old.step(self.z, refs, y)
        if old.feedforward is not None:
            u = u + old.feedforward(refs)
        u = continue_command(u, old.mixer, controller.mixer, float(y[Output.PSI]), refs)
        if controller.feedforward is not None:
            u = u - controller.feedforward(refs)
        self.z = controller.bumpless_state(self.state_estimate(), u, refs, y)
        self.controller = controller


# ---------------------------------------------------------------------------- compiled form
@dataclass(frozen=True)
class LinearController:
    """A discrete linear controller ``x+ = A x + B [r; y]``, ``U = C x + D [r; y]`` (eq. 6.21)
    with its mixing and feedforward: what the compiled loop runs.

    Build it from a runtime controller with :meth:`of`.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    mixer: Mixer
    feedforward: object = None
    loss_H: np.ndarray | None = None
    """(5, n) prediction of each output from the state in a lost period
    (``controllers.camera_loss``); ``None``: every output holds."""
    loss_hold: np.ndarray | None = None
    """(5,) per output in a lost period: 1 holds the last received measurement, 0 takes the
    prediction, 2 the prediction for the measurement and the reference (``camera_loss``)."""

    @classmethod
    def of(cls, controller) -> LinearController:
        """The state-space form of a runtime controller (exact for the LQGs; for the PID set
        exact at yaw 0, where its robot-frame velocity loops need no rotation)."""
        if isinstance(controller, cls):
            return controller
        from controllers.camera_loss import substitution
        A, B, C, D = controller.state_space()
        return cls(A, B, C, D, controller.mixer, controller.feedforward,
                   *substitution(controller))

    def loss_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, hold) of a lost period as the compiled loop takes them (hold as uint8)."""
        n = self.A.shape[0]
        H = np.zeros((5, n)) if self.loss_H is None else self.loss_H
        hold = np.ones(5) if self.loss_hold is None else self.loss_hold
        return (np.ascontiguousarray(H, dtype=float),
                np.ascontiguousarray(np.asarray(hold, dtype=np.uint8)))

    def arrays(self):
        return tuple(np.ascontiguousarray(m, dtype=float) for m in (self.A, self.B, self.C, self.D))

    def stacked_T(self) -> np.ndarray:
        """``[[A, B], [C, D]]`` transposed, contiguous: the compiled loop's form."""
        return np.ascontiguousarray(np.block([[self.A, self.B], [self.C, self.D]]).T,
                                    dtype=float)

    def feedforward_of(self, refs: np.ndarray) -> np.ndarray:
        """The (periods, 5) feedforward on U for (periods, 5) references."""
        if self.feedforward is None:
            return np.zeros_like(refs)
        return np.ascontiguousarray(self.feedforward.batch(refs), dtype=float)


@njit(cache=True)
def mix_into(Uc, psi, yaw_mixing, u_nom, offset, rx, ry, a):
    """Eq. 3.37 at yaw ``psi`` (``yaw_mixing``) or eq. 5.1 into ``a[0:8]``."""
    ux = Uc[Input.X] + offset * np.sign(rx)
    uy = Uc[Input.Y] + offset * np.sign(ry)
    c, s = (np.cos(psi), np.sin(psi)) if yaw_mixing else (1.0, 0.0)
    a[Actuator.U1] = u_nom + Uc[Input.THETA]
    a[Actuator.U2] = u_nom - Uc[Input.PHI]
    a[Actuator.U3] = u_nom - Uc[Input.THETA]
    a[Actuator.U4] = u_nom + Uc[Input.PHI]
    a[Actuator.UW1] = -Uc[Input.PSI] - c * ux - s * uy
    a[Actuator.UW2] = -Uc[Input.PSI] - s * ux + c * uy
    a[Actuator.UW3] = -Uc[Input.PSI] + c * ux + s * uy
    a[Actuator.UW4] = -Uc[Input.PSI] + s * ux - c * uy


@njit(cache=True, nogil=True)
def _closed_loop_lanes(r0, nl, S0, PK, MT, XC0, REFS, UFF, RIDX, yaw_mixing, u_nom, offset, BAT,
                       dt, nsub, method, NOISE, RNG0, DELAY, SPAN, fall_limit, out_y, out_u,
                       out_s, done, status, LOST, LH, hold):
    """Rollouts ``r0 .. r0 + nl - 1`` of a batch (``nl <= LANES``) side by side, period by
    period: each one's controller, mixing, noise and camera on its own, then their plants in
    one block (``rada_model.dynamics.plant_period_lanes``, which vectorises across them; a
    block of one rollout integrates it alone, ``plant_period``). Every rollout's result is what
    it would be alone, to the bit: lanes do not mix, the two plants give the same bits, and a
    block's unused lanes fly a copy of its first.

    Per rollout ``r``: plant ``PK[r]`` from ``S0[r]``, controller ``MT[r]`` (or ``MT[0]`` for
    all) from ``XC0[r]``, references and feedforward ``REFS[RIDX[r]]``, ``UFF[RIDX[r]]``,
    batteries ``BAT[r]`` (1 or periods, 2), camera noise ``NOISE[r]`` from the stream state
    ``RNG0[r]`` (``rada_model.noise``), camera delay ``DELAY[r]`` and velocity span ``SPAN[r]``,
    lost camera packets ``LOST[r]`` (periods, or empty: none lost). ``S0[r]`` and ``XC0[r]``
    come back holding its final plant and controller states, ``done[r]`` its periods,
    ``status[r]`` how it ended (after a fall it stops). ``out_s[r]`` records its states when it
    has a row per period.

    The controller ``[x_c+; U] = [[A, B], [C, D]] [x_c; r; y]`` (eq. 6.21) plus the
    feedforward on ``U``: ``MT`` is the matrix transposed (``LinearController.stacked_T``), one
    pass over its rows, each a contiguous vector of x_c+ and U coefficients, four rows at a time,
    so that each output is loaded and stored once per four terms, which it still adds one after
    the other, in the order of the rows. A lost period's controller input is ``LH x_c`` (``hold``
    0; 2: the reference too) or the last received measurement (``hold`` 1),
    ``controllers.camera_loss``; the recorded ``out_y`` stays the camera's sample.
    """
    L = dyn.LANES
    n_steps = REFS.shape[1]
    nc = XC0.shape[1]
    per_ctrl = MT.shape[0] > 1
    nz_ = MT.shape[1]  # nc + 10 inputs (r, y)
    no = MT.shape[2]  # nc + 5 outputs (x_c+, U)
    nz4 = nz_ - nz_ % 4
    B = np.zeros(dyn.BLOCK_SIZE)
    AUX = np.zeros((L, dyn.N_AUX))
    SC = np.zeros((L, dyn.LANE_SCRATCH))
    WORK, HELD = np.zeros((5, N_STATE)), np.zeros(N_ACT)
    XC = np.zeros((L, nc))
    Z = np.zeros((L, nz_))
    ACC = np.zeros((L, no))
    A = np.zeros((L, N_ACT))
    S = np.zeros((L, N_STATE))
    SV = np.zeros((L, N_STATE))
    Y = np.zeros((L, N_MEAS))
    UC = np.zeros((L, 5))
    NS = np.zeros((L, N_CAM))
    YL = np.zeros((L, 5))
    RNG = np.zeros(L, dtype=np.uint64)
    dmax = 0
    for lane in range(nl):
        dmax = max(dmax, DELAY[r0 + lane])
    BUF = np.zeros((L, dmax + 1, N_CAM))
    CAM = np.zeros((L, new_camera_state(dt, 1).shape[0]))
    active = np.zeros(L, dtype=np.bool_)
    for lane in range(L):
        r = r0 + lane if lane < nl else r0  # unused lanes: a copy of the first
        dyn.lane_set(B, dyn.Row.S, lane, S0[r])
        dyn.lane_set(B, dyn.Row.P, lane, PK[r])
    for lane in range(nl):
        r = r0 + lane
        active[lane] = True
        for i in range(nc):
            XC[lane, i] = XC0[r, i]
        CAM[lane] = new_camera_state(dt, SPAN[r])
        RNG[lane] = nz.scaled_normals(RNG0[r], NOISE[r], NS[lane])
        for i in range(N_STATE):
            S[lane, i] = S0[r, i]
        camera_sample(dyn.seen(S[lane], AUX[lane], PK[r], SV[lane]), NS[lane], CAM[lane],
                      BUF[lane, :DELAY[r] + 1], Y[lane])
    left = nl
    for k in range(n_steps):
        for lane in range(nl):
            if not active[lane]:
                continue
            r = r0 + lane
            q = RIDX[r]  # the rollout's references and feedforward
            c = r if per_ctrl else 0  # its controller
            for i in range(nc):
                Z[lane, i] = XC[lane, i]
            for i in range(5):
                Z[lane, nc + i] = REFS[q, k, i]
                Z[lane, nc + 5 + i] = Y[lane, i]
            if LOST.shape[1] > 0:
                if LOST[r, k]:
                    for i in range(5):
                        if hold[i] == 1:
                            Z[lane, nc + 5 + i] = YL[lane, i]
                        else:
                            v = 0.0
                            for j in range(nc):
                                v += LH[i, j] * XC[lane, j]
                            Z[lane, nc + 5 + i] = v
                            if hold[i] == 2:  # the integrator of e = r - y stands still
                                Z[lane, nc + i] = v
                else:
                    for i in range(5):
                        YL[lane, i] = Y[lane, i]
            for i in range(no):
                ACC[lane, i] = 0.0
            for j in range(0, nz4, 4):
                z0, z1, z2, z3 = Z[lane, j], Z[lane, j + 1], Z[lane, j + 2], Z[lane, j + 3]
                for i in range(no):
                    ACC[lane, i] = ((((ACC[lane, i] + MT[c, j, i] * z0) + MT[c, j + 1, i] * z1)
                                  + MT[c, j + 2, i] * z2) + MT[c, j + 3, i] * z3)
            for j in range(nz4, nz_):
                zj = Z[lane, j]
                for i in range(no):
                    ACC[lane, i] += MT[c, j, i] * zj
            for i in range(nc):
                XC[lane, i] = ACC[lane, i]
            for i in range(5):
                UC[lane, i] = ACC[lane, nc + i] + UFF[q, k, i]
                out_y[r, k, i] = Y[lane, i]
                out_u[r, k, i] = UC[lane, i]
            if out_s.shape[1] == n_steps:
                for i in range(N_STATE):
                    out_s[r, k, i] = S[lane, i]
            kb = k if BAT.shape[1] > 1 else 0
            A[lane, Actuator.V_QUAD] = BAT[r, kb, 0]
            A[lane, Actuator.V_BAT] = BAT[r, kb, 1]
            mix_into(UC[lane], Z[lane, nc + 5 + Output.PSI], yaw_mixing, u_nom, offset,
                     REFS[q, k, Output.XDOT], REFS[q, k, Output.YDOT], A[lane])
            dyn.lane_set(B, dyn.Row.A, lane, A[lane])
        if nl == 1:  # one rollout: the plant alone, not a block of four lanes (the same bits)
            dyn.plant_period(S[0], AUX[0], A[0], PK[r0], k * dt, dt, nsub, method, WORK, HELD)
        else:
            dyn.plant_period_lanes(B, AUX, dt, nsub, method, SC)
        for lane in range(nl):
            if not active[lane]:
                continue
            r = r0 + lane
            if nl > 1:
                dyn.lane_get(B, dyn.Row.S, lane, S[lane])
            code = plant_status(S[lane], fall_limit)
            if code != OK:
                active[lane] = False
                done[r], status[r] = k + 1, code
                left -= 1
                continue
            RNG[lane] = nz.scaled_normals(RNG[lane], NOISE[r], NS[lane])
            camera_sample(dyn.seen(S[lane], AUX[lane], PK[r], SV[lane]), NS[lane], CAM[lane],
                          BUF[lane, :DELAY[r] + 1], Y[lane])
        if left == 0:
            break
    for lane in range(nl):
        r = r0 + lane
        if active[lane]:
            done[r], status[r] = n_steps, OK
        for i in range(N_STATE):
            S0[r, i] = S[lane, i]
        for i in range(nc):
            XC0[r, i] = XC[lane, i]


@njit(cache=True, parallel=True, nogil=True)
def _closed_loop_batch(S0, PK, MT, XC0, REFS, UFF, RIDX, yaw_mixing, u_nom, offset, BAT, dt,
                       nsub, method, NOISE, RNG0, DELAY, SPAN, fall_limit, out_y, out_u, out_s,
                       done, status, LOST, LH, hold):
    """The batch's rollouts (``_closed_loop_lanes``' arrays, one row per rollout) in blocks of
    ``LANES``, the blocks over all cores. Releases the GIL (a caller's thread can compute
    metrics of the previous batch meanwhile)."""
    n = S0.shape[0]
    L = dyn.LANES
    for b in prange((n + L - 1) // L):
        _closed_loop_lanes(b * L, min(L, n - b * L), S0, PK, MT, XC0, REFS, UFF, RIDX,
                           yaw_mixing, u_nom, offset, BAT, dt, nsub, method, NOISE, RNG0, DELAY,
                           SPAN, fall_limit, out_y, out_u, out_s, done, status, LOST, LH, hold)


@dataclass
class Rollout:
    """A closed-loop run: time, camera measurements, commands, states (if recorded), status."""

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    states: np.ndarray | None
    status: str
    periods: int


@dataclass
class BatchRollout:
    """N closed-loop runs: measurements (N, periods, 5), commands, final states, status, the
    controllers' final states (where a run can continue from) and, if recorded, every state."""

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    final_states: np.ndarray
    periods: np.ndarray
    status: list[str]
    final_xc: np.ndarray | None = None
    states: np.ndarray | None = None  # (N, periods, 18) with ``record_states``


def _writable(a) -> np.ndarray:
    """``a`` as a C-contiguous, writable float array (a copy only when needed): a read-only
    array (a published sample's, a broadcast view) is another type to numba, and each type
    compiles the kernels it is passed to once more (a cold start each)."""
    return np.require(a, dtype=float, requirements=("C", "W"))


def _check_refs(refs) -> np.ndarray:
    refs = _writable(refs)
    if refs.ndim != 2 or refs.shape[1] != 5 or not np.all(np.isfinite(refs)):
        raise ValueError("references must be a finite (periods, 5) array")
    return refs


def _batteries(batteries, plist: list[Params], n_steps: int) -> np.ndarray:
    """(N, 1 or periods, 2) battery voltages: per rollout from each plant's nominal voltages,
    or ``batteries`` given as (2,), (periods, 2) or (N, periods, 2)."""
    N = len(plist)
    if batteries is None:
        return np.array([[[p.V_quad, p.V_bat]] for p in plist])
    b = np.asarray(batteries, dtype=float)
    if b.shape == (2,):
        b = np.broadcast_to(b, (N, 1, 2))
    elif b.shape == (n_steps, 2):
        b = np.broadcast_to(b, (N, n_steps, 2))
    elif b.shape not in ((N, n_steps, 2), (N, 1, 2)):
        raise ValueError(f"batteries must be (2,), ({n_steps}, 2) or ({N}, {n_steps}, 2), got "
                         f"{b.shape}")
    if not (np.all(np.isfinite(b)) and np.all(b >= 0.0)):
        raise ValueError("battery voltages must be finite and non-negative")
    return _writable(b)


def _per_rollout_cameras(camera, N: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cams = [camera] * N if isinstance(camera, CameraConfig) else list(camera)
    if len(cams) != N:
        raise ValueError(f"got {len(cams)} cameras for {N} rollouts")
    cams = [c.validate() for c in cams]
    return (np.array([c.noise_std for c in cams], dtype=float),
            np.array([c.delay for c in cams], dtype=np.int64),
            np.array([c.velocity_span for c in cams], dtype=np.int64))


def rollout(params: Params, controller, refs: np.ndarray, state0: np.ndarray | None = None,
            xc0: np.ndarray | None = None, config: SimConfig = SimConfig(),
            camera: CameraConfig = CameraConfig(), seed: int = 0, record_states: bool = True,
            stream: int = 0, batteries=None) -> Rollout:
    """One compiled closed-loop run over ``len(refs)`` periods.

    Parameters
    ----------
    params : Params
        The plant.
    controller : LinearController or runtime controller
        Converted with :meth:`LinearController.of`.
    refs : ndarray, shape (periods, 5)
        References of (phi, theta, psi, xdot, ydot) per period.
    state0, xc0 : ndarray, optional
        Initial plant state (default upright at rest) and controller state (default 0).
    config, camera : SimConfig, CameraConfig
    seed, stream : int
        The camera noise is stream ``stream`` of ``seed`` (``rada_model.noise``): stream 0 is
        what a ``Simulator`` with that seed draws, stream ``r`` what rollout ``r`` of a batch
        draws.
    record_states : bool
        Keep the plant's state of every period.
    batteries : array_like, optional
        (V_quad, V_bat), constant (2,) or per period (periods, 2); default the plant's nominal.
    """
    b = rollout_batch(params, controller, _check_refs(refs),  # one sequence: one rollout
                      states0=None if state0 is None else dyn.check_state(state0)[None],
                      config=config, camera=camera, seed=seed, batteries=batteries,
                      streams=[stream], xc0=None if xc0 is None else np.asarray(xc0)[None],
                      record_states=record_states)
    k = int(b.periods[0])
    return Rollout(t=b.t[:k], y=b.y[0, :k], u=b.u[0, :k],
                   states=b.states[0, :k] if record_states else None, status=b.status[0],
                   periods=k)


def _batch_controllers(controller, N: int) -> tuple[LinearController, np.ndarray]:
    """The controllers of a batch: the first (its mixing and feedforward serve all) and the
    (1 or N, nz, no) stacked, transposed matrices."""
    if isinstance(controller, (list, tuple)):
        lcs = [LinearController.of(c) for c in controller]
        if len(lcs) != N:
            raise ValueError(f"got {len(lcs)} controllers for {N} rollouts")
        first = lcs[0]
        for c in lcs[1:]:
            if (c.A.shape != first.A.shape or c.mixer != first.mixer
                    or c.feedforward is not first.feedforward):
                raise ValueError("the controllers of a batch must share their state dimension, "
                                 "mixing and feedforward")
        return first, np.ascontiguousarray(np.stack([c.stacked_T() for c in lcs]))
    lc = LinearController.of(controller)
    return lc, lc.stacked_T()[None]


def _batch_refs(lc: LinearController, refs, N: int, ref_index=None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M, periods, 5) references, their feedforward, and the (N,) index of each rollout's:
    one sequence for all (M = 1), one per rollout (M = N), or M sequences and ``ref_index``."""
    arr = np.asarray(refs, dtype=float)
    if arr.ndim == 3:
        if ref_index is None and arr.shape[0] != N:
            raise ValueError(f"got references for {arr.shape[0]} rollouts, not {N}")
        R = np.ascontiguousarray(np.stack([_check_refs(a) for a in arr]))
    else:
        R = _check_refs(arr)[None]
    if ref_index is not None:
        idx = np.asarray(ref_index)
        if idx.shape != (N,) or idx.size and not (np.issubdtype(idx.dtype, np.integer)
                                                  and np.all((idx >= 0) & (idx < R.shape[0]))):
            raise ValueError(f"ref_index must hold {N} indices into the {R.shape[0]} reference "
                             "sequences")
        idx = idx.astype(np.int64)
    else:
        idx = np.arange(N, dtype=np.int64) if R.shape[0] > 1 else np.zeros(N, dtype=np.int64)
    return R, np.ascontiguousarray(np.stack([lc.feedforward_of(a) for a in R])), idx


def _batch_seeds(seed, streams, N: int) -> tuple[list, list]:
    """The (N,) seeds and stream indices of a batch's rollouts."""
    seeds = ([seed] * N if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool)
             else list(seed))
    idx = list(range(N)) if streams is None else list(streams)
    if len(seeds) != N or len(idx) != N:
        raise ValueError(f"need one seed (or {N}) and {N} stream indices for {N} rollouts")
    return seeds, idx


def _loss_masks(cams, seeds, idx, n_steps: int) -> np.ndarray:
    """(N, periods) lost camera packets of each rollout (``rada_model.camera_link``, the
    rollout's seed and stream), or (N, 0) when no camera loses any."""
    from rada_model.camera_link import loss_mask
    if not any(c.loss > 0 for c in cams):
        return np.zeros((len(cams), 0), dtype=np.uint8)
    return np.stack([loss_mask(c.loss, c.burst, int(s), int(i), n_steps)
                     for c, s, i in zip(cams, seeds, idx, strict=True)])


def _batch_rng(seed, streams, N: int) -> np.ndarray:
    """The (N,) noise stream states: stream ``streams[r]`` (default ``r``) of ``seed`` (one
    seed for all or one per rollout)."""
    seeds, idx = _batch_seeds(seed, streams, N)
    return np.array([nz.stream_state(int(s), int(i)) for s, i in zip(seeds, idx, strict=False)],
                    dtype=np.uint64)


def rollout_batch(params: list[Params] | Params, controller, refs: np.ndarray,
                  states0: np.ndarray | None = None, n: int | None = None,
                  config: SimConfig = SimConfig(),
                  camera: CameraConfig | list[CameraConfig] = CameraConfig(), seed=0,
                  batteries=None, streams=None, xc0: np.ndarray | None = None,
                  ref_index=None, record_states: bool = False) -> BatchRollout:
    """N compiled closed-loop runs at once, in parallel over the machine's cores.

    Parameters
    ----------
    params : Params or list of Params
        One plant for all ``n`` rollouts, or one per rollout (Monte Carlo over the robot).
    controller : LinearController or runtime controller, or a list of them
        The same controller (designed on the nominal model) flies every plant, or one per
        rollout (a tuning generation); a list must share the state dimension, the mixing and
        the feedforward.
    refs : ndarray, shape (periods, 5), (N, periods, 5) or (M, periods, 5)
        The references of every rollout, or of each (both axes of a step test in one batch),
        or M sequences that ``ref_index`` gives the rollouts.
    states0 : ndarray, shape (N, 18), optional
        Initial states (default each plant upright at rest).
    n : int, optional
        The number of rollouts when ``params`` is one plant.
    config : SimConfig
    camera : CameraConfig or list of CameraConfig
        One camera for all, or one per rollout (noise and delay per rollout).
    seed : int or sequence of int
        Rollout ``r`` draws its camera noise from stream ``streams[r]`` of ``seed`` (or of
        ``seed[r]``), inside the compiled loop, so the batch is deterministic whatever the
        thread count and rollout ``r`` equals ``rollout(..., seed=seed, stream=streams[r])``
        bit for bit, whatever else is in the batch (chunks of a sweep equal the whole).
    batteries : array_like, optional
        (2,), (periods, 2) or (N, periods, 2); default each plant's nominal voltages.
    streams : sequence of int, optional
        The noise stream of each rollout; default ``r`` for rollout ``r``.
    xc0 : ndarray, shape (N, controller states), optional
        Initial controller states (default 0): with ``states0`` and a previous batch's
        ``final_states`` and ``final_xc``, a run continues where that one ended.
    ref_index : sequence of int, optional
        Rollout ``r`` flies ``refs[ref_index[r]]``: a few sequences for many rollouts (a sweep's
        axes) are checked and given their feedforward once, and not copied per rollout; the
        results are those of the same references given one per rollout, to the bit.
    record_states : bool
        Keep every rollout's plant state of every period (``states``).
    """
    plist = [params] * (n or 1) if isinstance(params, Params) else list(params)
    if n is not None and len(plist) != n:
        raise ValueError(f"got {len(plist)} parameter sets for {n} rollouts")
    if states0 is not None:
        states0 = np.array(states0, dtype=float)
        if len(plist) == 1 and states0.shape[0] > 1:
            plist = plist * states0.shape[0]
    N = len(plist)
    if isinstance(params, Params) and n is None:
        for many in (controller, refs if ref_index is None else list(ref_index)):
            # one plant, N controllers or references (or reference indices): N rollouts
            size = (len(many) if isinstance(many, (list, tuple))
                    else many.shape[0] if np.ndim(many) == 3 else 1)
            if size > 1:
                plist, N = plist * size, size
                break
    lc, MT = _batch_controllers(controller, N)
    config = config.validate()
    REFS, UFF, RIDX = _batch_refs(lc, refs, N, ref_index)
    n_steps = REFS.shape[1]
    PK = np.stack([dyn.pack(p.validate()) for p in plist])
    S0 = (np.stack([dyn.equilibrium_state(p, pk=pk) for p, pk in zip(plist, PK, strict=False)])
          if states0 is None else states0)
    if S0.shape != (N, N_STATE) or not np.all(np.isfinite(S0)):
        raise ValueError(f"initial states must be a finite ({N}, {N_STATE}) array")
    noise, delay, span = _per_rollout_cameras(camera, N)
    bat = _batteries(batteries, plist, n_steps)
    rng0 = _batch_rng(seed, streams, N)
    lost = _loss_masks([camera] * N if isinstance(camera, CameraConfig) else list(camera),
                       *_batch_seeds(seed, streams, N), n_steps)
    out_y = np.zeros((N, n_steps, 5))
    out_u = np.zeros((N, n_steps, 5))
    done = np.zeros(N, dtype=np.int64)
    status = np.zeros(N, dtype=np.int64)
    XC0 = np.zeros((N, lc.A.shape[0]))
    if xc0 is not None:
        xc0 = np.asarray(xc0, dtype=float)
        if xc0.shape != XC0.shape or not np.all(np.isfinite(xc0)):
            raise ValueError(f"initial controller states must be a finite {XC0.shape} array")
        XC0[:] = xc0
    states = np.zeros((N, n_steps if record_states else 0, N_STATE))
    args = (S0, PK, MT, XC0, REFS, UFF, RIDX, lc.mixer.mode == Mixing.YAW, lc.mixer.u_nom,
            lc.mixer.sign_offset, bat, config.dt, config.substeps,
            dyn.method_code(config.integrator), noise, rng0, delay, span, config.fall_limit,
            out_y, out_u, states, done, status, lost, *lc.loss_arrays())
    if N <= dyn.LANES:  # one block: no threads to start and wait for
        _closed_loop_lanes(0, N, *args)
    else:
        _closed_loop_batch(*args)
    return BatchRollout(t=np.arange(n_steps) * config.dt, y=out_y, u=out_u, final_states=S0,
                        periods=done, status=[STATUS[c] for c in status], final_xc=XC0,
                        states=states if record_states else None)


def reference_rollout(params: Params, controller, refs: np.ndarray,
                      state0: np.ndarray | None = None, config: SimConfig = SimConfig(),
                      camera: CameraConfig = CameraConfig(), seed: int = 0, rtol: float = 1e-10,
                      atol: float = 1e-12, stream: int = 0) -> Rollout:
    """The same closed loop as :func:`rollout` with each period integrated by scipy's DOP853 at
    a tight tolerance: the reference the fixed-step integrator is measured against (slow)."""
    from scipy.integrate import solve_ivp
    lc = LinearController.of(controller)
    params, config, camera = params.validate(), config.validate(), camera.validate()
    if camera.loss:
        raise ValueError("the reference rollout has no lossy camera link")
    refs = _check_refs(refs)
    uff = lc.feedforward_of(refs)
    Ac, Bc, Cc, Dc = lc.arrays()
    pk = dyn.pack(params)
    if pk[dyn.Packed.PERIOD_MECH] or camera.velocity_span != 1:
        raise ValueError("the reference rollout integrates the model without the per-period "
                         "mechanisms (wheel_slew, wheel_lag, propeller_lag, mast_flex_hz) and "
                         "with a velocity span of 1")
    n = refs.shape[0]
    s = (dyn.equilibrium_state(params) if state0 is None else dyn.check_state(state0)).copy()
    xc = np.zeros(Ac.shape[0])
    rng = nz.stream_state(seed, stream)
    std = np.asarray(camera.noise_std, dtype=float)
    noise = np.zeros(N_CAM)
    cam = new_camera_state(config.dt)
    buf = np.zeros((camera.delay + 1, N_CAM))
    m = np.zeros(N_MEAS)
    a = np.zeros(N_ACT)
    a[Actuator.V_QUAD], a[Actuator.V_BAT] = params.V_quad, params.V_bat
    out_y, out_u, out_s = np.zeros((n, 5)), np.zeros((n, 5)), np.zeros((n, N_STATE))
    rng = np.uint64(nz.scaled_normals(rng, std, noise))
    camera_sample(s, noise, cam, buf, m)
    ds = np.empty(N_STATE)

    def f(t, x):
        dyn.deriv(t, x, a, pk, ds)
        return ds.copy()

    for k in range(n):
        v = np.concatenate([refs[k], m[:5]])
        Uc = Cc @ xc + Dc @ v + uff[k]
        xc = Ac @ xc + Bc @ v
        out_y[k], out_u[k], out_s[k] = m[:5], Uc, s
        mix_into(Uc, m[Output.PSI], lc.mixer.mode == Mixing.YAW, lc.mixer.u_nom,
                  lc.mixer.sign_offset, refs[k, Output.XDOT], refs[k, Output.YDOT], a)
        sol = solve_ivp(f, (k * config.dt, (k + 1) * config.dt), s, method="DOP853",
                        rtol=rtol, atol=atol)
        s = sol.y[:, -1].copy()
        code = plant_status(s, config.fall_limit)
        if code != OK:
            return Rollout(np.arange(k + 1) * config.dt, out_y[:k + 1], out_u[:k + 1],
                           out_s[:k + 1], STATUS[code], k + 1)
        rng = np.uint64(nz.scaled_normals(rng, std, noise))
        camera_sample(s, noise, cam, buf, m)
    return Rollout(np.arange(n) * config.dt, out_y, out_u, out_s, "ok", n)


def compile_all_kernels(params: Params | None = None) -> None:
    """Compile every kernel of the plant and the loop now (or load them from numba's cache):
    the plant's (:func:`rada_model.simulator.compile_kernels`), then a rollout and a batch of
    two periods on ``params`` (default: the parameter set of Table 4.5) with a controller of
    zeros, the camera link's bursts (``rada_model.camera_link.loss_mask``) and the step
    metrics' (``controllers.metrics.compile_kernels``). Each process that
    needs a kernel that no other process has cached yet compiles it itself
    (``docs/measurements.md``: seconds of a core): a program that starts several at once (the
    test suite) calls this first, once."""
    if params is None:
        from rada_model.parameter_sets import parameter_set
        params = parameter_set()
    compile_plant_kernels(params)
    lc = LinearController(np.zeros((1, 1)), np.zeros((1, 10)), np.zeros((5, 1)),
                          np.zeros((5, 10)), Mixer.for_params(params))
    refs = np.zeros((2, 5))
    rollout(params, lc, refs)
    rollout_batch(params, lc, refs, n=dyn.LANES + 1)  # a block alone, and blocks over the cores
    from rada_model.camera_link import loss_mask
    loss_mask(0.5, 2.0, 0, 0, 2)  # the camera link's bursts
    from controllers.metrics import compile_kernels as compile_metric_kernels
    compile_metric_kernels()


__all__ = ["BatchRollout", "ClosedLoop", "DIVERGED", "LinearController", "Rollout", "Sample",
           "compile_all_kernels", "frozen", "reference_rollout", "rollout", "rollout_batch"]
