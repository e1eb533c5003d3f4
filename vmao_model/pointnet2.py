"""PointNet++ and FlowNet3D building blocks in plain PyTorch.

Everything is channels-last: a point cloud is ``xyz [B, N, 3]`` with per-point features
``[B, N, C]``. The index operations (farthest point sampling, ball query, k-NN) run without
gradients; the learnable layers (:class:`SetAbstraction`, :class:`SetUpConv`,
:class:`FeaturePropagation`) are shared MLPs over gathered neighbourhoods followed by a
max-pool, as in Qi et al. (PointNet++, 2017) and Liu et al. (FlowNet3D, 2019). The same code
runs on CPU and CUDA; no compiled extension is needed.

Index operations on CPU tensors run the numba kernels of :mod:`vmao_model.cpu_kernels` (bitwise
the same results, several times faster); ``kernel="torch"`` forces the PyTorch versions, which
also serve CUDA.

The grouped layers compute the first linear layer of their shared MLP once per *point* instead of
once per (query, neighbour) pair (:func:`grouped_mlp_max`): ``W [x_j - c_i, f_j] = (W_x x_j + W_f
f_j) - W_x c_i``, the same math with K times fewer multiply-adds in that layer. The textbook
form -- gather ``[B, S, K, 3 + C]``, then the whole MLP -- stays as :func:`grouped_mlp_max_reference`,
the oracle of the tests and the reference of the benchmarks; ``fused=False`` on a layer selects it.

Memory: the PyTorch neighbour searches never build the full ``[B, S, N]`` distance matrix at once.
They process the query points in chunks sized so one chunk holds about
``QUERY_CHUNK_ELEMENTS`` distances (see :func:`_query_chunks`), so 8192-point clouds need tens
of MB, not the ~1 GB a batch of full matrices plus a full sort would take.
"""

from __future__ import annotations

import dataclasses
from typing import Iterator, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from . import cpu_kernels
from .folded_bn import grouped_batchnorm, linear_batchnorm

# Distances held at once by one chunk of a neighbour search (B * chunk * N), about 16 MB of
# float32. Larger chunks are barely faster on CPU; this keeps N = 8192 comfortably small.
QUERY_CHUNK_ELEMENTS = 1 << 22


# --------------------------------------------------------------------------------------------
# Index operations (no gradients)
# --------------------------------------------------------------------------------------------


def index_points(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather per-batch rows: ``points [B, N, C]``, ``idx [B, ...]`` (long) -> ``[B, ..., C]``.

    Uses advanced indexing, whose backward (``index_put_`` with accumulation) has a
    deterministic implementation on CUDA under ``torch.use_deterministic_algorithms``.
    """
    batch = torch.arange(points.shape[0], device=points.device).view(-1, *([1] * (idx.dim() - 1)))
    return points[batch, idx]


def interpolate(features: torch.Tensor, idx: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Weighted sum of gathered rows: ``out[b, n] = sum_k weight[b, n, k] features[b, idx[b, n, k]]``
    for ``features [B, S, C]``, ``idx`` and ``weight [B, N, k]`` -> ``[B, N, C]``.

    On CPU one ``embedding_bag`` (``mode="sum"`` with per-sample weights): its backward adds into
    ``[B*S, C]`` directly, where the gather form materialises ``[B, N, k, C]`` and ``index_put_``-s
    it back (9 against 41 ms forward + backward at B=2, N=8192, S=1024, C=144 on 2 cores).
    Elsewhere the gather form, whose CUDA backward is deterministic (see :func:`index_points`).
    """
    if features.device.type != "cpu":
        return (index_points(features, idx) * weight.unsqueeze(-1)).sum(2)
    B, S, C = features.shape
    weight = weight.to(features.dtype)  # bfloat16 features under autocast: embedding_bag wants one dtype
    rows = (idx + S * torch.arange(B, device=idx.device).view(B, 1, 1)).reshape(-1, idx.shape[-1])
    out = F.embedding_bag(rows, features.reshape(B * S, C), per_sample_weights=weight.reshape(rows.shape),
                          mode="sum")
    return out.view(B, idx.shape[1], C)


KERNELS = ("auto", "torch")


def _use_numba(t: torch.Tensor, kernel: str) -> bool:
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    return kernel == "auto" and t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)


