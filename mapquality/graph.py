"""The patch neighbourhood graph (paper, section 4): each patch's ``k`` closest patches.

"Closest" is the paper's closest point-to-point distance ``rho_ij`` between two patches (the
shortest distance between a point of one and a point of the other). Patch ``i`` is joined to its
``k`` closest patches with ``rho_ij <= radius_m`` and the result is symmetrised (an edge exists
when either end chose the other), so a node can have more than ``k`` edges.

The search is vectorised throughout:

1. *Prune by bounding boxes*: only pairs whose axis-aligned boxes lie within ``radius_m`` of each
   other can be neighbours (a sweep along x, then the 3D box gap).
2. *Voxel subsamples*: every patch is thinned to one real point per voxel of side
   ``subsample_m``, picked by a hash of its coordinates (not the first in the voxel: the
   distances are the same whatever order the map's points come in); every point lies in its
   representative's voxel, within ``sqrt(3) * subsample_m`` of it. The voxel grid is anchored at
   the lowest corner of all the map's patches, whichever patches a graph is built over, so a
   pair's distance depends on the pair alone: :class:`GraphCache` keeps the pair distances of a
   map and every graph over a subset of its patches (stage 2) is cut from them.
3. *Shortlist*: distances between twice-coarser subsamples (representatives of the
   representatives) for all candidate pairs; each patch keeps its ``k + 2`` closest.
4. *Distances*: for the shortlisted pairs, the closest distance between the two subsamples,
   searched only within the coarse distance of the other patch's box (which bounds it); then
   each patch's ``k`` closest within ``radius_m``, and the union.

Steps 3 and 4 evaluate all pairs at once with one KD-tree: the pairs' target points are moved
apart along x so that pairs never see each other, and each side's points are first cut to a slab
near the other patch's box by a binary search in points sorted by (patch, x) or (patch, y).

``rho`` is the closest distance between the two subsamples; it over-estimates the full-resolution
distance by at most ``2 * sqrt(3) * subsample_m`` (in practice about one voxel for touching
patches, less for overlapping ones). ``subsample_m = 0`` gives exact full-resolution distances
and an exact k-closest selection (slower).
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from mapquality.errors import FeatureInputError
from mapquality.patches import PatchSet
from mapquality.voxels import coordinate_hash

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class GraphConfig:
    """Settings of the patch neighbourhood.

    Attributes:
        k: neighbours chosen by each patch (the paper uses four).
        radius_m: the paper's ``s``, metres: patches further apart than this (closest
            point-to-point distance) are never neighbours. 1.0 m reaches across doubled surfaces
            and misaligned corners (errors of a few decimetres) without joining separate
            structures of a street scene.
        subsample_m: voxel side (metres) of the per-patch subsample on which ``rho`` is measured;
            small relative to ``radius_m`` (rho is then within a few decimetres of the exact
            distance; a finer subsample costs time roughly as the number of subsample points).
            0 = exact distances on all points.
    """

    k: int = 4
    radius_m: float = 1.0
    subsample_m: float = 0.2

    def __post_init__(self) -> None:
        if isinstance(self.k, bool) or not isinstance(self.k, (int, np.integer)) or self.k < 1:
            raise ValueError(f"GraphConfig.k must be an integer >= 1, got {self.k!r}")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError(
                f"GraphConfig.radius_m must be finite and > 0 metres, got {self.radius_m}"
            )
        if not (math.isfinite(self.subsample_m) and self.subsample_m >= 0):
            raise ValueError(
                f"GraphConfig.subsample_m must be finite and >= 0 metres, got {self.subsample_m}"
            )


@dataclass(frozen=True)
class PatchGraph:
    """An undirected graph over (a subset of) the patches.

    Edges refer to *positions* in ``nodes``: for the full graph ``nodes = arange(P)`` so positions
    are patch ids; for a subset graph (stage 2) ``edges`` index the node features of that subset
    and ``nodes[edges]`` gives the patch ids (:attr:`patch_edges`).

    Attributes:
        nodes: (n,) int64 patch ids of the nodes.
        edges: (E, 2) int64 node positions, ``edges[:, 0] < edges[:, 1]``, unique, sorted
            lexicographically.
        rho: (E,) float64 closest point-to-point distance between the two patches' subsamples,
            metres (see the module docstring for its accuracy).
        closest_points: (E, 2, 3) float64, a pair of points realising ``rho``: row 0 on node
            ``edges[:, 0]``, row 1 on node ``edges[:, 1]`` (metres, local map frame).
    """

    nodes: np.ndarray
    edges: np.ndarray
    rho: np.ndarray
    closest_points: np.ndarray

    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    @property
    def patch_edges(self) -> np.ndarray:
        """(E, 2) int64 edges as patch ids."""
        return self.nodes[self.edges]

    def degree(self) -> np.ndarray:
        """(n,) int64 number of edges at each node."""
        return np.bincount(self.edges.reshape(-1), minlength=self.n_nodes).astype(np.int64)

    def neighbours(self, i: int) -> np.ndarray:
        """Sorted (d,) int64 node positions adjacent to node position ``i``."""
        e = self.edges
        return np.sort(np.concatenate([e[e[:, 0] == i, 1], e[e[:, 1] == i, 0]]))


def _empty_graph(nodes: np.ndarray) -> PatchGraph:
    return PatchGraph(
        nodes=nodes,
        edges=np.zeros((0, 2), dtype=np.int64),
        rho=np.zeros(0),
        closest_points=np.zeros((0, 2, 3)),
    )


def _ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(s, s + c)`` for each (s, c), vectorised."""
    counts = counts.astype(np.int64)
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    ends = np.cumsum(counts)
    shift = np.repeat(starts.astype(np.int64) - (ends - counts), counts)
    return np.arange(total, dtype=np.int64) + shift


