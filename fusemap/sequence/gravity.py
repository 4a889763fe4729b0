"""Gravity from the data: "up" in a recording's map frame, and its frames re-expressed in a
gravity-aligned map frame (z up, FuseMap's convention) for the 3D branch's floor reasoning.

TUM's world is the motion-capture frame and an odometry's world is its first camera: neither
has z up. Two sources of "up" (a unit vector in the recording's map frame):

* ``planes``: the dominant horizontal planes of the depth. Every frame's depth gives surface
  normals (central differences of the back-projected points on a subsampled grid, turned into
  the map frame by the frame's pose, oriented towards the camera). Floors and table tops face
  up, ceilings face down, walls lie perpendicular: "up" is the direction ``u`` that maximises
  the agreement of the normals near ``±u`` with it and the perpendicularity of the ones near
  the horizon (walls), :func:`up_from_normals`. A coarse search over the sphere near the
  cameras' own up (their mean ``-y`` axis: cameras are held roughly upright) picks the
  horizontal-plane cluster and tells it from a wall; a few shrinking cones refine it.
* ``imu``: an accelerometer at rest reads the reaction to gravity, i.e. "up" in its own frame;
  turned into the map frame by each frame's pose (the accelerometer sample interpolated at the
  frame's stamp) and averaged over the frames whose reading is near 1 g
  (:func:`up_from_accelerometer`). TUM's ``accelerometer.txt`` (``timestamp ax ay az``, m/s²,
  the Kinect's accelerometer) is read by :func:`read_accelerometer`; its axes relative to the
  colour camera's optical frame are :data:`KINECT_ACCEL_TO_CAMERA`.

:func:`estimate_up` picks one (``auto``: planes when the depth gives enough horizontal support,
else the accelerometer). :func:`gravity_aligned` wraps a sequence (or any iterable) of frames
and yields each frame with ``T_map_cam`` re-expressed as ``[R 0; 0 1] @ T_map_cam``: ``R`` is
the smallest rotation taking ``up`` to +z (no yaw is added, the map origin stays where it was,
so positions rotate about it). Images, intrinsics, stamps and labels are unchanged.
:class:`AlignedSequence` is the same as a Sequence (random access): one estimate, one rotation
for every frame, so a frame read again (a job's re-send) gets the pose it had; it is how the
source service applies a job's ``options.gravity``.

Shapes: normals and points (N, 3) float64, map frame, metres; ``up`` (3,) unit.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from itertools import islice
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from fusemap.sequence.base import Sequence
from fusemap.types.frame import Frame

METHODS = ("planes", "imu", "auto")

# The Kinect (v1) accelerometer's axes in the colour camera's optical frame (x right, y down,
# z forward): a_cam = KINECT_ACCEL_TO_CAMERA @ a_accel. Found on fr1_rpy by comparing the
# readings with the plane estimate's "up" turned into each camera frame (docs/benchmarks.md,
# "Gravity"); an axis permutation with signs, not a fitted rotation.
KINECT_ACCEL_TO_CAMERA = np.array([[-1.0, 0.0, 0.0],
                                   [0.0, -1.0, 0.0],
                                   [0.0, 0.0, 1.0]])

G = 9.80665


class GravityError(ValueError):
    """Up cannot be estimated from what was given (no valid depth, no horizontal surface, no
    accelerometer sample near a frame)."""


@dataclass(frozen=True)
class PlaneParams:
    """How the plane estimate reads the depth (chosen on the validation split, variation 4:
    ``bench/bench_gravity.py --split val``)."""

    step: int = 4               # pixel grid of the normals (every step-th pixel)
    span: int = 2               # central difference over ±span grid cells
    max_depth: float = 6.0      # metres; farther returns are too noisy for normals
    max_jump: float = 0.05      # relative depth change across the difference: an edge, dropped
    prior_deg: float = 45.0     # the coarse search stays within this of the cameras' mean up
    cones_deg: tuple = (20.0, 10.0, 5.0)   # refinement cones around ±u (horizontal planes)
    wall_weight: float = 0.0    # weight of the walls' perpendicularity against the planes
    min_support: int = 200      # fewest horizontal normals for a plane estimate


@dataclass(frozen=True)
class UpEstimate:
    """``up`` (3,) unit in the source map frame; ``method`` that gave it; ``support`` (normals
    or accelerometer samples used); ``spread_deg`` the median angle of those samples to ``up``."""

    up: np.ndarray
    method: str
    support: int
    spread_deg: float

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) R with R @ up = +z, the smallest such rotation (no yaw added)."""
        return rotation_to_z(self.up)

    def align(self, frame: Frame) -> Frame:
        """``frame`` with its pose in the gravity-aligned map frame."""
        return align_frame(frame, self.rotation)


