"""Controller updates end to end, in real time: the hardware console's session (its loop on a
thread) against ``rada robot-emulator`` as a process of its own, keyed; and at 20 % loss both
ways. The update is in force within a fraction of a second, the shadow swaps with it, the
rollback returns, and a controller the robot cannot hold is undone by its watchdog."""

from __future__ import annotations

import time

import pytest

from app.console import commands as cm
from app.console.hardware import HardwareCore
from app.console.loop import Session
from app.link.keys import write_key_file
from app.link.protocol import STALE_AFTER_S
from app.robot.onboard import WATCHDOG_S
from controllers.onboard import blob_for, update_id
from tests.clirun import start_emulator
from tests.helpers import free_udp_port, wait_until
from tests.test_onboard_swap import weak_pid

pytestmark = pytest.mark.realtime


class Live:
    def __init__(self, params, tmp_path, profile="ideal", *emulator_flags):
        key_file = write_key_file(tmp_path / "robot.key")
        tport, cport = free_udp_port(), free_udp_port()
        self.emu = start_emulator(tport, cport, 120.0, profile, "lqg", "--key-file",
                                  str(key_file), *emulator_flags)
        self.session = Session(HardwareCore(params, tport, ("127.0.0.1", cport),
                                            key=key_file.read_bytes()), clock=time.monotonic)
        self.session.start()
        wait_until(lambda: self.session.latest.robot_time is not None, 15.0,
                   what="telemetry from the emulator")

    def wait_for(self, pred, seconds: float, what: str):
        """The first snapshot satisfying ``pred`` (the update's state in the failure)."""
        try:
            def met():
                snap = self.session.latest
                return snap if pred(snap) else None
            return wait_until(met, seconds, 0.01, what)
        except AssertionError as e:
            raise AssertionError(f"{e}: {self.session.latest.update}") from None

    def close(self):
        self.session.stop()
        self.emu.terminate()
        out, err = self.emu.communicate(timeout=30)
        return out


@pytest.mark.parametrize("loss", [0.0, 0.2], ids=["clean", "lossy"])
def test_an_update_reaches_the_emulator_and_is_rolled_back(params, tmp_path, loss):
    flags = ("--loss", str(loss), "--seed", "3") if loss else ()
    live = Live(params, tmp_path, "ideal", *flags)
    try:
        blob = blob_for("lqg-split", params)
        live.session.submit(cm.SendController(None, blob, "split"))
        snap = live.wait_for(lambda s: s.update is not None and s.update.state != "pending",
                             5.0, "no outcome")
        assert snap.update.state == "in force", snap.update
        assert snap.update.elapsed_s < (1.0 if loss else 0.3), snap.update.elapsed_s
        snap = live.wait_for(lambda s: s.controller_id == update_id(blob), 1.0, "not in force")
        core = live.session.core
        assert core.shadow_swaps and core.shadow_swaps[-1][1] == update_id(blob)
        # the shadow swapped on the robot's period of the swap: exactly its time when that
        # period's packet arrived; when it was lost, on the period the next packet counts back
        # to in steps of 10 ms, which the robot's own timing jitter (tens of microseconds on a
        # loaded machine) moves off the reported time; a period early or late is 10 ms off
        assert core.shadow_swaps[-1][0] == pytest.approx(snap.controller_since,
                                                         abs=1e-9 if not loss else 0.003)
        time.sleep(1.0)
        assert live.session.latest.main.status == "ok"
        live.session.submit(cm.RollbackController(None))
        snap = live.wait_for(lambda s: s.update.kind == "rollback" and s.update.state
                             != "pending", 5.0, "no rollback")
        assert (snap.update.state, snap.update.reason) == ("rolled back", "requested")
        live.wait_for(lambda s: s.controller_id == 0 and s.controller == "lqg", 1.0,
                      "not back on the built-in controller")
    finally:
        out = live.close()
    assert "controller updates swapped in: 1, rolled back: 1 on request, 0 by the watchdog" \
        in out, out


def test_the_emulators_watchdog_undoes_a_controller_that_cannot_hold_the_mast(params,
                                                                              tmp_path):
    live = Live(params, tmp_path, "reality", "--watchdog-deg", "5")  # (the flag is taken)
    try:
        live.session.submit(cm.SendController(None, weak_pid(params), "weak"))
        snap = live.wait_for(lambda s: s.update is not None and s.update.state
                             == "rolled back", 10.0, "the watchdog did not act")
        assert snap.update.reason == "watchdog"
        back = live.wait_for(lambda s: s.controller_id == 0, 1.0, "not back on the built-in one")
        swapped_in = live.session.core.shadow_swaps[0][0]  # the robot's time of the swap
        rolled_back = back.controller_since  # the robot's own time of the rollback
        # the weak controller ran a while, and the watchdog acted within its window
        assert 0.1 < rolled_back - swapped_in <= WATCHDOG_S, (swapped_in, rolled_back)
        # the console's time of it is the first telemetry that said so: that one, or (some
        # lost) a later one within the link's stale bound (past it, the link is stale)
        late = snap.update.robot_time - rolled_back
        assert 0.0 <= late <= STALE_AFTER_S, late
        assert "(watchdog)" in snap.update.message
        time.sleep(2.0)
        assert live.session.latest.main.status == "ok"  # the built-in LQG caught it
    finally:
        out = live.close()
    assert "1 by the watchdog" in out, out