def _blocks(sizes: np.ndarray, budget: int) -> Iterator[tuple[int, int]]:
    """Consecutive ranges ``[b0, b1)`` of items whose ``sizes`` sum to at most ``budget`` (at
    least one item per range): the work of a vectorised step done a block at a time, to bound
    its temporaries."""
    cum = np.cumsum(sizes)
    b0 = 0
    while b0 < sizes.shape[0]:
        done = int(cum[b0 - 1]) if b0 else 0
        b1 = max(int(np.searchsorted(cum, done + budget, side="right")), b0 + 1)
        yield b0, b1
        b0 = b1


def _candidate_pairs(lo: np.ndarray, hi: np.ndarray, radius: float) -> np.ndarray:
    """(C, 2) int64 pairs a < b whose boxes are within ``radius`` (Euclidean box gap).

    Sweep along x: boxes sorted by their lower x; each box is paired with the boxes whose lower x
    falls within its x-range + radius, then the full 3D box gap is tested on those candidates.
    """
    valid = np.flatnonzero(np.all(np.isfinite(lo), axis=1))
    if valid.size < 2:
        return np.zeros((0, 2), dtype=np.int64)
    o = valid[np.argsort(lo[valid, 0], kind="stable")]
    lox = lo[o, 0]
    stop = np.searchsorted(lox, hi[o, 0] + radius, side="right")
    start = np.arange(1, o.size + 1)
    cnt = np.maximum(stop - start, 0)
    # the sweep's x-overlaps are many more than the pairs that pass the 3D gap: test them a
    # block of boxes at a time (bounded memory, same pairs)
    out = []
    for b0, b1 in _blocks(cnt, _SWEEP_BLOCK):
        sec = _ranges(start[b0:b1], cnt[b0:b1])
        fst = np.repeat(np.arange(b0, b1), cnt[b0:b1])
        a, b = o[fst], o[sec]
        gap = np.maximum(np.maximum(lo[b] - hi[a], lo[a] - hi[b]), 0.0)
        near = np.einsum("ck,ck->c", gap, gap) <= radius * radius
        a, b = a[near], b[near]
        out.append(np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1).astype(np.int64))
    pairs = np.concatenate(out) if out else np.zeros((0, 2), dtype=np.int64)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


