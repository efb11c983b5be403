"""Inspector logic without a browser: folds, colours, export, and server start / label / restart / stop."""

from __future__ import annotations

import contextlib
import dataclasses
import socket
import time
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app import views
from app.state import spatial_block_folds
from mapquality.labels import LABEL_COLORS, LABEL_SHORT_NAMES


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def tiny_map(path: Path, seed: int = 0) -> Path:
    """A floor, two walls and a table top (about 6000 points) with times, written as PLY."""
    from mapquality.io import write_ply
    from mapquality.pointmap import PointMap

    rng = np.random.default_rng(seed)
    parts = []
    u, v = rng.uniform(0, 10, (2, 2500))
    parts.append(np.c_[u, v, rng.normal(0, 0.005, u.size)])  # floor
    u, v = rng.uniform(0, 10, 1200), rng.uniform(0, 3, 1200)
    parts.append(np.c_[u, rng.normal(10, 0.005, u.size), v])  # wall y = 10
    parts.append(np.c_[rng.normal(10, 0.005, u.size), u, v])  # wall x = 10
    u, v = rng.uniform(3, 5, (2, 600))
    parts.append(np.c_[u, v, 0.8 + rng.normal(0, 0.005, u.size)])  # table
    pts = np.concatenate(parts)
    t = np.concatenate([np.linspace(0, 50, len(p)) + 100 * k for k, p in enumerate(parts)])
    write_ply(path, PointMap(pts, t, source=str(path)))
    return path


def copied_wall_map(path: Path, seed: int = 0) -> Path:
    """A floor built at 0-50 s and a wall (y = 10) built in two passes along it, at 100-150 s
    and 200-250 s (scan 0), and a third copy of the wall's left half 30 cm in front of it
    (y = 9.7), built in one pass at 300-310 s (a revisit that was not closed; scan 1), as PLY
    with a ``scan`` field."""
    from mapquality.io import write_ply
    from mapquality.pointmap import PointMap

    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0, 10, (2, 2500))
    floor = np.c_[u, v, rng.normal(0, 0.005, u.size)]
    u, v = rng.uniform(0, 10, 2000), rng.uniform(0.2, 3, 2000)
    wall = np.c_[u, rng.normal(10, 0.005, u.size), v]
    u, v = rng.uniform(0, 5, 1000), rng.uniform(0.2, 3, 1000)
    copy = np.c_[u, rng.normal(9.7, 0.005, u.size), v]
    pts = np.concatenate([floor, wall, copy])
    # each spot of the wall seen once per pass (time along the wall), the copy once
    t_wall = np.where(np.arange(len(wall)) % 2 == 0, 100.0, 200.0) + 5.0 * wall[:, 0]
    t = np.concatenate([np.linspace(0, 50, len(floor)), t_wall, 300.0 + 2.0 * copy[:, 0]])
    scan = np.r_[np.zeros(len(floor) + len(wall), np.int32), np.ones(len(copy), np.int32)]
    write_ply(path, PointMap(pts, t, fields={"scan": scan}, source=str(path)))
    return path


@contextlib.contextmanager
def served(tmp_path: Path, prior: bool = False) -> Iterator[Any]:
    """The inspector server on a tiny map, ready; stopped afterwards (without the synthetic prior
    maps unless asked: they take ~10 s to make)."""
    from app.server import run_server

    srv = run_server(tiny_map(tmp_path / "tiny.ply"), None, port=free_port(), block=False,
                     work_dir=tmp_path / "work", prior=prior)
    try:
        assert srv.wait_ready(120), srv.status_text
        yield srv
    finally:
        srv.stop()


def assert_reopened_with(path: Path, tmp_path: Path, labels: np.ndarray) -> None:
    """A new inspector on ``path`` (no ``--units``) shows exactly ``labels``."""
    from app.server import run_server

    srv = run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", prior=False)
    try:
        assert srv.wait_ready(120)
        np.testing.assert_array_equal(srv.session.store.labels, labels)
    finally:
        srv.stop()


def test_spatial_block_folds_exact() -> None:
    c = np.array([[0.0, 0], [10, 0], [0, 10], [10, 10], [5, 5], [2.4, 0]])
    # grid 4 over [0, 10]: cells 0..3; (0,0)->0, (3,0)->3, (0,3)->3, (3,3)->6, (2,2)->4, (0,0)->0
    assert list(spatial_block_folds(c, n_folds=3, grid=4)) == [0, 0, 0, 0, 1, 0]
    assert list(spatial_block_folds(c, n_folds=2, grid=2)) == [0, 1, 1, 0, 0, 0]
    with pytest.raises(ValueError, match=">= 2"):
        spatial_block_folds(c, n_folds=1)


def test_point_colors_modes() -> None:
    pred = np.array([1, 2, 3, 0], dtype=np.uint8)
    hand = np.array([0, 3, 0, 0], dtype=np.uint8)
    patch = np.array([0, 1, 2, -1])
    conf = np.array([1.0, 0.5, 0.0, 0.0], dtype=np.float32)
    kw = dict(pred=pred, hand=hand, patch=patch, confidence=conf, times_s=np.array([0.0, 1, 2, 4]))
    c = views.point_colors("predicted", **kw)
    # DESIGN's label colours, exactly: the hand label wins, every other point its prediction
    np.testing.assert_array_equal(c, LABEL_COLORS[[1, 3, 3, 0]])
    h = views.point_colors("hand label", **kw)
    np.testing.assert_array_equal(h, LABEL_COLORS[[0, 3, 0, 0]])
    t = views.point_colors("time", **kw)
    np.testing.assert_array_equal(t[0], [68, 1, 84])
    np.testing.assert_array_equal(t[3], [253, 231, 37])
    cf = views.point_colors("confidence", **kw)
    np.testing.assert_array_equal(cf[3], LABEL_COLORS[0])  # not in a patch
    p = views.point_colors("patch id", **kw)
    assert len({tuple(x) for x in p[:3]}) == 3
    sc = views.point_colors("scan", **kw, scan=np.array([4, 4, 7, 9]))  # one colour per scan
    assert tuple(sc[0]) == tuple(sc[1]) and len({tuple(x) for x in sc[1:]}) == 3
    np.testing.assert_array_equal(views.point_colors("scan", **kw), np.tile(LABEL_COLORS[0], (4, 1)))
    with pytest.raises(ValueError, match="colour mode"):
        views.point_colors("rainbow", **kw)


