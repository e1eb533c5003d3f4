"""Per-scan geometry: the same indices and loss as computing them in the step; the cache's key."""

import dataclasses

import numpy as np
import pytest
import torch

from vmao_model import ContactCVAE, Top1Baseline
from vmao_model.cvae import use_reference_layers
from vmao_model.geometry import Geometry, compute_geometry
from vmao_model.geometry_cache import GeometryCache, GeometryCacheError


def _equal(a: Geometry, b: Geometry) -> bool:
    return (all(torch.equal(x.centroids, y.centroids) and torch.equal(x.neighbours, y.neighbours)
                for x, y in zip(a.sa, b.sa, strict=True))
            and all(torch.equal(x, y) for x, y in zip(a.up, b.up, strict=True)))


def test_batched_geometry_equals_per_scan_geometry_and_round_trips(tiny_config, scenes):
    batched = compute_geometry(scenes.xyz, tiny_config)
    per_scan = [compute_geometry(scenes.xyz[i : i + 1], tiny_config) for i in range(4)]
    assert _equal(batched, Geometry.stack([g.arrays(0) for g in per_scan]))
    assert _equal(batched, compute_geometry(scenes.xyz, tiny_config, kernel="torch"))
    arrays = batched.arrays(1)
    assert arrays["sa0_neighbours"].dtype == np.uint16 and arrays["up2"].shape == (256, 3)  # final_layer "fp": 3 nearest
    assert _equal(per_scan[1].expand(3), Geometry.stack([arrays] * 3))


@pytest.mark.parametrize("model_cls", [ContactCVAE, Top1Baseline])
def test_cached_geometry_gives_the_loss_of_computing_it_in_the_step(tiny_config, scenes, model_cls):
    """A fixed batch: the cached indices (stacked per scan, as training reads them) give bitwise the
    loss and gradients of computing FPS and ball queries in the step; the textbook layers with the
    PyTorch kernels (the implementation before the cache) agree to float tolerance."""
    torch.manual_seed(0)
    model = model_cls(tiny_config).train()
    ref = use_reference_layers(model_cls(tiny_config).train())
    ref.load_state_dict(model.state_dict())
    z = torch.randn(4, tiny_config.latent_dim) if model_cls is ContactCVAE else None
    cached = Geometry.stack([compute_geometry(scenes.xyz[i : i + 1], tiny_config).arrays(0) for i in range(4)])

    def loss_and_grads(m, geometry):
        m.zero_grad()
        loss = m.loss(m(scenes.xyz, scenes.rgb, scenes.labels, z=z, geometry=geometry), scenes.labels).total
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in m.parameters()]

    in_step, g1 = loss_and_grads(model, None)
    from_cache, g2 = loss_and_grads(model, cached)
    assert torch.equal(in_step, from_cache) and all(torch.equal(a, b) for a, b in zip(g1, g2))
    before, _ = loss_and_grads(ref, compute_geometry(scenes.xyz, tiny_config, kernel="torch"))
    torch.testing.assert_close(from_cache, before, rtol=1e-5, atol=1e-6)


def test_fused_layers_are_the_textbook_math_in_float64(tiny_config, scenes):
    """In float64 the per-point first layer and the textbook gather-then-MLP agree to 1e-10 in loss
    and every gradient (in float32 they differ by rounding, amplified where max-pool ties flip)."""
    torch.manual_seed(1)
    model = ContactCVAE(tiny_config).double().train()
    ref = use_reference_layers(ContactCVAE(tiny_config).double().train())
    ref.load_state_dict(model.state_dict())
    xyz, rgb, labels = scenes.xyz.double(), scenes.rgb.double(), scenes.labels.double()
    z = torch.randn(4, tiny_config.latent_dim, dtype=torch.float64)
    losses = []
    for m in (model, ref):
        loss = m.loss(m(xyz, rgb, labels, z=z), labels).total
        loss.backward()
        losses.append(loss.item())
    assert losses[0] == pytest.approx(losses[1], rel=1e-12)
    for (name, p), q in zip(model.named_parameters(), ref.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-9, atol=1e-12, msg=name)
    # BatchNorm running statistics move as BatchNorm1d moves them, so eval mode agrees too
    for (name, a), b in zip(model.named_buffers(), ref.buffers()):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12, msg=name)
    model.eval(), ref.eval()
    with torch.no_grad():
        torch.testing.assert_close(model(xyz, rgb, z=z).logits, ref(xyz, rgb, z=z).logits, rtol=1e-9, atol=1e-10)


