"""CUDA check for the contact model: agreement with CPU, then the ``model_train`` figures on CUDA.

Run from the repository root: ``python benchmarks/model_cuda_check.py`` (or ``python -m
benchmarks.model_cuda_check``). Prints one JSON object. Without a GPU it prints
``{"cuda": false, ...}`` and exits 0.
"""

from __future__ import annotations

import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from benchmarks.model import CUDA_BATCH, as_json_rows, bench_device, synthetic_batch  # noqa: E402
from vmao_model import ContactCVAE, ModelConfig, sample_contact_tuples  # noqa: E402
from vmao_model.pointnet2 import ball_query, farthest_point_sample, index_points  # noqa: E402


def agreement() -> dict:
    """How far CUDA results are from CPU ones on the same 8192-point scenes and weights."""
    cfg = ModelConfig()
    xyz, rgb, _ = synthetic_batch(2)
    gx, grgb = xyz.cuda(), rgb.cuda()
    fps_cpu = farthest_point_sample(xyz, cfg.npoints[0])
    fps_gpu = farthest_point_sample(gx, cfg.npoints[0]).cpu()
    centroids = index_points(xyz, fps_cpu)
    bq_cpu, cnt_cpu = ball_query(cfg.sa_radius[0], cfg.sa_nsample[0], xyz, centroids)
    bq_gpu, cnt_gpu = ball_query(cfg.sa_radius[0], cfg.sa_nsample[0], gx, centroids.cuda())
    torch.manual_seed(0)
    model = ContactCVAE(cfg).eval()
    z = torch.randn(2, cfg.latent_dim)
    with torch.no_grad():
        logits_cpu = model(xyz, rgb, z=z).logits
        model.cuda()
        logits_gpu = model(gx, grgb, z=z.cuda()).logits.cpu()
    mask = torch.zeros(xyz.shape[1], dtype=torch.bool)
    mask[: xyz.shape[1] // 4] = True  # the box
    idx, _ = sample_contact_tuples(model, gx[0], grgb[0], mask.cuda(), k=16,
                                   generator=torch.Generator().manual_seed(0))
    return {
        "fps_indices_equal_fraction": (fps_cpu == fps_gpu).float().mean().item(),
        "ball_query_indices_equal_fraction": (bq_cpu == bq_gpu.cpu()).float().mean().item(),
        "ball_query_counts_equal": bool(torch.equal(cnt_cpu, cnt_gpu.cpu())),
        "forward_logits_max_abs_diff": (logits_cpu - logits_gpu).abs().max().item(),
        "sampled_indices_inside_mask": bool(mask.cuda()[idx].all()),
    }


def main() -> int:
    if not torch.cuda.is_available():
        print(json.dumps({"cuda": False, "message": "torch.cuda.is_available() is False; nothing to check"}))
        return 0
    report = {"cuda": True, "gpu": torch.cuda.get_device_name(), "torch": torch.__version__,
              "checks": agreement(), "results": as_json_rows(bench_device("cuda", CUDA_BATCH))}
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
