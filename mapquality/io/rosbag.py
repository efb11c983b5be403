"""Scans and poses from a ROS recording: ROS 1 ``.bag``, ROS 2 bags (a folder with
``metadata.yaml``, or its ``.db3`` / ``.mcap`` file), read with the pure-Python ``rosbags``
package (no ROS installation needed).

A SLAM engineer's raw material is often the recording itself: the LiDAR's ``sensor_msgs/PointCloud2``
messages (or the older ``sensor_msgs/PointCloud``, its channels as fields; or Livox's
``livox_ros_driver/CustomMsg``: its time base plus each point's ``offset_time``, both ns) in the
sensor frame, and the poses -- a TUM / KITTI file the SLAM system wrote, its odometry topic in the
same bag (``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped`` or ``PoseWithCovarianceStamped``),
or its transform tree (``/tf``: :func:`tf_trajectory`). Each cloud message is one scan for
:func:`mapquality.io.scans.assemble_scans`:

* its points are the message's ``x, y, z`` (any numeric ``PointField`` types, either byte order,
  rows padded or not); points that are not finite, or exactly at the sensor's origin (where the
  Ouster and other drivers put a beam with no return in an organised cloud), are no points;
* every other numeric single-value field is kept (``intensity``, ``ring``, ``reflectivity`` ...);
* time: the per-point time field, found by name as for map files (``time``, ``t``,
  ``timestamp``, ``offset_time`` ..., unit detected; :mod:`mapquality.io.times`), taken as it is
  when it is on the message stamp's clock (within a day of it) and otherwise as offsets from the
  stamp (Velodyne, Ouster, Hesai and Livox drivers all write offsets); a cloud without one gets
  its stamp for every point. The stamp is the message header's (the bag's receive time when the
  header is zero).

Odometry poses are of the message's ``child_frame_id`` (the robot's body) unless the cloud's frame
is that frame; :func:`mapquality.io.scans.apply_extrinsic` moves scans from the sensor frame into the body frame first
(``assemble --extrinsic``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mapquality.errors import MapFormatError
from mapquality.io.scans import check_fits
from mapquality.io.times import (
    TimeUnitArg,
    detect_time_unit,
    find_time_field,
    on_clock_of,
    to_seconds,
)
from mapquality.pointmap import PointMap, Trajectory

CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
#: Livox's own cloud message (FAST-LIO and other Livox pipelines record it): a time base in ns
#: and per-point ``offset_time`` (ns), ``x, y, z``, ``reflectivity``, ``tag``, ``line``.
LIVOX_TYPES = ("livox_ros_driver/msg/CustomMsg", "livox_ros_driver2/msg/CustomMsg")
#: The first ROS cloud message (older drivers and recordings): ``geometry_msgs/Point32`` points
#: and float ``channels`` of one value per point (``intensity``, a time ...).
CLOUD1_TYPE = "sensor_msgs/msg/PointCloud"
POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped",
              "geometry_msgs/msg/PoseWithCovarianceStamped")

#: ``sensor_msgs/PointField`` datatype codes and their numpy types.
POINT_FIELD_TYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}

#: A cloud of at least this many points decides the unit of the per-point times for the recording.
_UNIT_POINTS = 1000



def is_bag(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a ROS recording: a ``.bag`` / ``.db3`` / ``.mcap`` file, or a folder
    holding a ROS 2 bag's ``metadata.yaml``."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.suffix.lower() in (".bag", ".db3", ".mcap")


def _reader(path: Path) -> Any:
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:
        raise MapFormatError("reading ROS bags needs the rosbags package (pip install rosbags)") from None
    bag = path
    if path.suffix.lower() in (".db3", ".mcap") and (path.parent / "metadata.yaml").is_file():
        bag = path.parent  # a ROS 2 bag is read as its folder
    if not path.exists():
        raise MapFormatError(f"{path}: no such ROS bag")
    return AnyReader([bag], default_typestore=_typestore())


#: Livox's message definitions (``livox_ros_driver`` and ``livox_ros_driver2`` alike), for a ROS 2
#: bag that does not carry its own.
LIVOX_POINT_MSG = """uint32 offset_time
float32 x
float32 y
float32 z
uint8 reflectivity
uint8 tag
uint8 line
"""
LIVOX_CLOUD_MSG = """std_msgs/Header header
uint64 timebase
uint32 point_num
uint8 lidar_id
uint8[3] rsvd
CustomPoint[] points
"""


def _typestore() -> Any:
    """ROS 2 Humble's message types, and Livox's."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for pkg in ("livox_ros_driver", "livox_ros_driver2"):
        types.update(get_types_from_msg(LIVOX_POINT_MSG, f"{pkg}/msg/CustomPoint"))
        types.update(get_types_from_msg(LIVOX_CLOUD_MSG, f"{pkg}/msg/CustomMsg"))
    store.register(types)
    return store