#: Box pairs of the x sweep tested at once by ``_candidate_pairs``.
_SWEEP_BLOCK = 1_000_000


@dataclass
class _Subsample:
    """Voxel subsample of the node points (internal)."""

    rep_pts: np.ndarray  # (V, 3) representative (a real point) of each voxel
    rep_node: np.ndarray  # (V,) node position of each voxel, ascending
    rep_start: np.ndarray  # (n + 1,) voxels of node a are rep_start[a]:rep_start[a + 1]
    err: np.ndarray  # (n,) bound on the point-to-representative distance per node, metres


def _subsample(
    pts: np.ndarray, node_of_pt: np.ndarray, lo: np.ndarray, hi: np.ndarray, h: float,
    origin: np.ndarray,
) -> _Subsample:
    """One representative per voxel of side ``h`` (grid anchored at ``origin``) and node: the
    node's point in that voxel of least :func:`~mapquality.voxels.coordinate_hash`."""
    n = lo.shape[0]
    counts_node = np.bincount(node_of_pt, minlength=n)
    if h <= 0:
        rep_start = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(counts_node, out=rep_start[1:])
        return _Subsample(pts, node_of_pt, rep_start, np.zeros(n))
    g = np.floor((pts - origin) / h).astype(np.int64)
    ok = counts_node > 0
    gmin = np.where(ok[:, None], np.floor((np.where(ok[:, None], lo, 0.0) - origin) / h), 0).astype(
        np.int64
    )
    gmax = np.where(ok[:, None], np.floor((np.where(ok[:, None], hi, 0.0) - origin) / h), 0).astype(
        np.int64
    )
    dims = np.where(counts_node[:, None] > 0, gmax - gmin + 1, 1)
    size = dims[:, 0] * dims[:, 1] * dims[:, 2]
    if float(size.astype(np.float64).sum()) > 2.0**62:
        raise FeatureInputError(
            f"graph subsample of {h} m is too fine for the map extent: expected fewer than 2^62 "
            "voxels in the patch bounding boxes; raise GraphConfig.subsample_m"
        )
    base = np.zeros(n, dtype=np.int64)
    np.cumsum(size[:-1], out=base[1:])
    # linear voxel key: base + (g - gmin) . (d1 d2, d2, 1) per node, g - gmin in 0..dims-1 (the
    # boxes come from the same points); folded into per-node constants to gather 1D arrays only
    m0 = dims[:, 1] * dims[:, 2]
    m1 = dims[:, 2]
    off = base - (gmin[:, 0] * m0 + gmin[:, 1] * m1 + gmin[:, 2])
    key = off[node_of_pt] + g[:, 0] * m0[node_of_pt] + g[:, 1] * m1[node_of_pt] + g[:, 2]
    # each voxel's point of least coordinate hash: a point picked as if at random (as the
    # first in the voxel was, so the closest of many representatives is about as close as the
    # points; a voxel's mean over-estimated every touching pair's distance by about half a
    # voxel), but the same whatever order the map's points come in (the first point moved a
    # distance by up to the voxel's diagonal when a map was saved in another order)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    first = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    # per voxel, the first of its points (in key order) whose hash is the voxel's least: equal
    # hashes are equal coordinates, so which of them is taken does not matter
    hs = coordinate_hash(pts)[order]
    group = np.cumsum(np.r_[False, ks[1:] != ks[:-1]])
    least = hs == np.minimum.reduceat(hs, first)[group]
    at = np.flatnonzero(least)
    rep_idx = order[at[np.r_[True, group[at][1:] != group[at][:-1]]]]
    rep_pts = pts[rep_idx]
    rep_node = node_of_pt[rep_idx]
    rep_start = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rep_node, minlength=n), out=rep_start[1:])
    # every point lies in its representative's voxel: within the voxel diagonal of it
    err = np.where(ok, h * math.sqrt(3.0), 0.0)
    return _Subsample(rep_pts, rep_node, rep_start, err)


