"""Exploration throughput (Sawyer, pliers_b, sequential, 320x240 scans of 2,048 points), one run.

Registered as ``explore``. Each configuration runs in a fresh process (so every one pays its own
start-up, and renders with one llvmpipe thread: ``LP_NUM_THREADS=0``, a worker is one core):

- ``reference``: the first ``REF_TRIALS`` trials with the scene composed and compiled, and a
  renderer opened, for every trial (``reuse_model=False``, how trials ran before templates), and
  the same trials with the model reused: ``explore.trial_seconds`` (reference: the per-trial build);
  the two datasets must have the same content hash;
- ``workers1`` / ``workers2``: ``TRIALS`` trials with 1 and 2 local workers (same seeds, same
  content hash): trials per core-hour in the steady state (after the first round, which holds the
  process start, imports and the scene compile) with the target, and over the whole run;
  the scaling efficiency from 1 to 2 workers (steady state) with what limits it; the share of wall
  time spent writing the dataset; the per-phase time of a trial (compile once, build, scan, plan,
  simulate, other, write).
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import tempfile
import time
from pathlib import Path

from benchmarks import Result, register

ASSET, ROBOT, ORDER = "pliers_b", "sawyer", "sequential"
TRIALS, REF_TRIALS, BATCH = 48, 8, 8
TARGET_RATE, TARGET_SCALING, TARGET_WRITE_SHARE = 3000.0, 0.9, 0.05  # shared/DESIGN.md


def _run(assets: str, dataset: str, trials: int, workers: int, reuse_model: bool) -> dict:
    """One exploration in this (fresh) process: result, content hash, and the commit times."""
    from vmao_data.dataset import open_dataset
    from vmao_data.explore import ExploreConfig, explore

    marks: list[tuple[float, int]] = []
    cfg = ExploreConfig(dataset=dataset, asset=ASSET, assets_dir=Path(assets), robot=ROBOT, order=ORDER,
                        successes=10_000, max_trials=trials, batch_size=BATCH, workers=workers,
                        scan_points=2048, scan_width=320, scan_height=240, reuse_model=reuse_model)
    t0 = time.perf_counter()
    r = explore(cfg, on_round=lambda p: marks.append((time.perf_counter() - t0, p.trials_run)))
    ds = open_dataset(dataset)
    return {"result": r, "marks": marks[1:], "content_hash": ds.content_hash()}


def _fresh(*args) -> dict:
    """``_run`` in a spawned process with one llvmpipe thread (LP_NUM_THREADS=0: no render threads)."""
    os.environ["LP_NUM_THREADS"] = "0"
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as ex:
        return ex.submit(_run, *args).result()


def _steady(run: dict) -> tuple[float, int]:
    """(seconds, trials) from the first commit to the last."""
    (t1, n1), (tn, nn) = run["marks"][0], run["marks"][-1]
    return tn - t1, nn - n1


def _per_trial(r) -> dict:
    return {k: round(v / r.trials_run, 4) for k, v in r.phase_seconds.items()}


@register("explore")
def bench_explore() -> list[Result]:
    from vmao_data.assets import AssetsConfig, build_assets
    from vmao_data.dataset import diff_datasets, open_dataset

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        assets = tmp / "assets"
        build_assets(AssetsConfig(out=assets, catalog=(ASSET,)))
        per_trial = _fresh(str(assets), str(tmp / "per_trial"), REF_TRIALS, 1, False)
        reused = _fresh(str(assets), str(tmp / "reused"), REF_TRIALS, 1, True)
        runs = {w: _fresh(str(assets), str(tmp / f"w{w}"), TRIALS, w, True) for w in (1, 2)}
        # the first REF_TRIALS episodes of the long runs are those of the short ones (same rounds)
        prefix_same = not diff_datasets(open_dataset(str(tmp / "reused")), open_dataset(str(tmp / "w1"))).changed
    rows = []
    ref, new = per_trial["result"], reused["result"]
    rows.append(Result(
        "explore.trial_seconds", new.wall_seconds / new.trials_run, "s/trial (whole run)",
        reference=ref.wall_seconds / ref.trials_run,
        details={"trials": new.trials_run, "phases_per_trial": _per_trial(new),
                 "reference_phases_per_trial": _per_trial(ref),
                 "same_content_hash_as_per_trial_build": reused["content_hash"] == per_trial["content_hash"],
                 "reference": "scene composed and compiled and a renderer opened for every trial (reuse_model=False)"}))
    ref_rate = 3600 * ref.trials_run / ref.wall_seconds
    for w, run in runs.items():
        r = run["result"]
        seconds, n = _steady(run)
        steady = 3600 * n / (seconds * w)
        whole = 3600 * r.trials_run / (r.wall_seconds * w)
        common = {"workers": w, "trials": r.trials_run, "causes": r.causes, "wall_seconds": round(r.wall_seconds, 2),
                  "phases_per_trial": _per_trial(r)}
        rows.append(Result(f"explore.trials_per_core_hour.workers{w}", steady, "trials/core-hour (steady state)",
                           target=TARGET_RATE, target_op=">=",
                           details={**common, "steady_trials": n, "steady_seconds": round(seconds, 2),
                                    "first_round_seconds": round(run["marks"][0][0], 2)}))
        rows.append(Result(f"explore.trials_per_core_hour_whole_run.workers{w}", whole, "trials/core-hour",
                           reference=ref_rate if w == 1 else None,
                           details={**common, "note": "includes process start, imports and the scene compile",
                                    "reference": "the per-trial build, whole run, 1 worker" if w == 1 else None}))
        rows.append(Result(f"explore.write_share.workers{w}", r.write_seconds / r.wall_seconds, "fraction",
                           target=TARGET_WRITE_SHARE, target_op="<=",
                           details={"write_seconds": round(r.write_seconds, 3),
                                    "per_commit_seconds": round(r.write_seconds / len(run["marks"]), 4)}))
    for phase in ("compile", "build", "scan", "plan", "simulate", "other", "write"):
        r = runs[1]["result"]
        rows.append(Result(f"explore.phase_seconds.{phase}", r.phase_seconds[phase] / r.trials_run, "s/trial",
                           details={"workers": 1, "trials": r.trials_run,
                                    "note": "compile: once per worker, spread over its trials" if phase == "compile"
                                    else None}))
    (s1, n1), (s2, n2) = _steady(runs[1]), _steady(runs[2])
    efficiency = (n2 / s2) / (2 * n1 / s1)
    rows.append(Result("explore.scaling_efficiency_1_to_2_workers", efficiency, "fraction (steady state)",
                       target=TARGET_SCALING, target_op=">=", details={
                           "speedup": round(2 * efficiency, 3),
                           "whole_run_efficiency": round(runs[1]["result"].wall_seconds
                                                         / (2 * runs[2]["result"].wall_seconds), 3),
                           "same_content_hash": runs[1]["content_hash"] == runs[2]["content_hash"],
                           "trials_unused_workers2": runs[2]["result"].trials_unused,
                           "first_episodes_as_short_runs": prefix_same,
                           **_limits(runs)}))
    return rows


def _limits(runs: dict) -> dict:
    """Where the second worker's time goes: how much longer a trial takes with two workers running
    (shared caches and memory bandwidth, and the machine's other load), the driver's serial time
    (commits, reading successes back), and waiting at the end of each round for its last trial."""
    out = {}
    for w, run in runs.items():
        r = run["result"]
        busy = sum(v for k, v in r.phase_seconds.items() if k not in ("write", "compile"))
        out[f"trial_seconds_workers{w}"] = round(busy / r.trials_run, 4)
        out[f"busy_share_workers{w}"] = round((busy + r.phase_seconds["compile"]) / (w * r.wall_seconds), 3)
        out[f"driver_share_workers{w}"] = round(r.write_seconds / r.wall_seconds, 4)
    out["trial_slowdown_with_2_workers"] = round(out["trial_seconds_workers2"] / out["trial_seconds_workers1"], 3)
    out["load_average"] = [round(v, 2) for v in os.getloadavg()]
    return out
