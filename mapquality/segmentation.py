"""Plane-patch segmentation by grid-based region growing (Weingarten et al. 2003).

Steps, all vectorised over cells or points (the only Python loops run over the 27 neighbour offsets
of a voxel, the PCA axes, two-means iterations, refit passes, connected-component rounds and coarse
levels):

1. **Voxelise** the map into cubic cells of ``voxel_size_m`` (grown automatically for sparse maps,
   see :class:`SegmentationConfig`).
2. **Fit a plane per cell** by PCA. A cell is *planar* when its noise-corrected thickness
   ``sqrt(lambda_0 * n / (n - 3))`` is at most ``planar_sigmas * sigma`` and it is not a line.
3. **Split doubled cells.** A non-planar cell, or one thicker than ``split_sigmas * sigma``, may
   hold two parallel layers (a wall mapped twice by a SLAM error, 0.2 m apart, inside one voxel).
   Along each of the cell's PCA axes (smallest first) its points are split by a 1D two-means; the
   split is accepted when both halves are planar, parallel and farther apart than
   ``offset_sigmas * sigma``. Each half becomes its own *plane cell*: two layers stay two plane
   cells and, after merging, two patches.
4. **Merge** face/edge/vertex-neighbouring plane cells whose planes agree (normal angle at most
   ``normal_angle_deg`` and each centroid within ``offset_sigmas * sigma`` of the other's plane)
   by connected components (:func:`mapquality.voxels.connected_components`).
5. **Tile and refit (against chaining drift).** Each component is cut into tiles of bounded
   in-plane extent (below), each tile's plane is refitted from its cells' moments, and cells whose
   own plane disagrees with their tile's plane (angle, or centroid farther than
   ``region_offset_sigmas * sigma``) are taken out and regrouped among themselves; repeated
   ``refit_passes`` times. A slowly curving surface therefore cannot chain into one "plane".
6. **Attach points.** Every point (of planar cells, split cells, non-planar cells and cell borders
   alike) is re-assigned: to the nearest plane among the regions of its own cell's plane cells if
   one is within the region's attach distance; otherwise to the nearest such plane among the
   regions of its 26 neighbour cells; otherwise it stays unassigned (``-1``). A region's attach
   distance is ``attach_sigmas * sigma`` (at least ``attach_min_m``), or ``attach_rms`` times the
   region's own RMS distance to its plane when that is larger (a region's measured thickness:
   see "Noise scale" below), at most :data:`THICKNESS_CAP` times the former. Own-cell first
   keeps tile borders on cell borders (instead of dithering between coplanar tiles);
   nearest-plane resolves the two layers of a split cell point by point. Regions with fewer than
   ``min_patch_points`` points are dropped (``-1``).
7. **Coarse levels.** The points still in no patch are segmented again (steps 2-6, same sigma)
   ``coarse_levels`` times, on grids whose cells grow by ``coarse_growth`` each time (default:
   1.2, 1.44, 1.73, 2.07 and 2.49 times the voxel); each level's patches are added. Sparse
   stretches of a map (far ground, high facades) hold too few points per cell at the fine voxel
   but form planes at a coarser one; and since grids of incommensurate sizes are not nested, a
   plane piece that straddles cell borders at one size (a pillar, a window back, a kerb) can
   fall inside a cell at another.
8. **Final attach.** Every point still in no patch (clutter near a wall, points of regions too
   small to be patches, points of cells no plane fitted) joins the nearest patch plane within
   ``final_attach_sigmas * sigma`` (or ``attach_rms`` times the patch's RMS, as in step 6) among
   the patches with points in its own or a neighbouring cell of the grid of ``floor(coarsest
   level / voxel)`` voxels; otherwise it stays ``-1``. The patch planes are those of step 5
   (from the plane cells' moments). Two parallel layers farther apart than that stay two
   patches (each point goes to the nearer plane).

**Tiles: yes, large planes are split** into tiles of at most ``tile_size_m`` (default 3 m) along
each in-plane axis (balanced: a 7 m facade becomes three 2.3 m tiles). Reason: the patches are the
CRF's nodes, and a defect is local — a 0.2 m doubling over 3 m of a 60 m facade must change the
features of a few nodes, not be averaged away in one giant node whose mse, hull volume and time
variance then describe the whole street; a patch is labelled by the majority of its points, so a
patch that straddles the edge of a doubled region is half wrong whatever it is called. On the
synthetic ``paper`` maps 3 m tiles (~4,800 patches) raised the classifier's accuracy on unseen maps
by ~2.5 points over 6 m tiles (~3,300 patches); the paper has ~1,400 patches on its 1.3M-point
map. Tiles also keep per-patch work bounded. The cost is that a large true surface is covered by
several patches (it lowers the best-patch IoU of that surface); ``tile_size_m=None`` disables
tiling.

**Noise scale.** Every distance threshold is a multiple of the range-noise ``sigma`` (a fixed 5 cm
fails at sigma = 3 cm). ``sigma`` comes from the config, or is estimated from the data: on the
flat cells of the level-0 grid, grouped by orientation (level, sloped, steep), a low quantile
per group refined by pooling the clean cells (robust to doubled surfaces), and the largest of
the groups' values (:func:`_sigma_by_orientation`: a lidar's noise across a surface falls with
the incidence angle, and thresholds set by the quietest orientation -- a street sensor's
grazing view of the ground -- would reject the facades); when too few cells qualify, by
:func:`estimate_sigma` (all orientations pooled, cells sized to the point spacing). The result
records which (``PatchSet.sigma_source``). On the synthetic maps the grouped estimate is about
the simulated 2 cm range noise with or without pose errors, where the pooled one gives the
ground's few mm without errors (the sigma column of ``bench/segmentation.py``).
It decides what is planar, what is a doubled cell and what merges. Attaching points uses a
second scale, each region's own measured thickness (``attach_rms``): a surface built on two
passes a few cm apart, or with pose jitter, is thicker than the sensor noise, and a point within
that thickness of such a patch belongs to it (the patch's mse then flags the error) rather than
to no patch.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from mapquality.errors import EmptyMapError, MapFormatError, SegmentationError
from mapquality.patches import PatchSet, build_patches
from mapquality.voxels import (
    OFFSETS_13,
    OFFSETS_27,
    VoxelGrid,
    coarsen,
    col_max,
    col_min,
    connected_components,
    eigh3,
    group_moments,
    group_moments_cols,
    smallest_eigvec,
    sorted_group_moments,
    unique_sorted,
    voxelize,
)

if TYPE_CHECKING:
    from mapquality.pointmap import PointMap

logger = logging.getLogger(__name__)

#: Columns of :meth:`VoxelGrid.neighbours` holding the 13 positive offsets (each unordered pair of
#: neighbour cells once).
_POSITIVE_13 = np.array(
    [OFFSETS_27.tolist().index(o) for o in OFFSETS_13.tolist()], dtype=np.int64
)

__all__ = [
    "SegmentResult",
    "SegmentationConfig",
    "estimate_sigma",
    "segment",
    "segment_assignment",
    "segment_map",
    "segmentation_scores",
    "sigma_cell_size",
]


@dataclass(frozen=True)
class SegmentationConfig:
    """Settings of :func:`segment`. Distances in metres (map units), angles in degrees.

    Attributes:
        voxel_size_m: cell side of the plane-fitting grid (m). Default 0.5: a cell of a wall then
            holds ~30-300 points of a mobile-mapping map, enough for a stable PCA plane.
        adapt_voxel: if True (default), a map too sparse for ``voxel_size_m`` (the median point's
            cell holds fewer than ``target_cell_points`` points) gets the voxel doubled until it
            does (at most 10 doublings); airborne maps need this.
        target_cell_points: see ``adapt_voxel``. Default 8 (sparser stretches are left to the
            coarse level, see ``coarse_levels``).
        min_cell_points: fewest points for a cell (or a split half) to get a plane. Default 5:
            on the synthetic ``paper`` map a quarter of the points sit in 0.5 m cells of at most 8.
        planar_sigmas: a cell is planar when its corrected thickness is at most this many sigma.
            Default 4.0: real maps are thicker than the sensor noise alone (pose jitter, small
            misalignments); slightly doubled surfaces (under ``offset_sigmas`` apart) then stay
            one thick patch, which its mse feature flags (eq. 5's x1).
        split_sigmas: cells thicker than this many sigma (planar or not) are tested for two
            parallel layers (step 3). Default 2.0.
        line_ratio: a planar cell must also have ``sqrt(lambda_1) >= line_ratio * max(thickness,
            sigma / 4)``, so a line of points (a pole, a cell grazed by a wall) does not fix a
            normal. Default 3.0.
        normal_angle_deg: largest angle between the normals of two plane cells that merge, and
            between the two halves of a split cell. Default 10. (A cell may differ from its
            refitted region by up to twice this.)
        offset_sigmas: largest distance of a cell's centroid from a neighbour cell's plane for the
            two to merge, in sigma. Default 3.0.
        region_offset_sigmas: largest distance of a cell's centroid from its refitted region plane,
            in sigma (drift check). Default 3.0.
        refit_passes: refit-and-split passes against chaining drift. Default 1 (a second pass
            changed 0.1% of spc on the synthetic paper map and cost ~15% of the time).
        min_region_cells: fewest plane cells of a region that may attract points. Default 2: a
            lone tilted cell (a corner cell whose short second arm still passes the thickness
            test) would otherwise become a spurious diagonal patch.
        sigma_m: range-noise standard deviation (m); None (default) = estimate from the data.
        sigma_floor_m: lower bound on an *estimated* sigma (m); a sigma given as ``sigma_m`` is
            used as given. Default 0.01: the range accuracy of robotics LiDARs is about
            +-1-3 cm, and scans registered by a working SLAM or ICP agree to about that, however
            quiet each scan looks on its own (voxel-filtered or averaged scans show a few mm:
            the two fast_gicp Velodyne scans in ../shared/data estimate 1.5-5 mm). Judged against
            a few mm, every registration residual of a good map reads as a doubled surface and
            real misregistrations drown in them (``bench/realdata.py``, without time: a 30 cm
            shift between those scans was flagged on 3% of its visibly doubled points at the
            estimated sigma, on 34% with the 1 cm floor; the scans as registered had 3.5% and
            4.0% of their points flagged).
        attach_sigmas: a point joins a region whose plane is within this many sigma. Default 4.0.
        attach_min_m: ... but never less than this distance (m). Default 0.0.
        attach_rms: ... or within this many RMS point-to-plane distances of the region (its
            measured thickness), when that is larger, up to :data:`THICKNESS_CAP` times the
            sigma distance. Default 3.0; 0 uses sigma alone. Sigma is the sensor noise, but a
            surface seen on two passes a few cm apart, or with pose jitter, is thicker than
            that: such a patch then keeps its scattered points (its mse still flags it)
            instead of shedding them. The same holds for the final attach (step 8), with the
            patch's RMS over all its points.
        min_patch_points: regions with fewer points become -1. Default 50.
        tile_size_m: largest in-plane extent of a patch along each of its axes (m), or None for no
            tiling. Default 3.0 (see the module docstring for the reason). Never below four voxels.
        coarse_levels: after the pass at the chosen voxel, the points still in no patch are
            segmented again, this many times, on grids whose cell grows by ``coarse_growth``
            each time. Default 5. Sparse stretches of a mobile-mapping map (far ground, high
            facades) hold too few points per cell at the fine voxel but form planes at a coarser
            one; and grids of incommensurate sizes are not nested, so a plane piece that
            straddles cell borders at one size (a pillar, a window back, a kerb) can fall within
            a cell at another.
        coarse_growth: the cell side ratio between successive levels. Default 1.2 (levels at
            1.2, 1.44, 1.73, 2.07 and 2.49 voxels). On the synthetic paper maps, five levels at
            1.2 gave spc +0.06 over one level at 2.0 for ~0.2 s more.
        final_attach_sigmas: step 8's distance, in sigma (and ``attach_rms``); 0 disables the
            step. Default 3.0 (on the synthetic paper map it lifts spc from 0.78 to 0.82).
        split_all_axes: if True, non-planar cells are also tried for two layers along their two
            larger PCA axes (layers wider apart than the cell is wide). Default False: on the
            synthetic paper map it changed spc by 0.001 (and costs an eigen-decomposition of
            every non-planar cell).
    """

    voxel_size_m: float = 0.5
    adapt_voxel: bool = True
    target_cell_points: int = 8
    min_cell_points: int = 5
    planar_sigmas: float = 4.0
    split_sigmas: float = 2.0
    line_ratio: float = 3.0
    normal_angle_deg: float = 10.0
    offset_sigmas: float = 3.0
    region_offset_sigmas: float = 3.0
    refit_passes: int = 1
    min_region_cells: int = 2
    sigma_m: float | None = None
    sigma_floor_m: float = 0.01
    attach_sigmas: float = 4.0
    attach_min_m: float = 0.0
    attach_rms: float = 3.0
    min_patch_points: int = 50
    tile_size_m: float | None = 3.0
    coarse_levels: int = 5
    coarse_growth: float = 1.2
    final_attach_sigmas: float = 3.0
    split_all_axes: bool = False

    def __post_init__(self) -> None:
        def positive(name: str, value: float) -> None:
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, found {value!r}")

        positive("voxel_size_m", self.voxel_size_m)
        positive("planar_sigmas", self.planar_sigmas)
        positive("line_ratio", self.line_ratio)
        positive("offset_sigmas", self.offset_sigmas)
        positive("region_offset_sigmas", self.region_offset_sigmas)
        positive("attach_sigmas", self.attach_sigmas)
        positive("split_sigmas", self.split_sigmas)
        positive("sigma_floor_m", self.sigma_floor_m)
        if not (0 < self.normal_angle_deg < 90):
            raise ValueError(
                f"normal_angle_deg must be in (0, 90), found {self.normal_angle_deg!r}"
            )
        if self.sigma_m is not None:
            positive("sigma_m", self.sigma_m)
        if self.tile_size_m is not None:
            positive("tile_size_m", self.tile_size_m)
        if not (math.isfinite(self.final_attach_sigmas) and self.final_attach_sigmas >= 0):
            raise ValueError(
                f"final_attach_sigmas must be >= 0, found {self.final_attach_sigmas!r}"
            )
        if not (math.isfinite(self.attach_min_m) and self.attach_min_m >= 0):
            raise ValueError(f"attach_min_m must be >= 0, found {self.attach_min_m!r}")
        if not (math.isfinite(self.attach_rms) and self.attach_rms >= 0):
            raise ValueError(f"attach_rms must be >= 0, found {self.attach_rms!r}")
        if not (math.isfinite(self.coarse_growth) and self.coarse_growth > 1):
            raise ValueError(f"coarse_growth must be > 1, found {self.coarse_growth!r}")
        for name in (
            "target_cell_points",
            "min_patch_points",
            "refit_passes",
            "min_region_cells",
            "coarse_levels",
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"{name} must be an integer >= 0, found {v!r}")
        if not isinstance(self.min_cell_points, int) or self.min_cell_points < 4:
            raise ValueError(
                f"min_cell_points must be an integer >= 4, found {self.min_cell_points!r}"
            )


# ----------------------------------------------------------------------------- input checks


def _check_points(points_xyz: np.ndarray) -> np.ndarray:
    pts = np.asarray(points_xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise MapFormatError(f"points must be an (N, 3) array, found shape {pts.shape}")
    if pts.shape[0] == 0:
        raise EmptyMapError("map is empty: expected at least one point")
    if not np.isfinite(pts).all():
        bad = int((~np.isfinite(pts).all(axis=1)).sum())
        raise MapFormatError(f"points must be finite, found {bad} points with NaN or inf")
    return pts


# ----------------------------------------------------------------------------- sigma


def _sigma_from_grid(
    xyz_sorted: np.ndarray,
    cell_sorted: np.ndarray,
    counts: np.ndarray,
    cen: np.ndarray,
    evals: np.ndarray,
    evecs: _Axes,
    min_points: int,
    min_cells: int = 3,
) -> float | None:
    """Robust range-noise sigma from per-cell PCA (see :func:`estimate_sigma`); None when fewer
    than ``min_cells`` cells are usable."""
    min_points = max(min_points, 6)
    ok = counts >= min_points
    flat = _flat_cells(counts, evals, min_points)
    n_l = [counts[flat]]
    l0_l = [evals[flat, 0]]
    # cells holding two parallel layers (a doubled wall) are not flat: split them along their
    # smallest axis and use both halves when both are flat
    cand = np.flatnonzero(ok & ~flat & (counts >= 2 * min_points))
    if cand.size:
        sel, g = _select(cell_sorted, cand, counts.shape[0])
        cnt, _, _, ev = _two_means_halves(xyz_sorted, g, sel, cen[cand], evecs.axis(cand, 0))
        hflat = _flat_cells(cnt, ev, min_points)
        both = np.repeat(hflat[0::2] & hflat[1::2], 2)
        n_l.append(cnt[both])
        l0_l.append(ev[both, 0])
    n = np.concatenate(n_l).astype(np.float64)
    l0 = np.concatenate(l0_l)
    if n.size < max(min_cells, 3):
        return None
    return _pooled_sigma(n, l0)


def _flat_cells(counts: np.ndarray, evals: np.ndarray, min_points: int) -> np.ndarray:
    """(C,) bool: cells of at least ``min_points`` points that are flat -- thickness at most half
    the narrower in-plane spread, and not a line (a single scan line in a cell has a tiny
    lambda_0 whatever the range noise). ``evals`` (C, 3) ascending PCA eigenvalues."""
    return (
        (counts >= min_points)
        & (evals[:, 0] <= 0.25 * evals[:, 1])
        & (evals[:, 1] >= 0.04 * evals[:, 2])
    )


def _pooled_sigma(n: np.ndarray, l0: np.ndarray) -> float:
    """Robust sigma from cells of ``n`` points with smallest PCA eigenvalue ``l0`` (population)."""
    k = n - 3.0  # residual degrees of freedom of a fitted plane
    # sqrt(l0 * n / k) estimates sigma. Contamination (edges, corners, small structures, curved,
    # doubled or misaligned cells) only ever inflates it, so the estimate is the lower decile,
    # with each cell divided by the lower decile of sqrt(chi2_k / k) (Wilson-Hilferty,
    # z = -1.2816): pure noise then gives sigma whatever the mix of k, and up to ~9/10 of the
    # cells may be inflated (on synthetic maps with drift, the majority of flat cells hold two
    # slightly offset passes; a lower quartile gave 4-8x the sigma of the same scene without
    # pose errors, the decile 2-4x).
    a = 2.0 / (9.0 * k)
    q10 = np.maximum(1.0 - a - _Z_LOW * np.sqrt(a), 1e-3) ** 3
    raw = np.sqrt(l0 * n / k)
    rough = float(np.percentile(raw / np.sqrt(q10), _Q_LOW))
    # The decile alone is noisy when there are few cells (a room: ~100); refine it by pooling
    # the residuals of the cells of the clean mode (raw sigma at most POOL_SIGMAS x the rough
    # estimate: a pure-noise cell of k = 27 exceeds 1.5 sigma with probability ~2e-4, one of
    # k = 7 with ~3%, so the truncation bias is small, while doubled or curved cells beyond it
    # are left out; on hand-built planes 0.005-0.05 m this is within 6%).
    clean = raw <= _POOL_SIGMAS * rough
    if clean.sum() < 3:
        return rough
    return float(np.sqrt(np.sum(l0[clean] * n[clean]) / np.sum(k[clean])))


def _sigma_by_orientation(pca: _CellPCA, min_points: int = 10) -> float | None:
    """Range-noise sigma from the segmentation grid's flat cells, by surface orientation.

    A lidar's noise is along the beam, so across a surface it is the range noise times the
    cosine of the incidence angle: a street-level sensor sees the ground at grazing angles (a few
    mm across it) and facades more head-on (about the range noise), an aerial one the other way
    round. One low quantile over all flat cells finds the quietest orientation, and thresholds
    set from it reject the cells of the others as not planar. So the flat cells (as in
    :func:`_sigma_from_grid`, with at least ``min_points`` points) are grouped by the angle of
    their normal to the vertical -- level (< 30 deg), sloped, steep (> 60 deg) -- and each
    group holding at least :data:`ORIENT_MIN_CELLS` cells and :data:`ORIENT_MIN_SHARE` of the
    flat cells gets the robust estimate of :func:`_pooled_sigma`; the largest is returned: the
    noise of the noisiest common orientation. On the grid's own cells (0.5 m for dense maps,
    smaller than the cells of :func:`estimate_sigma`) drifted passes inflate the estimate far
    less. None when no group qualifies.
    """
    ev = pca.evals
    idx = np.flatnonzero(_flat_cells(pca.counts, ev, max(min_points, 6)))
    if idx.size < ORIENT_MIN_CELLS:
        return None
    nz = np.abs(pca.evecs.axis(idx, 0)[:, 2])
    group = np.digitize(nz, [0.5, math.sqrt(3.0) / 2.0])  # 0 steep, 1 sloped, 2 level
    n = pca.counts[idx].astype(np.float64)
    l0 = ev[idx, 0]
    need = max(ORIENT_MIN_CELLS, ORIENT_MIN_SHARE * idx.size)
    est = [_pooled_sigma(n[m], l0[m]) for m in (group == g for g in range(3)) if m.sum() >= need]
    return max(est) if est else None


#: An orientation group of flat cells counts for the noise estimate with at least this many cells...
ORIENT_MIN_CELLS = 50
#: ... and this share of all flat cells (a few sloped cells at wall feet are edges, not surfaces).
ORIENT_MIN_SHARE = 0.1

#: The sigma estimate is this percentile of the per-cell residual sigmas (see _sigma_from_grid)...
_Q_LOW = 10.0
#: ... with each divided by the same quantile of sqrt(chi2_k / k): z of the standard normal.
_Z_LOW = 1.2816
#: Cells up to this many rough sigmas are pooled into the final estimate.
_POOL_SIGMAS = 1.5


class _Axes:
    """PCA axes of cells, computed on demand for the few cells that need them.

    ``axes[idx]`` is ``(K, 3, 3)``: eigenvectors (columns, ascending eigenvalues) of
    ``cov[idx]``; ``axes.normal(idx)`` is the first column alone (about twice as fast).
    """

    def __init__(self, cov: np.ndarray, evals: np.ndarray) -> None:
        self.cov = cov
        self.evals = evals

    def __getitem__(self, idx: np.ndarray) -> np.ndarray:
        return eigh3(self.cov[idx])[1]

    def axis(self, idx: np.ndarray, k: int) -> np.ndarray:
        """(K, 3) eigenvector ``k`` (0 = smallest eigenvalue) of the cells ``idx``."""
        if k == 0:
            return smallest_eigvec(self.cov[idx], self.evals[idx])
        return eigh3(self.cov[idx])[1][:, :, k]


@dataclass
class _CellPCA:
    """A grid's points in cell order and the PCA of every cell."""

    xyz: np.ndarray  # (3, N) points in grid.order, rows x, y, z
    counts: np.ndarray  # (C,)
    cen: np.ndarray  # (C, 3)
    cov: np.ndarray  # (C, 3, 3)
    evals: np.ndarray  # (C, 3) ascending, >= 0
    evecs: _Axes


