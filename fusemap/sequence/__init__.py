"""Recorded RGB-D sequences: FuseMap's own layout, ScanNet exports, TUM RGB-D and ROS bags.

>>> from fusemap.sequence import open_sequence
>>> seq = open_sequence("/data/office_run1")        # layout detected from the folder
>>> for frame in seq:                               # fusemap.types.frame.Frame, read lazily
...     ...

``open_sequence`` recognises, in this order: a folder with ``sequence.json`` (native, see
``docs/sequence-format.md``), a folder with ``rgb.txt``, ``depth.txt`` and ``groundtruth.txt``
(TUM RGB-D), a folder with ``color/``, ``depth/``, ``pose/`` and ``intrinsic/`` (ScanNet's
SensReader export), and a ROS bag: a ROS 1 ``.bag`` file, a ROS 2 bag folder with
``metadata.yaml`` or a ROS 2 ``.mcap``/``.db3`` file (:mod:`fusemap.sequence.rosbag`; the ROS 2
folder is recognised after native and before TUM). All readers share the :class:`Sequence`
interface and raise :class:`SequenceError` (a ``ValueError``) naming the bad file.
:class:`SequenceWriter` writes the native layout.
"""

from __future__ import annotations

import inspect
from pathlib import Path

from fusemap.sequence.base import Sequence, Within, as_within
from fusemap.sequence.errors import OutsideRoot, SequenceError, UnknownReaderOption
from fusemap.sequence.native import FORMAT, FRAMES_FILE, SEQUENCE_FILE, VERSION, NativeSequence
from fusemap.sequence.rosbag import BAG_SUFFIXES, METADATA_FILE, RosbagSequence
from fusemap.sequence.scannet import ScanNetSequence, looks_like_scannet
from fusemap.sequence.tum import TUM_CAMERAS, TumSequence, looks_like_tum
from fusemap.sequence.writer import SequenceWriter

LAYOUTS = {"native": NativeSequence, "tum": TumSequence, "scannet": ScanNetSequence, "rosbag": RosbagSequence}

__all__ = [
    "FORMAT", "LAYOUTS", "NativeSequence", "OutsideRoot", "RosbagSequence", "ScanNetSequence", "Sequence",
    "SequenceError", "SequenceWriter", "TUM_CAMERAS", "TumSequence", "UnknownReaderOption", "VERSION", "Within",
    "detect_layout", "open_sequence", "reader_options",
]


def detect_layout(path: str | Path) -> str:
    """``"native"``, ``"tum"``, ``"scannet"`` or ``"rosbag"`` for a sequence folder or a bag file;
    SequenceError otherwise."""
    root = Path(path)
    if not root.exists():
        raise SequenceError(root, "no such sequence folder")
    if not root.is_dir():
        if root.suffix in BAG_SUFFIXES:
            return "rosbag"
        raise SequenceError(root, "a sequence is a folder or a bag file (.bag, .mcap, .db3), not another file")
    if (root / SEQUENCE_FILE).is_file() or (root / FRAMES_FILE).is_file():
        return "native"  # frames.jsonl alone: an unfinished recording, which the reader explains
    if (root / METADATA_FILE).is_file():
        return "rosbag"
    if looks_like_tum(root):
        return "tum"
    if looks_like_scannet(root):
        return "scannet"
    raise SequenceError(root, "not a recognised sequence: expected sequence.json (FuseMap), "
                              "rgb.txt + depth.txt + groundtruth.txt (TUM RGB-D) or color/ + "
                              "depth/ + pose/ + intrinsic/ (ScanNet export) or metadata.yaml (ROS 2 bag)")


def open_sequence(path: str | Path, layout: str | None = None, within: str | Path | Within | None = None,
                  **options) -> Sequence:
    """Open the sequence at ``path``; ``layout`` forces one, ``options`` go to its reader.

    ``within`` (a folder): every file of the sequence must resolve inside it (symbolic links
    followed), else :class:`OutsideRoot`, checked before the file is read (at open, and again
    for each image as its frame is read; a bag's files at open). ``path`` may also be a native
    sequence's ``sequence.json`` or a ROS 2 bag's ``metadata.yaml``. Reader options:
    native ``check_files``; TUM ``intrinsics``, ``camera``, ``max_difference``,
    ``depth_scale``; ScanNet ``fps``, ``invalid_poses``; ROS bags ``rgb_topic``,
    ``depth_topic``, ``info_topic``, ``pose_topic``, ``camera_frame``, ``world_frame``, ``pose_frame``,
    ``max_difference``; TUM, ScanNet and ROS bags ``name``, ``class_list``.
    """
    root = Path(path)
    if root.name in (SEQUENCE_FILE, METADATA_FILE) and root.is_file():
        root = root.parent
    guard = as_within(within)
    guard.folder(root, "bag file" if root.is_file() else "sequence folder")
    if layout is None:
        layout = detect_layout(root)
    elif layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; one of {sorted(LAYOUTS)}")
    takes = reader_options(layout)
    for option in sorted(options):
        if option not in takes:
            raise UnknownReaderOption(option, layout, takes)
    return LAYOUTS[layout](root, within=guard, **options)


def reader_options(layout: str) -> set[str]:
    """The options the reader of ``layout`` takes (its keyword arguments but the path and ``within``)."""
    return set(inspect.signature(LAYOUTS[layout]).parameters) - {"path", "within"}
