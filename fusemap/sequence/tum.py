"""TUM RGB-D benchmark sequences (``rgbd_dataset_freiburg1_xyz`` and friends).

Layout read::

    <sequence>/
      rgb.txt           "timestamp filename" per line ('#' comments), e.g. rgb/1305031102.175304.png
      depth.txt         the same for 16-bit depth PNGs, 5000 units per metre, 0 = no return
      groundtruth.txt   "timestamp tx ty tz qx qy qz qw" per line: pose of the colour camera's
                        optical centre in the motion-capture world (camera to world)
      [ground_truth.json]  optional BenchBot ground truth, if you made one

Association follows TUM's ``associate.py``: every (rgb, depth) pair whose timestamps differ by
less than ``max_difference`` (0.02 s) is a candidate, candidates are taken greedily closest
first, and each stamp is used at most once; the associated pairs are then matched to
ground-truth poses the same way, by the rgb stamp. Frames without a depth image or a pose
within the tolerance are dropped (counted in ``dropped``). Frames are in rgb-stamp order;
``seq`` is the position and ``stamp`` the rgb timestamp.

Without groundtruth.txt the folder is refused, unless ``poses_required`` is False (the source
service's ``options.poses: "odometry"``, which estimates the poses): then every associated pair
is a frame, its ``T_map_cam`` the identity, and ``metadata["poses"]`` is ``"none"``.

Intrinsics: ``intrinsics=K`` (3x3) wins; else ``camera=`` names one of :data:`TUM_CAMERAS`;
else the camera is read off the folder name (``freiburg1``/``fr1``, ``freiburg2``/``fr2``,
``freiburg3``/``fr3``); else opening fails and asks for one. TUM's calibrated values are used
without their lens distortion (freiburg3 images are already undistorted; freiburg1/2 are not
and carry a small error at the image border).

Poses are taken as given. TUM's world is the motion-capture frame, which is not gravity
aligned in general, so "z up" holds in FuseMap's map frame only where the recording's world
happens to have it; geometry is right either way, but height-based reasoning may not be.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from fusemap.types.classes import CLASS_LIST
from fusemap.types.frame import Frame
from fusemap.ops.geometry import GeometryError, check_intrinsics, check_pose, intrinsics
from fusemap.sequence.base import Sequence, as_within, member_path, require_files
from fusemap.sequence.errors import SequenceError, strerror
from fusemap.types.units import depth_to_m
from fusemap.sequence.images import read_gray16, read_rgb

DEPTH_SCALE = 5000.0
MAX_DIFFERENCE = 0.02

# TUM's calibrated colour-camera intrinsics (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/
# file_formats), plus the ROS default used for unregistered images.
TUM_CAMERAS: dict[str, np.ndarray] = {
    "freiburg1": intrinsics(517.3, 516.5, 318.6, 255.3),
    "freiburg2": intrinsics(520.9, 521.0, 325.1, 249.7),
    "freiburg3": intrinsics(535.4, 539.2, 320.1, 247.6),
    "ros_default": intrinsics(525.0, 525.0, 319.5, 239.5),
}
_CAMERA_IN_NAME = re.compile(r"(?:freiburg|fr)([123])(?![0-9])", re.IGNORECASE)


def looks_like_tum(path: Path) -> bool:
    """Has TUM's list files (any one: the reader then says which others are missing)."""
    return any((Path(path) / f).is_file() for f in ("rgb.txt", "depth.txt", "groundtruth.txt"))


def camera_from_name(name: str) -> str | None:
    """``"freiburg1"``..``"freiburg3"`` from a folder name such as rgbd_dataset_freiburg2_desk."""
    m = _CAMERA_IN_NAME.search(name)
    return f"freiburg{m.group(1)}" if m else None


def read_list(path: Path, columns: int) -> list[tuple[float, list[str], int]]:
    """A TUM list file: (timestamp, remaining columns, line number) per non-comment line."""
    if not path.is_file():
        raise SequenceError(path, "file is missing")
    try:
        lines = path.read_text(encoding="utf-8").split("\n")
    except OSError as e:
        raise SequenceError(path, f"cannot read: {strerror(e)}") from None
    except UnicodeDecodeError as e:
        raise SequenceError(path, f"not UTF-8 text: {e.reason} at byte {e.start}") from None
    out = []
    for line, text in enumerate(lines, start=1):
        text = text.strip()
        if not text or text.startswith("#"):
            continue
        words = text.replace(",", " ").split()
        if len(words) != columns:
            raise SequenceError(path, f"expected {columns} columns, got {len(words)}",
                                line=line)
        try:
            stamp = float(words[0])
        except ValueError:
            raise SequenceError(path, f"bad timestamp {words[0]!r}", line=line) from None
        out.append((stamp, words[1:], line))
    return out


def associate(first: np.ndarray, second: np.ndarray, offset: float = 0.0,
              max_difference: float = MAX_DIFFERENCE) -> list[tuple[int, int]]:
    """TUM ``associate.py`` on two stamp arrays: (i, j) index pairs, sorted by ``first[i]``.

    Candidates are pairs with ``|first[i] - (second[j] + offset)| < max_difference``; they are
    accepted closest first, each index at most once.
    """
    a = np.asarray(first, dtype=np.float64)
    b = np.asarray(second, dtype=np.float64) + offset
    order = np.argsort(b, kind="stable")
    bs = b[order]
    lo = np.searchsorted(bs, a - max_difference, side="left")
    hi = np.searchsorted(bs, a + max_difference, side="right")
    candidates = []
    for i in range(len(a)):
        for k in range(lo[i], hi[i]):
            d = abs(a[i] - bs[k])
            if d < max_difference:
                candidates.append((d, i, int(order[k])))
    candidates.sort()
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in candidates:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    pairs.sort(key=lambda p: (a[p[0]], p[0]))
    return pairs


