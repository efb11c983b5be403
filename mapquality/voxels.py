"""Voxel grid bookkeeping: integer cell keys, per-cell moments and neighbour look-ups.

Everything here is vectorised over cells or points; the only Python loops run over the 27
neighbour offsets of a cell (building a grid's neighbour table once), the columns of an array,
and the O(log n) rounds of :func:`connected_components`. Large (N, 3) temporaries are avoided or
updated in place where it does not change a result: on a map of a million points each one costs
page faults as well as the arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, overload

import numpy as np

from mapquality.errors import SegmentationError


def coordinate_hash(pts: np.ndarray) -> np.ndarray:
    """(N,) uint64 hash of each row's bits ((N, k) float64; equal rows, equal hash): an
    order-free, well-mixed key of a point (a pseudo-random pick among points, duplicates)."""
    bits = np.ascontiguousarray(pts, dtype=np.float64).view(np.uint64).reshape(pts.shape[0], -1)
    h = np.zeros(bits.shape[0], dtype=np.uint64)
    for k in range(bits.shape[1]):  # column by column, each mixed (splitmix64's finaliser)
        h ^= bits[:, k]
        h *= np.uint64(0x9E3779B97F4A7C15)
        h ^= h >> np.uint64(29)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(32)
    return h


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


#: A grid's key -> cell table is dense (one int32 per key of the bounding box) when the box has at
#: most max(DENSE_MIN_KEYS, DENSE_KEYS_PER_CELL * C) keys; otherwise look-ups binary-search the keys.
DENSE_MIN_KEYS = 1 << 22
DENSE_KEYS_PER_CELL = 16


@dataclass(eq=False)
class VoxelGrid:
    """Points binned into cubic cells of side ``size`` (metres).

    Attributes:
        size: cell side, metres.
        origin: (3,) float64 corner of cell (0, 0, 0), metres.
        dims: (3,) int64 number of cells along x, y, z *including* a one-cell margin on each side,
            so that every neighbour offset of an occupied cell has a valid key.
        keys: (C,) int64 sorted linear keys of the C occupied cells.
        ijk: (C, 3) int64 integer coordinates of the occupied cells (margin included).
        order: (N,) int64 point indices grouped by cell.
        starts: (C + 1,) int64; cell c's points are ``order[starts[c]:starts[c + 1]]``.
        counts: (C,) int64 points per cell.
        cell_of_point: (N,) int64 index into ``keys`` of each point's cell (computed on first
            use: a scatter over all points that most grids never need).
    """

    size: float
    origin: np.ndarray
    dims: np.ndarray
    keys: np.ndarray
    ijk: np.ndarray
    order: np.ndarray
    starts: np.ndarray
    counts: np.ndarray
    _cell_of_point: np.ndarray | None = field(default=None, repr=False)
    _table: np.ndarray | None = field(default=None, repr=False)
    _neighbours: np.ndarray | None = field(default=None, repr=False)

    @property
    def n_cells(self) -> int:
        return int(self.keys.shape[0])

    @property
    def cell_of_point(self) -> np.ndarray:
        if self._cell_of_point is None:
            cop = np.empty(self.order.shape[0], dtype=np.int64)
            cop[self.order] = self.cell_sorted()
            self._cell_of_point = cop
        return self._cell_of_point

    def cell_sorted(self) -> np.ndarray:
        """(N,) int64 cell index of each point in ``order`` (ascending)."""
        return np.repeat(np.arange(self.n_cells, dtype=np.int64), self.counts)

    def offset_keys(self, offset: np.ndarray) -> np.int64:
        """Linear key delta of an integer (3,) offset."""
        dy, dz = int(self.dims[1]), int(self.dims[2])
        return np.int64((int(offset[0]) * dy + int(offset[1])) * dz + int(offset[2]))

    def find(self, query: np.ndarray) -> np.ndarray:
        """Cell index (int32) of each query key, -1 where that cell is empty.

        Queries must lie in ``[0, prod(dims))`` (an occupied cell's key plus a neighbour offset
        always does, thanks to the margin). A dense key -> cell table when the grid's box has
        few enough keys (:data:`DENSE_MIN_KEYS`, :data:`DENSE_KEYS_PER_CELL`), else a binary
        search of ``keys``.
        """
        C = self.n_cells
        n_keys = int(self.dims[0]) * int(self.dims[1]) * int(self.dims[2])
        if self._table is None and n_keys <= max(DENSE_MIN_KEYS, DENSE_KEYS_PER_CELL * C):
            table = np.full(n_keys, -1, dtype=np.int32)
            table[self.keys] = np.arange(C, dtype=np.int32)
            self._table = table
        if self._table is not None:
            return self._table[query]
        pos = np.minimum(np.searchsorted(self.keys, query), C - 1)
        return np.where(self.keys[pos] == query, pos, -1).astype(np.int32)

    def neighbours(self) -> np.ndarray:
        """(27, C) int32: row j holds, for each cell, the index of the cell at offset
        ``OFFSETS_27[j]`` (row 0: the cell itself), -1 where that cell is empty. Computed once
        per grid."""
        if self._neighbours is None:
            nb = np.empty((27, self.n_cells), dtype=np.int32)
            for j, off in enumerate(OFFSETS_27):
                nb[j] = self.find(self.keys + self.offset_keys(off))
            self._neighbours = nb
        return self._neighbours


def col_min(a: np.ndarray) -> np.ndarray:
    """Column minima of an (N, k) array (``a.min(axis=0)``, several times faster for C order)."""
    return np.array([a[:, j].min() for j in range(a.shape[1])], dtype=a.dtype)


def col_max(a: np.ndarray) -> np.ndarray:
    """Column maxima of an (N, k) array (``a.max(axis=0)``, several times faster for C order)."""
    return np.array([a[:, j].max() for j in range(a.shape[1])], dtype=a.dtype)


def unique_sorted(a: np.ndarray) -> np.ndarray:
    """Sorted distinct values of an integer array, by a sort (``np.unique``'s hash table is an
    order of magnitude slower on ~10^6 distinct int64 keys in numpy 2.4)."""
    s = np.sort(a)
    if s.size == 0:
        return s
    keep = np.empty(s.shape[0], dtype=bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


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
    N = pts.shape[0]
    lo = col_min(pts)
    origin = lo - size  # one margin cell below
    # the cell index floor((x - origin) / size) grows with x, so its maximum is that of the
    # largest coordinate: the grid's extent is known before the per-point pass
    hi = np.floor((col_max(pts) - origin) / size).astype(np.int64)
    dims = hi + 2  # one margin cell above
    n_keys = float(dims[0]) * float(dims[1]) * float(dims[2])
    if n_keys >= 2.0**62:
        raise SegmentationError(
            f"map extent {np.ptp(pts, axis=0).max():.4g} m is too large for a {size} m voxel grid "
            f"(expected at most ~1.6e6 cells per axis): use a larger voxel_size_m"
        )
    # integer keys column by column, in int32 when they fit (half the memory and sort work), with
    # one float buffer: a chain of (N, 3) temporaries would cost ~3x the memory traffic
    kt = np.dtype(np.int32) if n_keys < 2.0**31 else np.dtype(np.int64)
    t = np.empty(N)
    key = np.zeros(N, dtype=kt)
    for a in range(3):
        np.subtract(pts[:, a], origin[a], out=t)
        t /= size
        np.floor(t, out=t)
        if a:
            np.multiply(key, int(dims[a]), out=key)
        np.add(key, t.astype(kt), out=key)
    del t
    order = np.argsort(key)
    ks = key[order]
    first = np.empty(ks.shape[0], dtype=bool)
    first[0] = True
    np.not_equal(ks[1:], ks[:-1], out=first[1:])
    starts_only = np.flatnonzero(first)
    keys = ks[starts_only].astype(np.int64)
    C = keys.shape[0]
    starts = np.empty(C + 1, dtype=np.int64)
    starts[:C] = starts_only
    starts[C] = ks.shape[0]
    counts = np.diff(starts)
    cijk = np.stack(
        [keys // (dims[1] * dims[2]), (keys // dims[2]) % dims[1], keys % dims[2]], axis=1
    )
    return VoxelGrid(
        size=float(size),
        origin=origin,
        dims=dims.astype(np.int64),
        keys=keys,
        ijk=cijk,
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
        order=order,
        starts=starts,
        counts=counts,
        _cell_of_point=(
            None if grid._cell_of_point is None else coarse_of_fine[grid._cell_of_point]
        ),
    )


def sorted_group_moments(
    xyz_sorted: np.ndarray, starts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and covariance of contiguous groups (group g = rows ``starts[g]:starts[g+1]``).

    Two passes (centroids, then centred products), on a transposed copy so that every
    reduction runs over contiguous memory (~1.6x faster than reducing an (N, 6) array row-wise).

    Args:
        xyz_sorted: (M, 3) float64 points grouped contiguously.
        starts: (G + 1,) int64 group boundaries; every group non-empty.

    Returns:
        centroids (G, 3) and population covariances (G, 3, 3), float64.
    """
    counts = np.diff(starts)
    cnt = counts.astype(np.float64)
    xyz = np.ascontiguousarray(xyz_sorted.T)  # (3, M); no copy for a transposed (3, M) array
    cen = np.add.reduceat(xyz, starts[:-1], axis=1)
    cen /= cnt
    c = np.repeat(cen, counts, axis=1)
    np.subtract(xyz, c, out=c)
    cov = np.empty((cen.shape[1], 3, 3))
    prod = np.empty(c.shape[1])  # one product row at a time: a (6, M) array would be the peak
    for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)):
        np.multiply(c[i], c[j], out=prod)
        m = np.add.reduceat(prod, starts[:-1])
        m /= cnt
        cov[:, i, j] = m
        cov[:, j, i] = m
    return np.ascontiguousarray(cen.T), cov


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
    return group_moments_cols(np.ascontiguousarray(xyz.T), group, n_groups)


