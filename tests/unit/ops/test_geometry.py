"""Geometry: cameras, projection round trips, rigid transforms, cuboid IoU and NMS."""

from __future__ import annotations

import numpy as np
import pytest

from fusemap.ops.geometry import (
    GeometryError, backproject, check_intrinsics, check_pose, cuboid_from_points, intersection_volume,
    intrinsics_for_fov, invert_pose, iou, iou_matrix, nearest_distances, nms_3d, project, scale_intrinsics,
    transform_points,
)


def _pose(yaw: float, t) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def test_backproject_then_project_returns_the_pixels_and_depths():
    K = intrinsics_for_fov(64, 48, 70.0)
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 4.0, (48, 64))
    depth[5, 7] = 0.0                     # no return
    depth[9, 11] = np.nan
    pts = backproject(depth, K)
    assert pts.shape == (48 * 64 - 2, 3)
    uv, z = project(pts, K)
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0))
    assert np.allclose(uv[:, 0], u) and np.allclose(uv[:, 1], v) and np.allclose(z, depth[v, u])


def test_scaled_intrinsics_keep_pixel_centres():
    K = intrinsics_for_fov(640, 480, 60.0)
    K2 = scale_intrinsics(K, 0.5, 0.5)
    point = np.array([[0.3, -0.2, 2.0]])
    ((u, v),), _ = project(point, K)
    ((u2, v2),), _ = project(point, K2)
    assert u2 == pytest.approx((u + 0.5) * 0.5 - 0.5) and v2 == pytest.approx((v + 0.5) * 0.5 - 0.5)


def test_transforms_invert_and_compose():
    T = _pose(0.7, [1.0, -2.0, 0.5])
    pts = np.random.default_rng(1).normal(size=(10, 3))
    assert np.allclose(transform_points(invert_pose(T), transform_points(T, pts)), pts)
    assert np.allclose(check_pose(T), T)


@pytest.mark.parametrize("bad, message", [
    (np.diag([1.0, 1.0, 2.0, 1.0]), "not rigid"),
    (np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]), "last row"),
    (np.eye(3), "shape"),
    (np.full((4, 4), np.nan), "non-finite"),
])
def test_bad_poses_are_refused_naming_the_problem(bad, message):
    with pytest.raises(GeometryError, match=message):
        check_pose(bad)


def test_bad_intrinsics_are_refused():
    with pytest.raises(GeometryError, match="fx, fy > 0"):
        check_intrinsics([[0, 0, 1], [0, 1, 1], [0, 0, 1]])


def test_cuboid_iou_intersection_and_nms():
    c = np.array([[0, 0, 0], [0.5, 0, 0], [5, 5, 5]], float)
    e = np.ones((3, 3))
    assert intersection_volume(c[:1], e[:1], c[1:2], e[1:2])[0, 0] == pytest.approx(0.5)
    assert iou(c[0], e[0], c[1], e[1]) == pytest.approx(0.5 / 1.5)
    m = iou_matrix(c, e, c, e)
    assert np.allclose(np.diag(m), 1.0) and m[0, 2] == 0.0 and np.allclose(m, m.T)
    keep = nms_3d(c, e, np.array([0.6, 0.9, 0.5]), iou_threshold=0.3)
    assert list(keep) == [1, 2]                         # box 0 overlaps the better box 1 by 1/3
    centroid, extent = cuboid_from_points(np.array([[0, 0, 0], [2, 1, 4]], float))
    assert np.allclose(centroid, [1, 0.5, 2]) and np.allclose(extent, [2, 1, 4])


def test_nearest_distances_match_a_kd_tree_in_any_block_size():
    from scipy.spatial import cKDTree
    rng = np.random.default_rng(0)
    points, others = rng.normal(5.0, 0.3, (700, 3)), rng.normal(5.0, 0.3, (400, 3))   # far from the origin, 2 cm apart
    expected, _ = cKDTree(others).query(points)
    for block in (1, 1000, 1 << 20):
        assert np.allclose(nearest_distances(points, others, block=block), expected, atol=1e-9)
    assert nearest_distances(points[:3], others[:0]).tolist() == [np.inf] * 3
    assert nearest_distances(points[:0], others).shape == (0,)
