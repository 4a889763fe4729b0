"""One RGB-D frame with its camera: what the world renders, sequences hold and services carry."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusemap.types.checks import check_intrinsics, check_pose
from fusemap.types.units import depth_to_units


@dataclass(frozen=True)
class Camera:
    """A pinhole camera at a pose: intrinsics ``K`` (3, 3) and ``T_map_cam`` (4, 4), the rigid
    transform from the camera frame (OpenCV: x right, y down, z forward) to the map frame (z up),
    metres. Construction checks both (GeometryError, a ValueError, naming the bad one)."""

    K: np.ndarray
    T_map_cam: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", check_intrinsics(self.K))
        object.__setattr__(self, "T_map_cam", check_pose(self.T_map_cam))

    @property
    def position(self) -> np.ndarray:
        """The camera centre in the map frame."""
        return self.T_map_cam[:3, 3]


@dataclass
class Frame:
    """An RGB-D frame.

    ``rgb`` (H, W, 3) uint8; ``depth`` (H, W) float32 metres with 0 for no return (the frame
    owns its units: :meth:`depth_mm` gives the wire's uint16 millimetres); ``K`` and
    ``T_map_cam`` its camera (:attr:`camera` checks them). ``instance`` (uint16, 0 = no object)
    and ``semantic`` (uint8 class index into the sequence's class list, background elsewhere)
    are present where the source knows them (the synthetic world, annotated recordings).
    """

    seq: int
    stamp: float
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_map_cam: np.ndarray
    instance: np.ndarray | None = None
    semantic: np.ndarray | None = None

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    @property
    def camera(self) -> Camera:
        return Camera(self.K, self.T_map_cam)

    def depth_mm(self) -> np.ndarray:
        """Depth as uint16 millimetres (the wire format)."""
        return depth_to_units(self.depth)

    def view(self, step: int = 4) -> "DepthView":
        """The frame's depth subsampled by ``step`` with its camera: what the map needs to tell
        which of its objects this frame could see."""
        return DepthView.subsample(self.depth, self.K, self.T_map_cam, step)


@dataclass(frozen=True)
class DepthView:
    """A (subsampled) depth image, float32 metres (0 = no return), with the camera that took it.
    The map uses it to count an object as missed when the frame saw where it is and did not
    detect it (fusemap.mapping)."""

    depth: np.ndarray
    camera: Camera

    @staticmethod
    def subsample(depth, K, T_map_cam, step: int = 4) -> "DepthView":
        """Every ``step``-th pixel of ``depth`` (metres) with the intrinsics scaled to match."""
        step = max(int(step), 1)
        K = np.array(check_intrinsics(K), np.float64)
        first = step // 2                                     # kept pixel j is pixel first + step * j
        K[:2, 2] = (K[:2, 2] - first) / step
        K[:2, :2] /= step
        d = np.ascontiguousarray(np.asarray(depth, np.float32)[first::step, first::step])
        return DepthView(d, Camera(K, T_map_cam))
