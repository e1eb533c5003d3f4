"""The running simulation of one episode: data, controllers, targets and stepping.

``EpisodeSim.step(n)`` advances n control periods: each period sets the arm torques (joint
tracking along a planned path, or OSC towards a grip-site target) and the gripper commands, steps
the physics ``control_every`` times and runs the failure checks. Physics only: nothing here writes
the object's or the arms' state; the phases (``grasping``, ``moving``) only change targets.

What the phases know of the object goes through ``perception`` (``control.perception``): they read
``seen`` (``perceived_part_poses``, ``perceived_joints``, ``believed_qpos``, ``hull_vertices``,
``part_on_table``, ``object_com``), refreshed by ``perceive`` at phase boundaries; with the default
oracle ``seen`` is ``d``. The monitor, the trajectory and the outcome read ``d`` (``true_part_poses``).
"""

from __future__ import annotations

import mujoco
import numpy as np

from vmao_data.control.arms import Arm, control_arms, set_fingers
from vmao_data.control.config import EpisodeConfig, EpisodeFailure
from vmao_data.control.kinematics import site_pose
from vmao_data.control.linalg import inv_pose, matmul, norm, pose_error
from vmao_data.control.monitor import FailureMonitor
from vmao_data.control.osc import OperationalSpaceController, OSCGains
from vmao_data.control.perception import OraclePerception, Perception, check_object_qpos


