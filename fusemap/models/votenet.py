"""A VoteNet-family 3D detector (Qi et al. 2019), small enough for the CPU.

Pre-processing in numpy (:func:`prepare_inputs`, shared with training), so that the network
exports to ONNX without custom operators:

1. the frame's map-frame points, less the floor, walls and ceiling that depth segmentation sets
   apart (:mod:`fusemap.perception.depthseg`), are subsampled to ``N_POINTS`` at random (fixed seed);
2. ``N_SEEDS`` seeds are drawn by farthest-point sampling;
3. two ball-query groups per seed (PointNet++ multi-scale grouping): up to ``K1`` points within
   ``R1`` and ``K2`` within ``R2``, chosen at random inside the ball, as offsets from the seed
   divided by the radius (a missing neighbour repeats the seed: offset 0).

Network inputs: ``group1`` (B, M, K1, 3), ``group2`` (B, M, K2, 3), ``seeds`` (B, M, 3) (seed
position relative to the camera's x, y and the floor's height). Per group a shared MLP and max
pool (3-32-64, 3-32-64), concatenated with an MLP of the seed position (3-32), 160-128, then a
max-pooled frame context (128) joins every seed, and 256-128-128 heads predict per seed:
``votes`` (B, M, 3) offset from the seed to its object's centre (metres), ``objectness``
(B, M) logit, ``cls_logits`` (B, M, 30) over the object classes, ``log_size`` (B, M, 3) the
log of the object's full map-frame extent.

Post-processing (:meth:`VoteNet.detect`): seeds with objectness above ``min_objectness`` are
clustered greedily on their votes (highest objectness first; a cluster takes the votes within
``clamp(cluster_frac * its smallest horizontal size, 0.04, 0.4)`` m of its first vote and of the
same most probable class); a cluster of at least ``min_votes`` votes is a box at the mean of its
votes with the median size, class probabilities = mean objectness x mean class distribution,
background = the rest.
"""

from __future__ import annotations

import numpy as np

from fusemap.models.onnx_runtime import ModelError, load_session

N_POINTS = 4096
N_SEEDS = 384
K1, R1 = 16, 0.12
K2, R2 = 32, 0.45
N_CLASSES = 30


def farthest_point_sampling(P: np.ndarray, m: int, start: int = 0) -> np.ndarray:
    """Indices of ``m`` points of (N, 3) ``P`` picked by farthest-point sampling."""
    n = len(P)
    if n <= m:
        return np.arange(n)
    idx = np.zeros(m, np.int64)
    dist = np.full(n, np.inf, np.float32)
    P32 = P.astype(np.float32)
    cur = start
    for i in range(m):
        idx[i] = cur
        d = ((P32 - P32[cur]) ** 2).sum(1)
        np.minimum(dist, d, out=dist)
        cur = int(dist.argmax())
    return idx


def ball_group(P: np.ndarray, seeds: np.ndarray, k: int, r: float, rng, d2=None, rand=None) -> np.ndarray:
    """(M, k, 3) offsets / r of up to k random points of P within r of each seed.

    ``d2`` (M, N) squared distances (and ``rand``, (M, N) uniform keys) may be passed in to share
    them between the two scales."""
    M = len(seeds)
    out = np.zeros((M, k, 3), np.float32)
    if M == 0 or len(P) == 0:
        return out
    P32, S32 = P.astype(np.float32), seeds.astype(np.float32)
    if d2 is None:
        d2 = (S32 ** 2).sum(1)[:, None] + (P32 ** 2).sum(1)[None] - 2 * S32 @ P32.T
    if rand is None:
        rand = rng.random(d2.shape, dtype=np.float32)
    key = np.where(d2 < r * r, rand, np.float32(2.0))
    kk = min(k, len(P))
    pick = np.argpartition(key, kk - 1, axis=1)[:, :kk]
    inside = np.take_along_axis(key, pick, 1) < 1.5
    off = (P32[pick] - S32[:, None]) / r
    off[~inside] = 0
    out[:, :kk] = off
    return out


