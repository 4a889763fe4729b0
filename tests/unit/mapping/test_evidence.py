"""The map built from evidence: boxes from the points of several views, pieces of one object
merged, objects pruned by how often frames that saw them detected them, the non-existence share
reported as background, and a state that does not grow with the frames."""

from __future__ import annotations

import numpy as np

from fusemap.mapping import MapperSettings, ObjectMap
from fusemap.mapping.evidence import load_class_sizes
from fusemap.ops.geometry import intrinsics
from fusemap.types import BACKGROUND, CLASS_IDS, CLASS_LIST, Cuboids, DepthView, Camera
from fusemap.types.units import depth_sigma

C = len(CLASS_LIST)
# a camera at (-3, 0, 0.5) looking along +x (the map's z up): image x is the map's -y, image y its -z
T_LOOK_X = np.array([[0, 0, 1, -3.0], [-1, 0, 0, 0], [0, -1, 0, 0.5], [0, 0, 0, 1.0]])
K = intrinsics(80.0, 80.0, 40.0, 30.0)


def view(depth: float = 6.0) -> DepthView:
    """An 80x60 view from T_LOOK_X onto a wall ``depth`` metres ahead."""
    return DepthView(np.full((60, 80), depth, np.float32), Camera(K, T_LOOK_X))


def onehot(cls: str, conf: float = 0.8) -> np.ndarray:
    p = np.full(C, (1 - conf) / (C - 1))
    p[CLASS_IDS[cls]] = conf
    return p


def face(lo, hi, n: int = 12) -> np.ndarray:
    """Points filling the axis-aligned patch from lo to hi (one axis of zero thickness)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    axes = [np.linspace(a, b, n) if b > a else np.array([a]) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def detection(points: np.ndarray, cls: str = "couch", score: float = 0.9, branch: str = "2d") -> Cuboids:
    lo, hi = points.min(0), np.maximum(points.max(0), points.min(0) + 1e-3)
    return Cuboids(((lo + hi) / 2)[None], (hi - lo)[None], onehot(cls)[None], [score], [branch], [len(points)],
                   points=[points])


def test_an_object_seen_from_two_sides_gets_its_full_extent():
    # a table 0.9 x 1.0 x 0.8 m (within the sizes tables get); from the front: the front face and the near 60 % of the top; from behind: the back face and the far 60 %
    front = np.vstack([face([0, -0.5, 0], [0, 0.5, 0.8]), face([0, -0.5, 0.8], [0.55, 0.5, 0.8])])
    back = np.vstack([face([0.9, -0.5, 0], [0.9, 0.5, 0.8]), face([0.35, -0.5, 0.8], [0.9, 0.5, 0.8])])
    m = ObjectMap("j")
    for seq in range(4):
        m.integrate(seq, detection(front, "table"))
    for seq in range(4, 8):
        m.integrate(seq, detection(back, "table"))
    m.finish()
    objs = m.snapshot()
    assert len(objs) == 1
    assert np.allclose(objs.extents[0], [0.9, 1.0, 0.8], atol=0.08)
    single = ObjectMap("k")
    single.integrate(0, detection(front, "table"))
    assert single.snapshot().extents[0, 0] < 0.65


def test_the_size_rule_picks_whose_points_make_the_box():
    """A chair's and a cup's boxes from the 3D branch's points though some 2D masks ran onto the
    table beside the chair and behind the cup; a book's (a thin class) from the 2D branch's though
    the 3D branch's segment took the book beside it too. Without the size rule every box spans
    every branch's points."""
    chair = face([0, 0, 0], [0.5, 0, 0.9])
    chair_bled = face([0, 0, 0], [0.9, 0, 0.9])             # the mask ran 40 cm onto the table
    cup = face([2.0, 0, 0.75], [2.08, 0, 0.85], 6)
    cup_bled = face([2.0, 0, 0.75], [2.2, 0, 0.85], 8)      # the mask's rim on the table behind
    book = face([4.0, 0, 0.75], [4.15, 0, 0.97], 8)
    books = face([4.0, 0, 0.75], [4.3, 0, 0.97], 12)        # the segment took the next book
    extents = {}
    for rule in (True, False):
        # no bound on class sizes here: without the size rule it would narrow the chair too
        m = ObjectMap("j", settings=MapperSettings(size_rule=rule, size_bound=100.0))
        for seq in range(8):
            bled = seq in (1, 4, 6)                         # three frames of eight
            m.integrate(seq, Cuboids.cat([
                detection(chair_bled if bled else chair, "chair", branch="2d" if bled else "3d"),
                detection(cup_bled if bled else cup, "cup", branch="2d" if bled else "3d"),
                detection(books if bled else book, "book", branch="3d" if bled else "2d")]))
        m.finish()
        objs = m.snapshot()
        assert sorted(objs.label_names) == ["book", "chair", "cup"]
        extents[rule] = {n: objs.extents[i] for i, n in enumerate(objs.label_names)}
    assert abs(extents[True]["chair"][0] - 0.5) < 0.03 and abs(extents[True]["cup"][0] - 0.08) < 0.03
    assert abs(extents[True]["book"][0] - 0.15) < 0.03
    assert extents[False]["chair"][0] > 0.85 and extents[False]["cup"][0] > 0.18 and extents[False]["book"][0] > 0.28


