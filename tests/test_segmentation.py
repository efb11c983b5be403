"""Tests of mapquality.segmentation: hand-built scenes with exact answers, invariances, errors,
scores, and every real map in ../shared/data."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import sample_plane

from mapquality.errors import EmptyMapError, MapFormatError, SegmentationError
from mapquality.segmentation import (
    SegmentationConfig,
    estimate_sigma,
    segment,
    segment_assignment,
    segmentation_scores,
)

X = np.array([1.0, 0.0, 0.0])
Y = np.array([0.0, 1.0, 0.0])
Z = np.array([0.0, 0.0, 1.0])


def _scene(planes: list[tuple], sigma: float, seed: int = 0, spacing: float = 0.05):
    """Points and true plane ids of rectangles ``(origin, u, v, size_u, size_v)``."""
    rng = np.random.default_rng(seed)
    parts = [
        sample_plane(rng, np.asarray(o, float), u, v, su, sv, spacing=spacing, sigma=sigma)
        for o, u, v, su, sv in planes
    ]
    pts = np.concatenate(parts)
    surface = np.repeat(np.arange(len(parts)), [len(p) for p in parts])
    return pts, surface


def box_room(sigma: float, seed: int = 0):
    L, W, H = 5.0, 4.0, 3.0
    return _scene(
        [
            ((0, 0, 0), X, Y, L, W),
            ((0, 0, H), X, Y, L, W),
            ((0, 0, 0), X, Z, L, H),
            ((0, W, 0), X, Z, L, H),
            ((0, 0, 0), Y, Z, W, H),
            ((L, 0, 0), Y, Z, W, H),
        ],
        sigma,
        seed,
    )


def parallel_walls(sigma: float, gap: float = 0.2, seed: int = 0):
    return _scene([((0, 0, 0), Y, Z, 4.0, 3.0), ((gap, 0, 0), Y, Z, 4.0, 3.0)], sigma, seed)


def l_corner(sigma: float, seed: int = 0):
    return _scene([((0, 0, 0), X, Z, 4.0, 3.0), ((0, 0, 0), Y, Z, 4.0, 3.0)], sigma, seed)


def _majority_matches(assignment: np.ndarray, surface: np.ndarray) -> dict[int, int]:
    """patch -> majority true surface."""
    out = {}
    for p in np.unique(assignment[assignment >= 0]):
        s, c = np.unique(surface[assignment == p], return_counts=True)
        out[int(p)] = int(s[np.argmax(c)])
    return out


def _same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal up to relabelling (and -1 maps to -1)."""
    if not np.array_equal(a < 0, b < 0):
        return False
    m = a >= 0
    pairs = np.unique(np.stack([a[m], b[m]], 1), axis=0)
    return len(np.unique(pairs[:, 0])) == len(pairs) == len(np.unique(pairs[:, 1]))


# ----------------------------------------------------------------------------- exact scenes

#: the hand-built scenes test region growing itself; tiling (default 3 m) is tested on its own
UNTILED = SegmentationConfig(tile_size_m=None)


@pytest.mark.parametrize("sigma", [0.0, 0.01, 0.03])
def test_box_room_gives_six_patches(sigma: float) -> None:
    pts, surface = box_room(sigma)
    ps = segment(pts, config=UNTILED)
    assert ps.n_patches == 6
    assert sorted(_majority_matches(ps.assignment, surface).values()) == [0, 1, 2, 3, 4, 5]
    sc = segmentation_scores(ps.assignment, surface)
    assert sc["spc"] >= 0.95
    # a noise-free room estimates below the 1 cm floor and says the floor was used; a noisier one
    # says estimated (at the floor itself, either)
    floor = SegmentationConfig().sigma_floor_m
    expected = {"floor"} if sigma < floor else {"estimated"} if sigma > floor else {"floor", "estimated"}
    assert ps.sigma_source in expected


