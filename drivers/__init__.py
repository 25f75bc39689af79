"""Rig device drivers, one module per device kind (its wire codec beside it), all speaking the
vocabulary of `base`; their emulators live with the simulated rig."""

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
