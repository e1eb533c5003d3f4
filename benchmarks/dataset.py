"""Dataset writes: append throughput and time per commit at N=8,192 scan points, batches of 16.

The explorer combines ``dataset.append_seconds_per_episode`` with its own wall time per trial for
the "dataset writes <= 5 % of exploration wall time" target.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks import Result, register

POINTS, ARMS, PARTS, JOINTS = 8192, 2, 2, 1
BATCH, BATCHES = 16, 24


def _records(ids, cfg):
    from vmao_data.dataset import CAUSES, EpisodeRecord

    out = []
    for i in ids:
        rng = np.random.default_rng([cfg.seed, i])
        cause = CAUSES[i % len(CAUSES)]
        out.append(EpisodeRecord(
            episode_id=i, seed=cfg.seed, scan_xyz=rng.normal(size=(1, POINTS, 3)).astype(np.float32),  # parallel: 1 scan
            scan_rgb=rng.integers(0, 256, (1, POINTS, 3), dtype=np.uint8),
            scan_part=rng.integers(-1, PARTS, (1, POINTS)).astype(np.int16),
            contact_points=rng.normal(size=(ARMS, 2, 3)).astype(np.float32),
            contact_index=rng.integers(0, POINTS, (ARMS, 2)).astype(np.int32),
            contact_part=rng.integers(0, PARTS, ARMS).astype(np.int16), contact_scan=np.zeros(ARMS, np.int16),
            scan_part_poses=rng.normal(size=(1, PARTS, 7)), scans_taken=1, success=cause == "success", cause=cause,
            initial_part_poses=rng.normal(size=(PARTS, 7)), goal_part_poses=rng.normal(size=(PARTS, 7)),
            final_part_poses=rng.normal(size=(PARTS, 7)), initial_joints=rng.normal(size=JOINTS),
            goal_joints=rng.normal(size=JOINTS), final_joints=rng.normal(size=JOINTS),
            part_errors=np.abs(rng.normal(size=(PARTS, 2))), sim_steps=int(rng.integers(100, 1000)),
            sim_seconds=1.0, plan_seconds=0.1, wall_seconds=1.5))
    return out


@register("dataset")
def bench_dataset() -> list[Result]:
    from vmao_data.dataset import DatasetConfig, create_dataset, records_to_block

    cfg = DatasetConfig(asset="pliers_a", robot="Panda", arms=ARMS, parts=PARTS, joints=JOINTS,
                        scan_points=POINTS, order="parallel", radius=0.02, seed=0)
    batches = [_records(range(b * BATCH, (b + 1) * BATCH), cfg) for b in range(BATCHES)]
    raw_mb = sum(v.nbytes for v in records_to_block(batches[0], cfg).values()) / 1e6  # per batch
    with tempfile.TemporaryDirectory() as tmp:
        ds = create_dataset(Path(tmp) / "ds", cfg)
        per_batch = []
        for recs in batches:
            t = time.perf_counter()
            ds.append(recs, provenance={"benchmark": "dataset"})
            per_batch.append(time.perf_counter() - t)
        t = time.perf_counter()
        for i in range(0, len(ds), 7):
            ds.read(i)
        read_s = (time.perf_counter() - t) / len(range(0, len(ds), 7))
        t = time.perf_counter()
        for start in range(0, len(ds), 64):
            ds.read_block(start, start + 64)
        block_s = (time.perf_counter() - t) / len(ds)
        t = time.perf_counter()
        assert ds.verify().ok
        verify_s = time.perf_counter() - t
        disk_mb = sum(p.stat().st_size for p in (Path(tmp) / "ds").rglob("*") if p.is_file()) / 1e6
    total, n = sum(per_batch), BATCH * BATCHES
    details = {"points": POINTS, "batch": BATCH, "batches": BATCHES, "raw_mb_per_batch": round(raw_mb, 3),
               "first_batch_s": round(per_batch[0], 4), "last_batch_s": round(per_batch[-1], 4),
               "max_batch_s": round(max(per_batch), 4)}
    return [
        Result("dataset.append_episodes_per_s", n / total, "episodes/s", details=details),
        Result("dataset.append_mb_per_s", raw_mb * BATCHES / total, "MB/s (uncompressed)", details=details),
        Result("dataset.seconds_per_commit", total / BATCHES, "s/commit (batch of 16, write + commit)",
               details=details),
        Result("dataset.append_seconds_per_episode", total / n, "s/episode"),
        Result("dataset.read_seconds_per_episode", read_s, "s/episode (random access, read(i))"),
        Result("dataset.read_block_seconds_per_episode", block_s, "s/episode (blocks of 64, read_block)"),
        Result("dataset.verify_episodes_per_s", n / verify_s, "episodes/s"),
        Result("dataset.disk_bytes_per_raw_byte", disk_mb / (raw_mb * BATCHES), "ratio",
               details={"disk_mb": round(disk_mb, 2)}),
    ]
