"""The multi-arm scene: layout, arms, object placement on the table, goal ghost, determinism."""

import dataclasses

import mujoco
import numpy as np
import pytest

from vmao_data.errors import AssetError, VmaoError
from vmao_data.scene import SceneConfig, SceneError, SceneTemplate, build_scene


@pytest.fixture(scope="module")
def sawyer2(catalog_assets):
    return build_scene(SceneConfig(asset="pliers_a", assets_dir=catalog_assets, robot="sawyer", n_arms=2, seed=3))


@pytest.fixture(scope="module")
def panda3(catalog_assets):
    return build_scene(SceneConfig(asset="three_sticks", assets_dir=catalog_assets, robot="panda", n_arms=3, seed=1))


def lowest_collision_z(scene, data):
    m = scene.model
    low = np.inf
    for g in np.flatnonzero((scene.geom_part >= 0) & (m.geom_contype > 0)):
        mid = m.geom_dataid[g]
        v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
        low = min(low, float((v @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g])[:, 2].min()))
    return low


def heading(scene, data, arm):
    """Unit x axis of the arm's base body in the world (the direction the arm faces)."""
    return data.xmat[scene.model.body(arm.base_body).id].reshape(3, 3)[:, 0]


def test_two_arms_side_by_side_facing_the_table(sawyer2):
    """The paper profile: both arms behind the -x edge, 0.8 m apart, facing +x, turned out."""
    s, d = sawyer2, sawyer2.data
    assert len(s.arms) == 2 and s.cfg.profile == "paper"
    a, b = s.arms
    np.testing.assert_allclose(a.base_pos, [-0.56, -0.4, 0.912], atol=1e-6)
    np.testing.assert_allclose(b.base_pos, [-0.56, 0.4, 0.912], atol=1e-6)
    for arm in s.arms:
        np.testing.assert_allclose(heading(s, d, arm), [1, 0, 0], atol=1e-6)  # both face +x, the table
        assert arm.robot == "sawyer" and arm.gripper == "RethinkGripper"
        np.testing.assert_allclose(d.qpos[arm.qpos_adr], arm.init_qpos)
        # robosuite's neutral pose with the base joint turned out by 0.6 rad, away from the other arm
        assert abs(abs(arm.init_qpos[0]) - 0.6) < 1e-9
        eef = d.site_xpos[arm.eef_site_id]
        assert eef[2] > s.table_top_z + 0.15
        assert np.linalg.norm(eef[:2] - s.initial.part_poses[0][:2, 3]) > 0.15
    ya, yb = (d.site_xpos[arm.eef_site_id][1] for arm in s.arms)
    assert ya < -0.4 < 0.4 < yb  # turned outwards


def test_laptop_arms_stand_back(catalog_assets):
    s = build_scene(SceneConfig(asset="laptop_a", assets_dir=catalog_assets, seed=0))
    np.testing.assert_allclose([a.base_pos[0] for a in s.arms], [-0.81, -0.81], atol=1e-6)
    # no arm touches the object at the start (robosuite's neutral pose reaches over a laptop's screen)
    d = s.reset()
    for i in range(d.ncon):
        g1, g2 = d.contact.geom[i]
        assert not (s.geom_part[g1] >= 0 and s.geom_part[g2] < 0 and g2 != s.table_geom_id)
        assert not (s.geom_part[g2] >= 0 and s.geom_part[g1] < 0 and g1 != s.table_geom_id)


def test_tabletop_profile_keeps_the_old_layout(catalog_assets):
    s = build_scene(SceneConfig(asset="pliers_a", assets_dir=catalog_assets, seed=3, profile="tabletop"))
    np.testing.assert_allclose([a.base_pos[1] for a in s.arms], [-0.25, 0.25], atol=1e-6)
    T0, G = s.initial.object_pose, s.goal.object_pose
    assert abs(T0[0, 3]) <= 0.08 and abs(T0[1, 3]) <= 0.08
    assert G[2, 3] == pytest.approx(T0[2, 3], abs=0.01)  # the goal stays on the table
    with pytest.raises(SceneError, match="unknown task profile 'mars'"):
        build_scene(SceneConfig(asset="pliers_a", assets_dir=catalog_assets, profile="mars"))


