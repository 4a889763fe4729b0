"""Poses from the images: RGB-D odometry for a recording that has no poses, or bad ones.

    track = RgbdOdometry()                       # one per stream of frames
    for frame in frames:
        posed = track(frame)                     # the same frame, T_map_cam estimated

    seq = OdometrySequence(open_sequence(path))  # a Sequence whose poses are the odometry's (refined)

    track = RgbdOdometry(keep_graph=True)        # offline: keep what the refinement needs
    poses = [track.track(f) for f in frames]
    poses = refine_poses(track.graph).poses      # (n, 4, 4), loops closed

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

**Offline refinement** (a recorded sequence, :func:`refine_poses`; ``OdometrySequence`` does it by
default): with ``keep_graph=True`` the tracker also keeps a :class:`KeyframeGraph`: every
keyframe (its image, at most 320 pixels wide, about 0.6 MB) and the registration that made it (an
odometry edge to the keyframe it was registered against, with its information; a lost frame's
edge a guess of token weight), and each frame's pose relative to its keyframe. After the whole
sequence, each keyframe is registered against earlier keyframes near it in the estimated
trajectory (:func:`loop_candidates`) and, for loops that close after more drift than a
registration can bridge, against earlier keyframes looking the same way from up to
``FAR_REACH`` away, started from the translation a grid search over the depth images finds
(:func:`far_candidates`, :func:`translation_search`; the rotation is kept, the drift being a
slide along a wall). A loop closure is kept when the images agree with it (:func:`agreement` at
least ``LOOP_AGREEMENT``, and no less than with its start). Open3D's pose graph (its nodes the
keyframes' T_map_cam, an edge's transformation mapping its source's points into its target's
frame; the loop closures uncertain, weighed by Open3D's line process) is optimised with the
first keyframe held, the loop closures are searched again from the optimised poses (up to
``LOOP_ROUNDS`` times), and each frame's pose is its keyframe's optimised pose times its
registration to it. The edges' information is point-to-plane (:func:`plane_information`).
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
    node: int = -1                  # its node in the keyframe graph (-1: a frame, not a keyframe)
    anchor: int = -1                # the graph node its pose hangs from (its own node for a keyframe)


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
                 max_jump: float = MAX_JUMP, max_turn: float = MAX_TURN, agreement_slack: float = AGREEMENT_SLACK,
                 keep_graph: bool = False):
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
        # what the offline refinement needs (refine_poses): every keyframe, its edge, each frame's anchor
        self.graph: KeyframeGraph | None = KeyframeGraph() if keep_graph else None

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
            if self.graph is not None:
                self.keyframe.node = self.keyframe.anchor = self.graph.add_keyframe(rgbd, T, self._K)
                self.graph.add_frame(self.keyframe.node, T)
            return T.copy()
        prev = self.previous
        predicted = prev.T_map_cam @ self.velocity
        kf = min(self.kept, key=lambda k: pose_distance(k.T_map_cam, predicted))
        ok, T_kf_cur, share, info = self._register(rgbd, kf.rgbd, intrinsic, invert_pose(kf.T_map_cam) @ predicted)
        if not ok and kf is not self.keyframe:           # the nearest failed: the last one used
            kf = self.keyframe
            ok, T_kf_cur, share, info = self._register(rgbd, kf.rgbd, intrinsic,
                                                       invert_pose(kf.T_map_cam) @ predicted)
        if ok:
            T = kf.T_map_cam @ T_kf_cur
            if kf is not self.keyframe and kf.used < self.keyframe.used:
                self.revisits += 1
            kf.used = self.frames
            anchor = kf.anchor
        else:
            ok, T_prev_cur, share, info = (False, None, 0.0, None) if prev is kf else self._register(
                rgbd, prev.rgbd, intrinsic, self.velocity)
            if ok:
                self.fallbacks += 1
                T = prev.T_map_cam @ T_prev_cur
            else:
                self.lost += 1
                T = predicted
            anchor = prev.anchor
        T = _orthonormal(T)
        # a lost frame's motion is a guess: the next is predicted from standing still
        self.velocity = invert_pose(prev.T_map_cam) @ T if ok else np.eye(4)
        current = _Keyframe(rgbd, T, self.frames, anchor=anchor)
        rel = invert_pose(kf.T_map_cam) @ T
        if (not ok or share < self.min_inlier_share or np.linalg.norm(rel[:3, 3]) > self.keyframe_translation
                or rotation_angle(rel) > self.keyframe_rotation):
            self._keep(current)
            if self.graph is not None:
                current.node = current.anchor = self.graph.add_keyframe(rgbd, T, self._K)
                self.graph.add_odometry_edge(current.node, anchor, info if ok else None)
        else:
            self.keyframe = kf
        if self.graph is not None:
            self.graph.add_frame(current.anchor, T)
        self.previous = current
        return T.copy()

    def _keep(self, keyframe: _Keyframe) -> None:
        """Make ``keyframe`` the last one used and keep it, dropping the least recently used."""
        self.keyframe = keyframe
        self.kept.append(keyframe)
        self.keyframes += 1
        if len(self.kept) > self.keyframes_kept:
            self.kept.remove(min(self.kept[:-1], key=lambda k: k.used))

    def _register(self, source, target, intrinsic, init) -> tuple[bool, np.ndarray, float, np.ndarray | None]:
        """(success, T_target_source, share of the source's pixels with a correspondence, Open3D's
        information matrix (6, 6)): run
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
            return False, np.eye(4), 0.0, None
        score, T, info = best
        off = invert_pose(init) @ T
        if (np.linalg.norm(off[:3, 3]) > self.max_jump or rotation_angle(off) > self.max_turn
                or score < agreement(source, target, np.asarray(init, np.float64), self._K) - self.agreement_slack):
            self.rejected += 1
            return False, np.eye(4), 0.0, None
        # the information matrix's translation block scales with the correspondences used
        n = float(info[5, 5]) if info is not None else 0.0
        share = n / max(self._pixels, 1)
        return True, T, share, np.asarray(info, np.float64)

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


