"""Part-level 6D pose estimation from a scan (paper 3.4 uses DenseFusion; here the interface and two
estimators that need no training).

``PoseEstimator.estimate(scan, asset, prior=None) -> {part name: [4, 4] world pose of the part body frame}``
(``prior``: the previous estimate of the same object, same form, or None)

- :class:`OracleEstimator`: the ground truth stored in the scan (ablations, data generation).
- :class:`ICPEstimator`: model-based registration of the points the cameras saw on each part
  (``scan.part == p`` and not ``from_mesh``; the merged mesh points sit at the true poses):

  1. per part, align the observed points to the part model (its visual mesh, densely sampled:
     every observed point has a true counterpart on the model, not the other way round for a
     partial view): centroid + PCA axes with the four proper sign choices, each refined by
     point-to-plane ICP at shrinking correspondence distances (Open3D);
  2. articulation: a single part is often symmetric in what the cameras see (a plier half looks
     the same turned over about its long axis; the two poses differ only on hidden faces). For
     each root-part candidate, the joint values are searched (1-D grid per joint, parents first)
     so the children's observed points fit the kinematic model; the root candidate with the
     smallest total residual wins (the part labels break the whole-object symmetry);
  3. each part is refined once more by ICP from the articulated estimate.

  With a ``prior`` (the run's previous estimate) its pose is one more candidate, refined by ICP
  like the PCA ones and scored with them: where grippers cover half a plier, the PCA starts all
  converged to poses turned by 180 degrees (residual ~6 mm) or to a poor fit (12 mm), and the best of them
  was the flipped one, which sent the OCAO move half a turn the wrong way (paper-small pliers_b
  parallel runs 13, 16, 38); refined from the estimate before the grasp, the true pose fit to 0.6-0.8
  mm and wins on its score. A stale prior (the object moved) only adds a candidate that loses.

  Candidates are scored by the truncated mean point-to-mesh distance (exact, ray-casting) plus a
  small colour-disagreement term.

:func:`pose_errors` reports rotation (degrees) and translation (metres) error per part, and the
mean model-point distance ADD and its symmetric variant ADD-S (metres).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
from scipy.spatial import cKDTree

from vmao_data.errors import VmaoError
from vmao_data.rendering import invert
from vmao_data.scan import CanonicalCloud, Scan


class PoseEstimationError(VmaoError):
    """A scan whose parts cannot be registered (e.g. too few observed points)."""


@runtime_checkable
class PoseEstimator(Protocol):
    def estimate(self, scan: Scan, asset: dict, prior: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """{part name: [4, 4] world pose of the part's body frame}; ``prior``: the previous estimate."""
        ...


class OracleEstimator:
    """The ground-truth part poses recorded in the scan."""

    def estimate(self, scan: Scan, asset: dict, prior: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        return {name: scan.part_poses[i].copy() for i, name in enumerate(scan.part_names)}


@dataclasses.dataclass(frozen=True)
class ICPConfig:
    """Correspondence distances (metres, coarse to fine), iterations per stage, scoring."""

    distances: tuple[float, ...] = (0.02, 0.008, 0.003)
    iterations: int = 40
    min_points: int = 20  # observed points a part needs (the root always; others fall back to FK)
    model_points: int = 6000  # samples of each part's visual mesh (the ICP target)
    truncation: float = 0.005  # residuals are truncated here when scoring
    colour_weight: float = 0.002  # metres of residual per unit of mean colour distance (0..1)
    articulated: bool = True  # choose among the candidates with the kinematic model (step 2)
    joint_grid: int = 73  # values per joint in the coarse search (then a 9-step local refinement)
    # Open3D's ICP sums in parallel, in an order that varies from run to run: the same input gives
    # poses that differ in the last bits (up to ~2e-15 seen). Each ICP result is snapped to this grid
    # (m, and rad of its rotation vector) so that the same scan gives the same estimate: a result
    # falls on the other side of a grid line only when the jitter straddles one (~1e-6 per value).
    snap: float = 1e-9


class ICPEstimator:
    """Per-part ICP to the part meshes, disambiguated by the object's kinematics."""

    def __init__(self, cfg: ICPConfig = ICPConfig()):
        self.cfg = cfg

    def estimate(self, scan: Scan, asset: dict, prior: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """{part name: [4, 4] world pose}; ``prior`` (part name -> [4, 4], e.g. the previous estimate
        of this object) adds its poses as initialisations beside the PCA ones (module docstring)."""
        names = scan.part_names
        prior = prior or {}
        obs = [scan.xyz[(scan.part == i) & ~scan.from_mesh].astype(np.float64) for i in range(len(names))]
        rgb = [scan.rgb[(scan.part == i) & ~scan.from_mesh] for i in range(len(names))]
        root = names.index(asset["root"])
        if len(obs[root]) < self.cfg.min_points:
            raise PoseEstimationError(f"root part {names[root]!r}: only {len(obs[root])} observed points in the "
                                      f"scan (need {self.cfg.min_points})")
        models = [PartModel.load(asset, n, self.cfg.model_points, seed=i) for i, n in enumerate(names)]
        seen = [len(o) >= self.cfg.min_points for o in obs]
        if not self.cfg.articulated or not asset["joints"]:
            missing = [n for n, s in zip(names, seen) if not s]
            if missing:
                raise PoseEstimationError(f"parts {missing}: too few observed points (need {self.cfg.min_points})")
            return {n: self._best_candidate(obs[i], rgb[i], models[i], prior.get(n))[0] for i, n in enumerate(names)}

        from vmao_data.scene import ObjectKinematics

        kin = ObjectKinematics.from_asset(asset)
        score = lambda i, pose: self._score(obs[i], rgb[i], models[i], pose) if seen[i] else 0.0  # noqa: E731
        best, best_total = None, math.inf
        for root_pose in self._candidates(obs[root], models[root], prior.get(names[root])):
            joints, poses = self._search_joints(kin, asset, root_pose, score)
            total = sum(score(i, poses[i]) for i in range(len(names)))
            if total < best_total:
                best, best_total = poses, total
        out = {}
        for i, n in enumerate(names):
            pose = best[i]
            if seen[i]:  # a final per-part ICP from the articulated estimate
                refined = self._icp(obs[i], models[i], invert(pose), self.cfg.distances[-1:])
                if self._score(obs[i], rgb[i], models[i], refined) <= score(i, pose):
                    pose = refined
            out[n] = pose
        return out

    # -- steps ---------------------------------------------------------------------------------

    def _candidates(self, obs: np.ndarray, model: "PartModel", prior: np.ndarray | None = None) -> list[np.ndarray]:
        """[4, 4] part poses: the four PCA initialisations and the ``prior`` pose (if any), each
        refined by ICP."""
        starts = _pca_candidates(obs, model.xyz) + ([] if prior is None else [invert(prior)])
        return [self._icp(obs, model, T, self.cfg.distances) for T in starts]

    def _best_candidate(self, obs, rgb, model, prior=None) -> tuple[np.ndarray, float]:
        scored = [(P, self._score(obs, rgb, model, P)) for P in self._candidates(obs, model, prior)]
        return min(scored, key=lambda x: x[1])

    def _search_joints(self, kin, asset: dict, root_pose: np.ndarray, score) -> tuple[np.ndarray, np.ndarray]:
        """Joint values (parents first, one at a time) that best explain each joint's child part."""
        joints = np.array([j["home"] for j in asset["joints"]], float)
        part_index = {p["name"]: i for i, p in enumerate(asset["parts"])}
        for k, j in enumerate(asset["joints"]):
            lo, hi = j["range"] if j["range"] else (-math.pi, math.pi)
            child = part_index[j["part"]]

            def cost(q):
                joints[k] = q
                return score(child, kin.part_poses(root_pose, joints)[child])

            grid = np.linspace(lo, hi, self.cfg.joint_grid)
            q = grid[int(np.argmin([cost(q) for q in grid]))]
            step = (hi - lo) / (self.cfg.joint_grid - 1)
            fine = np.clip(q + np.linspace(-step, step, 9), lo, hi)
            joints[k] = fine[int(np.argmin([cost(q) for q in fine]))]
        return joints, kin.part_poses(root_pose, joints)

    def _icp(self, obs: np.ndarray, model: "PartModel", world_to_part: np.ndarray, distances) -> np.ndarray:
        """Point-to-plane ICP of the observed points onto the model; returns the part pose [4, 4]."""
        import open3d as o3d

        reg = o3d.pipelines.registration
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(obs))
        T = world_to_part
        for dist in distances:
            T = reg.registration_icp(src, model.o3d, dist, T, reg.TransformationEstimationPointToPlane(),
                                     reg.ICPConvergenceCriteria(max_iteration=self.cfg.iterations)).transformation
        return snap_pose(invert(np.asarray(T)), self.cfg.snap)

    def _score(self, obs: np.ndarray, rgb: np.ndarray, model: "PartModel", pose: np.ndarray) -> float:
        """Truncated mean point-to-mesh distance (metres) + weighted colour disagreement."""
        local = (obs - pose[:3, 3]) @ pose[:3, :3]
        d = np.minimum(model.distance(local), self.cfg.truncation).mean()
        return float(d + self.cfg.colour_weight * model.colour_distance(local, rgb))


@dataclasses.dataclass
class PartModel:
    """A part's visual mesh in its body frame: dense samples with normals and colours (Open3D cloud
    for ICP) and a ray-casting scene for exact point-to-surface distances."""

    xyz: np.ndarray  # [M, 3]
    normal: np.ndarray  # [M, 3]
    rgb: np.ndarray  # [M, 3] u1
    o3d: object  # open3d.geometry.PointCloud with normals
    scene: object  # open3d.t.geometry.RaycastingScene
    tree: cKDTree

    @classmethod
    def load(cls, asset: dict, part: str, n: int, seed: int = 0) -> "PartModel":
        import open3d as o3d
        import trimesh

        files = sorted((Path(asset["dir"]) / "meshes").glob(f"{part}_visual_*.obj"))
        if not files:
            raise PoseEstimationError(f"asset {asset['name']!r}: no visual mesh for part {part!r}")
        mtl = _material_colours(Path(asset["dir"]) / asset["mjcf"])
        meshes, colours = [], []
        for f in files:
            m = trimesh.load(f, process=False, force="mesh")
            k = f.stem.rsplit("_", 1)[1]
            meshes.append(m)
            colours.append(np.tile(mtl.get(f"{asset['name']}/{part}/mat_{k}", (128, 128, 128)), (len(m.faces), 1)))
        mesh = trimesh.util.concatenate(meshes)
        face_rgb = np.concatenate(colours).astype(np.uint8)
        xyz, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
        xyz = np.asarray(xyz, float)
        normal = np.asarray(mesh.face_normals[face], float)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
        cloud.normals = o3d.utility.Vector3dVector(normal)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                            o3d.core.Tensor(mesh.faces.astype(np.uint32)))
        return cls(xyz, normal, face_rgb[face], cloud, scene, cKDTree(xyz))

    def distance(self, pts: np.ndarray) -> np.ndarray:
        """[N] unsigned distance of body-frame points [N, 3] to the surface."""
        import open3d as o3d

        return self.scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()

    def colour_distance(self, pts: np.ndarray, rgb: np.ndarray, within: float = 0.01) -> float:
        """Mean |rgb - colour of the nearest sample| / 255 over body-frame points [N, 3]; a point with
        no sample ``within`` metres counts 0.5 (far points are judged by their distance alone)."""
        d, nn = self.tree.query(pts, distance_upper_bound=within)
        near = np.isfinite(d)
        diff = np.full(len(pts), 0.5)
        diff[near] = np.abs(rgb[near].astype(float) - self.rgb[nn[near]].astype(float)).mean(1) / 255.0
        return float(diff.mean())


def snap_pose(T: np.ndarray, step: float) -> np.ndarray:
    """[4, 4] ``T`` with its translation and rotation vector rounded to multiples of ``step`` (0: as is)."""
    if step <= 0:
        return T
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    rv = np.round(Rotation.from_matrix(T[:3, :3]).as_rotvec() / step) * step
    out[:3, :3] = Rotation.from_rotvec(rv).as_matrix()
    out[:3, 3] = np.round(T[:3, 3] / step) * step
    return out


def _material_colours(mjcf: Path) -> dict[str, tuple[int, int, int]]:
    """Material name -> rgb (0..255) from the asset's MJCF."""
    import xml.etree.ElementTree as ET

    out = {}
    for m in ET.parse(mjcf).getroot().iter("material"):
        rgba = [float(v) for v in m.get("rgba", "0.5 0.5 0.5 1").split()]
        out[m.get("name")] = tuple(int(round(255 * c)) for c in rgba[:3])
    return out


def _pca_candidates(obs: np.ndarray, model: np.ndarray) -> list[np.ndarray]:
    """[4, 4] world -> part transforms aligning centroids and principal axes (4 proper sign flips)."""
    def frame(p):
        c = p.mean(0)
        _, _, vt = np.linalg.svd(p - c, full_matrices=False)
        R = vt.T.copy()
        if np.linalg.det(R) < 0:
            R[:, 2] *= -1
        return c, R

    co, Ro = frame(obs)
    cm, Rm = frame(model)
    out = []
    for sx, sy in itertools.product((1.0, -1.0), repeat=2):
        R = Rm @ np.diag([sx, sy, sx * sy]) @ Ro.T
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = cm - R @ co
        out.append(T)
    return out


def pose_errors(estimated: dict[str, np.ndarray], truth: dict[str, np.ndarray],
                cloud: CanonicalCloud | None = None, part_names: tuple[str, ...] = ()) -> dict[str, dict[str, float]]:
    """Per part: ``rotation_deg`` (geodesic angle), ``translation_m`` (of the body origin) and, given the
    canonical ``cloud`` and ``part_names``, ``add_m`` (mean model-point distance) and ``adds_m`` (mean
    distance to the closest model point, for symmetric parts)."""
    out = {}
    for name, T in truth.items():
        if name not in estimated:
            raise PoseEstimationError(f"no estimate for part {name!r}")
        E = estimated[name]
        R = E[:3, :3].T @ T[:3, :3]
        angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))
        row = {"rotation_deg": angle, "translation_m": float(np.linalg.norm(E[:3, 3] - T[:3, 3]))}
        if cloud is not None and name in part_names:
            pts = cloud.xyz[cloud.part == part_names.index(name)].astype(np.float64)
            a = pts @ E[:3, :3].T + E[:3, 3]
            b = pts @ T[:3, :3].T + T[:3, 3]
            row["add_m"] = float(np.linalg.norm(a - b, axis=1).mean())
            row["adds_m"] = float(cKDTree(b).query(a)[0].mean())
        out[name] = row
    return out