def test_finger_contact_model_and_coupled_fingers(sawyer2):
    """Gripper-object friction is the paper's 0.65 with a pyramidal cone for both robots (the finger
    geoms' priority), the fingers are geared together by a spring, no equality constraint."""
    m = sawyer2.model
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL and m.neq == 0
    for arm in sawyer2.arms:
        fingers = np.concatenate([arm.finger_geom_ids["left"], arm.finger_geom_ids["right"]])
        assert (m.geom_priority[fingers] == 1).all()
        np.testing.assert_allclose(m.geom_friction[fingers, 0], 0.65)
        t = m.tendon(f"gripper{arm.index}_finger_coupling").id
        assert m.tendon_stiffness[t] > 0 and m.tendon_lengthspring[t, 0] == 0
def test_arm_actuators_are_torque_motors_on_the_arm_joints(sawyer2):
    m = sawyer2.model
    for arm in sawyer2.arms:
        assert len(arm.joint_ids) == len(arm.actuator_ids) == 7
        assert list(m.actuator_trnid[arm.actuator_ids, 0]) == list(arm.joint_ids)
        assert np.all(m.actuator_trntype[arm.actuator_ids] == mujoco.mjtTrn.mjTRN_JOINT)
        assert np.all(m.actuator_biastype[arm.actuator_ids] == mujoco.mjtBias.mjBIAS_NONE)
        np.testing.assert_allclose(m.actuator_gainprm[arm.actuator_ids, 0], 1.0)
        assert np.all(m.actuator_ctrlrange[arm.actuator_ids, 1] > 0)
        # grippers keep robosuite's position actuators on the finger joints
        finger_joints = {m.jnt_qposadr[j] for j in m.actuator_trnid[arm.gripper_actuator_ids, 0]}
        assert finger_joints == set(arm.gripper_qpos_adr)
        assert np.all(m.actuator_biastype[arm.gripper_actuator_ids] == mujoco.mjtBias.mjBIAS_AFFINE)
        for side in ("left", "right"):
            names = [m.geom(g).name for g in arm.finger_geom_ids[side]]
            assert names == list(arm.finger_geoms[side]) and all(n.startswith(f"gripper{arm.index}_") for n in names)
        assert m.site(arm.eef_site_id).name == arm.eef_site == f"gripper{arm.index}_grip_site"
        np.testing.assert_array_equal(arm.dof_adr, m.jnt_dofadr[arm.joint_ids])