# -- the offline refinement: a pose graph over the keyframes, closed by loop closures ------------
LOST_EDGE_INFORMATION = 1.0     # the information of a lost keyframe's edge (its motion a guess): about one point's
LOOP_RADIUS = 0.30              # metres (pose_distance): earlier keyframes this near a keyframe are tried as loop closures
LOOP_CANDIDATES = 3             # ... at most this many, the nearest
LOOP_MIN_GAP = 10               # ... made at least this many keyframes before it (nearer ones are its odometry)
LOOP_AGREEMENT = 0.60           # a loop closure is kept when the two images agree on this share of the points
LOOP_ROUNDS = 3                 # loop closures searched again from the optimised poses, at most this many times
LOOP_PREFERENCE = 0.10          # Open3D's preference_loop_closure: how much the loop closures weigh against the odometry
LOOP_CORRESPONDENCE = 0.30      # Open3D's max_correspondence_distance for the line process (metres): a loop closure
#                                 disagreeing with the odometry by much more is an outlier (Open3D's 0.07 prunes the ones
#                                 that correct a slide of 0.2 m or more)
EDGE_PRUNE = 0.25               # Open3D's edge_prune_threshold: a loop closure the line process weighs less is dropped
FAR_REACH = 3.0                 # metres: a far loop closure's translation is searched this far off in the map's x and y
FAR_STEP = 0.15                 # ... on a grid this fine (and +-0.3 m in z), then a third of it around the best
FAR_GAP = 30                    # far candidates: keyframes made at least this many before,
FAR_TURN = 30.0                 # ... looking within this many degrees of the same direction,
FAR_CANDIDATES = 3              # ... the nearest this many (0: no far loop closures)
INFORMATION = "plane"           # the edges' information: "plane" (plane_information) or "open3d" (compute_rgbd_odometry's)
GRAPH_WIDTH = 320               # keyframe images wider than this are halved for the loop closures (memory)