class EpisodeSim:
    """The state of one running episode. Phases read it and set ``targets``, ``joint_target``,
    ``posture``, ``grip`` and ``carrying``; ``step`` turns those into torques."""

    def __init__(self, scene, cfg: EpisodeConfig, observer=None, perception: Perception | None = None):
        self.scene, self.cfg, self.m = scene, cfg, scene.model
        # observer.on_period(sim) after every control period, observer.on_event(t, phase, detail):
        # for recordings (view) that need more than the trajectory; it must not change the sim.
        self.observer = observer
        self.d = scene.reset()
        self.perception = OraclePerception() if perception is None else perception
        # The controller's belief about the object: the simulation itself (oracle) or an MjData whose
        # object qpos is the latest estimate (its arm qpos is stale: read the arms from ``d``).
        self._seen = self.d if self.perception.live else mujoco.MjData(self.m)
        self.perceived_at: float | None = None  # sim time of the latest estimate
        # (time s, reason, perceived object qpos [7 + J], true object qpos [7 + J]) per estimate
        self.perceptions: list[tuple[float, str, np.ndarray, np.ndarray]] = []
        self.scratch = mujoco.MjData(self.m)
        self.M_full = np.zeros((self.m.nv, self.m.nv))
        self.dt = self.m.opt.timestep * cfg.control_every
        self.arms: list[Arm] = control_arms(scene)
        self.osc = [OperationalSpaceController(self.m, a, OSCGains()) for a in self.arms]
        self.rng = np.random.default_rng([cfg.seed, 0x5EED])
        self.steps = 0
        self.periods = 0
        self.trajectory: list = []
        self.events: list[tuple[float, str, str]] = []
        self.plan_seconds = 0.0
        self.held: dict[int, int] = {}  # arm -> part it holds
        self.final_posture: dict[int, np.ndarray] = {}  # arm -> planned joint values with the goal reached
        self.lift_posture: dict[int, np.ndarray] = {}  # arm -> planned joint values once lifted (sequential)
        self.lift_start: np.ndarray | None = None  # [4, 4] the root's pose where a lift-only move began
        self.targets = [site_pose(self.d, a.site) for a in self.arms]
        self.posture = [a.home.copy() for a in self.arms]
        self.posture_gain: list[float | None] = [None] * len(self.arms)  # None: OSCGains.kp_null
        # The velocity [6] (linear, angular; world) of each arm's moving target, fed forward by OSC
        # (``moving.follow_targets``); None: a target at rest.
        self.target_twist: list[np.ndarray | None] = [None] * len(self.arms)
        # Transit along a planned joint path tracks the joints (the path is what was checked for
        # collisions); approach, grasp and object motion use OSC. None: OSC.
        self.joint_target: list[np.ndarray | None] = [None] * len(self.arms)
        self.joint_velocity: list[np.ndarray | None] = [None] * len(self.arms)  # feedforward along a path
        self.grip = [a.gripper_open.copy() for a in self.arms]
        self.carrying = [False] * len(self.arms)  # OSC integral term on (a held part's weight)
        self.part_geoms = [np.flatnonzero(scene.geom_part == p) for p in range(len(scene.part_names))]
        self.monitor = FailureMonitor(self.m, self.arms, scene.part_body_ids, scene.part_names, cfg.slip_tolerance)
        self.arm_of_geom = self.monitor.arm_of_geom
        # A copy of the model for planning, with a margin on every arm geom so that near misses
        # between arms are reported as contacts (see grasping.Planner); the scene keeps it.
        arm_geoms = np.concatenate([a.geoms for a in self.arms])
        self.plan_model = scene.margin_model(arm_geoms, max(cfg.arm_clearance, 0.0))
        self.plan_data = mujoco.MjData(self.plan_model)

    def planning_copy(self, stream: int) -> "EpisodeSim":
        """This episode's state for trying plans that will not be executed (which of several contact
        tuples can be planned): the same simulation and belief, read only, but its own random stream
        (``stream``), planning data and plan bookkeeping, so that the episode goes on as if the
        trials had never been made (its replay from the chosen tuple alone is exact)."""
        import copy

        c = copy.copy(self)
        c.rng = np.random.default_rng([self.cfg.seed, 0x5EED, 1 + stream])
        c.scratch, c.plan_data = mujoco.MjData(self.m), mujoco.MjData(self.plan_model)
        c.held, c.final_posture, c.lift_posture = dict(self.held), dict(self.final_posture), dict(self.lift_posture)
        c.plan_seconds, c.events, c.observer = 0.0, [], None
        return c

    # --- events -------------------------------------------------------------------------------
    def mark(self, phase: str, detail: str = "") -> None:
        self.events.append((float(self.d.time), phase, detail))
        if self.observer is not None:
            self.observer.on_event(float(self.d.time), phase, detail)

    # --- simulation ---------------------------------------------------------------------------
    def step(self, n_control: int) -> None:
        """Advance ``n_control`` control periods holding the current targets, checking for failures
        after every period."""
        cfg, m, d = self.cfg, self.m, self.d
        for _ in range(n_control):
            mujoco.mj_fullM(m, self.M_full, d.qM)  # once per period, shared by the arms
            for k, a in enumerate(self.arms):
                if self.joint_target[k] is not None:
                    d.ctrl[a.actuators] = self.osc[k].joint_torques(d, self.joint_target[k], M_full=self.M_full,
                                                                    qd_target=self.joint_velocity[k])
                else:
                    d.ctrl[a.actuators] = self.osc[k].torques(d, self.targets[k], self.posture[k], M_full=self.M_full,
                                                              dt=self.dt if self.carrying[k] else 0.0,
                                                              kp_null=self.posture_gain[k],
                                                              target_twist=self.target_twist[k])
                d.ctrl[a.gripper_actuators] = self.grip[k]
            try:
                mujoco.mj_step(m, d, nstep=cfg.control_every)
            except mujoco.FatalError as e:  # e.g. a mesh pair with more contacts than MuJoCo allows
                raise EpisodeFailure("diverged", f"MuJoCo stopped at t = {d.time:.3f} s: {e}") from None
            self.steps += cfg.control_every
            self.periods += 1
            if self.observer is not None:
                self.observer.on_period(self)
            self.monitor.check(d)
            if cfg.record_every and self.periods % cfg.record_every == 0:
                self.trajectory.append((float(d.time), self.scene.part_poses(d),
                                        np.stack([site_pose(d, a.site) for a in self.arms])))
            if d.time > cfg.max_sim_seconds:
                raise EpisodeFailure("timeout", f"simulated time exceeded {cfg.max_sim_seconds} s")

    def run_for(self, seconds: float) -> None:
        self.step(max(1, int(round(seconds / self.dt))))

    def converge(self, group: list[int], pos_tol: float = 0.003, rot_tol: float = 0.03,
                 max_seconds: float = 2.0) -> None:
        """Hold the targets until every arm of ``group`` is on its target (or ``max_seconds``)."""
        for _ in range(int(max_seconds / 0.05)):
            errs = [pose_error(self.targets[k], site_pose(self.d, self.arms[k].site)) for k in group]
            if all(norm(e[:3]) < pos_tol and norm(e[3:]) < rot_tol for e in errs):
                return
            self.run_for(0.05)

    def follow_joint_path(self, k: int, times: np.ndarray, qs: np.ndarray) -> None:
        """Track arm k's timed joint path [T, 7] (position and velocity), then hold its end with OSC.

        The path's clock slows down while the arm lags behind it (:func:`path_rate`): a joint at its
        torque limit -- a Sawyer wrist carrying the hand through a fast corner -- would otherwise fall
        up to 0.4 rad behind and cut across space the planner never checked. Clock time lost
        waiting is bounded (the path's duration plus ``PATH_WAIT_SECONDS``, then the end is
        commanded, as without the wait); while the arm keeps up the clock is the plain ``i dt``."""
        arm = self.arms[k]
        end = times[-1]
        waited, i = 0.0, 0  # clock time the path has been held back, control periods so far
        while True:
            t = i * self.dt - waited
            if t >= end or waited > end + PATH_WAIT_SECONDS:
                break
            q, qd = _interp_path(times, qs, t)
            rate = 1.0 if i == 0 else path_rate(float(np.abs(self.joint_target[k] - self.d.qpos[arm.qpos]).max()))
            self.joint_target[k], self.joint_velocity[k] = q, qd * rate
            self.step(1)
            waited += (1.0 - rate) * self.dt
            i += 1
        self.joint_target[k], self.joint_velocity[k] = _interp_path(times, qs, end)
        self.step(1)
        self.joint_velocity[k] = None
        self.run_for(0.3)
        self.joint_target[k] = None
        self.posture[k] = qs[-1]
        self.targets[k] = site_pose(self.d, self.arms[k].site)

    # --- grasps -------------------------------------------------------------------------------
    def hold(self, k: int, part: int) -> None:
        """Arm k now holds ``part``: its target is where the grasp settled, and slip is watched."""
        self.held[k] = part
        self.targets[k] = site_pose(self.d, self.arms[k].site)
        self.carrying[k] = True
        self.osc[k].reset_integral()
        self.monitor.watch_slip(self.held, self.d)

    def rewatch_slip(self) -> None:
        """Measure slip from here on (a move starts from where the grasps are now)."""
        self.monitor.watch_slip(self.held, self.d)

    def finger_contacts(self, k: int) -> list[set[int]]:
        """The geoms finger 1 and finger 2 of arm k touch now."""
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

    def fingers_moving(self, k: int, speed: float = 0.005) -> bool:
        return bool(np.abs(self.d.qvel[self.arms[k].finger_joints_dof]).max(initial=0.0) > speed)

    # --- kinematics on the scratch data -------------------------------------------------------
    def fk(self, k: int, q: np.ndarray) -> np.ndarray:
        self.scratch.qpos[:] = self.d.qpos
        self.scratch.qpos[self.arms[k].qpos] = q
        mujoco.mj_kinematics(self.m, self.scratch)
        return site_pose(self.scratch, self.arms[k].site)

    def set_plan_fingers(self, data: mujoco.MjData, k: int, ctrl: np.ndarray) -> None:
        set_fingers(self.m, data, self.arms[k], ctrl)

    # --- perception ---------------------------------------------------------------------------
    def perceive(self, reason: str) -> None:
        """Estimate the object's configuration now (a phase boundary); a no-op for a live (oracle)
        perception, and when an estimate was made at this very simulated time already."""
        if self.perception.live or self.perceived_at == float(self.d.time):
            return
        adr = self.scene.object_qpos_adr
        q = check_object_qpos(self.perception.object_qpos(self, reason), len(adr), reason)
        seen = self._seen
        seen.qpos[:] = self.d.qpos
        seen.qpos[adr] = q
        mujoco.mj_kinematics(self.m, seen)
        mujoco.mj_comPos(self.m, seen)  # subtree_com (object_com)
        self.perceived_at = float(self.d.time)
        self.perceptions.append((self.perceived_at, reason, q.copy(), self.d.qpos[adr].copy()))

    def track(self, parts: list[int], start: bool = False) -> None:
        """During an approach on ``parts``, one of which does not rest on the table (it hangs from a
        lifted part and may have swung since the group planned): estimate again at the approach's
        ``start``, and then every ``track_period`` s (None: not again). Oracle: live already."""
        if self.perception.live or self.perceived_at is None or all(self.part_on_table(p) for p in parts):
            return
        period = self.perception.track_period
        if start:
            self.perceive("approach")
        elif period and float(self.d.time) - self.perceived_at >= period:
            self.perceive("track")

    @property
    def seen(self) -> mujoco.MjData:
        """The object as the controller knows it (``d`` itself with the oracle); an estimating
        perception must have been asked (``perceive``) before the controller reads it."""
        if self.perceived_at is None and not self.perception.live:
            raise RuntimeError("no estimate of the object yet: EpisodeSim.perceive comes before planning")
        return self._seen

    def perceived_part_poses(self) -> np.ndarray:
        """[P, 4, 4] the part poses the controller believes (the simulation's with the oracle)."""
        return self.scene.part_poses(self.seen)

    def perceived_joints(self) -> np.ndarray:
        """[J] the object's joint values the controller believes."""
        return self.scene.object_joints(self.seen)

    def believed_qpos(self) -> np.ndarray:
        """[nq] the arms' measured joints with the object as perceived (oracle: ``d.qpos`` itself)."""
        if self.perception.live:
            return self.d.qpos
        q = self.d.qpos.copy()
        adr = self.scene.object_qpos_adr
        q[adr] = self.seen.qpos[adr]
        return q

    # --- measurements -------------------------------------------------------------------------
    def true_part_poses(self) -> np.ndarray:
        """[P, 4, 4] the simulated part poses: for measuring outcomes, never for control."""
        return self.scene.part_poses(self.d)

    def site_in_part(self, k: int, part: int) -> np.ndarray:
        """[4, 4] arm k's grip site in ``part``'s (perceived) frame, now."""
        return matmul(inv_pose(self.perceived_part_poses()[part]), site_pose(self.d, self.arms[k].site))

    def part_on_table(self, part: int, tol: float = 0.01) -> bool:
        """Whether ``part``'s lowest collision vertex (perceived) is within ``tol`` of the table top."""
        return self._lowest_vertex(part) <= self.scene.table_top_z + tol

    def _lowest_vertex(self, part: int) -> float:
        v = self.hull_vertices([part])
        return float(v[:, 2].min()) if len(v) else np.inf

    def hull_vertices(self, parts: list[int] | None = None) -> np.ndarray:
        """[V, 3] world vertices of the collision hulls of ``parts`` (all parts: None), as perceived now."""
        m, d = self.m, self.seen
        out = []
        for p in range(len(self.part_geoms)) if parts is None else parts:
            for g in self.part_geoms[p]:
                mid = m.geom_dataid[g]
                if mid < 0:
                    continue
                v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]].astype(float)
                R = d.geom_xmat[g].reshape(3, 3)
                out.append((v[:, None, :] * R[None, :, :]).sum(-1) + d.geom_xpos[g])  # R v + x, no BLAS
        return np.concatenate(out) if out else np.zeros((0, 3))

    def object_com(self) -> tuple[np.ndarray, float]:
        """([3] centre of mass, total mass) of the object, as perceived now."""
        root = self.scene.part_body_ids[0]
        return self.seen.subtree_com[root].copy(), float(self.m.body_subtreemass[root])


