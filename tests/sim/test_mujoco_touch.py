"""Touch from MuJoCo contacts: a full cup presses the fingertips harder than an empty one, and a
press lands in the VTPM region under it."""

from __future__ import annotations

import numpy as np

from uvta.hand import FINGERS
from uvta.sim.mujoco_controller import run_scripted
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import BOWL_AT, CUP_HOME, Layout
from uvta.sim.wave_tactile import MAP_HEIGHT, MAP_WIDTH, WaveTactileEmulator
from uvta.training.vtpm import Vtpm


def _held_tokens(full: bool) -> np.ndarray:
    """Tokens while the lifted cup is held still (3.6-4.0 s of the scripted demonstration)."""
    robot = SimRobot(render=False)
    run_scripted(robot, Layout(CUP_HOME + np.array([0.01, -0.01]), BOWL_AT, full), duration_s=4.0)
    return np.array([s.token for s in robot.log.steps if 3.6 <= s.t <= 4.0])


def test_a_full_cup_presses_the_fingertips_harder() -> None:
    full, empty = _held_tokens(True), _held_tokens(False)
    assert full.shape == empty.shape and full.shape[1] == 20
    rise = full.mean(0) - empty.mean(0)
    # The fingers wrapped round the cup's far side carry its weight (the thumb mostly grips).
    per_finger = rise.reshape(5, 4).sum(1)
    assert (per_finger[1:4] > 5).all(), per_finger
    assert rise.sum() > 10 * (full.sum(1).std() + empty.sum(1).std())


def test_a_press_lights_the_region_under_it() -> None:
    vtpm = Vtpm.default()
    sensors = WaveTactileEmulator(seed=1)
    rest = vtpm.taxels(sensors.maps_at({})).reshape(5, 4)
    # canonical (u, v) of each region's centre: 0 distal-radial, 1 distal-ulnar,
    # 2 proximal-radial, 3 proximal-ulnar
    centres = [(-0.5, 0.5), (0.5, 0.5), (-0.5, -0.5), (0.5, -0.5)]
    for region, (u, v) in enumerate(centres):
        maps = sensors.maps_at({f: np.array([[u, v, 2.0]]) for f in FINGERS})
        shapes = {(m.shape, m.dtype) for m in maps.values()}
        assert shapes == {((MAP_HEIGHT, MAP_WIDTH), np.dtype(np.uint8))}
        lit = vtpm.taxels(maps).reshape(5, 4) - rest
        assert (lit.argmax(1) == region).all(), (region, lit)
