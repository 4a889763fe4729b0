"""The wire's checks of the camera a message carries: pinhole intrinsics and a rigid pose.

A frame whose ``K`` is no pinhole matrix or whose ``T_map_cam`` is not rigid is malformed, and
its decoder refuses it with a :class:`~proto.codec.ProtoError` naming the field. The library
checks the cameras it is handed by the same rule (``fusemap.types.checks``); the wire states it
here in its own words because it imports nothing of FuseMap's, and a test
(``tests/unit/types/test_checks.py``) holds the two to the same verdicts.
"""

from __future__ import annotations

import numpy as np

from proto.codec import ProtoError

POSE_TOLERANCE = 1e-4


def check_intrinsics(K: np.ndarray, field: str = "K") -> np.ndarray:
    """``K`` (a finite float64 (3, 3) array, as the decoder read it) when it is a pinhole matrix
    ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with fx, fy > 0; ProtoError naming ``field`` otherwise."""
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise ProtoError(field, "K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    return K


def check_pose(T: np.ndarray, field: str = "T_map_cam", tol: float = POSE_TOLERANCE) -> np.ndarray:
    """``T`` (a finite float64 (4, 4) array) when it is a rigid transform (last row 0 0 0 1,
    rotation block orthonormal with det +1 within ``tol``); ProtoError naming ``field`` otherwise."""
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=tol):
        raise ProtoError(field, f"{field} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    if not np.allclose(R @ R.T, np.eye(3), atol=tol) or abs(np.linalg.det(R) - 1.0) > tol:
        raise ProtoError(field, f"{field} is not rigid: its rotation block is not orthonormal with det +1")
    return T
