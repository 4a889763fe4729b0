"""What a job may be asked to run: its options, checked by one set of rules wherever a job is made.

:class:`JobOptions` (with :class:`FusionOptions`) is the one schema of a job's options: the API
declares ``POST /jobs`` with it (so the ranges are in the OpenAPI document and a client can check
before it asks), and the coordinator checks every :class:`proto.JobCommand` it is sent with it
(:func:`check_request`), so a job created on the bus is held to the same rules, refused with the
same words. A value that breaks a rule is a ``bad_value`` error (the API answers 400 naming the
field); a value of the wrong JSON type keeps pydantic's error (422). What depends on the source
(``seed``, ``frames``, ``size``, ``time`` and ``pose_noise`` only for a synthetic scene, ``reader`` only
for a recorded sequence, ``poses`` and ``gravity`` not for a live job) is :func:`check_request`'s.
The values of ``poses`` and ``gravity`` (:data:`POSES`, :data:`GRAVITY`) are the source service's too.
"""

from __future__ import annotations

import enum
import math
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel, BeforeValidator, ConfigDict, Field, StrictInt, StrictStr, ValidationError, WrapValidator, model_validator,
)
from pydantic_core import PydanticCustomError

from fusemap.api_models import Mode, strip_null_defaults
from fusemap.jobs.errors import BadRequest
from fusemap.jobs.model import SourceKind
from fusemap.perception.fusion import FusionSettings
from fusemap.perception.modes import MODES
from fusemap.sim.scenes import parse_scene

# The kind of error a rule raises: the API answers 400 (a value not allowed); "_type" and
# "missing" errors (the JSON's shape) are 422.
BAD_VALUE = "bad_value"


class _Request(BaseModel):
    """A request object: unknown keys are refused."""

    model_config = ConfigDict(extra="forbid", json_schema_extra=strip_null_defaults)


def rule(problem: str) -> WrapValidator:
    """Annotated metadata: a value that breaks the field's constraints is refused with ``problem``
    (a 400 naming the field); a value of the wrong JSON type keeps pydantic's error (a 422)."""
    def check(value, handler):
        try:
            return handler(value)
        except ValidationError as e:
            if any(err["type"].endswith("_type") for err in e.errors()):
                raise
            raise PydanticCustomError(BAD_VALUE, problem) from None
    return WrapValidator(check)


def bad_value(problem: str) -> PydanticCustomError:
    return PydanticCustomError(BAD_VALUE, problem)


def unknown_keys(model: type[BaseModel], data) -> list[str]:
    """The keys of a request object ``data`` that ``model`` has no field for, sorted."""
    return sorted(set(data) - set(model.model_fields), key=str) if isinstance(data, dict) else []


def refuse_unknown_keys(model: type[BaseModel], data, problem) -> None:
    """Refuse ``data`` when it has keys ``model`` has no field for, in the words
    ``problem(unknown, known)`` gives (both sorted lists)."""
    unknown = unknown_keys(model, data)
    if unknown:
        raise bad_value(problem(unknown, sorted(model.model_fields)))


# -- the vocabulary ---------------------------------------------------------------------------------
def _integral(value):
    """4.0 is the integer 4 (JSON Schema's integers are the numbers without a fraction); true is not."""
    return int(value) if isinstance(value, float) and value.is_integer() else value


def json_int(ge: int, le: int, problem: str):
    """A JSON integer from ``ge`` to ``le`` (never a bool, a string or a number with a fraction);
    one out of range is refused with ``problem``."""
    return Annotated[StrictInt, Field(ge=ge, le=le), BeforeValidator(_integral), rule(problem)]


MODE_HELP = f"must be one of {', '.join(MODES)}"


def _mode_checked(value, handler):
    try:
        return handler(value)
    except ValidationError:
        raise bad_value(f"{value!r} is not one of {', '.join(MODES)}") from None


ModeField = Annotated[Mode, WrapValidator(_mode_checked)]


class TimeOfDay(str, enum.Enum):
    DAY = "day"
    NIGHT = "night"