def _cell_pca(grid: VoxelGrid, pts: np.ndarray) -> _CellPCA:
    xyz = np.take(pts.T, grid.order, axis=1)  # (3, N); np.take is ~2x faster than [:, idx]
    cen, cov = sorted_group_moments(xyz.T, grid.starts)
    evals = eigh3(cov, vectors=False)[0]
    return _CellPCA(xyz, grid.counts, cen, cov, evals, _Axes(cov, evals))


#: Points a plane cell of the sigma grid should hold (the cell side adapts to the point spacing).
SIGMA_CELL_POINTS = 30
#: At most this many points (an order-invariant spatial subsample) are used to estimate sigma.
SIGMA_MAX_POINTS = 150_000
#: Cells of the sigma grid are at least this many (estimated) sigma wide.
SIGMA_CELL_SIGMAS = 20.0


def _spatial_subsample(local: np.ndarray, max_points: int) -> np.ndarray:
    """Indices of about ``max_points`` points chosen by a hash of their 1 mm-quantised position.

    Order-invariant (the choice depends on coordinates only), and subsampling leaves the
    per-point noise unchanged (the sigma grid's cells just grow to hold enough points).
    """
    N = local.shape[0]
    if N <= max_points:
        return np.arange(N, dtype=np.int64)
    h = np.zeros(N, dtype=np.int64)
    for a, prime in enumerate((73856093, 19349663, 83492791)):  # column by column: (N,) temps
        t = local[:, a] * 1000.0
        np.floor(t, out=t)
        q = t.astype(np.int64)
        q *= prime
        h ^= q
    h *= 2654435761  # mix (Knuth) and keep 32 bits
    h &= 0xFFFFFFFF
    return np.flatnonzero(h < int(max_points / N * 2**32))


