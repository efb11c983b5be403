from __future__ import annotations

import numpy as np

from mapquality.evaluation import confusion_matrix, majority_labels, scores


def test_confusion_and_scores_exact():
    truth = np.array([1, 1, 1, 2, 2, 3, 0, 3])
    pred = np.array([1, 2, 1, 2, 1, 3, 2, 0])
    cm = confusion_matrix(truth, pred)
    assert cm.tolist() == [[2, 1, 0], [1, 1, 0], [0, 0, 1]]
    s = scores(truth, pred)
    # 7 items with truth; correct: 1,1,2,3 -> 4 of 7 (the truth-3 item predicted 0 counts wrong)
    assert s["n"] == 7
    assert s["accuracy"] == 4 / 7
    # recalls: plausible 2/3, local 1/2, loop 1/2 (support 2, one predicted 0)
    assert np.isclose(s["balanced_accuracy"], (2 / 3 + 1 / 2 + 1 / 2) / 3)
    assert s["per_class"]["plausible"]["precision"] == 2 / 3
    assert s["per_class"]["loop closure"]["recall"] == 0.5
    # paper form: rows inferred, row-normalised
    paper = np.array(s["confusion_paper"])
    assert np.allclose(paper.sum(axis=1), 1.0)
    assert np.allclose(paper[0], [2 / 3, 1 / 3, 0.0])


def test_confusion_orientation_on_an_asymmetric_case():
    # rows truth, columns prediction; precision over a column, recall over a row; the paper's
    # table rows = inferred (a column of `confusion`, normalised), a class never inferred all zero
    truth = np.array([1, 1, 1, 2, 3])
    pred = np.array([1, 2, 2, 2, 1])
    s = scores(truth, pred)
    assert s["confusion"] == [[1, 2, 0], [0, 1, 0], [1, 0, 0]]
    pc = s["per_class"]
    assert (pc["plausible"]["precision"], pc["plausible"]["recall"]) == (0.5, 1 / 3)
    assert (pc["local error"]["precision"], pc["local error"]["recall"]) == (1 / 3, 1.0)
    assert (pc["loop closure"]["precision"], pc["loop closure"]["recall"]) == (None, 0.0)
    np.testing.assert_allclose(s["confusion_paper"], [[0.5, 0.0, 0.5], [2 / 3, 1 / 3, 0.0], [0.0, 0.0, 0.0]])


def test_balanced_accuracy_ignores_absent_classes():
    s = scores(np.array([1, 1, 2]), np.array([1, 1, 1]))
    assert s["balanced_accuracy"] == 0.5
    assert s["per_class"]["loop closure"]["recall"] is None


def test_majority_labels_ties_and_unlabelled():
    groups = np.array([0, 0, 0, 1, 1, 2, -1, 3, 3])
    labels = np.array([2, 2, 1, 1, 3, 0, 3, 3, 2])
    out = majority_labels(groups, labels, 5)
    assert out.tolist() == [2, 1, 0, 2, 0]
    assert out.dtype == np.uint8