def test_an_object_only_one_branch_measured_keeps_that_branch_s_points():
    """The size rule prefers a branch's points, it does not need them: a chair only the 2D branch
    found, a book only the 3D branch found, keep the boxes of their points."""
    chair, book = face([0, 0, 0], [0.5, 0, 0.9]), face([2.0, 0, 0.75], [2.15, 0, 0.97], 8)
    m = ObjectMap("j")
    for seq in range(3):
        m.integrate(seq, Cuboids.cat([detection(chair, "chair", branch="2d"), detection(book, "book", branch="3d")]))
    objs = m.snapshot()
    got = {n: objs.extents[i] for i, n in enumerate(objs.label_names)}
    assert abs(got["chair"][0] - 0.5) < 0.03 and abs(got["book"][2] - 0.22) < 0.03


def seen_in_turn(first: np.ndarray, then: np.ndarray, cls: str) -> ObjectMap:
    """A finished map of three frames detecting ``first``, then three detecting ``then``."""
    m = ObjectMap("j")
    for seq in range(6):
        m.integrate(seq, detection(first if seq < 3 else then, cls))
    m.finish()
    return m


def test_two_partial_views_of_one_table_become_one_object():
    left, right = face([0, 0, 0.75], [1.2, 0.8, 0.75]), face([0.8, 0, 0.75], [2.0, 0.8, 0.75])
    objs = seen_in_turn(left, right, "table").snapshot()
    assert len(objs) == 1 and objs.label_names == ["table"]
    assert abs(objs.extents[0, 0] - 2.0) < 0.1


def test_the_side_of_a_table_seen_alone_joins_the_table_seen_whole():
    # first the far legs' side alone (no voxel in common with what the later views see), then
    # the top and the front from above: the side lies within the whole table's box, one object
    side = face([1.2, 0.05, 0.0], [1.2, 0.75, 0.7])
    whole = np.vstack([face([0, 0, 0.75], [1.2, 0.8, 0.75]), face([0, 0, 0], [0, 0.8, 0.72])])
    m = seen_in_turn(side, whole, "table")
    objs = m.snapshot()
    assert len(objs) == 1 and objs.label_names == ["table"]
    assert np.allclose(objs.extents[0], [1.2, 0.8, 0.75], atol=0.05)
    cup = face([0.5, 0.3, 0.76], [0.6, 0.4, 0.76], 4)       # on the table, within its box, another label
    m.integrate(6, Cuboids.cat([detection(whole, "table"), detection(cup, "cup")]))
    assert sorted(m.snapshot().label_names) == ["cup", "table"]


def table_piece(x0: float, x1: float, y0: float = 0.0, y1: float = 1.4, z: float = 0.75) -> np.ndarray:
    """A piece of a table top and the front edge below it, from x0 to x1."""
    return np.vstack([face([x0, y0, z], [x1, y1, z], 16), face([x0, y0, z - 0.3], [x1, y0, z], 16)])


def side_by_side_in_every_frame(pieces, cls: str, settings: MapperSettings | None = None) -> ObjectMap:
    m = ObjectMap("j", settings=settings)
    for seq in range(4):
        m.integrate(seq, Cuboids.cat([detection(p, cls, branch="3d") for p in pieces]))
    m.finish()
    return m


