"""What one map object has gathered: its points, its recent detection boxes, its label evidence
and its existence evidence.

Geometry: every detection's map-frame points (or, for a detection without points, a grid over
its box) are added to the object's voxel set (``voxel`` metres, at most ``max_voxels``: past it
the object's voxels coarsen by 2); the object's cuboid is the per-axis trimmed extent of its
voxels, so views from several sides grow it to the object's full extent while a few stray
points do not. When ``boxes_extend`` is set, the median of the recent detection boxes may extend
it too (the 3D branch's amodal boxes reach the hidden back and bottom of an object).
Each voxel also keeps how precisely it was measured: the smallest depth noise (:func:`depth_sigma`
at the point's z-depth in its camera) of the detections that put a point there. A voxel measured
more than ``noise_ratio`` times less precisely than the object's best that lies within
``noise_reach`` of its own noise of a voxel measured that well is a noisy sample of that surface,
not more object: it stays out of the box. A 4 cm television seen at 2 m and again at 7 m (sigma
1 cm and 9 cm) is 10 cm thick, not the 30 cm the far views' points spread over; a voxel seen
only from afar, with no precise one near it, still counts (val 40 frames, three layouts, day and
night: fused+propsel 0.511 -> 0.514; the median box taken over the precise detections only as
well: 0.509).
The size rule holds for the map's boxes as for fusion's: each voxel knows which branch's
geometry put it there, and an object's box comes from the voxels of the 3D branch's geometry, a
thin small class's (``fusemap.types.classes.THIN_CLASSES``) from the 2D branch's, when that
branch measured it (a chair's 2D mask that ran onto the table beside it, a cup's mask rim on the
table behind it, a book's 3D segment that took the shelf, stay out of the box; val 40 frames,
fused+propsel day / night 0.426 / 0.428 -> 0.435 / 0.443 with the paper's rule, large classes
from 3D; small ones thicker than 5 cm from 3D as well, val layouts 0-8, 0.524 / 0.519 -> 0.530 /
0.529). Along x and y no box grows past ``size_bound`` times the largest object of its class in
the train split (``class_sizes.json``, :meth:`SizeRule.largest`): where an object's voxels spread
wider, its box is the window of that width holding the most detections' points. With
``size_prior`` each side is at least the smallest of its class's there and the shorter
horizontal side at most the widest (:meth:`TrackedObject._class_sized`).

Existence: a hit when a frame detected the object, a miss when a frame saw where it is and did
not detect it (:mod:`fusemap.mapping.visibility` decides). The log-odds of existence add
``score * log(p_detect / p_false)`` per hit (the frame's best score for the object) and ``log((1 - p_detect) / (1 - p_false))`` per miss (a
binary Bayes filter, as occupancy maps do), so an object detected once among many frames that
saw its place is pruned while a small object the detector finds every third frame stays.
"""

from __future__ import annotations

import copy
import functools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fusemap.ops.geometry import nearest_distances, voxel_centres, voxel_keys
from fusemap.types import GEOMETRY_FROM_3D, LARGE_CLASSES, top_labels
from fusemap.types.units import DEPTH_NOISE, depth_sigma


