"""Depth units: the one place depth is converted between metres and integer units, and the
depth sensor's noise model (:func:`depth_sigma`) the renderer, depth segmentation and the map use;
and image sizes as users write them (:func:`parse_size`, ``320x240``).

In memory depth is float32 metres with 0 for no return (a :class:`fusemap.types.Frame`'s
``depth``). On the wire it is uint16 millimetres; on disk uint16 units of 1/``scale`` metre
(millimetres for FuseMap's own sequences and ScanNet, 1/5000 m for TUM RGB-D). 0 means no
return in every form.
"""

from __future__ import annotations

import numpy as np

MM_PER_M = 1000.0
MAX_UNITS = 65535
MIN_IMAGE_SIDE = 16                 # pixels: the smallest image side anything here takes
# the axial noise of a structured-light depth sensor (Kinect class; Nguyen, Izadi and Lovell
# 2012): sigma(z) = a + b (z - c)^2 metres at z-depth z metres, as (a, b, c)
DEPTH_NOISE = (0.0012, 0.0019, 0.4)


def depth_sigma(z, a: float = DEPTH_NOISE[0], b: float = DEPTH_NOISE[1], c: float = DEPTH_NOISE[2]):
    """The standard deviation (metres) of a depth measured at z-depth ``z`` (metres, array or
    scalar, dtype kept): ``a + b (z - c)^2`` (:data:`DEPTH_NOISE`)."""
    return a + b * (np.asarray(z) - c) ** 2


def depth_to_units(depth_m, scale: float = MM_PER_M) -> np.ndarray:
    """float metres -> uint16 units of 1/``scale`` m (rounded); no return (0, NaN, inf) and
    depths beyond the uint16 range -> 0. Negative depths are an error upstream: ValueError."""
    d = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(d)
    if np.any(d[valid] < 0):
        raise ValueError("depth has negative values")
    units = np.zeros(d.shape, dtype=np.float64)
    np.rint(d * scale, out=units, where=valid)
    units[units > MAX_UNITS] = 0
    return units.astype(np.uint16)


def depth_to_m(units, scale: float = MM_PER_M) -> np.ndarray:
    """uint16 depth units -> float32 metres (0 stays 0, no return)."""
    return (np.asarray(units, dtype=np.float32) / np.float32(scale)).astype(np.float32, copy=False)


def depth_metres(depth) -> np.ndarray:
    """Depth given as uint16 millimetres or float metres -> a float32 metres copy, no-returns 0.

    For inputs that accept both (the models): NaN, infinite and negative values become 0; any
    other dtype raises ValueError.
    """
    d = np.asarray(depth)
    if d.dtype == np.uint16:
        return depth_to_m(d)
    if d.dtype.kind != "f":
        raise ValueError(f"depth must be float metres or uint16 millimetres, got dtype {d.dtype}")
    d = d.astype(np.float32, copy=True)
    d[~np.isfinite(d) | (d < 0)] = 0.0
    return d


def parse_size(text) -> tuple[int, int]:
    """``"320x240"`` -> (320, 240): an image size as WIDTHxHEIGHT, each side at least
    :data:`MIN_IMAGE_SIDE`; ValueError naming the value."""
    w, sep, h = str(text).lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit() or int(w) < MIN_IMAGE_SIDE or int(h) < MIN_IMAGE_SIDE:
        raise ValueError(f"image size must be WIDTHxHEIGHT with both at least {MIN_IMAGE_SIDE}, as in 320x240; "
                         f"got {text!r}")
    return int(w), int(h)