def test_the_pieces_of_a_long_table_seen_side_by_side_become_one_table():
    # a 4 m conference table the 3D branch sees as two halves between the chairs: neither box
    # holds the other, they share no voxel, and both are detected in every frame
    pieces = [table_piece(0.0, 1.95), table_piece(2.03, 4.0)]
    objs = side_by_side_in_every_frame(pieces, "table").snapshot()
    assert len(objs) == 1 and objs.label_names == ["table"]
    assert abs(objs.extents[0, 0] - 4.0) < 0.1 and abs(objs.extents[0, 1] - 1.4) < 0.1
    # pieces a metre apart are two tables
    apart = side_by_side_in_every_frame([table_piece(0.0, 1.5), table_piece(2.5, 4.0)], "table").snapshot()
    assert len(apart) == 2


def test_the_pieces_of_a_long_table_one_partly_hidden_become_one_table():
    # the far half seen only behind the chairs (its near 0.7 m hidden): the two footprints fill
    # 74 % of the footprint around both, still one table; two tables in an L (a desk and a side
    # table across its end) fill less and stay two
    pieces = [table_piece(0.0, 2.0), table_piece(2.05, 4.0, 0.7, 1.4)]
    objs = side_by_side_in_every_frame(pieces, "table").snapshot()
    assert len(objs) == 1 and objs.label_names == ["table"]
    assert abs(objs.extents[0, 0] - 4.0) < 0.1 and abs(objs.extents[0, 1] - 1.4) < 0.1
    ell = [table_piece(0.0, 2.0, 0.0, 0.8), table_piece(2.05, 2.85, 0.0, 2.0)]
    assert len(side_by_side_in_every_frame(ell, "table").snapshot()) == 2


def test_two_chairs_side_by_side_stay_two_chairs():
    # two chairs 5 cm apart fill the box around both as two table halves do, but a box
    # 1.05 m wide is no chair (the class's largest in the train split is about 0.6 m)
    chairs = [table_piece(0.0, 0.5, 0.0, 0.5, 0.45), table_piece(0.55, 1.05, 0.0, 0.5, 0.45)]
    objs = side_by_side_in_every_frame(chairs, "chair").snapshot()
    assert objs.label_names == ["chair", "chair"]
    assert np.allclose(sorted(objs.extents[:, 0]), [0.5, 0.5], atol=0.05)
    # the bound is what keeps them apart
    unbounded = side_by_side_in_every_frame(chairs, "chair", MapperSettings(size_bound=100.0)).snapshot()
    assert unbounded.label_names == ["chair"]


def test_two_cups_side_by_side_stay_two_cups():
    # only a large object is seen in side-by-side pieces: two cups 1 cm apart whose boxes the
    # 3D branch gives (a cup's geometry is its 3D segment's) fill the box around both and are
    # together within 1.5x the largest cup, but they are two cups
    cups = [face([0.0, 0.0, 0.75], [0.08, 0.08, 0.85], 6), face([0.09, 0.0, 0.75], [0.17, 0.08, 0.85], 6)]
    objs = side_by_side_in_every_frame(cups, "cup").snapshot()
    assert objs.label_names == ["cup", "cup"]
    assert np.allclose(sorted(objs.extents[:, 0]), [0.084, 0.084], atol=0.01)


def test_a_box_stays_within_the_size_its_class_gets():
    # a bottle (at most 9 cm across in the train split) whose masks run onto the table beside it
    # in every frame, half of them to the left, half to the right: its box stays where every
    # detection put points, no wider than 1.5 times the largest bottle
    bottle = np.vstack([face([0.0, 0.0, 0.75], [0.07, 0.0, 1.0], 8), face([0.0, 0.0, 0.75], [0.0, 0.07, 1.0], 8)])
    left, right = face([-0.25, 0.0, 0.75], [0.0, 0.07, 0.75], 8), face([0.07, 0.0, 0.75], [0.3, 0.07, 0.75], 8)
    def mapped(settings=None):
        m = ObjectMap("j", settings=settings)
        for seq in range(6):
            m.integrate(seq, detection(np.vstack([bottle, left if seq % 2 else right]), "bottle"))
        m.finish()
        return m.snapshot()
    objs = mapped()
    assert objs.label_names == ["bottle"]
    lo, hi = objs.centroids[0, 0] - objs.extents[0, 0] / 2, objs.centroids[0, 0] + objs.extents[0, 0] / 2
    assert objs.extents[0, 0] <= 1.5 * 0.09 + 0.01
    assert min(hi, 0.07) - max(lo, 0.0) >= 0.05                       # and it holds the bottle
    assert abs(objs.extents[0, 1] - 0.07) < 0.03                      # the narrow side is untouched
    assert mapped(MapperSettings(size_bound=100.0)).extents[0, 0] > 0.4   # the bound is what does it