def test_third_arm_faces_the_other_way(panda3):
    s, d = panda3, panda3.data
    assert [a.robot for a in s.arms] == ["panda"] * 3 and s.arms[0].gripper == "PandaGripper"
    np.testing.assert_allclose(s.arms[2].base_pos[:2], [0.56, 0.0], atol=1e-6)
    np.testing.assert_allclose(heading(s, d, s.arms[2]), [-1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(heading(s, d, s.arms[0]), [1, 0, 0], atol=1e-6)
    assert len({int(a) for arm in s.arms for a in arm.actuator_ids}) == 21


@pytest.mark.parametrize("which", ["sawyer2", "panda3"])
def test_object_within_reach_of_every_arm(which, request):
    s = request.getfixturevalue(which)
    for config in (s.initial, s.goal):
        centre = config.part_poses[:, :3, 3].mean(0)
        for arm in s.arms:
            assert np.linalg.norm(arm.base_pos - centre) < 0.8


def test_object_rests_on_a_box_table_and_settles(sawyer2):
    s = sawyer2
    m = s.model
    assert m.geom_type[s.table_geom_id] == mujoco.mjtGeom.mjGEOM_BOX  # not a plane
    d = s.reset()
    assert abs(lowest_collision_z(s, d) - s.table_top_z) < 1e-5  # touching the top at the start
    before = s.part_poses(d)
    s.settle(d, 0.5)
    after = s.part_poses(d)
    assert np.abs(after[:, :3, 3] - before[:, :3, 3]).max() < 2e-3
    for A, B in zip(before, after):
        assert np.degrees(np.arccos(np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2, -1, 1))) < 2.0
    assert np.abs(d.qvel[s.object_dof_adr]).max() < 0.05
    table_contacts = [c for c in d.contact[:d.ncon]
                      if s.table_geom_id in (c.geom1, c.geom2) and max(s.geom_part[c.geom1], s.geom_part[c.geom2]) >= 0]
    assert len(table_contacts) >= 3
    for arm in s.arms:  # hold_arms kept them still
        assert np.abs(d.qpos[arm.qpos_adr] - arm.init_qpos).max() < 1e-3


def test_initial_and_goal_configurations(sawyer2):
    s, d = sawyer2, sawyer2.data
    ranges = np.array([j["range"] for j in s.asset["joints"]])
    for config in (s.initial, s.goal):
        assert config.part_poses.shape == (2, 4, 4) and config.joints.shape == (1,)
        assert np.all((config.joints >= ranges[:, 0]) & (config.joints <= ranges[:, 1]))
    # the data is the initial configuration
    np.testing.assert_allclose(d.qpos[s.object_qpos_adr], s.initial.qpos)
    np.testing.assert_allclose(s.part_poses(d), s.initial.part_poses, atol=1e-9)
    np.testing.assert_allclose(s.object_joints(d), s.initial.joints)
    assert not np.allclose(s.goal.joints, s.initial.joints)
    # resting: its lowest hull vertex on the table top
    assert abs(lowest_collision_z(s, s.reset()) - s.table_top_z) < 1e-5


def _yaw(T):
    return np.degrees(np.arctan2(T[1, 0], T[0, 0]))


def _angle(A, B):
    return np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1)))


@pytest.mark.parametrize("asset", ["pliers_b", "laptop_a"])
def test_paper_profile_placements_and_goals_stay_in_range(catalog_assets, asset):
    """Over many seeds: the paper environment's ranges (shared/DESIGN.md, "The paper's environment")."""
    first = build_scene(SceneConfig(asset=asset, assets_dir=catalog_assets, seed=0))
    yaw0 = np.degrees(first._placement.yaw0)
    closed, opened = first._placement.closed, first._placement.opened
    laptop = asset.startswith("laptop")
    for seed in range(24):
        s = first if seed == 0 else build_scene(SceneConfig(asset=asset, assets_dir=catalog_assets, seed=seed))
        T0, G = s.initial.object_pose, s.goal.object_pose
        dyaw = (_yaw(T0) - yaw0 + 180) % 360 - 180
        assert abs(dyaw) <= (7.5 if laptop else 15.0) + 1e-6
        # laptops turn about the middle of the base's front, which stays within +-0.1 m: the origin,
        # 12 cm behind it, moves by up to 12 cm x sin(7.5 deg) sideways
        ylim = 0.1 + (0.12 * np.sin(np.radians(7.5)) if laptop else 0.0)
        assert abs(T0[1, 3]) <= ylim + 1e-9 and abs(G[1, 3]) <= ylim + 1e-9
        open_share = (s.initial.joints - closed) / (opened - closed)
        goal_share = (s.goal.joints - closed) / (opened - closed)
        assert ((open_share >= 0.5 - 1e-9) & (open_share <= 1 + 1e-9)).all() if laptop else (
            (open_share >= -1e-9) & (open_share <= 1 + 1e-9)).all()
        assert (goal_share >= (0.5 if laptop else 0.0) - 1e-9).all() and (goal_share <= 1 + 1e-9).all()
        if laptop:  # the base's front overhangs the robot-side edge (x = -0.4) by 3-5 cm
            s._kin.forward(T0, s.initial.joints)
            lo, hi = s._kin.extent(0)
            assert -0.4 - 0.05 - 0.03 <= lo <= -0.4 - 0.02  # corners of a turned base reach a little further
            assert -0.35 <= T0[0, 3] <= -0.25
        else:
            assert abs(T0[0, 3]) <= 0.1 + 1e-9 and abs(G[0, 3]) <= 0.1 + 1e-9
        # the goal: lifted 0.1-0.2 m (or raised further to clear the table), turned 15 deg
        assert _angle(T0[:3, :3], G[:3, :3]) == pytest.approx(15.0, abs=1e-3)
        assert G[2, 3] - T0[2, 3] >= 0.1 - 1e-9
        g = s.reset()
        s.set_object(g, s.goal)
        low = lowest_collision_z(s, g)
        assert low >= s.table_top_z + 0.02 - 1e-6
        assert G[2, 3] - T0[2, 3] <= 0.2 + 1e-9 or abs(low - (s.table_top_z + 0.02)) < 1e-6


