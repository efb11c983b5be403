"""From a reader's raw per-point columns to a :class:`~mapquality.pointmap.PointMap`.

Every reader returns its columns by name; this module does what is common to all formats: pick the
time field and its unit (:mod:`mapquality.io.times`), drop non-finite points with a warning (kept
aside for the writers, :class:`~mapquality.pointmap.DroppedRows`), and shift
large coordinates to a local origin.

Origin rule: with ``shift_origin=None`` a map is shifted when any |coordinate| exceeds
:data:`SHIFT_THRESHOLD_M`. Per axis the origin is the first of (the bounding-box centre rounded to a
whole metre; the floor of the minimum, or the ceiling of the maximum when all values are negative; 0)
for which ``(world - origin) + origin == world`` holds *exactly* for every point of that axis, so that
a writer adding the origin back reproduces every float64 coordinate bit for bit.
"""

from __future__ import annotations

import logging
import warnings
from typing import Any

import numpy as np

from mapquality.errors import EmptyMapError, MapFormatError
from mapquality.io.times import (
    UNIT_SCALE,
    TimeUnitArg,
    detect_time_unit,
    find_time_field,
    from_seconds,
    stray_times,
    to_seconds,
)
from mapquality.pointmap import DroppedRows, PointMap

logger = logging.getLogger(__name__)

#: Coordinates larger than this (metres, or the file's unit) trigger the automatic origin shift.
SHIFT_THRESHOLD_M = 1.0e4


#: A time field whose stored precision is coarser than this (seconds) is reported: at 1 ms a
#: spinning lidar's points of one spot are still told from a revolution later.
TIME_RESOLUTION_S = 1e-3


class DroppedPointsWarning(UserWarning):
    """Points with a non-finite coordinate or time were dropped while reading a map."""


def choose_origin(world_xyz: np.ndarray) -> np.ndarray:
    """A whole-number origin per axis that makes the local/world round trip exact.

    Args:
        world_xyz: (N, 3) float64 finite world coordinates.

    Returns:
        (3,) float64 origin (whole numbers), see the module docstring.
    """
    origin = np.zeros(3)
    lo = world_xyz.min(axis=0)
    hi = world_xyz.max(axis=0)
    for axis in range(3):
        col = world_xyz[:, axis]
        candidates = [np.round(0.5 * (lo[axis] + hi[axis]))]
        if lo[axis] >= 0:
            candidates.append(np.floor(lo[axis]))
        elif hi[axis] <= 0:
            candidates.append(np.ceil(hi[axis]))
        for cand in candidates:
            if cand == 0:
                break
            if np.array_equal((col - cand) + cand, col):
                origin[axis] = cand
                break
    return origin


def _native(a: np.ndarray) -> np.ndarray:
    """A contiguous copy (or view) in native byte order; bools and numbers keep their kind."""
    a = np.asarray(a)
    if not a.dtype.isnative:
        a = a.astype(a.dtype.newbyteorder("="))
    return np.ascontiguousarray(a)


#: A file's coordinates stored in steps coarser than this (m; single precision beyond 131 km
#: from its zero) are reported (``metadata["coordinate_resolution_m"]``).
COORDINATE_RESOLUTION_M = 0.01


