"""Selecting points from the browser: a click's ray and a rectangle through the client's camera.

viser point clouds are not clickable, so a click is answered with the ray viser sends
(``SceneClickEvent.ray_origin``/``ray_direction``, world frame) and a rectangle with its screen
corners (OpenCV image coordinates in 0..1, (0, 0) top left), projected through the camera the client
reports (``client.camera``: ``position``, ``wxyz`` with ``P_world = R p_camera + t``, OpenCV camera
axes: +z forward, +y down, +x right; ``fov`` vertical, radians; ``aspect`` = width / height).

Everything is vectorised over the points; nothing here imports viser.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def quat_wxyz_to_matrix(wxyz: np.ndarray) -> np.ndarray:
    """(3, 3) float64 rotation matrix of a (normalised here) quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(wxyz, dtype=np.float64) / np.linalg.norm(wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass(frozen=True)
class CameraState:
    """A client's camera, as viser reports it.

    Attributes:
        position: (3,) float64 metres, world frame (t of ``P_world = R p_camera + t``).
        wxyz: (4,) float64 unit quaternion (R).
        fov_y: vertical field of view, radians, in (0, pi).
        aspect: image width / height, > 0.
        image_height: pixels (for pixel-scaled tolerances), > 0.
    """

    position: np.ndarray
    wxyz: np.ndarray
    fov_y: float
    aspect: float
    image_height: int = 720

    def __post_init__(self) -> None:
        if not 0.0 < self.fov_y < np.pi:
            raise ValueError(f"fov_y must be in (0, pi) radians, found {self.fov_y}")
        if not self.aspect > 0:
            raise ValueError(f"aspect must be positive, found {self.aspect}")
        if self.image_height <= 0:
            raise ValueError(f"image_height must be positive, found {self.image_height}")

    @property
    def R_world_camera(self) -> np.ndarray:
        """(3, 3) rotation, camera axes -> world axes."""
        return quat_wxyz_to_matrix(self.wxyz)


def look_at_wxyz(position: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """(4,) quaternion (w, x, y, z) of an OpenCV camera at ``position`` looking at ``target``.

    The camera's +z points at the target and its -y is as close to ``up`` as possible.
    """
    fwd = np.asarray(target, float) - np.asarray(position, float)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(right) < 1e-9:
        right = np.cross(fwd, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd], axis=1)
    return matrix_to_quat_wxyz(R)


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) with w >= 0 of a (3, 3) rotation matrix."""
    m = np.asarray(R, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def project_points(points_xyz: np.ndarray, cam: CameraState) -> tuple[np.ndarray, np.ndarray]:
    """Project world points to the client's normalised screen coordinates.

    Args:
        points_xyz: (N, 3) float metres, world frame.
        cam: the client's camera.

    Returns:
        ``(uv, depth)``: (N, 2) float64 OpenCV screen coordinates in 0..1 inside the view ((0, 0) top
        left, u right, v down; nan behind the camera) and (N,) float64 depth along the view axis
        (metres, <= 0 behind the camera).
    """
    R = cam.R_world_camera
    p_cam = (np.asarray(points_xyz, dtype=np.float64) - cam.position) @ R  # = R^T (p - t)
    depth = p_cam[:, 2]
    tan_half = np.tan(cam.fov_y / 2.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(depth > 0, 1.0 / depth, np.nan)
        u = 0.5 + p_cam[:, 0] * inv / (2.0 * tan_half * cam.aspect)
        v = 0.5 + p_cam[:, 1] * inv / (2.0 * tan_half)
    return np.stack([u, v], axis=1), depth


def points_in_rect(
    points_xyz: np.ndarray,
    cam: CameraState,
    screen_min: tuple[float, float],
    screen_max: tuple[float, float],
) -> np.ndarray:
    """(N,) bool: points in front of the camera whose projection lies in the rectangle.

    Occlusion is ignored (a rectangle selects through walls, like most point-cloud editors).
    The corners may come in any order.
    """
    uv, depth = project_points(points_xyz, cam)
    lo = np.minimum(screen_min, screen_max)
    hi = np.maximum(screen_min, screen_max)
    with np.errstate(invalid="ignore"):
        return (depth > 0) & np.all((uv >= lo) & (uv <= hi), axis=1)


def patches_in_rect(
    inside: np.ndarray, assignment: np.ndarray, n_patches: int, *, min_fraction: float = 0.5
) -> np.ndarray:
    """Patches with at least ``min_fraction`` of their points inside a rectangle.

    Args:
        inside: (N,) bool from :func:`points_in_rect`.
        assignment: (N,) int patch of each point, -1 = none.
        n_patches: P.
        min_fraction: in (0, 1].

    Returns:
        (K,) int64 sorted patch ids.
    """
    if not 0.0 < min_fraction <= 1.0:
        raise ValueError(f"min_fraction must be in (0, 1], found {min_fraction}")
    a = np.asarray(assignment)
    ok = a >= 0
    total = np.bincount(a[ok], minlength=n_patches)
    hit = np.bincount(a[ok & inside], minlength=n_patches)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.flatnonzero((total > 0) & (hit >= min_fraction * total)).astype(np.int64)


def angular_tolerance(pixels: float, cam: CameraState) -> float:
    """Angle (radians) that ``pixels`` screen pixels span at the view centre of this camera."""
    return float(np.arctan(2.0 * np.tan(cam.fov_y / 2.0) * pixels / cam.image_height))


def pick_point(
    points_xyz: np.ndarray,
    ray_origin: np.ndarray,
    ray_direction: np.ndarray,
    tolerance_rad: float,
    *,
    candidates: np.ndarray | None = None,
) -> int:
    """The front-most point within an angular tolerance of a ray.

    A point q is hit when the angle between the ray and ``q - origin`` is at most ``tolerance_rad``
    (so the tolerance is a fixed number of pixels at any depth); of the hits the one nearest the
    ray origin along the ray is returned, which is the point the user sees under the cursor.

    Args:
        points_xyz: (N, 3) float metres, world frame.
        ray_origin: (3,) float metres.
        ray_direction: (3,) float, any non-zero length.
        tolerance_rad: >= 0.
        candidates: (N,) bool, points that may be picked (e.g. those in a patch), or None for all.

    Returns:
        The point index, or -1 when no point is hit.
    """
    d = np.asarray(ray_direction, dtype=np.float64)
    nd = np.linalg.norm(d)
    if not nd > 0:
        raise ValueError("ray_direction must be non-zero")
    d = d / nd
    pts = np.asarray(points_xyz)
    # Work in the points' own precision (float32 for displayed clouds: no 1.3M x 3 float64 copy)
    # with a little slack, then the exact float64 test on the few survivors.
    work = pts.dtype if pts.dtype in (np.float32, np.float64) else np.dtype(np.float64)
    o = np.asarray(ray_origin, dtype=np.float64)
    v = pts - o.astype(work)
    along = v @ d.astype(work)
    tan_t = np.tan(tolerance_rad)
    # the hit test |v|^2 <= along^2 (1 + tan^2) in working precision, with slack for rounding
    vv_w = np.einsum("ij,ij->i", v, v)
    rough = np.flatnonzero((along > 0) & (vv_w <= along * along * ((1.0 + tan_t**2) * (1 + 1e-4)) + 1e-6))
    if candidates is not None:
        rough = rough[np.asarray(candidates)[rough]]
    if rough.size == 0:
        return -1
    vv = pts[rough].astype(np.float64) - o
    al = vv @ d
    perp2 = np.einsum("ij,ij->i", vv, vv) - al * al
    hit = (al > 0) & (perp2 <= (al * tan_t) ** 2)
    idx = rough[hit]
    if idx.size == 0:
        return -1
    return int(idx[np.argmin(al[hit])])


def pick_patch(
    points_xyz: np.ndarray,
    assignment: np.ndarray,
    ray_origin: np.ndarray,
    ray_direction: np.ndarray,
    tolerance_rad: float,
) -> int:
    """The patch of the front-most patch point near the ray (see :func:`pick_point`); -1 if none."""
    a = np.asarray(assignment)
    i = pick_point(points_xyz, ray_origin, ray_direction, tolerance_rad, candidates=a >= 0)
    return -1 if i < 0 else int(a[i])
