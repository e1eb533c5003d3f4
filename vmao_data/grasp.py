"""From a tuple of finger contact points to gripper poses (paper 3.3: "contact points -> 6D pose").

Both robosuite grippers share one grip-site convention (checked in the tests): the site's +x axis
points from finger 1 ("left" finger geoms) to finger 2, its +z axis is the approach direction
(palm -> fingertips), and the finger pads sit a few millimetres behind the site along z.

A grasp pose puts the pads' centre on the midpoint of the two contacts with +x along
``finger2 - finger1``; the remaining freedom, the rotation about that axis, is sampled so that the
approach comes from above (it must clear the table) — straight down first, then tilted.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vmao_data.ocao import axis_rotation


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
        return R @ np.asarray(self.finger1) + t, R @ np.asarray(self.finger2) + t


TILTS = (0.0, np.pi / 6, -np.pi / 6, np.pi / 3, -np.pi / 3)  # rotations about the closing axis


def grasp_candidates(finger1: np.ndarray, finger2: np.ndarray, pad_offset: float, min_site_z: float,
                     max_tilt_from_down: float = np.pi / 2.5) -> list[np.ndarray]:
    """Grip-site poses [4, 4] for finger contact points [3] (world frame), best first.

    ``pad_offset``: distance from the grip site back to the pad centre along the approach axis;
    ``min_site_z``: lowest allowed site height (table top plus clearance).
    """
    finger1, finger2 = np.asarray(finger1, float), np.asarray(finger2, float)
    x = finger2 - finger1
    width = np.linalg.norm(x)
    if width < 1e-6:
        return []
    x = x / width
    down = np.array([0.0, 0.0, -1.0])
    z0 = down - (down @ x) * x
    if np.linalg.norm(z0) < 1e-3:  # closing axis vertical: approach horizontally
        z0 = np.cross(x, [1.0, 0.0, 0.0]) if abs(x[0]) < 0.9 else np.cross(x, [0.0, 1.0, 0.0])
    z0 = z0 / np.linalg.norm(z0)
    mid = (finger1 + finger2) / 2
    out = []
    for tilt in TILTS:
        z = axis_rotation(x, tilt) @ z0
        if np.arccos(np.clip(z @ down, -1, 1)) > max_tilt_from_down:
            continue
        T = np.eye(4)
        T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
        T[:3, 3] = mid + z * pad_offset
        if T[2, 3] < min_site_z:  # push back along the approach until the site clears the table
            T[:3, 3] -= z * (min_site_z - T[2, 3]) / max(-z[2], 1e-3)
        out.append(T)
    return out


def pregrasp(T: np.ndarray, distance: float) -> np.ndarray:
    """The pose ``distance`` back along the approach axis (+z of the grip site)."""
    P = T.copy()
    P[:3, 3] -= T[:3, 2] * distance
    return P
