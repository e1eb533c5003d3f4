"""The episode runner on real physics: successes per robot and object, outcomes and their causes,
determinism, failures caught when they happen, and no shortcuts (no equality constraints, nothing
but actuator commands moves the simulation after placement)."""

import dataclasses
import json

import mujoco
import numpy as np
import pytest
from typer.testing import CliRunner

from vmao_data.cli import app
from vmao_data.control import (ContactTuple, EpisodeConfig, EpisodeFailure, demo_contacts, grasp_groups, plannable,
                               run_episode)
from vmao_data.control.sim import EpisodeSim
from vmao_data.scene import SceneConfig, build_scene

# Scenes and seeds whose seed demos succeed with the current controller (checked by the tests).
GOOD = dict(asset="pliers_a", robot="sawyer", seed=2)


def scene_of(assets, asset, robot, seed, arms=2):
    return build_scene(SceneConfig(asset=asset, assets_dir=assets, robot=robot, n_arms=arms, seed=seed))


@pytest.fixture(scope="module")
def good_scene(catalog_assets):
    return scene_of(catalog_assets, GOOD["asset"], GOOD["robot"], GOOD["seed"])


class Recorder:
    """Observer: the commands of every control period, the final state, and the phases."""

    def __init__(self):
        self.ctrl, self.phases, self.arm_contact_times = [], [], []
        self.site_at_close = {}

    def on_period(self, sim):
        self.ctrl.append(sim.d.ctrl.copy())
        self.qpos = sim.d.qpos.copy()
        self.steps = sim.cfg.control_every
        g = sim.d.contact.geom[:sim.d.ncon]
        owner = sim.arm_of_geom[g] if len(g) else np.zeros((0, 2), int)
        if len(g) and ((owner[:, 0] >= 0) & (owner[:, 1] >= 0) & (owner[:, 0] != owner[:, 1])).any():
            self.arm_contact_times.append(float(sim.d.time))
        if self.phases and self.phases[-1] == "close" and not self.site_at_close:
            for k in range(len(sim.arms)):
                self.site_at_close[k] = (sim.d.site_xpos[sim.arms[k].site].copy(),
                                         sim.d.site_xmat[sim.arms[k].site].reshape(3, 3).copy())

    def on_event(self, t, phase, detail):
        self.phases.append(phase)


def assert_reached_by_physics(scene, out):
    assert scene.model.neq == 0  # no weld or equality constraint anywhere in the scene
    assert out.success and out.cause == "success", (out.cause, out.detail)
    # success is read from the simulated object state: errors against the goal within tolerance
    assert (out.part_errors[:, 0] <= 0.02).all() and (np.degrees(out.part_errors[:, 1]) <= 10).all()
    assert (np.degrees(out.joint_errors) <= 5).all()
    # the object really moved: the goal is lifted 0.1-0.2 m off the table (paper profile)
    start, goal = scene.initial.part_poses, scene.goal.part_poses
    assert min(g[2, 3] - s[2, 3] for s, g in zip(start, goal)) > 0.05
    for P, G in zip(out.final_part_poses, goal):
        assert np.linalg.norm(P[:3, 3] - G[:3, 3]) <= 0.02


def test_grasp_orders_as_part_groups():
    assert grasp_groups("sequential", 3) == [[0], [1], [2]]
    assert grasp_groups("parallel", 3) == [[0, 1, 2]]
    assert grasp_groups("sequential-parallel", 3) == [[0], [1, 2]]
    with pytest.raises(ValueError, match="unknown grasp order 'zigzag'"):
        grasp_groups("zigzag", 2)


def replay(scene, rec) -> np.ndarray:
    """The final qpos of stepping the initial state with the recorded commands only."""
    d = scene.reset()
    for c in rec.ctrl:
        d.ctrl[:] = c
        mujoco.mj_step(scene.model, d, nstep=rec.steps)
    return d.qpos


