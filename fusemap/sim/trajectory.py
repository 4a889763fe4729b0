"""The passive camera trajectory (RVSU difficulty 1): a robot-height camera driven once around
the room on a loop kept free of furniture, turning its head so that objects in the middle and
along the walls are each seen from several sides."""

from __future__ import annotations

import numpy as np

from fusemap.sim.layout import superellipse

CAMERA_HEIGHT = (1.0, 1.25)      # metres, a mobile robot's head camera
STEP = 0.12                      # metres driven between frames at the default frame count


def look_pose(position, yaw: float, pitch: float) -> np.ndarray:
    """T_map_cam of an OpenCV camera at ``position`` looking along ``yaw`` (about map z, 0 = +x)
    and ``pitch`` (radians, negative looks down), with no roll."""
    cp, sp, cy, sy = np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    z = np.array([cp * cy, cp * sy, sp])        # optical axis
    x = np.array([sy, -cy, 0.0])                # image right
    y = np.cross(z, x)                          # image down
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = position
    return T


def loop_length(radii) -> float:
    p = superellipse(radii[0], radii[1], 400)
    return float(np.linalg.norm(np.diff(np.vstack([p, p[:1]]), axis=0), axis=1).sum())


def default_frame_count(radii) -> int:
    return int(np.clip(round(loop_length(radii) / STEP), 60, 300))


def passive_trajectory(radii, n_frames: int, rng: np.random.Generator, speed: float = 0.25):
    """Poses (n, 4, 4) and timestamps (n,) of one loop; start point, direction, camera height
    and head sweep phase are drawn from ``rng`` (the variation's start pose)."""
    if n_frames < 1:
        raise ValueError(f"frame count must be at least 1, got {n_frames}")
    path = superellipse(radii[0], radii[1], max(n_frames, 2))
    start = int(rng.integers(0, len(path)))
    direction = 1 if rng.random() < 0.5 else -1
    path = np.roll(path, -start, axis=0)[::direction]
    if direction < 0:
        path = np.roll(path, 1, axis=0)
    height = float(rng.uniform(*CAMERA_HEIGHT))
    sweep_phase = float(rng.uniform(0, 2 * np.pi))
    sweeps = 3 + int(rng.integers(0, 2))
    poses, stamps = [], []
    travelled = 0.0
    for i in range(n_frames):
        p = path[i]
        s = i / max(n_frames, 1)
        inward = np.arctan2(-p[1], -p[0])
        yaw = inward + np.radians(115.0) * np.sin(2 * np.pi * sweeps * s + sweep_phase)
        pitch = np.radians(-14.0 + 6.0 * np.sin(2 * np.pi * 2 * s + sweep_phase))
        if i:
            travelled += float(np.linalg.norm(path[i] - path[i - 1]))
        poses.append(look_pose([p[0], p[1], height], yaw, pitch))
        stamps.append(travelled / speed + 0.2 * i)
    return np.stack(poses), np.asarray(stamps)
