"""Controller updates on the link: a blob (``controllers.onboard``) in numbered chunks, the
robot's record of what it was told, and the console's senders that resend until the telemetry
acknowledges.

Both ends are pure logic with the time passed in, driven by their loops' periods:

* :func:`split` cuts a blob into :class:`~app.link.protocol.UpdateChunk` packets of
  :data:`~app.link.protocol.UPDATE_CHUNK_SIZE` bytes (the last zero-padded), all carrying the
  update's id (the first 8 bytes of the blob's SHA-256) and the console's transfer number;
* :class:`UpdateRecord` is the robot's side: it reassembles the chunks of the newest transfer
  (in any order; a chunk of another transfer starts over, a stalled transfer is abandoned after
  :data:`STALL_S`), hands over the complete blob once, takes rollback requests, and gives the
  telemetry's ``update_*`` fields;
* :class:`UpdateSender` and :class:`RollbackSender` are the console's: every
  :data:`RESEND_S` they give the packets not yet acknowledged (every chunk the telemetry's
  bitmap lacks; the request), follow the telemetry of their own transfer (pending, in force,
  refused, rolled back, with the reason) and give up after :data:`TIMEOUT_S` with a one-line
  message (the robot keeps its controller). Their :meth:`~UpdateSender.status` is what the
  snapshot shows (:class:`app.snapshot.UpdateStatus`).

Resending is safe: a chunk of a transfer the robot has finished, and a rollback request it has
acted on (or whose ``from_id`` is no longer in force), change nothing.
"""

from __future__ import annotations

import math

from app.link.protocol import (
    UPDATE_CHUNK_SIZE,
    UPDATE_MAX_BYTES,
    RollbackRequest,
    Telemetry,
    UpdateChunk,
    UpdateState,
)
from app.snapshot import UpdateStatus
from controllers.onboard import id_hex, update_id

RESEND_S = 0.05
"""The console sends the packets of a transfer the robot has not acknowledged this often [s]."""
TIMEOUT_S = 5.0
"""A transfer not finished this long after it started is abandoned by the console [s]."""
STALL_S = 5.0
"""The robot abandons a reassembly that got no new chunk this long (reason ``incomplete``)."""


def split(blob: bytes, transfer: int) -> list[UpdateChunk]:
    """The chunks of ``blob`` for transfer number ``transfer`` (nonzero).

    Raises
    ------
    ValueError
        For an empty or too long blob, or transfer 0.
    """
    blob = bytes(blob)
    if not 1 <= len(blob) <= UPDATE_MAX_BYTES:
        raise ValueError(f"a controller blob has 1 .. {UPDATE_MAX_BYTES} bytes, got {len(blob)}")
    if not 0 < transfer < 2**32:
        raise ValueError(f"a transfer number is 1 .. 2**32 - 1, got {transfer}")
    uid = update_id(blob)
    if uid == 0:
        raise ValueError("this blob's id is 0, which names the built-in controller")
    count = math.ceil(len(blob) / UPDATE_CHUNK_SIZE)
    return [UpdateChunk(uid, transfer, i, count, len(blob),
                        blob[i * UPDATE_CHUNK_SIZE:(i + 1) * UPDATE_CHUNK_SIZE])
            for i in range(count)]


