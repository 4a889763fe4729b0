"""Every ``FUSEMAP_*`` setting, one typed settings object per service, read once at start.

Each service builds its settings object with :func:`load` when it starts; a bad value stops it
with one line naming the variable (:class:`SettingsError`). Values given as keyword arguments
(tests, the one-process pipeline) override the environment. ``docs/configuration.md`` is
generated from these classes (:func:`markdown_table`; a test keeps the two in step).

Settings shared by every service (the bus, logs, the instance id) live in
:class:`ServiceSettings`; each service's class adds its own.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import re
import socket
import sys
from pathlib import Path
from typing import Literal, TypeVar

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from fusemap.runtime.access import read_password
from fusemap.runtime.bus import DEFAULT_ROUTER, BusConfig

PREFIX = "FUSEMAP_"
S = TypeVar("S", bound="BaseSettings")


class SettingsError(ValueError):
    """A setting with a bad value; the message names the variable."""


class _Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix=PREFIX, extra="forbid", frozen=True)


def _split(value: str) -> list[str]:
    return [e.strip() for e in value.split(",") if e.strip()]


class ServiceSettings(_Settings):
    """What every service reads: the bus, the log level and its instance id."""

    zenoh_mode: Literal["client", "peer", "router"] = Field(
        "client", description="zenoh session mode of the service")
    zenoh_connect: str = Field(
        DEFAULT_ROUTER, description="comma-separated zenoh endpoints to connect to (the router)")
    zenoh_listen: str = Field("", description="comma-separated zenoh endpoints to listen on (routers)")
    zenoh_config: Path | None = Field(
        None, description="a zenoh JSON5 configuration file that replaces the three settings above")
    zenoh_user: str = Field(
        "", description="the bus user (zenoh user/password authentication): the service's role in the router's "
                        "access control, `deploy/zenoh/router.json5` (docs/security.md); also added to a "
                        "`FUSEMAP_ZENOH_CONFIG` file")
    zenoh_password_file: Path | None = Field(
        None, description="a file whose first line is the bus user's password (a mounted secret); required "
                          "with `FUSEMAP_ZENOH_USER`")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(
        "WARNING", description="log level of the JSON-lines logs on stderr")
    instance: str = Field("", description="instance id on the bus (default: hostname-pid)")

    def bus(self) -> BusConfig:
        """The zenoh session configuration these settings describe."""
        if self.zenoh_config is not None and not self.zenoh_config.is_file():
            raise SettingsError(f"{PREFIX}ZENOH_CONFIG names {str(self.zenoh_config)!r}, which is not a file")
        connect = _split(self.zenoh_connect) if self.zenoh_mode != "router" or "zenoh_connect" in self.model_fields_set else []
        user, password = self.bus_credentials()
        return BusConfig(self.zenoh_mode, connect, _split(self.zenoh_listen),
                         str(self.zenoh_config) if self.zenoh_config else None, user, password)

    def bus_credentials(self) -> tuple[str | None, str | None]:
        """(user, password) of zenoh's user/password authentication, or (None, None) when no
        user is set; SettingsError for a user without a readable password file."""
        user_var, file_var = f"{PREFIX}ZENOH_USER", f"{PREFIX}ZENOH_PASSWORD_FILE"
        if not self.zenoh_user:
            if self.zenoh_password_file is not None:
                raise SettingsError(f"{file_var} is set but {user_var} is not: set the bus user too")
            return None, None
        if ":" in self.zenoh_user or self.zenoh_user != self.zenoh_user.strip():
            raise SettingsError(f"{user_var}={self.zenoh_user!r}: a bus user has no ':' and no surrounding blanks")
        if self.zenoh_password_file is None:
            raise SettingsError(f"{user_var} is set but {file_var} is not: name the file that holds its password")
        try:
            return self.zenoh_user, read_password(self.zenoh_password_file)
        except (OSError, ValueError) as e:
            reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
            raise SettingsError(f"{file_var}={str(self.zenoh_password_file)!r}: {reason}") from None

    def instance_id(self) -> str:
        """The configured instance id, or hostname-pid, reduced to a valid key chunk."""
        raw = self.instance or f"{socket.gethostname()}-{os.getpid()}"
        return "".join(ch if ch.isalnum() or ch in "._-" else "-" for ch in raw)[:100].lstrip("-._") or "instance"


class DetectorSettings(ServiceSettings):
    """What both detector workers read."""

    threads: int = Field(1, ge=1, le=64, description="onnxruntime threads per detector worker")


class Detector2DSettings(DetectorSettings):
    detector2d_model: Literal["instance2d", "maskrcnn"] = Field(
        "instance2d", description="2D model: our trained `instance2d`, or `maskrcnn` (a torchvision export)")
    detector2d_model_path: Path | None = Field(
        None, description="ONNX file of the 2D model (default: the committed instance2d; required for maskrcnn)")
    detector2d_max_width: int | None = Field(
        None, ge=0, le=4096, description="run the 2D model on frames shrunk by a whole factor to at most this many "
                                         "pixels wide, its masks taken back up (0: every frame at its own size; "
                                         "default: the model's own, 320 for instance2d, trained at 320x240, where "
                                         "a 640x480 frame runs about 3x cheaper and finds more; 0 for maskrcnn)")
    detector2d_providers: str = Field(
        "CPUExecutionProvider",
        description="comma-separated onnxruntime execution providers of the 2D model, in order of preference: "
                    "`CUDAExecutionProvider,CPUExecutionProvider` on an NVIDIA GPU (needs the onnxruntime-gpu "
                    "package); one that cannot run (not in the installed onnxruntime, or its libraries fail to load) "
                    "falls back to the next one named with a WARNING line (`provider_fallback`), and when none "
                    "can the worker stops")

    @field_validator("detector2d_providers")
    @classmethod
    def _providers_named(cls, value: str) -> str:
        # names only (this module never imports onnxruntime); the worker checks availability at
        # start (fusemap.models.onnx_runtime.set_default_providers)
        names = _split(value)
        if not names:
            raise ValueError("no execution provider given")
        for name in names:
            if not name.isalnum() or not name.endswith("ExecutionProvider"):
                raise ValueError(f"{name!r} is not an onnxruntime execution provider name "
                                 f"(such as CUDAExecutionProvider or CPUExecutionProvider)")
        if len(set(names)) != len(names):
            raise ValueError("an execution provider is named twice")
        return ",".join(names)

    def providers(self) -> list[str]:
        """The execution providers of ``detector2d_providers``, in order."""
        return _split(self.detector2d_providers)


class Detector3DSettings(DetectorSettings):
    detector3d_method: Literal["segments", "votenet"] = Field(
        "segments", description="3D proposer: depth segmentation + point classifier, or VoteNet-lite")
    pointcls_model: Path | None = Field(None, description="ONNX file of the segment classifier (default: committed)")
    votenet_model: Path | None = Field(None, description="ONNX file of VoteNet-lite (default: committed)")


class FusionServiceSettings(ServiceSettings):
    branch_deadline: float = Field(30.0, gt=0, description="seconds fusion waits for a frame's branches")
    worker_timeout: float = Field(10.0, gt=0, description="seconds before a worker's reply counts as lost and the frame is re-sent")
    worker_inflight: int = Field(2, ge=1, le=64, description="requests in flight per detector worker")
    fusion_threads: int = Field(4, ge=1, le=64, description="frames fused at once")


class MapperServiceSettings(ServiceSettings):
    state_dir: Path = Field(Path("state/mapper"), description="folder where the mapper keeps every job's map; "
                                                              "`{instance}` in it stands for the instance id, so "
                                                              "instances sharing a volume keep a folder each and a "
                                                              "mapper taking over a lost one's job reads its map there")
    mapper_grace: float = Field(30.0, gt=0, description="seconds after end-of-stream before a map completes with the frames it has")
    # plain values: the mapper builds its fusemap.mapping.MapperSettings from them (a test keeps these
    # defaults the map's own)
    mapper_min_existence: float = Field(0.7, gt=0, lt=1, description="existence probability an object needs to stay in a completed map (from the frames that saw its place and detected it or not)")
    mapper_size_prior: bool = Field(True, description="bound each box by its class's size range in the train split (fusemap/mapping/class_sizes.json): off for objects sized unlike ours")
    mapper_save_interval: float = Field(1.0, ge=0, description="most seconds between saves of a changing map")

    def state_folder(self, instance: str) -> Path:
        """The state folder of ``instance``: ``state_dir`` with ``{instance}`` replaced."""
        return Path(str(self.state_dir).replace("{instance}", instance))

    def shared_state_folder(self) -> Path | None:
        """The folder the instances' folders share (``state_dir`` up to ``{instance}``), where a
        mapper from before instances kept a folder each left its database; None without ``{instance}``."""
        text = str(self.state_dir)
        return Path(text.split("{instance}")[0]) if "{instance}" in text else None

    def peer_state_folder(self, instance: str) -> Path | None:
        """Where another instance keeps its maps, when this one can reach it (``state_dir`` names
        ``{instance}``: instances share the volume); None otherwise."""
        return self.state_folder(instance) if "{instance}" in str(self.state_dir) else None


class SourceServiceSettings(ServiceSettings):
    data_root: Path = Field(Path("data"), description="folder of recorded sequences and the synthetic-scene cache")
    source_max_job_pixels: int = Field(
        614_400_000, ge=1, description="most frames x pixels one job may stream (a synthetic scene's frames x "
                                       "WIDTH x HEIGHT, or a sequence's): larger jobs are refused (default: 2000 "
                                       "frames of 640x480)")


class CoordinatorSettings(ServiceSettings):
    jobs_state_dir: Path = Field(Path("state/coordinator"), description="folder where the coordinator keeps the "
                                                                        "jobs (an SQLite file)")
    job_window: int = Field(4, ge=1, le=64, description="frames a job has sent but not yet seen fused (back-pressure)")
    job_stall_timeout: float = Field(120.0, gt=0, description="seconds without a fused frame before a job fails")
    job_live_idle_timeout: float = Field(300.0, ge=0, description="seconds a live job may go without a frame before "
                                                                  "it ends failed, saying so (0: never)")
    live_max_lag: float = Field(0.5, ge=0, le=60, description="a live job's default `options.fusion.max_lag`: "
                                                            "seconds a frame may wait in fusion for its turn before "
                                                            "it is skipped, counted (0: never)")
    live_keyframe_translation: float = Field(0.1, ge=0, le=100, description="a live job's default "
                                             "`options.fusion.keyframe_translation`: metres the camera moves from "
                                             "the last mapped frame that make a frame worth mapping (0: off)")
    live_keyframe_rotation: float = Field(10.0, ge=0, le=180, description="a live job's default "
                                          "`options.fusion.keyframe_rotation`: degrees it turns likewise (0: off)")
    live_keyframe_interval: float = Field(2.0, ge=0, le=3600, description="a live job's default "
                                          "`options.fusion.keyframe_interval`: seconds after the last mapped frame "
                                          "that make one anyway (0: never)")
    jobs_max_active: int = Field(4, ge=1, le=1024, description="jobs queued or running at once; a new job beyond "
                                                               "them is refused (HTTP 429)")
    jobs_retain: int = Field(0, ge=0, description="ended jobs kept (their records and maps); the oldest beyond "
                                                  "this are deleted (0: keep all)")
    jobs_retain_seconds: float = Field(0.0, ge=0, description="seconds an ended job is kept after it ended, then "
                                                              "deleted with its map (0: forever)")
    jobs_owner_lost: float = Field(10.0, gt=0, description="seconds a fusion or mapper instance may be gone before "
                                                           "its running jobs are handed to the other instances")
    job_source_lost: float = Field(15.0, gt=0, description="seconds a job's source service may be gone while it "
                                                           "streams the job before the job fails (or up but no "
                                                           "longer knowing the job before its delivery is taken over)")


class _ApiToken(_Settings):
    api_token: str | None = Field(
        None, description="the API's bearer token: when set, requests that change state need "
                          "`Authorization: Bearer <token>`, and `fusemap job` sends it")


class Ros2BridgeSettings(ServiceSettings, _ApiToken):
    """What the ROS 2 bridge reads (services/ros2bridge, docs/ros2.md)."""

    ros2_domain_id: int = Field(0, ge=0, le=232, description="the robot's `ROS_DOMAIN_ID`: the first chunk of "
                                                             "every rmw_zenoh topic key")
    ros2_key_format: Literal["rmw_zenoh", "ros2dds"] = Field(
        "rmw_zenoh", description="the topics' zenoh keys: `rmw_zenoh` (`<domain>/<topic>/<type>/<hash>`, a robot on "
                                 "rmw_zenoh) or `ros2dds` (`<topic>`, a DDS robot behind zenoh-bridge-ros2dds)")
    ros2_connect: str = Field("", description="comma-separated zenoh endpoints of the robot's own router "
                                              "(`rmw_zenohd`, `tcp/robot:7447`) the bridge subscribes to the "
                                              "camera topics on, in a second session; empty: through "
                                              "FuseMap's router (`FUSEMAP_ZENOH_CONNECT`)")
    ros2_rgb_topic: str = Field("/camera/color/image_raw", description="colour topic, of `ros2_rgb_type`")
    ros2_rgb_type: Literal["image", "compressed"] = Field(
        "image", description="what `ros2_rgb_topic` carries: sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8) "
                             "or sensor_msgs/CompressedImage, jpeg or png (image_transport's `.../compressed`)")
    ros2_depth_topic: str = Field("/camera/aligned_depth_to_color/image_raw",
                                  description="depth topic registered to the colour one, of `ros2_depth_type`")
    ros2_depth_type: Literal["image", "compressed"] = Field(
        "image", description="what `ros2_depth_topic` carries: sensor_msgs/Image (16UC1 millimetres, 32FC1 metres) "
                             "or sensor_msgs/CompressedImage, compressedDepth of those in PNG or RVL "
                             "(image_transport's `.../compressedDepth`)")
    ros2_info_topic: str = Field("/camera/color/camera_info", description="sensor_msgs/CameraInfo topic: K")
    ros2_pose_topic: str = Field("/tf", description="the camera pose: `/tf` (with /tf_static; the chain "
                                                    "`ros2_world_frame` -> `ros2_camera_frame`), or a "
                                                    "topic of `ros2_pose_type`")
    ros2_pose_type: Literal["tf", "pose_stamped", "odometry"] = Field(
        "tf", description="what `ros2_pose_topic` carries: tf2_msgs/TFMessage, geometry_msgs/PoseStamped or "
                          "nav_msgs/Odometry (a frame in the map: the camera's optical frame, or `ros2_pose_frame` / "
                          "the Odometry's `child_frame_id`, composed with /tf_static and /tf to the camera's)")
    ros2_pose_frame: str = Field("", description="pose_stamped, odometry: the frame the pose is of (`base_link`), "
                                                 "composed with the tf chain from it to `ros2_camera_frame` "
                                                 "(default: an Odometry's `child_frame_id`; a PoseStamped's is "
                                                 "the camera's)")
    ros2_camera_frame: str = Field("", description="the camera's optical frame, the end of the tf chain "
                                                   "(default: the colour images' `header.frame_id`)")
    ros2_world_frame: str = Field("", description="tf: the map frame (default: the root of the tf tree "
                                                  "above the camera)")
    ros2_max_difference: float = Field(0.02, gt=0, description="seconds between a colour and a depth stamp "
                                                               "that still pair")
    ros2_idle_timeout: float = Field(10.0, ge=0, description="seconds without a paired frame after which the "
                                                             "job gets its end-of-stream (0: only on stop)")
    ros2_job: str = Field("", description="a live job to feed (made with `POST /jobs {\"source\": \"live\"}`), "
                                          "with `ros2_bridge_token`; empty: the bridge makes a job itself "
                                          "through the API at its first frame, and a new one after each end")
    ros2_bridge_token: str = Field("", description="that job's `bridge_token`")
    ros2_api: str = Field("http://127.0.0.1:8000", description="the API the bridge makes its jobs through "
                                                              "(with `FUSEMAP_API_TOKEN` when the API has one)")
    ros2_mode: str = Field("", description="pipeline mode of the jobs it makes (empty: the API's default)")

    @model_validator(mode="after")
    def _job_and_token(self):
        if bool(self.ros2_job) != bool(self.ros2_bridge_token):
            raise ValueError("FUSEMAP_ROS2_JOB and FUSEMAP_ROS2_BRIDGE_TOKEN go together: give both or neither")
        return self


class ApiSettings(ServiceSettings, _ApiToken):
    api_host: str = Field("0.0.0.0", description="address the API listens on")
    api_port: int = Field(8000, ge=1, le=65535, description="port the API listens on")
    data_root: Path = Field(Path("data"), description="folder of recorded sequences and the synthetic-scene cache")
    api_max_body_bytes: int = Field(1_048_576, ge=1024, description="largest request body the API reads, bytes (413 beyond)")
    api_coordinator_timeout: float = Field(40.0, gt=0, description="seconds the API waits for the job coordinator's "
                                                                   "answer (a new job's source is opened meanwhile)")
    api_cors_origins: str = Field("", description="comma-separated origins browsers may call the API from "
                                                  "(`*` for any; default none)")
    api_trusted_hosts: str = Field(
        "localhost",
        description="comma-separated host names the API answers to, from the request's `Host` (its port not "
                    "checked): a name (`api`), `*.example.org` for every name under example.org, or `*` for "
                    "any. A guard against DNS rebinding, which needs a name: an IP address is always answered "
                    "(`0.0.0.0` and `::` only when listed). Any other host gets 400")

    def cors_origins(self) -> list[str]:
        """The origins of ``api_cors_origins``."""
        return _split(self.api_cors_origins)

    @field_validator("api_trusted_hosts")
    @classmethod
    def _hosts_named(cls, value: str) -> str:
        # the entries' form only (services/api/hosts.py matches requests against them): `*`, a name
        # of letters, digits, `-` and `_` in dot-separated labels, `*.` before it, or an address
        label = r"[a-z0-9_]([a-z0-9_-]*[a-z0-9_])?"
        entries = _split(value)
        if not entries:
            raise ValueError("no host given (`*` answers any host)")
        for entry in entries:
            host = entry.lower()
            if host != "*" and not re.fullmatch(rf"(\*\.)?{label}(\.{label})*\.?", host) \
                    and not _is_address(host.removeprefix("[").removesuffix("]")):
                raise ValueError(f"{entry!r} is not a host: give a name (api), an address (127.0.0.1, ::1), "
                                 f"'*.example.org' for every name under example.org, or '*' for any; no port "
                                 f"or scheme (the port is not checked)")
        return value

    def trusted_hosts(self) -> list[str]:
        """The entries of ``api_trusted_hosts`` as a Host header's host is compared with them:
        lowercase, an IPv6 address without its brackets, a name without its final dot."""
        return [e if e == "*" else e.lower().removeprefix("[").removesuffix("]").removesuffix(".")
                for e in _split(self.api_trusted_hosts)]


def _is_address(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


class ClientSettings(_ApiToken):
    """What the ``fusemap`` command reads: where the API and the local router are."""

    api: str = Field("http://127.0.0.1:8000", description="the API `fusemap job` talks to")
    router: str = Field(DEFAULT_ROUTER, description="endpoint the router of `fusemap up` listens on")


SERVICE_SETTINGS: dict[str, type[_Settings]] = {
    "all services": ServiceSettings, "both detectors": DetectorSettings, "detector2d": Detector2DSettings, "detector3d": Detector3DSettings,
    "fusion": FusionServiceSettings, "mapper": MapperServiceSettings, "source": SourceServiceSettings, "coordinator": CoordinatorSettings,
    "api": ApiSettings, "ros2bridge": Ros2BridgeSettings,
    "fusemap command": ClientSettings,
}


def env_name(cls: type[_Settings], field: str) -> str:
    """The environment variable of a settings field (``api_port`` → ``FUSEMAP_API_PORT``)."""
    if field not in cls.model_fields:
        raise KeyError(f"{cls.__name__} has no setting {field!r}")
    return PREFIX + field.upper()


def load(cls: type[S], **overrides) -> S:
    """Settings from the environment (and ``overrides``); SettingsError names the bad variable."""
    try:
        return cls(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as e:
        first = e.errors()[0]
        name = PREFIX + str(first["loc"][0]).upper() if first.get("loc") else cls.__name__
        raw = first.get("input")
        raise SettingsError(f"{name}={raw!r}: {first['msg']}") from None


def markdown_table() -> str:
    """The configuration reference: one row per variable, under the service that reads it."""
    rows = ["| variable | read by | default | what it sets |", "|---|---|---|---|"]
    seen: set[str] = set()
    for who, cls in SERVICE_SETTINGS.items():
        for name, f in cls.model_fields.items():
            var = env_name(cls, name)
            if var in seen:
                continue
            seen.add(var)
            default = "" if f.default is None or f.default == "" else f"`{f.default}`"
            rows.append(f"| `{var}` | {who} | {default} | {f.description} |")
    return "\n".join(rows) + "\n"


# -- docs/configuration.md ------------------------------------------------------------------------
BEGIN = "<!-- BEGIN settings table: generated by `python -m fusemap.runtime.settings --write docs/configuration.md` -->"
END = "<!-- END settings table -->"


def with_table(doc: str) -> str:
    """``doc`` with the block between :data:`BEGIN` and :data:`END` replaced by the current
    :func:`markdown_table`; ValueError when the markers are missing or out of order."""
    start, end = doc.find(BEGIN), doc.find(END)
    if start < 0 or end < start:
        raise ValueError(f"the document has no {BEGIN!r} ... {END!r} block")
    return doc[:start] + BEGIN + "\n\n" + markdown_table() + "\n" + doc[end:]


def main(argv: list[str] | None = None) -> int:
    """``python -m fusemap.runtime.settings``: print the table; ``--write FILE``: rewrite the
    block between the markers of FILE (docs/configuration.md)."""
    ap = argparse.ArgumentParser(prog="python -m fusemap.runtime.settings",
                                 description="the FUSEMAP_* settings as a markdown table")
    ap.add_argument("--write", metavar="FILE", help="rewrite the generated block of FILE instead of printing")
    args = ap.parse_args(argv)
    if not args.write:
        sys.stdout.write(markdown_table())
        return 0
    path = Path(args.write)
    try:
        old = path.read_text()
        new = with_table(old)
    except (OSError, ValueError) as e:
        print(f"error: {path}: {e}", file=sys.stderr)
        return 1
    if new != old:
        path.write_text(new)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
