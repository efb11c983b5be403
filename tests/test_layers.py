"""Second-layer evidence on hand-built geometry."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import sample_plane

from mapquality.layers import second_layer_stats
from mapquality.patches import build_patches

X, Y, Z = np.eye(3)


def _stats(parts, times=None, sigma=0.005, **kwargs):
    pts = np.concatenate([p for p, _ in parts])
    assign = np.concatenate([np.full(len(p), a) for p, a in parts])
    t = None if times is None else np.concatenate([np.full(len(p), tt, float) for (p, _), tt in zip(parts, times)])
    patches = build_patches(pts, assign, t)
    return second_layer_stats(patches, pts, t, sigma_m=sigma, **kwargs), patches


def _merged_passes(a, b):
    """Two passes over one wall, built at 10 s and 200 s, merged by region growing into one patch:
    (points, times, patches)."""
    pts = np.concatenate([a, b])
    t = np.concatenate([np.full(len(a), 10.0), np.full(len(b), 200.0)])
    return pts, t, build_patches(pts, np.zeros(len(pts), dtype=np.int64), t)


def test_doubled_wall_is_seen_from_both_copies(rng):
    wall = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    copy = sample_plane(rng, [0, 0.3, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    s, _ = _stats([(wall, 0), (copy, 1)], times=[10.0, 130.0])
    assert s.doubled_share[0] > 0.95 and s.doubled_share[1] > 0.95
    assert np.allclose(s.doubled_offset_m, 0.3, atol=0.02)
    assert np.allclose(s.doubled_gap_s, 120.0)


def test_copy_in_no_patch_counts_too(rng):
    wall = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    copy = sample_plane(rng, [0, -0.5, 0], X, Z, 2, 3, spacing=0.05, sigma=0.003)  # half the wall
    s, _ = _stats([(wall, 0), (copy, -1)])
    assert 0.4 < s.doubled_share[0] < 0.6


def test_corner_recessed_door_and_far_wall_are_not_copies(rng):
    wall_a = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    wall_b = sample_plane(rng, [0, 0, 0], Y, Z, 4, 3, spacing=0.05, sigma=0.003)  # L corner
    s, _ = _stats([(wall_a, 0), (wall_b, 1)])
    assert s.doubled_share.max() == 0.0
    # a facade with a door-sized hole, the door recessed 0.2 m behind it
    facade = sample_plane(rng, [0, 0, 0], X, Z, 5, 3, spacing=0.05, sigma=0.003)
    hole = (facade[:, 0] > 2.0) & (facade[:, 0] < 3.0) & (facade[:, 2] < 2.2)
    door = sample_plane(rng, [2.05, 0.2, 0], X, Z, 0.9, 2.15, spacing=0.05, sigma=0.003)
    s, _ = _stats([(facade[~hole], 0), (door, 1)])
    # only the door's rim cells (0.25 m, straddling the frame) touch the facade's occupancy
    assert s.doubled_share[0] < 0.05 and s.doubled_share[1] < 0.15
    # a parallel wall 4 m away is another wall, not a copy
    far = sample_plane(rng, [0, 4.0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    s, _ = _stats([(wall_a, 0), (far, 1)])
    assert s.doubled_share.max() == 0.0


def _one_point_per_cell(rng, n_cells_u, n_cells_v, offset, cell=0.25, keep=1.0):
    """A sparse copy of a wall (plane y = 0, x in [0, 4], z in [0, 3]): one point in each
    0.25 m occupancy cell (those of a share ``keep``), ``offset`` in front of it."""
    u, v = np.meshgrid(np.arange(n_cells_u), np.arange(n_cells_v), indexing="ij")
    uv = (np.c_[u.ravel(), v.ravel()] + rng.uniform(0.2, 0.8, (u.size, 2))) * cell
    uv = uv[rng.random(len(uv)) < keep]
    return np.c_[uv[:, 0], np.full(len(uv), offset) + rng.normal(0, 0.003, len(uv)), uv[:, 1]]


def test_a_sparse_copy_is_a_layer_over_the_patch(rng):
    """A copy with one point per cell (an airborne flight line, a failed match's ghost) is a layer
    across the patch's cells, though no cell holds min_points of it; a few such points over a
    small part of the patch are not, and neither is one point per cell at random offsets."""
    wall = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    ghost = _one_point_per_cell(rng, 16, 12, 0.3)
    s, _ = _stats([(wall, 0), (ghost, -1)], times=[10.0, 130.0])
    assert s.doubled_share[0] > 0.95 and abs(s.doubled_offset_m[0] - 0.3) < 0.02
    cells_only, _ = _stats([(wall, 0), (ghost, -1)], times=[10.0, 130.0], sparse_layers=False)
    assert cells_only.doubled_share[0] == 0.0 and cells_only.loose_share[0] > 0.95
    few = _one_point_per_cell(rng, 16, 12, 0.3, keep=0.1)  # ~10% of the cells, under the 20% needed
    s, _ = _stats([(wall, 0), (few, -1)], times=[10.0, 130.0])
    assert s.doubled_share[0] == 0.0 and s.loose_share[0] > 0.05
    scattered = ghost.copy()
    scattered[:, 1] = rng.uniform(0.05, 2.0, len(ghost))
    s, _ = _stats([(wall, 0), (scattered, -1)], times=[10.0, 130.0])
    assert s.doubled_share[0] < 0.05 and s.loose_share[0] > 0.95


def test_scattered_clutter_is_not_a_layer(rng):
    wall = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    bush = rng.uniform([0, 0.1, 0], [4, 1.5, 3], size=(1500, 3))  # sparse foliage in front
    s, _ = _stats([(wall, 0), (bush, -1)])
    assert s.doubled_share[0] < 0.1


def test_structure_seen_at_the_same_instant_is_not_a_copy(rng):
    """A surface 0.3 m behind a wall, built in the same sweep, is structure (one pose, no
    disagreement); the same geometry built one revolution (0.1 s) or 5 s later is a copy."""
    wall = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    behind = sample_plane(rng, [0, 0.3, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    same, _ = _stats([(wall, 0), (behind, 1)], times=[10.0, 10.02])
    assert same.doubled_share.max() == 0.0 and same.loose_share.max() == 0.0
    next_scan, _ = _stats([(wall, 0), (behind, 1)], times=[10.0, 10.1])
    assert next_scan.doubled_share.min() > 0.95
    assert np.allclose(next_scan.doubled_gap_s, 0.1)
    later, _ = _stats([(wall, 0), (behind, 1)], times=[10.0, 15.0])
    assert later.doubled_share.min() > 0.95
    assert np.allclose(later.doubled_gap_s, 5.0) and np.allclose(later.doubled_gap_median_s, 5.0)


def test_shares_count_points_not_cells(rng):
    """A copy over the dense half of a wall whose other half is sparse: the share is the share of
    the wall's points that have a copy, not of its cells."""
    dense = sample_plane(rng, [0, 0, 0], X, Z, 2, 3, spacing=0.025, sigma=0.002)   # 4x the points
    sparse = sample_plane(rng, [2.0, 0, 0], X, Z, 2, 3, spacing=0.05, sigma=0.002)
    copy = sample_plane(rng, [0, 0.4, 0], X, Z, 2, 3, spacing=0.05, sigma=0.002)
    wall = np.concatenate([dense, sparse])
    s, _ = _stats([(wall, 0), (copy, 1)], times=[10.0, 100.0])
    assert abs(s.doubled_share[0] - len(dense) / len(wall)) < 0.03   # ~0.8, where cells give ~0.5


def test_same_instant_sigma_ignores_pose_errors(rng):
    """Two passes over a wall, 5 cm apart (a pose error) and merged into one patch: the spatial
    spread is ~2.5 cm, the noise of each pass (1 cm) is what the same-instant estimate returns."""
    from mapquality.layers import same_instant_sigma

    a = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.01)
    b = sample_plane(rng, [0, 0.05, 0], X, Z, 4, 3, spacing=0.05, sigma=0.01)
    pts = np.concatenate([a, b])
    t = np.concatenate([np.linspace(0, 0.4, len(a)), 100 + np.linspace(0, 0.4, len(b))])
    patches = build_patches(pts, np.zeros(len(pts), dtype=np.int64), t)
    assert np.sqrt(patches.mse[0]) > 0.02
    s = same_instant_sigma(patches, pts, t)
    assert s is not None and abs(s - 0.01) < 0.0015
    assert same_instant_sigma(patches, pts, None) is None


