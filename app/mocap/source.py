"""Motion capture for the hardware console: poses of a rigid body from a motion-capture system
(through the optional ``motioncapture`` package, libmotioncapture's Python binding) or from a
replay of recorded poses, as a status the console can show and never a hang.

``rada hardware --mocap TYPE[:HOST] [--mocap-body NAME]``: ``TYPE`` one of :data:`SYSTEM_TYPES`
(``mock``, ``vrpn``, ``optitrack`` (NatNet), ``vicon``, ``qualisys``) with the system's ``HOST``
(for ``mock``, its rigid bodies ``NAME(x,y,z,qw,qx,qy,qz);...``), or ``replay:FILE.csv`` /
``replay:FILE.rrd``: recorded poses at their recorded pace (:func:`read_replay`).

The client runs in a process of its own (``app.mocap.client``): the library's ``connect`` holds
the interpreter lock and can wait forever. :class:`MocapSource` starts it, reads its frames on
a thread, and gives it :data:`CONNECT_TIMEOUT_S` to answer (ended otherwise); its
:class:`MocapMonitor` (pure, clock-injected) turns what arrived into the console's status
(connecting, did not answer, streaming at N Hz, stopped streaming, no such rigid body, or the
client's one-line error). A system's world is taken as z-up with x along the robot's
earth-frame x and y along its -y (``docs/conventions.md``); poses are converted to the earth
frame and the Euler angles of ``L_EP`` (:func:`pose_in_earth_frame`), so ``/mocap`` compares
directly with ``/real``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np

from app.record.schema import MOCAP_NAMES

SYSTEM_TYPES = ("mock", "vrpn", "optitrack", "vicon", "qualisys")
"""The systems of the ``motioncapture`` 1.1 wheel (``optitrack`` speaks NatNet)."""
SPEC_TYPES = SYSTEM_TYPES + ("replay",)
ALIASES = {"natnet": "optitrack"}
"""Other names of the types."""
MOCK_BODIES = "rada(0,0,0,1,0,0,0)"
"""The mock system's rigid bodies when none are given: one called ``rada`` at the origin."""
CONNECT_TIMEOUT_S = 5.0
"""The client must connect and deliver a first frame within this long [s]."""
STALE_AFTER_S = 0.5
"""A stream with no frame for longer than this has stopped [s]."""
POSE_NAMES = MOCAP_NAMES
"""A pose: earth-frame position [m] (z down) and the Euler angles of ``L_EP`` [rad]."""
CSV_COLUMNS = ("t", "body", "x", "y", "z", "qw", "qx", "qy", "qz")
"""A replay CSV's columns: time [s], rigid body, position [m] and orientation (unit
quaternion) in the system's z-up world, one row per body per frame."""


# ---------------------------------------------------------------------------- specs, frames
def parse_spec(text: str) -> tuple[str, str | None]:
    """``"TYPE[:HOST]"`` as ``(type, host or None)``.

    Raises
    ------
    ValueError
        An unknown type, or ``replay`` without a file.
    """
    kind, sep, host = str(text).strip().partition(":")
    kind = ALIASES.get(kind.lower(), kind.lower())
    if kind not in SPEC_TYPES:
        raise ValueError(f"unknown motion-capture type {kind!r} in {text!r}; choose one of "
                         f"{', '.join(SPEC_TYPES)} (TYPE[:HOST], replay:FILE.csv|FILE.rrd)")
    host = host.strip() or None
    if kind == "replay" and host is None:
        raise ValueError(f"--mocap {text}: replay needs a file: replay:FILE.csv or "
                         "replay:FILE.rrd")
    if kind not in ("mock", "replay") and host is None:
        raise ValueError(f"--mocap {text}: {kind} needs the system's host: {kind}:HOST")
    return kind, host


def system_config(kind: str, host: str | None) -> dict[str, str]:
    """The ``motioncapture.connect`` configuration of a system type (strings only)."""
    if kind == "mock":
        return {"rigid_bodies": host or MOCK_BODIES, "frequency": "100"}
    return {"hostname": host or ""}


