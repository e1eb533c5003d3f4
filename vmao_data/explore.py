"""Exploration stage: Algorithm 1 of the appendix ("Contact Point Random Exploration") into a dataset.

``explore(ExploreConfig) -> ExploreResult``. Trials run in *rounds* of ``batch_size`` episode ids
(round k: ids ``k*batch .. (k+1)*batch - 1``). Round k samples its tuples from the pool as it stood
after round k-2 (the seed demos plus every success with an id below ``(k-1)*batch``, in id order):
one round of lag, so that round k+1 is already queued while round k runs and is committed, and no
worker ever waits for a commit or for the slowest trial of a round (with a pool that depends on the
previous round, up to a quarter of two workers' time went to waiting or to trials run again).
Trial i draws everything else — its scene (object pose, joint angles, goal), which pool tuple it
perturbs, the perturbation — from ``(seed, i)`` alone. So the content does not depend on how many
workers ran a round, or on which backend; and a run that was killed and resumed continues with the
same pool it would have had (the pool is rebuilt from the stored records, the same way after every
commit).

The first ``|D|`` trials execute the seed demos unchanged, so D itself is verified in simulation.
Per trial after them (Algorithm 1's loop body): ``s ~ T``; for each arm, move each finger point of ``s`` to a
random canonical-cloud point within ``radius`` inside the part's affordance region
(:func:`perturb_contacts`); execute with the episode runner; record the outcome (successes join
``T``; failures are stored with their cause). One commit per round, through this one writer
process (Icechunk's local storage is not safe for concurrent commits).

The trial itself is :mod:`vmao_data.trial` (a worker compiles each scene configuration once and
places every trial's seed on that model); where trials run (this process, a process pool, a Ray
cluster) is :mod:`vmao_data.explore_backends`.
"""

from __future__ import annotations

import bisect
import dataclasses
import hashlib
import time
import types
from pathlib import Path
from typing import Callable

import numpy as np

from vmao_data.assets import load_asset
from vmao_data.control import ORDERS, EpisodeConfig
from vmao_data.control.linalg import rotmat, t_matmul
from vmao_data.dataset import Dataset, DatasetConfig, EpisodeRecord, create_dataset
from vmao_data.errors import VmaoError
from vmao_data.explore_backends import trial_backend
from vmao_data.manifest import sha256_file
from vmao_data.trial import PHASES, PartTuple, TrialConfig, demo_pool, perturb_contacts, trial_seed

__all__ = ["ExploreConfig", "ExploreProgress", "ExploreResult", "Pools", "demo_pool", "explore", "perturb_contacts",
           "pool_entry", "trial_seed"]


@dataclasses.dataclass(frozen=True)
class ExploreConfig:
    dataset: str  # a folder, or s3://bucket/prefix
    asset: str
    assets_dir: Path = Path("out/assets")
    robot: str = "sawyer"
    arms: int = 2
    order: str = "sequential"
    successes: int = 16
    max_trials: int | None = None  # default: 10 x successes
    radius: float = 0.01  # m, Algorithm 1's neighbourhood r
    seed: int = 0
    workers: int = 1
    backend: str = "local"  # local | ray
    ray_address: str | None = None
    batch_size: int = 8  # trials per round = per commit
    scan_points: int = 2048
    scan_width: int = 320
    scan_height: int = 240
    resume: bool = False
    storage_options: dict | None = None
    reuse_model: bool = True  # False: compile the scene for every trial (the reference path; same bytes)

    def budget(self) -> int:
        return self.max_trials if self.max_trials is not None else 10 * self.successes

    def trial(self) -> TrialConfig:
        return TrialConfig(asset=self.asset, assets_dir=Path(self.assets_dir), robot=self.robot, arms=self.arms,
                           order=self.order, radius=self.radius, seed=self.seed, scan_points=self.scan_points,
                           scan_width=self.scan_width, scan_height=self.scan_height, reuse_model=self.reuse_model)


@dataclasses.dataclass
class ExploreResult:
    dataset: str
    snapshot_id: str
    episodes: int
    successes: int
    trials_run: int  # in this invocation
    wall_seconds: float
    write_seconds: float
    causes: dict[str, int]
    phase_seconds: dict[str, float]  # summed over this invocation's trials: trial.PHASES, plus "write"
    workers: int  # trials that could run at once
    trials_unused: int = 0  # trials of the next round started before the run reached its successes


