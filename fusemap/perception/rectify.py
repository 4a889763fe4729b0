"""Algorithm 1 of the paper, and RVSU's depthseg+2d baseline: 2D instances to map-frame cuboids.

- :func:`rectify_instances` (Algorithm 1): for each 2D instance, the mask's pixels with depth
  become camera-frame points, depth segmentation keeps the object's own points (the table behind
  a cup, the wall behind a monitor are dropped), and the points' axis-aligned box in the map
  frame (through ``T_map_cam``) is the instance's cuboid. A large object's mask also keeps its
  unsegmented pixels: the pieces depth segmentation found too small to be segments are mostly
  the object's own (a table's top seen at a grazing angle, cut up by what stands on it).
- :func:`depthseg_labelled` (depthseg+2d): depth-segmentation segments, each labelled by the 2D
  mask it overlaps most; the segments of one mask are one object; a mask that labels no
  segment (an object too small to be one) takes its pixels near its median depth, as in
  Algorithm 1.
"""

from __future__ import annotations

import numpy as np

from fusemap.ops.geometry import transform_points, voxel_downsample
from fusemap.perception.depthseg import DepthSegmentation, mask_object_pixels
from fusemap.types import LARGE_CLASSES, Cuboids, Instances2D


def fit_box(points: np.ndarray, trim_percentile: float) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and extent of the points' axis-aligned box, each axis trimmed by the percentile
    (when there are at least 20 points); extents are at least 1 mm."""
    trim = trim_percentile > 0 and len(points) >= 20
    lo = np.percentile(points, trim_percentile, axis=0) if trim else points.min(axis=0)
    hi = np.percentile(points, 100 - trim_percentile, axis=0) if trim else points.max(axis=0)
    return (lo + hi) / 2.0, np.maximum(hi - lo, 1e-3)


POINT_VOXEL = 0.02      # metres: the grid a detection's points are thinned to before they travel


def box_points(points: np.ndarray, centroid: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """The points inside the fitted (trimmed) box, thinned to one a ``POINT_VOXEL`` voxel."""
    inside = np.all(np.abs(points - centroid) <= extent / 2 + 1e-9, axis=1)
    return voxel_downsample(points[inside], POINT_VOXEL)


def _cuboids(rows: list[tuple], class_list) -> Cuboids:
    """Cuboids of provenance ``2d`` from (centroid, extent, probs, score, support, points) rows."""
    if not rows:
        return Cuboids.empty(class_list)
    centroids, extents, probs, scores, support, points = zip(*rows)
    return Cuboids(np.array(centroids), np.array(extents), np.array(probs, np.float32), np.array(scores, np.float32),
                   np.full(len(rows), "2d"), np.array(support, np.int64), class_list, list(points))


SMALL_DEPTH_BAND = 0.06     # relative: the object's pixels lie this close to the mask's median depth


def mask_depth_pixels(seg: DepthSegmentation, mask) -> np.ndarray:
    """The object pixels of a mask that holds no depth segment of its own (an object too small
    to be a segment, a cup or a phone, since depth segmentation drops segments under
    ``min_pixels``; or the flat face of one taken for a wall): the mask's pixels with a return
    within ``SMALL_DEPTH_BAND`` of their median depth, so what the mask's rim catches of the
    table below or the wall behind stays out. Flat indices."""
    pixels = np.flatnonzero(np.asarray(mask, bool).ravel() & seg.valid.ravel())
    if not len(pixels):
        return pixels
    z = seg.points_cam.reshape(-1, 3)[pixels, 2]
    median = np.median(z)
    return pixels[np.abs(z - median) <= SMALL_DEPTH_BAND * median]


def rectify_instances(seg: DepthSegmentation, instances: Instances2D, min_points: int,
                      trim_percentile: float) -> Cuboids:
    """Algorithm 1 for every instance: crop, depth segmentation, fit box (map frame). The mask of
    a large class (``LARGE_CLASSES``) keeps its unsegmented pixels with depth as well: depth
    segmentation drops pieces under its ``min_pixels``, and a large object seen at a grazing
    angle or cut up by what stands on it is mostly such pieces, while a small object's mask rim
    would catch the table below. A mask whose segments give fewer than ``min_points`` object
    points takes its pixels near its median depth (:func:`mask_depth_pixels`); instances with
    fewer than ``min_points`` even so are left out."""
    rows = []
    large = [instances.class_list[k] in LARGE_CLASSES for k in instances.labels]
    unsegmented = (seg.labels == 0) & seg.valid
    for mask, probs, score, is_large in zip(instances.masks, instances.probs, instances.scores, large):
        own = mask_object_pixels(seg, mask)
        if is_large:
            own |= np.asarray(mask, bool) & unsegmented
        pixels = np.flatnonzero(own)
        if len(pixels) < min_points:
            pixels = mask_depth_pixels(seg, mask)
        if len(pixels) >= min_points:
            rows.append(_pixels_row(seg, pixels, probs, score, trim_percentile))
    return _cuboids(rows, instances.class_list)


def _pixels_row(seg: DepthSegmentation, pixels: np.ndarray, probs, score, trim_percentile: float) -> tuple:
    """The cuboid row (map frame) of an object's pixels (flat indices into the segmentation)."""
    points = seg.points_cam.reshape(-1, 3)[pixels].astype(np.float64)
    if seg.T_map_cam is not None:
        points = transform_points(seg.T_map_cam, points)
    centroid, extent = fit_box(points, trim_percentile)
    return centroid, extent, probs, score, len(pixels), box_points(points, centroid, extent)


