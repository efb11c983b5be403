"""LAS / LAZ reading through laspy (LAZ via the lazrs backend).

``x, y, z`` are the scaled coordinates (float64, the file's unit: metres or feet); ``gps_time`` is the
time field (always seconds). Every other dimension - intensity, return_number, classification,
scan_angle, point_source_id, RGB/NIR, extra-byte dimensions (scaled ones as float64) - becomes a
field with laspy's numpy dtype; a multi-value extra dimension ``d`` of k values becomes ``d_0 ..``.
The raw integer ``X, Y, Z`` are not kept (they are ``x, y, z`` unscaled).
"""

from __future__ import annotations

import copy
import logging
import os
from pathlib import Path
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


def read_size(path: str | os.PathLike[str]) -> tuple[int, int] | None:
    """``(points, bytes)`` reading the LAS / LAZ file takes, from its header: the file's bytes,
    its point records decompressed, a copy of each dimension and x, y, z and time in float64;
    None when laspy cannot read the header (the reader then says why)."""
    try:
        import laspy

        with laspy.open(str(path)) as f:
            n, row = int(f.header.point_count), int(f.header.point_format.size)
            compressed = bool(f.header.are_points_compressed)
    except Exception:  # noqa: BLE001  (laspy's own errors: the reader reports them)
        return None
    size = Path(path).stat().st_size
    if not compressed and size < n * row:
        return None  # fewer bytes than the header's points: a truncated file, which the reader says
    return n, size + n * (2 * row + 32)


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


#: Extra-byte dimension types LAS allows (LAS 1.4 R15, table 24), by numpy dtype.
_EXTRA_TYPES = ("u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8", "f4", "f8")


def _source_header(pmap: PointMap) -> Any:
    """The header of the LAS/LAZ file ``pmap`` was read from, when it is still there with as many
    rows (so its coordinate system, scales, offsets, point format and VLRs carry over), else None."""
    import laspy

    src = Path(pmap.source) if pmap.source else None
    if not str(pmap.metadata.get("format", "")).startswith("las/") or src is None or not src.is_file():
        return None
    try:
        with laspy.open(str(src)) as reader:
            header = copy.deepcopy(reader.header)
    except Exception:  # noqa: BLE001  (changed or unreadable since: write a header of our own)
        return None
    rows = pmap.n_points + (0 if pmap.dropped is None else int(pmap.dropped.index.shape[0]))
    return header if int(header.point_count) == rows else None


def _new_header(world: np.ndarray, has_time: bool, fields: dict[str, np.ndarray]) -> Any:
    """A header for a map that did not come from LAS: LAS 1.4 point format 6 (7 with colour) when
    the map has time, else LAS 1.2 format 0 (2 with colour); millimetre scales in the file's unit,
    offsets at the floor of the coordinates."""
    import laspy

    rgb = all(c in fields for c in ("red", "green", "blue"))
    if has_time:
        header = laspy.LasHeader(version="1.4", point_format=7 if rgb else 6)
    else:
        header = laspy.LasHeader(version="1.2", point_format=2 if rgb else 0)
    finite = world[np.isfinite(world).all(axis=1)]
    header.offsets = np.floor(finite.min(axis=0)) if finite.size else np.zeros(3)
    header.scales = np.full(3, 0.001)
    return header


