"""FuseMap's wire contract: key expressions, message types and their msgpack codec.

Every service speaks only this. The package is a leaf: it depends on numpy and msgpack only and
imports nothing of FuseMap's. Messages are msgpack maps carrying a ``schema`` version and a
``type``; numpy arrays travel as ``{dtype, shape, data}`` with raw bytes. Decoders validate type,
shape, dtype and ranges and raise :class:`ProtoError`, which names the bad field. What the
values mean (the classes a ``class_list`` id names, the branches of a provenance) is the
vocabulary's, ``fusemap.types``; ``fusemap.runtime.wire`` checks a message against it when it
converts one.
"""

from proto.codec import SCHEMA_VERSION, ProtoError, decode, encode
from proto import keys
from proto.messages import (
    Control, Detection2D, Detections2D, Detections3D, ErrorReply, FrameError, FrameMessage, FusedDetections, FusedProgress, JobCommand,
    JobReply, MapObject, MapSnapshot, MapUpdate, MAX_SEQ, MESSAGE_TYPES, OWNER_ROLES, Owned, SKIP_REASONS, SourceRequest,
    SourceStatus,
)

__all__ = [
    "SCHEMA_VERSION", "ProtoError", "encode", "decode", "keys", "MAX_SEQ", "MESSAGE_TYPES",
    "FrameMessage", "Detection2D", "Detections2D", "Detections3D", "FusedDetections", "MapObject", "MapUpdate", "MapSnapshot", "Control", "ErrorReply",
    "SourceRequest", "SourceStatus", "FrameError", "FusedProgress", "JobCommand", "JobReply", "Owned", "OWNER_ROLES",
    "SKIP_REASONS",
]
