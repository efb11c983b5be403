"""Voxel grid bookkeeping: integer cell keys, per-cell moments and neighbour look-ups.

Everything here is vectorised over cells or points; the only Python loops run over the 27 (or 13)
neighbour offsets of a cell.
"""

from __future__ import annotations

from typing import Literal, overload

from dataclasses import dataclass

import numpy as np

from mapquality.errors import SegmentationError

#: The 26 neighbour offsets (face, edge and vertex neighbours) plus (0, 0, 0) first.
OFFSETS_27: np.ndarray = np.array(
    [(0, 0, 0)]
    + [
        (i, j, k)
        for i in (-1, 0, 1)
        for j in (-1, 0, 1)
        for k in (-1, 0, 1)
        if (i, j, k) != (0, 0, 0)
    ],
    dtype=np.int64,
)

#: The 13 lexicographically positive offsets: each unordered neighbour pair is visited once.
OFFSETS_13: np.ndarray = np.array(
    [o for o in OFFSETS_27[1:].tolist() if tuple(o) > (0, 0, 0)], dtype=np.int64
)


@dataclass
class VoxelGrid:
    """Points binned into cubic cells of side ``size`` (metres).

    Attributes:
        size: cell side, metres.
        origin: (3,) float64 corner of cell (0, 0, 0), metres.
        dims: (3,) int64 number of cells along x, y, z *including* a one-cell margin on each side,
            so that every neighbour offset of an occupied cell has a valid key.
        keys: (C,) int64 sorted linear keys of the C occupied cells.
        ijk: (C, 3) int64 integer coordinates of the occupied cells (margin included).
        cell_of_point: (N,) int64 index into ``keys`` of each point's cell.
        order: (N,) int64 point indices grouped by cell.
        starts: (C + 1,) int64; cell c's points are ``order[starts[c]:starts[c + 1]]``.
        counts: (C,) int64 points per cell.
    """

    size: float
    origin: np.ndarray
    dims: np.ndarray
    keys: np.ndarray
    ijk: np.ndarray
    cell_of_point: np.ndarray
    order: np.ndarray
    starts: np.ndarray
    counts: np.ndarray

    @property
    def n_cells(self) -> int:
        return int(self.keys.shape[0])

    def offset_keys(self, offset: np.ndarray) -> np.int64:
        """Linear key delta of an integer (3,) offset."""
        dy, dz = int(self.dims[1]), int(self.dims[2])
        return np.int64((int(offset[0]) * dy + int(offset[1])) * dz + int(offset[2]))