@dataclasses.dataclass
class _GraphEdge:
    source: int                     # node ids: T_target_source maps the source's points into the target's frame
    target: int
    T_target_source: np.ndarray
    information: np.ndarray         # (6, 6), Open3D's order: rotation then translation
    loop: bool = False              # a loop closure (uncertain: the line process may prune it)


class KeyframeGraph:
    """What the tracker saw, kept for :func:`refine_poses`: every keyframe's image (halved when
    wider than :data:`GRAPH_WIDTH`) and estimated pose (the graph's nodes), the registration that
    made each keyframe (its odometry edge, to the keyframe it was registered against), and each
    frame's anchor keyframe with the frame's pose relative to it."""

    def __init__(self):
        self.images: list = []              # RGBDImages for the loop closures
        self.K: np.ndarray | None = None    # the intrinsics of those images
        self.poses: list[np.ndarray] = []   # each keyframe's T_map_cam as tracked
        self.edges: list[_GraphEdge] = []
        self.anchors: list[int] = []        # each frame's keyframe node
        self.relative: list[np.ndarray] = []   # each frame's T_anchor_frame

    def __len__(self) -> int:
        return len(self.poses)

    def add_keyframe(self, rgbd, T_map_cam, K) -> int:
        image, self.K = _graph_image(rgbd, np.asarray(K, np.float64))
        self.images.append(image)
        self.poses.append(np.array(T_map_cam, np.float64))
        return len(self.poses) - 1

    def add_odometry_edge(self, node: int, reference: int, information) -> None:
        """The edge from keyframe ``node`` to ``reference`` (the keyframe its pose came from),
        with the registration's information (None: the frame was lost, its motion a guess)."""
        info = np.eye(6) * LOST_EDGE_INFORMATION if information is None else np.asarray(information, np.float64)
        T = invert_pose(self.poses[reference]) @ self.poses[node]
        self.edges.append(_GraphEdge(node, reference, T, info))

    def add_frame(self, anchor: int, T_map_cam) -> None:
        self.anchors.append(int(anchor))
        T = np.asarray(T_map_cam, np.float64)
        # a keyframe's own frame hangs from it exactly (the first frame keeps the recording's pose)
        self.relative.append(np.eye(4) if np.array_equal(T, self.poses[anchor]) else invert_pose(self.poses[anchor]) @ T)

    def frame_poses(self, node_poses=None) -> np.ndarray:
        """Each frame's T_map_cam (n, 4, 4) from the keyframes' ``node_poses`` (default: as tracked)."""
        if not self.anchors:
            return np.zeros((0, 4, 4))
        nodes = np.asarray(self.poses if node_poses is None else node_poses)
        return np.einsum("nij,njk->nik", nodes[np.asarray(self.anchors, np.int64)], np.asarray(self.relative))


def _graph_image(rgbd, K):
    """(the RGBDImage kept for loop closures, its intrinsics): halved (every second depth pixel,
    the intensity averaged 2x2) while wider than GRAPH_WIDTH."""
    depth, intensity = np.asarray(rgbd.depth), np.asarray(rgbd.color)
    if depth.shape[1] <= GRAPH_WIDTH:
        return rgbd, K
    while depth.shape[1] > GRAPH_WIDTH:
        h, w = depth.shape[0] // 2 * 2, depth.shape[1] // 2 * 2
        depth = depth[:h:2, :w:2]
        intensity = intensity[:h, :w].reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))
        K = K.copy()
        K[:2] /= 2.0
    image = o3d.geometry.RGBDImage()
    image.depth = o3d.geometry.Image(np.ascontiguousarray(depth, np.float32))
    image.color = o3d.geometry.Image(np.ascontiguousarray(intensity, np.float32))
    return image, K


def loop_candidates(poses, node: int, radius: float = LOOP_RADIUS, count: int = LOOP_CANDIDATES,
                    min_gap: int = LOOP_MIN_GAP) -> list[int]:
    """The earlier keyframes (ids below ``node - min_gap``) within ``radius`` of ``node``'s pose
    (:func:`pose_distance`), the nearest ``count`` of them, nearest first."""
    near = [(pose_distance(poses[j], poses[node]), j) for j in range(max(0, node - min_gap))]
    return [j for d, j in sorted(near) if d < radius][:count]


