"""Depth segmentation in the manner of DepthSeg (Furrer et al. 2018, after Tateno et al. 2015).

A depth image is cut into segments along two kinds of edges, computed per pixel from its
neighbours:

* **depth-discontinuity edges** (against the 8 neighbours): a neighbour's back-projected
  point lies off this pixel's (or its own) tangent plane by more than
  ``depth_jump * z + noise_k * sigma(z)`` (distance along the normal, relative to the depth, so
  planes seen at grazing angles are not cut; ``sigma(z) = noise_a + noise_b (z - noise_z0)^2``
  the sensor's axial noise), or its depth differs by more than
  ``depth_jump_max * z + noise_k * sigma(z)`` whatever the normals say;
* **concavity edges**: the normal ``concave_step`` pixels away (4 directions) and this pixel's
  normal meet at an angle of more than ``concave_deg`` *and* the pair forms a concave crease,
  ``(n_i - n) . (p_i - p) < -concave_eps * z``
  (two faces of one convex object, e.g. the top and front of a box, are never cut; the crease
  where a box stands on the floor or a cup on a table is).

Normals are vectorised cross products of back-projected neighbours ``normal_step`` pixels apart,
box-filtered over ``normal_smooth`` pixels (an integral image) and oriented towards the camera.
Every per-pixel test works on three (H, W) planes (x, y, z) and on slices of them, never on
shifted copies, and the edge tests run a strip of rows at a time so their temporaries stay in
cache. Non-edge pixels are joined into connected regions (4-connectivity) by
``scipy.ndimage.label`` (C; regions numbered in raster order of their first pixel). Edge
pixels are then given back, for ``grow_iters`` rounds, to the 4-neighbour segment whose depth
is closest, when that depth is within ``depth_jump_max`` (so a segment keeps its rim, but a
foreground object never swallows the background behind its silhouette).

Large planar segments are then set apart (kind ``floor`` / ``wall`` / ``ceiling``), using
gravity from the pose when ``T_map_cam`` is given (map z up; without a pose the camera's -y axis
is taken as up, i.e. a level camera, and heights are relative to the camera):

* a segment is a plane candidate when it has ``min_plane_pixels`` pixels (a fraction of the
  image when below 1) and the RMS distance of its points to their best-fit plane is below
  ``plane_rms + plane_rms_rel * mean depth``;
* ``floor``: plane normal within ``horizontal_deg`` of vertical, at least ``floor_below_camera``
  metres below the camera, and within ``floor_tol`` of the lowest such plane;
* ``ceiling``: the same, at least ``ceiling_above_camera`` above the camera;
* ``wall``: plane normal within ``vertical_deg`` of horizontal, spanning at least
  ``wall_min_width`` horizontally or ``wall_min_height`` vertically.

Each remaining segment with at least ``min_pixels`` pixels (scaled with the image area from a
320x240 reference when ``scale_with_image`` is true) is a candidate object (kind ``object``);
smaller ones are dropped (label 0).

Depth is metres, (H, W), float; ``0``, negative, NaN and infinite values all mean *no return*
(NaN is treated exactly like 0). The same segmentation serves the 3D branch as its proposer and
Algorithm 1 of the fusion, which rectifies a 2D mask's point crop with :func:`mask_object_pixels`.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from fusemap.ops.geometry import GeometryError, check_intrinsics, check_pose, transform_points
from fusemap.types.units import DEPTH_NOISE, depth_sigma

__all__ = ["DepthSegParams", "DepthSegmentation", "segment_depth", "mask_object_pixels",
           "connected_components", "work_grid", "KINDS"]

KINDS = ("none", "object", "floor", "wall", "ceiling")
NONE, OBJECT, FLOOR, WALL, CEILING = range(5)


@dataclass(frozen=True)
class DepthSegParams:
    """Parameters of :func:`segment_depth` (see the module docstring for their roles).

    Defaults were chosen by hand on a few frames of the synthetic world's val split at
    320x240 (70 degree horizontal field of view, structured-light noise model; best-segment
    coverage 0.68 and purity 0.85 of the visible objects); lengths are metres.
    """

    normal_step: int = 2            # pixels between the neighbours whose cross product is the normal
    normal_smooth: int = 5          # box filter (pixels) over the un-normalised normals; 1 = none
    depth_jump: float = 0.006       # off-tangent-plane distance / depth that cuts
    depth_jump_max: float = 0.04    # plain relative depth jump that always cuts
    concave_deg: float = 22.0       # normal angle of a concave crease that cuts
    concave_step: int = 3           # pixels between the two normals compared for a concave crease
    concave_eps: float = 0.002      # (n_i - n).(p_i - p) must be below -eps * z to count as concave
    noise_k: float = 3.0            # jump thresholds add noise_k * sigma(z) of the sensor:
    noise_a: float = DEPTH_NOISE[0]  # sigma(z) = a + b (z - z0)^2 (fusemap.types.units.depth_sigma)
    noise_b: float = DEPTH_NOISE[1]
    noise_z0: float = DEPTH_NOISE[2]
    grow_iters: int = 4             # rounds of giving edge pixels back to neighbouring segments
    min_pixels: int = 40            # smallest candidate object (at 320x240, see scale_with_image)
    scale_with_image: bool = True   # scale pixel counts by H*W / (320*240)
    min_plane_pixels: float = 0.02  # plane candidates: pixels (or fraction of the image if < 1)
    plane_rms: float = 0.012        # plane fit tolerance: plane_rms + plane_rms_rel * median depth
    plane_rms_rel: float = 0.006
    horizontal_deg: float = 12.0    # floor / ceiling normal within this of vertical
    vertical_deg: float = 10.0      # wall normal within this of horizontal
    floor_below_camera: float = 0.6
    floor_tol: float = 0.08
    ceiling_above_camera: float = 0.4
    wall_min_width: float = 1.3
    wall_min_height: float = 1.9


@dataclass
class DepthSegmentation:
    """The result of :func:`segment_depth`.

    ``labels`` (H, W) int32: 0 = no segment (no return, an edge pixel, or a dropped small
    segment), 1..S the segments. ``kinds`` (S + 1,) int8 into :data:`KINDS` (index 0 is
    ``none``). ``points_cam`` (H, W, 3) float32 camera-frame points (0 where no return),
    ``normals`` (H, W, 3) float32 camera-frame unit normals (0 where unknown), ``valid`` (H, W)
    the pixels with a return. ``T_map_cam`` is the pose used (None without one); ``up`` the up
    direction in the camera frame; ``floor_height`` the floor's height in the map frame (camera
    frame height along ``up`` without a pose), None when no floor was seen. ``stride``: the
    segmented image is the frame's every ``stride``-th row and column (:func:`work_grid`; 1 for
    the full frame). A segmentation rebuilt by :meth:`from_labels` without ``with_normals`` has
    ``normals`` None (no consumer outside :func:`segment_depth` reads them).
    """

    labels: np.ndarray
    kinds: np.ndarray
    points_cam: np.ndarray
    normals: np.ndarray | None
    valid: np.ndarray
    T_map_cam: np.ndarray | None = None
    up: np.ndarray = field(default_factory=lambda: np.array([0.0, -1.0, 0.0]))
    floor_height: float | None = None
    stride: int = 1
    _order: np.ndarray | None = field(default=None, repr=False)
    _starts: np.ndarray | None = field(default=None, repr=False)

    @classmethod
    def from_labels(cls, labels, kinds, depth, K, T_map_cam=None, floor_height: float | None = None,
                    stride: int = 1, params: DepthSegParams | None = None,
                    with_normals: bool = False) -> "DepthSegmentation":
        """The segmentation :func:`segment_depth` made of this frame, rebuilt from what it decided
        (``labels``, ``kinds``, ``floor_height``) and the frame itself: ``depth`` (the whole
        frame, float metres), ``K`` and ``T_map_cam`` as given to the segmenter's caller, and the
        ``stride`` it worked at (the image segmented was ``work_grid(depth, K, stride)``). The
        points and the valid pixels are recomputed exactly as :func:`segment_depth` computes
        them, so the result equals its own (normals too with ``with_normals``, from ``params``).

        Raises :class:`fusemap.ops.geometry.GeometryError` when the labels cannot be this frame's:
        a shape other than the work grid's, labels outside ``kinds``, a bad ``kinds``, or a
        labelled pixel without a return.
        """
        d = _check_depth(depth)
        K = check_intrinsics(K)
        T = None if T_map_cam is None else check_pose(T_map_cam)
        if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
            raise GeometryError(f"stride must be a positive integer, got {stride!r}")
        d, K = work_grid(d, K, int(stride))
        lab = np.asarray(labels)
        kinds = np.asarray(kinds)
        if lab.shape != d.shape:
            raise GeometryError(f"labels of shape {lab.shape} do not fit the frame's work grid {d.shape} "
                                f"(stride {stride})")
        if lab.dtype.kind not in "iu" or kinds.dtype.kind not in "iu":
            raise GeometryError(f"labels and kinds must be integers, got {lab.dtype} and {kinds.dtype}")
        if kinds.ndim != 1 or not len(kinds) or kinds[0] != NONE or kinds.min() < 0 or kinds.max() >= len(KINDS):
            raise GeometryError(f"kinds must be a vector starting with {NONE} of values in 0..{len(KINDS) - 1}")
        if lab.size and (lab.min() < 0 or lab.max() >= len(kinds)):
            raise GeometryError(f"labels must lie in 0..{len(kinds) - 1}")
        valid = d > 0
        if np.any(lab[~valid] != 0):
            raise GeometryError("labelled pixels without a depth return: the labels are not this frame's")
        Pc = _points(d, K)
        normals = None
        if with_normals:
            normals = np.stack(_normals(Pc, valid, params or DepthSegParams())[0], axis=-1)
        up, _ = _gravity(T)
        return cls(lab.astype(np.int32), kinds.astype(np.int8), np.stack(Pc, axis=-1), normals, valid, T, up,
                   None if floor_height is None else float(floor_height), int(stride))

    @property
    def n_segments(self) -> int:
        return int(len(self.kinds) - 1)

    def labels_of(self, kind: str) -> np.ndarray:
        """Segment labels of one kind (``object``, ``floor``, ``wall``, ``ceiling``)."""
        return np.nonzero(self.kinds == KINDS.index(kind))[0].astype(np.int64)

    @property
    def object_labels(self) -> np.ndarray:
        return self.labels_of("object")

    @property
    def plane_labels(self) -> np.ndarray:
        return np.nonzero(self.kinds >= FLOOR)[0].astype(np.int64)

    @property
    def plane_mask(self) -> np.ndarray:
        """(H, W) bool: pixels of floor, wall and ceiling segments."""
        return self.kinds[self.labels] >= FLOOR

    def _index(self):
        if self._order is None:
            flat = self.labels.ravel()
            self._order = np.argsort(flat, kind="stable")
            self._starts = np.searchsorted(flat[self._order], np.arange(self.n_segments + 2))
        return self._order, self._starts

    def pixel_indices(self, label: int) -> np.ndarray:
        """Flat (row-major) indices of one segment's pixels."""
        order, starts = self._index()
        if not 1 <= label <= self.n_segments:
            return np.zeros(0, np.int64)
        return order[starts[label]:starts[label + 1]]

    def pixels(self, label: int) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of one segment's pixels."""
        return np.unravel_index(self.pixel_indices(label), self.labels.shape)

    def counts(self) -> np.ndarray:
        """(S + 1,) pixel count per label (index 0: unlabelled pixels)."""
        return np.bincount(self.labels.ravel(), minlength=self.n_segments + 1)

    def points(self, label: int, frame: str = "map") -> np.ndarray:
        """(N, 3) float64 points of one segment, in the map frame (camera frame without a pose
        or with ``frame="camera"``)."""
        P = self.points_cam.reshape(-1, 3)[self.pixel_indices(label)].astype(np.float64)
        if frame == "map" and self.T_map_cam is not None:
            return transform_points(self.T_map_cam, P)
        return P