def group_moments_cols(
    xyz_t: np.ndarray, group: np.ndarray, n_groups: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`group_moments` of points given as a (3, M) array (rows x, y, z); the rows are
    centred in place."""
    counts = np.bincount(group, minlength=n_groups)
    cnt = np.maximum(counts, 1).astype(np.float64)
    c = xyz_t  # bincount wants contiguous weights: rows
    cen = np.empty((3, n_groups))
    for d in range(3):
        cen[d] = np.bincount(group, weights=c[d], minlength=n_groups) / cnt
        c[d] -= cen[d][group]
    cov = np.empty((n_groups, 3, 3))
    w = np.empty(c.shape[1])
    for i in range(3):
        for j in range(i, 3):
            np.multiply(c[i], c[j], out=w)
            v = np.bincount(group, weights=w, minlength=n_groups) / cnt
            cov[:, i, j] = v
            cov[:, j, i] = v
    return counts.astype(np.int64), np.ascontiguousarray(cen.T), cov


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
    # every root is its component's smallest node: number the roots in ascending order
    is_root = parent == np.arange(n, dtype=np.int64)
    rank = np.cumsum(is_root) - 1
    return int(is_root.sum()), rank[parent]


def _eigvals3(a: np.ndarray) -> np.ndarray:
    """(K, 3) ascending eigenvalues (clipped to >= 0) of symmetric 3x3 matrices, closed form."""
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
    evals = np.empty((a.shape[0], 3))
    evals[:, 2] = q + 2.0 * p * np.cos(phi)
    evals[:, 0] = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    evals[:, 1] = 3.0 * q - evals[:, 0] - evals[:, 2]
    return np.maximum(evals, 0.0, out=evals)


def _null_vector(a: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vector of the null space of ``a - lam I`` (K, 3), as the largest of the cross
    products of its rows, and whether that product was clearly non-zero (K,)."""
    m00, m11, m22 = a[:, 0, 0] - lam, a[:, 1, 1] - lam, a[:, 2, 2] - lam
    m01, m02, m12 = a[:, 0, 1], a[:, 0, 2], a[:, 1, 2]
    # rows r0 = (m00, m01, m02), r1 = (m01, m11, m12), r2 = (m02, m12, m22)
    c = np.empty((3, 3, a.shape[0]))  # candidate, component, matrix
    c[0, 0] = m01 * m12 - m02 * m11  # r0 x r1
    c[0, 1] = m02 * m01 - m00 * m12
    c[0, 2] = m00 * m11 - m01 * m01
    c[1, 0] = m01 * m22 - m02 * m12  # r0 x r2
    c[1, 1] = m02 * m02 - m00 * m22
    c[1, 2] = m00 * m12 - m01 * m02
    c[2, 0] = m11 * m22 - m12 * m12  # r1 x r2
    c[2, 1] = m12 * m02 - m01 * m22
    c[2, 2] = m01 * m12 - m11 * m02
    nrm = c[:, 0] * c[:, 0] + c[:, 1] * c[:, 1] + c[:, 2] * c[:, 2]  # (3, K)
    best = np.argmax(nrm, axis=0)
    cols = np.arange(a.shape[0])
    v = c[best, :, cols]  # (K, 3)
    nb = np.sqrt(nrm[best, cols])
    scale = m00 * m00 + m11 * m11 + m22 * m22 + 2.0 * (m01 * m01 + m02 * m02 + m12 * m12)
    ok = nb > 1e-10 * np.maximum(scale, 1e-300)
    v /= np.where(ok, nb, 1.0)[:, None]
    return v, ok


def smallest_eigvec(cov: np.ndarray, evals: np.ndarray | None = None) -> np.ndarray:
    """(K, 3) unit eigenvectors of the smallest eigenvalue (plane normals) of symmetric 3x3
    matrices, as in :func:`eigh3` but without the other two vectors. ``evals`` (K, 3) ascending
    may be passed when already known. Falls back to ``numpy.linalg.eigh`` where the smallest
    eigenvalue is repeated."""
    K = cov.shape[0]
    if K == 0:
        return np.zeros((0, 3))
    ev = _eigvals3(cov) if evals is None else evals
    v0, ok = _null_vector(cov, ev[:, 0])
    bad = np.flatnonzero(~ok)
    if bad.size:
        v0[bad] = np.linalg.eigh(cov[bad])[1][:, :, 0]
    return v0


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
    to ``numpy.linalg.eigh`` for those matrices only. :func:`smallest_eigvec` gives the first
    vector alone.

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
    evals = _eigvals3(a)
    if not vectors:
        return evals, None
    v0, ok0 = _null_vector(a, evals[:, 0])
    v2, ok2 = _null_vector(a, evals[:, 2])
    v2 -= np.einsum("ki,ki->k", v2, v0)[:, None] * v0  # re-orthogonalise
    n2 = np.sqrt(np.einsum("ki,ki->k", v2, v2))
    ok = ok0 & ok2 & (n2 > 0.5)
    v2 /= np.where(n2 > 0, n2, 1.0)[:, None]
    vecs = np.empty((K, 3, 3))
    vecs[:, :, 0] = v0
    vecs[:, :, 2] = v2
    vecs[:, 0, 1] = v2[:, 1] * v0[:, 2] - v2[:, 2] * v0[:, 1]  # v1 = v2 x v0
    vecs[:, 1, 1] = v2[:, 2] * v0[:, 0] - v2[:, 0] * v0[:, 2]
    vecs[:, 2, 1] = v2[:, 0] * v0[:, 1] - v2[:, 1] * v0[:, 0]
    bad = np.flatnonzero(~ok)
    if bad.size:
        ev_b, vec_b = np.linalg.eigh(a[bad])
        evals[bad] = np.maximum(ev_b, 0.0)
        vecs[bad] = vec_b
    return evals, vecs
