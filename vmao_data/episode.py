"""Episode runner: grasp each part from its contact tuple, then move the object to the goal with OCAO.

``run_episode(scene, contacts, EpisodeConfig) -> Outcome``. The simulation is stepped directly
(``mujoco.mj_step``), with Operational Space Control recomputed every ``control_every`` physics
steps. Physics only: the object is held by friction between the actuated fingers and the part; no
weld or equality constraint is added, nothing sets the object's or arms' state after the initial
placement, and collisions stay on. Success is read from the simulated object state.

Grasp orders (paper 4.2 and appendix C), as groups of arms that grasp and then move together:
sequential ``[[0], [1], ...]``, parallel ``[[0, 1, ...]]``, sequential-parallel ``[[0], [1, ...]]``.
After each group has grasped, every grasped part is driven towards the goal: the root part to its
goal pose, each joint between two grasped parts to its goal value (OCAO), along a lift-move-lower
path. Parts not yet grasped are left uncontrolled.
"""

from __future__ import annotations

import copy
import dataclasses
import time

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from vmao_data.control import Arm, OperationalSpaceController, OSCGains, pose_error, site_pose, solve_ik
from vmao_data.grasp import ContactTuple, grasp_candidates, pregrasp
from vmao_data.ocao import JointAxis, interpolate_pose, part_transforms
from vmao_data.planning import rrt_connect, shortcut
from vmao_data.scene import Scene

CAUSES = ("success", "ik_failed", "no_path", "grasp_missed", "slipped", "arms_collided", "goal_not_reached",
          "timeout")
ORDERS = ("sequential", "parallel", "sequential-parallel")
# robosuite's format_action: which end of each finger actuator's ctrlrange closes the gripper.
GRIPPER_CLOSE_END = {"RethinkGripper": (1, 0), "PandaGripper": (0, 1)}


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
    standby_turn: float = 0.6  # rad an idle arm's base joint turns away from the others
    planner_iters: int = 1500
    arm_speed: float = 1.0  # rad/s along planned joint paths
    approach_seconds: float = 1.0
    close_seconds: float = 0.6
    lift_height: float = 0.04
    move_speed: float = 0.10  # m/s of the root part along the move path
    rot_speed: float = 1.0  # rad/s, joints and root rotation
    hold_seconds: float = 0.6
    max_sim_seconds: float = 40.0
    slip_tolerance: float = 0.02  # m of drift between a gripper and its part
    record_every: int = 0  # control periods between trajectory samples (0: no trajectory)
    corrections: int = 2  # corrective OCAO moves from the measured state when the goal is missed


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


class EpisodeFailure(Exception):
    def __init__(self, cause: str, detail: str):
        super().__init__(f"{cause}: {detail}")
        self.cause, self.detail = cause, detail


def grasp_groups(order: str, n_parts: int) -> list[list[int]]:
    """Groups of *part* indices grasped together, in order (part 0 is the root)."""
    if order == "sequential":
        return [[k] for k in range(n_parts)]
    if order == "parallel":
        return [list(range(n_parts))]
    if order == "sequential-parallel":
        return [[0], list(range(1, n_parts))]
    raise ValueError(f"unknown grasp order {order!r}; one of {', '.join(ORDERS)}")


def control_arms(scene: Scene) -> list[Arm]:
    """The controller's view of each scene arm (index arrays, gripper ends, geoms)."""
    m = scene.model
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
        out.append(Arm(
            name=f"arm{a.index}", qpos=np.asarray(a.qpos_adr), dof=np.asarray(a.dof_adr),
            actuators=np.asarray(a.actuator_ids), joint_range=m.jnt_range[a.joint_ids].copy(),
            site=a.eef_site_id, gripper_actuators=np.asarray(a.gripper_actuator_ids), gripper_open=opened,
            gripper_closed=closed,
            finger_geoms=(np.asarray(a.finger_geom_ids["left"]), np.asarray(a.finger_geom_ids["right"])),
            geoms=geoms, home=np.asarray(a.init_qpos), closing_axis=np.array([1.0, 0, 0]),
            approach_axis=np.array([0, 0, 1.0])))
    return out