def prepare_inputs(points_map: np.ndarray, floor_z: float, cam_xyz, rng=None):
    """Network inputs (batch of one), the seeds' map-frame positions (M, 3) and their indices
    into ``points_map``, for a frame's map-frame points (planes already removed)."""
    rng = np.random.default_rng(0) if rng is None else rng
    P = np.asarray(points_map, np.float64)
    src = np.arange(len(P))
    if len(P) > N_POINTS:
        src = rng.choice(len(P), N_POINTS, replace=False)
        P = P[src]
    seeds_idx = farthest_point_sampling(P, N_SEEDS)
    S = P[seeds_idx]
    M = len(S)
    g1 = np.zeros((1, N_SEEDS, K1, 3), np.float32)
    g2 = np.zeros((1, N_SEEDS, K2, 3), np.float32)
    sf = np.zeros((1, N_SEEDS, 3), np.float32)
    P32, S32 = P.astype(np.float32), S.astype(np.float32)
    d2 = (S32 ** 2).sum(1)[:, None] + (P32 ** 2).sum(1)[None] - 2 * S32 @ P32.T
    g1[0, :M] = ball_group(P, S, K1, R1, rng, d2)      # independent random keys per scale,
    g2[0, :M] = ball_group(P, S, K2, R2, rng, d2)      # as in the training data
    cam = np.asarray(cam_xyz, np.float64)
    sf[0, :M] = S - np.array([cam[0], cam[1], floor_z])
    return {"group1": g1, "group2": g2, "seeds": sf}, S, src[seeds_idx]


class VoteNet:
    """The ONNX VoteNet-lite behind ``Branch3D(method="votenet")``."""

    INPUTS = {"group1": 4, "group2": 4, "seeds": 3}

    def __init__(self, path, threads: int = 1, min_objectness: float = 0.5, cluster_frac: float = 0.3,
                 min_votes: int = 2):
        self.path = path
        self.session = load_session(path, threads, self.INPUTS)
        outs = {o.name for o in self.session.get_outputs()}
        need = {"votes", "objectness", "cls_logits", "log_size"}
        if not need <= outs:
            raise ModelError(path, f"wrong kind of model: outputs {sorted(outs)}, expected {sorted(need)}")
        self.min_objectness, self.cluster_frac, self.min_votes = min_objectness, cluster_frac, min_votes

    def raw(self, inputs: dict):
        votes, obj, cls, size = self.session.run(["votes", "objectness", "cls_logits", "log_size"], inputs)
        return votes[0], obj[0], cls[0], size[0]

    def detect(self, points_map: np.ndarray, floor_z: float, cam_xyz, rng=None):
        """(centroids (D, 3), extents (D, 3), probs (D, 31), scores (D,), support (D,)) for a
        frame's map-frame object points."""
        empty = (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, N_CLASSES + 1)), np.zeros(0), np.zeros(0, np.int64))
        if len(points_map) < 8:
            return empty
        inputs, S, _ = prepare_inputs(points_map, floor_z, cam_xyz, rng)
        votes, obj, cls, size = self.raw(inputs)
        M = len(S)
        votes, obj, cls, size = votes[:M], obj[:M], cls[:M], size[:M]
        pobj = 1 / (1 + np.exp(-obj.astype(np.float64)))
        c = cls.astype(np.float64)
        c = np.exp(c - c.max(1, keepdims=True))
        c /= c.sum(1, keepdims=True)
        centre = S + votes
        ext = np.exp(np.clip(size.astype(np.float64), -5, 2))
        lab = c.argmax(1)
        cand = np.nonzero(pobj >= self.min_objectness)[0]
        cand = cand[np.argsort(-pobj[cand], kind="stable")]
        free = np.ones(M, bool)
        out_c, out_e, out_p, out_s, out_n = [], [], [], [], []
        for i in cand:
            if not free[i]:
                continue
            r = float(np.clip(self.cluster_frac * ext[i, :2].min(), 0.04, 0.4))
            mem = free & (pobj >= self.min_objectness) & (lab == lab[i]) & \
                (((centre - centre[i]) ** 2).sum(1) < r * r)
            mem[i] = True
            free &= ~mem
            if mem.sum() < self.min_votes:
                continue
            po = pobj[mem].mean()
            probs = np.zeros(N_CLASSES + 1)
            probs[:N_CLASSES] = po * c[mem].mean(0)
            probs[N_CLASSES] = 1 - po
            out_c.append(centre[mem].mean(0))
            out_e.append(np.median(ext[mem], 0))
            out_p.append(probs)
            out_s.append(float(probs[:N_CLASSES].max()))
            out_n.append(int(mem.sum()))
        if not out_c:
            return empty
        return (np.array(out_c), np.array(out_e), np.array(out_p), np.array(out_s), np.array(out_n, np.int64))