def test_copy_merged_into_the_patch_is_seen(rng):
    """Two passes 8 cm apart, merged by region growing into one thick patch: the copy inside the
    patch is second-layer evidence; a single pass with the same points is not."""
    a = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.005)
    b = sample_plane(rng, [0, 0.08, 0], X, Z, 4, 3, spacing=0.05, sigma=0.005)
    pts, t, patches = _merged_passes(a, b)
    s = second_layer_stats(patches, pts, t, sigma_m=0.005)
    assert s.doubled_share[0] > 0.9 and abs(s.doubled_offset_m[0] - 0.08) < 0.01
    assert np.allclose(s.doubled_gap_s, 190.0)
    one = build_patches(a, np.zeros(len(a), dtype=np.int64), t[: len(a)])
    assert second_layer_stats(one, a, t[: len(a)], sigma_m=0.005).doubled_share[0] == 0.0


def test_slot_evidence_exact_on_a_tiny_case():
    """Slot scores are the share of a second's points that are second-layer points; a patch's
    own score is its points' mean, its copy score the top score of the points found in its cells
    (point-weighted over cells); the burst subtracts the running median."""
    from mapquality.layers import slot_evidence

    t = np.array([0.5] * 4 + [1.5] * 4 + [2.5] * 2)
    off = np.array([0, 0, 0, 0, 1, 1, 1, 0, 0, 0], dtype=bool)  # slot scores 0, 0.75, 0
    own = np.arange(8)
    own_patch = np.repeat([0, 1], 4)
    counts = np.array([4, 4])
    # point 5 (slot 1) lies on patch 0's only cell; patch 1's cell has no second-layer point
    out = slot_evidence(t, off, own, own_patch, counts, np.array([5]), np.array([0]),
                        np.array([0, 1]), np.array([4, 4]), burst_slots=3)
    slot_own, slot_copy, burst_own, burst_copy = out
    assert np.allclose(slot_own, [0.0, 0.75]) and np.allclose(slot_copy, [0.75, 0.0])
    # running median over 3 slots is 0 everywhere, so the bursts equal the scores here
    assert np.allclose(burst_own, [0.0, 0.75]) and np.allclose(burst_copy, [0.75, 0.0])