def timed_path(path: list[np.ndarray], speed: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(times [T], configurations [T, 7]) along a joint path, each segment as fast as the slowest
    joint allows at ``speed`` rad/s (a scalar, or [7] per joint)."""
    qs = np.asarray(path)
    seg = (np.abs(np.diff(qs, axis=0)) / speed).max(axis=1) if len(qs) > 1 else np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.maximum(seg, 1e-3))]), qs


# Lag (the largest joint's distance from its path target, rad) at which the path clock starts to
# slow down, and at which it stops; tracking a 1 rad/s path lags ~0.02-0.05 rad on a free arm.
PATH_LAG_SLOW, PATH_LAG_STOP = 0.08, 0.15
PATH_WAIT_SECONDS = 2.0  # a path is held back at most its own duration plus this much (s)


def path_rate(lag: float) -> float:
    """Speed of a joint path's clock, in [0, 1], for an arm ``lag`` rad behind its target: 1 up to
    ``PATH_LAG_SLOW``, falling linearly to 0 at ``PATH_LAG_STOP`` (the target waits for the arm)."""
    return min(1.0, max(0.0, (PATH_LAG_STOP - lag) / (PATH_LAG_STOP - PATH_LAG_SLOW)))


def _interp_path(times: np.ndarray, qs: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(configuration [7], velocity [7]) at time t along a piecewise-linear timed path."""
    if t >= times[-1]:
        return qs[-1], np.zeros(qs.shape[1])
    i = int(np.searchsorted(times, t, side="right")) - 1
    s = (t - times[i]) / (times[i + 1] - times[i])
    return (1 - s) * qs[i] + s * qs[i + 1], (qs[i + 1] - qs[i]) / (times[i + 1] - times[i])
