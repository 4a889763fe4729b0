"""A 2D model run on a smaller copy of the frame, its instances taken back to the frame's size.

    model = ScaledInput(Instance2DModel(), max_width=320)   # load_2d("instance2d") does it by default
    inst = model.predict(rgb_640x480, depth)                # run at 320x240; masks and boxes at 640x480

The 2D model costs about four times as much at 640x480 as at 320x240, and ours was trained at
320x240, where objects are the size it learned them at. A frame wider than ``max_width`` is
shrunk by the smallest whole factor ``k`` that brings it within (colour averaged over k x k
blocks, depth taken every k-th pixel so that no depth is made up across an edge), the model runs
on that, and its masks come back up by repeating each pixel k x k (the frame's last ``W % k``
columns and ``H % k`` rows, cut off before, stay outside every mask) and its boxes scaled by k.
Everything else (class list, thresholds, name) is the inner model's.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fusemap.types import Instances2D


def shrink_factor(width: int, max_width: int) -> int:
    """The smallest whole factor that brings ``width`` to at most ``max_width`` (1: as it is)."""
    return max(1, -(-int(width) // int(max_width))) if max_width else 1


def shrunk(rgb: np.ndarray, depth: np.ndarray | None, k: int):
    """(rgb, depth) shrunk by ``k``: colour the mean of k x k blocks, depth every k-th pixel."""
    H, W = rgb.shape[:2]
    h, w = H // k, W // k
    small = rgb[:h * k, :w * k].reshape(h, k, w, k, -1).mean(axis=(1, 3))
    small = np.rint(small).astype(rgb.dtype) if rgb.dtype == np.uint8 else small.astype(rgb.dtype)
    return small, (None if depth is None else np.ascontiguousarray(depth[:h * k:k, :w * k:k]))


def grown(inst: Instances2D, k: int, height: int, width: int) -> Instances2D:
    """``inst`` (found on a copy shrunk by ``k``) at the frame's ``height`` x ``width``."""
    n, h, w = inst.masks.shape
    masks = np.zeros((n, height, width), bool)
    masks[:, :h * k, :w * k] = inst.masks.repeat(k, axis=1).repeat(k, axis=2)
    return dataclasses.replace(inst, boxes=(np.asarray(inst.boxes, np.float32) * k).astype(np.float32), masks=masks)


class ScaledInput:
    """``model`` (any 2D model: ``predict(rgb, depth) -> Instances2D``) run at most
    ``max_width`` pixels wide (the module docstring)."""

    def __init__(self, model, max_width: int):
        if int(max_width) < 16:
            raise ValueError(f"max_width must be at least 16 pixels, got {max_width!r}")
        self.model, self.max_width = model, int(max_width)

    def __getattr__(self, name):
        return getattr(self.model, name)          # class_list, thresholds, name, path: the model's

    def predict(self, rgb, depth=None) -> Instances2D:
        rgb = np.asarray(rgb)
        H, W = rgb.shape[:2]
        k = shrink_factor(W, self.max_width)
        if k == 1:
            return self.model.predict(rgb, depth)
        small_rgb, small_depth = shrunk(rgb, None if depth is None else np.asarray(depth), k)
        return grown(self.model.predict(small_rgb, small_depth), k, H, W)