def test_model_refuses_geometry_of_another_batch_or_config(tiny_config, scenes):
    model = ContactCVAE(tiny_config)
    two = compute_geometry(scenes.xyz[:2], tiny_config)
    with pytest.raises(ValueError, match="geometry does not fit"):
        model(scenes.xyz, scenes.rgb, geometry=two)
    other = compute_geometry(scenes.xyz, dataclasses.replace(tiny_config, sa_nsample=(8, 16, 8)))
    with pytest.raises(ValueError, match="geometry does not fit"):
        model(scenes.xyz, scenes.rgb, geometry=other)


def test_cache_stores_each_scan_once_and_reads_it_back(tiny_config, scenes, tmp_path):
    xyz = [scenes.xyz[i].numpy() for i in range(4)]
    cache = GeometryCache(tmp_path / "g", "SNAP1", 256, tiny_config)
    keys = [(10, 0), (11, 0), (10, 0), (12, 0)]
    first = cache.batch(keys, [xyz[0], xyz[1], xyz[0], xyz[2]])
    assert cache.computed == 3 and sorted(p.name for p in (tmp_path / "g").glob("*.npz")) == [
        "episode00000010_scan0.npz", "episode00000011_scan0.npz", "episode00000012_scan0.npz"]
    assert _equal(first, compute_geometry(torch.stack([scenes.xyz[i] for i in (0, 1, 0, 2)]), tiny_config))
    again = GeometryCache(tmp_path / "g", "SNAP1", 256, dataclasses.replace(tiny_config, sa_mlps=((8, 8),) * 3))
    assert _equal(again.batch(keys, [xyz[0], xyz[1], xyz[0], xyz[2]]), first) and again.computed == 0
    # a second scan of an episode (one per grasp group) is its own entry
    again.get(10, 1, xyz[3])
    assert (tmp_path / "g" / "episode00000010_scan1.npz").is_file() and again.computed == 1
    assert not list((tmp_path / "g").glob("*.tmp"))


def test_cache_for_another_snapshot_or_geometry_is_refused(tiny_config, scenes, tmp_path):
    GeometryCache(tmp_path / "g", "SNAP1", 256, tiny_config).get(0, 0, scenes.xyz[0].numpy())
    with pytest.raises(GeometryCacheError, match=r"snapshot_id: 'SNAP1' \(cache\) != 'SNAP2' \(now\)"):
        GeometryCache(tmp_path / "g", "SNAP2", 256, tiny_config)
    with pytest.raises(GeometryCacheError, match=r"geometry: .*0\.1.*\(cache\) != .*0\.12"):
        GeometryCache(tmp_path / "g", "SNAP1", 256, dataclasses.replace(tiny_config, sa_radius=(0.12, 0.25, 0.6)))
    with pytest.raises(GeometryCacheError, match="scan_points: 256"):
        GeometryCache(tmp_path / "g", "SNAP1", 512, tiny_config)


def test_cache_entry_of_another_scan_or_corrupt_is_refused(tiny_config, scenes, tmp_path):
    cache = GeometryCache(tmp_path / "g", "SNAP1", 256, tiny_config)
    cache.get(0, 0, scenes.xyz[0].numpy())
    with pytest.raises(GeometryCacheError, match="computed from another scan"):
        cache.get(0, 0, scenes.xyz[1].numpy())
    cache.path(0, 0).write_bytes(b"not a zip")
    with pytest.raises(GeometryCacheError, match=r"episode00000000_scan0\.npz is unreadable"):
        cache.get(0, 0, scenes.xyz[0].numpy())
