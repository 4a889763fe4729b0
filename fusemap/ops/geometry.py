"""Geometry shared by every part of FuseMap: cameras, rigid transforms, axis-aligned cuboids.

Conventions (see docs/architecture.md): the camera frame is OpenCV's (x right, y down, z forward), the
map frame is right-handed with z up, both in metres; a pose is the 4x4 ``T_map_cam`` that maps
camera-frame points into the map frame. A cuboid is axis-aligned in the map frame and given by
its ``centroid`` and full ``extent`` (BenchBot's convention).
"""

from __future__ import annotations

import numpy as np

from fusemap.types.checks import GeometryError, check_intrinsics, check_pose

__all__ = ["GeometryError", "check_intrinsics", "check_pose"]  # re-exported: the one definition is the vocabulary's


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def intrinsics_for_fov(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """A centred pinhole camera with square pixels and the given horizontal field of view."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2.0)
    return intrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0)


def scale_intrinsics(K, sx: float, sy: float) -> np.ndarray:
    """K for the same camera after resizing the image by (sx, sy) (pixel centres kept)."""
    K = np.array(K, dtype=np.float64)
    S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
    return S @ K


def transform_points(T, points) -> np.ndarray:
    """Apply a 4x4 transform to an (N, 3) array of points."""
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise GeometryError(f"points must have shape (N, 3), got {P.shape}")
    T = np.asarray(T, dtype=np.float64)
    return P @ T[:3, :3].T + T[:3, 3]


def invert_pose(T) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


def pixel_rays(K, width: int, height: int) -> np.ndarray:
    """(H, W, 3) camera-frame ray directions with z = 1, one per pixel centre."""
    K = check_intrinsics(K)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def backproject(depth, K, mask=None) -> np.ndarray:
    """Camera-frame points (N, 3) of the pixels with a valid depth (metres, > 0, finite).

    ``mask`` (H, W bool) selects pixels; points come in row-major pixel order.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise GeometryError(f"depth must be an (H, W) image, got shape {depth.shape}")
    K = check_intrinsics(K)
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != depth.shape:
            raise GeometryError(f"mask shape {mask.shape} differs from depth shape {depth.shape}")
        valid &= mask
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(np.float64)
    y = (v - K[1, 2]) / K[1, 1] * z
    x = (u - K[0, 2] - K[0, 1] * (y / z)) / K[0, 0] * z
    return np.stack([x, y, z], axis=1)


def project(points_cam, K) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) as (u, v) and depths (N,) of camera-frame points."""
    P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    K = check_intrinsics(K)
    z = P[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (P @ K.T)[:, :2] / z[:, None]
    return uv, z


# ---------------------------------------------------------------------------------------------
# Axis-aligned cuboids


def _boxes(name: str, a) -> np.ndarray:
    b = np.asarray(a, dtype=np.float64)
    if b.ndim == 1:
        b = b[None]
    if b.ndim != 2 or b.shape[1] != 3:
        raise GeometryError(f"{name} must have shape (N, 3), got {np.shape(a)}")
    return b


def cuboid_from_points(points) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and full extent of the axis-aligned box bounding (N, 3) points (N >= 1)."""
    P = _boxes("points", points)
    if len(P) == 0:
        raise GeometryError("cannot fit a cuboid to zero points")
    lo, hi = P.min(axis=0), P.max(axis=0)
    return (lo + hi) / 2.0, hi - lo


def cuboid_corners(centroid, extent) -> np.ndarray:
    """The 8 corners (8, 3) of an axis-aligned cuboid."""
    c = np.asarray(centroid, dtype=np.float64)
    h = np.asarray(extent, dtype=np.float64) / 2.0
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    return c + signs * h


def cuboid_volume(extent) -> np.ndarray:
    return np.prod(np.clip(np.asarray(extent, dtype=np.float64), 0, None), axis=-1)


def intersection_volume(centroids_a, extents_a, centroids_b, extents_b) -> np.ndarray:
    """(A, B) volumes of intersection between two sets of axis-aligned cuboids."""
    ca, ea = _boxes("centroids_a", centroids_a), _boxes("extents_a", extents_a)
    cb, eb = _boxes("centroids_b", centroids_b), _boxes("extents_b", extents_b)
    lo = np.maximum((ca - ea / 2)[:, None, :], (cb - eb / 2)[None, :, :])
    hi = np.minimum((ca + ea / 2)[:, None, :], (cb + eb / 2)[None, :, :])
    return np.prod(np.clip(hi - lo, 0, None), axis=2)


