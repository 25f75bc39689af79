"""Touch from MuJoCo contacts: a full cup presses the fingertips harder than an empty one, and a
press lands in the VTPM region under it."""

from __future__ import annotations

import numpy as np

from uvta.hand import FINGERS
from uvta.sim.mujoco_controller import DURATION_S, Phase, ScriptedController, start_episode
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import BOWL_AT, CONTROL_HZ, CUP_HOME, Layout
from uvta.sim.wave_tactile import MAP_HEIGHT, MAP_WIDTH, WaveTactileEmulator
from uvta.training.vtpm import Vtpm


def _held_tokens(full: bool) -> np.ndarray:
    """Tokens while the lifted cup is held still: the demonstrator's weighing, after its
    first 0.3 s (the phase, not a clock window: what follows differs with the fill)."""
    robot = SimRobot(render=False)
    layout = Layout(CUP_HOME + np.array([0.01, -0.01]), BOWL_AT, full)
    start_episode(robot, layout)
    ctl = ScriptedController(robot)
    tokens = []
    for _ in range(round(DURATION_S * CONTROL_HZ)):
        wrist, q = ctl.command()
        if ctl.phase is Phase.WEIGH and ctl.phase_k / CONTROL_HZ > 0.3:
            tokens.append(robot.last.token.copy())
        if ctl.decision is not None:
            return np.array(tokens)
        robot.step(wrist, q)
    raise AssertionError("the demonstrator never weighed the cup")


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
