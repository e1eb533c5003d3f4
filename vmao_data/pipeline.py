"""Staged pipeline files: ``vmao-data run pipelines/NAME.toml``.

A pipeline is a list of stages (``[[stage]]`` tables, each with a ``kind``) run in order inside a
work folder. Each stage's *input hash* is the sha256 of its own settings and the output hashes of
the stages before it; a stage whose input hash matches the one recorded after its last successful
run, and whose outputs are still there, is skipped. State lives in ``WORKDIR/pipeline-state.json``.

Stage kinds and their settings (paths are relative to the work folder unless absolute):

- ``build-assets``: ``out`` (default "assets"), ``catalog`` (names) or ``partnet_root`` + ``ids``
- ``explore``: ``dataset``, ``asset``, ``robot``, ``arms``, ``order``, ``successes``, ``max_trials``,
  ``radius``, ``seed``, ``workers``, ``backend``, ``batch_size``, ``scan_points``, ``scan_width``,
  ``scan_height`` (assets from the last build-assets stage)
- ``tag``: ``dataset``, ``tag``; optional ``publish`` = a folder (relative to the pipeline file's
  repository root, e.g. ``datasets/NAME``) where the version is recorded in ``versions.json``
- ``train``: ``model`` (cvae | top1), ``steps``, ``batch``, ``seed``, ``lr``, ``out``, ``model_config``
  (ModelConfig fields) — trains on the last tag stage's frozen version
- ``evaluate``: ``asset``, ``robot``, ``arms``, ``order``, ``runs``, ``seed``, ``attempts``, ``estimator``,
  ``out`` — evaluates the last train stage's checkpoint
- ``view``: ``episode``, ``save`` — an .rrd of one episode of the last tagged dataset
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
from pathlib import Path
from typing import Callable

from vmao_data.errors import VmaoError
from vmao_data.manifest import dumps_canonical, sha256_file


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    file: Path
    workdir: Path | None = None  # default: the [pipeline] workdir, else out/pipelines/NAME
    force: bool = False  # rerun every stage


@dataclasses.dataclass
class StageReport:
    index: int
    kind: str
    status: str  # ran | skipped
    input_hash: str
    output_hash: str
    outputs: dict
    seconds: float


def load_pipeline(path: Path) -> dict:
    try:
        doc = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise VmaoError(f"{path}: pipeline file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise VmaoError(f"{path}: not valid TOML ({e})") from None
    stages = doc.get("stage")
    if not isinstance(stages, list) or not stages:
        raise VmaoError(f"{path}: no [[stage]] tables")
    for i, st in enumerate(stages):
        if st.get("kind") not in STAGES:
            raise VmaoError(f"{path}: stage {i} has kind {st.get('kind')!r}; one of {', '.join(STAGES)}")
    return doc


def _hash(obj) -> str:
    return hashlib.sha256(dumps_canonical(obj).encode()).hexdigest()


def run_pipeline(cfg: PipelineConfig, on_stage: Callable[[int, str, str], None] | None = None,
                 on_progress: Callable[[int, int], None] | None = None) -> list[StageReport]:
    """Run (or skip) every stage; ``on_stage(index, kind, status)`` is called as each one starts/ends,
    ``on_progress(done, total)`` as a long stage (explore, train, evaluate) advances."""
    import time

    doc = load_pipeline(cfg.file)
    name = doc.get("pipeline", {}).get("name", Path(cfg.file).stem)
    workdir = Path(cfg.workdir or doc.get("pipeline", {}).get("workdir", f"out/pipelines/{name}"))
    workdir.mkdir(parents=True, exist_ok=True)
    state_path = workdir / "pipeline-state.json"
    state = json.loads(state_path.read_text()) if state_path.is_file() else {}
    ctx = {"workdir": workdir, "pipeline_file": Path(cfg.file), "pipeline_sha256": sha256_file(Path(cfg.file)),
           "repo_root": _repo_root(Path(cfg.file)), "outputs": [],
           "progress": on_progress or (lambda done, total: None)}
    reports = []
    upstream: list[str] = []
    for i, st in enumerate(doc["stage"]):
        kind = st["kind"]
        input_hash = _hash({"stage": st, "upstream": upstream})
        prev = state.get(str(i))
        if on_stage:
            on_stage(i, kind, "start")
        t = time.perf_counter()
        if (not cfg.force and prev and prev["input_hash"] == input_hash
                and STAGES[kind].still_there(st, ctx, prev["outputs"])):
            status, outputs, output_hash = "skipped", prev["outputs"], prev["output_hash"]
        else:
            outputs = STAGES[kind].run(st, ctx)
            output_hash = outputs.pop("_hash")
            status = "ran"
            state[str(i)] = {"kind": kind, "input_hash": input_hash, "output_hash": output_hash, "outputs": outputs}
            state_path.write_text(dumps_canonical(state))
        ctx["outputs"].append((kind, outputs))
        upstream.append(output_hash)
        reports.append(StageReport(i, kind, status, input_hash, output_hash, outputs, time.perf_counter() - t))
        if on_stage:
            on_stage(i, kind, status)
    return reports


def _repo_root(file: Path) -> Path:
    for p in [file.resolve().parent, *file.resolve().parents]:
        if (p / "pyproject.toml").is_file() or (p / ".git").exists():
            return p
    return file.resolve().parent


def _path(ctx: dict, p: str) -> Path:
    q = Path(p)
    return q if q.is_absolute() else ctx["workdir"] / q


def _last(ctx: dict, kind: str) -> dict:
    for k, out in reversed(ctx["outputs"]):
        if k == kind:
            return out
    raise VmaoError(f"a {kind!r} stage must come before this one")


@dataclasses.dataclass(frozen=True)
class Stage:
    run: Callable[[dict, dict], dict]  # (settings, context) -> outputs incl. "_hash"
    still_there: Callable[[dict, dict, dict], bool]


def _build_assets(st: dict, ctx: dict) -> dict:
    from vmao_data.assets import AssetsConfig, build_assets

    out = _path(ctx, st.get("out", "assets"))
    cfg = AssetsConfig(out=out, catalog=tuple(st.get("catalog", ())), ids=tuple(str(i) for i in st.get("ids", ())),
                       partnet_root=Path(st["partnet_root"]) if "partnet_root" in st else None)
    records = build_assets(cfg)
    manifests = {r.name: sha256_file(r.path / "manifest.json") for r in records}
    return {"assets_dir": str(out), "assets": sorted(manifests), "_hash": _hash(manifests)}


def _assets_there(st: dict, ctx: dict, outputs: dict) -> bool:
    return all((Path(outputs["assets_dir"]) / n / "manifest.json").is_file() for n in outputs["assets"])


EXPLORE_KEYS = ("asset", "robot", "arms", "order", "successes", "max_trials", "radius", "seed", "workers", "backend",
                "batch_size", "scan_points", "scan_width", "scan_height")


def _explore(st: dict, ctx: dict) -> dict:
    from vmao_data.dataset import open_dataset
    from vmao_data.explore import ExploreConfig, explore

    assets = Path(_last(ctx, "build-assets")["assets_dir"])
    location = str(_path(ctx, st["dataset"]))
    unknown = set(st) - set(EXPLORE_KEYS) - {"kind", "dataset"}
    if unknown:
        raise VmaoError(f"explore stage: unknown setting {sorted(unknown)[0]!r}")
    kw = {k: st[k] for k in EXPLORE_KEYS if k in st}
    # A dataset left by an interrupted run of this very stage is resumed (same config or refused).
    r = explore(ExploreConfig(dataset=location, assets_dir=assets, resume=Path(location).exists(), **kw),
                on_round=lambda done, found, budget: ctx["progress"](done, budget))
    content = open_dataset(location).content_hash()
    return {"dataset": location, "snapshot_id": r.snapshot_id, "content_hash": content, "episodes": r.episodes,
            "successes": r.successes, "_hash": content}


def _dataset_there(st: dict, ctx: dict, outputs: dict) -> bool:
    return Path(outputs["dataset"]).exists()


def _tag(st: dict, ctx: dict) -> dict:
    from vmao_data.dataset import open_dataset

    location = str(_path(ctx, st["dataset"]))
    ds = open_dataset(location)
    name = st["tag"]
    tags = ds.tags()
    if name in tags:
        if tags[name] != ds.snapshot_id:
            raise VmaoError(f"{location}: tag {name!r} already exists at snapshot {tags[name]}, "
                            f"but the dataset is now at {ds.snapshot_id}; choose a new tag")
        snapshot = tags[name]
    else:
        snapshot = ds.tag(name)
    content = open_dataset(f"{location}@{name}").content_hash()
    record = {"tag": name, "snapshot_id": snapshot, "content_hash": content, "dataset": location,
              "pipeline": str(ctx["pipeline_file"]), "pipeline_sha256": ctx["pipeline_sha256"],
              "episodes": len(ds)}
    if "publish" in st:
        _publish(ctx["repo_root"] / st["publish"], record, ds)
    return {**record, "_hash": _hash({"tag": name, "content_hash": content})}


def _tag_there(st: dict, ctx: dict, outputs: dict) -> bool:
    from vmao_data.dataset import open_dataset

    try:
        return open_dataset(outputs["dataset"]).tags().get(outputs["tag"]) == outputs["snapshot_id"]
    except VmaoError:
        return False


def _publish(folder: Path, record: dict, ds) -> None:
    """Record a published version in ``folder/versions.json`` (one entry per tag) and a card."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "versions.json"
    versions = json.loads(path.read_text()) if path.is_file() else []
    entry = {k: record[k] for k in ("tag", "snapshot_id", "content_hash", "pipeline", "pipeline_sha256", "episodes")}
    versions = [v for v in versions if v["tag"] != entry["tag"]] + [entry]
    path.write_text(dumps_canonical(versions))
    cfg = ds.config.to_dict()
    card = [f"# Dataset: {cfg['asset']} x {cfg['robot']} ({cfg['order']})", "",
            "Contact-exploration episodes (V-MAO Algorithm 1) written by vmao. Regenerate a version with",
            f"`vmao-data run {entry['pipeline']}` and compare `vmao-data dataset info PATH@TAG --json`'s",
            "content hash with the one below.", "", "| tag | snapshot | content hash | episodes |", "|---|---|---|---|"]
    card += [f"| {v['tag']} | {v['snapshot_id']} | {v['content_hash']} | {v['episodes']} |" for v in versions]
    card += ["", "Config:", "", "```json", json.dumps(cfg, indent=2, sort_keys=True), "```", ""]
    (folder / "README.md").write_text("\n".join(card))