def voxelize(points_xyz: np.ndarray, size: float) -> VoxelGrid:
    """Bin points into cubic cells.

    Args:
        points_xyz: (N, 3) float64 metres, N >= 1, finite.
        size: cell side in metres, > 0.

    Returns:
        The grid of occupied cells.

    Raises:
        SegmentationError: the grid would need more cells than an int64 key can number.
    """
    pts = points_xyz
    lo = pts.min(axis=0)
    origin = lo - size  # one margin cell below
    ijk = np.floor((pts - origin) / size).astype(np.int64)
    dims = ijk.max(axis=0) + 2  # one margin cell above
    if float(dims[0]) * float(dims[1]) * float(dims[2]) >= 2.0**62:
        raise SegmentationError(
            f"map extent {np.ptp(pts, axis=0).max():.4g} m is too large for a {size} m voxel grid "
            f"(expected at most ~1.6e6 cells per axis): use a larger voxel_size_m"
        )
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(key)
    ks = key[order]
    first = np.empty(ks.shape[0], dtype=bool)
    first[0] = True
    np.not_equal(ks[1:], ks[:-1], out=first[1:])
    starts_only = np.flatnonzero(first)
    keys = ks[starts_only]
    C = keys.shape[0]
    starts = np.empty(C + 1, dtype=np.int64)
    starts[:C] = starts_only
    starts[C] = ks.shape[0]
    counts = np.diff(starts)
    cell_sorted = np.repeat(np.arange(C, dtype=np.int64), counts)
    cell_of_point = np.empty_like(cell_sorted)
    cell_of_point[order] = cell_sorted
    cijk = np.stack(
        [keys // (dims[1] * dims[2]), (keys // dims[2]) % dims[1], keys % dims[2]], axis=1
    )
    return VoxelGrid(
        size=float(size),
        origin=origin,
        dims=dims.astype(np.int64),
        keys=keys,
        ijk=cijk,
        cell_of_point=cell_of_point,
        order=order.astype(np.int64),
        starts=starts,
        counts=counts.astype(np.int64),
    )


def coarsen(grid: VoxelGrid, factor: int) -> VoxelGrid:
    """The grid with cells ``factor`` times larger, built from ``grid`` without re-sorting points.

    Coarse cells start at the points' minimum corner, as ``voxelize(points, size * factor)``
    would place them (fine cell ``ijk`` goes to ``(ijk - 1) // factor + 1``: both grids keep one
    margin cell).
    """
    cijk = (grid.ijk - 1) // factor + 1
    dims = cijk.max(axis=0) + 2
    ckey = (cijk[:, 0] * dims[1] + cijk[:, 1]) * dims[2] + cijk[:, 2]
    fo = np.argsort(ckey, kind="stable")  # fine cells grouped by coarse cell
    ks = ckey[fo]
    first = np.ones(ks.shape[0], dtype=bool)
    first[1:] = ks[1:] != ks[:-1]
    keys = ks[first]
    C = keys.shape[0]
    coarse_of_fine = np.empty(grid.n_cells, dtype=np.int64)
    coarse_of_fine[fo] = np.cumsum(first) - 1
    counts = np.bincount(coarse_of_fine, weights=grid.counts, minlength=C).astype(np.int64)
    starts = np.zeros(C + 1, dtype=np.int64)
    np.cumsum(counts, out=starts[1:])
    # points of the fine cells in coarse order: concatenate the fine ranges in order fo
    fc = grid.counts[fo]
    src_start = grid.starts[:-1][fo]
    blk = np.zeros(fo.shape[0], dtype=np.int64)
    np.cumsum(fc[:-1], out=blk[1:])
    pos = np.arange(grid.order.shape[0], dtype=np.int64) - np.repeat(blk - src_start, fc)
    order = grid.order[pos]
    return VoxelGrid(
        size=grid.size * factor,
        origin=grid.origin + grid.size - grid.size * factor,
        dims=dims.astype(np.int64),
        keys=keys,
        ijk=np.stack([keys // (dims[1] * dims[2]), (keys // dims[2]) % dims[1], keys % dims[2]], 1),
        cell_of_point=coarse_of_fine[grid.cell_of_point],
        order=order,
        starts=starts,
        counts=counts,
    )


def sorted_group_moments(
    xyz_sorted: np.ndarray, starts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and covariance of contiguous groups (group g = rows ``starts[g]:starts[g+1]``).

    Args:
        xyz_sorted: (M, 3) float64 points grouped contiguously.
        starts: (G + 1,) int64 group boundaries; every group non-empty.

    Returns:
        centroids (G, 3) and population covariances (G, 3, 3), float64.
    """
    counts = np.diff(starts)
    cnt = counts.astype(np.float64)[:, None]
    cen = np.add.reduceat(xyz_sorted, starts[:-1], axis=0) / cnt
    c = xyz_sorted - np.repeat(cen, counts, axis=0)
    prod = np.empty((c.shape[0], 6))
    iu = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
    for col, (i, j) in enumerate(iu):
        np.multiply(c[:, i], c[:, j], out=prod[:, col])
    m = np.add.reduceat(prod, starts[:-1], axis=0) / cnt
    cov = np.empty((cen.shape[0], 3, 3))
    for col, (i, j) in enumerate(iu):
        cov[:, i, j] = m[:, col]
        cov[:, j, i] = m[:, col]
    return cen, cov


def group_moments(
    xyz: np.ndarray, group: np.ndarray, n_groups: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Count, centroid and covariance of points per group (two passes, centred, float64).

    Args:
        xyz: (M, 3) float64 points.
        group: (M,) int64 group id in [0, n_groups).
        n_groups: number of groups G.

    Returns:
        counts (G,) int64, centroids (G, 3) float64, covariances (G, 3, 3) float64 (population,
        i.e. divided by the count; zero for empty groups).
    """
    counts = np.bincount(group, minlength=n_groups)
    cnt = np.maximum(counts, 1).astype(np.float64)
    cen = np.empty((n_groups, 3))
    for d in range(3):
        cen[:, d] = np.bincount(group, weights=xyz[:, d], minlength=n_groups) / cnt
    c = xyz - cen[group]
    cov = np.empty((n_groups, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            v = np.bincount(group, weights=c[:, i] * c[:, j], minlength=n_groups) / cnt
            cov[:, i, j] = v
            cov[:, j, i] = v
    return counts.astype(np.int64), cen, cov


def lookup(
    sorted_keys: np.ndarray, query: np.ndarray, max_dup: int
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Find entries of ``sorted_keys`` equal to each query key (at most ``max_dup`` per key).

    Args:
        sorted_keys: (K,) int64 ascending, each value repeated at most ``max_dup`` times.
        query: (Q,) int64.
        max_dup: the largest repetition count.

    Returns:
        ``max_dup`` pairs ``(query_index, key_index)`` of matching positions.
    """
    pos = np.searchsorted(sorted_keys, query, side="left")
    out = []
    K = sorted_keys.shape[0]
    for r in range(max_dup):
        p = pos + r
        ok = p < K
        qi = np.flatnonzero(ok)
        hit = sorted_keys[p[qi]] == query[qi]
        qi = qi[hit]
        out.append((qi, p[qi]))
    return out


def connected_components(n: int, ei: np.ndarray, ej: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of an undirected graph on nodes ``0..n-1`` with edges ``(ei, ej)``.

    Vectorised min-label hooking with pointer jumping: each round hooks every tree root to the
    smallest root it shares an edge with, then compresses paths; every round at least halves the
    number of trees of each component, so there are O(log n) rounds. Components are numbered by
    their smallest node (as ``scipy.sparse.csgraph.connected_components`` numbers them), without
    importing scipy.sparse (a quarter of a second on the ``mapquality segment`` path).

    Args:
        n: number of nodes.
        ei, ej: (E,) int64 edge end points in ``[0, n)``.

    Returns:
        ``(n_components, label)`` with label (n,) int64 in ``[0, n_components)``.
    """
    parent = np.arange(n, dtype=np.int64)
    ei = np.asarray(ei, dtype=np.int64)
    ej = np.asarray(ej, dtype=np.int64)
    while ei.size:
        pi, pj = parent[ei], parent[ej]
        differ = pi != pj
        if not differ.any():
            break
        pi, pj = pi[differ], pj[differ]
        ei, ej = ei[differ], ej[differ]  # edges inside one tree never matter again
        np.minimum.at(parent, np.maximum(pi, pj), np.minimum(pi, pj))
        while True:  # pointer jumping until every node points at its root
            pp = parent[parent]
            if np.array_equal(pp, parent):
                break
            parent = pp
    roots, label = np.unique(parent, return_inverse=True)
    return int(roots.shape[0]), label.astype(np.int64).reshape(-1)


@overload
def eigh3(cov: np.ndarray, vectors: Literal[True] = ...) -> tuple[np.ndarray, np.ndarray]: ...
@overload
def eigh3(cov: np.ndarray, vectors: Literal[False]) -> tuple[np.ndarray, None]: ...
def eigh3(cov: np.ndarray, vectors: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Eigen-decomposition of many symmetric 3x3 matrices in closed form (vectorised).

    ``numpy.linalg.eigh`` calls LAPACK once per matrix; for ~10^5 cells this closed form is
    several times faster. Eigenvalues by the trigonometric solution of the characteristic cubic
    (Smith 1961), clipped to >= 0 (covariances); the eigenvector of the smallest eigenvalue as
    the largest cross product of two rows of ``cov - lambda_0 I`` (exact up to rounding when
    ``lambda_0`` is separated from ``lambda_1``, i.e. for the planar cells where it matters), that
    of the largest likewise, and the middle one as their cross product. Where a cross product
    vanishes (repeated eigenvalues, e.g. isotropic or single-point cells), the result falls back
    to ``numpy.linalg.eigh`` for those matrices only.

    Args:
        cov: (K, 3, 3) float64 symmetric matrices.
        vectors: also return eigenvectors.

    Returns:
        eigenvalues (K, 3) ascending, and (K, 3, 3) eigenvectors as columns (or None).
    """
    a = cov
    K = a.shape[0]
    if K == 0:
        return np.zeros((0, 3)), (np.zeros((0, 3, 3)) if vectors else None)
    a00, a11, a22 = a[:, 0, 0], a[:, 1, 1], a[:, 2, 2]
    a01, a02, a12 = a[:, 0, 1], a[:, 0, 2], a[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    safe = p > 0
    ip = np.where(safe, 1.0 / np.where(safe, p, 1.0), 0.0)
    c00, c11, c22 = b00 * ip, b11 * ip, b22 * ip
    c01, c02, c12 = a01 * ip, a02 * ip, a12 * ip
    det = c00 * (c11 * c22 - c12 * c12) - c01 * (c01 * c22 - c12 * c02) + c02 * (c01 * c12 - c11 * c02)
    r = np.clip(det / 2.0, -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    l2 = q + 2.0 * p * np.cos(phi)
    l0 = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    l1 = 3.0 * q - l0 - l2
    evals = np.maximum(np.stack([l0, l1, l2], axis=1), 0.0)
    if not vectors:
        return evals, None

    def null_vec(lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m = a - lam[:, None, None] * np.eye(3)
        r0, r1, r2 = m[:, 0], m[:, 1], m[:, 2]
        cands = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], axis=1)
        nrm = np.einsum("kci,kci->kc", cands, cands)
        best = np.argmax(nrm, axis=1)
        v = cands[np.arange(K), best]
        nb = np.sqrt(nrm[np.arange(K), best])
        scale = np.einsum("kij,kij->k", m, m)  # squared Frobenius norm of m
        ok = nb > 1e-10 * np.maximum(scale, 1e-300)
        v = v / np.where(ok, nb, 1.0)[:, None]
        return v, ok

    v0, ok0 = null_vec(evals[:, 0])
    v2, ok2 = null_vec(evals[:, 2])
    v2 = v2 - np.einsum("ki,ki->k", v2, v0)[:, None] * v0  # re-orthogonalise
    n2 = np.linalg.norm(v2, axis=1)
    ok = ok0 & ok2 & (n2 > 0.5)
    v2 = v2 / np.where(n2 > 0, n2, 1.0)[:, None]
    v1 = np.cross(v2, v0)
    vecs = np.stack([v0, v1, v2], axis=2)
    bad = np.flatnonzero(~ok)
    if bad.size:
        ev_b, vec_b = np.linalg.eigh(a[bad])
        evals[bad] = np.maximum(ev_b, 0.0)
        vecs[bad] = vec_b
    return evals, vecs