def bag_topics(path: str | os.PathLike[str]) -> list[tuple[str, str, int]]:
    """The recording's topics: ``(topic, message type, message count)``, in topic order.

    Raises:
        MapFormatError: rosbags is missing, or the file is not a readable bag.
    """
    return bag_summary(path)[0]


def bag_summary(path: str | os.PathLike[str]) -> tuple[list[tuple[str, str, int]], float]:
    """The recording's topics (:func:`bag_topics`) and how long it runs, seconds (first to last
    message as recorded; 0 for an empty bag).

    Raises:
        MapFormatError: rosbags is missing, or the file is not a readable bag.
    """
    p = Path(path)

    def read() -> tuple[list[tuple[str, str, int]], float]:
        try:
            with _reader(p) as reader:
                topics = sorted((c.topic, c.msgtype, int(c.msgcount)) for c in reader.connections)
                return topics, (max(0.0, 1e-9 * float(reader.duration)) if topics else 0.0)
        except MapFormatError:
            raise
        except Exception as exc:  # noqa: BLE001  (rosbags raises its own error types)
            raise MapFormatError(f"{p}: not a readable ROS bag ({type(exc).__name__}: {exc})") from None

    topics, span = _once(p, "summary", read)
    return list(topics), span


def _once(path: Path, what: Any, compute: Any) -> Any:
    """``compute()``, done once per version of the bag (its path, modification time and size) for
    the several lookups one command makes (the topic list, each transform topic's series); the
    last bag's answers only are kept. A path that cannot be stat'ed is computed every time (the
    reader then says what is wrong)."""
    try:
        st = path.stat()
    except OSError:
        return compute()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    if _BAG_CACHE.get("key") != key:
        _BAG_CACHE.clear()
        _BAG_CACHE["key"] = key
    if what not in _BAG_CACHE:
        _BAG_CACHE[what] = compute()
    return _BAG_CACHE[what]


#: :func:`_once`'s answers for the last bag, and that bag's key.
_BAG_CACHE: dict[Any, Any] = {}


def _pick_topic(path: Path, topics: list[tuple[str, str, int]], wanted: str | None, types: Sequence[str],
                what: str, hint: str = "") -> str:
    """The topic to read: ``wanted`` (which must have one of ``types``), or the only one of them."""
    of_type = [t for t, m, _ in topics if m in types]
    listing = ", ".join(f"{t} ({m})" for t, m, _ in topics) or "none"
    if wanted is not None:
        found = [(t, m) for t, m, _ in topics if t == wanted]
        if not found:
            raise MapFormatError(f"{path}: no topic {wanted}; the bag has: {listing}")
        if found[0][1] not in types:
            raise MapFormatError(f"{path}: topic {wanted} is {found[0][1]}, expected {' or '.join(types)}{hint}")
        return wanted
    if len(of_type) == 1:
        return of_type[0]
    if not of_type:
        raise MapFormatError(f"{path}: no {what} topic ({' or '.join(types)}{hint}); the bag has: {listing}")
    raise MapFormatError(f"{path}: several {what} topics ({', '.join(of_type)}): name one")


def _stamp_s(header: Any, fallback_ns: int) -> float:
    s = float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)
    return s if s > 0 else 1e-9 * float(fallback_ns)


