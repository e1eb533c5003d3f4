"""Episode settings, outcomes and failure causes, shared by the phases of an episode."""

from __future__ import annotations

import dataclasses

import numpy as np

from vmao_data.orders import ORDERS  # noqa: F401  (re-exported: the control stack's orders)

CAUSES = ("success", "ik_failed", "no_path", "grasp_missed", "slipped", "arms_collided", "goal_not_reached",
          "diverged", "timeout", "perception_failed")
# perception_failed: a scan taken mid-episode (evaluation: before a group, a move or a correction) gave
# no pose estimate


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    order: str = "sequential"
    seed: int = 0
    pos_tol: float = 0.02  # m, per part
    rot_tol_deg: float = 10.0  # per part
    joint_tol_deg: float = 5.0  # per joint (slide joints: pos_tol)
    control_every: int = 4  # physics steps per OSC update (2 ms steps -> 125 Hz control)
    settle_seconds: float = 0.3
    pregrasp_distance: float = 0.08
    table_clearance: float = 0.002  # fingertips stay this far above the table top
    ik_restarts: int = 6
    ik_solutions: int = 4  # IK solutions tried per grasp pose before giving the pose up
    arm_clearance: float = 0.02  # m kept between different arms in planned configurations
    hand_clearance: float = 0.005  # m kept between two hands that both hold (or close on) their parts
    object_clearance: float = 0.01  # m kept from the object and the table on the way to a pre-grasp pose
    planner_iters: int = 1500
    arm_speed: float = 1.0  # rad/s along planned joint paths
    approach_seconds: float = 1.0
    close_seconds: float = 0.8  # at most; closing ends when the fingers have stopped
    open_margin: float = 0.03  # m the fingers open beyond the contact width for the approach
    lift_height: float = 0.04  # m the root part is lifted off the table before it moves
    move_speed: float = 0.10  # m/s of the root part along the move path
    # rad/s, joints and root rotation. At 1.0 a plier's 45-degree joint change took 0.8 s, and the
    # handles slid out of Sawyer's pinches in 3 of 20 sequential 100182 episodes; 0.5: 1 of 20.
    rot_speed: float = 0.5
    hold_seconds: float = 0.6
    max_sim_seconds: float = 40.0
    slip_tolerance: float = 0.02  # m of drift between a gripper and its part
    record_every: int = 0  # control periods between trajectory samples (0: no trajectory)
    corrections: int = 2  # corrective OCAO moves from the measured state when the goal is missed


class EpisodeFailure(Exception):
    """A failed manipulation, with its cause (one of ``CAUSES``), a one-line detail, and the
    contacts that caused it where there are some (``{"geom1", "geom2", "pos", "dist"}`` dicts)."""

    def __init__(self, cause: str, detail: str, contacts: list[dict] | None = None):
        super().__init__(f"{cause}: {detail}")
        self.cause, self.detail, self.contacts = cause, detail, contacts or []


@dataclasses.dataclass
class Outcome:
    success: bool
    cause: str  # one of CAUSES
    detail: str
    part_errors: np.ndarray  # [P, 2] position (m), rotation (rad) against the goal
    joint_errors: np.ndarray  # [J] |q - q_goal|
    final_part_poses: np.ndarray  # [P, 4, 4]
    final_joints: np.ndarray  # [J]
    sim_steps: int
    sim_seconds: float
    plan_seconds: float
    wall_seconds: float
    tolerances: dict
    trajectory: list[tuple[float, np.ndarray, np.ndarray]] = dataclasses.field(default_factory=list)
    """(time s, part poses [P, 4, 4], grip-site poses [A, 4, 4]) every ``record_every`` control periods."""
    failure_contacts: list[dict] = dataclasses.field(default_factory=list)
    """The contacts that caused the failure (arms_collided: each geom pair between two arms), at its time."""
    events: list[tuple[float, str, str]] = dataclasses.field(default_factory=list)
    """(time s, phase, detail): the phases of the episode as they started (transit, approach, close,
    lift/move, correction, hold) and the failure, if any."""
    perceptions: list[tuple[float, str, np.ndarray, np.ndarray]] = dataclasses.field(default_factory=list)
    """(time s, reason, perceived object qpos [7 + J], true object qpos [7 + J]) per estimate the
    controller made (empty with the oracle perception, which reads the simulation)."""
