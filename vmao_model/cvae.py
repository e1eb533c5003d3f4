"""The V-MAO contact model (paper section 3.2, appendix "Neural Network Architecture").

Inputs are one scene per batch row: ``xyz [B, N, 3]`` (metres), ``rgb [B, N, 3]`` (in
[0, 1]) and, for training, the contact probability map ``contact [B, N, 2]`` (one channel
per gripper finger, values in [0, 1]; see :mod:`vmao_model.labels`).

- ``F_rgb`` (:class:`PointNetEncoder`): set abstraction levels on xyz + rgb giving
  ``h1, h2, h3`` (8192 -> 1024 -> 256 -> 64 points by default); by default each point's xyz
  is a feature beside its RGB (``ModelConfig.xyz_features``).
- ``F_c`` (:class:`PosteriorEncoder`): the same architecture on xyz + rgb + contact, then a
  global max-pool and an MLP giving ``mu, logvar`` of ``q(z | p_c, p_rgb)``; by default it also
  reads the label-weighted contact positions (``contact_centroids``).
- ``G`` (:class:`ContactDecoder`): ``z`` broadcast to every point of ``h3`` and
  concatenated (by default also to every later layer's input, ``latent_inject="every"``);
  set upconv layers through ``h2``, ``h1`` and up to the input points give logits ``[B, N, 2]``.

The defaults differ from a literal reading of the paper in those three places and in free bits,
because without them the posterior collapsed on our data (see :class:`ModelConfig`);
``xyz_features=False, contact_centroids=False, latent_inject="coarsest", free_bits=0`` is the
literal network (and what checkpoints from before these options were trained with).

:class:`Top1Baseline` is ``F_rgb`` + ``G`` without ``z``: the paper's deterministic baseline,
the same network the CVAE uses at inference minus the latent code.

Every forward takes an optional :class:`~vmao_model.geometry.Geometry` (the sampled centroids and
neighbourhoods of the batch's scans); without one it is computed from ``xyz`` first. Both give
the same result: training passes the cached geometry of its scans, sampling computes it once
per scene for all latent codes.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn

from .geometry import FP_NEIGHBOURS, Geometry, compute_geometry
from .pointnet2 import FeaturePropagation, SAIndices, SetAbstraction, SetUpConv, SharedMLP


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Architecture and loss settings. Per-level tuples run from the finest level down.

    Radii are in metres and suit a ~1 m tabletop scan of 8192 points (about 1 cm spacing):
    each ball holds a few tens of points. Scale them with the scene. ``up_*`` entries run in
    decoder order, coarsest first (h3 -> h2, h2 -> h1, h1 -> input points).

    ``beta`` weighs the KL term against the reconstruction, which is a *mean* over points and
    channels; ``beta = 1 / (2 N)`` would be the plain ELBO, ``beta = 1`` makes a 16-dim KL
    outweigh the per-point loss and collapses the posterior. The default 1e-3 sits between.
    """

    npoints: tuple[int, ...] = (1024, 256, 64)
    sa_radius: tuple[float, ...] = (0.05, 0.1, 0.2)
    # neighbours per ball and the last decoder layer as FlowNet3D's own code has them (Liu et al. 2019,
    # the same first author as V-MAO; xingyul/flownet3d model_concat_upsa.py: set abstraction
    # nsample 16, 16, 8, set-upconv nsample 8, and 3-NN feature propagation back to the input points).
    # The earlier (32, 32, 32) / "upconv" read the paper's text alone; these halve a training step.
    sa_nsample: tuple[int, ...] = (16, 16, 8)
    sa_mlps: tuple[tuple[int, ...], ...] = ((32, 32, 64), (64, 64, 128), (128, 128, 256))
    up_radius: tuple[float, ...] = (0.2, 0.1, 0.05)
    up_nsample: tuple[int, ...] = (8, 8, 8)
    up_mlps: tuple[tuple[int, ...], ...] = ((128, 128), (128, 128), (64, 64))
    up_post_mlps: tuple[tuple[int, ...], ...] = ((128,), (128,), (64,))
    final_layer: str = "fp"  # last decoder layer: "fp" (3-NN interpolation, FlowNet3D's code) or "upconv"
    head_mlp: tuple[int, ...] = (64,)
    posterior_mlp: tuple[int, ...] = (128,)
    rgb_channels: int = 3
    contact_channels: int = 2
    latent_dim: int = 16
    beta: float = 1e-3
    # The next four keep the posterior from collapsing where the data has several modes (a parallel
    # pliers scan: one arm's grasp on each handle). With all four off (the paper's network read
    # literally) every code decoded the same map on pliers_b parallel; with them on, different codes
    # put 4-91 % of finger 1's mass on handle 0 (see README, "latent modes").
    # "Free bits" (Kingma et al. 2016): each latent dim's KL counts only above this many nats (batch
    # mean), so the posterior may carry that much about the contacts at no cost. 0: the plain KL.
    free_bits: float = 0.5
    # where the decoder reads z: "coarsest" (concatenated to the coarsest level's features only) or
    # "every" (also to the input of every up layer and of the head: a skip path from z to the output)
    latent_inject: str = "every"
    # every input point's xyz (world frame, metres) joins its RGB as a feature (as PointNet++ does for
    # semantic segmentation), in both encoders, so every level knows where it is, not only its shape:
    # the two handles look alike, and z can only name one of them by where it is
    xyz_features: bool = True
    # F_c also reads, per finger channel, the label-weighted mean position of the scan (world frame, m):
    # where the contacts are, which a max-pool over local features cannot say
    contact_centroids: bool = True
    norm: bool = True  # BatchNorm in the shared MLPs

    def __post_init__(self):
        levels = len(self.npoints)
        for name in ("sa_radius", "sa_nsample", "sa_mlps", "up_radius", "up_nsample",
                     "up_mlps", "up_post_mlps"):
            if len(getattr(self, name)) != levels:
                raise ValueError(f"ModelConfig.{name} needs {levels} entries (one per level "
                                 f"of npoints={self.npoints}), got {len(getattr(self, name))}")
        if list(self.npoints) != sorted(self.npoints, reverse=True):
            raise ValueError(f"ModelConfig.npoints must decrease, got {self.npoints}")
        if self.final_layer not in ("upconv", "fp"):
            raise ValueError(f"ModelConfig.final_layer must be 'upconv' or 'fp', got {self.final_layer!r}")
        if not self.free_bits >= 0.0:
            raise ValueError(f"ModelConfig.free_bits must be >= 0 nats, got {self.free_bits}")
        if self.latent_inject not in ("coarsest", "every"):
            raise ValueError(f"ModelConfig.latent_inject must be 'coarsest' or 'every', got {self.latent_inject!r}")
        if self.latent_dim < 1:
            raise ValueError(f"ModelConfig.latent_dim must be >= 1, got {self.latent_dim}")