def test_parallel_walls_in_one_voxel_stay_two_patches_with_config_sigma() -> None:
    pts, surface = parallel_walls(0.01)
    cfg = SegmentationConfig(sigma_m=0.01, adapt_voxel=False, tile_size_m=None)
    ps = segment(pts, config=cfg)
    # both walls share voxels (x = 0 and x = 0.2 fall in one 0.5 m cell), so the split path ran
    assert ps.info["n_split_cells"] > 0
    assert ps.n_patches == 2
    assert sorted(_majority_matches(ps.assignment, surface).values()) == [0, 1]
    assert ps.sigma_m == 0.01 and ps.sigma_source == "config"
    # the patch planes are the two walls, 0.2 m apart
    assert np.allclose(np.abs(ps.normals[:, 0]), 1.0, atol=1e-3)
    assert abs(abs(ps.offsets[0] - ps.offsets[1]) - 0.2) < 0.01
    assert segmentation_scores(ps.assignment, surface)["purity"] >= 0.99


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_parallel_walls_stay_two_patches_at_sigma_3cm_estimated(seed: int) -> None:
    pts, surface = parallel_walls(0.03, seed=seed)
    ps = segment(pts, config=UNTILED)
    assert ps.sigma_source == "estimated"
    assert 0.025 <= ps.sigma_m <= 0.035
    assert ps.n_patches == 2
    assert sorted(_majority_matches(ps.assignment, surface).values()) == [0, 1]
    assert segmentation_scores(ps.assignment, surface)["purity"] >= 0.99


@pytest.mark.parametrize("sigma", [0.0, 0.01, 0.03])
def test_l_corner_gives_two_patches(sigma: float) -> None:
    pts, surface = l_corner(sigma)
    ps = segment(pts, config=UNTILED)
    assert ps.n_patches == 2
    assert sorted(_majority_matches(ps.assignment, surface).values()) == [0, 1]


def test_thresholds_follow_sigma() -> None:
    # at sigma 3 cm with sigma estimated, both walls are found; with thresholds made for a
    # 5 mm sensor (sigma_m=0.005: 1 cm thickness, 1.5 cm attach) the same noisy walls are not
    pts, surface = parallel_walls(0.03)
    good = segment(pts, config=UNTILED)
    assert good.n_patches == 2
    assert segmentation_scores(good.assignment, surface)["coverage"] >= 0.95
    tight = segment(pts, config=SegmentationConfig(sigma_m=0.005, tile_size_m=None))
    assert segmentation_scores(tight.assignment, surface)["coverage"] < 0.5


def test_long_wall_is_tiled_into_balanced_tiles() -> None:
    pts, _ = _scene([((0, 0, 0), X, Z, 20.0, 3.0)], 0.01)
    tiled = segment(pts, config=SegmentationConfig(tile_size_m=6.0))
    assert tiled.n_patches == 4  # ceil(20 / 6) tiles of 5 m
    ext = tiled.bbox_max[:, 0] - tiled.bbox_min[:, 0]
    assert np.all(np.abs(ext - 5.0) < 0.6)
    assert segment(pts, config=SegmentationConfig(tile_size_m=None)).n_patches == 1


def test_clutter_is_left_out_and_small_regions_dropped() -> None:
    pts, _ = box_room(0.01)
    rng = np.random.default_rng(3)
    blob = rng.normal([2.5, 2.0, 1.5], 0.3, (3000, 3))
    ps = segment(np.concatenate([pts, blob]), config=UNTILED)
    assert ps.n_patches == 6
    assert (ps.assignment[len(pts) :] < 0).mean() > 0.9
    assert ps.n_points.min() >= SegmentationConfig().min_patch_points


# ----------------------------------------------------------------------------- invariances


def _rot_z(deg: float) -> np.ndarray:
    t = np.radians(deg)
    return np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1.0]])


@pytest.mark.parametrize("sigma", [0.01, 0.03])
def test_invariant_to_point_order(sigma: float) -> None:
    pts, _ = box_room(sigma, seed=4)
    a = segment_assignment(pts)[0]
    perm = np.random.default_rng(0).permutation(len(pts))
    b = np.empty_like(a)
    b[perm] = segment_assignment(pts[perm])[0]
    assert _same_partition(a, b)