def test_export_html_is_standalone() -> None:
    from mapquality.export import export_html

    pts = np.random.default_rng(0).uniform(size=(1000, 3))
    page = export_html(pts, np.zeros((1000, 3), np.uint8), title="m <1>", budget=100)
    assert '"n": 100' in page and "m &lt;1&gt;" in page
    assert "<script src" not in page and "http" not in page.split("<script id")[1]
    assert '<pre id="summary-text"></pre>' in page  # no summary: the panel stays hidden
    with_text = export_html(pts, np.zeros((1000, 3), np.uint8), title="m", summary=["a <b>", "c"])
    assert '<pre id="summary-text">a &lt;b&gt;\nc</pre>' in with_text
    named = export_html(pts, np.zeros((1000, 3), np.uint8), title="a__DATA__b.ply", budget=100)
    assert named.count('"xyz"') == 1 and "a__DATA__b.ply" in named  # a name is text, not a placeholder


def test_legend_counts() -> None:
    md = views.legend_markdown(np.array([1, 1, 2]), np.array([0, 3, 0]), "predicted", n_points=10, n_patches=3)
    assert "| plausible | 2 | 0 |" in md and "| loop closure | 0 | 1 |" in md and "| unlabelled | – | 2 |" in md
    timed = views.legend_markdown(None, np.zeros(3, np.uint8), "time", n_points=10, n_patches=3, time_span_s=163.5)
    assert timed.endswith("Purple → yellow: early → late point time (0 → 163.5 s from the map's first point).")
    untimed = views.legend_markdown(None, np.zeros(3, np.uint8), "time", n_points=10, n_patches=3, has_time=False)
    assert untimed.endswith("Grey: the map has no per-point time.")
    assert md.endswith("grey: points in no patch (not classified).")


def test_a_retrain_is_called_better_or_worse_only_past_what_its_patches_can_tell() -> None:
    from app.server import _verdict

    assert _verdict(0.66, 0.66, 23) == " — the same within what 23 patches can tell apart (±21 points)"
    assert _verdict(0.70, 0.60, 23) == " — the same within what 23 patches can tell apart (±21 points)"
    assert _verdict(0.90, 0.60, 23).startswith(" — **better than the retrain**")
    assert _verdict(0.60, 0.70, 400) == " — the retrain is better"
    assert _verdict(None, 0.7, 10) == ""
    sampled = views.legend_markdown(None, np.zeros(3, np.uint8), "predicted", n_points=5_000_000, n_patches=3,
                                    n_shown=2_000_000)
    assert "5,000,000 points (a uniform sample of 2,000,000 drawn; every point is classified" in sampled
    assert "sample" not in views.legend_markdown(None, np.zeros(3, np.uint8), "predicted", n_points=10,
                                                 n_patches=3, n_shown=10)


def test_a_selection_of_several_patches_says_what_they_are() -> None:
    # a box of 14 patches was labelled blind: the line over the panel counts them by class
    assert views.selection_markdown(0, None, np.zeros(0, np.uint8)) == "_Nothing selected: click a patch._"
    assert views.selection_markdown(120, np.array([2]), np.array([0], np.uint8)) == "**1 patch selected** (120 points)"
    assert views.selection_markdown(3210, np.array([1, 1, 2, 3, 2]), np.array([0, 1, 0, 0, 0], np.uint8)) == (
        "**5 patches selected** (3,210 points) · predicted: 2 plausible, 2 local error, 1 loop closure · hand: 1 plausible")


def test_patch_panel_says_where_the_copy_is() -> None:
    ev = {"doubled_share": 0.87, "near_share": 0.5, "loose_share": 0.9, "offset_m": 1.234, "gap_s": 120.0}
    assert views.evidence_sentence(ev) == (
        "copy: 87% of its points have a second layer of points 123 cm in front of or behind them "
        "(median), 50% within 1 m, built 120 s apart (median)")
    no_time = dict(ev, near_share=0.87, gap_s=float("nan"))
    assert views.evidence_sentence(no_time) == (
        "copy: 87% of its points have a second layer of points 123 cm in front of or behind them (median)")
    sided = dict(ev, odd_share=0.6, confirmed_share=0.2)  # which side more of the recording agrees on
    assert views.evidence_sentence(sided) == (
        "copy: 87% of its points have a second layer of points 123 cm in front of or behind them "
        "(median), 50% within 1 m, built 120 s apart (median); the odd one out over 60% of its points "
        "(built in less of the recording than the copy), confirmed over 20%")
    assert views.evidence_sentence(dict(ev, odd_share=0.0, confirmed_share=0.0)) == views.evidence_sentence(ev)
    assert views.evidence_sentence(dict(ev, doubled_share=0.0, loose_share=0.4)) == (
        "no copy; 40% of its points have stray points off the surface within 2.5 m")
    assert views.evidence_sentence(dict(ev, doubled_share=0.0, loose_share=0.0)) == (
        "no copy: nothing off the surface within 2.5 m")
    info = {"id": 7, "n_points": 1200, "pred_name": "local error", "confidence": 0.8, "hand_name": "–",
            "p_suspicious": 0.8, "p_loop": 0.1, "neighbours": [3, 9], "evidence": ev,
            "features": [("x1_inv_mse", 2.0, 0.5)], "time_span": (1.0, 3.0)}
    md = views.patch_panel_markdown(info)
    paragraphs = md.split("\n\n")
    assert paragraphs[1].startswith("predicted **local error** (confidence 0.80)") and paragraphs[2] == "p(suspicious) 0.80 · p(loop | susp.) 0.10"
    tiny = views.patch_panel_markdown(dict(info, p_suspicious=2e-7, p_loop=float("nan"), confidence=0.9999))
    assert "p(suspicious) <0.01 · p(loop | susp.) –" in tiny and "(confidence >0.99)" in tiny
    assert paragraphs[3].startswith("copy: 87%") and paragraphs[5] == "neighbours: 3, 9"
    assert paragraphs[6] == "| feature | raw | transformed |\n|---|---:|---:|\n| x1_inv_mse | 2 | 0.5 |"
    shown = views.patch_panel_markdown(dict(info, copy_shown=4321)).split("\n\n")
    assert shown[3] == views.evidence_sentence(ev) + " — the copy's 4,321 points drawn in magenta"
    # a label and a probability that seem to disagree are explained, once, under the probabilities
    margin = views.patch_panel_markdown(dict(info, pred=2, p_suspicious=0.27, confidence=0.13)).split("\n\n")
    assert margin[3].startswith("_Flagged though p(suspicious) is under 0.5:") and margin[4].startswith("copy:")
    kept = views.patch_panel_markdown(dict(info, pred=1, p_suspicious=0.6)).split("\n\n")
    assert kept[3].startswith("_Called plausible though p(suspicious) is 0.5 or more")
    assert views.patch_panel_markdown(dict(info, pred=2)) == md  # flagged at 0.8: nothing to explain