# -- pure operations --------------------------------------------------------------------------


def angle_deg(a, b) -> float:
    """Angle in degrees between two 3-vectors."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def rotation_to_z(up) -> np.ndarray:
    """The smallest rotation (3, 3) taking the unit vector ``up`` to +z (Rodrigues)."""
    u = np.asarray(up, float)
    u = u / np.linalg.norm(u)
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(u, z), float(u @ z)
    s = np.linalg.norm(v)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = v / s
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    theta = np.arctan2(s, c)
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx


def align_frame(frame: Frame, R) -> Frame:
    """``frame`` with ``T_map_cam`` replaced by ``[R 0; 0 1] @ T_map_cam`` (a new Frame; the
    images are shared, not copied)."""
    A = np.eye(4)
    A[:3, :3] = R
    return replace(frame, T_map_cam=A @ np.asarray(frame.T_map_cam, float))


def depth_normals(depth, K, T_map_cam, params: PlaneParams = PlaneParams()):
    """Surface normals and points of one depth image, in the map frame.

    ``depth`` (H, W) metres (0 = no return); ``K`` (3, 3); ``T_map_cam`` (4, 4). Returns
    ``(normals (N, 3), points (N, 3))``: one per grid cell whose neighbours ±span cells away all
    have a return within ``max_jump`` of its depth, each normal oriented towards the camera.
    """
    d = np.asarray(depth, np.float64)
    s, k = max(int(params.step), 1), max(int(params.span), 1)
    v, u = np.mgrid[s // 2:d.shape[0]:s, s // 2:d.shape[1]:s]
    z = d[v, u]
    z = np.where(np.isfinite(z) & (z > 0) & (z < params.max_depth), z, np.nan)
    K = np.asarray(K, np.float64)
    y = (v - K[1, 2]) / K[1, 1] * z
    x = (u - K[0, 2]) / K[0, 0] * z
    P = np.stack([x, y, z], axis=-1)                       # (h, w, 3) camera frame, NaN = none
    c = P[k:-k, k:-k]
    dx = P[k:-k, 2 * k:] - P[k:-k, :-2 * k]
    dy = P[2 * k:, k:-k] - P[:-2 * k, k:-k]
    zc = c[..., 2]
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(dx).all(-1) & np.isfinite(dy).all(-1) & np.isfinite(zc)
        ok &= (np.abs(dx[..., 2]) < params.max_jump * zc * 2 * k) & \
              (np.abs(dy[..., 2]) < params.max_jump * zc * 2 * k)
    n = np.cross(dx[ok], dy[ok])
    p = c[ok]
    norm = np.linalg.norm(n, axis=1)
    good = norm > 1e-12
    n, p = n[good] / norm[good, None], p[good]
    n[np.einsum("ij,ij->i", n, p) > 0] *= -1              # face the camera
    T = np.asarray(T_map_cam, np.float64)
    return n @ T[:3, :3].T, p @ T[:3, :3].T + T[:3, 3]


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` roughly evenly spread unit vectors (n, 3)."""
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5 ** 0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)


def up_from_normals(normals, prior, params: PlaneParams = PlaneParams(),
                    rng: np.random.Generator | None = None) -> UpEstimate:
    """"Up" from surface normals (N, 3) in the map frame, near ``prior`` (3,).

    Coarse: among ~4000 directions within ``prior_deg`` of the prior, the one with the most
    normals within 10° of ±u (a subsample of 20000 normals). Refine: for each cone in
    ``cones_deg``, u = the top eigenvector of ``mean(n nᵀ | n near ±u) - wall_weight ·
    mean(n nᵀ | n within the cone of the horizon)``, i.e. the axis the horizontal planes share
    and the walls are perpendicular to. GravityError when fewer than ``min_support`` normals
    lie near the result.
    """
    N = np.asarray(normals, np.float64).reshape(-1, 3)
    prior = np.asarray(prior, np.float64)
    prior = prior / np.linalg.norm(prior)
    rng = rng or np.random.default_rng(0)
    sub = N if len(N) <= 20000 else N[rng.choice(len(N), 20000, replace=False)]
    cand = fibonacci_sphere(int(4000 / max(1e-6, (1 - np.cos(np.radians(params.prior_deg))) / 2)))
    cand = cand[cand @ prior > np.cos(np.radians(params.prior_deg))]
    if len(sub) == 0 or len(cand) == 0:
        raise GravityError("no surface normals to estimate up from")
    score = np.zeros(len(cand))
    cos10 = np.cos(np.radians(10.0))
    for b in range(0, len(cand), 256):                      # (256, 20000) blocks
        score[b:b + 256] = (np.abs(cand[b:b + 256] @ sub.T) > cos10).sum(1)
    u = cand[int(np.argmax(score))]
    for cone in params.cones_deg:
        cu = N @ u
        ch, sv = np.cos(np.radians(cone)), np.sin(np.radians(cone))
        h, w = N[np.abs(cu) > ch], N[np.abs(cu) < sv]
        if len(h) == 0:
            break
        M = h.T @ h / len(h)
        if len(w) and params.wall_weight > 0:
            M = M - params.wall_weight * (w.T @ w / len(w))
        vals, vecs = np.linalg.eigh(M)
        new = vecs[:, -1]
        u = new if new @ u > 0 else -new
    cu = N @ u
    near = np.abs(cu) > np.cos(np.radians(params.cones_deg[-1] if params.cones_deg else 10.0))
    support = int(near.sum())
    if support < params.min_support:
        raise GravityError(f"only {support} surface normals near a horizontal direction (need "
                           f"{params.min_support}): too little floor or table top in view")
    spread = float(np.degrees(np.median(np.arccos(np.clip(np.abs(cu[near]), 0, 1)))))
    return UpEstimate(u, "planes", support, spread)