def test_invariant_to_translation() -> None:
    # the voxel grid is anchored at the points' minimum corner: a translation moves it along
    pts, _ = box_room(0.01, seed=5)
    a = segment_assignment(pts)[0]
    b = segment_assignment(pts + np.array([123.25, -47.5, 3.0]))[0]
    assert _same_partition(a, b)


@pytest.mark.parametrize("turn", ["quarter", "general"])
def test_nearly_invariant_to_a_rotation(turn: str) -> None:
    # a rotation moves the points against the axis-aligned voxel grid: the same patches, with at
    # most a few border points changing hands
    pts, surface = box_room(0.01, seed=6)
    a = segment_assignment(pts, config=UNTILED)[0]
    if turn == "quarter":
        R = _rot_z(90.0)
    else:
        R = _rot_z(33.0) @ np.array(
            [[1, 0, 0], [0, np.cos(0.4), -np.sin(0.4)], [0, np.sin(0.4), np.cos(0.4)]]
        )
    b = segment_assignment(pts @ R.T + 7.0, config=UNTILED)[0]
    assert len(np.unique(a[a >= 0])) == len(np.unique(b[b >= 0])) == 6
    ma, mb = _majority_matches(a, surface), _majority_matches(b, surface)
    agree = np.mean(
        np.vectorize(ma.get)(np.maximum(a, 0)) == np.vectorize(mb.get)(np.maximum(b, 0))
    )
    assert agree >= 0.98


# ----------------------------------------------------------------------------- sigma


@pytest.mark.parametrize("sigma", [0.005, 0.02, 0.05])
def test_estimate_sigma_on_planes(sigma: float) -> None:
    pts, _ = box_room(sigma, seed=7)
    assert estimate_sigma(pts) == pytest.approx(sigma, rel=0.1)


