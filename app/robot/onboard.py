"""The robot's controllers: the one in force, the one before it, updates, rollbacks, the watchdog.

What the robot emulator runs (and ``static/c/onboard_example.c`` runs the same in C), pure and
driven by the robot's periods with the time passed in:

* the robot starts on its **built-in** controller (``--controller``; id 0);
* the chunks and rollback requests the command receiver accepted are taken at the start of a
  period (:meth:`Onboard.take`, then :meth:`Onboard.begin_period`). A complete update is
  checked (``controllers.onboard.decode_blob``: id, format, sizes, period, finite, bounds, eq.
  6.21's form, stability; and the mast must be up) and, if it passes, **swapped in at this
  period boundary**, bumpless (``ClosedLoop.swap``: the new controller's state is set so its
  first command gives the wheels what the old one's last gave them); the old one becomes the
  previous one. A refused update leaves everything untouched and says why;
* a rollback request, while its ``from_id`` is in force and there is a previous controller,
  swaps back to that one the same way (there is then no previous one: one step of undo);
* the **watchdog**: for ``watchdog_s`` after an update was swapped in, a measured |roll| or
  |pitch| beyond ``watchdog_rad`` rolls back to the previous controller at once (reason
  ``watchdog``). Rollbacks are not watched (they return to a controller that flew).

The telemetry reports it all (:meth:`Onboard.fields`): the id of the controller in force, when
it took effect, and the record of the last update or rollback (``app.link.update``).
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from app.link.protocol import RollbackRequest, UpdateChunk
from app.link.update import UpdateRecord
from controllers.onboard import BlobError, decode_blob, runtime_controller
from rada_model.names import Output

WATCHDOG_DEG = 6.0
"""The watchdog's default limit on |roll| and |pitch| after a swap [deg]: room above the step
tests' peaks (the thesis's robot, the emulator's calibrated profile, an instant step at teleop's
top speed), and the largest limit at which the built-in LQG still catches both controllers
``bench/link_update.py`` makes fall. The figures behind it: ``docs/measurements.md``,
"Controller updates"."""
WATCHDOG_S = 10.0
"""How long after a swap the watchdog watches [s]: a step test's rise and its disturbance
rejection fit in it, and so does the slower of the bench's two controllers to diverge (the
figures: ``docs/measurements.md``, "Controller updates")."""

WATCHDOG_MAX_DEG = 90.0
"""The largest watchdog limit [deg] (|roll| or |pitch| beyond it: the mast is down anyway)."""


def check_watchdog(watchdog_deg, watchdog_s,
                   names: tuple[str, str] = ("watchdog limit", "watchdog time")) -> None:
    """Check the watchdog's settings (the one place: the emulator's config and flags call it).

    Parameters
    ----------
    watchdog_deg, watchdog_s
        The limit on |roll| and |pitch| [deg], in (0, :data:`WATCHDOG_MAX_DEG`], and how long
        after a swap it watches [s], >= 0 (0: no watchdog); finite numbers.
    names
        What to call the two in the message (the flags, for the command line).

    Raises
    ------
    ValueError
        One line naming the setting.
    """
    def number(v) -> bool:
        return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)

    if not (number(watchdog_deg) and 0 < watchdog_deg <= WATCHDOG_MAX_DEG):
        raise ValueError(f"{names[0]}: an angle in (0, {WATCHDOG_MAX_DEG:g}] degrees, "
                         f"got {watchdog_deg!r}")
    if not (number(watchdog_s) and watchdog_s >= 0):
        raise ValueError(f"{names[1]}: must be a finite number >= 0 (seconds), "
                         f"got {watchdog_s!r}")


@dataclass
class Slot:
    """A controller the robot can run: its id (0: built-in), telemetry name, runtime."""

    uid: int
    name: str
    controller: object
    since: float | None = None
    """The robot's time of the first period it ran (this time in force)."""
    transfer: int = 0


