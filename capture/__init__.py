"""Capture: a rig file to running devices, the host clock, recorder, live view and review."""
