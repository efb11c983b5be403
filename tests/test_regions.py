"""Where the flagged data is (mapquality.regions): flagged points grouped by touching cells."""

from __future__ import annotations

import numpy as np

from mapquality.regions import describe, error_regions


def _scene():
    """Patch 0: local-error points along x from 0.1 to 2.9 m (cells 0-2), built 0-2 s and 60-62 s;
    patch 1: local-error points in the cell diagonally next to it (3.5, 1.5, 1.5: cells touch at
    a corner), built at 30 s; patch 2: plausible points between; patch 3: local-error points at
    x = 6.5 (a whole empty cell from the rest), built at 90 s, with one flagged point in no patch;
    patch 4: loop-closure points in patch 0's cells (another cause: another region), at 200 s."""
    a = np.c_[np.linspace(0.1, 2.9, 20), np.full(20, 0.5), np.full(20, 0.5)]
    b = np.full((5, 3), [3.5, 1.5, 1.5])
    c = np.c_[np.linspace(0.1, 2.9, 10), np.full(10, 5.0), np.zeros(10)]
    d = np.full((4, 3), [6.5, 0.5, 0.5])
    e = np.array([[6.6, 0.6, 0.6]])
    f = np.full((3, 3), [1.5, 0.6, 0.6])
    xyz = np.vstack([a, b, c, d, e, f])
    pred = np.r_[np.full(20, 2), np.full(5, 2), np.full(10, 1), np.full(4, 2), 2, np.full(3, 3)]
    patch = np.r_[np.zeros(20), np.ones(5), np.full(10, 2), np.full(4, 3), -1, np.full(3, 4)].astype(np.int64)
    times = np.r_[np.linspace(0, 2, 10), np.linspace(60, 62, 10), np.full(5, 30.0), np.full(10, 5.0), np.full(5, 90.0),
                  np.full(3, 200.0)]
    return xyz, pred, patch, times


def test_touching_cells_are_one_region_and_an_empty_cell_parts_them():
    xyz, pred, patch, times = _scene()
    p_susp = np.array([0.9, 0.6, 0.1, 0.8, 0.5])
    offset = np.array([0.3, 0.1, np.nan, 0.1, 0.2])
    rows, region = error_regions(xyz, pred, patch=patch, p_suspicious=p_susp, copy_offset_m=offset, times_s=times,
                                 to_world=lambda x: x + [1000.0, 0.0, 0.0])
    assert len(rows) == 3
    first, second, third = rows
    # patches 0 and 1 (20 x 0.9 + 5 x 0.6 = 21), then patch 3 and the loose point (4 x 0.8 + 1 = 4.2),
    # then the loop closure in patch 0's cells (3 x 0.5)
    assert [r["score"] for r in rows] == [21.0, 4.2, 1.5]
    assert first["n_points"] == 25 and first["n_patches"] == 2 and first["label"] == 2
    assert first["local_share"] == 1.0 and first["loop_share"] == 0.0
    assert first["extent_m"] == [3.4, 1.0, 1.0]
    assert first["copy_offset_m"] == 0.3  # the median over its points' patches (20 at 0.3, 5 at 0.1)
    np.testing.assert_allclose(first["centroid"], xyz[:25].mean(axis=0) + [1000.0, 0, 0], atol=1e-4)
    assert first["built_from_start_s"] == [[0.0, 2.0], [30.0, 30.0], [60.0, 62.0]]
    assert second["n_points"] == 5 and second["n_patches"] == 1 and second["built_from_start_s"] == [[90.0, 90.0]]
    assert third["label"] == 3 and third["n_points"] == 3 and third["loop_share"] == 1.0
    np.testing.assert_array_equal(region, np.r_[np.zeros(25), np.full(10, -1), np.ones(5), np.full(3, 2)])
    assert describe(first) == ("region 1: local error, 25 points in 2 patches around (1001.9, 0.7, 0.7), 3.4 x 1 x 1 m; "
                               "copies 30 cm off (median); built 0.0-2.0 s and 30.0-30.0 s and 60.0-62.0 s from the start")
    assert describe(second).startswith("region 2: local error, 5 points in 1 patch around")
    # the odd-one-out share of its flagged points: patch 0's 20 points odd, patch 1's 5 not
    odd = np.r_[np.ones(20, bool), np.zeros(5, bool), np.zeros(10, bool), np.ones(5, bool), np.zeros(3, bool)]
    with_odd, _ = error_regions(xyz, pred, patch=patch, p_suspicious=p_susp, odd=odd)
    assert [r["odd_share"] for r in with_odd] == [0.8, 1.0, 0.0]
    assert describe(with_odd[0]).endswith("3.4 x 1 x 1 m; 80% of it the odd one out")
    mixed = {**first, "label": 2, "local_share": 0.8, "loop_share": 0.2}
    assert describe(mixed).startswith("region 1: local error (80% of its points, 20% loop closure), 25 points")


def test_nothing_flagged_is_no_region_and_a_shift_of_the_map_changes_none():
    xyz, pred, patch, _ = _scene()
    rows, region = error_regions(xyz, np.ones_like(pred), patch=patch)
    assert rows == [] and (region == -1).all()
    base, _ = error_regions(xyz, pred, patch=patch)
    shifted, _ = error_regions(xyz + [123.4, -56.7, 8.9], pred, patch=patch)  # the cells' edges move
    assert [r["n_points"] for r in base] == [r["n_points"] for r in shifted] == [25, 5, 3]
    # without patches or probabilities every flagged point counts one; no time, no passes
    plain, _ = error_regions(xyz, pred)
    assert [r["score"] for r in plain] == [25.0, 5.0, 3.0] and "n_patches" not in plain[0]
    assert "built_from_start_s" not in plain[0]


def test_a_patch_is_in_one_region_that_of_most_of_its_points():
    # patch 0's 20 points in cells 0-2 and one more 9 m away: one place of 21 points, not a
    # second place of one point with no patch mostly in it (the inspector's Where selected nothing)
    a = np.c_[np.linspace(0.1, 2.9, 20), np.full(20, 0.5), np.full(20, 0.5)]
    xyz = np.vstack([a, [[12.0, 0.5, 0.5]]])
    rows, region = error_regions(xyz, np.full(21, 2), patch=np.zeros(21, dtype=np.int64))
    assert [r["n_points"] for r in rows] == [21]
    assert region.tolist() == [0] * 21
    # without patches, the lone point is a place of its own
    rows, _ = error_regions(xyz, np.full(21, 2))
    assert [r["n_points"] for r in rows] == [20, 1]
