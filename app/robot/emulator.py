"""The robot emulator: a separate process that behaves like RADA on the UDP wire protocol.

We have no robot. ``rada robot-emulator`` stands in for it: it runs the full nonlinear model
(:class:`rada_model.simulator.Simulator`) in real time at 100 Hz, flies it with its own onboard
controller, takes the console's commands from an :class:`app.link.sockets.CommandReceiver` and
sends 100 Hz telemetry with an :class:`app.link.sockets.TelemetrySender`, exactly as
``docs/telemetry.md`` describes the robot. The console cannot tell it from the robot except by
:attr:`app.link.protocol.Flag.SIMULATED`, which the emulator always sets. Its onboard loop is the
project's one closed loop (:class:`controllers.closed_loop.ClosedLoop`).

Profiles (``rada_model.profiles``, files in ``static/profiles/``, or any FILE.toml in their
format, ``docs/profiles.md``):

``reality`` (the default)
    The real robot as calibrated against the thesis's real-robot step tests
    (``docs/reality.md``): its plant parameters, camera noise and delay, and slowly sagging
    batteries. The plant is driven by the true voltages; the telemetry reports them with the
    profile's seeded measurement noise, as the robot's ADC would.
``ideal``
    The thesis's model itself: Table 4.5, no offsets, no noise, no delay, no ovality, nominal
    batteries.

The onboard controller is always designed on the NOMINAL model (``registry.build(name,
parameter_set("table-4.5"))``, which carries the mixing of that model): the robot's code was
designed on the thesis's model, not on the true parameters.

References and the deadman (robot side)
---------------------------------------
Each period the references in force come from the last accepted command through
:func:`app.link.protocol.commanded_refs`:

* a fresh command (accepted within :data:`app.link.protocol.HEARTBEAT_TIMEOUT_S` = 0.25 s) gives
  (psi_ref, xdot_ref, ydot_ref); the velocity references are clamped to
  +-:data:`VELOCITY_LIMIT` (0.5 m/s) each, and :attr:`Flag.REFS_CLAMPED` is set in every
  period where clamping changed them;
* a ``stop`` command brings every reference to zero, the yaw reference included (the
  protocol's definition of ``stop``);
* **a lost heartbeat** (no command yet, or none for more than 0.25 s) sets
  :attr:`Flag.HEARTBEAT_LOST` and zeroes the velocity references (within 0.3 s of the last
  command, at the 10 ms period) **but holds the heading**: psi_ref stays at the yaw reference in
  force when the heartbeat was lost, instead of jumping to 0 (earth-frame yaw 0), which would
  spin a robot whose driver just let go. The telemetry's ``psi_ref`` shows the held value.
  Before the first command the held heading is 0.

Fall
----
When the mast falls past the simulator's fall limit (or the state diverges: any
``Simulator.status`` other than ``'ok'``) the motors stop: all-zero motor commands and U from
then on, :attr:`Flag.FALLEN` set, telemetry still sent at 100 Hz with the last measured state.
:attr:`Flag.ARMED` and :attr:`Flag.SIMULATED` are always set.

Timing
------
A fixed-rate loop: the target time advances by 10 ms per period, the loop sleeps the
remainder, and a period finished after its deadline is counted as missed (the loop then runs
the next periods back to back to catch up; more than 0.25 s behind it resynchronises). The
telemetry's ``timestamp`` is the emulator's own clock, seconds since it started, read at the
start of each period; the heartbeat rule uses the same clock. Everything random (camera noise,
battery readings) is seeded: for a given seed the run is deterministic apart from wall-clock
timing (which command is seen in which period).
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from app import runtime
from app.link.protocol import (
    HEARTBEAT_TIMEOUT_S,
    TELEMETRY_RATE_HZ,
    CommandPacket,
    Flag,
    Telemetry,
    commanded_refs,
)
from app.link.sockets import CommandReceiver, TelemetrySender, parse_hostport
from controllers import registry
from rada_model.names import Output
from rada_model.profiles import PROFILE_NAMES, Profile, load_profile
from rada_model.simulator import compile_kernels

PROFILES = PROFILE_NAMES
"""The emulator's built-in profiles (``reality`` is the default); any profile file works too."""
EMULATOR_CONTROLLERS = registry.names("onboard")
"""The onboard controllers the emulator can fly (the registry's ``onboard`` role)."""
VELOCITY_LIMIT = 0.5
"""|xdot_ref|, |ydot_ref| above this [m/s] are clamped (and :attr:`Flag.REFS_CLAMPED` set)."""
PERIOD_S = 1.0 / TELEMETRY_RATE_HZ
"""The control and telemetry period [s]."""
RESYNC_AFTER_S = 0.25
"""A loop further behind than this stops catching up and resynchronises [s]."""


