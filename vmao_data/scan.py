"""Scan stage: K RGB-D views of a scene -> one fused, labelled, uniformly sampled point cloud.

``scan_scene(scene, ScanConfig) -> Scan`` (paper 3.4):

1. render each scan camera (``Scene.camera_names``): colour, metric depth, geom ids, in the window
   of pixels that can see the crop box (step 2; :func:`crop_window`);
2. back-project every pixel with depth into the world frame, keep those inside the crop box (the
   object's xy bounding box ± ``crop_margin``, from just below the table top to ``crop_height``
   above it); a pixel's part is its geom's part (``Scene.geom_part``, -1 for table, robots, ...);
3. merge the object-mesh points: the canonical part clouds of ``points.npz`` moved by the current
   part poses ("to ensure the object contact point is present in the point cloud") — the true
   poses, or, given ``mesh_poses``, the poses it returns for the camera points alone (an estimate:
   a scan for a controller that must not see the truth);
4. farthest point sampling (``fpsample``) down to ``n_points`` for uniform density.

``ScanConfig.depth_noise`` (m): Gaussian noise on every rendered depth before back-projection, seeded
by the scene's seed, ``noise_seed``, the simulated time and the camera; 0 (default) leaves the
scan bit for bit as without it. :func:`model_labels` labels points by part and affordance from part
models placed at given (estimated) poses, without the renderer's segmentation.

Per point: ``xyz [N, 3] f4`` (world, metres), ``rgb [N, 3] u1``, ``part [N] i2`` (asset part index,
-1 background), ``affordance [N] bool`` (object-mesh points: from ``points.npz``; camera points: that
of the nearest canonical point of their part), ``from_mesh [N] bool``. :meth:`Scan.save` writes them
with the cameras (``K [C, 3, 3]``, ``world_to_cam [C, 4, 4]``, OpenCV), the ground-truth part poses
and joints at scan time, and the seed (``seed [1]``), byte-deterministically.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from pathlib import Path
from typing import Callable

import fpsample
import mujoco
import numpy as np
from scipy.spatial import cKDTree

from vmao_data.errors import VmaoError
from vmao_data.manifest import save_npz
from vmao_data.numerics import matvec, transform_points
from vmao_data.rendering import RGBDRenderer, backproject_pixels, cam_to_world, invert, project
from vmao_data.scene import Scene

SCAN_FORMAT = 1
# Rerun display colours: background, then one per part.
PART_COLOURS = np.array([(128, 128, 128), (230, 60, 60), (60, 120, 230), (240, 200, 40), (60, 200, 90),
                         (200, 80, 220)], np.uint8)


class ScanError(VmaoError):
    """A scan that cannot be made or written."""


@dataclasses.dataclass(frozen=True)
class ScanConfig:
    """Image size, output size and crop. Lengths in metres."""

    width: int = 640
    height: int = 480
    n_points: int = 8192
    crop_margin: float = 0.10  # around the object's xy bounding box
    crop_height: float = 0.30  # above the table top
    crop_below: float = 0.01  # below the table top (keeps the table surface)
    merge_mesh_points: bool = True
    fps_bucket_height: int = 7  # fpsample's kd-tree height (bucket size 2**h)
    keep_images: bool = False  # keep the rendered frames on the Scan (for Rerun)
    depth_noise: float = 0.0  # m, standard deviation of Gaussian noise on each depth pixel (0: none)
    noise_seed: int = 0  # with the scene's seed, the simulated time and the camera: the noise's seed

    def __post_init__(self):
        if not (self.depth_noise >= 0.0 and np.isfinite(self.depth_noise)):
            raise ScanError(f"depth_noise must be a finite standard deviation >= 0 (metres), got {self.depth_noise}")


@dataclasses.dataclass
class Scan:
    """A fused scan. Arrays as in the module docstring; ``frames`` only with ``keep_images``."""

    xyz: np.ndarray  # [N, 3] f4 world
    rgb: np.ndarray  # [N, 3] u1
    part: np.ndarray  # [N] i2, -1 background
    affordance: np.ndarray  # [N] bool
    from_mesh: np.ndarray  # [N] bool: merged object-mesh point (not seen by a camera)
    K: np.ndarray  # [C, 3, 3]
    world_to_cam: np.ndarray  # [C, 4, 4] OpenCV
    camera_names: tuple[str, ...]
    image_size: tuple[int, int]  # (width, height)
    crop: np.ndarray  # [2, 3] min and max corner of the crop box
    part_poses: np.ndarray  # [P, 4, 4] ground-truth part poses at scan time
    joints: np.ndarray  # [J] ground-truth joint values at scan time
    asset: str
    part_names: tuple[str, ...]
    seed: int
    timings: dict = dataclasses.field(default_factory=dict)  # seconds: render, fuse, sample
    frames: list | None = None  # [C] rendering.Frame
    part_images: list | None = None  # [C] [H, W] i2 part index per pixel, -1 elsewhere
    mesh_poses: np.ndarray | None = None  # [P, 4, 4] where the object-mesh points were merged, when not the truth

    def arrays(self) -> dict[str, np.ndarray]:
        return {"xyz": self.xyz, "rgb": self.rgb, "part": self.part, "affordance": self.affordance,
                "from_mesh": self.from_mesh, "K": self.K, "world_to_cam": self.world_to_cam,
                "camera_names": np.array(self.camera_names), "image_size": np.array(self.image_size, np.int32),
                "crop": self.crop, "part_poses": self.part_poses, "joints": self.joints,
                "asset": np.array([self.asset]), "part_names": np.array(self.part_names),
                "seed": np.array([self.seed], np.int64), "format": np.array([SCAN_FORMAT], np.int32)}

    def save(self, path: Path) -> None:
        """Write the npz atomically (temp file in the same folder, then rename)."""
        path = Path(path)
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        except OSError as e:
            raise ScanError(f"cannot write {path}: {e.strerror or e}") from None
        os.close(fd)
        try:
            save_npz(Path(tmp), **self.arrays())
            os.replace(tmp, path)
        except OSError as e:
            Path(tmp).unlink(missing_ok=True)
            raise ScanError(f"cannot write {path}: {e.strerror or e}") from None

    @classmethod
    def load(cls, path: Path) -> "Scan":
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise ScanError(f"cannot read scan {path}: {e}") from None
        with z:
            return cls(xyz=z["xyz"], rgb=z["rgb"], part=z["part"], affordance=z["affordance"],
                       from_mesh=z["from_mesh"], K=z["K"], world_to_cam=z["world_to_cam"],
                       camera_names=tuple(str(s) for s in z["camera_names"]),
                       image_size=tuple(int(v) for v in z["image_size"]), crop=z["crop"],
                       part_poses=z["part_poses"], joints=z["joints"], asset=str(z["asset"][0]),
                       part_names=tuple(str(s) for s in z["part_names"]), seed=int(z["seed"][0]))


@dataclasses.dataclass(frozen=True)
class CanonicalCloud:
    """``points.npz`` of an asset: per-part clouds in each part's body frame."""

    xyz: np.ndarray  # [M, 3] f4
    rgb: np.ndarray  # [M, 3] u1
    normal: np.ndarray  # [M, 3] f4
    part: np.ndarray  # [M] i2
    affordance: np.ndarray  # [M] bool

    @classmethod
    def load(cls, asset: dict) -> "CanonicalCloud":
        path = Path(asset["dir"]) / asset["points"]
        try:
            with np.load(path, allow_pickle=False) as z:
                return cls(z["xyz"], z["rgb"], z["normal"], z["part"], z["affordance"])
        except (OSError, KeyError, ValueError) as e:
            raise ScanError(f"cannot read {path}: {e}") from None

    def world(self, part_poses: np.ndarray) -> np.ndarray:
        """[M, 3] the cloud moved by part poses [P, 4, 4] (float64 arithmetic, no BLAS)."""
        R = part_poses[self.part, :3, :3]
        t = part_poses[self.part, :3, 3]
        return (matvec(R, self.xyz.astype(np.float64)) + t).astype(np.float32)


