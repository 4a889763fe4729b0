"""The mapper's class-size table is the one training/class_sizes.py computes from the train split."""

from __future__ import annotations

import json

from fusemap.mapping.evidence import CLASS_SIZES, SizeRule, load_class_sizes
from fusemap.types.classes import CLASS_LIST, OBJECT_CLASSES
from training import class_sizes


def test_the_committed_class_sizes_are_the_train_split_s():
    committed = json.loads(CLASS_SIZES.read_text())
    assert committed == class_sizes.document()
    sizes = load_class_sizes()
    assert set(sizes) == set(OBJECT_CLASSES)
    assert 5.0 < sizes["table"] < 6.5 and 0.4 < sizes["chair"] < 0.7 and sizes["cup"] < 0.2


def test_a_class_the_table_does_not_know_has_no_size():
    rule = SizeRule(("widget", "background"), sizes={})
    p = [[0.9, 0.1]]
    assert rule.largest(p[0]) != rule.largest(p[0])         # NaN
    known = SizeRule(CLASS_LIST)
    q = [0.0] * len(CLASS_LIST)
    q[CLASS_LIST.index("table")] = 1.0
    assert known.largest(q) == load_class_sizes()["table"]
