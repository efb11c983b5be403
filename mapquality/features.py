"""The paper's compatibility features (section 3) and our richer, physically scaled variants.

Stage 1 (spatial, plausible vs suspicious):

* node features, eq. 5: ``x1 = 1 / mse``, ``x2 = 1 / (Z . n)``, ``x3 = V / A``;
* edge feature, eq. 6: ``x_ij = 1 - W(rho_ij) * (A_ij + R_ij)``, clipped to [0, 1].

Stage 2 (temporal, missed loop closure vs local mapping error):

* node feature, eq. 7: ``t_i = Var(point times of patch i)``;
* edge feature, eq. 8: ``t_ij = |mean time i - mean time j| / t_min``.

Every edge feature handed to the CRF lies in [0, 1]. Stage 1: 1 = geometrically compatible
(plausible together). Stage 2: 1 = the pair looks like a missed loop closure (a large time gap).

Node features are returned *raw*; :class:`FeatureTransform` log-transforms the columns that span
orders of magnitude and standardises them with statistics fitted on training data.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from mapquality.errors import FeatureInputError, MissingTimeError, ModelFormatError, NotFittedError
from mapquality.graph import PatchGraph, _ranges
from mapquality.overlap import PatchCells, occupied, patch_cells, plane_coordinates
from mapquality.patches import PatchSet

logger = logging.getLogger(__name__)

Flavour = Literal["ours", "paper"]

#: Floor of |Z . n| in x2 (eq. 5): a normal within 0.057 deg of horizontal (a vertical wall) gives
#: x2 = 1000 instead of infinity. A plane fitted to metres of points with centimetre noise cannot
#: resolve its tilt better than ~1e-3 rad anyway.
NZ_FLOOR: float = 1e-3
#: Floor of the XY hull area A in x3 (eq. 5), m^2: a wall seen edge-on from above (collinear XY
#: projection, A = 0) gives V / 1e-6 (and V is 0 for a perfect plane, so x3 = 0).
XY_AREA_FLOOR_M2: float = 1e-6
#: Default floor of the mse in x1 (eq. 5), m^2, when sigma is unknown: 0.1 mm rms, below what any
#: range sensor resolves. With a known sigma the floor is (sigma / 10)^2.
MSE_FLOOR_M2: float = 1e-8


@dataclass(frozen=True)
class SpatialConfig:
    """Definitions behind eq. 6 (all distances in metres).

    Attributes:
        rho0_m: decay length of ``W(rho) = exp(-rho / rho0)``. Mapping errors displace surfaces by
            decimetres; 0.5 m keeps W high for those (W(0.2 m) = 0.67) and low for separate
            structures a metre apart (W(1 m) = 0.14).
        parallel_deg: patches whose normals are within this angle are *parallel* (overlap A is
            measured, R = 0); others are *intersecting* (R is measured, A = 0).
        max_offset_m: points further than this from the other plane never count as a doubled
            surface (a table top over the floor is not one).
        noise_k: tolerances are ``noise_k * sigma`` (3 sigma: the segmentation's inlier band).
        rho_bases_m: decay lengths of the extra "ours" overlap compatibilities
            ``1 - exp(-rho / r) * A``, so the CRF can weigh near and far doubling separately.
    """

    rho0_m: float = 0.5
    parallel_deg: float = 20.0
    max_offset_m: float = 1.0
    noise_k: float = 3.0
    rho_bases_m: tuple[float, ...] = (0.1, 0.3, 1.0)

    def __post_init__(self) -> None:
        for name in ("rho0_m", "max_offset_m", "noise_k"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"SpatialConfig.{name} must be finite and > 0, got {v}")
        if not 0 < self.parallel_deg < 90:
            raise ValueError(
                f"SpatialConfig.parallel_deg must be in (0, 90), got {self.parallel_deg}"
            )
        if not all(math.isfinite(r) and r > 0 for r in self.rho_bases_m):
            raise ValueError(f"SpatialConfig.rho_bases_m must be positive, got {self.rho_bases_m}")


#: Time scales (seconds) of the stage-2 "ours" gap compatibilities ``1 - exp(-dt / tau)``: from a
#: few scans (1 s) to a revisit minutes later; the CRF learns which scale separates the causes.
GAP_SCALES_S: tuple[float, ...] = (1.0, 10.0, 100.0, 1000.0)
#: t_min assumed when the point times show no scan structure (continuous per-point stamps): the
#: 10 Hz rotation rate of most spinning lidars.
DEFAULT_SCAN_PERIOD_S: float = 0.1
#: Scale of the paper-flavour stage-2 edge feature, in units of t_min (eq. 8's t_ij is unbounded;
#: the CRF's edge energy needs [0, 1]): ``1 - exp(-t_ij / 100)``, i.e. 10 s at 10 Hz.
PAPER_GAP_SCALE: float = 100.0


# --------------------------------------------------------------------------- helpers
def _check_points(patches: PatchSet, points_xyz: np.ndarray) -> np.ndarray:
    pts = np.asarray(points_xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] != patches.assignment.shape[0]:
        raise FeatureInputError(
            f"points must be ({patches.assignment.shape[0]}, 3) for this patch set, found shape "
            f"{pts.shape}"
        )
    return pts


def resolve_sigma(patches: PatchSet, sigma_m: float | None) -> float:
    """The range-noise sigma (metres) the tolerances use.

    Order: the argument, else ``patches.sigma_m`` (the segmentation's), else an estimate: the
    median rms point-to-plane distance of the patches with at least 10 points.

    Raises:
        FeatureInputError: sigma is given but not finite and > 0, or cannot be estimated.
    """
    s = sigma_m if sigma_m is not None else patches.sigma_m
    if s is None:
        big = patches.n_points >= 10
        if not big.any():
            raise FeatureInputError(
                "cannot estimate sigma: expected a patch with >= 10 points, found none"
            )
        s = float(np.median(np.sqrt(patches.mse[big])))
        s = max(s, 1e-4)
    s = float(s)
    if not (math.isfinite(s) and s > 0):
        raise FeatureInputError(f"sigma must be finite and > 0 metres, found {s}")
    return s


def _check_edges(edges: np.ndarray, n: int) -> np.ndarray:
    e = np.asarray(edges)
    if e.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    if e.ndim != 2 or e.shape[1] != 2:
        raise FeatureInputError(f"edges must be an (E, 2) array, found shape {e.shape}")
    e = e.astype(np.int64)
    if e.min() < 0 or e.max() >= n:
        raise FeatureInputError(f"edge ends must lie in 0..{n - 1}, found {e.min()}..{e.max()}")
    return e


def _incident_reduce(
    edges: np.ndarray, values: np.ndarray, n: int, op: str, empty: float
) -> np.ndarray:
    """(n,) min or max of an edge value over the edges at each node (``empty`` if none)."""
    out = np.full(n, empty, dtype=np.float64)
    if edges.shape[0] == 0:
        return out
    ends = edges.reshape(-1)
    vals = np.repeat(values, 2)
    if op == "min":
        out[:] = np.inf
        np.minimum.at(out, ends, vals)
    else:
        out[:] = -np.inf
        np.maximum.at(out, ends, vals)
    out[~np.isfinite(out)] = empty
    return out


def _neighbour_mean(edges: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """(n,) mean of ``values`` over each node's neighbours (the node's own value if it has none)."""
    if edges.shape[0] == 0:
        return values.astype(np.float64).copy()
    s = np.bincount(edges[:, 0], weights=values[edges[:, 1]], minlength=n)
    s += np.bincount(edges[:, 1], weights=values[edges[:, 0]], minlength=n)
    deg = np.bincount(edges.reshape(-1), minlength=n)
    return np.where(deg > 0, s / np.maximum(deg, 1), values)


# --------------------------------------------------------------------------- node, eq. 5
def paper_node_features(patches: PatchSet, *, sigma_m: float | None = None) -> np.ndarray:
    """Eq. 5, raw: ``x1 = 1 / mse``, ``x2 = 1 / (Z . n)``, ``x3 = V / A``.

    Guards (all explicit, so every value is finite):

    * x1: ``mse`` is floored at ``(sigma / 10)^2`` when sigma is known (a fit ten times better
      than the noise is as good as perfect), else at :data:`MSE_FLOOR_M2`; a perfect plane
      (mse = 0) gets the largest value, 1 / floor.
    * x2: ``Z . n`` is ``|n_z|`` (normals are oriented with n_z >= 0) floored at
      :data:`NZ_FLOOR`: a vertical wall (Z . n = 0) gets 1000.
    * x3: ``A`` is floored at :data:`XY_AREA_FLOOR_M2`. Collinear points or a perfect plane have
      V = 0 (no 3D hull), so x3 = 0; a wall seen edge-on (A = 0, V > 0) gets V / 1e-6.

    Args:
        patches: the patches.
        sigma_m: range noise, metres (optional; sets the mse floor).

    Returns:
        (P, 3) float64: x1 in 1/m^2, x2 dimensionless (>= 1), x3 in metres.
    """
    floor = (sigma_m / 10.0) ** 2 if sigma_m else MSE_FLOOR_M2
    x1 = 1.0 / np.maximum(patches.mse, floor)
    x2 = 1.0 / np.maximum(np.abs(patches.normals[:, 2]), NZ_FLOOR)
    x3 = patches.hull_volume / np.maximum(patches.xy_hull_area, XY_AREA_FLOOR_M2)
    return np.stack([x1, x2, x3], axis=1).astype(np.float64)


PAPER_NODE_NAMES: list[str] = ["x1_inv_mse", "x2_inv_z_dot_n", "x3_volume_per_xy_area"]


def _residual_stats(
    patches: PatchSet, pts: np.ndarray, sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per patch: excess kurtosis of the point-to-plane residuals and share beyond 3 sigma."""
    pid = patches.patch_of_points()
    P = patches.n_patches
    d = patches.plane_coords(pts)[0]
    cnt = np.maximum(patches.n_points, 1).astype(np.float64)
    m2 = np.bincount(pid, weights=d * d, minlength=P) / cnt
    m4 = np.bincount(pid, weights=d**4, minlength=P) / cnt
    # m2 tiny: residuals at floating-point level; a plane that perfect has no tails (kurtosis 0)
    ok = m2 > (sigma * 1e-3) ** 2
    kurt = np.where(ok, m4 / np.where(ok, m2 * m2, 1.0) - 3.0, 0.0)
    out = np.bincount(pid, weights=(np.abs(d) > 3.0 * sigma).astype(np.float64), minlength=P) / cnt
    return np.clip(kurt, -2.0, 50.0), out


def _local_noise_features(patches: PatchSet, cells: PatchCells) -> list[np.ndarray]:
    """Per patch, relative to the map's local noise ``s_loc``.

    Each occupancy cell with >= 4 points gets its own plane (smallest eigenvalue of its point
    covariance): its thickness is the sensor noise where one surface was seen once, and more
    where it was seen twice with an offset (or smeared). ``s_loc`` is the median cell thickness
    over the map (floored at 0.1 mm). Returns, each (P,):

    * ``local_thickness``: rms of the patch's cell thicknesses / s_loc;
    * ``thick_cell_share``: share of the patch's cells thicker than 2 s_loc;
    * ``cell_offset_spread``: rms of the cells' mean residuals to the patch plane / s_loc (a
      patch bent or stepped by a misalignment: its cells leave the plane).

    Patches without such cells get 1, 0 and 0.
    """
    P = patches.n_patches
    good = np.isfinite(cells.local_var)
    s_loc = float(np.sqrt(np.median(cells.local_var[good]))) if good.any() else 0.0
    s_loc = max(s_loc, 1e-4)
    cp = np.repeat(np.arange(P), cells.n_cells)[good]
    lv = cells.local_var[good]
    ng = np.bincount(cp, minlength=P).astype(np.float64)
    has = ng > 0
    denom = np.maximum(ng, 1)
    local = np.where(has, np.sqrt(np.bincount(cp, weights=lv, minlength=P) / denom) / s_loc, 1.0)
    share = np.where(has, np.bincount(cp, weights=(lv > 4 * s_loc**2), minlength=P) / denom, 0.0)
    rm = cells.resid_mean[good]
    spread = np.where(
        has, np.sqrt(np.bincount(cp, weights=rm * rm, minlength=P) / denom) / s_loc, 0.0
    )
    return [local, share, spread]


# --------------------------------------------------------------------------- edges, eq. 6
@dataclass(frozen=True)
class SpatialEdgeTerms:
    """The pieces of eq. 6 for every edge (E,), each in [0, 1] except ``rho`` (metres).

    Attributes:
        rho: closest distance, metres.
        W: ``exp(-rho / rho0)``.
        A: doubled-surface overlap (0 for intersecting pairs).
        R_cross: crossing measure, min over the two patches (0 for parallel pairs).
        R_pass: pass-through measure, max over the two patches (0 for parallel pairs).
        parallel: (E,) bool.
    """

    rho: np.ndarray
    W: np.ndarray
    A: np.ndarray
    R_cross: np.ndarray
    R_pass: np.ndarray
    parallel: np.ndarray


def cell_sizes(patches: PatchSet, sigma_m: float) -> np.ndarray:
    """(P,) occupancy cell side per patch, metres: ``max(3 sigma, 2 * point spacing)``.

    The point spacing is ``sqrt(plane_area / n_points)`` (mean in-plane spacing); two spacings
    leave no empty cells inside a solid surface, while a hole (a door, a window) of a few
    spacings stays empty.
    """
    n = np.maximum(patches.n_points, 1).astype(np.float64)
    spacing = np.sqrt(np.maximum(patches.plane_area, 0.0) / n)
    return np.maximum(3.0 * sigma_m, 2.0 * spacing)


def _directed_terms(
    patches: PatchSet,
    cells: PatchCells,
    src: np.ndarray,
    dst: np.ndarray,
    tol_a: float,
    tol_r: np.ndarray,
    cfg: SpatialConfig,
    interior: np.ndarray,
    parallel: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """For directed pairs src -> dst: overlap share A and crossing depth R of src about dst."""
    D = src.shape[0]
    ncell = cells.n_cells
    cnt = ncell[src]
    ci = _ranges(cells.start[src], cnt)
    ed = np.repeat(np.arange(D, dtype=np.int64), cnt)
    own = interior[ci]
    n_own = np.bincount(ed, weights=own.astype(np.float64), minlength=D)
    use_all = n_own == 0  # too small to have an interior: every cell counts
    n_ref = np.where(use_all, cnt, n_own)
    tgt = dst[ed]
    d, uv = plane_coordinates(patches, tgt, cells.cell_xyz[ci])
    # only cells within max_offset_m and a cell of the other plane take part, in either term,
    # and of them only those over its grid or one cell off it (no other can land on an occupied
    # cell, one of slack included): the other plane's own frame, so the terms do not change with
    # the map's heading (a box of the map's axes around the other patch cut a crossing's depth by
    # how the two lay against the axes); deeper cells would not change R, saturated within it
    ij = np.floor(uv / cells.cell_m[tgt, None]).astype(np.int64) - cells.cmin[tgt]
    near = (
        (np.abs(d) <= cfg.max_offset_m + cells.cell_m[tgt])
        & np.all(ij >= -1, axis=1) & np.all(ij <= cells.dims[tgt], axis=1)
    )
    d, uv, ed, own, tgt = d[near], uv[near], ed[near], own[near], tgt[near]
    ad = np.abs(d)
    par = parallel[ed]
    # A: parallel pairs; only cells off the other plane by (tol_a, max_offset] can count.
    cand = par & (own | use_all[ed]) & (ad > tol_a) & (ad <= cfg.max_offset_m)
    hit = occupied(cells, tgt[cand], uv[cand], dilate=1, erode=True)
    A = np.bincount(ed[cand][hit], minlength=D) / np.maximum(n_ref, 1)
    # R: intersecting pairs; only cells beyond tol_r can add depth, and only pairs with such
    # cells on both sides of the other plane can have a crossing depth.
    tr = tol_r[ed]
    plus = ~par & (d > tr)
    minus = ~par & (-d > tr)
    both = (np.bincount(ed[plus], minlength=D) > 0) & (np.bincount(ed[minus], minlength=D) > 0)
    cand = (plus | minus) & both[ed]
    sup = occupied(cells, tgt[cand], uv[cand], dilate=1)
    e_s, d_s = ed[cand][sup], d[cand][sup]
    dp = np.zeros(D)
    dm = np.zeros(D)
    np.maximum.at(dp, e_s, np.maximum(d_s, 0.0))
    np.maximum.at(dm, e_s, np.maximum(-d_s, 0.0))
    excess = np.maximum(np.minimum(dp, dm) - tol_r, 0.0)
    R = 1.0 - np.exp(-excess / tol_r)
    return A, R


def spatial_edge_terms(
    patches: PatchSet,
    points_xyz: np.ndarray,
    graph: PatchGraph,
    *,
    sigma_m: float | None = None,
    config: SpatialConfig | None = None,
    cells: PatchCells | None = None,
) -> SpatialEdgeTerms:
    """W, A and R of eq. 6 for every edge of ``graph``, with these definitions:

    * ``W = exp(-rho / rho0)``: the paper's exponential weight of the closest distance.
    * ``A`` (parallel pairs only, normals within ``parallel_deg``): *doubled-surface evidence*.
      Patch j's interior cells (occupied with their 8 neighbours; all cells for a patch too small
      to have an interior), at their mean 3D positions, are projected into patch i's plane; the
      share of them that land *inside* i's occupied area (the cell and its 8 neighbours occupied:
      a rim shared with a hole's edge does not count) *and* lie more than 3 sigma (beyond the
      noise: not the same surface) and at most ``max_offset_m`` off i's plane. ``A = max`` of the
      two directions, so a small duplicate lying over a large wall counts fully. Occupancy, not
      hulls, so a door recessed in a wall's hole does not overlap the wall.
    * ``R`` (intersecting pairs only): *crossing evidence*. For patch i about j's plane, among
      i's cells that project onto j's occupied area (one cell of slack), the depth reached on
      each side of j's plane; the shallower side's depth beyond a tolerance ``tol`` (3 sigma plus
      one point spacing of i: how sharply a patch edge is resolved) is i's pass-through depth,
      normalised as ``1 - exp(-excess / tol)``. A proper corner (L) or a wall ending on another
      (plausible T-junction) leaves the ending patch on one side: depth 0. Two patches that
      pass *through each other* (an X, or a wall poking through another after a misalignment)
      both have depth: ``R = R_cross = min`` of the two directions. ``R_pass = max`` of the two is
      also kept ("ours"): it flags every T-junction, which the CRF may weigh.

    ``rho`` is the graph's closest distance. Edges refer to positions in ``graph.nodes``.
    """
    cfg = config or SpatialConfig()
    pts = _check_points(patches, points_xyz)
    sigma = resolve_sigma(patches, sigma_m)
    E = graph.n_edges
    if E == 0:
        z = np.zeros(0)
        return SpatialEdgeTerms(z, z, z, z, z, np.zeros(0, dtype=bool))
    if cells is None:
        cells = patch_cells(patches, pts, cell_sizes(patches, sigma))
    pe = graph.patch_edges
    i, j = pe[:, 0], pe[:, 1]
    cosang = np.abs(np.einsum("ek,ek->e", patches.normals[i], patches.normals[j]))
    parallel = cosang >= math.cos(math.radians(cfg.parallel_deg))
    n = np.maximum(patches.n_points, 1).astype(np.float64)
    spacing = np.sqrt(np.maximum(patches.plane_area, 0.0) / n)
    tol_a = cfg.noise_k * sigma
    src = np.r_[i, j]
    dst = np.r_[j, i]
    tol_r = cfg.noise_k * sigma + spacing[src]
    cell_patch = np.repeat(np.arange(patches.n_patches), cells.n_cells)
    _, uv_own = plane_coordinates(patches, cell_patch, cells.cell_xyz)
    interior = occupied(cells, cell_patch, uv_own, dilate=1, erode=True)
    A2, R2 = _directed_terms(
        patches, cells, src, dst, tol_a, tol_r, cfg, interior, np.r_[parallel, parallel]
    )
    A = np.where(parallel, np.maximum(A2[:E], A2[E:]), 0.0)
    R_cross = np.where(parallel, 0.0, np.minimum(R2[:E], R2[E:]))
    R_pass = np.where(parallel, 0.0, np.maximum(R2[:E], R2[E:]))
    rho = np.asarray(graph.rho, dtype=np.float64)
    W = np.exp(-rho / cfg.rho0_m)
    return SpatialEdgeTerms(rho, W, A, R_cross, R_pass, parallel)


def paper_edge_feature(terms: SpatialEdgeTerms) -> np.ndarray:
    """Eq. 6: ``x_ij = 1 - W * (A + R)`` with ``R = R_cross``, clipped to [0, 1]. (E,) float64."""
    return np.clip(1.0 - terms.W * (terms.A + terms.R_cross), 0.0, 1.0)


def spatial_edge_features(
    terms: SpatialEdgeTerms, config: SpatialConfig | None = None
) -> tuple[np.ndarray, list[str]]:
    """Our stage-1 edge features, (E, G) in [0, 1], 1 = compatible, and their names.

    Columns: eq. 6's ``x_ij``; the overlap compatibility ``1 - exp(-rho / r) * A`` for each
    ``r`` in ``rho_bases_m``; ``1 - R_cross`` (patches passing through each other);
    ``1 - R_pass`` (any pass-through, T-junctions included).
    """
    cfg = config or SpatialConfig()
    cols = [paper_edge_feature(terms)]
    names = ["x_ij"]
    for r in cfg.rho_bases_m:
        cols.append(1.0 - np.exp(-terms.rho / r) * terms.A)
        names.append(f"overlap_compat_{r:g}m")
    cols.append(1.0 - terms.R_cross)
    names.append("cross_compat")
    cols.append(1.0 - terms.R_pass)
    names.append("pass_compat")
    E = terms.rho.shape[0]
    out = np.stack(cols, axis=1) if E else np.zeros((0, len(cols)))
    return np.clip(out, 0.0, 1.0), names


# --------------------------------------------------------------------------- stage 1 convenience
def compute_stage1_features(
    patches: PatchSet,
    points_xyz: np.ndarray,
    graph: PatchGraph,
    *,
    sigma_m: float | None,
    flavour: Flavour = "ours",
    config: SpatialConfig | None = None,
) -> tuple[np.ndarray, np.ndarray, tuple[list[str], list[str]]]:
    """Stage-1 node and edge features of the nodes of ``graph``.

    "paper": node = eq. 5 (x1, x2, x3), edge = eq. 6 (one column). "ours": eq. 5 plus

    * ``thickness_over_sigma``: rms point-to-plane distance / sigma (a surface doubled within one
      patch, or a smeared one, is thicker than the noise);
    * ``residual_kurtosis``: excess kurtosis of the residuals (a Gaussian is 0; two sheets merged
      into one patch give about -2; clutter gives heavy tails);
    * ``outlier_share``: share of points beyond 3 sigma of the plane;
    * ``abs_normal_z``: |n_z|, the bounded form of x2;
    * ``flatness``: sqrt(l0 / l1), thickness relative to in-plane width (scale-free);
    * ``elongation``: sqrt(l1 / l2), 1 = round, 0 = a strip;
    * ``log_rel_density``: log of the point density (points / plane area) relative to the map's
      median (doubled surfaces are twice as dense);
    * local noise (:func:`_local_noise_features`): the map's own noise level is measured inside
      the occupancy cells (a cell of a couple of point spacings sees one surface, free of
      curvature and misalignment), and ``local_thickness``, ``thick_cell_share`` and
      ``cell_offset_spread`` compare each patch with it (a surface seen twice with a small offset
      is merged into one patch by the segmentation and shows up only here);
    * edges: :func:`spatial_edge_features` plus ``joint_single_view = 1 - sqrt(s_i s_j)`` with
      ``s = thick_cell_share``: low when both ends look seen-twice, so the CRF can spread
      suspicion over a doubled region although its patches meet at plausible angles;
    * neighbour context: the mean ``local_thickness`` and ``thick_cell_share`` of the node's
      neighbours (its own value when it has none), the smallest of each edge compatibility over
      the node's edges (1 when it has none), and the node's degree.

    Args:
        patches: the patches.
        points_xyz: (N, 3) float64 metres.
        graph: the stage-1 graph (normally over all patches).
        sigma_m: range noise, metres; None = ``patches.sigma_m`` or an estimate
            (:func:`resolve_sigma`).
        flavour: "ours" or "paper".

    Returns:
        node (n, F) raw float64, edge (E, G) float64 in [0, 1], (node names, edge names).
    """
    if flavour not in ("ours", "paper"):
        raise FeatureInputError(f"flavour must be 'ours' or 'paper', found {flavour!r}")
    pts = _check_points(patches, points_xyz)
    sigma = resolve_sigma(patches, sigma_m)
    cfg = config or SpatialConfig()
    nodes = graph.nodes
    cells = patch_cells(patches, pts, cell_sizes(patches, sigma))
    terms = spatial_edge_terms(patches, pts, graph, sigma_m=sigma, config=cfg, cells=cells)
    x = paper_node_features(patches, sigma_m=sigma)[nodes]
    if flavour == "paper":
        return x, paper_edge_feature(terms)[:, None], (list(PAPER_NODE_NAMES), ["x_ij"])

    edge, edge_names = spatial_edge_features(terms, cfg)
    kurt, outl = _residual_stats(patches, pts, sigma)
    ev = patches.eigenvalues
    thick = np.sqrt(patches.mse) / sigma
    flat = np.sqrt(ev[:, 0] / np.maximum(ev[:, 1], 1e-300))
    flat = np.where(ev[:, 1] > 0, flat, 1.0)
    elong = np.where(ev[:, 2] > 0, np.sqrt(ev[:, 1] / np.maximum(ev[:, 2], 1e-300)), 0.0)
    dens = patches.n_points / np.maximum(patches.plane_area, XY_AREA_FLOOR_M2)
    ok = (patches.plane_area > 0) & (patches.n_points >= 3)
    med = float(np.median(dens[ok])) if ok.any() else 1.0
    rel = np.where(ok, np.log(np.maximum(dens, 1e-300) / med), 0.0)
    local = _local_noise_features(patches, cells)
    n = graph.n_nodes
    e = graph.edges
    context = [_incident_reduce(e, edge[:, g], n, "min", 1.0) for g in range(edge.shape[1])]
    local_n = [c[nodes] for c in local]
    # the same local evidence around the patch: errors are spatially coherent
    nbr_local = [_neighbour_mean(e, c, n) for c in local_n[:2]]
    extra = np.stack(
        [
            thick[nodes],
            kurt[nodes],
            outl[nodes],
            np.abs(patches.normals[nodes, 2]),
            flat[nodes],
            elong[nodes],
            rel[nodes],
        ]
        + local_n
        + nbr_local
        + context
        + [graph.degree().astype(np.float64)],
        axis=1,
    )
    names = (
        list(PAPER_NODE_NAMES)
        + [
            "thickness_over_sigma",
            "residual_kurtosis",
            "outlier_share",
            "abs_normal_z",
            "flatness",
            "elongation",
            "log_rel_density",
            "local_thickness",
            "thick_cell_share",
            "cell_offset_spread",
            "nbr_mean_local_thickness",
            "nbr_mean_thick_cell_share",
        ]
        + [f"nbr_min_{nm}" for nm in edge_names]
        + ["degree"]
    )
    # pair evidence: both ends locally thick = the region between them was seen twice
    share = local_n[1]
    joint = 1.0 - np.sqrt(share[e[:, 0]] * share[e[:, 1]]) if e.shape[0] else np.zeros(0)
    edge = np.concatenate([edge, np.clip(joint, 0.0, 1.0)[:, None]], axis=1)
    edge_names = edge_names + ["joint_single_view"]
    return np.concatenate([x, extra], axis=1), edge, (names, edge_names)


# --------------------------------------------------------------------------- temporal, eqs. 7-8
def _need_time(patches: PatchSet) -> tuple[np.ndarray, np.ndarray]:
    if patches.time_mean is None or patches.time_var is None:
        raise MissingTimeError(
            "temporal features need per-point time; the patches were built without it"
        )
    return patches.time_mean, patches.time_var


def temporal_node_feature(patches: PatchSet) -> np.ndarray:
    """Eq. 7: ``t_i`` = (population) variance of the point times of each patch, (P,) s^2."""
    return np.asarray(_need_time(patches)[1], dtype=np.float64).copy()


def temporal_edge_feature(patches: PatchSet, edges: np.ndarray, t_min_s: float) -> np.ndarray:
    """Eq. 8: ``t_ij = |mean time i - mean time j| / t_min`` for edges over patch ids, (E,).

    The paper writes the signed difference; its sign depends only on the edge's orientation, so
    the magnitude is used.

    Raises:
        FeatureInputError: ``t_min_s`` is not finite and > 0, or an edge id is out of range.
        MissingTimeError: the patches carry no time.
    """
    if not (math.isfinite(t_min_s) and t_min_s > 0):
        raise FeatureInputError(f"t_min must be finite and > 0 seconds, found {t_min_s}")
    mean, _ = _need_time(patches)
    e = _check_edges(edges, patches.n_patches)
    return np.abs(mean[e[:, 0]] - mean[e[:, 1]]) / t_min_s


def estimate_t_min(times_s: np.ndarray) -> float:
    """Estimate eq. 8's ``t_min`` (time between consecutive sensor poses) from point times alone.

    * Per-scan stamps (fewer distinct times than half the points, at least 1 ms apart): the
      median gap between consecutive distinct times, i.e. the scan period. Stamps closer than
      that are per column or per packet of a scan (an Ouster OS-1 stamps each of its 1,024
      columns: 0.1 ms apart), not per scan, and are read as per-point stamps (below).
    * Per-point stamps with a blind interval per scan: gaps longer than 20 x the median step mark
      scan starts; when they are regular (at least 3, most of the intervals between scan starts
      within 20 % of their median, and together spanning at least half the recording), their
      median interval is the period.
    * Otherwise the scans are not visible in the times (continuous stamps): the typical rotation
      period of spinning lidars, :data:`DEFAULT_SCAN_PERIOD_S` (10 Hz), is returned and logged.

    Results are floored at 1 ms (no lidar scans faster than 1 kHz).

    Args:
        times_s: (N,) float64 seconds.

    Returns:
        t_min in seconds, > 0.

    Raises:
        FeatureInputError: fewer than two distinct finite times.
    """
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    t = t[np.isfinite(t)]
    u = np.unique(t)
    if u.size < 2:
        raise FeatureInputError(f"estimating t_min needs at least 2 distinct times, found {u.size}")
    d = np.diff(u)
    step = float(np.median(d))
    if u.size <= t.size // 2 and step >= 1e-3:
        return step
    big = np.flatnonzero(d > 20.0 * step)
    if big.size >= 3:
        iv = np.diff(u[big + 1])
        period = float(np.median(iv))
        regular = float(np.mean(np.abs(iv - period) <= 0.2 * period)) >= 0.5
        if period > 0 and regular and big.size * period >= 0.5 * float(u[-1] - u[0]):
            return max(period, 1e-3)
    logger.info(
        "point times show no scan structure; t_min = %.3g s (a 10 Hz scanner) is assumed",
        DEFAULT_SCAN_PERIOD_S,
    )
    return DEFAULT_SCAN_PERIOD_S


def compute_stage2_features(
    patches: PatchSet,
    graph2: PatchGraph,
    *,
    t_min_s: float,
    flavour: Flavour = "ours",
    subset: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, tuple[list[str], list[str]]]:
    """Stage-2 node and edge features over the nodes of ``graph2`` (the suspicious patches).

    "paper": node = eq. 7's ``t_i``; edge = eq. 8's ``t_ij`` squashed into [0, 1] as
    ``1 - exp(-t_ij / 100)`` (:data:`PAPER_GAP_SCALE`), 1 = large gap = loop-closure-like.
    "ours" (all in seconds, so they do not depend on how t_min was obtained): node = ``t_i``;
    ``t_std_s``; ``t_span_s`` (max - min time); ``t_bimodality = 2 std / span`` (about 0.58 for
    one continuous pass, -> 1 for two visits at the ends of the span, 0 for a single instant);
    ``nbr_max_gap_s`` and ``nbr_mean_gap_s``, the largest and mean |mean time difference| over
    the stage-2 edges (0 without edges). Edges: eq. 8's squashed form plus
    ``1 - exp(-dt / tau)`` for tau in :data:`GAP_SCALES_S`, dt = |mean_i - mean_j| seconds.

    Args:
        patches: the patches (with times).
        graph2: the stage-2 graph; its ``nodes`` are the patch ids, its edges positions.
        t_min_s: eq. 8's t_min, seconds.
        flavour: "ours" or "paper".
        subset: optional patch ids; if given they must equal ``graph2.nodes``.

    Returns:
        node (n2, F2) raw float64, edge (E2, G2) in [0, 1], (node names, edge names).
    """
    if flavour not in ("ours", "paper"):
        raise FeatureInputError(f"flavour must be 'ours' or 'paper', found {flavour!r}")
    nodes = graph2.nodes
    if subset is not None and not np.array_equal(np.asarray(subset, dtype=np.int64), nodes):
        raise FeatureInputError(
            "subset must equal the stage-2 graph's nodes (same ids, same order)"
        )
    tij = temporal_edge_feature(patches, graph2.patch_edges, t_min_s)
    ti = temporal_node_feature(patches)[nodes]
    paper_edge = 1.0 - np.exp(-tij / PAPER_GAP_SCALE)
    if flavour == "paper":
        return ti[:, None], paper_edge[:, None], (["t_var_s2"], ["t_gap_compat"])
    std = np.sqrt(ti)
    span = (patches.time_max - patches.time_min)[nodes] if patches.time_max is not None else 2 * std
    bimod = np.where(span > 0, np.clip(2.0 * std / np.where(span > 0, span, 1.0), 0.0, 1.0), 0.0)
    n = graph2.n_nodes
    e = graph2.edges
    gmax = _incident_reduce(e, tij, n, "max", 0.0)
    gsum = np.zeros(n)
    if e.shape[0]:
        np.add.at(gsum, e.reshape(-1), np.repeat(tij, 2))
    gmean = gsum / np.maximum(graph2.degree(), 1)
    dt = tij * t_min_s
    gmax = gmax * t_min_s
    gmean = gmean * t_min_s
    node = np.stack([ti, std, span, bimod, gmax, gmean], axis=1)
    edge_cols = [paper_edge] + [1.0 - np.exp(-dt / tau) for tau in GAP_SCALES_S]
    edge = np.stack(edge_cols, axis=1) if e.shape[0] else np.zeros((0, len(edge_cols)))
    names = ["t_var_s2", "t_std_s", "t_span_s", "t_bimodality", "nbr_max_gap_s", "nbr_mean_gap_s"]
    edge_names = ["t_gap_compat"] + [f"t_gap_{tau:g}s" for tau in GAP_SCALES_S]
    return node, np.clip(edge, 0.0, 1.0), (names, edge_names)


# --------------------------------------------------------------------------- transform
class FeatureTransform:
    """Log-transform wide-range columns, then standardise; fitted on training rows.

    A column is log-transformed (``log10(x + c)``) when ``log`` is True or, with ``"auto"``, when
    all its training values are >= 0 and ``(max + c) / (min + c) >= log_ratio`` (it spans two or
    more decades: 1/mse, 1/(Z . n), densities ...). ``c`` is half the smallest positive training
    value (so zeros stay finite). Then ``z = (value - mean) / scale``; a constant column (std below
    1e-12 of its magnitude) gets ``scale = 1`` and so maps to 0. Non-finite inputs map to 0 (the
    training mean).

    With ``steps = k > 1`` the output also gets, after the ``F`` standardised columns, indicator
    columns ``[z_f >= q]`` at the training quantiles ``1/k, ..., (k-1)/k`` of every column (distinct
    values only): a linear model on them is an *additive* model of monotone steps, so a feature
    can matter only above a threshold (a doubled share past one half) or saturate, which one
    linear weight per feature cannot express.

    Args:
        log: "auto", True (log every non-negative column) or False (standardise only).
        log_ratio: the "auto" rule's range ratio.
        clip: clip standardised values at +-clip (None = no clip).
        steps: quantile steps per column (0 or 1 = none).
        names: optional column names (kept for display and in :meth:`to_dict`).
    """

    def __init__(
        self,
        *,
        log: bool | Literal["auto"] = "auto",
        log_ratio: float = 100.0,
        clip: float | None = 4.0,
        steps: int = 0,
        names: Sequence[str] | None = None,
    ) -> None:
        self.log = log
        self.log_ratio = log_ratio
        self.clip = clip
        self.steps = int(steps)
        self.names = list(names) if names is not None else None

    def _check_X(self, X: np.ndarray, fitted: bool) -> np.ndarray:
        A = np.asarray(X, dtype=np.float64)
        if A.ndim != 2:
            raise FeatureInputError(f"features must be an (n, F) array, found shape {A.shape}")
        if fitted and A.shape[1] != self.mean_.shape[0]:
            raise FeatureInputError(
                f"features must have {self.mean_.shape[0]} columns as when fitted, found {A.shape[1]}"
            )
        return A

    def fit(self, X: np.ndarray) -> FeatureTransform:
        """Fit on (n, F) training rows, n >= 1. Returns self."""
        A = self._check_X(X, False)
        if A.shape[0] == 0:
            raise FeatureInputError("FeatureTransform.fit needs at least one row, found 0")
        if self.names is not None and len(self.names) != A.shape[1]:
            raise FeatureInputError(f"{len(self.names)} names for {A.shape[1]} feature columns")
        F = A.shape[1]
        log_cols = np.zeros(F, dtype=bool)
        offsets = np.zeros(F)
        for f in range(F):
            col = A[:, f][np.isfinite(A[:, f])]
            if col.size == 0 or col.min() < 0 or self.log is False:
                continue
            pos = col[col > 0]
            c = 0.5 * float(pos.min()) if pos.size else 1.0
            if (
                self.log is True
                or (float(col.max()) + c) / (float(col.min()) + c) >= self.log_ratio
            ):
                log_cols[f] = True
                offsets[f] = c
        self.log_columns_ = log_cols
        self.offsets_ = offsets
        Z = self._apply_log(A)
        mean = np.zeros(F)
        scale = np.ones(F)
        for f in range(F):
            col = Z[:, f][np.isfinite(Z[:, f])]
            if col.size:
                mean[f] = float(col.mean())
                sd = float(col.std())
                scale[f] = sd if sd > 1e-12 * max(1.0, abs(mean[f])) else 1.0
        self.mean_ = mean
        self.scale_ = scale
        self.thresholds_: list[np.ndarray] = []
        if self.steps > 1:
            Zs = self._standardise(A)
            qs = np.arange(1, self.steps) / self.steps
            self.thresholds_ = [np.unique(np.quantile(Zs[:, f], qs)) for f in range(F)]
        return self

    @property
    def n_outputs(self) -> int:
        """Columns :meth:`transform` returns."""
        return int(self.mean_.shape[0] + sum(t.size for t in self.thresholds_))

    def column_parents(self) -> np.ndarray:
        """(n_outputs,) int64: the input column each output column of :meth:`transform` comes
        from (the standardised columns, then each column's step indicators)."""
        if not hasattr(self, "mean_"):
            raise NotFittedError("FeatureTransform is not fitted: call fit() first")
        F = int(self.mean_.shape[0])
        steps = [np.full(t.size, f, dtype=np.int64) for f, t in enumerate(self.thresholds_)]
        return np.concatenate([np.arange(F, dtype=np.int64), *steps])

    def _apply_log(self, A: np.ndarray) -> np.ndarray:
        Z = A.copy()
        lc = self.log_columns_
        if lc.any():
            Z[:, lc] = np.log10(np.maximum(A[:, lc], 0.0) + self.offsets_[lc])
        return Z

    def transform(self, X: np.ndarray) -> np.ndarray:
        """(n, F) standardised features (float64)."""
        if not hasattr(self, "mean_"):
            raise NotFittedError("FeatureTransform is not fitted: call fit() first")
        Z = self._standardise(self._check_X(X, True))
        if not self.thresholds_:
            return Z
        steps = [(Z[:, f : f + 1] >= t[None, :]).astype(np.float64) for f, t in enumerate(self.thresholds_) if t.size]
        return np.column_stack([Z, *steps])

    def _standardise(self, A: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            Z = (self._apply_log(A) - self.mean_) / self.scale_
        Z = np.where(np.isfinite(Z), Z, 0.0)
        if self.clip is not None:
            # a map unlike the training maps (another sensor, a cleaner scanner) must not push a
            # patch arbitrarily far through a linear weight: clip at +-clip training std devs
            Z = np.clip(Z, -self.clip, self.clip)
        return Z

    def fit_transform(self, X: np.ndarray) -> np.ndarray:
        return self.fit(X).transform(X)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict; :meth:`from_dict` restores it exactly (floats survive JSON exactly)."""
        if not hasattr(self, "mean_"):
            raise NotFittedError("FeatureTransform is not fitted: nothing to save")
        return {
            "kind": "FeatureTransform",
            "version": 1,
            "log": self.log,
            "log_ratio": float(self.log_ratio),
            "clip": None if self.clip is None else float(self.clip),
            "names": None if self.names is None else list(self.names),
            "log_columns": [bool(v) for v in self.log_columns_],
            "offsets": [float(v) for v in self.offsets_],
            "mean": [float(v) for v in self.mean_],
            "scale": [float(v) for v in self.scale_],
            "steps": self.steps,
            "thresholds": [[float(v) for v in t] for t in self.thresholds_],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FeatureTransform:
        """Inverse of :meth:`to_dict`.

        Raises:
            ModelFormatError: the dict is not a saved FeatureTransform.
        """
        try:
            if d.get("kind") != "FeatureTransform" or d.get("version") != 1:
                raise ValueError(f"kind/version {d.get('kind')!r}/{d.get('version')!r}")
            clip = d.get("clip")
            t = cls(
                log=d["log"],
                log_ratio=float(d["log_ratio"]),
                clip=None if clip is None else float(clip),
                steps=int(d.get("steps", 0)),
                names=d.get("names"),
            )
            t.log_columns_ = np.asarray(d["log_columns"], dtype=bool)
            t.offsets_ = np.asarray(d["offsets"], dtype=np.float64)
            t.mean_ = np.asarray(d["mean"], dtype=np.float64)
            t.scale_ = np.asarray(d["scale"], dtype=np.float64)
            F = t.mean_.shape[0]
            if not (t.log_columns_.shape == t.offsets_.shape == t.scale_.shape == (F,)):
                raise ValueError("column arrays of different lengths")
            t.thresholds_ = [np.asarray(v, dtype=np.float64).reshape(-1) for v in d.get("thresholds", [])]
            if t.thresholds_ and len(t.thresholds_) != F:
                raise ValueError(f"{len(t.thresholds_)} threshold lists for {F} columns")
            # a hand-edited or damaged file must not classify quietly wrong (non-finite values
            # would be read as 0 further on)
            for name, arr in (("offsets", t.offsets_), ("mean", t.mean_), ("scale", t.scale_),
                              *(("thresholds", v) for v in t.thresholds_)):
                if not np.isfinite(arr).all():
                    raise ValueError(f"{name} has non-finite values")
            if (t.scale_ <= 0).any():
                raise ValueError("scale has values <= 0")
            if not np.isfinite(t.log_ratio) or (t.clip is not None and not (np.isfinite(t.clip) and t.clip > 0)):
                raise ValueError("log_ratio / clip must be finite (clip > 0)")
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ModelFormatError(
                f"feature transform is invalid: expected a saved FeatureTransform ({exc})"
            ) from exc
        return t
