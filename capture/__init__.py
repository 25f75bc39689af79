"""Capture: host clock, recorder and episode files."""
