"""Per-point contact probability maps: the training targets ``p_c`` of the CVAE.

A successful grasp is a tuple of finger contact points (two for a parallel gripper). Its map
gives every scan point, for each finger, ``exp(-d^2 / (2 sigma^2))`` with ``d`` the distance to
that finger's contact point, rescaled so the closest scan point gets exactly 1. The rescaling
matters because the contact point rarely coincides with a scan point: without it the peak
of the target would depend on the sampling density, and the argmax of the map is always the
scan point nearest the contact. It is computed in log space, so a contact point far from all
scan points still gives a peak of 1 instead of 0/0.
"""

from __future__ import annotations

import numpy as np
import torch


def contact_labels_batch(xyz: torch.Tensor, finger_points: torch.Tensor, sigma: float) -> torch.Tensor:
    """``xyz [B, N, 3]``, ``finger_points [B, F, 3]`` -> float32 ``[B, N, F]`` in [0, 1], max exactly 1 per channel."""
    xyz = torch.as_tensor(xyz)
    finger_points = torch.as_tensor(finger_points)
    if not sigma > 0:
        raise ValueError(f"contact_labels: sigma must be > 0, got {sigma}")
    if xyz.dim() != 3 or xyz.shape[-1] != 3 or xyz.shape[1] == 0:
        raise ValueError(f"contact_labels: xyz must be [B, N>0, 3], got {tuple(xyz.shape)}")
    if finger_points.dim() != 3 or finger_points.shape[-1] != 3 or finger_points.shape[0] != xyz.shape[0]:
        raise ValueError(f"contact_labels: finger_points must be [B={xyz.shape[0]}, F, 3], "
                         f"got {tuple(finger_points.shape)}")
    xyz = xyz.to(torch.float64)
    finger_points = finger_points.to(xyz)
    d2 = ((xyz.unsqueeze(2) - finger_points.unsqueeze(1)) ** 2).sum(-1)  # [B, N, F]
    d2 = d2 - d2.min(dim=1, keepdim=True).values
    return torch.exp(-d2 / (2.0 * sigma * sigma)).to(torch.float32)


def contact_labels(xyz, finger_points, sigma: float):
    """``xyz [N, 3]``, ``finger_points [2, 3]`` -> float32 ``[N, 2]`` (one column per finger).

    Accepts torch tensors or numpy arrays and returns the same kind. ``sigma`` is in the
    units of ``xyz`` (metres).
    """
    as_numpy = isinstance(xyz, np.ndarray)
    xyz_t, fp_t = torch.as_tensor(xyz), torch.as_tensor(finger_points)
    if xyz_t.dim() != 2 or fp_t.dim() != 2:
        raise ValueError(f"contact_labels: expected xyz [N, 3] and finger_points [F, 3], "
                         f"got {tuple(xyz_t.shape)} and {tuple(fp_t.shape)}")
    out = contact_labels_batch(xyz_t[None], fp_t[None], sigma)[0]
    return out.numpy() if as_numpy else out