def test_a_second_inspector_on_the_map_shows_the_labels_the_first_saves(tmp_path: Path) -> None:
    """Two inspectors on one map (``serve`` takes the next free port): what one saves appears in
    the other within a few seconds, without an edit or a download there."""
    from app.server import SIDECAR_POLL_S, run_server

    path = tiny_map(tmp_path / "tiny.ply")
    a = run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", prior=False)
    b = run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", prior=False)
    try:
        assert a.wait_ready(120) and b.wait_ready(120)
        a.relabel([0], 3, client="test")
        want = a.session.store.labels
        deadline = time.monotonic() + 5 * SIDECAR_POLL_S + 5
        while time.monotonic() < deadline and not np.array_equal(b.session.store.labels, want):
            time.sleep(0.2)
        np.testing.assert_array_equal(b.session.store.labels, want)
        assert b.session.patch_hand_labels()[0] == 3
        assert "labels another inspector saved on this map are shown" in b.status_text
    finally:
        a.stop()
        b.stop()


@pytest.mark.slow
def test_server_start_label_restart_stop(tmp_path: Path) -> None:
    pytest.importorskip("mapquality.pipeline", reason="needs the library pipeline (mapquality.pipeline)")
    from app.server import run_server

    path = tiny_map(tmp_path / "tiny.ply")
    srv = run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", prior=False)
    try:
        assert srv.wait_ready(120), srv.status_text
        s = srv.session
        assert s is not None and s.n_patches >= 3
        ev = s.patch_info(0)["evidence"]
        assert ev["doubled_share"] == float(s.prepared.layers.doubled_share[0])
        assert ev["offset_m"] == float(s.prepared.layers.doubled_offset_m[0])
        dt = srv.relabel([0, 1], 2, client="test")
        assert dt > 0
        labels = s.store.labels
        assert set(np.unique(labels[s.prepared.patches.assignment == 0])) == {2}
        assert (tmp_path / "tiny.ply.labels.npz").exists()
        data = srv.labelled_map_bytes()
        assert data.startswith(b"ply") and b"property uchar label" in data and b"property int patch" in data
        # the exported page's summary is classify's
        lines = srv.summary_lines()
        assert lines[0].startswith(f"{s.n_patches} patches (noise sigma ") and lines[0].endswith("loop closure")
    finally:
        srv.stop()
    assert_reopened_with(path, tmp_path, labels)


@pytest.mark.slow
def test_a_las_map_downloads_as_laz_with_its_dimensions(tmp_path: Path) -> None:
    """A surveyor's LAS map comes back as LAZ from the inspector (and a PCD map as PCD): the file's dimensions as they
    were (classification, gps_time, coordinates to the same integers) and the hand labels and
    predictions beside them."""
    laspy = pytest.importorskip("laspy")
    from app.server import run_server
    from mapquality.io import read_map, write_map

    ply = tiny_map(tmp_path / "tiny.ply")
    m = read_map(ply)
    path = tmp_path / "survey.las"
    write_map(path, m.with_fields(classification=np.full(m.n_points, 2, np.uint8)))
    srv = run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", prior=False)
    try:
        assert srv.wait_ready(120), srv.status_text
        assert srv.labelled_map_suffix() == ".laz"
        srv.relabel([0], 3, client="test")
        down = tmp_path / "down.laz"
        down.write_bytes(srv.labelled_map_bytes())
    finally:
        srv.stop()
    got, orig = laspy.read(str(down)), laspy.read(str(path))
    pcd = tmp_path / "scan.pcd"
    write_map(pcd, m)
    srv = run_server(pcd, None, port=free_port(), block=False, work_dir=tmp_path / "work2", prior=False)
    try:
        assert srv.wait_ready(120), srv.status_text
        assert srv.labelled_map_suffix() == ".pcd" and srv.labelled_map_bytes().startswith(b"# .PCD v0.7")
    finally:
        srv.stop()
    for dim in ("X", "Y", "Z", "gps_time", "classification"):
        np.testing.assert_array_equal(np.asarray(got[dim]), np.asarray(orig[dim]))
    assert 3 in set(np.unique(np.asarray(got["label"]))) and "pred" in got.point_format.dimension_names