def test_three_sticks_do_not_lie_across_each_other(panda3):
    s = panda3
    for config in (s.initial, s.goal):
        s._kin.forward(config.object_pose, config.joints)
        assert s._placement._region_gap() >= 0.04


def test_three_sticks_goals_keep_each_stick_on_its_side(catalog_assets):
    """Paper profile, ``Placement.goal_same_side``: the goal's joints keep the signs of the initial
    ones (a held stick cannot pass over the stick below it), and still differ from them."""
    from vmao_data.scene import SceneTemplate

    template = SceneTemplate(SceneConfig(asset="three_sticks", assets_dir=catalog_assets, robot="sawyer", n_arms=3))
    moved = []
    for seed in range(12):
        s = template.place(seed)
        q0, q1 = s.initial.joints, s.goal.joints
        assert np.all(np.sign(q0) == np.sign(q1)) and np.all(q0 != 0)
        moved.append(np.abs(q1 - q0).max())
    assert np.median(moved) > np.radians(5)


def test_placement_without_valid_joints_is_refused(catalog_assets, monkeypatch):
    """Joint draws that never meet the profile's rules (here: grasp regions always touching) end in a
    SceneError naming the asset, profile and seed, not in an unchecked configuration."""
    import vmao_data.scene as scene_mod
    from vmao_data.scene import SceneError, SceneTemplate, TaskPlacement

    template = SceneTemplate(SceneConfig(asset="three_sticks", assets_dir=catalog_assets, robot="sawyer", n_arms=3))
    monkeypatch.setattr(scene_mod, "JOINT_DRAWS", 5)
    monkeypatch.setattr(TaskPlacement, "_region_gap", lambda self: 0.0)
    with pytest.raises(SceneError, match=r"seed 3: asset 'three_sticks', profile 'paper': no joint values in 5 "
                                         r"draws .* grasp regions 0\.\d+ m apart"):
        template.place(3)


def test_goal_ghost_is_translucent_static_and_collision_free(sawyer2):
    s, d = sawyer2, sawyer2.data
    m = s.model
    for i, b in enumerate(s.ghost_body_ids):
        assert m.body_jntnum[b] == 0 and m.body_parentid[b] == 0 and m.body_mocapid[b] == -1  # static world body
        np.testing.assert_allclose(d.xpos[b], s.goal.part_poses[i][:3, 3], atol=1e-5)
        np.testing.assert_allclose(d.xmat[b].reshape(3, 3), s.goal.part_poses[i][:3, :3], atol=1e-5)
        geoms = np.flatnonzero(m.geom_bodyid == b)
        visual = np.flatnonzero((m.geom_bodyid == s.part_body_ids[i]) & (m.geom_contype == 0))
        assert len(geoms) == len(visual) > 0
        assert np.all(m.geom_contype[geoms] == 0) and np.all(m.geom_conaffinity[geoms] == 0)
        np.testing.assert_allclose(m.geom_rgba[geoms, 3], 0.3)
        assert np.all(m.geom_group[geoms] == 2)
        np.testing.assert_array_equal(m.geom_dataid[geoms], m.geom_dataid[visual])  # the same meshes


