"""Rig calibration: camera, trackers, exoskeleton, FSR."""