# ---------------------------------------------------------------------------- the robot's side
class UpdateRecord:
    """The robot's record of the last update or rollback request it was told of (the
    telemetry's ``update_id``, ``update_transfer``, ``update_state``, ``update_reason``,
    ``update_chunks``) and the reassembly of a transfer being received.

    The robot's loop calls :meth:`chunk` / :meth:`rollback` with each accepted packet at the
    start of a period, and sets the outcome of a complete blob (:meth:`refuse`,
    :meth:`in_force`) or of a rollback (:meth:`rolled_back`) itself; :meth:`tick` abandons a
    stalled reassembly.
    """

    def __init__(self) -> None:
        self.update_id = 0
        self.transfer = 0
        self.state = UpdateState.NONE
        self.reason = "none"
        self.chunks = 0
        self._count = 0
        self._total = 0
        self._parts: dict[int, bytes] = {}
        self._last_chunk_at = 0.0

    def fields(self) -> dict:
        """The telemetry's ``update_*`` fields."""
        return {"update_id": self.update_id, "update_transfer": self.transfer,
                "update_state": self.state, "update_reason": self.reason,
                "update_chunks": self.chunks}

    def _start(self, uid: int, transfer: int) -> None:
        self.update_id, self.transfer = uid, transfer
        self.state, self.reason, self.chunks = UpdateState.RECEIVING, "none", 0
        self._parts = {}

    def chunk(self, c: UpdateChunk, now: float) -> bytes | None:
        """Take one accepted chunk; returns the complete blob when this chunk completes its
        transfer (once), else ``None``. A chunk of the transfer being received is kept (a
        repeat is ignored); one of another transfer abandons it and starts that one; one of the
        transfer already finished (refused, in force, rolled back) changes nothing."""
        if (c.update_id, c.transfer) == (self.update_id, self.transfer):
            if self.state is not UpdateState.RECEIVING:
                return None  # a resend after the end
            if (c.count, c.total) != (self._count, self._total):
                self.refuse("format")  # the same transfer's chunks disagree on its size
                return None
        else:
            self._start(c.update_id, c.transfer)
            self._count, self._total = c.count, c.total
        self._last_chunk_at = now
        if c.index not in self._parts:
            self._parts[c.index] = c.data
            self.chunks |= 1 << c.index
        if len(self._parts) < self._count:
            return None
        blob = b"".join(self._parts[i] for i in range(self._count))
        self._parts = {}
        return blob

    def tick(self, now: float) -> None:
        """Abandon a reassembly with no new chunk for :data:`STALL_S` (``incomplete``)."""
        if self.state is UpdateState.RECEIVING and now - self._last_chunk_at > STALL_S:
            self.refuse("incomplete")

    def refuse(self, reason: str) -> None:
        self.state, self.reason = UpdateState.REFUSED, reason
        self._parts = {}

    def in_force(self) -> None:
        self.state, self.reason = UpdateState.IN_FORCE, "none"

    def rollback(self, r: RollbackRequest) -> bool:
        """Take one accepted rollback request; True if it is new (not a resend of the request
        the record holds): the robot then decides (:meth:`rolled_back` or :meth:`refuse`)."""
        if self.transfer == r.transfer and self.update_id == r.from_id and self.state in (
                UpdateState.ROLLED_BACK, UpdateState.REFUSED):
            return False
        self.update_id, self.transfer, self.chunks = r.from_id, r.transfer, 0
        self._parts = {}
        return True

    def rolled_back(self, reason: str, uid: int | None = None,
                    transfer: int | None = None) -> None:
        """Record a rollback (``requested`` or ``watchdog``); a watchdog's names the update it
        undid (``uid``, ``transfer``)."""
        if uid is not None:
            self.update_id, self.transfer = uid, transfer
        self.state, self.reason = UpdateState.ROLLED_BACK, reason
        self._parts = {}


# ---------------------------------------------------------------------------- the console's side
_STATE_NAMES = {UpdateState.RECEIVING: "pending", UpdateState.REFUSED: "refused",
                UpdateState.IN_FORCE: "in force", UpdateState.ROLLED_BACK: "rolled back"}


class _Transfer:
    """What the console's update and rollback senders share."""

    kind = ""

    def __init__(self, uid: int, transfer: int, now: float, label: str,
                 timeout_s: float, resend_s: float) -> None:
        self.update_id = uid
        self.transfer = transfer
        self.label = label
        self.started_at = float(now)
        self.timeout_s = float(timeout_s)
        self.resend_s = float(resend_s)
        self.state = "pending"
        """``pending``, ``in force``, ``refused``, ``rolled back`` or ``timed out``."""
        self.reason = ""
        self.finished_at: float | None = None
        """Console time of the telemetry that reported the outcome (or of the timeout)."""
        self.robot_time: float | None = None
        """The robot's swap time (an update in force, a rollback) [s, robot clock]."""
        self.sends = 0
        """Datagrams handed out so far (resends included)."""
        self._last_send: float | None = None

    @property
    def done(self) -> bool:
        """Nothing more to send (acknowledged, refused, rolled back or timed out)."""
        return self.state != "pending"

    def _due(self, now: float) -> bool:
        if self.done:
            return False
        if now - self.started_at > self.timeout_s:
            self.state, self.finished_at = "timed out", now
            return False
        if self._last_send is not None and now - self._last_send < self.resend_s - 1e-9:
            return False
        self._last_send = now
        return True

    def _mine(self, t: Telemetry) -> bool:
        return (t.update_id, t.update_transfer) == (self.update_id, self.transfer)

    def _outcome(self, t: Telemetry, now: float) -> None:
        state = _STATE_NAMES.get(t.update_state)
        if state is None or state == "pending" or state == self.state:
            return
        timed_out = self.state == "timed out"
        self.state, self.reason = state, t.update_reason if t.update_reason != "none" else ""
        # The first outcome, a late one after a timeout (the truth: it replaces the timeout's
        # time too) and a rollback (the watchdog's, after "in force") set the times.
        if self.finished_at is None or timed_out or state == "rolled back":
            self.finished_at = now
            self.robot_time = t.timestamp if state == "rolled back" else t.swap_time

    def message(self) -> str:
        raise NotImplementedError

    def status(self, now: float, acked: int = 0, total: int = 0) -> UpdateStatus:
        end = self.finished_at if self.finished_at is not None else now
        return UpdateStatus(kind=self.kind, update_id=self.update_id,
                            id_hex=id_hex(self.update_id), transfer=self.transfer,
                            label=self.label, state=self.state, reason=self.reason,
                            chunks_acked=acked, chunks_total=total,
                            started_at=self.started_at, elapsed_s=end - self.started_at,
                            robot_time=self.robot_time, message=self.message())


