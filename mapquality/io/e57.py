"""E57 reading through pye57 (libE57Format): every scan, placed with its pose, as one map.

A terrestrial or mobile survey often comes as an E57 file of several scans, each in its own frame
with a pose (rotation quaternion + translation) into the file's common frame. All scans are read
with their poses applied (``x, y, z`` in the common frame, float64, the file's unit: metres by the
standard), one after the other; the fields are ``scan`` (int32, the scan's index in the file), and
``intensity`` (float32) and ``red, green, blue`` (uint8) where every scan has them. pye57 drops the
points a scan marks invalid and converts scans stored in spherical coordinates.

Time: when every scan records when it started (``acquisitionStart``, GPS seconds, not 0), each
point gets its scan's start as its time, in a field ``gps_time`` (seconds): the points of one
scan share one pose, and scans minutes apart that disagree are told from ones seconds apart, as
the two stages need. Per-point ``timeStamp`` values are not read (pye57 does not read them).
Without start times the map has no time (stage 1 only).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from mapquality.errors import MapFormatError
from mapquality.io.times import TimeUnitArg
from mapquality.pointmap import PointMap


def read_e57_columns(path: str | os.PathLike[str]) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, Any]]:
    """Decode an E57 file.

    Returns:
        ``(xyz, columns, metadata)``: (N, 3) float64 coordinates in the file's common frame, the
        fields by name (see the module docstring), and metadata (``format``, ``e57_scans``).

    Raises:
        MapFormatError: pye57 is missing, or the file is not a readable E57 file.
    """
    try:
        import pye57
    except ImportError:
        raise MapFormatError("reading E57 needs the pye57 package (pip install pye57)") from None
    src = str(path)
    xyz_parts: list[np.ndarray] = []
    scan_parts: list[np.ndarray] = []
    starts: list[float] = []
    extra: dict[str, list[np.ndarray]] = {"intensity": [], "red": [], "green": [], "blue": []}
    try:
        e57 = pye57.E57(src)
        try:
            n_scans = int(e57.scan_count)
            for k in range(n_scans):
                header = e57.get_header(k)
                fields = set(header.point_fields)
                data = e57.read_scan(k, intensity="intensity" in fields,
                                     colors={"colorRed", "colorGreen", "colorBlue"} <= fields,
                                     transform=True, ignore_missing_fields=True)
                # pye57 has dropped the points marked invalid and converted spherical coordinates
                xyz = np.column_stack([data["cartesianX"], data["cartesianY"], data["cartesianZ"]])
                xyz_parts.append(xyz.astype(np.float64))
                scan_parts.append(np.full(xyz.shape[0], k, dtype=np.int32))
                starts.append(_acquisition_start(header))
                for name, key, dtype in (("intensity", "intensity", np.float32), ("red", "colorRed", np.uint8),
                                         ("green", "colorGreen", np.uint8), ("blue", "colorBlue", np.uint8)):
                    if key in data:
                        extra[name].append(np.asarray(data[key]).astype(dtype))
        finally:
            e57.close()
    # libE57Format raises its own exception types (and RuntimeError) for anything unreadable
    except Exception as exc:  # noqa: BLE001
        raise MapFormatError(f"{src}: not a readable E57 file ({type(exc).__name__}: {exc})") from None
    if not xyz_parts:
        return np.zeros((0, 3)), {}, {"format": "e57", "e57_scans": 0}
    columns: dict[str, np.ndarray] = {"scan": np.concatenate(scan_parts)}
    for name, parts in extra.items():
        if len(parts) == len(xyz_parts):  # only a field every scan has
            columns[name] = np.concatenate(parts)
    t = np.asarray(starts)
    if np.all(np.isfinite(t) & (t > 0)):
        columns["gps_time"] = np.repeat(t, [p.shape[0] for p in xyz_parts])
    return np.concatenate(xyz_parts), columns, {"format": "e57", "e57_scans": len(xyz_parts)}


def _acquisition_start(header: Any) -> float:
    """A scan's ``acquisitionStart`` dateTimeValue (GPS seconds), NaN when it has none."""
    try:
        return float(header.acquisitionStart["dateTimeValue"].value())
    except Exception:  # noqa: BLE001  (absent or malformed: the scan has no start time)
        return float("nan")


def read_e57(
    path: str | os.PathLike[str],
    *,
    time_field: str | None = None,
    time_unit: TimeUnitArg = "auto",
    shift_origin: bool | None = None,
) -> PointMap:
    """Read an E57 map (see :func:`mapquality.io.read_map` for the arguments)."""
    from mapquality.io.assemble import assemble_map

    xyz, columns, meta = read_e57_columns(path)
    return assemble_map(
        columns, xyz=xyz, source=str(path), time_field=time_field, time_unit=time_unit,
        shift_origin=shift_origin, metadata=meta,
    )
