"""``options.poses``, ``options.gravity`` and ``options.pose_noise``: allowed where they apply, refused naming the
field everywhere else (the coordinator's check_request, which the API and the bus share, and
the source service's own check)."""

from __future__ import annotations

import pytest

from fusemap.jobs.errors import BadRequest
from fusemap.jobs.model import SourceKind
from fusemap.jobs.options import GRAVITY, JobOptions, check_request
from proto import SourceRequest
from services.source.main import Refused, check_poses, check_synthetic


def test_poses_are_taken_by_sequence_and_synthetic_jobs():
    assert check_request("office:5", "3d", {"poses": "odometry", "pose_noise": "odometry"}) is SourceKind.SYNTHETIC
    assert check_request("seqs/desk", "3d", {"poses": "recording"}) is SourceKind.SEQUENCE


@pytest.mark.parametrize("source, options, field, words", [
    ("seqs/desk", {"poses": "gps"}, "options.poses", "must be 'recording' or 'odometry'"),
    ("office:5", {"poses": 3}, "options.poses", "must be 'recording' or 'odometry'"),
    ("live", {"poses": "odometry"}, "options.poses", "a live job's poses are its bridge's"),
    ("office:5", {"pose_noise": "wheel"}, "options.pose_noise", "must be 'none' or 'odometry'"),
    ("seqs/desk", {"pose_noise": "odometry"}, "options", "unknown option(s) ['pose_noise']"),
])
def test_a_bad_pose_option_is_refused_naming_it(source, options, field, words):
    with pytest.raises(BadRequest) as e:
        check_request(source, "3d", options)
    assert e.value.field == field and words in e.value.problem


def test_the_source_service_refuses_a_bad_pose_option_itself():
    ok = SourceRequest("j1", "miniroom:1", "synthetic", "3d", {"frames": 2, "poses": "odometry", "pose_noise": "odometry"})
    assert check_synthetic(ok)[0] == 2
    for options, field in (({"frames": 2, "poses": "gps"}, "options.poses"),
                           ({"frames": 2, "pose_noise": "gps"}, "options.pose_noise")):
        with pytest.raises(Refused) as e:
            check_synthetic(SourceRequest("j1", "miniroom:1", "synthetic", "3d", options))
        assert e.value.field == field and e.value.code == "bad_request"


# -- options.gravity -------------------------------------------------------------------------------

def test_gravity_is_taken_by_sequence_and_synthetic_jobs_and_documented_with_its_values():
    for value in GRAVITY:
        assert check_request("seqs/desk", "3d", {"gravity": value}) is SourceKind.SEQUENCE
    assert check_request("office:5", "3d", {"poses": "odometry", "gravity": "planes"}) is SourceKind.SYNTHETIC
    assert GRAVITY == ("recording", "planes", "imu", "auto")
    schema = JobOptions.model_json_schema()["properties"]["gravity"]
    assert schema["enum"] == list(GRAVITY)
    assert "z is up" in schema["description"] and "after poses" in schema["description"]


@pytest.mark.parametrize("source, options, field, words", [
    ("seqs/desk", {"gravity": "down"}, "options.gravity", "must be 'recording', 'planes', 'imu' or 'auto'"),
    ("office:5", {"gravity": 3}, "options.gravity", "must be 'recording', 'planes', 'imu' or 'auto'"),
    ("seqs/desk", {"gravity": None}, "options.gravity", "must be 'recording', 'planes', 'imu' or 'auto'"),
    ("live", {"gravity": "planes"}, "options.gravity", "a live job's map frame is its bridge's"),
    ("live", {"gravity": "recording"}, "options.gravity", "gravity applies to sequence and synthetic jobs"),
])
def test_a_bad_gravity_option_is_refused_naming_it(source, options, field, words):
    with pytest.raises(BadRequest) as e:
        check_request(source, "3d", options)
    assert e.value.field == field and words in e.value.problem, (e.value.field, e.value.problem)


def test_the_source_service_refuses_a_bad_gravity_option_with_the_schemas_words():
    ok = SourceRequest("j1", "miniroom:1", "synthetic", "3d", {"frames": 2, "poses": "odometry", "gravity": "auto"})
    assert check_synthetic(ok)[0] == 2
    with pytest.raises(Refused) as e:
        check_synthetic(SourceRequest("j1", "miniroom:1", "synthetic", "3d", {"frames": 2, "gravity": "up"}))
    assert (e.value.code, e.value.field, e.value.problem) == \
        ("bad_request", "options.gravity", "must be 'recording', 'planes', 'imu' or 'auto'")
    with pytest.raises(Refused) as e:
        check_poses({"poses": "gps"})
    assert (e.value.field, e.value.problem) == ("options.poses", "must be 'recording' or 'odometry'")


@pytest.fixture
def submitted(monkeypatch) -> list:
    """What ``fusemap job`` submits, (source, options) each, instead of submitting it (exit 2)."""
    from fusemap.cli import job as cli_job

    sent = []

    def submit(api, source, mode, options, token_file=None):
        sent.append((source, options))
        raise cli_job.JobError("stop here")

    monkeypatch.setattr(cli_job, "_submit", submit)
    return sent


def test_fusemap_job_sends_gravity_and_poses_as_options(submitted):
    from fusemap.cli import main

    assert main(["job", "--source", "seqs/desk", "--poses", "odometry", "--gravity", "planes"]) == 2
    assert submitted == [("seqs/desk", {"poses": "odometry", "gravity": "planes"})]
    with pytest.raises(SystemExit):
        main(["job", "--source", "seqs/desk", "--gravity", "down"])


def test_fusemap_job_sends_reader_options(submitted, capsys):
    from fusemap.cli import main

    assert main(["job", "--source", "runs/robot.bag", "--reader", "rgb_topic=/camera/color/image_raw",
                 "--reader", "intrinsics=[525, 525, 319.5, 239.5]", "--reader", "max_difference=0.03",
                 "--poses", "odometry"]) == 2
    sent = [options for _, options in submitted]
    assert sent == [{"reader": {"rgb_topic": "/camera/color/image_raw", "intrinsics": [525, 525, 319.5, 239.5],
                                "max_difference": 0.03}, "poses": "odometry"}]
    # the options the CLI builds are the ones the API's schema takes
    JobOptions.model_validate(sent[0])
    assert main(["job", "--source", "runs/robot.bag", "--reader", "rgb_topic"]) == 2
    assert "--reader takes KEY=VALUE, got 'rgb_topic'" in capsys.readouterr().err


def test_fusemap_job_sends_fusion_options_as_the_api_takes_them(submitted, capsys):
    from fusemap.cli import main

    assert main(["job", "--source", "tum/rgbd_dataset_freiburg1_rpy", "--fusion", "keyframe_translation=0.05",
                 "--fusion", "keyframe_rotation=5", "--fusion", "unconfirmed=drop"]) == 2
    sent = [options for _, options in submitted]
    assert sent == [{"fusion": {"keyframe_translation": 0.05, "keyframe_rotation": 5, "unconfirmed": "drop"}}]
    JobOptions.model_validate(sent[0])
    assert main(["job", "--source", "office:5", "--fusion", "max_lag"]) == 2
    assert "--fusion takes KEY=VALUE, got 'max_lag'" in capsys.readouterr().err
