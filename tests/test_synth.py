"""mapquality.synth: determinism, classes per preset, ray-cast geometry, error model, truth rule."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from mapquality.errors import ConfigError, MapQualityError
from mapquality.synth import SynthConfig, preset_config, simulate, synthesize, truth_labels

#: A tiny town: one block, few points (well under a second).
TINY = SynthConfig(blocks_x=1, blocks_y=1, n_points=6000, trees_per_block=1, n_cars=1, n_people=1,
                   n_local_errors=1, revisit_edges=2)
#: No pose error at all: the map is the noisy truth.
EXACT = replace(TINY, drift_yaw_deg_per_min=0.0, drift_xy_m_per_min=0.0, drift_z_m_per_min=0.0,
                n_local_errors=0)


# ----------------------------------------------------------------------------------- determinism
def test_same_seed_same_map_different_seed_different_map():
    a = synthesize(config=TINY, seed=5)
    b = synthesize(config=TINY, seed=5)
    c = synthesize(config=TINY, seed=6)
    np.testing.assert_array_equal(a.points_xyz, b.points_xyz)
    np.testing.assert_array_equal(a.times_s, b.times_s)
    for name in ("label", "surface", "scan"):
        np.testing.assert_array_equal(a.fields[name], b.fields[name])
    np.testing.assert_array_equal(a.trajectory.positions_xyz, b.trajectory.positions_xyz)
    assert a.metadata == b.metadata | {"seconds": a.metadata["seconds"]}
    assert a.points_xyz.shape != c.points_xyz.shape or not np.array_equal(a.points_xyz, c.points_xyz)


def test_fields_dtypes_trajectory_and_metadata():
    m = synthesize(config=TINY, seed=1)
    assert m.n_points == TINY.n_points
    assert m.points_xyz.dtype == np.float64 and m.times_s.dtype == np.float64
    assert m.fields["label"].dtype == np.uint8 and set(np.unique(m.fields["label"])) <= {1, 2, 3}
    assert m.fields["surface"].dtype == np.int32 and m.fields["surface"].min() >= -1
    assert m.fields["scan"].dtype == np.int32
    # time = scan start + azimuth fraction * period
    period = 1.0 / TINY.scan_rate_hz
    offset = m.times_s - m.fields["scan"] * period
    assert offset.min() >= 0.0 and offset.max() < period
    assert np.all(np.diff(m.times_s) >= 0)
    # one estimated pose per scan, 0.1 s apart
    traj = m.trajectory
    assert traj.positions_xyz.shape[0] == m.metadata["n_scans"]
    assert traj.t_min_s == pytest.approx(period)
    assert m.fields["scan"].max() < traj.times_s.shape[0]
    np.testing.assert_allclose(np.linalg.norm(traj.quats_xyzw, axis=1), 1.0)
    md = json.loads(json.dumps(m.metadata))
    assert md["seed"] == 1 and md["noise_sigma_m"] == TINY.noise_sigma_m
    assert len(md["local_errors"]) == 1
    assert abs(sum(md["label_shares"].values()) - 1.0) < 1e-3


def test_exact_budget_and_smaller_budget():
    m = synthesize(config=TINY, seed=2, n_points=2500)
    assert m.n_points == 2500


# ------------------------------------------------------------------------------ geometry / sensor
def _plane_distance(run) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance of static returns to their hit triangle's plane, and the incidence cosine."""
    ret, mesh = run.returns, run.mesh
    static = ret.triangle >= 0
    tri = mesh.vertices[mesh.triangles[ret.triangle[static]]]  # (K, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    dist = np.einsum("ij,ij->i", ret.xyz[static] - tri[:, 0], n)
    ray = ret.xyz[static] - ret.sensor_xyz[static]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    cos = np.abs(np.einsum("ij,ij->i", ray, n))
    return dist, cos


