"""The patch graph: k closest patches within the radius, symmetrised, exact rho on known cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from mapquality.errors import FeatureInputError
from mapquality.graph import GraphCache, GraphConfig, PatchGraph, build_graph
from mapquality.patches import build_patches


def grid(x0: float, x1: float, y0: float, y1: float, z: float, step: float = 0.1) -> np.ndarray:
    """Points of a horizontal rectangle on a regular grid (both ends included)."""
    xs = np.arange(x0, x1 + 1e-9, step)
    ys = np.arange(y0, y1 + 1e-9, step)
    a, b = np.meshgrid(xs, ys, indexing="ij")
    return np.stack([a.ravel(), b.ravel(), np.full(a.size, z)], axis=1)


def assemble(parts: list[np.ndarray]):
    pts = np.concatenate(parts)
    lab = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])
    return pts, build_patches(pts, lab)


def brute_graph(parts: list[np.ndarray], k: int, radius: float) -> tuple[set, dict]:
    """Reference: exact closest distances by brute force, k closest within radius, union."""
    n = len(parts)
    rho = np.full((n, n), np.inf)
    for a in range(n):
        for b in range(n):
            if a != b:
                rho[a, b] = cdist(parts[a], parts[b]).min()
    edges = set()
    for a in range(n):
        order = [b for b in np.argsort(rho[a], kind="stable") if b != a and rho[a, b] <= radius][:k]
        edges |= {(min(a, b), max(a, b)) for b in order}
    return edges, {e: rho[e] for e in edges}


def test_rho_exact_on_two_known_patches() -> None:
    # A: x in [0, 1] at z = 0; B: x in [1.3, 2.3] at z = 0.4 -> closest distance 0.5 exactly.
    pts, ps = assemble([grid(0, 1, 0, 1, 0.0), grid(1.3, 2.3, 0, 1, 0.4)])
    g = build_graph(ps, pts, GraphConfig(subsample_m=0.0))
    assert g.edges.tolist() == [[0, 1]]
    assert g.rho[0] == pytest.approx(0.5, abs=1e-12)
    a, b = g.closest_points[0]
    assert a[0] == pytest.approx(1.0) and a[2] == 0.0
    assert b[0] == pytest.approx(1.3) and b[2] == pytest.approx(0.4)
    assert np.linalg.norm(a - b) == pytest.approx(g.rho[0])
    # with the default voxel subsample: an upper bound within the documented slack
    g2 = build_graph(ps, pts, GraphConfig(subsample_m=0.15))
    assert 0.5 - 1e-12 <= g2.rho[0] <= 0.5 + 2 * math.sqrt(3) * 0.15
    assert np.linalg.norm(g2.closest_points[0, 0] - g2.closest_points[0, 1]) == pytest.approx(
        g2.rho[0]
    )


def test_k_closest_on_a_row_of_patches() -> None:
    # Four 0.1 m squares in a row; gaps 0.2, 0.1, 0.4 between consecutive ones.
    parts = [
        grid(0, 0.1, 0, 0.1, 0),
        grid(0.3, 0.4, 0, 0.1, 0),
        grid(0.5, 0.6, 0, 0.1, 0),
        grid(1.0, 1.1, 0, 0.1, 0),
    ]
    pts, ps = assemble(parts)
    g = build_graph(ps, pts, GraphConfig(k=1, radius_m=1.0, subsample_m=0.0))
    # 0 -> 1 (0.2), 1 -> 2 (0.1), 2 -> 1, 3 -> 2 (0.4): union
    assert g.edges.tolist() == [[0, 1], [1, 2], [2, 3]]
    np.testing.assert_allclose(g.rho, [0.2, 0.1, 0.4], atol=1e-12)
    g2 = build_graph(ps, pts, GraphConfig(k=2, radius_m=1.0, subsample_m=0.0))
    # 0 -> 1, 2 (0.4); 1 -> 2, 0; 2 -> 1, 0 (0.4) vs 3 (0.4): tie broken by the lower id: 0
    # 3 -> 2 (0.4), 1 (0.6)
    assert g2.edges.tolist() == [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3]]


def test_symmetrised_union_and_radius() -> None:
    # A centre square and six far-apart satellites at gaps 0.1 .. 0.5 and 1.5 m: each satellite
    # only sees the centre, so the union gives the centre 5 edges (> k = 4); 1.5 m is beyond s.
    centre = grid(0, 3, 0, 3, 0)
    sats = [
        grid(3.1, 3.3, 1.4, 1.6, 0),  # +x, gap 0.1
        grid(-0.4, -0.2, 1.4, 1.6, 0),  # -x, gap 0.2
        grid(1.4, 1.6, 3.3, 3.5, 0),  # +y, gap 0.3
        grid(1.4, 1.6, -0.6, -0.4, 0),  # -y, gap 0.4
        grid(1.4, 1.6, 1.4, 1.6, 0.5),  # above, gap 0.5
        grid(1.4, 1.6, 1.4, 1.6, -1.5),  # below, gap 1.5
    ]
    pts, ps = assemble([centre] + sats)
    g = build_graph(ps, pts, GraphConfig(k=4, radius_m=1.0, subsample_m=0.0))
    assert g.edges.tolist() == [[0, 1], [0, 2], [0, 3], [0, 4], [0, 5]]
    np.testing.assert_allclose(g.rho, [0.1, 0.2, 0.3, 0.4, 0.5], atol=1e-12)
    assert g.degree().tolist() == [5, 1, 1, 1, 1, 1, 0]
    assert g.neighbours(0).tolist() == [1, 2, 3, 4, 5]
    # a larger radius reaches the one below
    g2 = build_graph(ps, pts, GraphConfig(k=4, radius_m=1.6, subsample_m=0.0))
    assert [0, 6] in g2.edges.tolist()


def random_slabs(seed: int, n: int, extent: float, half: float, size: int) -> list[np.ndarray]:
    """``n`` thin random slabs of ``size`` points, centres in a cube of side ``extent``."""
    rng = np.random.default_rng(seed)
    return [rng.uniform(0, extent, 3) + rng.uniform(-half, half, (size, 3)) * np.array([1, 1, 0.05])
            for _ in range(n)]


def assert_brute_force(g: PatchGraph, parts: list[np.ndarray], k: int, radius: float) -> None:
    ref, ref_rho = brute_graph(parts, k, radius)
    assert {tuple(e) for e in g.edges.tolist()} == ref
    for e, r in zip(g.edges.tolist(), g.rho):
        assert r == pytest.approx(ref_rho[tuple(e)], abs=1e-12)


def test_matches_brute_force_on_random_patches() -> None:
    parts = random_slabs(3, 9, 3.0, 0.3, 40)
    pts, ps = assemble(parts)
    for k in (1, 2, 4):
        assert_brute_force(build_graph(ps, pts, GraphConfig(k=k, radius_m=0.8, subsample_m=0.0)), parts, k, 0.8)
    # subsampled: every rho is an upper bound of the exact one within the documented slack
    h = 0.1
    g = build_graph(ps, pts, GraphConfig(k=4, radius_m=0.8, subsample_m=h))
    for (a, b), r in zip(g.edges.tolist(), g.rho):
        exact = cdist(parts[a], parts[b]).min()
        assert exact - 1e-12 <= r <= exact + 2 * math.sqrt(3) * h
    assert np.all(g.edges[:, 0] < g.edges[:, 1])
    assert len({tuple(e) for e in g.edges.tolist()}) == g.n_edges


def test_subsampled_graph_does_not_depend_on_point_order() -> None:
    # the subsample's representative of a voxel was its first point in the file's order: the
    # same map saved in another order had other distances (0.5 m against 0.41 m here)
    parts = random_slabs(5, 12, 3.0, 0.3, 60)
    pts, ps = assemble(parts)
    g = build_graph(ps, pts, GraphConfig(k=4, radius_m=0.8, subsample_m=0.1))
    lab = ps.assignment
    for seed in (1, 2):
        perm = np.random.default_rng(seed).permutation(pts.shape[0])
        ps2 = build_patches(pts[perm], lab[perm], hulls=False)
        g2 = build_graph(ps2, pts[perm], GraphConfig(k=4, radius_m=0.8, subsample_m=0.1))
        assert g2.edges.tolist() == g.edges.tolist()
        np.testing.assert_array_equal(g2.rho, g.rho)


def test_blocks_of_pairs_give_the_same_graph(monkeypatch) -> None:
    # the sweep, the slab gathers and the pair distances run a block at a time (bounded
    # memory); tiny blocks must give the exact brute-force graph too
    import mapquality.graph as graph_mod

    parts = random_slabs(8, 30, 5.0, 0.4, 50)
    pts, ps = assemble(parts)
    whole = build_graph(ps, pts, GraphConfig(k=3, radius_m=0.8, subsample_m=0.0))
    for name, size in (("_SWEEP_BLOCK", 7), ("_GATHER_BLOCK", 100), ("_PAIR_BLOCK", 150)):
        monkeypatch.setattr(graph_mod, name, size)
    blocked = build_graph(ps, pts, GraphConfig(k=3, radius_m=0.8, subsample_m=0.0))
    for g in (whole, blocked):
        assert_brute_force(g, parts, 3, 0.8)


def same_graph(a: PatchGraph, b: PatchGraph) -> None:
    assert a.nodes.tolist() == b.nodes.tolist()
    assert a.edges.tolist() == b.edges.tolist()
    np.testing.assert_array_equal(a.rho, b.rho)
    np.testing.assert_array_equal(a.closest_points, b.closest_points)


@pytest.mark.parametrize("h", [0.0, 0.1])
def test_cached_subset_graphs_equal_fresh_ones(h: float) -> None:
    # stage 2 builds a graph over each prediction's suspicious patches from the map's cache of
    # pair distances: it must be the graph built afresh, for any subset, in any order, however
    # many graphs the cache has served before (its memo fills up as they come)
    parts = random_slabs(5, 40, 6.0, 0.5, 60)
    pts, ps = assemble(parts)
    cfg = GraphConfig(k=3, radius_m=1.0, subsample_m=h)
    cache = GraphCache(ps, pts, cfg)
    same_graph(build_graph(ps, pts, cache=cache), build_graph(ps, pts, cfg))
    rng = np.random.default_rng(0)
    for size in (2, 7, 20, 33, 40):
        sub = rng.permutation(40)[:size]
        for s in (sub, np.sort(sub)):
            same_graph(build_graph(ps, pts, cfg, subset=s, cache=cache), build_graph(ps, pts, cfg, subset=s))
    if h == 0.0:
        assert_brute_force(build_graph(ps, pts, subset=np.arange(40), cache=cache), parts, 3, 1.0)
    with pytest.raises(FeatureInputError, match="cache"):
        p2, ps2 = assemble(parts[:5])
        build_graph(ps2, p2, cache=cache)


def test_subset_graph_uses_positions() -> None:
    parts = [grid(0, 0.1, 0, 0.1, 0), grid(0.3, 0.4, 0, 0.1, 0), grid(0.5, 0.6, 0, 0.1, 0)]
    pts, ps = assemble(parts)
    g = build_graph(ps, pts, GraphConfig(k=4, subsample_m=0.0), subset=np.array([2, 0]))
    assert isinstance(g, PatchGraph)
    assert g.nodes.tolist() == [2, 0]
    assert g.edges.tolist() == [[0, 1]]  # positions: node 0 is patch 2, node 1 is patch 0
    assert g.patch_edges.tolist() == [[2, 0]]
    assert g.rho[0] == pytest.approx(0.4, abs=1e-12)
    one = build_graph(ps, pts, subset=np.array([1]))
    assert one.n_nodes == 1 and one.n_edges == 0 and one.closest_points.shape == (0, 2, 3)


def test_bad_input_raises() -> None:
    pts, ps = assemble([grid(0, 1, 0, 1, 0), grid(0, 1, 0, 1, 0.2)])
    with pytest.raises(FeatureInputError, match="distinct"):
        build_graph(ps, pts, subset=np.array([0, 0]))
    with pytest.raises(FeatureInputError, match="0..1"):
        build_graph(ps, pts, subset=np.array([0, 5]))
    with pytest.raises(FeatureInputError, match="shape"):
        build_graph(ps, pts[:-1])
    with pytest.raises(ValueError, match="k"):
        GraphConfig(k=0)
    with pytest.raises(ValueError, match="radius"):
        GraphConfig(radius_m=-1.0)
    with pytest.raises(ValueError, match="subsample"):
        GraphConfig(subsample_m=float("nan"))
