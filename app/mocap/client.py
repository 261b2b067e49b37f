"""The motion-capture client, run as its own process: ``python -m app.mocap.client SPEC``.

Why a process: ``motioncapture.connect`` holds the interpreter lock while it waits, and waits
forever for a system that does not answer (Vicon, OptiTrack without a server), so in the session
process it would freeze the control loop. Here it can hang: the parent
(:class:`app.mocap.source.MocapSource`) gives it :data:`app.mocap.source.CONNECT_TIMEOUT_S` to
say it is connected and ends it otherwise.

The protocol on stdout, one JSON object per line, flushed:

* ``{"connected": "TEXT"}`` once connected (TEXT says to what);
* ``{"bodies": {NAME: [x, y, z, phi, theta, psi], ...}}`` per frame: every rigid body's pose in
  the robot's **earth frame** (``docs/conventions.md``: z down; Euler angles of ``L_EP``),
  converted from the system's z-up world by :func:`app.mocap.source.pose_in_earth_frame`;
* ``{"error": "TEXT"}`` then exit 1: a one-line reason (no such type, the package missing, a
  replay file that cannot be read);
* ``{"end": "TEXT"}`` then exit 0: a replay has no more frames.

``SPEC`` is ``TYPE[:HOST]`` (:func:`app.mocap.source.parse_spec`); ``motioncapture`` (the
``[mocap]`` extra) is imported here only, for a system's type, never for a replay.
"""

from __future__ import annotations

import json
import sys
import time


def _emit(obj) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def run_system(kind: str, host: str | None) -> int:
    """Stream a motion-capture system through ``motioncapture`` until stdout closes."""
    from app.mocap.source import pose_in_earth_frame, system_config
    try:
        import motioncapture
    except ImportError:
        _emit({"error": "the motioncapture package is not installed: pip install "
                        "'rada-console[mocap]'"})
        return 1
    cfg = system_config(kind, host)
    try:
        mc = motioncapture.connect(kind, cfg)
    except Exception as e:  # noqa: BLE001 - the library raises RuntimeError and others
        _emit({"error": f"{kind}: {' '.join(str(e).split()) or type(e).__name__}"})
        return 1
    _emit({"connected": f"{kind}" + (f" at {host}" if host and kind != "mock" else "")})
    while True:
        mc.waitForNextFrame()
        bodies = {}
        for name, body in mc.rigidBodies.items():
            q = body.rotation
            bodies[str(name)] = pose_in_earth_frame(body.position, (q.w, q.x, q.y, q.z))
        _emit({"bodies": bodies})


def run_replay(path: str, speed: float = 1.0) -> int:
    """Stream recorded poses at their recorded pace (:func:`app.mocap.source.read_replay`)."""
    from app.mocap.source import read_replay
    try:
        frames = read_replay(path)
    except ValueError as e:
        _emit({"error": str(e)})
        return 1
    _emit({"connected": f"replay of {path} ({len(frames)} frames)"})
    t0 = time.monotonic()
    first = frames[0][0] if frames else 0.0
    for t, bodies in frames:
        delay = t0 + (t - first) / speed - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        _emit({"bodies": bodies})
    _emit({"end": f"replay of {path} finished"})
    return 0


def main(argv: list[str]) -> int:
    import signal

    from app import runtime
    runtime.setup()
    from app.mocap.source import parse_spec
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the console's: its parent ends us
    try:
        kind, host = parse_spec(argv[0] if argv else "")
    except ValueError as e:
        _emit({"error": str(e)})
        return 1
    try:
        if kind == "replay":
            return run_replay(host)
        return run_system(kind, host)
    except BrokenPipeError:  # the parent stopped reading: it is gone or stopping us
        return 0
    except KeyboardInterrupt:
        return 0
    except Exception as e:  # noqa: BLE001 - said in one line, not a traceback nobody reads
        _emit({"error": f"the motion-capture client failed: {type(e).__name__}: {e}"})
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