@dataclasses.dataclass
class ContactOutput:
    """``logits [B, N, 2]``; ``mu``, ``logvar``, ``z`` are ``[B, latent_dim]`` or None."""

    logits: torch.Tensor
    mu: torch.Tensor | None = None
    logvar: torch.Tensor | None = None
    z: torch.Tensor | None = None


@dataclasses.dataclass
class LossTerms:
    """Scalar tensors: ``total = recon + beta * kl``."""

    total: torch.Tensor
    recon: torch.Tensor
    kl: torch.Tensor


@dataclasses.dataclass
class Level:
    """One level of the point hierarchy: ``xyz [B, S, 3]``, ``features [B, S, C]``."""

    xyz: torch.Tensor
    features: torch.Tensor


class PointNetEncoder(nn.Module):
    """Set abstraction stack: ``xyz [B, N, 3]``, ``features [B, N, C]`` -> levels 0..L.

    Level 0 is the input itself; level ``l`` holds ``npoints[l-1]`` points with
    ``sa_mlps[l-1][-1]`` channels (``h_l`` in the paper).
    """

    def __init__(self, in_channels: int, cfg: ModelConfig):
        super().__init__()
        self.layers = nn.ModuleList()
        for npoint, radius, nsample, mlp in zip(cfg.npoints, cfg.sa_radius, cfg.sa_nsample, cfg.sa_mlps):
            self.layers.append(SetAbstraction(npoint, radius, nsample, in_channels, mlp, cfg.norm))
            in_channels = self.layers[-1].out_channels
        self.out_channels = in_channels

    def forward(self, xyz: torch.Tensor, features: torch.Tensor,
                indices: list[SAIndices] | None = None) -> tuple[list[Level], list[SAIndices]]:
        """Pass ``indices`` from another encoder on the same ``xyz`` to skip FPS and ball query."""
        levels, used = [Level(xyz, features)], []
        for i, layer in enumerate(self.layers):
            xyz, features, idx = layer(xyz, features, None if indices is None else indices[i])
            levels.append(Level(xyz, features))
            used.append(idx)
        return levels, used


