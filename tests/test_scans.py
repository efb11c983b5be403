"""Maps from scans in the sensor frame and their poses (mapquality.io.scans), exact on tiny cases."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapquality.errors import MapFormatError
from mapquality.io import (
    assemble_scans,
    read_map,
    read_scans,
    scan_paths,
    write_map,
    write_trajectory,
)
from mapquality.io.scans import poses_at
from mapquality.pointmap import PointMap, Trajectory

SCAN_A = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]])
SCAN_B = np.array([[1.0, 1.0, 0.0], [2.0, 0.0, 1.0]])
TURN = Rotation.from_euler("z", 90, degrees=True)


def two_poses(t0: float = 10.0, t1: float = 10.5) -> Trajectory:
    """Identity at t0; turned 90 degrees about z and moved to (1, 2, 3) at t1."""
    q = np.array([[0.0, 0.0, 0.0, 1.0], TURN.as_quat()])
    return Trajectory(np.array([t0, t1]), np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]]), q)


def test_one_pose_per_scan_places_and_times_every_point_exactly() -> None:
    a = PointMap(SCAN_A, fields={"intensity": np.array([1.0, 2.0, 3.0], np.float32), "ring": np.array([0, 1, 2])})
    b = PointMap(SCAN_B, fields={"intensity": np.array([4.0, 5.0], np.float32)})
    m = assemble_scans([a, b], two_poses())
    want_b = np.array([[-1.0, 1.0, 0.0], [0.0, 2.0, 1.0]]) + [1.0, 2.0, 3.0]  # x -> y, y -> -x
    np.testing.assert_allclose(m.world_xyz(), np.vstack([SCAN_A, want_b]), atol=1e-12)
    np.testing.assert_array_equal(m.times_s, [10.0, 10.0, 10.0, 10.5, 10.5])
    np.testing.assert_array_equal(m.fields["scan"], [0, 0, 0, 1, 1])
    np.testing.assert_array_equal(m.fields["intensity"], [1, 2, 3, 4, 5])
    assert "ring" not in m.fields  # not every scan has it
    assert m.metadata["pose_match"] == "order" and m.metadata["scan_times"] == "pose"
    assert m.trajectory is not None and m.trajectory.t_min_s == 0.5


def test_per_point_times_are_offsets_from_the_pose_or_the_trajectorys_own_clock() -> None:
    rel = [PointMap(SCAN_A, np.array([0.02, 0.0, 0.05])), PointMap(SCAN_B, np.array([0.0, 0.01]))]
    m = assemble_scans(rel, two_poses())
    np.testing.assert_allclose(m.times_s, [10.02, 10.0, 10.05, 10.5, 10.51])
    assert m.metadata["scan_times"] == "offsets"
    middle = assemble_scans(rel, two_poses(), pose_stamp="middle")  # scan spans 0.05 and 0.01 s
    np.testing.assert_allclose(middle.times_s, [9.995, 9.975, 10.025, 10.495, 10.505])
    end = assemble_scans(rel, two_poses(), pose_stamp="end")
    np.testing.assert_allclose(end.times_s, [9.97, 9.95, 10.0, 10.49, 10.5])
    with pytest.raises(MapFormatError, match="pose_stamp must be start, middle or end; found 'mid'"):
        assemble_scans(rel, two_poses(), pose_stamp="mid")  # type: ignore[arg-type]
    own = [PointMap(SCAN_A, np.array([10.02, 10.0, 10.05])), PointMap(SCAN_B, np.array([10.52, 10.51]))]
    m = assemble_scans(own, two_poses())
    np.testing.assert_array_equal(m.times_s, [10.02, 10.0, 10.05, 10.52, 10.51])
    assert m.metadata["scan_times"] == "own"
    ends = assemble_scans(own, two_poses(10.05, 10.52))  # poses of the scans' last points: still own
    np.testing.assert_array_equal(ends.times_s, [10.02, 10.0, 10.05, 10.52, 10.51])
    assert ends.metadata["scan_times"] == "own"
    # a trajectory starting at 0: offsets from 0 are still offsets for every scan but the first
    m = assemble_scans(rel, two_poses(0.0, 0.1))
    np.testing.assert_allclose(m.times_s, [0.02, 0.0, 0.05, 0.1, 0.11])


def test_more_poses_than_scans_match_by_the_scans_own_times() -> None:
    traj = Trajectory(np.array([0.0, 1.0, 2.0]), np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]]),
                      np.tile([0.0, 0.0, 0.0, 1.0], (3, 1)))
    scans = [PointMap(SCAN_A, np.array([0.5, 0.6, 0.7])), PointMap(SCAN_B, np.array([1.5, 1.5]))]
    m = assemble_scans(scans, traj)
    np.testing.assert_allclose(m.world_xyz(), np.vstack([SCAN_A + [0.5, 0, 0], SCAN_B + [1.5, 0, 0]]), atol=1e-12)
    assert m.metadata["pose_match"] == "time"
    with pytest.raises(MapFormatError, match=r"2 scans but 3 poses: expected one pose per scan \(in order\), or scans "
                                             r"whose per-point times lie on the trajectory's clock"):
        assemble_scans([PointMap(SCAN_A, np.zeros(3)), PointMap(SCAN_B, np.zeros(2))], traj)  # offsets
    with pytest.raises(MapFormatError, match="2 scans but 3 poses"):
        assemble_scans([PointMap(SCAN_A), PointMap(SCAN_B)], traj)  # no times at all
    with pytest.raises(MapFormatError, match="more than one pose interval outside the trajectory"):
        poses_at(traj, np.array([3.5]))


def test_deskew_undoes_the_motion_during_a_sweep() -> None:
    """A wall scanned over 0.3 s by a sensor driving at 2 m/s and turning at 20 deg/s, poses at
    10 Hz: each point's sensor-frame position is taken at its own time. Deskewed, every point is
    back on the wall to 1e-9 m; placed with one pose per scan it is off by up to 0.2 m."""
    rng = np.random.default_rng(0)
    rate = np.deg2rad(20.0)

    def pose(t: np.ndarray) -> tuple[Rotation, np.ndarray]:
        return Rotation.from_rotvec(np.outer(t, [0.0, 0.0, rate])), np.outer(t, [2.0, 0.0, 0.0])

    tp = np.arange(4) * 0.1
    R, P = pose(tp)
    traj = Trajectory(tp, P, R.as_quat())
    scans, truth = [], []
    for i in range(3):
        t = tp[i] + np.sort(rng.uniform(0.0, 0.1, 400))
        t[0] = tp[i]  # each scan's first point at its pose's time
        w = np.column_stack([rng.uniform(-2, 6, t.size), np.full(t.size, 5.0), rng.uniform(0, 3, t.size)])
        r, p = pose(t)
        scans.append(PointMap(r.inv().apply(w - p), t))
        truth.append(w)
    m = assemble_scans(scans, traj, deskew=True)
    np.testing.assert_allclose(m.world_xyz(), np.vstack(truth), atol=1e-9)
    assert m.metadata["deskewed"]
    # the whole recording as one file: deskewed, the same points; with one pose, refused
    one = PointMap(np.vstack([sc.points_xyz for sc in scans]), np.concatenate([sc.times_s for sc in scans]))
    whole = assemble_scans([one], traj, deskew=True)
    np.testing.assert_allclose(whole.world_xyz(), np.vstack(truth), atol=1e-9)
    np.testing.assert_array_equal(whole.fields["scan"], np.repeat([0, 1, 2], 400))  # its frames
    with pytest.raises(MapFormatError, match=r"scan 0 spans 0.[23]\d\d s, 3 poses of the trajectory: expected a scan per "
                                             r"pose, or deskew"):
        assemble_scans([one], traj)
    # a trajectory counted from 0 (KITTI with a period) on scans stamped on another clock
    late = [PointMap(sc.points_xyz, sc.times_s + 1000.0) for sc in scans]
    shifted = assemble_scans(late, traj, deskew=True, clock_from_first_point=True)
    np.testing.assert_allclose(shifted.world_xyz(), np.vstack(truth), atol=1e-9)
    np.testing.assert_allclose(shifted.trajectory.times_s, tp + 1000.0)
    rigid = assemble_scans(scans, traj)
    err = np.abs(rigid.world_xyz()[:, 1] - 5.0)
    assert 0.05 < err.max() < 0.3
    with pytest.raises(MapFormatError, match="deskewing needs a time per point, and scan 1 has none"):
        assemble_scans([scans[0], PointMap(SCAN_B), scans[2]], traj, deskew=True)


def test_bad_trajectories_and_scan_lists_say_what_was_expected(tmp_path: Path) -> None:
    no_rot = Trajectory(np.array([0.0, 1.0]), np.zeros((2, 3)))
    with pytest.raises(MapFormatError, match="the trajectory has no rotations"):
        assemble_scans([PointMap(SCAN_A), PointMap(SCAN_B)], no_rot)
    with pytest.raises(MapFormatError, match="no scans given"):
        assemble_scans([], two_poses())
    for name in ("scan_10.ply", "scan_9.ply", "scan_100.pcd.txt", "notes.txt"):
        (tmp_path / name).write_text("x")
    assert [p.name for p in scan_paths([tmp_path])] == ["scan_9.ply", "scan_10.ply"]
    assert [p.name for p in scan_paths([tmp_path / "scan_10.ply", tmp_path / "scan_9.ply"])] == [
        "scan_10.ply", "scan_9.ply"]  # files keep the order given
    with pytest.raises(MapFormatError, match="no such scan file or folder"):
        scan_paths([tmp_path / "missing.ply"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(MapFormatError, match="folder holds no scan files; expected files ending .ply"):
        scan_paths([tmp_path / "empty"])
    with pytest.raises(MapFormatError, match="is a folder: give one folder of scans, or scan files"):
        scan_paths([tmp_path / "empty", tmp_path / "scan_9.ply"])
    # files named by their time stamps go by the time (natural order would put .1 before .05)
    stamped = tmp_path / "stamped"
    stamped.mkdir()
    for name in ("1700000000.1.pcd", "1700000000.05.pcd", "1700000000.15.pcd", "1700000000.2.pcd"):
        (stamped / name).write_text("x")
    assert [p.name for p in scan_paths([stamped])] == [
        "1700000000.05.pcd", "1700000000.1.pcd", "1700000000.15.pcd", "1700000000.2.pcd"]
    ns = tmp_path / "ns"  # sec_nsec
    ns.mkdir()
    for name in ("1700000000_900000000.ply", "1700000001_50000000.ply", "1700000000_100000000.ply"):
        (ns / name).write_text("x")
    assert [p.name for p in scan_paths([ns])] == [
        "1700000000_100000000.ply", "1700000000_900000000.ply", "1700000001_50000000.ply"]


def test_the_assemble_command_writes_a_map_with_time_and_scan(tmp_path: Path) -> None:
    d = tmp_path / "scans"
    d.mkdir()
    write_map(d / "b_2.ply", PointMap(SCAN_B, np.array([0.0, 0.01])))
    write_map(d / "b_1.ply", PointMap(SCAN_A, np.array([0.02, 0.0, 0.05])))
    write_trajectory(tmp_path / "poses.tum", two_poses())
    res = subprocess.run([sys.executable, "-m", "mapquality.cli", "assemble", str(d), "--trajectory",
                          str(tmp_path / "poses.tum"), "-o", str(tmp_path / "map.ply")],
                         capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == (f"wrote {tmp_path / 'map.ply'}: 5 points from 2 scans (one pose per scan, in order; "
                                  "times: pose time + per-point offsets, 0.510 s)")
    m = read_map(tmp_path / "map.ply")
    np.testing.assert_array_equal(m.fields["scan"], [0, 0, 0, 1, 1])
    np.testing.assert_allclose(m.times_s, [10.02, 10.0, 10.05, 10.5, 10.51])
    np.testing.assert_allclose(read_scans([d], two_poses()).world_xyz(), m.world_xyz(), atol=0)
    res = subprocess.run([sys.executable, "-m", "mapquality.cli", "assemble", str(d / "b_1.ply"), "--trajectory",
                          str(tmp_path / "poses.tum"), "-o", str(tmp_path / "map.ply")],
                         capture_output=True, text=True, timeout=120, check=False)
    assert res.returncode == 1 and res.stderr.strip().splitlines() == [
        ("mapquality: 1 scan but 2 poses: expected one pose per scan (in order), or scans whose per-point times "
         "lie on the trajectory's clock (10.000000 .. 10.500000 s)")]


def test_scan_files_too_many_for_memory_are_refused_after_the_first(tmp_path: Path, monkeypatch) -> None:
    """Four scans of 100 points with time (32 bytes a point, twice while put together: 25,600
    bytes) in a 10,000-byte budget: refused naming how many scans at a time fit (0.7 of the
    budget holds a quarter of them: one)."""
    d = tmp_path / "scans"
    d.mkdir()
    rng = np.random.default_rng(17)
    for k in range(4):
        write_map(d / f"s_{k}.npz", PointMap(rng.normal(size=(100, 3)), np.linspace(0.0, 0.09, 100)))
    poses = Trajectory(np.arange(4.0) * 0.1, np.zeros((4, 3)), np.tile([0.0, 0, 0, 1], (4, 1)))
    monkeypatch.setenv("MAPQUALITY_MEMORY_BYTES", "10000")
    with pytest.raises(MapFormatError, match=r"scans: 4 scans of about 100 points make about 400 points, about "
                                             r"0.024 MB to put together, and 0.0095 MB is free: give at most 1 of "
                                             r"them at a time"):
        read_scans([d], poses)
    monkeypatch.setenv("MAPQUALITY_MEMORY_BYTES", "1e6")
    assert read_scans([d], poses).n_points == 400


def test_an_empty_scan_is_left_out_with_its_pose(tmp_path: Path) -> None:
    """A scan with no point (a blocked sensor) among scans paired with poses in order is left out
    with its pose, so the others keep theirs, and a note says so; a folder of only empty scans
    is one line."""
    from mapquality.pointmap import Trajectory

    d = tmp_path / "scans"
    d.mkdir()
    write_map(d / "s_1.ply", PointMap(SCAN_A, np.array([0.02, 0.0, 0.05])))
    (d / "s_2.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\n"
                                b"property float y\nproperty float z\nend_header\n")
    write_map(d / "s_3.ply", PointMap(SCAN_B, np.array([0.0, 0.01])))
    q = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    three = Trajectory(np.array([10.0, 10.5, 11.0]), np.array([[0.0, 0, 0], [5, 0, 0], [9, 0, 0]]), q)
    m = read_scans([d], three)
    np.testing.assert_allclose(m.times_s, [10.02, 10.0, 10.05, 11.0, 11.01])  # s_3 keeps pose 3
    np.testing.assert_allclose(m.world_xyz()[3:], SCAN_B + [9, 0, 0])
    assert m.metadata["assemble_notes"] == ["1 scan with no point left out, with its pose: s_2.ply"]
    for f in ("s_1.ply", "s_3.ply"):
        (d / f).unlink()
    with pytest.raises(MapFormatError, match="none of the 1 scans holds a point"):
        read_scans([d], three)


def test_what_reading_a_scan_said_is_said_by_assemble(tmp_path: Path) -> None:
    """Rows a scan file drops (a non-finite coordinate) are told with the scan's name, as `info`
    tells them for the one file."""
    d = tmp_path / "scans"
    d.mkdir()
    write_map(d / "s_1.ply", PointMap(SCAN_A, np.array([0.02, 0.0, 0.05])))
    # SCAN_B and a row with a NaN coordinate, as a driver writes a no-return
    (d / "s_2.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\nproperty double y\n"
                                b"property double z\nproperty double time\nend_header\n1 1 0 0\n2 0 1 0.01\nnan 0 0 0.02\n")
    m = read_scans([d], two_poses())
    assert m.n_points == 5
    notes = m.metadata["assemble_notes"]
    assert len(notes) == 1 and notes[0].startswith("s_2.ply: 1 of the file's 3 points has a non-finite coordinate")