def cloud_columns(msg: Any) -> dict[str, np.ndarray]:
    """A ``PointCloud2`` message's numeric single-value fields as arrays, one value per point
    (``height * width`` points, row by row).

    Raises:
        MapFormatError: no ``x, y, z``, or a field or buffer that does not fit the message's
            ``point_step`` / ``row_step``.
    """
    endian = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        code = POINT_FIELD_TYPES.get(int(f.datatype))
        if code is None or int(f.count) != 1 or str(f.name) in names:
            continue  # padding, a multi-value field or a name given twice: nothing mapquality uses
        names.append(str(f.name))
        formats.append(endian + code)
        offsets.append(int(f.offset))
    if not {"x", "y", "z"} <= set(names):
        raise MapFormatError(f"point cloud without x, y, z fields (fields: {', '.join(f.name for f in msg.fields)})")
    step, width, height = int(msg.point_step), int(msg.width), int(msg.height)
    row = int(msg.row_step) or step * width
    raw = msg.data
    data = (np.frombuffer(raw, dtype=np.uint8) if isinstance(raw, (bytes, bytearray, memoryview))
            else np.asarray(raw, dtype=np.uint8).reshape(-1))
    if width * step > row or data.size < row * height or max(
            o + np.dtype(f).itemsize for o, f in zip(offsets, formats)) > step:
        raise MapFormatError(f"point cloud of {height} x {width} points of {step} bytes does not fit its "
                             f"{data.size} bytes (row_step {row})")
    rows = np.ascontiguousarray(data[: row * height].reshape(height, row)[:, : width * step]).reshape(-1)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    points = rows.view(dtype)
    return {n: points[n].astype(points[n].dtype.newbyteorder("="), copy=True) for n in names}