def test_a_box_is_at_least_as_large_as_the_smallest_of_its_class():
    # a wine glass whose thin stem the depth never caught: its bowl alone is 10 cm high, while
    # no wine glass in the train split is under 17.5 cm; its box grows about its centre to that
    bowl = np.vstack([face([0.0, 0.0, 0.85], [0.08, 0.0, 0.95], 8), face([0.0, 0.0, 0.85], [0.0, 0.08, 0.95], 8)])
    def mapped(settings=None):
        m = ObjectMap("j", settings=settings)
        for seq in range(4):
            m.integrate(seq, detection(bowl, "wine glass"))
        m.finish()
        return m.snapshot()
    smallest = load_class_sizes()["smallest"]["wine glass"]
    objs = mapped()
    assert objs.label_names == ["wine glass"]
    assert abs(objs.extents[0, 2] - smallest[2]) < 1e-6 and abs(objs.centroids[0, 2] - 0.9) < 0.01
    assert np.allclose(objs.extents[0, :2], 0.08, atol=0.01)            # already as wide as wine glasses get
    assert abs(mapped(MapperSettings(size_prior=False)).extents[0, 2] - 0.1) < 0.01


def test_a_box_is_no_thicker_than_its_class_gets():
    # a wall clock 30 cm across at x = 0 whose far views' depth scattered points up to 25 cm in
    # front of it, a few in every frame: its shorter side is at most the thickest clock of the
    # train split (under 10 cm) and holds the clock's face, where every detection put points
    rng = np.random.default_rng(3)
    dial = face([0.0, -0.15, 1.5], [0.0, 0.15, 1.8], 10)
    def mapped(settings=None):
        m = ObjectMap("j", settings=settings)
        for seq in range(6):
            scatter = np.column_stack([rng.uniform(0.0, 0.25, 40), rng.uniform(-0.15, 0.15, 40), rng.uniform(1.5, 1.8, 40)])
            m.integrate(seq, detection(np.vstack([dial, scatter]), "clock"))
        m.finish()
        return m.snapshot()
    objs = mapped()
    widest = load_class_sizes()["widest_short_side"]["clock"]
    assert objs.label_names == ["clock"]
    lo = objs.centroids[0, 0] - objs.extents[0, 0] / 2
    assert objs.extents[0, 0] <= widest + 1e-6 and lo <= 0.01          # thin, from the face on
    assert abs(objs.extents[0, 1] - 0.3) < 0.03 and abs(objs.extents[0, 2] - 0.3) < 0.03
    assert mapped(MapperSettings(size_prior=False)).extents[0, 0] > 0.2


def test_a_box_spans_its_points_not_the_faces_of_their_voxels():
    # a 10 cm cube's faces: the box is 10 cm wide, not 12 (the 2 cm voxels' faces around it)
    cube = np.vstack([face([0, 0, 0.5], [0.1, 0.1, 0.5], 11), face([0, 0, 0.6], [0.1, 0.1, 0.6], 11),
                      face([0, 0, 0.5], [0, 0.1, 0.6], 11), face([0.1, 0, 0.5], [0.1, 0.1, 0.6], 11)])
    m = ObjectMap("j")
    for seq in range(3):
        m.integrate(seq, detection(cube + 0.003 * seq, "cup"))
    assert np.allclose(m.snapshot().extents[0], 0.1, atol=0.012)


def looking_along_x(x: float, sign: float = 1.0) -> np.ndarray:
    """A camera pose at (x, 0, 1) looking along +x (``sign`` 1) or -x (-1)."""
    T = np.array(T_LOOK_X, float)
    T[:3, 3] = [x, 0.0, 1.0]
    T[:3, 0] *= sign
    T[:3, 2] *= sign
    return T


def measured_from(points: np.ndarray, camera_x: float, rng) -> np.ndarray:
    """``points`` as a depth sensor at x = ``camera_x`` looking along x measures them: each
    off along x by the sensor's noise at its distance."""
    sigma = depth_sigma(np.abs(points[:, 0] - camera_x))
    return points + np.c_[rng.normal(0.0, 1.0, len(points)) * sigma, np.zeros((len(points), 2))]


