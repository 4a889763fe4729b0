"""The mapper's class-size table is the one training/class_sizes.py computes from the train split."""

from __future__ import annotations

import json

import numpy as np

from fusemap.mapping.evidence import CLASS_SIZES, SizeRule, load_class_sizes
from fusemap.types.classes import CLASS_LIST, GEOMETRY_FROM_3D, OBJECT_CLASSES, SMALL_CLASSES, THIN, THIN_CLASSES
from training import class_sizes


def onehot(cls: str) -> list[float]:
    q = [0.0] * len(CLASS_LIST)
    q[CLASS_LIST.index(cls)] = 1.0
    return q


def test_the_committed_class_sizes_are_the_train_split_s():
    committed = json.loads(CLASS_SIZES.read_text())
    assert committed == class_sizes.document()
    sizes = load_class_sizes()
    for table in ("largest", "smallest", "widest_short_side", "thickness"):
        assert set(sizes[table]) == set(OBJECT_CLASSES), table
    largest, smallest, widest = sizes["largest"], sizes["smallest"], sizes["widest_short_side"]
    assert 5.0 < largest["table"] < 6.5 and 0.4 < largest["chair"] < 0.7 and largest["cup"] < 0.2
    for c in OBJECT_CLASSES:       # shorter side <= longer side <= largest; the widest short side within them
        short, long, height = smallest[c]
        assert 0 < short <= long <= largest[c] and height > 0 and short <= widest[c] <= largest[c], c
    assert widest["clock"] < 0.1 < smallest["clock"][2]         # wall clocks are thin and upright
    assert smallest["wine glass"][2] > 0.15                      # stem and all


def test_a_class_the_table_does_not_know_has_no_size():
    rule = SizeRule(("widget", "background"), sizes={})
    p = [0.9, 0.1]
    assert np.isnan(rule.largest(p)) and np.isnan(rule.widest_short_side(p)) and np.isnan(rule.smallest(p)).all()
    known = SizeRule(CLASS_LIST)
    sizes = load_class_sizes()
    assert known.largest(onehot("table")) == sizes["largest"]["table"]
    assert list(known.smallest(onehot("laptop"))) == sizes["smallest"]["laptop"]
    assert known.widest_short_side(onehot("tv")) == sizes["widest_short_side"]["tv"]


def test_the_thin_classes_are_the_small_ones_the_train_split_finds_thinner_than_thin():
    """The size rule's 2D-geometry classes are exactly the small classes whose median object's
    thinnest side is under ``THIN`` in the committed table: books, phones, clocks, not cups."""
    thickness = load_class_sizes()["thickness"]
    assert THIN_CLASSES == {c for c in SMALL_CLASSES if thickness[c] < THIN}
    assert GEOMETRY_FROM_3D == set(OBJECT_CLASSES) - THIN_CLASSES
    assert {"book", "cell phone", "clock"} <= THIN_CLASSES and not {"cup", "bottle", "laptop"} & THIN_CLASSES
    rule = SizeRule(CLASS_LIST)
    assert [rule.branch(onehot(c)) for c in ("book", "cup", "chair")] == ["2d", "3d", "3d"]