class PosteriorEncoder(nn.Module):
    """``F_c``: xyz + rgb + contact -> ``mu, logvar`` ``[B, latent_dim]`` via global max-pool."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.encoder = PointNetEncoder(point_channels(cfg) + cfg.contact_channels, cfg)
        self.xyz_features = cfg.xyz_features
        self.mlp = (SharedMLP(self.encoder.out_channels, cfg.posterior_mlp, norm=False)
                    if cfg.posterior_mlp else nn.Identity())
        width = cfg.posterior_mlp[-1] if cfg.posterior_mlp else self.encoder.out_channels
        self.centroids = cfg.contact_centroids
        self.out = nn.Linear(width + (3 * cfg.contact_channels if cfg.contact_centroids else 0), 2 * cfg.latent_dim)

    def forward(self, xyz: torch.Tensor, rgb: torch.Tensor, contact: torch.Tensor,
                indices: list[SAIndices] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        feats = [rgb, xyz, contact] if self.xyz_features else [rgb, contact]
        levels, _ = self.encoder(xyz, torch.cat(feats, dim=-1), indices)
        pooled = self.mlp(levels[-1].features.max(dim=1).values)  # [B, C3]
        if self.centroids:  # [B, C, 3] -> [B, 3C]: per channel, sum_j p_jc x_j / sum_j p_jc
            w = contact / contact.sum(dim=1, keepdim=True).clamp_min(1e-6)
            pooled = torch.cat([pooled, torch.einsum("bnc,bnd->bcd", w, xyz).flatten(1)], dim=-1)
        mu, logvar = self.out(pooled).chunk(2, dim=-1)
        return mu, logvar


class ContactDecoder(nn.Module):
    """``G``: levels 0..L (+ ``z [B, latent_dim]``) -> logits ``[B, N, contact_channels]``.

    ``z`` is broadcast to every point of the coarsest level and concatenated to its
    features; each up layer then moves features from level ``l+1`` to level ``l`` with the
    level-``l`` features as skip (the RGB values at level 0). ``latent_dim = 0`` gives the
    Top-1 decoder.
    """

    def __init__(self, cfg: ModelConfig, latent_dim: int):
        super().__init__()
        self.latent_dim = latent_dim
        self.every = cfg.latent_inject == "every" and latent_dim > 0
        extra = latent_dim if self.every else 0  # z channels added to each later layer's input
        level_channels = [point_channels(cfg)] + [mlp[-1] for mlp in cfg.sa_mlps]
        src = level_channels[-1] + latent_dim
        self.ups = nn.ModuleList()
        for i, target in enumerate(reversed(range(len(cfg.npoints)))):
            src += extra if i else 0
            skip = level_channels[target]
            if target == 0 and cfg.final_layer == "fp":
                up = FeaturePropagation(src, skip, cfg.up_post_mlps[i], cfg.norm, k=FP_NEIGHBOURS)
            else:
                up = SetUpConv(cfg.up_radius[i], cfg.up_nsample[i], src, skip,
                               cfg.up_mlps[i], cfg.up_post_mlps[i], cfg.norm)
            self.ups.append(up)
            src = up.out_channels
        src += extra
        hidden = [SharedMLP(src, cfg.head_mlp, cfg.norm)] if cfg.head_mlp else []
        self.head = nn.Sequential(*hidden, nn.Linear(cfg.head_mlp[-1] if cfg.head_mlp else src,
                                                     cfg.contact_channels))

    def forward(self, levels: list[Level], z: torch.Tensor | None = None,
                neighbours: list[torch.Tensor] | None = None) -> torch.Tensor:
        """``neighbours``: ``Geometry.up`` of the batch (computed by each layer when None)."""
        L = len(levels) - 1
        top = levels[L].features  # [B, S_L, C_L]
        if self.latent_dim:
            if z is None or z.shape != (top.shape[0], self.latent_dim):
                raise ValueError(f"decoder needs z of shape {(top.shape[0], self.latent_dim)}, "
                                 f"got {None if z is None else tuple(z.shape)}")
            top = _with_z(top, z)
        x = top
        for i, up in enumerate(self.ups):
            src, dst = levels[L - i], levels[L - i - 1]
            if i and self.every:
                x = _with_z(x, z)
            x = up(src.xyz, x, dst.xyz, dst.features, None if neighbours is None else neighbours[i])
        return self.head(_with_z(x, z) if self.every else x)


def _with_z(x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """``x [B, S, C]``, ``z [B, D]`` -> ``[B, S, C + D]``: z broadcast to every point and appended."""
    return torch.cat([x, z.unsqueeze(1).expand(-1, x.shape[1], -1)], dim=-1)


def point_channels(cfg: ModelConfig) -> int:
    """Feature channels of an input point: RGB, plus xyz with ``cfg.xyz_features``."""
    return cfg.rgb_channels + (3 if cfg.xyz_features else 0)


def use_reference_layers(model: nn.Module) -> nn.Module:
    """Switch every layer of ``model`` to the textbook form: gather-then-MLP grouping and separate
    Linear / BatchNorm / ReLU modules (same math and weights, slower; see
    :func:`~vmao_model.pointnet2.grouped_mlp_max_reference`). Returns ``model``."""
    for m in model.modules():
        if isinstance(m, (SetAbstraction, SetUpConv, SharedMLP)):
            m.fused = False
    return model


def contact_loss(logits: torch.Tensor, target: torch.Tensor, mu: torch.Tensor | None = None,
                 logvar: torch.Tensor | None = None, beta: float = 1.0, free_bits: float = 0.0) -> LossTerms:
    """Reconstruction + beta * KL.

    ``logits``, ``target`` ``[B, N, C]`` (target probabilities in [0, 1]): binary cross-entropy
    with logits, mean over batch, points and channels. ``mu``, ``logvar`` ``[B, D]``:
    ``KL(N(mu, sigma^2) || N(0, I))`` summed over latent dims, mean over the batch; zero
    when they are None (Top-1). ``free_bits`` > 0: the total counts each dim's batch-mean KL only
    above that many nats (``LossTerms.kl`` stays the plain KL).
    """
    if logits.shape != target.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and target {tuple(target.shape)} differ in shape")
    # in float32 at least: under bfloat16 autocast the network's outputs are bfloat16
    logits = logits.float() if logits.dtype in (torch.bfloat16, torch.float16) else logits
    if mu is not None and mu.dtype in (torch.bfloat16, torch.float16):
        mu, logvar = mu.float(), logvar.float()
    recon = F.binary_cross_entropy_with_logits(logits, target.to(logits.dtype))
    if mu is None:
        kl = logits.new_zeros(())
    else:
        terms = -0.5 * (1 + logvar - mu.pow(2) - logvar.exp())  # [B, D]
        kl = terms.sum(-1).mean()
        if free_bits > 0:
            return LossTerms(total=recon + beta * terms.mean(0).clamp_min(free_bits).sum(), recon=recon, kl=kl)
    return LossTerms(total=recon + beta * kl, recon=recon, kl=kl)


class _ContactNet(nn.Module):
    """What both models share: the geometry encoder ``F_rgb``, the decoder ``G``, the loss."""

    def __init__(self, cfg: ModelConfig, latent_dim: int):
        super().__init__()
        self.cfg = cfg
        self.latent_dim = latent_dim
        self.encoder = PointNetEncoder(point_channels(cfg), cfg)
        self.decoder = ContactDecoder(cfg, latent_dim)

    def check_inputs(self, xyz: torch.Tensor, rgb: torch.Tensor, contact: torch.Tensor | None,
                     geometry: Geometry | None = None) -> None:
        """Raise ValueError unless ``xyz [B, N, 3]``, ``rgb [B, N, 3]``, ``contact [B, N, 2]`` or None,
        and ``geometry`` (or None) has this config's levels for ``B`` scans."""
        if xyz.dim() != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"xyz must be [B, N, 3], got {tuple(xyz.shape)}")
        B, N, _ = xyz.shape
        if rgb.shape != (B, N, self.cfg.rgb_channels):
            raise ValueError(f"rgb must be {[B, N, self.cfg.rgb_channels]}, got {list(rgb.shape)}")
        if contact is not None and contact.shape != (B, N, self.cfg.contact_channels):
            raise ValueError(f"contact must be {[B, N, self.cfg.contact_channels]}, got {list(contact.shape)}")
        if N < self.cfg.npoints[0]:
            raise ValueError(f"point cloud has {N} points, fewer than npoints[0]={self.cfg.npoints[0]}")
        if geometry is not None:
            got = [tuple(s.neighbours.shape) for s in geometry.sa]
            want = [(B, s, k) for s, k in zip(self.cfg.npoints, self.cfg.sa_nsample)]
            if got != want or len(geometry.up) != len(self.decoder.ups):
                raise ValueError(f"geometry does not fit this batch and config: set abstraction neighbours "
                                 f"{got}, expected {want}, {len(geometry.up)} up layers")

    def geometry(self, xyz: torch.Tensor) -> Geometry:
        """Centroids and neighbourhoods of every level for ``xyz [B, N, 3]`` (no gradients)."""
        return compute_geometry(xyz, self.cfg)

    def encode(self, xyz: torch.Tensor, rgb: torch.Tensor, geometry: Geometry | None = None) -> list[Level]:
        """``F_rgb``: levels 0..L (``h1..hL`` are levels 1..L)."""
        feats = torch.cat([rgb, xyz], dim=-1) if self.cfg.xyz_features else rgb
        levels, _ = self.encoder(xyz, feats, (geometry or self.geometry(xyz)).sa)
        return levels

    def loss(self, out: ContactOutput, target: torch.Tensor) -> LossTerms:
        """:func:`contact_loss` with this model's ``beta``; ``target [B, N, 2]`` in [0, 1]."""
        return contact_loss(out.logits, target, out.mu, out.logvar, self.cfg.beta, self.cfg.free_bits)