def test_a_thin_object_seen_near_and_far_is_as_thin_as_the_near_views_show():
    # a television 4 cm deep on the wall at x = 2, seen from 1.5 m (sigma 4 mm) and from 7 m
    # (sigma 8 cm): the far views spread its points over 30 cm, the near ones do not (and most
    # views are near, so the median detection box does not extend it either)
    rng = np.random.default_rng(0)
    tv = np.vstack([face([2.0, -0.6, 0.8], [2.0, 0.6, 1.5], 30), face([2.04, -0.6, 0.8], [2.04, 0.6, 1.5], 30)])
    extents = {}
    for reach in (3.0, 0.0):
        m = ObjectMap("j", settings=MapperSettings(noise_reach=reach))
        for seq in range(6):
            m.integrate(seq, detection(measured_from(tv, 0.5, rng), "tv"), pose=looking_along_x(0.5))
        for seq in range(6, 10):
            m.integrate(seq, detection(measured_from(tv, -5.0, rng), "tv"), pose=looking_along_x(-5.0))
        extents[reach] = m.snapshot().extents[0]
    assert extents[3.0][0] < 0.1                      # 4 cm, the near views' noise and a voxel
    assert extents[0.0][0] > 0.3                      # every view alike: the far views' spread
    assert np.allclose(extents[3.0][1:], [1.2, 0.7], atol=0.08)


def test_a_side_only_seen_from_afar_still_counts():
    # a cabinet's front at x = 2 seen from 1.5 m; its back, 60 cm behind, and its top seen only
    # from 7 m behind
    rng = np.random.default_rng(1)
    front = face([2.0, -0.4, 0.5], [2.0, 0.4, 1.3], 20)
    back = np.vstack([face([2.6, -0.4, 0.5], [2.6, 0.4, 1.3], 20), face([2.0, -0.4, 1.3], [2.6, 0.4, 1.3], 20)])
    m = ObjectMap("j", settings=MapperSettings(boxes_extend=False))      # the box from the points alone
    for seq in range(4):
        m.integrate(seq, detection(measured_from(front, 0.5, rng), "refrigerator"), pose=looking_along_x(0.5))
    for seq in range(4, 8):
        m.integrate(seq, detection(measured_from(back, 9.6, rng), "refrigerator"), pose=looking_along_x(9.6, -1.0))
    objs = m.snapshot()
    assert len(objs) == 1
    assert objs.centroids[0, 0] + objs.extents[0, 0] / 2 > 2.5      # the back is in the box
    assert objs.centroids[0, 0] - objs.extents[0, 0] / 2 < 2.05     # and so is the front


def test_an_object_detected_once_among_many_frames_that_saw_it_is_pruned():
    cup = face([-1.5, -0.05, 0.45], [-1.5, 0.05, 0.55], 4)      # 1.5 m from the camera
    chair = face([0, 0.5, 0.0], [0, 1.0, 0.9])
    m = ObjectMap("j")
    first = m.integrate(0, Cuboids.cat([detection(cup, "cup"), detection(chair, "chair")]), view=view())
    cup_id = min(first.new)
    gone = []
    for seq in range(1, 9):                            # the chair again, the cup's place in view, no cup
        change = m.integrate(seq, detection(chair, "chair"), view=view())
        assert change.new == []
        gone += change.removed
        if seq == 3:
            existence = m.existence()
            assert existence[cup_id] < 0.5 < existence[cup_id + 1]
    gone += m.finish()
    assert gone == [cup_id] and m.snapshot().label_names == ["chair"]


def test_under_proposal_selection_an_object_no_2d_proposal_ever_confirmed_is_dropped():
    shelf = face([0, -1.0, 0.0], [0, -0.3, 1.2])       # what only the 3D branch calls a table
    chair = face([0, 0.5, 0.0], [0, 1.0, 0.9])

    def mapped(selected, chair_branch="3d", confirm_shelf_at=None):
        m = ObjectMap("j")
        for seq in range(6):
            shelf_branch = "both" if seq == confirm_shelf_at else "3d"
            m.integrate(seq, Cuboids.cat([detection(shelf, "table", branch=shelf_branch),
                                          detection(chair, "chair", branch=chair_branch if seq else "both")]),
                        view=view(), selected=selected)
        m.finish()
        return sorted(m.snapshot().label_names)

    assert mapped(selected=True) == ["chair"]                    # the chair: confirmed once, in frame 0
    assert mapped(selected=True, confirm_shelf_at=4) == ["chair", "table"]
    assert mapped(selected=False) == ["chair", "table"]          # fused: no selection; or the 2D branch was late