def test_estimate_sigma_robust_to_clutter() -> None:
    pts, _ = box_room(0.02, seed=8)
    rng = np.random.default_rng(1)
    clutter = rng.uniform([0, 0, 0], [5, 4, 3], (len(pts) // 5, 3))
    assert estimate_sigma(np.concatenate([pts, clutter])) == pytest.approx(0.02, rel=0.2)


@pytest.mark.parametrize("sigma", [0.01, 0.02, 0.03])
def test_estimate_sigma_on_sparse_planes(sigma: float) -> None:
    # 0.2 m point spacing (the synthetic small map's): fixed 0.5 m cells hold ~6 points, so the
    # cell side must adapt to the spacing
    pts, _ = _scene(
        [((0, 0, 0), X, Y, 8.0, 6.0), ((0, 0, 0), X, Z, 8.0, 3.0), ((0, 6, 0), X, Z, 8.0, 3.0)],
        sigma,
        seed=3,
        spacing=0.2,
    )
    assert estimate_sigma(pts) == pytest.approx(sigma, rel=0.15)


@pytest.mark.parametrize("sigma", [0.01, 0.02, 0.03])
@pytest.mark.parametrize("seed", [0, 1])
def test_estimate_sigma_robust_to_doubled_surfaces(sigma: float, seed: int) -> None:
    # a third of the points are second copies of the floor and both long walls, 0.2 m off along
    # their normals (a doubled surface as a mapping error leaves it)
    pts, surface = box_room(sigma, seed=seed)
    rng = np.random.default_rng(seed)
    parts = [pts]
    for sid, normal in ((0, Z), (2, Y), (3, Y)):
        q = pts[surface == sid]
        q = q[: len(q) * 2 // 3]
        parts.append(q + normal * 0.2 + rng.normal(0.0, sigma, (len(q), 1)) * normal)
    doubled = np.concatenate(parts)
    assert len(doubled) / len(pts) - 1 > 0.3
    assert estimate_sigma(doubled) == pytest.approx(sigma, rel=0.2)  # measured: within 16%


def test_estimate_sigma_order_invariant_when_subsampled() -> None:
    pts, _ = box_room(0.02, seed=9)
    perm = np.random.default_rng(0).permutation(len(pts))
    a = estimate_sigma(pts, max_points=10_000)
    assert estimate_sigma(pts[perm], max_points=10_000) == a
    assert a == pytest.approx(0.02, rel=0.15)


@pytest.mark.slow
def test_estimate_sigma_on_synthetic_small_map_with_and_without_pose_errors() -> None:
    # the same scene with and without pose errors: without, the map's across-surface noise is
    # the range noise after the voxel filter's averaging (~5 mm here); with drift and local
    # errors most surfaces are seen twice slightly apart, which raises the estimate (the old
    # fixed-cell estimator gave 0.078 m on this map, a dozen times the clean scene's value)
    import dataclasses

    from mapquality.synth import preset_config, synthesize

    cfg = preset_config("small")
    clean = dataclasses.replace(
        cfg, n_local_errors=0, drift_yaw_deg_per_min=0.0, drift_xy_m_per_min=0.0,
        drift_z_m_per_min=0.0,
    )
    s_err = estimate_sigma(synthesize(config=cfg, seed=1).points_xyz)
    s_clean = estimate_sigma(synthesize(config=clean, seed=1).points_xyz)
    assert 0.002 <= s_clean <= 0.01
    assert s_clean < s_err <= 0.035


def _street(seed: int = 0):
    """A 12 x 8 m ground seen grazing (3 mm across it) between two 4 m facades seen head-on (2 cm):
    a street lidar's noise is along the beam, so it differs with the surface's orientation."""
    ground, g_id = _scene([((0, 0, 0), X, Y, 12.0, 8.0)], 0.003, seed)
    walls, w_id = _scene([((0, 0, 0), X, Z, 12.0, 4.0), ((0, 8, 0), X, Z, 12.0, 4.0)], 0.02, seed + 1)
    return np.concatenate([ground, walls]), np.concatenate([g_id, w_id + 1])


def test_sigma_estimate_follows_the_noisiest_orientation() -> None:
    pts, surface = _street()
    # pooled over all cells, the quiet ground's cells set the low quantile
    assert estimate_sigma(pts) < 0.01
    ps = segment(pts)
    assert ps.sigma_source == "estimated" and ps.sigma_m == pytest.approx(0.02, rel=0.15)
    # each surface is exactly its 3 m tiles: ground 4 x 3, each facade 4 x 2
    assert ps.n_patches == 12 + 2 * 8
    assert segmentation_scores(ps.assignment, surface)["spc"] > 0.99
    # with the ground's noise as sigma the facades' cells fail the planarity test and fall apart
    quiet = segment_assignment(pts, SegmentationConfig(sigma_m=estimate_sigma(pts)))[0]
    assert np.unique(quiet[quiet >= 0]).size > 2 * ps.n_patches


def test_estimate_sigma_needs_planar_cells() -> None:
    with pytest.raises(SegmentationError, match="planar cells"):
        estimate_sigma(np.random.default_rng(0).random((5, 3)))


def test_sigma_floor_applies_to_perfect_planes() -> None:
    from mapquality.segmentation import floor_notice

    pts, _ = l_corner(0.0)
    ps = segment(pts)
    assert ps.sigma_m == SegmentationConfig().sigma_floor_m and ps.sigma_source == "floor"
    assert ps.info["sigma_estimate_m"] < 0.001  # what was estimated is kept
    note = floor_notice(ps.sigma_m, ps.sigma_source, ps.info)
    assert note is not None and "1.0 cm (sigma_floor_m) was used" in note and "--sigma" in note
    assert "under about 3 cm" in note
    noisy = segment(l_corner(0.02)[0])  # the estimate is above the floor: no notice
    assert noisy.sigma_source == "estimated"
    assert floor_notice(noisy.sigma_m, noisy.sigma_source, noisy.info) is None
    given = segment(pts, config=SegmentationConfig(sigma_m=0.003))
    assert floor_notice(given.sigma_m, given.sigma_source, given.info) is None


def test_a_given_sigma_is_used_as_given_even_below_the_floor() -> None:
    pts, _ = l_corner(0.0)
    cfg = SegmentationConfig(sigma_m=0.003)
    assert cfg.sigma_m < cfg.sigma_floor_m
    ps = segment(pts, config=cfg)
    assert (ps.sigma_m, ps.sigma_source) == (0.003, "config")


# ----------------------------------------------------------------------------- errors / config


def test_bad_points_raise() -> None:
    with pytest.raises(EmptyMapError):
        segment(np.zeros((0, 3)))
    with pytest.raises(MapFormatError, match=r"\(N, 3\)"):
        segment(np.zeros((10, 2)))
    bad = np.zeros((10, 3))
    bad[3, 1] = np.nan
    with pytest.raises(MapFormatError, match="finite"):
        segment(bad)
    with pytest.raises(MapFormatError, match="times_s"):
        segment(np.zeros((10, 3)), times_s=np.zeros(9))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"voxel_size_m": 0.0},
        {"voxel_size_m": float("nan")},
        {"normal_angle_deg": 95.0},
        {"sigma_m": -0.01},
        {"tile_size_m": 0.0},
        {"min_patch_points": -1},
        {"min_cell_points": 3},
        {"attach_min_m": -1.0},
        {"final_attach_sigmas": -1.0},
    ],
)
def test_config_validation(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        SegmentationConfig(**kwargs)


def test_too_few_points_gives_no_patches() -> None:
    ps = segment(np.random.default_rng(0).random((20, 3)))
    assert ps.n_patches == 0 and np.all(ps.assignment == -1)


def test_times_reach_the_patch_set() -> None:
    pts, _ = l_corner(0.01)
    t = np.linspace(0.0, 10.0, len(pts))
    ps = segment(pts, t, UNTILED)
    assert ps.time_mean is not None and ps.time_mean.shape == (2,)
    for p in range(2):
        assert ps.time_mean[p] == pytest.approx(t[ps.indices(p)].mean())


# ----------------------------------------------------------------------------- voxels


def test_voxelize_and_coarsen_group_points_exactly() -> None:
    from mapquality.voxels import coarsen, voxelize

    pts = np.array(
        [[0.1, 0.1, 0.1], [0.4, 0.2, 0.1], [0.6, 0.1, 0.1], [1.6, 0.1, 0.1], [0.1, 0.7, 0.3]]
    )
    g = voxelize(pts, 0.5)
    # cells (x, y) = (0,0), (0,0), (1,0), (3,0), (0,1): four occupied cells
    assert g.n_cells == 4 and g.counts.sum() == 5
    assert g.cell_of_point[0] == g.cell_of_point[1] != g.cell_of_point[2]
    for c in range(g.n_cells):
        assert set(np.flatnonzero(g.cell_of_point == c)) == set(
            g.order[g.starts[c] : g.starts[c + 1]]
        )
    c2 = coarsen(g, 2)  # 1 m cells: points 0, 1, 2, 4 together; point 3 alone
    assert c2.n_cells == 2 and sorted(c2.counts.tolist()) == [1, 4]
    assert len(set(c2.cell_of_point[[0, 1, 2, 4]].tolist())) == 1
    assert sorted(c2.order.tolist()) == [0, 1, 2, 3, 4]
    for c in range(c2.n_cells):
        assert set(np.flatnonzero(c2.cell_of_point == c)) == set(
            c2.order[c2.starts[c] : c2.starts[c + 1]]
        )


def test_voxel_grid_too_large_raises() -> None:
    with pytest.raises(SegmentationError, match="voxel_size_m"):
        segment(np.array([[0.0, 0.0, 0.0], [1e7, 1e7, 1e7], [1.0, 2.0, 3.0]]))


def test_build_patches_statistics_match_brute_force() -> None:
    # build_patches' segment reductions (centroid, covariance, bbox, time min/max) against a
    # per-patch numpy computation
    from mapquality.patches import build_patches

    rng = np.random.default_rng(9)
    pts = rng.normal(size=(500, 3)) * [3.0, 2.0, 0.1]
    t = rng.random(500) * 100.0
    assignment = rng.integers(-1, 7, 500) * 3  # ids -3, 0, 3, ..., 18 (sparse, with -1 * 3 = -3)
    assignment[assignment < 0] = -1
    ps = build_patches(pts, assignment, t)
    ids = np.unique(assignment[assignment >= 0])
    assert ps.n_patches == len(ids)
    for p, pid in enumerate(ids):
        m = assignment == pid
        assert ps.n_points[p] == m.sum()
        assert np.allclose(ps.centroids[p], pts[m].mean(axis=0))
        assert np.allclose(ps.eigenvalues[p], np.linalg.eigvalsh(np.cov(pts[m].T, bias=True)))
        assert np.array_equal(ps.bbox_min[p], pts[m].min(axis=0))
        assert np.array_equal(ps.bbox_max[p], pts[m].max(axis=0))
        assert ps.time_min[p] == t[m].min() and ps.time_max[p] == t[m].max()
        assert ps.time_var[p] == pytest.approx(t[m].var())


def test_hull_areas_from_the_3d_hull_match_2d_hulls() -> None:
    # compute_hulls takes both areas from the 3D hull's boundary (Cauchy's projection formula);
    # they must equal the 2D hulls of the projected points, and the polygons Qhull's 2D hull
    from scipy.spatial import ConvexHull

    from mapquality.patches import build_patches

    rng = np.random.default_rng(4)
    blocks = []
    for k in range(6):  # tilted slabs of different shapes and thickness
        q = rng.normal(size=(300, 3)) * [2.0 + k, 1.0, 0.02 * (k + 1)]
        a, b = rng.uniform(0, np.pi, 2)
        rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
        blocks.append(q @ (rz @ rx).T + rng.normal(size=3) * 10)
    flat = np.column_stack([rng.random((50, 2)) * 3.0, np.zeros(50)])  # exactly coplanar
    pts = np.vstack(blocks + [flat])
    assignment = np.repeat(np.arange(7), [300] * 6 + [50])
    ps = build_patches(pts, assignment)
    for p in range(7):
        q = pts[assignment == p]
        c = q - ps.centroids[p]
        uv = c @ ps.basis_uv[p].T
        assert ps.xy_hull_area[p] == pytest.approx(ConvexHull(q[:, :2]).volume, rel=1e-9)
        assert ps.plane_area[p] == pytest.approx(ConvexHull(uv).volume, rel=1e-9)
        h2 = ConvexHull(uv)
        assert np.allclose(ps.polygons[p], uv[h2.vertices], atol=1e-12)
        if p < 6:
            assert ps.hull_volume[p] == pytest.approx(ConvexHull(q).volume, rel=1e-12)
    assert ps.hull_volume[6] == 0.0  # coplanar: no volume, 2D hulls instead


def test_deferred_hulls_are_filled_in_later() -> None:
    from mapquality.patches import build_patches, compute_hulls

    rng = np.random.default_rng(5)
    pts = rng.normal(size=(400, 3)) * [2.0, 1.0, 0.05]
    assignment = np.repeat([0, 1], 200)
    full = build_patches(pts, assignment)
    later = build_patches(pts, assignment, hulls=False)
    assert np.all(later.hull_volume == 0) and np.all(later.plane_area == 0)
    with pytest.raises(ValueError, match="compute_hulls"):
        _ = later.polygons
    compute_hulls(later, pts)
    for name in ("hull_volume", "xy_hull_area", "plane_area"):
        assert np.array_equal(getattr(later, name), getattr(full, name))
    assert all(np.array_equal(a, b) for a, b in zip(later.polygons, full.polygons))


# ----------------------------------------------------------------------------- scores


def test_segmentation_scores_exact() -> None:
    # surfaces: A = 0 (6 points), B = 1 (3 points), clutter -1 (1 point)
    surface = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1, -1])
    # patch 7 = four of A + one of B; patch 9 = two of A + the clutter point; B's others unassigned
    assignment = np.array([7, 7, 7, 7, 9, 9, 7, -1, -1, 9])
    sc = segmentation_scores(assignment, surface, min_surface_points=3)
    # correct: patch 7 -> A (4 points), patch 9 -> A (2 points): 6 of the 9 surface points
    assert sc["spc"] == pytest.approx(6 / 9)
    assert sc["spc_all"] == pytest.approx(6 / 10)
    assert sc["purity"] == pytest.approx(6 / 8)
    # IoU(A, 7) = 4 / (6 + 5 - 4) = 4/7; IoU(A, 9) = 2 / 7; IoU(B, 7) = 1 / (3 + 5 - 1) = 1/7
    assert sc["miou"] == pytest.approx((4 / 7 + 1 / 7) / 2)
    assert sc["n_patches"] == 2 and sc["n_surfaces"] == 2
    assert segmentation_scores(assignment, surface, min_surface_points=4)["miou"] == pytest.approx(
        4 / 7
    )
    perfect = segmentation_scores(
        np.array([3, 3, 5, 5, -1]), np.array([0, 0, 1, 1, -1]), min_surface_points=1
    )
    assert perfect["spc"] == 1.0 and perfect["miou"] == 1.0 and perfect["purity"] == 1.0
    with pytest.raises(ValueError):
        segmentation_scores(np.zeros(3), np.zeros(4))


