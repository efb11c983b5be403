"""Where the flagged data is: a classification's flagged points grouped into places.

A classification flags patches -- often hundreds, a few square metres each -- but someone fixing
a map thinks in places: the stretch of street a failed scan match doubled, the block a revisit
without its loop closure put twice. A **region** is a set of flagged points (``pred`` 2 or 3)
whose cells touch: the points are binned into cubes of :data:`REGION_CELL_M` (1 m) and cubes
that share a face, an edge or a corner (26-neighbours) are joined, so flagged patches a metre
or two apart, or separated by the unflagged points between them (a window, a gap in the
scan), are one region, and the two sides of a street are two. Local errors and loop closures
are joined only to their own kind: a revisit without its loop closure doubles a whole stretch of
the map, one region however large, and the failed scan matches within it stay places of their
own. A patch is in one region, that of most of its flagged points. Each region says what its
points are called, where it is (centroid in the file's frame and unit, extent in metres), how
far its copies are (the median copy offset of its points'
patches, when the classification has the second-layer evidence), when its data was built (the
passes over it: stretches of the recording :data:`PASS_GAP_S` apart, seconds from its start; a
revisit shows as two), how much of it is the odd one out where it is doubled (built in fewer
seconds of the recording than the copy over it: the likelier wrong side), and how much there is
to look at: regions are ranked by their points times p(suspicious), as the suspicious patches
are.

Vectorised: one ``np.unique`` over the cells and one connected-components pass over their
adjacency (13 neighbour offsets each way, looked up by ``np.searchsorted``).
"""

from __future__ import annotations

from collections.abc import Callable
from itertools import pairwise
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

#: Edge of the cubes whose touching makes flagged points one region, metres.
REGION_CELL_M = 1.0
#: A region's data is said to be built in passes: stretches of the recording this many seconds
#: or more apart (a revisit; a failed scan match and the data around it are one stretch), ...
PASS_GAP_S = 10.0
#: ... each holding at least this share of its points, the largest few.
PASS_MIN_SHARE = 0.1
PASSES_SHOWN = 3

# the 13 "forward" offsets of a cube's 26 neighbours (the other 13 are their negatives)
_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                     if (i, j, k) > (0, 0, 0)], dtype=np.int64)


def error_regions(
    points_xyz: np.ndarray,
    point_pred: np.ndarray,
    *,
    patch: np.ndarray | None = None,
    p_suspicious: np.ndarray | None = None,
    copy_offset_m: np.ndarray | None = None,
    times_s: np.ndarray | None = None,
    odd: np.ndarray | None = None,
    to_world: Callable[[np.ndarray], np.ndarray] | None = None,
    cell_m: float = REGION_CELL_M,
) -> tuple[list[dict[str, Any]], np.ndarray]:
    """The regions of the flagged points (module docstring).

    Args:
        points_xyz: (N, 3) float64 local coordinates, metres.
        point_pred: (N,) label per point (0 none, 1 plausible, 2 local error, 3 loop closure).
        patch: (N,) patch id per point (-1 = in no patch), for the patch counts and per-patch values.
        p_suspicious: (P,) per patch, for the ranking (None: every flagged point counts 1).
        copy_offset_m: (P,) per patch, the median offset of its copy (NaN: none).
        times_s: (N,) seconds, or None.
        odd: (N,) bool, the point's patch is the odd one out where it is doubled
            (:func:`mapquality.pipeline.odd_points`), or None.
        to_world: local (K, 3) -> world coordinates in the file's unit (None: as they are).
        cell_m: the cubes' edge, metres (> 0).

    Returns:
        (the regions, most suspicious points first, JSON-ready; (N,) int64 region index per point
        into that list, -1 for points in none).
    """
    pts = np.asarray(points_xyz, dtype=np.float64)
    pred = np.asarray(point_pred)
    n = pts.shape[0]
    region = np.full(n, -1, dtype=np.int64)
    flagged = np.flatnonzero(pred >= 2)
    if flagged.size == 0:
        return [], region
    cells = np.floor(pts[flagged] / float(cell_m)).astype(np.int64)
    cells -= cells.min(axis=0) - 1  # >= 1: a neighbour offset never wraps below 0
    span = cells.max(axis=0) + 2
    # the cause is a fourth coordinate: cells of local errors and of loop closures do not join
    cause = (pred[flagged] == 3).astype(np.int64)
    key = ((cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]) * 2 + cause
    ukey, inverse = np.unique(key, return_inverse=True)
    inverse = inverse.reshape(-1)
    ucause, ucell = ukey % 2, ukey // 2
    uc = np.stack([ucell // (span[1] * span[2]), (ucell // span[2]) % span[1], ucell % span[2]], axis=1)
    rows, cols = [np.arange(ukey.size)], [np.arange(ukey.size)]
    for off in _OFFSETS:
        nb = uc + off
        nkey = ((nb[:, 0] * span[1] + nb[:, 1]) * span[2] + nb[:, 2]) * 2 + ucause
        pos = np.clip(np.searchsorted(ukey, nkey), 0, ukey.size - 1)
        hit = ukey[pos] == nkey
        rows.append(np.flatnonzero(hit))
        cols.append(pos[hit])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(r.size, dtype=np.int8), (r, c)), shape=(ukey.size, ukey.size))
    n_comp, comp_of_cell = connected_components(graph, directed=False)
    comp = comp_of_cell[inverse]  # per flagged point

    pid = None if patch is None else np.asarray(patch, dtype=np.int64)[flagged]
    if pid is not None and np.any(pid >= 0):
        # a patch is in one place: the region of most of its flagged points (a few of its points
        # more than a cell from the rest made places of a point or two, "1 points, 0 x 0 m",
        # with no patch to select)
        inp = pid >= 0
        key2 = pid[inp] * n_comp + comp[inp]
        uk, cnt = np.unique(key2, return_counts=True)
        up, uc2 = uk // n_comp, uk % n_comp
        best = np.lexsort((uc2, -cnt, up))  # per patch: most points first, then the lower region
        first = np.r_[True, up[best][1:] != up[best][:-1]]
        home = np.zeros(int(up.max()) + 1, dtype=np.int64)
        home[up[best][first]] = uc2[best][first]
        comp = comp.copy()
        comp[inp] = home[pid[inp]]
        _, comp = np.unique(comp, return_inverse=True)
        comp = comp.reshape(-1)
        n_comp = int(comp.max()) + 1
    weight = np.ones(flagged.size)
    if p_suspicious is not None and pid is not None:
        ps = np.asarray(p_suspicious, dtype=np.float64)
        weight = np.where(pid >= 0, ps[np.clip(pid, 0, None)], 1.0)
    score = np.bincount(comp, weights=weight, minlength=n_comp)
    order = np.argsort(-score, kind="stable")
    rank = np.empty(n_comp, dtype=np.int64)
    rank[order] = np.arange(n_comp)
    region[flagged] = rank[comp]

    t = None if times_s is None else np.asarray(times_s, dtype=np.float64)
    t0 = None if t is None else float(t.min())
    fp = pred[flagged]
    by = np.argsort(comp, kind="stable")
    starts = np.searchsorted(comp[by], np.arange(n_comp + 1))
    out: list[dict[str, Any]] = []
    for k, cmp in enumerate(order):
        members = by[starts[cmp]:starts[cmp + 1]]  # positions into ``flagged``
        xyz = pts[flagged[members]]
        centre = xyz.mean(axis=0)
        world = centre if to_world is None else np.asarray(to_world(centre[None, :]))[0]
        local = float(np.mean(fp[members] == 2))
        row: dict[str, Any] = {
            "region": k + 1,
            "n_points": int(members.size),
            "label": 2 if local >= 0.5 else 3,
            "local_share": round(local, 4),
            "loop_share": round(1.0 - local, 4),
            "centroid": [round(float(v), 4) for v in world],
            "extent_m": [round(float(v), 2) for v in xyz.max(axis=0) - xyz.min(axis=0)],
            "score": round(float(score[cmp]), 2),
        }
        if pid is not None:
            own = pid[members]
            own = own[own >= 0]
            row["n_patches"] = int(np.unique(own).size)
            if copy_offset_m is not None and own.size:
                off = np.asarray(copy_offset_m, dtype=np.float64)[own]
                off = off[np.isfinite(off)]
                row["copy_offset_m"] = round(float(np.median(off)), 4) if off.size else None
        if odd is not None:
            row["odd_share"] = round(float(np.mean(np.asarray(odd)[flagged[members]])), 4)
        if t is not None and t0 is not None:
            row["built_from_start_s"] = [[round(a - t0, 3), round(b - t0, 3)] for a, b in _passes(t[flagged[members]])]
        out.append(row)
    return out, region


