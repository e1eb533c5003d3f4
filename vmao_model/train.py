"""Train the contact model (CVAE or Top-1) from a frozen dataset version.

``train(TrainConfig) -> TrainResult``. The run folder ``out`` receives

| file | content |
|---|---|
| ``ckpt_{step:06d}.pt`` | every ``checkpoint_every`` steps and at the end (see :mod:`vmao_model.checkpoint`) |
| ``last.pt`` | a copy of the newest checkpoint (no symlink), written after it |
| ``split.json`` | the seeded train / validation split by scene and every sample's (episode, arm, part) |
| ``metrics.json`` | per-step total / recon / KL losses, validation losses, rollouts (per rollout step: success rate, causes, seconds), timings |
| ``manifest.json`` | configs, dataset version, code version, sha256 of every file above |
| ``train.rrd`` | Rerun recording: loss curves, sampled contact maps and rollouts (:mod:`vmao_model.rerun_log`); a resume keeps the previous one as ``train.to{step:06d}.rrd`` |
| ``rollouts/step_{step:06d}/`` | with ``rollout_every > 0``: the closed-loop rollout of that step's checkpoint, an evaluation folder plus ``rollout.json`` (:mod:`vmao_model.rollout`) |
| ``geometry/`` | per-scan centroids and neighbourhoods, computed once (:mod:`vmao_model.geometry_cache`); elsewhere with ``geometry_cache``, none with ``cache_geometry=False`` |

Reproducibility: only a frozen version (``PATH@TAG`` or ``PATH@SNAPSHOT``) is read unless
``allow_unfrozen``; the run records its snapshot id and content hash. On CPU the same config
gives bitwise the same weights: the global RNG is seeded inside ``torch.random.fork_rng`` (the
caller's RNG state is restored afterwards), deterministic algorithms are switched on for the
run only, and batch order is a pure function of (seed, step). Validation (the CVAE decodes its
posterior mean) and the logged maps draw no random numbers, so they never perturb training. On
CUDA the deterministic-algorithms flag is left as the caller set it (it would need
``CUBLAS_WORKSPACE_CONFIG``): no bitwise claim there. ``precision="bfloat16"`` runs the forward
pass under ``torch.autocast`` (weights, loss and Adam stay float32): reproducible from its seed
too, but not the float32 run's numbers, hence part of the run's identity.

Speed: the scan-only work of a step (FPS, ball queries) is read from the run's geometry cache
(``geometry/``, :mod:`vmao_model.geometry_cache`), computed once per scan.

Rollouts (off unless ``rollout_every > 0``): every ``rollout_every`` steps and at the last step a
checkpoint is saved (whatever ``checkpoint_every`` says) and ``rollout_episodes`` closed-loop
episodes run with it on held-out scenes through the evaluation's code path; results go into
``metrics.json``, the manifest and the history of later checkpoints; each checkpoint names the
rollout it is scored with (``rollout``: folder and scene seeds); the episodes and the success curve
go into ``train.rrd`` (:mod:`vmao_model.rollout`). They draw no training random numbers: the weights
equal those of the same run without rollouts, bit for bit.

Resuming: a run folder that already holds a checkpoint is resumed from ``last.pt`` when its
config (``IDENTITY`` keys) and dataset snapshot match, whatever ``steps`` is; otherwise it is
refused. A resumed run ends bitwise equal to one never stopped. The rollout history travels in the
checkpoint like the losses; a rollout that the checkpoint resumed from was due but has no result for
(interrupted) is read from its ``rollout.json`` when that scored this very checkpoint, else run again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch

from vmao_data.dataset import Dataset, open_dataset
from vmao_data.manifest import code_version, dumps_canonical, sha256_file

from .checkpoint import (FORMAT, FORMAT_VERSION, LAST, Checkpoint, CheckpointError, atomic_write, build_model,
                         checkpoint_name, load_checkpoint, load_model, model_config_from_dict,
                         model_config_to_dict, sample_contacts, save_checkpoint, training_numerics)
from .cvae import ContactCVAE, Level, ModelConfig
from .data import Batch, ContactData, Samples, TrainError, batch_indices, split_scenes, successful_samples
from .geometry_cache import GeometryCache
from .memory import keep_large_allocations
from .rollout import plan_rollouts, read_rollout, run_rollout, step_folder
from .sampling import argmax_spread

__all__ = ["TrainConfig", "TrainResult", "TrainError", "CheckpointError", "train", "load_checkpoint",
           "load_model", "sample_contacts"]

MODEL_KINDS = ("cvae", "top1")
DEVICES = ("auto", "cpu", "cuda")
# Config keys a resumed run must share with the checkpoint (the rest -- steps, device, logging,
# checkpoint cadence -- do not change the weights).
IDENTITY = ("model", "model_config", "batch", "seed", "lr", "sigma", "val_fraction", "split_seed", "precision")
PRECISIONS = ("float32", "bfloat16")
RUN_FILES = ("split.json", "metrics.json", "manifest.json", "train.rrd", LAST, "geometry", "rollouts")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run. ``sigma`` (m) is the width of the Gaussian contact labels; ``rrd`` None
    means ``out/train.rrd``; ``log_scenes`` validation scenes get ``log_codes`` decoded maps each
    (the z-sweep: the prior mean, then fixed prior draws). Eight codes: on a two-mode scan (paper-small's
    pliers_b parallel checkpoint at 111829c, 8 validation scans) four codes put finger 1's argmax on one
    handle alone in 6 of the 8 scans, so the sweep and ``val/z_spread_m`` showed one mode where the
    model had two; eight codes reached both handles in all 8."""

    dataset: str
    out: Path
    model: str = "cvae"
    steps: int = 2000
    batch: int = 8
    seed: int = 0
    lr: float = 1e-3
    sigma: float = 0.02
    val_fraction: float = 0.2
    split_seed: int | None = None  # None: ``seed``
    val_every: int = 100
    checkpoint_every: int = 100
    allow_unfrozen: bool = False
    device: str = "auto"
    rerun: bool = True
    rrd: Path | None = None
    log_scenes: int = 2
    log_codes: int = 8
    model_config: ModelConfig = ModelConfig()
    cache_geometry: bool = True  # False: FPS and ball queries in every step (same results, slower)
    # "bfloat16": forward under torch.autocast (matmuls in bfloat16, float32 weights, loss and
    # optimizer) -- faster on CPUs with AMX / AVX512-BF16, not the float32 numbers; opt-in
    precision: str = "float32"
    geometry_cache: Path | None = None  # None: ``out/geometry``; runs on one snapshot and geometry may share one
    # closed-loop rollouts of the current checkpoint (vmao_model.rollout): every N steps and at the end; 0: none
    rollout_every: int = 0
    rollout_episodes: int = 2  # held-out scenes per rollout
    rollout_seed: int = 1000  # scene r has seed trial_seed(rollout_seed, r), as the evaluation's runs
    rollout_assets: Path = Path("out/assets")  # the built assets folder holding the dataset's asset
    rollout_perception: str = "estimated"  # as the evaluation's perception: estimated (default) | oracle

    def __post_init__(self):
        object.__setattr__(self, "out", Path(self.out))
        if self.rrd is not None:
            object.__setattr__(self, "rrd", Path(self.rrd))
        if self.geometry_cache is not None:
            object.__setattr__(self, "geometry_cache", Path(self.geometry_cache))
        object.__setattr__(self, "rollout_assets", Path(self.rollout_assets))
        if isinstance(self.model_config, dict):
            object.__setattr__(self, "model_config", model_config_from_dict(self.model_config))
        if self.model not in MODEL_KINDS:
            raise TrainError(f"unknown model {self.model!r} (one of {', '.join(MODEL_KINDS)})")
        if self.device not in DEVICES:
            raise TrainError(f"unknown device {self.device!r} (one of {', '.join(DEVICES)})")
        if self.precision not in PRECISIONS:
            raise TrainError(f"unknown precision {self.precision!r} (one of {', '.join(PRECISIONS)})")
        for name in ("steps", "batch", "val_every", "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise TrainError(f"{name} must be >= 1, got {getattr(self, name)}")
        if int(self.rollout_every) < 0:
            raise TrainError(f"rollout_every must be >= 0 (0: no rollouts), got {self.rollout_every}")
        if self.rollout_perception not in ("estimated", "oracle"):
            raise TrainError(f"unknown rollout_perception {self.rollout_perception!r} (one of estimated, oracle)")
        if int(self.rollout_episodes) < 1:
            raise TrainError(f"rollout_episodes must be >= 1, got {self.rollout_episodes}")
        for name in ("log_scenes", "log_codes"):
            if int(getattr(self, name)) < 0:
                raise TrainError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.lr > 0:
            raise TrainError(f"lr must be > 0, got {self.lr}")
        if not self.sigma > 0:
            raise TrainError(f"sigma must be > 0 (metres), got {self.sigma}")
        if not 0 <= self.val_fraction < 1:
            raise TrainError(f"val_fraction must be in [0, 1), got {self.val_fraction}")

    @property
    def rrd_path(self) -> Path | None:
        return (self.rrd or self.out / "train.rrd") if self.rerun else None

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d.update(out=str(self.out), rrd=None if self.rrd is None else str(self.rrd),
                 geometry_cache=None if self.geometry_cache is None else str(self.geometry_cache),
                 rollout_assets=str(self.rollout_assets),
                 model_config=model_config_to_dict(self.model_config))
        return d


@dataclasses.dataclass
class TrainResult:
    """What a run produced. Timings cover the steps trained by this call (not a resumed-from part)."""

    out: Path
    checkpoint: Path
    last: Path
    step: int
    resumed_from: int
    dataset: dict  # location, ref, tag, snapshot_id, content_hash, episodes
    final: dict  # total, recon, kl of the last step
    val: dict | None  # the last validation: step, total, recon, kl, samples
    samples: dict  # train / val sample and scene counts
    metrics: Path
    split: Path
    manifest: Path
    rrd: Path | None
    device: str
    steps_run: int
    samples_per_s: float | None
    data_fraction: float | None
    seconds: float
    rollouts: list = dataclasses.field(default_factory=list)  # every rollout entry of the run (metrics.json's)
    rollout_seconds: float = 0.0  # spent on rollouts by this call

    def to_dict(self) -> dict:
        return {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(self).items()}


# ---------------------------------------------------------------- helpers


def _open(cfg: TrainConfig) -> Dataset:
    """The dataset version to train on; the moving head of ``main`` only with ``allow_unfrozen``."""
    ds = open_dataset(cfg.dataset)
    if ds.writable and not cfg.allow_unfrozen:
        tags = ", ".join(ds.tags()) or "none"
        raise TrainError(f"dataset {cfg.dataset} is not a frozen version (it is the head of branch "
                         f"{ds.ref!r}, snapshot {ds.snapshot_id}): train from PATH@TAG (tags: {tags}), "
                         f"or pass --allow-unfrozen (allow_unfrozen=True) to train on it anyway")
    return ds


def _device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise TrainError("device 'cuda' asked for, but torch sees no CUDA device")
    return torch.device("cuda" if name == "cuda" or (name == "auto" and torch.cuda.is_available()) else "cpu")


def _identity(d: dict) -> dict:
    """The IDENTITY keys of a config dict; keys a run from before they existed lacks take their default."""
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    return {k: d.get(k, defaults.get(k)) for k in IDENTITY}


def _run_id(cfg: TrainConfig, snapshot_id: str) -> str:
    """Stable id of a run (config identity + snapshot): the Rerun recording id of every segment."""
    blob = json.dumps({**_identity(cfg.to_dict()), "snapshot_id": snapshot_id}, sort_keys=True)
    return "train-" + hashlib.sha256(blob.encode()).hexdigest()[:16]


def _existing(cfg: TrainConfig, ds: Dataset) -> Checkpoint | None:
    """The checkpoint to resume from, None for a fresh run; raises when ``out`` holds another run."""
    out = cfg.out
    if not out.exists():
        return None
    if not out.is_dir():
        raise TrainError(f"--out {out} is a file, not a run folder")
    if not (out / LAST).exists():
        stray = sorted(p.name for p in out.glob("ckpt_*.pt"))
        if stray:
            raise TrainError(f"{out} holds {len(stray)} checkpoint(s) ({stray[-1]}, ...) but no {LAST}: an "
                             f"incomplete run folder; remove it or choose another --out")
        others = sorted(p.name for p in out.iterdir() if p.name not in RUN_FILES
                        and not p.name.endswith((".tmp", ".rrd")))
        if others:
            raise TrainError(f"{out} holds something else ({others[0]}, ...): not a training run folder")
        return None
    ckpt = load_checkpoint(out / LAST)
    mine = _identity(cfg.to_dict())
    theirs = _identity({**ckpt.train_config, "model_config": model_config_to_dict(ckpt.model_config)})
    diff = [f"{k}: {theirs[k]!r} (run) != {mine[k]!r} (now)" for k in IDENTITY if mine[k] != theirs[k]]
    if diff:
        raise TrainError(f"{out} holds a run with a different config, refusing to resume it: "
                         f"{'; '.join(diff)} (choose another --out)")
    if ckpt.snapshot_id != ds.snapshot_id:
        d = ckpt.dataset
        raise CheckpointError(
            f"{out} was trained on snapshot {ckpt.snapshot_id} ({d['location']}@{d['tag'] or d['ref']}); "
            f"{cfg.dataset} is snapshot {ds.snapshot_id}: a checkpoint made from one snapshot does not pair "
            f"with another (choose another --out)")
    if ckpt.step > cfg.steps:
        raise TrainError(f"{out} is already at step {ckpt.step}, beyond steps={cfg.steps}")
    return ckpt


def _write_json(path: Path, obj) -> None:
    atomic_write(path, dumps_canonical(obj).encode())


def _losses(terms) -> dict:
    return {"total": terms.total.item(), "recon": terms.recon.item(), "kl": terms.kl.item()}


@torch.no_grad()
def _validate(model, data: ContactData, batch: int, device: torch.device) -> dict:
    """Mean losses over all validation samples in eval mode (the CVAE decodes its posterior mean)."""
    model.eval()
    sums, n = {"total": 0.0, "recon": 0.0, "kl": 0.0}, len(data)
    for start in range(0, n, batch):
        idx = np.arange(start, min(n, start + batch))
        b = data.batch(idx).to(device)
        for k, v in _losses(model.loss(model(b.xyz, b.rgb, b.labels, geometry=b.geometry), b.labels)).items():
            sums[k] += v * len(idx)
    model.train()
    return {k: v / n for k, v in sums.items()}


@torch.no_grad()
def _maps(model, b: Batch, codes: torch.Tensor | None) -> dict[str, np.ndarray]:
    """Probability maps ``[N, 2]`` of one scene (batch of 1): per fixed code, and the posterior's."""
    model.eval()
    try:
        geometry = b.geometry or model.geometry(b.xyz)
        if not isinstance(model, ContactCVAE):
            return {"top1": torch.sigmoid(model(b.xyz, b.rgb, geometry=geometry).logits[0]).cpu().numpy()}
        out = {"posterior": torch.sigmoid(model(b.xyz, b.rgb, b.labels, geometry=geometry).logits[0]).cpu().numpy()}
        if codes is None:
            return out
        levels = model.encode(b.xyz, b.rgb, geometry)
        k = codes.shape[0]
        expanded = [Level(l.xyz.expand(k, -1, -1), l.features.expand(k, -1, -1)) for l in levels]
        probs = torch.sigmoid(model.decoder(expanded, codes.to(b.xyz.device), geometry.expand(k).up)).cpu().numpy()
        out.update({f"z{j}": probs[j] for j in range(k)})
        return out
    finally:
        model.train()


def _log_samples(val: Samples, n: int) -> np.ndarray:
    """Indices of the first sample of each of the first ``n`` validation scenes."""
    _, first = np.unique(val.episode_id, return_index=True)
    return np.sort(first)[:n]


def _payload(cfg: TrainConfig, model, opt, step: int, dataset_info: dict, split, history: dict, code: dict,
             device: torch.device, rollout: dict | None = None) -> dict:
    """Everything a checkpoint holds (see :mod:`vmao_model.checkpoint`); ``rollout``: the rollout
    this checkpoint is scored with (folder, scene seeds), when its step has one."""
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION, "model": cfg.model,
        "model_config": model_config_to_dict(cfg.model_config), "train_config": cfg.to_dict(),
        "dataset": dataset_info, "code": code, "seed": cfg.seed, "step": step, "split": split.to_dict(),
        "history": history, "device": str(device), "rollout": rollout,
        "libraries": {"torch": str(torch.__version__), "numpy": np.__version__},
        "numerics": training_numerics(device),
        "model_state": model.state_dict(), "optimizer_state": opt.state_dict(),
        "rng": {"torch": torch.get_rng_state(),
                "cuda": torch.cuda.get_rng_state(device) if device.type == "cuda" else None},
    }


