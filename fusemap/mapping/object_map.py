"""The global object map of one job, built from evidence: each object gathers its points, its
label distributions and its existence evidence across frames (:mod:`fusemap.mapping.evidence`).

Per frame (:meth:`ObjectMap.integrate`):

1. **Association**, one-to-one by the Hungarian method: a detection and a map object are
   compatible when they overlap (3D IoU, the smaller box mostly inside the larger, or most of
   the detection's points inside the object's box: a partial view of a large object looks like
   that) and their label distributions agree (Bhattacharyya coefficient). Compatible pairs are
   matched maximising overlap x agreement. A detection left over that lies mostly inside an
   object matched in this frame is a piece of it and joins it; the rest start new objects.
2. **Evidence**: a matched object adds the detection's points, box and score-weighted label
   distribution, and counts a hit; an object the frame saw (:mod:`fusemap.mapping.visibility`,
   from the frame's subsampled depth) and did not detect counts a miss.
3. **Merging**: an object that changed and a neighbour whose points lie mostly inside it (or it
   in them), with agreeing labels, are one object seen in pieces (a long table seen one part at
   a time): they merge. So do two objects of a large class lying side by side when the box
   around both is no larger than their class gets (``class_sizes.json``, from the train split's
   ground truth): the halves of a conference table, not two chairs. Objects whose existence
   fell near zero are removed.

At end of stream (:meth:`ObjectMap.finish`) every pair is checked for merging once more and
objects whose existence is below ``min_existence`` are pruned; the map keeps (and saves) the
announced frames it completed without, :attr:`ObjectMap.missing`. The reported distribution of an
object puts its non-existence share on ``background``: ``e * p' + (1 - e) * background``, where
``p'`` is its class distribution sharpened by ``label_sharpness`` (:func:`sharpen`).

State is bounded per object (voxels, recent boxes, sightings), so the map and its saved file
grow with the number of objects, not with the number of frames; the work per frame grows with
the objects near the frame's detections and view, not with the map: each step looks only at what
a spatial index of the objects' boxes returns (:mod:`fusemap.mapping.spatial`). A frame
integrated twice (same seq) counts once. The map depends a little on the order frames arrive in
(several workers, re-sent frames); the frames' seqs, not their arrival, decide provenance order.

Provenance (for people looking at the map; it never changes the numbers): each object keeps,
bounded, the frames that observed it with the branch of each detection (``2d``, ``3d`` or
``both``) and counts per branch; the map keeps the camera pose of every integrated frame it was
given (bounded), the job's trajectory.
"""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fusemap.mapping.evidence import MapperSettings, SizeRule, TrackedObject, box_grid
from fusemap.mapping.spatial import BoxIndex, frustum_bounds
from fusemap.mapping.visibility import seen_objects, visible_points
from fusemap.ops.assignment import linear_sum_assignment
from fusemap.ops.geometry import cuboid_volume, intersection_volume, iou_matrix, voxel_keys
from fusemap.types import CLASS_LIST, Cuboids, DepthView, MapObjects, top_labels
from fusemap.types.units import depth_sigma

BRANCHES = ("2d", "3d", "both")        # fusion's provenance of a detection


class MapChange(NamedTuple):
    """What one frame did to the map: ids of objects that changed, that are new, that are gone."""
    changed: list
    new: list
    removed: list


