"""Move phase: drive every grasped part towards the goal with OCAO (paper appendix A).

The root part's pose, if the root is held, and each joint whose parent and child parts are both
held, move along a lift - move - lower path (the lift only while the root still rests on the
table); the joints change during the middle leg. Grippers follow OCAO's targets, computed from
the perceived part poses, joint values and joint axes at the start of the move (``EpisodeSim.seen``,
estimated afresh there: ``EpisodeSim.perceive``). Each holding arm's redundancy
follows a joint path solved for those targets before the move starts (``follow_targets``), clear
of its joint limits, and its OSC is fed the targets' velocity (``target_twists``): damped towards
rest, each hand trailed its moving target by 1-2 cm, each its own way, and the pinch between them
gave. Parts not yet grasped are left uncontrolled. Slip is measured within each move, from where
it starts.
"""

from __future__ import annotations

import numpy as np

from vmao_data.control.config import EpisodeFailure
from vmao_data.control.kinematics import ik_path, site_pose, solve_ik
from vmao_data.control.linalg import angle_between, axis_rotation, interpolate_pose, matmul, matmul_t, norm, rotvec
from vmao_data.control.ocao import JointAxis, part_transforms
from vmao_data.control.sim import EpisodeSim


GRAVITY = 9.81
MAX_HOLD_MOMENT = 0.6  # N m of the object's weight about its grasps that the fingers carry alone


def lift_towards_goal(sim: EpisodeSim, root_now: np.ndarray, lift_height: float) -> float:
    """How high a group with others still to come lifts the root: to the goal's height (at least
    ``lift_height``), so that the next hands find room under and around the part."""
    return max(lift_height, float(sim.scene.goal.part_poses[0][2, 3] - root_now[2, 3]))


def intermediate_lift(sim: EpisodeSim, group: list[int]) -> np.ndarray | None:
    """[4, 4] the straight lift a group will make before the next group grasps (``lift_only``
    move): up to the goal height while the object rests on the table, none once an earlier group
    has lifted it; None when it will tilt the object instead, or lifts are off."""
    if sim.cfg.lift_height <= 0:
        return None
    root_now = sim.perceived_part_poses()[0]
    if not sim.part_on_table(0):
        return np.eye(4)  # lifted by an earlier group already: a later group's lift-only move stays put
    com, mass = sim.object_com()
    # The group's grasps are not made yet: their contacts' side of the object is what is lifted; a
    # heavy object (laptop) will be tilted, which this look ahead does not predict.
    if mass * GRAVITY * 0.1 > MAX_HOLD_MOMENT:
        return None
    motion = np.eye(4)
    motion[2, 3] = lift_towards_goal(sim, root_now, sim.cfg.lift_height)
    return motion


def lift_motion(sim: EpisodeSim, height: float, tilt_height: float) -> np.ndarray:
    """[4, 4] world motion that lifts the grasped side of the object.

    Straight up by ``height`` when the grasps can carry the whole object (its weight's moment about
    the grasps below ``MAX_HOLD_MOMENT`` — a plier held at a handle); otherwise a tilt about the
    object's far support edge raising the grasps by ``tilt_height``, the rest of it still resting on
    the table (a laptop held at the front of its base would twist out of a parallel gripper whose
    pads grip 1-2 cm of it)."""
    motion = np.eye(4)
    grasp = np.mean([sim.d.site_xpos[sim.arms[k].site] for k in sim.held], axis=0)
    com, mass = sim.object_com()
    u = (com - grasp)[:2]
    lever = norm(u)
    if mass * GRAVITY * lever <= MAX_HOLD_MOMENT or lever < 1e-6:
        motion[2, 3] = height
        return motion
    u = np.array([u[0] / lever, u[1] / lever, 0.0])
    v = sim.hull_vertices()
    low = v[:, 2] <= v[:, 2].min() + 0.005  # what rests on the table
    pivot = v[low][np.argmax((v[low] * u).sum(1))]  # the support farthest beyond the centre of mass
    arm = ((pivot - grasp) * u).sum()
    angle = float(np.arcsin(min(tilt_height / max(arm, 1e-6), 0.5)))
    R = axis_rotation(np.cross([0.0, 0.0, 1.0], u), angle)  # raises the grasp side
    motion[:3, :3] = R
    motion[:3, 3] = pivot - matmul(R, pivot)
    return motion


