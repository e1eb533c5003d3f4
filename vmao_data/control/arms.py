"""The controller's view of each arm: index arrays into the compiled scene and gripper geometry.

Both robosuite grippers share one grip-site convention (checked in the tests): the site's +x axis
points from finger 1 ("left" finger geoms) to finger 2, its +z axis is the approach direction
(palm -> fingertips), and the finger pads sit a few millimetres behind the site along z.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

# robosuite's format_action: which end of each finger actuator's ctrlrange closes the gripper.
GRIPPER_CLOSE_END = {"RethinkGripper": (1, 0), "PandaGripper": (0, 1)}
# Joint paths are timed so that a joint whose actuator gives less than this torque (N m) moves
# proportionally slower than the configured arm speed. Both robots' joints carry 0.7-5 kg m^2 of
# rotor armature; at 1 rad/s Sawyer's 9 N m wrist could not turn at the path's corners and lagged
# its path by 0.05-0.13 rad in transit, which brought its hand onto the other arm's pedestal.
FULL_SPEED_TORQUE = 15.0


@dataclasses.dataclass
class Arm:
    """Indices of one arm in a compiled scene, and its gripper's geometry."""

    name: str
    qpos: np.ndarray  # [7] qpos addresses of the arm joints
    dof: np.ndarray  # [7] dof addresses
    actuators: np.ndarray  # [7] torque actuator ids
    joint_range: np.ndarray  # [7, 2]
    site: int  # grip site id (the point between the fingertips)
    gripper_actuators: np.ndarray  # [G]
    gripper_open: np.ndarray  # [G] ctrl that opens the fingers
    gripper_closed: np.ndarray  # [G] ctrl that closes them
    finger_geoms: tuple[np.ndarray, np.ndarray]  # collision geoms of finger 1 and finger 2
    geoms: np.ndarray  # every collision geom of the arm and its gripper
    home: np.ndarray  # [7] neutral joint values
    base_pos: np.ndarray  # [3] world position of the arm base
    finger_joints_qpos: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, int))  # [G]
    finger_joints_dof: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, int))  # [G]
    pad_offset: float = 0.0  # m from the grip site back to the pads' centre, along the approach axis
    opening: tuple[float, float] = (0.0, 0.08)  # pad separation (m) fully closed, fully open
    speed_scale: np.ndarray = dataclasses.field(default_factory=lambda: np.ones(7))  # [7] of the arm speed, per joint


def control_arms(scene) -> list[Arm]:
    """The controller's view of each scene arm (index arrays, gripper ends and geometry)."""
    m = scene.model
    d = scene.reset()
    out = []
    for a in scene.arms:
        lo, hi = m.actuator_ctrlrange[a.gripper_actuator_ids].T
        ends = GRIPPER_CLOSE_END[a.gripper]
        closed = np.array([(lo, hi)[e][k] for k, e in enumerate(ends)])
        opened = np.array([(lo, hi)[1 - e][k] for k, e in enumerate(ends)])
        base = m.body(a.base_body).id
        bodies = {b for b in range(m.nbody) if _descends(m, b, base)}
        geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] in bodies
                          and (m.geom_contype[g] or m.geom_conaffinity[g])])
        fj = m.actuator_trnid[a.gripper_actuator_ids, 0]
        arm = Arm(
            name=f"arm{a.index}", qpos=np.asarray(a.qpos_adr), dof=np.asarray(a.dof_adr),
            actuators=np.asarray(a.actuator_ids), joint_range=m.jnt_range[a.joint_ids].copy(),
            site=a.eef_site_id, gripper_actuators=np.asarray(a.gripper_actuator_ids), gripper_open=opened,
            gripper_closed=closed,
            finger_geoms=(np.asarray(a.finger_geom_ids["left"]), np.asarray(a.finger_geom_ids["right"])),
            geoms=geoms, home=np.asarray(a.init_qpos), base_pos=np.asarray(a.base_pos, float),
            finger_joints_qpos=m.jnt_qposadr[fj].copy(), finger_joints_dof=m.jnt_dofadr[fj].copy())
        arm.pad_offset = _pad_offset(m, d, arm)
        arm.opening = _opening_range(m, d, arm)
        arm.speed_scale = np.minimum(1.0, m.actuator_ctrlrange[arm.actuators, 1] / FULL_SPEED_TORQUE)
        out.append(arm)
    return out


