"""Protobuf messages of the episode files: Foxglove schemas where one fits, project ones else.

Project messages are declared here as a FileDescriptorProto built at import time, so no
protoc step is needed; their schema goes into each MCAP file like the Foxglove ones, and any
protobuf reader (Foxglove, Rerun, mcap-protobuf-support) decodes them from the file alone.
"""

from __future__ import annotations

from typing import Any

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.descriptor_pb2 import FieldDescriptorProto as F
from mcap_protobuf.schema import build_file_descriptor_set

PACKAGE = "uvta"
_OPT, _REP = F.LABEL_OPTIONAL, F.LABEL_REPEATED

# name -> [(field, number, type, label, type_name)]; finger order and units: docs/conventions.md.
_MESSAGES: dict[str, list[tuple[str, int, int, int, str]]] = {
    "FsrSample": [  # one frame of the fingertip FSR board, raw
        ("timestamp", 1, F.TYPE_MESSAGE, _OPT, ".google.protobuf.Timestamp"),
        ("seq", 2, F.TYPE_UINT64, _OPT, ""),  # unwrapped frame counter
        ("device_time_ns", 3, F.TYPE_INT64, _OPT, ""),  # unwrapped board clock
        ("counts", 4, F.TYPE_UINT32, _REP, ""),  # 20 ADC counts, finger-major, regions 0-3
    ],
    "ExoSample": [  # one SYNC period of the exoskeleton encoders
        ("timestamp", 1, F.TYPE_MESSAGE, _OPT, ".google.protobuf.Timestamp"),
        ("seq", 2, F.TYPE_UINT64, _OPT, ""),  # unwrapped SYNC sequence
        ("device_time_ns", 3, F.TYPE_INT64, _OPT, ""),  # 0 when the device has no clock
        ("sync_counter", 4, F.TYPE_UINT32, _OPT, ""),
        ("angles", 5, F.TYPE_DOUBLE, _REP, ""),  # 22 rad, Sharpa reference joint order
        ("counts", 6, F.TYPE_UINT32, _REP, ""),  # 22 raw 14-bit encoder counts
    ],
    "TrackerSample": [  # raw tracker pose as the tracking system gave it
        ("timestamp", 1, F.TYPE_MESSAGE, _OPT, ".google.protobuf.Timestamp"),
        ("seq", 2, F.TYPE_UINT64, _OPT, ""),
        ("device_time_ns", 3, F.TYPE_INT64, _OPT, ""),
        ("serial", 4, F.TYPE_STRING, _OPT, ""),
        ("tracking", 5, F.TYPE_BOOL, _OPT, ""),
    ],
    "SharpaJoints": [  # derived: the exo retargeted to the Sharpa Wave hand (ik.SharpaIK)
        ("timestamp", 1, F.TYPE_MESSAGE, _OPT, ".google.protobuf.Timestamp"),
        ("source_seq", 2, F.TYPE_UINT64, _OPT, ""),  # the /exo/encoders seq it came from
        ("names", 3, F.TYPE_STRING, _REP, ""),  # Sharpa reference joint order
        ("positions", 4, F.TYPE_DOUBLE, _REP, ""),  # rad
        ("success", 5, F.TYPE_BOOL, _OPT, ""),
        ("method", 6, F.TYPE_STRING, _OPT, ""),  # solver that produced it ("gn", "ipopt")
        ("fallback", 7, F.TYPE_BOOL, _OPT, ""),
        ("iterations", 8, F.TYPE_UINT32, _OPT, ""),
        ("tip_error_m", 9, F.TYPE_DOUBLE, _REP, ""),  # per fingertip, thumb..little
        ("solve_time_s", 10, F.TYPE_DOUBLE, _OPT, ""),
        # per fingertip: how far the target lies beyond the robot finger's reach (0 within)
        ("out_of_reach_m", 11, F.TYPE_DOUBLE, _REP, ""),
        ("direction_error_rad", 12, F.TYPE_DOUBLE, _REP, ""),  # fingertip z axis to target's
    ],
    "KeyValue": [
        ("key", 1, F.TYPE_STRING, _OPT, ""),
        ("value", 2, F.TYPE_STRING, _OPT, ""),
    ],
    "DeviceHealth": [
        ("name", 1, F.TYPE_STRING, _OPT, ""),
        ("state", 2, F.TYPE_STRING, _OPT, ""),
        ("message", 3, F.TYPE_STRING, _OPT, ""),
        ("received", 4, F.TYPE_UINT64, _OPT, ""),
        ("dropped", 5, F.TYPE_UINT64, _OPT, ""),
        ("crc_errors", 6, F.TYPE_UINT64, _OPT, ""),
        ("reconnects", 7, F.TYPE_UINT64, _OPT, ""),
        ("rate_hz", 8, F.TYPE_DOUBLE, _OPT, ""),
        ("cpu_fraction", 9, F.TYPE_DOUBLE, _OPT, ""),
        ("clock_offset_ns", 10, F.TYPE_DOUBLE, _OPT, ""),
        ("clock_skew_ppm", 11, F.TYPE_DOUBLE, _OPT, ""),
        ("clock_resets", 12, F.TYPE_UINT64, _OPT, ""),
        ("extra", 13, F.TYPE_MESSAGE, _REP, ".uvta.KeyValue"),
    ],
    "FaultWindow": [  # a stretch of time in which a stream lost data or a device was unwell
        ("id", 1, F.TYPE_UINT64, _OPT, ""),  # the same id in later messages updates it
        ("stream", 2, F.TYPE_STRING, _OPT, ""),  # sample stream, device, or "recorder"
        ("kind", 3, F.TYPE_STRING, _OPT, ""),  # "samples" | "device" | "recorder"
        ("start", 4, F.TYPE_MESSAGE, _OPT, ".google.protobuf.Timestamp"),
        ("end", 5, F.TYPE_MESSAGE, _OPT, ".google.protobuf.Timestamp"),
        ("lost", 6, F.TYPE_UINT64, _OPT, ""),  # samples known to be missing in the window
        ("state", 7, F.TYPE_STRING, _OPT, ""),  # device windows: the device state
        ("message", 8, F.TYPE_STRING, _OPT, ""),  # what the device said about it
        ("corrupt", 9, F.TYPE_UINT64, _OPT, ""),  # corrupt frames counted in the window
        ("open", 10, F.TYPE_BOOL, _OPT, ""),  # still going at the time of this message
    ],
    "Diagnostics": [
        ("timestamp", 1, F.TYPE_MESSAGE, _OPT, ".google.protobuf.Timestamp"),
        ("devices", 2, F.TYPE_MESSAGE, _REP, ".uvta.DeviceHealth"),
        ("faults", 3, F.TYPE_MESSAGE, _REP, ".uvta.FaultWindow"),  # new or changed since last
    ],
}


