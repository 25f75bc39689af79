"""Emulated Sharpa Wave fingertip sensors: visuo-tactile deformation maps from contact forces.

Each Wave fingertip is a camera looking at the inside of a soft dome; the sensor reports a
deformation image (bright where the skin is pressed in). This emulator draws that image from
the scene's per-region contact forces, so that a robot episode's touch agrees with its
motion. The map geometry (size, the dome's footprint, how each sensor is mounted) is the
sensor's own; `training/vtpm.toml` describes the same hardware for the VTPM that turns maps
back into the glove's 20 taxels.

Canonical fingertip frame (shared with the glove's FSR layout): u across the pad (radial
-1 .. ulnar +1), v along it (proximal -1 .. distal +1); regions 0 distal-radial,
1 distal-ulnar, 2 proximal-radial, 3 proximal-ulnar.
"""

from __future__ import annotations

import numpy as np

from uvta.hand import FINGERS
from uvta.training.vtpm import SensorMount, canonical_coordinates

MAP_HEIGHT, MAP_WIDTH = 48, 40  # pixels (rows, columns) of one deformation map


#: The emulated hand's mounting: the thumb's sensor sits rotated a quarter turn, the little
#: finger's is mirrored; VTPM must undo both.
MOUNTS = {
    "thumb": SensorMount((19.5, 23.5), (17.0, 19.0), 90.0, False),
    "index": SensorMount((19.5, 23.5), (17.0, 19.0), 0.0, False),
    "middle": SensorMount((19.5, 23.5), (17.0, 19.0), 0.0, False),
    "ring": SensorMount((19.5, 23.5), (17.0, 19.0), 0.0, False),
    "little": SensorMount((19.5, 23.5), (17.0, 19.0), 0.0, True),
}
_REGION_UV = np.array([[-0.5, 0.5], [0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])
_BLOB_SIGMA = 0.32  # canonical units: a pressed region's footprint
_COUNTS_PER_N = 28.0  # peak map intensity per newton


class WaveTactileEmulator:
    """Deformation maps (mono8) of the five fingertips for given per-region forces."""

    def __init__(self, seed: int = 0) -> None:
        rng = np.random.default_rng([seed, 11])
        self._uv = {f: canonical_coordinates(MOUNTS[f], MAP_HEIGHT, MAP_WIDTH) for f in FINGERS}
        self._valid = {f: (uv**2).sum(-1) <= 1.0 for f, uv in self._uv.items()}
        # Each gel dome rests slightly pre-deformed (its native offset): a fixed pattern.
        self._rest = {f: rng.uniform(2.0, 9.0, (MAP_HEIGHT, MAP_WIDTH)) for f in FINGERS}
        # Per region, the blob each newton draws (precomputed: maps are made at 30 Hz x 5).
        self._blobs = {
            f: np.exp(-((uv[None] - _REGION_UV[:, None, None]) ** 2).sum(-1) / (2 * _BLOB_SIGMA**2))
            for f, uv in self._uv.items()
        }
        self._noise = np.random.default_rng([seed, 12])

    def maps(self, forces: np.ndarray) -> dict[str, np.ndarray]:
        """Finger -> (48, 40) uint8 deformation map for forces (5, 4) in newtons."""
        out = {}
        for i, f in enumerate(FINGERS):
            depth = np.tensordot(np.asarray(forces[i], float), self._blobs[f], axes=1)
            img = self._rest[f] + _COUNTS_PER_N * depth
            img = img + self._noise.normal(0.0, 0.8, img.shape)
            img[~self._valid[f]] = 0.0  # outside the dome the sensor sees nothing
            out[f] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        return out

    def maps_at(self, presses: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Finger -> (48, 40) uint8 map for point presses: finger -> (k, 3) rows of canonical
        (u, v) and newtons, each drawn where it presses (a physics engine's contacts)."""
        out = {}
        for f in FINGERS:
            uv = self._uv[f]
            depth = np.zeros((MAP_HEIGHT, MAP_WIDTH))
            for u, v, newtons in np.asarray(presses.get(f, np.zeros((0, 3))), float):
                d2 = (uv[..., 0] - u) ** 2 + (uv[..., 1] - v) ** 2
                depth += newtons * np.exp(-d2 / (2 * _BLOB_SIGMA**2))
            img = self._rest[f] + _COUNTS_PER_N * depth
            img = img + self._noise.normal(0.0, 0.8, img.shape)
            img[~self._valid[f]] = 0.0
            out[f] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        return out


__all__ = [
    "MAP_HEIGHT",
    "MAP_WIDTH",
    "MOUNTS",
    "SensorMount",
    "WaveTactileEmulator",
    "canonical_coordinates",
]
