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
    return xyz, columns, meta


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
