"""A spatial index over the map objects' boxes: which objects may lie in a region.

:class:`BoxIndex` is a uniform grid hash over the horizontal plane: each box (an axis-aligned
``lo``/``hi`` pair, metres) is registered in every ``cell`` x ``cell`` column its footprint
covers, and a query box returns the ids of the boxes that meet it (closed intervals, so boxes
that only touch are returned too). It is a prefilter: the caller still applies its own exact test
to what it returns, so the index may return more than needed but never less. Insert, move and
remove cost the cells a box covers; a query costs the cells the query covers (or, when it covers
more cells than hold boxes, the occupied cells), and the boxes in them: neither grows with the
objects elsewhere in the map. A box wider than :data:`WIDE` cells (a bad detection's) is kept
in no cell and checked by every query, so one such box cannot fill the grid. Numpy only, no
state besides the boxes.
"""

from __future__ import annotations

import numpy as np

PAD = 1e-6        # metres a query box grows by, so rounding never drops a box that meets it
WIDE = 1024       # cells a box may cover; a wider one (a bad detection's) is checked by every query instead


class BoxIndex:
    """Ids of axis-aligned boxes by grid cell (``cell`` metres, horizontal)."""

    def __init__(self, cell: float = 1.0):
        self.cell = float(cell)
        self._cells: dict[tuple[int, int], set[int]] = {}
        self._wide: set[int] = set()          # boxes over WIDE cells: in no cell, in every query's candidates
        self._boxes: dict[int, tuple[np.ndarray, np.ndarray, tuple[int, int, int, int]]] = {}

    def __len__(self) -> int:
        return len(self._boxes)

    def __contains__(self, i) -> bool:
        return i in self._boxes

    def ids(self):
        """The ids indexed (a live view)."""
        return self._boxes.keys()

    def _span(self, lo: np.ndarray, hi: np.ndarray) -> tuple[int, int, int, int]:
        a = np.floor(np.asarray(lo[:2], np.float64) / self.cell)
        b = np.floor(np.asarray(hi[:2], np.float64) / self.cell)
        return int(a[0]), int(a[1]), int(b[0]), int(b[1])

    def put(self, i: int, lo: np.ndarray, hi: np.ndarray) -> None:
        """Index (or move) box ``i`` to ``lo``..``hi`` (3,)."""
        lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"box {i} is not finite: {lo} .. {hi}")
        span = self._span(lo, hi)
        old = self._boxes.get(i)
        if old is not None and old[2] == span:
            self._boxes[i] = (lo, hi, span)
            return
        self.discard(i)
        x0, y0, x1, y1 = span
        self._boxes[i] = (lo, hi, span)
        if (x1 - x0 + 1) * (y1 - y0 + 1) > WIDE:
            self._wide.add(i)
            return
        for x in range(x0, x1 + 1):
            for y in range(y0, y1 + 1):
                self._cells.setdefault((x, y), set()).add(i)

    def discard(self, i: int) -> None:
        """Forget box ``i`` (nothing when it is not indexed)."""
        old = self._boxes.pop(i, None)
        if old is None:
            return
        if i in self._wide:
            self._wide.discard(i)
            return
        x0, y0, x1, y1 = old[2]
        for x in range(x0, x1 + 1):
            for y in range(y0, y1 + 1):
                ids = self._cells[(x, y)]
                ids.discard(i)
                if not ids:
                    del self._cells[(x, y)]

    def query(self, lo: np.ndarray, hi: np.ndarray) -> list[int]:
        """The ids, ascending, of the boxes that meet ``lo``..``hi`` (3,) grown by :data:`PAD`."""
        lo, hi = np.asarray(lo, np.float64) - PAD, np.asarray(hi, np.float64) + PAD
        if np.any(hi < lo) or not self._boxes:
            return []
        a, b = np.floor(lo[:2] / self.cell), np.floor(hi[:2] / self.cell)     # may be infinite
        found: set[int] = set(self._wide)
        if np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.prod(b - a + 1) <= len(self._cells):
            x0, y0, x1, y1 = int(a[0]), int(a[1]), int(b[0]), int(b[1])
            for x in range(x0, x1 + 1):
                for y in range(y0, y1 + 1):
                    found.update(self._cells.get((x, y), ()))
        else:
            for (x, y), ids in self._cells.items():
                if a[0] <= x <= b[0] and a[1] <= y <= b[1]:
                    found.update(ids)
        if not found:
            return []
        ids = np.array(sorted(found))
        blo = np.array([self._boxes[i][0] for i in ids])
        bhi = np.array([self._boxes[i][1] for i in ids])
        meets = np.all((blo <= hi) & (bhi >= lo), axis=1)
        return ids[meets].tolist()


def frustum_bounds(view, margin: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The map-frame box around every point :func:`fusemap.mapping.visibility.visible_points`
    can count as seen in ``view`` (in front of the camera past 0.1 m, projecting into the image,
    at most ``margin`` behind the farthest depth return): the corners of that truncated pyramid,
    a pixel wider each side (infinite where the depth is). None when the view has no depth return
    (it sees nothing)."""
    depth = np.asarray(view.depth)
    returns = depth[depth > 0]
    if not returns.size:
        return None
    far = (float(returns.max()) + margin) * (1 + 1e-5) + 1e-6   # the check sums in float32
    if far <= 0.1:
        return None
    if not np.isfinite(far):
        return np.full(3, -np.inf), np.full(3, np.inf)
    K, T = view.camera.K, view.camera.T_map_cam
    h, w = depth.shape
    xs = np.array([(-1.0 - K[0, 2]) / K[0, 0], (w - K[0, 2]) / K[0, 0]])    # x / z at the image's sides
    ys = np.array([(-1.0 - K[1, 2]) / K[1, 1], (h - K[1, 2]) / K[1, 1]])
    corners = np.array([[x * z, y * z, z] for z in (0.1, far) for x in xs for y in ys])
    P = corners @ T[:3, :3].T + T[:3, 3]
    return P.min(axis=0), P.max(axis=0)