def _shifted(pts: np.ndarray, group: np.ndarray, spacing: float) -> np.ndarray:
    """Points moved apart by group along x so that one KD-tree serves many independent pairs."""
    out = pts.copy()
    out[:, 0] += group.astype(np.float64) * spacing
    return out


@dataclass
class _AxisIndex:
    """Representatives sorted by (node, coordinate) along x and along y (internal)."""

    order: list[np.ndarray]  # per axis: rep indices sorted by key
    keys: list[np.ndarray]  # per axis: sorted keys node * span + (coord - lo)
    lo: list[float]
    span: list[float]
    both: np.ndarray | None = None  # order[0] and order[1] concatenated


def _axis_index(rep_pts: np.ndarray, rep_node: np.ndarray) -> _AxisIndex:
    order, keys, los, spans = [], [], [], []
    for ax in (0, 1):
        c = rep_pts[:, ax]
        lo = float(c.min()) if c.size else 0.0
        span = float(c.max() - lo) + 1.0 if c.size else 1.0
        key = rep_node.astype(np.float64) * span + (c - lo)
        o = np.argsort(key, kind="stable")
        order.append(o)
        keys.append(key[o])
        los.append(lo)
        spans.append(span)
    return _AxisIndex(order, keys, los, spans, np.concatenate(order))


