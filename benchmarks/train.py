"""End-to-end training speed through the data pipeline, at 8192 points per scan.

Registered as ``train``. A synthetic dataset (a table with a box, 8192 points, two arms per
episode) is written to a temporary Icechunk repository and tagged; :func:`vmao_model.train.train`
then runs from ``PATH@TAG``: dataset read + labels + forward / backward / Adam step per batch.
Rows, per model (CVAE, Top-1) and device (CPU always, CUDA when present):

- ``samples_per_s``: training samples per second of data + step time (checkpointing excluded;
  no validation split), with every scan's geometry already in the run's cache (steady state);
- ``data_share``: the fraction of that time spent loading batches (read + labels + copy), measured
  on the same steps -- the figure that says whether the pipeline starves the model;
- ``data_ms_per_batch``: that loading time per batch.

- ``geometry_fill_ms_per_scan``: computing and storing one scan's cache entry (once per scan and
  dataset version; CPU numba kernels).

The raw model rate on an in-memory batch is :mod:`benchmarks.model`'s ``model_train`` row; it
is not repeated here as a reference because on a shared 2-core machine two separately timed
phases drift apart more than the data share they would compare. A first run warms up the process
and fills the geometry cache the measured run then shares (``geometry_cache``).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks import Result, register
from benchmarks.model import synthetic_batch
from vmao_model import ModelConfig

N_POINTS = 8192
EPISODES = 8
STEPS = 4
CPU_BATCH, CUDA_BATCH = 2, 8


def make_dataset(path: Path, episodes: int = EPISODES, n: int = N_POINTS) -> str:
    """A tagged dataset of ``episodes`` successful two-arm episodes; returns ``PATH@bench``."""
    from vmao_data.dataset import DatasetConfig, EpisodeRecord, create_dataset

    ds = create_dataset(path, DatasetConfig(asset="bench_box", robot="sawyer", arms=2, parts=1, joints=0,
                                            scan_points=n))
    xyz, rgb, _ = synthetic_batch(episodes, n=n, seed=1)
    pose = np.tile([0.0, 0, 0, 1, 0, 0, 0], (1, 1))
    faces = np.array([[[-0.05, 0.0, 0.05], [0.05, 0.0, 0.05]], [[0.0, -0.1, 0.05], [0.0, 0.1, 0.05]]], np.float32)
    records = [EpisodeRecord(
        episode_id=i, seed=i, scan_xyz=xyz[i].numpy().astype(np.float32)[None],  # one part: one grasp group
        scan_rgb=np.clip(rgb[i].numpy() * 255, 0, 255).astype(np.uint8)[None], scan_part=np.zeros((1, n), np.int16),
        contact_points=faces, contact_index=np.zeros((2, 2), np.int32), contact_part=np.zeros(2, np.int16),
        contact_scan=np.zeros(2, np.int16), scan_part_poses=pose[None], scans_taken=1,
        success=True, cause="success", initial_part_poses=pose, goal_part_poses=pose, final_part_poses=pose,
        initial_joints=np.zeros(0), goal_joints=np.zeros(0), final_joints=np.zeros(0),
        part_errors=np.zeros((1, 2))) for i in range(episodes)]
    ds.append(records)
    ds.tag("bench")
    return f"{path}@bench"


def bench_device(spec: str, root: Path, device: str, batch: int) -> list[Result]:
    from vmao_model.train import TrainConfig, train

    cfg = ModelConfig()
    rows = []
    for kind in ("cvae", "top1"):
        common = dict(dataset=spec, model=kind, batch=batch, val_fraction=0.0, val_every=10**6,
                      checkpoint_every=10**6, rerun=False, device=device, model_config=cfg,
                      geometry_cache=root / "geometry")
        warm = train(TrainConfig(out=root / f"warm-{kind}-{device}", steps=-(-EPISODES // batch), **common))
        computed = json.loads(warm.metrics.read_text())["timing"]["geometry_computed"]
        if computed:
            fill_ms = 1e3 * json.loads(warm.metrics.read_text())["timing"]["data_s"] / computed
            rows.append(Result(f"train/geometry_fill_ms_per_scan/{device}/N{N_POINTS}", fill_ms, "ms/scan",
                               details={"scans": computed, "what": "the warm-up run's data time per computed "
                                        "scan (read, labels and cache entry; an upper bound)",
                                        "load": [round(x, 2) for x in os.getloadavg()]}))
        r = train(TrainConfig(out=root / f"{kind}-{device}", steps=STEPS, **common))
        tag = f"{device}/B{batch}/N{N_POINTS}"
        info = {"device": device, "batch": batch, "points": N_POINTS, "steps": STEPS, "episodes": EPISODES,
                "threads": torch.get_num_threads(), "load": [round(x, 2) for x in os.getloadavg()]}
        if device == "cuda":
            info["gpu"] = torch.cuda.get_device_name()
        data_s = r.data_fraction * STEPS * batch / r.samples_per_s
        rows += [
            Result(f"train/{kind}/samples_per_s/{tag}", r.samples_per_s, "samples/s",
                   details=dict(info, what="dataset read + labels + forward/backward/Adam step")),
            Result(f"train/{kind}/data_share/{tag}", r.data_fraction, "fraction",
                   details=dict(info, what="dataset read + labels + copy, share of data + step time")),
            Result(f"train/{kind}/data_ms_per_batch/{tag}", 1e3 * data_s / STEPS, "ms/batch", details=info),
        ]
    return rows


@register("train")
def train_speed() -> list[Result]:
    """CPU figures, and CUDA figures when a GPU is present."""
    import icechunk

    icechunk.set_logs_filter("error")
    with tempfile.TemporaryDirectory(prefix="vmao-bench-train-") as tmp:
        root = Path(tmp)
        spec = make_dataset(root / "ds")
        rows = bench_device(spec, root, "cpu", CPU_BATCH)
        if torch.cuda.is_available():
            rows += bench_device(spec, root, "cuda", CUDA_BATCH)
    return rows


if __name__ == "__main__":  # python -m benchmarks.train (until the runner lists this module)
    for row in train_speed():
        ref = f"  (reference {row.reference:.4g}, ratio {row.ratio:.3f})" if row.reference is not None else ""
        print(f"{row.name:45s} {row.value:12.4g} {row.unit}{ref}")