@torch.no_grad()
def farthest_point_sample(
    xyz: torch.Tensor, npoint: int, start_idx: int | torch.Tensor = 0, kernel: str = "auto"
) -> torch.Tensor:
    """Farthest point sampling: ``xyz [B, N, 3]`` -> indices ``[B, npoint]`` (long).

    Greedy and deterministic: the first index is ``start_idx`` (an int, or a ``[B]`` tensor
    for one start per cloud); each next one is the point farthest (squared Euclidean) from
    the ones already chosen, ties going to the lowest index. The indices are distinct as long
    as the cloud has at least ``npoint`` distinct points. ``kernel``: see the module docstring.
    """
    B, N, _ = xyz.shape
    if not 1 <= npoint <= N:
        raise ValueError(f"farthest_point_sample: npoint must be in [1, {N}], got {npoint}")
    farthest = torch.as_tensor(start_idx, dtype=torch.long, device=xyz.device).expand(B).clone()
    if farthest.min() < 0 or farthest.max() >= N:
        raise ValueError(f"farthest_point_sample: start_idx out of range [0, {N})")
    if _use_numba(xyz, kernel):
        return torch.from_numpy(cpu_kernels.farthest_point_sample(xyz.detach().numpy(), npoint, farthest.numpy()))
    xyz_t = xyz.detach().transpose(1, 2).contiguous()  # [B, 3, N]: contiguous rows per coordinate
    idx = torch.empty(B, npoint, dtype=torch.long, device=xyz.device)
    min_d2 = torch.full((B, N), float("inf"), dtype=xyz.dtype, device=xyz.device)
    d2 = torch.empty_like(min_d2)
    for i in range(npoint):
        idx[:, i] = farthest
        centroid = xyz_t.gather(2, farthest.view(B, 1, 1).expand(B, 3, 1))  # [B, 3, 1]
        torch.sum((xyz_t - centroid).square_(), dim=1, out=d2)
        torch.minimum(min_d2, d2, out=min_d2)
        farthest = min_d2.argmax(-1)
    return idx


