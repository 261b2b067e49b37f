"""The robot emulator: a separate process that behaves like RADA on the UDP wire protocol.

``rada robot-emulator`` stands in for the robot: the full nonlinear model
(:class:`rada_model.simulator.Simulator`) in real time at 100 Hz under its own onboard controller
(the project's one closed loop, :class:`controllers.closed_loop.ClosedLoop`), taking the
console's commands and sending telemetry exactly as ``docs/telemetry.md`` describes the robot;
the console can tell it from the robot only by :attr:`app.link.protocol.Flag.SIMULATED`. The
plant is a profile (``docs/profiles.md``): ``reality`` (the default: the model fitted to the
thesis's real-robot step tests, chosen because it predicts the figures of a controller it was
not fitted on better than the ideal model does, with its camera and sagging batteries,
``docs/reality.md``) or ``ideal`` (the thesis's model), or a profile file. The onboard
controller is always designed on the nominal model, as the robot's code was.
:class:`EmulatedRobot` is the onboard loop without sockets or clocks (the robot-side deadman
rules are in its docstring); :class:`RobotEmulator` puts it on the sockets and the wall clock.
With ``--key-file`` only authenticated, fresh commands are accepted and the telemetry is
tagged; ``--loss``, ``--latency`` and ``--jitter`` put a seeded lossy network
(:mod:`app.link.impair`) on both directions.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from app import runtime
from app.link.auth import Endpoint
from app.link.impair import Impairment
from app.link.keys import load_key
from app.link.protocol import (
    AGE_BOUND_S,
    HEARTBEAT_TIMEOUT_S,
    TELEMETRY_RATE_HZ,
    YAW_REF_LIMIT,
    CommandPacket,
    Flag,
    PacketType,
    Telemetry,
    commanded_refs,
)
from app.link.sockets import CommandReceiver, TelemetrySender, parse_hostport
from app.robot.onboard import WATCHDOG_DEG, WATCHDOG_S, Onboard, check_watchdog
from controllers import registry
from rada_model.names import Output
from rada_model.profiles import PROFILE_NAMES, Profile, load_profile
from rada_model.simulator import compile_kernels

PROFILES = PROFILE_NAMES
"""The emulator's built-in profiles (``reality`` is the default); any profile file works too."""
REALITY_CROSS = (0.212, 0.272)
"""The reality profile's cross-prediction error and the ideal model's on the same figures (its
comments, ``docs/reality.md``; ``tests/test_calibrate.py`` holds them to the profile's)."""
EMULATOR_CONTROLLERS = registry.names("onboard")
"""The onboard controllers the emulator can fly (the registry's ``onboard`` role)."""
VELOCITY_LIMIT = 0.5
"""|xdot_ref|, |ydot_ref| above this [m/s] are clamped (and :attr:`Flag.REFS_CLAMPED` set)."""
PERIOD_S = 1.0 / TELEMETRY_RATE_HZ
"""The control and telemetry period [s]."""
RESYNC_AFTER_S = 0.25
"""A loop further behind than this stops catching up and resynchronises [s]."""


