"""Writing a world's passive trajectory as a recorded sequence (see docs/sequence-format.md)."""

from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import numpy as np

from fusemap.types.classes import CLASS_LIST
from fusemap.runtime.progress import Progress
from fusemap.sequence import SequenceWriter
from fusemap.sim.world import DEFAULT_SIZE, World


class GenerationCancelled(Exception):
    """``generate_sequence`` stopped because its ``cancel`` callback said so."""


def generate_sequence(scene: str, out_dir, seed: int = 0, n_frames: int | None = None,
                      size: tuple[int, int] = DEFAULT_SIZE, time_of_day: str | None = None,
                      overwrite: bool = False, progress: bool = True,
                      cancel: Callable[[], bool] | None = None, sensor: str = "render",
                      clutter: bool = False) -> Path:
    """Render ``scene``'s trajectory into a sequence folder with its ground truth; returns the path.

    The sequence is whole or it is nothing: ``sequence.json`` is written only after the last
    frame, so a generation that fails, or that ``cancel`` stops, leaves a folder that does not
    open as a sequence (and is overwritten by the next generation with ``overwrite``).
    ``cancel`` is asked before each frame is rendered; when it returns True the frames already
    being written are finished and :class:`GenerationCancelled` is raised, so a cancel takes
    about one frame's rendering time. ``sensor`` is the images' look (fusemap.sim.sensor), ``clutter``
    adds background clutter (fusemap.sim.clutter).
    """
    stop = cancel or (lambda: False)
    world = World.build(scene, seed, time_of_day, sensor, clutter)
    width, height = size
    n = world.default_frame_count() if n_frames is None else int(n_frames)
    if n < 1:
        raise ValueError(f"frame count must be at least 1, got {n}")
    K = world.intrinsics(width, height)
    visible = np.zeros(max(world.instance_classes, default=0) + 1, np.int64)
    writer = SequenceWriter(out_dir, K, width, height, CLASS_LIST, name=world.name.replace(":", "_"),
                            instances=world.instance_classes, overwrite=overwrite)
    bar = Progress(f"generate {world.name}", n, enabled=progress)
    try:
        writer.write_ground_truth(world.ground_truth())
        # encoding and writing the images of frame i overlaps rendering frame i + 1
        with ThreadPoolExecutor(max_workers=1) as io:
            pending: deque = deque()
            frames = world.frames(n, width, height)
            while not stop():
                frame = next(frames, None)
                if frame is None:
                    break
                pending.append(io.submit(writer.write, frame))
                visible += np.bincount(frame.instance.ravel(), minlength=len(visible))[: len(visible)]
                while len(pending) > 2 or (pending and pending[0].done()):
                    pending.popleft().result()
                    bar.update()
            while pending:
                pending.popleft().result()
                bar.update()
        if len(writer) < n:
            raise GenerationCancelled(f"generating {world.name} was cancelled after {len(writer)} of {n} frames")
        writer.close(metadata={
            "generator": "fusemap.sim", "scene": world.name, "environment": world.scene.environment,
            "variation": world.scene.variation, "seed": world.seed, "time_of_day": world.time_of_day, "sensor": world.sensor, "clutter": world.clutter,
            "room": {"width": world.room.width, "depth": world.room.depth, "height": world.room.height},
            "hard_cases": world.hard_cases(),
            "visible_pixels": {str(i): int(visible[i]) for i in world.instance_classes},
        })
    except BaseException:
        writer.abort()
        raise
    finally:
        bar.close()
    return Path(out_dir)