@dataclass
class MapperSettings:
    min_overlap: float = 0.2           # association: IoU, box containment or point share inside
    min_agreement: float = 0.5         # Bhattacharyya coefficient of the label distributions
    merge_overlap: float = 0.5         # two objects merge: IoU, containment or point share inside
    merge_agreement: float = 0.5
    piece_gap: float = 0.1             # metres: side-by-side pieces of a large object this close may merge
    piece_fill: float = 0.65           # ... when their footprints fill this share of the merged footprint (chosen on val layouts 0-8 over 0.5 / 0.65 / 0.8)
    size_bound: float = 1.5            # an object's box, merged pieces' too, is at most this times its class's largest size (class_sizes.json)
    size_prior: bool = True            # ... at least its class's smallest along each axis, its shorter side at most its class's widest (class_sizes.json)
    voxel: float = 0.02                # metres: an object's point grid (the detectors thin to the same)
    max_voxels: int = 4000             # per object; past it the object's grid coarsens
    trim_percentile: float = 3.0       # per axis, of an object's voxels (chosen on val over 1, 2, 4, 5)
    min_support: float = 0.3           # a voxel is the object's when detections held it this share of the times they could
    boxes_extend: bool = True          # the median detection box may extend the point box
    noise_ratio: float = 3.0           # a voxel measured this many times less precisely than one ...
    noise_reach: float = 3.0           # ... within this many of its own depth sigmas is noise of that surface (0: off)
    depth_noise: tuple = DEPTH_NOISE   # the sensor's sigma(z) = a + b (z - c)^2, as (a, b, c)
    size_rule: bool = True             # an object's box from its 3D-branch points, a thin small class's from its 2D ones
    box_history: int = 30              # recent detection boxes an object keeps
    min_score: float = 0.05            # detections below this are ignored
    p_detect: float = 0.6              # P(detected | object there and in view)
    p_false: float = 0.1               # P(detected | no object there, place in view)
    prior: float = 0.25                # P(object) before its first detection: one detection alone does not make an object
    min_existence: float = 0.7         # pruned at end of stream below this (chosen on val over 0.5-0.9)
    label_sharpness: float = 2.0       # the reported class shares are p ** this, renormalised (chosen on val over 1-3)
    drop_existence: float = 0.02       # removed during the job below this
    visible_share: float = 0.5         # share of an object's points a frame must see unoccluded
    occlusion_margin: float = 0.15     # metres a point may lie behind the measured depth
    min_angular_size: float = 0.05     # radians: smaller-looking objects are not expected detected
    sightings: int = 100               # (seq, branch) of the latest observations an object keeps
    poses: int = 5000                  # camera poses (the latest frames') the map keeps

    @property
    def hit_log_odds(self) -> float:
        return math.log(self.p_detect / self.p_false)

    @property
    def miss_log_odds(self) -> float:
        return math.log((1.0 - self.p_detect) / (1.0 - self.p_false))


GEOMETRY_BRANCHES = ("3d", "2d")     # the columns of TrackedObject.held
CLASS_SIZES = Path(__file__).resolve().parent / "class_sizes.json"   # written by training/class_sizes.py


def load_class_sizes(path=CLASS_SIZES) -> dict[str, dict]:
    """The train split's class sizes (training/class_sizes.py), metres: ``largest`` {class: its
    largest horizontal extent}, ``smallest`` {class: [its smallest shorter horizontal side,
    longer horizontal side, height]}, ``widest_short_side`` {class: its largest shorter
    horizontal side}."""
    return copy.deepcopy(_read_class_sizes(str(path)))


@functools.lru_cache(maxsize=4)
def _read_class_sizes(path: str) -> dict[str, dict]:
    """The file read once per path: every map makes a SizeRule."""
    return {k: v for k, v in json.loads(Path(path).read_text()).items() if k != "source"}


class SizeRule:
    """The size rule over a class list: whose geometry an object of a label takes, the 3D
    branch's, but the 2D branch's for a thin small class (``fusemap.types.classes.THIN_CLASSES``;
    fusion's rule, by the same top label); and how large and how small an object of each class
    gets (:func:`load_class_sizes`; NaN for a class the table does not know)."""

    def __init__(self, class_list, sizes: dict | None = None):
        self.class_list = tuple(class_list)
        self._branch = np.array(["3d" if c in GEOMETRY_FROM_3D else "2d" for c in self.class_list])
        self._large = np.array([c in LARGE_CLASSES for c in self.class_list])
        sizes = load_class_sizes() if sizes is None else sizes
        nan3 = [np.nan] * 3
        self._largest = np.array([sizes.get("largest", {}).get(c, np.nan) for c in self.class_list], np.float64)
        self._smallest = np.array([sizes.get("smallest", {}).get(c, nan3) for c in self.class_list], np.float64)
        self._widest_short = np.array([sizes.get("widest_short_side", {}).get(c, np.nan) for c in self.class_list], np.float64)

    def _top(self, probs: np.ndarray) -> int:
        return int(top_labels(np.asarray(probs)[None], self.class_list)[0])

    def largest(self, probs: np.ndarray) -> float:
        """The largest horizontal extent of the top label of a distribution."""
        return float(self._largest[self._top(probs)])

    def smallest(self, probs: np.ndarray) -> np.ndarray:
        """(3,) the top label's smallest shorter horizontal side, longer horizontal side and height."""
        return self._smallest[self._top(probs)].copy()

    def widest_short_side(self, probs: np.ndarray) -> float:
        """The top label's largest shorter horizontal side (how thick a clock or a television gets)."""
        return float(self._widest_short[self._top(probs)])

    def is_large(self, probs: np.ndarray) -> bool:
        """Whether the top label is a large class (furniture, appliances: ``LARGE_CLASSES``)."""
        return bool(self._large[self._top(probs)])

    def branch(self, probs: np.ndarray) -> str:
        """``3d`` or ``2d`` for a distribution (or score-weighted sum of them) over the class list."""
        return str(self._branch[self._top(probs)])


