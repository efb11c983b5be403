"""E57 reading through pye57 (libE57Format): every scan, placed with its pose, as one map.

A terrestrial or mobile survey often comes as an E57 file of several scans, each in its own frame
with a pose (rotation quaternion + translation) into the file's common frame. All scans are read
with their poses applied (``x, y, z`` in the common frame, float64, the file's unit: metres by the
standard), one after the other; the fields are ``scan`` (int32, the scan's index in the file), and
``intensity`` (float32) and ``red, green, blue`` (uint8) where every scan has them. pye57 drops the
points a scan marks invalid and converts scans stored in spherical coordinates.

Time (seconds, as the standard fixes), in a field ``gps_time`` when on the scans' GPS clock, else
``timestamp``:

* a scan with a per-point ``timeStamp`` (a mobile mapper's or SLAM system's export: the whole map
  as one scan, each point with the instant it was measured) gives each point that time. The
  standard counts it from the scan's ``acquisitionStart``; a file whose time stamps are already on
  the start's clock (within a day of it: some writers store GPS time there) is taken as it is.
  Points marked ``isTimeStampInvalid`` have no time and are left out like other unusable rows.
  pye57 reads no ``timeStamp``: it is read here through its libE57Format bindings, with the same
  invalid-point mask pye57 applies to the coordinates;
* a scan without one gets its start as every point's time: the points of one static scan share
  one pose, and scans minutes apart that disagree are told from ones seconds apart, as the two
  stages need.

Without start times, per-point time stamps are used as they are when they cannot be offsets that
each scan restarts (one scan, or scans whose time ranges do not overlap); otherwise, and when a
scan has neither, the map has no time (stage 1 only) and ``metadata["e57_time_note"]`` says why.
"""

from __future__ import annotations

import itertools
import os
from typing import Any

import numpy as np

from mapquality.errors import MapFormatError
from mapquality.io.times import TimeUnitArg, on_clock_of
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
    stamps: list[np.ndarray | None] = []  # per-point timeStamp of each scan (NaN = invalid)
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
                stamps.append(_time_stamps(e57, header) if "timeStamp" in fields else None)
                if stamps[-1] is not None and stamps[-1].shape[0] != xyz.shape[0]:
                    raise MapFormatError(f"{src}: scan {k} has {stamps[-1].shape[0]} time stamps for "
                                         f"{xyz.shape[0]} points")
                for name, key, dtype in (("intensity", "intensity", np.float32), ("red", "colorRed", np.uint8),
                                         ("green", "colorGreen", np.uint8), ("blue", "colorBlue", np.uint8)):
                    if key in data:
                        extra[name].append(np.asarray(data[key]).astype(dtype))
        finally:
            e57.close()
    except MapFormatError:
        raise
    # libE57Format raises its own exception types (and RuntimeError) for anything unreadable
    except Exception as exc:  # noqa: BLE001
        raise MapFormatError(f"{src}: not a readable E57 file ({type(exc).__name__}: {exc})") from None
    if not xyz_parts:
        return np.zeros((0, 3)), {}, {"format": "e57", "e57_scans": 0}
    columns: dict[str, np.ndarray] = {"scan": np.concatenate(scan_parts)}
    for name, parts in extra.items():
        if len(parts) == len(xyz_parts):  # only a field every scan has
            columns[name] = np.concatenate(parts)
    meta: dict[str, Any] = {"format": "e57", "e57_scans": len(xyz_parts)}
    name, times, note = scan_times(np.asarray(starts), stamps, [p.shape[0] for p in xyz_parts])
    if times is not None:
        columns[name] = times
    if note:
        meta["e57_time_note"] = note
    return np.concatenate(xyz_parts), columns, meta


def scan_times(
    starts: np.ndarray, stamps: list[np.ndarray | None], counts: list[int]
) -> tuple[str, np.ndarray | None, str]:
    """Every point's time from the scans' starts and per-point time stamps (module docstring).

    Args:
        starts: (S,) each scan's ``acquisitionStart`` in seconds, NaN or 0 where it has none.
        stamps: per scan, its points' ``timeStamp`` values (NaN where invalid), or None.
        counts: per scan, its number of points.

    Returns:
        ``(field name, times or None, note)``: the note says why a map with some time information
        gets none ("" otherwise).
    """
    has_start = np.isfinite(starts) & (starts > 0)
    if all(s is None for s in stamps):
        if has_start.all():
            return "gps_time", np.repeat(starts, counts), ""
        return "gps_time", None, ""  # no time information at all: nothing to explain
    if has_start.all():
        parts = []
        for start, stamp, n in zip(starts, stamps, counts):
            if stamp is None:
                parts.append(np.full(n, start))
            elif on_clock_of(stamp, start):
                parts.append(stamp)  # already on the start's clock
            else:
                parts.append(start + stamp)  # the standard: seconds since the scan's start
        return "gps_time", np.concatenate(parts), ""
    given = [s for s in stamps if s is not None]
    if len(given) < len(stamps):
        return "timestamp", None, ("E57: some scans have neither a start time nor per-point time "
                                   "stamps; read without time (stage 1 only)")
    ranges = sorted((float(np.nanmin(s)), float(np.nanmax(s))) for s in given if np.isfinite(s).any())
    if any(b[0] <= a[1] for a, b in itertools.pairwise(ranges)):
        return "timestamp", None, ("E57: the scans' per-point time stamps overlap and the scans have no "
                                   "start times, so their times cannot be put on one clock; read "
                                   "without time (stage 1 only)")
    return "timestamp", np.concatenate(given), ""


def _time_stamps(e57: Any, header: Any) -> np.ndarray:
    """A scan's per-point ``timeStamp`` (float64 seconds, NaN where ``isTimeStampInvalid``),
    for the points pye57's ``read_scan`` keeps (those its coordinate invalid state does not mark)."""
    from pye57 import libe57
    from pye57.e57 import COORDINATE_SYSTEMS

    n = int(header.point_count)
    system = header.get_coordinate_system(COORDINATE_SYSTEMS)
    state = "cartesianInvalidState" if system is COORDINATE_SYSTEMS.CARTESIAN else "sphericalInvalidState"
    arrays: dict[str, np.ndarray] = {"timeStamp": np.empty(n, np.float64)}
    for name in (state, "isTimeStampInvalid"):
        if name in header.point_fields:
            arrays[name] = np.empty(n, np.int8)
    buffers = libe57.VectorSourceDestBuffer()
    for name, arr in arrays.items():
        buffers.append(libe57.SourceDestBuffer(e57.image_file, name, arr, n, True, True))
    header.points.reader(buffers).read()
    t = arrays["timeStamp"]
    if "isTimeStampInvalid" in arrays:
        t[arrays["isTimeStampInvalid"] != 0] = np.nan
    if state in arrays:
        t = t[arrays[state] == 0]
    return t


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
    if time_unit == "auto" and time_field is None:
        time_unit = "s"  # the standard's unit for both the start times and the time stamps
    return assemble_map(
        columns, xyz=xyz, source=str(path), time_field=time_field, time_unit=time_unit,
        shift_origin=shift_origin, metadata=meta,
    )
