"""PointNet++ / FlowNet3D building blocks against brute force and the fpsample library."""

import fpsample
import numpy as np
import pytest
import torch

from vmao_model import pointnet2
from vmao_model.pointnet2 import (
    FeaturePropagation,
    SetAbstraction,
    SetUpConv,
    SharedMLP,
    ball_query,
    farthest_point_sample,
    group,
    index_points,
    interpolate,
    knn,
)


def _cloud(b, n, seed=0, dtype=torch.float32):
    return torch.rand(b, n, 3, generator=torch.Generator().manual_seed(seed), dtype=dtype)


# ----------------------------------------------------------------------------- FPS


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fps_matches_fpsample_exactly(dtype):
    xyz = _cloud(3, 512, dtype=dtype)
    idx = farthest_point_sample(xyz, 64)
    assert idx.shape == (3, 64) and idx.dtype == torch.long
    for b in range(3):
        ref = fpsample.fps_sampling(xyz[b].numpy(), 64, start_idx=0)
        np.testing.assert_array_equal(idx[b].numpy(), ref)
        assert len(set(idx[b].tolist())) == 64


def test_fps_is_greedy_farthest_brute_force():
    xyz = _cloud(1, 300, seed=1, dtype=torch.float64)
    idx = farthest_point_sample(xyz, 40, start_idx=7)[0].numpy()
    pts = xyz[0].numpy()
    assert idx[0] == 7
    for i in range(1, len(idx)):
        d = np.min(((pts[:, None] - pts[idx[:i]][None]) ** 2).sum(-1), axis=1)
        assert d[idx[i]] == pytest.approx(d.max(), rel=0, abs=1e-12)
        assert d[idx[i]] > 0  # never re-picks a chosen point


def test_fps_covers_better_than_random():
    xyz = _cloud(1, 512, seed=2)
    pts = xyz[0].numpy()

    def covering_radius(sel):
        return np.sqrt(((pts[:, None] - pts[sel][None]) ** 2).sum(-1).min(1).max())

    fps = covering_radius(farthest_point_sample(xyz, 32)[0].numpy())
    rnd = covering_radius(np.random.default_rng(0).choice(512, 32, replace=False))
    assert fps < 0.75 * rnd


def test_fps_per_cloud_start_index():
    xyz = _cloud(2, 200, seed=3)
    idx = farthest_point_sample(xyz, 10, start_idx=torch.tensor([5, 9]))
    assert idx[:, 0].tolist() == [5, 9]
    torch.testing.assert_close(idx[1], farthest_point_sample(xyz[1:], 10, start_idx=9)[0])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_numba_kernels_equal_the_pytorch_kernels_bitwise(dtype):
    """The CPU (numba) FPS and ball query reproduce the PyTorch kernels CUDA runs, ties and empty
    balls included, so a cache made on one device serves the other."""
    xyz = _cloud(3, 700, seed=20, dtype=dtype)
    xyz[:, 100:110] = xyz[:, 50:51]  # duplicate points: equal distances, ties
    start = torch.tensor([0, 5, 699])
    assert torch.equal(farthest_point_sample(xyz, 200, start), farthest_point_sample(xyz, 200, start, kernel="torch"))
    queries = _cloud(3, 150, seed=21, dtype=dtype) * 1.6 - 0.3  # some far outside: empty balls
    for radius, nsample in ((0.08, 16), (0.3, 64), (0.05, 1)):
        a, b = ball_query(radius, nsample, xyz, queries), ball_query(radius, nsample, xyz, queries, kernel="torch")
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert (ball_query(0.08, 16, xyz, queries)[1] == 0).any()
    small = xyz[:, :5]
    assert torch.equal(ball_query(10.0, 8, small, small)[0], ball_query(10.0, 8, small, small, kernel="torch")[0])
    # a far outlier makes the grid too large: the kernel scans instead, with the same result
    far = xyz.clone()
    far[1, 3] = 1e4
    a, b = ball_query(0.01, 8, far, queries), ball_query(0.01, 8, far, queries, kernel="torch")
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    # queries on a grid-cell boundary (cells are radius-wide from the cloud's minimum corner)
    grid = torch.stack(torch.meshgrid(*[torch.arange(6, dtype=dtype) * 0.1] * 3, indexing="ij"), -1).view(1, -1, 3)
    a, b = ball_query(0.1, 32, grid, grid + 0.05), ball_query(0.1, 32, grid, grid + 0.05, kernel="torch")
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    with pytest.raises(ValueError, match="kernel"):
        farthest_point_sample(xyz, 4, kernel="cuda")


def test_fps_bad_arguments():
    xyz = _cloud(1, 16)
    with pytest.raises(ValueError, match="npoint"):
        farthest_point_sample(xyz, 17)
    with pytest.raises(ValueError, match="start_idx"):
        farthest_point_sample(xyz, 4, start_idx=16)


# ----------------------------------------------------------------------------- ball query / kNN


