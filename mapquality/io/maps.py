"""``read_map`` / ``write_map``: pick the reader or writer by file extension (case-insensitive)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from mapquality.errors import MapFormatError
from mapquality.io.e57 import read_e57
from mapquality.io.las import read_las, write_las
from mapquality.io.npz import read_npz, write_npz
from mapquality.io.pcd import read_pcd, write_pcd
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
_WRITERS: dict[str, Callable[[Path, PointMap], None]] = {".ply": write_ply, ".pcd": write_pcd, ".npz": write_npz,
                                                          ".las": write_las, ".laz": write_las}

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
    units: str = "auto",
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
        units: the unit of the file's coordinates, one of :data:`LENGTH_UNITS` (``m``, ``ft``,
            ``us-ft``), or ``auto``: the unit the file's coordinate system declares (a LAS
            GeoKey or WKT in feet), else metres. A map not in metres is converted to metres
            (``points_xyz``; ``unit_m`` records the factor, ``metadata["unit_source"]`` whether
            the file or the caller said so) and written back in its own unit.

    Returns:
        The map: ``points_xyz`` (N, 3) float64 local, ``origin_xyz``, ``times_s`` (N,) float64 s or
        None, every other per-point property in ``fields`` with its file dtype; ``time_field``,
        ``time_unit`` and ``metadata["format"]`` record what was found. Points with a non-finite
        coordinate or time are dropped with a :class:`~mapquality.io.assemble.DroppedPointsWarning`
        and kept aside (``dropped``), so that :func:`write_map` writes every row of the file back.

    Raises:
        MapFormatError: a missing file, a folder, an unknown extension, or a file that is not of its
            format (truncated, garbage, wrong magic, a header that disagrees with the data).
        EmptyMapError: no points, or none finite.
    """
    p = Path(path)
    check_units(units)
    if time_unit not in ("auto", *UNIT_SCALE):
        raise MapFormatError(f"time unit must be auto, s, ms, us or ns; found '{time_unit}'")
    ext = p.suffix.lower()
    from mapquality.io.rosbag import is_bag

    if is_bag(p):
        raise MapFormatError(
            f"{p} is a ROS recording, not a map: put its clouds together first with "
            f"'mapquality assemble {p} --trajectory-topic TOPIC -o map.ply' ('mapquality info {p}' lists its topics)")
    if ext not in _READERS:
        raise MapFormatError(
            f"{p}: unknown map format '{p.suffix or '(no extension)'}'; expected one of "
            f"{', '.join(READ_EXTENSIONS)}"
        )
    if not p.exists():
        raise MapFormatError(f"map file not found: {p}")
    if p.is_dir():
        raise MapFormatError(f"map path is a folder, expected a file: {p}")
    _check_read_fits(p, ext)
    try:
        pmap = _READERS[ext](p, time_field=time_field, time_unit=time_unit, shift_origin=shift_origin)
    except PermissionError as exc:
        raise MapFormatError(f"{p}: cannot read the file ({exc.strerror})") from None
    except MemoryError:
        raise MapFormatError(f"{p}: the file's header asks for more memory than there is") from None
    return in_metres(pmap, units)


def _check_read_fits(p: Path, ext: str) -> None:
    """Refuse, from its header, a map file whose reading alone would not fit in the free memory
    (rather than be killed part way); formats without a cheap header count are not checked."""
    from mapquality.io import las, pcd, ply
    from mapquality.memory import available_memory_bytes, format_bytes

    sizers = {".ply": ply.read_size, ".pcd": pcd.read_size, ".las": las.read_size, ".laz": las.read_size}
    if ext not in sizers:
        return
    found = sizers[ext](p)
    avail = available_memory_bytes() if found is not None else None
    if found is None or avail is None or found[1] <= avail:
        return
    n, need = found
    raise MapFormatError(
        f"{p}: its {n:,} points need about {format_bytes(need)} to read and {format_bytes(avail)} is free: "
        "split it into parts first (PDAL's 'pdal tile', LAStools' 'lastile') and classify each "
        "part, or read it on a machine with more memory")


#: Coordinate units ``read_map`` converts from: name, (metres per unit, what a message calls it).
LENGTH_UNITS: dict[str, tuple[float, str]] = {
    "m": (1.0, "metre"),
    "ft": (0.3048, "foot"),
    "us-ft": (1200.0 / 3937.0, "US survey foot"),
}


#: what ``units`` may be: ``auto`` (what the file declares, else metres) or a :data:`LENGTH_UNITS` key
UNITS_CHOICES: tuple[str, ...] = ("auto", *LENGTH_UNITS)


def check_units(units: str) -> str:
    """``units`` if it is one of :data:`UNITS_CHOICES`.

    Raises:
        MapFormatError: anything else, naming what is expected.
    """
    if units not in UNITS_CHOICES:
        raise MapFormatError(f"units must be {', '.join(UNITS_CHOICES)}; found {units!r}")
    return units


def unit_undeclared(pmap: PointMap) -> bool:
    """Whether ``pmap`` is a LAS/LAZ survey whose file declares no coordinate unit and that was
    read without ``units`` (so as metres): surveys in feet are common, and a LAS file need not
    say (``bench/realdata.py``'s sample_c)."""
    return (str(pmap.metadata.get("format", "")).startswith(("las", "laz"))
            and pmap.metadata.get("metres_per_unit") is None
            and pmap.metadata.get("unit_source") != "given")


def conversion_notice(pmap: PointMap) -> str | None:
    """The sentence telling the user that ``pmap`` was converted to metres, or None."""
    if pmap.unit_m == 1.0:
        return None
    name = pmap.metadata.get("coordinate_unit", f"{pmap.unit_m:g} m unit")
    said = "as its file says" if pmap.metadata.get("unit_source") == "file" else "as given"
    return (f"the map's coordinates are in {name} units ({said}): analysed in metres "
            f"(x {pmap.unit_m:.6g}) and written back in {name} units; distances reported are metres")


