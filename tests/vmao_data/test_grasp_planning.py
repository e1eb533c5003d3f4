"""The grasp planner checks two arms' OCAO move on the joint paths they will follow
(``GraspPlanner.move_path``, what ``moving.follow_targets`` holds each arm on), not on the straight
joint line from grasp to goal posture."""

import numpy as np
import pytest

from vmao_data.control import EpisodeConfig, demo_contacts
from vmao_data.control.grasp_planning import PATH_RESIDUAL, GraspOption, GraspPlanner
from vmao_data.control.kinematics import fk, solve_ik
from vmao_data.control.linalg import inv_pose, matmul
from vmao_data.control.sim import EpisodeSim
from vmao_data.scene import SceneConfig, build_scene


@pytest.fixture(scope="module")
def sim(catalog_assets):
    scene = build_scene(SceneConfig(asset="pliers_b", assets_dir=catalog_assets, robot="sawyer", seed=0))
    return EpisodeSim(scene, EpisodeConfig(order="parallel", seed=0))


def option(sim, arm, q, move):
    """An option of ``arm`` that grasps at ``q`` and has its goal posture there too (the straight
    joint line of the move is the point q), with ``move`` as its joint path on the move."""
    a = sim.arms[arm]
    sim.scratch.qpos[:] = sim.d.qpos
    return GraspOption(arm, arm, 0.0, fk(sim.m, sim.scratch, a, q), q, q, q, a.gripper_open, move=np.stack(move))


def test_arms_whose_move_paths_meet_are_not_compatible(sim):
    """Arm 1 reaches to the middle between the arms and stays; arm 0 stays at home on the straight
    line, but its path on the move swings its hand next to arm 1's and back: not compatible, though
    every configuration of the straight lines is clear (the old check). On the line: compatible."""
    planner = GraspPlanner(sim)
    a0, a1 = sim.arms
    home0, home1 = sim.d.qpos[a0.qpos].copy(), sim.d.qpos[a1.qpos].copy()
    sim.scratch.qpos[:] = sim.d.qpos
    T0, T1 = fk(sim.m, sim.scratch, a0, home0), fk(sim.m, sim.scratch, a1, home1)
    middle = (T0[:3, 3] + T1[:3, 3]) / 2

    def reach(a, T, q, dy):
        T = T.copy()
        T[:3, 3] = middle + [0.0, dy, 0.0]
        sim.scratch.qpos[:] = sim.d.qpos
        return solve_ik(sim.m, sim.scratch, a, T, q, sim.rng)

    q1, swing = reach(a1, T1, home1, 0.03), reach(a0, T0, home0, -0.03)  # hands 6 cm apart
    assert q1 is not None and swing is not None
    y = option(sim, 1, q1, [q1] * 3)
    assert not planner._pair_hit(0, home0, a0.gripper_open, 1, q1, a1.gripper_open, holding=True)
    assert planner.compatible(option(sim, 0, home0, [home0] * 3), y)
    assert not planner.compatible(option(sim, 0, home0, [home0, swing, home0]), y)


def test_move_path_takes_the_hand_with_its_part_to_the_goal(sim):
    """A planned option's move path starts at its grasp and ends with the hand where OCAO takes it
    (the goal's part pose times the grasp in the part's frame), near its goal posture."""
    planner = GraspPlanner(sim)
    contacts = demo_contacts(sim.scene, 0, "parallel")
    o = planner.options(0, contacts[0], {})[0][0]
    path = planner.move_path(o)
    assert path is planner.move_path(o)  # solved once per option
    goal = matmul(sim.scene.goal.part_poses[o.part], matmul(inv_pose(planner.part_pose(o.part)), o.T))
    sim.scratch.qpos[:] = sim.d.qpos
    end = fk(sim.m, sim.scratch, sim.arms[0], path[-1])
    assert np.linalg.norm(end[:3, 3] - goal[:3, 3]) < PATH_RESIDUAL
    assert np.abs(path[0] - o.q_grasp).max() < 0.1 and np.abs(path[-1] - o.q_final).max() < 0.1
