"""Closed-loop rollouts of the checkpoint being trained, logged with the training run.

With ``TrainConfig.rollout_every = N > 0`` (``vmao-data train --rollout-every N``), every N steps
and at the last step :func:`vmao_model.train.train` saves that step's checkpoint and then runs
``rollout_episodes`` closed-loop episodes with it through the evaluation stage itself
(:func:`vmao_data.evaluate.evaluate`: scan, pose estimate, contacts sampled from the model, plan,
execute, resample only while nothing has moved). Each rollout step's folder
``OUT/rollouts/step_{step:06d}/`` is thus an evaluation folder (``table.md``, ``cells/``,
``episodes/CELL/run_XXXX.json``; ``vmao-data view --evaluation OUT/rollouts/step_000100 --run 0``
opens an episode) plus ``rollout.json``, the entry that also goes into ``metrics.json``.

What a rollout runs on (:func:`plan_rollouts`):

- asset, robot, arms, grasp order, scan points and scan size: the dataset's provenance (its
  config, as the exploration recorded it); the built assets folder: ``rollout_assets`` (default
  ``out/assets``, the pipeline passes its build-assets folder), checked to hold the asset and, when
  the dataset recorded it, the same asset manifest (sha256) it was explored on;
- held-out scenes: the evaluation's seeds, ``trial_seed(rollout_seed, r)`` for ``r < episodes``
  (``rollout_seed`` defaults to the evaluation's base seed, 1000, so the last rollout is the first
  runs of a default evaluation); a seed that equals any stored episode's scene seed (training or
  validation, success or not) is refused;
- the perception: ``rollout_perception`` (``estimated`` by default, as the evaluation: ICP on the
  scans for sampling and for the controller; ``oracle`` for scans too sparse for ICP); the
  evaluation's defaults for the rest (``attempts``, no depth noise).

Training is not perturbed: the rollout runs inside ``torch.random.fork_rng`` with numpy's and
Python's global RNG states restored and torch's thread count put back (the evaluation sets it to 1),
so weights are bitwise those of the same run without rollouts.

Rerun (the run's ``train.rrd``, see :mod:`vmao_model.rerun_log`): ``rollout/success_rate`` and
``rollout/causes/CAUSE`` (episodes per cause) on the ``step`` timeline beside the losses; per
scene ``rollouts/scene{r}/...`` on the ``step`` timeline (scrub it: the executed grasp, the model's
map and the outcome at each rollout step); and each episode in full under
``rollouts/step_{step:06d}/run{r}/`` (the entities of :mod:`vmao_data.view.episode`, replayed on the
``sim_time`` timeline, no video).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import random
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from vmao_data.manifest import sha256_file

from .data import TrainError

FOLDER = "rollouts"
ENTRY = "rollout.json"


@dataclasses.dataclass(frozen=True)
class RolloutPlan:
    """What every rollout of one run executes (resolved once, before training starts)."""

    asset: str
    assets_dir: str
    robot: str
    arms: int
    order: str
    seed: int  # evaluation base seed: scene r has seed trial_seed(seed, r)
    episodes: int
    scene_seeds: tuple[int, ...]
    perception: str  # estimated | oracle
    scan_points: int
    scan_width: int
    scan_height: int

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "scene_seeds": list(self.scene_seeds)}


def step_folder(out: Path, step: int) -> Path:
    return Path(out) / FOLDER / f"step_{step:06d}"


def plan_rollouts(cfg, ds) -> RolloutPlan:
    """The rollout plan of training config ``cfg`` on dataset ``ds`` (see the module docstring)."""
    from vmao_data.assets import list_assets
    from vmao_data.evaluate import EvaluateConfig
    from vmao_data.trial import trial_seed

    c = ds.config
    assets = Path(cfg.rollout_assets)
    if not (assets / c.asset / "asset.json").is_file():
        built = ", ".join(list_assets(assets)) or "none"
        raise TrainError(f"rollouts need the built asset {c.asset!r} (the one the dataset was explored on) in "
                         f"--rollout-assets {assets}, which does not hold it (built there: {built}); run "
                         f"`vmao-data build-assets` or pass the assets folder")
    want = c.extra.get("asset_manifest_sha256")
    if want and sha256_file(assets / c.asset / "manifest.json") != want:
        raise TrainError(f"asset {c.asset!r} in {assets} is not the build the dataset was explored on (its "
                         f"manifest.json differs from the sha256 {want[:12]} the dataset recorded)")
    defaults = EvaluateConfig(checkpoint=Path("."), asset=c.asset, out=Path("."))
    seeds = tuple(trial_seed(cfg.rollout_seed, r) for r in range(cfg.rollout_episodes))
    block = ds.read_block(0, len(ds), ("episode_id", "seed")) if len(ds) else {"seed": [], "episode_id": []}
    stored = dict(zip(map(int, block["seed"]), map(int, block["episode_id"])))
    clash = [s for s in seeds if s in stored]
    if clash:
        raise TrainError(f"rollout scene seed {clash[0]} (rollout_seed {cfg.rollout_seed}) is the scene of dataset "
                         f"episode {stored[clash[0]]}: rollouts must run on held-out scenes; choose another "
                         f"--rollout-seed")
    return RolloutPlan(asset=c.asset, assets_dir=str(assets), robot=c.robot, arms=int(c.arms), order=c.order,
                       seed=int(cfg.rollout_seed), episodes=int(cfg.rollout_episodes), scene_seeds=seeds,
                       perception=cfg.rollout_perception,
                       scan_points=int(c.scan_points),
                       scan_width=int(c.extra.get("scan_width", defaults.scan_width)),
                       scan_height=int(c.extra.get("scan_height", defaults.scan_height)))


@contextlib.contextmanager
def _untouched(devices: list[int]):
    """Restore every global RNG (torch CPU / CUDA, numpy, Python) and torch's thread count."""
    threads, np_state, py_state = torch.get_num_threads(), np.random.get_state(), random.getstate()
    with torch.random.fork_rng(devices=devices):
        try:
            yield
        finally:
            torch.set_num_threads(threads)
            np.random.set_state(np_state)
            random.setstate(py_state)


