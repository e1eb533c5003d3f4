"""BatchNorm folded for inference, and the neighbour max-pool: the PyTorch modules' values and gradients."""

import copy

import pytest
import torch
from torch import nn

from vmao_model.folded_bn import grouped_batchnorm, linear_batchnorm
from vmao_model.pointnet2 import neighbour_max


def _layer(cin, cout, seed=0):
    torch.manual_seed(seed)
    lin, bn = nn.Linear(cin, cout, bias=False).double(), nn.BatchNorm1d(cout).double()
    with torch.no_grad():
        bn.weight.uniform_(-2, 2)  # negative scales too
        bn.bias.uniform_(-1, 1)
    return lin, bn


@pytest.mark.parametrize("bias", [False, True])
def test_linear_batchnorm_is_batchnorm_of_linear_in_both_modes(bias):
    lin, bn = _layer(7, 5)
    if bias:
        lin = nn.Linear(7, 5).double()
    ref_lin, ref_bn = copy.deepcopy(lin), copy.deepcopy(bn)
    x = torch.relu(torch.randn(300, 7, dtype=torch.float64) + 0.3).requires_grad_()
    g = torch.randn(300, 5, dtype=torch.float64)
    for mode in (True, False, True):  # train (running statistics move), eval (folded), train again
        bn.train(mode), ref_bn.train(mode)
        z, ref = linear_batchnorm(x, lin, bn), ref_bn(ref_lin(x))
        torch.testing.assert_close(z, ref, rtol=1e-12, atol=1e-12)
        params = [x, lin.weight, bn.weight, bn.bias]
        ref_params = [x, ref_lin.weight, ref_bn.weight, ref_bn.bias]
        for a, b in zip(torch.autograd.grad(z, params, g), torch.autograd.grad(ref, ref_params, g)):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
        for name in ("running_mean", "running_var", "num_batches_tracked"):
            assert torch.equal(getattr(bn, name), getattr(ref_bn, name))


def test_grouped_batchnorm_is_batchnorm_of_the_gathered_rows():
    torch.manual_seed(2)
    per_point = torch.randn(30, 6, dtype=torch.float64, requires_grad=True)
    neg_query = torch.randn(8, 6, dtype=torch.float64, requires_grad=True)
    flat = torch.randint(0, 30, (8 * 5,))
    bn = nn.BatchNorm1d(6).double()
    ref_bn = copy.deepcopy(bn)
    for mode in ("train", "eval"):
        bn.train(mode == "train"), ref_bn.train(mode == "train")
        out = grouped_batchnorm(per_point, neg_query, flat, 5, bn)
        ref = ref_bn((per_point[flat].view(8, 5, 6) + neg_query[:, None]).view(40, 6))
        torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
        g = torch.randn(40, 6, dtype=torch.float64)
        for a, b in zip(torch.autograd.grad(out, [per_point, neg_query], g), torch.autograd.grad(ref, [per_point, neg_query], g)):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_neighbour_max_matches_max_with_ties():
    z = torch.randn(60, 7, dtype=torch.float64)
    z[6] = z[7]  # a tie inside a group: the gradient goes to the first row, as torch.max's does
    z.requires_grad_()
    g = torch.randn(10, 7, dtype=torch.float64)
    ours, ref = neighbour_max(z, 6), z.view(10, 6, 7).max(1).values
    assert torch.equal(ours, ref)
    assert torch.equal(torch.autograd.grad(ours, z, g)[0], torch.autograd.grad(ref, z, g)[0])
    assert torch.autograd.gradcheck(lambda t: neighbour_max(t, 6), (torch.randn(24, 3, dtype=torch.float64, requires_grad=True),))