def _descends(m: mujoco.MjModel, b: int, root: int) -> bool:
    while b > 0:
        if b == root:
            return True
        b = m.body_parentid[b]
    return False


class _Episode:
    """The state of one running episode; methods are its phases."""

    def __init__(self, scene: Scene, cfg: EpisodeConfig):
        self.scene, self.cfg, self.m = scene, cfg, scene.model
        self.d = scene.reset()
        self.scratch = mujoco.MjData(self.m)
        self.M_full = np.zeros((self.m.nv, self.m.nv))
        # A copy of the model for planning, with a margin on every arm geom so that near misses
        # between arms are reported as contacts (see _hit).
        self.plan_model = copy.copy(self.m)
        self.arms = control_arms(scene)
        self.osc = [OperationalSpaceController(self.m, a, OSCGains()) for a in self.arms]
        self.rng = np.random.default_rng([cfg.seed, 0x5EED])
        self.steps = 0
        self.periods = 0
        self.trajectory: list = []
        self.plan_seconds = 0.0
        self.held: dict[int, int] = {}  # arm -> part it holds
        self.targets = [site_pose(self.d, a.site) for a in self.arms]
        self.posture = [a.home.copy() for a in self.arms]
        # Transit along a planned joint path tracks the joints (the path is what was checked for
        # collisions); approach, grasp and object motion use OSC. None: OSC.
        self.joint_target: list[np.ndarray | None] = [None] * len(self.arms)
        self.grip = [a.gripper_open.copy() for a in self.arms]
        self.part_geoms = [np.flatnonzero(scene.geom_part == p) for p in range(len(scene.part_names))]
        self.arm_of_geom = np.full(self.m.ngeom, -1)
        for k, a in enumerate(self.arms):
            self.arm_of_geom[a.geoms] = k
        arm_geoms = np.concatenate([a.geoms for a in self.arms])
        self.plan_model.geom_margin[arm_geoms] = max(cfg.arm_clearance, 0.0)
        self.plan_data = mujoco.MjData(self.plan_model)
        # The finger pads (robosuite names them *pad*) are what should meet the contact points.
        pads = [[g for g in np.concatenate(a.finger_geoms) if "pad" in self.m.geom(g).name]
                or list(np.concatenate(a.finger_geoms)) for a in self.arms]
        self.pad_offset = [float(-np.mean([(self.d.site_xmat[a.site].reshape(3, 3).T @
                                            (self.d.geom_xpos[g] - self.d.site_xpos[a.site]))[2]
                                           for g in p])) for a, p in zip(self.arms, pads)]
        self.grasp_rel: dict[int, np.ndarray] = {}  # arm -> site pose in its part's frame at grasp time
        self.tip_reach = [self._tip_reach(a) for a in self.arms]
        self.opening = [self._opening_range(k) for k in range(len(self.arms))]

    def _tip_reach(self, a: Arm) -> float:
        """How far the finger geoms reach beyond the grip site along the approach axis (m)."""
        R, p = self.d.site_xmat[a.site].reshape(3, 3), self.d.site_xpos[a.site]
        reach = 0.0
        for g in np.concatenate(a.finger_geoms):
            c, h = self.m.geom_aabb[g, :3], self.m.geom_aabb[g, 3:]
            corners = c + h * np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)])
            world = corners @ self.d.geom_xmat[g].reshape(3, 3).T + self.d.geom_xpos[g]
            reach = max(reach, float(((world - p) @ R[:, 2]).max()))
        return reach

    def _opening_range(self, k: int) -> tuple[float, float]:
        """Pad separation (m) with the fingers fully closed and fully open (kinematics only)."""
        a = self.arms[k]
        seps = []
        for u in (0.0, 1.0):
            self.scratch.qpos[:] = self.d.qpos
            self._set_fingers(self.scratch, k, a.gripper_closed + u * (a.gripper_open - a.gripper_closed))
            mujoco.mj_kinematics(self.m, self.scratch)
            left = self.scratch.geom_xpos[a.finger_geoms[0]].mean(0)
            right = self.scratch.geom_xpos[a.finger_geoms[1]].mean(0)
            seps.append(float(np.linalg.norm(right - left)))
        return seps[0], seps[1]

    def _set_fingers(self, data: mujoco.MjData, k: int, ctrl: np.ndarray) -> None:
        """Finger joints where arm k's position actuators at ``ctrl`` take them (kinematics only)."""
        m = self.m
        for act, c in zip(self.arms[k].gripper_actuators, ctrl):
            j = m.actuator_trnid[act, 0]
            data.qpos[m.jnt_qposadr[j]] = np.clip(c, *m.jnt_range[j])

    def open_for(self, k: int, width: float, margin: float = 0.02) -> np.ndarray:
        """Gripper ctrl that opens arm k's fingers to ``width + margin`` (not wider than fully open)."""
        closed, opened = self.opening[k]
        u = float(np.clip((width + margin - closed) / max(opened - closed, 1e-6), 0.0, 1.0))
        a = self.arms[k]
        return a.gripper_closed + u * (a.gripper_open - a.gripper_closed)

    # --- simulation ---------------------------------------------------------------------------
    def step(self, n_control: int, watch_slip: bool = False) -> None:
        """Advance ``n_control`` control periods holding the current targets."""
        cfg = self.cfg
        for _ in range(n_control):
            mujoco.mj_fullM(self.m, self.M_full, self.d.qM)  # once per period, shared by the arms
            for k, a in enumerate(self.arms):
                if self.joint_target[k] is not None:
                    self.d.ctrl[a.actuators] = self.osc[k].joint_torques(self.d, self.joint_target[k],
                                                                         M_full=self.M_full)
                else:
                    self.d.ctrl[a.actuators] = self.osc[k].torques(self.d, self.targets[k], self.posture[k],
                                                                   M_full=self.M_full)
                self.d.ctrl[a.gripper_actuators] = self.grip[k]
            mujoco.mj_step(self.m, self.d, nstep=cfg.control_every)
            self.steps += cfg.control_every
            self.periods += 1
            if cfg.record_every and self.periods % cfg.record_every == 0:
                self.trajectory.append((float(self.d.time), self.scene.part_poses(self.d),
                                        np.stack([site_pose(self.d, a.site) for a in self.arms])))
            if self.d.time > cfg.max_sim_seconds:
                raise EpisodeFailure("timeout", f"simulated time exceeded {cfg.max_sim_seconds} s")
            if not np.isfinite(self.d.qpos).all():
                raise EpisodeFailure("timeout", "simulation diverged (non-finite state)")
        self._check_arm_collisions()
        if watch_slip:
            self._check_slip()

    def converge(self, group: list[int], pos_tol: float = 0.003, rot_tol: float = 0.03,
                 max_seconds: float = 2.0) -> None:
        """Hold the targets until every arm of ``group`` is on its target (or ``max_seconds``)."""
        for _ in range(int(max_seconds / 0.05)):
            errs = [pose_error(self.targets[k], site_pose(self.d, self.arms[k].site)) for k in group]
            if all(np.linalg.norm(e[:3]) < pos_tol and np.linalg.norm(e[3:]) < rot_tol for e in errs):
                return
            self.run_for(0.05)

    def run_for(self, seconds: float, **kw) -> None:
        self.step(max(1, int(round(seconds / (self.m.opt.timestep * self.cfg.control_every)))), **kw)

    def _check_arm_collisions(self) -> None:
        if self.d.ncon == 0:
            return
        g = self.d.contact.geom[:self.d.ncon]  # [ncon, 2], vectorised: this runs every period
        owner = self.arm_of_geom[g]
        hit = np.flatnonzero((owner[:, 0] >= 0) & (owner[:, 1] >= 0) & (owner[:, 0] != owner[:, 1]))
        if len(hit):
            (g1, g2), (a, b) = g[hit[0]], owner[hit[0]]
            raise EpisodeFailure("arms_collided", f"arm{a} touched arm{b} "
                                 f"({self.m.geom(g1).name} / {self.m.geom(g2).name})")

    def _check_slip(self) -> None:
        poses = self.scene.part_poses(self.d)
        for k, part in self.held.items():
            rel = np.linalg.inv(poses[part]) @ site_pose(self.d, self.arms[k].site)
            drift = np.linalg.norm(rel[:3, 3] - self.grasp_rel[k][:3, 3])
            if drift > self.cfg.slip_tolerance:
                raise EpisodeFailure("slipped", f"arm{k} drifted {drift * 100:.1f} cm on part "
                                     f"{self.scene.part_names[part]}")

    # --- grasping -----------------------------------------------------------------------------
    def standby(self) -> None:
        """Turn every arm's base joint ``standby_turn`` rad to the side away from the other arms, so an
        idle arm is out of the way of the others (joint tracking, then hold there with OSC)."""
        if self.cfg.standby_turn <= 0:
            return
        bases = np.array([a.base_pos for a in self.scene.arms])
        goals = []
        for k, a in enumerate(self.arms):
            others = np.delete(bases, k, axis=0).mean(axis=0)
            best = None
            for sign in (1.0, -1.0):
                q = a.home.copy()
                q[0] = np.clip(q[0] + sign * self.cfg.standby_turn, *a.joint_range[0])
                p = self._fk(k, q)[:3, 3]
                if best is None or np.linalg.norm(p[:2] - others[:2]) > best[0]:
                    best = (np.linalg.norm(p[:2] - others[:2]), q)
            goals.append(best[1])
        start = [self.d.qpos[a.qpos].copy() for a in self.arms]
        n = max(1, int(0.8 / (self.m.opt.timestep * self.cfg.control_every)))
        for i in range(1, n + 1):
            for k in range(len(self.arms)):
                self.joint_target[k] = start[k] + (goals[k] - start[k]) * (i / n)
            self.step(1)
        self.run_for(0.3)
        for k, a in enumerate(self.arms):
            self.joint_target[k] = None
            self.posture[k] = goals[k]
            self.targets[k] = site_pose(self.d, a.site)

    def _hit(self, k: int, q: np.ndarray, ignore_part: int | None) -> tuple[int, int] | None:
        """The first collision of arm k at joint values q (fingers as opened for its grasp), or None.

        Checked on the planning model, whose arm geoms carry a margin: another arm counts as hit
        within ``arm_clearance`` (paths are tracked with some error), everything else only when
        penetrated by more than 1 mm. Finger contacts with ``ignore_part`` are allowed (the grasp).
        """
        a = self.arms[k]
        sd = self.plan_data
        sd.qpos[:] = self.d.qpos
        sd.qpos[a.qpos] = q
        self._set_fingers(sd, k, self.grip[k])
        mujoco.mj_fwdPosition(self.plan_model, sd)
        fingers = set(np.concatenate(a.finger_geoms).tolist())
        allowed = set(self.part_geoms[ignore_part].tolist()) if ignore_part is not None else set()
        for c in sd.contact[:sd.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            o1, o2 = self.arm_of_geom[g1], self.arm_of_geom[g2]
            if k not in (o1, o2):
                continue
            other = g2 if o1 == k else g1
            mine = g1 if o1 == k else g2
            if mine in fingers and other in allowed:
                continue
            limit = self.cfg.arm_clearance if self.arm_of_geom[other] >= 0 and self.arm_of_geom[other] != k else -1e-3
            if c.dist < limit:
                return g1, g2
        return None

    def _blocked_by(self, k: int, q: np.ndarray, ignore_part: int | None) -> str:
        """'' when arm k at q is free, else what it hits ('grasp gripper0_x / table_collision')."""
        hit = self._hit(k, q, ignore_part)
        if hit is None:
            return ""
        return f"{'grasp' if ignore_part is not None else 'pre-grasp'} {self.m.geom(hit[0]).name} / {self.m.geom(hit[1]).name}"

    def _free_fn(self, k: int):
        return lambda q: self._hit(k, q, None) is None

    def plan_grasp(self, k: int, contact: ContactTuple, others: list[np.ndarray] = ()
                   ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
        """(joint path to the pre-grasp pose, pre-grasp site pose, grasp site pose) for arm k.

        ``others``: where the other arms grasp (world points); candidates whose hand leans away
        from them are tried first, so that one arm's grasp leaves room for the next.
        """
        t0 = time.perf_counter()
        try:
            a = self.arms[k]
            f1, f2 = contact.world(self.scene.part_poses(self.d)[contact.part])
            cands = grasp_candidates(f1, f2, self.pad_offset[k],
                                     self.scene.table_top_z + self.cfg.table_clearance + self.tip_reach[k])
            self.grip[k] = self.open_for(k, float(np.linalg.norm(f2 - f1)))
            if len(others):
                hand = [T[:3, 3] - T[:3, 2] * 0.1 for T in cands]  # a point on the hand, behind the site
                clearance = [min(np.linalg.norm(h - o) for o in others) for h in hand]
                cands = [cands[i] for i in np.argsort(clearance, kind="stable")[::-1]]
            q_now = self.d.qpos[a.qpos].copy()
            free_pre = self._free_fn(k)
            reachable = 0
            blocked: dict[str, int] = {}  # why reachable candidates were refused, for the detail
            for T in cands:
                P = pregrasp(T, self.cfg.pregrasp_distance)
                # Several IK solutions per pose (from the current configuration, then seeded random
                # starts): another elbow posture often clears the other arms.
                found = None
                for attempt in range(self.cfg.ik_solutions):
                    self.scratch.qpos[:] = self.d.qpos
                    start = q_now if attempt == 0 else self.rng.uniform(a.joint_range[:, 0], a.joint_range[:, 1])
                    q_grasp = solve_ik(self.m, self.scratch, a, T, start, self.rng,
                                       restarts=self.cfg.ik_restarts if attempt == 0 else 1)
                    if q_grasp is None:
                        continue
                    q_pre = solve_ik(self.m, self.scratch, a, P, q_grasp, self.rng, restarts=2)
                    if q_pre is None:
                        continue
                    why = self._blocked_by(k, q_grasp, contact.part) or self._blocked_by(k, q_pre, None)
                    if not why:
                        found = (q_grasp, q_pre)
                        break
                    blocked[why] = blocked.get(why, 0) + 1
                if found is None:
                    reachable += bool(blocked)
                    continue
                reachable += 1
                q_grasp, q_pre = found
                path = rrt_connect(q_now, q_pre, free_pre, a.joint_range[:, 0], a.joint_range[:, 1], self.rng,
                                   max_iters=self.cfg.planner_iters)
                if path is not None:
                    return shortcut(path, free_pre, self.rng), P, T
                blocked["no path found"] = blocked.get("no path found", 0) + 1
            if reachable == 0:
                raise EpisodeFailure("ik_failed", f"arm{k}: no grasp pose of {len(cands)} candidates on part "
                                     f"{self.scene.part_names[contact.part]} is reachable")
            why = ", ".join(f"{n}x {w}" for w, n in sorted(blocked.items()))
            raise EpisodeFailure("no_path", f"arm{k}: {reachable} reachable grasp poses on part "
                                 f"{self.scene.part_names[contact.part]}, none usable ({why})")
        finally:
            self.plan_seconds += time.perf_counter() - t0

    def execute_grasps(self, group: list[int], contacts: list[ContactTuple]) -> None:
        poses = self.scene.part_poses(self.d)
        mids = [np.mean(c.world(poses[c.part]), axis=0) for c in contacts]
        dt = self.m.opt.timestep * self.cfg.control_every
        plans = {}
        # 1) one arm after the other (each planned around the others' actual configuration), follow
        #    the joint path to the pre-grasp pose
        for k in group:
            plans[k] = self.plan_grasp(k, contacts[k], [m for j, m in enumerate(mids) if j != k])
            times, qs = _timed_path(plans[k][0], self.cfg.arm_speed)
            for i in range(int(np.ceil(times[-1] / dt)) + 1):
                self.joint_target[k] = _interp_path(times, qs, i * dt)
                self.step(1)
            self.run_for(0.3)
            self.joint_target[k] = None
            self.posture[k] = qs[-1]
            self.targets[k] = plans[k][1]
            self.converge([k])
        # 2) the group approaches and closes together
        n = max(1, int(self.cfg.approach_seconds / dt))
        for i in range(1, n + 1):
            for k, (_, P, T) in plans.items():
                self.targets[k] = interpolate_pose(P, T, i / n)
            self.step(1)
        self.converge(group)
        for k in group:
            self.grip[k] = self.arms[k].gripper_closed.copy()
        self.run_for(self.cfg.close_seconds)
        poses = self.scene.part_poses(self.d)
        for k in group:
            part = contacts[k].part
            touching = self._finger_contacts(k)
            ok = [bool(t) and t <= set(self.part_geoms[part].tolist()) for t in touching]
            if not all(ok):
                names = [sorted(self.m.geom(g).name for g in t) or ["nothing"] for t in touching]
                raise EpisodeFailure("grasp_missed", f"arm{k} on part {self.scene.part_names[part]}: finger 1 "
                                     f"touches {names[0]}, finger 2 touches {names[1]}")
            self.held[k] = part
            self.targets[k] = site_pose(self.d, self.arms[k].site)  # hold where the grasp settled
            self.grasp_rel[k] = np.linalg.inv(poses[part]) @ self.targets[k]

    def _finger_contacts(self, k: int) -> list[set[int]]:
        a = self.arms[k]
        sides = [set(a.finger_geoms[0].tolist()), set(a.finger_geoms[1].tolist())]
        touching: list[set[int]] = [set(), set()]
        for c in self.d.contact[:self.d.ncon]:
            for s in range(2):
                if c.geom1 in sides[s]:
                    touching[s].add(int(c.geom2))
                elif c.geom2 in sides[s]:
                    touching[s].add(int(c.geom1))
        return touching

    def _fk(self, k: int, q: np.ndarray) -> np.ndarray:
        self.scratch.qpos[:] = self.d.qpos
        self.scratch.qpos[self.arms[k].qpos] = q
        mujoco.mj_kinematics(self.m, self.scratch)
        return site_pose(self.scratch, self.arms[k].site)

    # --- moving with OCAO ---------------------------------------------------------------------
    def move_to_goal(self, lift_height: float | None = None) -> None:
        """Drive every grasped part to the goal: root pose if the root is held, and each joint whose
        parent and child parts are both held; grippers follow OCAO's targets, computed from the
        measured part poses and joint axes at the start of the move."""
        scene, m, d = self.scene, self.m, self.d
        info = scene.asset
        names = list(scene.part_names)
        held_parts = set(self.held.values())
        root = 0
        poses = scene.part_poses(d)
        goal = scene.goal
        parent = {p["name"]: p["parent"] for p in info["parts"]}
        axes, deltas = [], []
        q_now = scene.object_joints(d)
        for k, j in enumerate(info["joints"]):
            child, par = names.index(j["part"]), names.index(parent[j["part"]])
            if child in held_parts and par in held_parts:
                jid = m.joint(j["mjcf"]).id
                axes.append(JointAxis(parent[j["part"]], j["part"], j["type"], d.xanchor[jid].copy(),
                                      d.xaxis[jid].copy()))
                deltas.append(float(goal.joints[k] - q_now[k]))
        root_now = poses[root]
        root_goal = goal.part_poses[root] if root in held_parts else root_now
        grip_now = {k: site_pose(d, self.arms[k].site) for k in self.held}
        for k, part in self.held.items():  # slip is measured within each move, from where it starts
            self.grasp_rel[k] = np.linalg.inv(poses[part]) @ grip_now[k]
        # The path of the root: lift, translate+rotate, lower; joints move during the middle leg.
        lift = np.eye(4)
        lift[2, 3] = (self.cfg.lift_height if lift_height is None else lift_height) if root in held_parts else 0.0
        waypoints = [root_now, lift @ root_now, lift @ root_goal, root_goal]
        legs = [(waypoints[i], waypoints[i + 1]) for i in range(3)]
        # The goal must be reachable with the grasps held: IK for every gripper's final target.
        G_final = part_transforms(names[root], root_now, root_goal, axes, deltas)
        for k, part in self.held.items():
            final = G_final.get(names[part], G_final[names[root]]) @ grip_now[k]
            self.scratch.qpos[:] = d.qpos
            if solve_ik(m, self.scratch, self.arms[k], final, d.qpos[self.arms[k].qpos].copy(), self.rng,
                        restarts=self.cfg.ik_restarts, pos_tol=5e-3, rot_tol=5e-2) is None:
                raise EpisodeFailure("ik_failed", f"arm{k}: the goal of part {names[part]} is out of reach "
                                     "with its grasp")
        dt = m.opt.timestep * self.cfg.control_every
        for leg, (A, B) in enumerate(legs):
            dist = np.linalg.norm(B[:3, 3] - A[:3, 3])
            ang = Rotation.from_matrix(B[:3, :3] @ A[:3, :3].T).magnitude()
            joint_span = max((abs(x) for x in deltas), default=0.0) if leg == 1 else 0.0
            seconds = max(dist / self.cfg.move_speed, max(ang, joint_span) / self.cfg.rot_speed, 0.2)
            n = int(np.ceil(seconds / dt))
            for i in range(1, n + 1):
                s = i / n
                root_t = interpolate_pose(A, B, s)
                frac = (s if leg == 1 else 0.0) + (1.0 if leg == 2 else 0.0)
                G = part_transforms(names[root], root_now, root_t, axes, [frac * x for x in deltas])
                for k, part in self.held.items():
                    Gp = G.get(names[part], G[names[root]])
                    self.targets[k] = Gp @ grip_now[k]
                self.step(1, watch_slip=True)
        self.run_for(self.cfg.hold_seconds, watch_slip=True)

    # --- outcome ------------------------------------------------------------------------------
    def errors(self) -> tuple[np.ndarray, np.ndarray]:
        poses = self.scene.part_poses(self.d)
        goal = self.scene.goal
        pe = np.array([[np.linalg.norm(p[:3, 3] - g[:3, 3]),
                        Rotation.from_matrix(p[:3, :3] @ g[:3, :3].T).magnitude()]
                       for p, g in zip(poses, goal.part_poses)])
        je = np.abs(self.scene.object_joints(self.d) - goal.joints)
        return pe, je

    def within_tolerance(self, pe: np.ndarray, je: np.ndarray) -> bool:
        cfg = self.cfg
        jtol = np.array([cfg.pos_tol if j["type"] == "slide" else np.radians(cfg.joint_tol_deg)
                         for j in self.scene.asset["joints"]])
        return bool((pe[:, 0] <= cfg.pos_tol).all() and (pe[:, 1] <= np.radians(cfg.rot_tol_deg)).all()
                    and (je <= jtol).all())


def _timed_path(path: list[np.ndarray], speed: float) -> tuple[np.ndarray, np.ndarray]:
    qs = np.asarray(path)
    seg = np.abs(np.diff(qs, axis=0)).max(axis=1) / speed if len(qs) > 1 else np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.maximum(seg, 1e-3))]), qs