def test_same_seed_same_xml_and_state_other_seed_differs(catalog_assets, sawyer2):
    again = build_scene(SceneConfig(asset="pliers_a", assets_dir=catalog_assets, robot="sawyer", n_arms=2, seed=3))
    assert again.xml.encode() == sawyer2.xml.encode()
    np.testing.assert_array_equal(again.data.qpos, sawyer2.data.qpos)
    other = build_scene(SceneConfig(asset="pliers_a", assets_dir=catalog_assets, robot="sawyer", n_arms=2, seed=4))
    assert other.xml != sawyer2.xml
    assert not np.allclose(other.data.qpos, sawyer2.data.qpos)
    # the XML is self-contained: it reloads to the same model, with the initial state as keyframe 0
    m = mujoco.MjModel.from_xml_string(sawyer2.xml)
    assert (m.nq, m.nu, m.nbody, m.ngeom, m.ncam) == (sawyer2.model.nq, sawyer2.model.nu, sawyer2.model.nbody,
                                                      sawyer2.model.ngeom, sawyer2.model.ncam)
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    np.testing.assert_array_equal(m.key_qpos[0], sawyer2.data.qpos)
    np.testing.assert_array_equal(m.body_pos, sawyer2.model.body_pos)


def test_reset_gives_independent_fresh_data(sawyer2):
    d1 = sawyer2.reset()
    d1.qpos[:] += 0.1
    d2 = sawyer2.reset()
    np.testing.assert_array_equal(d2.qpos, sawyer2.data.qpos)
    np.testing.assert_array_equal(d2.ctrl, sawyer2.model.key_ctrl[0])


def test_scan_cameras_look_at_the_object(sawyer2):
    s, d = sawyer2, sawyer2.data
    assert s.camera_names == ("scan0", "scan1", "scan2", "scan3")
    centre = s.initial.part_poses[:, :3, 3].mean(0)
    for name in s.camera_names:
        c = s.model.camera(name).id
        forward = -d.cam_xmat[c].reshape(3, 3)[:, 2]  # MuJoCo cameras look along -z
        to_obj = centre - d.cam_xpos[c]
        assert np.degrees(np.arccos(forward @ to_obj / np.linalg.norm(to_obj))) < 5


def test_bad_configuration(catalog_assets):
    with pytest.raises(SceneError, match="unknown robot 'ur5'"):
        build_scene(SceneConfig(asset="pliers_a", assets_dir=catalog_assets, robot="ur5"))
    with pytest.raises(SceneError, match="n_arms must be 2 or 3"):
        build_scene(SceneConfig(asset="pliers_a", assets_dir=catalog_assets, n_arms=4))
    with pytest.raises(AssetError, match="unknown asset 'spoon'") as e:
        build_scene(SceneConfig(asset="spoon", assets_dir=catalog_assets))
    assert isinstance(e.value, VmaoError)


def model_arrays(m: mujoco.MjModel) -> dict[str, np.ndarray]:
    """Every array of a compiled model, and the option, visual and statistic values."""
    out = {k: getattr(m, k) for k in dir(m) if not k.startswith("_") and isinstance(getattr(m, k), np.ndarray)}
    for group in ("opt", "vis", "stat"):
        g = getattr(m, group)
        out.update({f"{group}.{k}": np.asarray(getattr(g, k)) for k in dir(g) if not k.startswith("_")
                    and isinstance(getattr(g, k), (int, float, np.ndarray))})
    return out