def _passes(times: np.ndarray) -> list[tuple[float, float]]:
    """The stretches of the recording a region's points were built in: its times cut where
    :data:`PASS_GAP_S` or more pass without one, the stretches holding at least
    :data:`PASS_MIN_SHARE` of them (at most :data:`PASSES_SHOWN`, the largest), in time order."""
    ts = np.sort(times)
    cut = np.flatnonzero(np.diff(ts) >= PASS_GAP_S) + 1
    bounds = np.concatenate([[0], cut, [ts.size]])
    runs = [(int(b - a), float(ts[a]), float(ts[b - 1])) for a, b in pairwise(bounds)]
    big = [r for r in runs if r[0] >= PASS_MIN_SHARE * ts.size] or [max(runs)]
    big = sorted(big, key=lambda r: -r[0])[:PASSES_SHOWN]
    return sorted((a, b) for _, a, b in big)


def format_extent(extent_m: list[float]) -> str:
    """A region's extent for people: ``3.4 x 1 x 0.5 m`` (tenths under 10 m, whole metres above;
    a place 0.1 m deep does not read as 0 m)."""
    def metres(v: float) -> str:
        text = f"{v:.1f}" if v < 9.95 else f"{v:.0f}"
        return text.removesuffix(".0")

    return " x ".join(metres(float(v)) for v in extent_m) + " m"


def describe(row: dict[str, Any]) -> str:
    """One region in words, as ``classify`` prints it."""
    from mapquality.labels import LABEL_SHORT_NAMES

    main, other = (("local_share", "loop_share") if row["label"] == 2 else ("loop_share", "local_share"))
    other_name = LABEL_SHORT_NAMES[3 if row["label"] == 2 else 2]
    x, y, z = row["centroid"]
    mixed = f" ({row[main]:.0%} of its points, {row[other]:.0%} {other_name})" if row[other] >= 0.005 else ""
    text = (f"region {row['region']}: {LABEL_SHORT_NAMES[row['label']]}{mixed}, {row['n_points']:,} points"
            + (f" in {row['n_patches']:,} patch{'es' if row['n_patches'] != 1 else ''}" if "n_patches" in row else "")
            + f" around ({x:.1f}, {y:.1f}, {z:.1f}), {format_extent(row['extent_m'])}")
    if row.get("copy_offset_m") is not None:
        text += f"; copies {100 * row['copy_offset_m']:.0f} cm off (median)"
    if row.get("odd_share") is not None:
        text += f"; {row['odd_share']:.0%} of it the odd one out"
    if row.get("built_from_start_s"):
        text += "; built " + " and ".join(f"{a:.1f}-{b:.1f} s" for a, b in row["built_from_start_s"]) + " from the start"
    return text
