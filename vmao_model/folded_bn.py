"""BatchNorm folded into what precedes it, for inference.

In eval mode a BatchNorm is the affine map ``y = x s + (b - mean s)`` with ``s = gamma / sqrt(var +
eps)`` from its running statistics, so it folds into the preceding linear layer's weights
(:func:`linear_batchnorm`) or, for the first layer of a grouped MLP, into the per-point and
per-query terms before the gather (:func:`grouped_batchnorm`): the normalised activations are
written once instead of being computed and then rescaled. Training mode runs ``BatchNorm1d``
itself. (A training-mode fold -- statistics from the input's moments ``x^T x`` -- was measured on
this machine: with the heap reuse of :mod:`vmao_model.memory` its extra matmuls cost more than
BatchNorm's passes over the output, so it is not used.)
"""

from __future__ import annotations

import torch
from torch import nn


def linear_batchnorm(x: torch.Tensor, linear: nn.Linear, norm: nn.BatchNorm1d) -> torch.Tensor:
    """``norm(linear(x))`` for ``x [R, C_in]`` -> ``[R, C_out]``.

    Training mode runs the two modules (batch statistics, running statistics updated). Eval mode
    folds the running statistics into the weights: ``x (diag(s) W)^T + (b - mean s)`` with ``s =
    gamma / sqrt(var + eps)`` -- one addmm, no pass over the output to normalise it."""
    if norm.training or norm.running_mean is None:
        return norm(linear(x))
    s = norm.weight * torch.rsqrt(norm.running_var + norm.eps)
    shift = norm.bias - norm.running_mean * s
    if linear.bias is not None:
        shift = shift + linear.bias * s
    return torch.addmm(shift, x, (linear.weight * s[:, None]).t())


def grouped_batchnorm(per_point: torch.Tensor, neg_query: torch.Tensor, flat: torch.Tensor, k: int,
                      norm: nn.BatchNorm1d) -> torch.Tensor:
    """``norm(h)`` of the gathered first-layer output ``h[i, k] = per_point[flat[i * K + k]] + neg_query[i]``:
    ``per_point [P, C]``, ``neg_query [Q, C]``, ``flat [Q * K]`` -> ``[Q * K, C]``.

    Training mode runs ``BatchNorm1d`` on ``h`` (its statistics need every row; computing them
    from the moments of ``per_point`` would need an R-row sparse product forward and backward, no
    cheaper than BatchNorm's own passes). Eval mode folds the running statistics into
    ``per_point`` and ``neg_query`` before the gather, so ``h`` is built once and never rescaled.
    """
    Q, C = neg_query.shape
    if norm.training or norm.running_mean is None:
        # index_select: its backward (index_add_) is deterministic on CPU and cheaper than
        # index_put_'s; adding the negated query term keeps the backward free of a full-size negation
        h = per_point.index_select(0, flat).view(Q, k, C) + neg_query.unsqueeze(1)
        return norm(h.view(Q * k, C))
    s = norm.weight * torch.rsqrt(norm.running_var + norm.eps)
    p = per_point * s
    q = neg_query * s + (norm.bias - norm.running_mean * s)
    return (p.index_select(0, flat).view(Q, k, C) + q.unsqueeze(1)).view(Q * k, C)
