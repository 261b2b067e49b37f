"""Angles in degrees for ``rada review``, beside a recording that stays in SI units.

The recordings log angles in radians (``app.record.schema``: SI everywhere), and Rerun's
viewer draws a series as it was logged: no blueprint can scale one. A person reads a pitch of
1.06 deg, not 0.0185 rad, so ``rada review`` writes, in a temporary folder beside nothing of the
user's, a *companion* recording of the same application and recording id holding only the
angles again in degrees (``/deg/<src>/<name>``: roll, pitch and yaw of the robot, the
simulation, the references and motion capture), and a blueprint file (``.rbl``) whose angle
plots draw those; the viewer opens the recording, the companion and the blueprint together and
merges the first two into one recording. The recording on disk is never changed. A recording
opened without ``rada review`` shows its own default blueprint, in radians.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable, Sequence

import numpy as np

from app.record import schema
from app.record.schema import DEG, ROBOT_TIME, SIM_TIME, degree_paths

SCALARS = "Scalars:scalars"


def recording_ids(path: str) -> tuple[str, str]:
    """(application id, recording id) of the first recording in ``path``."""
    from rerun.chunk import RrdReader
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rec = RrdReader(path).recordings()[0]
    return rec.application_id, rec.recording_id


def _seconds_ns(col) -> np.ndarray:
    return col.cast("int64").to_numpy(zero_copy_only=False)


def send_degrees(rec, chunk, target: str) -> int:
    """Send the rows of ``chunk`` (an angle's scalars, in radians) to ``rec`` as ``target`` in
    degrees, on the chunk's timelines; returns the rows sent (0 for a chunk that is not a
    timed scalar series)."""
    import pyarrow.compute as pc
    import rerun as rr
    if chunk.is_static or SIM_TIME not in chunk.timeline_names:
        return 0
    rb = chunk.to_record_batch()
    if SCALARS not in rb.schema.names:
        return 0
    col = rb.column(SCALARS)
    if rb.num_rows == 0 or pc.max(pc.list_value_length(col)).as_py() != 1:
        return 0  # one value a row is what the schema logs
    values = np.degrees(pc.list_flatten(col).to_numpy(zero_copy_only=False).astype(float))
    indexes = [rr.TimeColumn(name, duration=_seconds_ns(rb.column(name))
                             .astype("timedelta64[ns]"))
               for name in (SIM_TIME, ROBOT_TIME) if name in chunk.timeline_names]
    rec.send_columns(target, indexes=indexes, columns=rr.Scalars.columns(scalars=values))
    return len(values)


def write_companion(files: Sequence[str], out: str,
                    progress: Callable[[str], None] | None = None) -> dict:
    """The companion of one run (its ``files``: a recording or a split set's parts) in
    ``out``: every angle series again in degrees under ``/deg``, with its style; returns
    ``{"mode": "sim" | "hardware", "series": n, "rows": n, "seconds": s}``.

    Raises
    ------
    ValueError
        A file that cannot be read again, ``out`` that cannot be written.
    """
    import rerun as rr
    from rerun.chunk import RrdReader

    t0 = time.perf_counter()
    app_id, rec_id = recording_ids(files[0])
    paths = degree_paths()
    rec = rr.RecordingStream(app_id, recording_id=rec_id)
    try:
        rec.save(os.fspath(out))
    except Exception as e:  # noqa: BLE001 - Rerun raises its own types; one line names the file
        raise ValueError(f"cannot write the degree series to {out}: {e}") from None
    mode, series, rows = "sim", set(), 0
    size = sum(os.path.getsize(f) for f in files)
    read = 0
    try:
        for f in files:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                for c in RrdReader(f).stream():
                    if c.entity_path.startswith("/real/"):
                        mode = "hardware"
                    target = paths.get(c.entity_path)
                    if target is None:
                        continue
                    n = send_degrees(rec, c, target)
                    if n:
                        series.add(target)
                        rows += n
            read += os.path.getsize(f)
            if progress is not None and size:
                progress(f"{100 * read / size:.0f} %")
        for source_path, target in paths.items():
            if target in series:
                rec.log(target, schema.degree_style(source_path), static=True)
        rec.flush()
    except ValueError:
        raise
    except Exception as e:  # noqa: BLE001 - rerun's assorted errors on a bad file
        raise ValueError(f"cannot read the angles of {files[0]}: "
                         f"{' '.join(str(e).split())}") from None
    finally:
        rec.disconnect()
    return {"mode": mode, "series": len(series), "rows": rows,
            "seconds": time.perf_counter() - t0, "application_id": app_id}


def write_blueprint(out: str, mode: str, application_id: str) -> None:
    """The review blueprint (:func:`app.record.schema.blueprint` with degrees) as a ``.rbl``
    the viewer activates for ``application_id``."""
    schema.blueprint(mode, degrees=True).save(application_id, os.fspath(out))


__all__ = ["DEG", "recording_ids", "send_degrees", "write_blueprint", "write_companion"]
