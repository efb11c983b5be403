"""The per-point hand-label sidecar: atomic writes, concurrent edits, restore, keying to the map."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from mapquality import labelstore
from mapquality.errors import LabelStoreError, MapQualityError
from mapquality.labelstore import LabelStore, load_labels, map_key, sidecar_path


def _points(n: int = 10, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-5, 5, size=(n, 3))


def _store(tmp_path: Path, pts: np.ndarray) -> LabelStore:
    return LabelStore.for_map(tmp_path / "m.ply", pts)


def test_sidecar_path_and_key() -> None:
    assert sidecar_path("/a/b/scan.ply") == Path("/a/b/scan.ply.labels.npz")
    pts = _points()
    assert map_key(pts) == map_key(pts.copy())
    moved = pts.copy()
    moved[3, 1] += 1e-9
    assert map_key(moved) != map_key(pts)
    assert map_key(pts, np.array([1.0, 0, 0])) != map_key(pts)


def test_edit_saves_and_restores(tmp_path: Path) -> None:
    pts = _points()
    s = _store(tmp_path, pts)
    assert not (tmp_path / "m.ply.labels.npz").exists()
    e = s.set_labels(np.array([1, 3, 3]), 2, client="client 7")
    assert e is not None and e.seq == 1 and list(e.indices) == [1, 3]
    assert (tmp_path / "m.ply.labels.npz").exists()
    s.set_labels(np.array([3, 4]), 1, client="client 8")
    s2 = _store(tmp_path, pts)
    assert list(s2.labels) == [0, 2, 0, 1, 1, 0, 0, 0, 0, 0]
    assert list(s2.edit_seq) == [0, 1, 0, 2, 2, 0, 0, 0, 0, 0]
    log = s2.log
    assert [(x["seq"], x["client"], x["label"], x["n_points"]) for x in log] == [
        (1, "client 7", 2, 2),
        (2, "client 8", 1, 2),
    ]
    assert all(x["time"] > 1.6e9 for x in log)
    assert list(s2.counts()) == [7, 2, 1, 0]
    np.testing.assert_array_equal(load_labels(tmp_path / "m.ply", pts), s2.labels)
    # no temp files left behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply.labels.npz"]


def test_unchanged_edit_is_noop(tmp_path: Path) -> None:
    s = _store(tmp_path, _points())
    assert s.set_labels(np.array([], dtype=np.int64), 1) is None
    s.set_labels(np.array([2]), 1)
    assert s.set_labels(np.array([2]), 1) is None
    assert len(s.log) == 1


def test_undo_redo(tmp_path: Path) -> None:
    pts = _points()
    s = _store(tmp_path, pts)
    s.set_labels(np.array([0, 1]), 1)
    s.set_labels(np.array([1, 2]), 3)
    assert list(s.labels[:4]) == [1, 3, 3, 0]
    s.undo()
    assert list(s.labels[:4]) == [1, 1, 0, 0]
    assert list(s.edit_seq[:4]) == [1, 1, 0, 0]
    assert list(_store(tmp_path, pts).labels[:4]) == [1, 1, 0, 0]  # the undo is on disk
    s.redo()
    assert list(s.labels[:4]) == [1, 3, 3, 0]
    s.undo()
    s.undo()
    assert not s.labels.any() and s.undo() is None and s.can_redo
    s.set_labels(np.array([5]), 2)  # a new edit clears redo
    assert s.redo() is None
    assert [x["kind"] for x in s.log] == ["label", "label", "undo", "redo", "undo", "undo", "label"]


def test_crash_mid_write_keeps_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pts = _points()
    s = _store(tmp_path, pts)
    s.set_labels(np.array([0]), 1)
    before = (tmp_path / "m.ply.labels.npz").read_bytes()

    real_fsync = labelstore.os.fsync

    def crash(fd: int) -> None:  # the temp file is half done when the process "dies"
        raise OSError("disk full")

    monkeypatch.setattr(labelstore.os, "fsync", crash)
    with pytest.raises(OSError, match="disk full"):
        s.set_labels(np.array([1, 2]), 3)
    monkeypatch.setattr(labelstore.os, "fsync", real_fsync)
    assert (tmp_path / "m.ply.labels.npz").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply.labels.npz"]
    # the failed edit is not half-applied in memory either
    assert list(s.labels[:3]) == [1, 0, 0] and len(s.log) == 1
    assert list(_store(tmp_path, pts).labels[:3]) == [1, 0, 0]


def test_concurrent_edits_all_land(tmp_path: Path) -> None:
    n = 400
    pts = _points(n)
    s = _store(tmp_path, pts)
    n_threads, per = 8, 50

    def work(k: int) -> None:
        for j in range(per):
            s.set_labels(np.array([k * per + j]), 1 + (k % 3), client=f"client {k}")

    threads = [threading.Thread(target=work, args=(k,)) for k in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    expect = np.repeat(1 + (np.arange(n_threads) % 3), per).astype(np.uint8)
    np.testing.assert_array_equal(s.labels, expect)
    restored = _store(tmp_path, pts)
    np.testing.assert_array_equal(restored.labels, expect)
    assert sorted(x["seq"] for x in restored.log) == list(range(1, n + 1))


def test_mismatched_sidecar_is_kept_aside(tmp_path: Path) -> None:
    s = _store(tmp_path, _points(seed=1))
    s.set_labels(np.array([0, 1]), 2)
    other = _points(seed=2)
    with pytest.raises(LabelStoreError, match="another map"):
        load_labels(tmp_path / "m.ply", other)
    s2 = _store(tmp_path, other)
    assert not s2.labels.any()
    assert len(s2.notices) == 1 and "another map" in s2.notices[0]
    aside = [p for p in tmp_path.iterdir() if ".mismatch-" in p.name]
    assert len(aside) == 1
    # the old labels are intact in the file kept aside
    with np.load(aside[0]) as z:
        assert list(z["labels"][:3]) == [2, 2, 0]


def test_unreadable_sidecar_is_kept_aside(tmp_path: Path) -> None:
    (tmp_path / "m.ply.labels.npz").write_bytes(b"not an npz at all")
    s = _store(tmp_path, _points())
    assert "could not be read" in s.notices[0]
    assert any(".unreadable-" in p.name for p in tmp_path.iterdir())
    s.set_labels(np.array([0]), 1)
    assert list(_store(tmp_path, _points()).labels[:2]) == [1, 0]


def test_bad_input(tmp_path: Path) -> None:
    s = _store(tmp_path, _points())
    with pytest.raises(LabelStoreError, match="one of 0, 1, 2, 3, found 4"):
        s.set_labels(np.array([0]), 4)
    with pytest.raises(LabelStoreError, match=r"0\.\.9, found 0\.\.10"):
        s.set_labels(np.array([0, 10]), 1)
    with pytest.raises(LabelStoreError, match="must be integers"):
        s.set_labels(np.array([0.5]), 1)
    with pytest.raises(MapQualityError, match="does not exist"):
        LabelStore(tmp_path / "nope" / "x.labels.npz", 3, "k")
    mask = np.zeros(10, dtype=bool)
    mask[[2, 5]] = True
    s.set_labels(mask, 3)
    assert list(np.flatnonzero(s.labels)) == [2, 5]


def test_edit_numbers_are_stored_narrow_while_they_fit_and_wide_after(tmp_path: Path) -> None:
    import json

    pts = _points()
    s = _store(tmp_path, pts)
    s.set_labels(np.array([0, 1]), 1)
    s.set_labels(np.array([2]), 3)
    with np.load(s.path) as z:
        assert z["edit_seq"].dtype == np.uint16
    assert list(_store(tmp_path, pts).edit_seq) == [1, 1, 2, 0, 0, 0, 0, 0, 0, 0]
    # a sidecar whose log has reached 70,000 edits (written as an older version would)
    seq = np.zeros(10, dtype=np.int32)
    seq[4] = 70_000
    log = [{"seq": 70_000, "time": 0.0, "client": "", "label": 2, "n_points": 1, "kind": "label"}]
    labels = np.zeros(10, dtype=np.uint8)
    labels[4] = 2
    np.savez(s.path, format_version=np.int64(1), map_key=np.str_(map_key(pts)), labels=labels,
             edit_seq=seq, log=np.str_(json.dumps(log)))
    big = _store(tmp_path, pts)
    assert big.set_labels(np.array([5]), 1).seq == 70_001
    with np.load(big.path) as z:
        assert z["edit_seq"].dtype == np.int32
    again = _store(tmp_path, pts)
    assert again.edit_seq[4] == 70_000 and again.edit_seq[5] == 70_001
    assert list(again.labels[[4, 5]]) == [2, 1]


def test_undo_takes_back_only_the_clients_own_labels(tmp_path: Path) -> None:
    """Two browsers: A's undo reverts A's last edit, never B's later one; on points B has
    relabelled since, A's undo leaves B's labels; a new edit clears only its client's redo."""
    pts = _points()
    s = _store(tmp_path, pts)
    s.set_labels(np.array([0, 1, 2]), 1, client="A")
    s.set_labels(np.array([5, 6]), 3, client="B")
    s.set_labels(np.array([2, 3]), 2, client="B")  # B relabels one of A's points
    assert list(s.labels[:7]) == [1, 1, 2, 2, 0, 3, 3]
    undone = s.undo(client="A")
    assert undone is not None and undone.indices.tolist() == [0, 1]  # point 2 is B's now
    assert list(s.labels[:7]) == [0, 0, 2, 2, 0, 3, 3]
    assert s.undo(client="A") is None  # A has nothing more to undo; B's edits stand
    s.set_labels(np.array([9]), 1, client="B")  # clears B's redo, not A's
    redone = s.redo(client="A")
    assert redone is not None and redone.indices.tolist() == [0, 1]
    assert list(s.labels[:7]) == [1, 1, 2, 2, 0, 3, 3]
    assert s.undo(client="B") is not None and s.labels[9] == 0  # B's last edit
    assert s.undo(client="B") is not None and list(s.labels[2:4]) == [1, 0]  # point 2 back to A's label
    assert list(_store(tmp_path, pts).labels[:10]) == list(s.labels[:10])  # all on disk