def onboard_controller(name: str, params, preview: int = registry.DEFAULT_PREVIEW):
    """The built-in controller ``name`` designed on ``params`` (``lqg-preview`` with its
    ``preview``), refused with ``ValueError`` (one line) if the robot could not hold it: its
    blob is encoded (``controllers.onboard.encode_blob``), as the robot's would be.

    Raises
    ------
    ValueError
        An unknown name, a preview outside 0..100, or one longer than the robot holds.
    """
    from controllers.onboard import check_onboard_preview, encode_blob
    from controllers.preview import check_preview
    if name not in EMULATOR_CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of "
                         f"{', '.join(EMULATOR_CONTROLLERS)}")
    if name == "lqg-preview":
        check_onboard_preview(check_preview(preview))
    controller = registry.build(name, params, role="onboard", preview=preview)
    encode_blob(controller)
    return controller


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

    References and the deadman, robot side: each period the references in force come from the
    last accepted command through :func:`app.link.protocol.commanded_refs`:

    * a fresh command (accepted within :data:`app.link.protocol.HEARTBEAT_TIMEOUT_S` = 0.25 s,
      and with a key echoing a challenge the emulator drew at most :data:`app.link.protocol.HOLD_S`
      = 0.35 s ago) gives (psi_ref, xdot_ref, ydot_ref); the velocity references are clamped to
      +-:data:`VELOCITY_LIMIT` (0.5 m/s) each and the yaw reference to
      +-:data:`app.link.protocol.YAW_REF_LIMIT` (pi), and :attr:`Flag.REFS_CLAMPED` is set in
      every period where clamping changed them;
    * a ``stop`` command brings every reference to zero, the yaw reference included (the protocol's
      definition of ``stop``);
    * **a lost heartbeat** (no command yet, or none for more than 0.25 s) sets
      :attr:`Flag.HEARTBEAT_LOST` and zeroes the velocity references (within 0.3 s of the last
      command, at the 10 ms period) **but holds the heading**: psi_ref stays at the yaw reference in
      force when the heartbeat was lost, instead of jumping to 0 (earth-frame yaw 0), which would
      spin a robot whose driver just let go. The telemetry's ``psi_ref`` shows the held value.
      Before the first command the held heading is 0.

    When the mast falls past the simulator's fall limit (or the state diverges: any
    ``Simulator.status`` other than ``'ok'``) the motors stop: all-zero motor commands and U from
    then on, :attr:`Flag.FALLEN` set, telemetry still sent at 100 Hz with the last measured state.
    :attr:`Flag.ARMED` and :attr:`Flag.SIMULATED` are always set. Controller updates, rollbacks
    and the watchdog are :class:`app.robot.onboard.Onboard`'s, at each period's start.

    Parameters
    ----------
    profile
        ``'reality'`` or ``'ideal'`` (see :func:`make_profile`).
    controller
        The onboard controller, one of :data:`EMULATOR_CONTROLLERS`, designed on Table 4.5.
    preview
        ``lqg-preview``'s preview N [periods] (0 .. ``controllers.onboard.MAX_ONBOARD_PREVIEW``:
        what the robot holds); the other controllers ignore it.
    seed
        Seeds the camera noise and the battery readings.
    initial_state
        The plant's 18-state at t = 0 (``rada_model.names.State``); default upright at rest.
        Meant for tests (e.g. a mast started tilted far, to see it fall).
    heartbeat_timeout
        Heartbeat timeout [s].
    """

    def __init__(self, profile: str = "reality", controller: str = "lqg", seed: int = 0,
                 initial_state=None, heartbeat_timeout: float = HEARTBEAT_TIMEOUT_S,
                 watchdog_deg: float = WATCHDOG_DEG, watchdog_s: float = WATCHDOG_S,
                 preview: int = registry.DEFAULT_PREVIEW) -> None:
        from controllers.closed_loop import ClosedLoop
        from rada_model.parameter_sets import parameter_set
        from rada_model.simulator import SimConfig, Simulator

        if controller not in EMULATOR_CONTROLLERS:
            raise ValueError(f"unknown controller {controller!r}; choose one of "
                             f"{', '.join(EMULATOR_CONTROLLERS)}")
        self.preview = int(preview)
        self.profile = make_profile(profile)
        nominal = parameter_set("table-4.5")  # the robot's code was designed on the thesis model
        self.config = SimConfig(dt=PERIOD_S)
        self.seed = int(seed)
        plant = Simulator(self.profile.params, self.config, self.profile.camera, self.seed,
                          state0=initial_state)
        self.loop = ClosedLoop(onboard_controller(controller, nominal, preview), plant)
        self.onboard = Onboard(self.loop, controller, watchdog_deg, watchdog_s)
        """Its controllers: the built-in one, updates, rollbacks, the watchdog."""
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
                   now: float, drawn_at: float | None = None) -> tuple[np.ndarray, Flag]:
        """The five references in force now and the reference flags (HEARTBEAT_LOST,
        REFS_CLAMPED, COMMANDED); updates the held heading.

        Parameters
        ----------
        command, received_at
            The last accepted command and its arrival time (``None`` before any).
        now
            The current time, same clock as ``received_at`` [s].
        drawn_at
            With a key: when the emulator drew the challenge the command echoes
            (``Reception.echo_drawn_at``); ``None`` unkeyed.
        """
        cmd, lost = commanded_refs(command, received_at, now, self.heartbeat_timeout, drawn_at)
        refs = np.zeros(5)
        flags = Flag.COMMANDED if command is not None else Flag(0)
        if lost:
            flags |= Flag.HEARTBEAT_LOST
            refs[Output.PSI] = self._psi_held  # hold the heading, zero the velocities
        else:
            psi, xd, yd = (float(v) for v in cmd)
            pc = min(max(psi, -YAW_REF_LIMIT), YAW_REF_LIMIT)
            xc = min(max(xd, -VELOCITY_LIMIT), VELOCITY_LIMIT)
            yc = min(max(yd, -VELOCITY_LIMIT), VELOCITY_LIMIT)
            if (pc, xc, yc) != (psi, xd, yd):
                flags |= Flag.REFS_CLAMPED
            refs[Output.PSI], refs[Output.XDOT], refs[Output.YDOT] = pc, xc, yc
            self._psi_held = pc
        return refs, flags

    def period(self, command: CommandPacket | None, received_at: float | None,
               now: float, drawn_at: float | None = None) -> Telemetry:
        """One control period: references, controller, mixing, telemetry, then one plant step.

        The telemetry carries the measurement the controller used this period and the commands
        it computed from it.

        Parameters
        ----------
        command, received_at
            The last accepted command and its arrival time (``None`` before any).
        now
            The emulator's clock [s]; also the telemetry's timestamp.
        drawn_at
            Keyed: when the challenge the command echoes was drawn (see :meth:`references`).

        Returns
        -------
        Telemetry
            The packet to send for this period (its ``seq`` is the sender's business).
        """
        refs, flags = self.references(command, received_at, now, drawn_at)
        flags |= Flag.ARMED | Flag.SIMULATED
        true_v = self.profile.batteries(self.k * self.config.dt)
        reported_v = true_v
        if self.profile.battery_noise_std > 0.0:
            noise = self._rng.standard_normal(2) * self.profile.battery_noise_std
            reported_v = np.maximum(true_v + noise, 0.0)
        was_fallen = self.fallen
        self.onboard.begin_period(now, refs)  # updates, rollbacks, the watchdog: at this boundary
        period = self.loop.step(refs, true_v)  # a fallen mast: motors stopped
        if was_fallen:
            flags |= Flag.FALLEN
        elif self.fallen:
            self.fall_period = self.k
        telemetry = Telemetry(
            y=period.y, positions=period.positions, U=period.U, motors=period.motors, refs=refs,
            batteries=reported_v, controller=self.onboard.name, flags=flags,
            last_command_seq=command.seq if command is not None else 0, timestamp=now,
            **self.onboard.fields())
        self.k += 1
        return telemetry

    def take(self, packet) -> None:
        """An accepted packet of the console's stream other than a command (an update chunk, a
        rollback request), from the receiver's thread: taken at the next period's start."""
        self.onboard.take(packet)


# ---------------------------------------------------------------------------- configuration
def _format_hostport(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def check_output_file(path: str, what: str) -> str:
    """``path`` if a file can be written there: its folder exists and is writable, and it is
    not a folder itself.

    Raises
    ------
    ValueError
        One line naming the problem.
    """
    p = os.path.abspath(os.fspath(path))
    folder = os.path.dirname(p)
    if os.path.isdir(p):
        raise ValueError(f"{what} {path} is a folder, not a file")
    if not os.path.isdir(folder):
        raise ValueError(f"{what} {path}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK) or (os.path.exists(p)
                                                   and not os.access(p, os.W_OK)):
        raise ValueError(f"{what} {path} is not writable")
    return path


def write_stats_json(path: str, stats) -> None:
    """Write ``stats.to_json()`` (``{"accepted": N, "dropped": {reason: N, ...}}``) to ``path``
    atomically (a temporary file in the same folder, then renamed).

    Raises
    ------
    ValueError
        If the file cannot be written (one line).
    """
    import json

    from app.outfiles import replaced
    with replaced(path, "stats file ", suffix=".json") as tmp, open(tmp, "w") as f:
        json.dump(stats.to_json(), f, indent=1)
        f.write("\n")


def unkeyed_warning(port: int) -> str:
    """What the emulator prints at start without a key file."""
    return (f"WARNING: no --key-file: the link is not authenticated; any host that can reach "
            f"UDP port {port} can drive the robot (create a key with `rada keygen FILE` and "
            f"give it to both ends with --key-file FILE)")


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
    key
        The link's shared key (``--key-file``): commands must carry a valid tag and be fresh
        (``docs/telemetry.md``), telemetry is tagged; ``None``: the unkeyed link. Never shown in
        the repr.
    loss, latency_s, jitter_s
        The lossy network on both directions (``--loss``, ``--latency``, ``--jitter``): each
        datagram lost with probability ``loss``, else delayed by ``latency_s`` plus a uniform
        draw in [0, ``jitter_s``) [s]; all zero: no impairment. Seeded by ``seed``
        (:meth:`impairments`).
    stats_json
        Write the command link's counters here at exit (``--stats-json``), or ``None``.
    watchdog_deg, watchdog_s
        The watchdog after a controller update (``--watchdog-deg``, ``--watchdog-s``): a
        |roll| or |pitch| beyond ``watchdog_deg`` within ``watchdog_s`` of the swap rolls back
        to the previous controller (``app.robot.onboard``; 0 s: off).
    preview
        ``lqg-preview``'s preview N (``--preview``; 0 .. 9, what the robot holds); the other
        controllers ignore it.
    """

    telemetry_to: tuple[str, int]
    listen_port: int
    profile: str = "reality"
    seed: int = 0
    duration: float | None = None
    listen_host: str = "127.0.0.1"
    controller: str = "lqg"
    key: bytes | None = field(default=None, repr=False)
    loss: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    stats_json: str | None = None
    watchdog_deg: float = WATCHDOG_DEG
    watchdog_s: float = WATCHDOG_S
    preview: int = registry.DEFAULT_PREVIEW

    @property
    def impaired(self) -> bool:
        """A lossy or late network was asked for."""
        return bool(self.loss or self.latency_s or self.jitter_s)

    def impairments(self) -> tuple[Impairment | None, Impairment | None]:
        """The (telemetry, commands) impairments, seeded ``2 seed`` and ``2 seed + 1`` (each
        direction its own stream, the same fates for the same seed); ``(None, None)`` when
        :attr:`impaired` is false."""
        if not self.impaired:
            return None, None
        return tuple(Impairment(self.loss, self.latency_s, self.jitter_s, seed=2 * self.seed + i)
                     for i in (0, 1))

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
        if self.controller == "lqg-preview":
            from controllers.onboard import check_onboard_preview
            from controllers.preview import check_preview
            check_onboard_preview(check_preview(self.preview))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        d = self.duration
        if d is not None and (isinstance(d, bool) or not isinstance(d, (int, float))
                              or not math.isfinite(d) or d <= 0):
            raise ValueError(f"duration must be a positive number of seconds, got {d!r}")
        if self.key is not None and (not isinstance(self.key, bytes) or not self.key):
            raise ValueError("the link key must be non-empty bytes (or None)")
        Impairment(self.loss, self.latency_s, self.jitter_s)  # ValueError naming the setting
        if self.stats_json is not None:
            check_output_file(self.stats_json, "stats file")
        check_watchdog(self.watchdog_deg, self.watchdog_s)
        return self