def scan_scene(scene: Scene, cfg: ScanConfig = ScanConfig(), data: mujoco.MjData | None = None,
               renderer: RGBDRenderer | None = None, mesh_poses: Callable[[Scan], np.ndarray] | None = None
               ) -> Scan:
    """Scan ``data`` (default: the scene's initial state) with all of the scene's scan cameras.
    Pass a ``renderer`` (same model and image size) to reuse its GL context across scans.
    ``mesh_poses(camera_scan) -> [P, 4, 4]``: merge the object-mesh points at these poses, computed
    from the camera points alone (``camera_scan``: no mesh points, farthest-point sampled to at most
    ``n_points``), instead of at the true poses."""
    if cfg.n_points < 1:
        raise ScanError(f"n_points must be positive, got {cfg.n_points}")
    data = scene.data if data is None else data
    own = renderer is None
    if own:
        renderer = RGBDRenderer(scene.model, cfg.width, cfg.height)
    elif (renderer.width, renderer.height) != (cfg.width, cfg.height) or renderer.model is not scene.model:
        raise ScanError("renderer was made for another model or image size")
    try:
        return _scan(scene, cfg, data, renderer, mesh_poses)
    finally:
        if own:
            renderer.close()


def _scan(scene: Scene, cfg: ScanConfig, data: mujoco.MjData, renderer: RGBDRenderer,
          mesh_poses: Callable[[Scan], np.ndarray] | None = None) -> Scan:
    t0 = time.perf_counter()
    cloud = CanonicalCloud.load(scene.asset)
    poses = scene.part_poses(data)
    mesh_xyz = cloud.world(poses)
    top = scene.table_top_z
    lo = np.array([*(mesh_xyz[:, :2].min(0) - cfg.crop_margin), top - cfg.crop_below])
    hi = np.array([*(mesh_xyz[:, :2].max(0) + cfg.crop_margin), top + cfg.crop_height])
    cams = [scene.model.camera(n).id for n in scene.camera_names]
    Ks = np.stack([renderer.K(c) for c in cams])
    w2c = np.stack([invert(cam_to_world(data, c)) for c in cams])
    # Only the pixels that can see the crop box are drawn (rendering.py: windows).
    windows = [crop_window(lo, hi, T, K, cfg.width, cfg.height) for T, K in zip(w2c, Ks)]
    frames = [renderer.render(data, c, window=win) if win is not None else None for c, win in zip(cams, windows)]
    t1 = time.perf_counter()

    xyz, rgb, part = [], [], []
    for ci, (f, K, c) in enumerate(zip(frames, Ks, cams)):
        if f is None:
            continue
        v, u = np.nonzero(f.depth > 0)
        u0, v0 = f.window[:2]
        depth = f.depth[v, u]
        if cfg.depth_noise > 0:
            rng = np.random.default_rng([int(scene.cfg.seed), cfg.noise_seed, int(round(float(data.time) * 1e6)), ci])
            depth = np.maximum(depth + rng.normal(0.0, cfg.depth_noise, size=depth.shape).astype(depth.dtype), 1e-4)
        p = transform_points(cam_to_world(data, c).astype(np.float32),
                             backproject_pixels(u + u0, v + v0, depth, K))
        inside = np.all((p >= lo) & (p <= hi), axis=1)
        v, u = v[inside], u[inside]
        xyz.append(p[inside])
        rgb.append(f.rgb[v, u])
        part.append(scene.geom_part[f.geom[v, u]])
    if not xyz:
        raise ScanError(f"no scan camera of {scene.asset['name']} sees the crop box {lo.round(3)}..{hi.round(3)}")
    xyz, rgb, part = np.concatenate(xyz), np.concatenate(rgb), np.concatenate(part).astype(np.int16)
    affordance = _nearest_affordance(xyz, part, poses, cloud)
    from_mesh = np.zeros(len(xyz), bool)
    merged_at = None
    if cfg.merge_mesh_points and mesh_poses is not None:
        k = min(cfg.n_points, len(xyz))
        ci = np.asarray(fpsample.bucket_fps_kdline_sampling(xyz, k, h=cfg.fps_bucket_height, start_idx=0), np.int64)
        camera_scan = Scan(xyz=np.ascontiguousarray(xyz[ci], np.float32), rgb=rgb[ci], part=part[ci],
                           affordance=affordance[ci], from_mesh=from_mesh[ci], K=Ks, world_to_cam=w2c,
                           camera_names=tuple(scene.camera_names), image_size=(cfg.width, cfg.height),
                           crop=np.stack([lo, hi]), part_poses=poses, joints=scene.object_joints(data),
                           asset=scene.asset["name"], part_names=scene.part_names, seed=scene.cfg.seed)
        merged_at = np.asarray(mesh_poses(camera_scan), np.float64)
        if merged_at.shape != poses.shape:
            raise ScanError(f"mesh_poses returned shape {merged_at.shape}, expected {poses.shape}")
        mesh_xyz = cloud.world(merged_at)
    if cfg.merge_mesh_points:
        xyz = np.concatenate([xyz, mesh_xyz])
        rgb = np.concatenate([rgb, cloud.rgb])
        part = np.concatenate([part, cloud.part.astype(np.int16)])
        affordance = np.concatenate([affordance, cloud.affordance])
        from_mesh = np.concatenate([from_mesh, np.ones(len(mesh_xyz), bool)])
    t2 = time.perf_counter()

    if len(xyz) < cfg.n_points:
        raise ScanError(f"only {len(xyz)} points inside the crop box, fewer than n_points={cfg.n_points}; "
                        "use larger images or fewer points")
    idx = fpsample.bucket_fps_kdline_sampling(xyz, cfg.n_points, h=cfg.fps_bucket_height, start_idx=0)
    idx = np.asarray(idx, np.int64)
    t3 = time.perf_counter()
    shown = None
    if cfg.keep_images:  # whole images for display; the points above come from the windows alone
        shown = [renderer.render(data, c) for c in cams]
    return Scan(xyz=np.ascontiguousarray(xyz[idx], np.float32), rgb=rgb[idx], part=part[idx],
                affordance=affordance[idx], from_mesh=from_mesh[idx], K=Ks, world_to_cam=w2c,
                camera_names=tuple(scene.camera_names), image_size=(cfg.width, cfg.height),
                crop=np.stack([lo, hi]), part_poses=poses, joints=scene.object_joints(data),
                asset=scene.asset["name"], part_names=scene.part_names, seed=scene.cfg.seed,
                timings={"render": t1 - t0, "fuse": t2 - t1, "sample": t3 - t2, "total": t3 - t0,
                         "points_before_sampling": int(len(xyz))},
                frames=shown, mesh_poses=merged_at,
                part_images=[np.where(f.geom >= 0, scene.geom_part[f.geom], -1).astype(np.int16) for f in shown]
                if shown is not None else None)