@dataclasses.dataclass(frozen=True)
class ExploreProgress:
    """Where a run stands after a commit. ``rate``: trials per second in this invocation."""

    trials_done: int  # episodes in the dataset
    budget: int
    successes: int
    successes_wanted: int
    trials_run: int  # in this invocation
    elapsed: float  # seconds since this invocation started

    @property
    def rate(self) -> float:
        return self.trials_run / self.elapsed if self.elapsed > 0 else 0.0

    @property
    def eta_seconds(self) -> float | None:
        """Seconds to the end: to the budget at this rate, or sooner to the wanted successes at this
        run's success rate; None before anything ran."""
        if self.trials_run == 0 or self.rate == 0:
            return None
        eta = (self.budget - self.trials_done) / self.rate
        if self.successes > 0:
            eta = min(eta, (self.successes_wanted - self.successes) * self.trials_done / self.successes / self.rate)
        return max(eta, 0.0)


POOL_FIELDS = ("scan_part_poses", "contact_points", "contact_part", "contact_scan")  # what pool_entry reads


def pool_entry(record: EpisodeRecord) -> PartTuple:
    """A stored success as a pool tuple (part frame), computed from the stored arrays so that a
    fresh run and a resumed run build the same pool. Each arm's contact points are in the world
    frame of the scan its group saw, so they go back to the part frame with that scan's part pose."""
    out: list = [None] * record.scan_part_poses.shape[1]
    for arm in range(record.contact_points.shape[0]):
        part = int(record.contact_part[arm])
        poses = record.scan_part_poses[int(record.contact_scan[arm])]  # [P, 7] xyz + quat wxyz
        R = rotmat(poses[part, 3:].astype(np.float64))  # MuJoCo's routines: the same bits on every CPU
        f1, f2 = (t_matmul(R, record.contact_points[arm, k].astype(np.float64) - poses[part, :3]) for k in (0, 1))
        out[part] = (f1, f2)
    return out


def dataset_config(cfg: ExploreConfig, asset: dict) -> DatasetConfig:
    manifest_sha = sha256_file(Path(asset["dir"]) / "manifest.json")
    return DatasetConfig(asset=cfg.asset, robot=cfg.robot, arms=cfg.arms, parts=len(asset["parts"]),
                         joints=len(asset["joints"]), scan_points=cfg.scan_points, order=cfg.order,
                         radius=cfg.radius, seed=cfg.seed,
                         extra={"successes": cfg.successes, "max_trials": cfg.budget(), "batch_size": cfg.batch_size,
                                "scan_width": cfg.scan_width, "scan_height": cfg.scan_height,
                                "asset_manifest_sha256": manifest_sha,
                                "episode": dataclasses.asdict(EpisodeConfig(order=cfg.order))})


def explore(cfg: ExploreConfig, on_round: Callable[[ExploreProgress], None] | None = None) -> ExploreResult:
    """Run Algorithm 1 until ``successes`` explored successes or ``max_trials`` trials.
    ``on_round(progress)`` is called after each commit (and once before the first round)."""
    if cfg.order not in ORDERS:
        raise VmaoError(f"unknown grasp order {cfg.order!r}; one of {', '.join(ORDERS)}")
    if cfg.successes < 1 or cfg.batch_size < 1 or cfg.workers < 1 or cfg.radius <= 0:
        raise VmaoError("successes, batch size and workers must be >= 1 and radius > 0")
    t_start = time.perf_counter()
    asset = load_asset(cfg.assets_dir, cfg.asset)
    if len(asset["parts"]) != cfg.arms:
        raise VmaoError(f"asset {cfg.asset!r} has {len(asset['parts'])} parts: use --arms {len(asset['parts'])}")
    dcfg = dataset_config(cfg, asset)
    ds: Dataset = create_dataset(cfg.dataset, dcfg, storage_options=cfg.storage_options, exist_ok=cfg.resume)
    pools = Pools(demo_pool(asset))
    done = [int(i) for i in ds.episode_ids()]
    if done != list(range(len(done))):
        raise VmaoError(f"{cfg.dataset}: stored episode ids are not 0..{len(done) - 1}; not an exploration run")
    for i in done:  # rebuild the pool exactly as the run had it
        rec = ds.read(i)
        if rec.success:
            pools.add(i, pool_entry(rec))
    pools.known = len(done)
    found = len(pools.ids)
    budget, write_seconds, ran = cfg.budget(), 0.0, 0
    causes: dict[str, int] = {}
    phases = dict.fromkeys(PHASES, 0.0)

    def report(next_id: int) -> None:
        if on_round:
            on_round(ExploreProgress(next_id, budget, found, cfg.successes, ran, time.perf_counter() - t_start))

    report(len(done))
    rounds = _Rounds(trial_backend(cfg.backend, cfg.trial(), cfg.workers, cfg.ray_address), pools, cfg.batch_size,
                     len(done), budget)
    try:
        k = len(done) // cfg.batch_size
        while found < cfg.successes and (ids := rounds.ids(k)):
            keep = []
            for out in rounds.run(k):  # in id order, up to the requested successes
                keep.append(out.record)
                for name, v in out.phases.items():
                    phases[name] += v
                found += out.record.success
                if found >= cfg.successes:
                    break
            t = time.perf_counter()
            ds.append(keep, provenance={"asset_manifest_sha256": dcfg.extra["asset_manifest_sha256"],
                                        "round_first_episode": ids[0], "workers": cfg.workers,
                                        "backend": cfg.backend})
            for rec in keep:
                causes[rec.cause] = causes.get(rec.cause, 0) + 1
            # Pool entries come from the stored arrays (read back), as a resumed run would see them:
            # the round's block of the three arrays they need, in one read each.
            block = ds.read_block(ids[0], ids[0] + len(keep), POOL_FIELDS)
            for j, rec in enumerate(keep):
                if rec.success:
                    pools.add(rec.episode_id, pool_entry(types.SimpleNamespace(**{f: block[f][j] for f in block})))
            pools.known = ids[0] + len(keep)
            write_seconds += time.perf_counter() - t
            ran += len(keep)
            report(pools.known)
            k += 1
        unused = rounds.cancel()
    finally:
        rounds.backend.close()
    phases["write"] = write_seconds
    return ExploreResult(cfg.dataset, ds.snapshot_id, len(ds), found, ran, time.perf_counter() - t_start,
                         write_seconds, causes, phases, rounds.backend.workers, unused)


