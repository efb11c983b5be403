"""The in-memory map: points, per-point time and extra per-point fields.

Coordinates are held in a *local* frame: ``world = points_xyz + origin_xyz`` (a metric map).
Readers shift large coordinates (UTM, Lambert-93: 6e6 m) to a local origin so that nothing is lost
when points are sent to the browser or to open3d as float32; writers shift them back (DESIGN.md,
"Files").

A map whose coordinates are not in metres (a survey in feet) is held in metres all the same:
``points_xyz`` are ``(world - origin) * unit_m`` with ``unit_m`` the metres per file unit, so every
distance setting means what it says, and the file's own local coordinates are kept beside them
(``file_local_xyz``: a float64 product and quotient do not give back every value bit for bit), so
a map read in feet is written in feet exactly as it came (:meth:`PointMap.world_xyz`;
:func:`mapquality.io.read_map`'s ``units``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mapquality.errors import EmptyMapError, MapFormatError

#: Per-point fields the tool itself writes, with their dtypes (DESIGN.md, "Files").
TOOL_FIELDS: dict[str, np.dtype] = {
    "label": np.dtype(np.uint8),
    "pred": np.dtype(np.uint8),
    "patch": np.dtype(np.int32),
    "confidence": np.dtype(np.float32),
    "surface": np.dtype(np.int32),
}


def holds_exactly(a: np.ndarray, dtype: np.dtype | str, *, bits: int | None = None) -> bool:
    """Whether every value of ``a`` is held exactly by ``dtype`` -- or, with ``bits``, by an
    unsigned bit field of that many bits (a LAS 1.2 classification holds 5, a return number 3)."""
    want = np.dtype(dtype)
    if bits is None and (a.dtype == want or np.can_cast(a.dtype, want, casting="safe")):
        return True
    if a.dtype.kind not in "biuf":
        return False
    if bits is None and want.kind == "f":
        return bool(np.all(a.astype(want) == a))
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        return False
    if a.size == 0:
        return True
    lo, hi = (0, (1 << bits) - 1) if bits is not None else (np.iinfo(want).min, np.iinfo(want).max)
    return bool(a.min() >= lo and a.max() <= hi and np.all(a == np.round(a)))


def design_dtype(name: str, values: np.ndarray) -> np.ndarray:
    """``values`` in the DESIGN dtype of field ``name`` (:data:`TOOL_FIELDS`) when that keeps
    every value (:func:`holds_exactly`): a ``label`` field an input gave as int32 with -1 for
    "unlabelled" stays int32 (as uint8 its -1 would read 255), one of 0-3 in any integer or float
    type becomes uint8. Float DESIGN fields (``confidence``) are always converted; other fields
    are returned as they are."""
    a = np.asarray(values)
    dt = TOOL_FIELDS.get(name)
    if dt is None or a.dtype == dt:
        return a
    if dt.kind in "iu" and not holds_exactly(a, dt):
        return a
    return a.astype(dt, copy=False)


@dataclass
class Trajectory:
    """Sensor poses over time.

    Attributes:
        times_s: (M,) float64, seconds, strictly increasing after construction (sorted).
        positions_xyz: (M, 3) float64, metres, same frame as the map's world coordinates.
        quats_xyzw: (M, 4) float64 unit quaternions (x, y, z, w), or None when unknown.
    """

    times_s: np.ndarray
    positions_xyz: np.ndarray
    quats_xyzw: np.ndarray | None = None
    #: poses given twice (same time, same pose) and kept once
    duplicates_dropped: int = 0

    def __post_init__(self) -> None:
        self.times_s = np.asarray(self.times_s, dtype=np.float64).reshape(-1)
        self.positions_xyz = np.asarray(self.positions_xyz, dtype=np.float64).reshape(-1, 3)
        if self.times_s.shape[0] != self.positions_xyz.shape[0]:
            raise MapFormatError(
                f"trajectory has {self.times_s.shape[0]} times but {self.positions_xyz.shape[0]} poses"
            )
        if self.times_s.shape[0] == 0:
            raise MapFormatError("trajectory is empty: expected at least one pose")
        order = np.argsort(self.times_s, kind="stable")
        self.times_s = self.times_s[order]
        self.positions_xyz = self.positions_xyz[order]
        if self.quats_xyzw is not None:
            self.quats_xyzw = np.asarray(self.quats_xyzw, dtype=np.float64).reshape(-1, 4)[order]
        # the same pose written twice (a logger's repeated line) is one pose; two different poses
        # at one time cannot both be where the sensor was
        same = np.flatnonzero(np.diff(self.times_s) == 0)
        if same.size:
            pose = self.positions_xyz if self.quats_xyzw is None else np.c_[self.positions_xyz, self.quats_xyzw]
            differ = same[np.any(pose[same] != pose[same + 1], axis=1)]
            if differ.size:
                raise MapFormatError(
                    f"trajectory has two different poses at time {float(self.times_s[differ[0]])!r} s"
                    + (f" (and {differ.size - 1} more times)" if differ.size > 1 else "")
                    + ": expected one pose per time")
            keep = np.ones(self.times_s.shape[0], dtype=bool)
            keep[same + 1] = False
            self.times_s, self.positions_xyz = self.times_s[keep], self.positions_xyz[keep]
            if self.quats_xyzw is not None:
                self.quats_xyzw = self.quats_xyzw[keep]
            self.duplicates_dropped = int(same.size)

    @property
    def t_min_s(self) -> float | None:
        """Minimum positive time between consecutive poses (eq. 8's t_min), or None if undefined."""
        dt = np.diff(self.times_s)
        dt = dt[dt > 0]
        return float(dt.min()) if dt.size else None


#: What a written file holds in a tool field for a row that was never analysed (a dropped row), as
#: for a point in no patch: in no patch, confidence 0 (``pred`` and ``label`` 0 by the default).
_FILL: dict[str, float] = {"patch": -1, "confidence": 0.0}


@dataclass
class DroppedRows:
    """The rows of a map's file that were not analysed (a non-finite coordinate or time), kept so
    that a map written back has every row of its file, in the file's order.

    Attributes:
        index: (K,) int64 the rows' positions in the file, increasing.
        n_file_rows: rows in the file (kept + dropped).
        world_xyz: (K, 3) float64 their coordinates as read (file units, before any origin shift).
        times_s: (K,) float64 their times in seconds as read (may be non-finite), or None.
        fields: their values of the file's own fields, by name.
        time_raw: (K,) their time values as the file has them, when the map keeps those
            (:attr:`PointMap.time_raw`), else None.
    """

    index: np.ndarray
    n_file_rows: int
    world_xyz: np.ndarray
    times_s: np.ndarray | None = None
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    time_raw: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.index = np.asarray(self.index, dtype=np.int64).reshape(-1)
        k = self.index.shape[0]
        if not (k < self.n_file_rows and (k == 0 or (self.index[0] >= 0 and self.index[-1] < self.n_file_rows))):
            raise MapFormatError(f"dropped rows: {k} positions that are not rows of a {self.n_file_rows}-row file")
        if k > 1 and not bool(np.all(np.diff(self.index) > 0)):
            raise MapFormatError("dropped rows: positions must be increasing")
        self.world_xyz = np.asarray(self.world_xyz, dtype=np.float64).reshape(k, 3)


def _spread(d: DroppedRows, values: np.ndarray, dropped_values: np.ndarray | None, fill: float) -> np.ndarray:
    """``values`` of the kept rows and ``dropped_values`` of ``d``'s (``fill`` where there are
    none, or of another shape) in the file's order."""
    m = d.n_file_rows
    kept = np.ones(m, dtype=bool)
    kept[d.index] = False
    out = np.empty((m, *values.shape[1:]), dtype=values.dtype)
    out[kept] = values
    if dropped_values is not None and dropped_values.shape[1:] == values.shape[1:]:
        out[d.index] = dropped_values.astype(values.dtype, copy=False)
    else:
        out[d.index] = fill
    return out


@dataclass
class PointMap:
    """A point-cloud map.

    Attributes:
        points_xyz: (N, 3) float64 metres, local frame.
        times_s: (N,) float64 seconds, or None when the map carries no time.
        fields: extra per-point arrays of length N, by name (``label``, ``surface``, ``intensity`` ...).
            Names never include x, y, z or the time field.
        origin_xyz: (3,) float64; world coordinates are ``points_xyz + origin_xyz``.
        source: where the map came from (a path, or ``synth:small:7``).
        time_field: name of the time field in the source file, if any.
        time_unit: unit the source time was in (``s``, ``ms``, ``us``, ``ns``), if any.
        trajectory: optional sensor trajectory (supplies t_min for eq. 8).
        metadata: free-form, JSON-serialisable information (reader notes, synth parameters ...).
        unit_m: metres per unit of the file's coordinates (1.0 for metres, 0.3048 for feet);
            ``world = points_xyz / unit_m + origin_xyz``, in file units. The origin is in file units.
        file_xyz: (N, 3) float64 the file's own local coordinates (world - origin, file units)
            when ``unit_m`` is not 1; None for a metric map (they are ``points_xyz`` then) or
            for a map made in memory (then ``points_xyz / unit_m``).
        dropped: the file's rows a reader left out (non-finite coordinate or time), which
            writers put back in place (:meth:`file_rows`); None when every row is a point.
            A :meth:`subset` is no longer the file, so it has none.
        time_raw: (N,) the time field's values as the file has them, kept only when ``times_s``
            cannot give them back exactly (nanosecond ticks of an epoch clock: float64 seconds
            resolve 0.24 us there); None otherwise (:meth:`raw_time`).
    """

    points_xyz: np.ndarray
    times_s: np.ndarray | None = None
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    origin_xyz: np.ndarray = field(default_factory=lambda: np.zeros(3))
    source: str = ""
    time_field: str | None = None
    time_unit: str | None = None
    trajectory: Trajectory | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    unit_m: float = 1.0
    file_xyz: np.ndarray | None = None
    dropped: DroppedRows | None = None
    time_raw: np.ndarray | None = None

    def __post_init__(self) -> None:
        pts = np.asarray(self.points_xyz, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise MapFormatError(f"points must be an (N, 3) array, found shape {pts.shape}")
        if pts.shape[0] == 0:
            raise EmptyMapError("map is empty: expected at least one point")
        self.points_xyz = np.ascontiguousarray(pts)
        n = pts.shape[0]
        if self.times_s is not None:
            t = np.asarray(self.times_s, dtype=np.float64).reshape(-1)
            if t.shape[0] != n:
                raise MapFormatError(f"time has {t.shape[0]} values for {n} points")
            bad = int(n - np.count_nonzero(np.isfinite(t)))
            if bad:
                raise MapFormatError(
                    f"time has {bad} non-finite values: expected a finite time per point (the map "
                    "readers drop such points with a warning)"
                )
            self.times_s = t
        for name, arr in list(self.fields.items()):
            a = np.asarray(arr)
            if a.shape[0] != n:
                raise MapFormatError(f"field '{name}' has {a.shape[0]} values for {n} points")
            self.fields[name] = a
        if self.time_raw is not None:
            raw = np.asarray(self.time_raw).reshape(-1)
            if self.times_s is None or raw.shape[0] != n:
                raise MapFormatError(f"time_raw needs a time per point; found {raw.shape[0]} values for {n} points")
            self.time_raw = raw
        self.origin_xyz = np.asarray(self.origin_xyz, dtype=np.float64).reshape(3)
        self.unit_m = float(self.unit_m)
        if not (np.isfinite(self.unit_m) and self.unit_m > 0):
            raise MapFormatError(f"unit_m (metres per coordinate unit) must be a number > 0, found {self.unit_m}")
        if self.file_xyz is not None:
            fx = np.asarray(self.file_xyz, dtype=np.float64)
            if fx.shape != pts.shape:
                raise MapFormatError(f"file_xyz has shape {fx.shape} for {n} points")
            self.file_xyz = fx
        if self.dropped is not None and self.dropped.n_file_rows != n + self.dropped.index.shape[0]:
            raise MapFormatError(
                f"dropped rows: {self.dropped.index.shape[0]} dropped and {n} points do not make the "
                f"file's {self.dropped.n_file_rows} rows"
            )

    # ------------------------------------------------------------------ views
    @property
    def n_points(self) -> int:
        return int(self.points_xyz.shape[0])

    @property
    def has_time(self) -> bool:
        return self.times_s is not None

    def world_xyz(self) -> np.ndarray:
        """(N, 3) float64 world coordinates in the file's unit (the file's local + origin)."""
        return self.file_local_xyz() + self.origin_xyz

    def to_world(self, local_xyz: np.ndarray) -> np.ndarray:
        """Local coordinates (metres, this map's frame; (..., 3)) as world coordinates in the
        file's unit: a centroid for a report, a point for the user to find in their own tools."""
        x = np.asarray(local_xyz, dtype=np.float64)
        return (x if self.unit_m == 1.0 else x / self.unit_m) + self.origin_xyz

    def file_local_xyz(self) -> np.ndarray:
        """(N, 3) float64 local coordinates in the file's unit (world - origin): what identifies
        the map's points whatever unit it is analysed in (the label sidecar's key), and what
        writers write."""
        if self.file_xyz is not None:
            return self.file_xyz
        return self.points_xyz if self.unit_m == 1.0 else self.points_xyz / self.unit_m

    @property
    def labels(self) -> np.ndarray | None:
        """(N,) uint8 hand / ground-truth labels (field ``label``), or None.

        Raises:
            MapFormatError: the field holds values other than the label codes 0-3 (a -1 for
                "unlabelled", a 7 of another tool's scheme, 1.5): training or scoring on them
                would quietly read them as something else.
        """
        lab = self.fields.get("label")
        if lab is None:
            return None
        a = np.asarray(lab)
        ok = (a >= 0) & (a <= 3)
        if a.dtype.kind == "f":
            ok &= a == np.round(a)
        if not ok.all():
            bad = np.unique(a[~ok])
            shown = ", ".join(f"{v:g}" for v in bad[:5].astype(np.float64)) + (", ..." if bad.size > 5 else "")
            raise MapFormatError(
                f"the 'label' field has values other than the label codes 0-3 (0 unlabelled, 1 plausible, "
                f"2 local error, 3 loop closure): {shown} on {int((~ok).sum()):,} points; recode them "
                "(an 'unlabelled' -1 as 0)")
        return a.astype(np.uint8, copy=False)

    def subset(self, index: np.ndarray) -> PointMap:
        """A new map with the points selected by ``index`` (bool mask or integer indices)."""
        idx = np.asarray(index)
        return PointMap(
            points_xyz=self.points_xyz[idx],
            file_xyz=None if self.file_xyz is None else self.file_xyz[idx],
            times_s=None if self.times_s is None else self.times_s[idx],
            fields={k: v[idx] for k, v in self.fields.items()},
            origin_xyz=self.origin_xyz.copy(),
            source=self.source,
            time_field=self.time_field,
            time_unit=self.time_unit,
            trajectory=self.trajectory,
            metadata=dict(self.metadata),
            unit_m=self.unit_m,
            time_raw=None if self.time_raw is None else self.time_raw[idx],
        )

    def with_fields(self, **new_fields: np.ndarray) -> PointMap:
        """A shallow copy with fields added or replaced (DESIGN fields in their dtype where that
        keeps every value: :func:`design_dtype`)."""
        merged = dict(self.fields)
        for name, arr in new_fields.items():
            merged[name] = design_dtype(name, arr)
        return PointMap(
            points_xyz=self.points_xyz,
            times_s=self.times_s,
            fields=merged,
            origin_xyz=self.origin_xyz,
            source=self.source,
            time_field=self.time_field,
            time_unit=self.time_unit,
            trajectory=self.trajectory,
            metadata=dict(self.metadata),
            unit_m=self.unit_m,
            file_xyz=self.file_xyz,
            dropped=self.dropped,
            time_raw=self.time_raw,
        )

    def raw_time(self) -> tuple[str, np.ndarray] | None:
        """The time field as the map's file has it, one value per point: its name, its unit and
        number type (``metadata["time_dtype"]``, which the readers set) and its values (exactly:
        :attr:`time_raw` where seconds do not give them back). A time that is no file's (an
        assembled, synthetic or in-memory map) is ``time`` in float64 seconds. None without time."""
        if self.times_s is None:
            return None
        from mapquality.io.times import UNIT_SCALE, from_seconds

        dtype, name, unit = self.metadata.get("time_dtype"), self.time_field, self.time_unit
        if dtype is None or name is None or unit not in UNIT_SCALE or name in self.fields:
            return "time", self.times_s
        if self.time_raw is not None:
            return name, self.time_raw
        return name, from_seconds(self.times_s, str(unit), dtype)

    def file_time(self) -> tuple[str, np.ndarray] | None:
        """:meth:`raw_time` over every row of the file, in its order (dropped rows as the file had
        them): the time column writers write beside :meth:`file_rows`."""
        own = self.raw_time()
        if own is None:
            return None
        name, values = own
        d = self.dropped
        if d is None or d.index.shape[0] == 0:
            return name, values
        if values is self.time_raw and d.time_raw is not None:
            dropped_values = d.time_raw
        elif d.times_s is None:
            dropped_values = None
        elif values is self.times_s:
            dropped_values = d.times_s
        else:
            from mapquality.io.times import from_seconds

            dropped_values = from_seconds(d.times_s, str(self.time_unit), values.dtype)
        return name, _spread(d, values, dropped_values, np.nan if values.dtype.kind == "f" else 0)

    def file_rows(self) -> tuple[np.ndarray, np.ndarray | None, dict[str, np.ndarray]]:
        """Every row of the map's file, in its order: what writers write.

        Returns:
            (M, 3) float64 world coordinates (file units), (M,) float64 times in seconds or None,
            and the fields by name, M = points + dropped rows. A dropped row keeps what the file
            had (its coordinates, time and own fields, non-finite values included); a field the
            file did not have (one the tool added) is, in a dropped row, -1 for ``patch`` (in no
            patch), NaN for other floating-point fields and 0 for the rest (``pred`` and
            ``label`` 0: unclassified, unlabelled). Without dropped rows these are the map's own
            arrays, not copies.
        """
        world = self.world_xyz() if np.any(self.origin_xyz) else self.file_local_xyz()
        d = self.dropped
        if d is None or d.index.shape[0] == 0:
            return world, self.times_s, dict(self.fields)
        xyz = _spread(d, world, d.world_xyz, np.nan)
        times = None
        if self.times_s is not None:
            times = _spread(d, self.times_s, d.times_s, np.nan)
        fields: dict[str, np.ndarray] = {}
        for name, arr in self.fields.items():
            fill = _FILL.get(name, np.nan if arr.dtype.kind == "f" else 0)
            fields[name] = _spread(d, arr, d.fields.get(name), fill)
        return xyz, times, fields
