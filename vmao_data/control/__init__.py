"""The control stack (paper 3.3), one module per concern:

- ``linalg``: small linear algebra on MuJoCo's routines (results independent of the BLAS kernel);
- ``arms``: the controller's view of each arm and its gripper's geometry;
- ``kinematics``: grip-site poses, Jacobians, inverse kinematics;
- ``grasp``: contact tuples and the grasp poses around their closing axis;
- ``planning``: RRT-Connect in joint space with shortcutting;
- ``osc``: Operational Space Control;
- ``ocao``: Object-centric Control for Articulated Objects (paper appendix A);
- ``monitor``: failure checks every control period (arm contacts, slip, divergence);
- ``perception``: what the controller knows of the object (the simulation by default, or estimates);
- ``sim``: the running simulation of an episode;
- ``grasping``, ``moving``: the episode's phases (plan and execute grasps; OCAO moves);
- ``episode``: grasp orders, the episode runner and its outcome.
"""

from vmao_data.control.config import CAUSES, ORDERS, EpisodeConfig, EpisodeFailure, Outcome
from vmao_data.control.episode import (HandRoom, assign_arms, demo_contacts, grasp_groups, off_centre, plannable,
                                      run_episode)
from vmao_data.control.grasp import ContactTuple

__all__ = ["CAUSES", "ORDERS", "ContactTuple", "EpisodeConfig", "EpisodeFailure", "Outcome", "assign_arms",
           "demo_contacts", "grasp_groups", "off_centre", "plannable", "run_episode", "HandRoom"]
