"""Per-point hand labels in a sidecar file next to the map (DESIGN.md, "Files").

The sidecar of ``scan.ply`` is ``scan.ply.labels.npz``. It holds:

* ``labels``: (N,) uint8 label codes (0 = unlabelled, 1..3 as in :mod:`mapquality.labels`);
* ``edit_seq``: (N,) the sequence number of the edit that last set each point (0 = never), so
  every point's label can be traced to an entry of the edit log (uint16 while the numbers fit,
  int32 after; read back as int32);
* ``map_key``: the :func:`map_key` of the map the labels belong to;
* ``log``: a JSON list of edits ``{"seq", "time", "client", "label", "n_points", "kind"}``
  (``kind`` is ``"label"``, ``"undo"`` or ``"redo"``; ``time`` is Unix seconds).

Every edit rewrites the whole file atomically: it is written to a temporary file in the same folder,
flushed and fsynced, then moved over the old one with :func:`os.replace`. A crash at any moment
leaves either the old or the new file, never a half-written one. All edits go through one lock, so
edits from several threads (browser clients) all land; and through a lock on the sidecar's folder
(``flock``), under which a sidecar another process (a second inspector on the same map) wrote
since this store last read or wrote it is read first: its labels and log are taken over and the
edit applied on top, so neither process's labels are lost.

Labels are keyed to the map: the key is a SHA-256 of the point coordinates, so labels made on one
map are never applied to another. A sidecar with another key (or one that cannot be read) is moved
aside to ``<sidecar>.mismatch-<timestamp>.npz`` (resp. ``.unreadable-``) and the store starts empty;
:attr:`LabelStore.notices` says so.

Undo and redo are each client's own: a client's undo reverts the last edit *it* made, on the points
no one has labelled since (another browser's later labels are never undone from here), and a new
edit clears only its own redo. The history lives in memory, the labels themselves are always on
disk.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Literal

import numpy as np

from mapquality.errors import LabelStoreError
from mapquality.io.atomic import atomic_write

logger = logging.getLogger(__name__)

SIDECAR_SUFFIX = ".labels.npz"
FORMAT_VERSION = 1


def sidecar_path(map_path: str | os.PathLike[str]) -> Path:
    """The label sidecar of a map file: ``<map file name>.labels.npz`` in the same folder."""
    p = Path(map_path)
    return p.with_name(p.name + SIDECAR_SUFFIX)


def map_key(points_xyz: np.ndarray, origin_xyz: np.ndarray | None = None) -> str:
    """A key identifying a map by its points.

    Args:
        points_xyz: (N, 3) float64 metres, local frame.
        origin_xyz: (3,) float64 local origin (world = local + origin), or None for zeros.

    Returns:
        ``"sha256:<hex>"`` over the point count, the origin and the float64 coordinates.
    """
    pts = np.ascontiguousarray(np.asarray(points_xyz, dtype=np.float64))
    org = np.zeros(3) if origin_xyz is None else np.asarray(origin_xyz, dtype=np.float64).reshape(3)
    h = hashlib.sha256()
    h.update(np.int64(pts.shape[0]).tobytes())
    h.update(np.ascontiguousarray(org).tobytes())
    h.update(pts.tobytes())
    return "sha256:" + h.hexdigest()


@dataclass(frozen=True)
class Edit:
    """One change of labels, enough to undo or redo it.

    Attributes:
        seq: sequence number in the log (1, 2, ...).
        indices: (K,) int64 point indices changed.
        old_labels: (K,) uint8 labels before the edit.
        new_labels: (K,) uint8 labels after the edit.
        old_seq: (K,) int32 ``edit_seq`` of those points before the edit.
        client: who made it (e.g. ``"client 3"``).
        time_s: Unix seconds.
        kind: ``"label"``, ``"undo"`` or ``"redo"``.
    """

    seq: int
    indices: np.ndarray
    old_labels: np.ndarray
    new_labels: np.ndarray
    old_seq: np.ndarray
    client: str
    time_s: float
    kind: Literal["label", "undo", "redo"] = "label"


class LabelStore:
    """Per-point hand labels of one map, saved to a sidecar after every edit.

    Args:
        path: the sidecar file (see :func:`sidecar_path`); its folder must exist.
        n_points: N, the map's point count.
        key: the map's :func:`map_key`.

    Raises:
        LabelStoreError: the folder does not exist, or N < 1.
    """

    def __init__(self, path: str | os.PathLike[str], n_points: int, key: str) -> None:
        self.path = Path(path)
        if n_points < 1:
            raise LabelStoreError(f"label store needs a map with at least one point, found {n_points}")
        if not self.path.parent.is_dir():
            raise LabelStoreError(f"label sidecar folder does not exist: {self.path.parent}")
        self.n_points = int(n_points)
        self.key = key
        self.notices: list[str] = []
        self._lock = threading.RLock()
        self._labels = np.zeros(self.n_points, dtype=np.uint8)
        self._edit_seq = np.zeros(self.n_points, dtype=np.int32)
        self._log: list[dict[str, Any]] = []
        self._undo: list[Edit] = []
        self._redo: list[Edit] = []
        self._version = 0
        self._stamp: tuple[int, int, int] | None = None  # the sidecar as this store last read or wrote it
        self._disk_depth = 0
        self._load()
        self._stamp = self._disk_stamp()

    # ------------------------------------------------------------------ construction
    @classmethod
    def for_map(
        cls,
        map_path: str | os.PathLike[str],
        points_xyz: np.ndarray,
        origin_xyz: np.ndarray | None = None,
    ) -> LabelStore:
        """Open (or create) the sidecar of the map file ``map_path`` with these points."""
        pts = np.asarray(points_xyz)
        return cls(sidecar_path(map_path), pts.shape[0], map_key(pts, origin_xyz))

    def _set_aside(self, why: Literal["mismatch", "unreadable"], detail: str) -> None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        aside = self.path.with_name(f"{self.path.name}.{why}-{stamp}.npz")
        k = 1
        while aside.exists():
            aside = self.path.with_name(f"{self.path.name}.{why}-{stamp}-{k}.npz")
            k += 1
        os.replace(self.path, aside)
        msg = f"label sidecar {self.path.name} {detail}; kept it aside as {aside.name} and started empty"
        logger.warning(msg)
        self.notices.append(msg)

    def _disk_stamp(self) -> tuple[int, int, int] | None:
        try:
            st = self.path.stat()
        except OSError:
            return None
        return (st.st_ino, st.st_size, st.st_mtime_ns)

    @contextlib.contextmanager
    def _on_disk(self) -> Iterator[None]:
        """Hold this store's lock and the folder's ``flock`` (once per store: edits call saves),
        and take over first what another process wrote to the sidecar since this store last read
        or wrote it."""
        with self._lock:
            if self._disk_depth:
                self._disk_depth += 1
                try:
                    yield
                finally:
                    self._disk_depth -= 1
                return
            fd = None
            try:
                fd = os.open(self.path.parent, os.O_RDONLY)
                fcntl.flock(fd, fcntl.LOCK_EX)
            except OSError:  # a file system without flock: this process's own lock only
                if fd is not None:
                    os.close(fd)
                fd = None
            self._disk_depth = 1
            try:
                if self.changed_on_disk():
                    self._take_over()
                yield
            finally:
                self._disk_depth = 0
                if fd is not None:
                    fcntl.flock(fd, fcntl.LOCK_UN)
                    os.close(fd)

    def changed_on_disk(self) -> bool:
        """Whether the sidecar is not as this store last read or wrote it (another process saved
        labels since): one ``stat``, no lock, no reading."""
        return self._disk_stamp() != self._stamp and self.path.exists()

    def refresh(self) -> bool:
        """Take over what another process wrote to the sidecar since this store last read or
        wrote it (before a download, say); True when the labels changed."""
        before = self._version
        with self._on_disk():
            pass
        return self._version != before

    def _take_over(self) -> None:
        """Adopt the sidecar another process wrote (its labels, who set them, its log); one of
        another map or unreadable is kept aside as on opening."""
        before = self._labels.copy()
        self._load()
        self._stamp = self._disk_stamp()
        if not np.array_equal(before, self._labels):
            self._version += 1
        logger.info("took over %s as another process wrote it", self.path)

    def _load(self) -> None:
        if not self.path.exists():
            return
        try:
            with np.load(self.path, allow_pickle=False) as z:
                key = str(z["map_key"])
                labels = np.asarray(z["labels"])
                edit_seq = np.asarray(z["edit_seq"]) if "edit_seq" in z else None
                log = json.loads(str(z["log"])) if "log" in z else []
        except Exception as exc:  # any unreadable file is kept aside, never overwritten
            self._set_aside("unreadable", f"could not be read ({type(exc).__name__}: {exc})")
            return
        if key != self.key or labels.shape != (self.n_points,):
            self._set_aside(
                "mismatch",
                f"belongs to another map (expected key {self.key[:19]}… for {self.n_points} points, "
                f"found {key[:19]}… for {labels.shape[0] if labels.ndim else 0} points)",
            )
            return
        self._labels = np.where(labels <= 3, labels, 0).astype(np.uint8)
        if edit_seq is not None and edit_seq.shape == (self.n_points,):
            self._edit_seq = edit_seq.astype(np.int32)
        self._log = list(log)
        logger.info("restored %d labelled points from %s", int(np.count_nonzero(self._labels)), self.path)

    # ------------------------------------------------------------------ reading
    @property
    def labels(self) -> np.ndarray:
        """(N,) uint8 copy of the current labels."""
        with self._lock:
            return self._labels.copy()

    @property
    def edit_seq(self) -> np.ndarray:
        """(N,) int32 copy: which log entry last set each point (0 = never labelled)."""
        with self._lock:
            return self._edit_seq.copy()

    @property
    def log(self) -> list[dict[str, Any]]:
        """The edit log (a copy), oldest first."""
        with self._lock:
            return [dict(e) for e in self._log]

    @property
    def version(self) -> int:
        """How many edits (labels, undos, redos) this store has applied since it was opened.

        Lets a viewer cache values derived from the labels and know when they are stale.
        """
        return self._version

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)

    def counts(self) -> np.ndarray:
        """(4,) int64 points per label code 0..3."""
        with self._lock:
            return np.bincount(self._labels, minlength=4)[:4].astype(np.int64)

    # ------------------------------------------------------------------ writing
    def _write(self, fh: BinaryIO) -> None:
        seq = self._edit_seq
        if int(seq.max(initial=0)) <= np.iinfo(np.uint16).max:  # a third less to write and fsync
            seq = seq.astype(np.uint16)
        np.savez(
            fh,
            format_version=np.int64(FORMAT_VERSION),
            map_key=np.str_(self.key),
            labels=self._labels,
            edit_seq=seq,
            log=np.str_(json.dumps(self._log)),
        )

    def save(self) -> None:
        """Write the sidecar atomically (every edit calls this): into a temporary file in the same
        folder, fsynced, then moved over the old one."""
        with self._on_disk():
            with atomic_write(self.path) as fh:
                self._write(fh)
            self._stamp = self._disk_stamp()

    def _apply(
        self,
        idx: np.ndarray,
        new: np.ndarray,
        client: str,
        kind: Literal["label", "undo", "redo"],
        restore_seq: np.ndarray | None = None,
    ) -> Edit:
        """Set labels at ``idx`` to ``new``, log, save; roll back memory if the save fails."""
        old = self._labels[idx].copy()
        old_seq = self._edit_seq[idx].copy()
        seq = (self._log[-1]["seq"] + 1) if self._log else 1
        now = time.time()
        self._labels[idx] = new
        self._edit_seq[idx] = seq if restore_seq is None else restore_seq
        entry = {
            "seq": seq,
            "time": now,
            "client": client,
            "label": int(new[0]) if new.size and np.all(new == new[0]) else -1,
            "n_points": int(idx.size),
            "kind": kind,
        }
        self._log.append(entry)
        try:
            self.save()
        except BaseException:
            self._labels[idx] = old
            self._edit_seq[idx] = old_seq
            self._log.pop()
            raise
        self._version += 1
        return Edit(seq, idx, old, new.copy(), old_seq, client, now, kind)

    def set_labels(self, indices: np.ndarray, label: int, *, client: str = "") -> Edit | None:
        """Give the points ``indices`` the label ``label`` and save.

        Args:
            indices: (K,) integer point indices (or an (N,) bool mask).
            label: 0..3 (0 clears the hand label).
            client: who made the edit, kept in the log.

        Returns:
            The edit, or None when nothing changed (no points, or all already had that label).

        Raises:
            LabelStoreError: a label outside 0..3 or an index outside 0..N-1.
        """
        if int(label) not in (0, 1, 2, 3):
            raise LabelStoreError(f"label must be one of 0, 1, 2, 3, found {label}")
        idx = self._as_indices(indices)
        with self._on_disk():
            idx = idx[self._labels[idx] != label]
            if idx.size == 0:
                return None
            edit = self._apply(idx, np.full(idx.size, label, dtype=np.uint8), client, "label")
            self._undo.append(edit)
            self._redo = [e for e in self._redo if e.client != client]
            return edit

    @staticmethod
    def _last_of(stack: list[Edit], client: str) -> Edit | None:
        """Take the most recent edit of ``client`` off ``stack`` (None: it has none)."""
        for k in range(len(stack) - 1, -1, -1):
            if stack[k].client == client:
                return stack.pop(k)
        return None

    def undo(self, *, client: str = "") -> Edit | None:
        """Revert the most recent edit ``client`` made, on its points that no edit has changed
        since (another client's later labels stay); None when the client has nothing to undo.
        Returns the edit as it was undone (those points only)."""
        with self._on_disk():
            last = self._last_of(self._undo, client)
            if last is None:
                return None
            keep = self._edit_seq[last.indices] == last.seq
            last = Edit(last.seq, last.indices[keep], last.old_labels[keep], last.new_labels[keep],
                        last.old_seq[keep], last.client, last.time_s, last.kind)
            try:
                self._apply(last.indices, last.old_labels, client, "undo", restore_seq=last.old_seq)
            except BaseException:
                self._undo.append(last)
                raise
            self._redo.append(last)
            return last

    def redo(self, *, client: str = "") -> Edit | None:
        """Re-apply the most recent edit ``client`` undid, on its points that no edit has changed
        since; None when the client has nothing to redo."""
        with self._on_disk():
            last = self._last_of(self._redo, client)
            if last is None:
                return None
            keep = (self._edit_seq[last.indices] == last.old_seq) & (self._labels[last.indices] == last.old_labels)
            idx, new = last.indices[keep], last.new_labels[keep]
            try:
                edit = self._apply(idx, new, client, "redo")
            except BaseException:
                self._redo.append(last)
                raise
            self._undo.append(edit)  # undone again by the points' new sequence number
            return edit

    def _as_indices(self, indices: np.ndarray) -> np.ndarray:
        a = np.asarray(indices)
        if a.dtype == bool:
            if a.shape != (self.n_points,):
                raise LabelStoreError(f"bool mask must have shape ({self.n_points},), found {a.shape}")
            return np.flatnonzero(a)
        if a.size and not np.issubdtype(a.dtype, np.integer):
            raise LabelStoreError(f"point indices must be integers, found dtype {a.dtype}")
        a = np.unique(a.astype(np.int64).reshape(-1))
        if a.size and (a[0] < 0 or a[-1] >= self.n_points):
            raise LabelStoreError(
                f"point indices must lie in 0..{self.n_points - 1}, found {a[0]}..{a[-1]}"
            )
        return a


def load_labels(
    map_path: str | os.PathLike[str], points_xyz: np.ndarray, origin_xyz: np.ndarray | None = None
) -> np.ndarray | None:
    """Read a map's hand labels from its sidecar without changing any file.

    Args:
        map_path: the map file; its sidecar is :func:`sidecar_path` of it.
        points_xyz: (N, 3) float64 the map's points (local frame), to check the key.
        origin_xyz: (3,) float64 local origin, or None.

    Returns:
        (N,) uint8 labels, or None when there is no sidecar.

    Raises:
        LabelStoreError: the sidecar is unreadable or belongs to another map.
    """
    path = sidecar_path(map_path)
    if not path.exists():
        return None
    pts = np.asarray(points_xyz)
    try:
        with np.load(path, allow_pickle=False) as z:
            key = str(z["map_key"])
            labels = np.asarray(z["labels"]).astype(np.uint8)
    except Exception as exc:
        raise LabelStoreError(f"label sidecar {path} is unreadable ({type(exc).__name__}: {exc})") from exc
    if key != map_key(pts, origin_xyz) or labels.shape != (pts.shape[0],):
        raise LabelStoreError(
            f"label sidecar {path.name} belongs to another map (expected {pts.shape[0]} points with "
            f"matching coordinates, found {labels.shape[0]} labels with key {key[:19]}…)"
        )
    return np.where(labels <= 3, labels, 0).astype(np.uint8)  # as LabelStore reads them


def labels_of(map_path: str | os.PathLike[str], pmap: Any) -> np.ndarray | None:
    """A map's training labels: its hand labels (the sidecar) over the file's own ``label``
    field, point by point (a point nobody labelled by hand keeps the file's label); None when it
    has neither. What ``mapquality train`` and the inspector's extra labelled maps learn from.

    Raises:
        LabelStoreError: the sidecar is unreadable or belongs to another map.
    """
    own = pmap.labels
    hand = load_labels(map_path, pmap.file_local_xyz(), pmap.origin_xyz)
    if hand is None:
        return own
    return hand if own is None else np.where(hand > 0, hand, own).astype(np.uint8)
