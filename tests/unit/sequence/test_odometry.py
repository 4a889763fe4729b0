"""RGB-D odometry as a pose source (fusemap.sequence.odometry): on a synthetic sequence it
recovers the true poses, on the committed TUM frames it runs and stays near TUM's ground truth,
and the sequence wrappers give each frame the pose the stream gave it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from fusemap.sequence import open_sequence
from fusemap.sequence.odometry import OdometrySequence, ReposedSequence, RgbdOdometry, rotation_angle
from fusemap.sim.world import World
from fusemap.types.frame import Frame

TUM_SAMPLE = Path(__file__).resolve().parents[2] / "data" / "tum_freiburg1_rpy"


def synthetic_frames(scene: str = "miniroom:4", n: int = 16, dense: int = 240, size=(160, 120)) -> list[Frame]:
    """The first ``n`` frames of a ``dense``-frame loop of ``scene`` (a few degrees a frame)."""
    world = World.build(scene, 0, "day")
    poses, stamps = world.trajectory(dense)
    K = world.intrinsics(*size)
    frames = []
    for i in range(n):
        out = world.render(poses[i], *size, i)
        frames.append(Frame(seq=i, stamp=float(stamps[i]), rgb=out.rgb, depth=out.depth, K=K, T_map_cam=poses[i]))
    return frames


def errors(estimated, true) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and rotation (deg) error of each estimated pose."""
    est, true = np.asarray(estimated), np.asarray(true)
    pos = np.linalg.norm(est[:, :3, 3] - true[:, :3, 3], axis=1)
    ang = np.degrees([rotation_angle(a[:3, :3].T @ b[:3, :3]) for a, b in zip(est, true)])
    return pos, ang


def test_odometry_recovers_a_synthetic_sequences_poses():
    # the first frames of miniroom:4's loop rendered at 240 frames a loop (about 9-11 degrees of
    # head turn a frame). Tolerance: 5 mm and 0.2 degrees over the stretch measured. Further on,
    # the synthetic rooms' plain walls leave the translation along them unobserved and the
    # odometry drifts off (docs/architecture.md "Poses": an open item)
    frames = synthetic_frames(n=4)
    track = RgbdOdometry()
    estimated = [track.track(f) for f in frames]
    pos, ang = errors(estimated, [f.T_map_cam for f in frames])
    assert np.array_equal(estimated[0], frames[0].T_map_cam)      # the recording's first pose
    turned = np.degrees(rotation_angle(frames[0].T_map_cam[:3, :3].T @ frames[-1].T_map_cam[:3, :3]))
    assert turned > 25.0
    assert pos.max() < 0.005 and ang.max() < 0.2, (pos.round(4), ang.round(2))
    assert track.lost == 0


