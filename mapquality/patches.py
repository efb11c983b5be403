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
            metres relative to the centroid (a property, computed on first use).
        bbox_min, bbox_max: (P, 3) float64 axis-aligned bounds.
        time_mean, time_var: (P,) float64 seconds / seconds^2, or None without times.
        time_min, time_max: (P,) float64 seconds, or None without times.
        sigma_m: the range-noise sigma the segmentation used (metres), if known.
        sigma_source: ``"config"``, ``"estimated"`` or ``"floor"`` (the estimate was below
            ``sigma_floor_m``); ``""`` when not from segmentation.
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
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    time_mean: np.ndarray | None = None
    time_var: np.ndarray | None = None
    time_min: np.ndarray | None = None
    time_max: np.ndarray | None = None
    sigma_m: float | None = None
    sigma_source: str = ""
    info: dict[str, float | int | str] = field(default_factory=dict)
    _points: np.ndarray | None = field(default=None, repr=False, compare=False)
    _polygons: list[np.ndarray] | None = field(default=None, repr=False, compare=False)
    _coords: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = field(
        default=None, repr=False, compare=False
    )

    def __getstate__(self) -> dict[str, object]:
        state = dict(self.__dict__)
        state["_coords"] = None  # a cache of ~24 bytes per point: recomputed on demand
        return state

    @property
    def n_patches(self) -> int:
        return int(self.n_points.shape[0])

    @property
    def polygons(self) -> list[np.ndarray]:
        """P arrays (K, 2) float64: each patch's in-plane convex hull, vertices counter-clockwise,
        in (u, v) metres from its centroid (empty for a degenerate patch). Computed on first use
        (one Qhull call per patch; nothing in the classifier needs them)."""
        if self._polygons is None:
            if self._points is None:
                raise ValueError("polygons need the hulls: call mapquality.patches.compute_hulls first")
            self._polygons = _in_plane_polygons(self, self._points)
        return self._polygons

    def indices(self, p: int) -> np.ndarray:
        """(n_points[p],) int64 point indices of patch ``p``."""
        return self.order[self.starts[p] : self.starts[p + 1]]

    def patch_of_points(self) -> np.ndarray:
        """(M,) int64 patch id for each entry of ``order``."""
        return np.repeat(np.arange(self.n_patches, dtype=np.int64), self.n_points)

    def plane_coords(self, points_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The points ``order`` lists in their patch's frame: (M,) float64 each, the signed
        distance along the normal and the in-plane u and v, metres from the centroid.

        Several steps of a classification need them (noise, second-layer evidence, occupancy
        cells, residual statistics); they are kept for the last ``points_xyz`` array asked for
        (the same object: a different array is computed afresh). Not locked: two threads asking
        first at once both compute it, with the same result."""
        c = self._coords
        if c is not None and c[0] is points_xyz:
            return c[1], c[2], c[3]
        pid = self.patch_of_points()
        x = np.asarray(points_xyz, dtype=np.float64)[self.order] - self.centroids[pid]
        r = np.einsum("ij,ij->i", x, self.normals[pid])
        u = np.einsum("ij,ij->i", x, self.basis_uv[pid, 0])
        v = np.einsum("ij,ij->i", x, self.basis_uv[pid, 1])
        self._coords = (points_xyz, r, u, v)
        return r, u, v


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
    hulls: bool = True,
) -> PatchSet:
    """Compute a :class:`PatchSet` from a per-point assignment.

    Args:
        points_xyz: (N, 3) float64 metres, local map frame.
        assignment: (N,) integer patch ids; -1 = in no patch. Ids are relabelled to 0..P-1 in order
            of their first appearance when sorted ascending (so ids keep their relative order).
        times_s: (N,) float64 seconds, or None.
        sigma_m, sigma_source: recorded as given.
        hulls: compute the convex hulls (:func:`compute_hulls`); False leaves their fields 0
            (and ``polygons`` raising ``ValueError``) until :func:`compute_hulls` is called.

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

    zeros = np.zeros(P)
    tm = tv = tmin = tmax = None
    if times_s is not None:
        t = np.asarray(times_s, dtype=np.float64).reshape(-1)[order]
        tm = np.bincount(pid, weights=t, minlength=P) / cnt
        dt = t - tm[pid]
        tv = np.bincount(pid, weights=dt * dt, minlength=P) / cnt
        tmin = np.minimum.reduceat(t, starts[:-1]) if P else np.zeros(0)
        tmax = np.maximum.reduceat(t, starts[:-1]) if P else np.zeros(0)

    ps = PatchSet(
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
        hull_volume=zeros,
        xy_hull_area=zeros.copy(),
        plane_area=zeros.copy(),
        bbox_min=bbox_min,
        bbox_max=bbox_max,
        time_mean=tm,
        time_var=tv,
        time_min=tmin,
        time_max=tmax,
        sigma_m=sigma_m,
        sigma_source=sigma_source,
    )
    if hulls:
        compute_hulls(ps, pts)
    return ps


def compute_hulls(patches: PatchSet, points_xyz: np.ndarray) -> None:
    """Fill in ``hull_volume``, ``xy_hull_area`` and ``plane_area`` (in place).

    :func:`build_patches` calls this unless asked not to; :func:`mapquality.pipeline.prepare`
    defers it so that the hulls overlap with the second-layer evidence, which does not need them.

    One Qhull call per patch: the 3D hull gives the volume, and both areas follow from its
    triangulated boundary exactly (Cauchy's projection formula: a convex body's shadow on the
    plane orthogonal to ``e`` has area ``1/2 sum_t |a_t . e|`` over its boundary triangles'
    vector areas ``a_t``; the shadow of the hull is the hull of the shadow). That replaces the
    two 2D Qhull calls per patch (the calls, not the points, cost: ~80 us each). Patches whose
    3D hull is degenerate (exactly coplanar points, fewer than 4) get 2D hulls as before.

    Pre-filtering to extreme candidates (Akl-Toussaint, exact) was measured on 1.3M points /
    1,333 patches and did not pay: 3D slabs keep ~15-30% of their points and the per-patch
    overhead of the filter exceeds Qhull's own time. The degenerate-case tests (too few points,
    zero extent) are vectorised up front.
    """
    from scipy.spatial import ConvexHull, QhullError  # imported on first use (Qhull loads slowly)

    P = patches.n_patches
    counts, starts = patches.n_points, patches.starts
    c = np.asarray(points_xyz, dtype=np.float64)[patches.order] - np.repeat(patches.centroids, counts, axis=0)
    hull_volume = np.zeros(P)
    xy_area = np.zeros(P)
    plane_area = np.zeros(P)
    ext3 = patches.bbox_max - patches.bbox_min
    ok3 = (counts > 3) & np.all(ext3 > 1e-12, axis=1)
    tri_patch: list[np.ndarray] = []
    tri_idx: list[np.ndarray] = []
    flat: list[int] = []
    for p in range(P):
        lo, hi = starts[p], starts[p + 1]
        if not ok3[p]:
            flat.append(p)
            continue
        q = c[lo:hi]
        try:
            hull = ConvexHull(q)
        except QhullError:  # exactly coplanar
            flat.append(p)
            continue
        hull_volume[p] = hull.volume
        tri_idx.append(hull.simplices + lo)
        tri_patch.append(np.full(hull.simplices.shape[0], p))
    if tri_idx:
        t = c[np.concatenate(tri_idx)]
        a2 = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])  # twice each triangle's vector area
        tp = np.concatenate(tri_patch)
        xy_area += np.bincount(tp, weights=np.abs(a2[:, 2]), minlength=P) / 4.0
        plane_area += np.bincount(tp, weights=np.abs(np.einsum("ij,ij->i", a2, patches.normals[tp])), minlength=P) / 4.0
    if flat:
        fl = np.asarray(flat, dtype=np.int64)
        ok_xy = (counts[fl] > 2) & np.all(ext3[fl, :2] > 1e-12, axis=1)
        for p, okxy in zip(fl, ok_xy):
            lo, hi = starts[p], starts[p + 1]
            if okxy:
                xy_area[p] = _qhull(c[lo:hi, :2])[0]
            if counts[p] > 2:
                uv = c[lo:hi] @ patches.basis_uv[p].T
                if np.all(np.ptp(uv, axis=0) > 1e-12):
                    plane_area[p] = _qhull(uv)[0]
    patches.hull_volume = hull_volume
    patches.xy_hull_area = xy_area
    patches.plane_area = plane_area
    patches._points = np.asarray(points_xyz)
    patches._polygons = None


def _in_plane_polygons(patches: PatchSet, points_xyz: np.ndarray) -> list[np.ndarray]:
    """Each patch's in-plane convex hull (counter-clockwise (u, v) vertices; empty if degenerate)."""
    out: list[np.ndarray] = []
    _, u, v = patches.plane_coords(points_xyz)
    uv_all = np.stack([u, v], axis=1)
    for p in range(patches.n_patches):
        uv = uv_all[patches.starts[p] : patches.starts[p + 1]]
        verts = None
        if uv.shape[0] > 2 and np.all(np.ptp(uv, axis=0) > 1e-12):
            verts = _qhull(uv)[1]
        out.append(uv[verts] if verts is not None else uv[:0])
    return out
