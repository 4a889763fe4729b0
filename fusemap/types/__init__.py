"""FuseMap's vocabulary: one type per noun, used from the detectors through fusion and the
mapper to the API.

- :class:`Cuboids` / :class:`MapObjects`: map-frame cuboids with label distributions.
- :class:`Instances2D`: the 2D branch's instances in one image.
- :class:`Frame` and :class:`Camera`: an RGB-D frame (depth in metres) and its camera, checked
  by :mod:`fusemap.types.checks` (pinhole intrinsics, rigid pose; :class:`GeometryError`).
- the class list, the class lists messages name (:data:`CLASS_LISTS`), synonyms and the one
  top-label rule (:func:`top_labels`); the provenance names (:data:`PROVENANCE`); depth units
  (:mod:`fusemap.types.units`).

The vocabulary imports nothing of FuseMap's outside itself (numpy only): the wire contract
(``proto``) and the conversions between the two (:mod:`fusemap.runtime.wire`) build on it.
"""

from fusemap.types.checks import GeometryError
from fusemap.types.classes import (BACKGROUND, CLASS_IDS, CLASS_LIST, CLASS_LISTS, GEOMETRY_FROM_3D, LARGE_CLASSES,
                                   SMALL_CLASSES, canonical_class, top_labels)
from fusemap.types.cuboids import PROVENANCE, Cuboids, MapObjects
from fusemap.types.frame import Camera, DepthView, Frame
from fusemap.types.instances import Instances2D

__all__ = ["BACKGROUND", "CLASS_IDS", "CLASS_LIST", "CLASS_LISTS", "GEOMETRY_FROM_3D", "LARGE_CLASSES", "SMALL_CLASSES",
           "PROVENANCE", "Camera", "DepthView", "Cuboids", "Frame", "GeometryError", "Instances2D", "MapObjects",
           "canonical_class", "top_labels"]
