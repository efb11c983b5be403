"""The two-stage classifier end to end on small synthetic maps."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mapquality.config import CrfConfig, PipelineConfig
from mapquality.errors import ModelFormatError, NotFittedError, TrainingDataError
from mapquality.evaluation import scores
from mapquality.pipeline import MapQualityModel, classify_map, evaluate_map, prepare


@pytest.fixture(scope="module")
def maps():
    from mapquality.synth import synthesize

    # two training seeds, one unseen test seed (the `small` preset, 150k points each)
    return [synthesize(preset="small", seed=s) for s in (3, 4, 6)]


@pytest.fixture(scope="module")
def prepared(maps):
    return [prepare(m) for m in maps]


def test_overlapped_prepare_equals_the_serial_steps(maps, prepared):
    # prepare runs the layer evidence, the hulls and the graph on worker threads; the features
    # must be exactly those of the steps run one after the other
    from mapquality.graph import build_graph
    from mapquality.pipeline import _stage1_features
    from mapquality.segmentation import segment

    pm, m = prepared[0], maps[0]
    patches = segment(m.points_xyz, m.times_s, pm.config.segmentation)
    graph = build_graph(patches, m.points_xyz, pm.config.graph)
    assert np.array_equal(graph.edges, pm.graph.edges)
    node, edge, node_names, edge_names, _ = _stage1_features(patches, m.points_xyz, m.times_s, graph, pm.config)
    assert node_names == pm.node_feature_names and edge_names == pm.edge_feature_names
    assert np.array_equal(node, pm.node_features)
    assert np.array_equal(edge, pm.edge_features)
    assert {"segment", "hulls", "graph", "features", "layers"} <= set(pm.timings_s)


def test_serial_prepare_gives_the_same_features(maps, prepared, monkeypatch):
    # MAPQUALITY_SERIAL=1 runs the steps in the calling thread (less memory): same features
    from mapquality.pipeline import SERIAL_ENV

    monkeypatch.setenv(SERIAL_ENV, "1")
    pm = prepare(maps[0])
    assert np.array_equal(pm.node_features, prepared[0].node_features)
    assert np.array_equal(pm.edge_features, prepared[0].edge_features)
    assert np.array_equal(pm.untimed_features()[0], prepared[0].untimed_features()[0])


def test_a_map_too_large_to_overlap_runs_serially_with_a_notice(maps, prepared, monkeypatch):
    """Where the overlapped steps would not fit in the free memory, prepare runs them one after
    the other (same features) and says so; where they fit, or the free memory is unknown, it
    overlaps them and says nothing."""
    import threading

    import mapquality.pipeline as pl

    n = maps[0].n_points
    threads: set[str] = set()
    real_segment = pl.segment

    def segment(*args, **kwargs):
        threads.update(t.name for t in threading.enumerate())
        return real_segment(*args, **kwargs)

    monkeypatch.setattr(pl, "segment", segment)
    monkeypatch.setattr(pl, "available_memory_bytes", lambda: n * pl.OVERLAPPED_BYTES_PER_POINT - 1)
    pm = prepare(maps[0])
    assert not any(t.startswith("mapquality-prepare") for t in threads)
    assert any("the steps ran one after the other" in t for t in pm.notices)
    assert np.array_equal(pm.node_features, prepared[0].node_features)
    assert np.array_equal(pm.edge_features, prepared[0].edge_features)
    threads.clear()
    monkeypatch.setattr(pl, "available_memory_bytes", lambda: n * pl.OVERLAPPED_BYTES_PER_POINT)
    pm = prepare(maps[0])
    assert any(t.startswith("mapquality-prepare") for t in threads)
    assert not any("one after the other" in t for t in pm.notices)


def test_the_serial_notice_says_what_is_needed_and_free():
    from mapquality.pipeline import serial_notice

    gb = 1024**3
    assert serial_notice(10_000_000, None) is None
    assert serial_notice(10_000_000, 8 * gb) is None
    assert serial_notice(40_000_000, 16 * gb) == (
        "the steps ran one after the other, not overlapped on two threads: overlapped they would need "
        "about 18.6 GB beside the map, and 16.0 GB is free")
    assert serial_notice(40_000_000, 8 * gb).endswith(
        "; even so they need about 11.2 GB and may run out of memory (classify it in tiles: --tile 100)")


def test_prepare_reports_a_failing_worker_step_instead_of_hanging(maps, monkeypatch):
    # the features' noise sigma is computed on a worker thread and awaited by the features step:
    # a failure there must reach the caller
    import threading

    import mapquality.pipeline as pl

    def broken(*args, **kwargs):
        raise RuntimeError("sigma step failed")

    monkeypatch.setattr(pl, "same_instant_sigma", broken)
    raised: list[BaseException] = []

    def run() -> None:
        try:
            prepare(maps[0])
        except BaseException as exc:  # noqa: BLE001  (the test inspects it)
            raised.append(exc)

    th = threading.Thread(target=run, daemon=True)  # a hang must not keep pytest from exiting
    th.start()
    th.join(timeout=120)
    assert not th.is_alive(), "prepare hung on a failed worker step"
    assert len(raised) == 1 and "sigma step failed" in str(raised[0])


def test_untimed_features_are_computed_once_for_concurrent_callers(prepared, monkeypatch):
    import copy
    import pickle
    import threading
    import time

    from mapquality import pipeline

    pm = copy.copy(prepared[0])  # a copy: its own cache and lock
    pm._untimed = None
    calls = []
    real = pipeline._stage1_features

    def slow(*args, **kwargs):
        calls.append(1)
        time.sleep(0.2)
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline, "_stage1_features", slow)
    out = []
    threads = [threading.Thread(target=lambda: out.append(pm.untimed_features())) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1
    assert all(o[0] is out[0][0] for o in out)
    again = pickle.loads(pickle.dumps(pm))  # the lock is not pickled; the copy gets a new one
    assert np.array_equal(again.untimed_features()[0], out[0][0]) and len(calls) == 1


@pytest.fixture(scope="module")
def model(prepared):
    return MapQualityModel().fit(prepared[:2])


@pytest.mark.slow
def test_trained_model_generalises_to_an_unseen_seed(model, prepared):
    # Floors sit a little under what the method measures on this split (3-class balanced accuracy
    # 0.61, stage-1 balanced 0.78, accuracy 0.92): a regression fails, chance (0.33 / 0.5) fails.
    pm = prepared[2]
    pred = model.predict(pm)
    truth = pm.point_labels_to_patch(pm.pmap.labels)
    s = scores(truth, pred.patch_pred)
    s1 = scores(np.where(truth == 1, 1, 2) * (truth > 0), np.where(pred.patch_pred == 1, 1, 2))
    assert set(np.unique(truth)) >= {1, 2, 3}
    assert s["balanced_accuracy"] >= 0.58, s
    assert s1["balanced_accuracy"] >= 0.72, s1
    assert s["accuracy"] >= 0.78, s
    # points follow their patch's label; points in no patch get 0
    assign = pm.patches.assignment
    assert np.array_equal(pred.point_pred[assign >= 0], pred.patch_pred[assign[assign >= 0]])
    assert np.all(pred.point_pred[assign < 0] == 0)
    assert np.all((pred.patch_confidence >= 0) & (pred.patch_confidence <= 1))


def test_model_json_round_trip_is_exact(model, prepared, tmp_path):
    path = tmp_path / "m.json"
    model.save(path)
    loaded = MapQualityModel.load(path)
    assert loaded.to_json() == json.loads(path.read_text())
    assert json.dumps(loaded.to_json(), sort_keys=True) == json.dumps(model.to_json(), sort_keys=True)
    a, b = model.predict(prepared[2]), loaded.predict(prepared[2])
    assert np.array_equal(a.patch_pred, b.patch_pred)
    assert np.array_equal(a.patch_confidence, b.patch_confidence)


def test_kept_pair_distances_give_the_same_predictions_and_fits(model, prepared):
    # stage 2's graphs (in every prediction and training fit) are cut from the prepared map's
    # kept pair distances: the same labels, confidences and fitted weights as built afresh
    import copy

    pm = prepared[2]
    assert pm.graph_cache is not None
    fresh = copy.copy(pm)
    fresh.graph_cache = None
    a, b = model.predict(pm), model.predict(fresh)
    assert np.array_equal(a.patch_pred, b.patch_pred)
    assert np.array_equal(a.patch_confidence, b.patch_confidence, equal_nan=True)
    m1 = MapQualityModel(model.config).fit([pm], spatial_stage=False)
    m2 = MapQualityModel(model.config).fit([fresh], spatial_stage=False)
    assert m1.stage2_.crf.to_dict()["node_weights"] == m2.stage2_.crf.to_dict()["node_weights"]


def test_refit_gives_the_same_model(model, prepared):
    again = MapQualityModel().fit(prepared[:2])
    assert again.to_json()["stage1"] == model.to_json()["stage1"]
    assert again.to_json()["stage2"] == model.to_json()["stage2"]


def test_the_labels_do_not_depend_on_the_clocks_origin(maps):
    """The same map stamped on a ROS clock (1.7e9 s since the epoch) gets the same labels and
    the same time windows (from the start) as with its recording starting at 0: only time
    differences may matter. (A cell without a layer of its own once measured its copy's time
    gap from 0 on the map's clock.)"""
    from mapquality.pipeline import default_model_path, time_windows

    bundled = MapQualityModel.load(default_model_path())
    m = maps[2]
    runs = []
    for origin in (0.0, 1.7e9):
        shifted = type(m)(points_xyz=m.points_xyz, times_s=m.times_s - m.times_s.min() + origin)
        _, pred, pm = classify_map(shifted, bundled)
        runs.append((pred, [w["from_start_s"] for w in time_windows(pm, pred)]))
    (a, wa), (b, wb) = runs
    np.testing.assert_array_equal(a.patch_pred, b.patch_pred)
    np.testing.assert_allclose(a.p_suspicious, b.p_suspicious, atol=1e-4)
    assert wa == wb and len(wa) > 0


def test_map_without_time_runs_stage1_with_a_notice(model, maps):
    m = maps[2]
    no_time = type(m)(points_xyz=m.points_xyz, fields=dict(m.fields), source="no-time")
    out, pred, pm = classify_map(no_time, model)
    assert pm.t_min_s is None
    assert any("time" in n for n in pred.notices)
    # ... and says how to get time for a map made of scans
    assert any("stage 2 (loop closure vs local error) needs it" in n and "mapquality assemble" in n
               for n in pred.notices)
    # trained on maps with time, the model keeps a spatial-only stage 1 for maps without it
    assert model.stage1_spatial_ is not None
    sp = model.stage1_spatial_
    assert sp.transform.mean_.shape[0] == len(sp.node_names)
    assert pred.stage1_features.shape[1] == sp.transform.n_outputs
    assert len(model.stage1_.node_names) == pm.node_features.shape[1]
    assert set(np.unique(pred.patch_pred)) <= {1, 2}
    assert out.fields["pred"].dtype == np.uint8 and out.fields["patch"].dtype == np.int32


def test_a_recording_far_shorter_than_the_training_ones_gets_the_spatial_stage_1(model, maps, tmp_path):
    from mapquality.pipeline import SHORT_RECORDING_SHARE

    spans = [float(m.times_s.max() - m.times_s.min()) for m in maps[:2]]
    assert model.training_recording_s_ == round(min(spans), 3)
    # kept in the model file
    model.save(tmp_path / "m.json")
    assert MapQualityModel.load(tmp_path / "m.json").training_recording_s_ == model.training_recording_s_
    m = maps[2]
    t0 = float(m.times_s.min())

    def squeezed(span_s: float):
        times = t0 + (m.times_s - t0) * (span_s / float(m.times_s.max() - t0))
        return type(m)(points_xyz=m.points_xyz, times_s=times, fields=dict(m.fields), source="squeezed")

    no_time = type(m)(points_xyz=m.points_xyz, fields=dict(m.fields), source="no-time")
    limit = SHORT_RECORDING_SHARE * model.training_recording_s_
    short = model.predict(squeezed(0.5 * limit))
    assert any("geometry alone" in n for n in short.notices)
    # stage 1 is exactly what the same map without time gets; stage 2 still runs (it has time)
    bare = model.predict(no_time)
    assert np.array_equal(short.p_suspicious, bare.p_suspicious)
    assert np.array_equal(short.patch_pred >= 2, bare.patch_pred >= 2)
    assert np.isfinite(short.p_loop[short.patch_pred >= 2]).all()
    # at the limit the timed stage 1 runs, without the notice
    longer = model.predict(squeezed(1.01 * limit))
    assert not any("geometry alone" in n for n in longer.notices)
    assert not np.array_equal(longer.p_suspicious, bare.p_suspicious)
    # a model that does not know its training recordings (older files) keeps the timed stage
    older = MapQualityModel.from_json({**model.to_json(), "training_recording_s": None})
    assert not any("geometry alone" in n for n in older.predict(squeezed(0.5 * limit)).notices)


def test_evaluate_map_has_design_keys(model, maps, prepared):
    res = evaluate_map(maps[2], model)
    for key in ("accuracy", "balanced_accuracy", "confusion", "confusion_paper", "n_patches", "point_accuracy"):
        assert key in res
    cm = np.array(res["confusion"])
    assert cm.shape == (3, 3)
    # the figures are of one confusion: accuracy its diagonal, each recall its row
    assert res["accuracy"] == pytest.approx(np.trace(cm) / cm.sum())
    assert cm.sum() == res["n_patches_with_truth"] <= res["n_patches"]
    for k, name in enumerate(("plausible", "local error", "loop closure")):
        if cm[k].sum():
            assert res["per_class"][name]["recall"] == pytest.approx(cm[k, k] / cm[k].sum())
    # and the noise the patches were cut with
    assert res["sigma_m"] == prepared[2].patches.sigma_m and res["sigma_source"] == prepared[2].patches.sigma_source
    json.dumps(res)


def test_points_repeated_exactly_are_told() -> None:
    from mapquality.pipeline import duplicate_notice
    from mapquality.pointmap import PointMap

    rng = np.random.default_rng(0)
    xyz = rng.uniform(0, 10, (1000, 3))
    assert duplicate_notice(PointMap(points_xyz=xyz)) is None
    twice = np.concatenate([xyz, xyz[:30]])
    note = duplicate_notice(PointMap(points_xyz=twice))
    assert note is not None and note.startswith(
        "30 of the map's 1,030 points (3%) repeat another point exactly (the same coordinates):")
    assert duplicate_notice(PointMap(points_xyz=np.concatenate([xyz, xyz[:5]]))) is None  # under 1%
    # with time, a point seen again later at the same spot is no duplicate
    t = np.arange(1030, dtype=np.float64)
    assert duplicate_notice(PointMap(points_xyz=twice, times_s=t)) is None
    note = duplicate_notice(PointMap(points_xyz=twice, times_s=np.r_[t[:1000], t[:30]]))
    assert note is not None and "(the same coordinates and time)" in note


def test_training_needs_both_stage1_classes(prepared):
    pm = prepared[0]
    only_plausible = np.where(pm.pmap.labels > 0, 1, 0).astype(np.uint8)
    with pytest.raises(TrainingDataError, match="both kinds"):
        MapQualityModel().fit([pm], [only_plausible])
    with pytest.raises(TrainingDataError, match="no labels"):
        MapQualityModel().fit([type(pm.pmap)(points_xyz=pm.pmap.points_xyz)])


def test_unfitted_and_bad_model_files(tmp_path, prepared):
    with pytest.raises(NotFittedError):
        MapQualityModel().predict(prepared[0])
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ModelFormatError, match="not valid JSON"):
        MapQualityModel.load(bad)
    bad.write_text(json.dumps({"format": "mapquality-model", "format_version": 99}))
    with pytest.raises(ModelFormatError, match="version 99"):
        MapQualityModel.load(bad)
    with pytest.raises(ModelFormatError, match="not found"):
        MapQualityModel.load(tmp_path / "missing.json")