def crop_window(lo: np.ndarray, hi: np.ndarray, world_to_cam: np.ndarray, K: np.ndarray, width: int, height: int
                ) -> tuple[int, int, int, int] | None:
    """Pixel rectangle ``(u0, v0, w, h)`` that holds every pixel whose centre sees a point of the box
    ``lo..hi`` [3] (world), or None when the box is out of view. A point of the box projects inside
    the hull of the corners' projections when all corners lie in front of the camera; otherwise the
    whole image is returned. One pixel of margin on each side."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cam = transform_points(world_to_cam, corners)  # [8, 3]
    if np.any(cam[:, 2] <= 1e-6):
        return (0, 0, width, height)
    uv = project(cam, K)  # [8, 2]
    u0, v0 = np.floor(uv.min(0)).astype(int) - 1
    u1, v1 = np.ceil(uv.max(0)).astype(int) + 2  # exclusive
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, width), min(v1, height)
    if u1 <= u0 or v1 <= v0:
        return None
    return (int(u0), int(v0), int(u1 - u0), int(v1 - v0))


def model_labels(xyz: np.ndarray, part_poses: np.ndarray, cloud: CanonicalCloud, within: float = 0.005
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(part [N] i2, affordance [N] bool) of points [N, 3] from the part models placed at
    ``part_poses`` [P, 4, 4] (e.g. estimated): each point takes the part of the nearest canonical
    point (``points.npz``, moved by the poses) if that lies within ``within`` metres (else -1, not
    on the object), and that point's affordance (the asset's affordance rule, evaluated on the
    canonical points when the asset was built). No ground-truth segmentation is read."""
    world = cloud.world(np.asarray(part_poses, np.float64)).astype(np.float64)
    d, nn = cKDTree(world).query(np.asarray(xyz, np.float64), distance_upper_bound=within)
    hit = np.isfinite(d)
    part = np.full(len(xyz), -1, np.int16)
    affordance = np.zeros(len(xyz), bool)
    part[hit] = cloud.part[nn[hit]]
    affordance[hit] = cloud.affordance[nn[hit]]
    return part, affordance