def _train(st: dict, ctx: dict) -> dict:
    from vmao_model.cvae import ModelConfig
    from vmao_model.train import TrainConfig, train

    tag = _last(ctx, "tag")
    out = _path(ctx, st.get("out", f"runs/{st.get('model', 'cvae')}"))
    model_cfg = ModelConfig(**{k: tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v
                               for k, v in st.get("model_config", {}).items()})
    r = train(TrainConfig(dataset=f"{tag['dataset']}@{tag['tag']}", out=out, model=st.get("model", "cvae"),
                          steps=st.get("steps", 200), batch=st.get("batch", 4), seed=st.get("seed", 0),
                          lr=st.get("lr", 1e-3), model_config=model_cfg, val_fraction=st.get("val_fraction", 0.2)),
              on_step=lambda step, total, losses: ctx["progress"](step, total))
    return {"checkpoint": str(r.checkpoint), "run": str(out), "rrd": str(r.rrd) if r.rrd else "",
            "final": r.final, "snapshot_id": tag["snapshot_id"], "_hash": sha256_file(Path(r.checkpoint))}


def _train_there(st: dict, ctx: dict, outputs: dict) -> bool:
    return Path(outputs["checkpoint"]).is_file()


def _evaluate(st: dict, ctx: dict) -> dict:
    from vmao_data.evaluate import EvaluateConfig, evaluate

    ckpt = _last(ctx, "train")["checkpoint"]
    assets = Path(_last(ctx, "build-assets")["assets_dir"])
    out = _path(ctx, st.get("out", "evaluation"))
    keys = ("asset", "robot", "arms", "order", "runs", "seed", "attempts", "estimator", "workers", "scan_points",
            "scan_width", "scan_height")
    r = evaluate(EvaluateConfig(checkpoint=Path(ckpt), out=out, assets_dir=assets, **{k: st[k] for k in keys if k in st}),
                 on_run=ctx["progress"])
    return {"out": str(out), "table": str(r.table_md), "cell": r.cell, "runs": r.runs, "successes": r.successes,
            "_hash": sha256_file(r.cell_parquet)}