def far_candidates(poses, node: int, reach: float = FAR_REACH, turn: float = FAR_TURN, gap: int = FAR_GAP,
                   count: int = FAR_CANDIDATES) -> list[int]:
    """The keyframes made ``gap`` or more before ``node`` that look within ``turn`` degrees of its
    direction from within ``reach`` metres of it (as estimated): where a loop may close after a
    drift too large for a registration from the estimate. The nearest ``count``, nearest first."""
    if count < 1 or node <= gap:
        return []
    P = np.asarray(poses[:node - gap + 1])
    here = np.asarray(poses[node])
    dist = np.linalg.norm(P[:, :3, 3] - here[:3, 3], axis=1)
    facing = P[:, :3, 2] @ here[:3, 2] > np.cos(np.radians(turn))
    near = np.nonzero(facing & (dist < reach))[0]
    return [int(j) for j in near[np.argsort(dist[near])][:count]]


def _points(rgbd, K, step: int) -> np.ndarray:
    """The camera-frame points (3, n) of every ``step``-th pixel with depth."""
    d = np.asarray(rgbd.depth)[::step, ::step]
    v, u = np.mgrid[0:d.shape[0] * step:step, 0:d.shape[1] * step:step]
    m = d > 0
    z = d[m]
    return np.stack([(u[m] - K[0, 2]) / K[0, 0] * z, (v[m] - K[1, 2]) / K[1, 1] * z, z])


def _depth_agreement(P, target_depth, K, offsets, near: float, rel: float, chunk: int = 256) -> np.ndarray:
    """For each offset (m, 3) in the target's frame: the share of the target-frame points ``P``
    (3, n), moved by it, that land on a target pixel of their depth (within near + rel x depth)."""
    h, w = target_depth.shape
    shares = np.empty(len(offsets))
    for s in range(0, len(offsets), chunk):
        Q = P[None] + offsets[s:s + chunk, :, None]
        z = Q[:, 2]
        front = z > 1e-3
        zs = np.where(front, z, 1.0)
        u = np.round(K[0, 0] * Q[:, 0] / zs + K[0, 2]).astype(np.int64)
        v = np.round(K[1, 1] * Q[:, 1] / zs + K[1, 2]).astype(np.int64)
        inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d = target_depth[np.clip(v, 0, h - 1), np.clip(u, 0, w - 1)]
        shares[s:s + chunk] = (inside & (d > 0) & (np.abs(z - d) < near + rel * d)).mean(axis=1)
    return shares