def model_normals(xyz: np.ndarray, part_poses: np.ndarray, cloud: CanonicalCloud) -> np.ndarray:
    """[N, 3] outward unit normals of points [N, 3] from the part models placed at ``part_poses``
    [P, 4, 4] (e.g. estimated): the mesh normal of the nearest canonical point, turned by its part's
    pose. Exact on a registered model's faces, where a normal fitted to a few scan points of a
    handle 1.4 cm thick mixes its faces."""
    poses = np.asarray(part_poses, np.float64)
    world = cloud.world(poses).astype(np.float64)
    _, nn = cKDTree(world).query(np.asarray(xyz, np.float64))
    n = matvec(poses[cloud.part[nn], :3, :3], cloud.normal[nn].astype(np.float64))
    return (n / np.linalg.norm(n, axis=1, keepdims=True).clip(1e-12)).astype(np.float32)


def _nearest_affordance(xyz: np.ndarray, part: np.ndarray, poses: np.ndarray, cloud: CanonicalCloud) -> np.ndarray:
    """[N] affordance of each camera point: that of the nearest canonical point of its part."""
    out = np.zeros(len(xyz), bool)
    for p in np.unique(part[part >= 0]):
        sel = np.flatnonzero(part == p)
        mine = cloud.part == p
        T = poses[p]
        local = matvec(T[:3, :3].T, xyz[sel].astype(np.float64) - T[:3, 3])
        _, nn = cKDTree(cloud.xyz[mine]).query(local)
        out[sel] = cloud.affordance[mine][nn]
    return out