@pytest.mark.parametrize("edit, says", [
    (lambda m: m["stage1"]["transform"]["mean"].__setitem__(0, float("nan")), "mean has non-finite values"),
    (lambda m: m["stage1"]["transform"]["scale"].__setitem__(3, 0.0), "scale has values <= 0"),
    (lambda m: m["stage1"]["transform"]["offsets"].__setitem__(1, float("inf")), "offsets has non-finite"),
    (lambda m: m["stage1_spatial"]["transform"]["thresholds"][0].__setitem__(0, float("nan")), "thresholds"),
    (lambda m: m["stage2"]["transform"].__setitem__("clip", -1.0), "clip must be finite"),
    (lambda m: m.__setitem__("training_recording_s", float("nan")), "training_recording_s must be seconds"),
    (lambda m: m.__setitem__("version", 2.7), "version must be a whole number"),
])
def test_a_damaged_model_file_is_refused_not_used(tmp_path, edit, says):
    """A hand-edited or damaged model file (non-finite feature statistics, a zero scale, a bad
    clip or recording length, a fractional version) is refused with what is wrong: it used to
    classify quietly differently (non-finite values read as 0)."""
    from mapquality.pipeline import default_model_path

    data = json.loads(default_model_path().read_text())
    edit(data)
    (tmp_path / "m.json").write_text(json.dumps(data))
    with pytest.raises(ModelFormatError, match=says):
        MapQualityModel.load(tmp_path / "m.json")


