"""Ray picking and rectangle projection on hand-made cases with exact answers."""

from __future__ import annotations

import numpy as np
import pytest

from app.picking import (
    CameraState,
    angular_tolerance,
    look_at_wxyz,
    matrix_to_quat_wxyz,
    patches_in_rect,
    pick_patch,
    pick_point,
    points_in_rect,
    project_points,
    quat_wxyz_to_matrix,
)

IDENTITY = np.array([1.0, 0, 0, 0])


def test_project_identity_camera() -> None:
    cam = CameraState(np.zeros(3), IDENTITY, fov_y=np.pi / 2, aspect=2.0)
    pts = np.array([[0.0, 0, 10], [10, 5, 10], [-20, -10, 10], [0, 0, -1]])
    uv, depth = project_points(pts, cam)
    np.testing.assert_allclose(uv[:3], [[0.5, 0.5], [0.75, 0.75], [0.0, 0.0]], atol=1e-12)
    assert np.all(np.isnan(uv[3]))
    np.testing.assert_allclose(depth, [10, 10, 10, -1])


def test_look_at_orientation() -> None:
    q = look_at_wxyz(np.array([10.0, 0, 0]), np.zeros(3))
    R = quat_wxyz_to_matrix(q)
    np.testing.assert_allclose(R, [[0, 0, -1], [1, 0, 0], [0, -1, 0]], atol=1e-12)
    np.testing.assert_allclose(matrix_to_quat_wxyz(R), q, atol=1e-12)
    cam = CameraState(np.array([10.0, 0, 0]), q, fov_y=np.pi / 2, aspect=1.0)
    uv, depth = project_points(np.array([[0.0, 0, 1], [0, 1, 0], [0, 0, 0]]), cam)
    # above the target is up on screen (v < 0.5); +y world is to the right (u > 0.5)
    np.testing.assert_allclose(uv, [[0.5, 0.45], [0.55, 0.5], [0.5, 0.5]], atol=1e-12)
    np.testing.assert_allclose(depth, [10, 10, 10])


def test_rect_select_points_and_patches() -> None:
    cam = CameraState(np.zeros(3), IDENTITY, fov_y=np.pi / 2, aspect=1.0)
    # u = 0.5 + x / (2 z), v = 0.5 + y / (2 z), z = 1
    pts = np.array(
        [[0.0, 0, 1], [0.3, 0.3, 1], [0.6, 0, 1], [-0.8, 0, 1], [0, 0, -1], [0.1, 0.1, 1]]
    )
    inside = points_in_rect(pts, cam, (0.6, 0.6), (0.4, 0.4))  # corners in any order
    assert list(inside) == [True, False, False, False, False, True]
    assignment = np.array([0, 0, 1, 1, -1, 2])
    assert list(patches_in_rect(inside, assignment, 4)) == [0, 2]
    assert list(patches_in_rect(inside, assignment, 4, min_fraction=1.0)) == [2]
    with pytest.raises(ValueError, match="min_fraction"):
        patches_in_rect(inside, assignment, 4, min_fraction=0.0)


def test_pick_front_most_within_tolerance() -> None:
    pts = np.array([[0.0, 0, 5], [0, 0.1, 3], [0, 2, 4], [0, 0, -1]])
    o, d = np.zeros(3), np.array([0.0, 0, 2])
    assert pick_point(pts, o, d, 0.01) == 0  # 0.1 / 3 = 0.033 rad is outside
    assert pick_point(pts, o, d, 0.05) == 1  # now both hit; the nearer one wins
    assert pick_point(pts, o, d, 0.05, candidates=np.array([True, False, True, True])) == 0
    assert pick_point(pts, o, -d, 0.01) == 3  # behind the origin of +d, in front of -d
    assert pick_point(pts, np.array([0.0, 0, 10]), d, 0.01) == -1
    assignment = np.array([4, -1, 2, 1])
    assert pick_patch(pts, assignment, o, d, 0.05) == 4  # the unassigned point is skipped
    with pytest.raises(ValueError, match="non-zero"):
        pick_point(pts, o, np.zeros(3), 0.1)


def test_angular_tolerance_and_camera_validation() -> None:
    cam = CameraState(np.zeros(3), IDENTITY, fov_y=np.pi / 2, aspect=1.0, image_height=200)
    # 200 px span tan = 2 (from -1 to 1): 10 px is tan 0.1
    assert angular_tolerance(10, cam) == pytest.approx(np.arctan(0.1))
    with pytest.raises(ValueError, match="fov_y"):
        CameraState(np.zeros(3), IDENTITY, fov_y=0.0, aspect=1.0)
    with pytest.raises(ValueError, match="aspect"):
        CameraState(np.zeros(3), IDENTITY, fov_y=1.0, aspect=0.0)


def test_click_ray_through_projection_roundtrip() -> None:
    """The ray through a point's projected pixel picks that point (as the browser tests rely on)."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-3, 3, size=(500, 3))
    pos = np.array([8.0, -6.0, 5.0])
    cam = CameraState(pos, look_at_wxyz(pos, np.zeros(3)), fov_y=0.9, aspect=1.5, image_height=600)
    uv, _ = project_points(pts, cam)
    k = int(np.argmin(np.linalg.norm(pts - pos, axis=1)))  # the nearest point is never occluded
    u, v = uv[k]
    tan_half = np.tan(cam.fov_y / 2)
    d_cam = np.array([(2 * u - 1) * tan_half * cam.aspect, (2 * v - 1) * tan_half, 1.0])
    d_world = cam.R_world_camera @ d_cam
    assert pick_point(pts, pos, d_world, angular_tolerance(2, cam)) == k
