"""Grasp phase: plan the group's grasps (``grasp_planning``), then transit, approach, close, and
check that both fingers hold the part.

Execution: each arm follows its joint path to the pre-grasp pose (one arm after the other, in
planning order), then the group approaches together with OSC along the approach axis, the targets
following the part's perceived pose (a part that hangs from a lifted one may swing: an estimating
perception rescans it as the approach starts, and every ``track_period`` if it has one, see
``EpisodeSim.track``), closes, and is checked:
every finger must touch the part and no other part of the object.
"""

from __future__ import annotations

import numpy as np

from vmao_data.control.config import EpisodeFailure
from vmao_data.control.grasp import ContactTuple
from vmao_data.control.grasp_planning import GraspPlanner
from vmao_data.control.linalg import interpolate_pose, matmul
from vmao_data.control.sim import EpisodeSim, timed_path


def execute_grasps(sim: EpisodeSim, group: list[int], contacts: list[ContactTuple], upcoming: list[int] = ()
                   ) -> None:
    """Plan the group's grasps (``upcoming``: the arms of later groups, to leave room for), then move
    there and close; on return every arm of the group holds its part (``sim.held``). Raises
    :class:`EpisodeFailure` (ik_failed, no_path, grasp_missed, or whatever the monitor sees)."""
    cfg = sim.cfg
    plans = GraspPlanner(sim).plan_group(group, contacts, list(upcoming))
    for k in group:  # one arm after the other, in planning order
        sim.mark("transit", f"arm{k}")
        sim.grip[k] = plans[k].grip
        sim.follow_joint_path(k, *timed_path(plans[k].path, cfg.arm_speed * sim.arms[k].speed_scale))
        sim.targets[k] = matmul(sim.perceived_part_poses()[plans[k].part], plans[k].pre_in_part)
        sim.converge([k])
    parts = [p.part for p in plans.values()]
    sim.track(parts, start=True)
    sim.mark("approach", ",".join(f"arm{k}" for k in group))
    n = max(1, int(cfg.approach_seconds / sim.dt))
    for i in range(1, n + 1):
        sim.track(parts)
        poses = sim.perceived_part_poses()
        for k, p in plans.items():
            sim.targets[k] = matmul(poses[p.part], interpolate_pose(p.pre_in_part, p.grasp_in_part, i / n))
            sim.posture[k] = p.q_pre + (i / n) * (p.q_grasp - p.q_pre)  # the postures checked for clearance
        sim.step(1)
    for _ in range(int(0.5 / sim.dt)):  # settle on the grasp poses, still following the parts
        sim.track(parts)
        poses = sim.perceived_part_poses()
        for k, p in plans.items():
            sim.targets[k] = matmul(poses[p.part], p.grasp_in_part)
        sim.step(1)
    sim.mark("close", ",".join(f"arm{k}" for k in group))
    for k in group:
        sim.grip[k] = sim.arms[k].gripper_closed.copy()
    sim.run_for(0.2)
    for _ in range(int(max(cfg.close_seconds - 0.2, 0.0) / sim.dt)):
        if not any(sim.fingers_moving(k) for k in group):
            break
        sim.step(1)
    # Which geoms each finger touches, over the last 0.1 s: a pad pressed on a thin panel loses
    # and regains its contact from one period to the next (sub-millimetre vibration), so one
    # instant may show a finger on nothing while the grasp holds.
    object_geoms = set(np.flatnonzero(sim.scene.geom_part >= 0).tolist())
    window = max(1, int(round(0.1 / sim.dt)))
    mine = {k: set(sim.part_geoms[plans[k].part].tolist()) for k in group}
    on_part = {k: np.zeros(2, int) for k in group}
    on_other = {k: np.zeros(2, int) for k in group}
    for _ in range(window):
        sim.step(1)
        for k in group:
            for f, t in enumerate(sim.finger_contacts(k)):
                on_part[k][f] += bool(t & mine[k])
                on_other[k][f] += bool(t & (object_geoms - mine[k]))
    for k in group:
        # Each finger on the part, and on no other part of the object, in most of the window (a
        # fingertip may rest on the table next to a thin part).
        ok = (2 * on_part[k] > window) & (2 * on_other[k] <= window)
        if not ok.all():
            touching = sim.finger_contacts(k)
            names = [sorted(sim.m.geom(g).name for g in t) or ["nothing"] for t in touching]
            raise EpisodeFailure("grasp_missed", f"arm{k} on part {sim.scene.part_names[plans[k].part]}: finger 1 "
                                 f"touches {names[0]}, finger 2 touches {names[1]} (on the part in "
                                 f"{on_part[k][0]} and {on_part[k][1]} of the last {window} control periods)")
    for k in group:
        sim.hold(k, plans[k].part)
        if plans[k].q_final is not None:
            sim.final_posture[k] = plans[k].q_final
        if plans[k].q_lift is not None:
            sim.lift_posture[k] = plans[k].q_lift