def test_error_free_points_lie_on_scene_surfaces_within_noise():
    run = simulate(EXACT, seed=3)
    np.testing.assert_array_equal(run.map_xyz, run.returns.xyz)  # no pose error: map = truth
    assert np.all(run.labels == 1)
    dist, cos = _plane_distance(run)
    sigma = EXACT.noise_sigma_m
    along_ray = dist / cos  # the noise is along the ray
    assert abs(np.mean(along_ray)) < 0.1 * sigma
    assert np.std(along_ray) == pytest.approx(sigma, rel=0.1)
    assert np.max(np.abs(dist)) < 6.0 * sigma
    assert cos.min() >= np.cos(np.radians(EXACT.max_incidence_deg)) - 1e-6
    r = np.linalg.norm(run.returns.xyz - run.returns.sensor_xyz, axis=1)
    assert r.min() > EXACT.min_range_m - 6 * sigma and r.max() < EXACT.max_range_m + 6 * sigma


def test_noise_free_points_lie_exactly_on_surfaces():
    run = simulate(replace(EXACT, noise_sigma_m=0.0), seed=3)
    dist, _ = _plane_distance(run)
    assert np.max(np.abs(dist)) < 2e-4  # float32 ray casting


def test_surface_ids_and_clutter():
    run = simulate(EXACT, seed=4)
    ret, mesh = run.returns, run.mesh
    static = ret.triangle >= 0
    np.testing.assert_array_equal(ret.surface[static], mesh.tri_surface[ret.triangle[static]])
    assert np.all(ret.surface[~static] == -1)  # moving objects
    kinds = run.returns.kind
    assert np.all(ret.surface[np.isin(kinds, [5, 6, 7])] == -1)  # foliage, trunks, railings
    assert np.all(ret.surface[np.isin(kinds, [0, 1, 2, 3])] >= 0)
    # every surface id is one plane: its triangles share a normal (up to sign) and an offset
    tri = mesh.vertices[mesh.triangles]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    for s in np.unique(ret.surface[ret.surface >= 0])[:200]:
        k = np.flatnonzero(mesh.tri_surface == s)
        assert np.all(np.abs(np.abs(n[k] @ n[k[0]]) - 1) < 1e-9)
        assert np.all(np.abs((tri[k, 0] - tri[k[0], 0]) @ n[k[0]]) < 1e-9)


# --------------------------------------------------------------------------------- error model
def test_local_error_is_a_rigid_copy_and_recovers():
    cfg = replace(EXACT, n_local_errors=1, local_rotation_deg=(2.0, 2.0), local_translation_m=(0.5, 0.5))
    run = simulate(cfg, seed=7)
    (w,) = run.errors.local
    t = run.returns.times_s
    inside = (t >= w.t0_s) & (t < w.t1_s)
    assert inside.any() and (~inside).any()
    x = run.returns.xyz
    np.testing.assert_allclose(run.map_xyz[~inside], x[~inside])
    expect = (x[inside] - w.centre_xyz) @ w.rotation.T + w.centre_xyz + w.translation_xyz
    np.testing.assert_allclose(run.map_xyz[inside], expect, atol=1e-9)
    # rigid: pairwise distances inside the window are preserved
    a, b = x[inside][:50], run.map_xyz[inside][:50]
    np.testing.assert_allclose(np.linalg.norm(a[:, None] - a[None], axis=2),
                               np.linalg.norm(b[:, None] - b[None], axis=2), atol=1e-9)


def test_drift_is_consistent_within_seconds_and_grows_over_minutes():
    cfg = replace(TINY, n_local_errors=0, drift_start_fraction=0.0)
    run = simulate(cfg, seed=8)
    route, err = run.route, run.errors
    # the same world point seen 2 s apart moves by far less than 3 sigma; seen minutes apart, more
    x = np.array([[route.xy[0, 0] + 10.0, route.xy[0, 1] + 10.0, 3.0]])
    t = np.array([20.0, 22.0, 20.0 + 0.9 * route.duration_s - 20.0])
    p, _ = route.pose_at(t)
    m = err.apply(np.repeat(x, 3, axis=0), t, p)
    assert np.linalg.norm(m[1] - m[0]) < 3 * cfg.noise_sigma_m
    assert np.linalg.norm(m[2] - m[0]) > 3 * cfg.noise_sigma_m
    assert np.linalg.norm(m[2] - m[0]) > 10 * np.linalg.norm(m[1] - m[0])


# ----------------------------------------------------------------------------------- truth rule
def _cluster(centre, n, rng):
    return np.asarray(centre) + rng.uniform(-0.1, 0.1, size=(n, 3))