def connected_components(node_count: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Component root (the smallest member index) of each of ``node_count`` nodes joined by the
    undirected pairs ``(a[i], b[i])``: a vectorised union-find (root hooking with
    ``np.minimum.at``, then pointer jumping to a fixed point, until every pair agrees). A
    general graph helper: :func:`segment_depth` labels its image regions with
    ``scipy.ndimage.label``."""
    parent = np.arange(node_count, dtype=np.int64)
    a = np.asarray(a, np.int64)
    b = np.asarray(b, np.int64)
    while len(a):
        pa, pb = parent[a], parent[b]
        differ = pa != pb
        if not differ.any():
            break
        a, b, pa, pb = a[differ], b[differ], pa[differ], pb[differ]
        lo, hi = np.minimum(pa, pb), np.maximum(pa, pb)
        np.minimum.at(parent, hi, lo)
        while True:
            pp = parent[parent]
            if np.array_equal(pp, parent):
                break
            parent = pp
    return parent


def work_grid(depth: np.ndarray, K: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Every ``stride``-th row and column of a depth image and the intrinsics of that grid
    (pixel (stride*j, stride*i) becomes (j, i)); the image and K themselves when stride is 1."""
    if stride == 1:
        return depth, K
    K = np.array(K, np.float64)
    K[:2] /= stride
    return np.ascontiguousarray(depth[::stride, ::stride]), K


def _check_depth(depth) -> np.ndarray:
    d = np.asarray(depth)
    if d.ndim != 2:
        raise GeometryError(f"depth must be an (H, W) image, got shape {d.shape}")
    if d.dtype.kind != "f":
        raise GeometryError(f"depth must be float metres (float32/float64), got dtype {d.dtype}")
    if d.shape[0] < 3 or d.shape[1] < 3:
        raise GeometryError(f"depth must be at least 3x3 pixels, got {d.shape}")
    d = d.astype(np.float32, copy=True)
    d[~np.isfinite(d) | (d < 0)] = 0.0
    return d


def _pixels(value: float, H: int, W: int, scale: bool) -> int:
    if value < 1:
        return int(round(value * H * W))
    return int(round(value * (H * W / (320 * 240) if scale else 1.0)))


def _slices(dy: int, dx: int, H: int, W: int, rows: tuple[int, int] | None = None):
    """The (rows, cols) slices of the pixels p and of their partners q = p + (dy, dx) where both
    lie inside an (H, W) image, p's rows limited to ``rows`` (start, stop) when given, or None
    when no pair does."""
    r0, r1 = max(0, -dy), H - max(0, dy)
    if rows is not None:
        r0, r1 = max(r0, rows[0]), min(r1, rows[1])
    if r0 >= r1 or abs(dx) >= W:
        return None
    sp = (slice(r0, r1), slice(max(0, -dx), W - max(0, dx)))
    sq = (slice(r0 + dy, r1 + dy), slice(max(0, dx), W - max(0, -dx)))
    return sp, sq


def _dot(a, b):
    """Per-pixel dot product of two 3-vectors given as three (H, W) planes each, summed in the
    order ``(a0 b0 + a1 b1) + a2 b2``."""
    out = a[0] * b[0]
    out += a[1] * b[1]
    out += a[2] * b[2]
    return out


def _box_filter(planes: list[np.ndarray], k: int) -> list[np.ndarray]:
    """Sums over a k x k window (edge-clipped) of each of a few (H, W) planes, via an integral
    image (running sums down the columns, then along the rows) padded so that the four corners
    of every window are plain slices."""
    if k <= 1:
        return planes
    r = k // 2
    k1 = 2 * r + 1
    out = []
    for a in planes:
        H, W = a.shape
        c = np.zeros((H + 1 + 2 * r, W + 1 + 2 * r), a.dtype)
        # c[r + i, r + j] is the sum over a[:i, :j], with i and j clipped to [0, H] and [0, W]
        np.cumsum(a.cumsum(0), axis=1, out=c[r + 1:r + 1 + H, r + 1:r + 1 + W])
        c[r + 1 + H:] = c[r + H]
        c[:, r + 1 + W:] = c[:, r + W:r + W + 1]
        o = c[k1:k1 + H, k1:k1 + W] - c[:H, k1:k1 + W]
        o -= c[k1:k1 + H, :W]
        o += c[:H, :W]
        out.append(o)
    return out


def _points(d: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame point coordinates x, y, z as three (H, W) float32 planes: the rays with z = 1
    through the pixel centres (float64, a row and a column unless K has a skew) times the depth,
    rounded once to float32."""
    H, W = d.shape
    u = np.arange(W, dtype=np.float64)[None, :]
    v = np.arange(H, dtype=np.float64)[:, None]
    ry = (v - K[1, 2]) / K[1, 1]
    rx = (u - K[0, 2] - (K[0, 1] * ry if K[0, 1] else 0.0)) / K[0, 0]
    x, y = np.empty((H, W), np.float32), np.empty((H, W), np.float32)
    np.multiply(rx, d, out=x, casting="same_kind")
    np.multiply(ry, d, out=y, casting="same_kind")
    return x, y, d.copy()


def _normals(P, valid: np.ndarray, p: DepthSegParams):
    """Unit normals as three (H, W) float32 planes and where they are known (H, W) bool: the cross
    product of the neighbours ``normal_step`` apart, box-filtered, oriented towards the camera.
    ``P`` is the points' three planes."""
    s = p.normal_step
    H, W = valid.shape
    du = [np.zeros((H, W), np.float32) for _ in range(3)]
    dv = [np.zeros((H, W), np.float32) for _ in range(3)]
    if W > 2 * s:
        vx = valid[:, s:W - s] & valid[:, 2 * s:] & valid[:, :W - 2 * s]
        for out, a in zip(du, P):
            np.subtract(a[:, 2 * s:], a[:, :W - 2 * s], out=out[:, s:W - s], where=vx)
    if H > 2 * s:
        vy = valid[s:H - s] & valid[2 * s:] & valid[:H - 2 * s]
        for out, a in zip(dv, P):
            np.subtract(a[2 * s:], a[:H - 2 * s], out=out[s:H - s], where=vy)
    n = [dv[1] * du[2] - dv[2] * du[1], dv[2] * du[0] - dv[0] * du[2], dv[0] * du[1] - dv[1] * du[0]]
    n = _box_filter(n, p.normal_smooth)
    norm = np.sqrt(_dot(n, n))
    okn = valid & (norm > 0)
    np.maximum(norm, 1e-12, out=norm)
    unknown = ~okn
    flip = np.zeros((H, W), np.float32)
    for c, a in zip(n, P):
        np.divide(c, norm, out=c, where=okn)
        c[unknown] = 0
        flip += c * a
    flip = flip > 0
    for c in n:
        np.negative(c, out=c, where=flip)
    return n, okn


_STRIP_PIXELS = 16384


def _edges(P, z: np.ndarray, n, okn: np.ndarray, valid: np.ndarray, p: DepthSegParams) -> np.ndarray:
    """(H, W) bool edge pixels (and pixels without a return).

    Depth jumps against the 8 neighbours (each of the 4 pairs once, marked on both pixels) with
    a threshold that grows with the sensor's axial noise; concave creases between pixels
    ``concave_step`` apart (normals are smooth, so immediate neighbours differ too little). Every
    test runs on the slices where both pixels lie inside the image, with no shifted copies.
    """
    H, W = z.shape
    edge = ~valid
    sig = p.noise_k * depth_sigma(z, p.noise_a, p.noise_b, p.noise_z0)
    cos_c = np.cos(np.radians(p.concave_deg))
    c = p.concave_step
    block = max(8, _STRIP_PIXELS // W)   # rows at a time, so the temporaries stay in cache
    for r0, (dy, dx) in itertools.product(range(0, H, block), ((0, 1), (1, 0), (1, 1), (1, -1))):
        rows = (r0, r0 + block)
        pq = _slices(dy, dx, H, W, rows)
        if pq is not None:
            sp, sq = pq
            zp, zq, sg = z[sp], z[sq], sig[sp]
            zmin = np.minimum(zp, zq)
            diff = [a[sq] - a[sp] for a in P]
            off = np.abs(_dot(diff, [m[sp] for m in n]))
            np.maximum(off, np.abs(_dot(diff, [m[sq] for m in n])), out=off)
            jump = np.abs(zq - zp) > p.depth_jump_max * zmin + sg
            jump |= okn[sp] & okn[sq] & (off > p.depth_jump * zmin + sg)
            e = valid[sp] & valid[sq] & jump
            edge[sp] |= e
            edge[sq] |= e
        pq = _slices(c * dy, c * dx, H, W, rows)
        if pq is not None:
            sp, sc = pq
            zp = z[sp]
            nc, m = [a[sc] for a in n], [a[sp] for a in n]
            concave = okn[sp] & okn[sc] & (_dot(nc, m) < cos_c)
            crease = _dot([a - b for a, b in zip(nc, m)], [a[sc] - a[sp] for a in P])
            concave &= crease < -p.concave_eps * zp
            concave &= np.abs(z[sc] - zp) < p.depth_jump_max * zp * c   # not across a jump
            edge[sp] |= concave
            edge[sc] |= concave
    return edge


def _free_regions(free: np.ndarray) -> tuple[np.ndarray, int]:
    """Label (H, W) intp the 4-connected regions of the ``free`` pixels 1..R in raster order of
    their first pixel (0 elsewhere), with scipy.ndimage.label; returns the labels and R.

    scipy is imported here, not with the module: the API service and the job coordinator import
    this module (through fusion's settings) but never segment, and their images have no scipy."""
    from scipy import ndimage  # lazy: scipy, not in the api or mapper images

    labels = np.zeros(free.shape, np.intp)
    n = ndimage.label(free, output=labels)
    return labels, int(n)


def _regrow(labels: np.ndarray, z: np.ndarray, valid: np.ndarray, p: DepthSegParams) -> np.ndarray:
    """Give unlabelled pixels with a return back, for ``grow_iters`` rounds, to the 4-neighbour
    segment of closest depth (within ``depth_jump_max``). Each round looks only at the pixels
    still unlabelled, all against the labels of the round before; the images are padded with a
    ring of unlabelled pixels so a neighbour is a fixed offset into the flat arrays."""
    H, W = labels.shape
    Wp = W + 2
    lab = np.zeros((H + 2, Wp), labels.dtype)
    lab[1:-1, 1:-1] = labels
    zf = np.zeros((H + 2, Wp), z.dtype)
    zf[1:-1, 1:-1] = z
    todo = np.zeros((H + 2, Wp), bool)
    todo[1:-1, 1:-1] = valid & (labels == 0)
    lab, zf, todo = lab.ravel(), zf.ravel(), np.flatnonzero(todo)
    for _ in range(p.grow_iters):
        if not len(todo):
            break
        zt = zf[todo]
        limit = p.depth_jump_max * zt
        best = np.full(len(todo), np.inf, np.float32)
        new = np.zeros(len(todo), lab.dtype)
        for offset in (1, -1, Wp, -Wp):          # right, left, down, up
            nb = todo + offset
            ln = lab[nb]
            gap = np.abs(zf[nb] - zt)
            ok = (ln > 0) & (gap < limit) & (gap < best)
            best = np.where(ok, gap, best)
            new = np.where(ok, ln, new)
        got = new > 0
        lab[todo[got]] = new[got]
        todo = todo[~got]
    return lab.reshape(H + 2, Wp)[1:-1, 1:-1]


def _drop_small(labels: np.ndarray, n_labels: int, p: DepthSegParams) -> tuple[np.ndarray, int]:
    """Drop segments below ``min_pixels`` (label 0) and renumber the rest 1..S; returns the
    (H, W) int32 labels and S."""
    H, W = labels.shape
    counts = np.bincount(labels.ravel(), minlength=n_labels + 1)
    min_px = max(1, _pixels(p.min_pixels, H, W, p.scale_with_image))
    keep = counts >= min_px
    keep[0] = False
    remap = np.zeros(len(counts), np.int32)
    remap[keep] = np.arange(1, keep.sum() + 1)
    return remap[labels], int(keep.sum())


def _gravity(T: np.ndarray | None) -> tuple[np.ndarray, float]:
    """The up direction in the camera frame and the height offset added to ``points . up``:
    the map z axis and the camera's height with a pose, the camera's -y axis and 0 without."""
    if T is not None:
        up = T[2, :3].copy()          # map z axis in camera coordinates
        cam_h = float(T[2, 3])        # camera height in the map frame
        return up, cam_h
    return np.array([0.0, -1.0, 0.0]), 0.0


def _segment_min_max(L: np.ndarray, values: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-label minimum and maximum of ``values`` (inf / -inf for an empty label)."""
    lo = np.full(n, np.inf)
    hi = np.full(n, -np.inf)
    np.minimum.at(lo, L, values)
    np.maximum.at(hi, L, values)
    return lo, hi


def _plane_fits(L: np.ndarray, cols: list[np.ndarray], cnt: np.ndarray):
    """Per-segment best-fit planes from moments by bincount and a batched eigen-decomposition:
    for points given as their x, y, z columns (N,) float64 with labels L, and the labels' pixel
    counts ``cnt`` (S + 1,), the counts' max(count, 1), the means (S + 1, 3), the RMS distance to
    the plane and the unit normals (S + 1, 3). A label with no point in L gets zero moments."""
    S = len(cnt) - 1
    c1 = np.maximum(cnt, 1).astype(np.float64)
    mean = np.stack([np.bincount(L, x, S + 1) for x in cols], 1) / c1[:, None]
    Xc = [x - mean[:, i][L] for i, x in enumerate(cols)]
    cov = np.zeros((S + 1, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            cov[:, i, j] = cov[:, j, i] = np.bincount(L, Xc[i] * Xc[j], S + 1) / c1
    evals, evecs = np.linalg.eigh(cov)
    rms = np.sqrt(np.clip(evals[:, 0], 0, None))
    normal = evecs[:, :, 0]
    return c1, mean, rms, normal


def _plane_kinds(labels: np.ndarray, P, kinds: np.ndarray, up: np.ndarray, h_off: float,
                 p: DepthSegParams) -> float | None:
    """Mark the large planar segments of ``kinds`` (S + 1 entries, in place) ``FLOOR``,
    ``CEILING`` or ``WALL``; returns the floor height (None when no floor was seen). ``P`` is the
    points' three (H, W) planes. Only the points of segments with ``min_plane_pixels`` pixels are
    fitted (no other can be a plane)."""
    H, W = labels.shape
    S = len(kinds) - 1
    lab = labels.ravel().astype(np.intp)   # one cast for the bincounts and gathers below
    cnt = np.bincount(lab, minlength=S + 1).astype(np.float64)
    cand = cnt >= _pixels(p.min_plane_pixels, H, W, p.scale_with_image)
    cand[0] = False
    if not cand.any():
        return None
    sel = cand[lab]
    L = lab[sel]
    cols = [a.ravel()[sel].astype(np.float64) for a in P]
    X = np.empty((len(L), 3))
    for i, c in enumerate(cols):
        X[:, i] = c
    c1, mean, rms, normal = _plane_fits(L, cols, cnt)
    zmed = mean[:, 2]   # mean depth
    heights = X @ up + h_off      # per-point height (map z with a pose)
    hmin, hmax = _segment_min_max(L, heights, S + 1)
    hmean = np.bincount(L, heights, S + 1) / c1
    # horizontal span: extent along the horizontal in-plane direction
    hdir = np.cross(normal, up)
    hn = np.linalg.norm(hdir, axis=1)
    hdir = hdir / np.maximum(hn, 1e-9)[:, None]
    along = cols[0] * hdir[:, 0][L]
    along += cols[1] * hdir[:, 1][L]
    along += cols[2] * hdir[:, 2][L]
    pmin, pmax = _segment_min_max(L, along, S + 1)
    width = pmax - pmin
    big = cand & (rms < p.plane_rms + p.plane_rms_rel * zmed)
    nz = np.abs(normal @ up)
    horiz = big & (nz > np.cos(np.radians(p.horizontal_deg)))
    floor_height = None
    floor_c = horiz & (hmean < h_off - p.floor_below_camera)
    if floor_c.any():
        lowest = hmean[floor_c].min()
        floor_c &= hmean < lowest + p.floor_tol
        kinds[floor_c] = FLOOR
        floor_height = float(np.average(hmean[floor_c], weights=cnt[floor_c]))
    ceil_c = horiz & (hmean > h_off + p.ceiling_above_camera)
    kinds[ceil_c] = CEILING
    wall_c = big & (nz < np.sin(np.radians(p.vertical_deg))) & \
        ((width >= p.wall_min_width) | (hmax - hmin >= p.wall_min_height))
    kinds[wall_c & (kinds == OBJECT)] = WALL
    return floor_height


def segment_depth(depth, K, T_map_cam=None, params: DepthSegParams | None = None) -> DepthSegmentation:
    """Segment a depth image (H, W, float metres; 0/NaN = no return) seen through ``K``.

    ``T_map_cam`` (4x4 rigid) gives gravity and puts :meth:`DepthSegmentation.points` in the map
    frame. Raises :class:`fusemap.ops.geometry.GeometryError` for a bad image, K or pose.
    """
    p = params or DepthSegParams()
    d = _check_depth(depth)
    K = check_intrinsics(K)
    T = None if T_map_cam is None else check_pose(T_map_cam)
    H, W = d.shape
    valid = d > 0
    Pc = _points(d, K)
    nc, okn = _normals(Pc, valid, p)
    edge = _edges(Pc, d, nc, okn, valid, p)
    P, n = np.stack(Pc, axis=-1), np.stack(nc, axis=-1)
    del nc
    labels, n_regions = _free_regions(valid & ~edge)
    labels = _regrow(labels, d, valid, p)
    labels, S = _drop_small(labels, n_regions, p)
    kinds = np.full(S + 1, OBJECT, np.int8)
    kinds[0] = NONE
    up, h_off = _gravity(T)
    floor_height = _plane_kinds(labels, Pc, kinds, up, h_off, p) if S else None
    return DepthSegmentation(labels, kinds, P, n, valid, T, up, floor_height)


def mask_object_pixels(seg: DepthSegmentation, mask, inside_fraction: float = 0.5,
                       min_share: float = 0.15) -> np.ndarray:
    """The pixels of a 2D instance mask that belong to the object itself (H, W bool).

    Of the segments under ``mask`` (planes never count), a segment is kept when at least
    ``inside_fraction`` of its own pixels lie inside the mask (it belongs to the masked object)
    or it is the segment with the most pixels inside the mask; segments covering less than
    ``min_share`` of the mask's segmented pixels are kept only by the first rule. Background and
    supporting surfaces (the table behind a cup, the wall behind a monitor) extend far beyond the
    mask and are removed. Returns ``mask & pixels of the kept segments``; empty when the mask
    holds no object segment.
    """
    m = np.asarray(mask, dtype=bool)
    if m.shape != seg.labels.shape:
        raise GeometryError(f"mask shape {m.shape} differs from the segmentation's {seg.labels.shape}")
    inside = seg.labels[m]
    inside = inside[(inside > 0)]
    inside = inside[seg.kinds[inside] == OBJECT]
    if not len(inside):
        return np.zeros_like(m)
    cnt_in = np.bincount(inside, minlength=seg.n_segments + 1)
    total = seg.counts()
    frac = cnt_in / np.maximum(total, 1)
    share = cnt_in / max(1, len(inside))
    keep = (frac >= inside_fraction) & (cnt_in > 0)
    keep[int(np.argmax(cnt_in))] = True
    keep &= (share >= min_share) | (frac >= inside_fraction)
    keep[0] = False
    return m & keep[seg.labels]