def iou_matrix(centroids_a, extents_a, centroids_b, extents_b) -> np.ndarray:
    """(A, B) 3D IoU between two sets of axis-aligned cuboids; 0 where both are empty."""
    inter = intersection_volume(centroids_a, extents_a, centroids_b, extents_b)
    va = cuboid_volume(_boxes("extents_a", extents_a))
    vb = cuboid_volume(_boxes("extents_b", extents_b))
    union = va[:, None] + vb[None, :] - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
    return iou


def iou(centroid_a, extent_a, centroid_b, extent_b) -> float:
    """3D IoU of two axis-aligned cuboids."""
    return float(iou_matrix(centroid_a, extent_a, centroid_b, extent_b)[0, 0])


def nms_3d(centroids, extents, scores, iou_threshold: float) -> np.ndarray:
    """Indices of the cuboids kept by greedy 3D non-maximum suppression, best score first."""
    c, e = _boxes("centroids", centroids), _boxes("extents", extents)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(c) == 0:
        return np.zeros(0, dtype=np.int64)
    if not (len(c) == len(e) == len(s)):
        raise GeometryError("centroids, extents and scores must have the same length")
    order = np.argsort(-s, kind="stable")
    ious = iou_matrix(c, e, c, e)
    suppressed = np.zeros(len(c), dtype=bool)
    keep = []
    for i in order:
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed |= ious[i] > iou_threshold
    return np.asarray(keep, dtype=np.int64)


# ---------------------------------------------------------------------------------------------
# Voxel grids (an object's points in the map)

_VOXEL_BITS = 21
_VOXEL_OFFSET = 1 << (_VOXEL_BITS - 1)


def voxel_keys(points, voxel: float) -> np.ndarray:
    """(N,) int64 keys of the voxels (edge ``voxel`` metres, aligned to the origin) holding
    (N, 3) points; points within about +-2^20 voxels of the origin."""
    idx = np.floor(np.asarray(points, np.float64).reshape(-1, 3) / voxel).astype(np.int64) + _VOXEL_OFFSET
    idx = np.clip(idx, 0, (1 << _VOXEL_BITS) - 1)
    return (idx[:, 0] << (2 * _VOXEL_BITS)) | (idx[:, 1] << _VOXEL_BITS) | idx[:, 2]


def voxel_centres(keys, voxel: float) -> np.ndarray:
    """(N, 3) float64 centres of the voxels of ``keys`` (:func:`voxel_keys`)."""
    k = np.asarray(keys, np.int64)
    mask = (1 << _VOXEL_BITS) - 1
    idx = np.stack([k >> (2 * _VOXEL_BITS), (k >> _VOXEL_BITS) & mask, k & mask], axis=1) - _VOXEL_OFFSET
    return (idx + 0.5) * voxel


def voxel_downsample(points, voxel: float) -> np.ndarray:
    """(M, 3) float32: one point (the voxel's centre) per occupied voxel, in key order."""
    return voxel_centres(np.unique(voxel_keys(points, voxel)), voxel).astype(np.float32)


def nearest_distances(points, others, block: int = 1 << 20) -> np.ndarray:
    """(N,) the distance from each of (N, 3) ``points`` to the nearest of (M, 3) ``others``
    (inf when ``others`` is empty): brute force in blocks of at most ``block`` pairs, through
    |a - b|^2 = |a|^2 + |b|^2 - 2 a.b (a map object's few thousand voxels; numpy alone, so the
    mapper's image needs no scipy: docs/design-notes.md)."""
    a, b = np.asarray(points, np.float64).reshape(-1, 3), np.asarray(others, np.float64).reshape(-1, 3)
    out = np.full(len(a), np.inf)
    if not len(a) or not len(b):
        return out
    origin = b.mean(axis=0)                  # near the points, so the squares do not lose the metres' digits
    a, b = a - origin, b - origin
    b2 = np.einsum("ij,ij->i", b, b)
    rows = max(1, block // len(b))
    for start in range(0, len(a), rows):
        chunk = a[start:start + rows]
        d2 = np.einsum("ij,ij->i", chunk, chunk)[:, None] + b2[None] - 2.0 * chunk @ b.T
        out[start:start + rows] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
    return out
