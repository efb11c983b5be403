"""A map from scans in the sensor frame and the poses they were taken from.

Many SLAM systems save their result as keyframes -- one point cloud per scan, in the sensor's own
frame -- and a trajectory, rather than as one map with a time per point; a recorded drive is the
same. :func:`assemble_scans` puts such scans together into the map the two stages judge: every
point placed with its scan's pose (``world = R p + t``, the pose being the sensor's in the map,
TUM's ``t x y z qx qy qz qw`` or KITTI's ``[R | t]``), and timed by it, so that stage 2 can tell
a copy built seconds apart (a failed scan match) from one built minutes apart (a missed loop
closure). The map gets a field ``scan`` (int32, the scan's index, in the order given), as an E57
survey does (:mod:`mapquality.io.e57`).

Which pose is whose:

* one pose per scan: scan ``i`` gets pose ``i`` (the trajectory's poses in time order);
* otherwise, when every scan carries per-point times on the trajectory's clock (within its
  span, :data:`CLOCK_SLACK_S` of slack, and not all starting alike), each scan gets the
  trajectory's pose at its first point's time (positions interpolated linearly, rotations along
  the shortest arc) -- or, deskewed, each point the pose at its own time, which also puts a
  whole recording saved as one file together; anything else is an error that says what was
  expected.

A point's time is its scan's pose time; when the scan has per-point times, plus the point's
offset from the scan's first point (the pose is taken as the scan's start, or its middle or end:
``pose_stamp``; files seldom say which) -- or the point's own
time when the scans' times are already on the trajectory's clock (one pose per scan: when the
middle of every scan's times is within one pose interval of its pose's time and the scans do not
all start alike, as offsets from each scan's start would, near 0).

**Deskew** (``deskew=True``): a spinning LiDAR builds a scan over its revolution (0.1 s at
10 Hz) while the vehicle moves, so a scan placed with one pose is smeared by the motion during
it: a wall seen at the start and at the end of the sweep is built twice, a few centimetres
apart, which the second-layer evidence rightly calls a copy. With per-point times, every point
is placed with the pose interpolated at its own time instead (beyond the last pose, extrapolated
with the last interval's motion, at most one interval: the constant-velocity model of LiDAR
odometry). Use it for scans as the driver recorded them; scans a SLAM system has already
deskewed (most keyframe outputs) must not be deskewed again.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mapquality.errors import EmptyMapError, MapFormatError
from mapquality.io.assemble import assemble_map
from mapquality.io.times import TimeUnitArg
from mapquality.pointmap import PointMap, Trajectory

#: Which instant of a scan its pose is of, for per-point times that are offsets within the scan.
PoseStamp = Literal["start", "middle", "end"]

#: Per-point times within this many seconds outside the trajectory's span still count as on its
#: clock (a scan's last points come up to one revolution after its pose).
CLOCK_SLACK_S = 1.0


def scan_paths(inputs: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """The scan files: the files given, in the order given, or every map file of one folder in
    order: by the time stamps their names state when all are named so, else natural order
    (``scan_9`` before ``scan_10``).

    Raises:
        MapFormatError: a missing path, a folder among several inputs, or a folder without map files.
    """
    from mapquality.io.maps import READ_EXTENSIONS

    paths = [Path(p) for p in inputs]
    if not paths:
        raise MapFormatError("no scans given: expected scan files or one folder of them")
    for p in paths:
        if not p.exists():
            raise MapFormatError(f"{p}: no such scan file or folder")
    if len(paths) == 1 and paths[0].is_dir():
        found = [p for p in paths[0].iterdir() if p.is_file() and p.suffix.lower() in READ_EXTENSIONS]
        if not found:
            raise MapFormatError(
                f"{paths[0]}: folder holds no scan files; expected files ending {', '.join(READ_EXTENSIONS)}")
        return _in_order(found)
    folders = [str(p) for p in paths if p.is_dir()]
    if folders:
        raise MapFormatError(f"{folders[0]} is a folder: give one folder of scans, or scan files")
    return paths


def _natural_key(p: Path) -> list[Any]:
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", p.name)]


#: A scan file named by its time stamp: ``1700000000.05.pcd``, ``1700000000_050000000.ply``
#: (seconds and nanoseconds), ``1700000000050000000.bin``.
_STAMP_NAME = re.compile(r"^(\d+)(?:([._])(\d+))?$")


def _stamp_of(p: Path) -> float | None:
    """The time a scan file's name states (seconds, or ``sec_nsec``), or None."""
    m = _STAMP_NAME.match(p.stem)
    if m is None:
        return None
    whole, sep, frac = m.groups()
    if sep == "_":  # sec_nsec: the fraction is nanoseconds, whatever its width
        return int(whole) + int(frac) * 1e-9
    return float(f"{whole}.{frac}" if frac else whole)


