"""The inspector's data, independent of viser: the loaded map, its prediction, hand labels, models.

One :class:`MapSession` per loaded map; :func:`retrain` learns a new model from hand labels with
spatial-block validation. The server (app/server.py) only wires these to the browser.
"""

from __future__ import annotations

import copy
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mapquality.errors import TrainingDataError
from mapquality.labels import LABEL_SHORT_NAMES
from mapquality.labelstore import LabelStore
from mapquality.per_scan import scan_field
from mapquality.pointmap import PointMap

logger = logging.getLogger(__name__)

Progress = Callable[[str, float], None]


def _noop(stage: str, frac: float) -> None:
    return None


def spatial_block_folds(centroids_xy: np.ndarray, n_folds: int = 3, grid: int = 4) -> np.ndarray:
    """Assign patches to validation folds by spatial block, so neighbours rarely cross folds.

    The XY bounding box of the centroids is cut into ``grid`` x ``grid`` blocks; block (i, j) goes to
    fold ``(i + j) % n_folds`` (diagonal stripes), so each fold holds blocks spread over the whole
    map and most of a patch's neighbours share its block, hence its fold.

    Args:
        centroids_xy: (P, 2) float metres.
        n_folds: >= 2.
        grid: blocks per axis, >= 2.

    Returns:
        (P,) int64 fold id in 0..n_folds-1.
    """
    if n_folds < 2 or grid < 2:
        raise ValueError(f"n_folds and grid must be >= 2, found {n_folds} and {grid}")
    c = np.asarray(centroids_xy, dtype=np.float64).reshape(-1, 2)
    if c.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    lo, hi = c.min(axis=0), c.max(axis=0)
    span = np.where(hi > lo, hi - lo, 1.0)
    ij = np.minimum(((c - lo) / span * grid).astype(np.int64), grid - 1)
    return ((ij[:, 0] + ij[:, 1]) % n_folds).astype(np.int64)


def estimate_spacing(points_xyz: np.ndarray, sample: int = 20_000, seed: int = 0) -> float:
    """Typical distance (metres) between neighbouring points of a surface-like cloud.

    That is 1 / sqrt(areal density). Up to ``sample`` points: the median nearest-neighbour
    distance (exact for regular sampling). More: a uniform subsample of ``sample`` points is close to
    a 2-D Poisson process, whose median nearest-neighbour distance is sqrt(ln 2 / pi) / sqrt(density),
    so its median is divided by sqrt(ln 2 / pi) and scaled by sqrt(sample / N). Cheap on millions of
    points; used to size the displayed points.

    Args:
        points_xyz: (N, 3) float metres.

    Returns:
        Spacing in metres (> 0); 1.0 for fewer than 2 points.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
    n = pts.shape[0]
    if n < 2:
        return 1.0
    sub = n > sample
    if sub:
        pts = pts[np.random.default_rng(seed).choice(n, sample, replace=False)]
    d, _ = cKDTree(pts).query(pts, k=2)
    nn = d[:, 1][d[:, 1] > 0]
    if nn.size == 0:
        return 1.0
    m = float(np.median(nn))
    return m / np.sqrt(np.log(2.0) / np.pi) * np.sqrt(sample / n) if sub else m


@dataclass
class RetrainResult:
    """What a retrain produced.

    Attributes:
        model: the new model, fitted on all hand labels.
        evaluation: :func:`mapquality.evaluation.evaluate_patches` of the spatial-block validation
            (held-out predictions of the labelled patches of this map).
        n_validated: labelled patches that got a held-out prediction.
        n_changed: patches of this map whose predicted label differs from the previous model's.
        prediction: the new model's prediction on this map.
        notices: plain sentences (folds skipped, stage 2 not trained ...).
        seconds: wall time of the whole retrain (final fit, prediction, validation).
        fit_seconds: wall time until the final model and its prediction existed (``on_fitted``).
        before: :func:`mapquality.evaluation.evaluate_patches` of the model before the retrain on
            the same validated patches (its prediction as shown), or None when there was none:
            whether the retrain beats what the map had. (A model retrained on this map before
            has seen some of these labels, so it is favoured; the bundled model has seen none.)
    """

    model: Any
    evaluation: dict[str, Any]
    n_validated: int
    n_changed: int
    prediction: Any
    notices: list[str] = field(default_factory=list)
    seconds: float = 0.0
    fit_seconds: float = 0.0
    before: dict[str, Any] | None = None


def _keep_stage2(model: Any, previous: Any) -> bool:
    """Give ``model`` the ``previous`` model's stage 2 when it has none of its own; True if so."""
    if model.stage2_ is not None or previous is None or getattr(previous, "stage2_", None) is None:
        return False
    model.stage2_ = copy.deepcopy(previous.stage2_)
    return True


