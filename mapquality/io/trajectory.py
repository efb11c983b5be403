"""Trajectories: TUM (``t x y z qx qy qz qw``), KITTI (3x4 row-major poses plus a times file) and
tables with a header that names their columns.

TUM lines may be separated by spaces or commas; ``#`` starts a comment. A first line of column
names (``#`` before it or not) is read by the names instead (:func:`named_columns`), in any order
and with other columns between: EuRoC's ground truth (``#timestamp, p_RS_R_x [m], ..., q_RS_w
[], q_RS_x [], ...``, w first), Newer College's (``#sec,nsec,x,y,z,qx,qy,qz,qw``), an odometry
topic exported by ``rostopic echo -p`` (``%time,field.header.seq,field.header.stamp,...,
field.pose.pose.position.x,...``) or a ``timestamp x y z qx qy qz qw`` header. KITTI poses have no times:
give a times file (one time per line, KITTI odometry's ``times.txt``; a TUM-style first column of
a longer line is also accepted) or a constant ``period_s`` between poses. Rotations are converted to
unit quaternions (x, y, z, w) with Shepperd's method, vectorised.
"""

from __future__ import annotations

import io
import os
import re
import warnings
from pathlib import Path
from typing import Any, Literal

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
        text = path.read_bytes().decode("utf-8-sig")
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


def _norm_name(token: str) -> str:
    """A column name as matched: lower case, a unit in brackets and ROS's ``field.`` prefix gone."""
    name = re.sub(r"\[[^\]]*\]|\([^)]*\)", "", token).strip().lower()
    return name.lstrip("#").strip().removeprefix("field.")  # "%time" stays: a receive time


def _split(line: str) -> list[str]:
    line = line.strip().removeprefix("#")
    return [t.strip() for t in line.split(",")] if "," in line else line.split()


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


#: Time columns by preference: a message's header stamp before the time it was received (%time).
_TIME_NAMES = ("header.stamp", "stamp", "timestamp", "time_stamp", "time", "t", "times", "ts", "%time")


def named_columns(names: list[str]) -> dict[str, int | tuple[int, int]] | None:
    """Which columns of a header hold the pose: ``"t"`` (an index, or ``(seconds, nanoseconds)``
    indices), ``"x" "y" "z"`` and ``"qx" "qy" "qz" "qw"``; None when the names show no time and
    position at all (a comment line, not a header).

    Raises:
        MapFormatError: a time and position are named but a coordinate or rotation part is not.
    """
    norm = [_norm_name(t) for t in names]
    found: dict[str, int | tuple[int, int]] = {}

    def first(rules: list[Any]) -> int | None:
        for rule in rules:
            for i, n in enumerate(norm):
                if (rule(n) if callable(rule) else n == rule):
                    return i
        return None

    sec = first(["sec", "secs", lambda n: n.endswith(("stamp.sec", "stamp.secs"))])
    nsec = first(["nsec", "nsecs", "nanosec", lambda n: n.endswith(("stamp.nanosec", "stamp.nsecs"))])
    if sec is not None and nsec is not None:
        found["t"] = (sec, nsec)
    else:
        t = first(list(_TIME_NAMES))
        if t is not None:
            found["t"] = t
    for a in "xyz":
        i = first([lambda n, a=a: n.endswith((f"position.{a}", f"translation.{a}")), a, f"t{a}", f"p{a}", f"p_{a}", f"pos_{a}",
                   f"position_{a}", f"translation_{a}", f"trans_{a}",
                   lambda n, a=a: re.fullmatch(rf"p_[a-z0-9_]*_{a}", n) is not None])
        if i is not None:
            found[a] = i
    for c in "xyzw":
        i = first([lambda n, c=c: n.endswith((f"orientation.{c}", f"rotation.{c}")), f"q{c}",
                   f"q_{c}", f"quat_{c}", f"orientation_{c}", f"rotation_{c}", f"rot_{c}",
                   lambda n, c=c: re.fullmatch(rf"q_[a-z0-9_]*_{c}", n) is not None])
        if i is not None:
            found[f"q{c}"] = i
    if "t" not in found or not any(a in found for a in "xyz"):
        return None
    missing = [k for k in ("t", "x", "y", "z", "qx", "qy", "qz", "qw") if k not in found]
    if missing:
        raise MapFormatError(f"the header names no column for {', '.join(missing)} (its columns: "
                             f"{', '.join(n.strip() for n in names)}): expected a time, x y z and qx qy qz qw")
    return found