def read_bag_scans(
    path: str | os.PathLike[str],
    *,
    topic: str | None = None,
    every: int = 1,
    time_field: str | None = None,
    time_unit: TimeUnitArg = "auto",
    progress: Any = None,
) -> list[PointMap]:
    """The recording's point clouds on ``topic``, one scan each, in time order (module docstring).

    Args:
        path: the bag.
        topic: the ``PointCloud2`` topic; None = the bag's only one.
        every: keep every ``every``-th message (a long recording at 10-20 Hz is many scans).
        progress: called with ``("clouds", share read)``.
        time_field: the per-point time field's name; None = detect.
        time_unit: its unit; ``"auto"`` = detect.

    Returns:
        The scans in the sensor frame, each with a time per point (seconds, the stamps' clock) and
        ``metadata["frame_id"]``.

    Raises:
        MapFormatError: no such or no unique cloud topic, a message without x, y, z, or no points.
    """
    p = Path(path)
    if every < 1:
        raise MapFormatError(f"every must be 1 or more, found {every}")
    wanted = _pick_topic(p, bag_topics(p), topic, (CLOUD_TYPE, CLOUD1_TYPE, *LIVOX_TYPES), "point cloud")
    scans: list[PointMap] = []
    unit: Any = None
    with _reader(p) as reader:
        conns = [c for c in reader.connections if c.topic == wanted]
        total = max(1, sum(int(c.msgcount) for c in conns))
        for k, (conn, bag_ns, raw) in enumerate(reader.messages(connections=conns)):
            if k % every:
                continue
            if progress is not None:
                progress("clouds", k / total)
            msg = reader.deserialize(raw, conn.msgtype)
            livox = conn.msgtype in LIVOX_TYPES
            try:
                cols = (livox_columns(msg) if livox else cloud1_columns(msg) if conn.msgtype == CLOUD1_TYPE
                        else cloud_columns(msg))
            except MapFormatError as exc:
                raise MapFormatError(f"{p}: message {k} on {wanted}: {exc}") from None
            stamp = _stamp_s(msg.header, bag_ns)
            no_time = False
            xyz = np.column_stack([cols.pop(c).astype(np.float64) for c in ("x", "y", "z")])
            try:
                tname = None if livox else find_time_field(list(cols), time_field)
            except MapFormatError as exc:
                raise MapFormatError(f"{p}: topic {wanted}: {exc}") from None
            if livox:  # the message's time base plus each point's offset, both in ns
                t = 1e-9 * (float(msg.timebase) + cols["offset_time"].astype(np.float64))
                if msg.timebase == 0:
                    t = t + stamp
            elif tname is not None:
                raw_t = cols.pop(tname)
                this = unit or (detect_time_unit(tname, raw_t)[0] if time_unit == "auto" else time_unit)
                if unit is None and raw_t.size >= _UNIT_POINTS:
                    unit = this  # decided on the first full cloud, for all (a few points could mislead)
                t = to_seconds(raw_t, this)
                if not on_clock_of(t, stamp):
                    t = stamp + t  # offsets from the stamp, as the drivers write them
            else:
                t = np.full(xyz.shape[0], stamp)
                no_time = True
            keep = np.isfinite(xyz).all(axis=1) & np.isfinite(t) & np.any(xyz != 0.0, axis=1)
            if not keep.any():
                continue  # a message with no return at all (a blocked sensor): no scan
            fields = {n: v[keep] for n, v in cols.items()}
            scans.append(PointMap(xyz[keep], t[keep], fields, source=f"{p}:{wanted}#{k}",
                                  time_field="time", time_unit="s",
                                  metadata={"format": "rosbag", "frame_id": str(msg.header.frame_id),
                                            **({"bag_no_point_time": True} if no_time else {})}))
            if len(scans) == 1:
                check_fits(p, scans[0], -(-total // every), every)
    if not scans:
        raise MapFormatError(f"{p}: topic {wanted} holds no points")
    return scans


def cloud1_columns(msg: Any) -> dict[str, np.ndarray]:
    """A ``sensor_msgs/PointCloud`` message's ``x, y, z`` (float32) and its channels of one value
    per point, by name (a channel of another length is not per point: left out)."""
    pts = msg.points
    n = len(pts)
    cols = {a: np.fromiter((getattr(q, a) for q in pts), dtype=np.float32, count=n) for a in "xyz"}
    for ch in msg.channels:
        values = np.asarray(ch.values, dtype=np.float32).reshape(-1)
        name = str(ch.name)
        if values.size == n and name and name not in cols:
            cols[name] = values
    return cols


def livox_columns(msg: Any) -> dict[str, np.ndarray]:
    """A Livox ``CustomMsg``'s points as arrays: ``x, y, z`` (float32), ``offset_time`` (uint32 ns
    from ``timebase``), ``reflectivity``, ``tag``, ``line`` (uint8).

    Raises:
        MapFormatError: a message whose points lack those attributes.
    """
    pts = msg.points
    n = len(pts)
    spec = (("x", np.float32), ("y", np.float32), ("z", np.float32), ("offset_time", np.uint32),
            ("reflectivity", np.uint8), ("tag", np.uint8), ("line", np.uint8))
    try:
        return {name: np.fromiter((getattr(q, name) for q in pts), dtype=dt, count=n) for name, dt in spec}
    except AttributeError as exc:
        raise MapFormatError(f"a Livox CustomMsg point without {exc.name}") from None


def read_bag_trajectory(path: str | os.PathLike[str], *, topic: str | None = None) -> Trajectory:
    """The poses on ``topic`` (``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped`` or
    ``PoseWithCovarianceStamped``; None = the bag's only one), by their header stamps.

    Raises:
        MapFormatError: no such or no unique pose topic, or fewer than one pose.
    """
    return _bag_poses(Path(path), topic)[0]


def _bag_poses(p: Path, topic: str | None) -> tuple[Trajectory, str]:
    """:func:`read_bag_trajectory` and the frame the poses are of (an Odometry's
    ``child_frame_id``; "" when the message type does not say)."""
    wanted = _pick_topic(p, bag_topics(p), topic, POSE_TYPES, "pose",
                         hint=" (or a transform topic such as /tf)")
    times, pos, quat = [], [], []
    frame = ""
    with _reader(p) as reader:
        conns = [c for c in reader.connections if c.topic == wanted]
        for conn, bag_ns, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            frame = str(getattr(msg, "child_frame_id", "") or "")
            pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
            times.append(_stamp_s(msg.header, bag_ns))
            pos.append((pose.position.x, pose.position.y, pose.position.z))
            quat.append((pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w))
    if not times:
        raise MapFormatError(f"{p}: topic {wanted} holds no poses")
    t = np.asarray(times)
    _, first = np.unique(t, return_index=True)  # a pose published twice at one stamp counts once
    q = np.asarray(quat, dtype=np.float64)[first]
    norm = np.linalg.norm(q, axis=1)
    if not np.all(np.abs(norm - 1.0) < 1e-3):
        raise MapFormatError(f"{p}: topic {wanted} has orientations that are not unit quaternions")
    return Trajectory(t[first], np.asarray(pos, dtype=np.float64)[first], q / norm[:, None]), frame


TF_TYPE = "tf2_msgs/msg/TFMessage"
#: Transform messages: tf2's, and the old ``tf`` package's of early ROS 1 recordings.
TF_TYPES = (TF_TYPE, "tf/msg/tfMessage")


def static_transforms(path: str | os.PathLike[str]) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]:
    """The recording's static transforms (``/tf_static``): ``(parent, child) -> (translation,
    quaternion xyzw)``, the pose of ``child`` in ``parent`` (``p_parent = R p_child + t``); empty
    without that topic."""
    p = Path(path)
    if not any(t == "/tf_static" and m in TF_TYPES for t, m, _ in bag_topics(p)):
        return {}
    return {key: (v[-1], q[-1]) for key, (_, v, q) in _tf_edges(p, "/tf_static").items()}  # the latest of each


def _tf_series(reader: Any, topic: str) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Every transform on ``topic`` (a ``TFMessage`` topic, as ``/tf``), by edge: ``(parent, child)
    -> (times s, translations (n, 3), quaternions xyzw (n, 4))`` in time order, one per stamp."""
    raw_series: dict[tuple[str, str], list[tuple[float, tuple[float, ...]]]] = {}
    conns = [c for c in reader.connections if c.topic == topic]
    for conn, bag_ns, raw in reader.messages(connections=conns):
        for tr in reader.deserialize(raw, conn.msgtype).transforms:
            v, r = tr.transform.translation, tr.transform.rotation
            key = (str(tr.header.frame_id).lstrip("/"), str(tr.child_frame_id).lstrip("/"))
            raw_series.setdefault(key, []).append(
                (_stamp_s(tr.header, bag_ns), (v.x, v.y, v.z, r.x, r.y, r.z, r.w)))
    out = {}
    for key, rows in raw_series.items():
        t = np.array([r[0] for r in rows])
        vals = np.array([r[1] for r in rows], dtype=np.float64)
        order = np.argsort(t, kind="stable")
        t, vals = t[order], vals[order]
        _, first = np.unique(t, return_index=True)  # one transform per stamp
        q = vals[first, 3:]
        norm = np.linalg.norm(q, axis=1)
        if not np.all(np.abs(norm - 1.0) < 1e-3):
            raise MapFormatError(f"{topic}: the transform {key[0]} -> {key[1]} has rotations that are not unit "
                                 "quaternions")
        out[key] = (t[first], vals[first, :3], q / norm[:, None])
    return out


def _tf_edges(path: Path, topic: str) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """:func:`_tf_series` of the bag's ``topic``, read once for the lookups of one command."""

    def read() -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]]:
        with _reader(path) as reader:
            return _tf_series(reader, topic)

    return dict(_once(path, ("tf", topic), read))


