"""LAS / LAZ reading through laspy (LAZ via the lazrs backend).

``x, y, z`` are the scaled coordinates (float64, the file's unit: metres or feet); ``gps_time`` is the
time field (always seconds). Every other dimension - intensity, return_number, classification,
scan_angle, point_source_id, RGB/NIR, extra-byte dimensions (scaled ones as float64) - becomes a
field with laspy's numpy dtype; a multi-value extra dimension ``d`` of k values becomes ``d_0 ..``.
The raw integer ``X, Y, Z`` are not kept (they are ``x, y, z`` unscaled).
"""

from __future__ import annotations

import logging
import os
from typing import Any

import numpy as np

from mapquality.errors import MapFormatError
from mapquality.io.times import TimeUnitArg
from mapquality.pointmap import PointMap

logger = logging.getLogger(__name__)


def read_las_columns(path: str | os.PathLike[str]) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, Any]]:
    """Decode a LAS/LAZ file.

    Returns:
        ``(xyz, columns, metadata)``: (N, 3) float64 scaled world coordinates, the other dimensions
        by name, and metadata (``format``, LAS version, point format, scales, offsets, CRS if any).

    Raises:
        MapFormatError: the file is not LAS/LAZ, is truncated or corrupt, or LAZ support is missing.
    """
    import laspy

    src = str(path)
    try:
        las = laspy.read(src)
        xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)
        columns: dict[str, np.ndarray] = {}
        for name in las.point_format.dimension_names:
            if name in ("X", "Y", "Z"):
                continue
            arr = np.asarray(las[name])
            if arr.ndim == 1:
                columns[name] = arr
            else:
                for j in range(arr.shape[1]):
                    columns[f"{name}_{j}"] = arr[:, j]
    # laspy and lazrs raise assorted types (LaspyException, ValueError, OSError, struct.error,
    # lazrs.LazrsError ...) for corrupt input; all of them mean "not a readable LAS/LAZ".
    except Exception as exc:  # noqa: BLE001
        raise MapFormatError(f"{src}: not a readable LAS/LAZ file ({type(exc).__name__}: {exc})") from None
    hdr = las.header
    declared = int(hdr.point_count)
    if xyz.shape[0] != declared:
        raise MapFormatError(
            f"{src}: LAS header declares {declared} points but {xyz.shape[0]} were read (truncated?)"
        )
    meta: dict[str, Any] = {
        "format": f"las/{hdr.version}/pf{hdr.point_format.id}",
        "las_scales": [float(v) for v in hdr.scales],
        "las_offsets": [float(v) for v in hdr.offsets],
    }
    unit = linear_unit(hdr.vlrs)
    if unit is not None:
        meta["linear_unit"], meta["metres_per_unit"] = unit
    return xyz, columns, meta


#: EPSG linear unit codes of GeoTIFF's ProjLinearUnitsGeoKey (3076): name, metres per unit.
_EPSG_UNITS = {9001: ("metre", 1.0), 9002: ("foot", 0.3048), 9003: ("US survey foot", 1200.0 / 3937.0)}
_ANGULAR = ("degree", "radian", "grad", "second", "minute")


def linear_unit(vlrs: Any) -> tuple[str, float] | None:
    """The horizontal unit of a LAS file's coordinate system, ``(name, metres per unit)``: from
    the GeoKey directory's ProjLinearUnitsGeoKey (3076), else from the last length ``UNIT[...]``
    of the WKT; None when the file says neither."""
    import re

    wkt = ""
    for vlr in vlrs:
        keys = getattr(vlr, "geo_keys", None)
        if keys is not None:
            for k in keys:
                if int(k.id) == 3076 and int(k.tiff_tag_location) == 0 and int(k.value_offset) in _EPSG_UNITS:
                    return _EPSG_UNITS[int(k.value_offset)]
        text = getattr(vlr, "string", None)
        if isinstance(text, str):
            wkt += text
    found = [
        (name, float(factor))
        for name, factor in re.findall(r'UNIT\["([^"]+)"\s*,\s*([0-9.eE+-]+)', wkt)
        if not any(a in name.lower() for a in _ANGULAR)
    ]
    return found[-1] if found else None


def read_las(
    path: str | os.PathLike[str],
    *,
    time_field: str | None = None,
    time_unit: TimeUnitArg = "auto",
    shift_origin: bool | None = None,
) -> PointMap:
    """Read a LAS/LAZ map (see :func:`mapquality.io.read_map` for the arguments)."""
    from mapquality.io.assemble import assemble_map

    xyz, columns, meta = read_las_columns(path)
    return assemble_map(
        columns, xyz=xyz, source=str(path), time_field=time_field, time_unit=time_unit,
        shift_origin=shift_origin, metadata=meta,
    )
