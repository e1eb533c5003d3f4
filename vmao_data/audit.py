"""Rerun recordings of episodes: scene cloud, contacts, part poses and gripper paths over time, goal, outcome.

Entity layout (world frame, metres, ``RIGHT_HAND_Z_UP``; timeline ``sim_time``, a duration in seconds):

- ``world/table``                       the table top, a box
- ``world/object/PART``                 Transform3D of each part over time, its canonical cloud under ``points``
- ``world/goal/PART``                   the goal configuration as a green point cloud (the paper's ghost)
- ``world/arm{k}/grip``                 grip-site position over time; ``world/arm{k}/path`` the whole path;
  ``world/arm{k}/base`` the arm's base position
- ``world/contacts/arm{k}``             finger 1 (red) and finger 2 (blue) contact points, as in the paper
- ``world/scan``                        a scene point cloud in colour, when given
- ``world/probability/finger{1,2}``     a model's per-point contact probability, when given (heat colours,
  blue 0 -> red 1; the values themselves as the ``probability`` component);
  ``world/probability/samples``  contact tuples sampled from it (finger 1 red, finger 2 blue, a line per pair)
- ``world/cameras/{name}``              a scan camera: Transform3D (OpenCV frame) + Pinhole, with its colour
  image under ``rgb`` and metric depth under ``depth``
- ``outcome``                           a text document: success or the failure cause, errors
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr
from scipy.spatial.transform import Rotation

FINGER_COLORS = ((230, 40, 40), (40, 80, 230))  # finger 1 red, finger 2 blue (paper figures)


def recording(application: str, path: Path | None) -> rr.RecordingStream:
    """A recording stream saved to ``path`` (an .rrd file), or spawning a viewer when None."""
    rec = rr.RecordingStream(application)
    if path is None:
        rec.spawn()
    else:
        rec.save(str(path))
    return rec


def _transform(T: np.ndarray) -> rr.Transform3D:
    # A plain [x, y, z, w] list: rerun-sdk 0.23's Quaternion type calls numpy-2-only asarray(copy=).
    return rr.Transform3D(translation=T[:3, 3].tolist(), quaternion=Rotation.from_matrix(T[:3, :3]).as_quat().tolist())


def log_object(rec: rr.RecordingStream, asset: dict, points: dict, goal_poses: np.ndarray) -> None:
    """Static: each part's canonical cloud under its (animated) transform, and the goal ghost."""
    for i, part in enumerate(asset["parts"]):
        sel = points["part"] == i
        rec.log(f"world/object/{part['name']}/points", rr.Points3D(points["xyz"][sel], colors=points["rgb"][sel],
                                                                   radii=0.0015), static=True)
        world = points["xyz"][sel] @ goal_poses[i][:3, :3].T + goal_poses[i][:3, 3]
        rec.log(f"world/goal/{part['name']}", rr.Points3D(world, colors=(60, 220, 90, 90), radii=0.0015), static=True)


def log_contacts(rec: rr.RecordingStream, contacts_world: list[tuple[np.ndarray, np.ndarray]]) -> None:
    for k, (f1, f2) in enumerate(contacts_world):
        rec.log(f"world/contacts/arm{k}", rr.Points3D(np.stack([f1, f2]), colors=FINGER_COLORS, radii=0.004),
                static=True)


def log_trajectory(rec: rr.RecordingStream, part_names: list[str],
                   trajectory: list[tuple[float, np.ndarray, np.ndarray]]) -> None:
    """Part transforms and grip sites over ``sim_time``; each arm's whole path as a line strip."""
    for t, parts, sites in trajectory:
        rec.set_time("sim_time", duration=float(t))
        for name, T in zip(part_names, parts):
            rec.log(f"world/object/{name}", _transform(T))
        for k, S in enumerate(sites):
            rec.log(f"world/arm{k}/grip", rr.Points3D(S[:3, 3][None], radii=0.006))
    if trajectory:
        n_arms = trajectory[0][2].shape[0]
        for k in range(n_arms):
            path = np.array([s[k][:3, 3] for _, _, s in trajectory])
            rec.log(f"world/arm{k}/path", rr.LineStrips3D([path]), static=True)


