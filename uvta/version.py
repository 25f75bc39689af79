"""The software version stamped on episodes, calibration files and checkpoints."""

from __future__ import annotations


def software_version() -> str:
    """The installed uvta version, stamped on calibration files and episodes."""
    try:
        from importlib.metadata import version

        return version("uvta")
    except Exception:  # not installed: running from a checkout
        return "0+unknown"
