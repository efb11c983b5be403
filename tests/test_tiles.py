"""Classifying a map in parts (mapquality.tiles)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mapquality.errors import MapQualityError
from mapquality.tiles import TILE_MARGIN_M, classify_tiled, merge_notices, tile_runs

SAMPLE = Path(__file__).resolve().parents[1] / "sample_maps" / "town_small_seed1.ply"


@pytest.fixture(scope="module")
def small_map():
    from mapquality.io import read_map

    return read_map(SAMPLE)


def test_tile_runs_exact_on_a_line_of_points():
    """Points every metre along x: 5 m tiles with a 1.5 m margin. Each point is the core of
    exactly one tile; a run holds its tile and the points within the margin of it."""
    xy = np.c_[np.arange(11.0), np.zeros(11)]
    runs = list(tile_runs(xy, 5.0, 1.5))
    assert [ij for ij, _, _ in runs] == [(0, 0), (1, 0), (2, 0)]
    assert [r.tolist() for _, r, _ in runs] == [[0, 1, 2, 3, 4, 5, 6], [4, 5, 6, 7, 8, 9, 10], [9, 10]]
    assert [r[c].tolist() for _, r, c in runs] == [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9], [10]]
    # a margin wider than a tile reaches the tiles beyond the neighbours
    far = list(tile_runs(xy, 2.0, 4.5))
    assert far[0][1].tolist() == [0, 1, 2, 3, 4, 5, 6]
    # without a margin, every point is still in its own tile's run where the tile's edge rounds:
    # 23.2 / 2.9 floors to tile 7, whose edge 100000.1 + 8 * 2.9 is the point itself
    xy0 = np.array([[100000.0, 100000.1], [100000.0, 100023.3]])
    assert sum(int(c.sum()) for _, r, c in tile_runs(xy0, 2.9, 0.0)) == 2
    with pytest.raises(MapQualityError, match="size > 0 and a margin >= 0"):
        list(tile_runs(xy, 0.0, 1.0))


def test_one_tile_larger_than_the_map_is_the_whole_map(small_map):
    from mapquality.pipeline import MapQualityModel, classify_map, default_model_path, report

    model = MapQualityModel.load(default_model_path())
    whole, pred, pm = classify_map(small_map, model)
    out, rep = classify_tiled(small_map, model, 1000.0)
    for name in ("patch", "pred", "confidence"):
        np.testing.assert_array_equal(out.fields[name], whole.fields[name])
    full = report(pm, pred, model)
    assert rep["patches"] == full["patches"] and rep["time_windows"] == full["time_windows"]
    assert rep["scans"] == full["scans"] and rep["tiles"]["count"] == 1
    assert rep["regions"] == full["regions"] and len(full["regions"]) > 1  # from the per-point labels alike


def test_tiles_label_every_point_once_with_unique_patch_ids(small_map):
    from mapquality.pipeline import MapQualityModel, default_model_path

    model = MapQualityModel.load(default_model_path())
    out, rep = classify_tiled(small_map, model, 30.0, margin_m=TILE_MARGIN_M)
    patch, pred = out.fields["patch"], out.fields["pred"]
    assert rep["tiles"]["count"] > 1
    assert sum(t["core_points"] for t in rep["tiles"]["each"]) == small_map.n_points
    assert ((patch >= 0) == (pred > 0)).all()
    ids = {r["patch"] for r in rep["patches"]}
    assert ids == set(np.unique(patch[patch >= 0]).tolist())  # one row per patch holding points
    assert rep["n_patches"] == len(ids) == sum(int(v) for v in rep["patch_counts"].values())
    assert rep["point_counts"] == {str(c): int((pred == c).sum()) for c in (0, 1, 2, 3)}
    for r in rep["patches"][:50]:  # each row's label is its points' label
        assert set(np.unique(pred[patch == r["patch"]]).tolist()) == {r["pred"]}
    # each row's points and centroid are those of the points that carry its id in the output
    # (not of the patch in its tile's run, margin points of other tiles included)
    assert sum(r["n_points"] for r in rep["patches"]) == rep["points_in_patches"] == int((patch >= 0).sum())
    world = small_map.to_world(small_map.points_xyz)
    for r in rep["patches"]:
        mine = patch == r["patch"]
        assert r["n_points"] == int(mine.sum())
        np.testing.assert_allclose(r["centroid"], world[mine].mean(axis=0), rtol=0, atol=1e-4)


def test_the_command_line_classifies_in_tiles(tmp_path: Path):
    import json
    import subprocess
    import sys

    from mapquality import cli

    assert cli.build_parser().parse_args(["classify", "m.ply", "-o", "o.ply"]).tile_margin == TILE_MARGIN_M
    res = subprocess.run([sys.executable, "-m", "mapquality.cli", "classify", str(SAMPLE), "--tile", "40",
                          "-o", str(tmp_path / "t.ply"), "--report", str(tmp_path / "r.json")],
                         capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    rep = json.loads((tmp_path / "r.json").read_text())
    assert f"patches in {rep['tiles']['count']} tiles of 40 m" in res.stdout


def test_the_tiles_notices_are_said_once_each():
    per_tile = [["map has no time", "no patch in 88 points"], ["map has no time"],
                ["map has no time", "no patch in 57 points"]]
    assert merge_notices(per_tile) == [
        "map has no time", "no patch in 88 points (in 2 of the 3 tiles; the first one's figures)"]
    assert merge_notices([["a"], ["b"]]) == ["a (in 1 of the 2 tiles)", "b (in 1 of the 2 tiles)"]
    assert merge_notices([["a"]]) == ["a"]


def test_the_tile_to_fit_is_the_largest_whose_runs_fit():
    """A 1 km x 100 m strip of 200,000 points: with memory for all, no tiles; for fewer, the
    largest edge whose worst run (tile + 20 m margin) fits in 70% of it; none fits: the smallest."""
    from mapquality.tiles import tile_to_fit

    xy = np.c_[np.random.default_rng(0).uniform(0, 1000, 200_000), np.random.default_rng(1).uniform(0, 100, 200_000)]
    assert tile_to_fit(xy, 300, None) is None and tile_to_fit(xy, 300, 10**9) is None
    # a 200 m tile's run is 240 m of the strip: ~48,000 points; a 100 m tile's ~28,000
    budget = int(50_000 * 300 / 0.7)
    assert tile_to_fit(xy, 300, budget) == 200.0
    assert tile_to_fit(xy, 300, int(30_000 * 300 / 0.7)) == 100.0
    assert tile_to_fit(xy, 300, 1000) == 50.0


def test_classify_tiles_by_itself_when_the_map_does_not_fit(tmp_path: Path):
    """With a memory budget too small for the sample map at once (MAPQUALITY_MEMORY_BYTES), classify
    picks tiles itself and says so; the budget must be a number."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, MAPQUALITY_MEMORY_BYTES="2e7")  # 20 MB: far less than 100k points need
    res = subprocess.run([sys.executable, "-m", "mapquality.cli", "classify", str(SAMPLE), "-o", str(tmp_path / "t.ply")],
                         capture_output=True, text=True, check=False, env=env)
    assert res.returncode == 0, res.stderr
    assert "tiles of 50 m" in res.stdout and "classified in tiles of 50 m with a 20 m margin" in res.stderr
    env["MAPQUALITY_MEMORY_BYTES"] = "lots"
    res = subprocess.run([sys.executable, "-m", "mapquality.cli", "classify", str(SAMPLE), "-o", str(tmp_path / "t.ply")],
                         capture_output=True, text=True, check=False, env=env)
    assert res.returncode == 1 and "MAPQUALITY_MEMORY_BYTES must be a number of bytes" in res.stderr


