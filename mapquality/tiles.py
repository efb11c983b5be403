"""Classifying a map in parts: square tiles of the ground plan, each judged with a margin around it.

A map of tens of millions of points may not fit in memory with the whole pipeline's temporaries
(:data:`mapquality.memory.OVERLAPPED_BYTES_PER_POINT`). :func:`classify_tiled` cuts the map's
XY extent into ``tile_m`` squares; each is segmented, its features computed and both stages run on
its points *and those within* ``margin_m`` *around it*, and its own points (the core) take that
run's labels. The margin gives every core point the context it has in the whole map: the patches
that reach over the tile's edge, the graph's neighbours (1 m), the copies in front of or behind a
surface (2.5 m), and enough of every second of the recording for its slot evidence.
``bench/tiles.py`` measures what the margin buys: on two unseen synthetic ``paper`` maps (1.3M
points, 140 x 150 m) 50 m tiles with a 10 m margin lose up to 0.03 of point accuracy against the
whole map at once (0.640 against 0.670 on one of them), with the default 20 m margin at most
0.002 (patch accuracy 0.014 and 0.003 lower), at 0.64-0.74 of the peak memory (the map itself
included) and about twice the time (the margins are computed again by every tile they touch).
A tile's labels are not the whole map's on 8-16% of the points: a patch's label depends on its
neighbourhood, and a tile's edge cuts it differently.

Patches are the tiles' own: a surface cut by a tile's edge is two patches, one per tile (ids are
offset tile by tile, so they stay unique); the report lists the patches that hold core points,
each row's points and centroid those of its core points (what carries its id in the output), its
label, probabilities and copy those of the patch in its tile's run. The time windows and the per-scan summary are made
from the whole map's labels at the end, as without tiles. Peak memory is the map plus one tile's
run.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from mapquality.errors import MapQualityError
from mapquality.pointmap import PointMap

logger = logging.getLogger(__name__)

#: Default margin around a tile, metres (``bench/tiles.py``).
TILE_MARGIN_M = 20.0


def tile_runs(xy: np.ndarray, tile_m: float, margin_m: float) -> Iterator[tuple[tuple[int, int], np.ndarray, np.ndarray]]:
    """The tiles of ``xy``'s extent that hold points, row by row: ``((i, j), run, core)`` with
    ``run`` the indices of the points within ``margin_m`` of tile ``(i, j)`` (the tile's own
    included), ascending, and ``core`` a bool mask over ``run`` of the tile's own points (each
    point is the core of exactly one tile).

    Raises:
        MapQualityError: a tile size or margin that is not a finite number (> 0, >= 0).
    """
    if not (np.isfinite(tile_m) and tile_m > 0 and np.isfinite(margin_m) and margin_m >= 0):
        raise MapQualityError(f"tiles need a size > 0 and a margin >= 0 in metres; found {tile_m}, {margin_m}")
    lo = xy.min(axis=0)
    ij = np.floor((xy - lo) / tile_m).astype(np.int64)
    n_j = int(ij[:, 1].max()) + 1
    key = ij[:, 0] * n_j + ij[:, 1]
    order = np.argsort(key, kind="stable")
    sk = key[order]
    tiles = np.unique(sk)
    reach = int(np.ceil(margin_m / tile_m))  # how many tiles a margin spans
    for k in tiles:
        i, j = divmod(int(k), n_j)
        x0, y0 = lo + np.array([i, j], dtype=np.float64) * tile_m
        parts = []
        for di in range(-reach, reach + 1):
            for dj in range(-reach, reach + 1):
                ii, jj = i + di, j + dj
                if ii < 0 or jj < 0 or jj >= n_j:
                    continue
                nb = ii * n_j + jj
                a, b = np.searchsorted(sk, [nb, nb + 1])
                if b > a:
                    parts.append(order[a:b])
        cand = np.sort(np.concatenate(parts))
        p = xy[cand]
        near = ((p[:, 0] >= x0 - margin_m) & (p[:, 0] < x0 + tile_m + margin_m)
                & (p[:, 1] >= y0 - margin_m) & (p[:, 1] < y0 + tile_m + margin_m))
        near |= key[cand] == k  # the tile's own points whatever the rounding at its edges
        run = cand[near]
        yield (i, j), run, key[run] == k


#: Tile edges tried when a map must be split to fit in memory (:func:`tile_to_fit`), metres.
FIT_TILES_M = (400.0, 200.0, 100.0, 50.0)
#: Share of the free memory a tile's run may take.
FIT_SHARE = 0.7


def tile_to_fit(xy: np.ndarray, bytes_per_point: float, available: int | None,
                margin_m: float = TILE_MARGIN_M) -> float | None:
    """The largest tile edge of :data:`FIT_TILES_M` whose largest run (the tile and its margin)
    takes at most :data:`FIT_SHARE` of ``available`` bytes at ``bytes_per_point``; None when the
    whole map fits (or the free memory is unknown); the smallest edge when none does.

    The runs' sizes come from a 10 m grid of point counts (each run's bounding squares, rounded
    out to the grid), so no tile is cut to find them.
    """
    n = xy.shape[0]
    if available is None or n * bytes_per_point <= FIT_SHARE * available:
        return None
    cell = 10.0
    lo = xy.min(axis=0)
    ij = np.floor((xy - lo) / cell).astype(np.int64)
    shape = ij.max(axis=0) + 1
    grid = np.zeros(tuple(shape), dtype=np.int64)
    np.add.at(grid, (ij[:, 0], ij[:, 1]), 1)
    summed = np.pad(grid.cumsum(0).cumsum(1), ((1, 0), (1, 0)))  # summed-area table
    limit = FIT_SHARE * available / bytes_per_point
    for tile in FIT_TILES_M:
        k = int(np.ceil(tile / cell))
        m = int(np.ceil(margin_m / cell))
        worst = 0
        for a in range(0, int(shape[0]), k):
            for b in range(0, int(shape[1]), k):
                a0, a1 = max(a - m, 0), min(a + k + m, int(shape[0]))
                b0, b1 = max(b - m, 0), min(b + k + m, int(shape[1]))
                worst = max(worst, int(summed[a1, b1] - summed[a0, b1] - summed[a1, b0] + summed[a0, b0]))
        if worst <= limit:
            return tile
    return FIT_TILES_M[-1]


def merge_notices(per_tile: list[list[str]]) -> list[str]:
    """The tiles' notices said once each: what every tile says, as it is; what some say, with how
    many (a notice that differs from tile to tile only in its figures counts as one, with the
    first one's figures)."""
    notes: dict[str, list[Any]] = {}
    for tile in per_tile:
        for note in tile:
            key = re.sub(r"[0-9.,]+", "#", note)
            if key not in notes:
                notes[key] = [note, 0]
            notes[key][1] += 1
    out = []
    for text, count in notes.values():
        if count < len(per_tile):
            figures = "; the first one's figures" if re.search(r"[0-9]", text) else ""
            text = f"{text} (in {count} of the {len(per_tile)} tiles{figures})"
        out.append(text)
    return out


def _regions(pmap: PointMap, patch: np.ndarray, pred: np.ndarray, rows: list[dict[str, Any]],
             odd: np.ndarray | None) -> list[dict[str, Any]]:
    """The whole map's regions of flagged points (:mod:`mapquality.regions`), from the tiles'
    labels and patch rows: a region does not stop at a tile's edge."""
    from mapquality.regions import error_regions

    n_ids = 1 + max((r["patch"] for r in rows), default=-1)
    p_susp = np.zeros(n_ids)
    offset = np.full(n_ids, np.nan)
    for r in rows:
        p_susp[r["patch"]] = r["p_suspicious"]
        if r.get("copy_offset_m") is not None:
            offset[r["patch"]] = r["copy_offset_m"]
    return error_regions(pmap.points_xyz, pred, patch=patch, p_suspicious=p_susp, copy_offset_m=offset,
                         times_s=pmap.times_s, odd=odd, to_world=pmap.to_world)[0]


def classify_tiled(
    pmap: PointMap,
    model: Any,
    tile_m: float,
    *,
    margin_m: float = TILE_MARGIN_M,
    progress: Callable[[str, float], None] | None = None,
) -> tuple[PointMap, dict[str, Any]]:
    """Classify ``pmap`` tile by tile (module docstring).

    Args:
        pmap: the map.
        model: a fitted :class:`mapquality.pipeline.MapQualityModel`.
        tile_m: the tiles' edge, metres.
        margin_m: the context around each tile, metres.
        progress: called with ``("tile", fraction done)``.

    Returns:
        The map with ``patch``, ``pred`` and ``confidence`` fields, and a report with the keys of
        :func:`mapquality.pipeline.report` (its per-step ``timings_s`` summed over the tiles,
        ``sigma_m`` / ``t_min_s`` of the tile with the most points) plus ``tiles``: the tile size,
        margin, count and each tile's points.
    """
    from mapquality.per_scan import scan_field, summarize_scans
    from mapquality.pipeline import (
        odd_points,
        patch_table,
        prepare,
        revisited_points,
        windows_of_points,
    )

    n = pmap.n_points
    pred = np.zeros(n, np.uint8)
    conf = np.zeros(n, np.float32)
    patch = np.full(n, -1, np.int32)
    odd = np.zeros(n, dtype=bool)
    revisited = np.full(n, np.nan)
    has_odd = has_revisit = False
    rows: list[dict[str, Any]] = []
    tile_notices: list[list[str]] = []
    timings: dict[str, float] = {}
    tiles_info: list[dict[str, Any]] = []
    largest: dict[str, Any] = {}
    offset = 0
    runs = list(tile_runs(pmap.points_xyz[:, :2], tile_m, margin_m))
    for k, ((i, j), run, core) in enumerate(runs):
        if progress is not None:
            progress("tile", k / len(runs))
        sub = pmap.subset(run)
        own = run[core]
        try:
            pm = prepare(sub, model.config)
        except MapQualityError as exc:
            raise MapQualityError(f"tile {i},{j}: {exc}") from None
        pr = model.predict(pm)
        pred[own] = pr.point_pred[core]
        conf[own] = pr.point_confidence[core]
        local = pm.patches.assignment[core]
        patch[own] = np.where(local >= 0, local + offset, -1)
        o, rv = odd_points(pm), revisited_points(pm)
        if o is not None:
            odd[own], has_odd = o[core], True
        if rv is not None:
            revisited[own], has_revisit = rv[core], True
        # the rows of the patches holding the tile's own points, ids offset tile by tile; their
        # points and centroid are those of the tile's own points (the ones that carry the id in
        # the output), the rest (label, probabilities, copy) that of the patch in the tile's run
        inside = local >= 0
        ids, own_n = np.unique(local[inside], return_counts=True)
        own_xyz = sub.points_xyz[core][inside]
        sums = np.column_stack([np.bincount(local[inside], weights=own_xyz[:, j], minlength=pm.n_patches)
                                for j in range(3)])
        own_centroids = sub.to_world(sums[ids] / own_n[:, None])
        rows += [{**r, "patch": r["patch"] + offset, "n_points": int(k),
                  "centroid": [round(float(v), 4) for v in c]}
                 for r, k, c in zip(patch_table(pm, pr, ids), own_n, own_centroids, strict=True)]
        tile_notices.append(list(pr.notices))
        for step, secs in {**pm.timings_s, **pr.timings_s}.items():
            timings[step] = round(timings.get(step, 0.0) + float(secs), 3)
        info = {"tile": [i, j], "core_points": int(core.sum()), "run_points": int(run.size),
                "patches": int(pm.n_patches)}
        tiles_info.append(info)
        if not largest or info["core_points"] > largest["points"]:
            largest = {"points": info["core_points"], "sigma_m": pm.patches.sigma_m,
                       "sigma_source": pm.patches.sigma_source, "t_min_s": pm.t_min_s,
                       "t_min_source": pm.t_min_source}
        offset += pm.n_patches
        logger.info("tile %d,%d: %d points (%d with the margin), %d patches", i, j, info["core_points"],
                    info["run_points"], pm.n_patches)
        del pm, pr, sub
    if progress is not None:
        progress("tile", 1.0)
    out = pmap.with_fields(patch=patch, pred=pred, confidence=conf)
    notices = merge_notices(tile_notices)
    t = pmap.times_s
    name = scan_field(pmap.fields)
    odd_arr = odd if has_odd else None
    full = {
        "map": pmap.source,
        "n_points": n,
        "n_patches": len(rows),
        "points_in_patches": int((patch >= 0).sum()),
        "sigma_m": largest.get("sigma_m"),
        "sigma_source": largest.get("sigma_source"),
        "t_min_s": largest.get("t_min_s"),
        "t_min_source": largest.get("t_min_source"),
        "model_version": model.version,
        "patch_counts": {str(c): sum(1 for r in rows if r["pred"] == c) for c in (1, 2, 3)},
        "point_counts": {str(c): int((pred == c).sum()) for c in (0, 1, 2, 3)},
        "notices": notices,
        "timings_s": timings,
        "time_windows": None if t is None else windows_of_points(t, pred, odd_arr,
                                                                 revisited if has_revisit else None),
        "scans": None if name is None else summarize_scans(name, pmap.fields[name], pred, odd_arr, t),
        "regions": _regions(pmap, out.fields["patch"], pred, rows, odd_arr),
        "tiles": {"tile_m": float(tile_m), "margin_m": float(margin_m), "count": len(tiles_info),
                  "each": tiles_info},
        "patches": rows,
    }
    return out, full
