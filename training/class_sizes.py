"""The mapper's class-size prior: the largest horizontal extent of each class in the train split.

    .venv/bin/python -m training.class_sizes --out fusemap/mapping/class_sizes.json

Reads the ground truth of the train split (variations 1-3, layout seeds 0-2, the layouts
VoteNet-lite is trained on; the segment classifier adds seeds 3-5); nothing is rendered, so it
takes about a second. No map box grows past a multiple of its class's largest size here (``MapperSettings.size_bound``), and the
mapper merges side-by-side pieces of a large object only while the merged box stays within it:
the pieces of a 5 m conference table join, two chairs side by side do not
(fusemap.mapping.evidence, fusemap.mapping.object_map).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from fusemap.sim.dataset import split_scenes
from fusemap.sim.world import World

SEEDS = (0, 1, 2)


def largest_extents(split: str = "train", seeds=SEEDS) -> dict[str, float]:
    """{class: the largest of max(extent x, extent y) over the split's ground-truth objects}, metres."""
    largest: dict[str, float] = {}
    for scene in split_scenes(split):
        for seed in seeds:
            for obj in World.build(scene, seed, "day").ground_truth()["objects"]:
                size = max(float(obj["extent"][0]), float(obj["extent"][1]))
                largest[obj["class"]] = max(largest.get(obj["class"], 0.0), size)
    return {c: round(v, 3) for c, v in sorted(largest.items())}


def document(split: str = "train", seeds=SEEDS) -> dict:
    return {"source": f"ground truth of the {split} split, layout seeds {', '.join(map(str, seeds))}: "
                      "the largest horizontal extent (max of x and y) of each class, metres",
            "largest": largest_extents(split, seeds)}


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
