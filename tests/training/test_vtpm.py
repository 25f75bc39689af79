"""VTPM: deformation maps of the Wave fingertips -> the glove's 20 taxels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from uvta.hand import FINGERS
from uvta.sim.wave_tactile import MOUNTS, WaveTactileEmulator
from uvta.training.vtpm import (
    DEFAULT_CONFIG,
    Vtpm,
    VtpmConfig,
    VtpmConfigError,
    canonical_coordinates,
)


@pytest.fixture(scope="module")
def vtpm() -> Vtpm:
    return Vtpm.default()


def _map_with_region_values(vtpm: Vtpm, finger: str, values: list[float]) -> np.ndarray:
    masks = vtpm.region_masks(finger)
    img = np.zeros(masks.shape[1:], np.float32)
    for r, v in enumerate(values):
        img[masks[r]] = v
    return img


def test_regions_partition_the_dome_footprint(vtpm: Vtpm) -> None:
    for f in FINGERS:
        masks = vtpm.region_masks(f)
        assert (masks.sum(0) <= 1).all()  # no pixel in two regions
        uv = canonical_coordinates(MOUNTS[f], *masks.shape[1:])
        assert (masks.any(0) == ((uv**2).sum(-1) <= 1.0)).all()  # every valid pixel used
        assert min(m.sum() for m in masks) > 100


def test_known_region_values_come_back_exactly_for_every_mounting(vtpm: Vtpm) -> None:
    maps = {f: _map_with_region_values(vtpm, f, [10.0 * i + 1, 10.0 * i + 2, 10.0 * i + 3,
                                                 10.0 * i + 4])
            for i, f in enumerate(FINGERS)}  # fmt: skip
    token = vtpm.taxels(maps)
    assert token.shape == (20,)
    expect = np.array([[10.0 * i + r for r in (1, 2, 3, 4)] for i in range(5)]).ravel()
    assert np.allclose(token, expect)


def test_sum_aggregation_gives_region_sums(tmp_path: Path) -> None:
    text = DEFAULT_CONFIG.read_text().replace('aggregate = "mean"', 'aggregate = "sum"')
    (tmp_path / "sum.toml").write_text(text)
    v = Vtpm(VtpmConfig.load(tmp_path / "sum.toml"))
    masks = v.region_masks("thumb")
    img = _map_with_region_values(v, "thumb", [1.0, 2.0, 3.0, 4.0])
    assert np.allclose(v.aggregate("thumb", img), [k * masks[k - 1].sum() for k in (1, 2, 3, 4)])


def test_rotated_and_mirrored_sensors_map_a_press_to_the_glove_region(vtpm: Vtpm) -> None:
    sensors = WaveTactileEmulator(seed=0)
    for region in range(4):
        forces = np.zeros((5, 4))
        forces[:, region] = 4.0
        maps = sensors.maps(forces)
        rest = sensors.maps(np.zeros((5, 4)))
        for i, f in enumerate(FINGERS):
            taxels = vtpm.aggregate(f, maps[f]) - vtpm.aggregate(f, rest[f])
            assert int(np.argmax(taxels)) == region, (f, region, taxels)
            assert taxels[region] > 3 * np.delete(taxels, region).max(), (i, f)


def test_pixels_below_the_noise_floor_are_not_valid(tmp_path: Path) -> None:
    text = DEFAULT_CONFIG.read_text().replace("min_value = 0 ", "min_value = 5 ")
    (tmp_path / "floor.toml").write_text(text)
    v = Vtpm(VtpmConfig.load(tmp_path / "floor.toml"))
    masks = v.region_masks("index")
    img = np.zeros(masks.shape[1:], np.float32)
    half = np.flatnonzero(masks[0].ravel())[: masks[0].sum() // 2]
    img.ravel()[half] = 8.0  # half of region 0 pressed, the rest below the floor
    assert v.aggregate("index", img)[0] == pytest.approx(8.0)


def test_a_bad_layout_file_names_the_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(DEFAULT_CONFIG.read_text().replace("rotation_deg = 90.0", 'rotation_deg = "x"'))
    with pytest.raises(VtpmConfigError, match=r"bad\.toml: fingers\.thumb\.rotation_deg"):
        VtpmConfig.load(bad)
    bad.write_text(DEFAULT_CONFIG.read_text().replace("[fingers.ring]", "[fingers.rnig]"))
    with pytest.raises(VtpmConfigError, match=r"fingers\.ring is missing"):
        VtpmConfig.load(bad)
    with pytest.raises(ValueError, match="expects"):
        Vtpm.default().aggregate("index", np.zeros((10, 10)))
