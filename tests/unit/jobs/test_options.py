"""What a job may be asked to run (fusemap/jobs/options.py): each source's kind, and each refusal
of check_request with the field it names and its words, exactly: the words the API answers the
same request with (one schema, JobOptions)."""

from __future__ import annotations

import pytest

from fusemap.jobs.errors import BadRequest
from fusemap.jobs.model import SourceKind
from fusemap.jobs.options import check_request

MODES = "3d, 2d, depthseg+2d, fused, fused+propsel"
SIZE_HELP = "image size must be WIDTHxHEIGHT with both at least 16 and at most 1920x1440, as in 320x240"


@pytest.mark.parametrize("source,options,kind", [
    ("office:2", {}, SourceKind.SYNTHETIC),
    ("miniroom:5", {"seed": 3, "frames": 2000, "size": "1920x1440", "time": "night", "window": 64,
                    "fusion": {"mode": "fused", "min_score": 0.4}}, SourceKind.SYNTHETIC),
    ("house:1", {"frames": 1, "size": "16x16", "time": "day", "window": 1}, SourceKind.SYNTHETIC),
    ("recordings/desk", {"window": 8}, SourceKind.SEQUENCE),
    ("recordings/desk_fr1", {"reader": {"camera": "freiburg2", "intrinsics": [525, 525.5, 319.5, 239.5],
                                        "depth_scale": 5000, "max_difference": 0.05}}, SourceKind.SEQUENCE),
    ("runs/robot.bag", {"reader": {"rgb_topic": "/camera/color/image_raw", "pose_topic": "/odom",
                                   "camera_frame": "camera_color_optical_frame", "world_frame": "map",
                                   "pose_frame": "base_link"}},
     SourceKind.SEQUENCE),
    ("desk", {}, SourceKind.SEQUENCE),
    ("live", {"fusion": {"nms_iou": 0.5}}, SourceKind.LIVE),
])
def test_an_allowed_request_gives_its_source_kind(source, options, kind):
    assert check_request(source, "fused", options) is kind


