"""Headless scripted runs on the robot link: ``rada hardware ... --scenario NAME [--record]``.

No browser: the hardware session (:class:`app.console.hardware.HardwareCore`) runs in this
process, plays the script (``controllers.scripts``: ``step-x``, ``step-y``, ``excite``) once the
robot has settled, and the command exits when it is done, closing the recording.

Safety: the deadman cannot be held without a browser, so the run goes ahead only when the robot
reports itself simulated (:attr:`app.link.protocol.Flag.SIMULATED`, the emulator). A robot whose
telemetry does not carry the flag is refused before anything moves: nothing is sent but the
zero-velocity heartbeat, and the command exits 2 saying to use the console, where the deadman
rule stays as it is. If the flag disappears during a run (another sender on the port), the
hardware core gates the script's references by the deadman at once and the run is aborted.
With ``--weights`` a controller goes first: the script starts only once the robot reports it in
force, and the run is refused (exit 2, the robot's reason) if the robot refuses it, does not
answer, or rolls it back (its watchdog) at any time during the run.

:class:`ScriptedRun` is the run's logic, decided by ticks with the time passed in (tested
without a clock); :func:`run_scripted` wires it to a session and the wall clock.
"""

from __future__ import annotations

import sys
import time

from app.console import commands as cm
from app.link.protocol import Flag

TELEMETRY_TIMEOUT_S = 10.0
"""No telemetry this long after the start: the run is abandoned [s]."""
SETTLE_TIMEOUT_S = 60.0
"""The robot not settled this long after the script was requested: abandoned [s]."""
STALE_TIMEOUT_S = 2.0
"""The telemetry stale this long during the run: abandoned [s]."""
SCRIPT_START_S = 1.0
"""The requested script not playing (or waiting for the robot to settle) this long after the
request: abandoned [s]."""

DONE, REFUSED, NO_TELEMETRY, FALLEN, TIMEOUT, LINK_LOST, STOPPED, ABORTED = (
    "done", "refused", "no telemetry", "fallen", "timeout", "link lost", "stopped", "aborted")
EXIT_CODES = {DONE: 0, REFUSED: 2, NO_TELEMETRY: 1, FALLEN: 1, TIMEOUT: 1, LINK_LOST: 1,
              STOPPED: 130, ABORTED: 1}


class ScriptedRun:
    """One scripted run on a hardware core, decided tick by tick.

    Parameters
    ----------
    core : HardwareCore
        Built with ``scripted=True``.
    scenario : str
        One of ``controllers.scripts.SCENARIOS``.
    submit : callable
        ``submit(command)``: the session's command queue.
    start : float
        The time the run starts [s] (same clock as :meth:`check`).
    blob : bytes, optional
        A controller to send first (``rada hardware --weights``): the script starts only once
        the robot reports it in force; refused, rolled back or unanswered, the run is refused.
    label : str
        The controller's name in the messages.
    """

    def __init__(self, core, scenario: str, submit, start: float, blob: bytes | None = None,
                 label: str = "", data: dict | None = None):
        from controllers.scripts import scenario_script
        self.core = core
        self.scenario = scenario
        self.script = scenario_script(scenario, core.dt)  # ValueError for an unknown name
        self.submit = submit
        self.start = float(start)
        self.requested_at: float | None = None
        self.started = False  # the script has been seen playing or waiting to settle
        self.stale_since: float | None = None
        self.outcome: str | None = None
        self.reason = ""
        self.blob, self.label, self.data = blob, label, data
        self.update_sent = False
        self.update_took_s: float | None = None
        """From the send to the telemetry reporting the controller in force [s]."""

    def finish(self, outcome: str, reason: str) -> bool:
        """End the run with ``outcome`` (one of the module's outcomes) and ``reason``."""
        self.outcome, self.reason = outcome, reason
        return True

    def check(self, now: float) -> bool:
        """Advance the run's logic at time ``now``; True once it is over (:attr:`outcome`)."""
        if self.outcome is not None:
            return True
        core = self.core
        if core.real is None:
            if now - self.start > TELEMETRY_TIMEOUT_S:
                return self.finish(NO_TELEMETRY, f"no telemetry from the robot within "
                                    f"{TELEMETRY_TIMEOUT_S:g} s")
            return False
        if core.refused:  # no key, not simulated: commands stopped
            return self.finish(REFUSED, core.refused)
        if not core.robot_simulated:
            what = "stopped: " if self.requested_at is not None else ""
            return self.finish(REFUSED, f"{what}the robot does not report itself simulated "
                                "(telemetry flag SIMULATED): a scripted run on a real robot "
                                "needs the deadman; run the step test from the console "
                                "(rada hardware without --scenario) and hold to drive")
        if self.blob is not None and self.update_took_s is None:
            return self._check_update()
        if self.blob is not None and core.update is not None and core.update.state != "in force":
            return self.finish(REFUSED, core.update.message())
        if self.requested_at is None:
            self.submit(cm.RunScenario(None, self.scenario))
            self.requested_at = now
            return False
        if core.scripts_done > 0:
            return self.finish(DONE, f"scripted run {self.scenario} done")
        if Flag.FALLEN in core.real.flags:
            return self.finish(FALLEN, "the robot reports the mast fell")
        if core.receiver.stats.stale:
            self.stale_since = now if self.stale_since is None else self.stale_since
            if now - self.stale_since > STALE_TIMEOUT_S:
                return self.finish(LINK_LOST, f"telemetry stale for {STALE_TIMEOUT_S:g} s")
        else:
            self.stale_since = None
        teleop = core.teleop
        if teleop.script is None:
            if self.started:  # teleop stopped it (a stale link's safety stop, above all)
                return self.finish(ABORTED, f"scripted run {self.scenario} stopped before its "
                                            f"end ({core.message})")
            if now - self.requested_at > SCRIPT_START_S:
                return self.finish(ABORTED, f"scripted run {self.scenario} did not start "
                                            f"within {SCRIPT_START_S:g} s ({core.message})")
            return False  # requested, not taken by the core yet
        self.started = True
        if teleop.script_waiting and now - self.requested_at > SETTLE_TIMEOUT_S:
            return self.finish(TIMEOUT, f"the robot did not settle within {SETTLE_TIMEOUT_S:g} s")
        return False

    def _check_update(self) -> bool:
        """The controller first: sent once, then waited for until the robot reports it."""
        core = self.core
        if not self.update_sent:
            self.submit(cm.SendController(None, self.blob, self.label, self.data))
            self.update_sent = True
            return False
        u = core.update
        if u is None:  # the command was applied in the period since its submit, and the
            # core sent nothing: it refused the controller itself (its message says why)
            return self.finish(REFUSED, core.message or f"controller {self.label} not sent")
        if u.state == "pending":
            return False
        if u.state == "in force":
            self.update_took_s = u.finished_at - u.started_at if u.finished_at else 0.0
            print(f"RADA scripted run {self.scenario}: {u.message()}", flush=True)
            return False
        return self.finish(REFUSED, u.message())

    @property
    def exit_code(self) -> int:
        """0 done, 2 refused, 1 abandoned, 130 stopped by a signal."""
        return EXIT_CODES.get(self.outcome, 1)

    def report(self) -> str:
        """What happened, with the step test's metrics if there are any."""
        lines = [f"RADA scripted run {self.scenario}: {self.reason}"]
        m = self.core.metrics
        if self.outcome == DONE and m is not None:
            from controllers.metrics import METRIC_KEYS, METRIC_UNITS, UNCERTAINTY_KEYS
            lines.append(f"  step test on {self.core.metrics_axis}, controller "
                         f"{self.core.controller_name}:")
            for k in METRIC_KEYS:  # each figure, with its standard uncertainty where it has one
                v, sd = m.get(k), m.get(UNCERTAINTY_KEYS.get(k, ""))
                val = "never" if v is None else f"{v:.3f}"
                unc = f"  (sd {sd:.3f})" if v is not None and sd else ""
                lines.append(f"  {k:<16}{val:>10}  {METRIC_UNITS[k]}{unc}")
        return "\n".join(lines)