def move_to_goal(sim: EpisodeSim, lift_height: float | None = None, phase: str = "move",
                 lift_only: bool = False) -> None:
    """One OCAO move of the held parts to the goal. ``lift_height`` None: the configured lift when
    the root part rests on the table, none otherwise. ``lift_only``: stop after the lift (a first
    group in sequential order lifts its part towards the goal; the next group grasps what hangs
    from it)."""
    sim.perceive(phase if not lift_only else "lift")
    m, d, cfg = sim.m, sim.d, sim.cfg
    names = list(sim.scene.part_names)
    root = 0
    held_parts = set(sim.held.values())
    # Each gripper's reference is its commanded target, not its measured pose: under load an arm
    # holds its part a little below its target (the effort that carries the weight), and a move
    # that started from the measured pose would drop that effort at once — the part sags and
    # jerks in the fingers as the next move (a correction, the second group's move) begins.
    grip_now = {k: sim.targets[k].copy() for k in sim.held}
    sim.rewatch_slip()
    if lift_height is None:
        lift_height = cfg.lift_height if sim.part_on_table(root) else 0.0
    lift = None
    if lift_only and root in held_parts and lift_height > 0:
        root_now = sim.perceived_part_poses()[root]
        sim.lift_start = root_now.copy()
        lift = lift_motion(sim, lift_towards_goal(sim, root_now, lift_height), lift_height)
    motions, G_final = move_transforms(sim, sim.seen, held_parts, lift_height, lift_only, lift)
    # The goal must be reachable with the grasps held: IK for every gripper's final target.
    for k, part in (() if lift_only else sim.held.items()):
        final = matmul(G_final.get(names[part], G_final[names[root]]), grip_now[k])
        sim.scratch.qpos[:] = d.qpos
        if solve_ik(m, sim.scratch, sim.arms[k], final, d.qpos[sim.arms[k].qpos].copy(), sim.rng,
                    restarts=cfg.ik_restarts, pos_tol=5e-3, rot_tol=5e-2) is None:
            raise EpisodeFailure("ik_failed", f"arm{k}: the goal of part {names[part]} is out of reach with its grasp")
    sim.mark("lift" if lift_only else phase, ",".join(f"arm{k}" for k in sim.held))
    # The arms' nullspace postures go from where they are to the planned postures at the goal; the
    # grasp planner checked the arms' clearance on the joint paths towards them
    # (``GraspPlanner.move_path``: ``move_transforms`` and ``follow_targets``'s ``ik_path``).
    start = {k: d.qpos[sim.arms[k].qpos].copy() for k in sim.held}
    planned = sim.lift_posture if lift_only else sim.final_posture if phase == "move" else {}  # corrections: hold
    end = {k: planned.get(k, start[k]) for k in sim.held}
    total = len(motions)
    targets = {k: np.stack([matmul(G.get(names[part], G[names[root]]), grip_now[k]) for G in motions])
               for k, part in sim.held.items()}
    postures = {k: move_postures(start[k], end[k], total) for k in sim.held}
    follow_targets(sim, targets, postures)
    sim.mark("hold")
    sim.run_for(cfg.hold_seconds)