@pytest.mark.slow
def test_next_suspicious_goes_most_suspicious_points_first_and_skips_labelled_and_visited(tmp_path: Path) -> None:
    import dataclasses

    with served(tmp_path) as srv:
        s = srv.session
        pred = np.asarray(s.prediction.patch_pred).copy()
        pred[:] = 1
        assert s.most_suspicious(set()) == -1  # nothing flagged: the queue is empty
        sizes = s.prepared.patches.n_points
        flagged = np.argsort(-sizes)[[4, 1, 7]]  # three patches, not the three largest
        pred[flagged] = [2, 3, 2]
        p_susp = np.full(len(pred), 0.1)
        p_susp[flagged] = [0.9, 0.2, 0.6]  # the second largest is flagged at the margin
        s.prediction = dataclasses.replace(s.prediction, patch_pred=pred, p_suspicious=p_susp)
        weight = sizes * p_susp  # most suspicious points first; ties: lower id
        by_size = sorted((int(p) for p in flagged), key=lambda p: (-weight[p], p))
        assert s.most_suspicious(set()) == by_size[0]
        assert s.most_suspicious({by_size[0]}) == by_size[1]
        srv.relabel([by_size[1]], 1, client="test")  # a hand label takes it out of the queue
        assert s.most_suspicious({by_size[0]}) == by_size[2]
        assert s.most_suspicious({by_size[0], by_size[2]}) == -1


def test_the_when_list_says_when_flagged_data_was_built_and_selects_it(tmp_path: Path) -> None:
    import dataclasses

    from app.server import NO_WINDOW

    with served(tmp_path) as srv:
        s = srv.session
        pm = s.prepared
        a = pm.patches.assignment
        t = pm.pmap.times_s.copy()
        table = np.unique(a[(t >= 300) & (a >= 0)])  # the table top, built last
        on_table = np.isin(a, table)
        # built in 5 s (120 points a second) from 300 s, as a failed scan match would
        t[on_table] = 300.0 + 5.0 * np.argsort(np.argsort(t[on_table])) / on_table.sum()
        pm.pmap.times_s = t
        pred = np.ones(pm.n_patches, dtype=np.uint8)
        pred[table] = 2
        point_pred = np.where(a >= 0, pred[np.maximum(a, 0)], 0).astype(np.uint8)
        s.prediction = dataclasses.replace(s.prediction, patch_pred=pred, point_pred=point_pred)
        (w,) = s.time_windows()
        assert w["label"] == 2 and w["start_s"] == 300.0 and 304.9 < w["end_s"] < 305.0
        assert w["share"] == 1.0 and w["n_points"] == on_table.sum()
        assert sorted(s.patches_built_in(w).tolist()) == sorted(table.tolist())
        opts = srv._window_options()
        assert opts[0] == NO_WINDOW and opts[1] == f"1. local error 300.0-305.0 s (100% of {on_table.sum():,})"
        # the floor, built at 0-50 s, holds none of the window's data
        assert not np.isin(s.patches_built_in({**w, "start_s": 0.0, "end_s": 50.0}), table).any()
        # a loop-closure window also names the other end of its loop
        s.time_windows = lambda: [{**w, "label": 3, "name": "loop closure", "revisited_from_start_s": 12.34}]
        assert srv._window_options()[1] == f"1. loop closure 300.0-305.0 s (100% of {on_table.sum():,}) ↔ 12.3 s"


@pytest.mark.slow
def test_retrain_also_learns_from_the_synthetic_maps(tmp_path: Path) -> None:
    with served(tmp_path, prior=True) as srv:
        maps = srv.prior_training()  # made in the background after loading; waited for here
        assert [pm.pmap.source for pm, _ in maps] == ["synth:small:903", "synth:small:904", "synth:small:905"]
        assert srv.prior_training() is maps  # made once per settings
        for pm, lab in maps:
            assert lab.shape == (pm.pmap.n_points,) and set(np.unique(lab).tolist()) <= {1, 2, 3}
            assert pm.patches.sigma_source != "config"  # their own noise, whatever --sigma says
        s = srv.session
        big = np.argsort(-s.prepared.patches.n_points)
        srv.relabel([int(big[0])], 1, client="test")
        srv.relabel([int(big[1])], 2, client="test")
        with_prior = srv.retrain_now(prior=True)
        assert with_prior is not None
        prov = srv.model.provenance
        assert prov["label_maps"][-3:] == ["synth:small:903", "synth:small:904", "synth:small:905"]
        n_with = sum(prov["labelled_patches"].values())
        assert with_prior.notices[0].startswith("learnt beside the 3 synthetic maps")
        assert srv.retrain_now(prior=False) is not None
        assert sum(srv.model.provenance["labelled_patches"].values()) == 2 < n_with
        # once this map's labelled patches outnumber the synthetic maps', they are left out
        one = np.zeros(s.prepared.pmap.n_points, dtype=np.uint8)
        one[s.prepared.patches.indices(int(big[5]))] = 1
        srv._prior = {k: [(s.prepared, one)] for k in srv._prior}  # a "prior" of one labelled patch
        r = srv.retrain_now(prior=True)
        assert r is not None and r.notices[0] == (
            "the synthetic maps were left out: your 2 labelled patches outnumber their 1")
        assert not any(str(m).startswith("synth:") for m in srv.model.provenance["label_maps"])


@pytest.mark.slow
def test_retrain_scores_the_model_before_on_the_same_patches(tmp_path: Path) -> None:
    from app.state import retrain

    with served(tmp_path) as srv:
        pm = srv.session.prepared
        big = np.argsort(-pm.patches.n_points)
        labels = np.zeros(pm.pmap.n_points, dtype=np.uint8)
        for k, lab in zip(big[:8], [1, 2, 1, 2, 1, 2, 1, 2]):
            labels[pm.patches.indices(int(k))] = lab
        truth = pm.point_labels_to_patch(labels)
        perfect = np.where(truth > 0, truth, 1).astype(np.uint8)  # a model right on every label
        r = retrain(pm, labels, perfect, n_folds=2)
        assert r.n_validated > 0 and r.before is not None and r.before["accuracy"] == 1.0
        assert retrain(pm, labels, None, n_folds=2).before is None
        # labels of one cause only (local errors): stage 2 cannot be learnt, so the new model
        # keeps the current one's (which has one: the bundled model), and says so
        r2 = retrain(pm, labels, None, n_folds=2, keep_stage2_of=srv.model)
        assert srv.model.stage2_ is not None
        assert r2.model.stage2_ is not None and r2.model.stage2_ is not srv.model.stage2_
        assert r2.model.stage2_.to_dict() == srv.model.stage2_.to_dict()
        assert any("stage 2 (the cause) is the previous model's" in n for n in r2.notices), r2.notices
        assert not any(n.startswith("stage 2 was not trained") for n in r2.notices)
        assert retrain(pm, labels, None, n_folds=2).model.stage2_ is None  # without: none