def _median_cell_count(local: np.ndarray, size: float) -> float:
    """Median over points of the number of points in their cubic cell of side ``size``."""
    ijk = np.floor(local / size).astype(np.int64)
    span = col_max(ijk) + 1
    key = np.sort((ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2])
    first = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    cnt: np.ndarray = np.diff(np.append(first, key.shape[0])).astype(np.int64)
    return float(np.median(np.repeat(cnt, cnt)))  # each point counts its cell's size


def sigma_cell_size(local: np.ndarray, target_points: int = SIGMA_CELL_POINTS) -> float:
    """The cell side (m) at which the median point's cell holds about ``target_points`` points.

    Starts at 0.5 m and rescales by ``sqrt(target / median count)`` (points on surfaces: the count
    grows with the square of the side), three times, within [0.05, 50] m.
    """
    size = 0.5
    for _ in range(3):
        med = _median_cell_count(local, size)
        ratio = target_points / max(med, 1.0)
        if 0.8 <= ratio <= 1.25:
            break
        size = float(np.clip(size * math.sqrt(ratio), 0.05, 50.0))
    return size


def _estimate_sigma_local(
    local: np.ndarray, voxel_size_m: float | None, min_cell_points: int, max_points: int
) -> tuple[float | None, float]:
    sub = local[_spatial_subsample(local, max_points)]
    sub -= col_min(sub)
    size = voxel_size_m if voxel_size_m is not None else sigma_cell_size(sub)
    for _ in range(3):
        grid = voxelize(sub, size)
        pca = _cell_pca(grid, sub)
        s = _sigma_from_grid(
            pca.xyz, grid.cell_sorted(), pca.counts, pca.cen, pca.evals, pca.evecs,
            min_cell_points,
        )
        # the flatness test truncates cells whose noise is large against their in-plane spread
        # (variance size^2 / 12): cells at least SIGMA_CELL_SIGMAS * sigma wide keep that
        # truncation well above the decile; grow the cells (at most twice) if needed
        if voxel_size_m is not None or s is None or size >= SIGMA_CELL_SIGMAS * s:
            break
        size = min(SIGMA_CELL_SIGMAS * s, 50.0)
    return s, size


