"""Grasp planning for a group of arms, with the other hands and their planned motion in view.

Paper 3.3: contact tuple -> grasp poses around the closing axis (``grasp``) -> IK -> collision-free
joint path (RRT-Connect) to the pre-grasp pose. Per arm, each grasp pose with its IK solutions
that are free of the table, the object and the arms where they stand is an *option*. Options of
different arms must also be *compatible*: clear of each other on the way in (pre-grasp, half way,
grasp — the group approaches together) and on OCAO's move, which takes every hand with its part to
the goal (the goal's part pose times the grasp in the part's frame), along the joint paths the
arms will follow there (``move_path``). The group's options are chosen
jointly (best total score among compatible ones), looking ahead to the arms that grasp later
(sequential order): a first grasp that leaves the next arm no compatible option is taken only
when nothing else is. Everything is planned before anything moves.

The object is where the episode's perception puts it (``EpisodeSim.seen``: the poses a group plans
on, and the object in the collision checks); the arms are where they are measured.

Collision checks run on the episode's planning model, whose arm geoms carry a margin of
``arm_clearance``: another arm counts as hit within it, the object and the table within
``object_clearance`` on the way in, and only when penetrated by more than 1 mm once the fingers
close in on the part.
"""

from __future__ import annotations

import dataclasses
import math
import time

import mujoco
import numpy as np

from vmao_data.control.arms import finger_points, hand_geoms, open_for
from vmao_data.control.config import EpisodeFailure
from vmao_data.control.grasp import ContactTuple, grasp_candidates, pregrasp, rank_candidates
from vmao_data.control.kinematics import LIMIT_ZONE, ik_path, solve_ik
from vmao_data.control.linalg import interpolate_pose, inv_pose, matmul, norm, pose
from vmao_data.control.moving import intermediate_lift, move_postures, move_transforms, path_points
from vmao_data.control.planning import rrt_connect, shortcut
from vmao_data.control.sim import EpisodeSim

SHOULDER_HEIGHT = 0.3  # m above the arm base: where the arm "reaches from" when ranking approaches
SOLUTIONS_PER_POSE = 2  # distinct IK solutions kept per grasp pose (another elbow may clear an arm)
MAX_PATH_TRIES = 4  # options given up for want of a path before the group fails
# An option whose grasp or goal posture has a joint within LIMIT_ZONE (rad) of its limit loses up to
# LIMIT_PENALTY of score: OCAO's move from there runs the joint into its stop (Sawyer's forearm
# roll j4 at 2.98 rad), the arm saturates and the part twists out of the fingers.
LIMIT_PENALTY = 1.0
# An option whose hand cannot be followed from its grasp to its goal pose by a continuous joint path
# (``kinematics.ik_path`` on a straight hand path, PATH_CHECK_POINTS waypoints, residual above
# PATH_RESIDUAL m: the arm would have to leave its joint limits or change branch on the way) loses
# PATH_PENALTY: OCAO's move would stall against a stop.
PATH_PENALTY = 2.0
PATH_CHECK_POINTS = 8
PATH_RESIDUAL = 0.01
# A group of several arms with no compatible choice among the grasp poses of the approach grid
# (``grasp.APPROACH_STEP``) tries again with the approaches turned this much (rad) about the
# closing axis added; 0: no second try.
REFINE_OFFSET = math.pi / 12
# Two arms' joint paths on the OCAO move (``GraspPlanner.move_path``) are checked against each other
# wherever either arm has moved this much (rad, any joint) since the last check, and at the goal
# (the resolution of ``planning.segment_free``'s checks of the transit paths).
MOVE_RESOLUTION = 0.05


@dataclasses.dataclass(eq=False)  # options are compared by identity (they hold arrays)
class GraspOption:
    """One way for an arm to take its grasp: a grasp pose and an IK solution, statically free."""

    arm: int
    part: int
    score: float  # from the approach ranking (higher is better)
    T: np.ndarray  # [4, 4] grasp site pose (world, now)
    q_pre: np.ndarray  # [7]
    q_grasp: np.ndarray  # [7]
    q_final: np.ndarray | None  # [7] IK at the goal (the part at its goal pose), None if unreachable
    grip: np.ndarray  # [G] gripper ctrl for the approach
    held: bool = False  # an arm that holds its part already (no approach to check; its move starts where it is)
    move: np.ndarray | None = None  # [M, 7] its joint path on the OCAO move, once computed (``move_path``)