def test_the_airborne_model_retrains_as_an_airborne_model(tmp_path: Path) -> None:
    """``serve --model aerial``: a retrain keeps the airborne settings (the features it leaves
    out), says it is an airborne model (so the next retrain, too, learns beside airborne
    surveys), keeps the model's stage 2 when the labels hold one cause, and its spatial-only
    stage 1 (the street model's: the one learnt from airborne surveys without time flooded real
    ones)."""
    from app.server import run_server
    from mapquality.pipeline import (
        AERIAL_PRIOR_MAPS,
        PRIOR_MAPS,
        MapQualityModel,
        model_path,
        prior_maps_for,
        trained_on_aerial,
    )

    aerial = MapQualityModel.load(model_path("aerial"))
    assert trained_on_aerial(aerial) and prior_maps_for(aerial) == AERIAL_PRIOR_MAPS
    assert prior_maps_for(MapQualityModel.load(model_path("default"))) == PRIOR_MAPS
    assert prior_maps_for(None) == PRIOR_MAPS
    srv = run_server(tiny_map(tmp_path / "tiny.ply"), "aerial", port=free_port(), block=False,
                     work_dir=tmp_path / "work", prior=False)
    try:
        assert srv.wait_ready(120), srv.status_text
        pm = srv.session.prepared
        big = np.argsort(-pm.patches.n_points)
        srv.relabel([int(p) for p in big[:3]], 1, client="test")
        srv.relabel([int(p) for p in big[3:6]], 2, client="test")
        r = srv.retrain_now()
        assert r is not None, srv.status_text
        assert trained_on_aerial(r.model) and srv.prior_names() == [f"synth:{p}:{k}" for p, k in AERIAL_PRIOR_MAPS]
        assert r.model.config.crf.stage1_unused == aerial.config.crf.stage1_unused
        assert r.model.stage2_.to_dict() == aerial.stage2_.to_dict()
        assert r.model.stage1_spatial_.to_dict() == aerial.stage1_spatial_.to_dict()
        assert r.model.stage1_.to_dict() != aerial.stage1_.to_dict()  # stage 1 itself is learnt anew
        assert any("spatial-only stage" in n for n in r.notices)
    finally:
        srv.stop()


def test_server_tells_of_the_noise_floor_and_takes_a_given_sigma(tmp_path: Path) -> None:
    """The tiny map's 5 mm noise is below the 1 cm floor: the map notices say so; with a sigma
    given (``serve --sigma``) it is used, for loading and for the retrained model's settings."""
    pytest.importorskip("mapquality.pipeline", reason="needs the library pipeline (mapquality.pipeline)")
    from app.server import run_server

    path = tiny_map(tmp_path / "tiny.ply")
    for sigma in (None, 0.005):
        srv = run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", sigma_m=sigma,
                         prior=False)
        try:
            assert srv.wait_ready(120), srv.status_text
            ps = srv.session.prepared.patches
            floor_noted = any("sigma_floor_m" in n for n in srv.map_notices)
            if sigma is None:
                assert ps.sigma_source == "floor" and floor_noted, srv.map_notices
            else:
                assert (ps.sigma_m, ps.sigma_source) == (0.005, "config") and not floor_noted
                assert srv._config().segmentation.sigma_m == 0.005
        finally:
            srv.stop()
    with pytest.raises(ValueError, match="sigma"):
        run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", sigma_m=-1.0)


def test_bad_model_path_raises(tmp_path: Path) -> None:
    pytest.importorskip("mapquality.pipeline", reason="needs the library pipeline (mapquality.pipeline)")
    from app.server import run_server
    from mapquality.errors import ModelFormatError

    with pytest.raises(ModelFormatError, match="not found"):
        run_server(tiny_map(tmp_path / "t.ply"), tmp_path / "nope.json", port=free_port(), block=False)