def test_ghost_seconds_score_high_and_reach_the_wall(rng):
    """A wall built over 20 s and a ghost of it, 0.3 m off, built in 2 of those seconds (a failed
    scan match): the ghost's seconds score high, the wall sees a copy from them, a wall alone
    does not."""
    wall = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    ghost = sample_plane(rng, [0, 0.3, 0], X, Z, 4, 3, spacing=0.1, sigma=0.003)
    t_wall = rng.uniform(0, 18, len(wall))
    t_wall[t_wall >= 8] += 2.0  # in seconds 8-10 everything the sensor saw is displaced: the ghost
    t_ghost = rng.uniform(8, 10, len(ghost))
    pts = np.concatenate([wall, ghost])
    t = np.concatenate([t_wall, t_ghost])
    assign = np.concatenate([np.zeros(len(wall), int), np.full(len(ghost), -1)])
    patches = build_patches(pts, assign, t)
    s = second_layer_stats(patches, pts, t, sigma_m=0.005)
    assert s.slot_copy[0] > 0.4 and s.burst_copy[0] > 0.3
    alone = build_patches(wall, np.zeros(len(wall), int), t_wall)
    s0 = second_layer_stats(alone, wall, t_wall, sigma_m=0.005)
    assert s0.slot_copy[0] == 0.0 and s0.slot_own[0] == 0.0
    none = second_layer_stats(alone, wall, None, sigma_m=0.005)
    assert none.slot_own is None


def test_slot_evidence_bounds_its_slots():
    """A time field spanning centuries (not a clock) must not allocate a slot per second."""
    import tracemalloc

    from mapquality.layers import slot_evidence

    t = np.array([0.0, 1e10, 2e10, 3e10])
    off = np.array([0, 1, 0, 0], dtype=bool)
    tracemalloc.start()
    try:
        out = slot_evidence(t, off, np.arange(4), np.zeros(4, int), np.array([4]), np.zeros(0, int),
                            np.zeros(0, int), np.array([0]), np.array([4]))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert np.allclose(out[0], [0.25])
    assert peak < 200e6  # one slot per second would need 3e10 slots (hundreds of GB)