def test_a_model_whose_features_are_not_this_versions_is_refused(tmp_path, model, prepared):
    """A model of another version's features (one renamed here) is refused when used, with what
    to do, not applied to columns that mean something else."""
    data = json.loads(json.dumps(model.to_json()))
    data["stage1"]["node_feature_names"][1] = "a_feature_of_another_version"
    (tmp_path / "m.json").write_text(json.dumps(data))
    m = MapQualityModel.load(tmp_path / "m.json")
    with pytest.raises(ModelFormatError, match="stage 1 features do not match this version's.*unknown: "
                                                "a_feature_of_another_version.*retrain it"):
        m.predict(prepared[2])


def test_config_round_trip_and_validation():
    cfg = PipelineConfig(flavour="paper")
    assert PipelineConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ModelFormatError, match="unknown settings"):
        PipelineConfig.from_dict({"crf": {"nonsense": 1}})
    with pytest.raises(ValueError):
        PipelineConfig(flavour="other")  # type: ignore[arg-type]


def test_report_gives_the_copy_behind_each_patch(model, prepared):
    from mapquality.pipeline import report

    pm = prepared[2]
    rows = report(pm, model.predict(pm), model)["patches"]
    lay = pm.layers
    assert [r["copy_share"] for r in rows] == [round(float(v), 4) for v in lay.doubled_share]
    for r, share, off, gap in zip(rows, lay.doubled_share, lay.doubled_offset_m, lay.doubled_gap_median_s):
        assert (r["copy_offset_m"] is None) == (share == 0)
        if r["copy_offset_m"] is not None:
            assert r["copy_offset_m"] == round(float(off), 4) > 0
        assert r["copy_gap_s"] == (round(float(gap), 3) if np.isfinite(gap) else None)
    assert any(r["copy_offset_m"] is not None and r["copy_gap_s"] is not None for r in rows)
    json.dumps(rows, allow_nan=False)  # plain JSON: no NaN, no numpy types