def write_las(path: str | os.PathLike[str], pmap: PointMap) -> None:
    """Write a map as LAS, or LAZ for a ``.laz`` path, atomically, in the map's point order.

    A map read from a LAS/LAZ file that is still there keeps that file's header: its coordinate
    system and other VLRs, scales, offsets and point format, so every dimension it had is written
    back as it was (coordinates to the same integers). Any other map gets a header of its own
    (:func:`_new_header`). The fields a point format has by name (``intensity``,
    ``classification``, ``gps_time`` ...) fill those dimensions when their values fit the
    dimension's type; the time goes to the dimension it was read from, else ``gps_time`` (seconds),
    else an extra dimension ``time``; every other field -- ``patch``, ``pred``, ``confidence``,
    ``label`` -- becomes an extra-bytes dimension (multi-value fields ``d_0 .. d_k`` of a file's
    array dimension ``d`` go back into it).

    Raises:
        MapFormatError: a non-finite coordinate (LAS stores integers), a coordinate out of the
            header's integer range, a field name longer than LAS's 32 bytes or of a type LAS
            cannot hold, an unwritable destination.
    """
    import laspy

    from mapquality.io.atomic import atomic_write
    from mapquality.io.times import UNIT_SCALE
    from mapquality.pointmap import design_dtype, holds_exactly

    p = Path(path)
    world, times, fields = pmap.file_rows()
    if not np.isfinite(world).all():
        bad = int((~np.isfinite(world).all(axis=1)).sum())
        raise MapFormatError(f"cannot write {p}: {bad} rows have a non-finite coordinate; LAS stores integer "
                             "coordinates (write .ply or .npz to keep them)")
    header = _source_header(pmap)
    if header is None:
        header = _new_header(world, times is not None, fields)
        # 8-bit colour (PLY's usual) into LAS's 16-bit colour range
        fields = {k: (v.astype(np.uint16) * 257 if k in ("red", "green", "blue") and v.dtype == np.uint8 else v)
                  for k, v in fields.items()}
    dims = {d.name: d for d in header.point_format.dimensions}
    time_dim = None
    if times is not None:
        time_dim = pmap.time_field if pmap.time_field in dims else "gps_time" if "gps_time" in dims else "time"
    columns: dict[str, np.ndarray] = {}
    for name, arr in fields.items():
        a = design_dtype(name, arr)
        if a.dtype.kind == "b":
            a = a.astype("u1")
        if a.ndim == 2:
            for j in range(a.shape[1]):
                columns[f"{name}_{j}"] = a[:, j]
        else:
            columns[name] = a
    if time_dim is not None:
        assert times is not None
        unit = pmap.time_unit if time_dim == pmap.time_field and pmap.time_unit in UNIT_SCALE else "s"
        columns[time_dim] = np.asarray(times, dtype=np.float64) * UNIT_SCALE[unit]
    # a file's array dimension d comes back from its d_0 .. d_k fields
    arrays: dict[str, np.ndarray] = {}
    for name, dim in dims.items():
        k = int(getattr(dim, "num_elements", 1) or 1)
        parts = [f"{name}_{j}" for j in range(k)]
        if k > 1 and all(q in columns for q in parts):
            arrays[name] = np.column_stack([columns.pop(q) for q in parts])
    standard: dict[str, np.ndarray] = {}
    extra: dict[str, np.ndarray] = {}
    for name, a in columns.items():
        dim = dims.get(name)
        if name in ("X", "Y", "Z"):  # a field named like the raw integer coordinates: kept beside them
            dim, name = None, f"{name}_value"
        if dim is not None:
            want = np.dtype(dim.dtype) if getattr(dim, "dtype", None) is not None else None
            # a bit field (no dtype of its own) holds num_bits bits
            if holds_exactly(a, want) if want is not None else holds_exactly(a, "u1", bits=int(dim.num_bits)):
                standard[name] = a
                continue
            name = f"{name}_value"  # values the dimension cannot hold: kept beside it, as they are
        if a.dtype.kind == "f" and a.dtype.itemsize < 4:
            a = a.astype("f4")
        if a.dtype.str[1:] not in _EXTRA_TYPES:
            raise MapFormatError(f"cannot write {p}: field '{name}' has dtype {a.dtype}, which LAS cannot hold")
        if len(name.encode("utf-8")) > 32:
            raise MapFormatError(f"cannot write {p}: field name '{name}' is longer than LAS's 32 bytes")
        extra[name] = a
    try:
        new = [laspy.ExtraBytesParams(name=n, type=a.dtype) for n, a in extra.items() if n not in dims]
        if new:
            header.add_extra_dims(new)
        las = laspy.LasData(header)
        las.points = laspy.ScaleAwarePointRecord.zeros(world.shape[0], header=header)
        las.x, las.y, las.z = world[:, 0], world[:, 1], world[:, 2]
        for name, a in {**standard, **extra, **arrays}.items():
            las[name] = a
        with atomic_write(p) as fh:
            las.write(fh, do_compress=p.suffix.lower() == ".laz")
    except MapFormatError:
        raise
    except (OverflowError, ValueError) as exc:
        raise MapFormatError(f"cannot write {p}: {exc} (coordinates beyond the header's integer range?)") from None