@pytest.mark.slow
def test_unreadable_default_model_still_starts(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("mapquality.pipeline", reason="needs the library pipeline (mapquality.pipeline)")
    import mapquality.pipeline
    from app.server import run_server

    bad = tmp_path / "default_model.json"
    bad.write_text("{not json", encoding="utf-8")
    monkeypatch.setattr(mapquality.pipeline, "default_model_path", lambda: bad)
    srv = run_server(tiny_map(tmp_path / "t.ply"), None, port=free_port(), block=False, work_dir=tmp_path / "w",
                     prior=False)
    try:
        assert srv.wait_ready(120), srv.status_text
        assert srv.model is None and srv.session is not None and srv.session.prediction is None
        assert any("No model" in n and "not valid JSON" in n for n in srv.notices), srv.notices
        assert "unclassified" in srv._notices_markdown()
    finally:
        srv.stop()


def test_home_view_frames_the_map() -> None:
    from app.server import home_view

    pts = np.array([[0.0, 0, 0], [100, 0, 0], [0, 50, 0], [100, 50, 10]])
    pos, centre, ext = home_view(pts, np.deg2rad(60.0))
    np.testing.assert_allclose(centre, [50, 25, 5], atol=0.6)
    assert ext == pytest.approx(100, abs=1.2)
    d = pos - centre
    # from the south-west, 50 degrees up, far enough that the bounding sphere fits a 60 degree view
    assert d[0] < 0 and d[1] < 0
    assert np.degrees(np.arcsin(d[2] / np.linalg.norm(d))) == pytest.approx(50.0)
    assert np.linalg.norm(d) >= 0.5 * np.linalg.norm([100, 50, 10]) / np.sin(np.deg2rad(30)) * 0.98


def test_estimate_spacing_grid() -> None:
    from app.state import estimate_spacing

    g = np.stack(np.meshgrid(np.arange(300) * 0.05, np.arange(300) * 0.05), -1).reshape(-1, 2)
    pts = np.c_[g, np.zeros(len(g))]  # 90,000 points on a 5 cm grid
    assert estimate_spacing(pts, sample=90_000) == pytest.approx(0.05)
    assert estimate_spacing(pts) == pytest.approx(0.05, rel=0.1)  # subsampled (Poisson) estimate
    assert estimate_spacing(pts[:1]) == 1.0


def test_a_map_read_in_feet_keeps_its_labels_and_its_coordinates(tmp_path: Path) -> None:
    """``serve --units ft``: the map is analysed in metres (the 10 ft room is 3.05 m), the notices
    say so, the labelled map downloaded holds the file's own coordinates, and the labels made are
    the same file's labels when it is opened again without ``--units``."""
    pytest.importorskip("mapquality.pipeline", reason="needs the library pipeline (mapquality.pipeline)")
    from app.server import run_server
    from mapquality.io import read_map, read_ply

    path = tiny_map(tmp_path / "tiny.ply")
    srv = run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", prior=False, units="ft")
    try:
        assert srv.wait_ready(120), srv.status_text
        s = srv.session
        assert s.prepared.pmap.points_xyz.max() == pytest.approx(3.048, abs=0.01)
        assert any("analysed in metres (x 0.3048)" in n for n in srv.map_notices), srv.map_notices
        srv.relabel([0], 3, client="test")
        labels = s.store.labels.copy()
        assert (labels == 3).sum() > 0
        (tmp_path / "down.ply").write_bytes(srv.labelled_map_bytes())
        down = read_ply(tmp_path / "down.ply")
        np.testing.assert_array_equal(down.points_xyz, read_map(path).points_xyz)
        np.testing.assert_array_equal(down.fields["label"], labels)
    finally:
        srv.stop()
    assert_reopened_with(path, tmp_path, labels)
    with pytest.raises(ValueError, match="units must be auto, m, ft, us-ft"):
        run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", units="yd")


@pytest.mark.filterwarnings("ignore:.*dropped .* non-finite")  # the server's reading: said in its notices
def test_a_map_with_non_finite_rows_downloads_every_row(tmp_path: Path) -> None:
    """Rows without a finite coordinate are left out of the analysis, the map's notices say so,
    and the labelled map downloaded still has every row of the file, in place (in no patch,
    unlabelled), with the labels made on the rest."""
    pytest.importorskip("mapquality.pipeline", reason="needs the library pipeline (mapquality.pipeline)")
    from app.server import run_server
    from mapquality.io import read_map, read_ply, write_ply

    path = tiny_map(tmp_path / "tiny.ply")
    m = read_ply(path)
    holes = m.world_xyz().copy()
    holes[::50, 1] = np.nan
    rec = dict(m.fields, hole=np.arange(m.n_points) % 50 == 0)
    write_ply(path, dataclasses.replace(m, points_xyz=np.nan_to_num(holes), fields=rec))
    raw = path.read_bytes()  # the NaNs themselves: a PointMap holds finite points only
    head = raw[: raw.index(b"end_header\n") + 11]
    cols = np.frombuffer(raw[len(head):], dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("time", "<f8"),
                                                  ("hole", "u1")]).copy()  # fmt: skip
    cols["y"] = holes[:, 1]
    path.write_bytes(head + cols.tobytes())
    srv = run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", prior=False)
    try:
        assert srv.wait_ready(120), srv.status_text
        n_holes = int((cols["hole"] == 1).sum())
        assert any(n.startswith(f"{n_holes} of the file's {len(cols):,} points have a non-finite") for n in
                   srv.map_notices), srv.map_notices  # fmt: skip
        srv.relabel([0], 3, client="test")
        labels = srv.session.store.labels.copy()
        (tmp_path / "down.ply").write_bytes(srv.labelled_map_bytes())
    finally:
        srv.stop()
    with pytest.warns(UserWarning, match=f"dropped {n_holes} of {len(cols)} points"):
        down = read_map(tmp_path / "down.ply")
    world, _, fields = down.file_rows()
    np.testing.assert_array_equal(world, holes)
    hole = fields["hole"] == 1
    assert (fields["patch"][hole] == -1).all() and (fields["label"][hole] == 0).all()
    np.testing.assert_array_equal(fields["label"][~hole], labels)
    assert (labels == 3).sum() > 0


class _Stub:
    """What the inspector's scene code touches of a viser client: point clouds, atomic()."""

    client_id = "stub"

    def __init__(self) -> None:
        self.clouds: dict[str, Any] = {}
        self.scene = self

    def add_point_cloud(self, name: str, points: np.ndarray, colors: np.ndarray, **kw: Any) -> Any:
        self.clouds[name] = types.SimpleNamespace(points=points, colors=colors, **kw)
        return self.clouds[name]

    def atomic(self) -> contextlib.AbstractContextManager[None]:
        return contextlib.nullcontext()

    camera = types.SimpleNamespace(position=np.zeros(3), look_at=np.zeros(3))