def _keep_airborne_spatial_stage(model: Any, previous: Any) -> bool:
    """An airborne ``previous`` model's spatial-only stage 1 (the street model's, see
    ``scripts/train_aerial_model.py``: one learnt from the airborne surveys without their time
    flooded real surveys) goes to ``model``, learnt with time and without a spatial stage of its
    own (:func:`retrain` does not learn one then); True if so."""
    from mapquality.pipeline import trained_on_aerial

    if (not trained_on_aerial(previous) or getattr(previous, "stage1_spatial_", None) is None
            or getattr(model, "training_recording_s_", None) is None):  # learnt without time: none needed
        return False
    model.stage1_spatial_ = copy.deepcopy(previous.stage1_spatial_)
    return True


def retrain(
    prepared: Any,
    point_labels: np.ndarray,
    old_patch_pred: np.ndarray | None,
    *,
    extra: Sequence[tuple[Any, np.ndarray]] = (),
    config: Any = None,
    n_folds: int = 3,
    progress: Progress | None = None,
    provenance: dict[str, Any] | None = None,
    on_fitted: Callable[[Any, Any], None] | None = None,
    keep_stage2_of: Any = None,
) -> RetrainResult:
    """Learn a model from hand labels; validate it on spatial blocks of this map.

    The final model is fitted first on every label (this map plus every extra map) and this map is
    predicted with it; ``on_fitted(model, prediction)`` is then called so the caller can show the
    new colours at once. Then, for each fold, the labels of this map's patches in that fold are
    hidden, a model is fitted on the rest (plus every extra map), and the hidden labelled patches
    are predicted. Only the CRFs are refitted: ``prepared`` (segmentation, graph, stage-1
    features) is reused as it is.

    Args:
        prepared: the :class:`mapquality.pipeline.PreparedMap` of this map.
        point_labels: (N,) uint8 hand labels of this map (0 = none).
        old_patch_pred: (P,) uint8 the current model's patch prediction, for ``n_changed``; or None.
        extra: more (PreparedMap, (N_k,) uint8 labels) to train on.
        config: :class:`mapquality.config.PipelineConfig` for the new model (default: the map's).
        n_folds: spatial-block folds.
        progress: callback(stage, fraction) with stages ``"fit"``, ``"predict"``, ``"validate"``;
            fraction is of the whole retrain, in [0, 1].
        provenance: extra provenance fields for the model (e.g. ``version``).
        on_fitted: called with (model, prediction) as soon as the final model exists.
        keep_stage2_of: the current model: when the labels cannot train stage 2 (they hold one
            cause only, or the synthetic airborne surveys, which have no local errors), the new
            model (and every fold's) keeps this model's stage 2 instead of having none, and a
            notice says so. An airborne one also gives the new model its spatial-only stage 1
            (for surveys without time), as the bundled airborne model is made.

    Raises:
        TrainingDataError: too few labels (from the model's ``fit``).
    """
    from mapquality.crf import single_threaded_blas
    from mapquality.evaluation import evaluate_patches
    from mapquality.pipeline import STAGE2_NOT_TRAINED, MapQualityModel, trained_on_aerial

    prog = progress or _noop
    t0 = time.perf_counter()
    cfg = config if config is not None else prepared.config
    labels = np.asarray(point_labels, dtype=np.uint8)
    truth = prepared.point_labels_to_patch(labels)
    if not (truth > 0).any():
        raise TrainingDataError("no hand-labelled patches yet: label some patches first")
    assign = prepared.patches.assignment
    folds = spatial_block_folds(prepared.patches.centroids[:, :2], n_folds)
    held_pred = np.zeros(prepared.n_patches, dtype=np.uint8)
    notices: list[str] = []
    extra_maps = [e[0] for e in extra]
    extra_labels = [np.asarray(e[1], dtype=np.uint8) for e in extra]
    steps = n_folds + 1
    with single_threaded_blas():
        prog("fit", 0.0)
        # an airborne model's spatial-only stage is the previous one's (below): not learnt anew
        model = MapQualityModel(cfg).fit(
            [prepared, *extra_maps], [labels, *extra_labels], provenance=provenance,
            spatial_stage=not trained_on_aerial(keep_stage2_of),
        )
        notices.extend(getattr(model, "notices_", []))
        if _keep_airborne_spatial_stage(model, keep_stage2_of):
            notices.append(f"for surveys without time, stage 1 is the previous model's (v{keep_stage2_of.version}) "
                           "spatial-only stage, as in the bundled airborne model")
        if _keep_stage2(model, keep_stage2_of):
            notices = [n for n in notices if n != STAGE2_NOT_TRAINED]
            notices.append(f"stage 2 (the cause) is the previous model's (v{keep_stage2_of.version}): these "
                           "labels hold patches of one cause only, so the cause was not learnt anew")
        prog("predict", 0.7 / steps)
        pred = model.predict(prepared)
        fit_seconds = time.perf_counter() - t0
        if on_fitted is not None:
            on_fitted(model, pred)
        ok = assign >= 0
        for k in range(n_folds):
            prog("validate", (k + 1) / steps)
            test = (folds == k) & (truth > 0)
            if not test.any():
                continue
            point_in_test = np.zeros(labels.shape[0], dtype=bool)
            point_in_test[ok] = test[assign[ok]]
            train_labels = np.where(point_in_test, 0, labels).astype(np.uint8)
            try:
                # only used on this map (which has its times, or not): no spatial-only stage
                m = MapQualityModel(cfg).fit(
                    [prepared, *extra_maps], [train_labels, *extra_labels], spatial_stage=False
                )
            except TrainingDataError as exc:
                notices.append(f"validation fold {k + 1} skipped: {exc}")
                continue
            _keep_stage2(m, keep_stage2_of)
            held_pred[test] = m.predict(prepared).patch_pred[test]
    validated = (truth > 0) & (held_pred > 0)
    evaluation = evaluate_patches(truth[validated], held_pred[validated])
    before = None
    if old_patch_pred is not None and validated.any():
        before = evaluate_patches(truth[validated], np.asarray(old_patch_pred)[validated])
    n_changed = (
        int((pred.patch_pred != old_patch_pred).sum())
        if old_patch_pred is not None
        else int(pred.patch_pred.size)
    )
    prog("validate", 1.0)
    return RetrainResult(
        model=model,
        evaluation=evaluation,
        n_validated=int(validated.sum()),
        n_changed=n_changed,
        prediction=pred,
        notices=notices,
        seconds=time.perf_counter() - t0,
        fit_seconds=fit_seconds,
        before=before,
    )