@pytest.mark.parametrize("source,mode,options,field,problem", [
    ("office:2", "4d", {}, "mode", f"'4d' is not one of {MODES}"),
    ("office:2", "fused", [], "options", "must be an object"),
    ("", "fused", {}, "source",
     "must be a scene name (office:2), a sequence path under the data root, or 'live'"),
    (None, "fused", {}, "source",
     "must be a scene name (office:2), a sequence path under the data root, or 'live'"),
    ("garage:2", "fused", {}, "source",
     "unknown environment 'garage' in scene 'garage:2'; choose from miniroom, house, apartment, office, company"),
    ("office:9", "fused", {}, "source", "scene 'office:9' needs a variation 1..5, as in 'office:2'"),
    ("office:2", "fused", {"speed": 2}, "options",
     "unknown option(s) ['speed']; a job takes ['frames', 'fusion', 'gravity', 'pose_noise', 'poses', 'reader', 'seed', 'size', 'time', 'window']"),
    ("recordings/desk", "fused", {"frames": 10, "seed": 1}, "options",
     "unknown option(s) ['frames', 'seed']; sequence sources take ['fusion', 'gravity', 'poses', 'reader', 'window']"),
    ("live", "fused", {"time": "day"}, "options",
     "unknown option(s) ['time']; live sources take ['fusion', 'window']"),
    ("office:2", "fused", {"reader": {"camera": "freiburg1"}}, "options",
     "unknown option(s) ['reader']; synthetic sources take ['frames', 'fusion', 'gravity', 'pose_noise', 'poses', 'seed', 'size', 'time', 'window']"),
    ("desk", "fused", {"reader": {"camera": "kinect"}}, "options.reader.camera",
     "must be one of freiburg1, freiburg2, freiburg3, ros_default"),
    ("desk", "fused", {"reader": {"intrinsics": [0, 500, 320, 240]}}, "options.reader.intrinsics",
     "must be [fx, fy, cx, cy]: four finite numbers, fx and fy above 0, cx and cy at least 0"),
    ("desk", "fused", {"reader": {"depth_scale": 0}}, "options.reader.depth_scale", "must be a number in (0, 100000]"),
    ("desk", "fused", {"reader": {"max_difference": 2}}, "options.reader.max_difference",
     "must be a number of seconds in (0, 1]"),
    ("desk", "fused", {"reader": {"pose_topic": "/odom; rm"}}, "options.reader.pose_topic", "must be a ROS topic name"),
    ("desk", "fused", {"reader": {"world_frame": ""}}, "options.reader.world_frame", "must be a tf frame id"),
    ("desk", "fused", {"reader": {"gain": 2}}, "options.reader", (
        "unknown reader option 'gain'; known: ['camera', 'camera_frame', 'depth_scale', 'depth_topic', 'info_topic', "
        "'intrinsics', 'max_difference', 'pose_frame', 'pose_topic', 'rgb_topic', 'world_frame']")),
    ("office:2", "fused", {"window": 0}, "options.window", "must be an integer from 1 to 64 (frames in flight)"),
    ("office:2", "fused", {"window": 65}, "options.window", "must be an integer from 1 to 64 (frames in flight)"),
    ("live", "fused", {"window": True}, "options.window", "Input should be a valid integer"),   # a wrong JSON type
    ("recordings/desk", "fused", {"window": 4.5}, "options.window", "Input should be a valid integer"),
    ("office:2", "fused", {"fusion": "strict"}, "options.fusion",
     "Input should be a valid dictionary or instance of FusionOptions"),
    ("office:2", "fused", {"fusion": {"mode": "3d"}}, "options.fusion.mode",
     "when given, must be the job's mode ('fused'), not '3d'"),
    ("office:2", "fused", {"fusion": {"min_score": 1.5}}, "options.fusion.min_score", "must be a number in [0, 1]"),
    ("live", "fused", {"fusion": {"speed": 1}}, "options.fusion", (
        "unknown fusion option 'speed'; known: ['downweight', 'keyframe_interval', 'keyframe_rotation', "
        "'keyframe_translation', 'max_lag', 'min_points', 'min_score', 'mode', 'nms_iou', "
        "'propsel_iou', 'trim_percentile', 'unconfirmed']")),
    ("office:2", "fused", {"fusion": {"keyframe_rotation": 200}}, "options.fusion.keyframe_rotation",
     "must be a number in [0, 180]"),
    ("office:2", "fused", {"fusion": {"max_lag": 0.5}}, "options.fusion.max_lag",
     "applies to live jobs only (a recorded or synthetic job's source waits for fusion: its frames are never "
     "skipped for lag)"),
    ("office:2", "fused", {"seed": "1"}, "options.seed", "Input should be a valid integer"),
    ("office:2", "fused", {"seed": -1}, "options.seed", "must be an integer from 0 to 2147483647"),
    ("office:2", "fused", {"frames": 0}, "options.frames", "must be an integer from 1 to 2000"),
    ("office:2", "fused", {"frames": 2001}, "options.frames", "must be an integer from 1 to 2000"),
    ("office:2", "fused", {"frames": True}, "options.frames", "Input should be a valid integer"),
    ("office:2", "fused", {"size": "320by240"}, "options.size", SIZE_HELP),
    ("office:2", "fused", {"size": "8x8"}, "options.size", SIZE_HELP),
    ("office:2", "fused", {"size": "1921x1080"}, "options.size", SIZE_HELP),
    ("office:2", "fused", {"size": "1920x1441"}, "options.size", SIZE_HELP),
    ("office:2", "fused", {"time": "dusk"}, "options.time", "must be 'day' or 'night'"),
])
def test_each_refusal_names_its_field_and_the_problem(source, mode, options, field, problem):
    with pytest.raises(BadRequest) as refused:
        check_request(source, mode, options)
    err = refused.value
    assert (err.field, err.code) == (field, "bad_request")
    assert err.problem == problem
    assert str(err) == f"{field}: {err.problem}"


def test_the_tum_cameras_a_job_may_name_are_the_readers():
    from fusemap.jobs.options import ReaderOptions
    from fusemap.sequence.tum import TUM_CAMERAS

    allowed = ReaderOptions.model_json_schema()["properties"]["camera"]["enum"]
    assert sorted(allowed) == sorted(TUM_CAMERAS)


def test_every_reader_option_is_taken_by_some_layout():
    from fusemap.jobs.options import ReaderOptions
    from fusemap.sequence import LAYOUTS, reader_options

    taken = set().union(*(reader_options(layout) for layout in LAYOUTS))
    assert set(ReaderOptions.model_fields) <= taken