# ----------------------------------------------------------------------------- real data


#: map -> fewest patches expected (vegetation_1_3.las is a bush/tree scan: no plane is right).
REAL_MAPS: dict[str, int] = {
    "aerial/sample_c.las": 10,
    "aerial/autzen-thin.las": 5,
    "aerial/autzen_trim.laz": 30,
    "aerial/warsaw_small.las": 1,
    "aerial/las_with_several_extra_byte_bloc.laz": 300,
    "mobile/OS-1-128_v2.3.0_1024x10_lb_n3_map-000.ply": 50,
    "mobile/OS-1-128_v2.3.0_1024x10_lb_n3_points_sensorframe.npz": 50,
    "mobile/fast_gicp_251370668.pcd": 20,
    "mobile/fast_gicp_251371071.pcd": 20,
    "mobile/vegetation_1_3.las": 0,
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(REAL_MAPS))
def test_real_maps_segment_sensibly(shared_data: Path, name: str) -> None:
    from mapquality.io import read_map

    path = shared_data / name
    if not path.exists():
        pytest.skip(f"{path} is absent from the shared data folder")
    pm = read_map(path)
    ps = segment(pm.points_xyz, pm.times_s)
    n = pm.n_points
    assert ps.sigma_source in ("estimated", "floor") and ps.sigma_m >= SegmentationConfig().sigma_floor_m
    # sensible: enough patches, no more than one per min_patch_points, and the patches hold a
    # real share of the points of these maps of buildings, ground and streets
    assert REAL_MAPS[name] <= ps.n_patches <= n // SegmentationConfig().min_patch_points
    if REAL_MAPS[name] > 0:
        assert (ps.assignment >= 0).mean() >= 0.3
    assert np.all(ps.n_points >= SegmentationConfig().min_patch_points)
    assert np.all(np.abs(np.linalg.norm(ps.normals, axis=1) - 1.0) < 1e-9)


