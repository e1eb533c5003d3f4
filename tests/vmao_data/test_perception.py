"""Perception in the loop: what the controller knows of the object comes from its perception.

The oracle (default) leaves episodes bit for bit as before perception was separated out; an
estimating perception moves the controller's grasps with its estimate; object qpos from part poses;
depth noise; the sampling mask from posed part models, not the renderer's segmentation."""

import hashlib

import numpy as np
import pytest

from vmao_data.control import EpisodeConfig, demo_contacts, run_episode
from vmao_data.control.grasp_planning import GraspPlanner
from vmao_data.control.linalg import matmul
from vmao_data.control.perception import ObjectGeometry, OraclePerception
from vmao_data.control.sim import EpisodeSim
from vmao_data.scan import CanonicalCloud, ScanConfig, model_labels, scan_scene
from vmao_data.scene import SceneConfig, build_scene

SEED = 1  # pliers_b, Sawyer, sequential: its seed-demo episode succeeds


@pytest.fixture(scope="module")
def pliers(catalog_assets):
    return build_scene(SceneConfig(asset="pliers_b", assets_dir=catalog_assets, robot="sawyer", seed=SEED))


def fingerprint(o) -> str:
    h = hashlib.sha256()
    for t, P, S in o.trajectory:
        h.update(np.float64(t).tobytes())
        h.update(np.ascontiguousarray(P).tobytes())
        h.update(np.ascontiguousarray(S).tobytes())
    h.update(o.final_part_poses.tobytes())
    h.update(o.final_joints.tobytes())
    h.update(o.part_errors.tobytes())
    h.update(repr(o.events).encode())
    h.update(repr((o.success, o.cause, o.detail, o.sim_steps)).encode())
    return h.hexdigest()


class Offset:
    """A perception that reports the true object moved by ``delta`` [3] (m): a known estimate error."""

    live = False
    track_period = None

    def __init__(self, delta):
        self.delta = np.asarray(delta, float)
        self.calls = []

    def object_qpos(self, sim, reason):
        q = sim.d.qpos[sim.scene.object_qpos_adr].copy()
        q[:3] += self.delta
        self.calls.append(reason)
        return q


def test_oracle_perception_leaves_a_seed_demo_episode_as_it_was(pliers):
    contacts = demo_contacts(pliers, 0, "sequential")
    cfg = EpisodeConfig(order="sequential", seed=SEED, record_every=5)
    default = run_episode(pliers, contacts, cfg)
    oracle = run_episode(pliers, contacts, cfg, perception=OraclePerception())
    assert default.success and default.cause == "success"
    # Bit for bit: when perception was separated out, this fingerprint equalled that of the
    # controller before it (main 0c4b8ff, run from ``git archive``); the dataset records
    # (``verify-record`` in tests/vmao_data/test_pipeline.py) re-run exploration through the oracle.
    assert fingerprint(default) == fingerprint(oracle)
    assert len(default.trajectory) > 100 and default.perceptions == [] and oracle.perceptions == []
    for (ta, pa, ga), (tb, pb, gb) in zip(default.trajectory, oracle.trajectory, strict=True):
        assert ta == tb
        np.testing.assert_array_equal(pa, pb)
        np.testing.assert_array_equal(ga, gb)
    assert default.events == oracle.events and default.sim_steps == oracle.sim_steps


def test_object_qpos_from_part_poses_inverts_forward_kinematics(pliers):
    geo = ObjectGeometry(pliers)
    d = pliers.reset()
    truth = pliers.part_poses(d)
    q = geo.qpos(truth)
    np.testing.assert_allclose(q[7:], d.qpos[pliers.object_qpos_adr[7:]], atol=1e-9)
    np.testing.assert_allclose(geo.part_poses(q), truth, atol=1e-9)
    # another joint value: a child part turned about its hinge by 0.2 rad is read back as such
    q2 = q.copy()
    q2[7] += 0.2
    np.testing.assert_allclose(geo.qpos(geo.part_poses(q2))[7:], q2[7:], atol=1e-9)


