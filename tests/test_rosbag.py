"""ROS recordings: clouds and poses read from ROS 1 and ROS 2 bags written here with rosbags."""

from __future__ import annotations

import types
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapquality.errors import MapFormatError
from mapquality.io.rosbag import bag_topics, cloud_columns, is_bag, read_bag, read_bag_scans
from mapquality.io.scans import poses_at
from mapquality.pointmap import Trajectory

rosbags = pytest.importorskip("rosbags")
from rosbags.typesys import Stores, get_typestore

T0 = 1_700_000_000.0  # a ROS clock


def _stamp(ts, t: float):
    sec = int(np.floor(t))
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((t - sec) * 1e9))


def _header(ts, t: float, frame: str, ros1: bool):
    H = ts.types["std_msgs/msg/Header"]
    return H(seq=0, stamp=_stamp(ts, t), frame_id=frame) if ros1 else H(stamp=_stamp(ts, t), frame_id=frame)


def _cloud(ts, t: float, cols: dict[str, np.ndarray], *, ros1: bool, pad: int = 4, big: bool = False):
    """A PointCloud2 of the named columns (in order), each field followed by ``pad`` bytes."""
    PF = ts.types["sensor_msgs/msg/PointField"]
    codes = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}
    fields, formats, offsets, off = [], [], [], 0
    for name, arr in cols.items():
        kind = arr.dtype.str[1:]
        fields.append(PF(name=name, offset=off, datatype=codes[kind], count=1))
        formats.append((">" if big else "<") + kind)
        offsets.append(off)
        off += arr.dtype.itemsize + pad
    n = len(next(iter(cols.values())))
    dt = np.dtype({"names": list(cols), "formats": formats, "offsets": offsets, "itemsize": off})
    rec = np.zeros(n, dtype=dt)
    for name, arr in cols.items():
        rec[name] = arr
    data = np.frombuffer(rec.tobytes(), dtype=np.uint8)
    return ts.types["sensor_msgs/msg/PointCloud2"](
        header=_header(ts, t, "os_sensor", ros1), height=1, width=n, fields=fields, is_bigendian=big,
        point_step=off, row_step=off * n, data=data, is_dense=False)


