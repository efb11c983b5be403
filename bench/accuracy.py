"""Accuracy of the two-stage classifier on unseen synthetic maps, side by side with baselines.

    .venv/bin/python bench/accuracy.py [--preset paper] [--train 1 2 3] [--test 11 12]

Trains on some synthetic seeds, evaluates on others (patch level; truth = majority label of a
patch's points) and prints, for each method, accuracy, balanced accuracy, the confusion matrix
(rows truth plausible/local/loop, columns prediction) and time:

(a) ours: transformed, standardised features + richer spatial/temporal features, two CRF stages;
(b) paper: raw eq. 5-8 features, one (tied) edge weight per stage;
(c) node-only: ours without edges (logistic regression per stage);
(d) thickness: a no-reference stage-1 baseline (MPV-like: suspicious when a patch's rms
    point-to-plane distance exceeds a threshold chosen on the training maps); no cause, so its
    suspicious patches count as local errors (2); its stage-1 accuracy is the fair comparison;
(e) patch truth: the truth itself as the prediction, scored at point level too -- what a perfect
    patch-level classifier would get there (the points of a mixed patch disagree with it).
(f) bundled: the model shipped with the package (``mapquality/models/default_model.json``, trained on
    seeds 901-905), on the same unseen maps: what a user gets without ``--model``.
(g) bundled aerial: the airborne model shipped with it (``--model aerial``; aerial seeds 906-908),
    the one to compare with on ``--preset aerial``.
(h) boosted trees (stage 1 only; needs scikit-learn, skipped without it): gradient-boosted trees
    on the same stage-1 node features, scikit-learn's defaults, balanced class weights and the
    physical signs as monotone constraints, no edges. Not a product method: it asks whether the
    limit is the CRF's linear node potential or the evidence itself.

For (a), (c) and (h) it also prints where the stage-1 errors are, by the share of a patch's
points that are suspicious (a patch 45% or 55% suspicious is decided by a few points).

For (a) and (f) it also prints how well the probabilities are calibrated (expected calibration
error over 10 bins): stage-1 p(suspicious) against the truth, calibrated and as the class-weighted
fit gives it, and each patch's confidence against its prediction being right.

``--smooth-truth CUBE_M [--smooth-threshold F]`` is a what-if for the truth rule: the labels are
first smoothed over cubes of each true surface (majority, or suspicious at a share F), then
everything runs as above against the smoothed labels.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.special import expit, logit

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import Timer, fmt_cm, synth_map, table  # noqa: E402

from mapquality.config import CrfConfig, PipelineConfig  # noqa: E402
from mapquality.evaluation import scores  # noqa: E402
from mapquality.pipeline import STAGE1_SIGNS, MapQualityModel, default_model_path, model_path, prepare  # noqa: E402


def stage1_scores(truth: np.ndarray, pred: np.ndarray) -> dict:
    t = np.where(truth == 0, 0, np.where(truth == 1, 1, 2))
    p = np.where(pred == 1, 1, 2)
    return scores(t, p)


def point_scores(maps: list, patch_preds: list[np.ndarray]) -> dict:
    """Scores over the points in a patch (each gets its patch's label) against their own labels."""
    t, p = [], []
    for pm, pred in zip(maps, patch_preds):
        a = pm.patches.assignment
        inside = (a >= 0) & (pm.pmap.labels > 0)
        t.append(pm.pmap.labels[inside])
        p.append(np.asarray(pred)[a[inside]])
    return scores(np.concatenate(t), np.concatenate(p))


#: bins of a patch's suspicious share (of its labelled points) for :func:`errors_by_mixedness`
MIX_BINS = (0.0, 0.2, 0.35, 0.5, 0.65, 0.8, 1.0 + 1e-9)


def errors_by_mixedness(maps: list, patch_preds: list[np.ndarray]) -> list[str]:
    """Where the stage-1 errors are: patches binned by the share of their labelled points that
    are suspicious (the truth is the majority, so a patch 45% or 55% suspicious is decided by a
    few points), with the patches and stage-1 errors per bin, and what stage-1 accuracy would be
    with every patch outside 35-65% right."""
    share, wrong = [], []
    for pm, pred in zip(maps, patch_preds):
        a, lab = pm.patches.assignment, pm.pmap.labels
        inside = (a >= 0) & (lab > 0)
        n = np.bincount(a[inside], minlength=pm.n_patches)
        sus = np.bincount(a[inside], weights=(lab[inside] >= 2), minlength=pm.n_patches)
        k = n > 0
        t = pm.point_labels_to_patch(lab)
        share.append(sus[k] / n[k])
        wrong.append(((t >= 2) != (np.asarray(pred) >= 2))[k])
    sh, w = np.concatenate(share), np.concatenate(wrong)
    b = np.digitize(sh, MIX_BINS) - 1
    cells = [f"{MIX_BINS[i]:.0%}-{min(MIX_BINS[i + 1], 1.0):.0%}: {int((w & (b == i)).sum())} of "
             f"{int((b == i).sum())}" for i in range(len(MIX_BINS) - 1)]
    mixed = (sh >= 0.35) & (sh < 0.65)
    return [f"stage-1 errors by the patch's suspicious share (errors of patches): " + ", ".join(cells),
            f"  {int((w & mixed).sum())} of the {int(w.sum())} stage-1 errors are in the {int(mixed.sum())} patches "
            f"35-65% suspicious; right everywhere else, stage-1 accuracy would be {1.0 - (w & mixed).sum() / w.size:.3f}"]


def smoothed_truth(pmap, cube_m: float, threshold: float | None):
    """The map with its ``label`` field smoothed over cubes of ``cube_m`` (map frame) per true
    surface: every point takes its cube's majority label (``threshold`` None), or is suspicious
    when at least ``threshold`` of the cube's points are (the more common suspicious class).
    A what-if for the truth rule, not a score of ours against the real truth."""
    from mapquality.voxels import unique_sorted

    lab, x, surf = pmap.labels, pmap.points_xyz, pmap.fields["surface"].astype(np.int64)
    ijk = np.floor((x - x.min(axis=0)) / cube_m).astype(np.int64)
    span = ijk.max(axis=0) + 1
    key = ((surf - surf.min()) * span[0] + ijk[:, 0]) * span[1] + ijk[:, 1]
    key = key * span[2] + ijk[:, 2]
    g = np.searchsorted(unique_sorted(key), key)
    cnt = np.stack([np.bincount(g, weights=(lab == c)) for c in (1, 2, 3)], axis=1)
    if threshold is None:
        new = np.argmax(cnt, axis=1) + 1
    else:
        susp = cnt[:, 1] + cnt[:, 2] >= threshold * cnt.sum(axis=1)
        new = np.where(susp, np.where(cnt[:, 1] >= cnt[:, 2], 2, 3), 1)
    return pmap.with_fields(label=new.astype(np.uint8)[g])


def calibration_error(p: np.ndarray, outcome: np.ndarray, bins: int = 10) -> float:
    """Expected calibration error: the mean over probability bins (share-weighted) of |mean p -
    observed frequency|."""
    idx = np.clip((np.asarray(p) * bins).astype(int), 0, bins - 1)
    err = 0.0
    for b in range(bins):
        m = idx == b
        if m.any():
            err += m.mean() * abs(float(p[m].mean()) - float(outcome[m].mean()))
    return err


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--train", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--test", type=int, nargs="+", default=[11, 12])
    ap.add_argument("--smooth-truth", type=float, default=None, metavar="CUBE_M",
                    help="what-if: smooth the truth labels over cubes of this size per surface first")
    ap.add_argument("--smooth-threshold", type=float, default=None, metavar="F",
                    help="with --smooth-truth: a cube is suspicious when this share of its points is "
                         "(default: its majority label)")
    args = ap.parse_args()

    t0 = time.perf_counter()
    train_maps = [synth_map(args.preset, s) for s in args.train]
    test_maps = [synth_map(args.preset, s) for s in args.test]
    if args.smooth_truth is not None:
        train_maps = [smoothed_truth(m, args.smooth_truth, args.smooth_threshold) for m in train_maps]
        test_maps = [smoothed_truth(m, args.smooth_truth, args.smooth_threshold) for m in test_maps]
        print(f"what-if: truth smoothed over {args.smooth_truth} m cubes per surface "
              f"({'majority' if args.smooth_threshold is None else f'suspicious at >= {args.smooth_threshold}'})")
    print(f"synthetic {args.preset}: train seeds {args.train}, test seeds {args.test} "
          f"({sum(m.n_points for m in train_maps + test_maps)} points, {time.perf_counter() - t0:.1f} s to make/load)")

    configs = {
        "(a) ours": PipelineConfig(flavour="ours"),
        "(b) paper": PipelineConfig(flavour="paper", crf=CrfConfig(tied_edge_weights=True)),
        "(c) node-only": PipelineConfig(flavour="ours", crf=CrfConfig(use_edges=False)),
    }
    rows, details = [], []
    prepared_cache: dict[str, tuple[list, list]] = {}

    def evaluate(name: str, model: MapQualityModel, ptest: list, prepare_s: float, train_s: float) -> None:
        truth, pred, p_susp, conf = [], [], [], []
        with Timer() as ti:
            for pm in ptest:
                pr = model.predict(pm)
                truth.append(pm.point_labels_to_patch(pm.pmap.labels))
                pred.append(pr.patch_pred)
                p_susp.append(pr.p_suspicious)
                conf.append(pr.patch_confidence)
        t, p = np.concatenate(truth), np.concatenate(pred)
        s, s1, sp = scores(t, p), stage1_scores(t, p), point_scores(ptest, pred)
        rows.append([name, s["accuracy"], s["balanced_accuracy"], s1["accuracy"], s1["balanced_accuracy"],
                     sp["accuracy"], sp["balanced_accuracy"], prepare_s, train_s, ti.seconds / len(ptest)])
        details.append(f"{name:14s} confusion {fmt_cm(s['confusion'])}  paper-form rows inferred: "
                       + " / ".join(" ".join(f"{v:.2f}" for v in r) for r in s["confusion_paper"]))
        if name in ("(a) ours", "(c) node-only"):
            details.extend(f"{name:14s} {line}" for line in errors_by_mixedness(ptest, pred))
        if model.config.flavour == "ours" and model.config.crf.use_edges:
            # are the probabilities what they say? p(suspicious) against the truth, and the
            # confidence against being right; "uncalibrated" = the class-weighted fit's own BP
            # marginals, before BinaryCRF.fit_calibration's map
            k = t > 0
            ps, cf, right = np.concatenate(p_susp)[k], np.concatenate(conf)[k], (p == t)[k]
            ca, cb = model.stage1_.crf.calibration_
            h = (logit(np.clip(1.0 - ps, 1e-15, 1.0 - 1e-15)) - cb) / ca  # BP log-odds of plausible
            raw_ps = expit(-h)
            lp = model.provenance_.get("labelled_patches", {})
            n_lab = sum(int(v) for v in lp.values())
            train_share = (int(lp.get("2", 0)) + int(lp.get("3", 0))) / max(n_lab, 1)
            details.append(
                f"{name:14s} calibration (expected calibration error, 10 bins): stage-1 p(suspicious) "
                f"{calibration_error(ps, (t[k] >= 2).astype(float)):.3f} (uncalibrated: "
                f"{calibration_error(raw_ps, (t[k] >= 2).astype(float)):.3f}); confidence vs right "
                f"{calibration_error(cf, right.astype(float)):.3f}; suspicious patches: "
                f"{train_share:.0%} of its training maps', {float((t[k] >= 2).mean()):.0%} of these")

    for name, cfg in configs.items():
        with Timer() as tp:
            key = cfg.flavour
            if key not in prepared_cache:
                prepared_cache[key] = ([prepare(m, cfg) for m in train_maps], [prepare(m, cfg) for m in test_maps])
            ptrain, ptest = prepared_cache[key]
        with Timer() as tf:
            model = MapQualityModel(cfg).fit(ptrain)
        evaluate(name, model, ptest, tp.seconds, tf.seconds)
    # (f) the model a user gets without --model (trained on other seeds, 901-905: see
    # scripts/train_default_model.py), on the same unseen maps
    bundled = MapQualityModel.load(default_model_path())
    evaluate("(f) bundled", bundled, prepared_cache["ours"][1], 0.0, 0.0)
    # (g) the bundled airborne model (scripts/train_aerial_model.py: seeds 906-908 of the aerial
    # preset), for an airborne preset; on street-level maps, what the wrong model gives
    evaluate("(g) bundled aerial", MapQualityModel.load(model_path("aerial")), prepared_cache["ours"][1], 0.0, 0.0)

    # (d) thickness threshold (no reference, stage 1 only)
    ptrain, ptest = prepared_cache["ours"]
    with Timer() as tf:
        rms_tr = np.concatenate([np.sqrt(pm.patches.mse) for pm in ptrain])
        y_tr = np.concatenate([pm.point_labels_to_patch(pm.pmap.labels) for pm in ptrain])
        best, best_thr = -1.0, 0.0
        for thr in np.quantile(rms_tr, np.linspace(0.01, 0.99, 197)):
            b = stage1_scores(y_tr, np.where(rms_tr > thr, 2, 1))["balanced_accuracy"]
            if b > best:
                best, best_thr = b, float(thr)
    with Timer() as ti:
        t = np.concatenate([pm.point_labels_to_patch(pm.pmap.labels) for pm in ptest])
        pd = [np.where(np.sqrt(pm.patches.mse) > best_thr, 2, 1) for pm in ptest]
        p = np.concatenate(pd)
    s, s1, sp = scores(t, p), stage1_scores(t, p), point_scores(ptest, pd)
    rows.append(["(d) thickness", s["accuracy"], s["balanced_accuracy"], s1["accuracy"], s1["balanced_accuracy"],
                 sp["accuracy"], sp["balanced_accuracy"], 0.0, tf.seconds, ti.seconds / len(ptest)])
    details.append(f"{'(d) thickness':14s} confusion {fmt_cm(s['confusion'])}  (rms threshold {best_thr:.4f} m)")
    # (h) a flexible stage-1 classifier on the same node features (gradient-boosted trees with
    # scikit-learn's defaults, balanced class weights and the physical signs as monotone
    # constraints; no edges): is the limit the CRF's linear form or the evidence? Not a product
    # method; skipped without scikit-learn.
    try:
        from sklearn.ensemble import HistGradientBoostingClassifier
    except ImportError:
        details.append("(h) boosted trees: skipped (pip install scikit-learn to run it)")
    else:
        names = ptrain[0].node_feature_names
        y_tr = np.concatenate([pm.point_labels_to_patch(pm.pmap.labels) for pm in ptrain])
        x_tr = np.concatenate([pm.node_features for pm in ptrain])
        with Timer() as tf:
            gbt = HistGradientBoostingClassifier(
                class_weight="balanced", random_state=0,
                monotonic_cst=[-STAGE1_SIGNS.get(n, 0) for n in names],  # the class is "suspicious"
            ).fit(x_tr[y_tr > 0], (y_tr[y_tr > 0] >= 2).astype(int))
        with Timer() as ti:
            ph = [np.where(gbt.predict(pm.node_features) == 1, 2, 1) for pm in ptest]
        t_test = np.concatenate([pm.point_labels_to_patch(pm.pmap.labels) for pm in ptest])
        s1 = stage1_scores(t_test, np.concatenate(ph))
        rows.append(["(h) boosted trees, stage 1", "-", "-", s1["accuracy"], s1["balanced_accuracy"],
                     "-", "-", 0.0, tf.seconds, ti.seconds / len(ptest)])
        details.append(f"{'(h) boosted trees':14s} stage-1 confusion {fmt_cm(np.asarray(s1['confusion'])[:2, :2])} "
                       "(rows truth plausible / suspicious)")
        details.extend(f"{'(h) boosted trees':14s} {line}" for line in errors_by_mixedness(ptest, ph))
    # (e) the patch truth itself: a perfect patch classifier, scored at point level (its ceiling)
    oracle = [pm.point_labels_to_patch(pm.pmap.labels) for pm in ptest]
    so, so1, spo = scores(t, np.concatenate(oracle)), stage1_scores(t, np.concatenate(oracle)), point_scores(ptest, oracle)
    rows.append(["(e) patch truth", so["accuracy"], so["balanced_accuracy"], so1["accuracy"], so1["balanced_accuracy"],
                 spo["accuracy"], spo["balanced_accuracy"], 0.0, 0.0, 0.0])

    n_test = sum(pm.n_patches for pm in ptest)
    print(f"\npatch-level scores on {len(ptest)} unseen maps ({n_test} patches); the paper reports 0.7967 accuracy\n")
    print(table(rows, ["method", "acc", "bal_acc", "stage1_acc", "stage1_bal", "point_acc", "point_bal", "prepare_s",
                       "train_s", "predict_s/map"]))
    print("(point_acc / point_bal: every point in a patch gets its patch's label and is scored against its own; "
          "(e) is a perfect patch-level classifier, the ceiling of that measure)")
    print()
    print("\n".join(details))


if __name__ == "__main__":
    main()