def test_truth_rule_on_a_hand_built_case():
    rng = np.random.default_rng(0)
    r, delta, T = 0.5, 0.06, 30.0
    c = lambda k: (0.25 + 10.0 * k, 0.25, 0.25)
    parts = [  # (true centre, n, time, error displacement, expected label)
        (c(0), 6, 0.0, (0.0, 0, 0), 3), (c(0), 6, 100.0, (0.5, 0, 0), 3),       # revisit: loop
        (c(1), 6, 0.0, (0.0, 0, 0), 2), (c(1), 6, 5.0, (0, 0.3, 0), 2),         # failed match: local
        (c(2), 6, 0.0, (0.0, 0, 0), 1), (c(2), 6, 200.0, (0.02, 0, 0), 1),      # below 3 sigma
        (c(3), 6, 0.0, (0.0, 0, 0), 2), (c(3), 6, 10.0, (0.5, 0, 0), 2),        # local wins over loop
        (c(3), 6, 300.0, (1.0, 0, 0), 3),
        (c(4), 6, 0.0, (0.0, 0, 0), 1),                                          # alone
        (c(5), 6, 0.0, (0.7, 0, 0), 1), (c(5), 6, 50.0, (0.7, 0, 0.03), 1),      # same error: fine
    ]
    xs, es, ts, want = [], [], [], []
    for centre, n, t, e, lab in parts:
        xs.append(_cluster(centre, n, rng))
        es.append(np.tile(e, (n, 1)).astype(float))
        ts.append(t + rng.uniform(0, 0.5, size=n))
        want.append(np.full(n, lab))
    got = truth_labels(np.concatenate(xs), np.concatenate(es), np.concatenate(ts),
                       radius_m=r, offset_m=delta, local_time_s=T)
    np.testing.assert_array_equal(got, np.concatenate(want))
    assert got.dtype == np.uint8


def test_truth_rule_groups_drift_and_far_fraction():
    rng = np.random.default_rng(2)
    c = lambda k: (0.25 + 10.0 * k, 0.25, 0.25)
    parts = [  # (centre, n, time, error, drift part, group, expected)
        # same place, different true surfaces: never co-observations
        (c(0), 5, 0.0, (0, 0, 0), (0, 0, 0), 1, 1), (c(0), 5, 100.0, (0.5, 0, 0), (0.5, 0, 0), 2, 1),
        # a failed match (ghost) seen again by a consistent pass minutes later
        (c(1), 5, 0.0, (0, 0, 0), (0, 0, 0), 1, 2), (c(1), 5, 3.0, (0.4, 0, 0), (0, 0, 0), 1, 2),
        (c(1), 5, 200.0, (0.01, 0, 0), (0.01, 0, 0), 1, 1),
        # a dense surface and 2 returns of a far-away later pass: only the sparse copy is flagged
        (c(2), 20, 0.0, (0, 0, 0), (0, 0, 0), 1, 1), (c(2), 2, 100.0, (0.5, 0, 0), (0.5, 0, 0), 1, 3),
        # a real doubling (both copies dense): both flagged
        (c(3), 10, 0.0, (0, 0, 0), (0, 0, 0), 1, 3), (c(3), 10, 100.0, (0.5, 0, 0), (0.5, 0, 0), 1, 3),
    ]
    xs, es, ds, ts, gs, want = [], [], [], [], [], []
    for centre, n, t, e, d, g, lab in parts:
        xs.append(_cluster(centre, n, rng))
        es.append(np.tile(e, (n, 1)).astype(float))
        ds.append(np.tile(d, (n, 1)).astype(float))
        ts.append(t + rng.uniform(0, 0.5, size=n))
        gs.append(np.full(n, g))
        want.append(np.full(n, lab))
    got = truth_labels(np.concatenate(xs), np.concatenate(es), np.concatenate(ts), radius_m=0.5,
                       offset_m=0.06, local_time_s=30.0, min_fraction=0.3,
                       groups=np.concatenate(gs), drift_xyz=np.concatenate(ds))
    np.testing.assert_array_equal(got, np.concatenate(want))


