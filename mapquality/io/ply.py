"""PLY reading (ascii, binary little/big endian) and writing, with numpy only.

Reading: the header is parsed line by line; the vertex element is decoded in one call
(``np.frombuffer`` with a structured dtype for binary, ``np.fromstring`` for ascii). Elements before
the vertex element are skipped (fixed-size rows directly; rows with one list property when every row
has the same list length, as in triangle meshes); elements after it (faces ...) are ignored. The
vertex element must have scalar ``x``, ``y``, ``z``; every other vertex property becomes a field with
its own dtype. Besides the standard type names, ``int64``/``uint64`` are accepted.

Writing: ``x, y, z`` as double in world coordinates, then the time field under the file's own name,
unit and type (``time`` in double seconds for a map made here) when the map has time, then every field: DESIGN fields with their dtypes (:data:`~mapquality.pointmap.TOOL_FIELDS`),
bools as uchar, 64-bit integers narrowed to 32 bits when their values fit (double otherwise; PLY has
no 64-bit integer type), (N, k) fields as ``name_0 .. name_{k-1}``.
"""

from __future__ import annotations

import logging
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mapquality.errors import MapFormatError
from mapquality.io.atomic import atomic_write
from mapquality.io.times import TimeUnitArg
from mapquality.pointmap import PointMap, design_dtype

logger = logging.getLogger(__name__)

#: PLY type names -> numpy type codes (without byte order).
PLY_TYPES: dict[str, str] = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
    "int64": "i8", "uint64": "u8",
}  # fmt: skip

#: numpy type codes -> the classic PLY names used when writing.
_WRITE_NAMES: dict[str, str] = {
    "i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
    "i4": "int", "u4": "uint", "f4": "float", "f8": "double",
}  # fmt: skip

_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
_MAX_HEADER_BYTES = 1 << 20
_NAME_RE = re.compile(r"^[^\s]+$")


@dataclass
class _Element:
    name: str
    count: int
    scalars: list[tuple[str, str]] = field(default_factory=list)  # (name, type code), file order
    props: list[tuple[str, str, str | None]] = field(default_factory=list)  # name, type, list item

    @property
    def has_list(self) -> bool:
        return any(p[2] is not None for p in self.props)


def _parse_header(data: bytes, src: str) -> tuple[str, list[_Element], int]:
    """(format, elements, offset of the first data byte)."""
    if not data:
        raise MapFormatError(f"{src}: file is empty, expected a PLY header")
    if not (data.startswith((b"ply\n", b"ply\r\n"))):
        found = data[:16].split(b"\n")[0]
        raise MapFormatError(f"{src}: not a PLY file: expected 'ply' on the first line, found {found!r}")
    m = re.search(rb"end_header[ \t]*\r?\n", data[:_MAX_HEADER_BYTES])
    if m is None:
        raise MapFormatError(f"{src}: PLY header has no 'end_header' line (file truncated or not PLY)")
    text = data[: m.start()].decode("utf-8", errors="replace")  # comments may hold any text
    fmt: str | None = None
    elements: list[_Element] = []
    for lineno, raw in enumerate(text.splitlines()[1:], start=2):
        tok = raw.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        key = tok[0]
        if key == "format":
            if len(tok) < 2 or tok[1] not in _FORMATS:
                raise MapFormatError(
                    f"{src}: PLY format must be ascii, binary_little_endian or binary_big_endian; "
                    f"found '{' '.join(tok[1:])}'"
                )
            fmt = tok[1]
        elif key == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise MapFormatError(f"{src}: PLY header line {lineno}: expected 'element NAME COUNT', found '{raw}'")
            elements.append(_Element(tok[1], int(tok[2])))
        elif key == "property":
            if not elements:
                raise MapFormatError(f"{src}: PLY header line {lineno}: property before any element")
            el = elements[-1]
            if len(tok) == 5 and tok[1] == "list":
                if tok[2] not in PLY_TYPES or tok[3] not in PLY_TYPES:
                    raise MapFormatError(f"{src}: PLY header line {lineno}: unknown list types in '{raw}'")
                el.props.append((tok[4], PLY_TYPES[tok[2]], PLY_TYPES[tok[3]]))
            elif len(tok) == 3 and tok[1] in PLY_TYPES:
                el.props.append((tok[2], PLY_TYPES[tok[1]], None))
                el.scalars.append((tok[2], PLY_TYPES[tok[1]]))
            else:
                raise MapFormatError(
                    f"{src}: PLY header line {lineno}: expected 'property TYPE NAME' with TYPE one of "
                    f"{', '.join(sorted(PLY_TYPES))}; found '{raw}'"
                )
        else:
            raise MapFormatError(f"{src}: PLY header line {lineno}: unknown keyword '{key}'")
    if fmt is None:
        raise MapFormatError(f"{src}: PLY header has no 'format' line")
    return fmt, elements, m.end()


