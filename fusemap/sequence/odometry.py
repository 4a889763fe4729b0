"""Poses from the images: RGB-D odometry for a recording that has no poses, or bad ones.

    track = RgbdOdometry()                       # one per stream of frames
    for frame in frames:
        posed = track(frame)                     # the same frame, T_map_cam estimated

    seq = OdometrySequence(open_sequence(path))  # a Sequence whose poses are the odometry's

The method (chosen by measurement, ``docs/architecture.md`` "Poses"): Open3D's
``compute_rgbd_odometry`` with the hybrid Jacobian term (photometric plus depth residuals,
Steinbruecker et al. 2011 / Kerl et al. 2013), on a three-level image pyramid, tracked against
**keyframes** rather than the previous frame: each frame is registered to the kept keyframe
nearest its constant-velocity prediction (:func:`pose_distance`), started from that prediction,
and becomes a new keyframe once it has moved more than ``keyframe_translation`` metres or
``keyframe_rotation`` degrees from it, or overlaps it too little. Between keyframes errors do not
accumulate (each frame is one registration from a keyframe), and a camera that comes back to
where it was registers against the keyframe it made there, so the drift grows with the ground
covered rather than with the frames. The last ``keyframes_kept`` keyframes are kept (the least
recently used goes). A registration landing further than ``max_jump`` / ``max_turn`` from the
prediction, or one the two images agree with less than with the prediction it started from
(:func:`agreement`, by more than ``agreement_slack``: it slid off into a wrong minimum), is not
believed; then the last keyframe used, then the previous frame are tried, and when all fail the
frame keeps the prediction (``lost`` counts them).

The first frame's pose is the recording's when it has one (the map stays in the recording's
frame), else identity (``first_pose="identity"``). The class is a streaming wrapper: it holds
only its kept keyframes and the previous frame, so a live job can use it frame by frame.
"""

from __future__ import annotations

import dataclasses
from typing import Iterable, Iterator

import numpy as np
import open3d as o3d

from fusemap.ops.geometry import invert_pose
from fusemap.sequence.base import Sequence
from fusemap.types.frame import Frame

KEYFRAME_TRANSLATION = 0.10     # metres from the keyframe that make a new one
KEYFRAME_ROTATION = 10.0        # degrees from the keyframe that make a new one
KEYFRAMES_KEPT = 32             # keyframes kept to return to (about 2.4 MB each at 640x480); the least recently used goes
METRES_PER_DEGREE = 0.01        # how a keyframe's distance from the prediction weighs turning against moving
MIN_INLIER_SHARE = 0.30         # pixels of the frame with a correspondence in the keyframe, below which it becomes one
DEPTH_DIFF_MAX = 0.07           # metres: a correspondence's depths may differ by this much
DEPTH_RANGES = (8.0,)           # metres: a registration uses the depth up to each (with several, the one the images agree with more is kept)
AGREEMENT_DEPTH = (0.02, 0.02)  # a point agrees with the other image's depth within 2 cm + 2 % of it
AGREEMENT_INTENSITY = 0.10      # ... and with its intensity (0..1) within this
AGREEMENT_SLACK = 0.02          # a registration the images agree with less than with its start, by more than this, failed
AGREEMENT_STEP = 4              # pixels between the points checked
MAX_JUMP = 0.5                  # metres a registration may land from the constant-velocity prediction (15 m/s at 30 frames/s)
MAX_TURN = 45.0                 # degrees likewise: a registration further off is taken as failed
ITERATIONS = (20, 10, 5)        # Gauss-Newton iterations per pyramid level, coarse last (Open3D's order: fine first)