def test_odometry_runs_on_the_committed_tum_frames():
    # five frames 2 to 6 seconds apart (the camera turned by up to 90 degrees between them): too
    # far apart to track, so this only shows it runs on a real recording, keeps TUM's first pose
    # and gives rigid poses; its accuracy is bench/bench_odometry.py's, on the whole sequence
    seq = open_sequence(TUM_SAMPLE)
    odo = OdometrySequence(seq)
    posed = list(odo)
    truth = [f.T_map_cam for f in seq]
    assert len(posed) == 5 and np.array_equal(posed[0].T_map_cam, truth[0])
    for f in posed:
        R = f.T_map_cam[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.all(np.isfinite(f.T_map_cam))
    assert odo.tracker.frames == 5 and odo.tracker.keyframes >= 1
    # the images, intrinsics and stamps are the recording's
    assert all(np.array_equal(a.rgb, b.rgb) and a.stamp == b.stamp and np.array_equal(a.K, b.K)
               for a, b in zip(posed, seq))


def test_a_frame_read_out_of_order_gets_the_streams_pose():
    seq = open_sequence(TUM_SAMPLE)
    streamed = [f.T_map_cam for f in OdometrySequence(seq, refine=False)]
    jumped = OdometrySequence(seq, refine=False)
    # Open3D's threaded sums round differently from run to run: equal to 1e-6
    assert np.allclose(jumped.frame(3).T_map_cam, streamed[3], atol=1e-6)   # runs forward to frame 3
    assert np.array_equal(jumped.frame(1).T_map_cam, jumped.poses[1])       # earlier ones from the kept poses
    assert jumped.tracker.frames == 4
    again = ReposedSequence(seq, jumped.poses + [streamed[4]])
    assert np.array_equal(again.frame(4).T_map_cam, streamed[4]) and np.array_equal(again.frame(1).T_map_cam, jumped.poses[1])
    with pytest.raises(ValueError, match=r"\(5, 4, 4\)"):
        ReposedSequence(seq, streamed[:4])


def test_a_refined_sequence_poses_every_frame_on_the_first_read_and_keeps_them():
    # the default for a recorded sequence: the whole sequence tracked and refined on the first
    # frame asked for (here the last), re-sends answered with the same pose, the images let go
    seq = open_sequence(TUM_SAMPLE)
    odo = OdometrySequence(seq)
    last = odo.frame(4).T_map_cam
    assert odo.tracker.frames == 5 and odo.refinement is not None and odo.tracker.graph is None
    assert len(odo.poses) == 5 and np.array_equal(odo.poses[4], last)
    again = [f.T_map_cam for f in odo]
    assert odo.tracker.frames == 5 and np.array_equal(again[4], last)
    assert np.array_equal(again[0], seq.frame(0).T_map_cam)             # the recording's first pose


def test_with_no_recorded_pose_the_first_frame_is_the_origin():
    frame = dataclasses.replace(open_sequence(TUM_SAMPLE).frame(0))
    assert np.array_equal(RgbdOdometry(first_pose="identity").track(frame), np.eye(4))
    with pytest.raises(ValueError, match="first_pose"):
        RgbdOdometry(first_pose="gps")


def test_coming_back_registers_against_the_old_keyframe_and_holds_the_pose():
    # out along miniroom:4's loop and back over the same frames: on the way back each frame is
    # registered against the keyframe it passes (the nearest to the prediction), not the last
    # one made, so the way back makes no keyframes of its own and ends where it started. (The
    # drift this saves over a long recording is bench/bench_odometry.py's: on fr1_rpy, where the
    # camera keeps turning back, ATE 0.067 m with only the last keyframe against 0.036 m.)
    out = synthetic_frames(n=12, dense=960)
    frames = out + out[-2::-1]
    track = RgbdOdometry()
    estimated = [track.track(dataclasses.replace(f, seq=i)) for i, f in enumerate(frames)]
    assert track.revisits >= 1 and track.lost == 0
    made_out = track.keyframes
    pos, ang = errors(estimated, [f.T_map_cam for f in frames])
    assert pos[-1] < 0.01 and ang[-1] < 0.3, (pos.round(4), ang.round(2))
    # only the last keyframe kept: the way back makes keyframes of its own
    alone = RgbdOdometry(keyframes_kept=1)
    for i, f in enumerate(frames):
        alone.track(dataclasses.replace(f, seq=i))
    assert alone.revisits == 0 and alone.keyframes > made_out
    with pytest.raises(ValueError, match="keyframes_kept"):
        RgbdOdometry(keyframes_kept=0)


def test_a_registration_far_from_the_prediction_is_not_believed():
    # a frame of another place entirely (a different room's first view, same camera): whatever
    # Open3D converges to lands far from the constant-velocity prediction, so it is rejected,
    # counted, and the frame keeps the prediction (lost) rather than a jump
    frames = synthetic_frames(n=3, dense=2400)          # under a degree a frame
    other = synthetic_frames("office:4", n=1)[0]
    track = RgbdOdometry(max_jump=0.02, max_turn=2.0)
    for f in frames:
        track.track(f)
    predicted = track.previous.T_map_cam @ track.velocity
    T = track.track(dataclasses.replace(other, seq=3))
    assert track.rejected >= 1 and track.lost == 1
    assert np.allclose(T, predicted, atol=1e-9)


def test_agreement_prefers_the_true_registration():
    # the score a registration is chosen by (one per depth range): the share of one image's
    # points that land on the same depth and intensity in the other
    from fusemap.ops.geometry import invert_pose
    from fusemap.sequence.odometry import agreement
    a, b = synthetic_frames(n=2, dense=960)
    track = RgbdOdometry()
    ra, rb = track._rgbd(a), track._rgbd(b)
    true = invert_pose(a.T_map_cam) @ b.T_map_cam              # T_a_b: b's points into a
    scores = []
    for dx in (0.0, 0.05, 0.2):
        shifted = true.copy()
        shifted[:3, 3] += (dx, 0.0, 0.0)
        scores.append(agreement(rb, ra, shifted, a.K))
    assert scores[0] > 0.9 and scores[0] > scores[1] + 0.03 and scores[1] > scores[2] + 0.1, scores
    assert agreement(rb, ra, true, a.K) == agreement(rb, ra, true, a.K)
    with pytest.raises(ValueError, match="depth_ranges"):
        RgbdOdometry(depth_ranges=())


def test_a_registration_the_images_agree_with_less_than_its_start_failed():
    # the check that keeps a registration from sliding off (on our validation rooms it took the
    # whole-loop ATE from metres to centimetres, docs/architecture.md "Poses"): a result is kept
    # only when the two images agree with it at least about as well as with where it started
    from fusemap.ops.geometry import invert_pose
    from fusemap.sequence.odometry import agreement
    a, b = synthetic_frames(n=2, dense=960, size=(320, 240))
    track = RgbdOdometry()
    track.track(a)                                             # sets the camera
    ra, rb = track._rgbd(a), track._rgbd(b)
    intrinsic = track._camera(b)
    true = invert_pose(a.T_map_cam) @ b.T_map_cam
    off = true.copy()
    off[:3, 3] += (0.06, 0.0, 0.0)                             # started 6 cm off: it comes back, and the images agree more
    ok, T, share, _ = track._register(rb, ra, intrinsic, off)
    assert ok and share > 0.3 and np.linalg.norm(T[:3, 3] - true[:3, 3]) < 0.005
    assert agreement(rb, ra, T, a.K) > agreement(rb, ra, off, a.K) + 0.05
    # the same registration held to agree by 0.5 more than its start (never possible from the
    # truth) is refused and counted
    strict = RgbdOdometry(agreement_slack=-0.5)
    strict.track(a)
    ok, T, share, _ = strict._register(rb, ra, strict._camera(b), true)
    assert not ok and share == 0.0 and strict.rejected == 1
    assert track._register(rb, ra, intrinsic, true)[0]       # from the truth, the default keeps it


# -- the offline refinement: a pose graph over the keyframes ---------------------------------------
def circle_of_keyframes(n: int = 16, radius: float = 1.5) -> list[np.ndarray]:
    """True T_map_cam of ``n`` keyframes on a circle, each looking inward (a loop round a room)."""
    poses = []
    for a in np.linspace(0.0, 2 * np.pi, n, endpoint=False):
        T = np.eye(4)
        inward = -np.array([np.cos(a), np.sin(a), 0.0])
        down = np.array([0.0, 0.0, -1.0])
        T[:3, :3] = np.stack([np.cross(down, inward), down, inward], axis=1)     # x right, y down, z forward
        T[:3, 3] = (radius * np.cos(a), radius * np.sin(a), 1.2)
        poses.append(T)
    return poses


def graph_of(true, corrupt: dict[int, np.ndarray] | None = None):
    """A KeyframeGraph tracked along ``true``: one odometry edge per keyframe to the previous, its
    transformation the truth except where ``corrupt`` (node: T_err, applied to that node's edge),
    and the poses accumulated from those edges as a tracker would; one frame per keyframe."""
    from fusemap.ops.geometry import invert_pose
    from fusemap.sequence.odometry import KeyframeGraph
    g = KeyframeGraph()
    info = np.diag([1e5, 1e5, 2e4, 1.5e4, 1.5e4, 1.5e4])          # the size of Open3D's at 320x240
    g.poses.append(true[0].copy())
    for i in range(1, len(true)):
        T = invert_pose(true[i - 1]) @ true[i] @ (corrupt or {}).get(i, np.eye(4))
        g.poses.append(g.poses[-1] @ T)
        g.add_odometry_edge(i, i - 1, info)
    for i in range(len(true)):
        g.add_frame(i, g.poses[i])
    return g, info


def loop_edge(true, source, target, info, error=np.eye(4)):
    from fusemap.ops.geometry import invert_pose
    from fusemap.sequence.odometry import _GraphEdge
    return _GraphEdge(source, target, invert_pose(true[target]) @ true[source] @ error, info, loop=True)


def shifted(dx: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = dx
    return T


def test_a_slid_odometry_edge_is_corrected_by_loop_closures():
    # one registration slid 0.25 m along a wall (keyframe 6 to 5): everything after it is off by
    # that much. The keyframes the camera passes again (each against those 2-4 before it across
    # the slide, as the yaw sweeps give) outvote it, and the graph puts the keyframes back
    from fusemap.sequence.odometry import optimise
    true = circle_of_keyframes()
    g, info = graph_of(true, corrupt={6: shifted(0.25)})
    before = np.linalg.norm(np.array(g.poses)[:, :3, 3] - np.array(true)[:, :3, 3], axis=1)
    assert before[6:].min() > 0.2
    loops = [loop_edge(true, s, t, info) for s in range(2, 16) for t in range(max(0, s - 4), s - 1)]
    nodes, kept = optimise(g, loops, max_correspondence_distance=0.3)
    after = np.linalg.norm(np.array(nodes)[:, :3, 3] - np.array(true)[:, :3, 3], axis=1)
    assert after.max() < 0.06, after.round(3)
    assert np.allclose(nodes[0], true[0], atol=1e-12)           # the first keyframe holds the map frame
    # each frame follows its keyframe
    assert np.allclose(g.frame_poses(nodes), np.array(nodes))
    # without the loop closures nothing moves
    alone, _ = optimise(g, [])
    assert np.allclose(np.array(alone), np.array(g.poses), atol=1e-6)


def test_a_wrong_loop_closure_is_pruned():
    # the odometry is right; one loop closure registered into a wrong minimum (0.5 m off): the
    # line process drops it and the keyframes stay where they were
    from fusemap.sequence.odometry import optimise
    true = circle_of_keyframes()
    g, info = graph_of(true)
    loops = [loop_edge(true, s, s - 3, info) for s in range(3, 16)]
    loops.append(loop_edge(true, 12, 2, info, error=shifted(0.5)))
    nodes, kept = optimise(g, loops)
    assert kept == len(loops) - 1
    after = np.linalg.norm(np.array(nodes)[:, :3, 3] - np.array(true)[:, :3, 3], axis=1)
    assert after.max() < 0.01, after.round(3)


def test_a_loop_closes_from_a_metre_of_drift_by_the_translation_search():
    # two views of miniroom:4 a few degrees apart, the estimate of their relative pose slid 0.9 m
    # along the floor (the drift a loop of our rooms gathers): a registration from the estimate
    # fails or lands wrong, the translation search (rotation kept) finds a start it converges
    # from, and the images agree with the result; a view of another room does not close
    from fusemap.ops.geometry import invert_pose
    from fusemap.sequence.odometry import KeyframeGraph, LoopCloser, far_candidates
    a, b = synthetic_frames(n=2, dense=240, size=(160, 120))
    other = synthetic_frames("office:4", n=1, size=(160, 120))[0]
    track = RgbdOdometry()
    g = KeyframeGraph()
    slide = np.eye(4)
    slide[:2, 3] = (0.6, -0.67)                                     # 0.9 m in the map's x, y
    for f, T in ((a, a.T_map_cam), (b, slide @ b.T_map_cam), (other, slide @ b.T_map_cam)):
        g.add_keyframe(track._rgbd(f), T, f.K)
    true = invert_pose(a.T_map_cam) @ b.T_map_cam
    closer = LoopCloser(g)
    edge = closer.close(1, 0, far=True)
    assert edge is not None and edge.loop
    off = invert_pose(true) @ edge.T_target_source
    assert np.linalg.norm(off[:3, 3]) < 0.02 and np.degrees(rotation_angle(off)) < 0.5, off.round(3)
    assert closer.close(1, 0) is None                               # from the slid estimate it does not close
    assert closer.close(2, 0, far=True) is None
    # far candidates: made long enough before, looking the same way, within reach
    poses = [a.T_map_cam] * 5 + [b.T_map_cam]
    assert far_candidates(poses, 5, gap=3, count=2) == [0, 1]
    turned = b.T_map_cam.copy()
    turned[:3, :3] = turned[:3, :3] @ np.array([[-1.0, 0, 0], [0, 1, 0], [0, 0, -1]])   # looking back
    assert far_candidates([a.T_map_cam] * 5 + [turned], 5, gap=3) == []
