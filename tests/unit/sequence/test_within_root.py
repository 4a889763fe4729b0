"""``open_sequence(..., within=root)``: every file a sequence names must resolve (symbolic links
followed) inside the root, checked before the file is read, for every layout; messages name the
file as the sequence names it (relative), never the link's target; and the check's cost on a
500-frame sequence."""

from __future__ import annotations

import os
import shutil
import time

import numpy as np
import pytest

from fusemap.sequence import OutsideRoot, SequenceError, open_sequence
from tests.unit.sequence.test_native import write_sequence
from tests.unit.sequence.test_scannet import make_scan
from tests.unit.sequence.test_tum import make_tum


@pytest.fixture
def places(tmp_path):
    """A data root with a native sequence ``seqs/run1`` in it, and a folder outside it."""
    root, outside = tmp_path / "data", tmp_path / "outside"
    (root / "seqs").mkdir(parents=True)
    outside.mkdir()
    write_sequence(root / "seqs" / "run1", n=4)
    return root, outside


def _swap_for_link(path, target_dir) -> None:
    """Move ``path`` (a file or folder) to ``target_dir`` and leave a symbolic link to it."""
    moved = target_dir / path.name
    shutil.move(str(path), str(moved))
    os.symlink(moved, path)


def test_an_rgb_file_linked_outside_the_root_is_refused_naming_the_file(places):
    root, outside = places
    seq = root / "seqs" / "run1"
    _swap_for_link(seq / "rgb" / "000002.png", outside)
    assert len(open_sequence(seq)) == 4                            # without within: opens as before
    with pytest.raises(OutsideRoot) as e:
        open_sequence(seq, within=root)
    assert e.value.path == seq / "rgb" / "000002.png"
    assert e.value.relative_to(root).startswith("seqs/run1/rgb/000002.png: rgb image resolves outside the data root")
    assert str(outside) not in str(e.value) and str(root) not in e.value.relative_to(root)
    assert isinstance(e.value, SequenceError)


def test_a_depth_folder_linked_outside_the_root_is_refused(places):
    root, outside = places
    seq = root / "seqs" / "run1"
    _swap_for_link(seq / "depth", outside)
    with pytest.raises(OutsideRoot) as e:
        open_sequence(seq, within=root)
    assert e.value.relative_to(root).startswith("seqs/run1/depth/000000.png: depth image resolves outside")


def test_a_sequence_json_linked_outside_is_refused_before_it_is_read(places):
    root, outside = places
    seq = root / "seqs" / "run1"
    (outside / "secret.txt").write_text("root:x:0:0:root:/root:/bin/bash\n")
    (seq / "sequence.json").unlink()
    os.symlink(outside / "secret.txt", seq / "sequence.json")
    with pytest.raises(OutsideRoot) as e:                          # not "not valid JSON": never read
        open_sequence(seq, within=root)
    assert "root:x" not in str(e.value) and e.value.relative_to(root).startswith("seqs/run1/sequence.json:")


def test_links_that_stay_inside_the_root_are_accepted(places):
    root, _ = places
    seq = root / "seqs" / "run1"
    store = root / "store"
    store.mkdir()
    _swap_for_link(seq / "rgb" / "000000.png", store)              # a file linked within the root
    _swap_for_link(seq / "depth", store)                           # a folder linked within the root
    os.symlink(seq, root / "seqs" / "alias")                       # the sequence folder itself
    s = open_sequence(root / "seqs" / "alias", within=root)
    assert len(s) == 4 and s[0].rgb.shape == (24, 32, 3) and s[3].depth.shape == (24, 32)


def test_a_sequence_folder_outside_the_root_is_refused(places, tmp_path):
    root, outside = places
    write_sequence(outside / "run2", n=2)
    with pytest.raises(OutsideRoot):
        open_sequence(outside / "run2", within=root)
    os.symlink(outside / "run2", root / "seqs" / "run2")
    with pytest.raises(OutsideRoot) as e:
        open_sequence(root / "seqs" / "run2", within=root)
    assert e.value.relative_to(root).startswith("seqs/run2: sequence folder resolves outside")


