"""Dataset -> tensors: training samples, their contact labels, the scene split and batch order.

A *sample* is one (successful episode, arm): the episode's scan and that arm's two finger
contact points. Only ``success == True`` episodes give samples -- the paper trains on the pool
of successful contact tuples. Its target is the per-point, per-finger contact probability map
of :func:`vmao_model.labels.contact_labels_batch` (a Gaussian of the distance to each finger's
contact point, width ``sigma`` metres).

An episode is one scene (its own object pose, joint angles and scan), so the train /
validation split is drawn over episode ids: the two arms of one episode always land on the
same side. Batch order is a pure function of (seed, step), which makes a resumed run draw
exactly the batches an uninterrupted one would.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from vmao_data.dataset import Dataset
from vmao_data.errors import VmaoError

from .geometry import Geometry
from .labels import contact_labels_batch

# Small per-episode fields read once for the whole dataset; scans are read per batch.
INDEX_FIELDS = ("episode_id", "success", "contact_points", "contact_part", "contact_scan")
SCAN_FIELDS = ("scan_xyz", "scan_rgb")
_SPLIT_STREAM, _ORDER_STREAM = 0x5911, 0x0BD3  # separate seed streams for split and batch order


class TrainError(VmaoError):
    """A dataset, configuration or run folder that training cannot use."""


@dataclasses.dataclass(frozen=True)
class Samples:
    """One row per training sample (S rows); ``position`` is the episode's row in the dataset."""

    position: np.ndarray    # [S] i8
    episode_id: np.ndarray  # [S] i8
    arm: np.ndarray         # [S] i8
    part: np.ndarray        # [S] i8, the object part that arm grasped
    fingers: np.ndarray     # [S, 2, 3] f4, finger 1 / finger 2 contact points, world frame of that scan
    scan: np.ndarray        # [S] i8, which of the episode's scans the grasp saw (its group's, paper 3.2)

    def __len__(self) -> int:
        return len(self.position)

    def take(self, idx) -> "Samples":
        idx = np.asarray(idx, np.int64)
        return Samples(*(getattr(self, f.name)[idx] for f in dataclasses.fields(self)))

    def rows(self) -> list[dict]:
        """``[{episode_id, arm, part}, ...]`` for split.json."""
        return [{"episode_id": int(e), "arm": int(a), "part": int(p)}
                for e, a, p in zip(self.episode_id, self.arm, self.part)]


@dataclasses.dataclass
class Batch:
    """``xyz [B, N, 3]`` (m), ``rgb [B, N, 3]`` in [0, 1], ``labels [B, N, 2]`` in [0, 1]; float32.
    ``geometry``: the scans' cached centroids and neighbourhoods, or None (the model computes them)."""

    xyz: torch.Tensor
    rgb: torch.Tensor
    labels: torch.Tensor
    episode_id: np.ndarray  # [B]
    arm: np.ndarray         # [B]
    geometry: Geometry | None = None

    def to(self, device) -> "Batch":
        return dataclasses.replace(self, xyz=self.xyz.to(device), rgb=self.rgb.to(device),
                                   labels=self.labels.to(device),
                                   geometry=None if self.geometry is None else self.geometry.to(device))


def rgb_to_float(rgb) -> torch.Tensor:
    """Scan colours as the network sees them: ``uint8`` 0..255 -> float32 in [0, 1]; floats pass."""
    t = torch.as_tensor(np.asarray(rgb) if not isinstance(rgb, torch.Tensor) else rgb)
    return t.to(torch.float32) / 255.0 if t.dtype == torch.uint8 else t.to(torch.float32)


def successful_samples(ds: Dataset) -> Samples:
    """Every (successful episode, arm) of ``ds``, in episode_id order then arm order."""
    n = len(ds)
    block = ds.read_block(0, n, INDEX_FIELDS)
    ok = np.flatnonzero(np.asarray(block["success"], bool))
    arms = ds.config.arms
    position = np.repeat(ok, arms).astype(np.int64)
    arm = np.tile(np.arange(arms, dtype=np.int64), len(ok))
    return Samples(position=position, episode_id=np.asarray(block["episode_id"], np.int64)[position], arm=arm,
                   part=np.asarray(block["contact_part"], np.int64)[position, arm],
                   fingers=np.asarray(block["contact_points"], np.float32)[position, arm],
                   scan=np.asarray(block["contact_scan"], np.int64)[position, arm])


