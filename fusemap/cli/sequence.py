"""``fusemap sequence``: inspect and verify a recorded sequence from the command line.

    fusemap sequence info PATH [--check] [--objects] [--json] [--layout L] [--camera C]
                              [--intrinsics FX FY CX CY] [--rgb-topic T] [--depth-topic T]
                              [--info-topic T] [--pose-topic T] [--camera-frame F] [--world-frame F]

Prints the layout, name, size, intrinsics and frame count. ``--check`` also reads every frame
(decoding every image), so a broken file is found before a long run. ``--camera`` and
``--intrinsics`` choose the camera of a TUM RGB-D folder whose name does not say it. PATH may be
a ROS bag (a ``.bag`` file, a ROS 2 bag folder, a ``.mcap`` or ``.db3`` file); ``--rgb-topic``
and the other bag options name its topics and tf frames where the bag has several candidates.
``--objects`` adds the ground-truth map as a table (class, id, centroid, extent and, for
synthetic sequences, how many pixels of the object the sequence shows).

Exit codes: 0 fine; 2 a broken or unrecognised sequence, reported as one line on stderr that
names the file.
"""

from __future__ import annotations

import argparse
import json
import sys

from fusemap.ops.geometry import intrinsics
from fusemap.sequence import SequenceError, open_sequence

__all__ = ["register", "run"]

EXIT_OK = 0
EXIT_BAD_INPUT = 2
#: the ROS bag reader's options, each a command-line option of its own (``--rgb-topic``)
BAG_OPTIONS = {"rgb_topic": "the colour image topic", "depth_topic": "the depth image topic",
               "info_topic": "the CameraInfo topic", "pose_topic": "the pose topic (PoseStamped, Odometry or /tf)",
               "camera_frame": "the camera's tf frame", "world_frame": "the tf frame of the map",
               "pose_frame": "the tf frame the pose topic gives the pose of (composed with tf to the camera)"}


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``sequence`` subcommand to a ``fusemap`` subparsers object."""
    p = subparsers.add_parser("sequence", help="inspect and check recorded sequences",
                              description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="sequence_command", required=True, metavar="ACTION")
    info = sub.add_parser("info", help="describe a sequence (and with --check, read it all)")
    info.add_argument("path", help="sequence folder (FuseMap, ScanNet export or TUM RGB-D) or ROS bag")
    info.add_argument("--check", action="store_true", help="read and validate every frame")
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.add_argument("--objects", action="store_true", help="also list the ground-truth objects")
    info.add_argument("--layout", choices=["native", "rosbag", "scannet", "tum"], help="skip detection")
    info.add_argument("--camera", help="TUM camera: freiburg1, freiburg2, freiburg3, ros_default")
    info.add_argument("--intrinsics", nargs=4, type=float, metavar=("FX", "FY", "CX", "CY"),
                      help="TUM intrinsics override")
    for option, what in BAG_OPTIONS.items():
        info.add_argument(f"--{option.replace('_', '-')}", dest=option, metavar="NAME", help=f"ROS bag: {what}")
    info.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    options = {}
    if args.camera:
        options["camera"] = args.camera
    if args.intrinsics:
        options["intrinsics"] = intrinsics(*args.intrinsics)
    options.update({k: getattr(args, k) for k in BAG_OPTIONS if getattr(args, k, None) is not None})
    try:
        seq = open_sequence(args.path, layout=args.layout, **options)
        checked = seq.check() if args.check else None
    except (SequenceError, TypeError) as e:
        print(f"fusemap sequence: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    info = {"path": str(seq.path), "layout": seq.layout, "name": seq.name,
            "width": seq.width, "height": seq.height, "intrinsics": seq.K.tolist(),
            "frames": len(seq), "has_ground_truth": seq.ground_truth is not None,
            "metadata": seq.metadata}
    if checked is not None:
        info["checked_frames"] = checked
    objects = (seq.ground_truth or {}).get("objects", []) if args.objects else []
    if args.json:
        if args.objects:
            info["objects"] = objects
        print(json.dumps(info))
        return EXIT_OK
    for key, value in info.items():
        if key == "metadata":
            value = {k: v for k, v in value.items() if k != "visible_pixels"}
        print(f"{key:17} {value}")
    if args.objects:
        print(object_table(objects, seq.metadata.get("visible_pixels", {})))
    return EXIT_OK


def object_table(objects: list[dict], visible: dict | None = None) -> str:
    """A ground-truth map as a fixed-width table, one object a row."""
    visible = visible or {}
    rows = [f"{'id':>4}  {'class':14} {'centroid (m)':>24}  {'extent (m)':>20}  {'seen px':>8}"]
    for o in objects:
        c = " ".join(f"{x:7.2f}" for x in o["centroid"])
        e = " ".join(f"{x:6.2f}" for x in o["extent"])
        px = visible.get(str(o.get("id")), "")
        rows.append(f"{o.get('id', ''):>4}  {o['class']:14} {c:>24}  {e:>20}  {px!s:>8}")
    rows.append(f"{len(objects)} objects")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    """``python -m fusemap.cli.sequence info PATH``: the same without the ``fusemap`` command."""
    parser = argparse.ArgumentParser(prog="fusemap")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["sequence", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