def estimate_sigma(
    points_xyz: np.ndarray,
    *,
    voxel_size_m: float | None = None,
    min_cell_points: int = 10,
    max_points: int = SIGMA_MAX_POINTS,
) -> float:
    """Estimate the range-noise standard deviation from local plane fits, all orientations pooled.

    (:func:`segment` estimates by orientation on its own grid first, see "Noise scale" in the
    module docstring, and uses this when too few cells qualify.)

    The map is cut into cubic cells whose side adapts to the point spacing
    (:func:`sigma_cell_size`: the median point's cell holds ~30 points, so a planar cell has
    enough points for a stable fit even on sparse maps, where fixed 0.5 m cells with >= 10
    points exist only at corners and clutter); each cell with enough points gets a PCA plane.
    Over the cells that look flat (smallest eigenvalue at most a quarter of the middle one, and
    the middle one at least 1/25 of the largest, so single scan lines are left out) -- and the
    halves of cells that hold two parallel layers (split by a two-means along the smallest axis)
    -- the per-cell residual sigma ``sqrt(lambda_0 * n / (n - 3))`` (a fitted plane uses 3
    degrees of freedom) is divided by the lower quartile of ``sqrt(chi2_k / k)``, ``k = n - 3``
    (Wilson-Hilferty), and the lower quartile over cells is returned: unbiased for pure noise,
    and robust to the many cells that edges, corners, small structures, doubled surfaces and
    misalignments inflate (they only ever inflate). Maps of more than ``max_points`` points are
    subsampled first (order-invariant, by a hash of the quantised position): the per-point
    noise does not change, the cells just grow.

    Args:
        points_xyz: (N, 3) float64 metres.
        voxel_size_m: fixed cell side (m), or None (default) to adapt it to the point spacing.
        min_cell_points: fewest points of a cell used (at least 6).
        max_points: subsample larger maps to about this many points.

    Returns:
        sigma in metres.

    Raises:
        EmptyMapError: no points.
        MapFormatError: not an (N, 3) array of finite numbers.
        SegmentationError: fewer than 3 planar cells with enough points to estimate from.
    """
    pts = _check_points(points_xyz)
    if voxel_size_m is not None and not (math.isfinite(voxel_size_m) and voxel_size_m > 0):
        raise ValueError(f"voxel_size_m must be > 0, found {voxel_size_m!r}")
    if max_points < 1000:
        raise ValueError(f"max_points must be >= 1000, found {max_points!r}")
    local = pts - col_min(pts)
    s, size = _estimate_sigma_local(local, voxel_size_m, min_cell_points, max_points)
    if s is None:
        raise SegmentationError(
            f"cannot estimate sigma: expected at least 3 planar cells of {size:.3g} m with "
            f">= {min_cell_points} points, found fewer"
        )
    return s


# ----------------------------------------------------------------------------- helpers


def _thickness(evals: np.ndarray, counts: np.ndarray) -> np.ndarray:
    n = counts.astype(np.float64)
    return np.sqrt(evals[:, 0] * n / np.maximum(n - 3.0, 1.0))


def _is_planar(
    evals: np.ndarray, counts: np.ndarray, sigma: float, cfg: SegmentationConfig
) -> np.ndarray:
    th = _thickness(evals, counts)
    return (
        (counts >= cfg.min_cell_points)
        & (th <= cfg.planar_sigmas * sigma)
        & (np.sqrt(evals[:, 1]) >= cfg.line_ratio * np.maximum(th, 0.25 * sigma))
    )


def _choose_grid(pts: np.ndarray, cfg: SegmentationConfig) -> tuple[VoxelGrid, VoxelGrid]:
    """The grid to segment on and the grid at ``voxel_size_m`` (the same unless adapted)."""
    grid = voxelize(pts, cfg.voxel_size_m)
    if not cfg.adapt_voxel:
        return grid, grid
    # median over points of their cell's count, for 2^k times the voxel, from the fine cells
    ijk, w = grid.ijk, grid.counts
    factor = 1
    for _ in range(10):
        if factor == 1:
            cnt = w
        else:
            key = (ijk - 1) // factor  # as coarsen() groups them
            span = col_max(key) + 1
            lin = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
            _, inv = np.unique(lin, return_inverse=True)
            cnt = np.bincount(inv, weights=w)[inv]
        o = np.argsort(cnt, kind="stable")
        cum = np.cumsum(w[o])
        med = float(cnt[o][np.searchsorted(cum, 0.5 * cum[-1])])
        if med >= cfg.target_cell_points:
            break
        factor *= 2
    return (grid if factor == 1 else coarsen(grid, factor)), grid


def _two_means_halves(
    xyz_sorted: np.ndarray,
    g: np.ndarray,
    sel: np.ndarray,
    cen_k: np.ndarray,
    axis_k: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split each of K cells in two by a 1D two-means along one axis per cell.

    Args:
        xyz_sorted: (3, N) points sorted by cell (rows x, y, z).
        g: (S,) candidate index in [0, K) of each selected point.
        sel: (S,) index into the columns of ``xyz_sorted`` of the selected points.
        cen_k: (K, 3) cell centroids.
        axis_k: (K, 3) unit split axis per cell.

    Returns:
        Moments of the 2K halves (half ``2k + s``, s = 1 on the positive side): counts (2K,),
        centroids (2K, 3), covariances (2K, 3, 3), eigenvalues (2K, 3) ascending.
    """
    K = cen_k.shape[0]
    x = np.take(xyz_sorted, sel, axis=1)
    r = np.zeros(sel.shape[0])
    for a in range(3):
        r += (x[a] - cen_k[g, a]) * axis_k[g, a]
    thr = np.zeros(K)
    for _ in range(3):
        grp = g * 2 + (r > thr[g])
        c2 = np.bincount(grp, minlength=2 * K).astype(np.float64)
        m = np.bincount(grp, weights=r, minlength=2 * K) / np.maximum(c2, 1.0)
        both = (c2[0::2] > 0) & (c2[1::2] > 0)
        thr = np.where(both, 0.5 * (m[0::2] + m[1::2]), thr)
    grp = g * 2 + (r > thr[g])
    cnt, hc, hcov = group_moments_cols(x, grp, 2 * K)
    ev = eigh3(hcov, vectors=False)[0]
    return cnt, hc, hcov, ev


def _select(
    cell_sorted: np.ndarray, cand: np.ndarray, n_cells: int
) -> tuple[np.ndarray, np.ndarray]:
    """Points (indices into the cell-sorted order) of the candidate cells, and their local index."""
    local = np.full(n_cells, -1, dtype=np.int64)
    local[cand] = np.arange(cand.size)
    lc = local[cell_sorted]
    sel = np.flatnonzero(lc >= 0)
    return sel, lc[sel]


def _split_layers(
    xyz_sorted: np.ndarray,
    cell_sorted: np.ndarray,
    cand: np.ndarray,
    all_axes: np.ndarray,
    cen: np.ndarray,
    evecs: _Axes,
    sigma: float,
    cfg: SegmentationConfig,
    n_cells: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split candidate cells into two parallel layers where that makes them planar.

    A split is accepted when both halves are planar, parallel (``normal_angle_deg``) and farther
    apart along the normal than ``offset_sigmas * sigma`` -- a doubled surface, not a corner or
    clutter (those points are attached later). Axes are tried smallest first and the first
    accepted one wins; only the candidates with ``all_axes`` (non-planar cells, whose layers may
    be wider apart than the cell is wide) try the two larger axes -- a planar-but-thick cell's
    layers can only lie along its smallest axis. Returned for the halves: cell index (H,), counts
    (H,), centroids (H, 3), covariances (H, 3, 3), unit normals (H, 3).
    """
    K = cand.size
    if K == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3))
    cos_t = math.cos(math.radians(cfg.normal_angle_deg))
    cells, cnts, cens, covs, nrms = [], [], [], [], []
    todo = cand
    for axis in range(3):  # smallest axis first; later axes only for cells not yet split
        if todo.size == 0:
            break
        sel, g = _select(cell_sorted, todo, n_cells)
        cnt, hc, hcov, ev = _two_means_halves(
            xyz_sorted, g, sel, cen[todo], evecs.axis(todo, axis)
        )
        planar = _is_planar(ev, cnt, sigma, cfg)
        hn = smallest_eigvec(hcov, ev)
        n0, n1 = hn[0::2], hn[1::2]
        parallel = np.abs(np.einsum("ki,ki->k", n0, n1)) >= cos_t
        gap = np.abs(np.einsum("ki,ki->k", hc[1::2] - hc[0::2], n0))
        # a doubled surface: both halves planar, parallel, and apart by more than their noise
        ok = planar[0::2] & planar[1::2] & parallel & (gap > cfg.offset_sigmas * sigma)
        idx = np.flatnonzero(ok)
        for half in (0, 1):
            cells.append(todo[idx])
            cnts.append(cnt[half::2][idx])
            cens.append(hc[half::2][idx])
            covs.append(hcov[half::2][idx])
            nrms.append(hn[half::2][idx])
        todo = todo[~ok & all_axes]
        all_axes = all_axes[~ok & all_axes]
    if not cells:
        e = np.zeros(0, dtype=np.int64)
        return e, e, np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3))
    return (
        np.concatenate(cells),
        np.concatenate(cnts),
        np.concatenate(cens),
        np.concatenate(covs),
        np.concatenate(nrms),
    )


