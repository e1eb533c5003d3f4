"""Affordance rules and seed-demo geometry: every category has a rule and a size; the gripper limits
are robosuite's; a gripper closes across a ring's outer walls but not on a wall thinner than it closes."""

import mujoco
import numpy as np
import pytest
import trimesh

from vmao_data.affordance import (BOTH_GRIPPERS, CATEGORY_RULES, GRIPPER_OPENINGS, LEGACY_GRASP, affordance_mask,
                                  antipodal_pairs, rule_for)
from vmao_data.categories import CATEGORY_SIZES, PARTNET_MOBILITY_CATEGORIES


def test_every_partnet_mobility_category_has_a_size_and_a_rule():
    assert len(PARTNET_MOBILITY_CATEGORIES) == 46 == len(set(PARTNET_MOBILITY_CATEGORIES))
    for c in PARTNET_MOBILITY_CATEGORIES:
        row = CATEGORY_SIZES[c]
        assert 0.03 <= row.size_m <= 2.5 and 10 <= row.density <= 3000 and row.basis, c
        assert c in CATEGORY_RULES, c
    # the paper's objects keep the values their catalog stand-ins were first built with
    assert (CATEGORY_SIZES["Pliers"].size_m, CATEGORY_SIZES["Laptop"].size_m, CATEGORY_SIZES["Bottle"].size_m) == (
        0.20, 0.35, 0.25)
    assert {c for c, r in CATEGORY_RULES.items() if r.grasp == LEGACY_GRASP} == {"Pliers", "Laptop", "Sticks"}


@pytest.mark.parametrize("name", list(GRIPPER_OPENINGS))
def test_gripper_openings_are_the_scenes(name):
    """Pad inner-face gap at the finger joints' limits, measured on robosuite's gripper as the scene
    fits it (the Rethink fingers in their narrowest slot)."""
    import robosuite.models.grippers as grippers

    from vmao_data.scene import _narrow_rethink_fingers

    g = getattr(grippers, name)()
    spec = mujoco.MjSpec.from_string(g.get_xml())
    _narrow_rethink_fingers(spec, g)
    m = spec.compile()
    d = mujoco.MjData(m)
    pads = [i for i in range(m.ngeom) if "pad" in m.geom(i).name and m.geom_contype[i] + m.geom_conaffinity[i] > 0]
    assert len(pads) == 2
    gaps = []
    for closing in (True, False):
        for j in range(m.njnt):  # each finger to the limit that brings it towards (or away from) the other
            lo, hi = m.jnt_range[j]
            d.qpos[m.jnt_qposadr[j]] = lo
            mujoco.mj_forward(m, d)
            at_lo = abs(d.geom_xpos[pads[0]][1] - d.geom_xpos[pads[1]][1])
            d.qpos[m.jnt_qposadr[j]] = hi
            mujoco.mj_forward(m, d)
            at_hi = abs(d.geom_xpos[pads[0]][1] - d.geom_xpos[pads[1]][1])
            d.qpos[m.jnt_qposadr[j]] = (lo if at_lo < at_hi else hi) if closing else (hi if at_lo < at_hi else lo)
        mujoco.mj_forward(m, d)
        centres = abs(d.geom_xpos[pads[0]][1] - d.geom_xpos[pads[1]][1])
        gaps.append(max(0.0, centres - m.geom_size[pads[0]][1] - m.geom_size[pads[1]][1]))
    assert gaps == pytest.approx([GRIPPER_OPENINGS[name]["closed"], GRIPPER_OPENINGS[name]["open"]], abs=2e-4)
    assert 2 * m.geom_size[pads[0]][1] == pytest.approx(GRIPPER_OPENINGS[name]["pad_thickness"], abs=1e-6)
    assert BOTH_GRIPPERS.min > GRIPPER_OPENINGS[name]["closed"] and BOTH_GRIPPERS.max < GRIPPER_OPENINGS[name]["open"]


def _pairs(mesh: trimesh.Trimesh, axis, n: int = 4000) -> np.ndarray:
    pts, face = trimesh.sample.sample_surface(mesh, n, seed=0)
    w = BOTH_GRIPPERS
    return antipodal_pairs(mesh, pts, mesh.face_normals[face], np.ones(len(pts), bool), np.asarray(axis, float),
                           w.max, w.min, w.edge_margin, w.clearance)


