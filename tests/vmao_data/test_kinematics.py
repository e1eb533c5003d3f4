"""Joint paths for held arms (``kinematics.ik_path``) and the grasp planner's joint-limit penalty."""

from pathlib import Path

import mujoco
import numpy as np

from vmao_data.control.arms import control_arms
from vmao_data.control.grasp_planning import LIMIT_PENALTY, limit_penalty
from vmao_data.control.kinematics import LIMIT_ZONE, fk, ik_path
from vmao_data.scene import SceneConfig, build_scene


def test_ik_path_follows_targets_clear_of_a_joint_limit(catalog_assets):
    """Targets made by turning Sawyer's forearm roll (j4) to 2 cm from its stop: the path reaches
    them within 2 mm while keeping j4 over 0.1 rad from the stop (the elbow's self-motion takes
    the rest), and the same inputs give the same bits."""
    scene = build_scene(SceneConfig(asset="pliers_a", assets_dir=Path(catalog_assets), robot="sawyer", seed=0))
    m, d = scene.model, scene.reset()
    arm = control_arms(scene)[0]
    hi = arm.joint_range[:, 1]
    q0 = arm.home.copy()
    q0[4] = hi[4] - 0.5
    q1 = q0.copy()
    q1[4] = hi[4] - 0.02
    scratch = mujoco.MjData(m)
    scratch.qpos[:] = d.qpos
    targets = np.stack([fk(m, scratch, arm, q) for q in np.linspace(q0, q1, 20)])
    postures = np.repeat(q0[None], 20, axis=0)
    qs, residual = ik_path(m, scratch, arm, targets, q0, postures)
    assert residual.max() < 0.002
    assert hi[4] - qs[:, 4].max() > 0.1
    again, _ = ik_path(m, scratch, arm, targets, q0, postures)
    assert np.array_equal(qs, again)


def test_limit_penalty_grows_inside_the_zone(catalog_assets):
    scene = build_scene(SceneConfig(asset="pliers_a", assets_dir=Path(catalog_assets), robot="sawyer", seed=0))
    arm = control_arms(scene)[0]
    lo, hi = arm.joint_range[:, 0], arm.joint_range[:, 1]
    mid = (lo + hi) / 2
    assert limit_penalty(arm, mid) == 0.0
    near = mid.copy()
    near[3] = hi[3] - LIMIT_ZONE / 2
    assert abs(limit_penalty(arm, mid, near) - LIMIT_PENALTY / 2) < 1e-9  # the worst posture counts
    near[3] = hi[3]
    assert limit_penalty(arm, near) == LIMIT_PENALTY
