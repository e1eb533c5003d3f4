"""Test harness: an asset on a table, and distances to a part's surface."""

import json
from pathlib import Path

import mujoco
import numpy as np


def table_model(asset_dir: Path, free: bool = True, actuated: bool = False):
    """The asset on a table (a box geom, top at z=0, as robosuite's table: plane-mesh contact in MuJoCo
    yields only 3 points and rocks thin objects); optionally root fixed and joints position-driven."""
    info = json.loads((asset_dir / "asset.json").read_text())
    obj = mujoco.MjSpec.from_file(str(asset_dir / info["mjcf"]))
    for k in list(obj.keys):
        obj.delete(k)
    if not free:  # root fixed just above the table
        obj.delete(obj.joint(f"{info['name']}/free"))
        obj.body(f"{info['name']}/{info['root']}").pos[2] += -info["bbox_home"]["min"][2] + 0.003
    world = mujoco.MjSpec()
    world.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.6, 0.6, 0.025], pos=[0, 0, -0.025])
    world.attach(obj, prefix="", frame=world.worldbody.add_frame())
    if actuated:
        for j in info["joints"]:
            act = world.add_actuator(name=j["mjcf"], target=j["mjcf"], trntype=mujoco.mjtTrn.mjTRN_JOINT)
            act.set_to_position(kp=5.0, kv=0.5)
            act.ctrlrange = j["range"]
            act.ctrllimited = 1
    m = world.compile()
    d = mujoco.MjData(m)
    for j in info["joints"]:
        d.qpos[m.jnt_qposadr[m.joint(j["mjcf"]).id]] = j["home"]
    return info, m, d


def surface_distance(asset_dir: Path, link: str, points: np.ndarray) -> np.ndarray:
    """[K] distance of part-frame points [K, 3] to the part's visual surface."""
    import open3d as o3d
    import trimesh

    scene = o3d.t.geometry.RaycastingScene()
    for f in sorted((asset_dir / "meshes").glob(f"{link}_visual_*.obj")):
        m = trimesh.load(f, process=False, force="mesh")
        scene.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def settle_on_table(asset_dir: Path, seconds: float = 2.0):
    """Drop the asset 3 mm onto the table at home; return (start xyz, model, data) after ``seconds``."""
    info, m, d = table_model(asset_dir)
    free = m.jnt_qposadr[m.joint(f"{info['name']}/free").id]
    d.qpos[free + 2] += -info["bbox_home"]["min"][2] + 0.003
    mujoco.mj_forward(m, d)
    start = d.qpos[free:free + 3].copy()
    for _ in range(int(seconds / m.opt.timestep)):
        mujoco.mj_step(m, d)
    return start, d.qpos[free:free + 3].copy(), m, d
