"""Gaussian contact probability maps."""

import numpy as np
import pytest
import torch

from vmao_model import contact_labels, contact_labels_batch


def test_values_are_normalised_gaussians():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-0.2, 0.2, size=(300, 3))
    fingers = np.array([[0.05, 0.0, 0.01], [-0.05, 0.02, 0.0]])
    sigma = 0.03
    out = contact_labels(xyz, fingers, sigma)
    assert isinstance(out, np.ndarray) and out.dtype == np.float32 and out.shape == (300, 2)
    d2 = ((xyz[:, None] - fingers[None]) ** 2).sum(-1)
    ref = np.exp(-d2 / (2 * sigma**2)) / np.exp(-d2.min(0) / (2 * sigma**2))
    np.testing.assert_allclose(out, ref, rtol=1e-6, atol=1e-7)
    assert out.max(0).tolist() == [1.0, 1.0]
    assert out.argmax(0).tolist() == d2.argmin(0).tolist()  # peak at the scan point nearest each finger
    assert (out >= 0).all() and (out <= 1).all()


def test_far_finger_still_peaks_at_one():
    xyz = torch.rand(50, 3)
    out = contact_labels(xyz, torch.tensor([[100.0, 0, 0], [0.5, 0.5, 0.5]]), 0.01)
    assert torch.isfinite(out).all() and out.max(0).values.tolist() == [1.0, 1.0]
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32


def test_batch_matches_single():
    xyz = torch.rand(3, 40, 3)
    fingers = torch.rand(3, 2, 3)
    batch = contact_labels_batch(xyz, fingers, 0.1)
    assert batch.shape == (3, 40, 2)
    for b in range(3):
        assert torch.equal(batch[b], contact_labels(xyz[b], fingers[b], 0.1))


def test_monotone_in_distance():
    xyz = torch.tensor([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.05, 0, 0]])
    out = contact_labels(xyz, torch.zeros(2, 3), 0.02)
    assert out[:, 0].tolist() == sorted(out[:, 0].tolist(), reverse=True)
    assert out[1, 0].item() == pytest.approx(np.exp(-0.5 * 0.25), rel=1e-6)


@pytest.mark.parametrize(
    "xyz, fingers, sigma, match",
    [
        (torch.rand(10, 3), torch.rand(2, 3), 0.0, "sigma"),
        (torch.rand(10, 2), torch.rand(2, 3), 0.1, "xyz"),
        (torch.rand(10, 3), torch.rand(2, 2), 0.1, "finger_points"),
        (torch.rand(10, 3), torch.rand(3), 0.1, "finger_points"),
        (torch.rand(0, 3), torch.rand(2, 3), 0.1, "xyz"),
    ],
)
def test_bad_input(xyz, fingers, sigma, match):
    with pytest.raises(ValueError, match=match):
        contact_labels(xyz, fingers, sigma)