class FusionOptions(_Request):
    """Fusion settings of a job (``fusemap.perception.fusion.FusionSettings``; the same rules)."""

    mode: ModeField = Field(None, description="the fusion mode; when given, it must be the job's mode")
    propsel_iou: Annotated[float, Field(strict=True, gt=0, le=1, allow_inf_nan=False),
                           rule("must be a number in (0, 1]")] = Field(
        None, description="3D IoU above which a 2D proposal confirms a 3D one (0.5)")
    unconfirmed: Annotated[Literal["drop", "downweight"], rule("fusion option 'unconfirmed' must be 'drop' or 'downweight'")] = Field(
        None, description="what proposal selection does with an unconfirmed 3D proposal (downweight)")
    downweight: Annotated[float, Field(strict=True, ge=0, le=1, allow_inf_nan=False),
                          rule("must be a number in [0, 1]")] = Field(
        None, description="the factor an unconfirmed 3D proposal's score is multiplied by (0.5)")
    nms_iou: Annotated[float, Field(strict=True, gt=0, le=1, allow_inf_nan=False),
                       rule("must be a number in (0, 1]")] = Field(
        None, description="3D IoU above which 3D NMS suppresses the weaker cuboid (0.4)")
    min_points: json_int(1, 1_000_000, "must be an integer from 1 to 1000000") = Field(
        None, description="object points Algorithm 1 needs to fit a cuboid (20)")
    trim_percentile: Annotated[float, Field(strict=True, ge=0, lt=50, allow_inf_nan=False),
                               rule("must be a number in [0, 50)")] = Field(
        None, description="per-axis trimming of the rectified points, percent (2.0)")
    min_score: Annotated[float, Field(strict=True, ge=0, le=1, allow_inf_nan=False),
                         rule("must be a number in [0, 1]")] = Field(
        None, description="detections under this score are dropped (0.05)")
    keyframe_translation: Annotated[float, Field(strict=True, ge=0, le=100, allow_inf_nan=False),
                                    rule("must be a number in [0, 100]")] = Field(
        None, description="keyframes: metres the camera moves from the last mapped frame that make a frame worth "
                          "mapping; the others are skipped (0: off; a live job's default FUSEMAP_LIVE_KEYFRAME_TRANSLATION)")
    keyframe_rotation: Annotated[float, Field(strict=True, ge=0, le=180, allow_inf_nan=False),
                                 rule("must be a number in [0, 180]")] = Field(
        None, description="keyframes: degrees the camera turns likewise (0: off; live: FUSEMAP_LIVE_KEYFRAME_ROTATION)")
    keyframe_interval: Annotated[float, Field(strict=True, ge=0, le=3600, allow_inf_nan=False),
                                 rule("must be a number in [0, 3600]")] = Field(
        None, description="keyframes: seconds (of the frames' stamps) after the last mapped frame that make one "
                          "anyway (0: never; live: FUSEMAP_LIVE_KEYFRAME_INTERVAL)")
    max_lag: Annotated[float, Field(strict=True, ge=0, le=60, allow_inf_nan=False),
                       rule("must be a number in [0, 60]")] = Field(
        None, description="live jobs: seconds a frame may wait in fusion for its turn before it is skipped, so the "
                          "map never falls behind the camera by much more (0: never; FUSEMAP_LIVE_MAX_LAG)")

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data):
        refuse_unknown_keys(cls, data, lambda unknown, known: f"unknown fusion option {unknown[0]!r}; known: {known}")
        if isinstance(data, dict) and isinstance(data.get("unconfirmed"), str) and \
                data["unconfirmed"] not in ("drop", "downweight"):
            raise bad_value("fusion option 'unconfirmed' must be 'drop' or 'downweight'")
        return data

    @model_validator(mode="after")
    def _fusion_accepts_them(self) -> "FusionOptions":
        """Whatever else FusionSettings.from_options refuses is refused with its words (the
        fusion service builds its settings from these options with it)."""
        try:
            FusionSettings.from_options(self.model_dump(mode="json", exclude_unset=True))
        except ValueError as e:
            raise bad_value(str(e)) from None
        return self


# a ROS topic, as a bag names it; a tf frame id
RosTopic = Annotated[StrictStr, Field(pattern=r"^[A-Za-z0-9_~/][A-Za-z0-9_/]{0,254}$"), rule("must be a ROS topic name")]
TfFrame = Annotated[StrictStr, Field(pattern=r"^[A-Za-z0-9_/.-]{1,255}$"), rule("must be a tf frame id")]


def _positive_quad(value):
    if not (isinstance(value, list) and len(value) == 4 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
            and value[0] > 0 and value[1] > 0 and value[2] >= 0 and value[3] >= 0):
        raise bad_value("must be [fx, fy, cx, cy]: four finite numbers, fx and fy above 0, cx and cy at least 0")
    return [float(v) for v in value]


