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


def test_refinement_settings_are_checked_and_the_table_shows_the_refined_columns(capsys):
    bench = load_script()
    with pytest.raises(SystemExit):
        bench.main(["--no-tum", "--no-synthetic", "--refine", "bogus=1"])
    assert "bogus" in capsys.readouterr().err
    assert {"radius", "max_correspondence_distance", "min_agreement", "depth_diff_max"} <= bench.REFINE_SETTINGS
    row = {"scene": "office:4", "ate_noisy": 0.1, "ate_odometry": 0.08, "rpe_odometry": 0.01, "lost": 5,
           "ms_odometry": 100.0}
    plain = bench._row(row)
    refined = bench._row({**row, "ate_refined": 0.02, "keyframes": 200, "loops_found": 40, "loops_kept": 38,
                          "ms_refined": 20.0})
    assert "0.0200" not in plain and "0.0200" in refined and " 38 " in refined
    with_omq = bench._row({**row, "ate_refined": 0.02, "keyframes": 200, "loops_found": 40, "loops_kept": 38,
                           "ms_refined": 20.0, "omq_true": 0.5, "omq_noisy": 0.2, "omq_odometry": 0.3,
                           "omq_refined": 0.45})
    assert with_omq.endswith("0.300     0.450")
