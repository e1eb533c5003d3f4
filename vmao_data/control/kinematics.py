"""Grip-site kinematics on a raw MuJoCo model: poses, Jacobians and inverse kinematics.

:func:`solve_ik` is damped least squares on the grip site pose with joint limits and seeded
restarts. Written here rather than taken from a library (mink, ikpy): it is a few lines, runs on
a scratch ``MjData`` of the very scene being simulated (so the other arms and the object are where
they are), draws restarts from the episode's own generator, and uses MuJoCo's linear algebra so
its result does not depend on the CPU's BLAS kernel.
"""

from __future__ import annotations

import mujoco
import numpy as np

from vmao_data.control.arms import Arm


def site_pose(d: mujoco.MjData, site: int) -> np.ndarray:
    """[4, 4] world pose of a site."""
    T = np.eye(4)
    T[:3, :3] = d.site_xmat[site].reshape(3, 3)
    T[:3, 3] = d.site_xpos[site]
    return T


def site_jacobian(m: mujoco.MjModel, d: mujoco.MjData, arm: Arm, jacp: np.ndarray | None = None,
                  jacr: np.ndarray | None = None) -> np.ndarray:
    """[6, 7] geometric Jacobian of the grip site w.r.t. the arm joints (``jacp``, ``jacr``: [3, nv]
    scratch buffers, allocated when not given)."""
    jacp = np.zeros((3, m.nv)) if jacp is None else jacp
    jacr = np.zeros((3, m.nv)) if jacr is None else jacr
    mujoco.mj_jacSite(m, d, jacp, jacr, arm.site)
    return np.vstack([jacp[:, arm.dof], jacr[:, arm.dof]])


def fk(m: mujoco.MjModel, scratch: mujoco.MjData, arm: Arm, q: np.ndarray) -> np.ndarray:
    """Grip-site pose [4, 4] with the arm at joint values q [7] (rest of ``scratch`` as it is)."""
    scratch.qpos[arm.qpos] = q
    mujoco.mj_kinematics(m, scratch)
    return site_pose(scratch, arm.site)


def solve_ik(m: mujoco.MjModel, scratch: mujoco.MjData, arm: Arm, target: np.ndarray, q_init: np.ndarray,
             rng: np.random.Generator, restarts: int = 6, iters: int = 150, pos_tol: float = 2e-3,
             rot_tol: float = 2e-2, damping: float = 0.05) -> np.ndarray | None:
    """Arm joint values [7] that put the grip site at ``target`` [4, 4], or None.

    ``scratch`` holds the rest of the scene's configuration; only the arm's qpos is changed.
    The first attempt starts at ``q_init``, later ones at seeded random joint values.

    The iteration is ``pose_error``, ``site_jacobian`` and ``solve_spd`` written out on buffers
    allocated once (IK is most of grasp planning, and most of an iteration was allocation): the
    same MuJoCo routines on the same values, so the same bits.
    """
    lo, hi = arm.joint_range[:, 0], arm.joint_range[:, 1]
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    reg = damping ** 2 * np.eye(6)
    t_pos = np.array(target[:3, 3], np.float64)
    t_rot = np.ascontiguousarray(target[:3, :3], np.float64)
    e, J, JJt = np.empty(6), np.empty((6, len(arm.dof))), np.empty((6, 6))
    R_err, q_err, x, dq = np.empty((3, 3)), np.empty(4), np.empty(6), np.empty(len(arm.dof))
    site_xpos, site_xmat = scratch.site_xpos[arm.site], scratch.site_xmat[arm.site].reshape(3, 3)
    for attempt in range(restarts):
        q = np.clip(q_init if attempt == 0 else rng.uniform(lo, hi), lo, hi).copy()
        for _ in range(iters):
            scratch.qpos[arm.qpos] = q
            mujoco.mj_kinematics(m, scratch)
            mujoco.mj_comPos(m, scratch)
            # e = pose_error(target, site_pose(scratch, arm.site))
            np.subtract(t_pos, site_xpos, out=e[:3])
            mujoco.mju_mulMatMatT(R_err, t_rot, site_xmat)
            mujoco.mju_mat2Quat(q_err, R_err.ravel())
            mujoco.mju_quat2Vel(e[3:], q_err, 1.0)
            if mujoco.mju_norm(e[:3]) < pos_tol and mujoco.mju_norm(e[3:]) < rot_tol:
                return q
            # dq = J^T (J J^T + reg)^-1 e
            mujoco.mj_jacSite(m, scratch, jacp, jacr, arm.site)
            J[:3], J[3:] = jacp[:, arm.dof], jacr[:, arm.dof]
            mujoco.mju_mulMatMatT(JJt, J, J)
            JJt += reg
            mujoco.mju_cholFactor(JJt, 1e-12)
            mujoco.mju_cholSolve(x, JJt, e)
            mujoco.mju_mulMatTVec(dq, J, x)
            # q = clip(q + clip(dq, -0.3, 0.3), lo, hi), in place: np.clip's call overhead was a
            # tenth of IK on small vectors (minimum/maximum are the same comparisons, the same bits)
            np.minimum(dq, 0.3, out=dq)
            np.maximum(dq, -0.3, out=dq)
            q += dq
            np.minimum(q, hi, out=q)
            np.maximum(q, lo, out=q)
    return None