def _interp_path(times: np.ndarray, qs: np.ndarray, t: float) -> np.ndarray:
    if t >= times[-1]:
        return qs[-1]
    i = int(np.searchsorted(times, t, side="right")) - 1
    s = (t - times[i]) / (times[i + 1] - times[i])
    return (1 - s) * qs[i] + s * qs[i + 1]


def run_episode(scene: Scene, contacts: list[ContactTuple], cfg: EpisodeConfig) -> Outcome:
    """Run one manipulation episode; ``contacts[k]`` is arm k's grasp. Never raises for a failed
    manipulation: the failure and its cause are in the returned :class:`Outcome`."""
    if len(contacts) != len(scene.arms):
        raise ValueError(f"{len(contacts)} contact tuples for {len(scene.arms)} arms")
    parts = sorted(c.part for c in contacts)
    if parts != list(range(len(scene.part_names))):
        raise ValueError(f"contact tuples must cover each part once, got parts {parts}")
    arm_of_part = {c.part: k for k, c in enumerate(contacts)}
    groups = [[arm_of_part[p] for p in g] for g in grasp_groups(cfg.order, len(scene.part_names))]
    t0 = time.perf_counter()
    ep = _Episode(scene, cfg)
    cause, detail = "success", ""
    try:
        ep.standby()
        ep.run_for(cfg.settle_seconds)
        for group in groups:
            ep.execute_grasps(group, contacts)
            ep.move_to_goal()
        for _ in range(cfg.corrections):
            # Closed loop on the object: OCAO again from the measured state, without the lift, while
            # the result is outside the tolerance (the grasps give a little under load).
            pe, je = ep.errors()
            if ep.within_tolerance(pe, je):
                break
            ep.move_to_goal(lift_height=0.0)
        pe, je = ep.errors()
        if not ep.within_tolerance(pe, je):
            cause = "goal_not_reached"
            detail = (f"max part error {pe[:, 0].max() * 100:.1f} cm / {np.degrees(pe[:, 1].max()):.1f} deg, "
                      f"max joint error {np.degrees(je.max()) if len(je) else 0:.1f} deg")
    except EpisodeFailure as f:
        cause, detail = f.cause, f.detail
    pe, je = ep.errors()
    return Outcome(
        success=cause == "success", cause=cause, detail=detail, part_errors=pe, joint_errors=je,
        final_part_poses=scene.part_poses(ep.d), final_joints=scene.object_joints(ep.d), sim_steps=ep.steps,
        sim_seconds=float(ep.d.time), plan_seconds=ep.plan_seconds, wall_seconds=time.perf_counter() - t0,
        tolerances={"pos_m": cfg.pos_tol, "rot_deg": cfg.rot_tol_deg, "joint_deg": cfg.joint_tol_deg},
        trajectory=ep.trajectory)