# ---------------------------------------------------------------------------- profiles
def make_profile(name: str | Profile) -> Profile:
    """The profile ``name``: one of :data:`PROFILES` or a profile file (``.toml``).

    Raises
    ------
    ValueError
        For an unknown name or a bad file (one line naming the key).
    """
    return load_profile(name)


# ---------------------------------------------------------------------------- the robot
class EmulatedRobot:
    """The robot's onboard loop without sockets or clocks: one :meth:`period` per 10 ms.

    Deterministic: the same seed, commands and times give the same telemetry.

    Parameters
    ----------
    profile
        ``'reality'`` or ``'ideal'`` (see :func:`make_profile`).
    controller
        The onboard controller, one of :data:`EMULATOR_CONTROLLERS`, designed on Table 4.5.
    seed
        Seeds the camera noise and the battery readings.
    initial_state
        The plant's 18-state at t = 0 (``rada_model.names.State``); default upright at rest.
        Meant for tests (e.g. a mast started tilted far, to see it fall).
    heartbeat_timeout
        Heartbeat timeout [s].
    """

    def __init__(self, profile: str = "reality", controller: str = "lqg", seed: int = 0,
                 initial_state=None, heartbeat_timeout: float = HEARTBEAT_TIMEOUT_S) -> None:
        from controllers.closed_loop import ClosedLoop
        from rada_model.parameter_sets import parameter_set
        from rada_model.simulator import SimConfig, Simulator

        if controller not in EMULATOR_CONTROLLERS:
            raise ValueError(f"unknown controller {controller!r}; choose one of "
                             f"{', '.join(EMULATOR_CONTROLLERS)}")
        self.profile = make_profile(profile)
        self.controller_name = controller
        nominal = parameter_set("table-4.5")  # the robot's code was designed on the thesis model
        self.config = SimConfig(dt=PERIOD_S)
        self.seed = int(seed)
        plant = Simulator(self.profile.params, self.config, self.profile.camera, self.seed,
                          state0=initial_state)
        self.loop = ClosedLoop(registry.build(controller, nominal, role="onboard"), plant)
        self.sim = plant
        self.heartbeat_timeout = float(heartbeat_timeout)
        self._rng = np.random.default_rng([self.seed, 0xBA77])  # battery readings
        self._psi_held = 0.0
        self.k = 0
        """Periods run."""
        self.fall_period: int | None = None
        """The period whose step made the mast fall (``None`` while upright)."""

    @property
    def fallen(self) -> bool:
        """The mast fell (or the simulation diverged): motors stopped."""
        return self.sim.status != "ok"

    def references(self, command: CommandPacket | None, received_at: float | None,
                   now: float) -> tuple[np.ndarray, Flag]:
        """The five references in force now and the reference flags (HEARTBEAT_LOST,
        REFS_CLAMPED); updates the held heading.

        Parameters
        ----------
        command, received_at
            The last accepted command and its arrival time (``None`` before any).
        now
            The current time, same clock as ``received_at`` [s].
        """
        cmd, lost = commanded_refs(command, received_at, now, self.heartbeat_timeout)
        refs = np.zeros(5)
        flags = Flag(0)
        if lost:
            flags |= Flag.HEARTBEAT_LOST
            refs[Output.PSI] = self._psi_held  # hold the heading, zero the velocities
        else:
            psi, xd, yd = (float(v) for v in cmd)
            xc = min(max(xd, -VELOCITY_LIMIT), VELOCITY_LIMIT)
            yc = min(max(yd, -VELOCITY_LIMIT), VELOCITY_LIMIT)
            if xc != xd or yc != yd:
                flags |= Flag.REFS_CLAMPED
            refs[Output.PSI], refs[Output.XDOT], refs[Output.YDOT] = psi, xc, yc
            self._psi_held = psi
        return refs, flags

    def period(self, command: CommandPacket | None, received_at: float | None,
               now: float) -> Telemetry:
        """One control period: references, controller, mixing, telemetry, then one plant step.

        The telemetry carries the measurement the controller used this period and the commands
        it computed from it.

        Parameters
        ----------
        command, received_at
            The last accepted command and its arrival time (``None`` before any).
        now
            The emulator's clock [s]; also the telemetry's timestamp.

        Returns
        -------
        Telemetry
            The packet to send for this period (its ``seq`` is the sender's business).
        """
        refs, flags = self.references(command, received_at, now)
        flags |= Flag.ARMED | Flag.SIMULATED
        true_v = self.profile.batteries(self.k * self.config.dt)
        reported_v = true_v
        if self.profile.battery_noise_std > 0.0:
            noise = self._rng.standard_normal(2) * self.profile.battery_noise_std
            reported_v = np.maximum(true_v + noise, 0.0)
        was_fallen = self.fallen
        period = self.loop.step(refs, true_v)  # a fallen mast: motors stopped
        if was_fallen:
            flags |= Flag.FALLEN
        elif self.fallen:
            self.fall_period = self.k
        telemetry = Telemetry(
            y=period.y, positions=period.positions, U=period.U, motors=period.motors, refs=refs,
            batteries=reported_v, controller=self.controller_name, flags=flags,
            last_command_seq=command.seq if command is not None else 0, timestamp=now)
        self.k += 1
        return telemetry