def run_scripted(spec, scenario: str, blob: bytes | None = None, label: str = "",
                 data: dict | None = None) -> int:
    """Run ``scenario`` headless on the hardware session of ``spec``; returns the exit code.

    Prints the outcome (and the step test's metrics); a refusal is one line on stderr.

    Raises
    ------
    ValueError
        A recording that cannot be opened, a telemetry port that cannot be bound, an unknown
        scenario.
    """
    import os

    from app.console.process import QUIET_RERUN
    # Rerun reads RUST_LOG when it starts: the quiet filter (the recorder's footer comes at
    # close, as the console's) holds for this run only; what this process starts afterwards
    # (a viewer, whose URL line is an INFO line) sees the user's environment again.
    user_filter = os.environ.get("RUST_LOG")
    if user_filter is None:
        os.environ["RUST_LOG"] = QUIET_RERUN
    try:
        return _run_scripted(spec, scenario, blob, label, data)
    finally:
        if user_filter is None:
            os.environ.pop("RUST_LOG", None)


def _run_scripted(spec, scenario: str, blob: bytes | None, label: str,
                  data: dict | None) -> int:
    """:func:`run_scripted` under its ``RUST_LOG``."""
    from dataclasses import replace

    from app import runtime
    from app.console.process import build_session
    from controllers.scripts import scenario_script
    spec = replace(spec, scripted=True).validate()
    scenario_script(scenario)  # an unknown name: before anything binds
    session, recorder = build_session(spec)
    run = ScriptedRun(session.core, scenario, session.submit, time.monotonic(), blob, label,
                      data)
    print(f"RADA scripted run {scenario}: telemetry on {spec.telemetry_host}:"
          f"{session.core.telemetry_port}, robot {spec.robot[0]}:{spec.robot[1]}"
          + (f", recording to {spec.record}" if spec.record else ""), flush=True)
    # The loop runs in this thread as the session process runs its own: real-time priority, a
    # short switch interval, and the start-up objects out of the collector's sight (a full
    # collection holds the GIL, and the receiver thread, waiting for it, could let the
    # telemetry go stale and stop the script).
    runtime.realtime_thread()
    with runtime.stop_on_signals() as stop, runtime.realtime():
        try:
            session.run(until=lambda: stop.is_set() or run.check(time.monotonic()))
        finally:
            session.stop()  # a last zero-velocity command; the robot's heartbeat rule follows
            if recorder is not None:
                recorder.close()
    if run.outcome is None:
        run.finish(STOPPED, "stopped by a signal")
    if run.outcome == REFUSED:
        print(f"rada: error: {run.reason}", file=sys.stderr)
    else:
        print(run.report(), flush=True)
    if recorder is not None:
        print(f"recording: {spec.record} ({recorder.status})", flush=True)
    return run.exit_code