class MapSession:
    """One loaded map with its patches, prediction and hand-label store.

    Args:
        map_path: the map file (the label sidecar lives next to it).
        prepared: its :class:`mapquality.pipeline.PreparedMap`.
        prediction: a :class:`mapquality.pipeline.Prediction` of it, or None.
        store: its label store.
        display_budget: at most this many points are sent to the browser (uniform subsample).
    """

    def __init__(
        self,
        map_path: Path,
        prepared: Any,
        prediction: Any,
        store: LabelStore,
        *,
        display_budget: int = 2_000_000,
    ) -> None:
        self.map_path = Path(map_path)
        self.prepared = prepared
        self.prediction = prediction
        self.store = store
        self.lock = threading.RLock()
        pmap: PointMap = prepared.pmap
        n = pmap.n_points
        if n > display_budget:
            self.display_idx = np.sort(np.random.default_rng(0).choice(n, display_budget, replace=False))
        else:
            self.display_idx = np.arange(n)
        self.all_displayed = self.display_idx.size == n
        self.display_xyz = pmap.points_xyz[self.display_idx].astype(np.float32)
        self.point_spacing_m = estimate_spacing(self.display_xyz)
        t = pmap.times_s
        #: the map's last point time minus its first (the time colours' span), None without time
        self.time_span_s = None if t is None or t.size == 0 else float(t.max() - t.min())
        self._hand_patch = np.zeros(prepared.n_patches, dtype=np.uint8)
        self._windows: tuple[Any, list[dict[str, Any]]] | None = None  # (prediction, its time windows)
        self._scans: tuple[Any, dict[str, Any] | None] | None = None  # (prediction, its scan summary)
        self._regions: tuple[Any, list[dict[str, Any]], np.ndarray] | None = None  # (prediction, rows, per point)
        self._hand_version = -1
        self.display_patch = prepared.patches.assignment[self.display_idx]
        # neighbours per patch from the stage-1 graph
        P = prepared.n_patches
        e = np.asarray(prepared.graph.edges, dtype=np.int64).reshape(-1, 2)
        both = np.concatenate([e, e[:, ::-1]]) if e.size else e
        order = np.lexsort((both[:, 1], both[:, 0])) if both.size else np.zeros(0, dtype=np.int64)
        both = both[order]
        self._nb_starts = np.searchsorted(both[:, 0], np.arange(P + 1)) if both.size else np.zeros(P + 1, dtype=np.int64)
        self._nb = both[:, 1] if both.size else np.zeros(0, dtype=np.int64)

    # ------------------------------------------------------------------ derived views
    @property
    def n_patches(self) -> int:
        return int(self.prepared.n_patches)

    def neighbours(self, p: int) -> list[int]:
        return [int(x) for x in self._nb[self._nb_starts[p] : self._nb_starts[p + 1]]]

    def patch_hand_labels(self) -> np.ndarray:
        """(P,) uint8 majority hand label of each patch (0 = none); cached per store version."""
        if self._hand_version != self.store.version:
            self._hand_patch = self.prepared.point_labels_to_patch(self.store.labels)
            self._hand_version = self.store.version
        return self._hand_patch.copy()

    def note_edit(self, point_idx: np.ndarray) -> np.ndarray:
        """Update the cached patch hand labels after one store edit of the points ``point_idx``.

        Only the touched patches are recounted (same rule as
        :meth:`mapquality.pipeline.PreparedMap.point_labels_to_patch`); if the cache missed more
        than this edit, everything is recounted.

        Returns:
            (K,) int64 sorted ids of the touched patches.
        """
        from mapquality.evaluation import majority_labels

        assign = self.prepared.patches.assignment
        a = assign[np.asarray(point_idx, dtype=np.int64)]
        touched = np.unique(a[a >= 0])
        if self._hand_version != self.store.version - 1:
            self.patch_hand_labels()
            return touched
        pts = self.point_indices_of(touched)
        labels = self.store.labels
        self._hand_patch[touched] = majority_labels(
            np.searchsorted(touched, assign[pts]), labels[pts], touched.size)
        self._hand_version = self.store.version
        return touched

    def display_positions_of(self, point_idx: np.ndarray) -> np.ndarray:
        """(K,) int64 positions in the displayed arrays of those of the points ``point_idx`` shown."""
        idx = np.asarray(point_idx, dtype=np.int64).reshape(-1)
        if self.all_displayed:
            return idx
        pos = np.searchsorted(self.display_idx, idx)
        pos = np.minimum(pos, self.display_idx.size - 1)
        return pos[self.display_idx[pos] == idx]

    def point_indices_of(self, patches: np.ndarray) -> np.ndarray:
        """(K,) int64 all point indices (full map) of the given patches."""
        ps = self.prepared.patches
        parts = [ps.indices(int(p)) for p in np.asarray(patches).reshape(-1)]
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)

    def display_mask_of(self, patches: np.ndarray) -> np.ndarray:
        """(D,) bool displayed points in the given patches."""
        sel = np.zeros(self.n_patches + 1, dtype=bool)
        p = np.asarray(patches, dtype=np.int64).reshape(-1)
        sel[p[(p >= 0) & (p < self.n_patches)]] = True
        return sel[np.where(self.display_patch >= 0, self.display_patch, self.n_patches)]

    def copy_points_of(self, patches: Sequence[int] | np.ndarray) -> np.ndarray:
        """(K,) int64 increasing indices (full map) of the points that make the second layer of
        any of ``patches`` (:meth:`mapquality.layers.LayerStats.copy_of`): the copy a flag rests
        on, for the user to look at. Empty without second-layer evidence."""
        lay = self.prepared.layers
        if lay is None:
            return np.zeros(0, dtype=np.int64)
        parts = [lay.copy_of(int(p)) for p in np.asarray(patches, dtype=np.int64).reshape(-1)
                 if 0 <= p < self.n_patches]
        return np.unique(np.concatenate(parts)) if parts else np.zeros(0, dtype=np.int64)

    def display_arrays(self, positions: np.ndarray | None = None) -> dict[str, Any]:
        """Per displayed point: pred, hand, patch, confidence, time, scan (inputs of views.point_colors).

        Args:
            positions: (K,) int positions into the displayed points, or None for all of them.
        """
        pmap = self.prepared.pmap
        pred = self.prediction
        if positions is None:
            if self.all_displayed:  # no gathers: views of the full-map arrays
                idx: Any = slice(None)
                patch = self.display_patch
            else:
                idx, patch = self.display_idx, self.display_patch
        else:
            pos = np.asarray(positions, dtype=np.int64)
            idx, patch = self.display_idx[pos], self.display_patch[pos]
        k = patch.shape[0]
        scan = scan_field(pmap.fields)
        return {
            "pred": pred.point_pred[idx] if pred is not None else np.zeros(k, dtype=np.uint8),
            "hand": self.store.labels[idx],
            "patch": patch,
            "confidence": pred.point_confidence[idx] if pred is not None else np.zeros(k, np.float32),
            "times_s": None if pmap.times_s is None else pmap.times_s[idx],
            "scan": None if scan is None else np.asarray(pmap.fields[scan])[idx],
        }

    def most_uncertain(self, exclude: set[int]) -> int:
        """The least confident patch with no hand label, not in ``exclude``; -1 if none."""
        if self.prediction is None:
            return -1
        conf = np.asarray(self.prediction.patch_confidence, dtype=np.float64).copy()
        conf[self.patch_hand_labels() > 0] = np.inf
        if exclude:
            conf[np.fromiter(exclude, dtype=np.int64)] = np.inf
        p = int(np.argmin(conf)) if conf.size else -1
        return p if p >= 0 and np.isfinite(conf[p]) else -1

    def most_suspicious(self, exclude: set[int]) -> int:
        """The patch predicted suspicious (2 or 3), with no hand label and not in ``exclude``,
        with the most suspicious points (its points times its p(suspicious)); -1 if none. A
        review of the flags starts where most of the map is at stake (as ``classify`` lists
        them)."""
        from mapquality.pipeline import rank_suspicious

        if self.prediction is None:
            return -1
        hand = self.patch_hand_labels()
        for p in rank_suspicious(self.prediction, self.prepared.patches):
            if hand[p] == 0 and int(p) not in exclude:
                return int(p)
        return -1

    def time_windows(self) -> list[dict[str, Any]]:
        """When the flagged data was built (``classify``'s report rows, by start), for the current
        prediction; [] without time or prediction. Computed once per prediction."""
        from mapquality.pipeline import time_windows

        pred = self.prediction
        cached = self._windows
        if cached is not None and cached[0] is pred:
            return cached[1]
        rows = [] if pred is None else (time_windows(self.prepared, pred) or [])
        self._windows = (pred, rows)
        return rows

    def regions(self) -> list[dict[str, Any]]:
        """Where the flagged data is (``classify``'s report ``regions``,
        :func:`mapquality.pipeline.error_regions_of`) for the current prediction, most suspicious
        points first; [] without a prediction. Computed once per prediction."""
        return self._region_data()[0]

    def _region_data(self) -> tuple[list[dict[str, Any]], np.ndarray]:
        from mapquality.pipeline import error_regions_of

        pred = self.prediction
        if self._regions is not None and self._regions[0] is pred:
            return self._regions[1], self._regions[2]
        rows: list[dict[str, Any]] = []
        per_point = np.full(self.prepared.pmap.n_points, -1, dtype=np.int64)
        if pred is not None:
            rows, per_point = error_regions_of(self.prepared, pred)
        self._regions = (pred, rows, per_point)
        return rows, per_point

    def flagged_patches_of_region(self, k: int, *, min_share: float = 0.5) -> np.ndarray:
        """(K,) ids of the flagged patches with most (``min_share``) of their points in region
        ``k`` (an index into :meth:`regions`), by decreasing size."""
        rows, per_point = self._region_data()
        if self.prediction is None or not 0 <= k < len(rows):
            return np.zeros(0, dtype=np.int64)
        return self._patches_mostly_of(per_point == k, np.asarray(self.prediction.patch_pred) > 1, min_share)

    def scan_summary(self) -> dict[str, Any] | None:
        """Which scans (flight lines) hold the flagged data (``classify``'s report ``scans``,
        :func:`mapquality.pipeline.scan_summary`) for the current prediction, its rows likeliest
        wrong first (:func:`mapquality.per_scan.describe_scans`' order) and only those with a flag;
        None for a map without a scan field, or without a prediction. Computed once per prediction."""
        from mapquality.per_scan import likeliest_wrong_first
        from mapquality.pipeline import scan_summary

        pred = self.prediction
        if self._scans is not None and self._scans[0] is pred:
            return self._scans[1]
        summary = None if pred is None else scan_summary(self.prepared, pred)
        if summary is not None:
            summary = {**summary, "scans": likeliest_wrong_first(summary["scans"])}
        self._scans = (pred, summary)
        return summary

    def flagged_patches_of_scan(self, scan: int, *, min_share: float = 0.5) -> np.ndarray:
        """(K,) ids of the flagged patches mostly (``min_share`` of their points) from scan
        ``scan`` of the map's scan field, by decreasing size: that scan's share of the flags,
        without the surfaces of other scans it lies on."""
        summary = self.scan_summary()
        if summary is None or self.prediction is None:
            return np.zeros(0, dtype=np.int64)
        points = np.asarray(self.prepared.pmap.fields[summary["field"]]) == scan
        return self._patches_mostly_of(points, np.asarray(self.prediction.patch_pred) > 1, min_share)

    def _patches_mostly_of(self, points: np.ndarray, candidates: np.ndarray, min_share: float) -> np.ndarray:
        """(K,) ids of the ``candidates`` ((P,) bool) patches with at least ``min_share`` of their
        points among ``points`` ((N,) bool), by decreasing size."""
        ps = self.prepared.patches
        a = ps.assignment
        built = np.bincount(a[(a >= 0) & points], minlength=ps.n_patches)
        ids = np.flatnonzero(candidates & (built >= min_share * np.maximum(ps.n_points, 1)))
        return ids[np.argsort(-ps.n_points[ids], kind="stable")]

    def patches_built_in(self, window: dict[str, Any], *, min_share: float = 0.5) -> np.ndarray:
        """(K,) ids of the patches predicted with ``window``'s label that were mostly (``min_share``
        of their points) built within it: the data a failed scan match or a revisit put there,
        without the surfaces it lies on (built at other times), by decreasing size."""
        t = self.prepared.pmap.times_s
        if t is None or self.prediction is None:
            return np.zeros(0, dtype=np.int64)
        return self._patches_mostly_of((t >= window["start_s"]) & (t <= window["end_s"]),
                                       np.asarray(self.prediction.patch_pred) == window["label"], min_share)

    def patch_info(self, p: int) -> dict[str, Any]:
        """Everything the patch panel shows about patch ``p``."""
        pm = self.prepared
        ps = pm.patches
        pred = self.prediction
        hand = int(self.patch_hand_labels()[p])
        raw = pm.node_features[p]
        tr = pred.stage1_features[p] if pred is not None else np.full(raw.shape, np.nan)
        info: dict[str, Any] = {
            "id": int(p),
            "n_points": int(ps.n_points[p]),
            "pred": int(pred.patch_pred[p]) if pred is not None else 0,
            "pred_name": LABEL_SHORT_NAMES[int(pred.patch_pred[p])] if pred is not None else "–",
            "confidence": float(pred.patch_confidence[p]) if pred is not None else float("nan"),
            "p_suspicious": float(pred.p_suspicious[p]) if pred is not None else float("nan"),
            "p_loop": float(pred.p_loop[p]) if pred is not None else float("nan"),
            "hand": hand,
            "hand_name": LABEL_SHORT_NAMES[hand],
            "time_span": None if ps.time_min is None else (float(ps.time_min[p]), float(ps.time_max[p])),
            "neighbours": self.neighbours(p),
            "features": list(zip(pm.node_feature_names, raw.tolist(), tr.tolist())),
            "centroid": ps.centroids[p].tolist(),
        }
        lay = pm.layers
        if lay is not None:
            # the second-layer evidence in words (views.evidence_sentence): where a copy is and
            # how far, which is what the user checks a flag against
            info["evidence"] = {
                "doubled_share": float(lay.doubled_share[p]),
                "near_share": float(lay.doubled_share_near[p]),
                "loose_share": float(lay.loose_share[p]),
                "offset_m": float(lay.doubled_offset_m[p]),
                "gap_s": float(lay.doubled_gap_median_s[p]),
                "odd_share": float("nan") if lay.odd_share is None else float(lay.odd_share[p]),
                "confirmed_share": float("nan") if lay.confirmed_share is None else float(lay.confirmed_share[p]),
            }
        if pred is not None and pred.stage2_features is not None and np.isfinite(pred.stage2_features[p]).any():
            k = pred.stage2_features.shape[1]
            names = (pred.stage2_feature_names if len(pred.stage2_feature_names) == k
                     else [f"t{j + 1}" for j in range(k)])
            info["stage2_features"] = list(zip(names, pred.stage2_features[p].tolist()))
        return info
