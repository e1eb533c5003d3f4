"""Exploration: executed trials per core-hour (target >= 2,000), share of wall time spent writing the
dataset (target <= 5 %), and scaling from 1 to 2 worker processes (target efficiency >= 0.9), all on
the same trials (the same seeds) in one run."""

from __future__ import annotations

import tempfile
from pathlib import Path

from benchmarks import Result, register

TRIALS = 16


@register("explore")
def bench_explore() -> list[Result]:
    from vmao_data.assets import AssetsConfig, build_assets
    from vmao_data.dataset import open_dataset
    from vmao_data.explore import ExploreConfig, explore

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        build_assets(AssetsConfig(out=tmp / "assets", catalog=("pliers_b",)))
        runs = {}
        for workers in (1, 2):
            cfg = ExploreConfig(dataset=str(tmp / f"w{workers}"), asset="pliers_b", assets_dir=tmp / "assets",
                                successes=10_000, max_trials=TRIALS, batch_size=8, workers=workers,
                                scan_points=2048, scan_width=320, scan_height=240)
            runs[workers] = explore(cfg)
        same = open_dataset(str(tmp / "w1")).content_hash() == open_dataset(str(tmp / "w2")).content_hash()
    one, two = runs[1], runs[2]
    for w, r in runs.items():
        rows.append(Result(f"explore.trials_per_core_hour.workers{w}", r.trials_run / (r.wall_seconds * w) * 3600,
                           "trials/core-hour", reference=2000.0,
                           ratio=r.trials_run / (r.wall_seconds * w) * 3600 / 2000.0,
                           details={"trials": r.trials_run, "wall_seconds": r.wall_seconds, "causes": r.causes}))
        rows.append(Result(f"explore.write_share.workers{w}", r.write_seconds / r.wall_seconds, "fraction",
                           reference=0.05, ratio=r.write_seconds / r.wall_seconds / 0.05,
                           details={"write_seconds": r.write_seconds}))
    speedup = one.wall_seconds / two.wall_seconds
    rows.append(Result("explore.scaling_efficiency_1_to_2_workers", speedup / 2, "fraction", reference=0.9,
                       ratio=speedup / 2 / 0.9, details={"speedup": speedup, "same_content_hash": same}))
    return rows