def assemble_map(
    columns: dict[str, np.ndarray],
    *,
    source: str,
    time_field: str | None = None,
    time_unit: TimeUnitArg = "auto",
    shift_origin: bool | None = None,
    metadata: dict[str, Any] | None = None,
    xyz: np.ndarray | None = None,
) -> PointMap:
    """Build a PointMap from per-point columns.

    Args:
        columns: per-point arrays by name, all of length N; must hold ``x``, ``y``, ``z``
            (case-insensitive) unless ``xyz`` is given. Any other column becomes a field, except the
            time field.
        source: where the columns came from (a path), for messages and ``PointMap.source``.
        time_field: name of the time column; None = detect (:func:`~mapquality.io.times.find_time_field`).
        time_unit: unit of the time column; ``"auto"`` = detect.
        shift_origin: True / False forces the origin shift on / off; None = shift when any
            |coordinate| > :data:`SHIFT_THRESHOLD_M`.
        metadata: reader notes to store on the map.
        xyz: (N, 3) world coordinates when the reader has them as one array (NPZ, LAS).

    Returns:
        The map, with non-finite points dropped and ``origin_xyz`` set.

    Raises:
        MapFormatError: no x, y, z; ragged columns; an unknown ``time_unit``.
        EmptyMapError: no points, or none with finite coordinates and time.
    """
    meta: dict[str, Any] = dict(metadata or {})
    names = list(columns)
    lower = {n.lower(): n for n in reversed(names)}
    if xyz is None:
        missing = [c for c in ("x", "y", "z") if c not in lower]
        if missing:
            raise MapFormatError(
                f"{source}: expected x, y, z point fields, found: {', '.join(names) or 'none'}"
            )
        xyz_names = [lower["x"], lower["y"], lower["z"]]
        xyz_dtypes = [np.asarray(columns[n]).dtype for n in xyz_names]
        world = np.column_stack([np.asarray(columns[n], dtype=np.float64) for n in xyz_names])
    else:
        xyz_names = []
        xyz_dtypes = [np.asarray(xyz).dtype]
        world = np.asarray(xyz, dtype=np.float64)
        if world.ndim != 2 or world.shape[1] != 3:
            raise MapFormatError(f"{source}: expected (N, 3) coordinates, found shape {world.shape}")
    n = world.shape[0]
    for name in names:
        if np.asarray(columns[name]).shape[:1] != (n,):
            raise MapFormatError(
                f"{source}: field '{name}' has {np.asarray(columns[name]).shape[:1]} values for {n} points"
            )
    if n == 0:
        raise EmptyMapError(f"{source}: map is empty (0 points)")

    # ---- time
    tname = find_time_field([c for c in names if c not in xyz_names], time_field)
    times_s = None
    time_raw = None
    unit: str | None = None
    if tname is not None:
        raw = np.asarray(columns[tname])
        if raw.ndim != 1 or raw.dtype.kind not in "iuf":
            raise MapFormatError(
                f"{source}: time field '{tname}' must be one number per point, found dtype "
                f"{raw.dtype} shape {raw.shape}"
            )
        if time_unit == "auto":
            unit, reason = detect_time_unit(tname, raw)
        elif time_unit in UNIT_SCALE:
            unit, reason = time_unit, "given"
        else:
            raise MapFormatError(f"time unit must be auto, s, ms, us or ns; found '{time_unit}'")
        times_s = to_seconds(raw, unit)
        meta["time_unit_reason"] = reason
        meta["time_dtype"] = raw.dtype.newbyteorder("=").str  # written back as the file had it
        exact = raw.dtype == np.float64 and unit == "s"  # seconds in double are the values themselves
        if not exact and not np.array_equal(from_seconds(times_s, unit, raw.dtype), raw,
                                            equal_nan=raw.dtype.kind == "f"):
            time_raw = raw.astype(raw.dtype.newbyteorder("="), copy=False)  # ns ticks seconds cannot give back
        if raw.dtype.kind == "f" and raw.dtype.itemsize < 8:
            # a float32 clock far from its zero (epoch seconds) cannot tell nearby times apart
            finite = raw[np.isfinite(raw)]
            if finite.size:
                step = float(np.spacing(np.abs(finite).max().astype(raw.dtype))) * UNIT_SCALE[unit]
                if step > TIME_RESOLUTION_S:
                    meta["time_resolution_s"] = step
        logger.info("%s: time field '%s' in %s (%s)", source, tname, unit, reason)

    # ---- coordinates stored too coarsely: float32 far from its zero (UTM eastings and northings
    # in single precision resolve 0.25-0.5 m) makes every surface a staircase of that step
    if n and any(dt.kind == "f" and dt.itemsize < 8 for dt in xyz_dtypes):
        big = world[np.isfinite(world).all(axis=1)]
        if big.size:
            step = float(np.spacing(np.float32(np.abs(big).max())))
            if step > COORDINATE_RESOLUTION_M:
                meta["coordinate_resolution_m"] = step

    # ---- non-finite points
    finite = np.isfinite(world[:, 0]) & np.isfinite(world[:, 1]) & np.isfinite(world[:, 2])
    if times_s is not None:
        finite &= np.isfinite(times_s)
        stray = stray_times(times_s)  # a lost or garbage stamp: no time of this recording
        n_stray = int(np.count_nonzero(stray & finite))
        if n_stray:
            finite &= ~stray
            meta["dropped_stray_time"] = n_stray
    # ---- no-return placeholders: many drivers write a beam without a return as (0, 0, 0) (the
    # fast_gicp Velodyne scans hold 5,032 and 5,107 of them, 7%); no surface lies at the sensor,
    # and a point exactly there twice is none of a map (a file of nothing else is left as it is:
    # there are no points among them to be placeholders of)
    at_origin = finite & (world[:, 0] == 0.0) & (world[:, 1] == 0.0) & (world[:, 2] == 0.0)
    n_origin = int(np.count_nonzero(at_origin))
    if 2 <= n_origin < int(np.count_nonzero(finite)):
        finite &= ~at_origin
        meta["dropped_at_origin"] = n_origin
    n_bad = int(n - np.count_nonzero(finite))
    if n_bad == n:
        raise EmptyMapError(f"{source}: all {n} points have a non-finite coordinate or time")
    fields = {
        name: _native(columns[name]) for name in names if name not in xyz_names and name != tname
    }
    dropped = None
    if n_bad:
        msg = (f"{source}: dropped {n_bad} of {n} points with a non-finite coordinate or time, a stray time, "
               "or at (0, 0, 0)")
        warnings.warn(msg, DroppedPointsWarning, stacklevel=3)
        bad = ~finite
        dropped = DroppedRows(
            index=np.flatnonzero(bad), n_file_rows=n, world_xyz=world[bad],
            times_s=None if times_s is None else times_s[bad],
            fields={k: v[bad] for k, v in fields.items()},
            time_raw=None if time_raw is None else time_raw[bad],
        )
        world = world[finite]
        times_s = None if times_s is None else times_s[finite]
        time_raw = None if time_raw is None else time_raw[finite]
        fields = {k: v[finite] for k, v in fields.items()}
        meta["dropped_non_finite"] = n_bad

    # ---- origin
    if shift_origin is None:
        shift = bool(max(-world.min(), world.max()) > SHIFT_THRESHOLD_M)  # max |x|, no copy
    else:
        shift = bool(shift_origin)
    origin = choose_origin(world) if shift else np.zeros(3)
    local = world - origin if origin.any() else world

    return PointMap(
        points_xyz=local,
        times_s=times_s,
        fields=fields,
        origin_xyz=origin,
        source=source,
        time_field=tname,
        time_unit=unit,
        metadata=meta,
        dropped=dropped,
        time_raw=time_raw,
    )