def _in_order(found: list[Path]) -> list[Path]:
    """A folder's scan files in order: by the time stamps their names state when every name is
    one (``1700000000.05`` before ``1700000000.1``, which natural order would reverse), else in
    natural order (``scan_9`` before ``scan_10``)."""
    stamps = [_stamp_of(p) for p in found]
    if all(t is not None for t in stamps):
        return [p for _, p in sorted(zip(stamps, found, strict=True), key=lambda tp: (tp[0], tp[1].name))]
    return sorted(found, key=_natural_key)


def poses_at(trajectory: Trajectory, times_s: np.ndarray) -> tuple[Any, np.ndarray]:
    """The trajectory's poses at ``times_s``: positions linear between the two poses around each
    time, rotations along the shortest arc; before the first and after the last pose, the first
    and last interval's motion carried on.

    Args:
        trajectory: at least two poses with rotations.
        times_s: (N,) float64 seconds, on the trajectory's clock.

    Returns:
        (scipy ``Rotation`` of N rotations, (N, 3) float64 positions).

    Raises:
        MapFormatError: fewer than two poses, no rotations, or a time more than one interval
            beyond the trajectory's ends.
    """
    from scipy.spatial.transform import Rotation

    T, P, Q = trajectory.times_s, trajectory.positions_xyz, trajectory.quats_xyzw
    if Q is None:
        raise MapFormatError("the trajectory has no rotations: scans need full poses (TUM or KITTI)")
    if T.size < 2 or not np.all(np.diff(T) > 0):
        raise MapFormatError("interpolating poses needs a trajectory of two or more poses at distinct times")
    t = np.asarray(times_s, dtype=np.float64)
    k = np.clip(np.searchsorted(T, t, side="right") - 1, 0, T.size - 2)
    f = (t - T[k]) / (T[k + 1] - T[k])
    lo, hi = pose_reach(T)
    if t.size and (t.min() < lo or t.max() > hi):
        bad = float(t[np.argmax(np.maximum(lo - t, t - hi))])
        raise MapFormatError(
            f"time {bad:.6f} s lies more than one pose interval outside the trajectory "
            f"({T[0]:.6f} .. {T[-1]:.6f} s): expected point times on the trajectory's clock")
    R = Rotation.from_quat(Q)
    step = (R[:-1].inv() * R[1:]).as_rotvec()  # each interval's rotation, in the first pose's frame
    rot = R[k] * Rotation.from_rotvec(step[k] * f[:, None])
    pos = P[k] + (P[k + 1] - P[k]) * f[:, None]
    return rot, pos


def pose_reach(times_s: np.ndarray) -> tuple[float, float]:
    """The span :func:`poses_at` gives poses over: the trajectory's own times, one interval (its
    first, its last) beyond each end."""
    T = np.asarray(times_s, dtype=np.float64)
    return float(T[0] - (T[1] - T[0])), float(T[-1] + (T[-1] - T[-2]))