def _open_recording(cfg: TrainConfig, run_id: str, history: dict, model, val_data: ContactData):
    """The run's Rerun recording, the fixed validation scenes (batches of one) and, for the CVAE,
    the fixed latent codes ``[log_codes, D]``.

    A resumed run keeps the previous recording as ``train.to{step:06d}.rrd`` (same recording id,
    so the viewer merges the files when opened together) and re-logs the loss history into the new
    one, which is thus complete for the curves; maps and rollout episodes from before the resume stay
    in the old file.
    """
    from .rerun_log import TrainRecording

    path = cfg.rrd_path
    if history["step"] and path.exists():
        path.replace(path.with_name(f"{path.stem}.to{history['step'][-1]:06d}{path.suffix}"))
    recording = TrainRecording(path, run_id)
    for i, s in enumerate(history["step"]):
        recording.scalars(s, {f"loss/{k}": history[k][i] for k in ("total", "recon", "kl")})
    for v in history["val"]:
        recording.scalars(v["step"], {f"loss/val/{k}": v[k] for k in ("total", "recon", "kl")})
    for e in history["rollouts"]:  # the curves; the episodes stay in the earlier segment's file
        recording.rollout_scalars(e["step"], e)
    idx = _log_samples(val_data.samples, cfg.log_scenes)
    batches = [val_data.batch([i]) for i in idx]
    cvae, codes, latent = isinstance(model, ContactCVAE), None, cfg.model_config.latent_dim
    if cvae and cfg.log_codes:  # z0 = the prior mean, then fixed prior draws
        g = torch.Generator().manual_seed(cfg.seed)
        codes = torch.cat([torch.zeros(1, latent), torch.randn(cfg.log_codes - 1, latent, generator=g)])
    if batches:
        names = [*(f"z{j}" for j in range(0 if codes is None else len(codes))), "posterior"] if cvae else ["top1"]
        recording.scenes([b.xyz[0].numpy() for b in batches],
                         [np.round(b.rgb[0].numpy() * 255).astype(np.uint8) for b in batches],
                         [b.labels[0].numpy() for b in batches], [val_data.samples.fingers[i] for i in idx], names)
    return recording, batches, codes


