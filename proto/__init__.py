"""FuseMap's wire contract: key expressions, message types and their msgpack codec.

Every service speaks only this (plus the core library). Messages are msgpack maps carrying a
``schema`` version and a ``type``; numpy arrays travel as ``{dtype, shape, data}`` with raw
bytes. Decoders validate type, shape, dtype and ranges and raise :class:`ProtoError`, which
names the bad field.
"""

from proto.codec import SCHEMA_VERSION, ProtoError, decode, encode
from proto import keys
from proto.messages import (
    CLASS_LISTS, Control, Detection2D, Detections2D, Detections3D, ErrorReply, FusedDetections,
    Frame, MapObject, MapSnapshot, MapUpdate, MESSAGE_TYPES,
)

__all__ = [
    "SCHEMA_VERSION", "ProtoError", "encode", "decode", "keys", "MESSAGE_TYPES",
    "CLASS_LISTS", "Frame", "Detection2D", "Detections2D", "Detections3D", "FusedDetections", "MapObject", "MapUpdate", "MapSnapshot", "Control", "ErrorReply",
]
