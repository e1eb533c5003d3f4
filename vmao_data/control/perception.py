"""What the controller knows of the object: its configuration as perceived, not as simulated.

The controller (grasp planning, approach targets, OCAO targets, corrective moves) reads the
object's part poses, joint values and joint axes from ``EpisodeSim.seen``, an ``MjData`` whose
object qpos comes from a :class:`Perception`:

- :class:`OraclePerception` (``live``): ``seen`` *is* the simulation's data, read at every call —
  exploration, the seed-demo benchmark and ``--perception oracle`` evaluation (bit for bit what the
  controller did before perception was separated out);
- an estimating perception (the evaluation's scans + ICP, ``vmao_data.evaluate``): the object's qpos
  ``[7 + J]`` (root free joint, then the joints) is estimated at phase boundaries only —
  ``EpisodeSim.perceive(reason)`` before each group plans, before each move (after the grasp),
  before a reposition (raise, lower) and after it (the group plans again), before each corrective
  move — and, when the part an approach grasps does not rest on the table (it hangs from a lifted
  part), as that approach starts and, with a ``track_period``, every so many seconds of simulated
  time during it (a rescan per control period was 2.6x slower). Between those, the controller
  works on the last estimate.

The failure monitor and the outcome (success, errors) always read the simulation: they measure.

:func:`object_qpos_from_poses` turns per-part world poses (e.g. ICP's, [P, 4, 4]) into the object's
qpos: the root free joint from the root part's pose, each joint's value from the relative pose of
its child and parent part projected on the joint's axis (hinge: the rotation about it; slide: the
translation along it). Perception code runs at phase boundaries and may use numpy freely.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import mujoco
import numpy as np

from vmao_data.control.config import EpisodeFailure
from vmao_data.control.linalg import inv_pose, matmul, pose, quat


@runtime_checkable
class Perception(Protocol):
    """Where the controller's belief about the object comes from."""

    live: bool  # True: the controller reads the simulation itself (no estimates)
    track_period: float | None  # s between rescans while approaching a hanging part (None: at its start only)

    def object_qpos(self, sim, reason: str) -> np.ndarray:
        """[7 + J] the object's qpos as perceived now (``sim.d`` may be scanned, never changed);
        raises :class:`EpisodeFailure` ("perception_failed") when it cannot be estimated."""
        ...


class OraclePerception:
    """The simulator's truth: ``EpisodeSim.seen`` is ``EpisodeSim.d``."""

    live = True
    track_period = None

    def object_qpos(self, sim, reason: str) -> np.ndarray:
        return sim.d.qpos[sim.scene.object_qpos_adr].copy()


class ObjectGeometry:
    """The scene model's constants that map part poses to the object's qpos and back."""

    def __init__(self, scene):
        m = scene.model
        self.scene = scene
        self.adr = np.asarray(scene.object_qpos_adr, int)
        free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
                and m.jnt_qposadr[j] == self.adr[0]]
        if len(free) != 1:
            raise ValueError(f"asset {scene.asset['name']}: no free joint at qpos address {self.adr[0]}")
        self.free_body = int(m.jnt_bodyid[free[0]])
        body_part = {int(b): i for i, b in enumerate(scene.part_body_ids)}
        self.root = scene.part_names.index(scene.asset["root"])
        d0 = scene.data
        # the root part body in the free body's frame (rigid: no joint between them)
        self.root_offset = matmul(inv_pose(pose(d0.xpos[self.free_body], d0.xquat[self.free_body])),
                                  pose(d0.xpos[scene.part_body_ids[self.root]], d0.xquat[scene.part_body_ids[self.root]]))
        self.joints = []  # per asset joint: (type, child part, parent part, B0 [4, 4], axis [3], anchor [3])
        for name in scene.object_joint_names:
            jid = m.joint(name).id
            b = int(m.jnt_bodyid[jid])
            if m.body_jntnum[b] != 1:
                raise ValueError(f"asset {scene.asset['name']}: body {m.body(b).name!r} has {m.body_jntnum[b]} "
                                 "joints; joint values from part poses need one joint per part")
            pb = int(m.body_parentid[b])
            if b not in body_part or pb not in body_part:
                raise ValueError(f"asset {scene.asset['name']}: joint {name!r} does not join two parts")
            kind = "hinge" if m.jnt_type[jid] == mujoco.mjtJoint.mjJNT_HINGE else "slide"
            self.joints.append((kind, body_part[b], body_part[pb], pose(m.body_pos[b], m.body_quat[b]),
                                m.jnt_axis[jid].astype(float).copy(), m.jnt_pos[jid].astype(float).copy()))
        self._kd = mujoco.MjData(m)

    def qpos(self, poses: np.ndarray) -> np.ndarray:
        """[7 + J] object qpos from part poses [P, 4, 4] (world)."""
        T = matmul(poses[self.root], inv_pose(self.root_offset))
        q = np.empty(len(self.adr))
        q[:3] = T[:3, 3]
        q[3:7] = quat(T[:3, :3])
        for k, (kind, child, parent, B0, axis, _anchor) in enumerate(self.joints):
            M = matmul(inv_pose(B0), matmul(inv_pose(poses[parent]), poses[child]))  # the joint's motion
            if kind == "slide":
                q[7 + k] = float(axis @ M[:3, 3])
                continue
            u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
            u /= np.linalg.norm(u)
            Ru = M[:3, :3] @ u
            q[7 + k] = float(np.arctan2(np.cross(axis, u) @ Ru, u @ Ru))
        return q

    def part_poses(self, object_qpos: np.ndarray) -> np.ndarray:
        """[P, 4, 4] the part poses of an object qpos [7 + J] (forward kinematics on the scene model)."""
        kd = self._kd
        kd.qpos[:] = self.scene.data.qpos
        kd.qpos[self.adr] = object_qpos
        mujoco.mj_kinematics(self.scene.model, kd)
        return self.scene.part_poses(kd)

    def com(self, object_qpos: np.ndarray) -> np.ndarray:
        """[3] the object's centre of mass (world) at an object qpos [7 + J]: the subtree of its free
        body, with the scene model's masses."""
        kd = self._kd
        kd.qpos[:] = self.scene.data.qpos
        kd.qpos[self.adr] = object_qpos
        mujoco.mj_kinematics(self.scene.model, kd)
        mujoco.mj_comPos(self.scene.model, kd)
        return kd.subtree_com[self.free_body].copy()


def check_object_qpos(q: np.ndarray, n: int, reason: str) -> np.ndarray:
    """``q`` as a [n] float array; a wrong shape or a non-finite value is a perception failure."""
    q = np.asarray(q, float)
    if q.shape != (n,) or not np.isfinite(q).all():
        raise EpisodeFailure("perception_failed", f"{reason}: object qpos of shape {q.shape} "
                             f"(expected ({n},)) or not finite")
    return q