def move_transforms(sim: EpisodeSim, seen, parts: set[int], lift_height: float, lift_only: bool = False,
                    lift: np.ndarray | None = None) -> tuple[list[dict[str, np.ndarray]], dict[str, np.ndarray]]:
    """OCAO's lift - move - lower path for the held ``parts``, from the object as ``seen`` (an
    ``MjData``) has it: every part's world motion G_j (its target is G_j @ its pose now) per control
    period, and at the goal. The root is lifted by ``lift_height`` when held, or moved by ``lift``
    [4, 4] when given; ``lift_only``: the first leg alone. The move (``move_to_goal``) and the grasp
    planner's check of it (``GraspPlanner.move_path``) share this timeline."""
    scene, cfg, info = sim.scene, sim.cfg, sim.scene.asset
    names = list(scene.part_names)
    root = 0
    poses = scene.part_poses(seen)
    goal = scene.goal
    parent = {p["name"]: p["parent"] for p in info["parts"]}
    axes, deltas = [], []
    q_now = scene.object_joints(seen)
    for k, j in enumerate(info["joints"]):
        child, par = names.index(j["part"]), names.index(parent[j["part"]])
        if child in parts and par in parts:
            jid = sim.m.joint(j["mjcf"]).id
            axes.append(JointAxis(parent[j["part"]], j["part"], j["type"], seen.xanchor[jid].copy(),
                                  seen.xaxis[jid].copy()))
            deltas.append(float(goal.joints[k] - q_now[k]))
    root_now = poses[root]
    root_goal = goal.part_poses[root] if root in parts else root_now
    up = np.eye(4)
    up[2, 3] = lift_height if root in parts else 0.0
    waypoints = [root_now, matmul(up if lift is None else lift, root_now), matmul(up, root_goal), root_goal]
    legs = []
    for leg in range(1 if lift_only else 3):
        A, B = waypoints[leg], waypoints[leg + 1]
        dist = norm(B[:3, 3] - A[:3, 3])
        ang = angle_between(B[:3, :3], A[:3, :3])
        joint_span = max((abs(x) for x in deltas), default=0.0) if leg == 1 else 0.0
        seconds = max(dist / cfg.move_speed, max(ang, joint_span) / cfg.rot_speed, 0.2)
        legs.append((A, B, int(np.ceil(seconds / sim.dt))))
    motions = []
    for leg, (A, B, n) in enumerate(legs):
        for j in range(1, n + 1):
            s = j / n
            root_t = interpolate_pose(A, B, s)
            frac = (s if leg == 1 else 0.0) + (1.0 if leg == 2 else 0.0)
            motions.append(part_transforms(names[root], root_now, root_t, axes, [frac * x for x in deltas]))
    return motions, part_transforms(names[root], root_now, root_goal, axes, deltas)


def move_postures(start: np.ndarray, end: np.ndarray, n: int) -> np.ndarray:
    """[n, 7] an arm's planned postures over a move of n control periods: from where it starts to
    its planned posture at the end, evenly."""
    return start + np.linspace(1.0 / n, 1.0, n)[:, None] * (end - start)


def lower_held(sim: EpisodeSim, fraction: float, start: np.ndarray | None = None) -> None:
    """Take the held root part ``fraction`` of the way from ``start`` (default: where it is) back to
    where its lift-only move began (``sim.lift_start``), then hold. In sequential order, when the
    next group finds no usable grasp on what hangs from the lifted part (its hand would meet the
    table or the part: a laptop tilted back swings its screen away from the arms), the first group
    lowers the object and the next group plans again — a move, like the lift, on OCAO's targets
    for the root's motion."""
    sim.perceive("lower")
    root_now = sim.perceived_part_poses()[0]
    start = root_now if start is None else start
    _reposition_held(sim, interpolate_pose(start, sim.lift_start, fraction), "lower")


def hangs_free(sim: EpisodeSim, clearance: float = 0.01) -> bool:
    """Whether the whole object is off the table by ``clearance`` (lifted straight, not tilted)."""
    v = sim.hull_vertices()
    return len(v) > 0 and float(v[:, 2].min()) > sim.scene.table_top_z + clearance


def raise_held(sim: EpisodeSim, height: float) -> None:
    """Lift the held root part (and what hangs from it) ``height`` straight up, then hold: room
    under the object for the next hand to come in from below or from the side, where the hands
    would meet above it (two Panda hands, 21 cm wide along the closing axes, on neighbouring
    plier handles)."""
    sim.perceive("raise")
    target = sim.perceived_part_poses()[0].copy()
    target[2, 3] += height
    _reposition_held(sim, target, "raise")