def _orient(n: np.ndarray) -> np.ndarray:
    flip = (n[:, 2] < 0) | ((n[:, 2] == 0) & ((n[:, 0] < 0) | ((n[:, 0] == 0) & (n[:, 1] < 0))))
    out = n.copy()
    out[flip] *= -1.0
    return out


def _region_planes(
    label: np.ndarray, R: int, cnt: np.ndarray, cen: np.ndarray, cov: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Combine plane-cell moments into region count, centroid, unit normal (parallel axes) and
    mean squared point-to-plane distance (the smallest eigenvalue)."""
    w = cnt.astype(np.float64)
    n_r = np.bincount(label, weights=w, minlength=R)
    nn = np.maximum(n_r, 1.0)
    c_r = (
        np.stack([np.bincount(label, weights=w * cen[:, d], minlength=R) for d in range(3)], 1)
        / nn[:, None]
    )
    dc = cen - c_r[label]
    m = cov + dc[:, :, None] * dc[:, None, :]
    cov_r = np.zeros((R, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            v = np.bincount(label, weights=w * m[:, i, j], minlength=R) / nn
            cov_r[:, i, j] = v
            cov_r[:, j, i] = v
    ev = eigh3(cov_r, vectors=False)[0]
    return n_r, c_r, _orient(smallest_eigvec(cov_r, ev)), ev[:, 0]


def _tile(
    label: np.ndarray, R: int, normals: np.ndarray, c_r: np.ndarray, cen: np.ndarray, tile: float
) -> tuple[np.ndarray, int]:
    """Cut each region into balanced tiles of at most ``tile`` along its in-plane axes."""
    n = normals
    a = np.where(
        (np.abs(n[:, 2]) < 0.9)[:, None], np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    )
    u = np.cross(a, n)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(n, u)
    d = cen - c_r[label]
    pu = np.einsum("pi,pi->p", d, u[label])
    pv = np.einsum("pi,pi->p", d, v[label])
    idx = []
    spans = []
    for coord in (pu, pv):
        lo = np.full(R, np.inf)
        hi = np.full(R, -np.inf)
        np.minimum.at(lo, label, coord)
        np.maximum.at(hi, label, coord)
        ext = np.where(np.isfinite(lo), hi - lo, 0.0)
        nt = np.maximum(1, np.ceil(ext / tile - 1e-9)).astype(np.int64)
        width = np.where(nt > 1, ext / nt, 1.0)
        i = np.floor((coord - lo[label]) / width[label]).astype(np.int64)
        idx.append(np.clip(i, 0, nt[label] - 1))
        spans.append(int(nt.max()))
    key = (label.astype(np.int64) * spans[0] + idx[0]) * spans[1] + idx[1]
    uniq, inv = np.unique(key, return_inverse=True)
    return inv.astype(np.int64), int(uniq.shape[0])


def _plane_distance(
    xyz: np.ndarray, idx: np.ndarray, n_r: np.ndarray, off_r: np.ndarray, rr: np.ndarray
) -> np.ndarray:
    """``|n_r[rr] . p - off_r[rr]|`` for the points ``p = xyz[:, idx]`` of a (3, N) array."""
    d = xyz[0][idx] * n_r[rr, 0]
    d += xyz[1][idx] * n_r[rr, 1]
    d += xyz[2][idx] * n_r[rr, 2]
    d -= off_r[rr]
    return np.abs(d, out=d)


def _nearest_plane(
    q: np.ndarray,
    q_cell: np.ndarray,
    grid: VoxelGrid,
    src_cell: np.ndarray,
    src_reg: np.ndarray,
    planes: tuple[np.ndarray, np.ndarray],
    att: np.ndarray,
) -> np.ndarray:
    """For each query point, the nearest region plane within ``att`` among the regions offered
    by its own and its 26 neighbour cells.

    Args:
        q: (3, M) query points (rows x, y, z); q_cell: (M,) their cell index in ``grid``.
        src_cell, src_reg: (S,) pairs "cell offers region" (duplicates allowed).
        planes: unit normals (R, 3) and offsets (R,) of the region planes ``n . x = offset``.
        att: (R,) largest point-to-plane distance per region (m).

    Returns:
        (M,) int64 region, -1 where no offered plane is within ``att``; ties go to the smaller
        region id.
    """
    n_r, off_r = planes
    M = q.shape[1]
    out = np.full(M, -1, dtype=np.int64)
    R = int(n_r.shape[0])
    C = grid.n_cells
    if M == 0 or src_cell.size == 0 or R == 0:
        return out
    # the distinct (cell, region) offers, grouped by cell: cell c's are pair[s_start[c]:][:s_cnt[c]]
    # (index -1, an empty neighbour, reads the extra zero count at the end)
    pair = unique_sorted(src_cell.astype(np.int64) * R + src_reg)
    sc, sr = pair // R, pair % R
    s_cnt = np.zeros(C + 1, dtype=np.int64)
    s_cnt[:C] = np.bincount(sc, minlength=C)
    s_start = np.zeros(C + 1, dtype=np.int64)
    np.cumsum(s_cnt[:-1], out=s_start[1:])
    # candidate regions of each query cell: the union of the offers of its 27 neighbour cells.
    # Gathered from the query cells' neighbours, or pushed from the offering cells to theirs
    # (the same pairs: the neighbour relation is symmetric), whichever side has fewer cells.
    qc = unique_sorted(q_cell)
    Q = qc.shape[0]
    loc = np.full(C + 1, -1, dtype=np.int64)  # query cell -> its index in qc (-1: none)
    loc[qc] = np.arange(Q, dtype=np.int64)
    src_cells = sc[np.r_[True, sc[1:] != sc[:-1]]]
    if src_cells.shape[0] < Q:
        # offset-major: slot = offset * S + cell
        nb = np.take(grid.neighbours(), src_cells, axis=1).ravel()
        to_q = loc[nb]
        slot = np.flatnonzero(to_q >= 0)
        cell = src_cells[slot % src_cells.shape[0]]
        k = s_cnt[cell]
        ends = np.cumsum(k)
        rep = np.repeat(np.arange(slot.shape[0], dtype=np.int64), k)
        idx = np.arange(int(ends[-1]) if ends.size else 0, dtype=np.int64)
        idx += np.repeat(s_start[cell] - (ends - k), k)
        cand = unique_sorted(to_q[slot][rep] * R + sr[idx])
        del to_q, cell
    else:
        # offset-major: slot = offset * Q + query cell
        nb = np.take(grid.neighbours(), qc, axis=1).ravel()
        k = s_cnt[nb]
        slot = np.flatnonzero(k)
        k = k[slot]
        ends = np.cumsum(k)
        rep = np.repeat(np.arange(slot.shape[0], dtype=np.int64), k)
        idx = np.arange(int(ends[-1]) if ends.size else 0, dtype=np.int64)
        idx += np.repeat(s_start[nb[slot]] - (ends - k), k)
        cand = unique_sorted((slot[rep] % Q) * R + sr[idx])
    del nb, slot, k, ends, rep, idx, pair, sc, sr
    cand_q, cand_r = cand // R, cand % R
    del cand
    # drop candidates whose plane misses the query cell's box by more than `att` (exact: no point
    # of the cell can then be within `att`; 1e-6 m covers rounding)
    n_c = n_r[cand_r]
    centre = grid.origin + (grid.ijk[qc[cand_q]] + 0.5) * grid.size
    half = 0.5 * grid.size * np.abs(n_c).sum(axis=1)
    reach = np.abs(np.einsum("ci,ci->c", centre, n_c) - off_r[cand_r]) - half
    near = reach <= att[cand_r] + 1e-6
    cand_q, cand_r = cand_q[near], cand_r[near]
    if cand_q.size == 0:
        return out
    cnt = np.bincount(cand_q, minlength=Q)
    start = np.zeros(Q, dtype=np.int64)
    np.cumsum(cnt[:-1], out=start[1:])
    qloc = loc[q_cell]
    kpt = cnt[qloc]
    use = np.flatnonzero(kpt > 0)
    kpt = kpt[use]
    total = int(kpt.sum())
    blk = np.zeros(use.shape[0], dtype=np.int64)
    np.cumsum(kpt[:-1], out=blk[1:])
    ci = np.repeat(start[qloc[use]] - blk, kpt)
    ci += np.arange(total, dtype=np.int64)
    rr = cand_r[ci]
    del ci, qloc
    # |n . q - offset| per (point, candidate), column by column (1-D repeats and gathers)
    nT = np.ascontiguousarray(n_r.T)
    d = np.repeat(q[0][use], kpt) * nT[0][rr]
    d += np.repeat(q[1][use], kpt) * nT[1][rr]
    d += np.repeat(q[2][use], kpt) * nT[2][rr]
    d -= off_r[rr]
    np.abs(d, out=d)
    best = np.minimum.reduceat(d, blk)
    win = np.flatnonzero((d == np.repeat(best, kpt)) & (d <= att[rr]))
    del d
    pw = np.searchsorted(blk, win, side="right") - 1  # the query point of each winner
    firsts = np.empty(pw.shape[0], dtype=bool)
    if pw.size:
        firsts[0] = True
        np.not_equal(pw[1:], pw[:-1], out=firsts[1:])
    out[use[pw[firsts]]] = rr[win[firsts]]
    return out


#: A region's thickness-based attach distance is at most this many times its sigma-based one.
THICKNESS_CAP = 3.0


def _attach_distance(att: float, ms: np.ndarray, attach_rms: float) -> np.ndarray:
    """(R,) attach distance per region: ``att``, or ``attach_rms`` times the region's RMS
    point-to-plane distance ``sqrt(ms)`` when larger, at most ``THICKNESS_CAP * att``."""
    if attach_rms <= 0:
        return np.full(ms.shape[0], att)
    return np.clip(attach_rms * np.sqrt(np.maximum(ms, 0.0)), att, THICKNESS_CAP * att)


def _attach_rest(
    pts: np.ndarray,
    assignment: np.ndarray,
    R: int,
    grid: VoxelGrid,
    att: float,
    attach_rms: float = 0.0,
    planes: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Give each unassigned point to the nearest patch plane within ``att`` (metres; or
    ``attach_rms`` times the patch's RMS point-to-plane distance, see :func:`_attach_distance`),
    among the patches that have points in the point's own or its 26 neighbour cells of ``grid``.

    Patch planes are refitted from all their points (count, centroid, PCA normal). Returns the
    new (N,) assignment (patch ids unchanged; points with no such plane stay -1).
    """
    rest = np.flatnonzero(assignment < 0)
    if rest.size == 0:
        return assignment
    inside = np.flatnonzero(assignment >= 0)
    if planes is None:
        _, c_r, cov_r = group_moments(pts[inside], assignment[inside], R)
        ev = eigh3(cov_r, vectors=False)[0]
        n_r = smallest_eigvec(cov_r, ev)
        off_r = np.einsum("ri,ri->r", n_r, c_r)
        ms = ev[:, 0]
    else:
        n_r, off_r, ms = planes
    got = _nearest_plane(
        np.take(pts.T, rest, axis=1),
        grid.cell_of_point[rest],
        grid,
        grid.cell_of_point[inside],
        assignment[inside],
        (n_r, off_r), _attach_distance(att, ms, attach_rms),
    )
    out = assignment.copy()
    out[rest] = got
    return out


# ----------------------------------------------------------------------------- main


def segment_assignment(
    points_xyz: np.ndarray, config: SegmentationConfig | None = None
) -> tuple[np.ndarray, float, str, dict[str, float | int | str]]:
    """Per-point patch ids by region growing (the work of :func:`segment` before statistics).

    Args:
        points_xyz: (N, 3) float64 metres, local map frame.
        config: settings; default :class:`SegmentationConfig()`.

    Returns:
        ``(assignment, sigma_m, sigma_source, info)``: assignment (N,) int64 region ids (not
        necessarily contiguous), -1 = in no patch; the sigma used (m); ``"config"``,
        ``"estimated"`` or ``"floor"`` (the estimate was below ``sigma_floor_m``, or none was
        possible); and an info dict (voxel size, cell counts, ...).

    Raises:
        EmptyMapError, MapFormatError: bad points.
    """
    cfg = config if config is not None else SegmentationConfig()
    pts0 = _check_points(points_xyz)
    # exact enough and translation-invariant; stored as (3, N) rows (pts is its transpose view):
    # every per-point pass then reads contiguous memory
    xyz = np.ascontiguousarray(pts0.T)
    xyz -= col_min(pts0)[:, None]
    pts = xyz.T
    tic = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal tic
        now = time.perf_counter()
        info["t_" + name] = round(float(info.get("t_" + name, 0.0)) + now - tic, 4)
        tic = now

    info: dict[str, float | int | str] = {}
    grid, _ = _choose_grid(pts, cfg)
    C = grid.n_cells
    info.update(voxel_size_m=grid.size, n_cells=C)
    lap("voxel")
    pca = _cell_pca(grid, pts)
    lap("pca")

    if cfg.sigma_m is not None:
        sigma, source = float(cfg.sigma_m), "config"
    else:
        est = _sigma_by_orientation(pca)
        if est is None:
            est, _ = _estimate_sigma_local(pts, None, 10, SIGMA_MAX_POINTS)
        source = "estimated"
        info["sigma_estimate_m"] = float("nan") if est is None else float(est)
        if est is None:
            logger.info("too few planar cells to estimate sigma; using sigma_floor_m")  # floor_notice says it
            est = cfg.sigma_floor_m
        elif est < cfg.sigma_floor_m:
            # a quiet (filtered, averaged) or noise-free map: offsets below the floor are not
            # judged mapping errors. The user-facing commands say so (floor_notice); the log
            # keeps the numbers for library users
            logger.info(
                "estimated noise sigma %.2g m is below sigma_floor_m; using %.2g m (give the "
                "sensor's range noise with --sigma if it is known)", est, cfg.sigma_floor_m,
            )
        if est < cfg.sigma_floor_m or math.isclose(est, cfg.sigma_floor_m):
            source = "floor"  # what is used is the floor, not what was estimated
        sigma = max(est, cfg.sigma_floor_m)
    info["sigma_m"] = sigma
    lap("sigma")

    assignment, R, planes = _grow(grid, pca, sigma, cfg, info, lap)
    plane_l = [planes]
    del pca  # the sorted copy of the points and the cell moments are not needed any more
    info["n_patches_level0"] = R
    size = grid.size
    for level in range(1, cfg.coarse_levels + 1):
        rest = np.flatnonzero(assignment < 0)
        if rest.shape[0] < max(cfg.min_patch_points, cfg.min_cell_points):
            break
        size = grid.size * cfg.coarse_growth**level
        sub = np.take(xyz, rest, axis=1).T
        g2 = voxelize(sub, size)
        pca2 = _cell_pca(g2, sub)
        lap("coarse_grid")
        a2, R2, planes = _grow(g2, pca2, sigma, cfg, info, lap)
        plane_l.append(planes)
        got = a2 >= 0
        assignment[rest[got]] = a2[got] + R
        R += R2
        info[f"n_patches_level{level}"] = R2
    if cfg.final_attach_sigmas > 0 and R > 0:
        n_before = int((assignment >= 0).sum())
        factor = max(1, math.floor(size / grid.size + 1e-9))
        g_final = grid if factor == 1 else coarsen(grid, factor)
        pl_all = (
            np.concatenate([p_[0] for p_ in plane_l]),
            np.concatenate([p_[1] for p_ in plane_l]),
            np.concatenate([p_[2] for p_ in plane_l]),
        )
        assignment = _attach_rest(
            pts,
            assignment,
            R,
            g_final,
            max(cfg.final_attach_sigmas * sigma, cfg.attach_min_m),
            cfg.attach_rms,
            pl_all,
        )
        info["n_final_attached"] = int((assignment >= 0).sum()) - n_before
        lap("final_attach")
    info["n_patches"] = R
    return assignment, sigma, source, info


def floor_notice(sigma_m: float | None, sigma_source: str, info: dict[str, float | int | str]) -> str | None:
    """The sentence for the user when the noise sigma used is ``sigma_floor_m`` rather than the
    estimate (``sigma_source == "floor"``), else None."""
    if sigma_source != "floor" or sigma_m is None:
        return None
    est = float(info.get("sigma_estimate_m", float("nan")))
    seen = f"estimated at {est * 1000:.1f} mm" if math.isfinite(est) else "not estimable (too few flat spots)"
    return (
        f"the map's noise was {seen}; {sigma_m * 100:.1f} cm (sigma_floor_m) was used instead, so "
        f"offsets under about {3 * sigma_m * 100:.0f} cm are not judged errors; if the sensor is more "
        "accurate than that, give its range noise with --sigma"
    )


def sparse_notice(sigma_m: float | None, sigma_source: str, info: dict[str, float | int | str],
                  voxel_size_m: float) -> str | None:
    """The sentence for the user when the noise sigma was estimated on cells grown past
    ``voxel_size_m`` because the map is sparse (``info["voxel_size_m"]``, segmentation's adapted
    grid), else None.

    Such cells hold edges, corners and doubled surfaces as well as noise, so the estimate runs
    high: 4.6 cm for the 2 cm noise of a 150k-point synthetic ``small`` map (2.2 cm at 600k
    points of the same scene), 3.2 cm on the real Ouster frames voxel-filtered at 0.2 m and
    5.4 cm at 0.4 m against 1.5 cm unfiltered (``bench/sparse.py``) -- and an offset under
    3 sigma is not seen as a doubled surface.
    """
    used = info.get("voxel_size_m")
    if sigma_source != "estimated" or sigma_m is None or not isinstance(used, (int, float)):
        return None
    if float(used) <= 1.01 * voxel_size_m:
        return None
    return (
        f"the map is sparse for estimating its noise (cells had to grow to {float(used):.2g} m to hold "
        f"enough points, and cells that large hold edges and doubled surfaces as well as noise): the "
        f"noise sigma estimated, {sigma_m * 100:.2g} cm, may be well above the sensor's (2-4 times on "
        f"sparse or voxel-filtered test maps), and offsets under about {3 * sigma_m * 100:.0f} cm are not "
        "judged errors; if the sensor's range noise is known, give it with --sigma"
    )


def _no_planes() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.zeros((0, 3)), np.zeros(0), np.zeros(0)


def _grow(
    grid: VoxelGrid,
    pca: _CellPCA,
    sigma: float,
    cfg: SegmentationConfig,
    info: dict[str, float | int | str],
    lap: Callable[[str], None],
) -> tuple[np.ndarray, int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Steps 2-6 on one grid: plane cells, merging, tiling, refits and point attachment.

    Returns (N,) int64 patch ids 0..R-1 (-1 = none; only patches of at least
    ``min_patch_points`` points are kept, renumbered densely) and R.
    """
    xyz, counts, cen, cov, evals, evecs = (
        pca.xyz, pca.counts, pca.cen, pca.cov, pca.evals, pca.evecs
    )
    N = xyz.shape[1]
    C = grid.n_cells
    cell_sorted = grid.cell_sorted()

    planar = _is_planar(evals, counts, sigma, cfg)
    # split candidates: non-planar cells, and planar ones thicker than split_sigmas (two layers a
    # little more than offset_sigmas apart still pass the thickness test)
    thick = _thickness(evals, counts) > cfg.split_sigmas * sigma
    cand = np.flatnonzero((~planar | thick) & (counts >= 2 * cfg.min_cell_points))
    s_cell, s_cnt, s_cen, s_cov, s_n = _split_layers(
        xyz, cell_sorted, cand, ~planar[cand] & cfg.split_all_axes, cen, evecs, sigma, cfg, C
    )
    planar[s_cell] = False  # a split cell is represented by its halves
    pl = np.flatnonzero(planar)
    pc_cell = np.concatenate([pl, s_cell])
    pc_cnt = np.concatenate([counts[pl], s_cnt])
    pc_cen = np.concatenate([cen[pl], s_cen])
    pc_cov = np.concatenate([cov[pl], s_cov])
    pc_n = np.concatenate([smallest_eigvec(cov[pl], evals[pl]), s_n])
    o = np.argsort(pc_cell, kind="stable")
    pc_cell, pc_cnt, pc_cen, pc_cov, pc_n = pc_cell[o], pc_cnt[o], pc_cen[o], pc_cov[o], pc_n[o]
    P = pc_cell.shape[0]
    lap("split")
    info["n_plane_cells"] = int(info.get("n_plane_cells", 0)) + P
    info["n_split_cells"] = int(info.get("n_split_cells", 0)) + int(s_cell.shape[0])
    if P == 0:
        return np.full(N, -1, dtype=np.int64), 0, _no_planes()
    pc_n = _orient(pc_n)

    # --- merge edges between neighbouring plane cells
    cos_t = math.cos(math.radians(cfg.normal_angle_deg))
    off_t = cfg.offset_sigmas * sigma
    # plane cells of cell c: pc_first[c] and, for a split cell, pc_first[c] + 1 (pc_cell is
    # sorted); index -1 (an empty neighbour) reads the extra zero count at the end
    pc_n_in = np.zeros(C + 1, dtype=np.int64)
    pc_n_in[:C] = np.bincount(pc_cell, minlength=C)
    pc_first = np.zeros(C + 1, dtype=np.int64)
    np.cumsum(pc_n_in[:-1], out=pc_first[1:])
    nb13 = np.take(grid.neighbours()[_POSITIVE_13], pc_cell, axis=1)  # (13, P)
    ei_l, ej_l = [], []
    for dup in (0, 1):
        oc, qi = np.nonzero(pc_n_in[nb13] > dup)
        ei_l.append(qi)
        ej_l.append(pc_first[nb13[oc, qi]] + dup)
    ei = np.concatenate(ei_l)
    ej = np.concatenate(ej_l)
    dcen = pc_cen[ej] - pc_cen[ei]
    ok = (
        (np.abs(np.einsum("ei,ei->e", pc_n[ei], pc_n[ej])) >= cos_t)
        & (np.abs(np.einsum("ei,ei->e", dcen, pc_n[ei])) <= off_t)
        & (np.abs(np.einsum("ei,ei->e", dcen, pc_n[ej])) <= off_t)
    )
    ei, ej = ei[ok], ej[ok]
    lap("edges")

    # --- connected components, tiling and refit passes against drift
    tile = None if cfg.tile_size_m is None else max(cfg.tile_size_m, 4.0 * grid.size)
    level = np.zeros(P, dtype=np.int64)
    reg_off_t = cfg.region_offset_sigmas * sigma
    cos_2t = math.cos(math.radians(min(2.0 * cfg.normal_angle_deg, 89.0)))
    for it in range(cfg.refit_passes + 1):
        keep = level[ei] == level[ej]
        R, label = connected_components(P, ei[keep], ej[keep])
        if tile is not None:
            _, c_r, n_r, _ = _region_planes(label, R, pc_cnt, pc_cen, pc_cov)
            label, R = _tile(label, R, n_r, c_r, pc_cen, tile)
        w_r, c_r, n_r, ms_r = _region_planes(label, R, pc_cnt, pc_cen, pc_cov)
        if it == cfg.refit_passes:
            break
        # the centroid is the robust part of a small cell's fit; its normal only needs to be
        # roughly right (twice the merge angle)
        bad = (np.abs(np.einsum("pi,pi->p", pc_n, n_r[label])) < cos_2t) | (
            np.abs(np.einsum("pi,pi->p", pc_cen - c_r[label], n_r[label])) > reg_off_t
        )
        if not bad.any():
            break
        level[bad] += 1
    info["n_regions"] = int(info.get("n_regions", 0)) + R
    lap("merge")
    n_cells_r = np.bincount(label, minlength=R)
    # hopeless regions attract no points
    alive = (w_r >= max(cfg.min_patch_points, 1) * 0.5) & (n_cells_r >= cfg.min_region_cells)

    att = _attach_distance(max(cfg.attach_sigmas * sigma, cfg.attach_min_m), ms_r, cfg.attach_rms)
    off_r = np.einsum("ri,ri->r", n_r, c_r)

    # --- phase 1: a point whose own cell holds a plane cell of a live region within `att` of
    # that region's plane joins it (the nearer of the two for a split cell). Own-cell first keeps
    # tile and patch borders on cell borders instead of dithering between coplanar planes.
    own = np.full((C, 2), -1, dtype=np.int64)
    first_pc = np.ones(P, dtype=bool)
    first_pc[1:] = pc_cell[1:] != pc_cell[:-1]
    own[pc_cell[first_pc], 0] = label[first_pc]
    own[pc_cell[~first_pc], 1] = label[~first_pc]
    own[own >= 0] = np.where(alive[own[own >= 0]], own[own >= 0], -1)
    assign_sorted = np.full(N, -1, dtype=np.int64)
    best_d = np.full(N, np.inf)
    for col in (0, 1):
        r_pt = own[cell_sorted, col]
        has = np.flatnonzero(r_pt >= 0)
        rr = r_pt[has]
        d = _plane_distance(xyz, has, n_r, off_r, rr)
        better = (d <= att[rr]) & (d < best_d[has])
        assign_sorted[has[better]] = rr[better]
        best_d[has[better]] = d[better]
    del best_d, r_pt, has, rr, d, better  # ~5 arrays of N: not needed in phase 2
    lap("attach_own")
    # --- phase 2: the rest (non-planar cells, outliers) tries the live regions of the 26
    # neighbour cells too, and joins the nearest plane within `att`
    rest = np.flatnonzero(assign_sorted < 0)
    if rest.size:
        src = np.flatnonzero(alive[label])
        got = _nearest_plane(
            np.take(xyz, rest, axis=1),
            cell_sorted[rest],
            grid,
            pc_cell[src],
            label[src],
            (n_r, off_r),
            att,
        )
        assign_sorted[rest] = np.where(got >= 0, got, assign_sorted[rest])
    lap("attach")
    assignment = np.empty(N, dtype=np.int64)
    assignment[grid.order] = assign_sorted
    sizes = np.bincount(assignment[assignment >= 0], minlength=R)
    keep = sizes >= max(cfg.min_patch_points, 1)
    dense = np.full(R + 1, -1, dtype=np.int64)
    dense[:R][keep] = np.arange(int(keep.sum()))
    planes = (n_r[keep], off_r[keep], ms_r[keep])
    return dense[assignment], int(keep.sum()), planes  # index -1 hits dense[R] = -1


def segment(
    points_xyz: np.ndarray,
    times_s: np.ndarray | None = None,
    config: SegmentationConfig | None = None,
    *,
    hulls: bool = True,
) -> PatchSet:
    """Segment a map into plane patches.

    Args:
        points_xyz: (N, 3) float64 metres, local map frame.
        times_s: (N,) float64 seconds per point, or None.
        config: settings; default :class:`SegmentationConfig()`.
        hulls: compute the patches' convex hulls; False defers them to
            :func:`mapquality.patches.compute_hulls` (their fields stay 0 until then).

    Returns:
        The :class:`~mapquality.patches.PatchSet` (``assignment`` -1 = in no patch), with
        ``sigma_m`` and ``sigma_source`` (``"config"`` | ``"estimated"`` | ``"floor"``) set and ``info`` holding
        the voxel size used and counts.

    Raises:
        EmptyMapError: no points.
        MapFormatError: points not (N, 3) finite, or times of the wrong length.
    """
    pts = _check_points(points_xyz)
    if times_s is not None:
        t = np.asarray(times_s, dtype=np.float64).reshape(-1)
        if t.shape[0] != pts.shape[0]:
            raise MapFormatError(f"times_s has {t.shape[0]} values for {pts.shape[0]} points")
        times_s = t
    assignment, sigma, source, info = segment_assignment(pts, config)
    ps = build_patches(pts, assignment, times_s, sigma_m=sigma, sigma_source=source, hulls=hulls)
    ps.info.update(info)
    return ps


@dataclass(frozen=True)
class SegmentResult:
    """What ``mapquality segment`` reports: patch count, coverage and the noise sigma used."""

    n_patches: int
    points_in_patches: int
    sigma_m: float
    sigma_source: str
    info: dict[str, float | int | str] = field(default_factory=dict)


def segment_map(
    pmap: PointMap, config: SegmentationConfig | None = None
) -> tuple[PointMap, SegmentResult]:
    """The map with a ``patch`` field (int32, -1 = in no patch), same point order.

    Only the assignment is computed (no per-patch statistics), with the patch ids that
    :func:`segment` gets: ids made contiguous in ascending order, as ``build_patches`` does.
    The ``mapquality segment`` command is this function; it needs no scipy.
    """
    assign, sigma, source, info = segment_assignment(pmap.points_xyz, config)
    inside = assign >= 0
    used = np.zeros(int(assign.max()) + 1 if inside.any() else 0, dtype=bool)
    used[assign[inside]] = True
    dense = np.cumsum(used) - 1  # ids in ascending order, as np.unique(..., return_inverse) would
    patch = np.full(pmap.n_points, -1, dtype=np.int32)
    patch[inside] = dense[assign[inside]]
    res = SegmentResult(int(used.sum()), int(inside.sum()), float(sigma), source, info)
    return pmap.with_fields(patch=patch), res


# ----------------------------------------------------------------------------- scores


def segmentation_scores(
    assignment: np.ndarray, surface: np.ndarray, *, min_surface_points: int = 200
) -> dict[str, float | int]:
    """Score a segmentation against true surfaces.

    Args:
        assignment: (N,) integer patch id per point, -1 = in no patch.
        surface: (N,) integer true plane id per point, -1 = on no plane (clutter).
        min_surface_points: surfaces with fewer points are left out of the mIoU.

    Returns:
        A dict with

        * ``spc``: among the points on a true surface (``surface >= 0``), the share that are in a
          patch *and* on that patch's majority surface (majority over its points with
          ``surface >= 0``); clutter points cannot be "on" a surface, so they are left out of the
          denominator;
        * ``spc_all``: the same count over all N points (clutter included in the denominator);
        * ``purity``: the same count over the points that are in a patch;
        * ``miou``: mean over true surfaces with at least ``min_surface_points`` points of the best
          IoU (``|S & P| / |S | P|``) with any patch; ``nan`` when there is no such surface;
        * ``n_patches``, ``n_surfaces`` (counted for the mIoU), ``coverage`` (share of points in a
          patch).

    Raises:
        ValueError: the arrays differ in length.
    """
    a = np.asarray(assignment).astype(np.int64).reshape(-1)
    s = np.asarray(surface).astype(np.int64).reshape(-1)
    if a.shape != s.shape:
        raise ValueError(f"assignment has {a.shape[0]} entries but surface has {s.shape[0]}")
    N = a.shape[0]
    both = (a >= 0) & (s >= 0)
    _, ai = np.unique(a[a >= 0], return_inverse=True)
    a_dense = np.full(N, -1, dtype=np.int64)
    a_dense[a >= 0] = ai
    P = int(ai.max()) + 1 if ai.size else 0
    s_ids, si = np.unique(s[s >= 0], return_inverse=True)
    s_dense = np.full(N, -1, dtype=np.int64)
    s_dense[s >= 0] = si
    S = int(s_ids.shape[0])
    result: dict[str, float | int] = {
        "n_patches": P,
        "coverage": float((a >= 0).mean()) if N else 0.0,
    }
    if P == 0 or S == 0 or not both.any():
        result.update(spc=0.0, spc_all=0.0, purity=0.0, miou=float("nan") if S == 0 else 0.0)
        result["n_surfaces"] = 0
        return result
    pair = a_dense[both] * S + s_dense[both]
    up, inter = np.unique(pair, return_counts=True)
    pp, ss = up // S, up % S
    # majority surface per patch: the largest intersection (ties: smallest surface id)
    o = np.lexsort((ss, -inter, pp))
    pp_o, inter_o = pp[o], inter[o]
    firsts = np.ones(pp_o.shape[0], dtype=bool)
    firsts[1:] = pp_o[1:] != pp_o[:-1]
    correct = int(inter_o[firsts].sum())
    n_surface_pts = int((s >= 0).sum())
    result["spc"] = correct / n_surface_pts
    result["spc_all"] = correct / N
    result["purity"] = correct / int((a >= 0).sum())
    size_p = np.bincount(a_dense[a_dense >= 0], minlength=P)
    size_s = np.bincount(s_dense[s_dense >= 0], minlength=S)
    iou = inter / (size_p[pp] + size_s[ss] - inter)
    best = np.zeros(S)
    np.maximum.at(best, ss, iou)
    big = size_s >= min_surface_points
    result["n_surfaces"] = int(big.sum())
    result["miou"] = float(best[big].mean()) if big.any() else float("nan")
    return result