@pytest.mark.parametrize("asset,robot,seed", [("pliers_a", "sawyer", 2), ("pliers_b", "panda", 0)])
def test_a_pliers_episode_per_robot_succeeds(catalog_assets, asset, robot, seed):
    scene = scene_of(catalog_assets, asset, robot, seed)
    rec = Recorder()
    out = run_episode(scene, demo_contacts(scene, seed, "sequential"), EpisodeConfig(order="sequential", seed=seed),
                      observer=rec)
    assert_reached_by_physics(scene, out)
    # sequential: the first arm lifts the root part before the second plans and grasps the other part
    phases = [p for _, p, _ in out.events]
    assert phases[:4] == ["transit", "approach", "close", "lift"] and "move" in phases and phases[-1] == "end"
    # nothing but the actuator commands moved the simulation: replaying them gives the same bits
    np.testing.assert_array_equal(replay(scene, rec), rec.qpos)


def test_a_laptop_episode_pinches_the_overhanging_base_first(catalog_assets):
    scene = scene_of(catalog_assets, "laptop_a", "sawyer", 0)
    contacts = demo_contacts(scene, 0, "sequential")
    base = [k for k, c in enumerate(contacts) if c.part == 0][0]
    rec = Recorder()
    out = run_episode(scene, contacts, EpisodeConfig(order="sequential", seed=0), observer=rec)
    assert_reached_by_physics(scene, out)
    pos, R = rec.site_at_close[base]
    assert pos[0] < -scene.cfg.table_size[0] / 2  # beyond the robot-side table edge: the overhang
    assert abs(R[2, 2]) < 0.3  # approached horizontally (grip-site z is the approach axis)
    assert abs(R[2, 0]) > 0.9  # closing top and bottom (grip-site x is the closing axis)
    np.testing.assert_array_equal(replay(scene, rec), rec.qpos)


@pytest.mark.parametrize("asset,robot,seed,phase", [
    # laptop_c / Sawyer, seed 1: with the base tilted up, the screen's hand would meet the table or
    # the screen; the first arm lowers the object.
    ("laptop_c", "sawyer", 1, "lower"),
    # pliers_b / Panda, seed 1: at the lift's height the second hand finds no usable grasp (21 cm
    # wide hands on neighbouring handles); the first arm raises the pliers, which hang free.
    ("pliers_b", "panda", 1, "raise"),
])
def test_a_later_grasp_planned_again_after_moving_the_object_succeeds(catalog_assets, asset, robot, seed, phase):
    """Sequential: the second group finds no usable grasp where the lift left the object; the first
    arm moves it (``phase``), the second plans again, grasps and the episode succeeds."""
    scene = scene_of(catalog_assets, asset, robot, seed)
    rec = Recorder()
    out = run_episode(scene, demo_contacts(scene, seed, "sequential"), EpisodeConfig(order="sequential", seed=seed),
                      observer=rec)
    assert_reached_by_physics(scene, out)
    phases = [p for _, p, _ in out.events]
    assert phases[:6] == ["transit", "approach", "close", "lift", "hold", phase]
    assert ("lower" in phases) == (phase == "lower")  # a raise that lets the next group plan ends the moving
    assert phases.index(phase) < phases.index("transit", 1) and "move" in phases
    np.testing.assert_array_equal(replay(scene, rec), rec.qpos)


def test_a_three_stick_episode_succeeds(catalog_assets):
    scene = scene_of(catalog_assets, "three_sticks", "sawyer", 0, arms=3)
    out = run_episode(scene, demo_contacts(scene, 0, "sequential"), EpisodeConfig(order="sequential", seed=0))
    assert_reached_by_physics(scene, out)
    assert [p for _, p, _ in out.events].count("lift") == 2  # two groups lift before the last grasps


def test_same_seed_same_episode_state_by_state(good_scene):
    contacts = demo_contacts(good_scene, GOOD["seed"], "sequential")
    cfg = EpisodeConfig(order="sequential", seed=GOOD["seed"], record_every=10)
    a = run_episode(good_scene, contacts, cfg)
    b = run_episode(good_scene, contacts, cfg)
    assert a.success and a.cause == b.cause and a.sim_steps == b.sim_steps and a.events == b.events
    assert len(a.trajectory) > 100
    for (ta, pa, ga), (tb, pb, gb) in zip(a.trajectory, b.trajectory, strict=True):
        assert ta == tb
        np.testing.assert_array_equal(pa, pb)
        np.testing.assert_array_equal(ga, gb)
    np.testing.assert_array_equal(a.final_part_poses, b.final_part_poses)