def test_the_planned_grasp_moves_with_the_perceived_pose(pliers):
    """The grasp planner plans on the perceived object: with an estimate 6 mm off the truth, the
    planned grasp puts the pads' centre over the contacts' midpoint *as perceived*, 6 mm from where
    the oracle's puts it (on the true midpoint); the truth is not read."""
    delta = np.array([0.0, 0.006, 0.0])
    contacts = demo_contacts(pliers, 0, "sequential")
    k = 0
    true_mid = np.mean(contacts[k].world(pliers.initial.part_poses[contacts[k].part]), axis=0)
    pads = {}
    for name, perception in (("oracle", None), ("offset", Offset(delta))):
        sim = EpisodeSim(pliers, EpisodeConfig(order="sequential", seed=SEED), perception=perception)
        sim.run_for(sim.cfg.settle_seconds)
        if perception is not None:  # no estimate yet: nothing to plan on (never the truth instead)
            with pytest.raises(RuntimeError, match="no estimate of the object yet"):
                GraspPlanner(sim)
        sim.perceive("test")
        plan = GraspPlanner(sim).plan_group([k], contacts, [1])[k]
        T = matmul(sim.perceived_part_poses()[plan.part], plan.grasp_in_part)  # the planned grasp, world
        pads[name] = T[:3, 3] - T[:3, 2] * sim.arms[k].pad_offset
        seen_mid = np.mean(contacts[k].world(sim.perceived_part_poses()[contacts[k].part]), axis=0)
        # across the table (on the table the height is the fingers' clearance over it, not the contacts')
        np.testing.assert_allclose(pads[name][:2], seen_mid[:2], atol=1e-9)
        if perception is not None:
            t, reason, seen, true = sim.perceptions[-1]
            np.testing.assert_allclose(seen[:3] - true[:3], delta, atol=1e-12)
            np.testing.assert_allclose(sim.perceived_part_poses()[:, :3, 3] - sim.true_part_poses()[:, :3, 3],
                                       np.tile(delta, (2, 1)), atol=1e-6)  # d.xpos: one physics step older
            assert perception.calls == ["test"]
    # the object settled by well under a millimetre since the initial state
    np.testing.assert_allclose(pads["oracle"][:2], true_mid[:2], atol=1e-3)
    np.testing.assert_allclose((pads["offset"] - pads["oracle"])[:2], delta[:2], atol=1e-9)


def test_an_estimating_perception_is_asked_at_phase_boundaries_only(pliers):
    """A whole episode on a perception 3 mm off: estimated before each group, each move and each
    correction (and while approaching the hanging part, at its low rate), not every period; the
    outcome is measured on the simulated object."""
    p = Offset([0.003, 0.0, 0.0])
    p.track_period = 0.25  # the evaluation's default is none (at the approach's start only)
    out = run_episode(pliers, demo_contacts(pliers, 0, "sequential"), EpisodeConfig(order="sequential", seed=SEED),
                      perception=p)
    reasons = [r for _, r, _, _ in out.perceptions]
    # the second group's approach closes on the hanging part: a rescan as it starts, then at 4 Hz
    assert reasons[:4] == ["group 0", "lift", "group 1", "approach"] and reasons.count("approach") == 1
    assert "move" in reasons and "correction" in reasons[reasons.index("move"):]
    assert reasons == p.calls
    periods = out.sim_steps // EpisodeConfig().control_every
    assert len(reasons) < 20 < periods / 50  # no rescan per control period
    tracked = [t for t, r, _, _ in out.perceptions if r == "track"]
    assert tracked and min(np.diff(tracked), default=1.0) >= 0.25 - 1e-9
    for _, _, seen, true in out.perceptions:
        np.testing.assert_allclose(seen[:3] - true[:3], [0.003, 0.0, 0.0], atol=1e-12)
    # the outcome is the simulation's: its errors are those of the final simulated state
    goal = pliers.goal.part_poses
    np.testing.assert_allclose(out.part_errors[:, 0], np.linalg.norm(out.final_part_poses[:, :3, 3] - goal[:, :3, 3],
                                                                      axis=1), atol=1e-12)


def test_a_group_plans_again_on_an_estimate_taken_after_the_reposition(catalog_assets):
    """pliers_b / Panda, seed 1, sequential: the second group finds no usable grasp at the lift's
    height, the first arm raises the pliers 10 cm, and the second group plans again on an estimate
    taken once the raise is over, not on the one from before it (its hand went for the pliers where
    they had been: pliers_b sequential runs 6 and 26 of the paper-small evaluation)."""
    scene = build_scene(SceneConfig(asset="pliers_b", assets_dir=catalog_assets, robot="panda", seed=1))
    out = run_episode(scene, demo_contacts(scene, 1, "sequential"), EpisodeConfig(order="sequential", seed=1),
                      perception=Offset([0.0, 0.0, 0.0]))
    assert out.success, (out.cause, out.detail)
    events = [(t, phase) for t, phase, _ in out.events]
    raised = next(i for i, (_, phase) in enumerate(events) if phase == "raise")
    assert events[raised + 1][1] == "hold" and events[raised + 2][1] == "transit"
    planned_on = max(t for t, _, _, _ in out.perceptions if t <= events[raised + 2][0])
    assert planned_on >= events[raised + 1][0]