class ReaderOptions(_Request):
    """How a recorded sequence is read (a sequence source only). Each layout takes some of them
    (the source service refuses one the sequence's layout does not take, naming it): TUM
    ``camera``, ``intrinsics``, ``depth_scale``, ``max_difference``; ROS bags the topics, the tf
    frames and ``max_difference``."""

    camera: Annotated[Literal["freiburg1", "freiburg2", "freiburg3", "ros_default"],
                      rule("must be one of freiburg1, freiburg2, freiburg3, ros_default")] = Field(
        None, description="TUM: the camera whose calibration to use (default: read off the folder's name)")
    intrinsics: Annotated[list, BeforeValidator(_positive_quad)] = Field(
        None, description="TUM: the colour camera's [fx, fy, cx, cy] in pixels (wins over camera)")
    depth_scale: Annotated[float, Field(strict=True, gt=0, le=100_000, allow_inf_nan=False),
                           rule("must be a number in (0, 100000]")] = Field(
        None, description="TUM: depth image units per metre (5000)")
    max_difference: Annotated[float, Field(strict=True, gt=0, le=1, allow_inf_nan=False),
                              rule("must be a number of seconds in (0, 1]")] = Field(
        None, description="TUM, ROS bags: the most a colour and a depth stamp may differ to pair (0.02)")
    rgb_topic: RosTopic = Field(
        None, description="ROS bags: the colour image topic (default: the one there is)")
    depth_topic: RosTopic = Field(
        None, description="ROS bags: the depth image topic")
    info_topic: RosTopic = Field(
        None, description="ROS bags: the CameraInfo topic")
    pose_topic: RosTopic = Field(
        None, description="ROS bags: a PoseStamped or Odometry topic (else /tf)")
    camera_frame: TfFrame = Field(
        None, description="ROS bags: the camera's optical frame in /tf (default: the images' frame_id)")
    world_frame: TfFrame = Field(
        None, description="ROS bags: the map frame in /tf (default: the root above the camera)")
    pose_frame: TfFrame = Field(
        None, description="ROS bags: the frame the pose topic gives the pose of, composed with tf to the "
                          "camera (default: an Odometry's child_frame_id)")

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data):
        refuse_unknown_keys(cls, data, lambda unknown, known: f"unknown reader option {unknown[0]!r}; known: {known}")
        return data


def one_of(values) -> str:
    """``values`` in words: "must be 'a', 'b' or 'c'"."""
    quoted = [repr(v) for v in values]
    return "must be " + (", ".join(quoted[:-1]) + " or " + quoted[-1] if len(quoted) > 1 else quoted[0])


# options.poses: the recording's, or RGB-D odometry's (fusemap.sequence.odometry)
POSES = ("recording", "odometry")
# options.gravity: the poses as given, or re-expressed in a gravity-aligned map frame with "up"
# estimated by fusemap.sequence.gravity (from the depth's planes, TUM's accelerometer, or either)
GRAVITY = ("recording", "planes", "imu", "auto")


# WIDTHxHEIGHT, 16 to 1920 by 16 to 1440
SIZE_PATTERN = (r"^(1[6-9]|[2-9][0-9]|[1-9][0-9]{2}|1[0-8][0-9]{2}|19[01][0-9]|1920)"
                r"x(1[6-9]|[2-9][0-9]|[1-9][0-9]{2}|1[0-3][0-9]{2}|14[0-3][0-9]|1440)$")


class JobOptions(_Request):
    """A job's options: ``window`` and ``fusion`` for every source; ``reader`` for a recorded
    sequence only; ``seed``, ``frames``, ``size``, ``time`` and ``pose_noise`` for a synthetic
    scene only; ``poses`` and ``gravity`` for a sequence or a synthetic scene (a live job's poses
    are its bridge's)."""

    window: json_int(1, 64, "must be an integer from 1 to 64 (frames in flight)") = Field(
        None, description="frames in flight (sent, not yet fused); default FUSEMAP_JOB_WINDOW")
    fusion: FusionOptions = Field(None, description="fusion settings")
    reader: ReaderOptions = Field(None, description="recorded sequence: how it is read (its layout's options)")
    seed: json_int(0, 2**31 - 1, "must be an integer from 0 to 2147483647") = Field(
        None, description="synthetic scene: the seed of its layout and noise (0)")
    frames: json_int(1, 2000, "must be an integer from 1 to 2000") = Field(
        None, description="synthetic scene: frames to render (default: one loop of the room)")
    size: Annotated[StrictStr, Field(pattern=SIZE_PATTERN, examples=["320x240"]),
                    rule("image size must be WIDTHxHEIGHT with both at least 16 and at most 1920x1440, as in 320x240")] = Field(
        None, description="synthetic scene: WIDTHxHEIGHT, each at least 16, at most 1920x1440 (320x240)")
    time: Annotated[TimeOfDay, rule("must be 'day' or 'night'")] = Field(
        None, description="synthetic scene: day or night (default: by variation)")
    poses: Annotated[Literal[POSES], rule(one_of(POSES))] = Field(
        None, description="sequence or synthetic scene: the frames' poses, the recording's (or the scene's reported "
                          "ones) or estimated from the images by RGB-D odometry, starting at the first frame's "
                          "recorded pose (recording); a live job's poses are its bridge's")
    gravity: Annotated[Literal[GRAVITY], rule(one_of(GRAVITY))] = Field(
        None, description="sequence or synthetic scene: the map frame, the poses' own (recording) or turned so "
                          "that z is up, 'up' estimated from the depth's horizontal planes (planes), from TUM's "
                          "accelerometer.txt (imu), or planes with the accelerometer as fallback (auto); applied "
                          "after poses (recording); a live job's frame is its bridge's")
    pose_noise: Annotated[Literal["none", "odometry"], rule("must be 'none' or 'odometry'")] = Field(
        None, description="synthetic scene: the poses reported with the true images, the true ones or those a "
                          "robot's odometry would report, drifting (none; fusemap.sim.pose_noise)")

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data):
        refuse_unknown_keys(cls, data, lambda unknown, known: f"unknown option(s) {unknown}; a job takes {known}")
        return data

    def as_dict(self) -> dict[str, Any]:
        """The options as the coordinator takes them (the keys given, JSON values)."""
        return self.model_dump(mode="json", exclude_unset=True)


