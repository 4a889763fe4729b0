"""The central noun: a set of axis-aligned map-frame cuboids with label distributions.

A :class:`Cuboids` is what the 3D branch proposes, what Algorithm 1 makes of 2D instances,
what fusion outputs for a frame and (as :class:`MapObjects`, with ids and observation counts)
what the map holds. Every field is an array with one row per cuboid, so a set is indexed,
concatenated and counted like one array (detectron2's ``Instances`` is the model):

>>> kept = cuboids[cuboids.scores >= 0.5]              # boolean mask, index array or slice
>>> both = Cuboids.cat([proposals, rectified])
>>> len(both), both.labels, both.object_map()

Fields: ``centroids`` / ``extents`` (N, 3) float64 metres in the map frame (full extents,
BenchBot's convention); ``probs`` (N, C) float32 over ``class_list`` (rows sum to 1,
background included); ``scores`` (N,) float32 detection confidence in [0, 1];
``provenance`` (N,) which branch produced each (``"2d"``, ``"3d"`` or ``"both"``); ``support``
(N,) int64 depth points behind each; ``points`` (N,) object array, each entry the (n, 3) float32
map-frame points (voxel-downsampled, see :func:`fusemap.ops.geometry.voxel_downsample`) behind
that cuboid, or None where unknown. The map accumulates an object's points across frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from fusemap.types.classes import CLASS_LIST, top_labels

# the branches a detection can come from; messages carry these names (fused detections) or their
# index (a map object's sightings and branch counts, in this order)
PROVENANCE: tuple[str, ...] = ("2d", "3d", "both")


def _rows(name: str, a, dtype, width: int | None, n: int | None) -> np.ndarray:
    arr = np.asarray(a, dtype=dtype)
    if width is None:
        arr = arr.reshape(0) if arr.size == 0 else arr
        ok = arr.ndim == 1
    else:
        arr = arr.reshape(-1, width) if arr.size == 0 else arr
        ok = arr.ndim == 2 and arr.shape[1] == width
    if not ok or (n is not None and len(arr) != n):
        want = f"({n if n is not None else 'N'}{'' if width is None else f', {width}'})"
        raise ValueError(f"{name} must have shape {want}, got {np.shape(a)}")
    return arr


def _point_rows(points, n: int) -> np.ndarray:
    """The ``points`` field: (n,) object array of (k, 3) float32 arrays or None."""
    out = np.empty(n, object)
    if points is None:
        return out
    if len(points) != n:
        raise ValueError(f"points must hold one entry per cuboid ({n}), got {len(points)}")
    for i, p in enumerate(points):
        if p is not None:
            arr = np.asarray(p, np.float32)
            if arr.ndim != 2 or arr.shape[1] != 3:
                raise ValueError(f"points[{i}] must have shape (k, 3), got {arr.shape}")
            out[i] = arr
    return out


@dataclass
class Cuboids:
    centroids: np.ndarray
    extents: np.ndarray
    probs: np.ndarray
    scores: np.ndarray
    provenance: np.ndarray = None
    support: np.ndarray = None
    class_list: tuple[str, ...] = field(default=CLASS_LIST, compare=False)
    points: np.ndarray = field(default=None, compare=False)

    def __post_init__(self) -> None:
        self.class_list = tuple(self.class_list)
        self.centroids = _rows("centroids", self.centroids, np.float64, 3, None)
        n = len(self.centroids)
        self.extents = _rows("extents", self.extents, np.float64, 3, n)
        self.probs = _rows("probs", self.probs, np.float32, len(self.class_list), n)
        self.scores = _rows("scores", self.scores, np.float32, None, n)
        prov = np.full(n, "3d") if self.provenance is None else self.provenance
        self.provenance = _rows("provenance", prov, "<U4", None, n)
        if n and not np.isin(self.provenance, PROVENANCE).all():
            raise ValueError(f"provenance entries must be one of {PROVENANCE}")
        self.support = _rows("support", np.zeros(n, np.int64) if self.support is None else self.support,
                             np.int64, None, n)
        self.points = _point_rows(self.points, n)

    @classmethod
    def empty(cls, class_list=CLASS_LIST, **extra) -> "Cuboids":
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, len(class_list)), np.float32),
                   np.zeros(0, np.float32), class_list=class_list, **extra)

    def _array_fields(self) -> list[str]:
        return [f.name for f in fields(self) if f.name != "class_list"]

    def __len__(self) -> int:
        return len(self.scores)

    def __iter__(self):
        raise TypeError("Cuboids are not iterable row by row; index them (c[i], c[mask]) or read their arrays")

    def __getitem__(self, index) -> "Cuboids":
        """The rows ``index`` selects (an int, a slice, an index array or a boolean mask)."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        if not isinstance(index, slice):
            index = np.asarray(index)
            index = index if index.dtype == bool else index.astype(np.int64)
        return replace(self, **{k: getattr(self, k)[index] for k in self._array_fields()})

    @classmethod
    def cat(cls, parts: list["Cuboids"]) -> "Cuboids":
        """One set of the rows of ``parts`` in order (all over the same class list)."""
        parts = list(parts)
        if not parts:
            return cls.empty()
        first = parts[0]
        if any(p.class_list != first.class_list for p in parts):
            raise ValueError("cannot concatenate cuboids over different class lists")
        return replace(first, **{k: np.concatenate([getattr(p, k) for p in parts]) for k in first._array_fields()})

    @property
    def labels(self) -> np.ndarray:
        """Index of each cuboid's most probable non-background class."""
        return top_labels(self.probs, self.class_list)

    @property
    def label_names(self) -> list[str]:
        return [self.class_list[i] for i in self.labels]

    @property
    def label_probabilities(self) -> np.ndarray:
        """Each cuboid's probability of its top (non-background) label."""
        return self.probs[np.arange(len(self)), self.labels] if len(self) else np.zeros(0, np.float32)

    def object_map(self) -> dict:
        """The BenchBot ``object_map`` results document of these cuboids."""
        return {"objects": [{"label_probs": [float(x) for x in p], "centroid": [float(x) for x in c],
                             "extent": [float(x) for x in e]}
                            for p, c, e in zip(self.probs, self.centroids, self.extents)],
                "class_list": list(self.class_list)}


@dataclass
class MapObjects(Cuboids):
    """The objects of a map: cuboids with their map ids, how often each was observed and the
    first and last frame (``seq``) that saw it."""

    ids: np.ndarray = None
    observations: np.ndarray = None
    first_seq: np.ndarray = None
    last_seq: np.ndarray = None

    def __post_init__(self) -> None:
        super().__post_init__()
        n = len(self.centroids)
        for name in ("ids", "observations", "first_seq", "last_seq"):
            value = getattr(self, name)
            setattr(self, name, _rows(name, np.zeros(n, np.int64) if value is None else value, np.int64, None, n))
