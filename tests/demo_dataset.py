"""Test harness: a tagged dataset of real scans labelled with the seed demos (Algorithm 1's T <- D).

Scene ``i`` has seed ``trial_seed(7, i)``; every episode is stored as a success with the demo
contacts of that scene, at ``n`` points from 160 x 120 scans, so training on it is quick. Nothing
is executed, so each episode holds one scan, of the initial scene (``scans_taken`` 1: the second
group's scan is zeros and both arms' contacts index the first, as for an episode that ended
before its second group).
"""

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from vmao_data.control import demo_contacts
from vmao_data.dataset import DatasetConfig, EpisodeRecord, create_dataset
from vmao_data.explore import trial_seed
from vmao_data.scan import ScanConfig, scan_scene
from vmao_data.scene import SceneConfig, build_scene


def pose7(T):
    return np.concatenate([T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_quat(scalar_first=True)])


def demo_dataset(path: Path, assets_dir: Path, asset: str = "pliers_b", scenes: int = 4, n: int = 256,
                 extra: dict | None = None) -> str:
    """Write the dataset at ``path``, tag it ``v1``; returns ``PATH@v1``."""
    ds = create_dataset(str(path), DatasetConfig(asset=asset, robot="sawyer", arms=2, parts=2, joints=1,
                                                 scan_points=n, extra=extra or {}))
    records = []
    for i in range(scenes):
        scene = build_scene(SceneConfig(asset=asset, assets_dir=assets_dir, seed=trial_seed(7, i)))
        scan = scan_scene(scene, ScanConfig(width=160, height=120, n_points=n))
        contacts = demo_contacts(scene, i)
        init = scene.initial.part_poses
        world = np.array([c.world(init[c.part]) for c in contacts], np.float32)
        index = np.array([[np.argmin(np.linalg.norm(scan.xyz - p, axis=1)) for p in arm] for arm in world], np.int32)
        poses = np.stack([pose7(T) for T in init])
        def later(a):  # [G, ...]: the first scan, then zeros for the group never reached
            return np.stack([a, np.zeros_like(a)])

        records.append(EpisodeRecord(
            episode_id=i, seed=trial_seed(7, i), scan_xyz=later(scan.xyz), scan_rgb=later(scan.rgb),
            scan_part=later(scan.part), contact_points=world, contact_index=index,
            contact_part=np.array([c.part for c in contacts], np.int16), contact_scan=np.zeros(2, np.int16),
            scan_part_poses=later(np.stack([pose7(T) for T in init])), scans_taken=1,
            success=True, cause="success", initial_part_poses=poses, goal_part_poses=poses, final_part_poses=poses,
            initial_joints=scene.initial.joints, goal_joints=scene.initial.joints, final_joints=scene.initial.joints,
            part_errors=np.zeros((2, 2))))
    ds.append(records)
    ds.tag("v1")
    return f"{path}@v1"
