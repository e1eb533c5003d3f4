"""Mesh reading, cleaning, convex decomposition and writing for the asset stage.

The OBJ reader is written here rather than taken from trimesh because the converter needs the
per-face ``usemtl`` material, exact face order, errors with file and line, and ``#`` treated as a
comment only at the start of a line (real PartNet ``o`` names contain ``#``). Everything
geometric beyond parsing uses trimesh and CoACD.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import coacd
import numpy as np
import trimesh

from vmao_data.errors import AssetError


@dataclasses.dataclass
class Material:
    rgba: tuple[float, float, float, float]


@dataclasses.dataclass
class ObjMesh:
    """A triangle mesh read from one OBJ file."""

    path: Path
    vertices: np.ndarray  # [V, 3] float64
    faces: np.ndarray  # [F, 3] int64
    face_material: list[str]  # [F] material name per face
    materials: dict[str, Material]  # name -> material, namespaced per file by the caller


def read_mtl(path: Path) -> dict[str, Material]:
    """Kd and d of each ``newmtl`` (Ka, Ks, maps are not used by MuJoCo's renderer here)."""
    mats: dict[str, Material] = {}
    name = None
    kd, d = (0.7, 0.7, 0.7), 1.0
    for lineno, raw in enumerate(path.read_text().splitlines(), 1):
        words = raw.split()
        if not words or words[0].startswith("#"):
            continue
        try:
            if words[0] == "newmtl":
                if name is not None:
                    mats[name] = Material((*kd, d))
                name, kd, d = " ".join(words[1:]), (0.7, 0.7, 0.7), 1.0
            elif words[0] == "Kd":
                kd = tuple(float(v) for v in words[1:4])
            elif words[0] == "d":
                d = float(words[1])
            elif words[0] == "Tr":
                d = 1.0 - float(words[1])
        except (ValueError, IndexError):
            raise AssetError(f"{path} line {lineno}: malformed {words[0]} value {raw.strip()!r}") from None
    if name is not None:
        mats[name] = Material((*kd, d))
    return mats


def read_obj(path: Path) -> ObjMesh:
    """Vertices, triangulated faces (fan) and per-face materials of an OBJ file."""
    vertices: list[list[float]] = []
    faces: list[list[int]] = []
    face_mat: list[str] = []
    materials: dict[str, Material] = {}
    current = ""
    for lineno, raw in enumerate(path.read_text().splitlines(), 1):
        words = raw.split()
        if not words or words[0].startswith("#"):
            continue
        tag = words[0]
        try:
            if tag == "v":
                vertices.append([float(v) for v in words[1:4]])
                if len(vertices[-1]) != 3 or not np.isfinite(vertices[-1]).all():
                    raise ValueError
            elif tag == "f":
                idx = []
                for w in words[1:]:
                    i = int(w.split("/")[0])
                    idx.append(i - 1 if i > 0 else len(vertices) + i)
                if len(idx) < 3 or min(idx) < 0 or max(idx) >= len(vertices):
                    raise IndexError
                for k in range(1, len(idx) - 1):
                    faces.append([idx[0], idx[k], idx[k + 1]])
                    face_mat.append(current)
            elif tag == "usemtl":
                current = " ".join(words[1:])
            elif tag == "mtllib":
                mtl = path.parent / " ".join(words[1:])
                if not mtl.is_file():
                    raise AssetError(f"{path} line {lineno}: material library {mtl.name} not found")
                materials.update(read_mtl(mtl))
        except ValueError:
            raise AssetError(f"{path} line {lineno}: malformed {tag} {raw.strip()!r}") from None
        except IndexError:
            raise AssetError(f"{path} line {lineno}: face {raw.strip()!r} refers to a missing vertex") from None
    if not faces:
        raise AssetError(f"{path}: empty mesh (no faces)")
    for m in set(face_mat) - set(materials):
        materials[m] = Material((0.7, 0.7, 0.7, 1.0))
    return ObjMesh(path, np.array(vertices, float), np.array(faces, np.int64), face_mat, materials)


def remove_double_sided(vertices: np.ndarray, faces: np.ndarray, decimals: int = 9) -> tuple[np.ndarray, np.ndarray, int]:
    """Drop the second copy of triangles that appear twice (once per winding), as in real PartNet meshes.

    Vertices are matched by position, so duplicates with their own vertex copies are found too.
    Returns (vertices, faces, number of faces removed); faces keep their first occurrence's order.
    """
    _, inverse = np.unique(np.round(vertices, decimals), axis=0, return_inverse=True)
    key = np.sort(inverse.reshape(-1)[faces], axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    keep = np.sort(first)
    return vertices, faces[keep], len(faces) - len(keep)


def check_volume(mesh: trimesh.Trimesh, where: str) -> None:
    """Refuse meshes with no area or no extent in some direction (flat or degenerate)."""
    if mesh.area <= 1e-12:
        raise AssetError(f"{where}: zero-area mesh")
    centred = mesh.vertices - mesh.vertices.mean(0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[-1] <= 1e-9 * max(sv[0], 1e-12):
        raise AssetError(f"{where}: zero-volume mesh (all vertices lie in one plane)")


@dataclasses.dataclass(frozen=True)
class DecompositionParams:
    """CoACD parameters (recorded in the manifest). threshold: concavity; lower gives more hulls."""

    threshold: float = 0.08
    max_convex_hull: int = 8
    resolution: int = 1000
    mcts_iterations: int = 100
    max_ch_vertex: int = 64
    decimate: bool = True  # enforce max_ch_vertex on each hull
    seed: int = 0


def convex_decomposition(mesh: trimesh.Trimesh, params: DecompositionParams) -> list[trimesh.Trimesh]:
    """Approximate convex decomposition with CoACD; hulls in a deterministic order."""
    coacd.set_log_level("error")
    hulls = coacd.run_coacd(coacd.Mesh(mesh.vertices, mesh.faces), threshold=params.threshold,
                            max_convex_hull=params.max_convex_hull, resolution=params.resolution,
                            mcts_iterations=params.mcts_iterations, max_ch_vertex=params.max_ch_vertex,
                            decimate=params.decimate, seed=params.seed)
    out = [trimesh.Trimesh(np.asarray(v), np.asarray(f), process=True) for v, f in hulls]
    out = [h for h in out if h.volume > 1e-12]
    # Order by centroid so the file names do not depend on CoACD's internal order.
    out.sort(key=lambda h: tuple(np.round(h.centroid, 6)))
    return out


def obj_text(vertices: np.ndarray, faces: np.ndarray) -> str:
    """Minimal OBJ (v, f) with fixed precision, so equal geometry gives equal bytes."""
    lines = [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    return "\n".join(lines) + "\n"