def _build_file() -> FileDescriptor:
    proto = descriptor_pb2.FileDescriptorProto(
        name="uvta/messages.proto",
        package=PACKAGE,
        syntax="proto3",
        dependency=["google/protobuf/timestamp.proto"],
    )
    for name, fields in _MESSAGES.items():
        msg = proto.message_type.add(name=name)
        for fname, number, ftype, label, type_name in fields:
            field = msg.field.add(name=fname, number=number, type=ftype, label=label)
            if type_name:
                field.type_name = type_name
    pool = descriptor_pool.Default()
    try:  # already added (module reloaded)
        return pool.FindFileByName(proto.name)
    except KeyError:
        pass
    # the pool resolves the Timestamp dependency because timestamp_pb2 is imported
    assert timestamp_pb2.Timestamp.DESCRIPTOR.file.name in proto.dependency
    pool.AddSerializedFile(proto.SerializeToString())
    return pool.FindFileByName(proto.name)


_FILE = _build_file()


def _cls(name: str) -> Any:
    return message_factory.GetMessageClass(_FILE.message_types_by_name[name])


FsrSample = _cls("FsrSample")
ExoSample = _cls("ExoSample")
TrackerSample = _cls("TrackerSample")
SharpaJoints = _cls("SharpaJoints")
KeyValue = _cls("KeyValue")
DeviceHealth = _cls("DeviceHealth")
Diagnostics = _cls("Diagnostics")
FaultWindowMsg = _cls("FaultWindow")

__all__ = [
    "CameraCalibration",
    "CompressedImage",
    "DeviceHealth",
    "Diagnostics",
    "ExoSample",
    "FaultWindowMsg",
    "FrameTransforms",
    "FsrSample",
    "KeyValue",
    "PoseInFrame",
    "PosesInFrame",
    "RawImage",
    "SharpaJoints",
    "TrackerSample",
    "file_descriptor_set",
    "set_time",
]


def file_descriptor_set(message_class: Any) -> bytes:
    """Serialized FileDescriptorSet of a message class and everything it imports."""
    return build_file_descriptor_set(message_class).SerializeToString()


def set_time(timestamp: Any, ns: int) -> None:
    """Fill a google.protobuf.Timestamp from epoch nanoseconds."""
    timestamp.seconds, timestamp.nanos = divmod(int(ns), 1_000_000_000)