# ---------------------------------------------------------------------------- real time
class RobotEmulator:
    """The emulator's sockets and its 100 Hz real-time loop around an :class:`EmulatedRobot`.

    Binds the command socket and opens the telemetry socket on construction; :meth:`run` runs
    the loop until ``stop`` is set or the duration is over; :meth:`close` closes the sockets.

    A fixed-rate loop: the target time advances by 10 ms per period, the loop sleeps the
    remainder, and a period finished after its deadline is counted as missed (the loop then runs
    the next periods back to back to catch up; more than 0.25 s behind it resynchronises). The
    telemetry's ``timestamp`` is the emulator's own clock, seconds since it started, read at the
    start of each period; the heartbeat rule uses the same clock. Everything random (camera noise,
    battery readings) is seeded: for a given seed the run is deterministic apart from wall-clock
    timing (which command is seen in which period).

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
                                   initial_state, watchdog_deg=config.watchdog_deg,
                                   watchdog_s=config.watchdog_s, preview=config.preview)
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
        self.endpoint = Endpoint(PacketType.COMMAND, config.key, clock=self.clock)
        """The robot's end of the link, shared by the receiver and the sender."""
        tel_net, cmd_net = config.impairments()
        self.impairments = {"telemetry": tel_net, "commands": cmd_net}
        """The lossy network of each direction (``None``: none); ``.lost`` counts its losses."""
        self.sender = TelemetrySender(host, port, endpoint=self.endpoint,
                                      impairment=tel_net)  # ValueError: unresolvable host
        try:
            self.receiver = CommandReceiver(config.listen_port, config.listen_host,
                                            on_packet=self._on_packet, clock=self.clock,
                                            endpoint=self.endpoint, impairment=cmd_net,
                                            realtime=True)
        except OSError as e:
            self.sender.close()
            raise ValueError(f"cannot listen on "
                             f"{_format_hostport(config.listen_host, config.listen_port)}: "
                             f"{e.strerror or e}") from None
        except BaseException:
            self.sender.close()
            raise

    def _on_packet(self, packet, recv_time: float) -> None:
        """The receiver's thread: updates and rollbacks go to the robot's next period (the
        commands it reads with ``latest_packet`` at each period's start)."""
        self.robot.take(packet)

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

    def link_line(self) -> str:
        """One line on the link's security and network (printed after the ready line)."""
        c = self.config
        auth = ("commands authenticated (HMAC-SHA256 tags, session-bound, at most "
                f"{AGE_BOUND_S:g} s old)" if c.key is not None
                else "NOT authenticated (no --key-file)")
        net = "no impairment"
        if c.impaired:
            net = (f"lossy network both ways: loss {100 * c.loss:g} %, latency "
                   f"{1e3 * c.latency_s:g} ms, jitter {1e3 * c.jitter_s:g} ms, seed {c.seed}")
        return f"RADA robot emulator link: {auth}; {net}"

    def summary_line(self) -> str:
        """One line on how the run went."""
        rx = self.receiver.stats
        fall = "" if not self.robot.fallen else f", fell at t = {self.robot.sim.fall_time:.2f} s"
        reasons = ", ".join(f"{r} {n}" for r, n in rx.dropped_by())
        net = ""
        tel, cmd = self.impairments["telemetry"], self.impairments["commands"]
        if tel is not None:
            net = (f"; the lossy network lost {tel.lost} telemetry packets and {cmd.lost} "
                   f"commands")
        events = [e[1] for e in self.robot.onboard.events]
        swaps = ""
        if events:
            swaps = (f"; controller updates swapped in: {events.count('update')}, rolled back: "
                     f"{events.count('rollback')} on request, {events.count('watchdog')} by "
                     f"the watchdog")
        return (f"RADA robot emulator stopped after {self.elapsed:.1f} s: {self.periods} periods, "
                f"{self.missed} missed deadlines, {self.sender.sent} telemetry packets sent, "
                f"{rx.accepted} commands accepted, {rx.dropped_total} dropped"
                f"{f' ({reasons})' if reasons else ''}, {rx.gaps} lost{net}{swaps}{fall}")

    def run(self, stop: threading.Event) -> int:
        """The fixed-rate loop: until ``stop`` is set or the duration is over. Returns 0.

        The calling thread gets real-time priority where the system allows it
        (:func:`app.runtime.realtime_thread`), as the robot's onboard loop has.
        """
        runtime.realtime_thread()
        duration = self.config.duration
        robot, receiver, sender = self.robot, self.receiver, self.sender
        next_t = self.clock()
        while not stop.is_set():
            now = self.clock()
            if duration is not None and now >= duration:
                break
            command, received_at, drawn_at = receiver.latest_packet()
            telemetry = robot.period(command, received_at, now, drawn_at)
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
                 initial_state=None, quiet: bool = False, *, key: bytes | None = None,
                 loss: float = 0.0, latency_s: float = 0.0, jitter_s: float = 0.0,
                 stats_json: str | None = None, watchdog_deg: float = WATCHDOG_DEG,
                 watchdog_s: float = WATCHDOG_S, preview: int = registry.DEFAULT_PREVIEW) -> int:
    """Run the robot emulator until ``duration`` is over, ``stop_event`` is set, or SIGTERM /
    SIGINT arrives (handlers are installed only when called from the main thread).

    Prints the ready line (flushed) once the sockets are open, then the link line (and, on
    stderr, the warning of an unkeyed link), then calls ``on_ready``; at the end the summary
    line, and writes the command link's counters to ``stats_json``.

    Parameters
    ----------
    telemetry_to
        (host, port) to send the telemetry to.
    listen_port
        UDP port for the commands (0 picks a free one, see ``RobotEmulator.listen_port``).
    profile
        ``'reality'`` (the model fitted to the real robot's figures) or ``'ideal'`` (the thesis's
        model).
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
        Do not print the ready, link and summary lines (nor the unkeyed warning).
    key, loss, latency_s, jitter_s, stats_json, watchdog_deg, watchdog_s, preview
        See :class:`EmulatorConfig`.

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
                            listen_host=listen_host, controller=controller, key=key, loss=loss,
                            latency_s=latency_s, jitter_s=jitter_s, stats_json=stats_json,
                            watchdog_deg=watchdog_deg, watchdog_s=watchdog_s, preview=preview)
    return run_config(config, stop_event, on_ready, initial_state, quiet)


def run_config(config: EmulatorConfig, stop_event: threading.Event | None = None,
               on_ready: Callable[[RobotEmulator], object] | None = None,
               initial_state=None, quiet: bool = False) -> int:
    """:func:`run_emulator` for an :class:`EmulatorConfig`.

    Raises
    ------
    ValueError
        For a bad configuration, an unresolvable host, a command port that cannot be bound, or
        a stats file that cannot be written at the end.
    """
    config.validate()
    with (runtime.stop_on_signals(stop_event) as stop,
          RobotEmulator(config, initial_state) as emulator, runtime.realtime()):
        if not quiet:
            print(emulator.ready_line(), flush=True)
            print(emulator.link_line(), flush=True)
            print(runtime.realtime_line(), flush=True)
            if config.key is None:
                print(unkeyed_warning(emulator.listen_port), file=sys.stderr, flush=True)
        if on_ready is not None:
            on_ready(emulator)
        code = emulator.run(stop)
    if not quiet:
        print(emulator.summary_line(), flush=True)
    if config.stats_json is not None:
        write_stats_json(config.stats_json, emulator.receiver.stats)
    return code


# ---------------------------------------------------------------------------- command line
def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``rada robot-emulator`` flags to ``parser`` (returns it).

    ``--telemetry-to HOST:PORT`` (required), ``--listen PORT`` (required), ``--profile``
    ideal|reality, ``--seed N``, ``--duration S``, ``--controller`` (the onboard ones),
    ``--preview N``, ``--key-file FILE``, ``--loss P``, ``--latency MS``, ``--jitter MS``,
    ``--stats-json FILE``, ``--watchdog-deg D``, ``--watchdog-s S``.
    The addresses, numbers and files are checked by :func:`run` (``ValueError``), not
    by argparse.
    """
    from app import argtypes
    parser.add_argument("--telemetry-to", required=True, metavar="HOST:PORT",
                        help="where to send the 100 Hz telemetry (the console's telemetry port)")
    parser.add_argument("--listen", required=True, metavar="PORT",
                        help="UDP port to receive commands on, on 127.0.0.1 (HOST:PORT binds "
                             "another interface; 0 picks a free port)")
    parser.add_argument("--profile", default="reality", metavar="NAME|FILE.toml",
                        type=argtypes.ProfileArg(),
                        help="the robot's plant: reality (the model fitted to the thesis's "
                             "real-robot step tests; fitted on one controller's figures it "
                             "predicts the other's with a mean relative error of "
                             f"{REALITY_CROSS[0]:.2f}, the ideal model {REALITY_CROSS[1]:.2f}: "
                             "docs/reality.md), ideal (the thesis's model) or a profile file "
                             "(docs/profiles.md); default reality")
    parser.add_argument("--seed", default="0", metavar="N",
                        help="seed of the noise (default 0)")
    parser.add_argument("--duration", default=None, metavar="S",
                        help="run S seconds, then exit 0 (default: until SIGTERM / Ctrl-C)")
    parser.add_argument("--controller", choices=EMULATOR_CONTROLLERS, default="lqg",
                        help="the onboard controller, designed on Table 4.5 (default lqg)")
    from app.experiment_args import add_preview_argument
    add_preview_argument(parser)  # lqg-preview's N: the robot holds 0..9
    parser.add_argument("--key-file", metavar="FILE", default=None,
                        type=argtypes.input_file("key file", "key"),
                        help="the link's shared key (`rada keygen FILE`): accept only "
                             "authenticated, fresh commands and tag the telemetry; without it "
                             "any host that reaches the port can drive the robot")
    parser.add_argument("--loss", default="0", metavar="P",
                        help="lossy network, both directions: lose each datagram with "
                             "probability P in [0, 1] (default 0; seeded by --seed)")
    parser.add_argument("--latency", default="0", metavar="MS",
                        help="delay every datagram by MS milliseconds, both directions "
                             "(default 0)")
    parser.add_argument("--jitter", default="0", metavar="MS",
                        help="and by a further uniform 0..MS milliseconds (reorders "
                             "datagrams; default 0)")
    parser.add_argument("--stats-json", metavar="FILE", default=None,
                        type=argtypes.output_file("stats file"),
                        help='write the command link\'s counters at exit: {"accepted": N, '
                             '"dropped": {"<reason>": N, ...}}')
    parser.add_argument("--watchdog-deg", default=str(WATCHDOG_DEG), metavar="D",
                        help="after a controller update, roll back to the previous controller "
                             f"if |roll| or |pitch| passes D degrees (default {WATCHDOG_DEG:g})")
    parser.add_argument("--watchdog-s", default=str(WATCHDOG_S), metavar="S",
                        help="... within S seconds of the swap (default "
                             f"{WATCHDOG_S:g}; 0: no watchdog)")
    return parser