def test_an_object_hidden_or_out_of_view_counts_no_miss():
    cup = face([-1.5, -0.05, 0.45], [-1.5, 0.05, 0.55], 4)
    m = ObjectMap("j")
    for seq in range(3):
        m.integrate(seq, detection(cup, "cup"), view=view())
    hidden = view(depth=1.0)                          # something stands 1 m from the camera, in front of the cup
    behind = DepthView(view().depth, Camera(K, T_LOOK_X @ np.diag([-1, 1, -1, 1.0])))   # the camera turned round
    for seq in range(3, 20):
        m.integrate(seq, Cuboids.empty(), view=hidden if seq % 2 else behind)
    assert m.objects[1].misses == 0
    m.finish()
    assert m.snapshot().label_names == ["cup"]


def test_the_non_existence_share_is_reported_as_background():
    chair = face([0, 0.5, 0.0], [0, 1.0, 0.9])
    m = ObjectMap("j")
    for seq in range(6):
        m.integrate(seq, detection(chair, "chair") if seq < 2 else Cuboids.empty(), view=view())
    e = m.existence()[1]
    probs = m.snapshot().probs[0]
    assert 0.05 < e < 0.99
    assert np.isclose(probs.sum(), 1.0, atol=1e-5)
    # the class shares, sharpened (label_sharpness 2): 0.8 ** 2 against (C - 2) others of (0.2 / (C - 1)) ** 2
    other = 0.2 / (C - 1)
    chair = 0.8 ** 2 / (0.8 ** 2 + (C - 2) * other ** 2) * (1 - other)
    assert np.isclose(probs[CLASS_IDS["chair"]], chair * e, atol=1e-4)
    assert np.isclose(probs[CLASS_IDS[BACKGROUND]], other * e + (1 - e), atol=1e-4)


def test_frames_that_agree_report_their_class_above_a_single_detection():
    """An object's distribution is the average of its detections'; the map reports it sharpened,
    the background share untouched, and unsharpened with label_sharpness 1."""
    chair = face([0, 0.5, 0.0], [0, 1.0, 0.9])
    reported = {}
    for power in (1.0, 2.0, 3.0):
        m = ObjectMap("j", settings=MapperSettings(label_sharpness=power))
        for seq in range(4):
            m.integrate(seq, detection(chair, "chair"))
        reported[power] = m.snapshot().probs[0]
        assert np.isclose(reported[power].sum(), 1.0, atol=1e-5)
    e = m.existence()[1]
    assert np.isclose(reported[1.0][CLASS_IDS["chair"]], 0.8 * e, atol=1e-4)
    assert 0.8 * e < reported[2.0][CLASS_IDS["chair"]] < reported[3.0][CLASS_IDS["chair"]]
    background = [r[CLASS_IDS[BACKGROUND]] for r in reported.values()]
    assert np.allclose(background, background[0], atol=1e-6)


def test_state_is_bounded_by_the_objects_not_the_frames(tmp_path):
    chair = face([0, 0.5, 0.0], [0, 1.0, 0.9])
    m = ObjectMap("j", settings=MapperSettings(max_voxels=300))
    sizes = []
    rng = np.random.default_rng(0)
    for seq in range(400):
        m.integrate(seq, detection(chair + rng.normal(0, 0.01, chair.shape), "chair"), view=view())
        if seq in (50, 399):
            m.save(tmp_path / "m.json")
            sizes.append((tmp_path / "m.json").stat().st_size)
    assert len(m.objects) == 1 and len(m.objects[1].keys) <= 300
    assert sizes[1] < 1.5 * sizes[0] + 4000        # only the seqs and poses lists grow, by a few bytes a frame
    back = ObjectMap.load(tmp_path / "m.json")
    assert back.object_map() == m.object_map()
    assert np.array_equal(back.objects[1].sigma, m.objects[1].sigma) and np.isfinite(m.objects[1].sigma).all()


def test_a_side_cut_to_its_densest_window_keeps_the_part_inside_it():
    from fusemap.mapping.evidence import _densest_within
    x = np.r_[np.linspace(0.30, 0.38, 9), 0.6, 0.9]          # most detections' points near 0.3-0.38
    w = np.r_[np.full(9, 5), 1, 1]
    assert np.allclose(_densest_within(0.25, 0.95, x, w, 0.1), (0.30, 0.38))
    assert np.allclose(_densest_within(0.33, 0.95, x, w, 0.1), (0.33, 0.38))   # the side's part inside the window
    # a side (its points' trimmed tail) that holds none of the window becomes the window
    assert np.allclose(_densest_within(0.5, 0.95, x, w, 0.1), (0.30, 0.38))