def assign_arms(scene: Scene, part_contacts: list[ContactTuple]) -> list[ContactTuple]:
    """Contact tuples in arm order: arms take parts so that the total distance from arm base to grasp
    point (at the initial state) is smallest — the parts of pliers overlap at the pivot, their
    handles do not. ``part_contacts`` has one tuple per part."""
    from itertools import permutations

    n = len(scene.arms)
    if len(part_contacts) != n:
        raise ValueError(f"{len(part_contacts)} contact tuples for {n} arms: one arm per part")
    poses = scene.initial.part_poses
    mids = np.array([np.mean(c.world(poses[c.part]), axis=0) for c in part_contacts])
    bases = np.array([a.base_pos for a in scene.arms])
    best = min(permutations(range(n)), key=lambda perm: sum(np.linalg.norm(bases[k, :2] - mids[perm[k], :2])
                                                            for k in range(n)))
    return [part_contacts[best[k]] for k in range(n)]


def demo_contacts(scene: Scene, demo_choice: int = 0) -> list[ContactTuple]:
    """One seed-demo contact tuple per arm (part frame); ``demo_choice`` picks among each part's
    demos (cyclically); arms are assigned by :func:`assign_arms`."""
    info = scene.asset
    chosen = []
    for part, name in enumerate(scene.part_names):
        demos = [dm for dm in info["seed_demos"] if dm["part"] == name]
        if not demos:
            raise ValueError(f"asset {info['name']} has no seed demo on part {name}")
        dm = demos[demo_choice % len(demos)]
        chosen.append(ContactTuple(part, np.array(dm["finger1"]), np.array(dm["finger2"]), dm["index1"], dm["index2"]))
    return assign_arms(scene, chosen)
