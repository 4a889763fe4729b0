"""Frames of the synthetic world by split, for training and evaluating models.

Splits follow RVSU practice per environment: variations 1-3 train, 4 validates, 5 tests. The
test split is never used for tuning. Training may draw several layout seeds per scene for more
variety; validation and test use seed 0, the scenes as `fusemap sim generate` writes them.
Frames are taken evenly along each scene's default trajectory, by day and by night.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from fusemap.types.frame import Frame
from fusemap.sim.scenes import all_scenes
from fusemap.sim.world import TIMES_OF_DAY, World


@dataclass
class SampledFrame:
    scene: str
    seed: int
    time_of_day: str
    index: int                 # index along the trajectory
    frame: Frame
    world: World


def split_scenes(split: str) -> list[str]:
    if split not in ("train", "val", "test"):
        raise ValueError(f"split must be train, val or test, got {split!r}")
    return all_scenes(split)


def sample_frames(split: str, frames_per_scene: int, size: tuple[int, int] = (320, 240),
                  times=TIMES_OF_DAY, seeds=(0,), environments=None, sensor: str = "render",
                  clutter: bool = False) -> Iterator[SampledFrame]:
    """Render ``frames_per_scene`` frames of every scene of ``split`` for each time and seed
    (through the ``sensor`` look, with ``clutter``: fusemap.sim.sensor, fusemap.sim.clutter)."""
    width, height = size
    for scene in split_scenes(split):
        if environments is not None and scene.split(":")[0] not in environments:
            continue
        for seed in seeds:
            for time_of_day in times:
                world = World.build(scene, seed, time_of_day, sensor, clutter)
                poses, stamps = world.trajectory()
                picks = np.linspace(0, len(poses) - 1, frames_per_scene + 1)[:-1].round().astype(int)
                picks = (picks + len(poses) // (2 * frames_per_scene)) % len(poses)
                K = world.intrinsics(width, height)
                for i in picks:
                    out = world.render(poses[i], width, height, int(i))
                    frame = Frame(int(i), float(stamps[i]), out.rgb, out.depth, K, poses[i], out.instance, out.semantic)
                    yield SampledFrame(scene, seed, time_of_day, int(i), frame, world)