def dropped_notice(pmap: PointMap) -> str | None:
    """The sentence telling the user that rows of ``pmap``'s file were left out, or None."""
    d = pmap.dropped
    if d is None or d.index.shape[0] == 0:
        return None
    k = d.index.shape[0]
    stray = int(pmap.metadata.get("dropped_stray_time", 0))
    zero = int(pmap.metadata.get("dropped_at_origin", 0))
    have, were = ("has", "was") if k == 1 else ("have", "were")
    reasons = []
    if k - stray - zero:
        reasons.append("a non-finite coordinate or time" + (f" ({k - stray - zero:,})" if stray or zero else ""))
    if stray:
        from mapquality.io.times import STRAY_SPANS

        reasons.append(f"a time far outside the rest of the recording (more than {STRAY_SPANS:g} times its span away: "
                       "a lost or garbage stamp)" + (f" ({stray:,})" if len(reasons) or zero else ""))
    if zero:
        reasons.append("coordinates exactly (0, 0, 0) (a driver's placeholder for a beam without a return)"
                       + (f" ({zero:,})" if reasons else ""))
    why = reasons[0] if len(reasons) == 1 else ", ".join(reasons[:-1]) + ", or " + reasons[-1]
    return (f"{k:,} of the file's {d.n_file_rows:,} points {have} {why} and {were} "
            f"left out of the analysis; files written keep them in place (patch -1, pred 0)")


def time_resolution_notice(pmap: PointMap) -> str | None:
    """The sentence telling the user that ``pmap``'s time field was stored too coarsely to tell
    nearby times apart (a float32 clock far from its zero: epoch seconds in float32 resolve about
    two minutes), or None."""
    step = pmap.metadata.get("time_resolution_s")
    if not isinstance(step, (int, float)) or pmap.times_s is None:
        return None
    return (f"the map's time field '{pmap.time_field}' is stored in single precision and at its values resolves "
            f"only {step:.3g} s, so points built within that share one time; store times as double (float64) "
            "or from the recording's start")


def coordinate_resolution_notice(pmap: PointMap) -> str | None:
    """The sentence telling the user that ``pmap``'s file stored its coordinates too coarsely
    for the analysis (single precision far from the file's zero), or None."""
    step = pmap.metadata.get("coordinate_resolution_m")
    if not isinstance(step, (int, float)):
        return None
    return (f"the map's coordinates are stored in single precision (float32), which at their values resolves "
            f"only {100 * step:.3g} cm: every surface is a staircase of that step and the results are not "
            "reliable; store coordinates as double (float64) or relative to a local origin")


def reading_notices(pmap: PointMap) -> list[str]:
    """What every command tells the user about how ``pmap`` was read: rows left out
    (:func:`dropped_notice`), coordinates or a time field stored too coarsely
    (:func:`coordinate_resolution_notice`, :func:`time_resolution_notice`) and
    an E57 file's times that could not be put on one clock (``metadata["e57_time_note"]``)."""
    e57 = str(pmap.metadata.get("e57_time_note", ""))
    return [n for n in (coordinate_resolution_notice(pmap), dropped_notice(pmap), time_resolution_notice(pmap), e57)
            if n]


def in_metres(pmap: PointMap, units: str = "auto") -> PointMap:
    """``pmap`` with its coordinates in metres (see :func:`read_map`'s ``units``).

    The file's local coordinates are kept (``file_xyz``) so that writers give them back bit for
    bit; a trajectory read with the map is the caller's to convert (its positions are not used
    by the analysis, only its times).
    """
    if units == "auto":
        declared = pmap.metadata.get("metres_per_unit")
        if not isinstance(declared, (int, float)) or abs(float(declared) - 1.0) <= 1e-9:
            return pmap
        factor, name, source = float(declared), str(pmap.metadata.get("linear_unit", "unit")), "file"
    else:
        factor, name = LENGTH_UNITS[units]
        source = "given"
    if factor == pmap.unit_m:
        pmap.metadata.update(unit_source=source, coordinate_unit=name)
        return pmap
    if pmap.unit_m != 1.0:
        raise MapFormatError(f"{pmap.source}: the map is already converted from {pmap.unit_m:g} m units")
    file_xyz = pmap.points_xyz
    meta = dict(pmap.metadata, unit_source=source, coordinate_unit=name)
    return PointMap(
        points_xyz=file_xyz * factor, times_s=pmap.times_s, fields=pmap.fields,
        origin_xyz=pmap.origin_xyz, source=pmap.source, time_field=pmap.time_field,
        time_unit=pmap.time_unit, trajectory=pmap.trajectory, metadata=meta,
        unit_m=factor, file_xyz=None if factor == 1.0 else file_xyz, dropped=pmap.dropped,
        time_raw=pmap.time_raw,
    )


def write_map(path: str | os.PathLike[str], pmap: PointMap) -> None:
    """Write a map by extension: ``.ply`` (binary, :func:`write_ply`), ``.pcd`` (binary,
    :func:`mapquality.io.pcd.write_pcd`), ``.npz`` (:func:`write_npz`) or ``.las`` / ``.laz``
    (:func:`mapquality.io.las.write_las`: a map read from LAS keeps its header).

    World coordinates (local + origin) are written, in the map's point order, atomically; the rows
    a reader dropped (a non-finite coordinate or time) are put back in their places, as the file
    had them, with the tool's fields of a point in no patch (:meth:`PointMap.file_rows`), so an
    output has the input's rows one for one.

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