def _skip_binary_element(data: bytes, offset: int, el: _Element, endian: str, src: str) -> int:
    """Offset just past element ``el`` (binary), which precedes the vertex element."""
    if el.count == 0:
        return offset
    lists = [p for p in el.props if p[2] is not None]
    if not lists:
        size = np.dtype([(n, endian + t) for n, t in el.scalars]).itemsize if el.scalars else 0
        return offset + size * el.count
    if len(lists) > 1:
        raise MapFormatError(
            f"{src}: PLY element '{el.name}' before the vertices has {len(lists)} list properties; "
            "expected at most one (put the vertex element first)"
        )
    # One list property: assume every row has the first row's length, then verify it.
    parts: list[tuple[str, str]] = []
    for name, typ, item in el.props:
        if item is None:
            parts.append((name, endian + typ))
        else:
            first_row = np.dtype(parts)
            if offset + first_row.itemsize + np.dtype(typ).itemsize > len(data):
                raise MapFormatError(f"{src}: PLY element '{el.name}' is truncated")
            k = int(np.frombuffer(data, endian + typ, 1, offset + first_row.itemsize)[0])
            if np.dtype(typ).kind not in "iu" or k < 0:
                raise MapFormatError(f"{src}: PLY list '{name}' has count type {typ}; expected an integer type")
            parts.append(("__count", endian + typ))
            parts.append(("__items", endian + item, (k,)))  # type: ignore[arg-type]
    row = np.dtype(parts)  # type: ignore[call-overload]
    if offset + row.itemsize * el.count > len(data):
        raise MapFormatError(f"{src}: PLY element '{el.name}' declares {el.count} rows but the file is shorter")
    counts = np.frombuffer(data, row, el.count, offset)["__count"]
    if not np.all(counts == counts[0]):
        raise MapFormatError(
            f"{src}: PLY element '{el.name}' before the vertices has lists of varying length; "
            "expected the vertex element first or equal list lengths"
        )
    return offset + row.itemsize * el.count


def _read_binary_vertices(data: bytes, offset: int, elements: list[_Element], vi: int, endian: str, src: str) -> np.ndarray:
    for el in elements[:vi]:
        offset = _skip_binary_element(data, offset, el, endian, src)
    vert = elements[vi]
    dt = np.dtype([(n, endian + t) for n, t in vert.scalars])
    need = dt.itemsize * vert.count
    have = len(data) - offset
    if have < need:
        raise MapFormatError(
            f"{src}: PLY declares {vert.count} vertices ({need} bytes) but only {max(have, 0)} bytes "
            "of vertex data follow the header (file truncated?)"
        )
    if vi == len(elements) - 1 and have > need:
        logger.debug("%s: %d bytes after the vertex data ignored", src, have - need)
    return np.frombuffer(data, dt, vert.count, offset)