def test_plane_coords_are_the_points_in_their_patch_frame_and_cached_per_points_array():
    import pickle

    # patch 0: four points of the plane z = 1 (a square of side 2 centred on (1, 1)), one of them
    # 0.1 above it; patch 1: a vertical square x = 5. Points listed out of patch order.
    pts = np.array([
        [0.0, 0.0, 1.0], [5.0, 0.0, 0.0], [2.0, 0.0, 1.0], [5.0, 2.0, 0.0],
        [2.0, 2.0, 1.0], [5.0, 0.0, 2.0], [0.0, 2.0, 1.0], [5.0, 2.0, 2.0], [1.0, 1.0, 1.1],
    ])
    assign = np.array([0, 1, 0, 1, 0, 1, 0, 1, 0])
    ps = build_patches(pts, assign, hulls=False)
    r, u, v = ps.plane_coords(pts)
    # brute force: each listed point minus its patch's centroid, on the patch's normal and axes
    pid = ps.patch_of_points()
    rel = pts[ps.order] - ps.centroids[pid]
    assert np.allclose(r, np.einsum("ij,ij->i", rel, ps.normals[pid]), atol=1e-12)
    assert np.allclose(u, np.einsum("ij,ij->i", rel, ps.basis_uv[pid, 0]), atol=1e-12)
    assert np.allclose(v, np.einsum("ij,ij->i", rel, ps.basis_uv[pid, 1]), atol=1e-12)
    # the in-plane distances are the true ones: |r| is 0.08 for the raised point (0.1 above the
    # plane fitted to 5 points, 0.02 above z = 1), 0.02 for the other four of patch 0
    first = ps.order[: ps.starts[1]]
    assert np.allclose(np.abs(r[: ps.starts[1]]), np.where(first == 8, 0.08, 0.02), atol=1e-9)
    assert np.allclose(np.abs(r[ps.starts[1]:]), 0.0, atol=1e-12)
    assert np.allclose(np.hypot(u, v)[ps.starts[1]:], np.sqrt(2.0))
    # the same array again: the cached arrays; another array (moved points): computed afresh
    assert ps.plane_coords(pts)[0] is r
    moved = pts + np.array([0.0, 0.0, 0.5])
    r2 = ps.plane_coords(moved)[0]
    assert r2 is not r and not np.allclose(r2[: ps.starts[1]], r[: ps.starts[1]])
    # a pickled copy does not carry the cache
    assert pickle.loads(pickle.dumps(ps))._coords is None


def test_feature_sigma_is_floored_unless_given(rng):
    """The features judge offsets by the same-instant noise, never below sigma_floor_m (a quiet
    filtered scan's 3 mm would make registration residuals look like copies); a sigma the user
    gave is used as given."""
    from mapquality.config import PipelineConfig
    from mapquality.pipeline import _feature_sigma

    pts = sample_plane(rng, [0, 0, 0], X, Z, 8, 3, spacing=0.05, sigma=0.003)
    t = np.linspace(0, 0.4, len(pts))
    patches = build_patches(pts, np.zeros(len(pts), dtype=np.int64), t)
    cfg = PipelineConfig()
    from mapquality.layers import same_instant_sigma

    assert abs(same_instant_sigma(patches, pts, t) - 0.003) < 0.0005  # the scan's own noise
    assert _feature_sigma(patches, pts, t, cfg) == cfg.segmentation.sigma_floor_m
    assert _feature_sigma(patches, pts, t, cfg.with_sigma(0.004)) == 0.004


def test_the_burst_median_leaves_out_seconds_without_points():
    """Where every second has points the running median is scipy's median filter; seconds without
    points (the gaps between an airborne survey's flight lines) are not zeros to stand out from:
    a line flown alone in its minute is no burst."""
    from scipy.ndimage import median_filter

    from mapquality.layers import _occupied_running_median

    rng = np.random.default_rng(4)
    score = rng.random(200)
    full = np.ones(200, dtype=bool)
    np.testing.assert_allclose(_occupied_running_median(score, full, 61),
                               median_filter(score, size=61, mode="nearest"))
    # four one-second lines a minute or more apart; the second is bad (score 0.9)
    s = np.zeros(300)
    occ = np.zeros(300, dtype=bool)
    occ[[10, 90, 170, 260]] = True
    s[[10, 90, 170, 260]] = [0.02, 0.9, 0.01, 0.03]
    med = _occupied_running_median(s, occ, 61)
    np.testing.assert_allclose((s - med)[occ], 0.0)
    # two lines 20 s apart: the bad one stands out from the other by half their difference
    occ2 = np.zeros(100, dtype=bool)
    occ2[[30, 50]] = True
    s2 = np.where(occ2, 0.0, 0.0)
    s2[50] = 0.8
    assert (s2 - _occupied_running_median(s2, occ2, 61))[50] == pytest.approx(0.4)