def _tally(keys: np.ndarray, sigma: np.ndarray, *values: np.ndarray) -> tuple[np.ndarray, ...]:
    """Sorted unique keys, the smallest ``sigma`` per key, and each of ``values`` summed per key
    (one sort; each reduction over the runs of equal keys)."""
    if not len(keys):
        return (np.zeros(0, np.int64), np.zeros(0), *(np.zeros(0, np.int64) for _ in values))
    order = np.argsort(keys, kind="stable")
    ordered = keys[order]
    starts = np.flatnonzero(np.r_[True, ordered[1:] != ordered[:-1]])
    return (ordered[starts], np.minimum.reduceat(np.asarray(sigma, np.float64)[order], starts),
            *(np.add.reduceat(np.asarray(v, np.int64)[order], starts) for v in values))


def densest_window(x: np.ndarray, weights: np.ndarray, width: float) -> tuple[float, float]:
    """The first and last of the values ``x`` in the window ``width`` wide that holds the most
    ``weights`` (the window starts at one of the values)."""
    order = np.argsort(x, kind="stable")
    xs, cumulative = x[order], np.cumsum(np.asarray(weights, np.float64)[order])
    last = np.searchsorted(xs, xs + width, side="right") - 1
    held = cumulative[last] - np.concatenate([[0.0], cumulative[:-1]])
    k = int(np.argmax(held))
    return float(xs[k]), float(xs[last[k]])


def _densest_within(lo: float, hi: float, x: np.ndarray, weights: np.ndarray, width: float) -> tuple[float, float]:
    """A box side from ``lo`` to ``hi`` cut to the densest window ``width`` wide of the values
    ``x`` (:func:`densest_window`): the part of the side inside the window, or the window itself
    where the side holds none of it (its points' trimmed tail)."""
    start, end = densest_window(x, weights, width)
    if max(lo, start) < min(hi, end):
        return max(lo, start), min(hi, end)
    return start, end


def box_grid(centroid, extent, n: int = 3) -> np.ndarray:
    """(n^3, 3) points spread over a box: the points of a detection that came without any."""
    t = np.linspace(-0.5, 0.5, n)
    g = np.stack(np.meshgrid(t, t, t, indexing="ij"), axis=-1).reshape(-1, 3)
    return np.asarray(centroid, np.float64) + g * np.asarray(extent, np.float64)