def _odometry(ts, t: float, pos: np.ndarray, quat: np.ndarray, *, ros1: bool):
    g = ts.types
    pose = g["geometry_msgs/msg/Pose"](position=g["geometry_msgs/msg/Point"](x=pos[0], y=pos[1], z=pos[2]),
                                       orientation=g["geometry_msgs/msg/Quaternion"](
                                           x=quat[0], y=quat[1], z=quat[2], w=quat[3]))
    cov = np.zeros(36)
    twist = g["geometry_msgs/msg/Twist"](linear=g["geometry_msgs/msg/Vector3"](x=0, y=0, z=0),
                                         angular=g["geometry_msgs/msg/Vector3"](x=0, y=0, z=0))
    return g["nav_msgs/msg/Odometry"](
        header=_header(ts, t, "map", ros1), child_frame_id="os_sensor",
        pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
        twist=g["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov))


def _write(path: Path, messages: list[tuple[str, str, float, object]], *, ros1: bool, ts=None) -> None:
    """Write ``(topic, msgtype, receive time, message)`` to a ROS 1 bag or a ROS 2 (sqlite3) bag."""
    if ros1:
        from rosbags.rosbag1 import Writer

        ts = ts or get_typestore(Stores.ROS1_NOETIC)
        writer, ser = Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer

        ts = ts or get_typestore(Stores.ROS2_HUMBLE)
        writer, ser = Writer(path, version=9), ts.serialize_cdr
    with writer:
        conns: dict[str, object] = {}
        for topic, msgtype, t, msg in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conns[topic], int(t * 1e9), ser(msg, msgtype))


def _motion() -> Trajectory:
    """The sensor drives along x at 2 m/s, turning about z at 0.5 rad/s; poses at 20 Hz."""
    t = T0 + np.arange(0.0, 0.65, 0.05)
    pos = np.c_[2.0 * (t - T0), np.zeros(t.size), np.full(t.size, 1.5)]
    quat = Rotation.from_euler("z", 0.5 * (t - T0)[:, None]).as_quat()
    return Trajectory(t, pos, quat)


def _sweeps(rng: np.random.Generator) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """Three 0.1 s sweeps, 10 Hz, starting 0.1 s after the first pose: (stamp, points, offsets s)."""
    out = []
    for k in range(3):
        n = 400
        pts = rng.uniform(-10, 10, (n, 3))
        out.append((T0 + 0.1 + 0.1 * k, pts, np.sort(rng.uniform(0.0, 0.1, n))))
    return out


def _ouster_bag(path: Path, *, ros1: bool, rng: np.random.Generator) -> tuple[Trajectory, list]:
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    traj = _motion()
    sweeps = _sweeps(rng)
    msgs = []
    for t, pos, q in zip(traj.times_s, traj.positions_xyz, traj.quats_xyzw):
        msgs.append(("/odom", "nav_msgs/msg/Odometry", t, _odometry(ts, t, pos, q, ros1=ros1)))
    for stamp, pts, off in sweeps:
        n = len(pts)
        # an organised cloud's no-return beam (all zeros) and a NaN point are no points
        x = np.r_[pts[:, 0], 0.0, np.nan].astype(np.float32)
        y = np.r_[pts[:, 1], 0.0, 1.0].astype(np.float32)
        z = np.r_[pts[:, 2], 0.0, 1.0].astype(np.float32)
        cols = {"x": x, "y": y, "z": z, "intensity": np.arange(n + 2, dtype=np.float32),
                "t": np.r_[np.round(off * 1e9), 0, 0].astype(np.uint32), "ring": np.arange(n + 2, dtype=np.uint16) % 64}
        msgs.append(("/os_cloud_node/points", "sensor_msgs/msg/PointCloud2", stamp + 0.1,
                     _cloud(ts, stamp, cols, ros1=ros1)))
    msgs.sort(key=lambda m: m[2])
    _write(path, msgs, ros1=ros1)
    return traj, sweeps


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_a_bag_is_assembled_with_its_odometry_deskewed(tmp_path: Path, ros1: bool) -> None:
    """Each cloud a scan, each point placed with the odometry pose at its own time (stamp + the
    driver's ns offset): exactly the world points the motion gives; no-return and NaN points
    dropped; intensity and ring kept; time on the recording's clock."""
    path = tmp_path / ("drive.bag" if ros1 else "drive")
    traj, sweeps = _ouster_bag(path, ros1=ros1, rng=np.random.default_rng(0))
    assert is_bag(path)
    topics = {t: (m, n) for t, m, n in bag_topics(path)}
    assert topics["/os_cloud_node/points"] == ("sensor_msgs/msg/PointCloud2", 3)
    pmap = read_bag(path, trajectory_topic="/odom", deskew=True)
    t = np.concatenate([s + off for s, _, off in sweeps])
    pts = np.concatenate([p for _, p, _ in sweeps]).astype(np.float32).astype(np.float64)
    rot, pos = poses_at(traj, t)
    np.testing.assert_allclose(pmap.points_xyz + pmap.origin_xyz, rot.apply(pts) + pos, atol=1e-6)
    np.testing.assert_allclose(pmap.times_s, t, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(pmap.fields["scan"], np.repeat([0, 1, 2], 400))
    np.testing.assert_array_equal(pmap.fields["ring"], np.tile(np.arange(400) % 64, 3))
    assert pmap.fields["intensity"].dtype == np.float32 and pmap.metadata["bag_scans_outside"] == 0


def test_without_deskew_each_cloud_takes_the_pose_at_its_first_point(tmp_path: Path) -> None:
    path = tmp_path / "drive.bag"
    traj, sweeps = _ouster_bag(path, ros1=True, rng=np.random.default_rng(1))
    pmap = read_bag(path, trajectory_topic="/odom")
    assert [s.times_s.min() for s in read_bag_scans(path, every=2)] == pytest.approx(
        [sweeps[0][0] + sweeps[0][2][0], sweeps[2][0] + sweeps[2][2][0]], rel=0, abs=1e-6)  # the first point: stamp + its offset
    world = pmap.points_xyz + pmap.origin_xyz
    for k, (stamp, pts, off) in enumerate(sweeps):
        rot, pos = poses_at(traj, np.array([stamp + off[0]]))
        np.testing.assert_allclose(world[400 * k: 400 * (k + 1)], rot.apply(pts.astype(np.float32)) + pos[0],
                                   atol=1e-5)


def test_deskewing_clouds_without_a_time_per_point_is_refused(tmp_path: Path) -> None:
    """A cloud with no time field has one time, its stamp: asked to deskew it, the command says
    it cannot, rather than print "deskewed"."""
    ts = get_typestore(Stores.ROS1_NOETIC)
    traj = _motion()
    msgs = [("/odom", "nav_msgs/msg/Odometry", t, _odometry(ts, t, pos, q, ros1=True))
            for t, pos, q in zip(traj.times_s, traj.positions_xyz, traj.quats_xyzw)]
    pts = np.random.default_rng(3).uniform(-5, 5, (50, 3)).astype(np.float32)
    cols = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
    msgs.append(("/points", "sensor_msgs/msg/PointCloud2", T0 + 0.3, _cloud(ts, T0 + 0.2, cols, ros1=True)))
    msgs.sort(key=lambda m: m[2])
    path = tmp_path / "notime.bag"
    _write(path, msgs, ros1=True)
    assert read_bag(path, trajectory_topic="/odom").n_points == 50
    with pytest.raises(MapFormatError, match="deskewing needs a time per point, and the clouds have no time field"):
        read_bag(path, trajectory_topic="/odom", deskew=True)


def test_a_trajectory_file_and_an_extrinsic(tmp_path: Path) -> None:
    """Poses of the robot's body from a file, the LiDAR 0.3 m above and turned 90 degrees in it:
    world = pose(t) (R_e p + t_e). Per-point absolute times (float64 seconds, as Hesai writes
    them) and a big-endian cloud with padding between rows."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    traj = _motion()
    rng = np.random.default_rng(2)
    pts = rng.uniform(-5, 5, (50, 3))
    t_abs = T0 + 0.2 + np.linspace(0, 0.09, 50)
    cols = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "timestamp": t_abs}
    msg = _cloud(ts, T0 + 0.2, cols, ros1=False, big=True)
    path = tmp_path / "hesai"
    _write(path, [("/lidar", "sensor_msgs/msg/PointCloud2", T0 + 0.3, msg)], ros1=False)
    ext_t, ext_q = np.array([0.0, 0.0, 0.3]), Rotation.from_euler("z", 90, degrees=True).as_quat()
    pmap = read_bag(path, traj, extrinsic=(ext_t, ext_q), deskew=True)
    rot, pos = poses_at(traj, t_abs)
    body = Rotation.from_quat(ext_q).apply(pts) + ext_t
    np.testing.assert_allclose(pmap.points_xyz + pmap.origin_xyz, rot.apply(body) + pos, atol=1e-6)
    np.testing.assert_allclose(pmap.times_s, t_abs, rtol=0, atol=1e-6)


def test_cloud_columns_read_padded_rows_exactly() -> None:
    """An organised 2 x 2 cloud whose rows carry 8 bytes of padding; a multi-value field is skipped."""
    rec = np.zeros(4, dtype=np.dtype({"names": ["x", "y", "z"], "formats": ["<f4"] * 3,
                                      "offsets": [0, 4, 8], "itemsize": 16}))
    rec["x"], rec["y"], rec["z"] = [1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12]
    raw = rec.tobytes()
    data = raw[:32] + b"\xff" * 8 + raw[32:] + b"\xff" * 8
    field = types.SimpleNamespace
    msg = types.SimpleNamespace(
        fields=[field(name="x", offset=0, datatype=7, count=1), field(name="y", offset=4, datatype=7, count=1),
                field(name="z", offset=8, datatype=7, count=1), field(name="rgb3", offset=12, datatype=2, count=3)],
        is_bigendian=False, point_step=16, width=2, height=2, row_step=40, data=np.frombuffer(data, np.uint8))
    cols = cloud_columns(msg)
    assert sorted(cols) == ["x", "y", "z"]
    np.testing.assert_array_equal(cols["x"], [1, 2, 3, 4])
    np.testing.assert_array_equal(cols["z"], [9, 10, 11, 12])
    msg.fields.append(field(name="x", offset=4, datatype=7, count=1))  # a name given twice: the first counts
    np.testing.assert_array_equal(cloud_columns(msg)["x"], [1, 2, 3, 4])
    msg.data = data  # bytes, as another reader may hand them
    np.testing.assert_array_equal(cloud_columns(msg)["y"], [5, 6, 7, 8])
    msg.row_step = 30  # shorter than a row of points
    with pytest.raises(MapFormatError, match="does not fit"):
        cloud_columns(msg)


def test_bag_topics_are_named_when_the_choice_is_unclear(tmp_path: Path) -> None:
    path = tmp_path / "two.bag"
    ts = get_typestore(Stores.ROS1_NOETIC)
    cols = {"x": np.ones(3, np.float32), "y": np.ones(3, np.float32), "z": np.ones(3, np.float32)}
    _write(path, [("/front", "sensor_msgs/msg/PointCloud2", T0, _cloud(ts, T0, cols, ros1=True)),
                  ("/rear", "sensor_msgs/msg/PointCloud2", T0, _cloud(ts, T0, cols, ros1=True))], ros1=True)
    with pytest.raises(MapFormatError, match=r"several point cloud topics \(/front, /rear\): name one"):
        read_bag_scans(path)
    with pytest.raises(MapFormatError, match="no topic /top; the bag has: /front"):
        read_bag_scans(path, topic="/top")
    with pytest.raises(MapFormatError, match="no pose topic"):
        read_bag(path, topic="/front")
    assert len(read_bag_scans(path, topic="/rear")) == 1
    with pytest.raises(MapFormatError, match="no cloud lies within the poses' times"):
        read_bag(path, _motion().__class__(np.array([1.0, 2.0]), np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1))),
                 topic="/front")


def test_a_file_that_is_no_bag_is_one_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.bag"
    bad.write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 50)
    with pytest.raises(MapFormatError, match="not a readable ROS bag"):
        bag_topics(bad)


def test_the_command_line_lists_topics_and_assembles_a_bag(tmp_path: Path) -> None:
    """`info` lists a bag's topics, `classify` of a bag says to assemble it, `assemble` puts it
    together (the same map as the library) and says what it needs when the poses are missing."""
    import subprocess
    import sys

    from mapquality.io import read_map

    path = tmp_path / "drive.bag"
    _ouster_bag(path, ros1=True, rng=np.random.default_rng(3))
    mq = [sys.executable, "-m", "mapquality.cli"]
    res = subprocess.run([*mq, "info", str(path)], capture_output=True, text=True, check=False)
    assert res.returncode == 0 and "/os_cloud_node/points  sensor_msgs/msg/PointCloud2  3 messages" in res.stdout
    assert res.stdout.startswith(f"{path}: ROS recording of 0.6 s, 2 topics")  # odometry 0 .. 0.6 s
    assert "/odom  nav_msgs/msg/Odometry  13 messages (about 20 a second over the recording)" in res.stdout
    res = subprocess.run([*mq, "classify", str(path), "-o", str(tmp_path / "c.ply")], capture_output=True, text=True, check=False)
    assert res.returncode == 1 and "is a ROS recording, not a map" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    res = subprocess.run([*mq, "assemble", str(path), "-o", str(tmp_path / "m.ply")], capture_output=True, text=True, check=False)
    assert res.returncode == 1 and "--trajectory-topic TOPIC of the bag" in res.stderr
    out = tmp_path / "map.ply"
    res = subprocess.run([*mq, "assemble", str(path), "--trajectory-topic", "/odom", "--deskew", "-o", str(out)],
                         capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    assert "1,200 points from 3 scans" in res.stdout
    got, want = read_map(out), read_bag(path, trajectory_topic="/odom", deskew=True)
    np.testing.assert_allclose(got.points_xyz + got.origin_xyz, want.points_xyz + want.origin_xyz, atol=1e-6)
    np.testing.assert_array_equal(got.times_s, want.times_s)


def _pose_stamped(ts, t: float, pos: np.ndarray, quat: np.ndarray):
    g = ts.types
    pose = g["geometry_msgs/msg/Pose"](position=g["geometry_msgs/msg/Point"](x=pos[0], y=pos[1], z=pos[2]),
                                       orientation=g["geometry_msgs/msg/Quaternion"](
                                           x=quat[0], y=quat[1], z=quat[2], w=quat[3]))
    return g["geometry_msgs/msg/PoseStamped"](header=_header(ts, t, "map", False), pose=pose)


def test_the_real_ouster_recording_as_a_bag_is_the_recording_assembled(tmp_path: Path) -> None:
    """The real Ouster drive (../shared/data) published as its ROS driver does -- a PointCloud2
    per 0.1 s frame stamped at its first point, per-point ``t`` in uint32 ns from the stamp --
    with its KITTI poses as a PoseStamped topic: deskewed, the same map as the frames assembled
    from the file (322,536 points)."""
    import os

    from mapquality.io import assemble_scans, read_trajectory
    from mapquality.pointmap import PointMap

    env = os.environ.get("MAPQUALITY_SHARED_DATA")
    data = Path(env) if env else Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
    rec = data / "mobile/OS-1-128_v2.3.0_1024x10_lb_n3_points_sensorframe.npz"
    if not rec.is_file():
        pytest.skip(f"shared test data not found at {data} (set MAPQUALITY_SHARED_DATA)")
    kitti = rec.parent / "OS-1-128_v2.3.0_1024x10_lb_n3_poses_kitti.txt"
    d = np.load(rec)
    t_ns = d["t_ns"].astype(np.int64)
    t = (t_ns - t_ns.min()) / 1e9
    frame = np.minimum((t / 0.1).astype(int), 2)
    traj = read_trajectory(kitti, period_s=0.1)
    start = T0
    ts = get_typestore(Stores.ROS2_HUMBLE)
    msgs = []
    for i in range(3):
        sel = frame == i
        stamp_ns = int(t_ns[sel].min())
        cols = {"x": d["xyz"][sel, 0], "y": d["xyz"][sel, 1], "z": d["xyz"][sel, 2],
                "t": (t_ns[sel] - stamp_ns).astype(np.uint32)}
        stamp = start + (stamp_ns - t_ns.min()) / 1e9
        msgs.append(("/ouster/points", "sensor_msgs/msg/PointCloud2", stamp + 0.1, _cloud(ts, stamp, cols, ros1=False)))
        msgs.append(("/pose", "geometry_msgs/msg/PoseStamped", start + 0.1 * i,
                     _pose_stamped(ts, start + 0.1 * i, traj.positions_xyz[i], traj.quats_xyzw[i])))
    path = tmp_path / "ouster"
    _write(path, sorted(msgs, key=lambda m: m[2]), ros1=False)
    got = read_bag(path, trajectory_topic="/pose", deskew=True)
    scans = [PointMap(d["xyz"][frame == i].astype(np.float64), t[frame == i]) for i in range(3)]
    want = assemble_scans(scans, read_trajectory(kitti, period_s=0.1), deskew=True)
    assert got.n_points == want.n_points == 322_536
    order = np.argsort(frame, kind="stable")
    np.testing.assert_allclose(got.world_xyz(), want.world_xyz(), atol=1e-4)
    np.testing.assert_allclose(got.times_s - start, want.times_s, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(got.fields["scan"], frame[order])
    # the KITTI file itself, its poses a period apart from the first cloud's first point
    from_file = read_bag(path, read_trajectory(kitti, period_s=0.1), clock_from_first_point=True, deskew=True)
    np.testing.assert_allclose(from_file.world_xyz(), want.world_xyz(), atol=1e-4)


def test_a_broken_bag_folder_is_one_line_of_error(tmp_path: Path) -> None:
    """A ROS 2 bag folder whose metadata.yaml is not YAML: the parser's several-line message
    comes out as one line of the command's error."""
    import subprocess
    import sys

    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("garbage: [\n")
    res = subprocess.run([sys.executable, "-m", "mapquality.cli", "info", str(bag)], capture_output=True, text=True,
                         check=False)
    assert res.returncode == 1 and "not a readable ROS bag" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_a_livox_recording_is_assembled_from_its_custom_messages(tmp_path: Path, ros1: bool) -> None:
    """Livox's CustomMsg (what FAST-LIO records from a Livox LiDAR): each point at the message's
    time base plus its offset_time (ns); deskewed with the odometry, exactly the motion's world
    points; reflectivity and line kept."""
    from rosbags.typesys import get_types_from_msg

    from mapquality.io.rosbag import LIVOX_CLOUD_MSG, LIVOX_POINT_MSG

    pkg = "livox_ros_driver" if ros1 else "livox_ros_driver2"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    ts.register({**get_types_from_msg(LIVOX_POINT_MSG, f"{pkg}/msg/CustomPoint"),
                 **get_types_from_msg(LIVOX_CLOUD_MSG, f"{pkg}/msg/CustomMsg")})
    CP, CM = ts.types[f"{pkg}/msg/CustomPoint"], ts.types[f"{pkg}/msg/CustomMsg"]
    traj = _motion()
    rng = np.random.default_rng(8)
    msgs = [("/Odometry", "nav_msgs/msg/Odometry", t, _odometry(ts, t, pos, q, ros1=ros1))
            for t, pos, q in zip(traj.times_s, traj.positions_xyz, traj.quats_xyzw)]
    sweeps = []
    for k in range(2):
        base_ns = int((T0 + 0.15 + 0.1 * k) * 1e9)
        pts = rng.uniform(-8, 8, (300, 3)).astype(np.float32)
        off = np.sort(rng.integers(0, 100_000_000, 300)).astype(np.uint32)
        points = [CP(offset_time=int(o), x=float(a), y=float(b), z=float(c), reflectivity=7, tag=0, line=i % 6)
                  for i, (o, (a, b, c)) in enumerate(zip(off, pts))]
        msg = CM(header=_header(ts, base_ns / 1e9, "os_sensor", ros1), timebase=base_ns, point_num=300,
                 lidar_id=0, rsvd=np.zeros(3, np.uint8), points=points)
        msgs.append(("/livox/lidar", f"{pkg}/msg/CustomMsg", base_ns / 1e9 + 0.1, msg))
        sweeps.append((base_ns, pts, off))
    path = tmp_path / ("livox.bag" if ros1 else "livox")
    _write(path, sorted(msgs, key=lambda m: m[2]), ros1=ros1, ts=ts)
    pmap = read_bag(path, trajectory_topic="/Odometry", deskew=True)
    t = np.concatenate([1e-9 * (b + o.astype(np.float64)) for b, _, o in sweeps])
    rot, pos = poses_at(traj, t)
    p = np.concatenate([q for _, q, _ in sweeps]).astype(np.float64)
    np.testing.assert_allclose(pmap.points_xyz + pmap.origin_xyz, rot.apply(p) + pos, atol=1e-5)
    np.testing.assert_allclose(pmap.times_s, t, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(pmap.fields["line"], np.tile(np.arange(300) % 6, 2))
    assert set(np.unique(pmap.fields["reflectivity"])) == {7}


def test_the_bags_static_transforms_move_the_clouds_into_the_odometrys_frame(tmp_path: Path) -> None:
    """Odometry of the robot's base, clouds of the LiDAR on a mount: the chain base_link -> mount
    -> lidar in /tf_static (0.2 m up, then 0.1 m up and turned 90 degrees) is the extrinsic, found
    without --extrinsic; the command says so."""
    from mapquality.io.rosbag import frame_transform

    ts = get_typestore(Stores.ROS2_HUMBLE)
    g = ts.types
    traj = _motion()

    def stamped(parent: str, child: str, t: np.ndarray, q: np.ndarray):
        return g["geometry_msgs/msg/TransformStamped"](
            header=_header(ts, T0, parent, False), child_frame_id=child,
            transform=g["geometry_msgs/msg/Transform"](
                translation=g["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                rotation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))

    yaw = Rotation.from_euler("z", 90, degrees=True).as_quat()
    tf = g["tf2_msgs/msg/TFMessage"](transforms=[stamped("base_link", "mount", np.array([0, 0, 0.2]), np.array([0, 0, 0, 1.0])),
                                                 stamped("mount", "lidar", np.array([0, 0, 0.1]), yaw)])
    pts = np.random.default_rng(9).uniform(-5, 5, (60, 3))
    cols = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
    cloud = _cloud(ts, T0 + 0.2, cols, ros1=False)
    cloud.header.frame_id = "lidar"
    msgs = [("/tf_static", "tf2_msgs/msg/TFMessage", T0, tf), ("/lidar", "sensor_msgs/msg/PointCloud2", T0 + 0.3, cloud)]
    for t, pos, q in zip(traj.times_s, traj.positions_xyz, traj.quats_xyzw):
        odo = _odometry(ts, t, pos, q, ros1=False)
        odo.child_frame_id = "base_link"
        msgs.append(("/odom", "nav_msgs/msg/Odometry", t, odo))
    path = tmp_path / "robot"
    _write(path, sorted(msgs, key=lambda m: m[2]), ros1=False)
    pmap = read_bag(path, trajectory_topic="/odom")
    rot, pos = poses_at(traj, np.array([T0 + 0.2]))
    body = Rotation.from_quat(yaw).apply(pts) + [0, 0, 0.3]
    np.testing.assert_allclose(pmap.points_xyz + pmap.origin_xyz, rot.apply(body) + pos[0], atol=1e-6)
    assert "by the bag's static transforms" in pmap.metadata["bag_notes"][0]
    # the lookup itself, both ways round, and frames no chain joins
    t, q = frame_transform({("a", "b"): (np.array([1.0, 0, 0]), yaw)}, "a", "b")
    np.testing.assert_allclose(Rotation.from_quat(q).apply([1.0, 0, 0]) + t, [0, 0, 0], atol=1e-12)
    assert frame_transform({("a", "b"): (np.zeros(3), yaw)}, "a", "c") is None


def test_clouds_the_poses_do_not_reach_are_left_out_not_an_error(tmp_path: Path) -> None:
    """Poses reach one interval past their last: deskewed, a cloud whose points run beyond that
    is left out (and counted); placed by its first point, it stays while that point is reached."""
    path = tmp_path / "drive.bag"
    traj, _ = _ouster_bag(path, ros1=True, rng=np.random.default_rng(10))
    short = Trajectory(traj.times_s[:7], traj.positions_xyz[:7], traj.quats_xyzw[:7])  # up to 0.30 s
    deskewed = read_bag(path, short, deskew=True)
    assert deskewed.metadata["bag_scans_outside"] == 1 and deskewed.n_points == 800
    rigid = read_bag(path, short)
    assert rigid.metadata["bag_scans_outside"] == 0 and rigid.n_points == 1200


def test_an_empty_first_cloud_does_not_decide_the_time_unit(tmp_path: Path) -> None:
    """A driver's first message can be empty (or a few points): the unit of the per-point times
    (here uint32 ns offsets) is decided on a full cloud, so the later clouds' times are right."""
    ts = get_typestore(Stores.ROS1_NOETIC)

    def cols(n: int) -> dict[str, np.ndarray]:
        return {"x": np.ones(n, np.float32), "y": np.arange(n, dtype=np.float32), "z": np.zeros(n, np.float32),
                "t": (np.arange(n) * 50_000).astype(np.uint32)}

    msgs = [("/points", "sensor_msgs/msg/PointCloud2", T0 + 0.1 * k + 0.1, _cloud(ts, T0 + 0.1 * k, cols(n), ros1=True))
            for k, n in enumerate((0, 1500, 1500))]
    path = tmp_path / "start.bag"
    _write(path, msgs, ros1=True)
    scans = read_bag_scans(path)
    assert len(scans) == 2  # the empty message is no scan
    np.testing.assert_allclose(scans[0].times_s, T0 + 0.1 + np.arange(1500) * 50e-6, rtol=0, atol=1e-6)


def _transform(ts, t: float, parent: str, child: str, pos, quat, *, ros1: bool):
    g = ts.types
    return g["geometry_msgs/msg/TransformStamped"](
        header=_header(ts, t, parent, ros1), child_frame_id=child,
        transform=g["geometry_msgs/msg/Transform"](
            translation=g["geometry_msgs/msg/Vector3"](x=pos[0], y=pos[1], z=pos[2]),
            rotation=g["geometry_msgs/msg/Quaternion"](x=quat[0], y=quat[1], z=quat[2], w=quat[3])))


def _tf_bag(path: Path, rng: np.random.Generator, frame: str = "velodyne") -> tuple[list, object]:
    """A recording whose poses are only transforms, as Cartographer leaves them: ``map -> odom``
    (the SLAM's correction: turned 10 degrees, sliding 0.5 m/s along y, at 5 Hz) and ``odom ->
    base_link`` (the odometry of :func:`_motion`, 20 Hz) on /tf; ``base_link -> mount`` on /tf too
    but fixed (0.2 m up, published again and again as robot_state_publisher does), ``mount ->
    velodyne`` on /tf_static (0.1 m up, turned 90 degrees about z). The clouds are in ``velodyne``.
    Returns the sweeps and the true pose of velodyne in map as a function of time."""
    from rosbags.typesys import get_types_from_msg

    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    odo = _motion()
    turn = Rotation.from_euler("z", 10, degrees=True)
    yaw = Rotation.from_euler("z", 90, degrees=True)
    msgs = [("/tf_static", "tf2_msgs/msg/TFMessage", T0, ts.types["tf2_msgs/msg/TFMessage"](
        transforms=[_transform(ts, T0, "mount", "velodyne", [0, 0, 0.1], yaw.as_quat(), ros1=True)]))]
    for t in T0 + np.arange(0.0, 0.61, 0.2):
        corr = _transform(ts, t, "map", "odom", [0.0, 0.5 * (t - T0), 0.0], turn.as_quat(), ros1=True)
        msgs.append(("/tf", "tf2_msgs/msg/TFMessage", t, ts.types["tf2_msgs/msg/TFMessage"](transforms=[corr])))
    for t, pos, q in zip(odo.times_s, odo.positions_xyz, odo.quats_xyzw):
        both = [_transform(ts, t, "/odom", "base_link", pos, q, ros1=True),  # a leading slash, as ROS 1 allows
                _transform(ts, t, "base_link", "mount", [0, 0, 0.2], [0, 0, 0, 1.0], ros1=True)]
        msgs.append(("/tf", "tf2_msgs/msg/TFMessage", t, ts.types["tf2_msgs/msg/TFMessage"](transforms=both)))
    sweeps = _sweeps(rng)
    for stamp, pts, off in sweeps:
        cols = {"x": pts[:, 0].astype(np.float32), "y": pts[:, 1].astype(np.float32),
                "z": pts[:, 2].astype(np.float32), "t": np.round(off * 1e9).astype(np.uint32)}
        cloud = _cloud(ts, stamp, cols, ros1=True)
        cloud.header.frame_id = frame
        msgs.append(("/velodyne_points", "sensor_msgs/msg/PointCloud2", stamp + 0.1, cloud))
    _write(path, sorted(msgs, key=lambda m: m[2]), ros1=True, ts=ts)

    def truth(t: np.ndarray, pts: np.ndarray) -> np.ndarray:
        rot, pos = poses_at(odo, t)
        sensor = yaw.apply(pts) + [0, 0, 0.3]  # velodyne -> base_link
        in_odom = rot.apply(sensor) + pos
        return turn.apply(in_odom) + np.c_[np.zeros(t.size), 0.5 * (t - T0), np.zeros(t.size)]

    return sweeps, truth


def test_poses_from_the_transform_tree_place_the_clouds_through_the_whole_chain(tmp_path: Path) -> None:
    """--trajectory-topic /tf: the clouds' frame is looked up in the tree (map -> odom -> base_link
    moving, base_link -> mount -> velodyne fixed, on /tf and /tf_static), every point deskewed with
    the chain at its own time, exactly (each link moves linearly at a constant turn rate)."""
    path = tmp_path / "carto.bag"
    sweeps, truth = _tf_bag(path, np.random.default_rng(11))
    pmap = read_bag(path, trajectory_topic="/tf", deskew=True)
    order = np.argsort(pmap.times_s, kind="stable")
    t_all = np.concatenate([stamp + off for stamp, _, off in sweeps])
    pts_all = np.concatenate([pts.astype(np.float32).astype(np.float64) for _, pts, _ in sweeps])
    want = truth(t_all, pts_all)
    got = (pmap.points_xyz + pmap.origin_xyz)[order]
    np.testing.assert_allclose(got, want[np.argsort(t_all, kind="stable")], atol=1e-5)
    note = pmap.metadata["bag_notes"][0]
    assert "frame 'base_link' in 'map' along map -> odom -> base_link -> mount -> velodyne (2 moving transforms" in note
    assert "moved from 'velodyne' into 'base_link'" in note
    # in the odometry's frame instead: the map -> odom correction is left out
    in_odom = read_bag(path, trajectory_topic="/tf", world_frame="odom", deskew=True)
    turn, shift = Rotation.from_euler("z", 10, degrees=True), np.c_[np.zeros(t_all.size), 0.5 * (t_all - T0), 0 * t_all]
    want_odom = turn.inv().apply(want - shift)
    np.testing.assert_allclose((in_odom.points_xyz + in_odom.origin_xyz)[np.argsort(in_odom.times_s, kind="stable")],
                               want_odom[np.argsort(t_all, kind="stable")], atol=1e-5)


def test_a_transform_tree_that_cannot_place_the_clouds_is_one_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "carto.bag"
    _tf_bag(path, np.random.default_rng(12))
    with pytest.raises(MapFormatError, match=r"frame 'base' is not above the clouds' frame .*expected one of mount, "
                                             r"base_link, odom, map"):
        read_bag(path, trajectory_topic="/tf", world_frame="base")
    with pytest.raises(MapFormatError, match="nothing moves on the chain base_link -> mount -> velodyne"):
        read_bag(path, trajectory_topic="/tf", world_frame="base_link")
    with pytest.raises(MapFormatError, match="nothing moves on the chain mount -> velodyne"):
        read_bag(path, trajectory_topic="/tf_static")  # the static tree alone
    with pytest.raises(MapFormatError, match="expected nav_msgs/msg/Odometry or .* \\(or a transform topic such as /tf\\)"):
        read_bag(path, trajectory_topic="/velodyne_points")
    odom = tmp_path / "odom.bag"
    _ouster_bag(odom, ros1=True, rng=np.random.default_rng(12))
    with pytest.raises(MapFormatError, match="--world-frame is for poses from a transform topic"):
        read_bag(odom, trajectory_topic="/odom", world_frame="map")


def test_the_command_line_takes_poses_from_the_transform_tree_and_says_how(tmp_path: Path) -> None:
    import subprocess
    import sys

    path = tmp_path / "carto.bag"
    _tf_bag(path, np.random.default_rng(13))
    out = tmp_path / "map.ply"
    res = subprocess.run([sys.executable, "-m", "mapquality.cli", "assemble", str(path), "--trajectory-topic", "/tf",
                          "--world-frame", "/map", "--deskew", "-o", str(out)], capture_output=True, text=True,
                         check=False)
    assert res.returncode == 0, res.stderr
    assert "1,200 points from 3 scans" in res.stdout
    assert "note: poses from /tf: frame 'base_link' in 'map' along map -> odom -> base_link" in res.stderr
    res = subprocess.run([sys.executable, "-m", "mapquality.cli", "assemble", str(path), "--trajectory-topic", "/tf",
                          "--world-frame", "world", "-o", str(out)], capture_output=True, text=True, check=False)
    assert res.returncode == 1 and len(res.stderr.strip().splitlines()) == 1
    assert "frame 'world' is not above the clouds' frame" in res.stderr


def test_a_frame_with_two_parents_or_none_is_named(tmp_path: Path) -> None:
    from rosbags.typesys import get_types_from_msg

    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    TF = ts.types["tf2_msgs/msg/TFMessage"]
    pts = np.random.default_rng(14).uniform(-5, 5, (50, 3)).astype(np.float32)

    def bag(name: str, parents: list[str], frame: str) -> Path:
        msgs = []
        for k in range(3):
            t = T0 + 0.1 * k
            msgs.append(("/tf", "tf2_msgs/msg/TFMessage", t, TF(transforms=[
                _transform(ts, t, p, "base_link", [0.1 * k, 0, 0], [0, 0, 0, 1.0], ros1=True) for p in parents])))
        cloud = _cloud(ts, T0 + 0.1, {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}, ros1=True)
        cloud.header.frame_id = frame
        msgs.append(("/points", "sensor_msgs/msg/PointCloud2", T0 + 0.15, cloud))
        path = tmp_path / name
        _write(path, sorted(msgs, key=lambda m: m[2]), ros1=True, ts=ts)
        return path

    with pytest.raises(MapFormatError, match="frame 'base_link' has two parents in the bag's transforms "
                                             r"\('odom' and 'map'\)"):
        read_bag(bag("two.bag", ["odom", "map"], "base_link"), trajectory_topic="/tf")
    with pytest.raises(MapFormatError, match=r"the clouds' frame 'lidar' is in none of the transforms on /tf or "
                                             r"/tf_static \(their frames: base_link, odom\)"):
        read_bag(bag("none.bag", ["odom"], "lidar"), trajectory_topic="/tf")
    ok = read_bag(bag("ok.bag", ["odom"], "base_link"), trajectory_topic="/tf")  # the clouds of the moving frame
    np.testing.assert_allclose(ok.points_xyz + ok.origin_xyz, pts + [0.1, 0, 0], atol=1e-6)
    assert "along odom -> base_link (1 moving transform, 3 poses)" in ok.metadata["bag_notes"][0]


def test_the_first_cloud_message_is_read_with_its_channels(tmp_path: Path) -> None:
    """sensor_msgs/PointCloud (Point32 points, float channels): the same map as the PointCloud2
    recording of the same sweeps, intensity kept, the time channel read as offsets from the stamp."""
    ts = get_typestore(Stores.ROS1_NOETIC)
    g = ts.types
    rng = np.random.default_rng(15)
    traj = _motion()
    msgs = [("/odom", "nav_msgs/msg/Odometry", t, _odometry(ts, t, pos, q, ros1=True))
            for t, pos, q in zip(traj.times_s, traj.positions_xyz, traj.quats_xyzw)]
    sweeps = _sweeps(rng)
    for stamp, pts, off in sweeps:
        p32 = [g["geometry_msgs/msg/Point32"](x=float(a), y=float(b), z=float(c)) for a, b, c in pts.astype(np.float32)]
        chans = [g["sensor_msgs/msg/ChannelFloat32"](name="intensity", values=np.arange(len(pts), dtype=np.float32)),
                 g["sensor_msgs/msg/ChannelFloat32"](name="time", values=off.astype(np.float32)),
                 g["sensor_msgs/msg/ChannelFloat32"](name="summary", values=np.zeros(3, np.float32))]
        msgs.append(("/cloud", "sensor_msgs/msg/PointCloud", stamp + 0.1, g["sensor_msgs/msg/PointCloud"](
            header=_header(ts, stamp, "os_sensor", True), points=p32, channels=chans)))
    path = tmp_path / "old.bag"
    _write(path, sorted(msgs, key=lambda m: m[2]), ros1=True, ts=ts)
    pmap = read_bag(path, trajectory_topic="/odom", deskew=True)
    assert pmap.n_points == 1200 and "summary" not in pmap.fields
    np.testing.assert_array_equal(pmap.fields["intensity"][:400], np.arange(400, dtype=np.float32))
    t_all = np.concatenate([stamp + off.astype(np.float32).astype(np.float64) for stamp, _, off in sweeps])
    np.testing.assert_allclose(pmap.times_s, t_all, rtol=0, atol=1e-6)
    rot, pos = poses_at(traj, t_all)
    body = np.concatenate([pts.astype(np.float32) for _, pts, _ in sweeps]).astype(np.float64)
    np.testing.assert_allclose(pmap.points_xyz + pmap.origin_xyz, rot.apply(body) + pos, atol=1e-5)


def test_a_recording_too_large_for_memory_is_refused_with_the_every_that_fits(tmp_path: Path, monkeypatch) -> None:
    """Three clouds of 400 points (x y z, time, float32 intensity, uint16 ring: 38 bytes a point,
    twice while put together: 91,200 bytes) in a 60,000-byte budget: refused after the first
    cloud, naming --every 3 (0.7 of the budget holds a third); --every 3 then fits."""
    path = tmp_path / "drive.bag"
    _ouster_bag(path, ros1=True, rng=np.random.default_rng(16))
    monkeypatch.setenv("MAPQUALITY_MEMORY_BYTES", "60000")
    with pytest.raises(MapFormatError, match=r"3 clouds of about 400 points make about 1,200 points, about 0.087 MB to "
                                             r"put together, and 0.057 MB is free: keep fewer clouds \(--every 3\)"):
        read_bag_scans(path)
    assert len(read_bag_scans(path, every=3)) == 1


def test_registered_clouds_are_put_together_as_they_are(tmp_path: Path) -> None:
    """Clouds in the map's frame already (FAST-LIO's /cloud_registered): --registered stacks them
    as they are, each point timed by its stamp and offset, with a scan field; clouds in the root
    frame of the bag's transform tree are taken so by themselves; poses or deskew with them are an
    error."""
    import subprocess
    import sys

    from mapquality.io import read_map

    path = tmp_path / "drive.bag"
    _, sweeps = _ouster_bag(path, ros1=True, rng=np.random.default_rng(18))
    pmap = read_bag(path, registered=True)
    pts = np.concatenate([p for _, p, _ in sweeps]).astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(pmap.points_xyz + pmap.origin_xyz, pts, rtol=0, atol=1e-9)
    np.testing.assert_allclose(pmap.times_s, np.concatenate([s + off for s, _, off in sweeps]), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(pmap.fields["scan"], np.repeat([0, 1, 2], 400))
    with pytest.raises(MapFormatError, match="registered clouds are in the map's frame already"):
        read_bag(path, registered=True, deskew=True)
    out = tmp_path / "reg.ply"
    res = subprocess.run([sys.executable, "-m", "mapquality.cli", "assemble", str(path), "--registered", "-o", str(out)],
                         capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    assert "1,200 points from 3 scans (in the map's frame already, as they are;" in res.stdout
    np.testing.assert_allclose(read_map(out).world_xyz(), pmap.world_xyz(), rtol=0, atol=1e-9)
    # clouds published in the transform tree's root frame ('map') are registered ones: as they are
    tf_path = tmp_path / "carto.bag"
    tf_sweeps, _ = _tf_bag(tf_path, np.random.default_rng(19), frame="map")
    in_map = read_bag(tf_path, trajectory_topic="/tf")
    assert in_map.metadata["registered"] and "the root of the transforms on /tf" in in_map.metadata["bag_notes"][0]
    want = np.concatenate([p for _, p, _ in tf_sweeps]).astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(in_map.points_xyz + in_map.origin_xyz, want, rtol=0, atol=1e-9)
    with pytest.raises(MapFormatError, match="expected no --deskew or --extrinsic"):
        read_bag(tf_path, trajectory_topic="/tf", deskew=True)
    moved = tmp_path / "velo.bag"
    _tf_bag(moved, np.random.default_rng(19))
    assert read_bag(moved, trajectory_topic="/tf").metadata.get("registered") is None  # velodyne is no root