def tf_trajectory(
    path: str | os.PathLike[str],
    cloud_frame: str,
    *,
    topic: str = "/tf",
    world_frame: str | None = None,
) -> tuple[Trajectory, str, tuple[np.ndarray, np.ndarray] | None, str]:
    """The poses of the clouds' frame from the recording's transform tree (``topic``, as ``/tf``,
    with ``/tf_static``), as a SLAM system that publishes only transforms (Cartographer's
    ``map -> odom -> base_link``) leaves them.

    The chain of transforms from ``cloud_frame`` up to ``world_frame`` (None = the root of its
    tree) is split at its last *moving* transform (one whose value changes over the recording):
    above it, the moving transforms are interpolated, each between its own stamps (positions
    linear, rotations along the shortest arc, as tf does) and composed at every stamp of any of them
    within the span they all cover; that is the trajectory of the moving transform's child frame
    (the robot's body). Below it the transforms are fixed (``/tf_static``, or on ``topic`` with
    one value): they are the extrinsic that moves the clouds into the body frame.

    Returns:
        (trajectory of the body frame in the world frame, the body frame's name, the extrinsic
        ``(translation, quaternion xyzw)`` with ``p_body = R p_cloud + t`` or None when the
        clouds are of the body frame itself, a one-line description of the chain).

    Raises:
        MapFormatError: the clouds' frame is in no transform, the world frame is not above it, a
            frame has two parents, nothing on the chain moves, or the moving transforms share no
            time.
    """
    from scipy.spatial.transform import Rotation

    from mapquality.io.scans import poses_at

    p = Path(path)
    cloud = cloud_frame.lstrip("/")
    world_frame = None if world_frame is None else world_frame.lstrip("/")
    series = _tf_edges(p, topic)
    fixed = static_transforms(p)
    # child -> (parent, times or None, translations, quaternions); a tf tree has one parent a frame
    parent_of: dict[str, tuple[str, np.ndarray | None, np.ndarray, np.ndarray]] = {}
    edges: list[tuple[tuple[str, str], tuple[np.ndarray | None, np.ndarray, np.ndarray]]] = list(series.items())
    edges += [(k, (None, v[None, :], q[None, :])) for k, (v, q) in fixed.items() if k not in series]
    for (parent, child), (t, v, q) in edges:
        if child in parent_of and parent_of[child][0] != parent:
            raise MapFormatError(f"{p}: frame '{child}' has two parents in the bag's transforms "
                                 f"('{parent_of[child][0]}' and '{parent}'): expected one tree")
        moves = t is not None and t.size > 1 and bool(np.ptp(np.c_[v, q], axis=0).max() > 1e-9)
        parent_of[child] = (parent, t if moves else None, v, q)
    frames = sorted({f for k, _ in edges for f in k})
    if cloud not in frames:
        raise MapFormatError(f"{p}: the clouds' frame '{cloud}' is in none of the transforms on {topic} or "
                             f"/tf_static (their frames: {', '.join(frames) or 'none'})")
    up = [cloud]
    while up[-1] in parent_of and up[-1] != world_frame:
        nxt = parent_of[up[-1]][0]
        if nxt in up:
            raise MapFormatError(f"{p}: the bag's transforms go round in a loop through frame '{nxt}'")
        up.append(nxt)
    if world_frame is not None and up[-1] != world_frame:
        raise MapFormatError(f"{p}: frame '{world_frame}' is not above the clouds' frame in the bag's "
                             f"transforms (the chain: {' -> '.join(reversed(up))}): expected one of "
                             f"{', '.join(up[1:]) or 'none'}")
    chain = [(parent_of[f][0], f, *parent_of[f][1:]) for f in reversed(up[:-1])]  # world first
    moving = [i for i, e in enumerate(chain) if e[2] is not None]
    if not moving:
        raise MapFormatError(f"{p}: nothing moves on the chain {' -> '.join(reversed(up))} of the bag's "
                             f"transforms ({topic}): expected a moving transform, as odom -> base_link")
    m = moving[-1]
    spans = [(float(chain[i][2][0]), float(chain[i][2][-1])) for i in moving]  # type: ignore[index]
    lo, hi = max(s[0] for s in spans), min(s[1] for s in spans)
    times = np.unique(np.concatenate([chain[i][2] for i in moving]))  # type: ignore[misc]
    times = times[(times >= lo) & (times <= hi)]
    if times.size < 2:
        raise MapFormatError(f"{p}: the moving transforms of {' -> '.join(reversed(up))} share no span of "
                             "time: expected them published over the same part of the recording")

    def compose(part: list[Any], n: int) -> tuple[Any, np.ndarray]:
        rot, pos = Rotation.identity(n), np.zeros((n, 3))
        for _, _, t_e, v_e, q_e in part:
            if t_e is None:
                r_e, p_e = Rotation.from_quat(np.repeat(q_e[:1], n, axis=0)), np.repeat(v_e[:1], n, axis=0)
            else:
                r_e, p_e = poses_at(Trajectory(t_e, v_e, q_e), times)
            pos = rot.apply(p_e) + pos
            rot = rot * r_e
        return rot, pos

    rot, pos = compose(chain[: m + 1], times.size)
    body = chain[m][1]
    extrinsic = None
    if m + 1 < len(chain):
        r_x, p_x = compose(chain[m + 1:], 1)
        extrinsic = (p_x[0], r_x.as_quat()[0])
    path_txt = " -> ".join([chain[0][0], *(e[1] for e in chain)])
    note = (f"poses from {topic}: frame '{body}' in '{chain[0][0]}' along {path_txt} ({len(moving)} moving "
            f"transform{'s' if len(moving) != 1 else ''}, {times.size:,} poses)"
            + (f", the clouds moved from '{cloud}' into '{body}' by the fixed transforms below it" if extrinsic
               is not None else ""))
    return Trajectory(times, pos, rot.as_quat()), body, extrinsic, note