def _evaluate_there(st: dict, ctx: dict, outputs: dict) -> bool:
    return Path(outputs["table"]).is_file()


def _view(st: dict, ctx: dict) -> dict:
    from vmao_data.view import ViewConfig, view

    tag = _last(ctx, "tag")
    save = _path(ctx, st.get("save", "episode.rrd"))
    assets = Path(_last(ctx, "build-assets")["assets_dir"])
    r = view(ViewConfig(dataset=f"{tag['dataset']}@{tag['tag']}", episode=int(st.get("episode", 0)), save=save,
                        assets_dir=assets))
    return {"rrd": str(save), "episode": int(st.get("episode", 0)), "stored_cause": r.stored.get("cause"),
            "replayed_cause": (r.replayed or {}).get("cause"), "cause_matches": r.cause_matches,
            "_hash": sha256_file(save)}


def _view_there(st: dict, ctx: dict, outputs: dict) -> bool:
    return Path(outputs["rrd"]).is_file()


STAGES: dict[str, Stage] = {
    "build-assets": Stage(_build_assets, _assets_there),
    "explore": Stage(_explore, _dataset_there),
    "tag": Stage(_tag, _tag_there),
    "train": Stage(_train, _train_there),
    "evaluate": Stage(_evaluate, _evaluate_there),
    "view": Stage(_view, _view_there),
}