def test_a_file_swapped_for_a_link_after_opening_is_refused_when_read(places):
    root, outside = places
    seq = root / "seqs" / "run1"
    s = open_sequence(seq, within=root)
    assert s[1].seq == 2
    _swap_for_link(seq / "depth" / "000004.png", outside)
    with pytest.raises(OutsideRoot, match="depth image resolves outside"):
        s[2]
    assert s[3].seq == 6                                           # the other frames still read


def test_tum_list_and_image_links_outside_are_refused(tmp_path):
    root, outside = tmp_path / "data", tmp_path / "outside"
    outside.mkdir()
    seq = root / "rgbd_dataset_freiburg1_xyz"
    expected = make_tum(seq, n=6)
    assert len(open_sequence(seq, within=root)) == len(expected) == 5    # the rgb frame without depth is dropped
    rgb_dir = seq / "rgb"
    first = sorted(rgb_dir.iterdir())[0]
    _swap_for_link(first, outside)
    with pytest.raises(OutsideRoot, match="rgb image resolves outside"):
        open_sequence(seq, within=root)
    shutil.move(str(outside / first.name), str(first.with_name("x")))
    first.unlink()
    shutil.move(str(first.with_name("x")), str(first))
    _swap_for_link(seq / "groundtruth.txt", outside)
    with pytest.raises(OutsideRoot, match="groundtruth.txt resolves outside"):
        open_sequence(seq, within=root)


def test_scannet_folders_and_files_linked_outside_are_refused(tmp_path):
    root, outside = tmp_path / "data", tmp_path / "outside"
    outside.mkdir()
    make_scan(root / "scan", n=3)
    assert len(open_sequence(root / "scan", within=root)) == 3
    _swap_for_link(root / "scan" / "pose" / "1.txt", outside)
    with pytest.raises(OutsideRoot) as e:
        open_sequence(root / "scan", within=root)
    assert e.value.relative_to(root).startswith("scan/pose/1.txt: pose resolves outside")
    _swap_for_link(root / "scan" / "color", outside)
    with pytest.raises(OutsideRoot, match="color/ folder resolves outside"):
        open_sequence(root / "scan", within=root)


def test_messages_relative_to_the_root(places):
    root, _ = places
    with pytest.raises(SequenceError) as e:
        open_sequence(root, within=root)                           # the data root itself: no sequence
    assert e.value.relative_to(root).startswith(".: not a recognised sequence")
    assert str(root) in str(e.value)                               # str() keeps the full path
    (root / "seqs" / "run1" / "frames.jsonl").write_text('{"seq": 0}\n')
    with pytest.raises(SequenceError) as e:
        open_sequence(root / "seqs" / "run1", within=root)
    assert e.value.relative_to(root).startswith("seqs/run1/frames.jsonl:1: ")


def test_the_check_costs_little_on_a_500_frame_sequence(tmp_path):
    """Opening a 500-frame native sequence (1500 images) with and without ``within``: the
    check adds one resolve and one listing per folder (and one resolve per linked file)."""
    root = tmp_path / "data"
    seq = root / "run500"
    write_sequence(seq, n=500)
    linked = root / "linked500"
    shutil.copytree(seq, linked)
    store = root / "store"
    store.mkdir()
    for p in sorted((linked / "rgb").iterdir()):                   # every rgb image a link (inside)
        _swap_for_link(p, store)

    runs = {"plain": (seq, None), "checked": (seq, root), "links": (linked, root)}
    times = {k: [] for k in runs}
    for _ in range(7):                                             # interleaved: the same load on each
        for k, (path, within) in runs.items():
            t = time.perf_counter()
            assert len(open_sequence(path, within=within)) == 500
            times[k].append(time.perf_counter() - t)
    plain, checked, links = (min(times[k]) for k in runs)
    print(f"\nopen 500 frames: {plain * 1e3:.1f} ms plain, {checked * 1e3:.1f} ms within the root, "
          f"{links * 1e3:.1f} ms with 500 linked rgb files")
    assert checked - plain < 0.05                                  # folders only: a few ms
    assert links - plain < 0.5                                     # 500 resolves
    s = open_sequence(seq, within=root)
    t = time.perf_counter()
    for i in range(500):
        s.within.check_now(s.index.rgb[i])
        s.within.check_now(s.index.depth[i])
        s.within.check_now(s.index.instance[i])
    per_frame = (time.perf_counter() - t) / 500
    print(f"check at read: {per_frame * 1e6:.1f} us a frame (3 files)")
    assert per_frame < 1e-3