def _normals(depth, K) -> tuple[np.ndarray, np.ndarray]:
    """(points (h, w, 3), unit normals (h, w, 3)) of a depth image: the normal from the
    neighbours' differences; zero where a neighbour has no depth or lies beyond a step of depth."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    P = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1)
    dx = np.zeros_like(P)
    dy = np.zeros_like(P)
    dx[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dy[1:-1] = P[2:] - P[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    valid = (depth > 0) & (norm[..., 0] > 1e-12)
    valid[:, 1:-1] &= (depth[:, 2:] > 0) & (depth[:, :-2] > 0) & (np.abs(dx[:, 1:-1, 2]) < 0.05 + 0.05 * depth[:, 1:-1])
    valid[1:-1] &= (depth[2:] > 0) & (depth[:-2] > 0) & (np.abs(dy[1:-1, :, 2]) < 0.05 + 0.05 * depth[1:-1])
    n = np.where(valid[..., None], n / np.maximum(norm, 1e-12), 0.0)
    return P, n


def plane_information(source, target, K, T_target_source, step: int = 4, near: float = DEPTH_DIFF_MAX) -> np.ndarray:
    """The information (6, 6; rotation then translation, Open3D's order) of a registration as
    point-to-plane ICP sees it: each of the source's points (every ``step``-th pixel) that lands
    within ``near`` of the target's surface contributes J^T J, J = [p x n, n] with p the target's
    point and n its normal, times step^2 (about what every pixel would give). Unlike Open3D's
    (point-to-point: the same in every direction), it is small along a direction the scene does
    not constrain: a registration against a plain wall knows little of the motion along it."""
    depth = np.asarray(target.depth)
    h, w = depth.shape
    P = T_target_source[:3, :3] @ _points(source, K, step) + T_target_source[:3, 3:4]
    front = P[2] > 1e-3
    P = P[:, front]
    u = np.round(K[0, 0] * P[0] / P[2] + K[0, 2]).astype(np.int64)
    v = np.round(K[1, 1] * P[1] / P[2] + K[1, 2]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    points, normals = _normals(depth, K)
    q, n = points[v[inside], u[inside]], normals[v[inside], u[inside]]
    close = (np.abs(np.sum((P[:, inside].T - q) * n, axis=1)) < near) & np.any(n != 0, axis=1)
    J = np.concatenate([np.cross(q[close], n[close]), n[close]], axis=1)
    return step * step * (J.T @ J)


def translation_search(source, target, K, init, R_map_target, reach: float = FAR_REACH,
                       step: float = FAR_STEP) -> np.ndarray:
    """``init`` (T_target_source) with its translation replaced by the one, within ``reach`` of
    it in the map's x and y (+-0.3 m in z), under which the source's depth lands best on the
    target's: a grid of ``step`` on every 16th pixel (depth within 5 cm + 3 %), then a third of
    the step around the best on every 4th (2 cm + 2 %). The rotation is kept: the odometry's
    drift on our rooms is in the translation (slides along walls), its rotation stays within a
    degree. Its result is a start for a registration, not a result."""
    depth = np.asarray(target.depth)
    coarse = np.arange(-reach, reach + 1e-9, step)
    vertical = np.arange(-0.3, 0.3 + 1e-9, step)
    grid = np.stack(np.meshgrid(coarse, coarse, vertical, indexing="ij"), -1).reshape(-1, 3) @ np.asarray(R_map_target)
    P = init[:3, :3] @ _points(source, K, 16) + init[:3, 3:4]
    best = grid[np.argmax(_depth_agreement(P, depth, K, grid, 0.05, 0.03))]
    fine = np.arange(-step, step + 1e-9, step / 3)
    around = np.stack(np.meshgrid(fine, fine, fine, indexing="ij"), -1).reshape(-1, 3) + best
    P = init[:3, :3] @ _points(source, K, 4) + init[:3, 3:4]
    T = np.array(init, np.float64)
    T[:3, 3] += around[np.argmax(_depth_agreement(P, depth, K, around, 0.02, 0.02))]
    return T


class LoopCloser:
    """Registers keyframes of a :class:`KeyframeGraph` against earlier ones near them and keeps
    the registrations the two images agree with (:func:`agreement` at least ``min_agreement``,
    and not less than with the estimate it started from): the loop-closure edges."""

    def __init__(self, graph: KeyframeGraph, depth_diff_max: float = DEPTH_DIFF_MAX, depth_max: float = DEPTH_RANGES[-1],
                 iterations: tuple[int, ...] = ITERATIONS, min_agreement: float = LOOP_AGREEMENT,
                 agreement_slack: float = AGREEMENT_SLACK, max_jump: float = MAX_JUMP, max_turn: float = MAX_TURN,
                 plane: bool = False):
        self.graph = graph
        self.plane = bool(plane)
        self.option = o3d.pipelines.odometry.OdometryOption(
            o3d.utility.IntVector(list(iterations)), float(depth_diff_max), 0.0, float(depth_max))
        self.jacobian = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()
        self.min_agreement, self.agreement_slack = float(min_agreement), float(agreement_slack)
        self.max_jump, self.max_turn = float(max_jump), np.radians(float(max_turn))
        self.tried = self.kept = 0
        self._intrinsic = None

    def intrinsic(self):
        if self._intrinsic is None:
            image = np.asarray(self.graph.images[0].depth)
            K = self.graph.K
            self._intrinsic = o3d.camera.PinholeCameraIntrinsic(image.shape[1], image.shape[0], K[0, 0], K[1, 1],
                                                                K[0, 2], K[1, 2])
        return self._intrinsic

    def close(self, source: int, target: int, poses=None, far: bool = False) -> _GraphEdge | None:
        """The loop-closure edge from keyframe ``source`` to ``target``, registered from their
        relative pose in ``poses`` (default: as tracked; ``far``: from the translation
        :func:`translation_search` finds), or None when the images do not agree with the
        registration well enough."""
        g = self.graph
        poses = g.poses if poses is None else poses
        self.tried += 1
        init = invert_pose(poses[target]) @ poses[source]
        if far:
            init = translation_search(g.images[source], g.images[target], g.K, init, np.asarray(poses[target])[:3, :3])
        ok, T, info = o3d.pipelines.odometry.compute_rgbd_odometry(
            g.images[source], g.images[target], self.intrinsic(), init, self.jacobian, self.option)
        if not ok or not np.all(np.isfinite(T)):
            return None
        T = np.asarray(T, np.float64)
        off = invert_pose(init) @ T
        if np.linalg.norm(off[:3, 3]) > self.max_jump or rotation_angle(off) > self.max_turn:
            return None
        score = agreement(g.images[source], g.images[target], T, g.K)
        if score < self.min_agreement or score < agreement(g.images[source], g.images[target], init, g.K) - self.agreement_slack:
            return None
        self.kept += 1
        if self.plane:
            info = plane_information(g.images[source], g.images[target], g.K, T)
        return _GraphEdge(source, target, T, np.asarray(info, np.float64), loop=True)


def optimise(graph: KeyframeGraph, loops: list[_GraphEdge], max_correspondence_distance: float = LOOP_CORRESPONDENCE,
             preference_loop_closure: float = LOOP_PREFERENCE, edge_prune_threshold: float = EDGE_PRUNE,
             odometry: list[_GraphEdge] | None = None) -> tuple[list, int]:
    """(the keyframes' optimised T_map_cam, the loop closures the line process kept): Open3D's
    Levenberg-Marquardt over the odometry edges (``odometry``, default the graph's) and
    ``loops``, the first keyframe held fixed (the map stays in the recording's frame). Open3D's
    conventions: a node's pose is T_map_cam, an edge's transformation maps its source's points
    into its target's frame."""
    reg = o3d.pipelines.registration
    pose_graph = reg.PoseGraph()
    for T in graph.poses:
        pose_graph.nodes.append(reg.PoseGraphNode(np.asarray(T, np.float64)))
    for e in (graph.edges if odometry is None else odometry) + loops:
        pose_graph.edges.append(reg.PoseGraphEdge(e.source, e.target, e.T_target_source, e.information,
                                                  uncertain=e.loop))
    option = reg.GlobalOptimizationOption(max_correspondence_distance=max_correspondence_distance,
                                          edge_prune_threshold=edge_prune_threshold,
                                          preference_loop_closure=preference_loop_closure, reference_node=0)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(pose_graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    kept = sum(1 for e in pose_graph.edges if e.uncertain)
    nodes = [_orthonormal(n.pose) for n in pose_graph.nodes]
    nodes[0] = np.array(graph.poses[0], np.float64)      # the reference, held: exactly as given
    return nodes, kept


@dataclasses.dataclass
class Refinement:
    """What :func:`refine_poses` did: ``poses`` (n, 4, 4) each frame's refined T_map_cam, the loop
    closures ``tried``, ``found`` (agreed with) and ``kept`` (after the line process)."""
    poses: np.ndarray = dataclasses.field(repr=False)
    keyframes: int
    tried: int
    found: int
    kept: int


def refine_poses(graph: KeyframeGraph, radius: float = LOOP_RADIUS, candidates: int = LOOP_CANDIDATES,
                 min_gap: int = LOOP_MIN_GAP, min_agreement: float = LOOP_AGREEMENT, rounds: int = LOOP_ROUNDS,
                 preference_loop_closure: float = LOOP_PREFERENCE, edge_prune_threshold: float = EDGE_PRUNE,
                 max_correspondence_distance: float = LOOP_CORRESPONDENCE, far: int = FAR_CANDIDATES,
                 far_gap: int = FAR_GAP, far_reach: float = FAR_REACH, information: str = INFORMATION,
                 **closer) -> Refinement:
    """The tracked sequence's poses refined by a pose graph over its keyframes: each keyframe
    registered against up to ``candidates`` earlier ones within ``radius`` of it (the loop
    closures, :class:`LoopCloser`), the graph optimised (:func:`optimise`); then again from the
    optimised poses (pairs not tried before), ``rounds`` times or until no new closure is found;
    each frame's pose is its anchor keyframe's optimised pose times its registration to it."""
    if information not in ("open3d", "plane"):
        raise ValueError(f"information must be 'open3d' or 'plane', got {information!r}")
    closer_ = LoopCloser(graph, min_agreement=min_agreement, plane=information == "plane", **closer)
    odometry = graph.edges
    if information == "plane":      # a lost frame's guess keeps its token weight
        odometry = [e if e.information[5, 5] <= LOST_EDGE_INFORMATION else dataclasses.replace(
            e, information=plane_information(graph.images[e.source], graph.images[e.target], graph.K, e.T_target_source))
            for e in graph.edges]
    nodes, loops, tried, kept = list(graph.poses), [], set(), 0
    for _ in range(int(rounds)):
        found = 0
        for node in range(len(graph)):
            near = loop_candidates(nodes, node, radius, candidates, min_gap)
            pairs = [(j, False) for j in near] + [
                (j, True) for j in far_candidates(nodes, node, far_reach, FAR_TURN, far_gap, far) if j not in near]
            for earlier, searched in pairs:
                if (node, earlier) in tried:
                    continue
                tried.add((node, earlier))
                edge = closer_.close(node, earlier, nodes, far=searched)
                if edge is not None:
                    loops.append(edge)
                    found += 1
        if not found:
            break
        nodes, kept = optimise(graph, loops, max_correspondence_distance, preference_loop_closure, edge_prune_threshold,
                               odometry)
    return Refinement(graph.frame_poses(nodes), len(graph), closer_.tried, len(loops), kept)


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

    ``refine=True`` (default): on the first frame asked for, the tracker runs over the whole
    sequence keeping its keyframe graph, and :func:`refine_poses` (settings ``refinement``)
    closes its loops; every frame then carries its refined pose (16 floats a frame kept,
    :attr:`poses`; the keyframe images are let go once refined). ``refine=False``: streaming,
    one registration per frame as read; ``frame(i)`` runs the odometry forward to ``i`` when it
    has not got there yet. Either way earlier frames are answered from the poses kept, so a
    re-send of any frame gives the pose it was given first.
    """

    def __init__(self, inner: Sequence, refine: bool = True, refinement: dict | None = None, **kw):
        super().__init__(inner)
        self.refine = bool(refine)
        self.refinement_settings = dict(refinement or {})
        self._track = RgbdOdometry(keep_graph=self.refine, **kw)
        self._poses: list[np.ndarray] = []
        self.refinement: Refinement | None = None     # what the refinement did, once it ran

    @property
    def tracker(self) -> RgbdOdometry:
        return self._track

    @property
    def poses(self) -> list[np.ndarray]:
        """The poses estimated so far, frame 0 first (refined: all of them after the first read)."""
        return list(self._poses)

    def _refine_all(self) -> None:
        tracked = [self._track.track(self.inner.frame(i)) for i in range(len(self.inner))]
        self.refinement = refine_poses(self._track.graph, **self.refinement_settings)
        self._track.graph = None                      # its keyframe images are not needed again
        self._poses = list(self.refinement.poses) if len(tracked) else []

    def _read_frame(self, i: int) -> Frame:
        if self.refine:
            if not self._poses:
                self._refine_all()
            return dataclasses.replace(self.inner.frame(i), T_map_cam=self._poses[i].copy())
        while len(self._poses) < i:
            self._poses.append(self._track.track(self.inner.frame(len(self._poses))))
        frame = self.inner.frame(i)
        if i == len(self._poses):
            self._poses.append(self._track.track(frame))
        return dataclasses.replace(frame, T_map_cam=self._poses[i].copy())
