"""Trajectories: TUM (``t x y z qx qy qz qw``) and KITTI (3x4 row-major poses plus a times file).

TUM lines may be separated by spaces or commas; ``#`` starts a comment. KITTI poses have no times:
give a times file (one time per line, KITTI odometry's ``times.txt``; a TUM-style first column of
a longer line is also accepted) or a constant ``period_s`` between poses. Rotations are converted to
unit quaternions (x, y, z, w) with Shepperd's method, vectorised.
"""

from __future__ import annotations

import io
import os
import warnings
from pathlib import Path
from typing import Literal

import numpy as np

from mapquality.errors import MapFormatError
from mapquality.io.atomic import atomic_write
from mapquality.io.times import TimeUnitArg, detect_time_unit, to_seconds
from mapquality.pointmap import Trajectory


def _load_table(path: Path, what: str) -> np.ndarray:
    """(rows, cols) float64 table of a whitespace/comma separated text file with # comments."""
    if not path.exists():
        raise MapFormatError(f"{what} file not found: {path}")
    if path.is_dir():
        raise MapFormatError(f"{what} path is a folder, expected a file: {path}")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MapFormatError(f"{path}: {what} is not a text file (byte {exc.start} is not UTF-8)") from None
    text = text.replace(",", " ")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": handled below
            table = np.loadtxt(io.StringIO(text), comments="#", dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise MapFormatError(f"{path}: {what} must be lines of numbers ({exc})") from None
    if table.size == 0:
        raise MapFormatError(f"{path}: {what} is empty: expected at least one pose")
    if not np.isfinite(table).all():
        bad = int(np.flatnonzero(~np.isfinite(table).all(axis=1))[0])
        raise MapFormatError(f"{path}: {what} has a non-finite number on data line {bad + 1}")
    return table


def rotation_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions of rotation matrices (Shepperd's method: branch on the largest diagonal term).

    Args:
        R: (M, 3, 3) float64 rotation matrices.

    Returns:
        (M, 4) float64 quaternions (x, y, z, w), w >= 0.
    """
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    tr = m00 + m11 + m22
    # Four candidate solutions, each well-conditioned when its 4*q_k^2 term is the largest.
    cand = np.stack(
        [
            np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1], 1 + tr], -1),
            np.stack([1 + m00 - m11 - m22, R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 2, 1] - R[:, 1, 2]], -1),
            np.stack([R[:, 0, 1] + R[:, 1, 0], 1 - m00 + m11 - m22, R[:, 1, 2] + R[:, 2, 1], R[:, 0, 2] - R[:, 2, 0]], -1),
            np.stack([R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1], 1 - m00 - m11 + m22, R[:, 1, 0] - R[:, 0, 1]], -1),
        ],
        axis=1,
    )  # (M, 4 candidates, 4 components xyzw)
    key = np.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    q = cand[np.arange(R.shape[0]), np.argmax(key, axis=1)]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return q


def _times_to_seconds(t: np.ndarray, unit: TimeUnitArg) -> np.ndarray:
    if unit == "auto":
        unit, _ = detect_time_unit("time", t)
    return to_seconds(t, unit)


def read_trajectory(
    path: str | os.PathLike[str],
    *,
    times_path: str | os.PathLike[str] | None = None,
    fmt: Literal["auto", "tum", "kitti"] = "auto",
    period_s: float | None = None,
    time_unit: TimeUnitArg = "auto",
) -> Trajectory:
    """Read a TUM or KITTI trajectory.

    Args:
        path: the poses file.
        times_path: KITTI only: one time per pose (first number of each line).
        fmt: ``auto`` picks TUM for 8 numbers per line and KITTI for 12.
        period_s: KITTI without a times file: the constant time between poses, seconds
            (pose i is at ``i * period_s``).
        time_unit: unit of the times (TUM column 1 or the times file); ``auto`` detects it as for
            point times (:mod:`mapquality.io.times`).

    Returns:
        The trajectory, sorted by time; positions in metres, map frame.

    Raises:
        MapFormatError: missing/empty/non-numeric files, a wrong number of columns, KITTI without
            times (neither ``times_path`` nor ``period_s``), a times count that differs from the pose
            count, or rotations that are not rotations.
    """
    p = Path(path)
    table = _load_table(p, "trajectory")
    cols = table.shape[1]
    if fmt == "auto":
        fmt = "tum" if cols == 8 else "kitti" if cols == 12 else fmt
        if fmt == "auto":
            raise MapFormatError(
                f"{p}: trajectory lines have {cols} numbers; expected 8 (TUM: t x y z qx qy qz qw) "
                "or 12 (KITTI: 3x4 pose)"
            )
    if fmt == "tum":
        if cols != 8:
            raise MapFormatError(f"{p}: TUM trajectory lines need 8 numbers (t x y z qx qy qz qw); found {cols}")
        q = table[:, 4:8]
        norms = np.linalg.norm(q, axis=1)
        if np.any(np.abs(norms - 1) > 1e-3):
            i = int(np.argmax(np.abs(norms - 1)))
            raise MapFormatError(f"{p}: TUM quaternion on data line {i + 1} has norm {norms[i]:.4g}; expected 1")
        return Trajectory(_times_to_seconds(table[:, 0], time_unit), table[:, 1:4], q / norms[:, None])
    if fmt != "kitti":
        raise MapFormatError(f"trajectory format must be auto, tum or kitti; found '{fmt}'")
    if cols != 12:
        raise MapFormatError(f"{p}: KITTI poses need 12 numbers a line (3x4 row-major); found {cols}")
    poses = table.reshape(-1, 3, 4)
    R = poses[:, :, :3]
    err = np.abs(np.einsum("mij,mkj->mik", R, R) - np.eye(3)).max(axis=(1, 2))
    if np.any(err > 1e-3):
        i = int(np.argmax(err))
        raise MapFormatError(f"{p}: KITTI pose on data line {i + 1} is not a rotation (|R R^T - I| = {err[i]:.3g})")
    m = poses.shape[0]
    if times_path is not None:
        tt = _load_table(Path(times_path), "times")
        if tt.shape[0] != m:
            raise MapFormatError(f"{times_path}: {tt.shape[0]} times for {m} KITTI poses in {p}; expected one per pose")
        times = _times_to_seconds(tt[:, 0], time_unit)
    elif period_s is not None:
        if not (np.isfinite(period_s) and period_s > 0):
            raise MapFormatError(f"period_s must be a positive number of seconds; found {period_s}")
        times = np.arange(m, dtype=np.float64) * float(period_s)
    else:
        raise MapFormatError(
            f"{p}: KITTI poses carry no times: pass a times file (one time per line) or period_s"
        )
    return Trajectory(times, poses[:, :, 3], rotation_to_quat_xyzw(R))


def write_trajectory(path: str | os.PathLike[str], traj: Trajectory) -> None:
    """Write a trajectory as TUM (``t x y z qx qy qz qw``, 17 significant digits), atomically.

    Poses without orientation are written with the identity quaternion.
    """
    q = traj.quats_xyzw
    if q is None:
        q = np.tile([0.0, 0.0, 0.0, 1.0], (traj.times_s.shape[0], 1))
    table = np.column_stack([traj.times_s, traj.positions_xyz, q])
    with atomic_write(path) as fh:
        fh.write(b"# timestamp x y z qx qy qz qw\n")
        np.savetxt(fh, table, fmt="%.17g")
