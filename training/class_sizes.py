"""The mapper's class-size prior: how large and how small each class gets in the train split.

    .venv/bin/python -m training.class_sizes --out fusemap/mapping/class_sizes.json

Reads the ground truth of the train split (variations 1-3, layout seeds 0-2, the layouts
VoteNet-lite is trained on; the segment classifier adds seeds 3-5); nothing is rendered, so it
takes about a second. Per class it writes

- ``largest``: the largest horizontal extent (max of x and y). No map box grows past a multiple
  of it (``MapperSettings.size_bound``), and the mapper merges side-by-side pieces of a large
  object only while the merged box stays within it: the pieces of a 5 m conference table join,
  two chairs side by side do not;
- ``smallest``: the smallest shorter horizontal side, longer horizontal side and height, and
  ``widest_short_side``: the largest shorter horizontal side. With ``MapperSettings.size_prior``
  a map box is at least that small along each axis and its shorter horizontal side no wider
  (a wine glass whose stem the depth missed, a laptop seen as its lid, a wall clock that the
  far views' depth noise made 20 cm thick);
- ``thickness``: the median of its objects' thinnest side (the shorter horizontal side or the
  height). A small class thinner than ``fusemap.types.classes.THIN`` takes its map geometry
  from the 2D branch, any other from the 3D branch (``GEOMETRY_FROM_3D``; a test checks the
  two agree)

(fusemap.mapping.evidence, fusemap.mapping.object_map).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from fusemap.sim.dataset import split_scenes
from fusemap.sim.world import World

SEEDS = (0, 1, 2)


def class_extents(split: str = "train", seeds=SEEDS) -> dict[str, np.ndarray]:
    """{class: (N, 3) its ground-truth objects' shorter horizontal side, longer one and height}, metres."""
    rows: dict[str, list] = {}
    for scene in split_scenes(split):
        for seed in seeds:
            for obj in World.build(scene, seed, "day").ground_truth()["objects"]:
                x, y, z = (float(v) for v in obj["extent"])
                rows.setdefault(obj["class"], []).append((min(x, y), max(x, y), z))
    return {c: np.array(r) for c, r in sorted(rows.items())}


def document(split: str = "train", seeds=SEEDS) -> dict:
    sizes = class_extents(split, seeds)
    return {"source": f"ground truth of the {split} split, layout seeds {', '.join(map(str, seeds))}, metres: "
                      "per class the largest horizontal extent (max of x and y); the smallest shorter "
                      "horizontal side, longer horizontal side and height; the widest shorter horizontal side; "
                      "the median thinnest side (shorter horizontal side or height)",
            "largest": {c: round(float(a[:, 1].max()), 3) for c, a in sizes.items()},
            "smallest": {c: [round(float(v), 3) for v in a.min(axis=0)] for c, a in sizes.items()},
            "widest_short_side": {c: round(float(a[:, 0].max()), 3) for c, a in sizes.items()},
            "thickness": {c: round(float(np.median(a[:, [0, 2]].min(axis=1))), 3) for c, a in sizes.items()}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="fusemap/mapping/class_sizes.json")
    args = ap.parse_args(argv)
    doc = document()
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {args.out}: {len(doc['largest'])} classes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