class Top1Baseline(_ContactNet):
    """Deterministic baseline: ``F_rgb`` + ``G`` without latent code."""

    def __init__(self, cfg: ModelConfig = ModelConfig()):
        super().__init__(cfg, latent_dim=0)

    def forward(self, xyz: torch.Tensor, rgb: torch.Tensor, contact: torch.Tensor | None = None,
                z: torch.Tensor | None = None, geometry: Geometry | None = None) -> ContactOutput:
        """``contact`` is accepted (and ignored) so both models train with the same loop."""
        if z is not None:
            raise ValueError("Top1Baseline has no latent code; pass z=None")
        self.check_inputs(xyz, rgb, contact, geometry)
        geometry = geometry or self.geometry(xyz)
        return ContactOutput(logits=self.decoder(self.encode(xyz, rgb, geometry), None, geometry.up))


class ContactCVAE(_ContactNet):
    """V-MAO CVAE: ``F_rgb``, posterior ``F_c`` and decoder ``G`` conditioned on ``z``."""

    def __init__(self, cfg: ModelConfig = ModelConfig()):
        super().__init__(cfg, latent_dim=cfg.latent_dim)
        self.posterior = PosteriorEncoder(cfg)

    def sample_z(self, batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Prior samples ``z ~ N(0, I)``: ``[batch, latent_dim]`` on the model's device.

        Drawn on the generator's device (so a CPU generator works for a CUDA model), then moved.
        """
        device = next(self.parameters()).device
        draw_on = generator.device if generator is not None else device
        return torch.randn(batch, self.latent_dim, generator=generator, device=draw_on).to(device)

    def forward(self, xyz: torch.Tensor, rgb: torch.Tensor, contact: torch.Tensor | None = None,
                z: torch.Tensor | None = None, geometry: Geometry | None = None) -> ContactOutput:
        """Decode from, in order of precedence: the given ``z``; the posterior of ``contact``
        (reparameterised sample in training mode, its mean in eval mode); the prior.

        ``mu``/``logvar`` are returned whenever ``contact`` is given, so the loss has its KL.
        Both encoders read the same scan, so they share ``geometry``.
        """
        self.check_inputs(xyz, rgb, contact, geometry)
        geometry = geometry or self.geometry(xyz)
        levels = self.encode(xyz, rgb, geometry)
        mu = logvar = None
        if contact is not None:
            mu, logvar = self.posterior(xyz, rgb, contact, geometry.sa)
            if z is None:
                z = mu + torch.randn_like(mu) * (0.5 * logvar).exp() if self.training else mu
        elif z is None:
            z = self.sample_z(xyz.shape[0])
        return ContactOutput(logits=self.decoder(levels, z, geometry.up), mu=mu, logvar=logvar, z=z)
