"""Which frames go to the detectors: the keyframe policy of a job.

    gate = KeyframeGate(translation=0.05, rotation=5.0, interval=1.0)
    if gate.admit(frame.T_map_cam, frame.stamp):
        ...                                   # detect, fuse and map it
    else:
        ...                                   # skipped: the map has seen this view already

A frame brings the map something new when the camera has moved or turned since the last frame
mapped: it is a **keyframe** when it is the first, when its camera is more than ``translation``
metres from the last keyframe's or turned more than ``rotation`` degrees from it, or when its
stamp is ``interval`` seconds or more after the last keyframe's (a scene that changes in front
of a still camera is still seen now and then). A limit of 0 makes no keyframe of its kind;
with ``translation`` and ``rotation`` both 0 every frame is a keyframe (the policy is off, as it is
for recorded jobs by default). One gate per stream of frames (the fusion service keeps one per
job, :class:`fusemap.pipeline.Pipeline` one per run); it holds only the last keyframe's pose
and stamp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass
class KeyframeGate:
    """The keyframe policy of one stream of frames (the module docstring). ``translation``
    metres, ``rotation`` degrees, ``interval`` seconds; 0 turns each off."""

    translation: float = 0.0
    rotation: float = 0.0
    interval: float = 0.0

    def __post_init__(self):
        for name in ("translation", "rotation", "interval"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"keyframe {name} must be a number >= 0, got {v!r}")
        self._pose: np.ndarray | None = None
        self._stamp = 0.0

    @property
    def active(self) -> bool:
        """Whether the gate skips anything: a translation or a rotation limit is set."""
        return self.translation > 0 or self.rotation > 0

    def admit(self, T_map_cam, stamp: float) -> bool:
        """Whether the frame (its camera pose (4, 4) and stamp, seconds) is a keyframe; a
        keyframe becomes the one the next frames are measured from."""
        T = np.asarray(T_map_cam, np.float64)
        if self.active and self._pose is not None and not self._new(T, float(stamp)):
            return False
        self._pose, self._stamp = T.copy(), float(stamp)
        return True

    def _new(self, T: np.ndarray, stamp: float) -> bool:
        if self.interval > 0 and stamp - self._stamp >= self.interval:
            return True
        last = self._pose
        if self.translation > 0 and float(np.linalg.norm(T[:3, 3] - last[:3, 3])) > self.translation:
            return True
        if self.rotation > 0:
            cos = (float(np.trace(last[:3, :3].T @ T[:3, :3])) - 1.0) / 2.0
            if math.degrees(math.acos(min(1.0, max(-1.0, cos)))) > self.rotation:
                return True
        return False
