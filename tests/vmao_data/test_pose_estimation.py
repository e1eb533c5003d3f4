"""Part pose estimation from a scan: the oracle, ICP registration against ground truth, the error metric."""

import numpy as np
import pytest

from vmao_data.pose_estimation import (ICPConfig, ICPEstimator, OracleEstimator, PoseEstimationError, PoseEstimator,
                                       pose_errors)
from vmao_data.scan import CanonicalCloud, ScanConfig, scan_scene
from vmao_data.scene import SceneConfig, build_scene

CFG = ScanConfig(width=320, height=240, n_points=4096)


def scanned(assets, asset, seed, **kw):
    scene = build_scene(SceneConfig(asset=asset, assets_dir=assets, seed=seed, **kw))
    return scene, scan_scene(scene, CFG)


@pytest.fixture(scope="module")
def laptop(catalog_assets):
    return scanned(catalog_assets, "laptop_a", 0)


def rot_z(deg):
    a = np.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


def test_pose_errors_metric():
    truth = {"a": np.eye(4)}
    est = rot_z(30)
    est[:3, 3] = [0.003, 0.004, 0.0]
    e = pose_errors({"a": est}, truth)["a"]
    assert e["rotation_deg"] == pytest.approx(30.0) and e["translation_m"] == pytest.approx(0.005)
    with pytest.raises(PoseEstimationError, match="no estimate for part 'a'"):
        pose_errors({}, truth)


def test_oracle_returns_the_ground_truth(laptop):
    scene, scan = laptop
    est = OracleEstimator()
    assert isinstance(est, PoseEstimator)
    poses = est.estimate(scan, scene.asset)
    errors = pose_errors(poses, {n: scene.initial.part_poses[i] for i, n in enumerate(scene.part_names)})
    assert all(e["rotation_deg"] < 1e-6 and e["translation_m"] < 1e-9 for e in errors.values())


def test_icp_recovers_laptop_part_poses(laptop):
    scene, scan = laptop
    est = ICPEstimator()
    assert isinstance(est, PoseEstimator)
    poses = est.estimate(scan, scene.asset)
    truth = OracleEstimator().estimate(scan, scene.asset)
    errors = pose_errors(poses, truth, CanonicalCloud.load(scene.asset), scan.part_names)
    for name, e in errors.items():
        assert e["rotation_deg"] < 10 and e["translation_m"] < 0.01, (name, e)
        assert e["add_m"] < 0.005, (name, e)


def test_icp_recovers_three_stick_poses(catalog_assets):
    scene, scan = scanned(catalog_assets, "three_sticks", 0, n_arms=3)
    poses = ICPEstimator().estimate(scan, scene.asset)
    errors = pose_errors(poses, OracleEstimator().estimate(scan, scene.asset))
    for name, e in errors.items():
        assert e["rotation_deg"] < 10 and e["translation_m"] < 0.01, (name, e)


def test_icp_on_pliers_up_to_their_visual_symmetry(catalog_assets):
    """A plier half looks the same turned over about its long axis (the poses differ on hidden faces
    only), so the rotation error is 0 or 180 degrees; the symmetric distance ADD-S is small either way."""
    scene, scan = scanned(catalog_assets, "pliers_a", 1)
    poses = ICPEstimator().estimate(scan, scene.asset)
    errors = pose_errors(poses, OracleEstimator().estimate(scan, scene.asset), CanonicalCloud.load(scene.asset),
                         scan.part_names)
    for name, e in errors.items():
        assert min(e["rotation_deg"], 180 - e["rotation_deg"]) < 10 and e["translation_m"] < 0.01, (name, e)
        assert e["adds_m"] < 0.003, (name, e)


def test_articulation_breaks_part_symmetry(laptop):
    """Per-part registration alone turns the screen (a box seen from one side) over in this scene;
    fitting the screen through the hinge from the base's pose does not."""
    scene, scan = laptop
    truth = OracleEstimator().estimate(scan, scene.asset)
    joint = pose_errors(ICPEstimator().estimate(scan, scene.asset), truth)
    alone = pose_errors(ICPEstimator(ICPConfig(articulated=False)).estimate(scan, scene.asset), truth)
    assert alone["link_1"]["rotation_deg"] < 10 and alone["link_0"]["rotation_deg"] > 90
    assert max(e["rotation_deg"] for e in joint.values()) < 10


def test_too_few_observed_points(laptop):
    scene, scan = laptop
    hidden = scan.__class__(**{**scan.__dict__, "part": np.where(scan.from_mesh, scan.part, -1).astype(np.int16)})
    with pytest.raises(PoseEstimationError, match="root part 'link_1': only 0 observed points"):
        ICPEstimator().estimate(hidden, scene.asset)


def test_icp_gives_the_same_bits_for_the_same_scan(laptop):
    """Open3D's ICP sums in parallel in a varying order (last-bit differences from run to run); the
    estimator snaps each result to ICPConfig.snap, so repeated estimates on one scan are identical."""
    from vmao_data.pose_estimation import PartModel, _pca_candidates, snap_pose

    scene, scan = laptop
    est = ICPEstimator()
    obs = scan.xyz[(scan.part == 0) & ~scan.from_mesh].astype(np.float64)
    model = PartModel.load(scene.asset, scene.part_names[0], est.cfg.model_points, seed=0)
    T0 = _pca_candidates(obs, model.xyz)[0]
    results = {est._icp(obs, model, T0, est.cfg.distances).tobytes() for _ in range(30)}
    assert len(results) == 1
    T = np.frombuffer(results.pop()).reshape(4, 4)
    np.testing.assert_array_equal(snap_pose(T, est.cfg.snap), T)  # on the grid already
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    a, b = (np.stack(list(est.estimate(scan, scene.asset).values())) for _ in range(2))
    assert a.tobytes() == b.tobytes()


def test_a_prior_is_one_more_icp_start_and_a_wrong_one_loses(laptop):
    """``prior``: the previous estimate starts one more ICP beside the four PCA starts. From the truth it
    converges on the truth; a prior turned by 180 degrees (stale, or itself wrong) is scored with the
    others and loses, so the estimate stays as good as without a prior."""
    scene, scan = laptop
    est = ICPEstimator()
    truth = OracleEstimator().estimate(scan, scene.asset)
    root = scene.asset["root"]
    i = scan.part_names.index(root)
    obs = scan.xyz[(scan.part == i) & ~scan.from_mesh].astype(np.float64)
    from vmao_data.pose_estimation import PartModel

    model = PartModel.load(scene.asset, root, est.cfg.model_points, seed=i)
    assert len(est._candidates(obs, model)) == 4
    with_prior = est._candidates(obs, model, truth[root])
    assert len(with_prior) == 5
    assert pose_errors({root: with_prior[-1]}, {root: truth[root]})[root]["rotation_deg"] < 2
    flipped = {n: T @ rot_z(180) for n, T in truth.items()}
    errors = pose_errors(est.estimate(scan, scene.asset, prior=flipped), truth)
    for name, e in errors.items():
        assert e["rotation_deg"] < 10 and e["translation_m"] < 0.01, (name, e)