def assemble_scans(
    scans: Sequence[PointMap],
    trajectory: Trajectory,
    *,
    deskew: bool = False,
    pose_stamp: PoseStamp = "start",
    clock_from_first_point: bool = False,
    source: str = "scans",
    by_time: bool = False,
) -> PointMap:
    """One map from scans in the sensor frame and their poses (see the module docstring).

    Args:
        scans: the scans, each in its sensor's frame (metres), in order; with or without per-point
            times.
        trajectory: the sensor's poses in the map frame (metres): one per scan, or a trajectory on
            the clock of the scans' own times.
        deskew: place every point with the pose at its own time (needs per-point times).
        pose_stamp: for per-point times that are offsets within each scan, which instant of the
            scan a pose (and its time) is of: its first point (``"start"``), the middle of its
            times or its last point. It shifts every time of a scan by at most its own span,
            which matters to the deskew alone; times on the trajectory's clock need no convention.
        clock_from_first_point: the trajectory's times count from the first point of the scans
            (a KITTI trajectory with a constant period and no times file: pose ``i`` at the first
            point's time + ``i`` periods), so they are shifted onto the scans' clock first.
        source: the map's ``source``.
        by_time: the scans are messages of one recording, timed on the trajectory's clock (a ROS
            bag): each goes with the pose at its own time, even when there are as many poses as
            scans, and a sweep may span several poses of a fast trajectory.

    Returns:
        The map: world coordinates, a time per point (seconds, the trajectory's clock), the field
        ``scan`` (the scan's index; for one file deskewed over several poses, the index of the
        pose whose interval the point's time falls in: its frame) and every field all scans share
        (same name, per-point shape); metadata
        ``scans``, ``pose_match`` (``"order"`` or ``"time"``) and ``deskewed``.

    Raises:
        MapFormatError: no scans, poses that match the scans neither by count nor by time,
            deskewing without per-point times or with fewer than two poses.
    """
    from scipy.spatial.transform import Rotation

    if not scans:
        raise MapFormatError("no scans given: expected at least one scan")
    Q = trajectory.quats_xyzw
    if Q is None:
        raise MapFormatError("the trajectory has no rotations: scans need full poses (TUM or KITTI)")
    timed = [s.times_s is not None for s in scans]
    if clock_from_first_point and all(timed):
        start = min(float(s.times_s.min()) for s in scans if s.times_s is not None)
        trajectory = Trajectory(trajectory.times_s - trajectory.times_s[0] + start, trajectory.positions_xyz, Q)
    T = trajectory.times_s
    if deskew and not all(timed):
        i = timed.index(False)
        name = f" ({scans[i].source})" if scans[i].source else ""
        raise MapFormatError(f"deskewing needs a time per point, and scan {i}{name} has none")
    firsts = np.array([float(s.times_s.min()) if s.times_s is not None else np.nan for s in scans])
    lasts = np.array([float(s.times_s.max()) if s.times_s is not None else np.nan for s in scans])
    step = float(np.median(np.diff(T))) if T.size > 1 else CLOCK_SLACK_S
    # offsets within each scan all start alike (near 0); times on a clock start a scan apart
    alike = not all(timed) or (len(scans) > 1 and float(np.ptp(firsts)) < 0.5 * step)
    if T.size == len(scans) and not by_time:
        match = "order"
        # on the poses' clock when each scan lies around its own pose's time (within one pose
        # interval of the middle of its times: a pose of its start, middle or end)
        on_clock = all(timed) and not alike and bool(np.all(np.abs(0.5 * (firsts + lasts) - T) <= step))
    else:
        match = "time"
        on_clock = (all(timed) and not alike and bool(np.all(firsts >= T[0] - CLOCK_SLACK_S))
                    and float(np.max(lasts)) <= T[-1] + CLOCK_SLACK_S)
        if not on_clock:
            raise MapFormatError(
                f"{len(scans)} scan{'s' if len(scans) != 1 else ''} but {T.size} pose{'s' if T.size != 1 else ''}: "
                f"expected one pose per scan (in order), or scans "
                f"whose per-point times lie on the trajectory's clock ({T[0]:.6f} .. {T[-1]:.6f} s)")
    if pose_stamp not in ("start", "middle", "end"):
        raise MapFormatError(f"pose_stamp must be start, middle or end; found {pose_stamp!r}")
    if deskew and T.size < 2:
        raise MapFormatError("deskewing needs a trajectory of two or more poses")
    if match == "time" and not deskew and not by_time:
        # one pose per scan: a scan built over several poses (a recording in one file) needs each
        # point's own pose
        long = np.flatnonzero(lasts - firsts > 1.5 * step)
        if long.size:
            i = int(long[0])
            raise MapFormatError(
                f"scan {i} spans {lasts[i] - firsts[i]:.3f} s, {int((lasts[i] - firsts[i]) / step) + 1} poses of the "
                f"trajectory: expected a scan per pose, or deskew (each point placed with the pose at its own time)")

    xyz_parts, time_parts = [], []
    for i, s in enumerate(scans):
        p = s.points_xyz + s.origin_xyz * s.unit_m  # the sensor frame, in metres (as the poses)
        if s.times_s is None:
            t = np.full(s.n_points, T[i])
        elif on_clock:
            t = s.times_s
        else:
            span = float(s.times_s.max()) - firsts[i]
            t = T[i] + (s.times_s - firsts[i]) - {"start": 0.0, "middle": 0.5, "end": 1.0}[pose_stamp] * span
        if deskew:
            rot, pos = poses_at(trajectory, t)
            xyz_parts.append(rot.apply(p) + pos)
        else:
            if match == "order":
                rot1 = Rotation.from_quat(Q[i])
                pos1 = trajectory.positions_xyz[i]
            else:
                r, q = poses_at(trajectory, np.array([float(t.min())]))
                rot1, pos1 = r[0], q[0]
            xyz_parts.append(rot1.apply(p) + pos1)
        time_parts.append(t)
    xyz = np.concatenate(xyz_parts)
    columns: dict[str, np.ndarray] = {"time": np.concatenate(time_parts)}
    if len(scans) == 1 and deskew and match == "time":
        # a recording in one file: its scans are the poses' intervals (the frames), each point
        # in the one its time falls in
        frame = np.clip(np.searchsorted(T, columns["time"], side="right") - 1, 0, T.size - 1)
        columns["scan"] = frame.astype(np.int32)
    else:
        columns["scan"] = np.concatenate([np.full(s.n_points, i, dtype=np.int32) for i, s in enumerate(scans)])
    for name, arr in scans[0].fields.items():
        if name in columns or not all(name in s.fields and s.fields[name].shape[1:] == arr.shape[1:] for s in scans):
            continue
        columns[name] = np.concatenate([s.fields[name] for s in scans])
    meta = {"format": "scans", "scans": len(scans), "pose_match": match, "deskewed": bool(deskew),
            "scan_times": "own" if on_clock else "offsets" if all(timed) else "pose" if not any(timed) else "mixed"}
    pmap = assemble_map(columns, source=source, time_field="time", time_unit="s", metadata=meta, xyz=xyz)
    pmap.trajectory = trajectory
    return pmap