def test_rank_suspicious_puts_the_most_suspicious_points_first(model, prepared):
    import dataclasses

    from mapquality.pipeline import rank_suspicious

    pm = prepared[2]
    pred = model.predict(pm)
    n = pm.patches.n_points
    big, mid, small = (int(p) for p in np.argsort(-n, kind="stable")[[0, 10, 20]])
    labels = np.ones(pm.n_patches, dtype=np.uint8)
    labels[[big, mid, small]] = [2, 3, 2]
    p_susp = np.zeros(pm.n_patches)
    p_susp[[big, mid, small]] = [0.01, 0.9, 1.0]  # the biggest is flagged at the margin
    ranked = rank_suspicious(dataclasses.replace(pred, patch_pred=labels, p_suspicious=p_susp), pm.patches)
    weight = {p: n[p] * p_susp[p] for p in (big, mid, small)}
    assert ranked.tolist() == sorted(weight, key=lambda p: (-weight[p], p))
    assert ranked[-1] == big  # the biggest, flagged at the margin, weighs least here
    assert set(ranked.tolist()) == {big, mid, small}  # plausible patches are not ranked
    none = dataclasses.replace(pred, patch_pred=np.ones(pm.n_patches, dtype=np.uint8))
    assert rank_suspicious(none, pm.patches).size == 0


