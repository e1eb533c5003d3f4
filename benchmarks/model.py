"""Contact-model speed: training samples/s, forward time, FPS and ball query, at 8192 points.

Registered as ``model_train``. Runs on CPU always and again on CUDA when available. The
scene is synthetic (a 1 m table with a box on it) because only speed is measured here.
Times are medians over a few repeats after a warm-up; ``ratio`` is ours / reference time
(below 1 means faster) where a reference ran in the same process:

- FPS: the ``fpsample`` C++ library (one cloud at a time, CPU only);
- ball query: the sort-based pure-PyTorch port most PointNet++ re-implementations use
  (full ``[B, S, N]`` distance matrix and a full sort), on the same device.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import numpy as np
import torch

from benchmarks import Result, register
from vmao_model import ContactCVAE, ModelConfig, Top1Baseline, contact_labels_batch
from vmao_model.pointnet2 import ball_query, farthest_point_sample, index_points

N_POINTS = 8192
CPU_BATCH = 2
CUDA_BATCH = 8
WARMUP, REPEATS, TRAIN_STEPS = 1, 3, 3


def synthetic_batch(batch: int, n: int = N_POINTS, seed: int = 0, device: str = "cpu"):
    """``xyz [B, n, 3]``, ``rgb [B, n, 3]``, ``labels [B, n, 2]``: a table at z = 0 and a box."""
    rng = np.random.default_rng(seed)
    n_box = n // 4
    xyz = np.empty((batch, n, 3))
    xyz[:, n_box:, :2] = rng.uniform(-0.5, 0.5, size=(batch, n - n_box, 2))
    xyz[:, n_box:, 2] = 0.0
    box = rng.uniform(-1, 1, size=(batch, n_box, 3))
    face = rng.integers(0, 3, size=(batch, n_box))
    np.put_along_axis(box, face[..., None], rng.choice([-1.0, 1.0], size=(batch, n_box, 1)), axis=-1)
    xyz[:, :n_box] = box * [0.05, 0.1, 0.05] + [0.0, 0.0, 0.05]
    rgb = np.where(np.arange(n)[None, :, None] < n_box, [0.8, 0.1, 0.1], [0.5, 0.5, 0.5])
    rgb = rgb + rng.normal(0, 0.02, size=(batch, n, 3))
    xyz_t = torch.tensor(xyz, dtype=torch.float32, device=device)
    fingers = torch.tensor([[-0.05, 0.0, 0.05], [0.05, 0.0, 0.05]], device=device).expand(batch, 2, 3)
    return (xyz_t, torch.tensor(rgb, dtype=torch.float32, device=device),
            contact_labels_batch(xyz_t, fingers, 0.02))


def _median_seconds(fn, device: str, repeats: int = REPEATS, warmup: int = WARMUP) -> float:
    def sync():
        if device == "cuda":
            torch.cuda.synchronize()

    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        sync()
        start = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


@torch.no_grad()
def ball_query_sort_reference(radius: float, nsample: int, xyz: torch.Tensor, new_xyz: torch.Tensor) -> torch.Tensor:
    """The common pure-PyTorch ball query: full distance matrix, full sort. ``[B, S, nsample]``."""
    B, N, _ = xyz.shape
    S = new_xyz.shape[1]
    d2 = torch.cdist(new_xyz, xyz) ** 2
    idx = torch.arange(N, device=xyz.device).expand(B, S, N).clone()
    idx[d2 >= radius * radius] = N
    idx = idx.sort(dim=-1).values[:, :, :nsample]
    first = idx[:, :, :1].expand_as(idx)
    return torch.where(idx == N, first, idx)


def _train_rate(model_cls, cfg: ModelConfig, xyz, rgb, labels, device: str) -> float:
    """Training samples/s: forward, loss, backward and an Adam step per batch."""
    torch.manual_seed(0)
    model = model_cls(cfg).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)

    def step():
        terms = model.loss(model(xyz, rgb, labels), labels)
        opt.zero_grad()
        terms.total.backward()
        opt.step()

    return xyz.shape[0] / _median_seconds(step, device, repeats=TRAIN_STEPS)


def bench_device(device: str, batch: int) -> list[Result]:
    """All figures on one device for a batch of 8192-point scenes."""
    cfg = ModelConfig()
    xyz, rgb, labels = synthetic_batch(batch, device=device)
    tag = f"{device}/B{batch}/N{N_POINTS}"
    info = {"device": device, "batch": batch, "points": N_POINTS, "threads": torch.get_num_threads()}
    if device == "cuda":
        info["gpu"] = torch.cuda.get_device_name()
    results = []

    for model_cls in (ContactCVAE, Top1Baseline):
        if device == "cuda":
            torch.cuda.reset_peak_memory_stats()
        rate = _train_rate(model_cls, cfg, xyz, rgb, labels, device)
        details = dict(info, steps=TRAIN_STEPS, warmup=WARMUP)
        if device == "cuda":
            details["peak_gib"] = torch.cuda.max_memory_allocated() / 2**30
        results.append(Result(f"model_train/{model_cls.__name__}/train_samples_per_s/{tag}", rate,
                              "samples/s", details=details))

    torch.manual_seed(0)
    model = ContactCVAE(cfg).to(device).eval()
    with torch.no_grad():
        fwd = _median_seconds(lambda: model(xyz, rgb), device)
    results.append(Result(f"model_train/ContactCVAE/forward_ms/{tag}", fwd * 1e3, "ms/batch",
                          details=dict(info, mode="eval, z from the prior")))

    fps_s = _median_seconds(lambda: farthest_point_sample(xyz, cfg.npoints[0]), device)
    fps_details = dict(info, npoint=cfg.npoints[0])
    fps_ref = None
    if device == "cpu":
        import fpsample

        clouds = [c.numpy() for c in xyz]
        fps_ref = _median_seconds(lambda: [fpsample.fps_sampling(c, cfg.npoints[0], start_idx=0) for c in clouds], device)
        fps_details["reference"] = "fpsample.fps_sampling, one cloud at a time"
    results.append(Result(f"model_train/fps_ms/{tag}", fps_s * 1e3, "ms/batch",
                          reference=None if fps_ref is None else fps_ref * 1e3,
                          ratio=None if fps_ref is None else fps_s / fps_ref, details=fps_details))

    centroids = index_points(xyz, farthest_point_sample(xyz, cfg.npoints[0]))
    queries = {  # (name, radius, nsample, points searched, query points)
        "sa1": (cfg.sa_radius[0], cfg.sa_nsample[0], xyz, centroids),
        "upconv_final": (cfg.up_radius[-1], cfg.up_nsample[-1], centroids, xyz),
    }
    for name, (radius, nsample, points, q) in queries.items():
        ours = _median_seconds(lambda: ball_query(radius, nsample, points, q), device)
        ref = _median_seconds(lambda: ball_query_sort_reference(radius, nsample, points, q), device, repeats=1)
        results.append(Result(
            f"model_train/ball_query_ms/{name}/{tag}", ours * 1e3, "ms/batch", reference=ref * 1e3,
            ratio=ours / ref, details=dict(info, radius=radius, nsample=nsample, searched=points.shape[1],
                                           queries=q.shape[1], reference="sort-based PyTorch port")))
    return results


@register("model_train")
def model_train() -> list[Result]:
    """CPU figures, and CUDA figures when a GPU is present."""
    results = bench_device("cpu", CPU_BATCH)
    if torch.cuda.is_available():
        results += bench_device("cuda", CUDA_BATCH)
    return results


def as_json_rows(results: list[Result]) -> list[dict]:
    return [dataclasses.asdict(r) for r in results]
