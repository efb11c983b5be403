"""PCD reading (PCL's format, v0.5-0.7): ``DATA ascii``, ``binary`` and ``binary_compressed``.

Header keys: ``FIELDS``, ``SIZE``, ``TYPE`` (I/U/F), ``COUNT`` (default 1), ``WIDTH``, ``HEIGHT``,
``POINTS`` (default WIDTH*HEIGHT; the two must agree), ``VIEWPOINT`` (ignored), ``DATA``. A field with
COUNT k > 1 becomes fields ``name_0 .. name_{k-1}``; padding fields named ``_`` are skipped. PCL's
packed colour (``rgb`` / ``rgba``, 4 bytes) is unpacked to uint8 ``red``, ``green``, ``blue``
(and ``alpha``).

``binary`` is row-major little-endian records; ``binary_compressed`` is two uint32 (compressed and
uncompressed size) followed by an LZF stream that decodes to the fields one after another
(column-major: all points' values of field 1, then of field 2, ...).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from mapquality.errors import MapFormatError
from mapquality.io.lzf import lzf_decompress
from mapquality.io.times import TimeUnitArg
from mapquality.pointmap import PointMap

_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_MAX_HEADER_LINES = 64


def _parse_header(data: bytes, src: str) -> tuple[dict[str, list[str]], int]:
    if not data:
        raise MapFormatError(f"{src}: file is empty, expected a PCD header")
    header: dict[str, list[str]] = {}
    pos = 0
    for _ in range(_MAX_HEADER_LINES):
        nl = data.find(b"\n", pos)
        if nl < 0:
            raise MapFormatError(f"{src}: PCD header has no DATA line (file truncated or not PCD)")
        raw = data[pos:nl]
        pos = nl + 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise MapFormatError(f"{src}: not a PCD file: header line is not ASCII text ({raw[:16]!r})") from None
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        key = tok[0].upper()
        if key not in _KEYS:
            raise MapFormatError(
                f"{src}: not a PCD file: expected a header key ({', '.join(_KEYS)}), found {tok[0]!r}"
            )
        header[key] = tok[1:]
        if key == "DATA":
            return header, pos
    raise MapFormatError(f"{src}: PCD header has no DATA line within {_MAX_HEADER_LINES} lines")


def _ints(header: dict[str, list[str]], key: str, src: str) -> list[int]:
    try:
        return [int(v) for v in header[key]]
    except ValueError:
        raise MapFormatError(f"{src}: PCD {key} must be integers, found {' '.join(header[key])!r}") from None


def read_size(path: str | os.PathLike[str]) -> tuple[int, int] | None:
    """``(points, bytes)`` reading the PCD file takes, from its header: the file's bytes, the
    decompressed data of ``binary_compressed``, and per point its columns (ascii: parsed as
    float64) and 16 more (x, y, z in float64, as :func:`mapquality.io.ply.read_size`); None when
    the header cannot be read."""
    p = Path(path)
    with open(p, "rb") as fh:
        head = fh.read(1 << 16)
    try:
        header, _ = _parse_header(head, str(p))
        sizes = _ints(header, "SIZE", str(p))
        counts = _ints(header, "COUNT", str(p)) if "COUNT" in header else [1] * len(sizes)
        n = (_ints(header, "POINTS", str(p))[0] if "POINTS" in header
             else _ints(header, "WIDTH", str(p))[0] * _ints(header, "HEIGHT", str(p))[0])
    except (MapFormatError, KeyError, IndexError):
        return None
    fmt = (header.get("DATA") or [""])[0].lower()
    row = sum((8 if fmt == "ascii" else s) * c for s, c in zip(sizes, counts))
    raw = n * sum(s * c for s, c in zip(sizes, counts)) if fmt == "binary_compressed" else 0
    size = p.stat().st_size
    if fmt == "binary" and size < n * row:
        return None  # fewer bytes than the header's points: a truncated file, which the reader says
    return n, size + raw + n * (row + 16)


def read_pcd_columns(path: str | os.PathLike[str]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Decode a PCD file into per-point columns.

    Returns:
        ``(columns, metadata)``: (N,) arrays by field name in file order (counts expanded, padding
        dropped, packed colour unpacked); metadata has ``format``.

    Raises:
        MapFormatError: not PCD, inconsistent header, POINTS != WIDTH*HEIGHT, data shorter than
            declared (trailing bytes are ignored), corrupt compression.
    """
    src = str(path)
    data = Path(path).read_bytes()
    header, offset = _parse_header(data, src)
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT"):
        if key not in header:
            raise MapFormatError(f"{src}: PCD header has no {key} line")
    names = header["FIELDS"]
    sizes = _ints(header, "SIZE", src)
    types = [t.upper() for t in header["TYPE"]]
    counts = _ints(header, "COUNT", src) if "COUNT" in header else [1] * len(names)
    if not (len(names) == len(sizes) == len(types) == len(counts)) or not names:
        raise MapFormatError(
            f"{src}: PCD FIELDS/SIZE/TYPE/COUNT must have one entry per field; found "
            f"{len(names)}/{len(sizes)}/{len(types)}/{len(counts)}"
        )
    width, height = _ints(header, "WIDTH", src)[0], _ints(header, "HEIGHT", src)[0]
    n = _ints(header, "POINTS", src)[0] if "POINTS" in header else width * height
    if n != width * height or n < 0:
        raise MapFormatError(f"{src}: PCD POINTS {n} does not match WIDTH*HEIGHT = {width}*{height}")
    fmt = (header["DATA"] or [""])[0].lower()
    codes = []
    for name, size, typ, cnt in zip(names, sizes, types, counts):
        if typ not in ("I", "U", "F") or size not in (1, 2, 4, 8) or (typ == "F" and size == 1) or cnt < 1:
            raise MapFormatError(
                f"{src}: PCD field '{name}' has TYPE {typ} SIZE {size} COUNT {cnt}; expected I/U/F of 1/2/4/8 bytes"
            )
        codes.append("<" + {"I": "i", "U": "u", "F": "f"}[typ] + str(size))
    uniq = [f"{nm}#{i}" if nm == "_" else nm for i, nm in enumerate(names)]
    if len(set(uniq)) != len(uniq):
        raise MapFormatError(f"{src}: PCD FIELDS repeats a name: {' '.join(names)}")
    dt = np.dtype([(u, c, (k,)) if k > 1 else (u, c) for u, c, k in zip(uniq, codes, counts)])

    if fmt == "ascii":
        body = data[offset:]
        try:
            values = np.fromstring(body.decode("ascii"), dtype=np.float64, sep=" ")
        except (UnicodeDecodeError, ValueError):
            raise MapFormatError(f"{src}: ascii PCD data holds something other than numbers") from None
        per_point = sum(counts)
        if values.size != n * per_point:
            raise MapFormatError(
                f"{src}: ascii PCD declares {n} points of {per_point} numbers; found {values.size} numbers"
            )
        values = values.reshape(n, per_point)
        cols_raw: dict[str, np.ndarray] = {}
        j = 0
        for u, c, k in zip(uniq, codes, counts):
            block = values[:, j : j + k]
            cols_raw[u] = (block[:, 0] if k == 1 else block).astype(c)
            j += k
    elif fmt == "binary":
        need = n * dt.itemsize
        have = len(data) - offset
        if have < need:
            raise MapFormatError(
                f"{src}: binary PCD declares {n} points ({need} bytes); found {have} bytes of data (truncated?)"
            )
        rec = np.frombuffer(data, dt, n, offset)
        cols_raw = {u: rec[u] for u in uniq}
    elif fmt == "binary_compressed":
        if len(data) - offset < 8:
            raise MapFormatError(f"{src}: compressed PCD is truncated before its size fields")
        csize, usize = (int(v) for v in np.frombuffer(data, "<u4", 2, offset))
        need = n * dt.itemsize
        if usize != need:
            raise MapFormatError(
                f"{src}: compressed PCD declares {n} points ({need} bytes) but its data decompresses to {usize} bytes"
            )
        if usize > 88 * csize + 32:  # an LZF token of 3 bytes expands to at most 264
            raise MapFormatError(
                f"{src}: compressed PCD claims {csize} bytes decompress to {usize}; LZF cannot expand that much"
            )
        payload = data[offset + 8 : offset + 8 + csize]
        if len(payload) < csize:
            raise MapFormatError(f"{src}: compressed PCD has {len(payload)} of {csize} compressed bytes (truncated?)")
        try:
            raw = lzf_decompress(payload, usize)
        except MapFormatError as exc:
            raise MapFormatError(f"{src}: compressed PCD: {exc}") from None
        cols_raw = {}
        pos = 0
        for u, c, k in zip(uniq, codes, counts):
            item = np.dtype(c).itemsize * k
            arr = np.frombuffer(raw, c, n * k, pos)
            cols_raw[u] = arr if k == 1 else arr.reshape(n, k)
            pos += item * n
    else:
        raise MapFormatError(f"{src}: PCD DATA must be ascii, binary or binary_compressed; found {fmt!r}")

    columns: dict[str, np.ndarray] = {}
    for u, c, k in zip(uniq, codes, counts):
        if u.startswith("_#"):
            continue
        col = cols_raw[u]
        if u.lower() in ("rgb", "rgba") and k == 1 and np.dtype(c).itemsize == 4:
            packed = np.ascontiguousarray(col).view("<u4")
            columns["red"] = ((packed >> 16) & 0xFF).astype(np.uint8)
            columns["green"] = ((packed >> 8) & 0xFF).astype(np.uint8)
            columns["blue"] = (packed & 0xFF).astype(np.uint8)
            if u.lower() == "rgba":
                columns["alpha"] = ((packed >> 24) & 0xFF).astype(np.uint8)
        elif k == 1:
            columns[u] = col
        else:
            for j in range(k):
                columns[f"{u}_{j}"] = col[:, j]
    return columns, {"format": f"pcd/{fmt}"}