def test_redo_leaves_a_point_another_tab_set_and_cleared_since(tmp_path: Path) -> None:
    """A labels a point and undoes; B labels it and clears it again: the point is B's (cleared),
    so A's redo brings nothing back on it, though it holds the value A's edit found there."""
    pts = _points()
    s = _store(tmp_path, pts)
    s.set_labels(np.array([0]), 1, client="A")
    s.undo(client="A")
    s.set_labels(np.array([0]), 2, client="B")
    s.set_labels(np.array([0]), 0, client="B")
    redone = s.redo(client="A")
    assert redone is None or redone.indices.size == 0
    assert s.labels[0] == 0


def test_training_labels_are_the_hand_labels_over_the_files_own(tmp_path: Path) -> None:
    """labels_of (train, the inspector's extra maps): a sidecar's hand labels win point by point
    and every other point keeps the file's label; a sidecar value above 3 reads as unlabelled."""
    from mapquality.io import read_map, write_map
    from mapquality.labelstore import labels_of
    from mapquality.pointmap import PointMap

    xyz = np.random.default_rng(2).uniform(0, 10, (40, 3))
    own = (np.arange(40) % 3 + 1).astype(np.uint8)
    write_map(tmp_path / "m.ply", PointMap(xyz, None, fields={"label": own}))
    pmap = read_map(tmp_path / "m.ply")
    assert np.array_equal(labels_of(tmp_path / "m.ply", pmap), own)  # no sidecar: the file's
    store = LabelStore.for_map(tmp_path / "m.ply", pmap.file_local_xyz(), pmap.origin_xyz)
    store.set_labels(np.arange(5), 2)
    want = own.copy()
    want[:5] = 2
    np.testing.assert_array_equal(labels_of(tmp_path / "m.ply", pmap), want)
    side = sidecar_path(tmp_path / "m.ply")
    with np.load(side, allow_pickle=False) as z:
        parts = {k: z[k] for k in z.files}
    parts["labels"] = parts["labels"].copy()
    parts["labels"][0] = 7  # not a label code: unlabelled, as LabelStore reads it
    np.savez(side, **parts)
    want[0] = own[0]
    np.testing.assert_array_equal(labels_of(tmp_path / "m.ply", pmap), want)


