"""The real PartNet-Mobility object 3763 (a bottle with a screw lid), unmodified: it must build."""

import json

import mujoco
import numpy as np

from vmao_data.partnet import read_partnet_folder

from simtools import settle_on_table


def test_real_object_quirks_are_repaired_and_recorded(realdata_root):
    obj = read_partnet_folder(realdata_root / "3763")
    repairs = {(r.element, r.attribute): r for r in obj.repairs}
    upper = repairs[("joint 'joint_2' <limit>", "upper")]
    assert upper.found == "-z0.008000000000000007" and float(upper.used) == -0.008000000000000007
    assert "mobility_v2.json" in upper.source
    assert repairs[("joint 'joint_0'", "type")].used == "limited [0, 180 deg]"
    assert any("link_0_helper" in n and "helper" in n for n in obj.notes)
    assert any("lacks effort, velocity" in n for n in obj.notes)


def test_real_object_builds_with_merged_helper_links(real_asset):
    info = json.loads((real_asset / "asset.json").read_text())
    man = json.loads((real_asset / "manifest.json").read_text())
    assert [p["name"] for p in info["parts"]] == ["link_1", "link_0"]  # base and link_0_helper merged away
    assert [(j["name"], j["type"], j["part"]) for j in info["joints"]] == [
        ("joint_2", "slide", "link_0"), ("joint_0", "hinge", "link_0")]  # the "slider+" screw pair
    slide, hinge = info["joints"]
    s = info["scale"]
    assert np.allclose(slide["range"], [-0.1080000000000001 * s, -0.008000000000000007 * s], atol=1e-8)
    assert slide["home"] == slide["range"][1]  # q=0 is outside both-negative limits: nearest limit
    assert np.allclose(hinge["range"], [0.0, np.pi])
    ext = np.subtract(info["bbox_home"]["max"], info["bbox_home"]["min"])
    assert abs(ext.max() - 0.25) < 0.01 and np.argmax(ext) == 2  # a 25 cm bottle standing upright
    assert len(man["repairs"]) == 2
    # every triangle was stored twice, once per winding
    assert sorted(n for n in man["notes"] if "double-sided" in n) == [
        "original-1.obj: removed 332 double-sided duplicate faces",
        "original-2.obj: removed 162 double-sided duplicate faces",
        "original-3.obj: removed 516 double-sided duplicate faces"]
    assert man["inputs"]["mobility.urdf"] == "b161ebdc87fe9e7a0a3e4316b1077e81af43cc2a97c3244b43e3b03514165bed"
    assert "textured_objs/original-2.mtl" in man["inputs"]


def test_real_object_materials_do_not_clash(real_asset):
    m = mujoco.MjModel.from_xml_path(str(real_asset / "3763.xml"))
    names = [m.material(i).name for i in range(m.nmat)]
    assert len(set(names)) == len(names) == 2
    rgba = {n: m.material(n).rgba for n in names}
    assert np.allclose(rgba["3763/link_1/mat_0"], [0.8, 0.639, 0.157, 0.8], atol=1e-3)  # body + neck: gold, d 0.8
    assert np.allclose(rgba["3763/link_0/mat_0"], [0.114, 0.114, 0.114, 1.0], atol=1e-3)  # lid: original-2.mtl


def test_real_object_lid_screws_along_its_axis(real_asset):
    m = mujoco.MjModel.from_xml_path(str(real_asset / "3763.xml"))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    lid = m.body("3763/link_0").id
    p0 = d.xpos[lid].copy()
    slide = m.jnt_qposadr[m.joint("3763/joint_2").id]
    d.qpos[slide] -= 0.01
    mujoco.mj_forward(m, d)
    # the lid moves 1 cm along the bottle's axis, world z once upright
    assert np.allclose(d.xpos[lid] - p0, [0, 0, -0.01], atol=1e-9)


def test_real_object_stands_on_the_table(real_asset):
    start, end, m, d = settle_on_table(real_asset)
    assert np.isfinite(d.qpos).all()
    assert np.linalg.norm(end - start) < 0.01 and np.abs(d.qvel[:6]).max() < 0.05
