"""A 2D model run on a shrunk copy of the frame (fusemap/models/scaled.py): what it is given, and
what comes back at the frame's size; the committed model through it on a real 640x480 frame."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from fusemap.models.registry import load_2d
from fusemap.models.scaled import ScaledInput, shrink_factor
from fusemap.sim.world import World
from fusemap.types import Instances2D


class Recording:
    """A 2D model that finds one instance, the block of pixels at rows 2-4, columns 1-3 of what it
    is given, and remembers what that was."""

    class_list = ("background", "chair")
    name = "recording"

    def predict(self, rgb, depth=None):
        self.rgb, self.depth = rgb, depth
        h, w = rgb.shape[:2]
        masks = np.zeros((1, h, w), bool)
        masks[0, 2:5, 1:4] = True
        return Instances2D(np.array([[1, 2, 4, 5]], np.float32), masks, np.array([[0.2, 0.8]], np.float32),
                           np.array([0.9], np.float32), self.class_list, self.name)


def test_the_factor_is_the_smallest_whole_one_within_the_width():
    assert [shrink_factor(w, 320) for w in (320, 321, 640, 641, 1280)] == [1, 2, 2, 3, 4]
    assert shrink_factor(640, 0) == 1


def test_a_wide_frame_is_shrunk_and_its_instances_come_back_at_its_size():
    inner = Recording()
    rgb = np.zeros((26, 42, 3), np.uint8)
    rgb[:2, :2] = (0, 100, 200)                           # 4 pixels of the first 3x3 block: its rounded mean
    depth = np.arange(26 * 42, dtype=np.float32).reshape(26, 42)
    out = ScaledInput(inner, max_width=16).predict(rgb, depth)      # factor 3: 42 -> 14, 26 -> 8
    assert inner.rgb.shape == (8, 14, 3) and inner.depth.shape == (8, 14)
    assert tuple(inner.rgb[0, 0]) == (0, 44, 89)                        # 4 of 9 pixels (0, 100, 200)
    assert inner.depth[1, 2] == depth[3, 6]                             # every 3rd pixel, none blended
    assert out.masks.shape == (1, 26, 42)
    expected = np.zeros((26, 42), bool)
    expected[6:15, 3:12] = True                                         # rows 2-4, columns 1-3, each x3
    assert np.array_equal(out.masks[0], expected)
    assert np.array_equal(out.boxes, [[3, 6, 12, 15]]) and out.class_list == inner.class_list
    assert ScaledInput(inner, max_width=16).name == "recording"         # the inner model's own


def test_a_frame_within_the_width_goes_through_as_it_is():
    inner = Recording()
    rgb = np.zeros((12, 16, 3), np.uint8)
    ScaledInput(inner, max_width=16).predict(rgb)
    assert inner.rgb is rgb
    with pytest.raises(ValueError, match="max_width must be at least 16 pixels"):
        ScaledInput(inner, max_width=4)


def test_our_model_at_320_wide_on_a_640x480_frame_finds_what_it_finds_on_the_same_view_at_320x240():
    world = World.build("office:1", 0, "day")
    hi = list(world.frames(2, 640, 480))[1]
    lo = list(world.frames(2, 320, 240))[1]
    model = load_2d(max_width=320)
    assert isinstance(model, ScaledInput)
    a, b = model.predict(hi.rgb, hi.depth), load_2d().predict(lo.rgb, lo.depth)
    assert a.masks.shape[1:] == (480, 640) and len(a) >= 3
    assert abs(len(a) - len(b)) <= max(1, len(b) // 4), (len(a), len(b))
    common = sum((Counter(a.labels.tolist()) & Counter(b.labels.tolist())).values())
    assert common >= 0.6 * max(len(a), len(b)), (a.labels, b.labels)