class UpdateSender(_Transfer):
    """The console's side of one controller update (see the module docstring).

    Parameters
    ----------
    blob
        The controller (``controllers.onboard.encode_blob``).
    transfer
        The console's transfer number (nonzero, a new one per send).
    now
        The console's time at the start [s].
    label
        What the operator calls it (shown in the messages).
    """

    kind = "update"

    def __init__(self, blob: bytes, transfer: int, now: float, label: str = "",
                 timeout_s: float = TIMEOUT_S, resend_s: float = RESEND_S) -> None:
        self.chunks = split(blob, transfer)
        self.blob = bytes(blob)
        super().__init__(self.chunks[0].update_id, transfer, now, label, timeout_s, resend_s)
        self.acked = 0
        """Bitmap of the chunks the telemetry says the robot holds."""

    @property
    def all_acked(self) -> bool:
        return self.acked == (1 << len(self.chunks)) - 1

    def due(self, now: float) -> list[UpdateChunk]:
        """The chunks to send now: every unacknowledged one, each :data:`RESEND_S`; none once
        the transfer is done or has timed out."""
        if self.all_acked or not self._due(now):
            return []
        out = [c for c in self.chunks if not self.acked >> c.index & 1]
        self.sends += len(out)
        return out

    def on_telemetry(self, t: Telemetry, now: float) -> None:
        """Follow one accepted telemetry packet (console time ``now``)."""
        if not self._mine(t):
            return
        if t.update_state is UpdateState.RECEIVING or self.state == "pending":
            self.acked |= t.update_chunks & ((1 << len(self.chunks)) - 1)
        if t.update_state is not UpdateState.RECEIVING:
            self.acked = (1 << len(self.chunks)) - 1  # finished: the robot had them all
        self._outcome(t, now)

    def status(self, now: float) -> UpdateStatus:  # type: ignore[override]
        return super().status(now, bin(self.acked).count("1"), len(self.chunks))

    def message(self) -> str:
        what = f"controller {self.label + ' ' if self.label else ''}{id_hex(self.update_id)}"
        n, k = len(self.chunks), bin(self.acked).count("1")
        if self.state == "pending":
            return f"sending {what}: {k} of {n} chunks acknowledged"
        if self.state == "in force":
            return f"{what} in force on the robot"
        if self.state == "refused":
            return f"the robot refused {what}: {self.reason} (its controller is unchanged)"
        if self.state == "rolled back":
            return f"the robot rolled {what} back ({self.reason}): the previous one runs"
        return (f"{what} not acknowledged within {self.timeout_s:g} s ({k} of {n} chunks): "
                f"link lost mid-update, the robot keeps its controller")


class RollbackSender(_Transfer):
    """The console's side of one rollback request: ``from_id`` is the controller in force to
    leave (the robot acts only while it still is)."""

    kind = "rollback"

    def __init__(self, from_id: int, transfer: int, now: float, label: str = "",
                 timeout_s: float = TIMEOUT_S, resend_s: float = RESEND_S) -> None:
        super().__init__(int(from_id), transfer, now, label, timeout_s, resend_s)

    def due(self, now: float) -> list[RollbackRequest]:
        if not self._due(now):
            return []
        self.sends += 1
        return [RollbackRequest(self.update_id, self.transfer)]

    def on_telemetry(self, t: Telemetry, now: float) -> None:
        if self._mine(t):
            self._outcome(t, now)

    def message(self) -> str:
        what = f"controller {self.label + ' ' if self.label else ''}{id_hex(self.update_id)}"
        if self.state == "pending":
            return f"rolling back from {what}"
        if self.state == "rolled back":
            return f"rolled back from {what}: the previous controller runs"
        if self.state == "refused":
            return f"the robot refused to roll back from {what}: {self.reason}"
        return (f"the rollback from {what} was not acknowledged within {self.timeout_s:g} s: "
                f"link lost, the robot keeps its controller")
