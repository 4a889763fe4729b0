"""bench/bench_odometry.py's own parts: the cache of rendered loops (read back exactly, without
rendering) and ``--set`` (the odometry's settings from the command line, refused when wrong)."""

import argparse

import numpy as np
import pytest

from fusemap.sim.world import World
from tests.bench_scripts import load_bench


def load_script():
    return load_bench("bench_odometry")


def test_a_cached_loop_is_read_back_exactly_without_rendering(tmp_path, monkeypatch):
    bench = load_script()
    args = argparse.Namespace(cache=tmp_path, width=64, height=48, dense=3)
    world = World.build("miniroom:4", 0, "day")
    poses, _ = world.trajectory(6)
    first = [tuple(None if a is None else np.array(a) for a in item[1:]) for item in bench.rendered_loop(world, "miniroom:4", poses, args)]
    folder = tmp_path / "miniroom_4_64x48_6"
    assert (folder / "done").exists() and np.load(folder / "rgb.npy").shape == (6, 48, 64, 3)

    def no_render(*a, **kw):
        raise AssertionError("rendered although the loop is cached")

    monkeypatch.setattr(World, "render", no_render)
    again = list(bench.rendered_loop(world, "miniroom:4", poses, args))
    assert [i for i, *_ in again] == list(range(6))
    for (rgb, depth, instance, semantic), (_, rgb2, depth2, instance2, semantic2) in zip(first, again):
        assert np.array_equal(rgb, rgb2) and np.array_equal(depth, depth2)
    # instance and semantic images are kept for the mapped frames (every dense-th) only
    assert [x[3] is None for x in again] == [False, True, True, False, True, True]
    assert np.array_equal(again[3][3], first[3][2]) and np.array_equal(again[3][4], first[3][3])
    # another size is another loop: it would render
    with pytest.raises(AssertionError, match="rendered"):
        list(bench.rendered_loop(world, "miniroom:4", poses, argparse.Namespace(cache=tmp_path, width=32, height=24, dense=3)))


def test_settings_come_from_the_command_line_and_wrong_ones_are_refused(capsys):
    bench = load_script()
    assert bench.odometry_setting("depth_ranges=[4,8]") == ("depth_ranges", (4, 8))
    assert bench.odometry_setting("agreement_slack=0.05") == ("agreement_slack", 0.05)
    for bad in ("agreement_slack", "depth_ranges=[4", "1x=2"):
        with pytest.raises(argparse.ArgumentTypeError):
            bench.odometry_setting(bad)
    with pytest.raises(SystemExit):
        bench.main(["--no-tum", "--no-synthetic", "--set", "bogus=1"])
    assert "bogus" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench.main(["--no-tum", "--no-synthetic", "--set", "depth_ranges=[]"])
    assert "depth_ranges" in capsys.readouterr().err