def read_pcd(
    path: str | os.PathLike[str],
    *,
    time_field: str | None = None,
    time_unit: TimeUnitArg = "auto",
    shift_origin: bool | None = None,
) -> PointMap:
    """Read a PCD map (see :func:`mapquality.io.read_map` for the arguments)."""
    from mapquality.io.assemble import assemble_map

    columns, meta = read_pcd_columns(path)
    return assemble_map(
        columns, source=str(path), time_field=time_field, time_unit=time_unit,
        shift_origin=shift_origin, metadata=meta,
    )


_PCD_TYPES = {"f": "F", "i": "I", "u": "U"}


#: The largest change of a coordinate (file units) that writing it as float32 in a PCD may make:
#: a tenth of a millimetre, far below any scanner's noise.
FLOAT32_TOLERANCE = 1e-4


def write_pcd(path: str | os.PathLike[str], pmap: PointMap) -> None:
    """Write a map as binary PCD (v0.7), atomically, in the map's point order, for PCL and the
    tools around it.

    ``x, y, z`` are float32 -- what PCL's point types hold, and all Open3D's legacy reader can
    read (it returns zeros for float64 coordinates, without a word) -- when that keeps every
    coordinate within :data:`FLOAT32_TOLERANCE` (a map within about 1.6 km of its zero: a SLAM
    map, a map read from a float32 PCD or PLY), else float64, exact (a survey's large coordinates;
    ``open3d.t.io`` reads those);
    the time field keeps the file's own name, unit and type (``time`` in float64 seconds for a map
    made here); ``red, green, blue`` (uint8, with ``alpha``) are
    packed into PCL's ``rgb`` (``rgba``) as the reader unpacks them; every other field keeps its
    type (the tool's fields as DESIGN fixes them).

    Raises:
        MapFormatError: see :func:`mapquality.io.ply.ply_columns_for`; an unwritable destination.
    """
    from mapquality.io.atomic import atomic_write
    from mapquality.io.ply import ply_columns_for

    cols = dict(ply_columns_for(pmap))
    narrow = {axis: cols[axis].astype(np.float32) for axis in ("x", "y", "z")}
    err = max((float(np.nanmax(np.abs(narrow[a].astype(np.float64) - cols[a]), initial=0.0))
               for a in narrow), default=0.0)
    if err <= FLOAT32_TOLERANCE:  # one type for the three, as PCL's point types have
        cols.update(narrow)
    if all(k in cols and cols[k].dtype == np.uint8 for k in ("red", "green", "blue")):
        r, g, b = (cols.pop(k).astype(np.uint32) for k in ("red", "green", "blue"))
        packed = (r << 16) | (g << 8) | b
        if "alpha" in cols and cols["alpha"].dtype == np.uint8:
            cols["rgba"] = packed | (cols.pop("alpha").astype(np.uint32) << 24)
        else:
            cols["rgb"] = packed.view(np.float32)  # PCL's packed colour: the bits of a float
    names = list(cols)
    for n in names:
        if cols[n].dtype.kind not in _PCD_TYPES:
            raise MapFormatError(f"cannot write PCD: field '{n}' has dtype {cols[n].dtype}; expected numbers")
    rows = cols["x"].shape[0]
    header = "\n".join([
        "# .PCD v0.7 - Point Cloud Data file format (written by mapquality)",
        "VERSION 0.7",
        "FIELDS " + " ".join(names),
        "SIZE " + " ".join(str(cols[n].dtype.itemsize) for n in names),
        "TYPE " + " ".join(_PCD_TYPES[cols[n].dtype.kind] for n in names),
        "COUNT " + " ".join("1" for _ in names),
        f"WIDTH {rows}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {rows}",
        "DATA binary",
    ]) + "\n"
    dt = np.dtype([(n, "<" + cols[n].dtype.str[1:]) for n in names])
    rec = np.empty(rows, dt)
    for n in names:
        rec[n] = cols[n]
    with atomic_write(path) as fh:
        fh.write(header.encode("ascii"))
        fh.write(rec.view(np.uint8).data)
