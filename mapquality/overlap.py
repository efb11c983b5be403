"""In-plane occupancy grids of the patches and the batched look-ups behind eq. 6's A and R.

Each patch's points are binned in its own plane, in its (u, v) basis around its centroid, into
square cells of side ``cell_m[p]``. A cell is *occupied* when at least one point falls in it, and
it remembers the mean 3D position of its points. Occupancy (not the convex hull) is what the
overlap of two patches is measured against: a hull fills the hole of a door recess, the grid
does not.

Everything is vectorised over cells and edges: the cells of many (source, target) patch pairs are
looked up in one ``searchsorted`` over the sorted integer keys of all occupied cells.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapquality.patches import PatchSet

#: Largest total number of grid slots kept as a dense occupancy bitmap (bytes = slots).
DENSE_SLOTS_MAX: int = 50_000_000


@dataclass(frozen=True)
class PatchCells:
    """Occupied in-plane cells of P patches.

    Attributes:
        cell_m: (P,) float64 cell side per patch, metres.
        cmin: (P, 2) int64 smallest (u, v) cell index of each patch.
        dims: (P, 2) int64 number of cells along u and v of each patch's grid.
        base: (P,) int64 first key of each patch's grid.
        keys: (C,) int64 sorted keys of the occupied cells (grouped by patch).
        cell_xyz: (C, 3) float64 mean 3D position of the points in each cell, metres.
        cell_count: (C,) int64 points per cell.
        start: (P + 1,) int64; patch p's cells are ``start[p]:start[p + 1]``.
        resid_mean: (C,) float64 mean signed distance of the cell's points to their own patch's
            plane, metres.
        resid_var: (C,) float64 variance of those distances within the cell, m^2.
        local_var: (C,) float64 smallest eigenvalue of the cell's own 3D point covariance (m^2):
            the thickness of a plane fitted to the cell alone; NaN for cells of < 4 points.
        dense: (S,) bool occupancy of every grid slot of all patches (fast look-ups), or None when
            the grids together exceed :data:`DENSE_SLOTS_MAX` slots (sorted-key look-ups then).
    """

    cell_m: np.ndarray
    cmin: np.ndarray
    dims: np.ndarray
    base: np.ndarray
    keys: np.ndarray
    cell_xyz: np.ndarray
    cell_count: np.ndarray
    start: np.ndarray
    resid_mean: np.ndarray
    resid_var: np.ndarray
    local_var: np.ndarray
    dense: np.ndarray | None = None

    @property
    def n_cells(self) -> np.ndarray:
        """(P,) int64 occupied cells per patch."""
        return np.diff(self.start)


def patch_cells(patches: PatchSet, points_xyz: np.ndarray, cell_m: np.ndarray) -> PatchCells:
    """Bin every patch's points into its in-plane occupancy grid.

    Args:
        patches: the patches.
        points_xyz: (N, 3) float64 metres, the points ``patches`` was built from.
        cell_m: (P,) float64 cell side per patch, metres, > 0.

    Returns:
        The occupied cells.
    """
    P = patches.n_patches
    pid = patches.patch_of_points()
    q = np.asarray(points_xyz, dtype=np.float64)[patches.order]
    r, u, v = patches.plane_coords(points_xyz)
    # the points in their patch's (u, v, normal) frame: orthonormal, so the per-cell covariance
    # below has the eigenvalues it has in map coordinates
    rel = (u, v, r)
    ij = np.floor(np.stack([u, v], axis=1) / cell_m[pid, None]).astype(np.int64)
    cmin = np.zeros((P, 2), dtype=np.int64)
    cmax = np.zeros((P, 2), dtype=np.int64)
    full = patches.n_points > 0
    if q.shape[0]:  # points are grouped by patch: reduce over each patch's run
        cmin[full] = np.minimum.reduceat(ij, patches.starts[:-1][full], axis=0)
        cmax[full] = np.maximum.reduceat(ij, patches.starts[:-1][full], axis=0)
    dims = cmax - cmin + 1
    base = np.zeros(P, dtype=np.int64)
    if P:
        np.cumsum((dims[:, 0] * dims[:, 1])[:-1], out=base[1:])
    loc = ij - cmin[pid]
    key = base[pid] + loc[:, 0] * dims[pid, 1] + loc[:, 1]
    keys, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    C = keys.shape[0]
    xyz = np.zeros((C, 3))
    for d in range(3):
        xyz[:, d] = np.bincount(inv, weights=q[:, d], minlength=C) / np.maximum(cnt, 1)
    nc = np.maximum(cnt, 1)
    r_mean = np.bincount(inv, weights=r, minlength=C) / nc
    r_var = np.maximum(np.bincount(inv, weights=r * r, minlength=C) / nc - r_mean**2, 0.0)
    # per-cell covariance from moments of the patch-centred coordinates (well conditioned)
    m1 = (
        np.stack([np.bincount(inv, weights=rel[a], minlength=C) for a in range(3)], axis=1)
        / nc[:, None]
    )
    cov = np.empty((C, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            v = (
                np.bincount(inv, weights=rel[a] * rel[b], minlength=C) / nc
                - m1[:, a] * m1[:, b]
            )
            cov[:, a, b] = v
            cov[:, b, a] = v
    local_var = np.linalg.eigvalsh(cov)[:, 0] if C else np.zeros(0)
    local_var = np.where(cnt >= 4, np.maximum(local_var, 0.0), np.nan)
    cell_patch = np.searchsorted(base, keys, side="right") - 1 if C else np.zeros(0, dtype=np.int64)
    # every grid has at least one slot, so the bases increase strictly
    start = np.zeros(P + 1, dtype=np.int64)
    np.cumsum(np.bincount(cell_patch, minlength=P), out=start[1:])
    total = int(base[-1] + dims[-1, 0] * dims[-1, 1]) if P else 0
    dense = None
    if total <= DENSE_SLOTS_MAX:
        dense = np.zeros(total, dtype=bool)
        dense[keys] = True
    return PatchCells(
        dense=dense,
        cell_m=np.asarray(cell_m, dtype=np.float64),
        cmin=cmin,
        dims=dims,
        base=base,
        keys=keys,
        cell_xyz=xyz,
        cell_count=cnt.astype(np.int64),
        start=start,
        resid_mean=r_mean,
        resid_var=r_var,
        local_var=local_var,
    )


def plane_coordinates(
    patches: PatchSet, target: np.ndarray, xyz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance to and in-plane (u, v) coordinates in each point's target patch plane.

    Args:
        patches: the patches.
        target: (m,) int64 patch id per point.
        xyz: (m, 3) float64 metres.

    Returns:
        d (m,) float64 metres along the target's normal, uv (m, 2) float64 metres.
    """
    rel = xyz - patches.centroids[target]
    d = np.einsum("mk,mk->m", rel, patches.normals[target])
    uv = np.einsum("mk,mjk->mj", rel, patches.basis_uv[target])
    return d, uv


