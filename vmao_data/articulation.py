"""URDF links and joints -> rigid parts (MuJoCo bodies) with their joints, helper links merged away.

A *part* is a link that carries geometry. Empty helper links (``base``, ``link_0_helper``) and
fixed joints are folded into the next part below them: a PartNet "slider+" (prismatic joint to a
helper link, continuous joint to the lid) becomes one MuJoCo body with a slide and a hinge joint.

For joints j_1..j_k between part P and part C with origins O_i and motions M_i(q_i),
``T_C = T_P O_1 M_1 O_2 M_2 ... O_k M_k``. MuJoCo applies a body's joints in order in the body
frame ``B = O_1 ... O_k``, so joint i is written conjugated by ``S_i = O_{i+1} ... O_k``:
axis ``R_S^T a_i`` through the anchor ``-R_S^T p_S``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vmao_data.errors import AssetError
from vmao_data.partnet import MeshRef, PartNetObject


@dataclasses.dataclass
class PartJoint:
    """A joint of a part's body, in that body's frame (scaled to metres)."""

    name: str
    type: str  # hinge | slide
    axis: np.ndarray  # [3] unit
    anchor: np.ndarray  # [3] point on the axis
    range: tuple[float, float] | None  # radians (hinge) or metres (slide); None: unlimited


@dataclasses.dataclass
class Part:
    """One rigid part: a MuJoCo body. ``frame`` is the body frame in its parent part's frame."""

    name: str  # the URDF link name, e.g. "link_1"
    semantic: str  # from semantics.txt, e.g. "bottle_body"
    parent: str | None
    frame: np.ndarray  # [4, 4]; for the root part: in the object frame
    joints: list[PartJoint]
    visuals: list[tuple[MeshRef, np.ndarray]]  # (mesh, [4, 4] mesh -> body frame)
    collisions: list[tuple[MeshRef, np.ndarray]]


def _motion_conjugate(S: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis and anchor of a motion about ``axis`` through the origin, seen from frame S."""
    R, p = S[:3, :3], S[:3, 3]
    return R.T @ axis, -R.T @ p


def build_parts(obj: PartNetObject, scale: float) -> list[Part]:
    """Parts in depth-first order (root first). Raises on cycles, several parents or several roots."""
    urdf = f"{obj.folder.name}/mobility.urdf"
    parent_joint: dict[str, object] = {}
    for j in obj.joints:
        if j.child in parent_joint:
            raise AssetError(f"{urdf}: link {j.child!r} has two parent joints, "
                             f"{parent_joint[j.child].name!r} and {j.name!r}")
        parent_joint[j.child] = j
    # A cycle: following parent joints from some link comes back to it.
    for start in obj.links:
        seen, link = [], start
        while link in parent_joint:
            j = parent_joint[link]
            if j.name in seen:
                cycle = seen[seen.index(j.name):]
                raise AssetError(f"{urdf}: joint cycle {' -> '.join(cycle + [j.name])}")
            seen.append(j.name)
            link = j.parent
    roots = [name for name in obj.links if name not in parent_joint]
    if len(roots) != 1:
        raise AssetError(f"{urdf}: expected one root link, found {len(roots)}: {roots}")
    children: dict[str, list] = {}
    for j in obj.joints:
        children.setdefault(j.parent, []).append(j)

    def scaled(T: np.ndarray) -> np.ndarray:
        T = T.copy()
        T[:3, 3] *= scale
        return T

    parts: list[Part] = []

    def visit(link: str, part: Part | None, T0: np.ndarray, pending: list) -> None:
        """``T0``: frame of the link above ``pending`` in ``part``'s frame (or the object frame);
        ``pending``: (scaled origin, joint) of the joints since then."""
        info = obj.links[link]
        if info.has_geometry:
            B = T0.copy()
            for O, _ in pending:
                B = B @ O
            movable = [i for i, (_, j) in enumerate(pending) if j.type != "fixed"]
            if part is None and movable:
                raise AssetError(f"{urdf}: movable joint {pending[movable[0]][1].name!r} "
                                 "above the first link with geometry")
            if part is None or movable:
                joints = []
                for i in movable:
                    j = pending[i][1]
                    S = np.eye(4)
                    for O_next, _ in pending[i + 1:]:
                        S = S @ O_next
                    axis, anchor = _motion_conjugate(S, j.axis)
                    rng = None if j.lower is None else (
                        (j.lower * scale, j.upper * scale) if j.type == "prismatic" else (j.lower, j.upper))
                    joints.append(PartJoint(j.name, "slide" if j.type == "prismatic" else "hinge",
                                            axis, anchor, rng))
                part = Part(link, obj.semantics.get(link, ("", link))[1], part.name if part else None,
                            B, joints, [], [])
                parts.append(part)
                B = np.eye(4)
            # else: a link fixed to ``part`` adds its meshes to it, at B in the part frame.
            part.visuals += [(m, B @ scaled(m.origin)) for m in info.visuals]
            part.collisions += [(m, B @ scaled(m.origin)) for m in (info.collisions or info.visuals)]
            T0, pending = B, []
        for j in sorted(children.get(link, []), key=lambda j: j.name):
            visit(j.child, part, T0, pending + [(scaled(j.origin), j)])

    visit(roots[0], None, np.eye(4), [])
    if not parts:
        raise AssetError(f"{urdf}: no link has geometry")
    return parts


def joint_motion(j: PartJoint, q: float) -> np.ndarray:
    """[4, 4] motion of one joint at value q, in its body frame."""
    M = np.eye(4)
    if j.type == "slide":
        M[:3, 3] = j.axis * q
        return M
    x, y, z = j.axis
    c, s, C = np.cos(q), np.sin(q), 1 - np.cos(q)
    R = np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                  [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                  [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])
    M[:3, :3] = R
    M[:3, 3] = j.anchor - R @ j.anchor
    return M


def part_transforms(parts: list[Part], q: list[float] | None = None) -> dict[str, np.ndarray]:
    """Forward kinematics: each part's [4, 4] pose in the object frame for joint values q
    (one per joint, in part order; zeros by default). Parts must be root-first, as built."""
    q = list(q) if q is not None else [0.0] * sum(len(p.joints) for p in parts)
    out: dict[str, np.ndarray] = {}
    k = 0
    for p in parts:
        T = (out[p.parent] if p.parent else np.eye(4)) @ p.frame
        for j in p.joints:
            T = T @ joint_motion(j, q[k])
            k += 1
        out[p.name] = T
    return out