def _gather(
    pair_ids: np.ndarray,
    node: np.ndarray,
    index: _AxisIndex,
    lo_other: np.ndarray,
    hi_other: np.ndarray,
    reach: np.ndarray,
    coords: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Representatives of ``node`` (per pair) inside the other patch's box grown by ``reach``.

    Per pair, the slab of the node's representatives within the box's x-range (or y-range,
    whichever holds fewer) comes from a binary search in the sorted keys; only that slab is
    gathered and tested against the full box.

    Returns (idx, pair): indices into ``coords`` and the pair each belongs to.
    """
    starts, counts = [], []
    for ax in (0, 1):
        lo, span = index.lo[ax], index.span[ax]
        base = node.astype(np.float64) * span
        k0 = base + np.clip(lo_other[:, ax] - reach - lo, 0.0, span - 1.0)
        k1 = base + np.clip(hi_other[:, ax] + reach - lo, 0.0, span - 1.0)
        s0 = np.searchsorted(index.keys[ax], k0, side="left")
        s1 = np.searchsorted(index.keys[ax], k1, side="right")
        starts.append(s0)
        counts.append(np.maximum(s1 - s0, 0))
    use_y = counts[1] < counts[0]
    best_s = np.where(use_y, starts[1], starts[0])
    best_c = np.where(use_y, counts[1], counts[0])
    best_ax = use_y.astype(np.int64)
    V = index.order[0].size
    both = index.both if index.both is not None else np.r_[index.order[0], index.order[1]]
    first = best_s + best_ax * V
    # the slabs hold several times more representatives than pass the box test: expand them a
    # block of pairs at a time (bounded memory; the same result in the same order)
    out_idx, out_pr = [], []
    for b0, b1 in _blocks(best_c, _GATHER_BLOCK):
        idx = both[_ranges(first[b0:b1], best_c[b0:b1])]
        pr = np.repeat(pair_ids[b0:b1], best_c[b0:b1])
        # test the box axis by axis on 1-D arrays (far less memory traffic than one (n, 3)
        # comparison; the axis the slab was cut on passes trivially)
        r = reach[pr]
        m = np.ones(idx.shape[0], dtype=bool)
        for ax in range(3):
            c = coords[idx, ax]
            m &= (c >= lo_other[pr, ax] - r) & (c <= hi_other[pr, ax] + r)
        out_idx.append(idx[m])
        out_pr.append(pr[m])
    if not out_idx:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=pair_ids.dtype)
    return np.concatenate(out_idx), np.concatenate(out_pr)


#: Slab representatives expanded at once by ``_gather``.
_GATHER_BLOCK = 1_000_000


def _nearest_within_pairs(
    q: np.ndarray, q_pair: np.ndarray, t: np.ndarray, t_pair: np.ndarray, spacing: float, ub: float
) -> tuple[np.ndarray, np.ndarray]:
    """For each query point, distance to (and index of) the nearest target point of the same pair."""
    if q.shape[0] == 0 or t.shape[0] == 0:
        return np.full(q.shape[0], np.inf), np.full(q.shape[0], -1, dtype=np.int64)
    # imported here, not at module level: `mapquality segment` must not load scipy.spatial
    from scipy.spatial import cKDTree

    tree = cKDTree(_shifted(t, t_pair, spacing), balanced_tree=False, compact_nodes=False)
    d, j = tree.query(_shifted(q, q_pair, spacing), k=1, distance_upper_bound=ub, workers=-1)
    j = np.where(np.isfinite(d), j, -1).astype(np.int64)
    return d, j


def _argmin_per_group(
    group: np.ndarray, value: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """(n,) minimum of ``value`` per group (inf if none) and the first entry achieving it (-1)."""
    best = np.full(n, np.inf)
    arg = np.full(n, -1, dtype=np.int64)
    if group.size == 0:
        return best, arg
    np.minimum.at(best, group, value)
    hit = np.flatnonzero((value == best[group]) & np.isfinite(value))
    big = np.iinfo(np.int64).max
    arg[:] = big
    np.minimum.at(arg, group[hit], hit)
    arg[arg == big] = -1
    return best, arg


def _check_points(patches: PatchSet, points_xyz: np.ndarray) -> np.ndarray:
    pts_all = np.asarray(points_xyz, dtype=np.float64)
    if (
        pts_all.ndim != 2
        or pts_all.shape[1] != 3
        or pts_all.shape[0] != patches.assignment.shape[0]
    ):
        raise FeatureInputError(
            f"points must be ({patches.assignment.shape[0]}, 3) for this patch set, found shape "
            f"{pts_all.shape}"
        )
    return pts_all


def _check_subset(patches: PatchSet, subset: np.ndarray | None) -> np.ndarray:
    P = patches.n_patches
    if subset is None:
        return np.arange(P, dtype=np.int64)
    nodes = np.asarray(subset).astype(np.int64, copy=False).reshape(-1)
    if nodes.size and (nodes.min() < 0 or nodes.max() >= P):
        raise FeatureInputError(
            f"subset ids must lie in 0..{P - 1}, found range {nodes.min()}..{nodes.max()}"
        )
    n_dup = nodes.size - np.unique(nodes).size
    if n_dup:
        raise FeatureInputError(f"subset must hold distinct patch ids, found {n_dup} duplicates")
    return nodes


@dataclass
class _PairSetup:
    """Steps 1-2 over a set of patches, in patch ids (internal): boxes, subsamples, the
    candidate pairs and their coarse distances."""

    lo: np.ndarray  # (P, 3) box per patch (inf / -inf for empty patches and non-members)
    hi: np.ndarray
    sub: _Subsample  # indexed by patch id (non-members have no representatives)
    pa: np.ndarray  # (C,) candidate pairs, patch ids, pa < pb, sorted
    pb: np.ndarray
    rho1: np.ndarray  # (C,) coarse distance (radius when there is no coarse step)
    keep: np.ndarray  # (C,) bool: the pair can be within the radius
    spacing: float


def _pair_setup(
    patches: PatchSet, pts_all: np.ndarray, nodes: np.ndarray, cfg: GraphConfig
) -> _PairSetup:
    P = patches.n_patches
    counts = patches.n_points[nodes]
    idx = patches.order[_ranges(patches.starts[nodes], counts)]
    pid = np.repeat(nodes, counts)
    member = np.zeros(P, dtype=bool)
    member[nodes] = True
    member &= patches.n_points > 0
    lo = np.where(member[:, None], patches.bbox_min, np.inf)
    hi = np.where(member[:, None], patches.bbox_max, -np.inf)
    # the voxel grids are anchored on the whole map's patches (not on this set's), so a patch's
    # subsample, and every pair distance, is the same in every graph it takes part in
    full = patches.n_points > 0
    origin = patches.bbox_min[full].min(axis=0)
    extent = float(np.max(patches.bbox_max[full].max(axis=0) - origin))
    spacing = extent + 2.0 * cfg.radius_m + 1.0
    h = float(cfg.subsample_m)
    sub = _subsample(pts_all[idx], pid, lo, hi, h, origin)
    pairs = _candidate_pairs(lo, hi, cfg.radius_m)
    pa, pb = pairs[:, 0], pairs[:, 1]
    if h > 0 and pa.size:
        coarse = _subsample(sub.rep_pts, sub.rep_node, lo, hi, 2.0 * h, origin)
        slack = sub.err + coarse.err  # a point lies within this of its coarse representative
        # measured up to the radius only: a pair whose coarse distance is beyond it is not
        # measured finely, though its fine distance can be up to the two coarse errors less (a
        # pair 0.9 m apart can be missed near a 1 m radius). Measuring as far as that bound
        # (radius + both slacks, ~3 m) found such a pair but doubled the graph's time on a
        # paper map (1.8 to 3.6 s) and changed no edge of a small map: left as it is
        rho1, _ = _pair_rho(pa, pb, coarse, lo, hi, np.full(pa.shape[0], cfg.radius_m), spacing)
        keep = np.isfinite(rho1) & (rho1 - slack[pa] - slack[pb] <= cfg.radius_m)
    else:
        rho1 = np.full(pa.shape[0], cfg.radius_m)
        keep = np.ones(pa.shape[0], dtype=bool)
    return _PairSetup(lo, hi, sub, pa, pb, rho1, keep, spacing)


class GraphCache:
    """The pair distances of one map's patches, kept for the graphs of its patch subsets.

    Stage 2 builds a graph over the suspicious patches of every prediction (and a training fit
    over the truly suspicious ones): the same patches, subsamples and pair distances each time.
    The cache does steps 1-2 once over all patches (:func:`build_graph` with ``cache=`` then
    restricts them to the subset) and remembers every fine pair distance computed, so a subset
    graph costs only its new pairs. The graph is the same as without the cache: every pair's
    distance depends on the pair alone (the voxel grids are anchored on the whole map).

    Safe to share between threads (one lock around the memo).
    """

    def __init__(self, patches: PatchSet, points_xyz: np.ndarray, config: GraphConfig | None = None) -> None:
        self.config = config or GraphConfig()
        self.n_patches = patches.n_patches
        pts_all = _check_points(patches, points_xyz)
        self._setup = (
            _pair_setup(patches, pts_all, np.arange(self.n_patches, dtype=np.int64), self.config)
            if self.n_patches >= 2 and int((patches.n_points > 0).sum()) >= 2 else None
        )
        C = 0 if self._setup is None else self._setup.pa.shape[0]
        self._rho = np.full(C, np.nan)  # NaN = not measured yet (inf = nothing within reach)
        self._cp = np.zeros((C, 2, 3))
        self._lock = threading.Lock()

    def __getstate__(self) -> dict[str, object]:
        state = dict(self.__dict__)
        state.pop("_lock", None)
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def _fine(self, ci: np.ndarray, reach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fine distances (and points) of the cached pairs ``ci``, computing the new ones."""
        st = self._setup
        assert st is not None
        with self._lock:
            miss = np.isnan(self._rho[ci])
            if miss.any():
                m = ci[miss]
                self._rho[m], self._cp[m] = _pair_rho(
                    st.pa[m], st.pb[m], st.sub, st.lo, st.hi, reach[miss], st.spacing
                )
            return self._rho[ci], self._cp[ci]


def build_graph(
    patches: PatchSet,
    points_xyz: np.ndarray,
    config: GraphConfig | None = None,
    *,
    subset: np.ndarray | None = None,
    cache: GraphCache | None = None,
) -> PatchGraph:
    """The k-closest-patches graph of the paper (section 4, steps 2 and 6).

    Args:
        patches: the plane patches.
        points_xyz: (N, 3) float64 metres, the map points ``patches`` was built from.
        config: neighbourhood settings (defaults: :class:`GraphConfig`; the cache's when a
            cache is given).
        subset: optional (n,) integer patch ids, distinct, in any order: the graph is built over
            these patches only (stage 2 runs over the suspicious patches) and its edges are
            positions into ``subset`` (see :class:`PatchGraph`).
        cache: a :class:`GraphCache` of these patches and points: the same graph, from the
            cached pair distances.

    Returns:
        The symmetrised graph.

    Raises:
        FeatureInputError: ``points_xyz`` is not (N, 3) for the N points of ``patches``,
            ``subset`` holds duplicates or ids outside 0..P-1, or ``cache`` is of other patches.
    """
    if cache is not None:
        cfg = cache.config
        if cache.n_patches != patches.n_patches:
            raise FeatureInputError(
                f"the graph cache is of {cache.n_patches} patches, expected {patches.n_patches}"
            )
    else:
        cfg = config or GraphConfig()
    pts_all = _check_points(patches, points_xyz)
    P = patches.n_patches
    nodes = _check_subset(patches, subset)
    n = int(nodes.shape[0])
    nonempty = patches.n_points[nodes] > 0 if n else np.zeros(0, dtype=bool)
    if n < 2 or int(nonempty.sum()) < 2:
        return _empty_graph(nodes)
    pos = np.full(P, -1, dtype=np.int64)
    pos[nodes] = np.arange(n)

    # Steps 1-2: candidate pairs by bounding boxes, their coarse distances.
    if cache is not None:
        st = cache._setup
        if st is None:
            return _empty_graph(nodes)
        ci = np.flatnonzero((pos[st.pa] >= 0) & (pos[st.pb] >= 0) & st.keep)
    else:
        st = _pair_setup(patches, pts_all, nodes, cfg)
        ci = np.flatnonzero(st.keep)
    if ci.size == 0:
        return _empty_graph(nodes)
    # each patch's k + 2 closest by the coarse distance (positions: ties go to the lower one)
    if cfg.subsample_m > 0:
        ci = ci[_k_closest(pos[st.pa[ci]], pos[st.pb[ci]], st.rho1[ci], cfg.k + 2)]
    reach = np.minimum(st.rho1[ci], cfg.radius_m)

    # Step 3: distances on the subsample for the shortlisted pairs.
    if cache is not None:
        rho, cp = cache._fine(ci, reach)
    else:
        rho, cp = _pair_rho(st.pa[ci], st.pb[ci], st.sub, st.lo, st.hi, reach, st.spacing)
    within = rho <= cfg.radius_m
    ci, rho, cp = ci[within], rho[within], cp[within]
    if ci.size == 0:
        return _empty_graph(nodes)
    a, b = pos[st.pa[ci]], pos[st.pb[ci]]
    chosen = _k_closest(a, b, rho, cfg.k)
    a, b, rho, cp = a[chosen], b[chosen], rho[chosen], cp[chosen]
    # edges as positions, the lower first (a subset in any order may reverse a pair)
    flip = a > b
    a, b = np.where(flip, b, a), np.where(flip, a, b)
    cp = np.where(flip[:, None, None], cp[:, ::-1], cp)
    o = np.lexsort((b, a))
    logger.debug("patch graph: %d nodes, %d candidate pairs, %d edges", n, st.pa.shape[0], o.size)
    return PatchGraph(
        nodes=nodes,
        edges=np.stack([a[o], b[o]], axis=1).astype(np.int64),
        rho=rho[o].astype(np.float64),
        closest_points=cp[o],
    )


def _pair_rho(
    pa: np.ndarray,
    pb: np.ndarray,
    sub: _Subsample,
    lo: np.ndarray,
    hi: np.ndarray,
    reach: np.ndarray,
    spacing: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Closest distance between the subsamples of each pair (inf beyond ``reach``) and its points.

    Every pair at once: one KD-tree over the b-side representatives of all pairs, each pair moved
    apart along x by ``spacing`` so that pairs never see each other, queried with the a side.
    Only representatives within ``reach`` of the other patch's box take part.
    """
    C = pa.shape[0]
    index = _axis_index(sub.rep_pts, sub.rep_node)
    rho = np.full(C, np.inf)
    cp = np.zeros((C, 2, 3))
    # pairs a block at a time (the KD-tree and the gathered slabs of all pairs at once were the
    # peak memory of the whole classification); each pair's distance is its own, so the result
    # does not depend on the blocks
    reps = np.diff(sub.rep_start)
    for c0, c1 in _blocks(reps[pa] + reps[pb], _PAIR_BLOCK):
        pid = np.arange(c1 - c0, dtype=np.int64)
        a, b, r = pa[c0:c1], pb[c0:c1], reach[c0:c1]
        ia, qa = _gather(pid, a, index, lo[b], hi[b], r, sub.rep_pts)
        ib, qb = _gather(pid, b, index, lo[a], hi[a], r, sub.rep_pts)
        ub = float(r.max(initial=0.0)) + 1e-9
        da, ja = _nearest_within_pairs(sub.rep_pts[ia], qa, sub.rep_pts[ib], qb, spacing, ub)
        rb, arg = _argmin_per_group(qa, da, c1 - c0)
        rb = np.where(rb <= r + 1e-9, rb, np.inf)
        ok = (arg >= 0) & np.isfinite(rb)
        rho[c0:c1] = rb
        sel = np.flatnonzero(ok) + c0
        cp[sel, 0] = sub.rep_pts[ia[arg[ok]]]
        cp[sel, 1] = sub.rep_pts[ib[ja[arg[ok]]]]
        # the distance of the points themselves: the KD-tree's, of points moved apart along x,
        # may differ in the last bits with the pair's place in the block
        rho[sel] = np.linalg.norm(cp[sel, 0] - cp[sel, 1], axis=1)
    return rho, cp


#: Representatives (both sides, summed over pairs) handled at once by ``_pair_rho``.
_PAIR_BLOCK = 2_000_000


def _k_closest(pa: np.ndarray, pb: np.ndarray, rho: np.ndarray, k: int) -> np.ndarray:
    """Sorted indices of the pairs that are among the k closest of either end (ties: lower id)."""
    E1 = pa.shape[0]
    if E1 == 0:
        return np.zeros(0, dtype=np.int64)
    src = np.r_[pa, pb]
    dst = np.r_[pb, pa]
    dd = np.r_[rho, rho]
    eid = np.r_[np.arange(E1), np.arange(E1)]
    o = np.lexsort((dst, dd, src))
    s_sorted = src[o]
    first = np.r_[0, np.flatnonzero(s_sorted[1:] != s_sorted[:-1]) + 1]
    rank = np.arange(o.shape[0]) - np.repeat(first, np.diff(np.r_[first, o.shape[0]]))
    return np.unique(eid[o[rank < k]])
