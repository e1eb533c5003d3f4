"""Episode runner: grasp each part from its contact tuple, then move the object to the goal with OCAO.

``run_episode(scene, contacts, EpisodeConfig) -> Outcome``. The simulation is stepped directly
(``mujoco.mj_step``, see ``sim``), with Operational Space Control recomputed every
``control_every`` physics steps. Physics only: the object is held by friction between the
actuated fingers and the part; no weld or equality constraint is added, nothing sets the object's
or arms' state after the initial placement, and collisions stay on. Success is read from the
simulated object state.

Grasp orders (paper 4.2 and appendix C), as groups of arms that grasp and then move together:
sequential ``[[0], [1], ...]``, parallel ``[[0, 1, ...]]``, sequential-parallel ``[[0], [1, ...]]``.
After each group has grasped (``grasping``), the grasped parts are driven towards the goal
(``moving``): a group with others still to come lifts its parts off the table (the first leg of the
OCAO path), so the next group grasps the part that hangs from the lifted one; the last group's move
takes every held part to the goal (OCAO), and corrective moves from the measured state follow.
"""

from __future__ import annotations

import time
from itertools import permutations, product

import numpy as np

from vmao_data.control.arms import control_arms, hand_half_extent
from vmao_data.control.config import CAUSES, ORDERS, EpisodeConfig, EpisodeFailure, Outcome
from vmao_data.control.grasp import ContactTuple
from vmao_data.control.grasp_planning import GraspPlanner
from vmao_data.control.grasping import execute_grasps
from vmao_data.control.linalg import angle_between, norm, segment_distance
from vmao_data.control.moving import hangs_free, lower_held, move_to_goal, raise_held
from vmao_data.control.sim import EpisodeSim
from vmao_data.orders import grasp_groups

ENOUGH_ROOM = 0.05  # m between hand footprints beyond which more room is no better
OFF_CENTRE_SLACK = 0.05  # m: demo tuples this much further from the centre of mass are as good
# When a later group finds no usable grasp with the object where the lift left it: raise the object
# by RAISE_HEIGHT (m) when it hangs free, then lower it by these fractions of the way from the lift's
# end back to where it began (half, then all of it), planning again after each.
RAISE_HEIGHT = 0.10
LOWER_FRACTIONS = (0.5, 1.0)


def object_com(scene, d) -> np.ndarray:
    """[3] the object's centre of mass in ``d`` (its root body's subtree)."""
    return d.subtree_com[scene.part_body_ids[0]].copy()


def off_centre(grasps, com: np.ndarray) -> float:
    """How far grasps are from the object's centre of mass ``com`` [3] in the table plane (m, summed):
    ``grasps`` is (part, finger points [2, 3] world) per grasp; the root part's counts thrice (it is
    grasped first and may carry the whole object: a laptop lifted at a corner of its base twists
    out of the fingers). Ranks seed demos (:func:`demo_contacts`) and the model's samples (the
    evaluation) alike."""
    return float(sum((3.0 if p == 0 else 1.0) * norm((np.mean(g, axis=0) - com)[:2]) for p, g in grasps))


__all__ = ["CAUSES", "ORDERS", "EpisodeConfig", "Outcome", "grasp_groups", "run_episode", "assign_arms",
           "demo_contacts", "off_centre", "plannable"]