def test_stage1_weights_keep_their_physical_sign(model):
    """With ``CrfConfig.stage1_signs`` (the default) every stage-1 weight of a feature in
    STAGE1_SIGNS, its steps included, is on that feature's side, in both stage-1 models; a
    model file from before the setting was trained without it and loads so."""
    from mapquality.pipeline import STAGE1_SIGNS

    assert model.config.crf.stage1_signs
    for st in (model.stage1_, model.stage1_spatial_):
        sign = np.array([STAGE1_SIGNS.get(n, 0) for n in st.node_names])[st.transform.column_parents()]
        w = st.crf.node_weights_[:-1]
        assert (sign != 0).sum() > 20 and np.all(w[sign > 0] >= 0) and np.all(w[sign < 0] <= 0)
        assert np.any(w[sign == 0] < 0) and np.any(w[sign == 0] > 0)  # the others stay free
    legacy = PipelineConfig().to_dict()
    del legacy["crf"]["stage1_signs"]
    assert PipelineConfig.from_dict(legacy).crf.stage1_signs is False
    assert PipelineConfig.from_dict(PipelineConfig().to_dict()).crf.stage1_signs is True


def test_stage1_unused_features_get_no_weight_and_are_kept_in_the_model_file(prepared, tmp_path):
    """``CrfConfig.stage1_unused``: those features' stage-1 weights, steps included, are exactly 0
    in both stage-1 models (the others still learnt), and the setting survives the model file."""
    import dataclasses

    unused = ("doubled_share", "local_thickness")
    cfg = dataclasses.replace(PipelineConfig(), crf=dataclasses.replace(CrfConfig(), stage1_unused=unused))
    m = MapQualityModel(cfg).fit(prepared[:2])
    for st in (m.stage1_, m.stage1_spatial_):
        held = np.isin(np.array(st.node_names)[st.transform.column_parents()], unused)
        w = st.crf.node_weights_[:-1]
        assert held.sum() >= 2 and np.all(w[held] == 0.0) and np.count_nonzero(w[~held]) > 20
    m.save(tmp_path / "m.json")
    assert MapQualityModel.load(tmp_path / "m.json").config.crf.stage1_unused == unused