def test_two_inspectors_on_one_map_keep_each_others_labels(tmp_path: Path) -> None:
    """Two stores on one sidecar (two inspector processes on the same map): each edit first
    takes over what the other wrote, so the file ends with every label and one log of both,
    numbered without clashes; each one's undo still takes back its own last edit."""
    pts = _points()
    a, b = _store(tmp_path, pts), _store(tmp_path, pts)
    a.set_labels(np.array([0, 1, 2]), 1, client="A")
    b.set_labels(np.array([5, 6]), 3, client="B")  # B had not seen A's labels: it takes them over
    a.set_labels(np.array([8]), 2, client="A")
    want = [1, 1, 1, 0, 0, 3, 3, 0, 2, 0]
    assert list(_store(tmp_path, pts).labels) == want == list(a.labels)
    assert [(x["seq"], x["client"]) for x in _store(tmp_path, pts).log] == [(1, "A"), (2, "B"), (3, "A")]
    assert b.undo(client="B") is not None  # B's own, on the merged file
    assert list(_store(tmp_path, pts).labels) == [1, 1, 1, 0, 0, 0, 0, 0, 2, 0]
    a.set_labels(np.array([9]), 1, client="A")  # A takes over B's undo, does not bring 5, 6 back
    assert list(_store(tmp_path, pts).labels) == [1, 1, 1, 0, 0, 0, 0, 0, 2, 1]
    assert b.refresh() and list(b.labels) == [1, 1, 1, 0, 0, 0, 0, 0, 2, 1] and not b.refresh()
