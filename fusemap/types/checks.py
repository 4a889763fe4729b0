"""What makes a camera a camera: a pinhole intrinsic matrix and a rigid pose.

The one definition the library uses (a :class:`fusemap.types.Camera` checks itself with these,
and :mod:`fusemap.ops.geometry` re-exports them for the sequences, the models and depth
segmentation). The wire contract validates the matrices a message carries by the same rule in
its own words (``proto/checks.py``, which imports nothing of ours); a test holds the two to the
same verdicts.
"""

from __future__ import annotations

import numpy as np

# how far from orthonormal (and from det +1) a pose's rotation block may be, and its last row
# from [0, 0, 0, 1]: float64 poses composed from float32 sources are this close
POSE_TOLERANCE = 1e-4


class GeometryError(ValueError):
    """An array handed to a geometry function has the wrong shape or is not what it claims."""


def as_matrix(name: str, a, shape: tuple[int, int]) -> np.ndarray:
    """``a`` as a finite float64 matrix of ``shape``; GeometryError naming ``name`` otherwise."""
    m = np.asarray(a, dtype=np.float64)
    if m.shape != shape:
        raise GeometryError(f"{name} must have shape {shape}, got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise GeometryError(f"{name} has non-finite entries")
    return m


def check_intrinsics(K) -> np.ndarray:
    """K as a float64 3x3 pinhole matrix; raises GeometryError when it is not one."""
    K = as_matrix("K", K, (3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise GeometryError("K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    return K


def check_pose(T, name: str = "T_map_cam", tol: float = POSE_TOLERANCE) -> np.ndarray:
    """T as a float64 4x4 rigid transform (rotation with det +1, last row 0 0 0 1)."""
    T = as_matrix(name, T, (4, 4))
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        raise GeometryError(f"{name} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    if not np.allclose(R @ R.T, np.eye(3), atol=tol) or abs(np.linalg.det(R) - 1.0) > tol:
        raise GeometryError(f"{name} is not rigid: its rotation block is not orthonormal with det +1")
    return T
