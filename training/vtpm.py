"""VTPM: Visual-Tactile-to-Piezoresistive Taxel Mapping (paper, Section IV-B).

Each Sharpa Wave fingertip gives a deformation map. Its valid pixels (inside the dome's
footprint, optionally above a noise floor) are placed in the canonical fingertip frame of the
glove (training/vtpm.toml says how each sensor is mounted) and assigned to the glove's four
regions; each region's deformation is aggregated into one scalar. Five fingers give the same
20-D layout as the glove's FSR arrays (finger-major, regions 0-3).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uvta.hand import FINGERS
from uvta.tomlsection import read_toml

DEFAULT_CONFIG = Path(__file__).with_name("vtpm.toml")
_ENCODINGS = {"mono8": np.uint8, "8UC1": np.uint8, "mono16": np.uint16, "16UC1": np.uint16,
              "32FC1": np.float32}  # fmt: skip


@dataclass(frozen=True)
class SensorMount:
    """How one fingertip's map sits in its canonical frame."""

    centre: tuple[float, float]  # dome centre (column, row), pixels
    radii: tuple[float, float]  # dome half-width across (u) and half-length along (v), pixels
    rotation_deg: float  # angle from the image's column axis to canonical u
    mirrored: bool  # u flipped (a left-mounted sensor board)


def canonical_coordinates(mount: SensorMount, height: int, width: int) -> np.ndarray:
    """(height, width, 2) canonical (u, v) of every pixel of a map with this mount."""
    rows, cols = np.mgrid[0:height, 0:width].astype(float)
    dx, dy = cols - mount.centre[0], mount.centre[1] - rows  # dy up the image
    a = np.deg2rad(mount.rotation_deg)
    along_u = np.cos(a) * dx + np.sin(a) * dy
    along_v = -np.sin(a) * dx + np.cos(a) * dy
    u, v = along_u / mount.radii[0], along_v / mount.radii[1]
    return np.stack([-u if mount.mirrored else u, v], axis=-1)


class VtpmConfigError(ValueError):
    """A VTPM layout file that cannot be used: names the file and the key."""


@dataclass(frozen=True)
class Region:
    """A box in the canonical fingertip frame: u and v intervals."""

    name: str
    u: tuple[float, float]
    v: tuple[float, float]