def _tf_root(path: Path, topic: str, frame: str) -> bool:
    """Whether ``frame`` is the root of a transform tree on ``topic`` / ``/tf_static``: a parent
    in some transform, the child of none."""
    edges = set(_tf_edges(path, topic)) | set(static_transforms(path))
    return any(parent == frame for parent, _ in edges) and not any(child == frame for _, child in edges)


def _as_registered(path: Path, scans: list[PointMap], notes: list[str]) -> PointMap:
    """The clouds put together as they are (in the map's frame already), each point timed as
    read, with a ``scan`` field: identity poses over their time span."""
    from mapquality.io.scans import assemble_scans

    t0 = min(float(s.times_s.min()) for s in scans if s.times_s is not None)
    t1 = max(float(s.times_s.max()) for s in scans if s.times_s is not None)
    still = Trajectory(np.array([t0, max(t1, t0 + 1e-3)]), np.zeros((2, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))
    pmap = assemble_scans(scans, still, source=str(path), by_time=True)
    pmap.metadata["bag_scans_outside"] = 0
    pmap.metadata["registered"] = True
    if notes:
        pmap.metadata["bag_notes"] = notes
    return pmap


def frame_transform(tf: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]], source: str,
                    target: str) -> tuple[np.ndarray, np.ndarray] | None:
    """The transform taking points of frame ``source`` into frame ``target`` (``p_target = R
    p_source + t``) through a chain of ``tf``'s transforms in either direction, as (translation,
    quaternion xyzw); None when no chain joins them."""
    from scipy.spatial.transform import Rotation

    source, target = source.lstrip("/"), target.lstrip("/")
    # edges: frame -> (neighbour, R, t) with p_neighbour = R p_frame + t
    edges: dict[str, list[tuple[str, Any, np.ndarray]]] = {}
    for (parent, child), (t, q) in tf.items():
        rot = Rotation.from_quat(q)
        edges.setdefault(child, []).append((parent, rot, t))
        inv = rot.inv()
        edges.setdefault(parent, []).append((child, inv, -inv.apply(t)))
    best: dict[str, tuple[Any, np.ndarray]] = {source: (Rotation.identity(), np.zeros(3))}
    todo = [source]
    while todo:
        frame = todo.pop(0)
        rot, t = best[frame]
        for nb, r, tt in edges.get(frame, []):
            if nb not in best:
                best[nb] = (r * rot, r.apply(t) + tt)
                todo.append(nb)
    if target not in best:
        return None
    rot, t = best[target]
    return t, rot.as_quat()