def parse_extrinsic(text: str) -> tuple[np.ndarray, np.ndarray]:
    """``"x y z qx qy qz qw"`` (the sensor's pose in the trajectory's body frame, metres and a
    unit quaternion, TUM's order) as ``(translation (3,), quaternion xyzw (4,))``.

    Raises:
        MapFormatError: not seven numbers, or not a unit quaternion.
    """
    try:
        v = np.array([float(s) for s in text.replace(",", " ").split()])
    except ValueError:
        v = np.zeros(0)
    if v.size != 7 or not np.isfinite(v).all():
        raise MapFormatError(f"extrinsic must be seven numbers 'x y z qx qy qz qw', found {text!r}")
    if abs(float(np.linalg.norm(v[3:])) - 1.0) > 1e-3:
        raise MapFormatError(f"extrinsic rotation {v[3:].tolist()} is not a unit quaternion (qx qy qz qw)")
    return v[:3], v[3:] / np.linalg.norm(v[3:])


def apply_extrinsic(scans: Sequence[PointMap], translation: np.ndarray, quat_xyzw: np.ndarray) -> list[PointMap]:
    """The scans moved from the sensor frame into the body frame whose poses the trajectory
    gives: ``p_body = R p_sensor + t``."""
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_quat(quat_xyzw)
    out = []
    for s in scans:
        p = s.points_xyz + s.origin_xyz * s.unit_m
        out.append(PointMap(rot.apply(p) + translation, s.times_s, s.fields, source=s.source,
                            time_field=s.time_field, time_unit=s.time_unit, metadata=s.metadata))
    return out


#: Putting scans together holds them and the map made of them: about twice the scans' own bytes
#: (coordinates and time in float64, their fields).
ASSEMBLE_COPIES = 2.0


