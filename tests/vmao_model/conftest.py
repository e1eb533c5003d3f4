"""Tiny synthetic scenes and a small model configuration for the contact-model tests.

A scene is a grey table (a 0.6 m square at z = 0) with a red box on it at a per-scene
position: 256 points, 176 on the table and 80 on the box. The two finger contacts are the
centres of the box's -x and +x faces -- "opposite sides of the handle".
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from vmao_model import ModelConfig, contact_labels_batch

N_TABLE, N_BOX = 176, 80
BOX_HALF = np.array([0.04, 0.08, 0.04])


@dataclasses.dataclass
class Scenes:
    """``xyz [B, N, 3]``, ``rgb [B, N, 3]``, ``fingers [B, 2, 3]``, ``box [B, N]`` (bool), ``labels [B, N, 2]``."""

    xyz: torch.Tensor
    rgb: torch.Tensor
    fingers: torch.Tensor
    box: torch.Tensor
    labels: torch.Tensor


def _box_surface(rng: np.random.Generator, centre: np.ndarray, n: int) -> np.ndarray:
    """``n`` points on the surface of an axis-aligned box, including both x-face centres."""
    pts = rng.uniform(-1, 1, size=(n, 3))
    axis = rng.integers(0, 3, size=n)
    pts[np.arange(n), axis] = rng.choice([-1.0, 1.0], size=n)
    pts[0], pts[1] = (-1.0, 0.0, 0.0), (1.0, 0.0, 0.0)  # the two contact points lie on the scan
    return centre + pts * BOX_HALF


def make_scenes(n_scenes: int, seed: int = 0, sigma: float = 0.02) -> Scenes:
    """Deterministic scenes; the box centre moves within the table from scene to scene."""
    rng = np.random.default_rng(seed)
    xyz, rgb, fingers, box = [], [], [], []
    for _ in range(n_scenes):
        table = np.c_[rng.uniform(-0.3, 0.3, size=(N_TABLE, 2)), np.zeros(N_TABLE)]
        centre = np.r_[rng.uniform(-0.15, 0.15, size=2), BOX_HALF[2]]
        points = np.r_[_box_surface(rng, centre, N_BOX), table]
        colours = np.r_[np.tile([0.8, 0.1, 0.1], (N_BOX, 1)), np.tile([0.5, 0.5, 0.5], (N_TABLE, 1))]
        colours = colours + rng.normal(0, 0.02, colours.shape)
        xyz.append(points)
        rgb.append(colours)
        fingers.append(centre + np.array([[-1.0, 0, 0], [1.0, 0, 0]]) * BOX_HALF)
        box.append(np.r_[np.ones(N_BOX, bool), np.zeros(N_TABLE, bool)])
    xyz_t = torch.tensor(np.array(xyz), dtype=torch.float32)
    fingers_t = torch.tensor(np.array(fingers), dtype=torch.float32)
    return Scenes(
        xyz=xyz_t,
        rgb=torch.tensor(np.array(rgb), dtype=torch.float32),
        fingers=fingers_t,
        box=torch.tensor(np.array(box)),
        labels=contact_labels_batch(xyz_t, fingers_t, sigma),
    )


# Radii for a 0.6 m scene of 256 points (~4 cm spacing); narrow layers keep the tests fast.
TINY = ModelConfig(
    npoints=(64, 16, 4),
    sa_radius=(0.1, 0.25, 0.6),
    sa_nsample=(16, 16, 8),
    sa_mlps=((16, 32), (32, 64), (64, 64)),
    up_radius=(0.6, 0.25, 0.1),
    up_nsample=(4, 8, 8),
    up_mlps=((64,), (64,), (32,)),
    up_post_mlps=((64,), (64,), (32,)),
    head_mlp=(32,),
    posterior_mlp=(32,),
    latent_dim=4,
)


@pytest.fixture
def tiny_config() -> ModelConfig:
    return TINY


@pytest.fixture
def scenes() -> Scenes:
    return make_scenes(4)


@pytest.fixture
def scene_factory():
    return make_scenes


def train_steps(model, scenes: Scenes, steps: int, lr: float = 3e-3, labels=None) -> list[float]:
    """Adam on the full batch; returns the total loss of every step."""
    labels = scenes.labels if labels is None else labels
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    model.train()
    history = []
    for _ in range(steps):
        out = model(scenes.xyz, scenes.rgb, labels)
        terms = model.loss(out, labels)
        opt.zero_grad()
        terms.total.backward()
        opt.step()
        history.append(terms.total.item())
    return history


@pytest.fixture
def trainer():
    return train_steps