def set_fingers(m: mujoco.MjModel, data: mujoco.MjData, arm: Arm, ctrl: np.ndarray) -> None:
    """Finger joints where the arm's position actuators at ``ctrl`` take them (kinematics only)."""
    for act, c in zip(arm.gripper_actuators, ctrl):
        j = m.actuator_trnid[act, 0]
        lo, hi = m.jnt_range[j]
        data.qpos[m.jnt_qposadr[j]] = min(max(c, lo), hi)  # np.clip on a scalar costs 20x more


def open_for(arm: Arm, width: float, margin: float = 0.02) -> np.ndarray:
    """Gripper ctrl that opens the fingers to ``width + margin`` (not wider than fully open)."""
    closed, opened = arm.opening
    u = float(np.clip((width + margin - closed) / max(opened - closed, 1e-6), 0.0, 1.0))
    return arm.gripper_closed + u * (arm.gripper_open - arm.gripper_closed)


def _descends(m: mujoco.MjModel, b: int, root: int) -> bool:
    while b > 0:
        if b == root:
            return True
        b = m.body_parentid[b]
    return False


def _site_frame(d: mujoco.MjData, arm: Arm) -> tuple[np.ndarray, np.ndarray]:
    return d.site_xmat[arm.site].reshape(3, 3), d.site_xpos[arm.site]


def _pad_offset(m: mujoco.MjModel, d: mujoco.MjData, arm: Arm) -> float:
    """The finger pads (robosuite names them *pad*) are what should meet the contact points."""
    fingers = np.concatenate(arm.finger_geoms)
    pads = [g for g in fingers if "pad" in m.geom(g).name] or list(fingers)
    R, p = _site_frame(d, arm)
    return float(-np.mean([((d.geom_xpos[g] - p) * R[:, 2]).sum() for g in pads]))


def _opening_range(m: mujoco.MjModel, d: mujoco.MjData, arm: Arm) -> tuple[float, float]:
    scratch = mujoco.MjData(m)
    seps = []
    for u in (0.0, 1.0):
        scratch.qpos[:] = d.qpos
        set_fingers(m, scratch, arm, arm.gripper_closed + u * (arm.gripper_open - arm.gripper_closed))
        mujoco.mj_kinematics(m, scratch)
        left = scratch.geom_xpos[arm.finger_geoms[0]].mean(0)
        right = scratch.geom_xpos[arm.finger_geoms[1]].mean(0)
        seps.append(float(np.sqrt(((right - left) ** 2).sum())))
    return seps[0], seps[1]


def finger_points(m: mujoco.MjModel, d: mujoco.MjData, arm: Arm, grip: np.ndarray) -> np.ndarray:
    """[M, 3] points of the finger geoms in the grip-site frame, with the fingers at ctrl ``grip``:
    a mesh geom's vertices (its collision shape is their hull), any other geom's bounding-box
    corners (exact for the boxes of both grippers' pads). Where a grasp pose puts the fingertips, in
    any orientation (``grasp_candidates`` keeps them above the table). ``d`` is only read."""
    scratch = mujoco.MjData(m)
    scratch.qpos[:] = d.qpos
    set_fingers(m, scratch, arm, grip)
    mujoco.mj_kinematics(m, scratch)
    R, p = _site_frame(scratch, arm)
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    out = []
    for g in np.concatenate(arm.finger_geoms):
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            mesh = m.geom_dataid[g]
            local = m.mesh_vert[m.mesh_vertadr[mesh]:m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]].astype(float)
        else:
            local = m.geom_aabb[g, :3] + m.geom_aabb[g, 3:] * signs
        G = scratch.geom_xmat[g].reshape(3, 3)
        world = (local[:, None, :] * G[None, :, :]).sum(-1) + scratch.geom_xpos[g]  # [n, 3]
        out.append(((world - p)[:, :, None] * R[None, :, :]).sum(1))  # R^T (world - p), no BLAS
    return np.concatenate(out)


def hand_geoms(m: mujoco.MjModel, arm: Arm) -> np.ndarray:
    """The collision geoms of the arm's gripper (robosuite names them ``gripperN_...``)."""
    return np.array([g for g in arm.geoms if m.geom(g).name.startswith("gripper")], int)


def hand_half_extent(m: mujoco.MjModel, d: mujoco.MjData, arm: Arm, axis: int = 0) -> float:
    """Half the hand's extent along a grip-site axis: 0, the closing axis (where hands are widest),
    1, across it."""
    R, p = _site_frame(d, arm)
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    reach = 0.0
    for g in hand_geoms(m, arm):
        c, h = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
        G = d.geom_xmat[g].reshape(3, 3)
        world = ((c + h * signs)[:, None, :] * G[None, :, :]).sum(-1) + d.geom_xpos[g]
        reach = max(reach, float(np.abs(((world - p) * R[:, axis]).sum(-1)).max()))
    return reach