def _grown(pool: list[PartTuple], key: bytes, i: int, entry: PartTuple) -> tuple[list[PartTuple], bytes]:
    """The pool with success ``i``'s entry appended, and its key: a hash chain over the entries' ids
    and bytes, so that two pools with the same key are the same pool, bit for bit."""
    h = hashlib.sha256(key)
    h.update(i.to_bytes(8, "little"))
    for f in (f for pair in entry for f in pair):
        h.update(np.ascontiguousarray(f, np.float64).tobytes())
    return [*pool, entry], h.digest()


class Pools:
    """Algorithm 1's tuple pool T as it grows: the seed demos, then each success in id order.
    ``before(cutoff)`` is the pool of the successes with ids below ``cutoff`` and its key (every
    trial below ``cutoff`` must be known: ``known`` is the number of trials recorded so far)."""

    def __init__(self, demos: list[PartTuple]):
        self.ids: list[int] = []
        self.versions: list[tuple[list[PartTuple], bytes]] = [(demos, b"")]  # after 0, 1, ... successes
        self.known = 0

    def add(self, i: int, entry: PartTuple) -> None:
        if self.ids and i <= self.ids[-1]:
            raise ValueError(f"pool entries must come in id order: {i} after {self.ids[-1]}")
        self.ids.append(i)
        self.versions.append(_grown(*self.versions[-1], i, entry))

    def before(self, cutoff: int) -> tuple[list[PartTuple], bytes]:
        if cutoff > self.known:
            raise ValueError(f"the pool before trial {cutoff} is not known yet ({self.known} trials recorded)")
        return self.versions[bisect.bisect_left(self.ids, cutoff)]


class _Rounds:
    """Rounds of trials on the backend, one round ahead: round k's trials are submitted with the pool
    before ``(k-1)*batch``, so that while the driver reads and commits round k, round k+1 (whose pool
    is known by then) keeps the workers busy."""

    def __init__(self, backend, pools: Pools, batch: int, start: int, budget: int):
        self.backend, self.pools, self.batch, self.start, self.budget = backend, pools, batch, start, budget
        self.handles: dict[int, list] = {}  # round -> its trials' handles, in id order

    def ids(self, k: int) -> list[int]:
        return list(range(max(k * self.batch, self.start), min((k + 1) * self.batch, self.budget)))

    def _submit(self, k: int) -> None:
        if k in self.handles:
            return
        pool, key = self.pools.before(max(0, (k - 1) * self.batch))
        self.handles[k] = [self.backend.submit(i, pool, key) for i in self.ids(k)]

    def run(self, k: int):
        """Round k's outputs in id order (a generator: stop reading when the run has its successes)."""
        self._submit(k)
        if self.backend.concurrent:  # in-process trials run on submit: only queue what is needed next
            self._submit(k + 1)
        for handle in self.handles.pop(k):
            yield self.backend.result(handle)

    def cancel(self) -> int:
        """Drop the rounds submitted ahead; returns how many trials they held."""
        unused = [h for hs in self.handles.values() for h in hs]
        self.backend.cancel(unused)
        self.handles.clear()
        return len(unused)