def camera_up_prior(poses) -> np.ndarray:
    """The cameras' mean up (their -y axis) in the map frame, (3,) unit: a coarse prior."""
    T = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    m = -T[:, :3, 1].sum(0)
    n = np.linalg.norm(m)
    if n < 1e-9:
        raise GravityError("the cameras' up axes cancel out: no prior for up")
    return m / n


# -- from frames ------------------------------------------------------------------------------


def sample_frames(frames, max_frames: int) -> list[Frame]:
    """Up to ``max_frames`` frames spread evenly over a sequence (anything with ``len`` and
    ``frame(i)``), or the first ``max_frames`` of any other iterable."""
    if hasattr(frames, "frame") and hasattr(frames, "__len__"):
        n = len(frames)
        picks = np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(int))
        return [frames.frame(int(i)) for i in picks]
    if isinstance(frames, (list, tuple)):
        n = len(frames)
        picks = np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(int))
        return [frames[int(i)] for i in picks] if n else []
    return list(islice(frames, max_frames))


def up_from_planes(frames: Iterable[Frame], params: PlaneParams = PlaneParams()) -> UpEstimate:
    """"Up" from the horizontal planes in the frames' depth (see the module docstring).
    GravityError when no frame has valid depth or too little of it is horizontal."""
    normals, poses, count = [], [], 0
    for f in frames:
        count += 1
        n, _ = depth_normals(f.depth, f.K, f.T_map_cam, params)
        poses.append(np.asarray(f.T_map_cam, float))
        if len(n):
            normals.append(n)
    if count == 0:
        raise GravityError("no frames to estimate up from")
    if not normals:
        raise GravityError(f"none of the {count} frames has valid depth (a return on a smooth "
                           f"surface within {params.max_depth} m): cannot estimate up from planes")
    return up_from_normals(np.concatenate(normals), camera_up_prior(poses), params)


