"""Plane patches: the CRF's nodes, with every per-patch statistic the later stages use.

A :class:`PatchSet` is built from a per-point patch assignment (``-1`` = not in a patch) by
:func:`build_patches`. Statistics are computed exactly from all of a patch's points:

* plane: centroid and PCA normal (eigenvector of the smallest covariance eigenvalue), oriented so
  that ``normal[2] >= 0`` (ties broken towards +x, then +y) for a deterministic sign; ``offset`` is
  ``normal . centroid`` so the plane is ``{x : normal . x = offset}``;
* ``mse``: mean squared point-to-plane distance (eq. 5's denominator of x1);
* ``hull_volume``: volume of the 3D convex hull (eq. 5's V); 0 for coplanar or fewer than 4 points;
* ``xy_hull_area``: area of the 2D convex hull of the points projected to the XY plane (eq. 5's A);
  0 when those projections are collinear (a vertical wall seen edge-on from above);
* ``polygons``: the in-plane 2D convex hull, in the patch's own (u, v) basis, metres from the
  centroid; ``plane_area`` is its area;
* time mean and (population) variance, when times are given (eq. 7).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

logger = logging.getLogger(__name__)


@dataclass
class PatchSet:
    """P plane patches over a map of N points.

    Attributes:
        assignment: (N,) int32, patch id of each point, -1 = in no patch.
        order: (M,) int64, indices of the M assigned points, grouped by patch.
        starts: (P + 1,) int64; patch p's points are ``order[starts[p]:starts[p + 1]]``.
        n_points: (P,) int64 points per patch.
        centroids: (P, 3) float64 metres, local map frame.
        normals: (P, 3) float64 unit normals, ``normal[2] >= 0``.
        offsets: (P,) float64 metres, plane ``normal . x = offset``.
        basis_uv: (P, 2, 3) float64, orthonormal in-plane axes u and v (rows).
        eigenvalues: (P, 3) float64 covariance eigenvalues, ascending (m^2).
        mse: (P,) float64 mean squared point-to-plane distance (m^2).
        hull_volume: (P,) float64 3D convex-hull volume (m^3).
        xy_hull_area: (P,) float64 area of the XY-projected 2D hull (m^2).
        plane_area: (P,) float64 area of the in-plane 2D hull (m^2).
        polygons: P arrays (K, 2) float64, in-plane hull vertices (counter-clockwise) in (u, v)
            metres relative to the centroid.
        bbox_min, bbox_max: (P, 3) float64 axis-aligned bounds.
        time_mean, time_var: (P,) float64 seconds / seconds^2, or None without times.
        time_min, time_max: (P,) float64 seconds, or None without times.
        sigma_m: the range-noise sigma the segmentation used (metres), if known.
        sigma_source: ``"config"`` or ``"estimated"`` (or ``""`` when not from segmentation).
    """

    assignment: np.ndarray
    order: np.ndarray
    starts: np.ndarray
    n_points: np.ndarray
    centroids: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray
    basis_uv: np.ndarray
    eigenvalues: np.ndarray
    mse: np.ndarray
    hull_volume: np.ndarray
    xy_hull_area: np.ndarray
    plane_area: np.ndarray
    polygons: list[np.ndarray]
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    time_mean: np.ndarray | None = None
    time_var: np.ndarray | None = None
    time_min: np.ndarray | None = None
    time_max: np.ndarray | None = None
    sigma_m: float | None = None
    sigma_source: str = ""
    info: dict[str, float | int | str] = field(default_factory=dict)

    @property
    def n_patches(self) -> int:
        return int(self.n_points.shape[0])

    def indices(self, p: int) -> np.ndarray:
        """(n_points[p],) int64 point indices of patch ``p``."""
        return self.order[self.starts[p] : self.starts[p + 1]]

    def patch_of_points(self) -> np.ndarray:
        """(M,) int64 patch id for each entry of ``order``."""
        return np.repeat(np.arange(self.n_patches, dtype=np.int64), self.n_points)


def _orient(normals: np.ndarray) -> np.ndarray:
    """Flip normals so that z >= 0, ties (horizontal normals) towards +x, then +y."""
    n = normals.copy()
    eps = 1e-12
    flip = (n[:, 2] < -eps) | (
        (np.abs(n[:, 2]) <= eps) & ((n[:, 0] < -eps) | ((np.abs(n[:, 0]) <= eps) & (n[:, 1] < 0)))
    )
    n[flip] *= -1.0
    return n


def _qhull(pts: np.ndarray) -> tuple[float, np.ndarray | None]:
    """Volume (3D) or area (2D) of the convex hull and its vertices; (0, None) if degenerate.
    The caller has checked that there are more points than dimensions and a non-zero extent
    along every axis."""
    from scipy.spatial import ConvexHull, QhullError  # imported on first use (Qhull loads slowly)

    try:
        hull = ConvexHull(pts)
    except QhullError:  # exactly degenerate (coplanar in 3D, collinear in 2D)
        return 0.0, None
    return float(hull.volume), hull.vertices


def build_patches(
    points_xyz: np.ndarray,
    assignment: np.ndarray,
    times_s: np.ndarray | None = None,
    *,
    sigma_m: float | None = None,
    sigma_source: str = "",
) -> PatchSet:
    """Compute a :class:`PatchSet` from a per-point assignment.

    Args:
        points_xyz: (N, 3) float64 metres, local map frame.
        assignment: (N,) integer patch ids; -1 = in no patch. Ids are relabelled to 0..P-1 in order
            of their first appearance when sorted ascending (so ids keep their relative order).
        times_s: (N,) float64 seconds, or None.
        sigma_m, sigma_source: recorded as given.

    Returns:
        The patch set; patches with fewer than 3 points are kept (their plane is degenerate, mse 0).
    """
    pts = np.asarray(points_xyz, dtype=np.float64)
    a = np.asarray(assignment).astype(np.int64, copy=False).reshape(-1)
    if a.shape[0] != pts.shape[0]:
        raise ValueError(f"assignment has {a.shape[0]} entries for {pts.shape[0]} points")
    valid = a >= 0
    uniq, dense = np.unique(a[valid], return_inverse=True)
    P = int(uniq.shape[0])
    new_assign = np.full(a.shape[0], -1, dtype=np.int32)
    new_assign[valid] = dense.astype(np.int32)

    idx_valid = np.flatnonzero(valid)
    order = idx_valid[np.argsort(dense, kind="stable")]
    counts = np.bincount(dense, minlength=P).astype(np.int64)
    starts = np.zeros(P + 1, dtype=np.int64)
    np.cumsum(counts, out=starts[1:])
    pid = np.repeat(np.arange(P), counts)
    q = pts[order]

    # Centroids and covariances, vectorised over patches (centred per patch for accuracy); the
    # points are grouped contiguously by patch, so segment reductions (reduceat) apply.
    cnt = np.maximum(counts, 1).astype(np.float64)
    seg = starts[:-1]
    centroids = np.zeros((P, 3))
    if P:
        centroids = np.add.reduceat(q, seg, axis=0) / cnt[:, None]
    c = q - np.repeat(centroids, counts, axis=0)
    cov = np.zeros((P, 3, 3))
    if P:
        iu = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
        prod = np.column_stack([c[:, i] * c[:, j] for i, j in iu])
        m = np.add.reduceat(prod, seg, axis=0) / cnt[:, None]
        for col, (i, j) in enumerate(iu):
            cov[:, i, j] = m[:, col]
            cov[:, j, i] = m[:, col]
    evals, evecs = np.linalg.eigh(cov) if P else (np.zeros((0, 3)), np.zeros((0, 3, 3)))
    evals = np.maximum(evals, 0.0)
    normals = _orient(evecs[:, :, 0]) if P else np.zeros((0, 3))
    # in-plane basis: largest-variance direction u, v = n x u (right-handed)
    u = evecs[:, :, 2] if P else np.zeros((0, 3))
    u = u - (np.einsum("pi,pi->p", u, normals))[:, None] * normals
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
    v = np.cross(normals, u)
    basis_uv = np.stack([u, v], axis=1)
    offsets = np.einsum("pi,pi->p", normals, centroids)
    dist = np.einsum("mi,mi->m", c, normals[pid])
    mse = np.bincount(pid, weights=dist * dist, minlength=P) / cnt

    bbox_min = np.full((P, 3), np.inf)
    bbox_max = np.full((P, 3), -np.inf)
    if P:
        bbox_min = np.minimum.reduceat(q, seg, axis=0)
        bbox_max = np.maximum.reduceat(q, seg, axis=0)

    # Hulls, per patch (Qhull). Pre-filtering to extreme candidates (Akl-Toussaint, exact) was
    # measured on 1.3M points / 1,333 patches and did not pay: 3D slabs keep ~15-30% of their
    # points and the per-patch overhead of the filter exceeds Qhull's own time.
    # The degenerate-case tests (too few points, zero extent) are vectorised up front.
    hull_volume = np.zeros(P)
    xy_area = np.zeros(P)
    plane_area = np.zeros(P)
    polygons: list[np.ndarray] = []
    uv_all = np.einsum("mk,mjk->mj", c, basis_uv[pid]) if P else np.zeros((0, 2))
    ext3 = bbox_max - bbox_min
    ext_uv = np.zeros((P, 2))
    if P:
        ext_uv = np.maximum.reduceat(uv_all, seg, axis=0) - np.minimum.reduceat(uv_all, seg, axis=0)
    ok3 = (counts > 3) & np.all(ext3 > 1e-12, axis=1)
    ok_xy = (counts > 2) & np.all(ext3[:, :2] > 1e-12, axis=1)
    ok_uv = (counts > 2) & np.all(ext_uv > 1e-12, axis=1)
    for p in range(P):
        lo, hi = starts[p], starts[p + 1]
        if ok3[p]:
            hull_volume[p] = _qhull(c[lo:hi])[0]
        if ok_xy[p]:
            xy_area[p] = _qhull(c[lo:hi, :2])[0]
        uv = uv_all[lo:hi]
        verts = None
        if ok_uv[p]:
            plane_area[p], verts = _qhull(uv)
        polygons.append(uv[verts] if verts is not None else uv[:0])

    tm = tv = tmin = tmax = None
    if times_s is not None:
        t = np.asarray(times_s, dtype=np.float64).reshape(-1)[order]
        tm = np.bincount(pid, weights=t, minlength=P) / cnt
        dt = t - tm[pid]
        tv = np.bincount(pid, weights=dt * dt, minlength=P) / cnt
        tmin = np.minimum.reduceat(t, starts[:-1]) if P else np.zeros(0)
        tmax = np.maximum.reduceat(t, starts[:-1]) if P else np.zeros(0)

    return PatchSet(
        assignment=new_assign,
        order=order.astype(np.int64),
        starts=starts,
        n_points=counts,
        centroids=centroids,
        normals=normals,
        offsets=offsets,
        basis_uv=basis_uv,
        eigenvalues=evals,
        mse=mse,
        hull_volume=hull_volume,
        xy_hull_area=xy_area,
        plane_area=plane_area,
        polygons=polygons,
        bbox_min=bbox_min,
        bbox_max=bbox_max,
        time_mean=tm,
        time_var=tv,
        time_min=tmin,
        time_max=tmax,
        sigma_m=sigma_m,
        sigma_source=sigma_source,
    )
