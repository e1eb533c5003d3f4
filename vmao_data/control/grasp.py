"""From a tuple of finger contact points to gripper poses (paper 3.3: "contact points -> 6D pose").

A grasp pose puts the pads' centre on the midpoint of the two contacts with the grip site's +x
along ``finger2 - finger1``; the remaining freedom is the rotation about that closing axis, i.e.
the approach direction. Candidates are spread all around the closing axis (every 30 degrees): a
part resting on the table can only be approached from above the table plane (and never from
below it), but once a part is off the table horizontal and upward approaches are feasible too
(paper, appendix: after lifting, horizontal and vertical grasps both are). A laptop base's
overhanging front, pinched top and bottom, has a vertical closing axis and is approached
horizontally. Candidates are ranked by :func:`rank_candidates`: approach along the arm's reach,
and from above for parts on the table.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from vmao_data.control.linalg import axis_rotation, matmul, norm

APPROACH_STEP = math.pi / 6  # spacing of approach directions about the closing axis


@dataclasses.dataclass(frozen=True)
class ContactTuple:
    """One arm's grasp: finger 1 and finger 2 contact points, [3] each, in the *part's* frame, so
    the grasp stays attached to the part when earlier grasps have moved it."""

    part: int  # index into the asset's parts
    finger1: np.ndarray
    finger2: np.ndarray
    index1: int = -1  # indices into the scan or canonical cloud, when known
    index2: int = -1

    def world(self, part_pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(finger 1, finger 2) in the world for the part at ``part_pose`` [4, 4]."""
        R, t = part_pose[:3, :3], part_pose[:3, 3]
        return matmul(R, np.asarray(self.finger1, float)) + t, matmul(R, np.asarray(self.finger2, float)) + t


def grasp_candidates(finger1: np.ndarray, finger2: np.ndarray, pad_offset: float, table_z: float | None,
                     tip_points: np.ndarray | None, clearance: float = 0.002, inward: np.ndarray | None = None,
                     offset: float = 0.0) -> list[np.ndarray]:
    """Grip-site poses [4, 4] for finger contact points [3] (world), one per approach direction.

    ``pad_offset``: distance from the grip site back to the pad centre along the approach axis;
    ``table_z``: the table top when the part rests on it, None once it is lifted. On the table,
    approaches from below the table plane are left out, and a downward approach is raised straight
    up until the lowest of ``tip_points`` [M, 3] (the fingers in the grip-site frame,
    ``arms.finger_points``) clears the top by ``clearance``. Straight up, not back along the
    approach: pushed back, a tilted approach also slides along the part (1.4 cm at 60 degrees on a
    plier handle lying on the table), off the end of a handle pinched near its end.
    ``inward`` [3]: from the contacts towards the part's centre; the approach along it (and 15 deg
    either side) comes first — the fingers slide onto an edge in the plane of a thin part (a
    laptop's base front, a screen's top), where the 30-degree grid may pass through the part.
    """
    if table_z is not None and tip_points is None:
        raise ValueError("grasp candidates on the table need the fingers' points (arms.finger_points)")
    finger1, finger2 = np.asarray(finger1, float), np.asarray(finger2, float)
    x = finger2 - finger1
    width = norm(x)
    if width < 1e-6:
        return []
    x = x / width
    down = np.array([0.0, 0.0, -1.0])
    z0 = down - (down * x).sum() * x
    if norm(z0) < 1e-3:  # closing axis vertical: start from a horizontal approach
        z0 = np.cross(x, [1.0, 0.0, 0.0]) if abs(x[0]) < 0.9 else np.cross(x, [0.0, 1.0, 0.0])
    z0 = z0 / norm(z0)
    mid = (finger1 + finger2) / 2
    out = []
    angles = [offset + k * APPROACH_STEP for k in range(int(round(2 * math.pi / APPROACH_STEP)))]
    if inward is not None and offset == 0.0:
        w = np.asarray(inward, float) - (np.asarray(inward, float) * x).sum() * x
        if norm(w) > 1e-6:
            w = w / norm(w)
            a = math.atan2((np.cross(z0, w) * x).sum(), (z0 * w).sum())  # z0 turned by a about x is w
            angles = [a, a + math.pi / 12, a - math.pi / 12] + angles
    for angle in angles:
        z = matmul(axis_rotation(x, angle), z0)
        if table_z is not None and z[2] > 0.26:  # from below the table plane (more than 15 deg up)
            continue
        T = np.eye(4)
        T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
        T[:3, 3] = mid + z * pad_offset
        if table_z is not None and z[2] < -0.2:  # downward: the fingers' lowest point clears the top
            tip_z = T[2, 3] + float((tip_points * T[2, :3]).sum(1).min())  # also sinks when x tilts
            low = table_z + clearance
            if tip_z < low:
                T[2, 3] += low - tip_z
        out.append(T)
    return out


def rank_candidates(cands: list[np.ndarray], reach_from: np.ndarray, on_table: bool) -> list[tuple[float, np.ndarray]]:
    """(score, candidate) pairs, best first: approach along the arm's reach (from the shoulder
    ``reach_from`` [3] to the grasp), and from above while the part is on the table. Stable: ties
    keep the generation order."""
    scores = []
    for T in cands:
        z = T[:3, 2]
        reach = T[:3, 3] - reach_from
        s = (z * reach).sum() / max(norm(reach), 1e-9)
        if on_table:
            s += 1.5 * -z[2]
        scores.append(float(s))
    order = np.argsort(-np.asarray(scores), kind="stable")
    return [(scores[i], cands[i]) for i in order]


def pregrasp(T: np.ndarray, distance: float) -> np.ndarray:
    """The pose ``distance`` back along the approach axis (+z of the grip site)."""
    P = T.copy()
    P[:3, 3] -= T[:3, 2] * distance
    return P