@dataclasses.dataclass(frozen=True)
class Split:
    """Scenes (episode ids, ascending) on each side; ``seed`` and ``val_fraction`` made it."""

    seed: int
    val_fraction: float
    train_episodes: tuple[int, ...]
    val_episodes: tuple[int, ...]

    def to_dict(self) -> dict:
        return {"seed": self.seed, "val_fraction": self.val_fraction, "unit": "scene (episode_id)",
                "train_episodes": list(self.train_episodes), "val_episodes": list(self.val_episodes)}

    def masks(self, samples: Samples) -> tuple[np.ndarray, np.ndarray]:
        """Boolean ``[S]`` masks of the training and validation samples."""
        return (np.isin(samples.episode_id, self.train_episodes), np.isin(samples.episode_id, self.val_episodes))


def split_scenes(episode_ids, val_fraction: float, seed: int) -> Split:
    """A seeded split of the distinct scenes: ``round(val_fraction * scenes)`` go to validation,
    at least one on each side when ``val_fraction > 0``."""
    scenes = np.unique(np.asarray(episode_ids, np.int64))
    if not 0.0 <= val_fraction < 1.0:
        raise TrainError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if len(scenes) == 0:
        raise TrainError("no successful episodes: nothing to train on")
    n_val = 0
    if val_fraction > 0:
        if len(scenes) < 2:
            raise TrainError(f"a validation split needs at least 2 scenes, the dataset has {len(scenes)} "
                             f"successful episode(s); set val_fraction to 0")
        n_val = min(len(scenes) - 1, max(1, round(val_fraction * len(scenes))))
    order = np.random.default_rng([seed, _SPLIT_STREAM]).permutation(len(scenes))
    val = np.sort(scenes[order[:n_val]])
    train = np.sort(scenes[order[n_val:]])
    return Split(seed, float(val_fraction), tuple(map(int, train)), tuple(map(int, val)))


def batch_indices(n: int, batch: int, step: int, seed: int) -> np.ndarray:
    """Sample indices ``[batch]`` (into ``range(n)``) of training step ``step`` (0-based).

    Epoch ``e`` is the permutation drawn by ``numpy.random.default_rng([seed, ORDER, e])``; step
    ``s`` takes items ``s*batch .. (s+1)*batch - 1`` of the epochs laid end to end. Stateless, so
    resuming at any step gives the same order as never stopping.
    """
    if n < 1:
        raise TrainError("no training samples")
    flat = np.arange(step * batch, (step + 1) * batch, dtype=np.int64)
    epochs, within = np.divmod(flat, n)
    perms = {int(e): np.random.default_rng([seed, _ORDER_STREAM, int(e)]).permutation(n) for e in np.unique(epochs)}
    return np.array([perms[int(e)][i] for e, i in zip(epochs, within)], np.int64)


class ContactData:
    """Reads scans of ``samples`` from ``ds`` and labels them (``sigma`` m) into :class:`Batch` es,
    with their geometry from ``geometry`` (a :class:`~vmao_model.geometry_cache.GeometryCache`) if given."""

    def __init__(self, ds: Dataset, samples: Samples, sigma: float, geometry=None):
        if not sigma > 0:
            raise TrainError(f"sigma must be > 0 (metres), got {sigma}")
        self.ds, self.samples, self.sigma, self.geometry = ds, samples, float(sigma), geometry

    def __len__(self) -> int:
        return len(self.samples)

    def scan(self, position: int, scan: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``scan_xyz [N, 3] f4``, ``scan_rgb [N, 3] u1``: scan ``scan`` of the episode at dataset row
        ``position`` (its grasp groups' scans, in order)."""
        block = self.ds.read_block(int(position), int(position) + 1, SCAN_FIELDS)
        return block["scan_xyz"][0, scan], block["scan_rgb"][0, scan]

    def batch(self, idx) -> Batch:
        """The samples ``idx`` (indices into ``self.samples``) as one batch, each on the scan its
        grasp saw; each (episode, scan) is read once."""
        s = self.samples.take(idx)
        keys = list(zip(s.position.tolist(), s.scan.tolist()))
        scans = {k: self.scan(*k) for k in dict.fromkeys(keys)}
        xyz = torch.from_numpy(np.stack([scans[k][0] for k in keys]))
        rgb = rgb_to_float(np.stack([scans[k][1] for k in keys]))
        labels = contact_labels_batch(xyz, torch.from_numpy(s.fingers), self.sigma)
        geometry = None
        if self.geometry is not None:
            geometry = self.geometry.batch(list(zip(s.episode_id.tolist(), s.scan.tolist())),
                                           [scans[k][0] for k in keys])
        return Batch(xyz=xyz, rgb=rgb, labels=labels, episode_id=s.episode_id, arm=s.arm, geometry=geometry)