def test_a_selected_patch_shows_its_copy_in_magenta(tmp_path: Path) -> None:
    """Selecting the wall draws the copy in front of it -- exactly its second-layer points -- in
    the copy colour, its own points in the selection colour; the panel says so; unticking *Show
    the copy* draws the whole selection in the selection colour and nothing in magenta."""
    from app.server import ClientUI, run_server

    path = copied_wall_map(tmp_path / "copied.ply")
    srv = run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", prior=False)
    try:
        assert srv.wait_ready(120), srv.status_text
        s = srv.session
        a = s.prepared.patches.assignment
        left = 2500 + np.flatnonzero(s.prepared.pmap.points_xyz[2500:4500, 0] < 2.0)  # the wall under the copy
        wall = int(np.bincount(a[left][a[left] >= 0]).argmax())
        copy = s.prepared.layers.copy_of(wall)
        assert copy.size > 400 and (copy >= 4500).all()  # the copy, not the floor or the wall
        ui = ClientUI(_Stub())
        ui.handles = {k: types.SimpleNamespace(content="", value=True) for k in ("selinfo", "panel", "show_copy")}
        srv._uis["stub"] = ui
        srv._select(ui.client, [wall], "replace")
        clouds = ui.client.clouds
        assert clouds["/copy"].visible and len(clouds["/copy"].points) == copy.size
        np.testing.assert_array_equal(clouds["/copy"].points, s.display_xyz[s.display_positions_of(copy)])
        assert tuple(clouds["/copy"].colors) == views.COPY_COLOR
        own = s.display_mask_of(np.array([wall]))
        assert len(clouds["/selection"].points) == own.sum() - np.isin(s.display_idx[own], copy).sum()
        assert f"the copy's {copy.size:,} points drawn in magenta" in ui.handles["panel"].content
        ui.handles["show_copy"].value = False
        srv._on_show_copy(ui.client)
        assert not clouds["/copy"].visible and len(clouds["/selection"].points) == own.sum()
        assert "magenta" not in ui.handles["panel"].content
    finally:
        srv.stop()


def test_the_scan_list_names_the_scans_with_flags_and_selects_one(tmp_path: Path) -> None:
    """A map with a scan field: the Scan dropdown lists the scans with flagged data, likeliest
    wrong first (the copy, built later and in less of the recording, over the wall), and picking
    one selects the flagged patches mostly from it -- the copy's, not the wall's."""
    from app.server import NO_SCAN, ClientUI, run_server

    path = copied_wall_map(tmp_path / "copied.ply")
    srv = run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", prior=False)
    try:
        assert srv.wait_ready(120), srv.status_text
        s = srv.session
        summary = s.scan_summary()
        assert summary["field"] == "scan" and [r["scan"] for r in summary["scans"]] == [1, 0]
        opts = srv._scan_options()
        r1, r0 = summary["scans"]
        assert opts == (NO_SCAN, f"1. scan 1 ({r1['from_start_s'][0]:.1f} s): {r1['flagged_share']:.0%} flagged, "
                                 f"{r1['odd_share']:.0%} odd",
                        f"2. scan 0 ({r0['from_start_s'][0]:.1f} s): {r0['flagged_share']:.0%} flagged, "
                        f"{r0['odd_share']:.0%} odd")
        assert r0["from_start_s"][0] == 0.0 and r1["from_start_s"][0] > 0  # the copy was built later
        assert r1["odd_share"] > r0["odd_share"]
        ui = ClientUI(_Stub())
        ui.handles = {k: types.SimpleNamespace(content="", value=True) for k in ("selinfo", "panel", "show_copy")}
        ui.handles["scan"] = types.SimpleNamespace(value=opts[1])
        srv._uis["stub"] = ui
        srv._on_scan(ui.client)
        a = s.prepared.patches.assignment
        want = s.flagged_patches_of_scan(1)
        assert sorted(ui.selection) == sorted(want.tolist()) and len(want) > 0
        for p in ui.selection:  # every selected patch is flagged and mostly the copy's points
            assert s.prediction.patch_pred[p] > 1 and (np.flatnonzero(a == p) >= 4500).mean() >= 0.5
    finally:
        srv.stop()


def test_the_where_list_names_the_flagged_places_and_selects_one(tmp_path: Path) -> None:
    """The Where dropdown lists the regions of flagged data as classify reports them; picking one
    selects exactly the flagged patches in it and says the region in words."""
    from app.server import NO_REGION, ClientUI, run_server
    from mapquality.pipeline import error_regions_of
    from mapquality.regions import describe, format_extent

    path = copied_wall_map(tmp_path / "copied.ply")
    srv = run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", prior=False)
    try:
        assert srv.wait_ready(120), srv.status_text
        s = srv.session
        rows, per_point = error_regions_of(s.prepared, s.prediction)
        assert s.regions() == rows and len(rows) >= 1
        opts = srv._region_options()
        r = rows[0]
        assert opts[0] == NO_REGION and len(opts) == len(rows) + 1
        assert opts[1] == (f"1. {LABEL_SHORT_NAMES[r['label']]}, {r['n_points']:,} points, "
                           f"{format_extent(r['extent_m'][:2])}")
        ui = ClientUI(_Stub())
        ui.handles = {k: types.SimpleNamespace(content="", value=True) for k in ("selinfo", "panel", "show_copy")}
        ui.handles["where"] = types.SimpleNamespace(value=opts[1])
        srv._uis["stub"] = ui
        notes: list[tuple[str, str]] = []
        srv._notify = lambda _ui, title, body, **kw: notes.append((title, body))  # type: ignore[method-assign]
        srv._on_region(ui.client)
        a = s.prepared.patches.assignment
        flagged = np.flatnonzero(np.asarray(s.prediction.patch_pred) > 1)
        want = [p for p in flagged if (per_point[a == p] == 0).all()]
        assert sorted(ui.selection) == sorted(want) and want
        assert notes == [("Place 1", describe(r))]
    finally:
        srv.stop()