def test_attach_rest_joins_nearest_plane_in_neighbour_cells_only() -> None:
    # patch 0: the wall x = 0; patch 1: the floor z = 0 (x >= 0.2). Leftover points join the
    # nearest plane of a patch with points in their own or a neighbouring 0.5 m cell, within att
    from mapquality.segmentation import _attach_rest
    from mapquality.voxels import voxelize

    rng = np.random.default_rng(0)
    wall = sample_plane(rng, np.zeros(3), Y, Z, 2.0, 2.0, spacing=0.1)
    floor = sample_plane(rng, np.array([0.2, 0.0, 0.0]), X, Y, 1.8, 2.0, spacing=0.1)
    rest = np.array(
        [
            [0.01, 1.0, 1.5],  # 1 cm off the wall -> 0
            [1.0, 1.0, 0.02],  # 2 cm above the floor -> 1
            [0.02, 1.02, 0.05],  # near both planes: nearer to the wall (2 cm vs 5 cm) -> 0
            [0.0, 1.0, 2.9],  # on the wall's plane but 0.9 m beyond its top: no neighbour -> -1
            [0.05, 1.0, 1.0],  # 5 cm off the wall, beyond att -> -1
        ]
    )
    pts = np.concatenate([wall, floor, rest])
    assignment = np.concatenate(
        [np.zeros(len(wall), int), np.ones(len(floor), int), np.full(len(rest), -1)]
    )
    out = _attach_rest(pts, assignment, 2, voxelize(pts, 0.5), 0.03)
    assert out[-5:].tolist() == [0, 1, 0, -1, -1]
    assert np.array_equal(out[:-5], assignment[:-5])