def log_outcome(rec: rr.RecordingStream, text: str) -> None:
    rec.log("outcome", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)


def log_cloud(rec: rr.RecordingStream, entity: str, xyz: np.ndarray, rgb: np.ndarray | None = None,
              values: np.ndarray | None = None) -> None:
    """A point cloud [N, 3]; coloured by ``rgb`` [N, 3] u1, or by ``values`` [N] in [0, 1] (a heat map)."""
    if values is not None:
        v = np.clip(values, 0, 1)[:, None]
        rgb = (np.concatenate([v, 0.2 * np.ones_like(v), 1 - v], axis=1) * 255).astype(np.uint8)
    rec.log(entity, rr.Points3D(xyz, colors=rgb, radii=0.002), static=True)


def log_world(rec: rr.RecordingStream) -> None:
    """World axes: z up, right-handed (MuJoCo's)."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)


def log_table(rec: rr.RecordingStream, centre: np.ndarray, half_size: np.ndarray) -> None:
    rec.log("world/table", rr.Boxes3D(centers=[np.asarray(centre, float).tolist()],
                                      half_sizes=[np.asarray(half_size, float).tolist()],
                                      colors=[(150, 120, 90)]), static=True)


def log_arm_bases(rec: rr.RecordingStream, bases: np.ndarray) -> None:
    for k, b in enumerate(np.asarray(bases, float)):
        rec.log(f"world/arm{k}/base", rr.Points3D(b[None], colors=(90, 90, 90), radii=0.03,
                                                  labels=[f"arm{k}"]), static=True)


def log_cameras(rec: rr.RecordingStream, names, K: np.ndarray, world_to_cam: np.ndarray,
                image_size: tuple[int, int], frames: list | None = None) -> None:
    """Each camera's pose (OpenCV: x right, y down, z forward) and pinhole model; with ``frames``
    (``rendering.Frame``: rgb, metric depth), its colour and depth images."""
    w, h = image_size
    for i, name in enumerate(names):
        T = np.linalg.inv(np.asarray(world_to_cam[i], float))
        base = f"world/cameras/{name}"
        rec.log(base, _transform(T), static=True)
        rec.log(base, rr.Pinhole(image_from_camera=np.asarray(K[i], float).tolist(), resolution=[int(w), int(h)],
                                 camera_xyz=rr.ViewCoordinates.RDF), static=True)
        if frames is not None:
            f = frames[i]
            if f.rgb is not None:
                rec.log(f"{base}/rgb", rr.Image(f.rgb), static=True)
            rec.log(f"{base}/depth", rr.DepthImage(f.depth, meter=1.0), static=True)


def log_probability(rec: rr.RecordingStream, xyz: np.ndarray, probs: np.ndarray,
                    base: str = "world/probability") -> None:
    """Per-point, per-finger probability ``probs [N, 2]`` on the cloud ``xyz [N, 3]``."""
    probs = np.asarray(probs, np.float32)
    for k in range(probs.shape[1]):
        v = np.clip(probs[:, k], 0, 1)[:, None]
        rgb = (np.concatenate([v, 0.2 * np.ones_like(v), 1 - v], axis=1) * 255).astype(np.uint8)
        rec.log(f"{base}/finger{k + 1}", rr.Points3D(xyz, colors=rgb, radii=0.002),
                rr.AnyValues(probability=probs[:, k]), static=True)


def log_contact_samples(rec: rr.RecordingStream, entity: str, points: np.ndarray) -> None:
    """Sampled tuples ``points [K, 2, 3]``: finger 1 red, finger 2 blue, a line per pair."""
    points = np.asarray(points, np.float32)
    colors = np.tile(np.array(FINGER_COLORS, np.uint8), (len(points), 1))
    rec.log(entity, rr.Points3D(points.reshape(-1, 3), colors=colors, radii=0.003), static=True)
    rec.log(f"{entity}/pairs", rr.LineStrips3D(points, colors=(250, 200, 40)), static=True)