def test_bundled_models_by_name(tmp_path, monkeypatch):
    """``--model default`` / ``--model aerial`` name the shipped models unless a file of that
    name is here; both load, and the airborne one leaves out the roughness features."""
    from mapquality.pipeline import BUNDLED_MODELS, default_model_path, model_path

    assert model_path(None) == default_model_path() == model_path("default")
    aerial = model_path("aerial")
    assert aerial.name == BUNDLED_MODELS["aerial"] and aerial.parent == default_model_path().parent
    assert "local_thickness" in MapQualityModel.load(aerial).config.crf.stage1_unused
    assert MapQualityModel.load(default_model_path()).config.crf.stage1_unused == ()
    # both know how long their shortest training recording was (synthetic drives of minutes,
    # flights of ten), so a recording of a few scans gets the spatial stage 1
    assert 100.0 < MapQualityModel.load(default_model_path()).training_recording_s_ < 400.0
    assert 400.0 < MapQualityModel.load(aerial).training_recording_s_ < 1000.0
    # a LAS file classified with the street-level model gets a hint; not with the airborne one
    from mapquality.pointmap import PointMap

    las = PointMap(np.zeros((2, 3)), metadata={"format": "las/1.4/pf6"})
    (hint,) = MapQualityModel.load(default_model_path())._model_choice_notices(las)
    assert "--model aerial" in hint
    assert MapQualityModel.load(aerial)._model_choice_notices(las) == []
    assert MapQualityModel.load(default_model_path())._model_choice_notices(PointMap(np.zeros((2, 3)))) == []
    monkeypatch.chdir(tmp_path)
    (tmp_path / "aerial").write_text("{}")
    assert model_path("aerial") == Path("aerial")  # a file of that name wins
    assert model_path(tmp_path / "x.json") == tmp_path / "x.json"