def read_accelerometer(path) -> tuple[np.ndarray, np.ndarray]:
    """TUM's ``accelerometer.txt``: ``(stamps (N,), accelerations (N, 3) m/s²)`` ('#' lines are
    comments). GravityError naming the file and line on a malformed line."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as e:
        raise GravityError(f"{path}: cannot read: {e.strerror or e}") from None
    rows = []
    for no, text in enumerate(lines, 1):
        text = text.strip()
        if not text or text.startswith("#"):
            continue
        words = text.replace(",", " ").split()
        try:
            if len(words) != 4:
                raise ValueError
            rows.append([float(w) for w in words])
        except ValueError:
            raise GravityError(f"{path}:{no}: expected 'timestamp ax ay az', got {text!r}") from None
    if not rows:
        raise GravityError(f"{path}: lists no accelerometer samples")
    a = np.asarray(rows)
    order = np.argsort(a[:, 0], kind="stable")
    return a[order, 0], a[order, 1:]


def up_from_accelerometer(frames: Iterable[Frame], stamps, accel,
                          accel_to_camera=KINECT_ACCEL_TO_CAMERA, max_gap: float = 0.05,
                          tolerance: float = 0.1) -> UpEstimate:
    """"Up" from accelerometer readings ``accel`` (N, 3) m/s² at ``stamps`` (N,), in the
    sensor frame; ``accel_to_camera`` (3, 3) turns them into the camera's optical frame.

    Each frame with a sample within ``max_gap`` s takes the reading interpolated at its stamp,
    keeps it when its norm is within ``tolerance`` (relative) of 1 g (the camera not
    accelerating), and turns it into the map frame by its pose; "up" is the normalised mean.
    """
    t = np.asarray(stamps, float)
    a = np.asarray(accel, float).reshape(-1, 3)
    if len(t) != len(a) or len(t) == 0:
        raise GravityError("accelerometer stamps and samples differ in number or are empty")
    R_ca = np.asarray(accel_to_camera, float)
    ups, used, seen = [], 0, 0
    for f in frames:
        seen += 1
        j = int(np.searchsorted(t, f.stamp))
        near = [i for i in (j - 1, j) if 0 <= i < len(t)]
        if not near or min(abs(t[i] - f.stamp) for i in near) > max_gap:
            continue
        if len(near) == 2 and t[near[1]] > t[near[0]]:
            w = (f.stamp - t[near[0]]) / (t[near[1]] - t[near[0]])
            w = float(np.clip(w, 0.0, 1.0))
            r = (1 - w) * a[near[0]] + w * a[near[1]]
        else:
            r = a[near[0]]
        g = np.linalg.norm(r)
        if abs(g / G - 1) > tolerance:
            continue
        ups.append(np.asarray(f.T_map_cam, float)[:3, :3] @ (R_ca @ r) / g)
        used += 1
    if not ups:
        raise GravityError(f"none of the {seen} frames has an accelerometer sample within "
                           f"{max_gap} s reading 1 g ± {tolerance:.0%}")
    U = np.asarray(ups)
    m = U.sum(0)
    up = m / np.linalg.norm(m)
    spread = float(np.degrees(np.median(np.arccos(np.clip(U @ up, -1, 1)))))
    return UpEstimate(up, "imu", used, spread)


def estimate_up(frames, method: str = "auto", accelerometer=None,
                params: PlaneParams = PlaneParams(), max_frames: int = 60) -> UpEstimate:
    """"Up" in the frames' map frame.

    ``frames``: a Sequence (sampled evenly, up to ``max_frames``), a list, or any iterable (its
    first ``max_frames`` are read). ``accelerometer``: ``(stamps, accel)`` as
    :func:`read_accelerometer` returns, a path to such a file, or None; a Sequence whose folder
    holds ``accelerometer.txt`` (TUM) supplies it itself. ``method``: ``planes``, ``imu`` or
    ``auto`` (planes; the accelerometer when the planes fail and there is one).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    picked = sample_frames(frames, max_frames)
    if not picked:
        raise GravityError("no frames to estimate up from")
    if accelerometer is None and isinstance(getattr(frames, "path", None), Path):
        p = frames.path / "accelerometer.txt"
        if p.is_file():
            accelerometer = p
    if isinstance(accelerometer, (str, Path)):
        accelerometer = read_accelerometer(accelerometer)
    if method == "imu":
        if accelerometer is None:
            raise GravityError("method 'imu' needs accelerometer samples (none given, no "
                               "accelerometer.txt beside the sequence)")
        return up_from_accelerometer(picked, *accelerometer)
    try:
        return up_from_planes(picked, params)
    except GravityError:
        if method == "auto" and accelerometer is not None:
            return up_from_accelerometer(picked, *accelerometer)
        raise


def gravity_aligned(frames, method: str = "auto", accelerometer=None,
                    params: PlaneParams = PlaneParams(), max_frames: int = 60,
                    estimate: UpEstimate | None = None) -> Iterator[Frame]:
    """Every frame of ``frames`` with its pose in a gravity-aligned map frame (z up).

    On a Sequence (random access) "up" is estimated first from up to ``max_frames`` frames
    spread over it, then the frames are read and yielded lazily. On a stream (any other
    iterable) the first ``max_frames`` frames are buffered for the estimate, then yielded
    followed by the rest, so the stream is read once. ``estimate`` skips the estimation.
    """
    if estimate is None and not (hasattr(frames, "frame") and hasattr(frames, "__len__")) \
            and not isinstance(frames, (list, tuple)):
        it = iter(frames)
        head = list(islice(it, max_frames))
        est = estimate_up(head, method, accelerometer, params, max_frames)
        R = est.rotation
        for f in head:
            yield align_frame(f, R)
        for f in it:
            yield align_frame(f, R)
        return
    est = estimate or estimate_up(frames, method, accelerometer, params, max_frames)
    R = est.rotation
    for f in frames:
        yield align_frame(f, R)