def test_attach_distance_from_region_thickness() -> None:
    from mapquality.segmentation import THICKNESS_CAP, _attach_distance

    ms = np.array([0.0, 1e-4, 1e-2])  # RMS 0, 1 cm, 10 cm
    assert np.allclose(_attach_distance(0.02, ms, 3.0), [0.02, 0.03, THICKNESS_CAP * 0.02])
    assert np.allclose(_attach_distance(0.02, ms, 0.0), [0.02, 0.02, 0.02])


def test_thick_surface_keeps_its_points_with_attach_rms() -> None:
    # a wall 1.8 sigma thick (pose jitter, a pass mapped twice a few mm apart): not split; with
    # attach_rms its points within 3 RMS join it, with sigma alone those beyond 4 sigma = 2.2 RMS
    # (~3%) are shed (and may even form thin parallel patches of their own at a coarse level)
    pts, _ = _scene([((0, 0, 0), Y, Z, 4.0, 3.0)], 0.018, seed=2)
    share = {}
    for rms in (0.0, 3.0):
        cfg = SegmentationConfig(sigma_m=0.01, adapt_voxel=False, attach_rms=rms, tile_size_m=None)
        ps = segment(pts, config=cfg)
        share[rms] = ps.n_points.max() / len(pts)
        if rms > 0:
            assert ps.n_patches == 1
    assert share[0.0] < 0.985
    assert share[3.0] > 0.99