def test_model_files_keep_the_same_pose_window_they_were_trained_with(maps, monkeypatch):
    """``layers.same_pose_s`` is saved with the model; a file from before the setting existed was
    trained with 0.3 s and loads with it; prepare hands the model's value to the evidence."""
    import mapquality.pipeline as pl
    from mapquality.config import LEGACY_SAME_POSE_S, LayerConfig

    assert PipelineConfig().layers.same_pose_s == 0.05
    legacy = PipelineConfig().to_dict()
    del legacy["layers"]
    assert PipelineConfig.from_dict(legacy).layers.same_pose_s == LEGACY_SAME_POSE_S == 0.3
    # the sparse-copy rule came later: files without it were trained with the cell rule alone
    assert PipelineConfig.from_dict(legacy).layers.sparse_layers is False
    assert PipelineConfig.from_dict({"layers": {"same_pose_s": 0.05}}).layers.sparse_layers is False
    assert PipelineConfig().layers.sparse_layers is True
    assert PipelineConfig.from_dict(PipelineConfig().to_dict()).layers.sparse_layers is True
    assert PipelineConfig.from_dict(PipelineConfig().to_dict()).layers.same_pose_s == 0.05
    with pytest.raises(ModelFormatError, match="same_pose_s"):
        PipelineConfig.from_dict({"layers": {"same_pose_s": -1}})
    seen: list[float] = []
    real = pl.second_layer_stats

    def spy(*args, **kwargs):
        seen.append((kwargs["same_pose_s"], kwargs["sparse_layers"]))
        return real(*args, **kwargs)

    monkeypatch.setattr(pl, "second_layer_stats", spy)
    prepare(maps[0], PipelineConfig(layers=LayerConfig(same_pose_s=0.2, sparse_layers=False)))
    assert seen == [(0.2, False)]


def test_a_time_field_that_is_no_clock_is_treated_as_no_time(model, maps):
    """A LAS file whose gps_time was never filled in: one value for every point. The map is
    classified as a map without time (spatial-only stage 1, no stage 2), the user is told why,
    and the values are not lost: the written map keeps its time, the prepared one a plain field."""
    from mapquality.pointmap import PointMap

    m = maps[0]
    const = PointMap(m.points_xyz, np.full(m.n_points, 7.5), fields=dict(m.fields), time_field="gps_time")
    out, pred, pm = classify_map(const, model)
    untimed = classify_map(PointMap(m.points_xyz, None, fields=dict(m.fields)), model)[1]
    np.testing.assert_array_equal(pred.patch_pred, untimed.patch_pred)
    assert pm.pmap.times_s is None and np.all(pm.pmap.fields["time"] == 7.5)
    assert np.all(out.times_s == 7.5)
    assert any("'gps_time' holds one value for every point" in n for n in pred.notices)
    trained = MapQualityModel(model.config).fit([const], [m.labels])
    assert trained.stage2_ is None and any("no clock" in n for n in trained.notices_)


@pytest.mark.parametrize("kind", ["no patch", "one patch"])
def test_maps_with_no_patch_graph_classify(model, kind):
    """Vegetation gives no patch at all, one small wall a patch without neighbours: both classify
    (everything plausible or unassigned), with and without time, instead of failing on an empty
    edge array."""
    from mapquality.pointmap import PointMap

    rng = np.random.default_rng(5)
    if kind == "no patch":
        pts = rng.uniform(0, 3, size=(3000, 3))
    else:
        u, v = rng.uniform(0, 2, size=(2, 3000))
        pts = np.column_stack([u, np.full(3000, 1.0) + rng.normal(0, 0.005, 3000), v])
    for times in (np.linspace(0, 1, len(pts)), None):
        m = PointMap(points_xyz=pts, times_s=times, source=kind)
        out, pred, pm = classify_map(m, model)
        assert pm.n_patches == (0 if kind == "no patch" else 1)
        if kind == "no patch":  # the user is told what the method needs
            assert any("no plane patch was found in 3,000 points" in n for n in pred.notices)
        if kind == "one patch":  # 5 mm of noise: the user is told the 1 cm floor was used
            assert pm.patches.sigma_source == "floor"
            assert any("sigma_floor_m" in n and "--sigma" in n for n in pred.notices)
        assert len(pm.graph.edges) == 0
        assert pm.edge_features.shape == (0, len(pm.edge_feature_names))
        assert set(np.unique(out.fields["pred"])) <= {0, 1}


