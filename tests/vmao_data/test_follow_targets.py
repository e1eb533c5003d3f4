"""Held arms follow their OCAO targets with the targets' velocity fed forward
(``moving.follow_targets``, ``osc.OperationalSpaceController.torques(target_twist=...)``): damped
towards rest, a hand follows a target moving at 0.1 m/s about 12 mm behind, and two hands carrying
one laptop lag each its own way (the screen was pulled out of its pinch)."""

import numpy as np
import pytest

from vmao_data.control import EpisodeConfig
from vmao_data.control.kinematics import site_pose
from vmao_data.control.linalg import axis_rotation, norm
from vmao_data.control.moving import follow_targets, target_twists
from vmao_data.control.sim import EpisodeSim
from vmao_data.scene import SceneConfig, build_scene


def test_target_twists_are_the_targets_velocity():
    dt, n = 0.008, 50
    T = np.repeat(np.eye(4)[None], n, axis=0)
    for i in range(n):
        T[i, :3, 3] = [0.1 * i * dt, 0.0, 0.5]
        T[i, :3, :3] = axis_rotation(np.array([0.0, 0.0, 1.0]), 0.5 * i * dt)
    tw = target_twists(T, dt)
    np.testing.assert_allclose(tw[0], 0.0)  # the sequence starts from rest
    np.testing.assert_allclose(tw[1:, :3], np.tile([0.1, 0.0, 0.0], (n - 1, 1)), atol=1e-12)
    np.testing.assert_allclose(tw[1:, 3:], np.tile([0.0, 0.0, 0.5], (n - 1, 1)), atol=1e-9)


def lag_after_line(sim, k: int, feed_forward: bool) -> float:
    """How far (m) arm k's grip site is behind a target that rises at 0.1 m/s for 0.6 s."""
    start = site_pose(sim.d, sim.arms[k].site)
    n = int(round(0.6 / sim.dt))
    T = np.repeat(start[None], n, axis=0)
    T[:, 2, 3] += 0.1 * sim.dt * np.arange(1, n + 1)
    q = sim.d.qpos[sim.arms[k].qpos].copy()
    if not feed_forward:  # the targets alone, as before: damped towards rest
        import vmao_data.control.moving as moving
        original = moving.target_twists
        moving.target_twists = lambda targets, dt: [None] * len(targets)
    try:
        follow_targets(sim, {k: T}, {k: np.repeat(q[None], n, axis=0)})
    finally:
        if not feed_forward:
            moving.target_twists = original
    assert sim.target_twist[k] is None  # a target at rest again once the path is done
    return norm(T[-1, :3, 3] - site_pose(sim.d, sim.arms[k].site)[:3, 3])


@pytest.mark.parametrize("robot", ["sawyer", "panda"])
def test_a_hand_keeps_up_with_a_moving_target(catalog_assets, robot):
    scene = build_scene(SceneConfig(asset="pliers_b", assets_dir=catalog_assets, robot=robot, seed=0))
    lags = {}
    for ff in (False, True):
        sim = EpisodeSim(scene, EpisodeConfig(order="parallel", seed=0))
        sim.run_for(0.3)
        lags[ff] = lag_after_line(sim, 0, ff)
    assert lags[False] > 0.008  # about kd v / kp = 12 mm behind
    assert lags[True] < 0.003
