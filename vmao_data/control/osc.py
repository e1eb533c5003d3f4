"""Operational Space Control (Khatib) of one arm's grip site, on a raw MuJoCo model.

``tau = J^T Lambda (Kp e + Ki int(e) - Kd (v - v*)) + bias + N^T tau_posture`` — the law robosuite's
OSC_POSE controller implements, plus an optional integral term: a held part's weight is not in the
arm's bias forces, and without it the grip site sags under load (centimetres and degrees for a
laptop), which the goal tolerances cannot absorb. The integral is bounded (anti-windup) and reset
by the caller when the task changes. Linear algebra on MuJoCo's routines (see ``linalg``).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from vmao_data.control.arms import Arm
from vmao_data.control.kinematics import site_pose
from vmao_data.control.linalg import matmul, matmul_t, pose_error, solve_spd, t_matmul


@dataclasses.dataclass(frozen=True)
class OSCGains:
    kp_pos: float = 300.0
    kp_rot: float = 300.0
    damping_ratio: float = 1.0
    kp_null: float = 10.0
    ki_pos: float = 600.0  # integral gains (1/s^2 per unit error-second), used while carrying
    ki_rot: float = 600.0
    integral_limit: tuple[float, float] = (0.03, 0.15)  # |int e| bound: m s, rad s


class OperationalSpaceController:
    """Torques [7] that drive the grip site to a target pose, gravity and Coriolis compensated."""

    def __init__(self, m: mujoco.MjModel, arm: Arm, gains: OSCGains = OSCGains()):
        self.m, self.arm, self.gains = m, arm, gains
        self.kp = np.array([gains.kp_pos] * 3 + [gains.kp_rot] * 3)
        self.kd = 2.0 * gains.damping_ratio * np.sqrt(self.kp)
        self.ki = np.array([gains.ki_pos] * 3 + [gains.ki_rot] * 3)
        self.limit = np.array([gains.integral_limit[0]] * 3 + [gains.integral_limit[1]] * 3)
        self.lo = m.actuator_ctrlrange[arm.actuators, 0]
        self.hi = m.actuator_ctrlrange[arm.actuators, 1]
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._M = np.zeros((m.nv, m.nv))
        self._J = np.zeros((6, len(arm.dof)))
        self.integral = np.zeros(6)
        self._eye6, self._eye7 = np.eye(6), np.eye(len(arm.dof))
        self._reg6 = 1e-6 * np.eye(6)
        self._kd_null = 2 * np.sqrt(gains.kp_null)
        self._mass_index = np.ix_(arm.dof, arm.dof)

    def reset_integral(self) -> None:
        self.integral[:] = 0.0

    def _arm_mass(self, d: mujoco.MjData, M_full: np.ndarray | None) -> np.ndarray:
        if M_full is None:
            mujoco.mj_fullM(self.m, self._M, d.qM)
            M_full = self._M
        return np.ascontiguousarray(M_full[self._mass_index])

    def torques(self, d: mujoco.MjData, target: np.ndarray, q_posture: np.ndarray,
                M_full: np.ndarray | None = None, dt: float = 0.0, kp_null: float | None = None,
                target_twist: np.ndarray | None = None) -> np.ndarray:
        """Torques for the grip-site ``target`` [4, 4]; ``dt`` > 0 accumulates the integral term.
        ``M_full``: the dense mass matrix of ``d`` when the caller already has it (shared by arms).
        ``kp_null``: the posture gain, when not the configured one (a posture on a joint path that
        reaches the target can be held stiffly: it does not pull against the task).
        ``target_twist`` [6]: the target's own velocity (linear, angular; world), damped towards
        instead of rest: a target moving at v is otherwise followed ``kd v / kp`` behind (12 mm at
        0.1 m/s), and each arm of a pair carrying one object lags its own way."""
        arm = self.arm
        mujoco.mj_jacSite(self.m, d, self._jacp, self._jacr, arm.site)
        J = self._J  # [6, 7]
        J[:3], J[3:] = self._jacp[:, arm.dof], self._jacr[:, arm.dof]
        M = self._arm_mass(d, M_full)
        Minv_JT = solve_spd(M, J.T)  # [7, 6]
        Lam = solve_spd(matmul(J, Minv_JT) + self._reg6, self._eye6)  # [6, 6]
        qd = d.qvel[arm.dof]
        e = pose_error(target, site_pose(d, arm.site))
        if dt > 0.0:
            self.integral = np.clip(self.integral + e * dt, -self.limit, self.limit)
        v = matmul(J, qd) if target_twist is None else matmul(J, qd) - target_twist
        F = matmul(Lam, self.kp * e + self.ki * self.integral - self.kd * v)
        tau = t_matmul(J, F)
        # Posture in the nullspace of the task: N^T = I - J^T Jbar^T, Jbar = M^-1 J^T Lambda.
        Jbar = matmul(Minv_JT, Lam)  # [7, 6]
        if kp_null is None:
            kp_n, kd_n = self.gains.kp_null, self._kd_null
        else:
            kp_n, kd_n = kp_null, 2 * np.sqrt(kp_null)
        tau_null = matmul(M, kp_n * (q_posture - d.qpos[arm.qpos]) - kd_n * qd)
        tau += matmul(self._eye7 - matmul_t(J.T, Jbar), tau_null)
        tau += d.qfrc_bias[arm.dof]
        return np.minimum(np.maximum(tau, self.lo), self.hi)  # np.clip, without its call overhead

    def joint_torques(self, d: mujoco.MjData, q_target: np.ndarray, kp: float = 100.0,
                      M_full: np.ndarray | None = None, qd_target: np.ndarray | None = None) -> np.ndarray:
        """Computed-torque joint tracking ``M (kp e + kd (qd* - qd)) + bias``, critically damped;
        ``qd_target``: the path's velocity (without it a path followed at 1 rad/s lags 0.2 rad)."""
        arm = self.arm
        M = self._arm_mass(d, M_full)
        qd = d.qvel[arm.dof]
        ed = -qd if qd_target is None else qd_target - qd
        tau = matmul(M, kp * (q_target - d.qpos[arm.qpos]) + 2 * np.sqrt(kp) * ed) + d.qfrc_bias[arm.dof]
        return np.minimum(np.maximum(tau, self.lo), self.hi)  # np.clip, without its call overhead
