"""``read_map`` / ``write_map``: pick the reader or writer by file extension (case-insensitive)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from mapquality.errors import MapFormatError
from mapquality.io.e57 import read_e57
from mapquality.io.las import read_las
from mapquality.io.npz import read_npz, write_npz
from mapquality.io.pcd import read_pcd
from mapquality.io.ply import read_ply, write_ply
from mapquality.io.times import UNIT_SCALE, TimeUnitArg
from mapquality.pointmap import PointMap

_READERS: dict[str, Callable[..., PointMap]] = {
    ".ply": read_ply,
    ".pcd": read_pcd,
    ".las": read_las,
    ".laz": read_las,
    ".npz": read_npz,
    ".e57": read_e57,
}
_WRITERS: dict[str, Callable[[Path, PointMap], None]] = {".ply": write_ply, ".npz": write_npz}

#: Extensions :func:`read_map` understands.
READ_EXTENSIONS: tuple[str, ...] = tuple(_READERS)
#: Extensions :func:`write_map` understands.
WRITE_EXTENSIONS: tuple[str, ...] = tuple(_WRITERS)


def read_map(
    path: str | os.PathLike[str],
    *,
    time_field: str | None = None,
    time_unit: TimeUnitArg = "auto",
    shift_origin: bool | None = None,
) -> PointMap:
    """Read a point-cloud map (PLY, PCD, LAS, LAZ, NPZ or E57, by extension).

    Args:
        path: the map file.
        time_field: name of the per-point time field; None = the first of
            :data:`~mapquality.io.times.TIME_FIELD_CANDIDATES` present (case-insensitive).
        time_unit: unit of the time field; ``auto`` = from its name, else from its values
            (:mod:`mapquality.io.times`). Times are converted to float64 seconds.
        shift_origin: shift coordinates to a whole-number local origin: True / False, or None to
            shift when any |coordinate| > 1e4 (:mod:`mapquality.io.assemble`).

    Returns:
        The map: ``points_xyz`` (N, 3) float64 local, ``origin_xyz``, ``times_s`` (N,) float64 s or
        None, every other per-point property in ``fields`` with its file dtype; ``time_field``,
        ``time_unit`` and ``metadata["format"]`` record what was found. Points with a non-finite
        coordinate or time are dropped with a :class:`~mapquality.io.assemble.DroppedPointsWarning`.

    Raises:
        MapFormatError: a missing file, a folder, an unknown extension, or a file that is not of its
            format (truncated, garbage, wrong magic, a header that disagrees with the data).
        EmptyMapError: no points, or none finite.
    """
    p = Path(path)
    if time_unit not in ("auto", *UNIT_SCALE):
        raise MapFormatError(f"time unit must be auto, s, ms, us or ns; found '{time_unit}'")
    ext = p.suffix.lower()
    if ext not in _READERS:
        raise MapFormatError(
            f"{p}: unknown map format '{p.suffix or '(no extension)'}'; expected one of "
            f"{', '.join(READ_EXTENSIONS)}"
        )
    if not p.exists():
        raise MapFormatError(f"map file not found: {p}")
    if p.is_dir():
        raise MapFormatError(f"map path is a folder, expected a file: {p}")
    try:
        return _READERS[ext](p, time_field=time_field, time_unit=time_unit, shift_origin=shift_origin)
    except PermissionError as exc:
        raise MapFormatError(f"{p}: cannot read the file ({exc.strerror})") from None
    except MemoryError:
        raise MapFormatError(f"{p}: the file's header asks for more memory than there is") from None


def write_map(path: str | os.PathLike[str], pmap: PointMap) -> None:
    """Write a map by extension: ``.ply`` (binary, :func:`write_ply`) or ``.npz`` (:func:`write_npz`).

    World coordinates (local + origin) are written, in the map's point order, atomically.

    Raises:
        MapFormatError: an unknown extension, a missing destination folder, an unwritable field.
    """
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in _WRITERS:
        raise MapFormatError(
            f"{p}: cannot write '{p.suffix or '(no extension)'}' maps; expected one of {', '.join(WRITE_EXTENSIONS)}"
        )
    _WRITERS[ext](p, pmap)