def run_rollout(plan: RolloutPlan, checkpoint: Path, out: Path, step: int, recording=None,
                devices: list[int] | None = None) -> dict:
    """Run the rollout of ``checkpoint`` (step ``step``) into ``OUT/rollouts/step_XXXXXX/``, log it
    into ``recording`` (a :class:`~vmao_model.rerun_log.TrainRecording` or None) and return its entry."""
    # vmao_data.evaluate / view pull in MuJoCo and robosuite: imported here, only when rollouts run
    from vmao_data.errors import VmaoError
    from vmao_data.evaluate import EvaluateConfig, evaluate

    folder = step_folder(out, step)
    if folder.exists():  # left by an interrupted process: this rollout is run again
        shutil.rmtree(folder)
    t0 = time.perf_counter()
    try:
        with _untouched(devices or []):
            r = evaluate(EvaluateConfig(checkpoint=Path(checkpoint), asset=plan.asset, out=folder,
                                        assets_dir=Path(plan.assets_dir), robot=plan.robot, arms=plan.arms,
                                        order=plan.order, runs=plan.episodes, seed=plan.seed, workers=1,
                                        perception=plan.perception, scan_points=plan.scan_points,
                                        scan_width=plan.scan_width, scan_height=plan.scan_height))
    except VmaoError as e:
        raise TrainError(f"rollout at step {step} ({folder}): {e}") from e
    t1 = time.perf_counter()
    runs = []
    for p in sorted((folder / "episodes" / r.cell).glob("run_*.json")):
        d = json.loads(p.read_text())
        runs.append({"run": d["run"], "seed": d["seed"], "success": d["outcome"]["success"],
                     "cause": d["outcome"]["cause"], "attempts": d["attempts"]})
    entry = {"step": int(step), "checkpoint": Path(checkpoint).name, "checkpoint_sha256": sha256_file(checkpoint),
             "folder": str(folder.relative_to(out)), "episodes": r.runs, "successes": r.successes,
             "success_rate": r.rate, "causes": dict(sorted(r.causes.items())), "runs": runs,
             "logged": recording is not None}
    if recording is not None:
        with _untouched(devices or []):
            log_rollout(recording, plan, folder, entry)
    entry["seconds"] = {"episodes": round(t1 - t0, 3), "log": round(time.perf_counter() - t1, 3),
                        "total": round(time.perf_counter() - t0, 3)}
    (folder / ENTRY).write_text(json.dumps(entry, indent=2, sort_keys=True))
    return entry


def read_rollout(out: Path, step: int, checkpoint: Path) -> dict | None:
    """The stored entry of the rollout at ``step`` when it scored ``checkpoint`` as it is now, else None."""
    path = step_folder(out, step) / ENTRY
    try:
        entry = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    ok = Path(checkpoint).is_file() and entry.get("checkpoint_sha256") == sha256_file(checkpoint)
    return entry if ok else None


def log_rollout(recording, plan: RolloutPlan, folder: Path, entry: dict) -> None:
    """The rollout's curves, per-scene grasps on the step timeline, and each episode replayed in full."""
    from vmao_data.view import ViewConfig
    from vmao_data.view.episode import view_episode
    from vmao_data.view.sources import from_evaluation

    step = entry["step"]
    recording.rollout_scalars(step, entry)
    for run in entry["runs"]:
        r = run["run"]
        vcfg = ViewConfig(evaluation=folder, run=r, assets_dir=Path(plan.assets_dir), video_fps=0.0, cameras=False,
                          samples=0, hz=5.0)
        ep = from_evaluation(vcfg)
        try:
            res = view_episode(vcfg, ep, into=recording.rec, prefix=f"{FOLDER}/step_{step:06d}/run{r}/")
        finally:
            recording.rec.reset_time()  # no sim_time left on the stream for the losses that follow
        recording.rollout_scene(step, r, ep.scan_xyz, ep.scan_rgb, ep.probability,
                                np.asarray(res.contacts_world, np.float64), run)