def test_arm_contact_is_caught_in_the_period_it_happens(good_scene):
    """Two arms swung into each other within one long ``step`` call: the failure comes from the
    first control period with an arm-arm contact, not from the end of the window."""
    sim = EpisodeSim(good_scene, EpisodeConfig(seed=0), observer=(rec := Recorder()))
    start = [sim.d.qpos[a.qpos].copy() for a in sim.arms]
    for k, a in enumerate(sim.arms):  # both base joints turn towards the other arm
        q = start[k].copy()
        q[0] = 1.3 if a.base_pos[1] < 0 else -1.3
        sim.joint_target[k] = q
    with pytest.raises(EpisodeFailure) as e:
        sim.step(int(3.0 / sim.dt))
    assert e.value.cause == "arms_collided"
    assert rec.arm_contact_times and sim.d.time == pytest.approx(rec.arm_contact_times[0])
    assert sim.d.time < 2.5 and e.value.contacts and {"geom1", "geom2", "pos", "dist"} <= set(e.value.contacts[0])


def test_tuple_off_the_part_gives_grasp_missed(good_scene):
    contacts = demo_contacts(good_scene, GOOD["seed"])
    # lift arm 0's contact points 5 cm above the part: the fingers close on air
    c = contacts[0]
    R = good_scene.initial.part_poses[c.part][:3, :3]
    up = R.T @ np.array([0.0, 0.0, 0.05])
    contacts[0] = ContactTuple(c.part, np.asarray(c.finger1) + up, np.asarray(c.finger2) + up)
    out = run_episode(good_scene, contacts, EpisodeConfig(order="parallel", seed=0))
    assert out.cause == "grasp_missed", (out.cause, out.detail)
    assert "touches ['nothing']" in out.detail and not out.success


def test_unreachable_tuple_gives_ik_failed(good_scene):
    contacts = demo_contacts(good_scene, 0)
    c = contacts[0]
    far = np.array([0.0, 2.0, 0.0])  # 2 m away along the part's own axis: out of every arm's reach
    contacts[0] = ContactTuple(c.part, np.asarray(c.finger1) + far, np.asarray(c.finger2) + far)
    out = run_episode(good_scene, contacts, EpisodeConfig(order="sequential", seed=0))
    assert out.cause == "ik_failed", (out.cause, out.detail)


def test_plannable_tries_a_plan_and_leaves_the_episode_as_it_was(good_scene):
    """The evaluation screens a later group's draws by planning them (``plannable``); the screen must
    not change the episode: the same random stream, state and holds before and after, and an
    episode that screens its later group's contacts is the episode that does not."""
    contacts = demo_contacts(good_scene, GOOD["seed"], "sequential")

    def unreachable(k):  # arm k's tuple 2 m away along its part's axis
        far, out = np.array([0.0, 2.0, 0.0]), list(contacts)
        out[k] = ContactTuple(contacts[k].part, np.asarray(contacts[k].finger1) + far,
                              np.asarray(contacts[k].finger2) + far)
        return out

    sim = EpisodeSim(good_scene, EpisodeConfig(order="sequential", seed=GOOD["seed"]))
    stream, qpos = sim.rng.bit_generator.state, sim.d.qpos.copy()
    assert plannable(sim, [0], contacts, [1]) is None
    failure = plannable(sim, [0], unreachable(0), [1])
    assert failure.cause == "ik_failed" and "arm0" in failure.detail
    assert sim.rng.bit_generator.state == stream and (sim.d.qpos == qpos).all()
    assert sim.held == {} and sim.plan_seconds == 0.0 and sim.events == []

    verdicts = []

    def screen(sim, g, group):
        verdicts.append(plannable(sim, group, contacts, []))
        verdicts.append(plannable(sim, group, unreachable(group[0]), []))
        return None

    cfg = EpisodeConfig(order="sequential", seed=GOOD["seed"])
    plain, screened = run_episode(good_scene, contacts, cfg), run_episode(good_scene, contacts, cfg, before_group=screen)
    assert len(verdicts) == 2 and verdicts[1] is not None  # the later group was reached and screened
    assert plain.success and screened.success
    assert plain.sim_steps == screened.sim_steps and (plain.final_part_poses == screened.final_part_poses).all()