def agreement(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(A, B) Bhattacharyya coefficients between rows of p (A, C) and q (B, C)."""
    return np.sqrt(np.clip(p, 0, None)) @ np.sqrt(np.clip(q, 0, None)).T


def sharpen(p: np.ndarray, power: float, background: int | None = None) -> np.ndarray:
    """The class shares of a distribution raised to ``power`` and renormalised to the mass they
    had; the ``background`` share (when given) stays as it is. An object's distribution is the
    score-weighted average of its detections' distributions, and averaging flattens: frames that
    agree on a chair still report it at the single detections' confidence."""
    out = np.array(p, np.float64)
    cls = np.ones(len(out), bool)
    if background is not None:
        cls[background] = False
    mass = out[cls].sum()
    if power == 1.0 or mass <= 0:
        return out
    q = out[cls] ** power
    out[cls] = q / max(q.sum(), 1e-300) * mass
    return out


def overlap(ca, ea, cb, eb) -> np.ndarray:
    """(A, B) intersection over the smaller volume (0 where that is empty): the share of the
    smaller box inside the larger, never below their IoU; above 0 exactly where they intersect."""
    inter = intersection_volume(ca, ea, cb, eb)
    small = np.minimum(cuboid_volume(ea)[:, None], cuboid_volume(eb)[None, :])
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(small > 0, inter / small, 0.0)


def side_by_side(ca, ea, cb, eb, gap: float, fill: float) -> float:
    """Two boxes as two pieces of one: the size of the box around both (its longer horizontal
    side, metres) when their footprints are at most ``gap`` apart, their heights overlap by most
    of the lower one and their footprints fill at least ``fill`` of the footprint around both (two
    halves of a table top, not a chair beside a table's corner); 0 when they are not."""
    la, ha, lb, hb = ca - ea / 2, ca + ea / 2, cb - eb / 2, cb + eb / 2
    if np.any(np.maximum(la - hb, lb - ha)[:2] > gap):
        return 0.0
    if min(ha[2], hb[2]) - max(la[2], lb[2]) < 0.5 * min(ea[2], eb[2]):
        return 0.0
    lo, hi = np.minimum(la, lb)[:2], np.maximum(ha, hb)[:2]
    inter = np.prod(np.clip(np.minimum(ha, hb)[:2] - np.maximum(la, lb)[:2], 0.0, None))
    around = float(np.prod(hi - lo))
    if around <= 0 or (ea[0] * ea[1] + eb[0] * eb[1] - inter) / around < fill:
        return 0.0
    return float(np.max(hi - lo))


def share_inside(points: np.ndarray, centroid: np.ndarray, extent: np.ndarray, margin: float = 0.0) -> float:
    """The share of (K, 3) points inside a box grown by ``margin`` on every side."""
    if not len(points):
        return 0.0
    half = extent / 2.0 + margin
    return float(np.mean(np.all(np.abs(points - centroid) <= half, axis=1)))


def shared_voxels(a: TrackedObject, b: TrackedObject) -> float:
    """The share of the smaller object's voxels the other holds too (on the coarser grid)."""
    if not len(a.keys) or not len(b.keys):
        return 0.0
    voxel = max(a.voxel, b.voxel)
    ka, kb = (np.unique(voxel_keys(o.points(), voxel)) for o in (a, b))
    return len(np.intersect1d(ka, kb, assume_unique=True)) / min(len(ka), len(kb))


SIGMA_DIGITS = 4          # depth sigmas are kept to 0.1 mm (decimal digits of a metre), as saved
SIGMA_UNKNOWN = 65535     # the saved units of a sigma not known


class _Detection(NamedTuple):
    centroid: np.ndarray
    extent: np.ndarray
    probs: np.ndarray
    score: float
    branch: str | None
    points: np.ndarray
    has_points: bool                   # False: ``points`` is a grid over the box
    sigma: np.ndarray | None           # per point, its depth noise from its camera (None: not known)


def _detections(det: Cuboids, s: MapperSettings, T_map_cam: np.ndarray | None = None) -> list[_Detection]:
    """The detections the map takes (score at least ``min_score``, no zero extent); with the
    frame's camera pose, each point's depth noise (:func:`depth_sigma` at its z-depth)."""
    keep = (det.scores >= s.min_score) & np.all(det.extents > 0, axis=1)
    out = []
    for i in np.flatnonzero(keep):
        c, e = det.centroids[i], det.extents[i]
        pts = det.points[i]
        has = pts is not None and len(pts) > 0
        points = np.asarray(pts, np.float64) if has else box_grid(c, e)
        sigma = None
        if has and T_map_cam is not None:
            z = (points - T_map_cam[:3, 3]) @ T_map_cam[:3, 2]          # z-depth in the camera
            sigma = np.round(depth_sigma(np.maximum(z, 0.0), *s.depth_noise), SIGMA_DIGITS)
        out.append(_Detection(c, e, det.probs[i].astype(np.float64), float(det.scores[i]), str(det.provenance[i]),
                              points, has, sigma))
    return out


class ObjectMap:
    """The map of one job. Feed it each frame's detections with :meth:`integrate`.

    Each per-frame step looks only at the objects a :class:`BoxIndex` over their boxes (the
    cuboid and the visibility sample's bounds) returns for the frame's detections, its view's
    frustum or a merge candidate's neighbourhood: a prefilter that drops only pairs the exact
    gates would refuse, so the map is the same as comparing every pair (``use_index = False``
    does that, for the tests that prove it)."""

    use_index = True                       # False: every step looks at every object (the reference)

    def __init__(self, job: str, class_list=CLASS_LIST, settings: MapperSettings | None = None):
        self.job = job
        self.class_list = tuple(class_list)
        self.settings = settings or MapperSettings()
        self.objects: dict[int, TrackedObject] = {}
        self.next_id = 1
        self.frames = 0
        self.seqs: set[int] = set()
        self.complete = False
        self.missing: list[int] | None = None   # the announced seqs it completed without (None: not known)
        self.poses: dict[int, list] = {}   # seq -> the camera pose T_map_cam's top 3 rows (12 floats)
        self._background = self.class_list.index("background") if "background" in self.class_list else None
        self.geometry = SizeRule(self.class_list)      # whose points make an object's box
        self._changes: set[int] = set()    # ids of objects added, changed or removed since mark_saved()
        self._index = BoxIndex()             # the objects' boxes, for the steps that look near something
        self._stale: set[int] = set()        # ids whose box may have changed since indexed
        self._unsure: set[int] = set()       # ids whose existence may have changed since the last drop

    # -- updates -----------------------------------------------------------------------------
    def integrate(self, seq: int, detections: Cuboids, pose=None, view: DepthView | None = None,
                  selected: bool = False) -> MapChange:
        """Add one frame's map-frame detections, with the camera's pose ``T_map_cam`` (4x4) and
        the frame's subsampled depth ``view`` when known (without a view no object counts a
        miss). ``selected``: the frame's fusion selected proposals (``fused+propsel``) with the
        2D branch's result at hand, so its lone 3D detections went unconfirmed; an object no 2D
        proposal confirms in any frame is dropped at the end (:meth:`finish`). A frame already
        integrated (same seq) is ignored, so a frame computed twice counts once. Detections over
        another class list raise ValueError."""
        if tuple(detections.class_list) != self.class_list:
            raise ValueError(f"detections are over a class list of {len(detections.class_list)} classes, "
                             f"the map's has {len(self.class_list)}")
        if seq in self.seqs:
            return MapChange([], [], [])
        self.seqs.add(int(seq))
        self.frames += 1
        self._sync()
        if pose is not None:
            self._add_pose(int(seq), pose)
        camera = np.asarray(pose, np.float64) if pose is not None else view.camera.T_map_cam if view is not None else None
        changed, new, added = self._associate(int(seq), _detections(detections, self.settings, camera), selected)
        touched = set(changed) | set(new)
        missed = []
        if view is not None:
            self._note_support(view, added)
            missed = self._count_misses(int(seq), view, touched)
        removed = self._merge(sorted(touched))
        removed += self._drop_dead()
        self._changes.update(touched, missed, removed)
        changed = sorted((set(changed) | set(missed)) - set(removed) - set(new))
        return MapChange(changed, sorted(set(new) - set(removed)), sorted(set(removed)))

    # -- the spatial index -------------------------------------------------------------------
    def _sync(self) -> None:
        """Index the objects the map gained and forget those it lost other than by its own steps
        (a load, a store, a caller's edit): a set difference of the ids, only when the index
        holds another number of objects than the map."""
        self._flush()
        if len(self._index) == len(self.objects):
            return
        for i in self._index.ids() - self.objects.keys():
            self._index.discard(i)
        new = self.objects.keys() - self._index.ids()
        self._stale |= new
        self._unsure |= new

    def _flush(self) -> None:
        """Re-index the objects whose evidence changed since they were indexed."""
        for i in self._stale:
            if i in self.objects:
                self._index.put(i, *self._reach(self.objects[i]))
            else:
                self._index.discard(i)
        self._stale.clear()

    def _touch(self, i: int) -> None:
        """Object ``i``'s evidence changed: its box and its existence may have."""
        self._stale.add(i)
        self._unsure.add(i)

    def _near(self, lo: np.ndarray, hi: np.ndarray) -> list[int]:
        """The ids, ascending (the map's order: ids only grow), of the objects whose indexed box
        (:meth:`_reach`) meets ``lo``..``hi``."""
        self._flush()
        return self._index.query(lo, hi)

    def _reach(self, obj: TrackedObject) -> tuple[np.ndarray, np.ndarray]:
        """The box around an object's cuboid and the points a view's visibility check samples."""
        c, e = obj.cuboid(self.settings)
        lo, hi = c - e / 2.0, c + e / 2.0
        P = obj.sample(self.settings)
        if len(P):
            lo, hi = np.minimum(lo, P.min(axis=0)), np.maximum(hi, P.max(axis=0))
        return lo, hi

    def _add_pose(self, seq: int, pose) -> None:
        T = np.asarray(pose, np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"a camera pose must be a finite 4x4 matrix, got shape {T.shape}")
        self.poses[seq] = T[:3].reshape(-1).tolist()
        if len(self.poses) > self.settings.poses:          # keep the latest frames' poses
            for old in sorted(self.poses)[: len(self.poses) - self.settings.poses]:
                del self.poses[old]

    def _cuboids(self, ids) -> tuple[np.ndarray, np.ndarray]:
        if not ids:
            return np.zeros((0, 3)), np.zeros((0, 3))
        c, e = zip(*(self.objects[i].cuboid(self.settings) for i in ids))
        return np.array(c), np.array(e)

    def _note_support(self, view: DepthView, added: dict) -> None:
        """The objects this frame detected: their voxels the frame saw count as seen."""
        for i, keys in added.items():
            obj = self.objects[i]
            visible, _ = visible_points(obj.points(), view, self.settings.occlusion_margin)
            obj.saw(visible, np.isin(obj.keys, voxel_keys(np.concatenate(keys), obj.voxel)))

    def _associate(self, seq: int, dets: list[_Detection], selected: bool = False) -> tuple[list[int], list[int], dict]:
        """Match the detections to objects (new ones for the rest); returns the ids changed,
        the ids new and, per object, the points this frame gave it."""
        s = self.settings
        if self.use_index and dets:                         # only an object a detection's box meets can pass
            ids = sorted(set().union(*(self._near(d.centroid - d.extent / 2, d.centroid + d.extent / 2) for d in dets)))
        else:
            ids = list(self.objects)
        matched: dict[int, int] = {}                        # detection -> object id
        if ids and dets:
            mc, me = self._cuboids(ids)
            dc, de = np.array([d.centroid for d in dets]), np.array([d.extent for d in dets])
            geo = iou_matrix(dc, de, mc, me)
            touching = intersection_volume(dc, de, mc, me) > 0
            for r, col in zip(*np.nonzero(touching)):       # a view of a known part of the object
                geo[r, col] = max(geo[r, col], self._within(dets[r], self.objects[ids[col]], mc[col], me[col]))
            agree = agreement(np.array([d.probs for d in dets]), np.array([self.objects[i].probs for i in ids]))
            compatible = (geo >= s.min_overlap) & (agree >= s.min_agreement)
            rows, cols = linear_sum_assignment(np.where(compatible, geo * agree, 0.0), maximize=True)
            matched = {int(r): ids[c] for r, c in zip(rows, cols) if compatible[r, c]}
            # pieces of an object matched in this frame (a piece joins a matched object, so the
            # matched objects stay the same while pieces are added)
            is_host = np.isin(np.array(ids), list(matched.values())) & compatible
            is_host &= (geo >= s.merge_overlap) & (agree >= s.merge_agreement)
            score = geo * agree
            for r in range(len(dets)):
                if r in matched:
                    continue
                hosts = np.flatnonzero(is_host[r])
                if len(hosts):
                    matched[r] = ids[int(hosts[np.argmax(score[r, hosts])])]
        changed, new, added = [], [], {}
        for r, d in enumerate(dets):
            if r in matched:
                obj = self.objects[matched[r]]
                changed.append(obj.id)
            else:
                obj = self._new_object(seq)
                new.append(obj.id)
            self._observe(obj, seq, d)
            obj.unconfirmed += int(selected and d.branch == "3d")
            added.setdefault(obj.id, []).append(d.points)
        return sorted(set(changed)), new, added

    @staticmethod
    def _within(d: _Detection, obj: TrackedObject, c: np.ndarray, e: np.ndarray) -> float:
        """How much of a detection lies within the object: the share of its points inside the
        object's box; for a detection without points, how much of the smaller box is inside
        the other."""
        if d.has_points:
            return share_inside(d.points, c, e, obj.voxel)
        return float(overlap(d.centroid[None], d.extent[None], c[None], e[None])[0, 0])

    def _new_object(self, seq: int) -> TrackedObject:
        obj = TrackedObject(self.next_id, np.zeros(0, np.int64), self.settings.voxel, [], [],
                            np.zeros(len(self.class_list)), 0.0, 0, seq, seq, geometry=self.geometry)
        self.objects[obj.id] = obj
        self.next_id += 1
        return obj

    def _observe(self, obj: TrackedObject, seq: int, d: _Detection) -> None:
        s = self.settings
        self._touch(obj.id)
        obj.add_points(d.points, s, branch=self._geometry_of(d) if d.has_points else None, sigma=d.sigma)
        obj.measured = obj.measured or d.has_points
        obj.add_box(d.centroid - d.extent / 2, d.centroid + d.extent / 2, s)
        obj.label_sum = obj.label_sum + d.score * d.probs
        obj.weight += d.score
        obj.observations += 1
        obj.first_seq, obj.last_seq = min(obj.first_seq, seq), max(obj.last_seq, seq)
        if obj.last_hit != seq:                             # one hit per frame, however many pieces
            obj.hits += 1
            obj.last_hit, obj.last_score = seq, 0.0
        obj.hit_weight += max(d.score - obj.last_score, 0.0)  # weighed by the frame's best detection of it
        obj.last_score = max(obj.last_score, d.score)
        self._sighted(obj, [[seq, d.branch]])
        if d.branch is not None:
            obj.branch_counts[d.branch] = obj.branch_counts.get(d.branch, 0) + 1

    def _geometry_of(self, d: _Detection) -> str | None:
        """Whose geometry a detection carries: its branch's, or for one both branches found, the
        size rule's on its label (as fusion chose); None when its provenance is not known."""
        if d.branch == "both":
            return self.geometry.branch(d.probs)
        return d.branch if d.branch in ("3d", "2d") else None

    def _count_misses(self, seq: int, view: DepthView, detected: set) -> list[int]:
        """The objects the frame saw and did not detect count a miss; only one whose sampled
        points meet the view's frustum (:func:`frustum_bounds`) can have been seen."""
        if self.use_index:
            bounds = frustum_bounds(view, self.settings.occlusion_margin)
            near = [] if bounds is None else self._near(*bounds)
            others = [o for o in map(self.objects.__getitem__, near) if o.id not in detected and o.last_hit != seq]
        else:
            others = [o for i, o in self.objects.items() if i not in detected and o.last_hit != seq]
        missed = [o for o, seen in zip(others, seen_objects(others, view, self.settings)) if seen]
        for o in missed:
            o.misses += 1
            self._unsure.add(o.id)
        return [o.id for o in missed]

    def _sighted(self, obj: TrackedObject, sightings: list) -> None:
        """Add (seq, branch) sightings, keeping the latest ``settings.sightings`` by seq."""
        merged = obj.sightings + sightings
        if sightings and obj.sightings and sightings[0][0] < obj.sightings[-1][0]:
            merged.sort(key=lambda x: x[0])
        obj.sightings = merged[-self.settings.sightings:]

    # -- merging and pruning -----------------------------------------------------------------
    def _mergeable(self, a: TrackedObject, b: TrackedObject, iou: float) -> bool:
        """Same top label, agreeing distributions, and ``iou`` (:func:`overlap`: the smaller
        box's share inside the larger, so the side of a table seen alone joins the table seen
        from above) or most of one's voxels shared with the other, or, for a large class, the
        two lie side by side (:meth:`_pieces`)."""
        s = self.settings
        pa, pb = a.probs[None], b.probs[None]
        if top_labels(pa, self.class_list)[0] != top_labels(pb, self.class_list)[0]:
            return False
        if agreement(pa, pb)[0, 0] < s.merge_agreement:
            return False
        if iou >= s.merge_overlap:
            return True
        return shared_voxels(a, b) >= s.merge_overlap or self._pieces(a, b)

    def _pieces(self, a: TrackedObject, b: TrackedObject) -> bool:
        """Two objects of a large class that lie side by side (:func:`side_by_side`) and together
        are no larger than ``size_bound`` times their class's largest size: the 3D branch sees a
        long table between the chairs and the things on it as pieces that neither contain nor
        share voxels with each other; two chairs side by side would make a chair twice too wide
        (val 40 frames, fused+propsel day / night 0.442 / 0.458 -> 0.455 / 0.471; without the size
        bound the 2d map's adjacent chairs merge, 0.400 -> 0.384 by day)."""
        s = self.settings
        if not self.geometry.is_large(a.label_sum):
            return False
        largest = self.geometry.largest(a.label_sum)
        if not np.isfinite(largest):
            return False
        size = side_by_side(*a.cuboid(s), *b.cuboid(s), s.piece_gap, s.piece_fill)
        return 0.0 < size <= s.size_bound * largest

    def _merge(self, candidates) -> list[int]:
        """Merge each of ``candidates`` with the objects it is a piece of; the ids merged away.

        The cuboids of all objects are gathered once, and a row is updated when its object
        absorbs another, so a candidate costs one vectorised overlap against the others (not a
        pass over every object's cuboid): the same merges, in the same order, as checking each
        candidate against a fresh list of the others."""
        removed: list[int] = []
        if self.use_index:
            return self._merge_near(candidates)
        order = list(self.objects)                          # the map's order; merging only deletes
        if len(order) < 2:
            return removed
        row = {j: k for k, j in enumerate(order)}
        order_ids = np.array(order)
        oc, oe = self._cuboids(order)
        alive = np.ones(len(order), bool)
        for i in candidates:
            if i not in self.objects:
                continue
            others = alive.copy()
            others[row[i]] = False
            rows = np.flatnonzero(others)
            if not len(rows):
                break
            ids = order_ids[rows]
            a = self.objects[i]
            ca, ea = a.cuboid(self.settings)
            geo = overlap(ca[None], ea[None], oc[rows], oe[rows])[0]
            gap = self.settings.piece_gap                    # boxes grown by it meet every box that touches
            near = intersection_volume(ca[None], ea[None] + gap, oc[rows], oe[rows] + gap)[0]
            for k in np.flatnonzero(near > 0):                # the objects it touches or nearly does
                b = self.objects.get(int(ids[k]))
                if b is None or i not in self.objects or not self._mergeable(self.objects[i], b, geo[k]):
                    continue
                keep, gone = (self.objects[i], b) if self.objects[i].observations >= b.observations else (b, self.objects[i])
                keep.absorb(gone, self.settings)
                self._sighted(keep, [list(x) for x in gone.sightings])
                del self.objects[gone.id]
                removed.append(gone.id)
                self._changes.update((keep.id, gone.id))
                alive[row[gone.id]] = False
                oc[row[keep.id]], oe[row[keep.id]] = keep.cuboid(self.settings)
                if gone.id == i:
                    break
        return removed

    def _merge_near(self, candidates) -> list[int]:
        """:meth:`_merge` over the objects the index returns near each candidate (its box grown
        by ``piece_gap``, the reach of the widest gate): the same merges in the same order, each
        candidate's neighbours taken in the map's order from their current cuboids (which are
        the ones :meth:`_merge` keeps updated)."""
        removed: list[int] = []
        s = self.settings
        gap = s.piece_gap
        for i in candidates:
            if len(self.objects) < 2:
                break
            if i not in self.objects:
                continue
            a = self.objects[i]
            ca, ea = a.cuboid(s)
            ids = [j for j in self._near(ca - ea / 2 - gap, ca + ea / 2 + gap) if j != i]
            if not ids:
                continue
            oc, oe = self._cuboids(ids)
            geo = overlap(ca[None], ea[None], oc, oe)[0]
            near = intersection_volume(ca[None], ea[None] + gap, oc, oe + gap)[0]
            for k in np.flatnonzero(near > 0):
                b = self.objects.get(ids[k])
                if b is None or i not in self.objects or not self._mergeable(self.objects[i], b, geo[k]):
                    continue
                keep, gone = (self.objects[i], b) if self.objects[i].observations >= b.observations else (b, self.objects[i])
                keep.absorb(gone, s)
                self._sighted(keep, [list(x) for x in gone.sightings])
                del self.objects[gone.id]
                self._index.discard(gone.id)
                removed.append(gone.id)
                self._changes.update((keep.id, gone.id))
                self._touch(keep.id)
                if gone.id == i:
                    break
        return removed

    def _drop_dead(self) -> list[int]:
        """Remove the objects whose existence fell below ``drop_existence``; with the index, only
        those whose existence changed since the last check (the others passed it then)."""
        if self.use_index:
            unsure = [i for i in sorted(self._unsure) if i in self.objects]
            self._unsure.clear()
        else:
            unsure = list(self.objects)
        dead = [i for i in unsure if self.objects[i].existence(self.settings) < self.settings.drop_existence]
        for i in dead:
            del self.objects[i]
            self._index.discard(i)
        return dead

    def finish(self, missing=None) -> list[int]:
        """End of stream: merge the pieces of objects, prune objects that probably are not
        there (existence below ``min_existence``) and, under proposal selection, those no 2D
        proposal confirmed in any frame (:attr:`TrackedObject.never_confirmed`: a 3D proposal
        alone in one frame may be an object the 2D branch missed there, one alone in every frame
        is not); returns the ids no longer in the map.
        ``missing``: the announced seqs the map completes without (kept, ascending, in
        :attr:`missing`; None when not known)."""
        before = set(self.objects)
        self._sync()
        self._merge(sorted(self.objects, key=lambda i: -self.objects[i].observations))
        for i in [i for i, o in self.objects.items()
                  if o.existence(self.settings) < self.settings.min_existence or o.never_confirmed]:
            del self.objects[i]
            self._changes.add(i)
        self.complete = True
        self.missing = None if missing is None else sorted(int(q) for q in missing)
        return sorted(before - set(self.objects))

    # -- views -------------------------------------------------------------------------------
    def _reported_probs(self, obj: TrackedObject) -> np.ndarray:
        p = sharpen(obj.probs, self.settings.label_sharpness, self._background)
        if self._background is None:
            return p
        e = obj.existence(self.settings)
        out = e * p
        out[self._background] += 1.0 - e
        return out

    def snapshot(self, ids=None) -> MapObjects:
        """The map's objects (or those of ``ids`` still in the map), by id."""
        chosen = sorted(self.objects if ids is None else set(ids) & set(self.objects))
        if not chosen:
            return MapObjects.empty(self.class_list)
        objs = [self.objects[i] for i in chosen]
        centroids, extents = self._cuboids(chosen)
        return MapObjects(centroids, extents, np.array([self._reported_probs(o) for o in objs], np.float32),
                          np.ones(len(objs), np.float32), class_list=self.class_list, ids=np.array(chosen),
                          observations=[o.observations for o in objs], first_seq=[o.first_seq for o in objs],
                          last_seq=[o.last_seq for o in objs])

    def object_map(self) -> dict:
        """The BenchBot ``object_map`` results document."""
        return self.snapshot().object_map()

    def existence(self, ids=None) -> dict[int, float]:
        """P(exists) of the objects (or those of ``ids`` still in the map), by id."""
        chosen = sorted(self.objects if ids is None else set(ids) & set(self.objects))
        return {i: self.objects[i].existence(self.settings) for i in chosen}

    def object_points(self, object_id: int) -> np.ndarray:
        """(K, 3) the points (voxel centres) an object has gathered."""
        return self.objects[object_id].points()

    def provenance(self, ids=None) -> dict[int, dict]:
        """Where the objects (or those of ``ids`` still in the map) came from, by id:
        ``sightings`` (the latest [seq, branch] pairs, by seq; branch None where unknown) and
        ``branch_counts`` (observations per branch of :data:`BRANCHES`)."""
        chosen = sorted(self.objects if ids is None else set(ids) & set(self.objects))
        return {i: {"sightings": [list(x) for x in self.objects[i].sightings],
                    "branch_counts": {b: int(self.objects[i].branch_counts.get(b, 0)) for b in BRANCHES}}
                for i in chosen}

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """The camera poses the map was given: seqs (K,) int64 and poses (K, 4, 4), by seq."""
        seqs = sorted(self.poses)
        poses = np.zeros((len(seqs), 4, 4))
        poses[:, 3, 3] = 1.0
        if seqs:
            poses[:, :3, :] = np.array([self.poses[q] for q in seqs]).reshape(-1, 3, 4)
        return np.array(seqs, np.int64), poses

    def pose(self, seq: int) -> np.ndarray | None:
        """The camera pose of frame ``seq`` (4x4), when the map has it."""
        row = self.poses.get(int(seq))
        return None if row is None else np.vstack([np.array(row).reshape(3, 4), [0.0, 0.0, 0.0, 1.0]])

    # -- persistence -------------------------------------------------------------------------
    def changes(self) -> set[int]:
        """The ids of the objects added, changed or removed (those no longer in :attr:`objects`)
        since :meth:`mark_saved`: what a store must write to catch up with the map."""
        return set(self._changes)

    def mark_saved(self, ids=None) -> None:
        """The objects of ``ids`` (all when None) are saved as they are now."""
        if ids is None:
            self._changes.clear()
        else:
            self._changes.difference_update(ids)

    def to_dict(self) -> dict:
        return {"job": self.job, "class_list": list(self.class_list), "next_id": self.next_id, "frames": self.frames,
                "seqs": sorted(self.seqs), "complete": self.complete, "missing": self.missing,
                "poses": {str(k): v for k, v in self.poses.items()},
                "objects": [_object_dict(o) for o in self.objects.values()]}

    @classmethod
    def from_dict(cls, d: dict, settings: MapperSettings | None = None) -> "ObjectMap":
        m = cls(d["job"], d["class_list"], settings)
        m.next_id, m.frames, m.seqs, m.complete = int(d["next_id"]), int(d["frames"]), set(d["seqs"]), bool(d["complete"])
        m.poses = {int(k): [float(x) for x in v] for k, v in d.get("poses", {}).items()}
        missing = d.get("missing")                          # maps saved before it was kept: not known
        m.missing = None if missing is None else [int(q) for q in missing]
        for o in d["objects"]:
            obj = _object_from_dict(o, m.settings, m.geometry)
            m.objects[obj.id] = obj
        return m

    def save(self, path: str | os.PathLike) -> None:
        """Write atomically (temporary file, then rename), so a crash never leaves half a map."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_dict()))
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike, settings: MapperSettings | None = None) -> "ObjectMap":
        return cls.from_dict(json.loads(Path(path).read_text()), settings)


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.asarray(a, "<i8").tobytes()).decode("ascii")


def _from_b64(text: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(text), "<i8").astype(np.int64)


def _b64_sigma(sigma: np.ndarray) -> str:
    """Depth sigmas (multiples of 0.1 mm, :data:`SIGMA_DIGITS`; inf: not known) as uint16 units."""
    sigma = np.asarray(sigma, np.float64)
    known = np.isfinite(sigma)
    units = np.full(len(sigma), SIGMA_UNKNOWN, "<u2")
    units[known] = np.minimum(np.rint(sigma[known] * 10.0 ** SIGMA_DIGITS), SIGMA_UNKNOWN - 1)
    return base64.b64encode(units.tobytes()).decode("ascii")


def _from_b64_sigma(text: str) -> np.ndarray:
    units = np.frombuffer(base64.b64decode(text), "<u2").astype(np.float64)
    return np.where(units == SIGMA_UNKNOWN, np.inf, units / 10.0 ** SIGMA_DIGITS)


def _object_dict(o: TrackedObject) -> dict:
    return {"id": o.id, "keys": _b64(o.keys), "counts": _b64(o.counts), "seen": _b64(o.seen), "held": _b64(o.held), "sigma": _b64_sigma(o.sigma), "voxel": o.voxel,
            "lows": o.lows, "highs": o.highs, "label_sum": o.label_sum.tolist(), "weight": o.weight,
            "observations": o.observations, "first_seq": o.first_seq, "last_seq": o.last_seq, "hits": o.hits,
            "misses": o.misses, "last_hit": o.last_hit, "hit_weight": o.hit_weight, "last_score": o.last_score, "measured": o.measured, "sightings": o.sightings, "branch_counts": o.branch_counts,
            "unconfirmed": o.unconfirmed}


def _object_from_dict(o: dict, s: MapperSettings, geometry: SizeRule | None = None) -> TrackedObject:
    """One saved object (``geometry``: its map's :attr:`ObjectMap.geometry`); a map saved before
    objects kept points gets a grid over its boxes, one saved before they kept whose points
    they were, none of their points preferred by the size rule."""
    obj = TrackedObject(int(o["id"]), np.zeros(0, np.int64), float(o.get("voxel", s.voxel)),
                        [list(map(float, x)) for x in o["lows"]], [list(map(float, x)) for x in o["highs"]],
                        np.array(o["label_sum"], np.float64), float(o["weight"]), int(o["observations"]),
                        int(o["first_seq"]), int(o["last_seq"]), hits=int(o.get("hits", o["observations"])),
                        misses=int(o.get("misses", 0)), last_hit=int(o.get("last_hit", o["last_seq"])),
                        sightings=[[int(q), b] for q, b in o.get("sightings", [])],
                        branch_counts={str(b): int(n) for b, n in o.get("branch_counts", {}).items()},
                        unconfirmed=int(o.get("unconfirmed", 0)))       # older maps: none counted
    obj.measured = bool(o.get("measured", False))
    obj.geometry = geometry
    obj.hit_weight = float(o.get("hit_weight", obj.hits))        # older maps: every hit counted whole
    obj.last_score = float(o.get("last_score", 1.0))
    if "keys" in o:
        obj.keys, obj.counts, obj.seen = _from_b64(o["keys"]), _from_b64(o["counts"]), _from_b64(o["seen"])
        obj.held = _from_b64(o["held"]).reshape(-1, 2) if "held" in o else np.zeros((len(obj.keys), 2), np.int64)
        obj.sigma = _from_b64_sigma(o["sigma"]) if "sigma" in o else np.full(len(obj.keys), np.inf)   # older maps: not known
    else:
        for lo, hi in zip(obj.lows, obj.highs):
            lo, hi = np.array(lo), np.array(hi)
            obj.add_points(box_grid((lo + hi) / 2, hi - lo), s)
    return obj