def test_a_recording_of_a_few_frames_is_counted_in_slots_finer_than_a_frame(rng):
    """Three 10 Hz frames (0.3 s): a wall seen by the first and the last, a copy of it 0.3 m off
    built by the middle one (a frame registered wrong). Counted in 30 ms slots the wall is seen
    in two and the copy in one: the copy is the odd one out. In 1 s slots all of it would be one
    slot and neither would be."""
    from mapquality.layers import count_slot_s, distinct_slots

    assert count_slot_s(np.array([5.0, 5.3])) == pytest.approx(0.03)
    assert count_slot_s(np.array([0.0, 10.0])) == 1.0 and count_slot_s(np.array([0.0, 340.0])) == 1.0
    assert count_slot_s(np.array([1.0, 1.0])) == 1e-3 and count_slot_s(None) == 1.0
    wall = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    copy = sample_plane(rng, [0, 0.3, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    far = sample_plane(rng, [50, 0, 0], X, Z, 2, 2, spacing=0.1, sigma=0.003)  # the rest of the frames
    pts = np.concatenate([wall, copy, far])
    assign = np.r_[np.zeros(len(wall), int), np.ones(len(copy), int), np.full(len(far), 2)]
    # frames 0.1 s long; each sweeps past the wall within a fraction of a millisecond
    first = rng.random(len(wall)) < 0.5
    t = np.r_[np.where(first, 0.045, 0.245) + rng.uniform(0.0, 3e-4, len(wall)),
              0.145 + rng.uniform(0.0, 3e-4, len(copy)), np.linspace(0.0, 0.3, len(far))]
    patches = build_patches(pts, assign, t)
    s = second_layer_stats(patches, pts, t, sigma_m=0.005)
    assert s.doubled_share[:2].min() > 0.95
    assert s.confirmed_share[0] > 0.9 and s.odd_share[1] > 0.9
    assert s.odd_share[0] < 0.05 and s.confirmed_share[1] < 0.05
    # the same counted in 1 s slots: one slot each, neither side
    cells = np.arange(4) % 2
    assert distinct_slots(cells, np.array([0.0, 0.1, 0.2, 0.25]), 2, slot_s=1.0).tolist() == [1, 1]
    assert distinct_slots(cells, np.array([0.0, 0.1, 0.2, 0.25]), 2, slot_s=0.03).tolist() == [2, 2]


def test_the_copy_more_of_the_recording_agrees_on_is_confirmed_and_the_other_is_the_odd_one(rng):
    """A wall built over ten seconds and a copy of it, 0.3 m off, built in two: where they overlap,
    the wall is confirmed and the copy the odd one out; without time neither is said."""
    wall = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    copy = sample_plane(rng, [0, 0.3, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    pts = np.concatenate([wall, copy])
    assign = np.r_[np.zeros(len(wall), int), np.ones(len(copy), int)]
    t = np.r_[rng.uniform(0.0, 10.0, len(wall)), rng.uniform(100.0, 102.0, len(copy))]
    patches = build_patches(pts, assign, t)
    s = second_layer_stats(patches, pts, t, sigma_m=0.005)
    assert s.doubled_share.min() > 0.95
    assert s.confirmed_share[0] > 0.95 and s.odd_share[0] == 0.0
    assert s.odd_share[1] > 0.95 and s.confirmed_share[1] == 0.0
    untimed = second_layer_stats(patches, pts, None, sigma_m=0.005)
    assert untimed.odd_share is None and untimed.confirmed_share is None


def test_distinct_slots_counts_the_seconds_of_each_cell_exactly():
    from mapquality.layers import distinct_slots

    cell = np.array([0, 0, 0, 2, 2, 2, 2])
    t = np.array([0.1, 0.9, 1.5, 3.0, 3.2, 7.9, 9.0])  # cell 0: seconds 0, 1; cell 2: 3, 7, 9
    assert distinct_slots(cell, t, 4).tolist() == [2, 0, 3, 0]
    assert distinct_slots(cell, t, 4, slot_s=5.0).tolist() == [1, 0, 2, 0]
    assert distinct_slots(np.zeros(0, int), np.zeros(0), 3).tolist() == [0, 0, 0]


def test_the_copy_from_another_pass_says_when_it_was_built(rng):
    """A wall built over 0-10 s and its copy 0.3 m off built at 100-102 s: each names when the
    other was built (the median time of the other's points over it); a copy built 5 s later is
    the same pass (under REVISIT_GAP_S) and names none; without time there is nothing."""
    from mapquality.layers import REVISIT_GAP_S

    wall = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    copy = sample_plane(rng, [0, 0.3, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    pts = np.concatenate([wall, copy])
    assign = np.r_[np.zeros(len(wall), int), np.ones(len(copy), int)]
    t = np.r_[rng.uniform(0.0, 10.0, len(wall)), rng.uniform(100.0, 102.0, len(copy))]
    s = second_layer_stats(build_patches(pts, assign, t), pts, t, sigma_m=0.005)
    assert s.revisited_time_s[0] == pytest.approx(101.0, abs=0.1)
    assert s.revisited_time_s[1] == pytest.approx(5.0, abs=0.5)
    assert REVISIT_GAP_S == 30.0
    t_near = np.r_[t[: len(wall)], rng.uniform(12.0, 14.0, len(copy))]
    near = second_layer_stats(build_patches(pts, assign, t_near), pts, t_near, sigma_m=0.005)
    assert np.isnan(near.revisited_time_s).all()
    assert second_layer_stats(build_patches(pts, assign, None), pts, None, sigma_m=0.005).revisited_time_s is None


def test_the_copy_of_a_patch_is_the_points_of_its_second_layer(rng):
    """A wall with a copy 30 cm behind half of it (in no patch) and a perpendicular wall beyond
    its end: the wall's copy is exactly the copy's points, the other wall has none; a sparser
    pass merged into one thick patch with a denser one is that patch's copy, exactly."""
    wall = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    copy = sample_plane(rng, [0, 0.3, 0], X, Z, 2, 3, spacing=0.05, sigma=0.003)
    side = sample_plane(rng, [5.0, 0.05, 0], Y, Z, 2, 3, spacing=0.05, sigma=0.003)
    s, _ = _stats([(wall, 0), (copy, -1), (side, 1)], times=[10.0, 130.0, 10.0])
    np.testing.assert_array_equal(s.copy_of(0), np.arange(len(wall), len(wall) + len(copy)))
    assert s.copy_of(1).size == 0 and s.copy_of(1).dtype == np.int64
    a = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    b = sample_plane(rng, [0, 0.08, 0], X, Z, 4, 3, spacing=0.07, sigma=0.003)
    pts, t, patches = _merged_passes(a, b)
    merged = second_layer_stats(patches, pts, t, sigma_m=0.003)
    np.testing.assert_array_equal(merged.copy_of(0), np.arange(len(a), len(pts)))


def test_the_time_gaps_do_not_depend_on_the_clocks_origin(rng):
    """Two passes merged into one patch, 7 cm apart and as dense as each other, so that every
    cell's densest level lies between them and no point is on it: the time gap to the copy is
    still measured from the cell's own points (its mean time), not from 0 on the map's clock --
    the same gaps with the clock moved to a ROS epoch (1.7e9 s), and within the recording."""
    a = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.001)
    b = a + [0.0, 0.07, 0.0]
    pts, t, patches = _merged_passes(a, b)
    here = second_layer_stats(patches, pts, t, sigma_m=0.005)
    ros = second_layer_stats(patches, pts, t + 1.7e9, sigma_m=0.005)
    assert here.doubled_share[0] > 0.9
    for name in ("doubled_gap_s", "doubled_gap_median_s"):
        np.testing.assert_allclose(getattr(ros, name), getattr(here, name), atol=1e-5)
        assert 0.0 <= getattr(here, name)[0] <= 190.0
    # the patch holds both copies and neither is its own layer: it is neither the odd one out
    # nor confirmed there (an empty own layer counted as built in no second made it "odd")
    assert here.odd_share[0] == 0.0 and here.confirmed_share[0] == 0.0
