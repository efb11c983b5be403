"""Second-layer evidence: is there another copy of this surface just in front of or behind it?

The signature of a SLAM error is a *doubled* surface: the same wall or ground built twice under
different pose errors, the copies a few centimetres to a metre or two apart. Region growing turns
the copies into two parallel patches when they are far enough apart, merges them into one thick
patch when they are close, and leaves many of their points in no patch at all when the copies are
sparse. The patch-pair overlap of eq. 6 sees only the first case; this module looks at the raw
points, so it sees all three.

For a patch ``p`` with unit normal ``n``, in-plane axes ``(u, v)`` and noise ``sigma``, every map
point ``q`` that is not in ``p`` and lies in ``p``'s footprint is a **second-layer point** when

* its offset along the normal is beyond the noise and within reach:
  ``max(3 sigma, 3 cm) < |n . (q - x) - level| <= max_offset_m``, where ``level`` is the offset
  of ``p``'s own densest layer in the same cell (the mean over the two adjacent ``layer_m`` bins
  holding most of its points there; so a tile that is not perfectly flat, or a merged thick
  patch whose copies lie inside it, is judged cell by cell);
* it falls into a cell of ``p``'s own 2D occupancy grid (cell ``cell_m``): the patch really covers
  that spot, so a door recessed into a hole of a facade, or a kerb next to the road, is not on top
  of the facade or road (occupancy, unlike a convex hull, keeps holes);
* it is not on a surface at an angle to ``p``: a point in a patch whose normal differs from ``n``
  by more than ``max_angle_deg`` (the ground at a wall's foot, a perpendicular wall at a corner)
  is structure, not a copy. Points in no patch count (sparse copies often form none);
* with time: it was not built within ``same_pose_s`` of one of ``p``'s own points in that cell.
  Data built at one instant share one pose and cannot disagree; what is seen at once behind or in
  front of a surface (a window behind a facade, the reveal of a recess) is structure, and a copy
  needs a second pose, hence another time.

A cell is **doubled** when its second-layer points form a *layer*: at least ``min_points`` of them
at about the same signed offset (bins of ``layer_m``) — a copy of a surface is itself a surface,
while foliage, cars and people in front of a wall scatter over many offsets. A sparse copy, one
point or so per cell (an airborne flight line over a roof, the ghost a failed scan match of a
16-beam sensor leaves), is a layer across the patch instead: with ``sparse_layers``, a second-layer
point also counts when its offset (a window of two bins) holds second-layer points in at least
``SPARSE_LAYER_CELL_SHARE`` of the patch's cells and ``SPARSE_LAYER_POINT_SHARE`` of all its
second-layer points (on ``bench/realdata.py``'s airborne map, a flight line raised 0.3 ft was
seen by no cell rule at all).

Candidates are gathered from a 0.5 m voxel index by probing the slab ``|d| <= max_offset_m`` over
each occupied cell every ``PROBE_STEP_M`` (voxels that only clip the slab's rim may be missed: a
lower bound on the evidence, at a fraction of the cost of a KD-tree sphere around each patch). All
patches are processed at once, in chunks of whole patches (no per-patch Python loop).

Per patch this gives ``doubled_share``, the share of the patch's *points* in doubled cells (a
patch's truth is the majority of its points, so points, not cells, are counted);
``doubled_share_near`` the same for copies within ``near_offset_m``; ``loose_share`` the share of
its points in cells with any second-layer point (a sparse copy: a few scans of a failed match);
``doubled_offset_m``, the median |offset| of the layered points; and ``doubled_gap_s`` /
``doubled_gap_median_s``, a low quantile (``gap_quantile``) and the median of the |time difference|
between a layered point and the mean time of the patch's own layer in its cell (of all the
patch's points there when none lies on that layer: two merged copies as dense as each other;
never the map clock's zero, so only time differences count; NaN without time or without a layer). The gap is the temporal cue of stage 2 in its most direct form: a copy built
seconds apart points to a failed scan match, one built minutes apart to a missed loop closure.

With time, each doubled cell also says which of its two layers more of the recording agrees on
(``odd_share`` / ``confirmed_share``: the patch's own layer built in fewer / more distinct
seconds than the copy over it, :func:`distinct_slots`): the odd one out is the likelier wrong
side (``bench/timeline.py`` measures how much likelier). :func:`slot_evidence` also scores the
seconds of the recording: a failed scan match
moves everything the sensor saw in them, so the share of a second's points that lie off the other
surfaces marks it, and a sparse ghost of one or two points per cell still comes from a second
that is bad everywhere (stage 2 uses it: a failed match is a burst, a revisit a long stretch).

The offsets are judged against ``sigma``; :func:`same_instant_sigma` estimates the sensor's own
noise from points built at one instant, which the segmentation's spatial sigma (inflated by the
very pose errors looked for) is not.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mapquality.patches import PatchSet
from mapquality.voxels import unique_sorted

logger = logging.getLogger(__name__)


#: Smallest normal offset that counts as a copy (metres): 3 sigma, but never below the few
#: centimetres of a LiDAR's real range error, which an under-estimated sigma (a single clean scan,
#: a ground ring at grazing incidence) would otherwise turn into "second layers".
MIN_OFFSET_M = 0.03

#: Default reach of the second layer (metres): a copy up to MAX_OFFSET_M in front of or behind a
#: surface counts, and ``doubled_share_near`` counts those within NEAR_OFFSET_M.
MAX_OFFSET_M = 2.5
NEAR_OFFSET_M = 1.0

VOXEL_M = 0.5  # voxel of the candidate index
PROBE_STEP_M = 0.5  # the slab over a cell is probed every PROBE_STEP_M along the normal


class VoxelIndex:
    """Points bucketed by a cubic voxel (``keys`` sorted; voxel k's points are
    ``order[starts[k]:ends[k]]``), for gathering the points of the voxels probes fall in.

    It depends on the points alone, so :func:`mapquality.pipeline.prepare` builds it while the
    map is being segmented and hands it to :func:`second_layer_stats`."""

    def __init__(self, pts: np.ndarray, size: float = VOXEL_M) -> None:
        self.size = size
        self.lo = pts.min(axis=0) - size
        ijk = np.floor((pts - self.lo) / size).astype(np.int64)
        self.span = ijk.max(axis=0) + 3
        key = self._key(ijk)
        self.order = np.argsort(key)  # the order within a voxel does not matter
        sk = key[self.order]
        self.starts = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
        self.keys = sk[self.starts]
        self.ends = np.r_[self.starts[1:], sk.size]

    def _key(self, ijk: np.ndarray) -> np.ndarray:
        return (ijk[:, 0] * self.span[1] + ijk[:, 1]) * self.span[2] + ijk[:, 2]


@dataclass(frozen=True)
class LayerStats:
    """Per-patch second-layer evidence (see the module docstring).

    Attributes:
        doubled_share: (P,) float64 in [0, 1], the share of the patch's points in cells with a
            second *layer* (copies up to ``max_offset_m``).
        doubled_share_near: (P,) float64 in [0, 1], the same counting only copies within
            ``near_offset_m``.
        loose_share: (P,) float64 in [0, 1], the share of the patch's points in cells with at
            least one second-layer point (a sparse copy: a few scans of a failed match).
        doubled_offset_m: (P,) float64 metres, 0 where there is no second layer.
        doubled_gap_s: (P,) float64 seconds, NaN where there is no time or no second layer.
        doubled_gap_median_s: (P,) float64 seconds, the median of the same time gaps.
        cell_m: the occupancy cell it was computed with (metres).
        slot_own, slot_copy, burst_own, burst_copy: (P,) float64, the time-slot evidence of
            :func:`slot_evidence` (None without time).
        odd_share, confirmed_share: (P,) float64 in [0, 1], the share of the patch's points in
            doubled cells where its own layer was built in fewer (odd) or more (confirmed)
            seconds of the recording than the copy over it (:func:`distinct_slots`; a cell with
            no point on its own layer, both copies merged into the patch, counts as neither;
            None without time).
        revisited_time_s: (P,) float64 seconds on the map's clock, the median time at which
            the second-layer points over the patch that were built at least
            :data:`REVISIT_GAP_S` apart from its own layer were built (NaN where there are
            none; None without time): for a missed loop closure, when the data it disagrees
            with -- the other end of the loop -- was built.
        copy_starts, copy_points: the points that make each patch's second layer -- what its
            ``doubled_share`` counts, a copy merged into the patch included -- as CSR arrays:
            ``copy_points[copy_starts[p]:copy_starts[p + 1]]`` are patch ``p``'s, increasing
            int64 indices into the map (:meth:`copy_of`; None where not computed). What a user
            looks at to check a flag: the surface the patch's own is doubled by.
    """

    doubled_share: np.ndarray
    doubled_share_near: np.ndarray
    loose_share: np.ndarray
    doubled_offset_m: np.ndarray
    doubled_gap_s: np.ndarray
    doubled_gap_median_s: np.ndarray
    cell_m: float
    slot_own: np.ndarray | None = None
    slot_copy: np.ndarray | None = None
    burst_own: np.ndarray | None = None
    burst_copy: np.ndarray | None = None
    odd_share: np.ndarray | None = None
    confirmed_share: np.ndarray | None = None
    revisited_time_s: np.ndarray | None = None
    copy_starts: np.ndarray | None = None
    copy_points: np.ndarray | None = None

    def copy_of(self, patch: int) -> np.ndarray:
        """(K,) int64 indices of the map's points that form patch ``patch``'s second layer
        (increasing; empty without a copy, or when the stats were made without them)."""
        if self.copy_starts is None or self.copy_points is None:
            return np.zeros(0, dtype=np.int64)
        return self.copy_points[self.copy_starts[patch]:self.copy_starts[patch + 1]]


#: A copy built this long (seconds) before or after the layer it lies over comes from another
#: pass over the place -- the vehicle went elsewhere and came back -- not from the seconds of a
#: failed scan match within one pass (the synthetic maps' truth draws the line at the same 30 s).
REVISIT_GAP_S = 30.0


def same_instant_sigma(
    patches: PatchSet,
    points_xyz: np.ndarray,
    times_s: np.ndarray | None,
    *,
    cell_m: float = 0.5,
    time_bin_s: float = 0.5,
    min_points: int = 4,
    min_groups: int = 50,
) -> float | None:
    """The sensor's noise along the surface normal, from points built at the same instant.

    The spread of a patch's points about its plane mixes the sensor noise with every pose error
    of the data it was built from -- the very errors this tool looks for -- so a sigma fitted to
    the map grows with its errors (0.018-0.035 m on synthetic maps of one scanner with 0.02 m
    noise). Points of the same patch, in the same ``cell_m`` square of it and the same
    ``time_bin_s`` slot of time, share one pose; their spread about their own mean is noise
    alone. Per such group of ``n >= min_points`` points the sample std is divided by the median of
    ``sqrt(chi2_{n-1} / (n - 1))``, and the median over groups is returned.

    Returns:
        sigma in metres, or None without time or with fewer than ``min_groups`` groups.
    """
    if times_s is None or patches.n_patches == 0:
        return None
    ok = patches.order
    pa = patches.patch_of_points()
    r, u_m, v_m = patches.plane_coords(points_xyz)
    u = np.floor(u_m / cell_m).astype(np.int64)
    v = np.floor(v_m / cell_m).astype(np.int64)
    tb = np.floor((times_s[ok] - times_s[ok].min()) / time_bin_s).astype(np.int64)
    u -= u.min()
    v -= v.min()
    key = ((pa.astype(np.int64) * (int(u.max()) + 1) + u) * (int(v.max()) + 1) + v) * (int(tb.max()) + 1) + tb
    _, g = np.unique(key, return_inverse=True)
    g = g.reshape(-1)
    cnt = np.bincount(g)
    good = cnt >= min_points
    if int(good.sum()) < min_groups:
        return None
    mean = np.bincount(g, weights=r) / cnt
    ss = np.bincount(g, weights=(r - mean[g]) ** 2)
    k = cnt[good] - 1
    sd = np.sqrt(ss[good] / k)
    # median of sqrt(chi2_k / k) (Wilson-Hilferty): (1 - 2 / (9k))^(3/2)
    med_ratio = (1.0 - 2.0 / (9.0 * k)) ** 1.5
    return float(np.median(sd / med_ratio))


def second_layer_stats(
    patches: PatchSet,
    points_xyz: np.ndarray,
    times_s: np.ndarray | None,
    *,
    sigma_m: float,
    max_offset_m: float = MAX_OFFSET_M,
    near_offset_m: float = NEAR_OFFSET_M,
    cell_m: float = 0.25,
    max_angle_deg: float = 25.0,
    min_points: int = 3,
    layer_m: float | None = None,
    gap_quantile: float = 0.1,
    same_pose_s: float = 0.05,
    index: VoxelIndex | None = None,
    sparse_layers: bool = True,
) -> LayerStats:
    """Second-layer evidence of every patch.

    Args:
        patches: the plane patches.
        points_xyz: (N, 3) float64 metres, the map (local frame).
        times_s: (N,) float64 seconds, or None.
        sigma_m: noise sigma along the normal (metres); the offset floor is 3 sigma (at least
            MIN_OFFSET_M). Prefer :func:`same_instant_sigma` where the map has time.
        max_offset_m: largest normal offset counted as a copy (metres); a missed loop closure
            can leave copies a couple of metres apart.
        near_offset_m: the reach of ``doubled_share_near`` (metres), for copies close by.
        cell_m: occupancy cell of a patch (metres).
        max_angle_deg: points in patches at a larger angle are not copies.
        min_points: second-layer points a cell needs, at about the same offset, to count as doubled.
        layer_m: width of the signed-offset bins that make a layer (metres); None = max(4 sigma, 4 cm).
        gap_quantile: which quantile of the copies' time gaps is reported (a low one: a failed
            scan match has *some* copy built seconds apart, a missed loop closure has none).
        same_pose_s: a point built within this many seconds of one of the patch's own points in
            the same cell shares that point's pose, so it cannot be a copy of it: it is
            structure seen at once (a window behind a facade, the reveal of a recess). Default
            0.05 s: a spinning LiDAR sweeps a spot once per revolution, its points there within
            milliseconds, and comes back after a revolution (>= 0.05 s up to 20 Hz) with a new
            pose, which a failed scan match can have got wrong. (0.3 s, "a few scans", made
            every map shorter than that blind: three real Ouster frames stacked without their
            poses, 25 cm apart, showed no copy at all; ``bench/realdata.py``.) Ignored without
            time.
        index: the :class:`VoxelIndex` of ``points_xyz`` (voxel ``VOXEL_M``), if already built.
        sparse_layers: also count a sparse copy that is a layer across the patch (module
            docstring); False = the per-cell rule alone (model files from before the setting).

    Returns:
        The :class:`LayerStats`.
    """
    pts = np.asarray(points_xyz, dtype=np.float64)
    P = patches.n_patches
    sigma = float(sigma_m)
    zeros = np.zeros(P)
    if P == 0 or patches.order.size == 0:
        return LayerStats(zeros, zeros.copy(), zeros.copy(), zeros.copy(), np.full(P, np.nan),
                          np.full(P, np.nan), float(cell_m))
    floor = max(3.0 * sigma, MIN_OFFSET_M)
    lay = max(4.0 * sigma, 0.04) if layer_m is None else float(layer_m)
    cos_max = float(np.cos(np.radians(max_angle_deg)))
    steps = np.arange(-max_offset_m, max_offset_m + 1e-9, PROBE_STEP_M)
    t_all = None if times_s is None else np.asarray(times_s, dtype=np.float64)
    use_time = t_all is not None and same_pose_s > 0
    assign = patches.assignment
    U, V, Nrm = patches.basis_uv[:, 0], patches.basis_uv[:, 1], patches.normals
    cen = patches.centroids

    # ---- each patch's own occupancy cells (global ids; a patch's cells are contiguous)
    counts = patches.n_points
    pid = patches.patch_of_points()
    own = patches.order
    od, u_m, v_m = patches.plane_coords(points_xyz)
    cu = np.floor(u_m / cell_m).astype(np.int64)
    cv = np.floor(v_m / cell_m).astype(np.int64)
    nonempty = counts > 0
    base_u = np.zeros(P, dtype=np.int64)
    base_v = np.zeros(P, dtype=np.int64)
    top_u = np.zeros(P, dtype=np.int64)
    top_v = np.zeros(P, dtype=np.int64)
    st = patches.starts[:-1][nonempty]
    base_u[nonempty] = np.minimum.reduceat(cu, st)
    base_v[nonempty] = np.minimum.reduceat(cv, st)
    top_u[nonempty] = np.maximum.reduceat(cu, st)
    top_v[nonempty] = np.maximum.reduceat(cv, st)
    span_u = top_u - base_u + 1
    span_v = top_v - base_v + 1
    cell_off = np.concatenate([[0], np.cumsum(span_u * span_v)[:-1]])
    gkey = cell_off[pid] + (cu - base_u[pid]) * span_v[pid] + (cv - base_v[pid])
    cells, own_inv = np.unique(gkey, return_inverse=True)
    own_inv = own_inv.reshape(-1)
    C = cells.size
    cell_patch = np.searchsorted(cell_off, cells, side="right") - 1
    ccount = np.bincount(own_inv, minlength=C)
    # the patch's own surface in each cell: its densest layer (the window of two offset bins
    # holding most of its points there). A tile need not be perfectly flat, and a merged thick
    # patch has both copies inside it: its other copy is then second-layer evidence too.
    level = _densest_level(own_inv, od, C, lay)
    own_d = od - level[own_inv]
    primary = np.abs(own_d) <= floor
    rel = cells - cell_off[cell_patch]
    cpu = (rel // span_v[cell_patch] + base_u[cell_patch] + 0.5) * cell_m
    cpv = (rel % span_v[cell_patch] + base_v[cell_patch] + 0.5) * cell_m
    centre = cen[cell_patch] + cpu[:, None] * U[cell_patch] + cpv[:, None] * V[cell_patch]
    own_t = np.zeros(C)
    if t_all is not None:
        # the time of the cell's own layer; a cell whose points all lie off its densest level (two
        # merged copies as dense as each other, the level between them) has no layer of its own:
        # the mean time of all its points then (a zero there made the time gap the copy's time
        # on the map's clock: huge for a ROS or GPS clock)
        n_primary = np.bincount(own_inv[primary], minlength=C)
        own_t = np.where(
            n_primary > 0,
            np.bincount(own_inv[primary], weights=t_all[own[primary]], minlength=C) / np.maximum(n_primary, 1),
            np.bincount(own_inv, weights=t_all[own], minlength=C) / np.maximum(ccount, 1))
        t0 = float(t_all.min())
        t_span = float(t_all.max() - t0) + 10.0 * same_pose_s + 1.0
        own_tk = np.sort(own_inv[primary] * t_span + (t_all[own[primary]] - t0))

    n_cells_of = np.bincount(cell_patch, minlength=P)
    # ---- candidates: the points of the voxels the slab over each cell touches, per patch
    grid = index if index is not None else VoxelIndex(pts, VOXEL_M)
    n_vox = int(np.prod(grid.span))
    centre_v = ((centre - grid.lo) / grid.size).astype(np.float32)
    steps_v = (steps / grid.size).astype(np.float32)
    Nrm32 = Nrm.astype(np.float32)
    loose = np.zeros(C, dtype=bool)
    layered = np.zeros(C, dtype=bool)
    layered_near = np.zeros(C, dtype=bool)
    hits_patch, hits_off, hits_gap, hits_point = [], [], [], []
    # the copies' points (with time): their cells, for the consensus, and their times
    layer_cells, layer_times = [], []
    loose_hits: list[tuple[np.ndarray, np.ndarray]] = []
    cells_per_chunk = max(1, _PROBES_PER_CHUNK // steps.size)
    c0 = 0
    while c0 < C:
        c1 = min(C, c0 + cells_per_chunk)
        # whole patches per chunk
        c1 = C if c1 == C else int(np.searchsorted(cell_patch, cell_patch[c1 - 1], side="right"))
        cp = cell_patch[c0:c1]
        # probe positions in voxel units (float32 is ample for a voxel index and halves the
        # memory traffic of these, the largest temporaries)
        g = (centre_v[c0:c1, None, :] + steps_v[None, :, None] * Nrm32[cp][:, None, :]).reshape(-1, 3)
        ijk = np.floor(g).astype(np.int64)
        # probes off the grid land in its empty margin (points lie in 1..span-3 on each axis)
        np.clip(ijk, 0, grid.span - 1, out=ijk)
        pk = unique_sorted(np.repeat(cp, steps.size) * n_vox + grid._key(ijk))
        vkey = pk % n_vox
        pos = np.minimum(np.searchsorted(grid.keys, vkey), grid.keys.size - 1)
        found = grid.keys[pos] == vkey
        pos, pair_p = pos[found], pk[found] // n_vox
        lens = grid.ends[pos] - grid.starts[pos]
        idx = np.repeat(grid.starts[pos] - np.concatenate([[0], np.cumsum(lens)[:-1]]), lens) + np.arange(lens.sum())
        cand = grid.order[idx]
        pp = np.repeat(pair_p, lens)
        # not the patch's own points, nor points of a patch at an angle to it
        ca = assign[cand]
        other = ca >= 0
        keep = (ca != pp) & (~other | (np.abs(np.einsum("ij,ij->i", Nrm[np.where(other, ca, 0)], Nrm[pp])) >= cos_max))
        cand, pp = cand[keep], pp[keep]
        x = pts[cand] - cen[pp]
        qu = np.floor(np.einsum("ij,ij->i", x, U[pp]) / cell_m).astype(np.int64) - base_u[pp]
        qv = np.floor(np.einsum("ij,ij->i", x, V[pp]) / cell_m).astype(np.int64) - base_v[pp]
        inside = (qu >= 0) & (qv >= 0) & (qu < span_u[pp]) & (qv < span_v[pp])
        cand, pp, x, qu, qv = cand[inside], pp[inside], x[inside], qu[inside], qv[inside]
        key = cell_off[pp] + qu * span_v[pp] + qv
        ci = np.minimum(np.searchsorted(cells, key), C - 1)
        hit = cells[ci] == key
        cand, pp, x, ci = cand[hit], pp[hit], x[hit], ci[hit]
        d = np.einsum("ij,ij->i", x, Nrm[pp]) - level[ci]
        off = np.abs(d)
        sel = (off > floor) & (off <= max_offset_m)
        cand, pp, ci, d, off = cand[sel], pp[sel], ci[sel], d[sel], off[sel]
        # the patch's own points off its densest layer (a copy merged into the patch)
        o0, o1 = patches.starts[cp[0]], patches.starts[cp[-1] + 1]
        sec = np.flatnonzero(~primary[o0:o1] & (np.abs(own_d[o0:o1]) <= max_offset_m)) + o0
        cand = np.concatenate([cand, own[sec]])
        pp = np.concatenate([pp, pid[sec]])
        ci = np.concatenate([ci, own_inv[sec]])
        d = np.concatenate([d, own_d[sec]])
        off = np.abs(d)
        if use_time and ci.size:
            assert t_all is not None
            # built within same_pose_s of a point of the cell's own layer: same pose, no copy
            qk = ci * t_span + (t_all[cand] - t0)
            if own_tk.size:
                j = np.searchsorted(own_tk, qk)
                dt = np.minimum(np.abs(qk - own_tk[np.maximum(j - 1, 0)]),
                                np.abs(own_tk[np.minimum(j, own_tk.size - 1)] - qk))
                later = dt >= same_pose_s
            else:  # no cell has a layer of its own to share a pose with
                later = np.ones(ci.size, dtype=bool)
            cand, pp, ci, d, off = cand[later], pp[later], ci[later], d[later], off[later]
        c0 = c1
        if ci.size == 0:
            continue
        loose[ci] = True
        if t_all is not None:
            loose_hits.append((cand.astype(np.int32), ci.astype(np.int32)))
        # a copy is a *layer*: >= min_points in one cell at about the same signed offset (bins
        # of layer_m); clutter (foliage, cars, people) scatters over many offsets
        lb = np.floor(d / lay).astype(np.int64)
        lb -= lb.min()
        nb = int(lb.max()) + 2
        cell_bins, inv, lcnt = np.unique(ci * nb + lb, return_inverse=True, return_counts=True)
        in_layer = lcnt[inv.reshape(-1)] >= min_points
        if sparse_layers:
            in_layer |= _patch_wide_layer(pp, lb, nb, cell_bins, cell_patch, n_cells_of, min_points)
        layered[ci[in_layer]] = True
        layered_near[ci[in_layer & (off <= near_offset_m)]] = True
        hits_patch.append(pp[in_layer])
        hits_off.append(off[in_layer])
        hits_point.append(cand[in_layer])
        if t_all is not None:
            copy_t = t_all[cand[in_layer]]
            layer_cells.append(ci[in_layer])
            layer_times.append(copy_t)
            hits_gap.append(np.abs(copy_t - own_t[ci[in_layer]]))

    n_pts = np.maximum(counts, 1).astype(np.float64)

    def share(flag: np.ndarray) -> np.ndarray:
        return np.bincount(cell_patch, weights=ccount * flag, minlength=P) / n_pts

    hp = np.concatenate(hits_patch) if hits_patch else np.zeros(0, dtype=np.int64)
    offset = np.nan_to_num(_grouped_quantile(hp, np.concatenate(hits_off) if hits_off else np.zeros(0), P, 0.5))
    gap = np.full(P, np.nan)
    gap_med = np.full(P, np.nan)
    slot_own = slot_copy = burst_own = burst_copy = odd = confirmed = revisited = None
    if t_all is not None:
        g = np.concatenate(hits_gap) if hits_gap else np.zeros(0)
        lc = np.concatenate(layer_cells) if layer_cells else np.zeros(0, np.int64)
        lt = np.concatenate(layer_times) if layer_times else np.zeros(0)
        gap = _grouped_quantile(hp, g, P, gap_quantile)
        gap_med = _grouped_quantile(hp, g, P, 0.5)
        far_hit = g >= REVISIT_GAP_S
        revisited = _grouped_quantile(hp[far_hit], lt[far_hit], P, 0.5)
        count_s = count_slot_s(t_all)
        n_own = distinct_slots(own_inv[primary], t_all[own[primary]], C, t0=t0, slot_s=count_s)
        n_copy = distinct_slots(lc, lt, C, t0=t0, slot_s=count_s)
        # a cell with no point on its own layer (two merged copies as dense as each other) has
        # no side of its own to be odd or confirmed: neither
        decided = layered & (n_own > 0)
        odd, confirmed = share(decided & (n_copy > n_own)), share(decided & (n_own > n_copy))
        hc = np.concatenate([h[0] for h in loose_hits]) if loose_hits else np.zeros(0, dtype=np.int32)
        hi = np.concatenate([h[1] for h in loose_hits]) if loose_hits else np.zeros(0, dtype=np.int32)
        off_pt = np.zeros(pts.shape[0], dtype=bool)  # a second-layer point of some patch's cell
        off_pt[hc] = True
        slot_own, slot_copy, burst_own, burst_copy = slot_evidence(
            t_all, off_pt, own, pid, counts, hc, hi, cell_patch, ccount)
    # each patch's copy points, once each (a point can be probed from two cells of a patch)
    n = np.int64(pts.shape[0])
    pair = unique_sorted(hp.astype(np.int64) * n + np.concatenate(hits_point)) if hits_point else np.zeros(0, np.int64)
    copy_starts = np.searchsorted(pair // n, np.arange(P + 1)).astype(np.int64)
    return LayerStats(share(layered), share(layered_near), share(loose), offset, gap, gap_med, float(cell_m),
                      slot_own, slot_copy, burst_own, burst_copy, odd, confirmed, revisited,
                      copy_starts, pair % n)


#: A recording shorter than this many :data:`SLOT_S` slots is cut into this many slots instead
#: (:func:`count_slot_s`).
MIN_COUNT_SLOTS = 10


def recording_span_s(times_s: np.ndarray | None) -> float:
    """How long the recording lasts (seconds, its last time minus its first); NaN without time
    or without a finite time."""
    if times_s is None or np.size(times_s) == 0:
        return float("nan")
    t = np.asarray(times_s, dtype=np.float64)
    fin = t[np.isfinite(t)]
    return float(fin.max() - fin.min()) if fin.size else float("nan")


def count_slot_s(times_s: np.ndarray | None) -> float:
    """The slot for counting in how much of a recording something was built (:func:`distinct_slots`,
    the time windows of :func:`mapquality.pipeline.time_windows`): :data:`SLOT_S`, or a
    :data:`MIN_COUNT_SLOTS`-th of a recording shorter than that many slots (at least 1 ms). A
    few frames of a spinning lidar (three 10 Hz frames: 0.3 s, 30 ms slots) are then told
    apart: a spot two frames saw counts two, where at 1 s the whole recording is one slot and
    no layer is the odd one out. Recordings of 10 s or more keep 1 s.
    """
    span = recording_span_s(times_s)
    if not np.isfinite(span) or span >= MIN_COUNT_SLOTS * SLOT_S:
        return SLOT_S
    return max(span / MIN_COUNT_SLOTS, 1e-3)


def distinct_slots(cell: np.ndarray, times_s: np.ndarray, n_cells: int, *, t0: float = 0.0,
                   slot_s: float | None = None) -> np.ndarray:
    """(n_cells,) int64: in how many distinct ``slot_s`` slots of the recording (from ``t0``) each
    cell's points were built (0 for a cell without points); ``slot_s`` None = :data:`SLOT_S`.

    The consensus of a doubled spot (:class:`LayerStats`' ``odd_share``): of two layers that
    disagree, the one more of the recording agrees on is the likelier right -- a flight line
    raised over two others that agree, a failed scan match of two seconds over the surface the
    drive saw for ten. Slots, not passes, so that a failed match inside one pass still counts as
    the few seconds it lasted.
    """
    c = np.asarray(cell, dtype=np.int64).reshape(-1)
    if c.size == 0:
        return np.zeros(n_cells, dtype=np.int64)
    slot_s = SLOT_S if slot_s is None else float(slot_s)
    slot = np.floor((np.asarray(times_s, dtype=np.float64).reshape(-1) - t0) / slot_s).astype(np.int64)
    span = int(slot.max()) + 1
    keys = unique_sorted(c * span + slot)
    return np.bincount(keys // span, minlength=n_cells).astype(np.int64)


#: A sparse copy (one or two points per cell) counts as a layer when its points lie at one
#: offset (a window of two ``layer_m`` bins) in at least this share of the patch's occupied
#: cells, and in at least ``min_points`` of them ...
SPARSE_LAYER_CELL_SHARE = 0.2
#: ... and that offset holds at least this share of all the patch's second-layer points
#: (foliage or a car in front of a wall scatters over every offset, a copy sits at one; and the
#: noise tail of a real scanner just past the offset floor puts about half of them on each side
#: of the surface, a copy on one: with a half, three real Ouster frames showed "copies" in their
#: tails, ``bench/realdata.py``).
SPARSE_LAYER_POINT_SHARE = 2.0 / 3.0


def _patch_wide_layer(
    pp: np.ndarray, lb: np.ndarray, nb: int, cell_bins: np.ndarray, cell_patch: np.ndarray,
    n_cells_of: np.ndarray, min_points: int,
) -> np.ndarray:
    """(M,) bool: second-layer points (patch ``pp``, offset bin ``lb`` < ``nb - 1``; their distinct
    ``cell * nb + bin`` keys, sorted, are ``cell_bins``) whose offset is a layer over the patch: in the window of two bins holding the point's bin
    (with the one below or the one above: a copy at a bin edge splits over two), the distinct
    cells number at least ``min_points`` and SPARSE_LAYER_CELL_SHARE of the patch's occupied
    cells (``n_cells_of``), and the points at least SPARSE_LAYER_POINT_SHARE of the patch's
    second-layer points. Chunks hold whole patches, so these counts are the patch's."""
    if pp.size == 0:
        return np.zeros(0, dtype=bool)
    # a cell counts once per bin
    pb_cells = cell_patch[cell_bins // nb] * nb + cell_bins % nb
    k_cells, n_cells = np.unique(pb_cells, return_counts=True)
    k_pts, n_pts = np.unique(pp * nb + lb, return_counts=True)

    def look(keys: np.ndarray, n: np.ndarray, key: np.ndarray) -> np.ndarray:
        j = np.minimum(np.searchsorted(keys, key), keys.size - 1)
        return np.where(keys[j] == key, n[j], 0)

    own = pp * nb + lb
    c0, p0 = look(k_cells, n_cells, own), look(k_pts, n_pts, own)
    total = np.bincount(pp, minlength=int(pp.max()) + 1)[pp]
    need_cells = np.maximum(float(min_points), SPARSE_LAYER_CELL_SHARE * n_cells_of[pp])
    ok = np.zeros(pp.size, dtype=bool)
    for other in (own - 1, own + 1):  # a cell in both bins counts twice: an upper bound
        ok |= ((c0 + look(k_cells, n_cells, other) >= need_cells)
               & (p0 + look(k_pts, n_pts, other) >= SPARSE_LAYER_POINT_SHARE * total))
    return ok


#: Time slot of :func:`slot_evidence` (seconds) and the running window its burst is taken
#: against (slots): a failed scan match lasts seconds, a revisit minutes.
SLOT_S = 1.0
BURST_SLOTS = 61
#: At most this many slots (longer recordings get longer slots).
MAX_SLOTS = 2_000_000


def slot_evidence(
    times_s: np.ndarray,
    off: np.ndarray,
    own: np.ndarray,
    own_patch: np.ndarray,
    counts: np.ndarray,
    hit_point: np.ndarray,
    hit_cell: np.ndarray,
    cell_patch: np.ndarray,
    cell_count: np.ndarray,
    *,
    slot_s: float = SLOT_S,
    burst_slots: int = BURST_SLOTS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Which seconds of the recording disagree with the rest of the map.

    A failed scan match moves *everything* the sensor saw in those seconds, and a revisit after a
    missed loop closure everything it saw in those minutes: their points lie off the surfaces the
    rest of the data built. So per time slot (``slot_s``) the share of its points that are
    second-layer points of some patch (``off``) is a score of that slot; its *burst* is the score
    minus its running median over ``burst_slots`` slots (a failed match stands out from the
    seconds around it, a long revisit does not; slots without points, the gaps between the flight
    lines of an airborne survey, are no seconds to stand out from and are left out of the median:
    a line flown alone in its minute is no burst). Per patch:

    * ``slot_own``: the mean slot score of the patch's own points (the patch *is* bad data);
    * ``slot_copy``: over the patch's occupancy cells, point-weighted, the highest slot score
      among the second-layer points found in the cell (bad data lies on top of the patch: a
      sparse ghost of one or two points per cell still comes from a slot that is bad everywhere);
    * ``burst_own``, ``burst_copy``: the same with the burst.

    Args:
        times_s: (N,) seconds per point. off: (N,) bool, the point is a second-layer point.
        own, own_patch, counts: the patches' points (grouped), their patch, points per patch.
        hit_point, hit_cell: second-layer points and the occupancy cell each was found in.
        cell_patch, cell_count: each cell's patch and own point count.

    Returns:
        ``(slot_own, slot_copy, burst_own, burst_copy)``, (P,) float64 each.
    """
    P = counts.shape[0]
    C = cell_patch.shape[0]
    rel = times_s - times_s.min()
    # a recording of weeks (or a time field that is not a clock) would need too many slots
    slot_s = max(slot_s, float(rel.max(initial=0.0)) / MAX_SLOTS)
    slot = np.floor(rel / slot_s).astype(np.int64)
    n_slot = np.bincount(slot)
    score = np.bincount(slot, weights=off, minlength=n_slot.size) / np.maximum(n_slot, 1)
    burst = score - _occupied_running_median(score, n_slot > 0, burst_slots)
    n = np.maximum(counts, 1).astype(np.float64)
    out = []
    for sc in (score, burst):
        mine = np.bincount(own_patch, weights=sc[slot[own]], minlength=P) / n
        top = np.full(C, -np.inf)
        if hit_point.size:
            np.maximum.at(top, hit_cell, sc[slot[hit_point]])
        top = np.where(np.isfinite(top), top, 0.0)
        copy = np.bincount(cell_patch, weights=cell_count * top, minlength=P) / n
        out += [mine, copy]
    return out[0], out[1], out[2], out[3]


def _occupied_running_median(score: np.ndarray, occupied: np.ndarray, size: int) -> np.ndarray:
    """Running median of ``score`` over windows of ``size`` slots, taking only the ``occupied``
    slots of each window (the edges repeat the first / last slot, as scipy's ``mode="nearest"``):
    where every slot is occupied this is ``scipy.ndimage.median_filter(score, size,
    mode="nearest")``. Unoccupied slots get their own score (0 there: they hold no points)."""
    n = score.shape[0]
    out = score.astype(np.float64)  # a copy
    rows = np.flatnonzero(occupied)
    half = size // 2
    offs = np.arange(-half, size - half)
    vals = np.where(occupied, score, np.nan)
    step = max(1, 4_000_000 // max(size, 1))
    for a in range(0, rows.size, step):
        r = rows[a:a + step]
        win = vals[np.clip(r[:, None] + offs[None, :], 0, n - 1)]
        out[r] = np.nanmedian(win, axis=1)  # every row holds its own occupied slot
    return out


_PROBES_PER_CHUNK = 250000


def _densest_level(cell: np.ndarray, d: np.ndarray, C: int, width: float) -> np.ndarray:
    """(C,) per cell, the mean of ``d`` over the window of two adjacent bins (``width`` wide)
    that holds the most of the cell's values (ties: the lower window)."""
    b = np.floor(d / width).astype(np.int64)
    b -= b.min()
    B = int(b.max()) + 2
    keys, cnt = np.unique(cell * B + b, return_counts=True)
    nxt = np.minimum(np.searchsorted(keys, keys + 1), keys.size - 1)
    win = cnt + np.where(keys[nxt] == keys + 1, cnt[nxt], 0)
    kc = keys // B
    o = np.lexsort((keys, -win, kc))  # per cell: the largest window first, lowest bin on ties
    firsts = o[np.r_[True, kc[o][1:] != kc[o][:-1]]]
    best = np.zeros(C, dtype=np.int64)
    best[kc[firsts]] = keys[firsts] % B
    in_win = (b == best[cell]) | (b == best[cell] + 1)
    s = np.bincount(cell[in_win], weights=d[in_win], minlength=C)
    n = np.bincount(cell[in_win], minlength=C)
    return s / np.maximum(n, 1)


def _grouped_quantile(group: np.ndarray, values: np.ndarray, n_groups: int, q: float) -> np.ndarray:
    """Per group, the ``q`` quantile of its values (linear interpolation, as ``np.quantile``);
    NaN for groups without values."""
    out = np.full(n_groups, np.nan)
    if values.size == 0:
        return out
    o = np.lexsort((values, group))
    g, v = group[o], values[o]
    cnt = np.bincount(g, minlength=n_groups)
    first = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    has = cnt > 0
    pos = q * (cnt[has] - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, cnt[has] - 1)
    a, b = v[first[has] + lo], v[first[has] + hi]
    out[has] = a + (pos - lo) * (b - a)
    return out