def test_coarse_levels_recover_a_sparse_plane() -> None:
    # 0.3 m spacing: a 0.5 m cell holds ~3 points (no plane, fewer than min_cell_points), a 1 m
    # cell ~11: the floor is found only by a coarse level
    pts, surface = _scene([((0, 0, 0), X, Y, 12.0, 9.0)], 0.005, seed=1, spacing=0.3)
    base = SegmentationConfig(adapt_voxel=False, sigma_m=0.005, tile_size_m=None)
    none = segment(pts, config=replace(base, coarse_levels=0))
    assert none.n_patches == 0
    one = segment(pts, config=replace(base, coarse_levels=1, coarse_growth=2.0))
    assert one.n_patches == 1 and one.info["voxel_size_m"] == 0.5
    assert segmentation_scores(one.assignment, surface)["coverage"] > 0.95
    default = segment(pts, config=base)  # levels at 1.2 .. 2.49 voxels
    assert default.n_patches == 1
    assert segmentation_scores(default.assignment, surface)["coverage"] > 0.95


def test_min_patch_points_is_inclusive() -> None:
    a, b = np.meshgrid(np.arange(0, 1.0001, 0.05), np.arange(0, 1.0001, 0.05))
    pts = np.c_[a.ravel(), b.ravel(), np.zeros(a.size)]  # 441 points, one plane

    def cfg(m: int) -> SegmentationConfig:
        return SegmentationConfig(sigma_m=0.01, tile_size_m=None, min_patch_points=m)

    assert segment(pts, config=cfg(441)).n_patches == 1
    ps = segment(pts, config=cfg(442))
    assert ps.n_patches == 0 and bool(np.all(ps.assignment == -1))


def test_a_noise_estimate_on_grown_cells_is_told_as_possibly_high() -> None:
    from mapquality.segmentation import sparse_notice

    info = {"voxel_size_m": 1.0}
    note = sparse_notice(0.046, "estimated", info, 0.5)
    assert note is not None and note.startswith(
        "the map is sparse for estimating its noise (cells had to grow to 1 m to hold enough points")
    assert "the noise sigma estimated, 4.6 cm, may be well above the sensor's" in note
    assert "offsets under about 14 cm are not judged errors" in note and note.endswith("give it with --sigma")
    assert sparse_notice(0.046, "estimated", {"voxel_size_m": 0.5}, 0.5) is None  # cells as configured
    assert sparse_notice(0.046, "config", info, 0.5) is None  # given: nothing estimated
    assert sparse_notice(0.01, "floor", info, 0.5) is None  # the floor's own note says it