def test_a_failing_perception_ends_the_episode_as_perception_failed(pliers):
    from vmao_data.control import EpisodeFailure

    class Blind:
        live, track_period = False, None

        def object_qpos(self, sim, reason):
            raise EpisodeFailure("perception_failed", f"{reason}: nothing registered")

    class Garbage(Blind):
        def object_qpos(self, sim, reason):
            return np.full(3, np.nan)

    for p, detail in ((Blind(), "group 0: nothing registered"), (Garbage(), "object qpos of shape (3,)")):
        out = run_episode(pliers, demo_contacts(pliers, 0, "sequential"), EpisodeConfig(seed=SEED), perception=p)
        assert out.cause == "perception_failed" and detail in out.detail and not out.success


def test_depth_noise_changes_the_scan_and_zero_keeps_it(pliers):
    base = ScanConfig(width=160, height=120, n_points=1024)
    ref = scan_scene(pliers, base)
    zero = scan_scene(pliers, ScanConfig(width=160, height=120, n_points=1024, depth_noise=0.0))
    for k in ("xyz", "rgb", "part", "affordance", "from_mesh"):
        assert getattr(zero, k).tobytes() == getattr(ref, k).tobytes()
    noisy = [scan_scene(pliers, ScanConfig(width=160, height=120, n_points=1024, depth_noise=0.003)) for _ in range(2)]
    assert noisy[0].xyz.tobytes() == noisy[1].xyz.tobytes()  # seeded
    assert noisy[0].xyz.tobytes() != ref.xyz.tobytes()
    # the camera points of the table top scatter by about the noise (they lie at its height without it)
    top = pliers.table_top_z
    table = lambda s: s.xyz[(s.part < 0) & (np.abs(s.xyz[:, 2] - top) < 0.02)][:, 2]  # noqa: E731
    assert np.std(table(ref)) < 5e-4 and 0.001 < np.std(table(noisy[0])) < 0.006
    with pytest.raises(Exception, match="depth_noise"):
        ScanConfig(depth_noise=-0.001)


def test_the_estimated_mask_comes_from_the_posed_models_not_the_segmentation(pliers):
    """Labels from the ICP-posed part models, on a scan whose renderer labels are blanked out,
    agree with the renderer's segmentation on > 90 % of the object's points."""
    from vmao_data.pose_estimation import ICPEstimator

    geo = ObjectGeometry(pliers)
    believed = {}

    def estimate(camera_scan):
        est = ICPEstimator().estimate(camera_scan, pliers.asset)
        believed["poses"] = geo.part_poses(geo.qpos(np.stack([est[n] for n in pliers.part_names])))
        return believed["poses"]

    scan = scan_scene(pliers, ScanConfig(width=320, height=240, n_points=2048), mesh_poses=estimate)
    err = np.linalg.norm(believed["poses"][:, :3, 3] - scan.part_poses[:, :3, 3], axis=1)
    assert 0 < err.max() < 0.01  # an estimate, not the truth, and within a centimetre
    np.testing.assert_array_equal(scan.mesh_poses, believed["poses"])  # mesh points merged at the estimate
    truth_part, truth_aff = scan.part.copy(), scan.affordance.copy()
    scan.part[:] = -1  # the renderer's segmentation is not what the labels read
    scan.affordance[:] = False
    part, aff = model_labels(scan.xyz, believed["poses"], CanonicalCloud.load(pliers.asset))
    on_object = truth_part >= 0
    assert (part[on_object] == truth_part[on_object]).mean() > 0.9
    assert (aff[on_object] == truth_aff[on_object]).mean() > 0.9
    assert (part[~on_object] == -1).mean() > 0.9  # table points are off every posed model
    for i in range(len(pliers.part_names)):
        assert (aff & (part == i)).sum() > 20  # each part keeps an affordance region to sample in


def test_the_evaluations_estimates_are_deterministic(pliers, tmp_path):
    """Two samplers (ICP on the same noisy scan of the same state) give the same bits."""
    from pathlib import Path

    from vmao_data.evaluate import EvaluateConfig, _GroupSampler

    cfg = EvaluateConfig(checkpoint=Path("unused"), asset="pliers_b", out=tmp_path, depth_noise=0.002,
                         scan_points=1024, scan_width=240, scan_height=180)
    obs = []
    for _ in range(2):
        s = _GroupSampler(cfg, pliers, None, SEED)
        try:
            obs.append(s.observe())
        finally:
            s.close()
    a, b = obs
    assert a.qpos.tobytes() == b.qpos.tobytes() and a.scan.xyz.tobytes() == b.scan.xyz.tobytes()
    assert a.part.tobytes() == b.part.tobytes() and a.affordance.tobytes() == b.affordance.tobytes()
    e = a.errors(pliers.part_names, s.cloud)
    assert 0 < max(e["add_m"]) < 0.01 and max(e["rotation_deg"]) < 10  # 2 mm of depth noise, 1024 points