def test_truth_rule_is_judged_in_the_true_frame():
    # two copies of one wall, 1.5 m apart in the map, are one wall seen twice: both suspicious
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 2.0, size=(400, 3)) * np.array([1, 0, 1])
    e = np.zeros_like(x)
    e[200:, 1] = 1.5
    t = np.where(np.arange(400) < 200, 0.0, 120.0)
    lab = truth_labels(x, e, t, radius_m=0.5, offset_m=0.06, local_time_s=30.0)
    assert np.all(lab == 3)


def test_truth_rule_bad_input():
    with pytest.raises(ConfigError, match="equal lengths"):
        truth_labels(np.zeros((3, 3)), np.zeros((2, 3)), np.zeros(3), radius_m=1, offset_m=1,
                     local_time_s=1)
    with pytest.raises(ConfigError, match="radius_m"):
        truth_labels(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3), radius_m=0, offset_m=1,
                     local_time_s=1)


# --------------------------------------------------------------------------------- config errors
@pytest.mark.parametrize(
    "kwargs, match",
    [({"noise_sigma_m": -0.01}, "noise_sigma_m"), ({"n_points": 10}, "n_points"),
     ({"blocks_x": 0}, "blocks_x"), ({"fov_deg": (10.0, -10.0)}, "fov_deg"),
     ({"min_range_m": 80.0}, "min_range_m"), ({"drift_start_fraction": 1.0}, "drift_start_fraction"),
     ({"local_rotation_deg": (3.0, 1.0)}, "local_rotation_deg")],
)
def test_bad_config_raises_config_error(kwargs, match):
    with pytest.raises(ConfigError, match=match) as info:
        SynthConfig(**kwargs)
    assert isinstance(info.value, ValueError) and isinstance(info.value, MapQualityError)


def test_bad_preset_and_seed():
    with pytest.raises(ConfigError, match="preset must be one of small, paper, large, aerial, found .huge."):
        synthesize(preset="huge")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="seed"):
        synthesize(config=TINY, seed=-1)
    with pytest.raises(ConfigError, match="n_points"):
        synthesize(preset="small", n_points=5)


def test_truth_radius_default_scales_with_noise_and_spacing():
    assert SynthConfig(noise_sigma_m=0.02).truth_radius_eff_m(0.05) == pytest.approx(0.3)
    assert SynthConfig(noise_sigma_m=0.1).truth_radius_eff_m(0.05) == pytest.approx(0.5)
    assert SynthConfig().truth_radius_eff_m(0.2) == pytest.approx(0.8)
    assert SynthConfig(truth_radius_m=0.7).truth_radius_eff_m(0.2) == 0.7
    assert SynthConfig(noise_sigma_m=0.03).truth_offset_eff_m == pytest.approx(0.09)


# ------------------------------------------------------------------------------------- presets
def _shares(m) -> np.ndarray:
    return np.bincount(m.fields["label"], minlength=4)[1:] / m.n_points


def test_small_preset_has_all_three_classes_plausible_majority():
    m = synthesize(preset="small", seed=7, n_points=40_000)
    s = _shares(m)
    assert s[0] > 0.5 and s[1] > 0.03 and s[2] > 0.03, s
    assert m.metadata["preset"] == "small"


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["paper", "large"])
def test_big_presets_have_all_three_classes(preset):
    m = synthesize(preset=preset, seed=7, n_points=120_000)
    s = _shares(m)
    assert s[0] > 0.5 and s[1] > 0.02 and s[2] > 0.02, s
    assert preset_config(preset).n_points >= 1_000_000


def test_voxel_pick_keeps_one_point_per_occupied_voxel():
    from mapquality.synth.generate import voxel_pick

    rng = np.random.default_rng(0)
    centres = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), [0.0]), -1).reshape(-1, 3)
    pts = np.repeat(centres, 7, axis=0) + rng.uniform(-0.05, 0.05, size=(700, 3))
    idx = voxel_pick(pts, 100, np.random.default_rng(1))
    assert idx.shape == (100,) and np.all(np.diff(idx) > 0)
    np.testing.assert_array_equal(np.unique(np.round(pts[idx, :2]), axis=0), centres[:, :2][
        np.lexsort((centres[:, 1], centres[:, 0]))])
    assert voxel_pick(pts[:50], 100, rng).shape == (50,)  # fewer points than the budget: all


