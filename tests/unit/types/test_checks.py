"""The camera checks: the vocabulary's (``fusemap.types.checks``) and the wire's
(``proto.checks``) are one rule in two places that import nothing of each other, so this test
holds them to the same verdict, and the same words, on every case."""

from __future__ import annotations

import numpy as np
import pytest

import proto.checks as wire_checks
from fusemap.types import Camera
from fusemap.types.checks import POSE_TOLERANCE, GeometryError, check_intrinsics, check_pose
from proto import ProtoError


def _rotation(axis, degrees):
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def _pose(R=np.eye(3), t=(1.0, 2.0, 0.5), last=(0, 0, 0, 1)):
    T = np.eye(4)
    T[:3, :3], T[:3, 3], T[3] = R, t, last
    return T


POSES = {
    "identity": (np.eye(4), None),
    "rotated and moved": (_pose(_rotation([1, 2, 3], 73)), None),
    "within the tolerance": (_pose(_rotation([0, 0, 1], 30) * (1 + 0.3 * POSE_TOLERANCE)), None),
    "scaled": (_pose(2 * np.eye(3)), "is not rigid"),
    "a reflection": (_pose(np.diag([1.0, 1.0, -1.0])), "is not rigid"),
    "sheared": (_pose(np.array([[1, 0.1, 0], [0, 1, 0], [0, 0, 1]])), "is not rigid"),
    "just past the tolerance": (_pose(np.eye(3) * (1 + 3 * POSE_TOLERANCE)), "is not rigid"),
    "projective last row": (_pose(last=(0, 0, 0.5, 1)), "last row must be [0, 0, 0, 1]"),
}
INTRINSICS = {
    "pinhole": (np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]]), None),
    "with skew": (np.array([[500.0, 0.2, 320], [0, 510.0, 240], [0, 0, 1]]), None),
    "zero focal length": (np.array([[0.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]), "fx, fy > 0"),
    "negative fy": (np.array([[500.0, 0, 320], [0, -500.0, 240], [0, 0, 1]]), "fx, fy > 0"),
    "lower triangle": (np.array([[500.0, 0, 320], [1.0, 500.0, 240], [0, 0, 1]]), "fx, fy > 0"),
    "last row": (np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 2]]), "fx, fy > 0"),
}


def _verdict(check, error, *args):
    try:
        check(*args)
    except error as e:
        return e.problem if isinstance(e, ProtoError) else str(e)
    return None


@pytest.mark.parametrize("name", POSES)
def test_the_wire_and_the_vocabulary_agree_on_what_a_rigid_pose_is(name):
    T, words = POSES[name]
    ours = _verdict(check_pose, GeometryError, T)
    theirs = _verdict(wire_checks.check_pose, ProtoError, T)
    assert ours == theirs
    assert (ours is None) if words is None else (words in ours)


@pytest.mark.parametrize("name", INTRINSICS)
def test_the_wire_and_the_vocabulary_agree_on_what_a_pinhole_matrix_is(name):
    K, words = INTRINSICS[name]
    ours = _verdict(check_intrinsics, GeometryError, K)
    theirs = _verdict(wire_checks.check_intrinsics, ProtoError, K)
    assert ours == theirs
    assert (ours is None) if words is None else (words in ours)


def test_the_vocabulary_also_checks_shape_and_finiteness_and_a_camera_checks_itself():
    with pytest.raises(GeometryError, match=r"K must have shape \(3, 3\), got \(2, 3\)"):
        check_intrinsics(np.ones((2, 3)))
    with pytest.raises(GeometryError, match="T_map_cam has non-finite entries"):
        check_pose(np.full((4, 4), np.nan))
    with pytest.raises(GeometryError, match="T_map_cam is not rigid"):
        Camera(INTRINSICS["pinhole"][0], POSES["scaled"][0])
    cam = Camera(INTRINSICS["pinhole"][0], POSES["rotated and moved"][0])
    assert cam.position.tolist() == [1.0, 2.0, 0.5] and cam.K.dtype == np.float64
