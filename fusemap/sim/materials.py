"""Surface materials of the synthetic world: a base colour, a second colour and a pattern.

Patterns are evaluated by the renderer on the map-frame hit point, so a texture stays put on a
static object from frame to frame. Every instance draws its own colours and pattern scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PATTERNS = ("plain", "stripes", "checker", "noise", "grain")


@dataclass(frozen=True)
class Material:
    color: tuple[float, float, float]
    color2: tuple[float, float, float]
    pattern: str = "plain"
    scale: float = 0.05          # pattern period in metres
    axis: int = 0                # map axis the stripes / grain run across
    emissive: float = 0.0        # self-lit share (screens, lamps)

    def __post_init__(self):
        if self.pattern not in PATTERNS:
            raise ValueError(f"unknown pattern {self.pattern!r}; choose from {PATTERNS}")


def jitter(rng: np.random.Generator, rgb, amount: float = 0.06) -> tuple[float, float, float]:
    c = np.clip(np.asarray(rgb, dtype=np.float64) + rng.normal(0.0, amount, 3), 0.02, 0.98)
    return tuple(float(x) for x in c)


def make(rng: np.random.Generator, rgb, pattern: str = "plain", contrast: float = 0.15,
         scale: tuple[float, float] = (0.02, 0.08), amount: float = 0.06,
         emissive: float = 0.0) -> Material:
    """A material near ``rgb`` with a per-instance colour, second colour and pattern scale."""
    c = jitter(rng, rgb, amount)
    c2 = tuple(float(x) for x in np.clip(np.asarray(c) * (1.0 - contrast) + rng.normal(0, 0.02, 3), 0.0, 1.0))
    return Material(c, c2, pattern, float(rng.uniform(*scale)), int(rng.integers(0, 3)), emissive)


def pick(rng: np.random.Generator, palette) -> tuple[float, float, float]:
    return palette[int(rng.integers(0, len(palette)))]


WOOD = [(0.55, 0.38, 0.22), (0.68, 0.5, 0.32), (0.4, 0.26, 0.15), (0.78, 0.64, 0.45)]
FABRIC = [(0.3, 0.35, 0.45), (0.55, 0.2, 0.2), (0.35, 0.45, 0.3), (0.6, 0.58, 0.52), (0.2, 0.2, 0.22)]
METAL = [(0.7, 0.7, 0.72), (0.5, 0.5, 0.52), (0.85, 0.85, 0.86)]
PLASTIC = [(0.12, 0.12, 0.13), (0.9, 0.9, 0.9), (0.25, 0.3, 0.4), (0.6, 0.1, 0.1)]
CERAMIC = [(0.92, 0.92, 0.9), (0.85, 0.8, 0.7), (0.3, 0.45, 0.6), (0.7, 0.3, 0.25)]
WALL = [(0.86, 0.84, 0.8), (0.78, 0.82, 0.8), (0.9, 0.86, 0.76), (0.75, 0.76, 0.82)]
FLOOR = [(0.5, 0.36, 0.24), (0.62, 0.6, 0.56), (0.35, 0.33, 0.32), (0.7, 0.56, 0.4)]
