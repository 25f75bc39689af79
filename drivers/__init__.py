"""Rig device drivers, one module per device, each with its wire-protocol emulator beside it."""

from uvta.drivers.base import (
    CameraFrame,
    CounterUnwrapper,
    Device,
    DeviceError,
    ExoReading,
    FsrReading,
    Health,
    Sample,
    SampleSink,
    TrackerPose,
)

__all__ = [
    "CameraFrame",
    "CounterUnwrapper",
    "Device",
    "DeviceError",
    "ExoReading",
    "FsrReading",
    "Health",
    "Sample",
    "SampleSink",
    "TrackerPose",
]