def pose_in_earth_frame(position, wxyz) -> list[float]:
    """A system's pose (z-up world, unit quaternion w, x, y, z) as ``[x, y, z, phi, theta,
    psi]`` in the robot's earth frame: position ``(x, -y, -z)``, attitude ``Rx(pi) R Rx(pi)``
    read as ``L_EP = Rz(psi) Ry(theta) Rx(phi)``."""
    w, qx, qy, qz = (float(v) for v in wxyz)
    n = math.sqrt(w * w + qx * qx + qy * qy + qz * qz) or 1.0
    w, qx, qy, qz = w / n, qx / n, qy / n, qz / n
    # Rx(pi) R Rx(pi) flips the y and z components of the rotation's axis.
    qy, qz = -qy, -qz
    r20 = 2.0 * (qx * qz - w * qy)
    r21 = 2.0 * (qy * qz + w * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    r10 = 2.0 * (qx * qy + w * qz)
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    theta = -math.asin(max(-1.0, min(1.0, r20)))
    phi = math.atan2(r21, r22)
    psi = math.atan2(r10, r00)
    px, py, pz = (float(v) for v in position)
    return [px, -py, -pz, phi, theta, psi]


def read_replay(path: str | os.PathLike) -> list[tuple[float, dict[str, list[float]]]]:
    """Recorded frames as ``[(t, {body: pose}), ...]``, ``t`` increasing, poses as
    :func:`pose_in_earth_frame` gives them.

    * ``.csv``: :data:`CSV_COLUMNS` (a header row; rows of one ``t`` make one frame; the
      system's z-up world, converted);
    * ``.rrd``: the ``/mocap/...`` rows of a ``rada hardware --mocap`` recording (earth frame
      already) on ``robot_time`` (``sim_time`` if absent), as the one body ``recorded``.

    Raises
    ------
    ValueError
        One line: an unreadable file, a missing column, a bad cell (named by line), ``t`` not
        increasing, no frames.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".csv":
        frames = _read_csv(p)
    elif suffix == ".rrd":
        frames = _read_rrd(p)
    else:
        raise ValueError(f"replay file {p}: expected FILE.csv or FILE.rrd")
    if not frames:
        raise ValueError(f"replay file {p} holds no poses")
    return frames


def _read_csv(p: Path) -> list[tuple[float, dict[str, list[float]]]]:
    try:
        with open(p, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise ValueError(f"cannot read replay file {p}: {e.strerror or e}") from None
    except (UnicodeDecodeError, csv.Error) as e:
        raise ValueError(f"replay file {p} is not a CSV: {e}") from None
    rows = [(i + 1, r) for i, r in enumerate(rows) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise ValueError(f"replay file {p} is empty")
    head = [c.strip() for c in rows[0][1]]
    missing = [c for c in CSV_COLUMNS if c not in head]
    if missing:
        raise ValueError(f"replay file {p}: missing column(s) {', '.join(missing)} (needs "
                         f"{', '.join(CSV_COLUMNS)})")
    idx = {c: head.index(c) for c in CSV_COLUMNS}
    frames: list[tuple[float, dict[str, list[float]]]] = []
    for line, r in rows[1:]:
        try:
            vals = {c: float(r[idx[c]]) for c in CSV_COLUMNS if c != "body"}
            body = r[idx["body"]].strip()
        except (IndexError, ValueError):
            raise ValueError(f"replay file {p}, line {line}: expected numbers in "
                             f"{', '.join(c for c in CSV_COLUMNS if c != 'body')}") from None
        if not all(math.isfinite(v) for v in vals.values()) or not body:
            raise ValueError(f"replay file {p}, line {line}: a value is not finite, or no body")
        t = vals["t"]
        pose = pose_in_earth_frame((vals["x"], vals["y"], vals["z"]),
                                   (vals["qw"], vals["qx"], vals["qy"], vals["qz"]))
        if frames and t == frames[-1][0]:
            frames[-1][1][body] = pose
        elif frames and t < frames[-1][0]:
            raise ValueError(f"replay file {p}, line {line}: t goes back ({t} after "
                             f"{frames[-1][0]})")
        else:
            frames.append((t, {body: pose}))
    return frames


def _read_rrd(p: Path) -> list[tuple[float, dict[str, list[float]]]]:
    from app.record.schema import ROBOT_TIME, SIM_TIME, entity
    try:
        from rerun.chunk import RrdReader
        paths = [entity("mocap", n) for n in MOCAP_NAMES]
        store = RrdReader(str(p)).stream().filter(content=paths).collect()
        index = ROBOT_TIME
        try:
            table = store.reader(index=ROBOT_TIME, contents=paths).to_pandas()
        except Exception:  # noqa: BLE001 - no such timeline
            table = None
        if table is None or table.empty:
            index = SIM_TIME
            table = store.reader(index=SIM_TIME, contents=paths).to_pandas()
    except Exception as e:  # noqa: BLE001 - rerun raises assorted errors on bad files
        msg = " ".join(str(e).split()) or type(e).__name__
        raise ValueError(f"cannot read replay file {p} as a Rerun recording: {msg}") from None
    cols = [f"{path}:Scalars:scalars" for path in paths]
    if table.empty or any(c not in table.columns for c in cols):
        raise ValueError(f"replay file {p} has no /mocap poses (rada hardware --mocap ... "
                         "--record FILE.rrd)")
    table = table.dropna(subset=cols)
    t = table[index].dt.total_seconds().to_numpy()
    vals = np.column_stack([np.array([v[0] for v in table[c]], dtype=float) for c in cols])
    order = np.argsort(t, kind="stable")
    return [(float(t[i]), {"recorded": vals[i].tolist()}) for i in order]


# ---------------------------------------------------------------------------- status
class MocapMonitor:
    """What the console says about a motion-capture source, from what arrived and when.

    Pure logic: every method takes the local time; :class:`MocapSource` feeds it.

    Parameters
    ----------
    what : str
        The source, for messages (e.g. ``"vicon at 10.0.0.5"``).
    body : str
        The rigid body followed.
    started : float
        When the client was started [s].
    """

    def __init__(self, what: str, body: str, started: float) -> None:
        self.what, self.body, self.started = what, body, float(started)
        self.connected_at: float | None = None
        self.last_frame: float | None = None
        self.last_bodies: tuple[str, ...] = ()
        self.frames = 0
        self.poses = 0
        """Frames that had the body."""
        self.error: str | None = None
        self.ended: str | None = None
        self._recent: deque[float] = deque()

    def on_connected(self, text: str, now: float) -> None:
        self.connected_at = now
        if text:
            self.what = text

    def on_frame(self, bodies: dict, now: float) -> list[float] | None:
        """Count a frame; the followed body's pose in it, or ``None``."""
        self.frames += 1
        self.last_frame = now
        self.last_bodies = tuple(sorted(bodies))
        self._recent.append(now)
        pose = bodies.get(self.body)
        if pose is None and len(bodies) == 1 and "recorded" in bodies:
            pose = bodies["recorded"]  # a replayed recording holds one body, whatever its name
        if pose is not None:
            self.poses += 1
        return pose

    def on_error(self, text: str) -> None:
        if self.error is None:
            self.error = text

    def on_end(self, text: str) -> None:
        self.ended = text

    def timed_out(self, now: float) -> bool:
        """No first frame within :data:`CONNECT_TIMEOUT_S` of the start."""
        return (self.last_frame is None and self.error is None and self.ended is None
                and now - self.started > CONNECT_TIMEOUT_S)

    def rate(self, now: float) -> float:
        """Frames in the last second."""
        while self._recent and self._recent[0] <= now - 1.0:
            self._recent.popleft()
        return float(len(self._recent))

    def ok(self, now: float) -> bool:
        """Poses of the body are arriving."""
        return (self.error is None and self.last_frame is not None
                and now - self.last_frame <= STALE_AFTER_S and self.body_seen)

    @property
    def body_seen(self) -> bool:
        return self.body in self.last_bodies or self.last_bodies == ("recorded",)

    def status(self, now: float) -> str:
        """One line for the console's status."""
        if self.error is not None:
            return f"mocap: {self.error}"
        if self.last_frame is None:
            if self.ended is not None:
                return f"mocap: {self.ended}, without a frame"
            if now - self.started > CONNECT_TIMEOUT_S:
                return (f"mocap: {self.what} did not answer within {CONNECT_TIMEOUT_S:g} s "
                        "(no frame)")
            state = "connected, waiting for a frame" if self.connected_at else "connecting"
            return f"mocap: {self.what}: {state}"
        age = now - self.last_frame
        if age > STALE_AFTER_S:
            why = self.ended if self.ended is not None else "stopped streaming"
            return f"mocap: {self.what}: {why} ({age:.1f} s without a frame)"
        if not self.body_seen:
            seen = ", ".join(self.last_bodies) if self.last_bodies else "none"
            return f"mocap: no rigid body '{self.body}' in {self.what} (it streams: {seen})"
        return f"mocap: {self.what}, body '{self.body}', {self.rate(now):.0f} Hz"


# ---------------------------------------------------------------------------- the source
class MocapSource:
    """A motion-capture client in its own process, its frames read on a thread.

    :meth:`poll` (every console period) ends a client that has not answered within
    :data:`CONNECT_TIMEOUT_S`; :meth:`take` gives the followed body's poses received since the
    last call, each with its local arrival time; :meth:`status` the console's line.

    Parameters
    ----------
    spec : str
        ``TYPE[:HOST]`` (:func:`parse_spec`).
    body : str
        The rigid body to follow.
    clock : callable
        Local monotonic clock [s].

    Raises
    ------
    ValueError
        A bad spec (one line).
    """

    def __init__(self, spec: str, body: str = "rada",
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.kind, self.host = parse_spec(spec)
        if not isinstance(body, str) or not body.strip():
            raise ValueError("the rigid body's name (--mocap-body) must not be empty")
        self.spec, self.body = spec, body.strip()
        self._clock = clock
        what = (f"replay of {self.host}" if self.kind == "replay" else
                self.kind if self.kind == "mock" else f"{self.kind} at {self.host}")
        self._lock = threading.Lock()
        self.monitor = MocapMonitor(what, self.body, clock())
        self._poses: deque[tuple[float, list[float]]] = deque(maxlen=10000)
        root = str(Path(__file__).resolve().parent.parent.parent)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
        self._proc = subprocess.Popen([sys.executable, "-m", "app.mocap.client", spec],
                                      stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=subprocess.DEVNULL, env=env)
        self._thread = threading.Thread(target=self._read, name="rada-mocap", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        out = self._proc.stdout
        for raw in out:
            now = self._clock()
            try:
                msg = json.loads(raw)
            except ValueError:
                continue
            with self._lock:
                mon = self.monitor
                if "bodies" in msg and isinstance(msg["bodies"], dict):
                    pose = mon.on_frame(msg["bodies"], now)
                    if pose is not None and len(pose) == len(POSE_NAMES):
                        self._poses.append((now, [float(v) for v in pose]))
                elif "connected" in msg:
                    mon.on_connected(str(msg["connected"]), now)
                elif "error" in msg:
                    mon.on_error(str(msg["error"]))
                elif "end" in msg:
                    mon.on_end(str(msg["end"]))
        rc = self._proc.wait()
        with self._lock:
            mon = self.monitor
            if mon.error is None and mon.ended is None and not mon.timed_out(self._clock()):
                mon.on_error(f"the motion-capture client stopped (exit code {rc})")

    def poll(self, now: float | None = None) -> None:
        """End a client that has not delivered a frame within :data:`CONNECT_TIMEOUT_S`."""
        now = self._clock() if now is None else now
        with self._lock:
            late = self.monitor.timed_out(now)
        if late and self._proc.poll() is None:
            self._proc.kill()

    def take(self) -> list[tuple[float, list[float]]]:
        """The body's poses since the last call: ``(arrival time, [x, y, z, phi, theta,
        psi])``."""
        with self._lock:
            out = list(self._poses)
            self._poses.clear()
        return out

    def status(self, now: float | None = None) -> str:
        with self._lock:
            return self.monitor.status(self._clock() if now is None else now)

    def ok(self, now: float | None = None) -> bool:
        with self._lock:
            return self.monitor.ok(self._clock() if now is None else now)

    @property
    def alive(self) -> bool:
        return self._proc.poll() is None

    def close(self) -> None:
        """End the client (SIGTERM, then SIGKILL) and join the reader. Idempotent."""
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:  # a client stuck in connect ignores SIGTERM
                self._proc.kill()
                self._proc.wait(timeout=2.0)
        self._thread.join(timeout=2.0)
        if self._proc.stdout is not None:
            self._proc.stdout.close()