@dataclass
class TrackedObject:
    id: int
    keys: np.ndarray                   # sorted unique voxel keys of its points (fusemap.ops.geometry)
    voxel: float
    lows: list                         # recent detection boxes' min corners
    highs: list                        # recent detection boxes' max corners
    label_sum: np.ndarray              # score-weighted sum of distributions
    weight: float
    observations: int                  # detections merged into it
    first_seq: int
    last_seq: int
    hits: int = 0                      # frames that detected it
    hit_weight: float = 0.0            # the sum over those frames of the best detection score there
    last_score: float = 0.0            # the best score of its detections in the frame of last_hit
    misses: int = 0                    # frames that saw its place and did not
    last_hit: int = -1                 # seq of the latest hit
    counts: np.ndarray = None          # per voxel: detections that put a point there
    seen: np.ndarray = None            # per voxel: detections of the object in frames that saw the voxel
    measured: bool = False             # whether any detection came with its points (not only a box)
    held: np.ndarray = None            # (K, 2) per voxel: detections with 3D-branch / 2D-branch geometry that put a point there
    sigma: np.ndarray = None           # per voxel: the smallest depth sigma of the points put there (inf: not known)
    geometry: SizeRule | None = None   # the map's size rule (None: no branch's points preferred)
    sightings: list = field(default_factory=list)      # [seq, branch or None], by seq, the latest kept
    branch_counts: dict = field(default_factory=dict)  # branch -> observations of that provenance
    unconfirmed: int = 0               # lone 3D detections in frames whose fusion selected proposals with 2D ones
    _cache: dict | None = field(default=None, repr=False, compare=False)   # views computed since the last new evidence

    def __post_init__(self) -> None:
        if self.counts is None:
            self.counts = np.ones(len(self.keys), np.int64)
        if self.seen is None:
            self.seen = self.counts.copy()
        if self.held is None:
            self.held = np.zeros((len(self.keys), 2), np.int64)
        if self.sigma is None:
            self.sigma = np.full(len(self.keys), np.inf)

    # -- evidence ----------------------------------------------------------------------------
    def add_points(self, points: np.ndarray, s: MapperSettings, counts=None, seen=None, held=None,
                   branch: str | None = None, sigma=None) -> None:
        """Add points: each voxel they fall in counts once (or ``counts`` / ``seen`` / ``held``
        times, for the voxels of another object merged into this one), and once for ``branch``
        (``3d`` or ``2d``: whose geometry the detection carries) when given; ``sigma``: per
        point (per voxel with ``counts``), the depth noise it was measured with (inf or None:
        not known)."""
        new = voxel_keys(points, self.voxel)
        sigma = np.full(len(new), np.inf) if sigma is None else np.asarray(sigma, np.float64)
        if counts is None:
            new, sigma = _tally(new, sigma)
            counts = seen = np.ones(len(new), np.int64)
            held = np.zeros((len(new), 2), np.int64)
            if branch in GEOMETRY_BRANCHES:
                held[:, GEOMETRY_BRANCHES.index(branch)] = 1
        self.keys, self.sigma, self.counts, self.seen, *held = _tally(
            np.concatenate([self.keys, new]), np.concatenate([self.sigma, sigma]),
            np.concatenate([self.counts, counts]), np.concatenate([self.seen, seen]), *np.concatenate([self.held, held]).T)
        while len(self.keys) > s.max_voxels:        # coarsen: the object's grid doubles
            self.voxel *= 2.0
            self.keys, self.sigma, self.counts, self.seen, *held = _tally(
                voxel_keys(voxel_centres(self.keys, self.voxel / 2.0), self.voxel), self.sigma, self.counts, self.seen, *held)
        self.held = np.stack(held, axis=1)
        self._cache = None

    def saw(self, visible: np.ndarray, added: np.ndarray) -> None:
        """A frame detected the object: its voxels ``visible`` there (bool per voxel) that the
        detection did not hold (``added`` False) count a time they could have been held and were not."""
        self.seen = self.seen + (visible & ~added)
        self._cache = None

    def add_box(self, lo: np.ndarray, hi: np.ndarray, s: MapperSettings) -> None:
        self.lows.append([float(x) for x in lo])
        self.highs.append([float(x) for x in hi])
        del self.lows[: -s.box_history], self.highs[: -s.box_history]
        self._cache = None

    def absorb(self, other: "TrackedObject", s: MapperSettings) -> None:
        """Merge ``other`` (another piece of the same object) into this one."""
        self.add_points(other.points(), s, other.counts, other.seen, other.held, sigma=other.sigma)
        self.lows, self.highs = (self.lows + other.lows)[-s.box_history:], (self.highs + other.highs)[-s.box_history:]
        self.label_sum = self.label_sum + other.label_sum
        self.weight += other.weight
        self.observations += other.observations
        self.hits += other.hits
        self.hit_weight += other.hit_weight
        self.measured = self.measured or other.measured
        self.misses = min(self.misses, other.misses)
        self.first_seq, self.last_seq = min(self.first_seq, other.first_seq), max(self.last_seq, other.last_seq)
        self.last_hit = max(self.last_hit, other.last_hit)
        for branch, n in other.branch_counts.items():
            self.branch_counts[branch] = self.branch_counts.get(branch, 0) + n
        self.unconfirmed += other.unconfirmed
        self._cache = None

    @property
    def never_confirmed(self) -> bool:
        """Proposal selection over the stream: a 2D proposal could have confirmed it (its 3D
        detections came in frames the 2D branch saw) and none ever did."""
        return self.unconfirmed > 0 and not (self.branch_counts.get("2d", 0) or self.branch_counts.get("both", 0))

    # -- views -------------------------------------------------------------------------------
    def points(self) -> np.ndarray:
        """(K, 3) the centres of the object's voxels (read-only, recomputed only after new evidence)."""
        cache = self._views()
        if "points" not in cache:
            cache["points"] = voxel_centres(self.keys, self.voxel)
            cache["points"].flags.writeable = False
        return cache["points"]

    def supported(self, s: MapperSettings) -> np.ndarray:
        """(K', 3) the centres of its voxels the detections held at least ``min_support`` of the
        times they could (a mask that bled onto the wall behind once does not make the wall the
        object's), and with ``size_rule`` of those the ones the size rule's branch put there
        (:meth:`geometry_branch`) when it put at least 4; all its voxels if too few pass."""
        return self.points()[self._supported_voxels(s)]

    def _supported_voxels(self, s: MapperSettings) -> np.ndarray:
        """The voxels of :meth:`supported`, as a mask, recomputed only after new evidence."""
        cache = self._views()
        if "supported" not in cache:
            cache["supported"] = self._find_supported_voxels(s)
        return cache["supported"]

    def _views(self) -> dict:
        if self._cache is None:
            self._cache = {}
        return self._cache

    def _find_supported_voxels(self, s: MapperSettings) -> np.ndarray:
        keep = self.counts >= s.min_support * np.maximum(self.seen, 1)
        branch = self.geometry_branch() if s.size_rule else ""
        if branch:
            mine = keep & (self.held[:, GEOMETRY_BRANCHES.index(branch)] > 0)
            if mine.sum() >= 4:
                keep = mine
        if keep.sum() < 4:
            return np.ones(len(self.keys), bool)
        precise = keep & ~self._depth_noise(keep, s)
        return precise if precise.sum() >= 4 else keep

    def _depth_noise(self, keep: np.ndarray, s: MapperSettings) -> np.ndarray:
        """Of the voxels ``keep``, those measured ``noise_ratio`` times less precisely than
        the best of them that lie within ``noise_reach`` of their own sigma (plus a voxel) of
        a voxel measured that precisely: the noise of a surface measured better (the module
        docstring)."""
        noisy = np.zeros(len(self.keys), bool)
        known = keep & np.isfinite(self.sigma)
        if s.noise_reach <= 0 or not known.any():
            return noisy
        precise = known & (self.sigma <= s.noise_ratio * self.sigma[known].min())
        vague = np.flatnonzero(known & ~precise)
        if not len(vague):
            return noisy
        P = self.points()
        distance = nearest_distances(P[vague], P[precise])
        noisy[vague[distance <= s.noise_reach * self.sigma[vague] + self.voxel]] = True
        return noisy

    def geometry_branch(self) -> str:
        """Whose points make its box by the size rule on its top label (:func:`top_labels`, as
        fusion decides): ``2d`` for a thin small class, ``3d`` for any other, "" when the map
        did not say."""
        if self.geometry is None or self.weight <= 0:
            return ""
        return self.geometry.branch(self.label_sum)

    def bounds(self, s: MapperSettings) -> tuple[np.ndarray, np.ndarray]:
        """Its box: from its supported voxels' centres (:meth:`supported`) trimmed per axis, which the
        median detection box may extend (``boxes_extend``); for an object only ever given
        boxes, the 15th percentile of their min corners to the 85th of their max corners."""
        if not self.measured:
            lo = np.percentile(np.asarray(self.lows), 15.0, axis=0)
            return lo, np.maximum(np.percentile(np.asarray(self.highs), 85.0, axis=0), lo)
        voxels = self._supported_voxels(s)
        P = self.points()[voxels]
        if len(P) >= 20 and s.trim_percentile > 0:
            lo, hi = np.percentile(P, [s.trim_percentile, 100.0 - s.trim_percentile], axis=0)
        else:
            lo, hi = P.min(axis=0), P.max(axis=0)
        # voxel centres, not voxel faces: the extreme surface point lies anywhere in its voxel,
        # so its centre is the unbiased guess (faces add a voxel to every extent); at least one
        # voxel thick
        thin = np.maximum(self.voxel - (hi - lo), 0.0) / 2.0
        lo, hi = lo - thin, hi + thin
        if s.boxes_extend and self.lows:         # every branch's boxes (only the size rule's: val 0.435 -> 0.430)
            lo = np.minimum(lo, np.median(np.asarray(self.lows), axis=0))
            hi = np.maximum(hi, np.median(np.asarray(self.highs), axis=0))
        return self._within_class_size(lo, hi, P, self.counts[voxels], s)

    def _within_class_size(self, lo, hi, P, weights, s: MapperSettings) -> tuple[np.ndarray, np.ndarray]:
        """The box kept, along x and y, within ``size_bound`` times the largest size of its class
        (:meth:`SizeRule.largest`): where it is wider, the window of that width over its points
        that holds the most detections (``weights``: per point, the detections that put it
        there). A 2D mask that ran onto the books beside a book, the table around a bottle,
        the table behind a chair makes a box twice too wide; the object is where most
        detections put it (val 40 frames, fused+propsel day / night 0.455 / 0.471 -> 0.466 /
        0.481, ``2d`` 0.402 -> 0.435 by day). With ``size_prior``, then :meth:`_class_sized`."""
        if self.geometry is None or self.weight <= 0:
            return lo, hi
        width = s.size_bound * self.geometry.largest(self.label_sum)
        lo, hi = lo.copy(), hi.copy()
        if np.isfinite(width):
            for axis in (0, 1):
                if hi[axis] - lo[axis] > width:
                    lo[axis], hi[axis] = _densest_within(lo[axis], hi[axis], P[:, axis], weights, width)
        return self._class_sized(lo, hi, P, weights) if s.size_prior else (lo, hi)

    def _class_sized(self, lo, hi, P, weights) -> tuple[np.ndarray, np.ndarray]:
        """The box's shorter horizontal side no wider than the widest of its class's in the train
        split (the densest window of that width, as above), then each side, the shorter and the
        longer horizontal one and the height, grown about the box's centre to at least the
        smallest of its class's (:meth:`SizeRule.smallest`): what the sensor missed of an object
        (a wine glass's stem, a laptop's base under its lid, a bottle's neck) or what depth
        noise added (a wall clock seen from afar 20 cm thick) is, for a box, its class's size
        range (val layouts 0-8, 40 frames, fused+propsel day / night 0.505 / 0.503 -> 0.524 /
        0.518; the growing alone 0.517 / 0.514, the cut alone 0.512 / 0.508; every mode gains
        about as much)."""
        short = 0 if hi[0] - lo[0] <= hi[1] - lo[1] else 1
        widest = self.geometry.widest_short_side(self.label_sum)
        if np.isfinite(widest) and hi[short] - lo[short] > widest:
            lo[short], hi[short] = _densest_within(lo[short], hi[short], P[:, short], weights, widest)
        smallest = self.geometry.smallest(self.label_sum)[[0, 1, 2] if short == 0 else [1, 0, 2]]
        grow = np.where(np.isfinite(smallest), np.maximum(smallest - (hi - lo), 0.0), 0.0) / 2.0
        return lo - grow, hi + grow

    def cuboid(self, s: MapperSettings) -> tuple[np.ndarray, np.ndarray]:
        """Centroid and extent, recomputed only after new evidence."""
        cache = self._views()
        if "cuboid" not in cache:
            lo, hi = self.bounds(s)
            cache["cuboid"] = ((lo + hi) / 2.0, hi - lo)
        return cache["cuboid"]

    def sample(self, s: MapperSettings, n: int = 64) -> np.ndarray:
        """At most ``n`` of its supported points, evenly spread over its voxels (recomputed only
        after new evidence: every frame's visibility check takes it for every object)."""
        cache = self._views()
        if ("sample", n) not in cache:
            P = self.supported(s)
            cache[("sample", n)] = P if len(P) <= n else P[np.linspace(0, len(P) - 1, n).astype(np.int64)]
        return cache[("sample", n)]

    def existence(self, s: MapperSettings) -> float:
        """P(the object is there) from its hits, each weighed by the frame's best detection score
        of it (a confident detection is stronger evidence; chosen on the validation split over
        counting hits alike), and its misses."""
        prior = math.log(s.prior / (1.0 - s.prior))
        lo = prior + self.hit_weight * s.hit_log_odds + self.misses * s.miss_log_odds
        return 1.0 / (1.0 + math.exp(-max(min(lo, 30.0), -30.0)))

    @property
    def probs(self) -> np.ndarray:
        """Its class distribution given it exists (background included, as the detectors gave it)."""
        p = self.label_sum / max(self.weight, 1e-12)
        return p / max(p.sum(), 1e-12)