def test_a_ring_is_pinched_across_its_outer_walls():
    ring = trimesh.creation.annulus(r_min=0.0135, r_max=0.018, height=0.01)  # a scissors-handle loop, 4.5 mm wall
    pairs = _pairs(ring, [1, 0, 0])
    assert len(pairs) > 0
    widths = np.linalg.norm(pairs[:, 1] - pairs[:, 0], axis=1)
    assert np.all(widths > 0.03) and np.all(widths <= 0.036 + 1e-6)  # across the ring, not one 4.5 mm wall
    assert np.all(pairs[:, 1, 0] > pairs[:, 0, 0])  # finger 2 on the +axis side


def test_no_pair_on_a_wall_thinner_than_the_grippers_close():
    wall = trimesh.creation.box((0.004, 0.1, 0.1))
    assert len(_pairs(wall, [1, 0, 0])) == 0  # 4 mm: the Rethink gripper stops at 14 mm
    slab = trimesh.creation.box((0.03, 0.1, 0.1))
    pairs = _pairs(slab, [1, 0, 0])
    assert len(pairs) > 0 and np.allclose(np.linalg.norm(pairs[:, 1] - pairs[:, 0], axis=1), 0.03, atol=1e-5)
    # contacts keep 2 mm from the slab's edges (as 6 rays around each contact test it)
    assert np.abs(pairs[..., 1:]).max() <= 0.05 - BOTH_GRIPPERS.edge_margin * np.cos(np.pi / 6) + 1e-6


def test_flipped_faces_do_not_matter():
    slab = trimesh.creation.box((0.03, 0.1, 0.1))
    flipped = slab.copy()
    flipped.faces = flipped.faces[:, ::-1]  # real meshes wind either way
    pts, face = trimesh.sample.sample_surface(slab, 2000, seed=0)
    w = BOTH_GRIPPERS
    a = antipodal_pairs(slab, pts, slab.face_normals[face], np.ones(len(pts), bool), np.array([1.0, 0, 0]),
                        w.max, w.min, w.edge_margin, w.clearance)
    b = antipodal_pairs(flipped, pts, flipped.face_normals[face], np.ones(len(pts), bool), np.array([1.0, 0, 0]),
                        w.max, w.min, w.edge_margin, w.clearance)
    assert len(a) == len(b) > 0 and np.allclose(a, b)


def test_handle_pieces_and_hinged_panels():
    pts = np.random.default_rng(0).uniform(-0.1, 0.1, (400, 3))
    names = np.where(pts[:, 0] > 0.05, "handle", "blade")
    assert np.array_equal(affordance_mask("Scissors", pts, None, None, pieces=names), names == "handle")
    anchor, axis = np.zeros(3), np.array([1.0, 0, 0])
    lid = affordance_mask("Box", pts, anchor, axis, semantic="rotation_lid", pieces=np.full(400, "lid"))
    dist = np.linalg.norm(pts[:, 1:], axis=1)
    assert np.array_equal(lid, dist > 0.6 * dist.max())  # the lid's free edge
    assert affordance_mask("Box", pts, anchor, axis, semantic="box_body").all()  # not a panel: all of it
    assert affordance_mask("Box", pts, anchor, axis, semantic="rotation_lid", hinged=False).all()  # slides
    assert rule_for("NoSuchCategory") == rule_for("Chair")  # unknown: the whole part


def test_grasp_width_is_each_parts_own_demos_range():
    """A laptop: its base is pinched 17 mm across, its lid 10 mm; a lid pair 2 cm apart (across its
    rounded rim) fits the base's range but not the lid's."""
    from vmao_data.affordance import DEMO_WIDTH_MARGIN, grasp_width_of

    demo = lambda part, w: {"part": part, "finger1": [0.0, w, 0.0], "finger2": [0.0, 0.0, 0.0]}  # noqa: E731
    asset = {"seed_demos": [demo("base", 0.017), demo("base", 0.017), demo("lid", 0.010)]}
    lo, hi = grasp_width_of(asset, "lid")
    assert (lo, hi) == pytest.approx((0.010 * (1 - DEMO_WIDTH_MARGIN), 0.010 * (1 + DEMO_WIDTH_MARGIN)))
    m = DEMO_WIDTH_MARGIN
    assert grasp_width_of(asset, "base") == pytest.approx((0.017 * (1 - m), 0.017 * (1 + m)))
    assert grasp_width_of(asset) == pytest.approx((0.010 * (1 - m), 0.017 * (1 + m)))  # all parts' demos
    assert not lo <= 0.02 <= hi and grasp_width_of(asset, "no such part") == grasp_width_of(asset)