def test_unreachable_goal_gives_no_usable_grasp(good_scene):
    goal = good_scene.goal
    far = goal.part_poses.copy()
    far[:, 1, 3] += 1.5  # the goal lies 1.5 m to the side: no arm reaches it with any grasp
    scene = dataclasses.replace(good_scene, goal=dataclasses.replace(goal, part_poses=far))
    out = run_episode(scene, demo_contacts(scene, GOOD["seed"]), EpisodeConfig(order="parallel", seed=GOOD["seed"]))
    assert out.cause == "no_path", (out.cause, out.detail)
    assert "goal out of reach with this grasp" in out.detail


def test_goal_missed_by_the_motion_gives_goal_not_reached(good_scene):
    """The grasps hold and the arms move, but the requested accuracy exceeds what was driven."""
    out = run_episode(good_scene, demo_contacts(good_scene, GOOD["seed"], "sequential"),
                      EpisodeConfig(order="sequential", seed=GOOD["seed"], joint_tol_deg=0.01, pos_tol=1e-4))
    assert out.cause == "goal_not_reached", (out.cause, out.detail)
    assert "max part error" in out.detail


def test_execute_cli_json(catalog_assets, tmp_path):
    rrd = tmp_path / "ep.rrd"
    result = CliRunner().invoke(app, ["execute", "--asset", GOOD["asset"], "--robot", GOOD["robot"], "--seed",
                                      str(GOOD["seed"]), "--assets", str(catalog_assets), "--json", "--rrd", str(rrd)])
    assert result.exit_code == 0, result.output
    s = json.loads(result.stdout.strip().splitlines()[-1])
    assert s["success"] is True and s["cause"] == "success"
    assert s["manifest"]["seed"] == GOOD["seed"] and len(s["part_errors"]) == 2
    assert rrd.stat().st_size > 1000


def test_execute_cli_bad_input(catalog_assets, tmp_path):
    r = CliRunner().invoke(app, ["execute", "--asset", "spoon", "--assets", str(catalog_assets)])
    assert r.exit_code == 2 and "unknown asset 'spoon'" in r.output
    r = CliRunner().invoke(app, ["execute", "--asset", "pliers_a", "--order", "zigzag", "--assets", str(catalog_assets)])
    assert r.exit_code == 2 and "unknown grasp order 'zigzag'" in r.output
    bad = tmp_path / "c.json"
    bad.write_text('[{"part": "link_9", "finger1": [0, 0, 0], "finger2": [0, 0, 0.01]}]')
    r = CliRunner().invoke(app, ["execute", "--asset", "pliers_a", "--contacts", str(bad), "--assets",
                                 str(catalog_assets)])
    assert r.exit_code == 2 and "expected a list of 2 contact tuples" in r.output


# ---------------------------------------------------------------- bits independent of the CPU


def probe_scene_and_episode(assets_dir) -> str:
    """Build a scene and run a whole episode (what an exploration trial does besides its scan)."""
    scene = scene_of(assets_dir, GOOD["asset"], GOOD["robot"], GOOD["seed"])
    out = run_episode(scene, demo_contacts(scene, GOOD["seed"], "sequential"),
                      EpisodeConfig(order="sequential", seed=GOOD["seed"]))
    return out.cause


def test_scene_and_episode_call_no_blas(catalog_assets):
    """Placement, planning (IK, collision checks, RRT), OSC, OCAO and the failure checks: no
    OpenBLAS routine on the way, whose kernel (and summation order) differs by CPU."""
    from blasprobe import blas_calls

    assert blas_calls(probe_scene_and_episode, assets_dir=catalog_assets) == {}
