"""Second-layer evidence: is there another copy of this surface just in front of or behind it?

The signature of a SLAM error is a *doubled* surface: the same wall or ground built twice under
different pose errors, the copies a few centimetres to a metre or two apart. Region growing turns
the copies into two parallel patches when they are far enough apart, merges them into one thick
patch when they are close, and leaves many of their points in no patch at all when the copies are
sparse. The patch-pair overlap of eq. 6 sees only the first case; this module looks at the raw
points, so it sees all three.

For a patch ``p`` with unit normal ``n``, in-plane axes ``(u, v)`` and noise ``sigma``, every map
point ``q`` that is not in ``p`` and lies in ``p``'s footprint is a **second-layer point** when

* its offset along the normal is beyond the noise and within reach: ``max(3 sigma, 3 cm) < |n . (q - x)| <=
  max_offset_m`` (x: the patch centroid; the patch's own points lie within ~sigma of it);
* it falls into a cell of ``p``'s own 2D occupancy grid (cell ``cell_m``): the patch really covers
  that spot, so a door recessed into a hole of a facade, or a kerb next to the road, is not on top
  of the facade or road (occupancy, unlike a convex hull, keeps holes);
* it belongs to a *layer*: at least ``min_points`` such points in the same cell at about the same
  signed offset (bins of ``layer_m``) — a copy of a surface is itself a surface, while foliage,
  cars and people in front of a wall scatter over many offsets;
* it is not on a surface at an angle to ``p``: a point in a patch whose normal differs from ``n``
  by more than ``max_angle_deg`` (the ground at a wall's foot, a perpendicular wall at a corner)
  is structure, not a copy. Points in no patch count (sparse copies often form none).

Candidates are gathered from a 0.5 m voxel index by probing the slab ``|d| <= max_offset_m`` over
the patch's occupied cells every 0.25 m (voxels that only clip the slab's rim may be missed: a
lower bound on the evidence, at a fraction of the cost of a KD-tree sphere around each patch).

Per patch this gives ``doubled_share``, the share of the patch's occupied cells holding at least
``min_points`` second-layer points; ``doubled_offset_m``, the median |normal offset| of those
points; and ``doubled_gap_s``, a low quantile (``gap_quantile``) of the |time difference| between a
second-layer point and the mean time of the patch's own points in the same cell (NaN without time or without second-layer
points). The last one is the temporal cue of stage 2 in its most direct form: a copy built seconds
apart points to a failed scan match, one built minutes apart to a missed loop closure.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mapquality.patches import PatchSet

logger = logging.getLogger(__name__)


#: Smallest normal offset that counts as a copy (metres): 3 sigma, but never below the few
#: centimetres of a LiDAR's real range error, which an under-estimated sigma (a single clean scan,
#: a ground ring at grazing incidence) would otherwise turn into "second layers".
MIN_OFFSET_M = 0.03

VOXEL_M = 0.5  # voxel of the candidate index; the slab is probed every VOXEL_M / 2


class _VoxelIndex:
    """Points bucketed by a cubic voxel, for gathering the points of the voxels a set of probe
    positions falls in (a slab's worth of points instead of a KD-tree sphere around a patch)."""

    def __init__(self, pts: np.ndarray, size: float) -> None:
        self.size = size
        self.lo = pts.min(axis=0) - size
        ijk = np.floor((pts - self.lo) / size).astype(np.int64)
        self.span = ijk.max(axis=0) + 3
        key = self._key(ijk)
        self.order = np.argsort(key, kind="stable")
        sk = key[self.order]
        self.keys, self.starts, counts = np.unique(sk, return_index=True, return_counts=True)
        self.ends = self.starts + counts

    def _key(self, ijk: np.ndarray) -> np.ndarray:
        return (ijk[:, 0] * self.span[1] + ijk[:, 1]) * self.span[2] + ijk[:, 2]

    def points_near(self, probes: np.ndarray) -> np.ndarray:
        """Indices of the points in the voxels that contain any of ``probes`` (each once)."""
        ijk = np.floor((probes - self.lo) / self.size).astype(np.int64)
        ok = np.all((ijk >= 0) & (ijk < self.span), axis=1)
        key = np.unique(self._key(ijk[ok]))
        pos = np.minimum(np.searchsorted(self.keys, key), self.keys.size - 1)
        pos = pos[self.keys[pos] == key]
        if pos.size == 0:
            return np.zeros(0, dtype=np.int64)
        st, en = self.starts[pos], self.ends[pos]
        lens = en - st
        idx = np.repeat(st - np.concatenate([[0], np.cumsum(lens)[:-1]]), lens) + np.arange(lens.sum())
        return self.order[idx]


@dataclass(frozen=True)
class LayerStats:
    """Per-patch second-layer evidence (see the module docstring).

    Attributes:
        doubled_share: (P,) float64 in [0, 1], at ``max_offset_m``.
        doubled_share_near: (P,) float64 in [0, 1], counting only copies within ``near_offset_m``.
        doubled_offset_m: (P,) float64 metres, 0 where there is no second layer.
        doubled_gap_s: (P,) float64 seconds, NaN where there is no time or no second layer.
    """

    doubled_share: np.ndarray
    doubled_share_near: np.ndarray
    doubled_offset_m: np.ndarray
    doubled_gap_s: np.ndarray


def second_layer_stats(
    patches: PatchSet,
    points_xyz: np.ndarray,
    times_s: np.ndarray | None,
    *,
    sigma_m: float,
    max_offset_m: float = 2.5,
    near_offset_m: float = 1.0,
    cell_m: float = 0.25,
    max_angle_deg: float = 25.0,
    min_points: int = 3,
    layer_m: float | None = None,
    gap_quantile: float = 0.1,
) -> LayerStats:
    """Second-layer evidence of every patch.

    Args:
        patches: the plane patches.
        points_xyz: (N, 3) float64 metres, the map (local frame).
        times_s: (N,) float64 seconds, or None.
        sigma_m: range-noise sigma (metres); the offset floor is 3 sigma (at least MIN_OFFSET_M).
        max_offset_m: largest normal offset counted as a copy (metres); a missed loop closure
            can leave copies a couple of metres apart.
        near_offset_m: the reach of ``doubled_share_near`` (metres), for copies close by.
        cell_m: occupancy cell of a patch (metres).
        max_angle_deg: points in patches at a larger angle are not copies.
        min_points: second-layer points a cell needs, at about the same offset, to count as doubled.
        gap_quantile: which quantile of the copies' time gaps is reported (a low one: a failed
            scan match has *some* copy built seconds apart, a missed loop closure has none).
        layer_m: width of the signed-offset bins that make a layer (metres); None = max(4 sigma, 4 cm).

    Returns:
        The :class:`LayerStats`.
    """
    pts = np.asarray(points_xyz, dtype=np.float64)
    P = patches.n_patches
    share = np.zeros(P)
    share_near = np.zeros(P)
    offset = np.zeros(P)
    gap = np.full(P, np.nan)
    if P == 0:
        return LayerStats(share, share_near, offset, gap)
    grid = _VoxelIndex(pts, VOXEL_M)
    floor = max(3.0 * float(sigma_m), MIN_OFFSET_M)
    if layer_m is None:
        layer_m = max(4.0 * float(sigma_m), 0.04)
    cos_max = float(np.cos(np.radians(max_angle_deg)))
    steps = np.arange(-max_offset_m, max_offset_m + 1e-9, VOXEL_M / 2.0)
    assign = patches.assignment
    normals = patches.normals
    for p in range(P):
        n = normals[p]
        frame = np.stack([patches.basis_uv[p, 0], patches.basis_uv[p, 1], n])
        own = patches.indices(p)
        own_uvd = (pts[own] - patches.centroids[p]) @ frame.T
        own_cells = np.floor(own_uvd[:, :2] / cell_m).astype(np.int64)
        base = own_cells.min(axis=0)
        span = own_cells.max(axis=0) - base + 1
        own_key = (own_cells[:, 0] - base[0]) * span[1] + (own_cells[:, 1] - base[1])
        cells, own_inv = np.unique(own_key, return_inverse=True)
        # probe the slab |d| <= max_offset over the occupied cells, every half voxel
        cu = (cells // span[1] + base[0] + 0.5) * cell_m
        cv = (cells % span[1] + base[1] + 0.5) * cell_m
        col = patches.centroids[p] + cu[:, None] * frame[0] + cv[:, None] * frame[1]
        probes = (col[:, None, :] + steps[None, :, None] * n).reshape(-1, 3)
        cand = grid.points_near(probes)
        if cand.size == 0:
            continue
        ca = assign[cand]
        keep = ca != p
        other = ca >= 0
        keep &= ~other | (np.abs(normals[np.where(other, ca, 0)] @ n) >= cos_max)
        cand = cand[keep]
        if cand.size == 0:
            continue
        uvd = (pts[cand] - patches.centroids[p]) @ frame.T
        off = np.abs(uvd[:, 2])
        sel = (off > floor) & (off <= max_offset_m)
        if not sel.any():
            continue
        cand, uvd, off = cand[sel], uvd[sel], off[sel]
        cc = np.floor(uvd[:, :2] / cell_m).astype(np.int64) - base
        inside = (cc[:, 0] >= 0) & (cc[:, 1] >= 0) & (cc[:, 0] < span[0]) & (cc[:, 1] < span[1])
        if not inside.any():
            continue
        key = cc[inside, 0] * span[1] + cc[inside, 1]
        pos = np.searchsorted(cells, key)
        pos = np.minimum(pos, cells.size - 1)
        hit = cells[pos] == key
        if not hit.any():
            continue
        hit_cells = pos[hit]
        # a copy is a *layer*: >= min_points in one cell at about the same signed offset
        # (bins of layer_m); clutter (foliage, cars, people) scatters over many offsets.
        layer_bin = np.floor(uvd[inside][hit][:, 2] / layer_m).astype(np.int64)
        lb = layer_bin - layer_bin.min()
        ck = hit_cells * (int(lb.max()) + 1) + lb
        _, inv, cnt = np.unique(ck, return_inverse=True, return_counts=True)
        in_layer = cnt[inv] >= min_points
        hit_cells_layer = hit_cells[in_layer]
        doubled = np.bincount(hit_cells_layer, minlength=cells.size) > 0
        share[p] = doubled.mean()
        near_hit = off[inside][hit][in_layer] <= near_offset_m
        share_near[p] = (np.bincount(hit_cells_layer[near_hit], minlength=cells.size) > 0).mean()
        in_doubled = in_layer
        if not in_doubled.any():
            continue
        offset[p] = float(np.median(off[inside][hit][in_doubled]))
        if times_s is not None:
            own_t = np.bincount(own_inv, weights=times_s[own], minlength=cells.size) / np.maximum(
                np.bincount(own_inv, minlength=cells.size), 1
            )
            t_q = times_s[cand[inside][hit][in_doubled]]
            gap[p] = float(np.quantile(np.abs(t_q - own_t[hit_cells[in_doubled]]), gap_quantile))
    return LayerStats(share, share_near, offset, gap)