@dataclasses.dataclass
class GraspPlan:
    arm: int
    part: int
    path: list[np.ndarray]  # joint path [7] from the current configuration to q_pre
    q_pre: np.ndarray  # [7]
    q_grasp: np.ndarray  # [7]
    pre_in_part: np.ndarray  # [4, 4] pre-grasp site pose in the part's frame
    grasp_in_part: np.ndarray  # [4, 4] grasp site pose in the part's frame
    grip: np.ndarray  # [G] gripper ctrl for the approach (opened to the contact width + margin)
    q_final: np.ndarray | None = None  # [7] IK with the part at its goal: the arm's posture there
    q_lift: np.ndarray | None = None  # [7] IK with the part lifted before the next group grasps


class GraspPlanner:
    def __init__(self, sim: EpisodeSim, base_qpos: np.ndarray | None = None):
        """``base_qpos``: plan in this (predicted) configuration of the scene instead of the current
        one — the object lifted, for a look ahead at the next group's grasps."""
        self.sim = sim
        self.m, self.pm, self.pd = sim.m, sim.plan_model, sim.plan_data
        self.predicted = base_qpos is not None
        # the object as perceived (the arms as measured); oracle: ``sim.d.qpos`` itself
        self.base = sim.believed_qpos() if base_qpos is None else np.asarray(base_qpos, float).copy()
        self.kd = mujoco.MjData(sim.m)  # kinematics of the base configuration
        self.kd.qpos[:] = self.base
        mujoco.mj_kinematics(sim.m, self.kd)
        self.hand_geoms = [hand_geoms(sim.m, a) for a in sim.arms]
        self._failed = False
        self._motions: list[dict[str, np.ndarray]] | None = None  # the OCAO move's part motions (``move_path``)

    # --- collision checks ---------------------------------------------------------------------
    def _place(self, arms_at: dict[int, np.ndarray], grips: dict[int, np.ndarray]) -> None:
        sim, pd = self.sim, self.pd
        pd.qpos[:] = self.base
        for j, q in arms_at.items():
            pd.qpos[sim.arms[j].qpos] = q
        for j, g in grips.items():
            sim.set_plan_fingers(pd, j, g)
        mujoco.mj_kinematics(self.pm, pd)
        try:
            mujoco.mj_collision(self.pm, pd)
            self._failed = False
        except mujoco.FatalError:  # MuJoCo gives up on a mesh pair (too many contacts): count it as hit
            self._failed = True

    def _contacts(self) -> tuple[np.ndarray, np.ndarray]:
        n = self.pd.ncon
        return self.pd.contact.geom[:n], self.pd.contact.dist[:n]

    def hit(self, k: int, q: np.ndarray, grip: np.ndarray, grasp_part: int | None,
            others: dict[int, np.ndarray] = {}, closing_in: bool = False) -> tuple[int, int] | None:
        """The first collision of arm k at q (fingers opened as ``grip``) with anything, the other
        arms where they are now or at ``others``; finger contacts with ``grasp_part`` are allowed.
        ``closing_in``: on the approach, where only penetration counts (no clearance from the part)."""
        sim = self.sim
        self._place({**others, k: q}, {k: grip})
        if self._failed:
            return (-1, -1)
        g, dist = self._contacts()
        if len(g) == 0:
            return None
        owner = sim.arm_of_geom[g]
        mine = owner == k
        other = np.where(mine[:, 0], g[:, 1], g[:, 0])
        other_owner = sim.arm_of_geom[other]
        # Another arm: arm_clearance. Anything else: object_clearance on the way (transit, pre-grasp:
        # tracking a path is not exact, and a brushed laptop slides off the table); only penetration
        # once the fingers close in on the part.
        near = sim.cfg.object_clearance if grasp_part is None and not closing_in else -1e-3
        limit = np.where(other_owner == k, -1e-3,  # the arm itself (links that rest close together)
                         np.where(other_owner >= 0, sim.cfg.arm_clearance, near))
        bad = (mine[:, 0] | mine[:, 1]) & (dist < limit)
        if grasp_part is not None:
            finger = np.isin(np.where(mine[:, 0], g[:, 0], g[:, 1]), np.concatenate(sim.arms[k].finger_geoms))
            bad &= ~(finger & (sim.scene.geom_part[other] == grasp_part))
        i = np.flatnonzero(bad)
        return None if len(i) == 0 else (int(g[i[0], 0]), int(g[i[0], 1]))

    def _pair_hit(self, a: int, qa: np.ndarray, ga: np.ndarray, b: int, qb: np.ndarray, gb: np.ndarray,
                  hands_only: bool = False, holding: bool = False) -> bool:
        """Whether arm a at qa and arm b at qb come within ``arm_clearance`` of each other;
        ``holding``: both hands on their parts (at the grasp, on the move to the goal), where the
        hands themselves need only ``hand_clearance`` between them."""
        self._place({a: qa, b: qb}, {a: ga, b: gb})
        if self._failed:
            return True
        g, dist = self._contacts()
        if len(g) == 0:
            return False
        owner = self.sim.arm_of_geom[g]
        pair = ((owner[:, 0] == a) & (owner[:, 1] == b)) | ((owner[:, 0] == b) & (owner[:, 1] == a))
        if hands_only:
            hands = np.concatenate([self.hand_geoms[a], self.hand_geoms[b]])
            pair &= np.isin(g[:, 0], hands) & np.isin(g[:, 1], hands)
        cfg = self.sim.cfg
        limit = np.full(len(g), cfg.arm_clearance)
        if holding:
            hands = np.concatenate([self.hand_geoms[a], self.hand_geoms[b]])
            limit[np.isin(g[:, 0], hands) & np.isin(g[:, 1], hands)] = min(cfg.hand_clearance, cfg.arm_clearance)
        return bool((pair & (dist < limit)).any())

    def compatible(self, x: GraspOption, y: GraspOption) -> bool:
        """Two options of different arms clear each other approaching together (unless one arm holds
        its part already: where it is now, the static checks saw) and on the move to the goal."""
        if not (x.held or y.held):
            for s in (0.0, 0.5, 1.0):
                qx = (1 - s) * x.q_pre + s * x.q_grasp
                qy = (1 - s) * y.q_pre + s * y.q_grasp
                if self._pair_hit(x.arm, qx, x.grip, y.arm, qy, y.grip, holding=s == 1.0):
                    return False
        if x.q_final is not None and y.q_final is not None:
            # The move, on the joint paths the arms will track (``move_path``) at matching times, not
            # on the straight joint line from grasp to goal posture: ik_path resolves each arm's
            # redundancy along its hand's OCAO path and the OSC holds the arm on it (pliers_b,
            # paper-small, sequential run 26: an arm 0.38 rad off the line, the pair 6 mm apart on
            # the path where the line kept 2 cm; the planner's path is the executed one within 0.03 rad).
            px, py = self.move_path(x), self.move_path(y)
            at, last = [len(px) - 1], 0  # the goal first: where most pairs that meet do
            for i in range(1, len(px) - 1):
                if max(np.abs(px[i] - px[last]).max(), np.abs(py[i] - py[last]).max()) >= MOVE_RESOLUTION:
                    at.append(i)
                    last = i
            for i in at:
                if self._pair_hit(x.arm, px[i], x.grip, y.arm, py[i], y.grip, holding=True):
                    return False
        return True

    def move_path(self, o: GraspOption) -> np.ndarray:
        """[M, 7] the joint path arm ``o.arm`` will follow on the OCAO move that takes every part to
        its goal, at the move's ``moving.path_points``: what ``moving.follow_targets`` solves and
        holds the arm on (``kinematics.ik_path`` on the hand's OCAO targets, from the grasp towards
        the postures from ``q_grasp`` to ``q_final``), on the move's timeline (``moving.move_transforms``)
        from the object as planned on, so two arms' paths match index by index. An arm holding its
        part already starts from where it is and its commanded target (``sim.targets``)."""
        sim = self.sim
        if o.move is None:
            if self._motions is None:
                lift = 0.0 if self.predicted or not sim.part_on_table(0) else sim.cfg.lift_height
                self._motions = move_transforms(sim, self.kd, set(range(len(sim.scene.part_names))), lift)[0]
            n = len(self._motions)
            at = path_points(n)
            hand = sim.targets[o.arm] if o.held else o.T
            names = sim.scene.part_names
            targets = np.stack([matmul(self._motions[i].get(names[o.part], self._motions[i][names[0]]), hand)
                                for i in at])
            sim.scratch.qpos[:] = self.base
            o.move = ik_path(sim.m, sim.scratch, sim.arms[o.arm], targets, o.q_grasp,
                             move_postures(o.q_grasp, o.q_final, n)[at])[0]
        return o.move

    # --- options ------------------------------------------------------------------------------
    def options(self, k: int, contact: ContactTuple, blocked: dict[str, int],
                offset: float = 0.0) -> tuple[list[GraspOption], int]:
        """(statically free options of arm k for ``contact``, best first; number of grasp poses with
        an IK solution). ``blocked`` counts why the others were refused (for the failure detail).
        ``offset``: turn the approach directions by this much about the closing axis (the
        in-between approaches of :meth:`refined`)."""
        sim, cfg = self.sim, self.sim.cfg
        a = sim.arms[k]
        part_pose = self.part_pose(contact.part)
        goal_pose = sim.scene.goal.part_poses[contact.part]
        f1, f2 = contact.world(part_pose)
        on_table = False if self.predicted else sim.part_on_table(contact.part)
        now = contact.world(sim.perceived_part_poses()[contact.part])  # the part's centre, from its contacts
        inward = sim.hull_vertices([contact.part]).mean(axis=0) - (now[0] + now[1]) / 2
        grip = open_for(a, norm(f2 - f1), cfg.open_margin)
        tips = finger_points(sim.m, self.kd, a, grip) if on_table else None
        cands = grasp_candidates(f1, f2, a.pad_offset, sim.scene.table_top_z if on_table else None, tips,
                                 cfg.table_clearance, inward, offset)
        shoulder = a.base_pos + np.array([0.0, 0.0, SHOULDER_HEIGHT])
        scored = rank_candidates(cands, shoulder, on_table)
        q_now = self.base[a.qpos].copy()
        out, reachable = [], 0
        for score, T in scored:
            P = pregrasp(T, cfg.pregrasp_distance)
            final = matmul(goal_pose, matmul(inv_pose(part_pose), T))  # the hand at the goal (OCAO)
            found, any_ik = [], False
            for attempt in range(cfg.ik_solutions):
                q_grasp = self._ik(k, T, self._ik_start(k, attempt, q_now), cfg.ik_restarts if attempt == 0 else 1)
                if q_grasp is None or any(norm(q_grasp - o.q_grasp) < 0.3 for o in found):
                    continue
                q_pre = self._ik(k, P, q_grasp, 2)
                if q_pre is None:
                    continue
                any_ik = True
                why = self._static_blocked(k, q_pre, q_grasp, grip, contact.part)
                if why:
                    blocked[why] = blocked.get(why, 0) + 1
                    continue
                q_final = self._ik(k, final, q_grasp, 2, pos_tol=5e-3, rot_tol=5e-2)
                if q_final is None:  # OCAO would take the hand where the arm cannot follow
                    blocked["goal out of reach with this grasp"] = blocked.get("goal out of reach with this grasp", 0) + 1
                    continue
                found.append(GraspOption(k, contact.part, score - self._move_penalty(k, T, final, q_grasp, q_final),
                                         T, q_pre, q_grasp, q_final, grip))
                if len(found) >= SOLUTIONS_PER_POSE:
                    break
            reachable += any_ik
            out += found
        return out, reachable

    def refined(self, group: list[int], contacts: list[ContactTuple], opts: dict[int, list[GraspOption]],
                blocked: dict[int, dict[str, int]] | None = None) -> dict[int, list[GraspOption]]:
        """``opts`` with the approaches half way between the grid's (``REFINE_OFFSET``) added, for a
        group of several arms that found no compatible choice on the grid: two hands on neighbouring
        plier handles clear each other only at some tilts about their closing axes."""
        out = {}
        for k in group:
            extra = self.options(k, contacts[k], {} if blocked is None else blocked[k], REFINE_OFFSET)[0]
            out[k] = sorted(opts[k] + extra, key=lambda o: -o.score)
        return out

    def _move_penalty(self, k: int, T: np.ndarray, final: np.ndarray, q_grasp: np.ndarray,
                      q_final: np.ndarray) -> float:
        """Score lost by an option for its move to the goal: joints near their limits along a joint
        path that follows the hand from ``T`` to ``final`` (``LIMIT_PENALTY``), and ``PATH_PENALTY``
        when no such path keeps up with the hand."""
        sim, a = self.sim, self.sim.arms[k]
        s = np.linspace(0.0, 1.0, PATH_CHECK_POINTS + 1)[1:]
        hand = np.stack([interpolate_pose(T, final, x) for x in s])
        sim.scratch.qpos[:] = self.base
        qs, residual = ik_path(sim.m, sim.scratch, a, hand, q_grasp, q_grasp + s[:, None] * (q_final - q_grasp))
        return limit_penalty(a, q_grasp, *qs) + (PATH_PENALTY if residual.max() > PATH_RESIDUAL else 0.0)

    def part_pose(self, part: int) -> np.ndarray:
        """[4, 4] the part's pose in the base configuration."""
        b = self.sim.scene.part_body_ids[part]
        return pose(self.kd.xpos[b], self.kd.xquat[b])

    def _ik(self, k: int, T: np.ndarray, start: np.ndarray, restarts: int, **kw) -> np.ndarray | None:
        sim = self.sim
        sim.scratch.qpos[:] = self.base
        return solve_ik(sim.m, sim.scratch, sim.arms[k], T, start, sim.rng, restarts=restarts, **kw)

    def _ik_start(self, k: int, attempt: int, q_now: np.ndarray) -> np.ndarray:
        """IK starts: the current configuration, then robosuite's neutral pose, then seeded
        perturbations of it (elbow-up postures, unlike uniform draws over the joint ranges)."""
        a = self.sim.arms[k]
        if attempt == 0:
            return q_now
        if attempt == 1:
            return a.home.copy()
        return np.clip(a.home + self.sim.rng.normal(0.0, 0.6, size=len(a.home)), a.joint_range[:, 0],
                       a.joint_range[:, 1])

    def _static_blocked(self, k: int, q_pre: np.ndarray, q_grasp: np.ndarray, grip: np.ndarray, part: int) -> str:
        """'' when arm k's pre-grasp, approach and grasp are free of everything as it stands now."""
        for s, stage in ((0.0, "pre-grasp"), (0.5, "approach"), (1.0, "grasp")):
            # Only at the grasp may the fingers touch the part: on the way in they would push it.
            h = self.hit(k, (1 - s) * q_pre + s * q_grasp, grip, part if s == 1.0 else None, closing_in=s > 0)
            if h:
                if h[0] < 0:
                    return f"{stage} mesh contacts MuJoCo could not resolve"
                return f"{stage} {self.m.geom(h[0]).name} / {self.m.geom(h[1]).name}"
        return ""

    # --- the group ----------------------------------------------------------------------------
    def plan_group(self, group: list[int], contacts: list[ContactTuple], upcoming: list[int]) -> dict[int, GraspPlan]:
        """Plans for every arm of ``group``; ``upcoming``: arms that grasp in later groups."""
        t0 = time.perf_counter()
        try:
            return self._plan_group(group, contacts, upcoming)
        finally:
            self.sim.plan_seconds += time.perf_counter() - t0

    def _plan_group(self, group, contacts, upcoming) -> dict[int, GraspPlan]:
        sim = self.sim
        names = sim.scene.part_names
        blocked: dict[int, dict[str, int]] = {}
        opts: dict[int, list[GraspOption]] = {}
        for k in group:
            blocked[k] = {}
            opts[k], reachable = self.options(k, contacts[k], blocked[k])
            if reachable == 0:
                raise EpisodeFailure("ik_failed", f"arm{k}: no grasp pose on part {names[contacts[k].part]} is "
                                     "reachable")
            if not opts[k]:
                raise EpisodeFailure("no_path", f"arm{k}: {reachable} reachable grasp poses on part "
                                     f"{names[contacts[k].part]}, none usable ({_why(blocked[k])})")
        # Arms holding parts already: their hands at the goal, to check the group's goal poses against.
        held = [self._held_option(j) for j in sim.held]
        for h in held:  # where the holding arms will be at the goal, from their grasps as they are now
            if h.q_final is not None:
                sim.final_posture[h.arm] = h.q_final
        future = self._look_ahead(group, contacts, upcoming)
        tries, refined = 0, False
        while True:
            combo = self._choose(group, opts, held, future)
            if combo is None and len(group) > 1 and REFINE_OFFSET and not refined:
                opts, refined = self.refined(group, contacts, opts, blocked), True
                combo = self._choose(group, opts, held, future)
            if combo is None:
                raise EpisodeFailure("no_path", f"arms {', '.join(f'arm{k}' for k in group)}: no compatible "
                                     "grasps (the hands would meet on the way in or at the goal)")
            plans, failed = self._paths(combo)
            if failed is None:
                if future is not None:  # the postures the look ahead checked, for the lift to follow
                    for k, o in combo.items():
                        plans[k].q_lift = future.lifted(o)
                return plans
            opts[failed.arm] = [o for o in opts[failed.arm] if o is not failed]  # by identity (arrays inside)
            blocked[failed.arm]["no path found"] = blocked[failed.arm].get("no path found", 0) + 1
            tries += 1
            if not opts[failed.arm] or tries >= MAX_PATH_TRIES:
                raise EpisodeFailure("no_path", f"arm{failed.arm}: grasp poses on part {names[failed.part]}, none "
                                     f"usable ({_why(blocked[failed.arm])})")

    def feasible(self, group: list[int], contacts: list[ContactTuple], upcoming: list[int],
                 cache: dict | None = None) -> bool:
        """Whether the group's grasps have a compatible choice that leaves the upcoming arms room
        (planning only, nothing moves). ``cache``: options by (arm, part, finger points), shared
        between calls that try other contact tuples in the same scene."""
        cache = {} if cache is None else cache
        opts = {}
        for k in group:
            c = contacts[k]
            key = (k, c.part, tuple(np.round(c.finger1, 6)), tuple(np.round(c.finger2, 6)))
            if key not in cache:
                cache[key] = self.options(k, c, {})[0]
            opts[k] = list(cache[key])
            if not opts[k]:
                return False
        future = self._look_ahead(group, contacts, upcoming)
        if future is None:
            # No look ahead at the lifted object (a heavy one is tilted, not lifted): at least the
            # upcoming arms must have a usable grasp as the object rests now (a laptop's screen
            # pinched where the next hand meets the table is no better lowered back down).
            for j in upcoming:
                c = contacts[j]
                key = (j, c.part, tuple(np.round(c.finger1, 6)), tuple(np.round(c.finger2, 6)))
                if key not in cache:
                    cache[key] = self.options(j, c, {})[0]
                if not cache[key]:
                    return False
        if self._choose(group, opts, [], future, require_future=True) is not None:
            return True
        if len(group) < 2 or not REFINE_OFFSET:
            return False
        for k in group:
            c = contacts[k]
            key = (k, c.part, tuple(np.round(c.finger1, 6)), tuple(np.round(c.finger2, 6)), REFINE_OFFSET)
            if key not in cache:
                cache[key] = self.options(k, c, {}, REFINE_OFFSET)[0]
            opts[k] = sorted(opts[k] + cache[key], key=lambda o: -o.score)
        return self._choose(group, opts, [], future, require_future=True) is not None

    def _held_option(self, j: int) -> GraspOption:
        sim = self.sim
        part = sim.held[j]
        final = matmul(sim.scene.goal.part_poses[part], sim.site_in_part(j, part))
        q = sim.d.qpos[sim.arms[j].qpos].copy()
        return GraspOption(j, part, 0.0, final, q, q, self._ik(j, final, q, 2, pos_tol=5e-3, rot_tol=5e-2),
                           sim.grip[j], held=True)

    def _look_ahead(self, group, contacts, upcoming):
        """A test of a group's options against the grasps still to come: f(options) is True when,
        with the object lifted as the group will lift it (``moving.intermediate_lift``) and the group
        holding it there, every upcoming arm keeps an option clear of the group's arms on its way in
        and at the goal. None when nothing is to come, or the lift will be a tilt (an object too
        heavy to lift at its grasps).

        The upcoming options are checked statically with the group's arms where they are now, not
        lifted (one set of options for all of the group's choices): checking them against every
        choice's lifted arms (a planner per choice) turned out stricter than the grasps that follow
        and chose worse (Panda, pliers_a and pliers_b, sequential, seeds 0-9: 8 of 20 successes
        against 13 of 20 this way)."""
        sim = self.sim
        if not upcoming:
            return None
        lift = intermediate_lift(sim, [k for k in group])
        if lift is None:
            return None
        predicted = sim.believed_qpos().copy()
        predicted[sim.scene.object_qpos_adr[2]] += lift[2, 3]
        later = GraspPlanner(sim, predicted)
        theirs = {j: later.options(j, contacts[j], {})[0] for j in upcoming}
        lifted: dict[int, np.ndarray | None] = {}

        def clear(o: GraspOption, u: GraspOption) -> bool:
            if id(o) not in lifted:
                lifted[id(o)] = later._ik(o.arm, matmul(lift, o.T), o.q_grasp, 2)
            q = lifted[id(o)]
            if q is None:
                return False
            if any(later._pair_hit(o.arm, q, o.grip, u.arm, (1 - s) * u.q_pre + s * u.q_grasp, u.grip)
                   for s in (0.0, 0.5, 1.0)):
                return False
            # ... and at the goal, where both will hold the object (the check the next group's own
            # planning makes against the held arms)
            return o.q_final is None or u.q_final is None or \
                not later._pair_hit(o.arm, o.q_final, o.grip, u.arm, u.q_final, u.grip)

        def ok(chosen: list[GraspOption]) -> bool:
            return all(any(all(clear(o, u) for o in chosen) for u in us) for us in theirs.values())

        ok.lifted = lambda o: lifted.get(id(o))  # the predicted posture of a chosen option, lifted
        return ok

    def _choose(self, group, opts, held, future, require_future: bool = False) -> dict[int, GraspOption] | None:
        """The best-scoring combination of one option per group arm that is pairwise compatible and
        compatible at the goal with the held arms; among those, one that leaves the arms still to
        grasp an option (``future``, see :meth:`_look_ahead`), when there is such a combination."""
        cache: dict[tuple[int, int], bool] = {}

        def ok(x: GraspOption, y: GraspOption) -> bool:
            key = (id(x), id(y))
            if key not in cache:
                cache[key] = self.compatible(x, y)
            return cache[key]

        best_any, best_ahead = None, None
        count = 0

        def search(i: int, chosen: list[GraspOption], score: float):
            nonlocal best_any, best_ahead, count
            if count > 4000:  # enough combinations looked at
                return
            if i == len(group):
                count += 1
                if best_any is None or score > best_any[0]:
                    best_any = (score, list(chosen))
                if (best_ahead is None or score > best_ahead[0]) and (future is None or future(chosen)):
                    best_ahead = (score, list(chosen))
                return
            for o in opts[group[i]]:
                if all(ok(o, c) for c in chosen) and all(ok(o, h) for h in held):
                    search(i + 1, chosen + [o], score + o.score)

        search(0, [], 0.0)
        best = best_ahead if require_future else best_ahead or best_any
        return None if best is None else {o.arm: o for o in best[1]}

    def _paths(self, combo: dict[int, GraspOption]) -> tuple[dict[int, GraspPlan], GraspOption | None]:
        """Joint paths to the pre-grasp poses, one arm after the other (earlier arms already at their
        pre-grasp); (plans, the option that found no path or None)."""
        sim, cfg = self.sim, self.sim.cfg
        plans: dict[int, GraspPlan] = {}
        for k, o in combo.items():
            a = sim.arms[k]
            at_pre = {j: p.q_pre for j, p in plans.items()}

            def free(q, k=k, grip=o.grip, at_pre=at_pre):
                return self.hit(k, q, grip, None, at_pre) is None

            q_now = sim.d.qpos[a.qpos].copy()
            path = rrt_connect(q_now, o.q_pre, free, a.joint_range[:, 0], a.joint_range[:, 1], sim.rng,
                               max_iters=cfg.planner_iters)
            if path is None:
                return plans, o
            inv = inv_pose(sim.perceived_part_poses()[o.part])
            P = pregrasp(o.T, cfg.pregrasp_distance)
            plans[k] = GraspPlan(k, o.part, shortcut(path, free, sim.rng), o.q_pre, o.q_grasp, matmul(inv, P),
                                 matmul(inv, o.T), o.grip, o.q_final)
        return plans, None


def limit_penalty(arm, *qs: np.ndarray) -> float:
    """``LIMIT_PENALTY`` times how deep (0-1) the closest joint of ``qs`` is inside ``LIMIT_ZONE``."""
    lo, hi = arm.joint_range[:, 0], arm.joint_range[:, 1]
    room = min(float(np.minimum(q - lo, hi - q).min()) for q in qs)
    return LIMIT_PENALTY * min(max(LIMIT_ZONE - room, 0.0) / LIMIT_ZONE, 1.0)


def _why(blocked: dict[str, int]) -> str:
    return ", ".join(f"{n}x {w}" for w, n in sorted(blocked.items())) or "nothing reachable is free"
