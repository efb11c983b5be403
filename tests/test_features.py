"""Eq. 5-8 features and ours, on hand-built geometry with exact answers."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from mapquality.errors import FeatureInputError, MissingTimeError, ModelFormatError, NotFittedError
from mapquality.features import (
    DEFAULT_SCAN_PERIOD_S,
    NZ_FLOOR,
    XY_AREA_FLOOR_M2,
    FeatureTransform,
    compute_stage1_features,
    compute_stage2_features,
    estimate_t_min,
    paper_edge_feature,
    paper_node_features,
    spatial_edge_features,
    spatial_edge_terms,
    temporal_edge_feature,
    temporal_node_feature,
)
from mapquality.graph import GraphConfig, build_graph
from mapquality.patches import build_patches

SIGMA = 0.01
X, Y, Z = np.eye(3)


def rect(o, u, v, lu: float, lv: float, step: float = 0.05, hole=None) -> np.ndarray:
    """A rectangle of grid points o + a u + b v, a in [0, lu], b in [0, lv]; optional hole."""
    a, b = np.meshgrid(np.arange(0, lu + 1e-9, step), np.arange(0, lv + 1e-9, step), indexing="ij")
    a, b = a.ravel(), b.ravel()
    if hole is not None:
        a0, a1, b0, b1 = hole
        keep = ~((a > a0) & (a < a1) & (b > b0) & (b < b1))
        a, b = a[keep], b[keep]
    return (
        np.asarray(o, float) + a[:, None] * np.asarray(u, float) + b[:, None] * np.asarray(v, float)
    )


def terms_of(parts: list[np.ndarray]):
    pts = np.concatenate(parts)
    lab = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])
    ps = build_patches(pts, lab, sigma_m=SIGMA)
    g = build_graph(ps, pts, GraphConfig(k=4, radius_m=1.0, subsample_m=0.0))
    assert g.edges.tolist() == [[0, 1]]
    t = spatial_edge_terms(ps, pts, g, sigma_m=SIGMA)
    return t, float(paper_edge_feature(t)[0])


# ----------------------------------------------------------------------------- eq. 6
def test_parallel_walls_close_together_are_incompatible() -> None:
    t, x = terms_of([rect([0, 0, 0], X, Z, 4, 2.5), rect([0, 0.2, 0], X, Z, 4, 2.5)])
    assert bool(t.parallel[0]) and t.rho[0] == pytest.approx(0.2, abs=1e-12)
    assert t.A[0] == 1.0 and t.R_cross[0] == 0.0
    assert x == pytest.approx(1.0 - math.exp(-0.2 / 0.5), abs=1e-12)  # 0.33


def test_proper_corner_is_compatible() -> None:
    t, x = terms_of([rect([0, 0, 0], X, Z, 4, 2.5), rect([0, 0, 0], Y, Z, 4, 2.5)])
    assert not t.parallel[0]
    assert (t.A[0], t.R_cross[0], t.R_pass[0]) == (0.0, 0.0, 0.0)
    assert x == 1.0


def test_wall_on_a_floor_is_compatible() -> None:
    # edge of the floor (L) and middle of the floor (the floor continues on both sides)
    _, x_l = terms_of([rect([0, 0, 0], X, Y, 4, 4), rect([0, 0, 0], X, Z, 4, 2.5)])
    t, x_t = terms_of([rect([0, 0, 0], X, Y, 4, 4), rect([0, 2, 0], X, Z, 4, 2.5)])
    assert x_l == 1.0 and x_t == 1.0
    assert t.R_pass[0] > 0.99  # the floor passes under the wall: only "ours" pass_compat sees it


def test_t_intersection_passing_through_is_incompatible() -> None:
    # wall 1 pokes 0.4 m through wall 0, which continues on both sides: not a corner
    t, x = terms_of([rect([0, 0, 0], X, Z, 4, 2.5), rect([2, -0.4, 0], Y, Z, 4, 2.5)])
    # tolerance 3 sigma + point spacing (sqrt(10 m^2 / 4131 points)) = 0.079 m; the crossing
    # depth, measured on cell means (0.1 m cells), lies between 0.35 and 0.4 m
    tol = 3 * SIGMA + math.sqrt(10.0 / 4131)
    lo, hi = (1.0 - math.exp(-(d - tol) / tol) for d in (0.35, 0.4))
    assert lo <= t.R_cross[0] <= hi
    assert t.R_pass[0] > 0.9999  # wall 0 extends 2 m either side (depth counted up to ~1 m)
    assert x < 0.05


def test_x_crossing_is_incompatible() -> None:
    t, x = terms_of([rect([0, 0, 0], X, Z, 4, 2.5), rect([2, -2, 0], Y, Z, 4, 2.5)])
    assert t.R_cross[0] > 0.9999 and x < 1e-4  # depths 2 m, counted up to ~1 m


def test_parallel_surfaces_beyond_max_offset_are_not_doubled() -> None:
    # a floor 1.05 m over another (a table top, a mezzanine): beyond max_offset_m (1 m)
    pts_parts = [rect([0, 0, 0], X, Y, 4, 4), rect([0, 0, 1.05], X, Y, 4, 4)]
    pts = np.concatenate(pts_parts)
    lab = np.concatenate([np.full(len(p), i) for i, p in enumerate(pts_parts)])
    ps = build_patches(pts, lab, sigma_m=SIGMA)
    g = build_graph(ps, pts, GraphConfig(k=4, radius_m=2.0, subsample_m=0.0))
    t = spatial_edge_terms(ps, pts, g, sigma_m=SIGMA)
    assert t.A[0] == 0.0 and float(paper_edge_feature(t)[0]) == 1.0


def test_a_surface_split_within_the_noise_band_is_not_doubled() -> None:
    # one floor in two overlapping patches 2 cm apart (under 3 sigma = 3 cm): the same surface
    t, x = terms_of([rect([0, 0, 0], X, Y, 4, 4), rect([1, 1, 0.02], X, Y, 2, 2)])
    assert t.A[0] == 0.0 and x == 1.0


@pytest.mark.parametrize("yaw_deg", [20.0, 45.0, 70.0])
def test_crossing_terms_do_not_change_with_the_heading(yaw_deg: float) -> None:
    # a tilted slab crossing a wall (an X): the same scene turned about the vertical gives the
    # same crossing depths (a box of the map's axes around the other patch once cut the depth
    # by how the two lay against the axes: R_pass 0.959 at 0 degrees, 0.991 at 20)
    rng = np.random.default_rng(0)
    wall = rect([0, -1, 0], Y, Z, 2, 3, step=0.1)
    a, b = np.meshgrid(np.arange(-2.5, 2.5, 0.1), np.arange(-1, 1, 0.1))
    slab = np.c_[a.ravel(), b.ravel(), 1.5 + 0.3 * a.ravel()]
    parts0 = [p + rng.normal(0, SIGMA, p.shape) for p in (wall, slab)]
    c, s_ = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    rot = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])
    t0, x0 = terms_of(parts0)
    t1, x1 = terms_of([p @ rot.T for p in parts0])
    assert t0.R_cross[0] > 0.9 and x0 < 0.1
    for name in ("A", "R_cross", "R_pass", "rho"):
        assert getattr(t1, name)[0] == pytest.approx(getattr(t0, name)[0], abs=1e-9), name
    assert x1 == pytest.approx(x0, abs=1e-9)


def test_far_apart_patches_are_compatible() -> None:
    t, x = terms_of(
        [rect([0, 0, 0], X, Z, 4, 2.5), rect([4.9, 0, 0], X, Z, 4, 2.5)]
    )  # coplanar, 0.9 m gap
    assert t.A[0] == 0.0 and x == 1.0
    t, x = terms_of(
        [rect([0, 0, 0], X, Z, 2, 2), rect([2.9, 0, 0], Y, Z, 2, 2)]
    )  # perpendicular, apart
    assert x == 1.0
    t, x = terms_of(
        [rect([0, 0, 0], X, Z, 4, 2.5), rect([0, 0.95, 0], X, Z, 4, 2.5)]
    )  # parallel, 0.95 m
    assert x == pytest.approx(1.0 - math.exp(-0.95 / 0.5), abs=1e-12)  # 0.85


def test_recessed_door_in_a_wall_hole_is_compatible() -> None:
    wall = rect([0, 0, 0], X, Z, 4, 2.5, hole=(1.5, 2.5, -1, 2.1))
    door = rect([1.5, 0.15, 0], X, Z, 1.0, 2.1)
    t, x = terms_of([wall, door])
    assert bool(t.parallel[0]) and t.A[0] == 0.0 and x == 1.0
    # the same door lying over a solid wall is a doubled surface
    t2, x2 = terms_of([rect([0, 0, 0], X, Z, 4, 2.5), door])
    assert t2.A[0] == 1.0 and x2 < 0.3


def test_ours_edge_features_in_unit_interval() -> None:
    t, _ = terms_of([rect([0, 0, 0], X, Z, 4, 2.5), rect([0, 0.2, 0], X, Z, 4, 2.5)])
    e, names = spatial_edge_features(t)
    assert names == [
        "x_ij",
        "overlap_compat_0.1m",
        "overlap_compat_0.3m",
        "overlap_compat_1m",
        "cross_compat",
        "pass_compat",
    ]
    np.testing.assert_allclose(
        e[0],
        [1 - math.exp(-0.4), 1 - math.exp(-2.0), 1 - math.exp(-2 / 3), 1 - math.exp(-0.2), 1, 1],
        atol=1e-12,
    )


# ----------------------------------------------------------------------------- eq. 5
def test_node_feature_guards() -> None:
    floor = rect([0, 0, 0], X, Y, 1, 1, step=0.1)  # perfect horizontal plane
    wall = rect([3, 0, 0], Y, Z, 1, 1, step=0.1)  # perfect vertical plane
    line = np.stack([np.linspace(0, 1, 11) + 6, np.zeros(11), np.zeros(11)], axis=1)  # collinear
    rng = np.random.default_rng(0)
    noisy = rect([9, 0, 0], Y, Z, 1, 1, step=0.05)
    noisy[:, 0] += rng.normal(0, SIGMA, len(noisy))
    parts = [floor, wall, line, noisy]
    pts = np.concatenate(parts)
    ps = build_patches(pts, np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)]))
    x = paper_node_features(ps, sigma_m=SIGMA)
    assert np.all(np.isfinite(x))
    # perfect planes: mse floored at (sigma / 10)^2
    assert x[0, 0] == pytest.approx(1.0 / (SIGMA / 10) ** 2)
    assert x[1, 0] == pytest.approx(1.0 / (SIGMA / 10) ** 2)
    # Z . n: 1 for the floor, floored for the walls
    assert x[0, 1] == pytest.approx(1.0)
    assert x[1, 1] == pytest.approx(1.0 / NZ_FLOOR)
    # V / A: no 3D hull for a perfect plane or a line -> 0; the vertical wall's XY area is 0
    assert x[0, 2] == 0.0 and x[1, 2] == 0.0 and x[2, 2] == 0.0
    assert ps.xy_hull_area[1] == 0.0
    # the noisy wall: a thin hull, xy area > 0, exact ratio
    assert x[3, 2] == pytest.approx(ps.hull_volume[3] / max(ps.xy_hull_area[3], XY_AREA_FLOOR_M2))
    assert x[3, 0] == pytest.approx(1.0 / ps.mse[3])
    # without sigma the floor is 1e-8 m^2
    assert paper_node_features(ps)[0, 0] == pytest.approx(1e8)


def small_scene(times: bool = True):
    parts = [
        rect([0, 0, 0], X, Y, 3, 3, step=0.1),
        rect([0, 0, 0], X, Z, 3, 2, step=0.1),
        rect([0, 0, 0], Y, Z, 3, 2, step=0.1),
        rect([0, 0.2, 0], X, Z, 3, 2, step=0.1),
    ]
    pts = np.concatenate(parts)
    rng = np.random.default_rng(1)
    pts = pts + rng.normal(0, SIGMA, pts.shape)
    lab = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])
    t = np.concatenate(
        [np.full(len(p), 10.0 * i) + rng.uniform(0, 1, len(p)) for i, p in enumerate(parts)]
    )
    ps = build_patches(pts, lab, t if times else None, sigma_m=SIGMA)
    return pts, ps


def test_compute_stage1_features_both_flavours() -> None:
    pts, ps = small_scene()
    g = build_graph(ps, pts)
    node, edge, (nn, en) = compute_stage1_features(ps, pts, g, sigma_m=None, flavour="paper")
    assert node.shape == (4, 3) and edge.shape == (g.n_edges, 1) and en == ["x_ij"]
    np.testing.assert_array_equal(node, paper_node_features(ps, sigma_m=SIGMA))
    node, edge, (nn, en) = compute_stage1_features(ps, pts, g, sigma_m=SIGMA, flavour="ours")
    assert node.shape == (4, len(nn)) and edge.shape == (g.n_edges, len(en))
    assert np.all(np.isfinite(node)) and np.all((edge >= 0) & (edge <= 1))
    # the doubled wall (3) and the wall it doubles (1) see an incompatible neighbour
    col = nn.index("nbr_min_x_ij")
    assert node[1, col] < 0.5 and node[3, col] < 0.5 and node[2, col] > 0.9
    with pytest.raises(FeatureInputError, match="flavour"):
        compute_stage1_features(ps, pts, g, sigma_m=SIGMA, flavour="nope")  # type: ignore[arg-type]
    with pytest.raises(FeatureInputError, match="shape"):
        compute_stage1_features(ps, pts[:5], g, sigma_m=SIGMA)


# ----------------------------------------------------------------------------- eqs. 7-8
def test_temporal_features_exact() -> None:
    pts = np.array(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [5, 0, 0], [6, 0, 0], [5, 1, 0], [6, 1, 0]],
        float,
    )
    times = np.array([0, 1, 2, 3, 10, 10, 13, 13], float)
    ps = build_patches(pts, np.array([0, 0, 0, 0, 1, 1, 1, 1]), times)
    np.testing.assert_allclose(temporal_node_feature(ps), [1.25, 2.25])
    np.testing.assert_allclose(
        temporal_edge_feature(ps, np.array([[0, 1]]), 0.5), [(11.5 - 1.5) / 0.5]
    )
    g2 = build_graph(ps, pts, GraphConfig(radius_m=5.0), subset=np.array([1, 0]))
    node, edge, (nn, en) = compute_stage2_features(ps, g2, t_min_s=0.5, flavour="ours")
    assert nn == [
        "t_var_s2",
        "t_std_s",
        "t_span_s",
        "t_bimodality",
        "nbr_max_gap_s",
        "nbr_mean_gap_s",
    ]
    np.testing.assert_allclose(node[:, 0], [2.25, 1.25])  # subset order: patch 1 then patch 0
    np.testing.assert_allclose(node[:, 1], [1.5, math.sqrt(1.25)])
    np.testing.assert_allclose(node[:, 2], [3.0, 3.0])
    np.testing.assert_allclose(node[0, 3], 1.0)  # two instants at the ends of the span
    np.testing.assert_allclose(node[1, 3], 2 * math.sqrt(1.25) / 3)
    np.testing.assert_allclose(node[:, 4], [10.0, 10.0])
    assert en[0] == "t_gap_compat"
    np.testing.assert_allclose(
        edge[0],
        [
            1 - math.exp(-0.2),
            1 - math.exp(-10),
            1 - math.exp(-1),
            1 - math.exp(-0.1),
            1 - math.exp(-0.01),
        ],
    )
    node_p, edge_p, names_p = compute_stage2_features(ps, g2, t_min_s=0.5, flavour="paper")
    assert (
        node_p.shape == (2, 1)
        and edge_p.shape == (1, 1)
        and names_p == (["t_var_s2"], ["t_gap_compat"])
    )
    with pytest.raises(FeatureInputError, match="t_min"):
        temporal_edge_feature(ps, np.array([[0, 1]]), 0.0)
    ps_nt = build_patches(pts, np.array([0, 0, 0, 0, 1, 1, 1, 1]))
    with pytest.raises(MissingTimeError):
        temporal_node_feature(ps_nt)


def test_estimate_t_min_on_scan_times() -> None:
    rng = np.random.default_rng(2)
    # per-scan stamps: 50 scans at 10 Hz, 200 points each
    t = np.repeat(100.0 + 0.1 * np.arange(50), 200)
    assert estimate_t_min(rng.permutation(t)) == pytest.approx(0.1, rel=1e-9)
    # per-point stamps: each 0.1 s scan measures for 80 ms, then 20 ms blind
    starts = 0.1 * np.arange(40)
    tp = (starts[:, None] + np.linspace(0, 0.08, 500)[None, :]).ravel()
    assert estimate_t_min(tp) == pytest.approx(0.1, rel=1e-6)
    # continuous stamps without gaps: the scans are invisible; a 10 Hz scanner is assumed
    assert estimate_t_min(np.sort(rng.uniform(0, 10, 20_000))) == DEFAULT_SCAN_PERIOD_S == 0.1
    # per-column stamps (an Ouster: 1,024 columns of 64 points per 0.1 s frame) are no scan
    # period 0.1 ms long: read as per-point stamps, continuous here, so a 10 Hz scanner is assumed
    cols = (0.1 * np.arange(3)[:, None] + np.arange(1024)[None, :] * (0.1 / 1024)).ravel()
    assert estimate_t_min(np.repeat(cols, 64)) == DEFAULT_SCAN_PERIOD_S
    # ... and with a blind stretch in each frame (columns over the first 80 ms), its period
    cols = (0.1 * np.arange(20)[:, None] + np.arange(1024)[None, :] * (0.08 / 1024)).ravel()
    assert estimate_t_min(np.repeat(cols, 64)) == pytest.approx(0.1, rel=1e-6)
    # a few irregular long gaps are not a scan period
    irregular = np.r_[np.linspace(0, 1, 1000), np.linspace(1.5, 2, 1000), np.linspace(4, 9, 1000)]
    assert estimate_t_min(irregular) == DEFAULT_SCAN_PERIOD_S
    with pytest.raises(FeatureInputError, match="distinct"):
        estimate_t_min(np.full(10, 3.0))


# ----------------------------------------------------------------------------- transform
def test_feature_transform_round_trip_exact() -> None:
    rng = np.random.default_rng(4)
    X_ = np.stack(
        [
            10 ** rng.uniform(0, 6, 50),
            rng.normal(3, 2, 50),
            np.full(50, 7.0),
            rng.uniform(0, 1, 50),
        ],
        axis=1,
    )
    X_[0, 3] = 0.0
    tr = FeatureTransform(names=["wide", "normal", "const", "unit"], clip=None).fit(X_)
    assert tr.log_columns_.tolist() == [True, False, False, True]  # unit has a zero -> huge ratio
    Z_ = tr.transform(X_)
    np.testing.assert_allclose(Z_[:, [0, 1, 3]].mean(axis=0), 0, atol=1e-12)
    np.testing.assert_allclose(Z_[:, [0, 1, 3]].std(axis=0), 1, atol=1e-12)
    np.testing.assert_array_equal(Z_[:, 2], 0.0)  # constant column guarded
    back = FeatureTransform.from_dict(json.loads(json.dumps(tr.to_dict())))
    assert back.to_dict() == tr.to_dict()
    np.testing.assert_array_equal(back.transform(X_), Z_)
    assert back.names == ["wide", "normal", "const", "unit"]
    # standardise only
    plain = FeatureTransform(log=False).fit(X_)
    assert not plain.log_columns_.any()
    # non-finite inputs map to the training mean (0)
    bad = X_[:2].copy()
    bad[0, 1] = np.nan
    assert plain.transform(bad)[0, 1] == 0.0


def test_feature_transform_errors() -> None:
    with pytest.raises(NotFittedError):
        FeatureTransform().transform(np.zeros((2, 2)))
    tr = FeatureTransform().fit(np.ones((3, 2)))
    with pytest.raises(FeatureInputError, match="2 columns"):
        tr.transform(np.zeros((3, 3)))
    with pytest.raises(FeatureInputError, match="at least one row"):
        FeatureTransform().fit(np.zeros((0, 2)))
    with pytest.raises(ModelFormatError, match="FeatureTransform"):
        FeatureTransform.from_dict({"kind": "something else"})


# ----------------------------------------------------------------------------- real data
def _shared_data() -> Path:
    env = os.environ.get("MAPQUALITY_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def test_features_on_a_real_mobile_map() -> None:
    path = _shared_data() / "mobile" / "OS-1-128_v2.3.0_1024x10_lb_n3_map-000.ply"
    if not path.exists():
        pytest.skip(f"shared real data not found at {path} (set MAPQUALITY_SHARED_DATA)")
    from mapquality.io import read_map
    from mapquality.segmentation import segment

    pmap = read_map(path)
    ps = segment(pmap.points_xyz, None)
    g = build_graph(ps, pmap.points_xyz)
    node, edge, (nn, en) = compute_stage1_features(ps, pmap.points_xyz, g, sigma_m=ps.sigma_m)
    assert ps.n_patches > 20 and g.n_edges > ps.n_patches // 2
    assert np.all(np.isfinite(node)) and node.shape == (ps.n_patches, len(nn))
    assert np.all((edge >= 0) & (edge <= 1)) and edge.shape == (g.n_edges, len(en))
    assert np.all(g.rho <= GraphConfig().radius_m)
    # most neighbouring patches of a SLAM map of a street are geometrically compatible
    assert float(np.median(edge[:, 0])) > 0.9


def test_local_noise_features_see_a_surface_seen_twice() -> None:
    rng = np.random.default_rng(5)
    clean = rect([0, 0, 0], X, Z, 3, 2, step=0.05)
    clean[:, 1] += rng.normal(0, SIGMA, len(clean))
    twice = rect([0, 3, 0], X, Z, 3, 2, step=0.05)
    twice[:, 1] += rng.normal(0, SIGMA, len(twice)) + np.where(
        np.arange(len(twice)) % 2 == 0, 0.0, 0.06
    )
    far = [rect([10 + 4 * i, 0, 0], X, Z, 3, 2, step=0.05) for i in range(3)]  # clean references
    for f in far:
        f[:, 1] += rng.normal(0, SIGMA, len(f))
    parts = [clean, twice] + far
    pts = np.concatenate(parts)
    ps = build_patches(
        pts, np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)]), sigma_m=SIGMA
    )
    g = build_graph(ps, pts)
    node, _, (names, _) = compute_stage1_features(ps, pts, g, sigma_m=SIGMA)
    lt, share = node[:, names.index("local_thickness")], node[:, names.index("thick_cell_share")]
    # two sheets 6 sigma apart, interleaved: local std sqrt(sigma^2 + 0.03^2) ~ 3 sigma
    assert lt[1] > 2.5 and lt[0] < 1.3 and np.all(lt[2:] < 1.3)
    assert share[1] > 0.8 and share[0] < 0.2
    # the neighbour context: patch 0 and 1 are 3 m apart (beyond s), so no edges between them
    assert node[0, names.index("nbr_mean_local_thickness")] == pytest.approx(lt[0])


def test_empty_and_single_patch_inputs() -> None:
    pts, ps = small_scene()
    g0 = build_graph(ps, pts, subset=np.zeros(0, dtype=np.int64))
    node, edge, (nn, en) = compute_stage2_features(ps, g0, t_min_s=0.1)
    assert node.shape == (0, len(nn)) and edge.shape == (0, len(en))
    one = build_graph(ps, pts, subset=np.array([2]))
    node, edge, (nn, en) = compute_stage2_features(ps, one, t_min_s=0.1)
    assert node.shape == (1, 6) and edge.shape == (0, 5)
    assert node[0, 4] == 0.0  # no neighbours: no gap
    single = build_patches(pts[:300], np.zeros(300, dtype=int), sigma_m=SIGMA)
    g1 = build_graph(single, pts[:300])
    node, edge, (nn, en) = compute_stage1_features(single, pts[:300], g1, sigma_m=SIGMA)
    assert node.shape == (1, len(nn)) and edge.shape == (0, len(en)) and np.all(np.isfinite(node))
    assert en[-1] == "joint_single_view" and nn[-1] == "degree" and node[0, -1] == 0.0


def test_feature_transform_clips_out_of_distribution_values() -> None:
    X_ = np.column_stack([np.arange(100, dtype=float), np.linspace(-1, 1, 100)])
    tr = FeatureTransform(log=False).fit(X_)  # default clip at 4 training std devs
    Z_ = tr.transform(np.array([[1e6, 0.0], [-1e6, 0.0]]))
    assert Z_[0, 0] == 4.0 and Z_[1, 0] == -4.0
    back = FeatureTransform.from_dict(json.loads(json.dumps(tr.to_dict())))
    assert back.clip == 4.0
    np.testing.assert_array_equal(back.transform(X_), tr.transform(X_))


def test_transform_steps_are_indicators_at_training_quantiles():
    from mapquality.features import FeatureTransform

    X = np.column_stack([np.arange(100.0), np.r_[np.zeros(50), np.ones(50)]])
    t = FeatureTransform(log=False, clip=None, steps=4).fit(X)
    Z = t.transform(X)
    # column 0: 3 distinct quartile thresholds; column 1: its quartiles are 0, 0.5 (between), 1
    assert t.n_outputs == Z.shape[1] == 2 + 3 + len(t.thresholds_[1])
    assert np.array_equal(Z[:, 2:5].sum(axis=0), [75, 50, 25])  # rows at or above each quartile
    back = FeatureTransform.from_dict(json.loads(json.dumps(t.to_dict())))
    assert np.array_equal(back.transform(X), Z)
    plain = FeatureTransform(log=False, clip=None).fit(X)
    assert plain.n_outputs == 2 and plain.transform(X).shape == (100, 2)
    # which input column each output comes from (how a sign on a feature reaches its steps)
    assert t.column_parents().tolist() == [0, 1, 0, 0, 0] + [1] * len(t.thresholds_[1])
    assert plain.column_parents().tolist() == [0, 1]
