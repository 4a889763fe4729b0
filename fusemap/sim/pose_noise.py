"""RVSU's noisy-pose setting: the poses a robot's odometry would report, drifting.

The rendered frames stay true; only the reported ``T_map_cam`` drifts. The model (a random walk
on the frame-to-frame motion, in the camera frame, as a robot's odometry integrates its steps):

    D_i  = T_{i-1}^-1 T_i                                  the true motion of step i
    D'_i = D_i · Exp(w_i, v_i)                              the motion the odometry reports
    w_i ~ N(0, ROT_VAR_PER_RAD · angle(D_i) · I_3)          radians
    v_i ~ N(0, TRANS_VAR_PER_M · |t(D_i)| · I_3)            metres
    T'_0 = T_0,  T'_i = T'_{i-1} · D'_i                      the reported poses

Each step's noise *variance* grows linearly with that step's motion (the standard odometry
error model), so the drift does not depend on the frame rate: a motion cut into more steps
drifts as much. After driving L metres and turning Θ radians the error of each axis has a
standard deviation of about sqrt(TRANS_VAR_PER_M · L) metres (plus the lever arm of the heading
error) and sqrt(ROT_VAR_PER_RAD · Θ) radians: with the defaults 0.03 m per axis after 1 m,
0.077 m after 6 m (a small room's loop), and 0.57° per axis after a full turn (2π), 3.2° after
the loop's head sweeps (about 32 rad). The start is exact (T'_0 = T_0). The draws come from
``scene_rng(scene, seed, "pose_noise")``: the same scene, seed and frame count give the same
poses, bit for bit.
"""

from __future__ import annotations

import numpy as np

POSE_NOISE = ("none", "odometry")
TRANS_VAR_PER_M = 1e-3       # m^2 of noise variance per axis per metre driven
ROT_VAR_PER_RAD = 1e-4       # rad^2 of noise variance per axis per radian turned


def exp_se3(w, v) -> np.ndarray:
    """The rigid transform (4, 4) of rotation vector ``w`` (Rodrigues) and translation ``v``.
    (The translation is taken as is, not through SE(3)'s left Jacobian: the noise is small.)"""
    w = np.asarray(w, np.float64)
    theta = float(np.linalg.norm(w))
    Kx = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-12:
        R = np.eye(3) + Kx
    else:
        Kx /= theta
        R = np.eye(3) + np.sin(theta) * Kx + (1.0 - np.cos(theta)) * (Kx @ Kx)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, v
    return T


def drift_poses(poses, rng: np.random.Generator, trans_var_per_m: float = TRANS_VAR_PER_M,
                rot_var_per_rad: float = ROT_VAR_PER_RAD) -> np.ndarray:
    """The reported poses (n, 4, 4) of true poses ``poses`` (n, 4, 4) under the model above."""
    poses = np.asarray(poses, np.float64)
    n = len(poses)
    out = poses.copy()
    if n < 2:
        return out
    steps = np.einsum("nij,njk->nik", np.linalg.inv(poses[:-1]), poses[1:])       # D_i, (n-1, 4, 4)
    angles = np.arccos(np.clip((np.trace(steps[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    dists = np.linalg.norm(steps[:, :3, 3], axis=1)
    draws = rng.standard_normal((n - 1, 6))        # drawn at once: the same poses however they are used
    w = draws[:, :3] * np.sqrt(rot_var_per_rad * angles)[:, None]
    v = draws[:, 3:] * np.sqrt(trans_var_per_m * dists)[:, None]
    for i in range(1, n):
        out[i] = out[i - 1] @ steps[i - 1] @ exp_se3(w[i - 1], v[i - 1])
    return out


def drift_report(true_poses, reported) -> dict:
    """How far ``reported`` drifted from ``true_poses``: the last and the largest position error
    (metres) and heading error (degrees)."""
    true_poses, reported = np.asarray(true_poses), np.asarray(reported)
    pos = np.linalg.norm(reported[:, :3, 3] - true_poses[:, :3, 3], axis=1)
    rel = np.einsum("nji,njk->nik", true_poses[:, :3, :3], reported[:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)))
    return {"final_m": float(pos[-1]), "max_m": float(pos.max()), "final_deg": float(ang[-1]), "max_deg": float(ang.max())}

