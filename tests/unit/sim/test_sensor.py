"""The Kinect look of the synthetic world (fusemap.sim.sensor): depth noise that grows with
distance and is quantised in disparity, dropouts where a structured-light camera gets no return,
flying pixels, motion blur, exposure, vignetting and JPEG; the default look left as it was."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from fusemap.sim.sensor import (KINECT, blur_streak, check_look, depth_step, disparity_quantise, jpeg,
                                kinect_colour, kinect_depth, vignette)
from fusemap.sim.world import World
from fusemap.types.units import depth_sigma


@pytest.mark.parametrize("z", [1.0, 2.0, 3.0, 4.0])
def test_depth_noise_grows_with_distance_as_specified(z):
    rng = np.random.default_rng(0)
    depth = kinect_depth(np.full((200, 200), z, np.float32), rng)
    err = depth[depth > 0] - z
    expected = np.sqrt(depth_sigma(z) ** 2 + depth_step(z) ** 2 / 12)      # noise, then the step's rounding
    assert (depth > 0).all()
    assert abs(err.mean()) < 0.1 * expected + 1e-3
    assert err.std() == pytest.approx(expected, rel=0.1)


def test_depth_is_quantised_in_disparity_so_its_step_grows_with_the_square_of_the_distance():
    fb = KINECT.focal * KINECT.baseline
    for z in (1.0, 2.0, 3.0):
        values = np.unique(disparity_quantise(np.linspace(z - 0.05, z + 0.05, 4001).astype(np.float32)))
        steps = np.diff(values)
        assert np.median(steps) == pytest.approx(z ** 2 / (8 * fb), rel=0.05)
    assert depth_step(3.0) == pytest.approx(0.0259, abs=5e-4) and depth_step(1.0) == pytest.approx(0.00287, abs=5e-5)
    assert disparity_quantise(np.zeros(3, np.float32)).tolist() == [0, 0, 0]


def test_flying_pixels_lie_between_the_two_surfaces_of_an_edge():
    z = np.full((60, 80), 3.0, np.float32)
    z[:, :40] = 1.0                                      # a near surface, its edge at column 40
    depth = kinect_depth(z, np.random.default_rng(1))
    edge = depth[:, 39:41]
    between = (edge > 1.1) & (edge < 2.8)
    assert between.mean() > 0.2                            # half the edge pixels fly, anywhere between
    assert ((depth[:, :35] > 0.9) & (depth[:, :35] < 1.1)).all() and ((depth[:, 45:] > 2.7) & (depth[:, 45:] < 3.3)).all()


def test_a_pixel_returns_no_depth_with_its_dropout_chance():
    rng = np.random.default_rng(2)
    dropout = np.zeros((100, 100), np.float32)
    dropout[:, 50:] = 0.5
    dropout[:10] = 1.0
    depth = kinect_depth(np.full((100, 100), 2.0, np.float32), rng, dropout=dropout)
    assert (depth[:10] == 0).all() and (depth[10:, :50] > 0).all()
    assert (depth[10:, 50:] == 0).mean() == pytest.approx(0.5, abs=0.05)


def test_motion_blur_streaks_along_the_motion():
    img = np.zeros((40, 60, 1), np.float32)
    img[20, 30] = 1.0
    out = blur_streak(img, 10.0, 0.0)
    row = out[20, :, 0]
    assert np.count_nonzero(row) == 11 and row.sum() == pytest.approx(1.0) and np.count_nonzero(out[:, 30, 0]) == 1
    assert blur_streak(img, 0.2, 0.1) is img                                  # under half a pixel: unchanged


def test_vignetting_darkens_the_corners_and_jpeg_leaves_8x8_blocks():
    v = vignette(48, 64, 0.35)
    assert v[24, 32, 0] == pytest.approx(1.0, abs=0.01) and v[0, 0, 0] == pytest.approx(0.65, abs=1e-5)
    rng = np.random.default_rng(3)
    smooth = np.repeat(np.linspace(40, 200, 64, dtype=np.float32)[None, :, None], 48, 0).repeat(3, 2)
    noisy = np.clip(smooth + rng.normal(0, 12, smooth.shape), 0, 255).astype(np.uint8)
    low, high = jpeg(noisy, 20), jpeg(noisy, 95)
    assert low.shape == noisy.shape and low.dtype == np.uint8
    err = lambda a: float(np.abs(a.astype(float) - noisy).mean())
    assert err(high) < err(low) and err(low) > 3                              # low quality loses more
    # block artefacts: the jump across 8x8 block borders is larger than inside the blocks
    d = np.abs(np.diff(low[..., 1].astype(float), axis=1))
    assert d[:, 7::8].mean() > d[:, 3::8].mean()


def test_the_kinect_colour_hits_its_exposure_whatever_the_light():
    rng = np.random.default_rng(4)
    for light in (0.02, 0.2, 0.9):
        lin = np.full((48, 64, 3), light, np.float32)
        rgb = kinect_colour(lin, rng)
        centre = rgb[16:32, 24:40].astype(float).mean() / 255
        assert 0.35 < centre < 0.75, (light, centre)                         # auto exposure: mid grey


def test_the_default_look_is_the_renderer_s_own_and_the_kinect_look_is_deterministic():
    poses, _ = World.build("office:4", 0, "day").trajectory(8)
    plain = World.build("office:4", 0, "day").render(poses[3], 160, 120, 3)
    named = World.build("office:4", 0, "day", sensor="render").render(poses[3], 160, 120, 3)
    assert np.array_equal(plain.rgb, named.rgb) and np.array_equal(plain.depth, named.depth)
    # the renderer's look as it was before the option (its bytes pinned)
    assert hashlib.sha256(plain.depth.tobytes()).hexdigest()[:12] == RENDER_DEPTH_SHA
    assert hashlib.sha256(plain.rgb.tobytes()).hexdigest()[:12] == RENDER_RGB_SHA
    a, b = (list(World.build("office:4", 0, "day", sensor="kinect").frames(3, 160, 120)) for _ in range(2))
    assert all(np.array_equal(x.rgb, y.rgb) and np.array_equal(x.depth, y.depth) for x, y in zip(a, b))
    assert not np.array_equal(a[0].rgb, list(World.build("office:4", 0, "day").frames(1, 160, 120))[0].rgb)
    with pytest.raises(ValueError, match="sensor look must be one of"):
        World.build("office:4", 0, "day", sensor="realsense")
    assert check_look("render") is None and check_look("kinect") is KINECT


def test_the_kinect_look_loses_depth_where_a_kinect_does():
    world = World.build("office:4", 0, "day")
    kinect = World.build("office:4", 0, "day", sensor="kinect")
    poses, _ = world.trajectory(8)
    lost_plain, lost_kinect, shadow_left, shadow_right = 0, 0, 0, 0
    for i in (1, 3, 5):
        a = world.render(poses[i], 320, 240, i)
        b = kinect.render(poses[i], 320, 240, i)
        seen = np.isfinite(a.true_depth)
        lost_plain += int((seen & (a.depth == 0)).sum())
        lost_kinect += int((seen & (b.depth == 0)).sum())
        # the projector sits to the camera's right (+x): its shadow falls to the left of near edges
        z = np.where(seen, a.true_depth, 1e3)
        near_left = z[:, 1:] + 0.3 < z[:, :-1]          # the pixel at column c+1 is nearer than c
        far_of_left_edge = np.zeros_like(seen)
        far_of_left_edge[:, :-1] = near_left
        near_right = z[:, :-1] + 0.3 < z[:, 1:]
        far_of_right_edge = np.zeros_like(seen)
        far_of_right_edge[:, 1:] = near_right
        shadow_left += int((far_of_left_edge & (b.depth == 0)).sum())
        shadow_right += int((far_of_right_edge & (b.depth == 0)).sum())
    assert lost_kinect > 1.3 * lost_plain
    assert shadow_left > 1.5 * shadow_right


RENDER_DEPTH_SHA, RENDER_RGB_SHA = "3f507063f855", "e6f8804e33a6"       # office:4 day, frame 3 of 8, 160x120


def test_clutter_is_background_placed_on_tables_shelves_and_floor_and_leaves_the_room_as_it_was():
    plain = World.build("office:2", 0, "day")
    busy = World.build("office:2", 0, "day", clutter=True)
    assert busy.ground_truth() == plain.ground_truth()                  # nothing of our classes added or moved
    assert [o.bounds[0].tolist() for o in busy.room.objects[:len(plain.room.objects)]] == \
        [o.bounds[0].tolist() for o in plain.room.objects]
    pieces = [o for o in busy.room.objects if "clutter" in o.tags]
    assert len(pieces) >= 10 and all(o.cls == "background" and o.instance == 0 for o in pieces)
    on_tables = [o for o in pieces if "floor" not in o.tags]
    assert len(on_tables) >= 5 and all(o.bounds[0][2] > 0.01 for o in on_tables)        # on a surface, off the floor
    assert any("on:table" in o.tags for o in on_tables)
    assert [o.bounds[0].tolist() for o in World.build("office:2", 0, "day", clutter=True).room.objects] == \
        [o.bounds[0].tolist() for o in busy.room.objects]                  # deterministic
    # what the camera sees of the clutter is background in the instance and class images
    poses, _ = busy.trajectory(12)
    changed = 0
    for i in range(0, 12, 3):
        a, b = plain.render(poses[i], 160, 120, i), busy.render(poses[i], 160, 120, i)
        moved = np.abs(a.true_depth - b.true_depth) > 0.01
        moved &= np.isfinite(a.true_depth) & np.isfinite(b.true_depth)
        changed += int(moved.sum())
        assert (b.instance[moved & (a.instance == 0)] == 0).all()
    assert changed > 100