def occupied(
    cells: PatchCells, target: np.ndarray, uv: np.ndarray, *, dilate: int = 0, erode: bool = False
) -> np.ndarray:
    """Whether in-plane positions fall on occupied cells of their target patch.

    Args:
        cells: the occupancy grids.
        target: (m,) int64 patch id per position.
        uv: (m, 2) float64 in-plane coordinates (metres) in the target's basis.
        dilate: with ``erode=False``: also accept occupied cells up to this many cells away
            (Chebyshev distance). With ``erode=True``: require *every* cell within that distance
            to be occupied (the position lies inside the surface, not on its rim).
        erode: see ``dilate``.

    Returns:
        (m,) bool.
    """
    ij = np.floor(uv / cells.cell_m[target, None]).astype(np.int64) - cells.cmin[target]
    dims = cells.dims[target]
    base = cells.base[target]
    hit = np.full(target.shape[0], erode, dtype=bool)
    if cells.keys.size == 0:
        return np.zeros(target.shape[0], dtype=bool)
    for du in range(-dilate, dilate + 1):
        for dv in range(-dilate, dilate + 1):
            iu = ij[:, 0] + du
            iv = ij[:, 1] + dv
            inside = (iu >= 0) & (iu < dims[:, 0]) & (iv >= 0) & (iv < dims[:, 1])
            key = np.where(inside, base + iu * dims[:, 1] + iv, 0)
            if cells.dense is not None:
                found = inside & cells.dense[key]
            else:
                pos = np.minimum(np.searchsorted(cells.keys, key), cells.keys.size - 1)
                found = inside & (cells.keys[pos] == key)
            if erode:
                hit &= found
            else:
                hit |= found
    return hit
