"""The class list FuseMap speaks: BenchBot's 30 object classes plus ``background``.

The order is BenchBot's, so a probability vector from FuseMap lines up with one from the RVSU
challenge without reordering. Synonyms are BenchBot's too; they are used to reconcile the class
lists of results and ground truth and to map other label sets (COCO) onto ours.

Messages name their class list by id (``class_list: "benchbot"``) and carry probability vectors
indexed by it; :data:`CLASS_LISTS` is what each id means, and :mod:`fusemap.runtime.wire` checks a
message against it when it converts one. The wire contract (``proto``) holds no class names.
"""

from __future__ import annotations

import numpy as np

CLASS_LIST: tuple[str, ...] = (
    "bottle", "cup", "knife", "bowl", "wine glass", "fork", "spoon", "banana",
    "apple", "orange", "cake", "potted plant", "mouse", "keyboard", "laptop",
    "cell phone", "book", "clock", "chair", "table", "couch", "bed", "toilet",
    "tv", "microwave", "toaster", "refrigerator", "oven", "sink", "person",
    "background",
)
# the class lists a message's ``class_list`` id can name, by that id
CLASS_LISTS: dict[str, tuple[str, ...]] = {"benchbot": CLASS_LIST}
BACKGROUND = "background"
CLASS_IDS: dict[str, int] = {name: i for i, name in enumerate(CLASS_LIST)}
OBJECT_CLASSES: tuple[str, ...] = CLASS_LIST[:-1]

SYNONYMS: dict[str, str] = {
    "television": "tv",
    "tvmonitor": "tv",
    "tv monitor": "tv",
    "computer monitor": "tv",
    "coffee table": "table",
    "dining table": "table",
    "kitchen table": "table",
    "desk": "table",
    "stool": "chair",
    "sofa": "couch",
    "diningtable": "table",
    "pottedplant": "potted plant",
    "plant": "potted plant",
    "cellphone": "cell phone",
    "mobile phone": "cell phone",
    "mobilephone": "cell phone",
    "wineglass": "wine glass",
    "none": "background",
    "bg": "background",
    "__background__": "background",
}

# Classes whose geometry the fused pipeline takes from the 3D branch (the paper's size rule):
# furniture and appliances that span many depth pixels and are often larger than one 2D view.
LARGE_CLASSES: frozenset[str] = frozenset({
    "chair", "table", "couch", "bed", "toilet", "tv", "refrigerator", "oven", "sink",
    "person", "microwave", "potted plant",
})
SMALL_CLASSES: frozenset[str] = frozenset(OBJECT_CLASSES) - LARGE_CLASSES

# Small classes whose objects are thinner than THIN metres (the median of the train split's
# objects' thinnest side, fusemap/mapping/class_sizes.json "thickness"; a test checks the two
# agree). Depth segmentation cuts an object from what it lies on or leans against only where it
# stands out by 0.006 z + 3 sigma(z), 3-6 cm at the 2-3 m our cameras see them from: a book
# between books, a phone on a desk, a clock on a wall are no segment of their own, so their
# geometry comes from the 2D masks. Every other class, a cup or a bottle on a table as much as
# a chair, is a segment of its own, cleaner than a 320x240 mask's rim (val layouts 0-8,
# fused+propsel day / night 0.524 / 0.519 -> 0.530 / 0.529; the paper's rule, large classes only,
# was chosen for a 3D detector poor at small objects).
THIN = 0.05
THIN_CLASSES: frozenset[str] = frozenset({
    "banana", "book", "cell phone", "clock", "fork", "keyboard", "knife", "mouse", "spoon",
})
# Classes whose geometry the fused pipeline takes from the 3D branch (the size rule, fusion's and
# the mapper's): every class but the thin small ones.
GEOMETRY_FROM_3D: frozenset[str] = frozenset(OBJECT_CLASSES) - THIN_CLASSES


def canonical_class(name: str, synonyms: dict[str, str] | None = None) -> str | None:
    """The class-list name ``name`` stands for (synonyms honoured, case ignored), or None."""
    table = SYNONYMS if synonyms is None else {**SYNONYMS, **synonyms}
    key = name.strip().lower()
    seen = set()
    while key not in CLASS_IDS and key in table and key not in seen:
        seen.add(key)
        key = table[key]
    return key if key in CLASS_IDS else None


def top_labels(probs, class_list=CLASS_LIST) -> np.ndarray:
    """Index of each row's most probable class other than ``background`` (the one top-label rule).

    ``probs`` (N, C) over ``class_list``; a class list without ``background`` takes the plain
    argmax. Ties go to the lower index (numpy's argmax).
    """
    p = np.asarray(probs)
    if p.ndim != 2 or not len(p):
        return np.zeros(0, np.int64)
    if BACKGROUND in class_list:
        p = np.array(p, copy=True)
        p[:, list(class_list).index(BACKGROUND)] = -np.inf
    return p.argmax(axis=1).astype(np.int64)
