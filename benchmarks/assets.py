"""Asset stage: build time per object and the share of it spent in convex decomposition."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from benchmarks import Result, register


@register("assets")
def bench_assets() -> list[Result]:
    from vmao_data.assets import AssetsConfig, build_assets

    repo = Path(__file__).resolve().parent.parent
    real = repo.parent / "shared" / "realdata" / "partnet-mobility"
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        records = build_assets(AssetsConfig(out=Path(tmp) / "catalog"))
        total = time.perf_counter() - t
        if (real / "3763").is_dir():
            records += build_assets(AssetsConfig(out=Path(tmp) / "real", partnet_root=real, ids=("3763",)))
    for r in records:
        rows.append(Result(f"assets.build_seconds.{r.name}", r.seconds, "s",
                           details={"decomposition_seconds": r.decomposition_seconds,
                                    "decomposition_share": r.decomposition_seconds / r.seconds}))
    cat = [r for r in records if r.name != "3763"]
    dec = sum(r.decomposition_seconds for r in cat)
    rows.append(Result("assets.catalog_build_seconds_per_object", total / len(cat), "s/object"))
    rows.append(Result("assets.catalog_decomposition_share", dec / sum(r.seconds for r in cat), "fraction"))
    return rows