def _check_ball_query(xyz, queries, radius, nsample, idx, count):
    for b in range(xyz.shape[0]):
        d2 = ((queries[b][:, None] - xyz[b][None]) ** 2).sum(-1)  # [S, N]
        for s in range(queries.shape[1]):
            inside = torch.nonzero(d2[s] < radius**2).flatten()
            c = min(len(inside), nsample)
            assert count[b, s] == c
            if c == 0:  # empty ball -> nearest point everywhere
                assert (idx[b, s] == d2[s].argmin()).all()
                continue
            assert idx[b, s, :c].tolist() == inside[:c].tolist()  # first found, index order
            assert (idx[b, s, c:] == inside[0]).all()  # padded with the first found
            assert (d2[s, idx[b, s]] < radius**2).all()  # only points within the radius


def test_ball_query_matches_brute_force():
    xyz, queries = _cloud(2, 300, seed=4), _cloud(2, 60, seed=5) * 1.4 - 0.2  # some outside: empty balls
    idx, count = ball_query(0.15, 8, xyz, queries)
    assert idx.shape == (2, 60, 8) and count.shape == (2, 60)
    assert (count == 0).any() and (count == 8).any() and ((count > 0) & (count < 8)).any()
    _check_ball_query(xyz, queries, 0.15, 8, idx, count)


def test_ball_query_chunking_does_not_change_result(monkeypatch):
    xyz, queries = _cloud(2, 256, seed=6), _cloud(2, 50, seed=7)
    full = ball_query(0.2, 16, xyz, queries)
    monkeypatch.setattr(pointnet2, "QUERY_CHUNK_ELEMENTS", 1000)  # ~2 queries per chunk
    chunked = ball_query(0.2, 16, xyz, queries)
    assert torch.equal(full[0], chunked[0]) and torch.equal(full[1], chunked[1])


def test_ball_query_nsample_larger_than_cloud():
    xyz = _cloud(1, 5, seed=8)
    idx, count = ball_query(10.0, 8, xyz, xyz[:, :2])
    assert idx[0, 0].tolist() == [0, 1, 2, 3, 4, 0, 0, 0]
    assert count[0].tolist() == [5, 5]


def test_knn_matches_brute_force():
    xyz, queries = _cloud(2, 100, seed=9), _cloud(2, 30, seed=10)
    d2, idx = knn(3, xyz, queries)
    ref = ((queries[:, :, None] - xyz[:, None]) ** 2).sum(-1).topk(3, largest=False)
    torch.testing.assert_close(d2, ref.values)
    assert torch.equal(idx, ref.indices)


# ----------------------------------------------------------------------------- grouping and layers


def test_group_gives_relative_xyz_and_features():
    xyz, feats = _cloud(2, 20, seed=11), torch.randn(2, 20, 5)
    new_xyz = xyz[:, :4]
    idx = torch.randint(0, 20, (2, 4, 6))
    g = group(xyz, feats, new_xyz, idx)
    assert g.shape == (2, 4, 6, 8)
    torch.testing.assert_close(g[1, 2, 3, :3], xyz[1, idx[1, 2, 3]] - new_xyz[1, 2])
    torch.testing.assert_close(g[1, 2, 3, 3:], feats[1, idx[1, 2, 3]])
    assert group(xyz, None, new_xyz, idx).shape == (2, 4, 6, 3)
    torch.testing.assert_close(index_points(feats, idx[:, :, 0]), g[..., 0, 3:])


@pytest.mark.parametrize("norm", [True, False])
def test_grouped_mlp_runs_the_first_layer_per_point_with_the_textbook_result(norm):
    """W [x_j - c, f_j] + b == (W x_j + W_f f_j + b) - W_x c: values and gradients (float64)."""
    torch.manual_seed(0)
    src, dst = _cloud(2, 40, seed=22, dtype=torch.float64), _cloud(2, 12, seed=23, dtype=torch.float64)
    feats = torch.randn(2, 40, 5, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, 40, (2, 12, 6))
    mlp = SharedMLP(8, (16, 8), norm=norm).double()
    a = pointnet2.grouped_mlp_max(mlp, src, feats, dst, idx)
    (ga,) = torch.autograd.grad(a.square().sum(), feats)
    b = pointnet2.grouped_mlp_max_reference(mlp, src, feats, dst, idx)
    (gb,) = torch.autograd.grad(b.square().sum(), feats)
    assert a.shape == (2, 12, 8)
    torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(ga, gb, rtol=1e-10, atol=1e-12)
    xyz_only = SharedMLP(3, (4,), norm=norm).double()
    torch.testing.assert_close(pointnet2.grouped_mlp_max(xyz_only, src, None, dst, idx),
                               pointnet2.grouped_mlp_max_reference(xyz_only, src, None, dst, idx))