def _read_named(p: Path, lines: list[str], header: int, time_unit: TimeUnitArg) -> Trajectory | None:
    """The trajectory of a table whose line ``header`` names its columns; None when it does not."""
    names = _split(lines[header])
    try:
        cols = named_columns(names)
    except MapFormatError as exc:
        raise MapFormatError(f"{p}: {exc}") from None
    if cols is None:
        return None
    idx = [c for v in cols.values() for c in (v if isinstance(v, tuple) else (v,))]
    rows = []
    for k, line in enumerate(lines[header + 1:], start=header + 2):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        tok = _split(line)
        try:
            rows.append([float(tok[i]) for i in idx])
        except (ValueError, IndexError):
            raise MapFormatError(f"{p}: line {k} has no number in every pose column "
                                 f"({', '.join(names[i].strip() for i in idx)})") from None
    if not rows:
        raise MapFormatError(f"{p}: trajectory is empty: expected at least one pose under its header")
    table = np.asarray(rows, dtype=np.float64)
    if not np.isfinite(table).all():
        bad = int(np.flatnonzero(~np.isfinite(table).all(axis=1))[0])
        raise MapFormatError(f"{p}: trajectory has a non-finite number on data line {bad + 1}")
    at = {k: i for i, k in enumerate(c for v in cols.values() for c in (v if isinstance(v, tuple) else (v,)))}
    tcol = cols["t"]
    if isinstance(tcol, tuple):
        times = table[:, at[tcol[0]]] + 1e-9 * table[:, at[tcol[1]]]
    else:
        name = _norm_name(names[tcol])
        unit = time_unit
        if unit == "auto":
            unit, _ = detect_time_unit(name, table[:, at[tcol]])
        times = to_seconds(table[:, at[tcol]], unit)
    pos = table[:, [at[cols[a]] for a in "xyz"]]  # type: ignore[index]
    q = table[:, [at[cols[c]] for c in ("qx", "qy", "qz", "qw")]]  # type: ignore[index]
    norms = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norms - 1) > QUAT_NORM_TOL):
        i = int(np.argmax(np.abs(norms - 1)))
        raise MapFormatError(f"{p}: quaternion on data line {i + 1} has norm {norms[i]:.4g}; expected 1")
    order = np.argsort(times, kind="stable")
    return Trajectory(times[order], pos[order], (q / norms[:, None])[order])


def _header_line(p: Path) -> tuple[list[str], int] | None:
    """The file's lines and the index of its first line if that line is words, not numbers."""
    if not p.is_file():
        return None
    try:
        lines = p.read_bytes().decode("utf-8-sig").splitlines()
    except UnicodeDecodeError:
        return None
    for i, line in enumerate(lines):
        if line.strip() and line.strip() != "#":
            tok = _split(line)
            return (lines, i) if tok and not all(_is_number(t) for t in tok) else None
    return None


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


#: How far from 1 a pose's quaternion norm may be (it is normalised): quaternions written with
#: two or three decimals are off by up to about this; one far off (0.5, 2) is a wrong column order
#: or format, refused.
QUAT_NORM_TOL = 0.01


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
    """Read a TUM or KITTI trajectory, or a table that names its columns (module docstring).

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

    def own_times() -> None:  # a file with its own times: a period or a times file would be ignored
        if period_s is not None or times_path is not None:
            raise MapFormatError(f"{p} has a time for every pose: a period (--period) or a times file "
                                 "(--trajectory-times) is for KITTI poses without times; leave it out")

    head = _header_line(p) if fmt == "auto" else None
    if head is not None:
        named = _read_named(p, head[0], head[1], time_unit)
        if named is not None:
            own_times()
            return named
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
        own_times()
        q = table[:, 4:8]
        norms = np.linalg.norm(q, axis=1)
        if np.any(np.abs(norms - 1) > QUAT_NORM_TOL):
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
            f"{p}: KITTI poses carry no times: give a times file, one time per line (--trajectory-times), or "
            "the seconds between poses (assemble's --period; period_s in Python)"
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
