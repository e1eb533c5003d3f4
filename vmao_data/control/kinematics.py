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


def _site_error(m: mujoco.MjModel, scratch: mujoco.MjData, arm: Arm, q: np.ndarray, t_pos: np.ndarray,
                t_rot: np.ndarray, e: np.ndarray, R_err: np.ndarray, q_err: np.ndarray) -> None:
    """``e`` [6] = pose_error(target, grip site with the arm at q), written into the given buffers
    (``scratch`` keeps the kinematics of q for the Jacobian that follows)."""
    scratch.qpos[arm.qpos] = q
    mujoco.mj_kinematics(m, scratch)
    mujoco.mj_comPos(m, scratch)
    np.subtract(t_pos, scratch.site_xpos[arm.site], out=e[:3])
    mujoco.mju_mulMatMatT(R_err, t_rot, scratch.site_xmat[arm.site].reshape(3, 3))
    mujoco.mju_mat2Quat(q_err, R_err.ravel())
    mujoco.mju_quat2Vel(e[3:], q_err, 1.0)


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
    for attempt in range(restarts):
        q = np.clip(q_init if attempt == 0 else rng.uniform(lo, hi), lo, hi).copy()
        for _ in range(iters):
            _site_error(m, scratch, arm, q, t_pos, t_rot, e, R_err, q_err)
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


LIMIT_ZONE = 0.3  # rad from a joint limit within which a path's joint moves less and is pushed back


def ik_path(m: mujoco.MjModel, scratch: mujoco.MjData, arm: Arm, targets: np.ndarray, q_start: np.ndarray,
            postures: np.ndarray, iters: int = 8, damping: float = 0.05, posture_gain: float = 0.1,
            limit_gain: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """(joint values [T, 7], position residual [T] in m) that follow the grip-site ``targets``
    [T, 4, 4] from ``q_start`` [7], each waypoint solved from the one before (continuation).

    Why: the OSC follows a moving target in task space and leaves the arm's redundancy to a weak
    nullspace posture; along a long move it drifts into joint limits (Sawyer's j3/j4 at ±3 rad),
    saturates and twists the held part out of the fingers. This path chooses the redundancy
    explicitly, and the move uses it as the OSC's nullspace posture. Each iteration is damped least
    squares with joints weighted down inside ``LIMIT_ZONE`` of a limit, plus a nullspace step
    towards ``postures`` [T, 7] (the planned postures) and away from the limits.
    """
    lo, hi = arm.joint_range[:, 0], arm.joint_range[:, 1]
    n = len(arm.dof)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    reg = damping ** 2 * np.eye(6)
    e, J, WJ, JWJt = np.empty(6), np.empty((6, n)), np.empty((6, n)), np.empty((6, 6))
    R_err, q_err, x, y, Jz, dq_task, dq_null = (np.empty((3, 3)), np.empty(4), np.empty(6), np.empty(6),
                                                np.empty(6), np.empty(n), np.empty(n))
    site_xpos = scratch.site_xpos[arm.site]
    qs, residual = np.empty((len(targets), n)), np.empty(len(targets))
    q = np.minimum(np.maximum(np.asarray(q_start, np.float64), lo), hi)
    for t, T in enumerate(targets):
        t_pos, t_rot = np.ascontiguousarray(T[:3, 3]), np.ascontiguousarray(T[:3, :3])
        for _ in range(iters):
            _site_error(m, scratch, arm, q, t_pos, t_rot, e, R_err, q_err)
            mujoco.mj_jacSite(m, scratch, jacp, jacr, arm.site)
            J[:3], J[3:] = jacp[:, arm.dof], jacr[:, arm.dof]
            room = np.minimum(q - lo, hi - q)
            w = np.minimum(np.maximum(room / LIMIT_ZONE, 0.01), 1.0)
            np.multiply(J, w, out=WJ)
            mujoco.mju_mulMatMatT(JWJt, WJ, J)
            JWJt += reg
            mujoco.mju_cholFactor(JWJt, 1e-12)
            mujoco.mju_cholSolve(x, JWJt, e)
            mujoco.mju_mulMatTVec(dq_task, WJ, x)  # W J^T (J W J^T + reg)^-1 e
            # nullspace step z - W J^T (J W J^T + reg)^-1 J z: posture, and out of the limit zones
            z = posture_gain * (postures[t] - q)
            z += limit_gain * (np.maximum(LIMIT_ZONE - (q - lo), 0.0) - np.maximum(LIMIT_ZONE - (hi - q), 0.0))
            mujoco.mju_mulMatVec(Jz, J, z)
            mujoco.mju_cholSolve(y, JWJt, Jz)
            mujoco.mju_mulMatTVec(dq_null, WJ, y)
            q = q + np.minimum(np.maximum(dq_task + z - dq_null, -0.3), 0.3)
            q = np.minimum(np.maximum(q, lo), hi)
        qs[t] = q
        scratch.qpos[arm.qpos] = q
        mujoco.mj_kinematics(m, scratch)
        residual[t] = mujoco.mju_norm(t_pos - site_xpos)
    return qs, residual
