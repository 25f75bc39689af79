"""Fingertip touch from MuJoCo contacts: each pad's contacts drawn on its deformation map
(uvta.sim.wave_tactile), then VTPM (uvta.training.vtpm) to the 20-D token training uses.

A contact's place on the pad comes from its position in the fingertip frame of the URDF
(x palmar, z distal, y towards the thumb side for a straight finger): canonical u runs
across the pad (radial -1 .. ulnar +1), v along it (proximal -1 .. distal +1). What a dome
sensor images is the gel's deformation, which the normal force presses in and the shear
(the cup's weight, held by friction) drags sideways; the map is drawn with the sum of the
normal force and the shear magnitude, so a heavier cup reads brighter under the same grip.
"""

from __future__ import annotations

import mujoco
import numpy as np

from uvta.hand import FINGERS
from uvta.sim.mujoco_model import PAD_RADIUS, tip_site_name
from uvta.sim.wave_tactile import WaveTactileEmulator
from uvta.training.vtpm import Vtpm

PAD_HALF_WIDTH = PAD_RADIUS  # across the pad, m
PAD_HALF_LENGTH = 0.012  # along the pad, m
PAD_CENTRE_Z = -0.012  # the pad's middle, distal axis of the fingertip frame (m)


class Touch:
    """Deformation maps and the VTPM token of the five pads of a TaskSim's hand."""

    def __init__(self, model: mujoco.MjModel, pad_geoms: np.ndarray, seed: int = 0) -> None:
        self.model = model
        self._pads = {int(g): i for i, g in enumerate(pad_geoms)}
        self._pad_ids = np.asarray(pad_geoms, int)
        self._sites = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE,
                                                  tip_site_name(f)) for f in FINGERS])  # fmt: skip
        self.sensors = WaveTactileEmulator(seed)
        self.vtpm = Vtpm.default()
        self._f6 = np.zeros(6)

    def presses(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """Finger -> (k, 3) rows of canonical (u, v) and deformation force (N)."""
        rows: dict[str, list[list[float]]] = {f: [] for f in FINGERS}
        geoms = data.contact.geom
        for i in np.flatnonzero(np.isin(geoms, self._pad_ids).any(axis=1)):
            finger = self._pads.get(int(geoms[i, 0]), self._pads.get(int(geoms[i, 1])))
            assert finger is not None
            mujoco.mj_contactForce(self.model, data, int(i), self._f6)
            newtons = abs(self._f6[0]) + float(np.hypot(self._f6[1], self._f6[2]))
            site = self._sites[finger]
            r = data.site_xmat[site].reshape(3, 3)
            p = r.T @ (data.contact.pos[i] - data.site_xpos[site])
            u = float(np.clip(-p[1] / PAD_HALF_WIDTH, -0.9, 0.9))
            v = float(np.clip((p[2] - PAD_CENTRE_Z) / PAD_HALF_LENGTH, -0.9, 0.9))
            rows[FINGERS[finger]].append([u, v, newtons])
        return {f: np.array(r, float).reshape(-1, 3) for f, r in rows.items()}

    def maps(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """Finger -> (48, 40) uint8 deformation map of the current contacts."""
        return self.sensors.maps_at(self.presses(data))

    def token(self, maps: dict[str, np.ndarray]) -> np.ndarray:
        """The raw 20-D VTPM token (finger-major, regions 0-3) of five maps."""
        return self.vtpm.taxels(maps).astype(np.float32)


__all__ = ["Touch"]