def _reposition_held(sim: EpisodeSim, target: np.ndarray, phase: str) -> None:
    """Move the held root part from where it is to ``target`` [4, 4] (a straight interpolation of
    OCAO's targets for the root's motion), then hold for ``hold_seconds``."""
    names = list(sim.scene.part_names)
    sim.perceive(phase)
    root_now = sim.perceived_part_poses()[0]
    grip_now = {k: sim.targets[k].copy() for k in sim.held}
    sim.rewatch_slip()
    sim.mark(phase, ",".join(f"arm{k}" for k in sim.held))
    dist = norm(target[:3, 3] - root_now[:3, 3])
    seconds = max(dist / sim.cfg.move_speed, angle_between(target[:3, :3], root_now[:3, :3]) / sim.cfg.rot_speed, 0.2)
    n = int(np.ceil(seconds / sim.dt))
    targets = {k: np.empty((n, 4, 4)) for k in sim.held}
    for i in range(1, n + 1):
        G = part_transforms(names[0], root_now, interpolate_pose(root_now, target, i / n), [], [])
        for k, part in sim.held.items():
            targets[k][i - 1] = matmul(G.get(names[part], G[names[0]]), grip_now[k])
    q_now = {k: sim.d.qpos[sim.arms[k].qpos].copy() for k in sim.held}
    follow_targets(sim, targets, {k: np.repeat(q[None], n, axis=0) for k, q in q_now.items()})
    sim.mark("hold")
    sim.run_for(sim.cfg.hold_seconds)


PATH_STRIDE = 4  # control periods between the waypoints of a held arm's joint path (linear between)
# The OSC's posture gain while an arm follows such a path (OSCGains.kp_null, 10, otherwise): at 10 the
# arm's redundancy lagged the path by up to 0.9 rad over a 2 s move and ran into a singularity.
PATH_KP_NULL = 100.0


def path_points(n: int) -> np.ndarray:
    """The control periods of an n-period move at which a held arm's joint path is solved: every
    ``PATH_STRIDE``, and the last."""
    return np.unique(np.append(np.arange(0, n, PATH_STRIDE), n - 1))


def target_twists(targets: np.ndarray, dt: float) -> np.ndarray:
    """[N, 6] the velocity (linear, angular; world) at which a grip-site target moves along
    ``targets`` [N, 4, 4] (one per control period of ``dt`` s), for OSC to follow it rather than
    lag behind: each period's target reached from the previous one (the first from where the
    sequence starts, at rest)."""
    out = np.zeros((len(targets), 6))
    for i in range(1, len(targets)):
        out[i, :3] = (targets[i, :3, 3] - targets[i - 1, :3, 3]) / dt
        out[i, 3:] = rotvec(matmul_t(targets[i, :3, :3], targets[i - 1, :3, :3])) / dt
    return out


def follow_targets(sim: EpisodeSim, targets: dict[int, np.ndarray], postures: dict[int, np.ndarray]) -> None:
    """Step the held arms along their grip-site targets [N, 4, 4] (one per control period), each
    arm's OSC nullspace posture on a joint path that reaches those targets (``kinematics.ik_path``,
    solved every ``PATH_STRIDE`` periods towards ``postures`` [N, 7] and clear of the joint limits)."""
    n = len(next(iter(targets.values())))
    at = path_points(n)
    paths = {}
    for k, T in targets.items():
        sim.scratch.qpos[:] = sim.d.qpos
        qs, _ = ik_path(sim.m, sim.scratch, sim.arms[k], T[at], sim.d.qpos[sim.arms[k].qpos], postures[k][at])
        paths[k] = np.stack([np.interp(np.arange(n), at, qs[:, j]) for j in range(qs.shape[1])], axis=1)
    twists = {k: target_twists(T, sim.dt) for k, T in targets.items()}
    for k in targets:
        sim.posture_gain[k] = PATH_KP_NULL
    for i in range(n):
        for k in targets:
            sim.targets[k] = targets[k][i]
            sim.target_twist[k] = twists[k][i]
            sim.posture[k] = paths[k][i]
        sim.step(1)
    for k in targets:
        sim.posture_gain[k] = None
        sim.target_twist[k] = None