@dataclass(frozen=True)
class VtpmConfig:
    """The region layout and each fingertip sensor's mounting."""

    height: int
    width: int
    aggregate: str
    min_value: float
    regions: tuple[Region, ...]
    mounts: dict[str, SensorMount]

    @classmethod
    def load(cls, path: Path | str = DEFAULT_CONFIG) -> VtpmConfig:
        """Read and check a layout file (see training/vtpm.toml)."""
        path = Path(path)
        doc, _ = read_toml(path, lambda why: VtpmConfigError(f"VTPM layout {path}: {why}"))

        def need(d: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
            if key not in d:
                raise VtpmConfigError(f"{path}: {where}.{key} is missing")
            if not isinstance(d[key], kind) or (isinstance(d[key], bool) and kind is not bool):
                raise VtpmConfigError(f"{path}: {where}.{key} = {d[key]!r} has the wrong type")
            return d[key]

        m = need(doc, "map", dict, "")
        aggregate = need(m, "aggregate", str, "map")
        if aggregate not in ("mean", "sum"):
            raise VtpmConfigError(f"{path}: map.aggregate = {aggregate!r}; use 'mean' or 'sum'")
        regions = tuple(
            Region(
                need(r, "name", str, f"regions[{i}]"),
                tuple(float(x) for x in need(r, "u", list, f"regions[{i}]")),  # type: ignore[arg-type]
                tuple(float(x) for x in need(r, "v", list, f"regions[{i}]")),  # type: ignore[arg-type]
            )
            for i, r in enumerate(need(doc, "regions", list, ""))
        )
        if len(regions) != 4:
            raise VtpmConfigError(f"{path}: {len(regions)} regions; the glove has 4 per finger")
        fingers = need(doc, "fingers", dict, "")
        mounts = {}
        for f in FINGERS:
            s = need(fingers, f, dict, "fingers")
            w = f"fingers.{f}"
            mounts[f] = SensorMount(
                tuple(float(x) for x in need(s, "centre", list, w)),  # type: ignore[arg-type]
                tuple(float(x) for x in need(s, "radii", list, w)),  # type: ignore[arg-type]
                float(need(s, "rotation_deg", (int, float), w)),
                bool(need(s, "mirrored", bool, w)),
            )
        return cls(
            int(need(m, "height", int, "map")),
            int(need(m, "width", int, "map")),
            aggregate,
            float(need(m, "min_value", (int, float), "map")),
            regions,
            mounts,
        )


class Vtpm:
    """Deformation maps of the five fingertips -> the 20-D glove-aligned taxel token."""

    def __init__(self, config: VtpmConfig) -> None:
        self.config = config
        self._members: dict[str, np.ndarray] = {}  # finger -> (4, H*W) region membership
        for f in FINGERS:
            uv = canonical_coordinates(config.mounts[f], config.height, config.width)
            u, v = uv[..., 0].ravel(), uv[..., 1].ravel()
            inside = u**2 + v**2 <= 1.0
            rows = []
            for r in config.regions:
                # half-open boxes so that a pixel on a border belongs to one region only
                in_u = (u >= r.u[0]) & ((u < r.u[1]) | (r.u[1] >= 1.0))
                in_v = (v >= r.v[0]) & ((v < r.v[1]) | (r.v[1] >= 1.0))
                rows.append(inside & in_u & in_v)
            self._members[f] = np.array(rows, np.float32)

    @classmethod
    def default(cls) -> Vtpm:
        """VTPM with the packaged layout of the Sharpa Wave hand."""
        return cls(VtpmConfig.load())

    def region_masks(self, finger: str) -> np.ndarray:
        """(4, H, W) bool: which pixels of `finger`'s map feed each region."""
        c = self.config
        return self._members[finger].reshape(4, c.height, c.width) > 0

    def aggregate(self, finger: str, deformation: np.ndarray) -> np.ndarray:
        """(4,) taxels of one fingertip from its (H, W) deformation map."""
        c = self.config
        if deformation.shape != (c.height, c.width):
            raise ValueError(
                f"{finger} deformation map is {deformation.shape}, the layout expects "
                f"{(c.height, c.width)}; check training/vtpm.toml [map]"
            )
        x = deformation.astype(np.float32).ravel()
        valid = (x >= c.min_value).astype(np.float32)
        members = self._members[finger]
        sums = members @ (x * valid)
        if c.aggregate == "sum":
            return sums
        return sums / np.maximum(members @ valid, 1.0)

    def taxels(self, maps: dict[str, Any]) -> np.ndarray:
        """(20,) token from finger -> deformation map (an array or a foxglove.RawImage)."""
        return np.concatenate([self.aggregate(f, _as_array(maps[f])) for f in FINGERS])


def _as_array(m: Any) -> np.ndarray:
    """A foxglove.RawImage (mono8/16, 32FC1) or an array -> (H, W) array."""
    if isinstance(m, np.ndarray):
        return m
    dtype = _ENCODINGS.get(m.encoding)
    if dtype is None:
        raise ValueError(f"deformation map encoding {m.encoding!r}; expected one of "
                         f"{', '.join(_ENCODINGS)}")  # fmt: skip
    item = np.dtype(dtype).itemsize
    rows = np.frombuffer(m.data, np.uint8).reshape(m.height, m.step)[:, : m.width * item]
    return rows.copy().view(dtype).reshape(m.height, m.width)


__all__ = ["DEFAULT_CONFIG", "Region", "Vtpm", "VtpmConfig", "VtpmConfigError"]