# ------------------------------------------------------------------------------------- airborne
#: A small airborne survey of one block: no drift in the lines, one line raised 0.5 m.
AERIAL = replace(preset_config("aerial"), blocks_x=1, blocks_y=1, n_points=20_000, n_cars=1,
                 trees_per_block=1, n_local_errors=0, line_offset_m=(0.0, 0.0, 0.0), line_yaw_deg=0.0,
                 surface_roughness_m=(0.0, 0.0))


def test_flight_lines_overlap_as_planned():
    """Over a 100 m square from 100 m up with a +-30 deg swath (115.5 m wide) and half overlap,
    the lines are 57.7 m apart: three along x, flown back and forth, then three cross lines along
    y, each run in and out by half a swath."""
    from mapquality.synth.aerial import flight_lines

    cfg = replace(AERIAL, altitude_m=100.0, swath_deg=30.0, line_overlap=0.5, passes=2)
    lines = flight_lines(cfg, np.array([0.0, 0.0]), np.array([100.0, 100.0]))
    w = 200.0 * np.tan(np.radians(30.0))
    run_in, gap = 0.5 * w, 0.5 * w
    assert len(lines) == 6
    ends = np.array([[*s, *e] for s, e in lines])
    np.testing.assert_allclose(ends[:3, 1], [50 - gap, 50, 50 + gap])  # along x at these y
    np.testing.assert_allclose(ends[0, [0, 2]], [-run_in, 100 + run_in])
    np.testing.assert_allclose(ends[1, [0, 2]], [100 + run_in, -run_in])  # back the other way
    np.testing.assert_allclose(ends[3:, 0], [50 - gap, 50, 50 + gap])  # the cross lines along y
    assert len(flight_lines(replace(cfg, passes=1), np.zeros(2), np.full(2, 100.0))) == 3


def test_aerial_survey_lines_a_raised_line_and_its_truth():
    """Points come only from the flight lines (minutes apart); a line raised 0.5 m is a rigid
    copy of the truth 0.5 m up and, where it overlaps the other lines, a missed loop closure; the
    lines without error agree with the truth exactly."""
    cfg = replace(AERIAL, line_offset_m=(0.0, 0.0, 1.0), line_error_share=1.0)
    run = simulate(cfg, seed=3)
    lines = run.errors.info["lines"]
    t = run.returns.times_s
    win = np.array([[ln["t0_s"], ln["t1_s"]] for ln in lines])
    on_line = np.zeros(t.shape[0], dtype=int) - 1
    for k, (a, b) in enumerate(win):
        on_line[(t >= a - 0.01) & (t <= b + 0.01)] = k
    assert (on_line >= 0).all()  # nothing is cast during the turns
    assert np.all(np.diff(win[:, 0]) > cfg.turn_s)  # lines a minute or more apart
    assert lines[0]["offset_m"] == [0.0, 0.0, 0.0]
    d = run.map_xyz - run.returns.xyz
    for k, ln in enumerate(lines):
        m = on_line == k
        np.testing.assert_allclose(d[m], np.broadcast_to(ln["offset_m"], d[m].shape), atol=2e-3)
    labels = run.labels
    moved = np.array([abs(ln["offset_m"][2]) > 0.2 for ln in lines])[on_line]
    assert (labels == 3).any() and not (labels == 2).any()
    assert labels[moved].mean() > 1.5  # mostly flagged, as loop closures (lines minutes apart)


def test_aerial_preset_and_bad_settings():
    m = synthesize(config=replace(AERIAL, line_offset_m=(0.05, 0.05, 0.08)), seed=1)
    assert m.metadata["flight"]["lines"] and m.metadata["config"]["platform"] == "aerial"
    assert np.ptp(m.points_xyz[:, 2]) < 30.0  # the town, not the aircraft
    for kwargs, match in (({"platform": "boat"}, "platform"), ({"line_overlap": 0.95}, "line_overlap"),
                          ({"swath_deg": 80.0}, "swath_deg"), ({"passes": 3}, "passes"),
                          ({"surface_roughness_m": (0.1, 0.0)}, "surface_roughness_m")):
        with pytest.raises(ConfigError, match=match):
            SynthConfig(**kwargs)