# ---------------------------------------------------------------- the loop


@contextlib.contextmanager
def deterministic_algorithms() -> Iterator[None]:
    """PyTorch's deterministic algorithms on for the block, the caller's settings restored after.

    Without ``fill_uninitialized_memory``: that debugging aid (on by default with the flag) writes
    NaN into every fresh tensor, a pass over each BatchNorm and matmul output (31 ms of a 200 ms
    CVAE step at B2/N2048 on 2 cores), and changes no result of kernels that write what they
    allocate -- which the bitwise-reproducibility tests check."""
    import torch.utils.deterministic as deterministic

    was = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
           deterministic.fill_uninitialized_memory)
    torch.use_deterministic_algorithms(True)
    deterministic.fill_uninitialized_memory = False
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(was[0], warn_only=was[1])
        deterministic.fill_uninitialized_memory = was[2]


def train(cfg: TrainConfig, on_step: Callable[[int, int, dict], None] | None = None) -> TrainResult:
    """Train (or resume) the run ``cfg.out``; ``on_step(step, steps, losses)`` after each step."""
    t_start = time.perf_counter()
    keep_large_allocations()  # no page faults on every activation (see vmao_model.memory)
    ds = _open(cfg)
    mc = cfg.model_config
    if ds.config.scan_points < mc.npoints[0]:
        raise TrainError(f"dataset scans have {ds.config.scan_points} points, fewer than the model's "
                         f"npoints[0]={mc.npoints[0]}: use a smaller model config")
    samples = successful_samples(ds)
    split = split_scenes(samples.episode_id, cfg.val_fraction, cfg.seed if cfg.split_seed is None else cfg.split_seed)
    train_mask, val_mask = split.masks(samples)
    device = _device(cfg.device)
    resume = _existing(cfg, ds)
    plan = plan_rollouts(cfg, ds) if cfg.rollout_every else None  # refuse bad rollout input before writing
    cfg.out.mkdir(parents=True, exist_ok=True)
    cache = (GeometryCache(cfg.geometry_cache or cfg.out / "geometry", ds.snapshot_id, ds.config.scan_points, mc)
             if cfg.cache_geometry else None)
    train_data = ContactData(ds, samples.take(np.flatnonzero(train_mask)), cfg.sigma, cache)
    val_data = ContactData(ds, samples.take(np.flatnonzero(val_mask)), cfg.sigma, cache)
    paths = {"split": cfg.out / "split.json", "metrics": cfg.out / "metrics.json",
             "manifest": cfg.out / "manifest.json"}
    split_doc = {**split.to_dict(), "samples": [dict(r, split="val" if v else "train")
                                                for r, v in zip(samples.rows(), val_mask)]}
    if resume is not None and resume.payload["split"] != split.to_dict():
        raise TrainError(f"{cfg.out}: the recomputed split differs from the recorded one (was the split code changed?)")

    counts = {"train_samples": len(train_data), "val_samples": len(val_data),
              "train_scenes": len(split.train_episodes), "val_scenes": len(split.val_episodes)}
    cuda_devices = [device.index or 0] if device.type == "cuda" else []
    recording = None
    # CUDA would need CUBLAS_WORKSPACE_CONFIG; bitwise claims are CPU-only
    determinism = deterministic_algorithms() if device.type == "cpu" else contextlib.nullcontext()
    with torch.random.fork_rng(devices=cuda_devices), determinism:
        try:
            torch.manual_seed(cfg.seed)
            model = build_model(cfg.model, mc).to(device).train()
            opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
            if resume is None:
                start = 0
                history = {"step": [], "total": [], "recon": [], "kl": [], "val": [], "rollouts": []}
                location = ds.location if "://" in ds.location else str(Path(ds.location).resolve())
                dataset_info = {"location": location, "ref": ds.ref, "tag": ds.tag_name,
                                "snapshot_id": ds.snapshot_id, "content_hash": ds.content_hash(),
                                "episodes": len(ds), "config": ds.config.to_dict()}
                _write_json(paths["split"], split_doc)
            else:
                start, history, dataset_info = resume.step, resume.payload["history"], resume.dataset
                history.setdefault("rollouts", [])  # a run from before rollouts existed
                model.load_state_dict(resume.payload["model_state"])
                opt.load_state_dict(resume.payload["optimizer_state"])
                torch.set_rng_state(resume.payload["rng"]["torch"])
                if cuda_devices and resume.payload["rng"].get("cuda") is not None:
                    torch.cuda.set_rng_state(resume.payload["rng"]["cuda"], device)
            run_id, code = _run_id(cfg, ds.snapshot_id), code_version()

            recording, log_batches, codes = (_open_recording(cfg, run_id, history, model, val_data)
                                             if cfg.rrd_path is not None and start < cfg.steps  # finished: keep it
                                             else (None, [], None))

            timing = {"data_s": 0.0, "step_s": 0.0, "val_s": 0.0, "log_s": 0.0, "checkpoint_s": 0.0,
                      "rollout_s": 0.0, "loop_s": 0.0}
            last_ckpt = cfg.out / checkpoint_name(start) if resume is not None else None
            t_loop = time.perf_counter()

            def rollout(step: int, ckpt: Path) -> None:
                t = time.perf_counter()
                history["rollouts"].append(run_rollout(plan, ckpt, cfg.out, step, recording, cuda_devices))
                timing["rollout_s"] += time.perf_counter() - t

            if plan is not None and start and _rollout_due(cfg, start) and start not in _rollout_steps(history):
                # the checkpoint was saved before its own rollout: read that back (metrics.json holds it
                # too), or run it again when the process was stopped before it ended
                stored = read_rollout(cfg.out, start, last_ckpt)
                if stored is None:
                    rollout(start, last_ckpt)
                    timing["loop_s"] = time.perf_counter() - t_loop
                    _write_json(paths["metrics"], _metrics(history, timing, 0, cfg.batch, cache))
                    _write_manifest(cfg, paths, dataset_info, start, code, device, run_id, cache, plan, history)
                else:
                    history["rollouts"].append(stored)
                    if recording is not None:
                        recording.rollout_scalars(start, stored)
            if on_step is not None:
                on_step(start, cfg.steps, {})
            for step in range(start, cfg.steps):
                t0 = time.perf_counter()
                b = train_data.batch(batch_indices(len(train_data), cfg.batch, step, cfg.seed)).to(device)
                t1 = time.perf_counter()
                with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bfloat16"):
                    out = model(b.xyz, b.rgb, b.labels, geometry=b.geometry)
                terms = model.loss(out, b.labels)
                opt.zero_grad(set_to_none=True)
                terms.total.backward()
                opt.step()
                losses = _losses(terms)
                t2 = time.perf_counter()
                timing["data_s"] += t1 - t0
                timing["step_s"] += t2 - t1
                done = step + 1
                if not all(map(math.isfinite, losses.values())):
                    raise TrainError(f"loss became non-finite at step {done} ({losses}); lower lr (now {cfg.lr})")
                history["step"].append(done)
                for k, v in losses.items():
                    history[k].append(v)
                if recording is not None:
                    recording.scalars(done, {f"loss/{k}": v for k, v in losses.items()})
                if len(val_data) and (done % cfg.val_every == 0 or done == cfg.steps):
                    t3 = time.perf_counter()
                    v = _validate(model, val_data, cfg.batch, device)
                    history["val"].append({"step": done, **v, "samples": len(val_data)})
                    t4 = time.perf_counter()
                    timing["val_s"] += t4 - t3
                    if recording is not None:
                        recording.scalars(done, {f"loss/val/{k}": x for k, x in v.items()})
                        spreads = []
                        for i, lb in enumerate(log_batches):
                            maps = _maps(model, lb.to(device), codes)
                            for name, probs in maps.items():
                                recording.maps(done, i, name, probs)
                            if codes is not None and len(codes) > 1:
                                z = torch.as_tensor(np.stack([maps[f"z{j}"] for j in range(len(codes))]))
                                spreads.append(argmax_spread(z, lb.xyz[0].cpu()))
                        if spreads:  # 0: every fixed code decodes to the same contacts (recording only:
                            # the history, and so the checkpoint, must not depend on whether one is made)
                            recording.scalars(done, {"val/z_spread_m": float(np.mean(spreads))})
                    timing["log_s"] += time.perf_counter() - t4
                due = plan is not None and _rollout_due(cfg, done)
                if done % cfg.checkpoint_every == 0 or done == cfg.steps or due:
                    t5 = time.perf_counter()
                    scored = ({"folder": str(step_folder(cfg.out, done).relative_to(cfg.out)),
                               "scene_seeds": list(plan.scene_seeds), "episodes": plan.episodes} if due else None)
                    payload = _payload(cfg, model, opt, done, dataset_info, split, history, code, device, scored)
                    last_ckpt = save_checkpoint(cfg.out, payload)
                    timing["checkpoint_s"] += time.perf_counter() - t5
                    if due:
                        rollout(done, last_ckpt)
                    t6 = time.perf_counter()
                    timing["loop_s"] = t6 - t_loop
                    _write_json(paths["metrics"], _metrics(history, timing, step + 1 - start, cfg.batch, cache))
                    _write_manifest(cfg, paths, dataset_info, done, code, device, run_id, cache, plan, history)
                    timing["checkpoint_s"] += time.perf_counter() - t6
                if on_step is not None:
                    on_step(done, cfg.steps, losses)
        finally:
            if recording is not None:
                recording.close()

    steps_run = cfg.steps - start
    busy = timing["data_s"] + timing["step_s"]
    return TrainResult(
        out=cfg.out, checkpoint=last_ckpt, last=cfg.out / LAST, step=cfg.steps, resumed_from=start,
        dataset={k: dataset_info[k] for k in ("location", "ref", "tag", "snapshot_id", "content_hash", "episodes")},
        final={k: history[k][-1] for k in ("total", "recon", "kl")} if history["step"] else {},
        val=history["val"][-1] if history["val"] else None, samples=counts, metrics=paths["metrics"],
        split=paths["split"], manifest=paths["manifest"], rrd=cfg.rrd_path, device=str(device), steps_run=steps_run,
        samples_per_s=steps_run * cfg.batch / busy if busy > 0 else None,
        data_fraction=timing["data_s"] / busy if busy > 0 else None, seconds=time.perf_counter() - t_start,
        rollouts=list(history["rollouts"]), rollout_seconds=timing["rollout_s"])