class Onboard:
    """The robot's controllers around one ``controllers.closed_loop.ClosedLoop`` (see the
    module docstring).

    Parameters
    ----------
    loop
        The robot's closed loop, running its built-in controller.
    builtin
        The built-in controller's registry name (the telemetry's ``controller``).
    watchdog_deg, watchdog_s
        The watchdog's limit on |roll| and |pitch| [deg] and how long after a swap it watches
        [s] (0 s: no watchdog).

    Raises
    ------
    ValueError
        For watchdog settings :func:`check_watchdog` refuses.
    """

    def __init__(self, loop, builtin: str, watchdog_deg: float = WATCHDOG_DEG,
                 watchdog_s: float = WATCHDOG_S) -> None:
        check_watchdog(watchdog_deg, watchdog_s)
        self.loop = loop
        self.active = Slot(0, builtin, loop.controller)
        self.previous: Slot | None = None
        self.record = UpdateRecord()
        self.watchdog_rad = math.radians(watchdog_deg)
        self.watchdog_s = float(watchdog_s)
        self.watch_until: float | None = None
        self.events: list[tuple[float, str, int]] = []
        """(robot time, what, id) of every swap: ``update``, ``rollback``, ``watchdog``."""
        self._inbox: deque = deque()
        self._lock = threading.Lock()

    @property
    def swaps(self) -> int:
        """Swaps done (updates and rollbacks)."""
        return len(self.events)

    @property
    def name(self) -> str:
        """The telemetry's ``controller`` name of the controller in force."""
        return self.active.name

    def take(self, packet) -> None:
        """Queue an accepted update chunk or rollback request (thread-safe: the receiver's
        thread calls it); other packets are ignored."""
        if isinstance(packet, (UpdateChunk, RollbackRequest)):
            with self._lock:
                self._inbox.append(packet)

    def begin_period(self, now: float, refs) -> None:
        """At the start of a period (before the controller runs): take what arrived, swap or
        roll back at this boundary, run the watchdog on the measurement of this period."""
        if self.active.since is None:
            self.active.since = now  # the built-in controller's first period
        with self._lock:
            packets = list(self._inbox)
            self._inbox.clear()
        for p in packets:
            if isinstance(p, UpdateChunk):
                blob = self.record.chunk(p, now)
                if blob is not None:
                    self._complete(blob, p, now, refs)
            elif self.record.rollback(p):
                self._requested_rollback(p, now, refs)
        self.record.tick(now)
        self._watchdog(now, refs)

    def _complete(self, blob: bytes, chunk: UpdateChunk, now: float, refs) -> None:
        try:
            decoded = decode_blob(blob, chunk.update_id)
        except BlobError as e:
            self.record.refuse(e.reason)
            return
        if not self.loop.ok:
            self.record.refuse("fallen")
            return
        if chunk.update_id == self.active.uid:  # already in force: nothing to swap
            self.record.in_force()
            return
        new = Slot(chunk.update_id, decoded.name, runtime_controller(decoded), now,
                   chunk.transfer)
        self._swap(new, refs, now, "update")
        self.record.in_force()
        self.watch_until = now + self.watchdog_s if self.watchdog_s > 0 else None

    def _swap(self, to: Slot, refs, now: float, what: str) -> None:
        self.loop.swap(to.controller, np.asarray(refs, dtype=float))
        if what == "update":
            self.previous = self.active
        else:
            self.previous = None
        to.since = now
        self.active = to
        self.events.append((now, what, to.uid))

    def _requested_rollback(self, r: RollbackRequest, now: float, refs) -> None:
        if r.from_id != self.active.uid:
            self.record.refuse("not_in_force")
        elif self.previous is None:
            self.record.refuse("no_previous")
        elif not self.loop.ok:
            self.record.refuse("fallen")
        else:
            self._swap(self.previous, refs, now, "rollback")
            self.record.rolled_back("requested")
            self.watch_until = None

    def _watchdog(self, now: float, refs) -> None:
        if self.watch_until is None:
            return
        if now > self.watch_until:
            self.watch_until = None
            return
        y = self.loop.plant.y
        if max(abs(y[Output.PHI]), abs(y[Output.THETA])) <= self.watchdog_rad:
            return
        undone = self.active
        self.watch_until = None
        if self.previous is None or not self.loop.ok:
            return
        self._swap(self.previous, refs, now, "watchdog")
        self.record.rolled_back("watchdog", undone.uid, undone.transfer)

    def fields(self) -> dict:
        """The telemetry's controller fields: ``controller_id``, ``swap_time`` and the
        record's ``update_*``."""
        return {"controller_id": self.active.uid,
                "swap_time": self.active.since if self.active.since is not None else 0.0,
                **self.record.fields()}

    @property
    def watching(self) -> bool:
        return self.watch_until is not None