def test_a_loop_closure_window_names_an_other_end_built_where_its_data_is(prepared):
    """On the small seed-4 map the bundled model flags a revisit: its loop-closure window names
    the other end of the loop, a time outside the window, and the data built then lies where the
    window's flagged data lies (the two stretches a loop closure should have matched)."""
    from scipy.spatial import cKDTree

    from mapquality.pipeline import default_model_path, time_windows

    pm = prepared[1]
    pred = MapQualityModel.load(default_model_path()).predict(pm)
    loops = [w for w in time_windows(pm, pred) if w["label"] == 3 and w["revisited_s"] is not None]
    assert loops, "expected a loop-closure window with its other end on this map"
    x, t = pm.pmap.points_xyz, pm.pmap.times_s
    for w in loops:
        assert not (w["start_s"] <= w["revisited_s"] <= w["end_s"])
        assert t.min() <= w["revisited_s"] <= t.max()
        mine = (pred.point_pred == 3) & (t >= w["start_s"]) & (t <= w["end_s"])
        then = np.abs(t - w["revisited_s"]) <= 5.0
        d, _ = cKDTree(x[then]).query(x[mine], distance_upper_bound=1.0)
        assert np.isfinite(d).mean() > 0.9  # 0.99 here; 0.00-0.03 at most other times of the map


def test_a_map_whose_time_restarts_every_scan_is_classified_without_time(maps, model):
    """The same map with each point's time replaced by its offset within its 0.1 s scan (in scan
    order, as an accumulated map saved scan by scan): treated as a map without time, the offsets
    kept as a field, a notice that says why and what to do; info says it too."""
    from mapquality.pointmap import PointMap
    from mapquality.summary import describe_map, format_summary

    m = maps[0]
    order = np.argsort(m.times_s, kind="stable")
    t = m.times_s[order]
    offsets = t - np.floor(t / 0.1) * 0.1
    sawtooth = PointMap(m.points_xyz[order], offsets, fields={k: v[order] for k, v in m.fields.items()},
                        time_field="time", source="sawtooth")
    pm = prepare(sawtooth, model.config)
    assert pm.pmap.times_s is None and pm.t_min_s is None
    np.testing.assert_array_equal(pm.pmap.fields["time"], offsets)
    assert any("starts again" in n and "not one clock" in n for n in pm.notices)
    assert "offsets within each scan, no clock" in format_summary(describe_map(sawtooth))


def test_the_summary_gives_the_noise_and_says_which_flags_are_at_the_margin():
    from mapquality.summary import classification_lines, patch_line

    row = {"patch": 7, "pred": 2, "p_suspicious": 0.36, "p_loop": 0.16, "n_points": 540, "centroid": [20.0, 58.0, 2.9]}
    assert patch_line(row) == ("patch 7: local error (p(suspicious) 0.36: flagged at the margin, p(loop closure) 0.16), "
                               "540 points at (20.0, 58.0, 2.9)")
    assert ": flagged at the margin" not in patch_line({**row, "p_suspicious": 0.5})
    assert ": flagged at the margin" not in patch_line({**row, "pred": 1, "p_suspicious": 0.2})
    rep = {"n_patches": 3, "patch_counts": {"1": 2, "2": 1, "3": 0}, "sigma_m": 0.0461, "sigma_source": "estimated"}
    assert classification_lines(rep, [])[0] == ("3 patches (noise sigma 4.6 cm, estimated): 2 plausible, 1 local error, "
                                                "0 loop closure")


def test_a_map_mostly_in_no_patch_says_the_rest_is_not_judged():
    from mapquality.patches import build_patches
    from mapquality.pipeline import few_in_patches_notice

    xyz = np.random.default_rng(0).uniform(0, 10, (1000, 3))
    assign = np.full(1000, -1)
    assign[:300] = 0
    note = few_in_patches_notice(build_patches(xyz, assign, hulls=False))
    assert note is not None and note.startswith("only 30% of the map's points are in a plane patch; the other 700 ")
    assign[:500] = 0
    assert few_in_patches_notice(build_patches(xyz, assign, hulls=False)) is None