def _read_ascii_vertices(data: bytes, offset: int, elements: list[_Element], vi: int, src: str) -> np.ndarray:
    vert = elements[vi]
    dt = np.dtype([(n, t) for n, t in vert.scalars])
    body = np.frombuffer(data, np.uint8, offset=offset)
    newlines = np.flatnonzero(body == 10)
    n_lines = newlines.size + (1 if newlines.size == 0 or newlines[-1] < body.size - 1 else 0)
    if body.size == 0:
        n_lines = 0
    skip = sum(el.count for el in elements[:vi])
    if skip + vert.count > n_lines:
        raise MapFormatError(
            f"{src}: ascii PLY declares {vert.count} vertices but only {max(n_lines - skip, 0)} "
            "vertex lines follow the header (file truncated?)"
        )
    out = np.empty(vert.count, dt)
    if vert.count == 0:
        return out
    start = 0 if skip == 0 else int(newlines[skip - 1]) + 1
    last = skip + vert.count - 1
    end = int(newlines[last]) if last < newlines.size else body.size
    block = data[offset + start : offset + end]
    try:
        text = block.decode("ascii")
    except UnicodeDecodeError as exc:
        raise MapFormatError(f"{src}: ascii PLY vertex data has a non-text byte at {start + exc.start}") from None
    n_props = len(vert.scalars)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        try:
            values = np.fromstring(text, dtype=np.float64, sep=" ")
        except (ValueError, DeprecationWarning):
            values = np.empty(0)
    if values.size != vert.count * n_props:
        raise MapFormatError(
            f"{src}: ascii PLY vertex data: expected {vert.count} lines of {n_props} numbers, "
            f"found {values.size} numbers (or a non-number)"
        )
    values = values.reshape(vert.count, n_props)
    for j, (name, typ) in enumerate(vert.scalars):
        out[name] = values[:, j]
    return out


