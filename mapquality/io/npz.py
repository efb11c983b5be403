"""NPZ maps (numpy's zip of arrays), read and written.

Reading: coordinates from ``xyz`` or ``points`` ((N, 3)), else ``x``, ``y``, ``z`` ((N,) each); the
time field among the other keys under its common names (:mod:`mapquality.io.times`); every other
(N,)-shaped numeric or bool array becomes a field, (N, k) arrays become ``name_0 ..``; arrays of
other shapes (metadata such as a 4x4 pose) are skipped with a debug note. Pickled objects are refused.

Writing: ``xyz`` (N, 3) float64 world coordinates, the time field as the file had it (its name, unit
and dtype, exactly; ``time`` in float64 seconds for a map made here) when present, and every field
under its own name and dtype (compressed).
"""

from __future__ import annotations

import logging
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from mapquality.errors import MapFormatError
from mapquality.io.atomic import atomic_write
from mapquality.io.times import TimeUnitArg
from mapquality.pointmap import PointMap, design_dtype

logger = logging.getLogger(__name__)


def read_npz_columns(
    path: str | os.PathLike[str],
) -> tuple[np.ndarray | None, dict[str, np.ndarray], dict[str, Any]]:
    """Decode an NPZ map.

    Returns:
        ``(xyz or None, columns, metadata)``; xyz is None when the file stores ``x``, ``y``, ``z``
        separately (they are then among the columns).

    Raises:
        MapFormatError: not a (readable) NPZ, pickled objects, no coordinates, ragged arrays.
    """
    src = str(path)
    with open(src, "rb") as fh:
        magic = fh.read(4)
    if magic != b"PK\x03\x04":
        what = "file is empty" if not magic else f"found {magic!r}"
        raise MapFormatError(f"{src}: not an NPZ file: expected a zip archive (PK\\x03\\x04), {what}")
    try:
        with np.load(src, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as exc:
        raise MapFormatError(f"{src}: not a readable NPZ file ({type(exc).__name__}: {exc})") from None
    if not isinstance(arrays, dict) or not arrays:
        raise MapFormatError(f"{src}: NPZ holds no arrays; expected 'xyz' or 'points' (N, 3)")
    lower = {k.lower(): k for k in reversed(list(arrays))}
    xyz = None
    key = lower.get("xyz") or lower.get("points")
    if key is not None:
        xyz = arrays.pop(key)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise MapFormatError(f"{src}: NPZ '{key}' must be (N, 3); found shape {xyz.shape}")
        n = xyz.shape[0]
    elif all(c in lower for c in ("x", "y", "z")):
        n = arrays[lower["x"]].shape[0] if arrays[lower["x"]].ndim else -1
    else:
        raise MapFormatError(
            f"{src}: NPZ has no coordinates: expected 'xyz' or 'points' (N, 3) or 'x', 'y', 'z'; "
            f"found {', '.join(arrays)}"
        )
    columns: dict[str, np.ndarray] = {}
    for name, arr in arrays.items():
        if arr.ndim == 0 or arr.shape[0] != n or arr.dtype.kind not in "biuf" or arr.ndim > 2:
            if name.lower() in ("x", "y", "z"):
                raise MapFormatError(f"{src}: NPZ '{name}' must be (N,) numbers; found {arr.dtype} {arr.shape}")
            logger.debug("%s: NPZ array '%s' %s %s is not per-point; skipped", src, name, arr.dtype, arr.shape)
            continue
        if arr.ndim == 1:
            columns[name] = arr
        else:
            for j in range(arr.shape[1]):
                columns[f"{name}_{j}"] = arr[:, j]
    return xyz, columns, {"format": "npz"}


def read_npz(
    path: str | os.PathLike[str],
    *,
    time_field: str | None = None,
    time_unit: TimeUnitArg = "auto",
    shift_origin: bool | None = None,
) -> PointMap:
    """Read an NPZ map (see :func:`mapquality.io.read_map` for the arguments)."""
    from mapquality.io.assemble import assemble_map

    xyz, columns, meta = read_npz_columns(path)
    return assemble_map(
        columns, xyz=xyz, source=str(path), time_field=time_field, time_unit=time_unit,
        shift_origin=shift_origin, metadata=meta,
    )


def write_npz(path: str | os.PathLike[str], pmap: PointMap) -> None:
    """Write a map as a compressed NPZ, atomically (see the module docstring for the keys).

    Raises:
        MapFormatError: a field named ``xyz`` or ``time``; the destination folder is missing.
    """
    world, _, fields = pmap.file_rows()  # every row of the file, in its order
    arrays: dict[str, np.ndarray] = {"xyz": world}
    time_col = pmap.file_time()  # the file's own time field, name, unit and type, as it was
    if time_col is not None:
        arrays[time_col[0]] = time_col[1]
    for name, arr in fields.items():
        if name in arrays:
            raise MapFormatError(f"cannot write NPZ: field name '{name}' clashes with the coordinates/time key")
        arrays[name] = design_dtype(name, arr)
    with atomic_write(Path(path)) as fh:
        np.savez_compressed(fh, **arrays)  # type: ignore[arg-type]