def write_rerun(scan: Scan, path: Path) -> None:
    """Log the cloud (colour and part labels) and, when kept, each camera's images to ``path``."""
    import rerun as rr

    rec = rr.RecordingStream("vmao_scan", recording_id=f"scan-{scan.asset}-{scan.seed}")
    try:
        rec.save(str(path))
    except Exception as e:  # rerun raises its own error types
        raise ScanError(f"cannot write {path}: {e}") from None
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    # Part colours directly (rerun 0.23's AnnotationContext / class ids need numpy >= 2).
    colours = PART_COLOURS[np.where(scan.part >= 0, scan.part % (len(PART_COLOURS) - 1) + 1, 0)]
    rec.log("world/scan/rgb", rr.Points3D(scan.xyz, colors=scan.rgb, radii=0.002))
    rec.log("world/scan/parts", rr.Points3D(scan.xyz, colors=colours, radii=0.002))
    aff = scan.affordance
    rec.log("world/scan/affordance", rr.Points3D(scan.xyz[aff], colors=(255, 140, 0), radii=0.003))
    w, h = scan.image_size
    for i, name in enumerate(scan.camera_names):
        T = invert(scan.world_to_cam[i])
        base = f"world/cameras/{name}"
        rec.log(base, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        rec.log(base, rr.Pinhole(image_from_camera=scan.K[i], resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF))
        if scan.frames is not None:
            f = scan.frames[i]
            rec.log(f"{base}/rgb", rr.Image(f.rgb))
            rec.log(f"{base}/depth", rr.DepthImage(f.depth, meter=1.0))
            pim = scan.part_images[i]
            rec.log(f"{base}/parts", rr.Image(PART_COLOURS[np.where(pim >= 0, pim % (len(PART_COLOURS) - 1) + 1, 0)]))
    rec.flush(blocking=True)
    rec.disconnect()


def check_writable(path: Path) -> None:
    """Raise :class:`ScanError` unless a file can be created at ``path`` (its folder exists and is writable)."""
    parent = Path(path).parent
    if not parent.is_dir():
        raise ScanError(f"cannot write {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise ScanError(f"cannot write {path}: folder {parent} is not writable")