def goal_errors(sim: EpisodeSim, perceived: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """([P, 2] position (m) and rotation (rad) error of each part, [J] |joint error|) against the goal:
    of the simulated object (the outcome), or with ``perceived`` of the object as the controller
    perceives it (whether to correct)."""
    poses = sim.perceived_part_poses() if perceived else sim.true_part_poses()
    goal = sim.scene.goal
    pe = np.array([[norm(p[:3, 3] - g[:3, 3]), angle_between(p[:3, :3], g[:3, :3])]
                   for p, g in zip(poses, goal.part_poses)])
    je = np.abs((sim.perceived_joints() if perceived else sim.scene.object_joints(sim.d)) - goal.joints)
    return pe, je


def within_tolerance(sim: EpisodeSim, pe: np.ndarray, je: np.ndarray) -> bool:
    cfg = sim.cfg
    jtol = np.array([cfg.pos_tol if j["type"] == "slide" else np.radians(cfg.joint_tol_deg)
                     for j in sim.scene.asset["joints"]])
    return bool((pe[:, 0] <= cfg.pos_tol).all() and (pe[:, 1] <= np.radians(cfg.rot_tol_deg)).all()
                and (je <= jtol).all())


def run_episode(scene, contacts: list[ContactTuple], cfg: EpisodeConfig, observer=None,
                before_group=None, perception=None) -> Outcome:
    """Run one manipulation episode; ``contacts[k]`` is arm k's grasp. Never raises for a failed
    manipulation: the failure and its cause are in the returned :class:`Outcome`. ``observer``:
    an object with ``on_period(sim)`` and ``on_event(time, phase, detail)`` (see ``sim``).

    ``before_group(sim, i, group)``: called before each later group ``i >= 1`` plans, with the
    earlier groups' parts lifted (paper 3.2: the i-th grasp is chosen on the scene it meets). It
    may scan ``sim.d`` (reading, not changing it) and return ``{arm: ContactTuple}`` to replace the
    contacts of arms of ``group`` (each arm keeps its part), or None.

    ``perception`` (``control.perception``; default: the oracle, the simulator's truth): what the
    controller knows of the object, estimated before each group plans, before each move and before
    each corrective move; the outcome is measured on the simulated object either way."""
    if len(contacts) != len(scene.arms):
        raise ValueError(f"{len(contacts)} contact tuples for {len(scene.arms)} arms")
    parts = sorted(c.part for c in contacts)
    if parts != list(range(len(scene.part_names))):
        raise ValueError(f"contact tuples must cover each part once, got parts {parts}")
    arm_of_part = {c.part: k for k, c in enumerate(contacts)}
    groups = [[arm_of_part[p] for p in g] for g in grasp_groups(cfg.order, len(scene.part_names))]
    t0 = time.perf_counter()
    sim = EpisodeSim(scene, cfg, observer, perception)
    cause, detail, failure_contacts = "success", "", []
    try:
        sim.run_for(cfg.settle_seconds)
        for i, group in enumerate(groups):
            later = [k for g in groups[i + 1:] for k in g]
            sim.perceive(f"group {i}")  # group 0: the settled scene; later: the earlier groups' parts lifted
            if i > 0 and before_group is not None:
                contacts = _replaced(contacts, group, before_group(sim, i, list(group)))
            grasp_with_repositioning(sim, group, contacts, later)
            move_to_goal(sim, lift_only=bool(later))
        for _ in range(cfg.corrections):
            # Closed loop on the object: OCAO again from the measured state, without the lift, while
            # the result is outside the tolerance (the grasps give a little under load), as perceived.
            sim.perceive("correction")
            pe, je = goal_errors(sim, perceived=True)
            if within_tolerance(sim, pe, je):
                break
            move_to_goal(sim, lift_height=0.0, phase="correction")
        pe, je = goal_errors(sim)
        if not within_tolerance(sim, pe, je):
            cause = "goal_not_reached"
            detail = (f"max part error {pe[:, 0].max() * 100:.1f} cm / {np.degrees(pe[:, 1].max()):.1f} deg, "
                      f"max joint error {np.degrees(je.max()) if len(je) else 0:.1f} deg")
    except EpisodeFailure as f:
        cause, detail, failure_contacts = f.cause, f.detail, f.contacts
    sim.mark("end", cause)
    pe, je = goal_errors(sim)
    return Outcome(
        success=cause == "success", cause=cause, detail=detail, part_errors=pe, joint_errors=je,
        final_part_poses=scene.part_poses(sim.d), final_joints=scene.object_joints(sim.d), sim_steps=sim.steps,
        sim_seconds=float(sim.d.time), plan_seconds=sim.plan_seconds, wall_seconds=time.perf_counter() - t0,
        tolerances={"pos_m": cfg.pos_tol, "rot_deg": cfg.rot_tol_deg, "joint_deg": cfg.joint_tol_deg},
        trajectory=sim.trajectory, events=sim.events, failure_contacts=failure_contacts,
        perceptions=sim.perceptions)


def _replaced(contacts: list[ContactTuple], group: list[int], new: dict | None) -> list[ContactTuple]:
    """``contacts`` with the group's arms' tuples replaced by ``new`` (same parts only)."""
    out = list(contacts)
    for k, c in (new or {}).items():
        if k not in group:
            raise ValueError(f"before_group returned a contact for arm {k}, not in the group {group}")
        if c.part != contacts[k].part:
            raise ValueError(f"before_group gave arm {k} part {c.part}; it grasps part {contacts[k].part}")
        out[k] = c
    return out


def grasp_with_repositioning(sim: EpisodeSim, group: list[int], contacts: list[ContactTuple],
                             later: list[int]) -> None:
    """``execute_grasps``; where its planning fails (``no_path``, ``ik_failed``: raised before
    the group moves) with the object lifted by an earlier group, move the object and plan again:
    up by ``RAISE_HEIGHT`` when it hangs free (the next hand comes in under or beside it), then
    down (``LOWER_FRACTIONS``). The failure of the last try is the episode's.

    Raising comes only after a failed try at the lift's height: on the paper profile, Panda,
    sequential, seeds 0-19, it took pliers_a / pliers_b / pliers_c / 100144 / 100182 from
    14 / 10 / 13 / 14 / 13 to 15 / 14 / 17 / 13 / 15 of 20, while lifting every object 0.1 m
    higher before the next group plans lost seeds 0-9 of 100182 (7 -> 1 of 10)."""
    steps: list = [None]
    if sim.lift_start is not None and RAISE_HEIGHT > 0 and hangs_free(sim):
        steps.append("raise")
    steps += list(LOWER_FRACTIONS)
    lifted = None  # the root's pose where the lift ended, the start of the lowering
    for step in steps:
        if step == "raise":
            sim.perceive("raise")
            lifted = sim.perceived_part_poses()[0]
            raise_held(sim, RAISE_HEIGHT)
        elif step is not None:
            lower_held(sim, step, start=lifted)
        if step is not None:  # plan on the object where the reposition left it, not where it began
            sim.perceive("replan")
        try:
            execute_grasps(sim, group, contacts, upcoming=later)
            return
        except EpisodeFailure as f:
            if f.cause not in ("no_path", "ik_failed") or sim.lift_start is None or step == steps[-1]:
                raise


def plannable(sim: EpisodeSim, group: list[int], contacts: list[ContactTuple], upcoming: list[int],
              stream: int = 0) -> EpisodeFailure | None:
    """Whether the group's grasps can be planned in the scene as it is now: None, or the planning
    failure (``no_path``, ``ik_failed``). Planning only, on :meth:`EpisodeSim.planning_copy`
    (random stream ``stream``): nothing moves and the episode's own stream is left as it was."""
    try:
        GraspPlanner(sim.planning_copy(stream)).plan_group(group, contacts, upcoming)
    except EpisodeFailure as f:
        if f.cause not in ("no_path", "ik_failed"):
            raise
        return f
    return None


def assign_arms(scene, part_contacts: list[ContactTuple], poses: np.ndarray | None = None) -> list[ContactTuple]:
    """Contact tuples in arm order: arms take parts so that the total distance from arm base to grasp
    point (at the initial state) is smallest — the parts of pliers overlap at the pivot, their
    handles do not. ``part_contacts`` has one tuple per part; ``poses`` [P, 4, 4]: the part poses
    to place them with (default: the initial state's true poses; an evaluation passes its estimate)."""
    n = len(scene.arms)
    if len(part_contacts) != n:
        raise ValueError(f"{len(part_contacts)} contact tuples for {n} arms: one arm per part")
    poses = scene.initial.part_poses if poses is None else poses
    mids = np.array([np.mean(c.world(poses[c.part]), axis=0) for c in part_contacts])
    bases = np.array([a.base_pos for a in scene.arms])
    best = min(permutations(range(n)), key=lambda perm: sum(norm(bases[k, :2] - mids[perm[k], :2])
                                                            for k in range(n)))
    return [part_contacts[best[k]] for k in range(n)]


class HandRoom:
    """How much room two or more grasps leave between the hands, from their contact points alone
    (world frame, at the scene's initial state): two pinches at the same height on neighbouring
    plier handles leave no space between the wrists. Used to choose seed demos
    (:func:`demo_contacts`) and the model's samples (the evaluation) alike."""

    def __init__(self, scene):
        arms = control_arms(scene)
        self.d0 = scene.reset()
        self.half = max(hand_half_extent(scene.model, self.d0, a, 0) for a in arms)  # along the closing axis
        self.thick = max(hand_half_extent(scene.model, self.d0, a, 1) for a in arms)  # across it

    @staticmethod
    def _footprint(g) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        f1, f2 = g
        c = (f2 - f1)[:2] / max(norm((f2 - f1)[:2]), 1e-9)
        return ((f1 + f2) / 2)[:2], c, np.array([-c[1], c[0]])

    def room(self, g1, g2) -> tuple[float, float]:
        """(distance between the hands' footprints: segments through the contacts' midpoints along
        the closing axes, as long as a hand is wide; stagger across the closing axis beyond a hand's
        thickness, negative while they overlap) of two grasps (finger 1, finger 2) [3] each."""
        (m1, c1, n1), (m2, c2, _) = self._footprint(g1), self._footprint(g2)
        half = self.half
        gap = segment_distance(m1 - half * c1, m1 + half * c1, m2 - half * c2, m2 + half * c2)
        return gap, abs(((m2 - m1) * n1).sum()) - 2 * self.thick

    def spread(self, grasps) -> tuple[float, float]:
        """The least (gap, stagger) over every two of ``grasps`` (0, 0 for fewer than two)."""
        rooms = [self.room(a, b) for i, a in enumerate(grasps) for b in grasps[i + 1:]] or [(0.0, 0.0)]
        return min(r[0] for r in rooms), min(r[1] for r in rooms)

    @staticmethod
    def key(gap: float, stagger: float) -> tuple[float, float]:
        """Sort key, smaller is better: more gap up to ``ENOUGH_ROOM``, then less overlap."""
        return (-round(min(gap, ENOUGH_ROOM), 4), -round(min(stagger, 0.0), 4))


def demo_contacts(scene, demo_choice: int = 0, order: str | None = None) -> list[ContactTuple]:
    """One seed-demo contact tuple per arm (part frame), arms assigned by :func:`assign_arms`.

    The asset holds a few demos per part; a tuple combines one of each. Tuples are ranked by the
    room between the hands at the initial state, so that they fit — two pinches at the same height
    on neighbouring plier handles leave no space between the wrists: first the distance between
    the hands' footprints (up to ``ENOUGH_ROOM``), then, where footprints cross (Panda's 21 cm
    wide hands on a plier), how far the grasps are staggered across the closing axis; then by how
    close the grasps are to the object's centre of mass (a laptop lifted at a corner of its base
    twists out of the fingers). ``demo_choice`` cycles through the best few that are about as good
    (as many as a part has demos).

    With ``order``, the tuple is also checked by the grasp planner in the initial scene (the first
    group's grasps compatible, leaving the later groups room once it has lifted): the first
    feasible one from the ``demo_choice``-th best on, as a person picks a demonstration that fits
    the scene; if none is feasible, the best-ranked one (the episode then fails with its cause)."""
    info = scene.asset
    per_part = []
    for part, name in enumerate(scene.part_names):
        demos = [dm for dm in info["seed_demos"] if dm["part"] == name]
        if not demos:
            raise ValueError(f"asset {info['name']} has no seed demo on part {name}")
        per_part.append([ContactTuple(part, np.array(dm["finger1"]), np.array(dm["finger2"]), dm["index1"],
                                      dm["index2"]) for dm in demos])
    poses = scene.initial.part_poses
    grasps = [[c.world(poses[c.part]) for c in cs] for cs in per_part]  # (finger 1, finger 2) in the world
    combos = list(product(*[range(len(cs)) for cs in per_part]))
    room = HandRoom(scene)
    d0 = room.d0

    def spread(combo) -> tuple[float, float]:
        return room.spread([grasps[p][i] for p, i in enumerate(combo)])

    com = object_com(scene, d0)
    keys = {}
    for c in combos:
        gap, stagger = spread(c)
        keys[c] = (*HandRoom.key(gap, stagger), round(off_centre([(p, grasps[p][i]) for p, i in enumerate(c)], com), 4))
    ranked = sorted(combos, key=keys.get)  # stable: ties keep the demo order
    top = keys[ranked[0]]
    best = [c for c in ranked if keys[c][0] <= top[0] + 1e-4 and keys[c][1] <= top[1] + 1e-4
            and keys[c][2] <= top[2] + OFF_CENTRE_SLACK]
    best = best[:max(len(cs) for cs in per_part)]
    start = demo_choice % len(best)
    if order is None:
        return assign_arms(scene, [per_part[p][i] for p, i in enumerate(best[start])])
    first = ranked.index(best[start])
    tuples = [assign_arms(scene, [per_part[p][i] for p, i in enumerate(c)]) for c in ranked[first:] + ranked[:first]]
    sim = EpisodeSim(scene, EpisodeConfig(order=order, seed=demo_choice))
    planner, cache = GraspPlanner(sim), {}
    for contacts in tuples:
        arm_of_part = {c.part: k for k, c in enumerate(contacts)}
        groups = [[arm_of_part[p] for p in g] for g in grasp_groups(order, len(scene.part_names))]
        if planner.feasible(groups[0], contacts, [k for g in groups[1:] for k in g], cache):
            return contacts
    return tuples[0]
