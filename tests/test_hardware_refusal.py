"""``rada hardware`` without a key and a robot that does not report itself simulated: refused
(one line, exit 2, commands stopped at the robot's first packet) unless ``--unauthenticated``,
in the browser console and headless (``--scenario``). The robot here is a stand-in on loopback
that never sets the SIMULATED flag."""

from __future__ import annotations

import subprocess
import threading
import time

import numpy as np
import pytest

from app.link.protocol import Flag, Telemetry
from app.link.sockets import CommandReceiver, TelemetrySender
from tests.helpers import free_udp_port
from tests.test_hardware import RADA, ROOT

pytestmark = pytest.mark.realtime


class RealRobot:
    """Telemetry at 100 Hz without SIMULATED (as a real robot sends it); counts commands."""

    def __init__(self, telemetry_port: int):
        self.commands = CommandReceiver(0)
        self.sender = TelemetrySender("127.0.0.1", telemetry_port,
                                      endpoint=self.commands.endpoint)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        k = 0
        while not self._stop.is_set():
            self.sender.send(Telemetry(y=np.zeros(5), positions=np.zeros(2), U=np.zeros(5),
                                       motors=np.zeros(8), refs=np.zeros(5),
                                       batteries=[14.8, 7.4], controller="lqg",
                                       flags=Flag.ARMED, timestamp=0.01 * k))
            k += 1
            self._stop.wait(0.01)

    def close(self):
        self._stop.set()
        self._thread.join(2)
        self.commands.close()
        self.sender.close()


def run_console(extra, seconds: float = 20.0):
    tport = free_udp_port()
    robot = RealRobot(tport)
    try:
        start = time.monotonic()
        r = subprocess.run([*RADA, "hardware", "--telemetry-port", str(tport), "--robot",
                            f"127.0.0.1:{robot.commands.port}", "--port", "0", "--light",
                            "--duration", str(seconds), *extra], cwd=ROOT, capture_output=True,
                           text=True, timeout=120)
        took = time.monotonic() - start
        time.sleep(0.1)
        return r, took, robot.commands.stats
    finally:
        robot.close()


def test_a_real_robot_is_refused_without_a_key():
    r, took, stats = run_console([], seconds=600.0)
    assert r.returncode == 2, (r.returncode, r.stderr)
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("rada: error:")]
    assert len(errors) == 1 and "does not report itself simulated" in errors[0], r.stderr
    assert "--unauthenticated" in errors[0] and "--key-file" in errors[0]
    assert "Traceback" not in r.stderr
    assert took < 110.0  # it stopped at the refusal, not at the end of --duration (600 s)
    # the commands sent before the robot's first packet (zero velocities), none after it
    assert stats.accepted < 20, stats.accepted


def test_unauthenticated_drives_it_anyway():
    r, _, stats = run_console(["--unauthenticated"], seconds=3.0)
    assert r.returncode == 0, r.stderr
    assert "not authenticated" in r.stderr and "rada: error" not in r.stderr
    assert stats.accepted > 150  # commanded at 100 Hz for the whole run


def test_a_headless_run_on_a_real_robot_without_a_key_is_refused():
    r, _, _ = run_console(["--scenario", "step-x"], seconds=600.0)
    assert r.returncode == 2 and "does not report itself simulated" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
