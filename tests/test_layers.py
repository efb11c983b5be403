"""Second-layer evidence on hand-built geometry."""

from __future__ import annotations

import numpy as np

from conftest import sample_plane
from mapquality.layers import second_layer_stats
from mapquality.patches import build_patches

X, Y, Z = np.eye(3)


def _stats(parts, times=None, sigma=0.005):
    pts = np.concatenate([p for p, _ in parts])
    assign = np.concatenate([np.full(len(p), a) for p, a in parts])
    t = None if times is None else np.concatenate([np.full(len(p), tt, float) for (p, _), tt in zip(parts, times)])
    patches = build_patches(pts, assign, t)
    return second_layer_stats(patches, pts, t, sigma_m=sigma), patches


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


def test_scattered_clutter_is_not_a_layer(rng):
    wall = sample_plane(rng, [0, 0, 0], X, Z, 4, 3, spacing=0.05, sigma=0.003)
    bush = rng.uniform([0, 0.1, 0], [4, 1.5, 3], size=(1500, 3))  # sparse foliage in front
    s, _ = _stats([(wall, 0), (bush, -1)])
    assert s.doubled_share[0] < 0.1