def _rollout_due(cfg: TrainConfig, step: int) -> bool:
    return cfg.rollout_every > 0 and (step % cfg.rollout_every == 0 or step == cfg.steps)


def _rollout_steps(history: dict) -> set[int]:
    return {e["step"] for e in history["rollouts"]}


def _metrics(history: dict, timing: dict, steps_run: int, batch: int, cache: GeometryCache | None) -> dict:
    busy = timing["data_s"] + timing["step_s"]
    return {"steps": history["step"], "loss": {k: history[k] for k in ("total", "recon", "kl")},
            "val": history["val"], "rollouts": history["rollouts"],
            "timing": {**{k: round(v, 4) for k, v in timing.items()}, "steps_run": steps_run,
                       "rollout_share": timing["rollout_s"] / timing["loop_s"] if timing["loop_s"] > 0 else None,
                       "geometry_computed": None if cache is None else cache.computed,
                       "samples_per_s": steps_run * batch / busy if busy > 0 else None,
                       "data_fraction": timing["data_s"] / busy if busy > 0 else None,
                       "note": "timings cover the steps run by the latest process only"}}


def _write_manifest(cfg: TrainConfig, paths: dict, dataset_info: dict, step: int, code: dict,
                    device: torch.device, run_id: str, cache: GeometryCache | None, plan=None,
                    history: dict | None = None) -> None:
    files = {p.name: sha256_file(p) for p in sorted(cfg.out.glob("ckpt_*.pt"))}
    for key in ("split", "metrics"):
        files[paths[key].name] = sha256_file(paths[key])
    rollouts = None
    if plan is not None:
        entries = (history or {}).get("rollouts", [])
        for e in entries:
            f = cfg.out / e["folder"] / "rollout.json"
            if f.is_file():
                files[f"{e['folder']}/rollout.json"] = sha256_file(f)
        rollouts = {"plan": plan.to_dict(), "steps": [{k: e[k] for k in ("step", "checkpoint", "folder", "episodes",
                                                                         "successes", "success_rate", "causes")}
                                                      for e in entries]}
    _write_json(paths["manifest"], {
        "format": "vmao.train-run", "run_id": run_id, "step": step, "last": checkpoint_name(step),
        "train_config": cfg.to_dict(), "model_config": model_config_to_dict(cfg.model_config),
        "dataset": dataset_info, "code": code, "device": str(device),
        "libraries": {"torch": str(torch.__version__), "numpy": np.__version__},
        "numerics": training_numerics(device),
        "rrd": None if cfg.rrd_path is None else str(cfg.rrd_path), "files": files,
        "geometry_cache": None if cache is None else {"path": str(cache.root), "key": cache.key},
        "rollouts": rollouts})
