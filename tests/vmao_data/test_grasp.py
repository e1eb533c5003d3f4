"""Grasp poses (``vmao_data.control.grasp``): downward approaches keep the fingers above the table."""

import numpy as np
import pytest

from vmao_data.control import EpisodeConfig
from vmao_data.control.arms import finger_points, open_for
from vmao_data.control.grasp import grasp_candidates
from vmao_data.control.sim import EpisodeSim
from vmao_data.scene import SceneConfig, build_scene


def lowest(T: np.ndarray, tips: np.ndarray) -> float:
    return float(T[2, 3] + (tips * T[2, :3]).sum(1).min())


def box_reach(scene, arm) -> float:
    """How far the finger geoms' bounding boxes reach beyond the grip site along the approach axis
    (the estimate grasp poses used before ``finger_points``)."""
    d = scene.data
    R, p = d.site_xmat[arm.site].reshape(3, 3), d.site_xpos[arm.site]
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    reach = 0.0
    for g in np.concatenate(arm.finger_geoms):
        corners = scene.model.geom_aabb[g, :3] + scene.model.geom_aabb[g, 3:] * signs
        world = corners @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
        reach = max(reach, float(((world - p) @ R[:, 2]).max()))
    return reach


def old_estimate(T: np.ndarray, reach: float) -> float:
    """The fingertips' height as grasp poses estimated it before: the reach along the approach and
    8 mm of fingertip across its tilt, blind to a closing axis off level."""
    z = T[:3, 2]
    return float(T[2, 3] + z[2] * reach - 0.008 * np.sqrt(max(1.0 - z[2] ** 2, 0.0)))


@pytest.mark.parametrize("robot", ["sawyer", "panda"])
def test_downward_grasps_keep_every_finger_point_above_the_table(catalog_assets, robot):
    scene = build_scene(SceneConfig(asset="pliers_b", assets_dir=catalog_assets, robot=robot, seed=0))
    arm = EpisodeSim(scene, EpisodeConfig()).arms[0]
    tips = finger_points(scene.model, scene.data, arm, open_for(arm, 0.016, 0.02))
    # The box fingers' (Sawyer) reach is the bounding-box estimate; the Panda's mesh hull is inside its box.
    reach = box_reach(scene, arm)
    if robot == "sawyer":
        assert tips[:, 2].max() == pytest.approx(reach, abs=1e-9)
    else:
        assert 0.005 < tips[:, 2].max() < reach - 0.002
    top, clearance = scene.table_top_z, 0.002
    # a handle pinched 1.3-1.6 cm above the table, its closing axis 9 degrees off level (100182's demos)
    f1, f2 = np.array([0.0, 0.0, top + 0.0134]), np.array([0.0, 0.0163, top + 0.0160])
    new = grasp_candidates(f1, f2, arm.pad_offset, top, tips, clearance)
    unraised = grasp_candidates(f1, f2, arm.pad_offset, None, None, clearance)  # the same grid, off the table
    # the old rule: raise until the estimate clears the table
    old = [T.copy() for T in unraised]
    for T in old:
        if T[2, 2] < -0.2:
            T[2, 3] += max(0.0, top + clearance - old_estimate(T, reach))
    down = [i for i, T in enumerate(new) if T[2, 2] < -0.2]
    assert len(down) >= 5
    low = [lowest(new[i], tips) for i in down]
    assert min(low) >= top + clearance - 1e-9
    assert min(abs(v - top - clearance) for v in low) < 1e-9  # raised just enough, no more
    assert min(lowest(T, tips) for T in old if T[2, 2] < -0.2) < top + clearance - 1e-3  # the estimate left a finger low
    assert len(new) <= len(unraised)
    for T in new:  # only the height changes: orientation and the other axes stay
        i = min(range(len(unraised)), key=lambda k: np.abs(unraised[k][:3, :3] - T[:3, :3]).max())
        np.testing.assert_allclose(T[:3, :3], unraised[i][:3, :3])
        np.testing.assert_allclose(T[:2, 3], unraised[i][:2, 3])
    with pytest.raises(ValueError, match="finger_points"):
        grasp_candidates(f1, f2, arm.pad_offset, top, None)


def test_offset_turns_every_approach_about_the_closing_axis():
    """``offset`` (the planner's refined grid, ``grasp_planning.REFINE_OFFSET``) turns each approach
    of the 30-degree grid by that angle about the closing axis; no table, no raising."""
    from vmao_data.control.linalg import axis_rotation

    f1, f2 = np.array([0.0, 0.0, 0.1]), np.array([0.0, 0.02, 0.1])
    grid = grasp_candidates(f1, f2, 0.005, None, None)
    turned = grasp_candidates(f1, f2, 0.005, None, None, offset=np.pi / 12)
    assert len(grid) == len(turned) == 12
    R = axis_rotation(np.array([0.0, 1.0, 0.0]), np.pi / 12)
    for a, b in zip(grid, turned):
        np.testing.assert_allclose(R @ a[:3, 2], b[:3, 2], atol=1e-12)
        np.testing.assert_allclose(b[:3, 0], [0.0, 1.0, 0.0], atol=1e-12)