def test_a_map_too_large_for_the_free_memory_is_refused_with_what_to_do(tmp_path: Path, monkeypatch) -> None:
    """The inspector does not tile: a map whose preparation cannot fit is refused with a message
    that says how to classify it instead, and the server stays up; one it cannot even read is
    refused from its header, saying to split it."""
    from app.server import run_server
    from mapquality.io.ply import read_size
    from mapquality.memory import MEMORY_ENV

    path = tiny_map(tmp_path / "tiny.ply")
    n, read_bytes = read_size(path)
    # enough to read its points (about 100 bytes each), not to prepare them (300 bytes each)
    for budget, says in ((2 * read_bytes, "--tile 100 --html tiny.html"), (read_bytes // 2, "split it into parts")):
        assert read_bytes < 2 * read_bytes < 300 * n
        monkeypatch.setenv(MEMORY_ENV, str(budget))
        srv = run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", prior=False)
        try:
            deadline = time.time() + 60
            while "Could not load" not in srv.status_text and time.time() < deadline:
                time.sleep(0.1)
            assert "need about" in srv.status_text and says in srv.status_text, srv.status_text
            assert srv.session is None
        finally:
            srv.stop()


def test_the_downloaded_map_keeps_the_files_own_labels_where_none_was_made(tmp_path: Path) -> None:
    """A map that carries its own `label` (int32, -1 = unlabelled, as many tools write it):
    the download has the hand labels where they were made and the file's labels everywhere
    else, in the file's type (-1 stays -1, not 255)."""
    from app.server import run_server
    from mapquality.io import read_map, write_map

    path = tiny_map(tmp_path / "tiny.ply")
    pmap = read_map(path)
    own = np.where(np.arange(pmap.n_points) % 3 == 0, -1, 1 + np.arange(pmap.n_points) % 3).astype(np.int32)
    write_map(path, pmap.with_fields(label=own))
    srv = run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", prior=False)
    try:
        assert srv.wait_ready(120), srv.status_text
        srv.relabel([0], 2, client="test")
        hand = srv.session.store.labels
        (tmp_path / "down.ply").write_bytes(srv.labelled_map_bytes())
    finally:
        srv.stop()
    down = read_map(tmp_path / "down.ply").fields["label"]
    assert down.dtype == np.int32
    np.testing.assert_array_equal(down, np.where(hand > 0, hand, own))
    assert (hand > 0).any() and (down == -1).sum() == ((own == -1) & (hand == 0)).sum() > 0


def test_uploads_and_read_only_copies_never_share_a_file_across_maps(tmp_path: Path) -> None:
    """An upload is kept in a folder of its own per content: another file under the same name
    (refused or not) never replaces a map whose labels lie beside it, and the same file uploaded
    again finds its place (and labels) again. A read-only map's copy is one per file and version:
    two maps both named map.ply in different folders get two copies."""
    from app.server import _kept_copy, _upload_place

    up = tmp_path / "uploads"
    a, b = _upload_place(up, "up.ply", b"map A"), _upload_place(up, "up.ply", b"map B")
    assert a != b and a.name == b.name == "up.ply" and a == _upload_place(up, "up.ply", b"map A")
    up.mkdir()
    (up / "up.ply").write_bytes(b"map A")  # kept by an earlier version: used as it is
    assert _upload_place(up, "up.ply", b"map A") == up / "up.ply" and _upload_place(up, "up.ply", b"map B") == b
    for k in (1, 2):
        (tmp_path / f"survey{k}").mkdir()
        (tmp_path / f"survey{k}" / "map.ply").write_bytes(f"survey {k}".encode())
    copies = tmp_path / "work" / "copies"
    c1, c2 = (_kept_copy(tmp_path / f"survey{k}" / "map.ply", copies) for k in (1, 2))
    assert c1 != c2 and c1.read_bytes() == b"survey 1" and c2.read_bytes() == b"survey 2"
    assert _kept_copy(tmp_path / "survey1" / "map.ply", copies) == c1  # the same file: the same copy
    import os

    (tmp_path / "survey1" / "map.ply").write_bytes(b"survey 1, changed")
    os.utime(tmp_path / "survey1" / "map.ply", ns=(1, 1))
    c3 = _kept_copy(tmp_path / "survey1" / "map.ply", copies)
    assert c3 != c1 and c3.read_bytes() == b"survey 1, changed" and c1.read_bytes() == b"survey 1"


def test_a_restart_keeps_the_model_retrained_on_the_map(tmp_path: Path) -> None:
    """Without --model, a restarted inspector starts from the newest model retrained on this map
    (its .models/model_vN.json), says so, and Revert goes back to the bundled one; with --model
    the model given is used."""
    from app.server import run_server
    from mapquality.pipeline import default_model_path

    path = tiny_map(tmp_path / "tiny.ply")
    with served(tmp_path) as srv:
        big = np.argsort(-srv.session.prepared.patches.n_points)
        for k, lab in zip(big[:6], [1, 2, 1, 2, 1, 2]):
            srv.relabel([int(k)], lab, client="test")
        assert srv.retrain_now(prior=False) is not None
        retrained = srv.model.to_json()
        assert srv.model.version >= 2
    srv = run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", prior=False)
    try:
        assert srv.wait_ready(120), srv.status_text
        assert srv.model.to_json() == retrained and len(srv.model_history) == 2
        assert any(n.startswith(f"Using model v{srv.model.version}, retrained on this map") for n in srv.notices)
        srv._on_revert(types.SimpleNamespace(client_id=-1))
        assert srv.model_path == default_model_path()
    finally:
        srv.stop()
    # the revert outlives a restart (the newest retrained model was taken again)
    srv = run_server(path, None, port=free_port(), block=False, work_dir=tmp_path / "work", prior=False)
    try:
        assert srv.wait_ready(120) and srv.model_path == default_model_path() and len(srv.model_history) == 1
        assert any(n.startswith("Using the model this map was reverted to last time") for n in srv.notices)
    finally:
        srv.stop()
    srv = run_server(path, default_model_path(), port=free_port(), block=False, work_dir=tmp_path / "work",
                     prior=False)
    try:
        assert srv.wait_ready(120) and srv.model_path == default_model_path() and len(srv.model_history) == 1
    finally:
        srv.stop()