def quaternion_pose(t, q, where: Path, line: int | None = None) -> np.ndarray:
    """4x4 pose from a translation and a quaternion (qx, qy, qz, qw), normalised."""
    x, y, z, w = (float(v) for v in q)
    n = np.sqrt(x * x + y * y + z * z + w * w)
    if not np.isfinite(n) or n < 1e-6:
        raise SequenceError(where, "quaternion is zero or not finite", line=line)
    x, y, z, w = x / n, y / n, z / n, w / n
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = [float(v) for v in t]
    try:
        return check_pose(T)
    except GeometryError as e:
        raise SequenceError(where, str(e), line=line) from None


class TumSequence(Sequence):
    """A TUM RGB-D sequence folder (see the module docstring). ``within`` (a folder) refuses a
    sequence any of whose files resolves outside it (symbolic links followed), before reading
    that file."""

    layout = "tum"

    def __init__(self, path: str | Path, intrinsics=None, camera: str | None = None,
                 max_difference: float = MAX_DIFFERENCE, depth_scale: float = DEPTH_SCALE,
                 name: str | None = None, class_list=CLASS_LIST, poses_required: bool = True, within=None):
        root = Path(path)
        self.within = guard = as_within(within)
        guard.folder(root, "sequence folder")
        folder = root.resolve().name
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise ValueError("depth_scale must be positive")
        K, self.camera = self._choose_intrinsics(root, folder, intrinsics, camera)
        rgb = read_list(guard.check(root / "rgb.txt", "rgb.txt"), 2)
        depth = read_list(guard.check(root / "depth.txt", "depth.txt"), 2)
        gt_path = guard.check(root / "groundtruth.txt", "groundtruth.txt")
        posed = gt_path.is_file()
        if not posed and poses_required:
            raise SequenceError(gt_path, 'file is missing: the poses come from it (options.poses: "odometry" '
                                         'estimates them)')
        gt = read_list(gt_path, 8) if posed else None
        for what, items in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", gt)):
            if items is not None and not items:
                raise SequenceError(root / what, "lists nothing")
        pairs = associate([r[0] for r in rgb], [d[0] for d in depth], 0.0, max_difference)
        if posed:
            with_pose = associate([rgb[i][0] for i, _ in pairs], [g[0] for g in gt], 0.0,
                                  max_difference)
        else:                                          # no poses: identity, for odometry to replace
            with_pose = [(k, None) for k in range(len(pairs))]
        if not with_pose:
            raise SequenceError(root, f"no rgb frame has both a depth image and a ground-truth "
                                      f"pose within {max_difference} s" if posed else
                                      f"no rgb frame has a depth image within {max_difference} s")
        self.dropped = len(rgb) - len(with_pose)
        self._stamps, self._rgb, self._depth, poses = [], [], [], []
        for k, g in with_pose:
            i, j = pairs[k]
            self._stamps.append(rgb[i][0])
            self._rgb.append(member_path(root, rgb[i][1][0], root / "rgb.txt", rgb[i][2], "rgb"))
            self._depth.append(member_path(root, depth[j][1][0], root / "depth.txt", depth[j][2],
                                           "depth"))
            if g is None:
                poses.append(np.eye(4))
                continue
            _, values, line = gt[g]
            try:
                t, q = [float(v) for v in values[:3]], [float(v) for v in values[3:]]
            except ValueError:
                raise SequenceError(gt_path, "pose has non-numbers", line=line) from None
            poses.append(quaternion_pose(t, q, gt_path, line))
        self._T = np.asarray(poses)
        guard.check_all(self._rgb, "rgb image")
        guard.check_all(self._depth, "depth image")
        require_files(self._rgb, "rgb image")
        require_files(self._depth, "depth image")
        self.depth_scale = float(depth_scale)
        first = read_gray16(self._depth[0], "depth")
        metadata = {"source": "tum", "camera": self.camera, "dropped": self.dropped}
        if not posed:
            metadata["poses"] = "none"
        super().__init__(root, name or folder, first.shape[1], first.shape[0], K, class_list, metadata)

    @staticmethod
    def _choose_intrinsics(root: Path, folder: str, K, camera: str | None):
        if K is not None:
            try:
                return check_intrinsics(K), "given"
            except GeometryError as e:
                raise SequenceError(root, f"bad intrinsics: {e}") from None
        camera = camera or camera_from_name(folder)
        if camera is None:
            raise SequenceError(root, "cannot tell the TUM camera from the folder name (no "
                                      "freiburg1/2/3 or fr1/2/3 in it): pass camera= or "
                                      "intrinsics=")
        if camera not in TUM_CAMERAS:
            raise SequenceError(root, f"unknown TUM camera {camera!r}; one of "
                                      f"{sorted(TUM_CAMERAS)}")
        return TUM_CAMERAS[camera].copy(), camera

    def __len__(self) -> int:
        return len(self._rgb)

    @property
    def stamps(self) -> np.ndarray:
        return np.asarray(self._stamps)

    def _read_frame(self, i: int) -> Frame:
        rgb = read_rgb(self.within.check_now(self._rgb[i], "rgb image"))
        raw = read_gray16(self.within.check_now(self._depth[i], "depth image"), "depth")
        for p, shape in ((self._rgb[i], rgb.shape), (self._depth[i], raw.shape)):
            if shape[:2] != (self.height, self.width):
                raise SequenceError(p, f"image is {shape[1]}x{shape[0]}, the sequence's first "
                                       f"depth image is {self.width}x{self.height}")
        return Frame(seq=i, stamp=self._stamps[i], rgb=rgb,
                     depth=depth_to_m(raw, self.depth_scale), K=np.array(self.K),
                     T_map_cam=self._T[i].copy())