@pytest.mark.parametrize(("asset", "robot", "arms"), [("laptop_a", "sawyer", 2), ("three_sticks", "panda", 3)])
def test_template_places_the_model_build_scene_compiles(catalog_assets, asset, robot, arms):
    cfg = SceneConfig(asset=asset, assets_dir=catalog_assets, robot=robot, n_arms=arms, seed=0)
    template = SceneTemplate(cfg)
    first = template.place(3)
    hands = np.flatnonzero(first.geom_part < 0)[:5]
    for seed in (3, 8):
        placed, built = template.place(seed), build_scene(dataclasses.replace(cfg, seed=seed))
        assert placed.model is template.model  # one model, re-placed
        # a copy with a collision margin (planning) is kept with the template and placed with it
        assert placed.margin_model(hands, 0.02) is first.margin_model(hands, 0.02)
        own = built.margin_model(hands, 0.02)
        assert own is not built.model and np.all(own.geom_margin[hands] == 0.02)
        for placed_model, built_model in ((placed.model, built.model), (placed.margin_model(hands, 0.02), own)):
            a, b = model_arrays(placed_model), model_arrays(built_model)
            assert sorted(a) == sorted(b)
            assert [k for k in b if a[k].shape != b[k].shape or not np.array_equal(a[k], b[k], equal_nan=True)] == []
        for f in ("qpos", "xpos", "xquat", "cam_xpos", "cam_xmat", "ctrl"):
            np.testing.assert_array_equal(getattr(placed.data, f), getattr(built.data, f))
        for config in ("initial", "goal"):
            for f in ("qpos", "part_poses", "joints", "object_pose"):
                np.testing.assert_array_equal(getattr(getattr(placed, config), f), getattr(getattr(built, config), f))
        assert placed.xml == built.xml and placed.cfg.seed == seed
    with pytest.raises(SceneError, match="seed 3 was re-placed on its template"):
        first.reset()


@pytest.mark.parametrize("fixture", ["sawyer2", "panda3"])
def test_finger_pads_are_grids_of_boxes_facing_the_other_finger(fixture, request):
    """Each pad is PAD_PATCH x PAD_PATCH boxes on one face plane, of the original pad's extent and
    volume, facing the other finger along their local y; all are finger geoms with FINGER_CONTACT."""
    from vmao_data.scene import FINGER_CONTACT, PAD_PATCH, pad_patch_names

    s = request.getfixturevalue(fixture)
    m, d = s.model, s.reset()
    original = {"sawyer": (0.0035, 0.004, 0.0165), "panda": (0.008, 0.004, 0.008)}[s.cfg.robot]
    for arm in s.arms:
        pads = {side: next(n for n in arm.finger_geoms[side] if "pad" in n and "_patch" not in n)
                for side in ("left", "right")}
        centres = {}
        for side, pad in pads.items():
            ids = [m.geom(n).id for n in (pad, *pad_patch_names(pad))]
            assert all(n in arm.finger_geoms[side] for n in pad_patch_names(pad))
            assert len(ids) == PAD_PATCH ** 2
            R = d.geom_xmat[ids[0]].reshape(3, 3)
            local = (d.geom_xpos[ids] - d.geom_xpos[ids[0]]) @ R  # [n, 3] in the first box's frame
            np.testing.assert_allclose(local[:, 1], 0.0, atol=1e-9)  # one face plane
            size = m.geom_size[ids]
            np.testing.assert_allclose(size * [PAD_PATCH, 1, PAD_PATCH], np.tile(original, (len(ids), 1)), atol=1e-9)
            np.testing.assert_allclose(np.ptp(local[:, [0, 2]], axis=0) + 2 * size[0, [0, 2]],
                                       2 * np.array(original)[[0, 2]], atol=1e-9)  # the pad's whole face
            # a full grid: PAD_PATCH columns x PAD_PATCH rows, one box at each crossing (the first
            # layout built the patches around the moved first box: an L of boxes off the pad)
            xs, zs = (np.unique(np.round(local[:, a] / size[0, a], 6)) for a in (0, 2))
            assert len(xs) == PAD_PATCH and len(zs) == PAD_PATCH
            np.testing.assert_allclose(np.diff(xs), 2.0, atol=1e-6)
            np.testing.assert_allclose(np.diff(zs), 2.0, atol=1e-6)
            assert (m.geom_priority[ids] == FINGER_CONTACT["priority"]).all() and (m.geom_condim[ids] == 4).all()
            centres[side] = (d.geom_xpos[ids].mean(0), R)
        v = centres["right"][0] - centres["left"][0]
        assert abs(abs((centres["left"][1].T @ v)[1]) / np.linalg.norm(v) - 1.0) < 1e-6  # the pads face along y