SYNTHETIC_OPTIONS = frozenset({"seed", "frames", "size", "time", "pose_noise"})   # what only a synthetic scene takes
SEQUENCE_OPTIONS = frozenset({"reader"})                              # what only a recorded sequence takes
RECORDED_OPTIONS = frozenset({"poses", "gravity"})                    # what a live job does not take
SOURCE_HELP = "must be a scene name (office:2), a sequence path under the data root, or 'live'"


def source_kind(source: str) -> SourceKind:
    """The kind of a source; a scene name that does not parse is a BadRequest."""
    if not isinstance(source, str) or not source:
        raise BadRequest("source", SOURCE_HELP)
    if source == "live":
        return SourceKind.LIVE
    if ":" in source and "/" not in source:
        try:
            parse_scene(source)
        except ValueError as e:
            raise BadRequest("source", str(e)) from None
        return SourceKind.SYNTHETIC
    return SourceKind.SEQUENCE


def refusal(e: ValidationError, prefix: str) -> BadRequest:
    """The BadRequest of a failed model: its first error's field (under ``prefix``) and words."""
    first = e.errors()[0]
    where = ".".join(str(p) for p in (prefix, *first.get("loc", ())) if p != "")
    problem = str(first.get("msg") or "not allowed")
    return BadRequest(where, problem.removeprefix("Value error, "))


def check_request(source: str, mode: str, options: dict) -> SourceKind:
    """The source's kind, once the mode and every option are allowed for it (BadRequest naming
    the field when one is not)."""
    if mode not in MODES:
        raise BadRequest("mode", f"{mode!r} is not one of {', '.join(MODES)}")
    if not isinstance(options, dict):
        raise BadRequest("options", "must be an object")
    kind = source_kind(source)
    try:
        checked = JobOptions.model_validate(options)
    except ValidationError as e:
        raise refusal(e, "options") from None
    fusion_mode = options.get("fusion", {}).get("mode")
    if fusion_mode is not None and fusion_mode != mode:
        raise BadRequest("options.fusion.mode", f"when given, must be the job's mode ({mode!r}), not {fusion_mode!r}")
    if kind is not SourceKind.LIVE and checked.fusion is not None and "max_lag" in checked.fusion.model_fields_set:
        raise BadRequest("options.fusion.max_lag", "applies to live jobs only (a recorded or synthetic job's "
                                                   "source waits for fusion: its frames are never skipped for lag)")
    if kind is SourceKind.LIVE and "poses" in checked.model_fields_set:
        raise BadRequest("options.poses", "a live job's poses are its bridge's (each frame's T_map_cam); "
                                          "poses applies to sequence and synthetic jobs")
    if kind is SourceKind.LIVE and "gravity" in checked.model_fields_set:
        raise BadRequest("options.gravity", "a live job's map frame is its bridge's (each frame's T_map_cam: "
                                            "publish it gravity aligned); gravity applies to sequence and "
                                            "synthetic jobs")
    foreign = ((SEQUENCE_OPTIONS if kind is not SourceKind.SEQUENCE else frozenset())
               | (SYNTHETIC_OPTIONS if kind is not SourceKind.SYNTHETIC else frozenset())
               | (RECORDED_OPTIONS if kind is SourceKind.LIVE else frozenset()))
    given = sorted(foreign & set(checked.model_fields_set))
    if given:
        raise BadRequest("options", f"unknown option(s) {given}; {kind.value} sources take "
                                    f"{sorted(set(JobOptions.model_fields) - foreign)}")
    return kind