def test_evaluate_in_tiles_scores_the_tiles_patches(small_map, tmp_path: Path):
    """evaluate --tile: one tile larger than the map scores exactly what the whole map does; in
    30 m tiles the scores are those of the tiled labels against each tiled patch's majority truth
    (computed here from classify_tiled's own output), and the command line says it tiled."""
    import json
    import subprocess
    import sys

    from mapquality.evaluation import majority_labels, scores
    from mapquality.pipeline import MapQualityModel, default_model_path, evaluate_map

    model = MapQualityModel.load(default_model_path())
    whole = evaluate_map(small_map, model)
    one = evaluate_map(small_map, model, tile_m=1000.0)
    for key in ("accuracy", "balanced_accuracy", "confusion", "n_patches", "point_accuracy"):
        assert one[key] == whole[key], key
    assert one["tiles"] == {"tile_m": 1000.0, "margin_m": TILE_MARGIN_M, "count": 1}
    tiled = evaluate_map(small_map, model, tile_m=30.0)
    out, rep = classify_tiled(small_map, model, 30.0)
    patch = out.fields["patch"]
    truth = majority_labels(patch, small_map.labels, int(patch.max()) + 1)
    pred = np.ones(truth.size, np.uint8)
    for r in rep["patches"]:
        pred[r["patch"]] = r["pred"]
    want = scores(truth, pred)
    assert tiled["confusion"] == want["confusion"] and tiled["n_patches"] == len(rep["patches"])
    assert tiled["point_accuracy"] == scores(small_map.labels, out.fields["pred"])["accuracy"]
    assert sum(map(sum, tiled["confusion"])) == want["n"] and tiled["tiles"]["count"] > 1
    res = subprocess.run([sys.executable, "-m", "mapquality.cli", "evaluate", str(SAMPLE), "--tile", "30", "--json"],
                         capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["confusion"] == tiled["confusion"]
    res = subprocess.run([sys.executable, "-m", "mapquality.cli", "evaluate", str(SAMPLE), "--tile", "30"],
                         capture_output=True, text=True, check=False)
    assert f"patches: {tiled['n_patches']} ({tiled['n_patches_with_truth']} with truth) in " in res.stdout
    assert "tiles of 30 m" in res.stdout
