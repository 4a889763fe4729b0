"""The keyframe policy (fusemap/perception/keyframes.py): which frames of a stream go to the
detectors, by how far the camera moved or turned, or how long it has been, since the last one."""

from __future__ import annotations

import numpy as np
import pytest

from fusemap.perception.fusion import FusionSettings
from fusemap.perception.keyframes import KeyframeGate


def pose(x=0.0, yaw_degrees=0.0) -> np.ndarray:
    a = np.radians(yaw_degrees)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[0, 3] = x
    return T


def admitted(gate: KeyframeGate, frames) -> list[int]:
    return [i for i, (T, stamp) in enumerate(frames) if gate.admit(T, stamp)]


def test_off_every_frame_is_a_keyframe():
    gate = KeyframeGate()
    assert not gate.active
    assert admitted(gate, [(pose(), 0.1 * i) for i in range(5)]) == [0, 1, 2, 3, 4]


def test_a_camera_moving_2_cm_a_frame_makes_a_keyframe_past_every_5_cm_from_the_last_one():
    gate = KeyframeGate(translation=0.05)
    frames = [(pose(x=0.02 * i), 0.1 * i) for i in range(11)]
    # from frame 0 (x 0): frame 3 (6 cm); from it: frame 6; then 9
    assert admitted(gate, frames) == [0, 3, 6, 9]


def test_turning_on_the_spot_makes_a_keyframe_past_the_rotation_limit_only():
    frames = [(pose(yaw_degrees=2.0 * i), 0.1 * i) for i in range(8)]
    assert admitted(KeyframeGate(rotation=5.0), frames) == [0, 3, 6]
    assert admitted(KeyframeGate(translation=0.05), frames) == [0]    # turning makes none with no rotation limit


def test_a_still_camera_makes_a_keyframe_every_interval_seconds_of_its_stamps():
    gate = KeyframeGate(translation=0.05, rotation=5.0, interval=1.0)
    frames = [(pose(), 0.25 * i) for i in range(10)]                # 0 .. 2.25 s
    assert admitted(gate, frames) == [0, 4, 8]


def test_limits_must_be_numbers_of_at_least_zero():
    for bad in (-0.1, float("nan"), float("inf"), "5"):
        with pytest.raises(ValueError, match="keyframe translation must be a number >= 0"):
            KeyframeGate(translation=bad)


def test_a_jobs_fusion_options_make_the_gate_and_refuse_what_is_out_of_range():
    s = FusionSettings.from_options({"keyframe_translation": 0.1, "keyframe_rotation": 10, "keyframe_interval": 2})
    assert s.keyframe_gate() == KeyframeGate(0.1, 10.0, 2.0)
    assert not FusionSettings().keyframe_gate().active and FusionSettings().max_lag == 0.0
    with pytest.raises(ValueError, match=r"fusion option 'keyframe_rotation' must be a number in \[0, 180\]"):
        FusionSettings.from_options({"keyframe_rotation": 190.0})
    with pytest.raises(ValueError, match=r"fusion option 'max_lag' must be a number in \[0, 60\]"):
        FusionSettings.from_options({"max_lag": -1.0})
