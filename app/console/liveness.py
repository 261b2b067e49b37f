"""Is each browser's connection alive? Websocket pings, answered by the browser's network stack.

The deadman needs to know quickly when the driver's browser is gone. A closed tab or a killed
browser closes its websocket (viser then reports the disconnection at once); a lost connection
(a network that drops, a laptop that sleeps) closes nothing. The page's own heartbeats (the hold
button's, ``app.console.teleop``) do stop then, but they also stop whenever the page's main
thread is busy (a browser rendering the 3D scene in software). Websocket pings do not: the
browser answers them in its network service, whatever its page is doing. So :class:`Liveness`
pings every client every :data:`PING_S` on viser's event loop and reports a client whose pongs
stop for :data:`LINK_TIMEOUT_S` as lost (``commands.ClientLost``), and as back when they return.

Only the time the console could hear a pong counts: when the console's own event loop ran late
(its process held off the cores, or busy sending scenes to many clients), the pongs that came
meanwhile are still unread, so a check that comes more than :data:`PING_S` late moves every
client's last pong on by its lateness rather than calling them lost. viser has no public
accessor for a client's websocket connection: it comes through ``app.vendor.viser_private``.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

from app.console import commands as cm
from app.vendor import viser_private

PING_S = 0.1
"""How often every client is pinged [s]."""
LINK_TIMEOUT_S = 0.35
"""A client whose last pong is older than this is lost [s]: 3.5 ping periods. A pong comes back
within a millisecond, page busy or not, so a missing one means the connection, not the page."""


def connections(server) -> dict:
    """viser's websocket connection per client id (``app.vendor.viser_private``)."""
    return viser_private.connections(server)


class Liveness:
    """Pings every connected browser and reports the ones that stop answering.

    Parameters
    ----------
    server : viser.ViserServer
    submit : callable
        Gets ``ClientLost(client_id)`` / ``ClientBack(client_id)``.
    clock : callable
        Monotonic seconds.
    """

    def __init__(self, server, submit: Callable[[cm.Command], None],
                 clock: Callable[[], float] = time.monotonic):
        self.server = server
        self.submit = submit
        self.clock = clock
        self.last_pong: dict[int, float] = {}
        self.lost: set[int] = set()
        self.late_checks = 0
        """Checks that came more than :data:`PING_S` late (the console's loop held off)."""
        self._last_check: float | None = None
        self._task: asyncio.Future | None = None

    def start(self) -> None:
        """Start pinging on viser's event loop."""
        self._task = asyncio.run_coroutine_threadsafe(self._run(), self.server.get_event_loop())

    def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            self._task = None

    def check(self, now: float, live: set[int]) -> None:
        """Report the changes at time ``now`` given the clients connected (``live``): lost
        when the last pong is older than :data:`LINK_TIMEOUT_S`, back when it is fresh.

        Checks come every :data:`PING_S`; one that comes later than two of them does not count
        the extra time against the clients (see the module docstring)."""
        if self._last_check is not None:
            deaf = now - self._last_check - PING_S
            if deaf > PING_S:  # this loop was held off: no pong could be read meanwhile
                self.late_checks += 1
                for cid, last in self.last_pong.items():
                    self.last_pong[cid] = min(last + deaf, now)
        self._last_check = now
        for cid in list(self.last_pong):
            if cid not in live:  # disconnected: viser reports that itself
                self.last_pong.pop(cid, None)
                self.lost.discard(cid)
        for cid in live:
            last = self.last_pong.setdefault(cid, now)
            if now - last > LINK_TIMEOUT_S and cid not in self.lost:
                self.lost.add(cid)
                self.submit(cm.ClientLost(cid))
            elif now - last <= LINK_TIMEOUT_S and cid in self.lost:
                self.lost.discard(cid)
                self.submit(cm.ClientBack(cid))

    async def _ping(self, cid: int, conn) -> None:
        try:
            waiter = await conn.ping()
            await asyncio.wait_for(waiter, 10 * LINK_TIMEOUT_S)  # no pile of pending pings
            self.last_pong[cid] = self.clock()
        except Exception:  # noqa: BLE001 - a closing connection: viser reports it
            pass

    async def _run(self) -> None:
        while True:
            conns = dict(connections(self.server))
            for cid, conn in conns.items():
                asyncio.ensure_future(self._ping(cid, conn))
            self.check(self.clock(), set(conns))
            await asyncio.sleep(PING_S)
