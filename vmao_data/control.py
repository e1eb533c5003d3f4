"""Arm control on a raw MuJoCo model: inverse kinematics, collision checks, Operational Space Control.

Everything here works on ``mujoco.MjModel`` / ``MjData`` directly (no robosuite environment in the
loop), so an episode runs at close to the simulator's own speed.

- :func:`solve_ik`: damped least squares on the grip site pose, joint limits respected, seeded
  restarts (written here: a few lines, deterministic, and it runs on a scratch ``MjData``);
- :func:`collisions`: the contacts a configuration would have, by MuJoCo's own collision detection;
- :class:`OperationalSpaceController`: Khatib's OSC, ``tau = J^T Lambda (Kp e - Kd v) + bias +
  nullspace posture``, the law robosuite's OSC_POSE controller implements.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation


@dataclasses.dataclass
class Arm:
    """Indices of one arm in a compiled scene."""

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
    closing_axis: np.ndarray  # [3] finger 1 -> finger 2 direction in the grip-site frame
    approach_axis: np.ndarray  # [3] direction the gripper moves to approach, in the grip-site frame


def site_pose(d: mujoco.MjData, site: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = d.site_xmat[site].reshape(3, 3)
    T[:3, 3] = d.site_xpos[site]
    return T


def pose_error(T_target: np.ndarray, T: np.ndarray) -> np.ndarray:
    """[6]: position error and rotation-vector error (world frame) from T to T_target.

    MuJoCo's quaternion helpers instead of scipy: this runs every control period of every arm."""
    e = np.empty(6)
    e[:3] = T_target[:3, 3] - T[:3, 3]
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(T_target[:3, :3] @ T[:3, :3].T).ravel())
    mujoco.mju_quat2Vel(e[3:], q, 1.0)
    return e


def site_jacobian(m: mujoco.MjModel, d: mujoco.MjData, arm: Arm) -> np.ndarray:
    """[6, 7] geometric Jacobian of the grip site w.r.t. the arm joints."""
    jacp = np.zeros((3, m.nv))
    jacr = np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, jacr, arm.site)
    return np.vstack([jacp[:, arm.dof], jacr[:, arm.dof]])


def solve_ik(m: mujoco.MjModel, scratch: mujoco.MjData, arm: Arm, target: np.ndarray, q_init: np.ndarray,
             rng: np.random.Generator, restarts: int = 6, iters: int = 150, pos_tol: float = 2e-3,
             rot_tol: float = 2e-2, damping: float = 0.05) -> np.ndarray | None:
    """Arm joint values [7] that put the grip site at ``target`` [4, 4], or None.

    ``scratch`` holds the rest of the scene's configuration; only the arm's qpos is changed.
    The first attempt starts at ``q_init``, later ones at seeded random joint values.
    """
    lo, hi = arm.joint_range[:, 0], arm.joint_range[:, 1]
    for attempt in range(restarts):
        q = np.clip(q_init if attempt == 0 else rng.uniform(lo, hi), lo, hi).copy()
        for _ in range(iters):
            scratch.qpos[arm.qpos] = q
            mujoco.mj_kinematics(m, scratch)
            mujoco.mj_comPos(m, scratch)
            e = pose_error(target, site_pose(scratch, arm.site))
            if np.linalg.norm(e[:3]) < pos_tol and np.linalg.norm(e[3:]) < rot_tol:
                return q
            J = site_jacobian(m, scratch, arm)
            dq = J.T @ np.linalg.solve(J @ J.T + damping ** 2 * np.eye(6), e)
            q = np.clip(q + np.clip(dq, -0.3, 0.3), lo, hi)
    return None


def collisions(m: mujoco.MjModel, scratch: mujoco.MjData, geoms: np.ndarray,
               ignore: set[tuple[int, int]] = frozenset(), margin: float = 0.0) -> list[tuple[int, int]]:
    """Geom pairs in penetration (distance < -margin) that involve any of ``geoms``, by MuJoCo's
    collision detection at ``scratch``'s configuration (its qpos must be set)."""
    mujoco.mj_fwdPosition(m, scratch)
    mine = set(int(g) for g in geoms)
    hits = []
    for c in scratch.contact[:scratch.ncon]:
        pair = (int(c.geom1), int(c.geom2))
        if (pair[0] in mine or pair[1] in mine) and c.dist < -margin and pair not in ignore \
                and pair[::-1] not in ignore:
            hits.append(pair)
    return hits


@dataclasses.dataclass(frozen=True)
class OSCGains:
    kp_pos: float = 300.0
    kp_rot: float = 300.0
    damping_ratio: float = 1.0
    kp_null: float = 10.0


class OperationalSpaceController:
    """Torques [7] that drive the grip site to a target pose, gravity and Coriolis compensated."""

    def __init__(self, m: mujoco.MjModel, arm: Arm, gains: OSCGains = OSCGains()):
        self.m, self.arm, self.gains = m, arm, gains
        self.kp = np.array([gains.kp_pos] * 3 + [gains.kp_rot] * 3)
        self.kd = 2.0 * gains.damping_ratio * np.sqrt(self.kp)
        self.lo = m.actuator_ctrlrange[arm.actuators, 0]
        self.hi = m.actuator_ctrlrange[arm.actuators, 1]
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._M = np.zeros((m.nv, m.nv))

    def torques(self, d: mujoco.MjData, target: np.ndarray, q_posture: np.ndarray,
                M_full: np.ndarray | None = None) -> np.ndarray:
        """``M_full``: the dense mass matrix of ``d`` when the caller already has it (shared by arms)."""
        arm = self.arm
        mujoco.mj_jacSite(self.m, d, self._jacp, self._jacr, arm.site)
        J = np.vstack([self._jacp[:, arm.dof], self._jacr[:, arm.dof]])
        if M_full is None:
            mujoco.mj_fullM(self.m, self._M, d.qM)
            M_full = self._M
        M = M_full[np.ix_(arm.dof, arm.dof)]
        Minv = np.linalg.inv(M)
        Lam_inv = J @ Minv @ J.T
        Lam = np.linalg.inv(Lam_inv + 1e-6 * np.eye(6))
        qd = d.qvel[arm.dof]
        e = pose_error(target, site_pose(d, arm.site))
        F = Lam @ (self.kp * e - self.kd * (J @ qd))
        tau = J.T @ F
        # Posture in the nullspace of the task: N^T = I - J^T Jbar^T, Jbar = M^-1 J^T Lambda.
        Jbar = Minv @ J.T @ Lam
        kp_n = self.gains.kp_null
        tau_null = M @ (kp_n * (q_posture - d.qpos[arm.qpos]) - 2 * np.sqrt(kp_n) * qd)
        tau += (np.eye(len(arm.dof)) - J.T @ Jbar.T) @ tau_null
        tau += d.qfrc_bias[arm.dof]
        return np.clip(tau, self.lo, self.hi)

    def joint_torques(self, d: mujoco.MjData, q_target: np.ndarray, kp: float = 100.0,
                      M_full: np.ndarray | None = None) -> np.ndarray:
        """Computed-torque joint tracking ``M (kp e - kd qd) + bias``, critically damped."""
        arm = self.arm
        if M_full is None:
            mujoco.mj_fullM(self.m, self._M, d.qM)
            M_full = self._M
        M = M_full[np.ix_(arm.dof, arm.dof)]
        qd = d.qvel[arm.dof]
        tau = M @ (kp * (q_target - d.qpos[arm.qpos]) - 2 * np.sqrt(kp) * qd) + d.qfrc_bias[arm.dof]
        return np.clip(tau, self.lo, self.hi)