def _query_chunks(B: int, S: int, N: int) -> Iterator[slice]:
    """Slices over ``S`` query points so that one chunk holds ~QUERY_CHUNK_ELEMENTS distances."""
    step = max(1, QUERY_CHUNK_ELEMENTS // max(1, B * N))
    for start in range(0, S, step):
        yield slice(start, min(S, start + step))


def _squared_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a [B, S, 3]``, ``b [B, N, 3]`` -> ``[B, S, N]`` squared distances.

    Summed coordinate by coordinate from the differences: exact near the ball radius (the
    ``|a|^2 + |b|^2 - 2ab`` expansion's cancellation error could let a point slip in or
    out), and ~3x faster than materialising a ``[B, S, N, 3]`` difference tensor.
    """
    d2 = (a[..., 0:1] - b[..., 0].unsqueeze(1)).square_()
    for i in (1, 2):
        d2 += (a[..., i : i + 1] - b[..., i].unsqueeze(1)).square_()
    return d2


@torch.no_grad()
def ball_query(
    radius: float, nsample: int, xyz: torch.Tensor, new_xyz: torch.Tensor, kernel: str = "auto"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Neighbours within ``radius``: ``xyz [B, N, 3]``, ``new_xyz [B, S, 3]`` -> ``idx [B, S, nsample]``, ``count [B, S]``.

    For each query, ``idx`` holds the first ``nsample`` points (in index order) whose
    distance is strictly below ``radius``, padded with the first one found -- the behaviour
    of the reference CUDA kernel of PointNet++. ``count`` is the number of in-radius points
    before padding (capped at ``nsample``). An empty ball (possible when queries are not
    points of ``xyz``, as in :class:`SetUpConv`) falls back to the single nearest point, where
    the reference kernel returns index 0 -- an arbitrary point; ``count`` is 0 there.

    Implementation: per chunk of queries, in-radius points keep their index as key and the
    others get key ``N``; ``topk(nsample, largest=False)`` on those keys yields the first
    in-radius indices in order. That is O(B * chunk * N) memory and avoids the full sort of
    the common pure-PyTorch port. ``kernel``: see the module docstring.
    """
    if _use_numba(xyz, kernel):
        idx, count = cpu_kernels.ball_query(radius, nsample, xyz.detach().numpy(), new_xyz.detach().numpy())
        return torch.from_numpy(idx), torch.from_numpy(count)
    B, N, _ = xyz.shape
    S = new_xyz.shape[1]
    k = min(nsample, N)
    r2 = radius * radius
    idx = torch.empty(B, S, nsample, dtype=torch.long, device=xyz.device)
    count = torch.empty(B, S, dtype=torch.long, device=xyz.device)
    arange = torch.arange(N, dtype=torch.int32, device=xyz.device)  # int32 keys: half the traffic
    for sl in _query_chunks(B, S, N):
        d2 = _squared_distance(new_xyz[:, sl], xyz)  # [B, s, N]
        key = torch.where(d2 < r2, arange, N)
        first = key.topk(k, dim=-1, largest=False, sorted=True).values.long()  # [B, s, k]
        found = first < N
        pad = first[..., :1]
        empty = ~found[..., 0]
        if bool(empty.any()):  # only queries that are not points of xyz can have an empty ball
            pad = torch.where(empty.unsqueeze(-1), d2.argmin(-1, keepdim=True), pad)
        chunk_idx = torch.where(found, first, pad)
        if k < nsample:  # fewer points than nsample: pad the tail too
            chunk_idx = torch.cat([chunk_idx, pad.expand(-1, -1, nsample - k)], dim=-1)
        idx[:, sl] = chunk_idx
        count[:, sl] = found.sum(-1)
    return idx, count


@torch.no_grad()
def knn(k: int, xyz: torch.Tensor, new_xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """k nearest neighbours: ``xyz [B, N, 3]``, ``new_xyz [B, S, 3]`` -> ``d2 [B, S, k]``, ``idx [B, S, k]``.

    Sorted by increasing squared distance; chunked like :func:`ball_query`.
    """
    B, N, _ = xyz.shape
    S = new_xyz.shape[1]
    if not 1 <= k <= N:
        raise ValueError(f"knn: k must be in [1, {N}], got {k}")
    out_d2 = torch.empty(B, S, k, dtype=xyz.dtype, device=xyz.device)
    out_idx = torch.empty(B, S, k, dtype=torch.long, device=xyz.device)
    for sl in _query_chunks(B, S, N):
        d2, i = _squared_distance(new_xyz[:, sl], xyz).topk(k, dim=-1, largest=False, sorted=True)
        out_d2[:, sl], out_idx[:, sl] = d2, i
    return out_d2, out_idx


def group(
    xyz: torch.Tensor, features: torch.Tensor | None, new_xyz: torch.Tensor, idx: torch.Tensor
) -> torch.Tensor:
    """Gather neighbourhoods: ``xyz [B, N, 3]``, ``features [B, N, C]`` or None,
    ``new_xyz [B, S, 3]``, ``idx [B, S, K]`` -> ``[B, S, K, 3 + C]``.

    The first 3 channels are neighbour positions relative to their query point (translation
    invariance, as in PointNet++); the rest are the neighbours' features.
    """
    rel = index_points(xyz, idx) - new_xyz.unsqueeze(2)
    if features is None:
        return rel
    return torch.cat([rel, index_points(features, idx)], dim=-1)


# --------------------------------------------------------------------------------------------
# Learnable layers
# --------------------------------------------------------------------------------------------


class SharedMLP(nn.Module):
    """Per-point MLP on the last dim: ``[..., C_in]`` -> ``[..., channels[-1]]``.

    Linear + BatchNorm (statistics over all leading dims, i.e. the 1x1-conv + BatchNorm2d of
    the reference code) + ReLU per layer. ``norm=False`` drops the BatchNorm. With ``fused``
    (the default) eval mode folds each BatchNorm into its Linear (:func:`~vmao_model.folded_bn.linear_batchnorm`)
    and :meth:`run` can max-pool neighbours before the last ReLU; ``fused=False`` runs the modules
    one by one: the same function, kept as the tests' oracle.
    """

    def __init__(self, in_channels: int, channels: Sequence[int], norm: bool = True, fused: bool = True):
        super().__init__()
        if len(channels) == 0:
            raise ValueError("SharedMLP needs at least one layer")
        self.fused = fused
        self.linears = nn.ModuleList()
        self.norms = nn.ModuleList()
        for c in channels:
            self.linears.append(nn.Linear(in_channels, c, bias=not norm))
            self.norms.append(nn.BatchNorm1d(c) if norm else nn.Identity())
            in_channels = c
        self.out_channels = in_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x [..., C_in]`` -> ``[..., C_out]``."""
        return self.run(x) if self.fused else self.textbook(x)

    def textbook(self, x: torch.Tensor) -> torch.Tensor:
        """Linear, BatchNorm, ReLU module by module on ``x [..., C_in]``: the oracle of :meth:`run`."""
        shape = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        for linear, norm in zip(self.linears, self.norms):
            x = torch.relu(norm(linear(x)))
        return x.reshape(*shape, -1)

    def run(self, x: torch.Tensor, first_layer_done: bool = False, pool: int | None = None) -> torch.Tensor:
        """The fused layers on ``x [..., C_in]`` (or, with ``first_layer_done``, on the first layer's
        normalised output before its ReLU, ``[..., C1]``, which the ReLU then overwrites in place).
        ``pool=K`` max-pools groups of ``K`` consecutive rows (the neighbours of a query) before the
        last ReLU -- ReLU is monotone, so ``max(relu(z)) = relu(max(z))``, values and gradients --
        and returns ``[..., C_out]`` with the ``K`` axis (the second last of ``x``) gone."""
        shape = x.shape[:-1]
        owned = first_layer_done and x.dim() == 2 and x._base is None  # fresh, not a view: ReLU in place
        x = x if x.dim() == 2 else x.reshape(-1, x.shape[-1])
        if pool:
            shape = (x.shape[0] // pool,) if len(shape) == 1 else shape[:-1]
        last = len(self.linears) - 1
        for i, (linear, norm) in enumerate(zip(self.linears, self.norms)):
            pooled = i == last and pool
            if i == 0 and first_layer_done:
                z = x
            elif isinstance(norm, nn.BatchNorm1d):
                z = linear_batchnorm(x, linear, norm)
            else:
                z = linear(x)
            if pooled:
                z = neighbour_max(z, pool)
            # in place where z is a fresh tensor no backward needs (BatchNorm and Linear keep their
            # inputs, not outputs); not on a view (the pooled output) nor on an input we do not own
            x = torch.relu(z) if pooled or (z is x and not owned) else torch.relu_(z)
        return x.reshape(*shape, -1)


class _NeighbourMax(torch.autograd.Function):
    """Max over groups of ``k`` consecutive rows, via the channels-last ``max_pool2d`` kernel."""

    @staticmethod
    def forward(ctx, z, k):
        R, C = z.shape
        q = R // k
        # [q, k, C] viewed as NCHW = [q, C, k, 1] in channels-last memory: PyTorch's vectorised pooling
        values, idx = F.max_pool2d(z.view(q, k, 1, C).permute(0, 3, 1, 2), (k, 1), return_indices=True)
        ctx.save_for_backward(idx)
        ctx.k = k
        return values.reshape(q, C)

    @staticmethod
    def backward(ctx, grad):
        (idx,) = ctx.saved_tensors
        q, C = grad.shape
        dz = grad.new_zeros(q, ctx.k, C)
        dz.scatter_(1, idx.reshape(q, 1, C), grad.reshape(q, 1, C))  # one row per (query, channel)
        return dz.view(q * ctx.k, C), None


def neighbour_max(z: torch.Tensor, k: int) -> torch.Tensor:
    """``z [Q * k, C]`` -> ``[Q, C]``: the max of each group of ``k`` rows (a query's neighbours).

    Same values and gradient as ``z.view(Q, k, C).max(1).values`` (the gradient goes to the first
    maximal row of each group and channel), several times faster on CPU in both directions."""
    return _NeighbourMax.apply(z, k)


def grouped_mlp_max(mlp: SharedMLP, src_xyz: torch.Tensor, src_features: torch.Tensor | None,
                    dst_xyz: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``max_k mlp([src_xyz[idx] - dst_xyz, src_features[idx]])``: ``src_xyz [B, N, 3]``,
    ``src_features [B, N, C]`` or None, ``dst_xyz [B, S, 3]``, ``idx [B, S, K]`` -> ``[B, S, C_out]``.

    The first layer is linear, so it runs on the ``N`` source points and the ``S`` queries and
    only its ``C1``-channel output is gathered: ``W [x_j - c, f_j] + b = (W x_j + W_f f_j + b) -
    W_x c``. Rounding differs from :func:`grouped_mlp_max_reference` at the 1e-6 level, the math not.
    """
    first = mlp.linears[0]
    src = src_xyz if src_features is None else torch.cat([src_xyz, src_features], dim=-1)
    per_point = F.linear(src, first.weight, first.bias)  # [B, N, C1]
    neg_query = F.linear(dst_xyz, -first.weight[:, :3])  # [B, S, C1]
    B, N, C1 = per_point.shape
    S, K = idx.shape[1:]
    flat = (idx + torch.arange(B, device=idx.device).view(B, 1, 1) * N).reshape(-1)
    per_point, neg_query = per_point.reshape(B * N, C1), neg_query.reshape(B * S, C1)
    norm = mlp.norms[0]
    if isinstance(norm, nn.BatchNorm1d):
        h = grouped_batchnorm(per_point, neg_query, flat, K, norm)  # [B*S*K, C1], normalised
    else:
        h = (per_point.index_select(0, flat).view(B * S, K, C1) + neg_query.unsqueeze(1)).view(-1, C1)
    return mlp.run(h, first_layer_done=True, pool=K).view(B, S, -1)


def grouped_mlp_max_reference(mlp: SharedMLP, src_xyz: torch.Tensor, src_features: torch.Tensor | None,
                              dst_xyz: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """The textbook form of :func:`grouped_mlp_max`: gather ``[B, S, K, 3 + C]``, whole MLP
    (Linear, BatchNorm, ReLU modules), max over the neighbours."""
    return mlp.textbook(group(src_xyz, src_features, dst_xyz, idx)).max(dim=2).values


@dataclasses.dataclass
class SAIndices:
    """Sampling of one :class:`SetAbstraction` level: ``centroids [B, S]``, ``neighbours [B, S, K]``.

    Depends on ``xyz`` only, so two encoders reading the same cloud can share it.
    """

    centroids: torch.Tensor
    neighbours: torch.Tensor


class SetAbstraction(nn.Module):
    """PointNet++ set abstraction (single scale).

    ``xyz [B, N, 3]``, ``features [B, N, C]`` -> ``new_xyz [B, S, 3]``, ``new_features [B, S, mlp[-1]]``:
    FPS picks ``S = npoint`` centroids, a ball query gathers ``nsample`` neighbours each, a
    shared MLP runs on [relative xyz, features] and a max-pool over the neighbours summarises.
    ``fused=False`` selects :func:`grouped_mlp_max_reference` (same math, slower).
    """

    def __init__(self, npoint: int, radius: float, nsample: int, in_channels: int,
                 mlp: Sequence[int], norm: bool = True, fused: bool = True):
        super().__init__()
        self.npoint, self.radius, self.nsample, self.fused = npoint, radius, nsample, fused
        self.mlp = SharedMLP(in_channels + 3, mlp, norm)
        self.out_channels = self.mlp.out_channels

    def sample(self, xyz: torch.Tensor, kernel: str = "auto") -> SAIndices:
        """Centroids and neighbourhoods for ``xyz [B, N, 3]``."""
        centroids = farthest_point_sample(xyz, self.npoint, kernel=kernel)
        new_xyz = index_points(xyz, centroids)
        neighbours, _ = ball_query(self.radius, self.nsample, xyz, new_xyz, kernel=kernel)
        return SAIndices(centroids, neighbours)

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None,
                indices: SAIndices | None = None) -> tuple[torch.Tensor, torch.Tensor, SAIndices]:
        """Returns ``new_xyz [B, S, 3]``, ``new_features [B, S, C_out]`` and the indices used."""
        if indices is None:
            indices = self.sample(xyz)
        new_xyz = index_points(xyz, indices.centroids)
        pool = grouped_mlp_max if self.fused else grouped_mlp_max_reference
        return new_xyz, pool(self.mlp, xyz, features, new_xyz, indices.neighbours), indices


class SetUpConv(nn.Module):
    """FlowNet3D set upconv: propagate source features onto (denser) target points.

    ``src_xyz [B, M, 3]``, ``src_features [B, M, C_src]``, ``dst_xyz [B, N, 3]``,
    ``dst_features [B, N, C_skip]`` or None -> ``[B, N, post_mlp[-1]]`` (or ``mlp[-1]`` with an
    empty ``post_mlp``). For each target point the source points within ``radius`` are
    grouped with their xyz relative to the target, passed through ``mlp`` and max-pooled;
    the result is concatenated with the target's skip features and passed through ``post_mlp``.
    """

    def __init__(self, radius: float, nsample: int, src_channels: int, skip_channels: int,
                 mlp: Sequence[int], post_mlp: Sequence[int], norm: bool = True, fused: bool = True):
        super().__init__()
        self.radius, self.nsample, self.fused = radius, nsample, fused
        self.mlp = SharedMLP(src_channels + 3, mlp, norm)
        self.post_mlp = (SharedMLP(self.mlp.out_channels + skip_channels, post_mlp, norm)
                         if post_mlp else None)
        self.out_channels = (self.post_mlp.out_channels if self.post_mlp
                             else self.mlp.out_channels + skip_channels)

    def neighbours(self, src_xyz: torch.Tensor, dst_xyz: torch.Tensor, kernel: str = "auto") -> torch.Tensor:
        """Source neighbours of each target point: ``[B, N, nsample]`` indices into ``src_xyz``."""
        return ball_query(self.radius, self.nsample, src_xyz, dst_xyz, kernel=kernel)[0]

    def forward(self, src_xyz: torch.Tensor, src_features: torch.Tensor, dst_xyz: torch.Tensor,
                dst_features: torch.Tensor | None, idx: torch.Tensor | None = None) -> torch.Tensor:
        if idx is None:
            idx = self.neighbours(src_xyz, dst_xyz)
        pool = grouped_mlp_max if self.fused else grouped_mlp_max_reference
        x = pool(self.mlp, src_xyz, src_features, dst_xyz, idx)  # [B, N, mlp[-1]]
        if dst_features is not None:
            x = torch.cat([x, dst_features], dim=-1)
        return self.post_mlp(x) if self.post_mlp else x


class FeaturePropagation(nn.Module):
    """PointNet++ feature propagation: inverse-distance interpolation from the 3 nearest
    source points, concatenated with skip features, then a shared MLP.

    Same call signature and shapes as :class:`SetUpConv` (``idx`` is ``[B, N, 3]`` k-NN
    indices), so either can serve as the last, full-resolution decoder layer. No learned
    neighbourhood, hence cheaper at 8192 points.
    """

    def __init__(self, src_channels: int, skip_channels: int, mlp: Sequence[int],
                 norm: bool = True, k: int = 3):
        super().__init__()
        self.k = k
        self.mlp = SharedMLP(src_channels + skip_channels, mlp, norm)
        self.out_channels = self.mlp.out_channels

    def neighbours(self, src_xyz: torch.Tensor, dst_xyz: torch.Tensor, kernel: str = "auto") -> torch.Tensor:
        """The ``k`` nearest source points of each target: ``[B, N, k]`` (``kernel`` is accepted for
        symmetry with :class:`SetUpConv`; k-NN has one implementation)."""
        return knn(min(self.k, src_xyz.shape[1]), src_xyz, dst_xyz)[1]

    def forward(self, src_xyz: torch.Tensor, src_features: torch.Tensor, dst_xyz: torch.Tensor,
                dst_features: torch.Tensor | None, idx: torch.Tensor | None = None) -> torch.Tensor:
        if idx is None:
            idx = self.neighbours(src_xyz, dst_xyz)
        d2 = ((index_points(src_xyz, idx) - dst_xyz.unsqueeze(2)) ** 2).sum(-1)  # [B, N, k]
        weight = 1.0 / (d2 + 1e-8)
        weight = weight / weight.sum(-1, keepdim=True)
        x = interpolate(src_features, idx, weight)  # [B, N, C_src]
        if dst_features is not None:
            x = torch.cat([x, dst_features], dim=-1)
        return self.mlp(x)