def read_ply_columns(path: str | os.PathLike[str]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Decode the vertex element of a PLY file.

    Args:
        path: a ``.ply`` file.

    Returns:
        ``(columns, metadata)``: every scalar vertex property as an (N,) array of its declared dtype
        (file byte order), in file order; metadata has ``format`` and the skipped element names.

    Raises:
        MapFormatError: not PLY, bad header, no vertex element or no x/y/z, list properties on the
            vertex element, data shorter than the header declares.
    """
    src = str(path)
    data = Path(path).read_bytes()
    fmt, elements, offset = _parse_header(data, src)
    names = [el.name for el in elements]
    if "vertex" not in names:
        raise MapFormatError(f"{src}: PLY has no 'vertex' element (elements: {', '.join(names) or 'none'})")
    vi = names.index("vertex")
    vert = elements[vi]
    if vert.has_list:
        lists = [p[0] for p in vert.props if p[2] is not None]
        raise MapFormatError(f"{src}: PLY vertex element has list properties ({', '.join(lists)}); expected scalars only")
    pnames = [n for n, _ in vert.scalars]
    dup = sorted({n for n in pnames if pnames.count(n) > 1})
    if dup:
        raise MapFormatError(f"{src}: PLY vertex element repeats properties {', '.join(dup)}")
    if not {"x", "y", "z"} <= set(pnames):
        raise MapFormatError(f"{src}: PLY has no x, y, z vertex properties (found: {', '.join(pnames) or 'none'})")
    if fmt == "ascii":
        arr = _read_ascii_vertices(data, offset, elements, vi, src)
    else:
        arr = _read_binary_vertices(data, offset, elements, vi, _FORMATS[fmt], src)
    columns = {n: arr[n] for n in pnames}
    meta = {"format": f"ply/{fmt}", "skipped_elements": [n for n in names if n != "vertex"]}
    return columns, meta


def read_size(path: str | os.PathLike[str]) -> tuple[int, int] | None:
    """``(points, bytes)`` reading the PLY file takes, from its header: the file's bytes and, per
    vertex, its columns (ascii: parsed as float64) and 16 more (x, y, z in float64; measured: a
    10M-point binary PLY of 41-byte rows peaks at 85 bytes a point); None when the header cannot
    be read (the reader then says why)."""
    p = Path(path)
    with open(p, "rb") as fh:
        head = fh.read(_MAX_HEADER_BYTES)
    try:
        fmt, elements, _ = _parse_header(head, str(p))
    except MapFormatError:
        return None
    vert = next((e for e in elements if e.name == "vertex"), None)
    if vert is None:
        return None
    row = sum(8 if fmt == "ascii" else np.dtype(t).itemsize for _, t in vert.scalars)
    size = p.stat().st_size
    if fmt != "ascii" and size < vert.count * row:
        return None  # fewer bytes than the header's points: a truncated file, which the reader says
    return vert.count, size + vert.count * (row + 16)


def read_ply(
    path: str | os.PathLike[str],
    *,
    time_field: str | None = None,
    time_unit: TimeUnitArg = "auto",
    shift_origin: bool | None = None,
) -> PointMap:
    """Read a PLY map (see :func:`mapquality.io.read_map` for the arguments)."""
    from mapquality.io.assemble import assemble_map

    columns, meta = read_ply_columns(path)
    return assemble_map(
        columns, source=str(path), time_field=time_field, time_unit=time_unit,
        shift_origin=shift_origin, metadata=meta,
    )


# ----------------------------------------------------------------------------- writing
def _narrow_int64(name: str, a: np.ndarray) -> np.ndarray:
    for code in ("i4", "u4") if a.dtype.kind == "i" else ("u4",):
        info = np.iinfo(code)
        if a.size == 0 or (a.min() >= info.min and a.max() <= info.max):
            return a.astype(code)
    if a.size and np.abs(a.astype(np.float64)).max() > 2**53:
        logger.warning("field '%s': 64-bit integers beyond 2^53 written as double lose precision", name)
    return a.astype("f8")


def ply_columns_for(pmap: PointMap) -> list[tuple[str, np.ndarray]]:
    """The (name, array) columns a map is written as: x, y, z (world), the time field under the
    file's own name, in its unit and type (:meth:`PointMap.file_time`; ``time`` in seconds for a
    map made here), then the fields; 64-bit integers, which PLY has no type for, as 32-bit when
    they fit, else as double.

    Raises:
        MapFormatError: a field name that is not a single PLY token, a name used twice, or a field of
            a non-numeric dtype.
    """
    # every row of the file (world = local + origin, file units); no copy for the common map
    world, _, fields = pmap.file_rows()
    cols: list[tuple[str, np.ndarray]] = [("x", world[:, 0]), ("y", world[:, 1]), ("z", world[:, 2])]
    time_col = pmap.file_time()  # the file's own time field, name, unit and type, as it was
    for name, arr in [*([time_col] if time_col is not None else []), *fields.items()]:
        a = design_dtype(name, arr)
        if a.ndim == 1:
            parts = [(name, a)]
        elif a.ndim == 2:
            parts = [(f"{name}_{j}", a[:, j]) for j in range(a.shape[1])]
        else:
            raise MapFormatError(f"field '{name}' has shape {a.shape}; expected (N,) or (N, k)")
        for pname, col in parts:
            kind = col.dtype.kind
            if kind == "b":
                col = col.astype("u1")
            elif kind in "iu" and col.dtype.itemsize == 8:
                col = _narrow_int64(pname, col)
            elif kind == "f" and col.dtype.itemsize < 4:
                col = col.astype("f4")
            elif kind not in "iuf":
                raise MapFormatError(f"field '{pname}' has dtype {col.dtype}; expected numbers or bools")
            cols.append((pname, col))
    names = [n for n, _ in cols]
    for n in names:
        if not _NAME_RE.match(n):
            raise MapFormatError(f"field name {n!r} cannot be a PLY property name (expected no spaces)")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise MapFormatError(f"cannot write PLY: property names used twice: {', '.join(dup)}")
    return cols


def write_ply(path: str | os.PathLike[str], pmap: PointMap, *, binary: bool = True) -> None:
    """Write a map as PLY, atomically (temporary file in the same folder, then rename).

    Args:
        path: destination ``.ply``.
        pmap: the map; point order is kept.
        binary: binary_little_endian (default) or ascii. Ascii doubles are written with 17
            significant digits, so both round-trip float64 exactly.

    Raises:
        MapFormatError: see :func:`ply_columns_for`; the destination folder is missing.
    """
    cols = ply_columns_for(pmap)
    dt = np.dtype([(n, "<" + c.dtype.str[1:]) for n, c in cols])
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0", "comment written by mapquality"]
    n_rows = cols[0][1].shape[0]
    header.append(f"element vertex {n_rows}")
    header += [f"property {_WRITE_NAMES[dt[n].str[1:]]} {n}" for n, _ in cols]
    header.append("end_header")
    head = ("\n".join(header) + "\n").encode("ascii")
    rec = np.empty(n_rows, dt)
    for n, c in cols:
        rec[n] = c
    with atomic_write(path) as fh:
        fh.write(head)
        if binary:
            fh.write(rec.view(np.uint8).data)  # the records' own buffer, no copy
        else:
            fmts = []
            for n, _ in cols:
                code = dt[n].str[1:]
                fmts.append("%.17g" if code == "f8" else "%.9g" if code == "f4" else "%d")
            np.savetxt(fh, rec, fmt=fmts, delimiter=" ")
