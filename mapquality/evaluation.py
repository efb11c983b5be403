"""Scores of a 3-class labelling against ground truth (DESIGN.md, ``evaluate --json``).

All scores ignore items whose truth is 0 (unlabelled). Predictions of 0 (an item the classifier
did not label, e.g. a point in no patch) count as wrong for every true class.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mapquality.labels import CLASSES, LABEL_SHORT_NAMES


def confusion_matrix(truth: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """(3, 3) int64 counts; rows = truth 1..3, columns = prediction 1..3.

    Items with truth 0 are ignored; items predicted 0 appear in no column (they still lower the
    accuracy, which is computed over all items with a truth).
    """
    t = np.asarray(truth).astype(np.int64).reshape(-1)
    p = np.asarray(pred).astype(np.int64).reshape(-1)
    if t.shape != p.shape:
        raise ValueError(f"truth has {t.shape[0]} items but prediction has {p.shape[0]}")
    keep = (t >= 1) & (t <= 3) & (p >= 1) & (p <= 3)
    flat = (t[keep] - 1) * 3 + (p[keep] - 1)
    return np.bincount(flat, minlength=9).reshape(3, 3)


def _paper_table(cm: np.ndarray) -> list[list[float]]:
    """The paper's Table 1 form: rows = inferred class, columns = truth, each row sums to 1 --
    but a row of zeros for a class never inferred (nothing to normalise)."""
    inferred_by_truth = cm.T.astype(np.float64)
    sums = inferred_by_truth.sum(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        table = np.where(sums > 0, inferred_by_truth / np.maximum(sums, 1), 0.0)
    return table.tolist()


def scores(truth: np.ndarray, pred: np.ndarray, *, weights: np.ndarray | None = None) -> dict[str, Any]:
    """Accuracy, balanced accuracy, confusion matrices and per-class precision / recall.

    Args:
        truth: (K,) label codes 0..3 (0 = no truth: ignored).
        pred: (K,) label codes 0..3.
        weights: optional (K,) non-negative weights (e.g. point counts) for ``accuracy`` only.

    Returns:
        JSON-serialisable dict: ``accuracy``, ``balanced_accuracy`` (mean recall over the classes
        present in the truth), ``confusion`` (3x3 counts, rows truth, cols prediction),
        ``confusion_paper`` (rows inferred, row-normalised), ``per_class`` (precision, recall, f1,
        support by class name), ``n`` (items with a truth), ``unpredicted`` (per truth class
        1..3, the items with prediction 0 -- at point level the points in no patch: they are in
        no column of ``confusion`` but count as misses in the accuracy and the recalls).
    """
    t = np.asarray(truth).astype(np.int64).reshape(-1)
    p = np.asarray(pred).astype(np.int64).reshape(-1)
    cm = confusion_matrix(t, p)
    has_truth = (t >= 1) & (t <= 3)
    n = int(has_truth.sum())
    if weights is None:
        acc = float((p[has_truth] == t[has_truth]).mean()) if n else float("nan")
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)[has_truth]
        acc = float((w * (p[has_truth] == t[has_truth])).sum() / w.sum()) if w.sum() > 0 else float("nan")
    support = np.array([(t == c).sum() for c in CLASSES])
    recalls = np.array([cm[i, i] / support[i] if support[i] else np.nan for i in range(3)])
    col = cm.sum(axis=0)
    precisions = np.array([cm[i, i] / col[i] if col[i] else np.nan for i in range(3)])
    per_class: dict[str, dict[str, float | int | None]] = {}
    for i, c in enumerate(CLASSES):
        pr, rc = precisions[i], recalls[i]
        f1 = 2 * pr * rc / (pr + rc) if np.isfinite(pr) and np.isfinite(rc) and pr + rc > 0 else np.nan
        per_class[LABEL_SHORT_NAMES[c]] = {
            "label": c,
            "precision": None if np.isnan(pr) else float(pr),
            "recall": None if np.isnan(rc) else float(rc),
            "f1": None if np.isnan(f1) else float(f1),
            "support": int(support[i]),
        }
    present = support > 0
    bal = float(np.nanmean(recalls[present])) if present.any() else float("nan")
    return {
        "accuracy": acc,
        "balanced_accuracy": bal,
        "confusion": cm.tolist(),
        "confusion_paper": _paper_table(cm),
        "per_class": per_class,
        "n": n,
        "unpredicted": [int(((t == c) & (p == 0)).sum()) for c in CLASSES],
    }


def evaluate_patches(truth: np.ndarray, pred: np.ndarray) -> dict[str, Any]:
    """Patch-level :func:`scores` (truth = majority label of each patch's labelled points)."""
    return scores(truth, pred)


def majority_labels(groups: np.ndarray, labels: np.ndarray, n_groups: int) -> np.ndarray:
    """Majority label 1..3 of each group over its labelled (non-zero) members; 0 if none.

    Args:
        groups: (N,) int group id per item, -1 = in no group.
        labels: (N,) label codes 0..3.
        n_groups: number of groups G.

    Returns:
        (G,) uint8. Ties go to the lower (more plausible) label code.
    """
    g = np.asarray(groups).astype(np.int64).reshape(-1)
    lab = np.asarray(labels).astype(np.int64).reshape(-1)
    keep = (g >= 0) & (lab >= 1) & (lab <= 3)
    counts = np.zeros((n_groups, 4), dtype=np.int64)
    np.add.at(counts, (g[keep], lab[keep]), 1)
    out = np.argmax(counts[:, 1:], axis=1) + 1
    out[counts[:, 1:].sum(axis=1) == 0] = 0
    return out.astype(np.uint8)