def depthseg_labelled(seg: DepthSegmentation, instances: Instances2D, min_points: int, trim_percentile: float,
                      min_overlap: float = 0.5) -> Cuboids:
    """RVSU's depthseg+2d baseline: each object segment takes the label of the 2D mask covering
    most of it (at least ``min_overlap`` of its pixels); the segments one mask labels are one
    object (the pieces depth segmentation cut it into), their points' box its cuboid, its score
    the mask's times the share of those segments' pixels inside it; segments no mask covers are
    dropped. A mask that labels no segment (an object smaller than depth segmentation's smallest
    segment, a cup or a phone) takes its pixels near its median depth, as Algorithm 1 does
    (:func:`mask_depth_pixels`)."""
    masks = np.asarray(instances.masks, bool)
    if not len(masks):
        return Cuboids.empty(instances.class_list)
    segments = seg.object_labels
    rows, labelled_masks = [], set()
    if len(segments):
        counts = seg.counts()
        flat = seg.labels.ravel()
        cover = np.stack([np.bincount(flat[m.ravel()], minlength=seg.n_segments + 1) for m in masks])  # (M, S+1)
        share = cover[:, segments] / np.maximum(counts[segments], 1)
        best = share.argmax(axis=0)
        labelled = share[best, np.arange(len(segments))] >= min_overlap
        for mask_index in np.unique(best[labelled]):
            labelled_masks.add(int(mask_index))
            mine = segments[labelled & (best == mask_index)]
            points = np.concatenate([seg.points(int(s)) for s in mine])
            if len(points) < min_points:
                continue
            covered = cover[mask_index, mine].sum() / max(counts[mine].sum(), 1)
            centroid, extent = fit_box(points, trim_percentile)
            rows.append((centroid, extent, instances.probs[mask_index], instances.scores[mask_index] * covered,
                         len(points), box_points(points, centroid, extent)))
    for i in sorted(set(range(len(masks))) - labelled_masks):
        pixels = mask_depth_pixels(seg, masks[i])
        if len(pixels) >= min_points:
            rows.append(_pixels_row(seg, pixels, instances.probs[i], instances.scores[i], trim_percentile))
    return _cuboids(rows, instances.class_list)