class AlignedSequence(Sequence):
    """``inner``'s frames with their poses in the gravity-aligned map frame of ``estimate``
    (:meth:`UpEstimate.align`: one rotation for all of them, so ``frame(i)`` read twice gives
    the same pose). The images, intrinsics, labels and stamps are ``inner``'s; the ground
    truth's object centroids are turned into the aligned frame too (their extents are kept:
    BenchBot boxes are axis-aligned in a level world, where the rotation is about a degree at
    most, as on the synthetic scenes)."""

    def __init__(self, inner: Sequence, estimate: UpEstimate):
        self.within = inner.within
        super().__init__(inner.path, inner.name, inner.width, inner.height, inner.K, inner.class_list,
                         inner.metadata)
        self.inner = inner
        self.layout = inner.layout
        self.estimate = estimate
        self.R = estimate.rotation

    def __len__(self) -> int:
        return len(self.inner)

    def _read_frame(self, i: int) -> Frame:
        return align_frame(self.inner.frame(i), self.R)

    @property
    def instance_classes(self) -> dict[int, str]:
        return self.inner.instance_classes

    @property
    def ground_truth(self) -> dict | None:
        gt = self.inner.ground_truth
        if not gt or not isinstance(gt.get("objects"), list):
            return gt
        objects = []
        for o in gt["objects"]:
            if isinstance(o, dict) and isinstance(o.get("centroid"), list) and len(o["centroid"]) == 3:
                o = {**o, "centroid": (self.R @ np.asarray(o["centroid"], float)).round(6).tolist()}
            objects.append(o)
        return {**gt, "objects": objects}


def estimate_sequence_up(seq: Sequence, method: str = "auto", accelerometer=None, first: bool = False,
                         params: PlaneParams = PlaneParams(), max_frames: int = 60) -> UpEstimate:
    """:func:`estimate_up` on a Sequence: from up to ``max_frames`` frames spread over it, or,
    with ``first``, its first ``max_frames`` (for a sequence whose poses are only known as it is
    read in order, such as odometry's: spreading would run it over the whole sequence before a
    frame is sent). The accelerometer is only the one given (no ``accelerometer.txt`` is picked
    up beside the sequence: a server checks where the file lies before it is read)."""
    frames = [seq.frame(i) for i in range(min(len(seq), max_frames))] if first else sample_frames(seq, max_frames)
    return estimate_up(frames, method, accelerometer, params, max_frames)


# -- checking an alignment ---------------------------------------------------------------------


def horizontal_planes(frames: Iterable[Frame], params: PlaneParams = PlaneParams(),
                      within_deg: float = 15.0, bin_m: float = 0.02, min_points: int = 2000,
                      max_planes: int = 4):
    """The horizontal planes of the frames' depth in their (aligned) map frame: a list of
    ``(height m, normal (3,), points)``, most points first.

    Points whose normal is within ``within_deg`` of ±z are binned by height; each peak of at
    least ``min_points`` seeds a plane, fitted by least squares (SVD) to the points within 5 cm
    of the peak's height, then refitted (five times) to the points within 2 cm of the plane
    itself, so that a tilted plane is not clipped to a horizontal slab (which would bias it
    towards horizontal). The normal is the plane's own, pointing to +z: its angle to +z says
    how horizontal the plane came out.
    """
    Ps = []
    for f in frames:
        n, p = depth_normals(f.depth, f.K, f.T_map_cam, params)
        Ps.append(p[np.abs(n[:, 2]) > np.cos(np.radians(within_deg))])
    P = np.concatenate(Ps) if Ps else np.zeros((0, 3))
    if len(P) < min_points:
        return []
    z = P[:, 2]
    lo = np.floor(z.min() / bin_m)
    idx = (np.floor(z / bin_m) - lo).astype(int)
    counts = np.bincount(idx)
    out, free = [], np.ones(len(P), bool)
    for b in np.argsort(counts)[::-1]:
        if len(out) >= max_planes or counts[b] < min_points:
            break
        h = (lo + b + 0.5) * bin_m
        sel = free & (np.abs(z - h) < 0.05)
        if sel.sum() < min_points:
            continue
        for _ in range(5):
            normal, centre = _fit_plane(P[sel])
            sel = free & (np.abs((P - centre) @ normal) < 0.02)
        if sel.sum() < min_points:
            continue
        normal, centre = _fit_plane(P[sel])
        free &= ~sel
        out.append((float(centre[2]), normal, int(sel.sum())))
    return out


def _fit_plane(P):
    c = P.mean(0)
    _, _, vt = np.linalg.svd(P - c, full_matrices=False)
    n = vt[-1]
    return (n if n[2] >= 0 else -n), c