# ---------------------------------------------------------------------------- configuration
def _format_hostport(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


@dataclass(frozen=True)
class EmulatorConfig:
    """Everything ``rada robot-emulator`` takes.

    Attributes
    ----------
    telemetry_to
        (host, port) the telemetry is sent to (the console's :class:`TelemetryReceiver`).
    listen_port
        UDP port the commands arrive on (0 picks a free one; the ready line names it).
    profile
        ``'reality'`` or ``'ideal'``.
    seed
        Seeds the camera noise and the battery readings.
    duration
        Run this long [s], then exit 0; ``None`` runs until stopped.
    listen_host
        Local address the command socket binds (``"0.0.0.0"`` for the robot's network).
    controller
        The onboard controller, one of :data:`EMULATOR_CONTROLLERS`.
    """

    telemetry_to: tuple[str, int]
    listen_port: int
    profile: str = "reality"
    seed: int = 0
    duration: float | None = None
    listen_host: str = "127.0.0.1"
    controller: str = "lqg"

    def validate(self) -> "EmulatorConfig":
        """Check every field; returns self.

        Raises
        ------
        ValueError
            Naming the bad field.
        """
        to = self.telemetry_to
        if (not isinstance(to, tuple) or len(to) != 2 or not isinstance(to[0], str)
                or not to[0] or isinstance(to[1], bool) or not isinstance(to[1], int)):
            raise ValueError(f"telemetry destination must be a (host, port) pair, got {to!r}")
        if not 1 <= to[1] <= 65535:
            raise ValueError(f"telemetry destination port must be 1..65535, got {to[1]}")
        lp = self.listen_port
        if isinstance(lp, bool) or not isinstance(lp, int) or not 0 <= lp <= 65535:
            raise ValueError(f"listen port must be an integer 0..65535, got {lp!r}")
        if not isinstance(self.listen_host, str) or not self.listen_host.strip():
            raise ValueError(f"listen host must be a non-empty string, got {self.listen_host!r}")
        make_profile(self.profile)  # a bad name or file: one line naming it
        if self.controller not in EMULATOR_CONTROLLERS:
            raise ValueError(f"unknown controller {self.controller!r}; choose one of "
                             f"{', '.join(EMULATOR_CONTROLLERS)}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        d = self.duration
        if d is not None and (isinstance(d, bool) or not isinstance(d, (int, float))
                              or not math.isfinite(d) or d <= 0):
            raise ValueError(f"duration must be a positive number of seconds, got {d!r}")
        return self


# ---------------------------------------------------------------------------- real time
class RobotEmulator:
    """The emulator's sockets and its 100 Hz real-time loop around an :class:`EmulatedRobot`.

    Binds the command socket and opens the telemetry socket on construction; :meth:`run` runs
    the loop until ``stop`` is set or the duration is over; :meth:`close` closes the sockets.

    Parameters
    ----------
    config
        The validated :class:`EmulatorConfig`.
    initial_state
        Test-only: the plant's initial 18-state (see :class:`EmulatedRobot`).

    Raises
    ------
    ValueError
        For an unresolvable host or a command port that cannot be bound.
    """

    def __init__(self, config: EmulatorConfig, initial_state=None) -> None:
        self.config = config.validate()
        self.robot = EmulatedRobot(config.profile, config.controller, config.seed,
                                   initial_state)
        compile_kernels(self.robot.sim.params)  # before the clock starts, not in period one
        self._t0 = time.monotonic()
        self.periods = 0
        """Periods run."""
        self.missed = 0
        """Periods finished after their deadline."""
        self.encode_errors = 0
        """Telemetry packets that could not be encoded (never expected)."""
        self.elapsed = 0.0
        """Emulator clock at the end of the run [s]."""
        host, port = config.telemetry_to
        self.sender = TelemetrySender(host, port)  # ValueError if the host does not resolve
        try:
            self.receiver = CommandReceiver(config.listen_port, config.listen_host,
                                            clock=self.clock)
        except OSError as e:
            self.sender.close()
            raise ValueError(f"cannot listen on "
                             f"{_format_hostport(config.listen_host, config.listen_port)}: "
                             f"{e.strerror or e}") from None
        except BaseException:
            self.sender.close()
            raise

    def clock(self) -> float:
        """The emulator's clock: seconds since it was created (monotonic)."""
        return time.monotonic() - self._t0

    @property
    def listen_port(self) -> int:
        """The bound command port (the one picked when ``listen_port`` was 0)."""
        return self.receiver.port

    def ready_line(self) -> str:
        """``RADA robot emulator (PROFILE, CONTROLLER): telemetry to H:P, commands on H:P``."""
        c = self.config
        return (f"RADA robot emulator ({c.profile}, {c.controller}): telemetry to "
                f"{_format_hostport(*c.telemetry_to)}, commands on "
                f"{_format_hostport(c.listen_host, self.listen_port)}")

    def summary_line(self) -> str:
        """One line on how the run went."""
        rx = self.receiver.stats
        fall = "" if not self.robot.fallen else f", fell at t = {self.robot.sim.fall_time:.2f} s"
        return (f"RADA robot emulator stopped after {self.elapsed:.1f} s: {self.periods} periods, "
                f"{self.missed} missed deadlines, {self.sender.sent} telemetry packets sent, "
                f"{rx.accepted} commands accepted, {rx.dropped_total} dropped{fall}")

    def run(self, stop: threading.Event) -> int:
        """The fixed-rate loop: until ``stop`` is set or the duration is over. Returns 0."""
        duration = self.config.duration
        robot, receiver, sender = self.robot, self.receiver, self.sender
        next_t = self.clock()
        while not stop.is_set():
            now = self.clock()
            if duration is not None and now >= duration:
                break
            command, received_at = receiver.latest()
            telemetry = robot.period(command, received_at, now)
            try:
                sender.send(telemetry)  # a failed sendto is counted by the sender, not raised
            except ValueError:
                self.encode_errors += 1
            self.periods += 1
            next_t += PERIOD_S
            now = self.clock()
            if now > next_t:
                self.missed += 1
                if now - next_t > RESYNC_AFTER_S:  # far behind (suspended): resynchronise
                    next_t = now
            else:
                stop.wait(next_t - now)
        self.elapsed = self.clock()
        return 0

    def close(self) -> None:
        """Close both sockets (joins the receiving thread). Idempotent."""
        self.receiver.close()
        self.sender.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run_emulator(telemetry_to: tuple[str, int], listen_port: int, profile: str = "reality",
                 seed: int = 0, duration: float | None = None, listen_host: str = "127.0.0.1",
                 controller: str = "lqg", stop_event: threading.Event | None = None,
                 on_ready: Callable[[RobotEmulator], object] | None = None,
                 initial_state=None, quiet: bool = False) -> int:
    """Run the robot emulator until ``duration`` is over, ``stop_event`` is set, or SIGTERM /
    SIGINT arrives (handlers are installed only when called from the main thread).

    Prints the ready line (flushed) once the sockets are open, then calls ``on_ready``.

    Parameters
    ----------
    telemetry_to
        (host, port) to send the telemetry to.
    listen_port
        UDP port for the commands (0 picks a free one, see ``RobotEmulator.listen_port``).
    profile
        ``'reality'`` (the real robot's deviations) or ``'ideal'`` (the thesis's model).
    seed
        Seeds the camera noise and the battery readings.
    duration
        Seconds to run, then return 0; ``None`` runs until stopped.
    listen_host
        Local address for the command socket.
    controller
        ``'lqg'``, ``'pid'`` or ``'lqg-split'``, designed on Table 4.5.
    stop_event
        Set it to stop the emulator (the way to stop one running in a thread).
    on_ready
        ``on_ready(emulator)``, called with the running :class:`RobotEmulator` once it is ready
        (its ``listen_port``, ``robot``, ``receiver``, ``missed`` ... can be read).
    initial_state
        Test-only: the plant's initial 18-state, e.g. a mast started tilted far.
    quiet
        Do not print the ready and summary lines.

    Returns
    -------
    int
        0.

    Raises
    ------
    ValueError
        For bad arguments, an unresolvable host, or a command port that cannot be bound.
    """
    config = EmulatorConfig(telemetry_to=telemetry_to, listen_port=listen_port,
                            profile=profile, seed=seed, duration=duration,
                            listen_host=listen_host, controller=controller).validate()
    with (runtime.stop_on_signals(stop_event) as stop,
          RobotEmulator(config, initial_state) as emulator, runtime.realtime()):
        if not quiet:
            print(emulator.ready_line(), flush=True)
        if on_ready is not None:
            on_ready(emulator)
        code = emulator.run(stop)
    if not quiet:
        print(emulator.summary_line(), flush=True)
    return code


# ---------------------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``rada robot-emulator`` flags to ``parser`` (returns it).

    ``--telemetry-to HOST:PORT`` (required), ``--listen PORT`` (required), ``--profile``
    ideal|reality, ``--seed N``, ``--duration S``, ``--controller`` lqg|pid|lqg-split. The
    addresses and numbers are checked by :func:`run_from_args` (``ValueError``), not by argparse.
    """
    parser.add_argument("--telemetry-to", required=True, metavar="HOST:PORT",
                        help="where to send the 100 Hz telemetry (the console's telemetry port)")
    parser.add_argument("--listen", required=True, metavar="PORT",
                        help="UDP port to receive commands on, on 127.0.0.1 (HOST:PORT binds "
                             "another interface; 0 picks a free port)")
    parser.add_argument("--profile", default="reality", metavar="NAME|FILE.toml",
                        help="the robot's plant: reality (calibrated on the thesis's real "
                             "robot, docs/reality.md), ideal (the thesis's model) or a profile "
                             "file (docs/profiles.md); default reality")
    parser.add_argument("--seed", default="0", metavar="N",
                        help="seed of the noise (default 0)")
    parser.add_argument("--duration", default=None, metavar="S",
                        help="run S seconds, then exit 0 (default: until SIGTERM / Ctrl-C)")
    parser.add_argument("--controller", choices=EMULATOR_CONTROLLERS, default="lqg",
                        help="the onboard controller, designed on Table 4.5 (default lqg)")
    return parser


def config_from_args(args: argparse.Namespace) -> EmulatorConfig:
    """The :class:`EmulatorConfig` of parsed :func:`add_arguments` flags.

    Raises
    ------
    ValueError
        With a message naming the bad flag.
    """
    try:
        telemetry_to = parse_hostport(str(args.telemetry_to))
    except ValueError as e:
        raise ValueError(f"--telemetry-to: {e}") from None
    listen = str(args.listen).strip()
    if listen.isdigit() and listen.isascii():
        listen_host, listen_port = "127.0.0.1", int(listen)
        if listen_port > 65535:
            raise ValueError(f"--listen: port {listen_port} outside 0..65535")
    else:
        try:
            listen_host, listen_port = parse_hostport(listen, allow_port_zero=True)
        except ValueError as e:
            raise ValueError(f"--listen: expected a PORT (or HOST:PORT): {e}") from None
    try:
        seed = int(str(args.seed))
    except ValueError:
        raise ValueError(f"--seed: not an integer: {args.seed!r}") from None
    if seed < 0:
        raise ValueError(f"--seed: must be non-negative, got {seed}")
    duration = None
    if args.duration is not None:
        try:
            duration = float(str(args.duration))
        except ValueError:
            raise ValueError(f"--duration: not a number: {args.duration!r}") from None
        if not (math.isfinite(duration) and duration > 0):
            raise ValueError(f"--duration: must be a positive number of seconds, "
                             f"got {args.duration}")
    config = EmulatorConfig(telemetry_to=telemetry_to, listen_port=listen_port,
                            profile=args.profile, seed=seed, duration=duration,
                            listen_host=listen_host, controller=args.controller)
    return config.validate()


def run_from_args(args: argparse.Namespace) -> int:
    """Run the emulator from parsed :func:`add_arguments` flags; returns the exit code (0).

    Raises
    ------
    ValueError
        For a bad flag, an unresolvable host, or a command port that cannot be bound.
    """
    c = config_from_args(args)
    return run_emulator(c.telemetry_to, c.listen_port, profile=c.profile, seed=c.seed,
                        duration=c.duration, listen_host=c.listen_host, controller=c.controller)