def _number(args, name: str, flag: str, scale: float = 1.0) -> float:
    text = str(getattr(args, name))
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{flag}: not a number: {text!r}") from None
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{flag}: must be a finite number >= 0, got {text}")
    return v * scale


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
    loss = _number(args, "loss", "--loss")
    if loss > 1:
        raise ValueError(f"--loss: a probability in [0, 1], got {args.loss}")
    latency_s = _number(args, "latency", "--latency", 1e-3)
    jitter_s = _number(args, "jitter", "--jitter", 1e-3)
    stats_json = None
    if args.stats_json is not None:
        try:
            stats_json = check_output_file(args.stats_json, "stats file")
        except ValueError as e:
            raise ValueError(f"--stats-json: {e}") from None
    watchdog_deg = _number(args, "watchdog_deg", "--watchdog-deg")
    watchdog_s = _number(args, "watchdog_s", "--watchdog-s")
    check_watchdog(watchdog_deg, watchdog_s, ("--watchdog-deg", "--watchdog-s"))
    key = load_key(args.key_file)
    config = EmulatorConfig(telemetry_to=telemetry_to, listen_port=listen_port,
                            profile=args.profile, seed=seed, duration=duration,
                            listen_host=listen_host, controller=args.controller, key=key,
                            loss=loss, latency_s=latency_s, jitter_s=jitter_s,
                            stats_json=stats_json, watchdog_deg=watchdog_deg,
                            watchdog_s=watchdog_s, preview=args.preview)
    return config.validate()


def run(args: argparse.Namespace) -> int:
    """Run the emulator from parsed :func:`add_arguments` flags; returns the exit code (0).

    Raises
    ------
    ValueError
        For a bad flag, an unresolvable host, or a command port that cannot be bound.
    """
    return run_config(config_from_args(args))