def check_fits(path: Path, first: PointMap, n_clouds: int, every: int = 1, what: str = "clouds") -> None:
    """Refuse, before reading them all, scans (a recording's clouds, scan files) whose map would
    not fit in the free memory, naming the ``--every`` that would (a bag) or how many scans would;
    the scans are estimated by the ``first`` one's points (x, y, z and time in float64, its fields)."""
    from mapquality.memory import available_memory_bytes, format_bytes

    first_points = first.n_points
    bytes_per_point = 24 + 8 + sum(v.dtype.itemsize for v in first.fields.values())
    avail = available_memory_bytes()
    need = ASSEMBLE_COPIES * bytes_per_point * first_points * n_clouds
    if avail is None or need <= avail:
        return
    step = every * int(np.ceil(need / (0.7 * avail)))
    fewer = f"keep fewer clouds (--every {step})" if what == "clouds" else \
        f"give at most {max(1, n_clouds // step):,} of them at a time"
    raise MapFormatError(
        f"{path}: {n_clouds:,} {what} of about {first_points:,} points make about {first_points * n_clouds:,} "
        f"points, about {format_bytes(need)} to put together, and {format_bytes(avail)} is free: {fewer}")


def read_scans(
    inputs: Sequence[str | os.PathLike[str]],
    trajectory: Trajectory,
    *,
    deskew: bool = False,
    pose_stamp: PoseStamp = "start",
    clock_from_first_point: bool = False,
    time_field: str | None = None,
    time_unit: TimeUnitArg = "auto",
    extrinsic: tuple[np.ndarray, np.ndarray] | None = None,
    progress: Any = None,
) -> PointMap:
    """:func:`assemble_scans` of the scans read from files (:func:`scan_paths`), moved by
    ``extrinsic`` (:func:`apply_extrinsic`) first when the poses are of another frame;
    ``progress`` is called with ``("scans", share read)``.

    Raises:
        MapFormatError: see :func:`scan_paths`, :func:`mapquality.io.read_map` and
            :func:`assemble_scans`.
    """
    from mapquality.io.maps import read_map, reading_notices

    paths = scan_paths(inputs)
    scans = []
    empty: list[int] = []  # scans with no point (a blocked sensor, every return non-finite)
    said: list[str] = []  # what reading a scan told (rows left out, a coarse time field), as `info` says it
    for k, p in enumerate(paths):
        if progress is not None:
            progress("scans", k / len(paths))
        try:
            scans.append(read_map(p, time_field=time_field, time_unit=time_unit))
        except EmptyMapError:
            empty.append(k)
            continue
        said += [f"{p.name}: {n}" for n in reading_notices(scans[-1])]
        if len(scans) == 1:
            check_fits(p.parent if len(paths) > 1 else p, scans[0], len(paths), what="scans")
    if not scans:
        raise EmptyMapError(f"none of the {len(paths)} scans holds a point")
    notes = []
    if empty:
        names = ", ".join(paths[k].name for k in empty[:3]) + (", ..." if len(empty) > 3 else "")
        with_pose = ""
        if trajectory.times_s.size == len(paths):
            # one pose per scan, in order: the empty scans' poses go with them, the rest keep theirs
            keep = np.ones(len(paths), dtype=bool)
            keep[empty] = False
            trajectory = Trajectory(trajectory.times_s[keep], trajectory.positions_xyz[keep],
                                    None if trajectory.quats_xyzw is None else trajectory.quats_xyzw[keep])
            with_pose = ", with their poses" if len(empty) != 1 else ", with its pose"
        notes.append(f"{len(empty)} scan{'s' if len(empty) != 1 else ''} with no point left out{with_pose}: {names}")
    notes += said[:3] + ([f"... and {len(said) - 3} more such notes of other scans"] if len(said) > 3 else [])
    if extrinsic is not None:
        scans = apply_extrinsic(scans, *extrinsic)
    src = str(paths[0].parent) if len(paths) > 1 else str(paths[0])
    pmap = assemble_scans(scans, trajectory, deskew=deskew, pose_stamp=pose_stamp,
                          clock_from_first_point=clock_from_first_point, source=src)
    if notes:
        pmap.metadata["assemble_notes"] = notes
    return pmap