def read_bag(
    path: str | os.PathLike[str],
    trajectory: Trajectory | None = None,
    *,
    topic: str | None = None,
    trajectory_topic: str | None = None,
    world_frame: str | None = None,
    registered: bool = False,
    extrinsic: tuple[np.ndarray, np.ndarray] | None = None,
    every: int = 1,
    deskew: bool = False,
    time_field: str | None = None,
    time_unit: TimeUnitArg = "auto",
    clock_from_first_point: bool = False,
    progress: Any = None,
) -> PointMap:
    """One map from a recording: its clouds (:func:`read_bag_scans`) placed with ``trajectory``
    (a file's poses on the stamps' clock) or the poses on ``trajectory_topic``
    (:func:`read_bag_trajectory`; for a transform topic such as ``/tf``, the clouds' frame in
    ``world_frame`` by :func:`tf_trajectory`), moved by ``extrinsic`` first, by
    :func:`mapquality.io.scans.assemble_scans` (``clock_from_first_point``: the file's pose times
    count from the first cloud's first point, a KITTI trajectory ``--period`` apart).
    ``registered``: the clouds are in the map's frame already (a SLAM system's registered
    scans, as FAST-LIO's ``/cloud_registered``): they are put together as they are, each point
    timed as read, with no poses; so are clouds whose frame is the root of the transform tree
    given as ``trajectory_topic``. Clouds recorded before the first pose or after
    the last (odometry starts after the driver) are left out; ``metadata["bag_scans_outside"]``
    counts them.

    Raises:
        MapFormatError: see the functions named; no cloud within the poses' span.
    """
    from mapquality.io.scans import CLOCK_SLACK_S, apply_extrinsic, assemble_scans, pose_reach

    p = Path(path)
    if registered and (trajectory is not None or trajectory_topic is not None or deskew or extrinsic is not None):
        raise MapFormatError("registered clouds are in the map's frame already: expected no poses, extrinsic or "
                             "deskew with them")
    scans = read_bag_scans(p, topic=topic, every=every, time_field=time_field, time_unit=time_unit,
                           progress=progress)
    notes: list[str] = []
    cloud = str(scans[0].metadata.get("frame_id", "")).lstrip("/")
    if registered:
        return _as_registered(p, scans, notes)
    tf_topic = trajectory is None and any(t == trajectory_topic and m in TF_TYPES for t, m, _ in bag_topics(p))
    if world_frame is not None and not tf_topic:
        raise MapFormatError("--world-frame is for poses from a transform topic (--trajectory-topic /tf)")
    if tf_topic:
        assert trajectory_topic is not None
        if not cloud:
            raise MapFormatError(f"{p}: the clouds carry no frame_id to look up in {trajectory_topic}: expected "
                                 "the sensor's frame in their header")
        if _tf_root(p, trajectory_topic, cloud) and world_frame in (None, cloud):
            notes.append(f"the clouds are in '{cloud}', the root of the transforms on {trajectory_topic}: put "
                         "together as they are (registered scans)")
            if deskew or extrinsic is not None:
                raise MapFormatError(f"the clouds are in '{cloud}' already, the root of the transforms: expected no "
                                     "--deskew or --extrinsic with them")
            return _as_registered(p, scans, notes)
        trajectory, body, found, note = tf_trajectory(p, cloud, topic=trajectory_topic, world_frame=world_frame)
        notes.append(note)
        if extrinsic is not None and found is not None:
            notes.append(f"--extrinsic was used as the pose of the clouds in '{body}' instead of the bag's fixed "
                         "transforms")
        extrinsic = found if extrinsic is None else extrinsic
    elif trajectory is None:
        trajectory, body = _bag_poses(p, trajectory_topic)
        if extrinsic is None and body and cloud and body.lstrip("/") != cloud:
            # odometry of the robot's body, clouds of the LiDAR: the static transform between them
            extrinsic = frame_transform(static_transforms(p), cloud, body)
            if extrinsic is None:
                notes.append(f"the poses are of frame '{body}' and the clouds of '{cloud}', and the bag has no "
                             "static transform between them: the clouds were placed as if in the poses' frame "
                             "(give --extrinsic if the LiDAR sits elsewhere on the robot)")
            else:
                notes.append(f"the clouds were moved from frame '{cloud}' into the poses' frame '{body}' by the "
                             "bag's static transforms (/tf_static)")
    elif clock_from_first_point:
        # poses a period apart from 0 (KITTI without times): the first at the first cloud's first point
        start = min(float(s.times_s.min()) for s in scans if s.times_s is not None)
        trajectory = Trajectory(trajectory.times_s - trajectory.times_s[0] + start, trajectory.positions_xyz,
                                trajectory.quats_xyzw)
    if deskew and any(s.metadata.get("bag_no_point_time") for s in scans):
        raise MapFormatError(f"{p}: deskewing needs a time per point, and the clouds have no time field (time, t, "
                             "timestamp, ...): leave out --deskew, or name the field with --time-field")
    T = trajectory.times_s
    # a cloud takes the pose at its first point, or deskewed each point its own: those must lie
    # where the poses reach
    lo, hi = pose_reach(T) if T.size > 1 else (T[0] - CLOCK_SLACK_S, T[-1] + CLOCK_SLACK_S)
    inside = [s for s in scans if s.times_s is not None and float(s.times_s.min()) >= lo
              and (float(s.times_s.max()) if deskew else float(s.times_s.min())) <= hi]
    if not inside:
        first, last = float(scans[0].times_s.min()), float(scans[-1].times_s.max())  # type: ignore[union-attr]
        raise MapFormatError(
            f"{p}: no cloud lies within the poses' times ({T[0]:.6f} .. {T[-1]:.6f} s; the clouds: "
            f"{first:.6f} .. {last:.6f} s): expected poses on the recording's clock")
    if extrinsic is not None:
        inside = apply_extrinsic(inside, *extrinsic)
    # the stamps are one clock for clouds and poses: each cloud goes with the pose at its time
    pmap = assemble_scans(inside, trajectory, deskew=deskew, source=str(p),
                          by_time=True)
    pmap.metadata["bag_scans_outside"] = len(scans) - len(inside)
    if notes:
        pmap.metadata["bag_notes"] = notes
    return pmap