def test_shared_mlp_shapes_and_norm_free_variant():
    mlp = SharedMLP(7, (16, 8))
    assert mlp(torch.randn(2, 5, 4, 7)).shape == (2, 5, 4, 8) and mlp.out_channels == 8
    plain = SharedMLP(7, (4,), norm=False)
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in plain.modules())
    with pytest.raises(ValueError):
        SharedMLP(7, ())


def test_set_abstraction_shapes_and_centroids():
    torch.manual_seed(0)
    xyz, feats = _cloud(2, 256, seed=12), torch.randn(2, 256, 3)
    sa = SetAbstraction(npoint=32, radius=0.3, nsample=16, in_channels=3, mlp=(16, 24))
    new_xyz, new_feats, ind = sa(xyz, feats)
    assert new_xyz.shape == (2, 32, 3) and new_feats.shape == (2, 32, 24)
    assert ind.centroids.shape == (2, 32) and ind.neighbours.shape == (2, 32, 16)
    torch.testing.assert_close(new_xyz, index_points(xyz, farthest_point_sample(xyz, 32)))
    # reusing the indices reproduces the output exactly
    again = sa(xyz, feats, ind)
    assert torch.equal(again[1], new_feats)


def test_set_abstraction_is_permutation_and_translation_invariant():
    """With every in-radius point grouped, reordering the cloud (first point kept, so FPS
    starts at the same place) or shifting it changes nothing but the order of centroids."""
    torch.manual_seed(0)
    xyz, feats = _cloud(1, 64, seed=13), torch.randn(1, 64, 4)
    sa = SetAbstraction(npoint=8, radius=0.4, nsample=64, in_channels=4, mlp=(16,)).eval()
    perm = torch.cat([torch.zeros(1, dtype=torch.long), torch.randperm(63) + 1])
    a_xyz, a_feat, _ = sa(xyz, feats)
    b_xyz, b_feat, _ = sa(xyz[:, perm] + 5.0, feats[:, perm])
    torch.testing.assert_close(b_xyz - 5.0, a_xyz)
    torch.testing.assert_close(b_feat, a_feat, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("layer_cls", [SetUpConv, FeaturePropagation])
def test_up_layers_shapes_and_translation_invariance(layer_cls):
    torch.manual_seed(0)
    src, dst = _cloud(2, 32, seed=14), _cloud(2, 128, seed=15)
    src_f, dst_f = torch.randn(2, 32, 10), torch.randn(2, 128, 3)
    if layer_cls is SetUpConv:
        layer = SetUpConv(0.3, 8, src_channels=10, skip_channels=3, mlp=(16,), post_mlp=(12,))
    else:
        layer = FeaturePropagation(src_channels=10, skip_channels=3, mlp=(12,))
    layer.eval()
    out = layer(src, src_f, dst, dst_f)
    assert out.shape == (2, 128, 12) and layer.out_channels == 12
    torch.testing.assert_close(layer(src - 2.0, src_f, dst - 2.0, dst_f), out, atol=1e-5, rtol=1e-4)
    no_skip = layer_cls(0.3, 8, 10, 0, (16,), ()) if layer_cls is SetUpConv else None
    if no_skip is not None:
        assert no_skip(src, src_f, dst, None).shape == (2, 128, 16)


def test_feature_propagation_interpolates_exactly_at_source_points():
    """Target points that coincide with source points get that source's features."""
    src = _cloud(1, 16, seed=16)
    fp = FeaturePropagation(src_channels=4, skip_channels=0, mlp=(4,), norm=False)
    with torch.no_grad():  # identity MLP on non-negative features
        fp.mlp.linears[0].weight.copy_(torch.eye(4))
        fp.mlp.linears[0].bias.zero_()
    feats = torch.rand(1, 16, 4)
    torch.testing.assert_close(fp(src, feats, src[:, :5], None), feats[:, :5], atol=1e-5, rtol=1e-5)


def test_interpolate_equals_the_gather_form_in_values_and_gradients():
    """The CPU ``embedding_bag`` path gives the weighted gather-sum and its gradients (features and
    weights), with repeated indices, across batches whose rows must not mix."""
    g = torch.Generator().manual_seed(3)
    features = torch.rand(2, 16, 5, generator=g, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, 16, (2, 40, 3), generator=g)
    idx[0, 0] = torch.tensor([7, 7, 2])  # one source twice in a query
    weight = torch.rand(2, 40, 3, generator=g, dtype=torch.float64, requires_grad=True)
    ours = interpolate(features, idx, weight)
    gather = (index_points(features, idx) * weight.unsqueeze(-1)).sum(2)
    assert ours.shape == (2, 40, 5)
    torch.testing.assert_close(ours, gather, rtol=1e-12, atol=1e-12)
    assert torch.allclose(ours[1, 3], (features[1, idx[1, 3]] * weight[1, 3, :, None]).sum(0))
    up = torch.rand(2, 40, 5, generator=g, dtype=torch.float64)
    grads = torch.autograd.grad((ours * up).sum(), (features, weight))
    reference = torch.autograd.grad((gather * up).sum(), (features, weight))
    for got, want in zip(grads, reference):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