def rotation_angle(R) -> float:
    """The angle (radians) of a rotation matrix (3, 3)."""
    return float(np.arccos(np.clip((np.trace(np.asarray(R)[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))


@dataclasses.dataclass
class _Keyframe:
    rgbd: "o3d.geometry.RGBDImage"
    T_map_cam: np.ndarray
    used: int = 0                   # the frame count when it was last registered against


def pose_distance(A, B, metres_per_degree: float = METRES_PER_DEGREE) -> float:
    """How far apart two poses (4, 4) are, in metres: the distance of their origins plus their
    rotation angle at ``metres_per_degree``."""
    rel = invert_pose(A) @ B
    return float(np.linalg.norm(rel[:3, 3]) + metres_per_degree * np.degrees(rotation_angle(rel)))


class RgbdOdometry:
    """Frame in, posed frame out: keyframe-based RGB-D odometry (the module docstring).

    ``first_pose``: ``"recording"`` (the first frame keeps its ``T_map_cam``) or ``"identity"``.
    ``keyframes_kept``: how many keyframes are kept to return to (1: only the last one).
    Counters after a run: ``keyframes`` (made), ``revisits`` (frames registered against an
    earlier keyframe than the last one used), ``fallbacks`` (frames registered to the previous
    frame because the keyframe failed), ``lost`` (frames given the constant-velocity prediction), ``rejected`` (registrations
    that landed too far from the prediction to be believed).
    """

    def __init__(self, first_pose: str = "recording", keyframe_translation: float = KEYFRAME_TRANSLATION,
                 keyframe_rotation: float = KEYFRAME_ROTATION, min_inlier_share: float = MIN_INLIER_SHARE,
                 depth_diff_max: float = DEPTH_DIFF_MAX, depth_ranges: tuple[float, ...] = DEPTH_RANGES,
                 iterations: tuple[int, ...] = ITERATIONS, keyframes_kept: int = KEYFRAMES_KEPT,
                 max_jump: float = MAX_JUMP, max_turn: float = MAX_TURN, agreement_slack: float = AGREEMENT_SLACK):
        if first_pose not in ("recording", "identity"):
            raise ValueError(f"first_pose must be 'recording' or 'identity', got {first_pose!r}")
        if int(keyframes_kept) < 1:
            raise ValueError(f"keyframes_kept must be at least 1, got {keyframes_kept!r}")
        self.first_pose = first_pose
        self.keyframe_translation = float(keyframe_translation)
        self.keyframe_rotation = np.radians(float(keyframe_rotation))
        self.min_inlier_share = float(min_inlier_share)
        self.keyframes_kept = int(keyframes_kept)
        self.max_jump, self.max_turn = float(max_jump), np.radians(float(max_turn))
        self.agreement_slack = float(agreement_slack)
        if not depth_ranges or min(depth_ranges) <= 0:
            raise ValueError(f"depth_ranges must be positive metres, got {depth_ranges!r}")
        self.depth_max = float(max(depth_ranges))
        self.options = [o3d.pipelines.odometry.OdometryOption(
            o3d.utility.IntVector(list(iterations)), float(depth_diff_max), 0.0, float(d)) for d in depth_ranges]
        self.jacobian = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()
        self.kept: list[_Keyframe] = []      # the keyframes to return to, oldest first
        self.keyframe: _Keyframe | None = None   # the one the last frame was registered against
        self.previous: _Keyframe | None = None
        self.velocity = np.eye(4)            # T_prev_cur of the last step: the next step's prediction
        self._intrinsic: tuple | None = None
        self.frames = self.keyframes = self.revisits = self.fallbacks = self.lost = self.rejected = 0

    # -- one frame -----------------------------------------------------------------------------
    def __call__(self, frame: Frame) -> Frame:
        return dataclasses.replace(frame, T_map_cam=self.track(frame))

    def track(self, frame: Frame) -> np.ndarray:
        """The frame's estimated T_map_cam (4, 4)."""
        rgbd = self._rgbd(frame)
        intrinsic = self._camera(frame)
        self.frames += 1
        if self.previous is None:
            T = np.array(frame.T_map_cam, np.float64) if self.first_pose == "recording" else np.eye(4)
            self.keyframe = self.previous = _Keyframe(rgbd, T, self.frames)
            self.kept = [self.keyframe]
            self.keyframes = 1
            return T.copy()
        prev = self.previous
        predicted = prev.T_map_cam @ self.velocity
        kf = min(self.kept, key=lambda k: pose_distance(k.T_map_cam, predicted))
        ok, T_kf_cur, share = self._register(rgbd, kf.rgbd, intrinsic, invert_pose(kf.T_map_cam) @ predicted)
        if not ok and kf is not self.keyframe:           # the nearest failed: the last one used
            kf = self.keyframe
            ok, T_kf_cur, share = self._register(rgbd, kf.rgbd, intrinsic, invert_pose(kf.T_map_cam) @ predicted)
        if ok:
            T = kf.T_map_cam @ T_kf_cur
            if kf is not self.keyframe and kf.used < self.keyframe.used:
                self.revisits += 1
            kf.used = self.frames
        else:
            ok, T_prev_cur, share = (False, None, 0.0) if prev is kf else self._register(
                rgbd, prev.rgbd, intrinsic, self.velocity)
            if ok:
                self.fallbacks += 1
                T = prev.T_map_cam @ T_prev_cur
            else:
                self.lost += 1
                T = predicted
        T = _orthonormal(T)
        # a lost frame's motion is a guess: the next is predicted from standing still
        self.velocity = invert_pose(prev.T_map_cam) @ T if ok else np.eye(4)
        current = _Keyframe(rgbd, T, self.frames)
        rel = invert_pose(kf.T_map_cam) @ T
        if (not ok or share < self.min_inlier_share or np.linalg.norm(rel[:3, 3]) > self.keyframe_translation
                or rotation_angle(rel) > self.keyframe_rotation):
            self._keep(current)
        else:
            self.keyframe = kf
        self.previous = current
        return T.copy()

    def _keep(self, keyframe: _Keyframe) -> None:
        """Make ``keyframe`` the last one used and keep it, dropping the least recently used."""
        self.keyframe = keyframe
        self.kept.append(keyframe)
        self.keyframes += 1
        if len(self.kept) > self.keyframes_kept:
            self.kept.remove(min(self.kept[:-1], key=lambda k: k.used))

    def _register(self, source, target, intrinsic, init) -> tuple[bool, np.ndarray, float]:
        """(success, T_target_source, share of the source's pixels with a correspondence): run
        once per depth range, the result the two images agree with most kept
        (:func:`agreement`); a result further than ``max_jump`` / ``max_turn`` from ``init``
        (the prediction), or agreed with by ``agreement_slack`` less than ``init``, failed."""
        best = None
        for option in self.options:
            ok, T, info = o3d.pipelines.odometry.compute_rgbd_odometry(
                source, target, intrinsic, np.asarray(init, np.float64), self.jacobian, option)
            if not ok or not np.all(np.isfinite(T)):
                continue
            score = agreement(source, target, T, self._K)
            if best is None or score > best[0]:
                best = (score, np.asarray(T, np.float64), info)
        if best is None:
            return False, np.eye(4), 0.0
        score, T, info = best
        off = invert_pose(init) @ T
        if (np.linalg.norm(off[:3, 3]) > self.max_jump or rotation_angle(off) > self.max_turn
                or score < agreement(source, target, np.asarray(init, np.float64), self._K) - self.agreement_slack):
            self.rejected += 1
            return False, np.eye(4), 0.0
        # the information matrix's translation block scales with the correspondences used
        n = float(info[5, 5]) if info is not None else 0.0
        share = n / max(self._pixels, 1)
        return True, T, share

    # -- images --------------------------------------------------------------------------------
    def _rgbd(self, frame: Frame):
        depth = np.ascontiguousarray(frame.depth, np.float32)
        color = o3d.geometry.Image(np.ascontiguousarray(frame.rgb, np.uint8))
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            color, o3d.geometry.Image(depth), depth_scale=1.0, depth_trunc=self.depth_max,
            convert_rgb_to_intensity=True)

    def _camera(self, frame: Frame):
        K = np.asarray(frame.K, np.float64)
        key = (frame.width, frame.height, *K[[0, 1, 0, 1], [0, 1, 2, 2]].tolist())
        if self._intrinsic is None or self._intrinsic[0] != key:
            self._intrinsic = (key, o3d.camera.PinholeCameraIntrinsic(frame.width, frame.height, *key[2:]))
            self._pixels = frame.width * frame.height
            self._K = K
        return self._intrinsic[1]


def agreement(source, target, T_target_source, K, step: int = AGREEMENT_STEP) -> float:
    """The share of ``source``'s points (every ``step``-th pixel with depth; RGBDImages of one
    camera ``K``) that, moved by ``T_target_source``, land in ``target`` on a pixel of the same
    depth (:data:`AGREEMENT_DEPTH`) and intensity (:data:`AGREEMENT_INTENSITY`): how well a
    registration explains both images, comparable between registrations of the same pair."""
    ds = np.asarray(source.depth)[::step, ::step]
    Is = np.asarray(source.color)[::step, ::step]
    dt, It = np.asarray(target.depth), np.asarray(target.color)
    h, w = dt.shape
    v, u = np.mgrid[0:h:step, 0:w:step]
    m = ds > 0
    if not m.any():
        return 0.0
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z = ds[m]
    P = np.stack([(u[m] - cx) / fx * z, (v[m] - cy) / fy * z, z])
    P = T_target_source[:3, :3] @ P + T_target_source[:3, 3:4]
    front = P[2] > 1e-6
    ut = np.round(fx * P[0, front] / P[2, front] + cx).astype(np.int64)
    vt = np.round(fy * P[1, front] / P[2, front] + cy).astype(np.int64)
    inside = (ut >= 0) & (ut < w) & (vt >= 0) & (vt < h)
    ut, vt, zt = ut[inside], vt[inside], P[2, front][inside]
    d = dt[vt, ut]
    near, rel = AGREEMENT_DEPTH
    agree = (d > 0) & (np.abs(zt - d) < near + rel * d) & (np.abs(Is[m][front][inside] - It[vt, ut]) < AGREEMENT_INTENSITY)
    return float(agree.sum()) / float(m.sum())


def _orthonormal(T) -> np.ndarray:
    """``T`` with its rotation snapped back onto SO(3) (composition rounds it off over thousands of frames)."""
    T = np.array(T, np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    T[:3, :3] = R
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


def odometry_frames(frames: Iterable[Frame], **kw) -> Iterator[Frame]:
    """The frames with their poses replaced by :class:`RgbdOdometry`'s (``kw`` its settings)."""
    track = RgbdOdometry(**kw)
    for frame in frames:
        yield track(frame)


class _Reposed(Sequence):
    """A sequence whose frames carry other poses than the recording's (the images, intrinsics,
    labels and ground truth are the inner sequence's)."""

    def __init__(self, inner: Sequence):
        self.within = inner.within
        super().__init__(inner.path, inner.name, inner.width, inner.height, inner.K, inner.class_list,
                         inner.metadata)
        self.inner = inner
        self.layout = inner.layout

    def __len__(self) -> int:
        return len(self.inner)

    @property
    def instance_classes(self) -> dict[int, str]:
        return self.inner.instance_classes

    @property
    def ground_truth(self) -> dict | None:
        return self.inner.ground_truth


class ReposedSequence(_Reposed):
    """``inner``'s frames with the poses ``poses`` (n, 4, 4) given for them (say, a synthetic
    scene's drifting reported poses, or the poses an odometry run gave before)."""

    def __init__(self, inner: Sequence, poses):
        super().__init__(inner)
        self.poses = np.asarray(poses, np.float64)
        if self.poses.shape != (len(inner), 4, 4):
            raise ValueError(f"poses must be ({len(inner)}, 4, 4) for a sequence of {len(inner)} frames, "
                             f"got {self.poses.shape}")

    def _read_frame(self, i: int) -> Frame:
        return dataclasses.replace(self.inner.frame(i), T_map_cam=self.poses[i].copy())


class OdometrySequence(_Reposed):
    """A sequence whose frames carry odometry's poses instead of the recording's.

    Iterating streams (one registration per frame); ``frame(i)`` runs the odometry forward to
    ``i`` when it has not got there yet, and answers earlier frames from the poses it keeps
    (16 floats a frame, :attr:`poses`), so a re-send of any frame gives the pose the stream gave it.
    """

    def __init__(self, inner: Sequence, **kw):
        super().__init__(inner)
        self._track = RgbdOdometry(**kw)
        self._poses: list[np.ndarray] = []

    @property
    def tracker(self) -> RgbdOdometry:
        return self._track

    @property
    def poses(self) -> list[np.ndarray]:
        """The poses estimated so far, frame 0 first."""
        return list(self._poses)

    def _read_frame(self, i: int) -> Frame:
        while len(self._poses) < i:
            self._poses.append(self._track.track(self.inner.frame(len(self._poses))))
        frame = self.inner.frame(i)
        if i == len(self._poses):
            self._poses.append(self._track.track(frame))
        return dataclasses.replace(frame, T_map_cam=self._poses[i].copy())
