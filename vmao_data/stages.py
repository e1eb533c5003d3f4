"""The stages of a pipeline file (:mod:`vmao_data.pipeline` runs them): each a function from its
settings (one ``[[stage]]`` table) and the run's context to its outputs, plus a check that those
outputs are still there and a row of the closing table.

Stage kinds and their settings (paths are relative to the work folder unless absolute):

- ``build-assets``: ``out`` (default "assets"), ``catalog`` (names) or ``partnet_root`` + ``ids``
- ``explore``: ``dataset``, ``asset``, ``robot``, ``arms``, ``order``, ``successes``, ``max_trials``,
  ``radius``, ``seed``, ``workers``, ``backend``, ``batch_size``, ``scan_points``, ``scan_width``,
  ``scan_height`` (assets from the last build-assets stage)
- ``tag``: ``dataset``, ``tag``; optional ``publish`` = a record folder (relative to the pipeline
  file's repository root, e.g. ``datasets/NAME``): the version is compared with the record for the
  tag there (:mod:`vmao_data.records`), which is written only when asked (``PipelineConfig.record``)
- ``train``: ``model`` (cvae | top1), ``steps``, ``batch``, ``seed``, ``lr``, ``out``, ``model_config``
  (ModelConfig fields), ``rollout_every``, ``rollout_episodes``, ``rollout_seed``,
  ``rollout_perception``, ``val_fraction`` — trains on the last
  tag stage's frozen version (rollouts on the last build-assets stage's assets)
- ``evaluate``: ``asset``, ``robot``, ``arms``, ``order``, ``runs``, ``seed``, ``attempts``, ``perception``
  (estimated | oracle), ``depth_noise``, ``track_period``, ``out`` — evaluates the last train stage's
  checkpoint
- ``view``: ``episode``, ``save`` — an .rrd of one episode of the last tagged dataset
- ``table``: ``evaluation`` (default "evaluation", the evaluate stages' default ``out``) — Table 1
  in the paper's layout beside the paper's numbers, ``table1.md`` and ``table1.csv`` in that folder
  (:mod:`vmao_data.paper_table`), from its current cells

A setting a stage kind does not know is refused when the file is loaded (:func:`unknown_setting`).

Context keys a stage reads: ``workdir``, ``outputs`` (earlier stages' outputs, in order),
``resuming`` (this stage was interrupted with the same inputs), ``progress(done, total)``,
``repo_root``, ``pipeline_rel``, ``pipeline_sha256``, ``code`` and ``record`` (compare | write | replace).
"""

from __future__ import annotations

import dataclasses
import hashlib
import shutil
from pathlib import Path
from typing import Callable

from vmao_data.errors import VmaoError
from vmao_data.manifest import dumps_canonical, sha256_file


def stage_hash(obj) -> str:
    return hashlib.sha256(dumps_canonical(obj).encode()).hexdigest()


def relative(file: Path, root: Path) -> str:
    """``file`` relative to ``root`` (POSIX), or as given when outside it."""
    try:
        return Path(file).resolve().relative_to(root).as_posix()
    except ValueError:
        return str(file)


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
    run: Callable[[dict, dict], dict]  # (settings, context) -> outputs incl. "_hash" (and an optional "note")
    still_there: Callable[[dict, dict, dict], bool]
    summary: Callable[[dict], dict]  # outputs -> {made, where, figure, open}
    settings: tuple[str, ...] = ()  # the settings it reads (besides ``kind``)
    refresh: Callable[[dict, dict, dict], dict] | None = None  # on a skip: (settings, context, outputs) -> updates


RENAMED = {("evaluate", "estimator"): 'perception = "estimated" | "oracle"'}  # old setting -> its new form


def unknown_setting(kind: str, st: dict) -> str | None:
    """Why a stage's settings are refused: the first one its kind does not read (None: all known)."""
    unknown = sorted(set(st) - {"kind", *STAGES[kind].settings})
    if not unknown:
        return None
    hint = f" (renamed: {RENAMED[kind, unknown[0]]})" if (kind, unknown[0]) in RENAMED else ""
    return f"{kind} stage: unknown setting {unknown[0]!r}{hint}; known: {', '.join(STAGES[kind].settings)}"


def _check(kind: str, st: dict) -> None:
    if (why := unknown_setting(kind, st)) is not None:
        raise VmaoError(why)


# ---------------------------------------------------------------- build-assets


def _build_assets(st: dict, ctx: dict) -> dict:
    from vmao_data.assets import AssetsConfig, build_assets

    out = _path(ctx, st.get("out", "assets"))
    cfg = AssetsConfig(out=out, catalog=tuple(st.get("catalog", ())), ids=tuple(str(i) for i in st.get("ids", ())),
                       partnet_root=Path(st["partnet_root"]) if "partnet_root" in st else None)
    records = build_assets(cfg)  # CoACD runs on one thread (meshes.convex_decomposition): bit-identical hulls
    manifests = {r.name: sha256_file(r.path / "manifest.json") for r in records}
    note = ", ".join(f"{r.name} {r.status}" for r in records)
    return {"assets_dir": str(out), "assets": sorted(manifests), "note": note, "_hash": stage_hash(manifests)}


def _assets_there(st: dict, ctx: dict, outputs: dict) -> bool:
    return all((Path(outputs["assets_dir"]) / n / "manifest.json").is_file() for n in outputs["assets"])


def _assets_summary(o: dict) -> dict:
    names = o["assets"]
    return {"made": f"assets {', '.join(names)}", "where": o["assets_dir"], "figure": f"{len(names)} object(s)",
            "open": f"vmao-data assets show {names[0]} --assets {o['assets_dir']}" if names else ""}


# ---------------------------------------------------------------- explore


EXPLORE_KEYS = ("asset", "robot", "arms", "order", "successes", "max_trials", "radius", "seed", "workers", "backend",
                "batch_size", "scan_points", "scan_width", "scan_height")


def _explore(st: dict, ctx: dict) -> dict:
    """Explore into the dataset; over a dataset this stage made before (forced, or new inputs),
    recompute into a scratch dataset and keep the stored one if identical, else commit onto it."""
    from vmao_data.dataset import open_dataset
    from vmao_data.explore import ExploreConfig, explore

    assets = Path(_last(ctx, "build-assets")["assets_dir"])
    location = _path(ctx, st["dataset"])
    _check("explore", st)
    kw = {k: st[k] for k in EXPLORE_KEYS if k in st}
    scratch = location.with_name(location.name + ".recomputing")
    if ctx["resuming"] and scratch.exists():
        into = scratch  # an interrupted recomputation: resume it
    elif ctx["resuming"] or not location.exists():
        into = location  # a fresh run, or an interrupted one: resume
    else:
        shutil.rmtree(scratch, ignore_errors=True)
        into = scratch
    cfg = ExploreConfig(dataset=str(into), assets_dir=assets, resume=into.exists(), **kw)
    ctx["progress"](0, cfg.budget())
    r = explore(cfg, on_round=lambda p: ctx["progress"](p.trials_done, p.budget))
    note = f"{r.trials_run} trials run" + (f" (resumed at {r.episodes - r.trials_run})" if r.trials_run < r.episodes
                                          else "")
    if into == scratch:
        note += "; " + _adopt_recomputed(location, scratch)
    ds = open_dataset(str(location))
    content = ds.content_hash()
    return {"dataset": str(location), "snapshot_id": ds.snapshot_id, "content_hash": content, "episodes": len(ds),
            "successes": ds.summary(with_hash=False)["successes"], "note": note, "_hash": content}


def _adopt_recomputed(location: Path, scratch: Path) -> str:
    """Keep the stored dataset if the recomputation is identical, else commit it onto the stored one."""
    from vmao_data.dataset import diff_datasets, open_dataset

    stored, new = open_dataset(str(location)), open_dataset(str(scratch))
    a, b = stored.content_hash(), new.content_hash()
    if a == b:
        shutil.rmtree(scratch)
        return f"recomputed: identical to the stored dataset (content {a[:12]}), kept"
    if stored.config != new.config:
        raise VmaoError(f"explore: the recomputed dataset ({scratch}) was made with another config than the stored "
                        f"{location} ({'; '.join(stored.config.differences(new.config)[:3])}); remove one of them")
    d = diff_datasets(stored, new)
    stored.copy_version(new, f"recompute: {len(new)} episodes replace {len(stored)}",
                        {"action": "recompute", "content_hash": b, "replaces_content_hash": a,
                         "changed": len(d.changed), "added": len(d.added), "removed": len(d.removed)})
    shutil.rmtree(scratch)
    return (f"recomputed: differs from the stored dataset ({len(d.changed)} episodes changed, +{len(d.added)} "
            f"-{len(d.removed)}; content {a[:12]} -> {b[:12]}), committed as a new version")


def _dataset_there(st: dict, ctx: dict, outputs: dict) -> bool:
    return Path(outputs["dataset"]).exists()


def _explore_summary(o: dict) -> dict:
    return {"made": "dataset", "where": o["dataset"], "figure": f"{o['episodes']} episodes, {o['successes']} successes",
            "open": f"vmao-data dataset info {o['dataset']}"}


# ---------------------------------------------------------------- tag (and the published record)


def _tag(st: dict, ctx: dict) -> dict:
    from vmao_data.dataset import open_dataset

    location = str(_path(ctx, st["dataset"]))
    ds = open_dataset(location)
    name = st["tag"]
    tags = ds.tags()
    if name in tags:
        if tags[name] != ds.snapshot_id:
            frozen, head = open_dataset(f"{location}@{name}").content_hash(), ds.content_hash()
            if frozen != head:
                raise VmaoError(f"{location}: tag {name!r} holds content {frozen[:12]} (snapshot {tags[name]}), but "
                                f"the dataset now holds {head[:12]} (snapshot {ds.snapshot_id}); tags are immutable: "
                                f"choose a new tag")
        snapshot = tags[name]
    else:
        snapshot = ds.tag(name)
    frozen = open_dataset(f"{location}@{name}")
    out = {"tag": name, "snapshot_id": snapshot, "content_hash": frozen.content_hash(), "dataset": location,
           "pipeline": ctx["pipeline_rel"], "pipeline_sha256": ctx["pipeline_sha256"], "episodes": len(frozen)}
    if "publish" in st:
        out["record"] = _publish(ctx["repo_root"] / st["publish"], frozen, ctx)
        out["note"] = out["record"]["summary"]
    return {**out, "_hash": stage_hash({"tag": name, "content_hash": out["content_hash"]})}


def _publish(folder: Path, frozen, ctx: dict) -> dict:
    """Compare the version with its record; write it only in record mode write/replace."""
    from vmao_data import records

    numerics = next((c.metadata["numerics"] for c in frozen.log() if "numerics" in c.metadata), None)
    if numerics is None:
        from vmao_data.numerics import numerics_info

        numerics = numerics_info()
    record, digests = records.describe_version(frozen, ctx["pipeline_rel"], ctx["pipeline_sha256"], ctx["code"],
                                               numerics)
    if ctx["record"] == "compare":
        check, written = records.check_record(folder, record, digests), False
    else:
        check = records.write_record(folder, record, digests, replace=ctx["record"] == "replace",
                                     display=relative(folder, ctx["repo_root"]))
        written = check.status != "match"
    summary = check.summary() + ("; record written" if written else "") + \
        ("; record it with --record" if check.status == "absent" and not written else "")
    # status: how the version compared with the record before this run (written: whether it wrote one)
    return {"status": check.status, "file": check.file, "written": written, "summary": summary,
            "first_differing_episode": check.first_episode, "differences": check.differences}


def _tag_refresh(st: dict, ctx: dict, outputs: dict) -> dict:
    """A skipped tag stage still compares with (or writes) its record: the record may have changed."""
    from vmao_data.dataset import open_dataset

    if "publish" not in st:
        return {}
    record = _publish(ctx["repo_root"] / st["publish"], open_dataset(f"{outputs['dataset']}@{outputs['tag']}"), ctx)
    return {"record": record, "note": record["summary"]}


def _tag_there(st: dict, ctx: dict, outputs: dict) -> bool:
    from vmao_data.dataset import open_dataset

    try:
        return open_dataset(outputs["dataset"]).tags().get(outputs["tag"]) == outputs["snapshot_id"]
    except VmaoError:
        return False


def _tag_summary(o: dict) -> dict:
    rec = o.get("record")
    figure = f"content {o['content_hash'][:12]}" + \
        (f"; record: {rec['status']}{', written' if rec['written'] else ''}" if rec else "")
    return {"made": f"version {o['tag']}", "where": f"{o['dataset']}@{o['tag']}", "figure": figure,
            "open": f"vmao-data dataset info {o['dataset']}@{o['tag']}"}


# ---------------------------------------------------------------- train, evaluate, view


def _train(st: dict, ctx: dict) -> dict:
    from vmao_model.cvae import ModelConfig
    from vmao_model.train import TrainConfig, train

    tag = _last(ctx, "tag")
    out = _path(ctx, st.get("out", f"runs/{st.get('model', 'cvae')}"))
    replaced = out.exists() and not ctx["resuming"]
    if replaced:  # a run of other inputs (or --force): recompute, do not resume it
        shutil.rmtree(out)
    model_cfg = ModelConfig(**{k: tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v
                               for k, v in st.get("model_config", {}).items()})
    steps = st.get("steps", 200)
    rollouts = {k: st[k] for k in ("rollout_every", "rollout_episodes", "rollout_seed",
                                         "rollout_perception") if k in st}
    if rollouts.get("rollout_every", 0):
        rollouts["rollout_assets"] = Path(_last(ctx, "build-assets")["assets_dir"])
    ctx["progress"](0, steps)
    r = train(TrainConfig(dataset=f"{tag['dataset']}@{tag['tag']}", out=out, model=st.get("model", "cvae"),
                          steps=steps, batch=st.get("batch", 4), seed=st.get("seed", 0),
                          lr=st.get("lr", 1e-3), model_config=model_cfg, val_fraction=st.get("val_fraction", 0.2),
                          **rollouts),
              on_step=lambda step, total, losses: ctx["progress"](step, total))
    note = f"{r.steps_run} steps trained" + ("; the previous run folder was replaced" if replaced else "") + \
        (f" (resumed at step {r.resumed_from})" if r.resumed_from else "")
    return {"checkpoint": str(r.checkpoint), "run": str(out), "rrd": str(r.rrd) if r.rrd else "",
            "final": r.final, "val": r.val, "snapshot_id": tag["snapshot_id"], "note": note,
            "_hash": sha256_file(Path(r.checkpoint))}


def _train_there(st: dict, ctx: dict, outputs: dict) -> bool:
    return Path(outputs["checkpoint"]).is_file()


def _train_summary(o: dict) -> dict:
    val = f", val {o['val']['total']:.4f}" if o.get("val") else ""
    return {"made": "checkpoint", "where": o["checkpoint"], "figure": f"final loss {o['final'].get('total', float('nan')):.4f}{val}",
            "open": f"rerun {o['rrd']}" if o.get("rrd") else ""}


EVALUATE_KEYS = ("asset", "robot", "arms", "order", "runs", "seed", "attempts", "perception", "depth_noise",
                 "track_period", "workers", "scan_points", "scan_width", "scan_height")


def _evaluate(st: dict, ctx: dict) -> dict:
    from vmao_data.evaluate import EvaluateConfig, evaluate

    _check("evaluate", st)
    ckpt = _last(ctx, "train")["checkpoint"]
    assets = Path(_last(ctx, "build-assets")["assets_dir"])
    out = _path(ctx, st.get("out", "evaluation"))
    cfg = EvaluateConfig(checkpoint=Path(ckpt), out=out, assets_dir=assets,
                         **{k: st[k] for k in EVALUATE_KEYS if k in st})
    ctx["progress"](0, cfg.runs)
    r = evaluate(cfg, on_run=ctx["progress"])
    return {"out": str(out), "table": str(r.table_md), "cell": r.cell, "runs": r.runs, "successes": r.successes,
            "rate": r.rate, "interval": list(r.interval), "_hash": sha256_file(r.cell_parquet)}


def _evaluate_there(st: dict, ctx: dict, outputs: dict) -> bool:
    return Path(outputs["table"]).is_file()


def _evaluate_summary(o: dict) -> dict:
    lo, hi = o.get("interval", (float("nan"), float("nan")))
    return {"made": f"Table 1 cell {o['cell']}", "where": o["table"],
            "figure": f"{o['successes']}/{o['runs']} = {100 * o.get('rate', 0):.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]",
            "open": f"vmao-data view --evaluation {o['out']} --run 0"}


def _view(st: dict, ctx: dict) -> dict:
    from vmao_data.view import ViewConfig, view

    tag = _last(ctx, "tag")
    save = _path(ctx, st.get("save", "episode.rrd"))
    assets = Path(_last(ctx, "build-assets")["assets_dir"])
    ctx["progress"](0, None)
    r = view(ViewConfig(dataset=f"{tag['dataset']}@{tag['tag']}", episode=int(st.get("episode", 0)), save=save,
                        assets_dir=assets))
    return {"rrd": str(save), "episode": int(st.get("episode", 0)), "stored_cause": r.stored.get("cause"),
            "replayed_cause": (r.replayed or {}).get("cause"), "cause_matches": r.cause_matches,
            "_hash": sha256_file(save)}


def _view_there(st: dict, ctx: dict, outputs: dict) -> bool:
    return Path(outputs["rrd"]).is_file()


def _view_summary(o: dict) -> dict:
    replay = {True: "replay matches", False: f"replay DIFFERS ({o['replayed_cause']})", None: "not replayed"}
    return {"made": f"episode {o['episode']} recording", "where": o["rrd"],
            "figure": f"stored {o['stored_cause']}, {replay[o['cause_matches']]}", "open": f"rerun {o['rrd']}"}


# ---------------------------------------------------------------- table


def _table(st: dict, ctx: dict) -> dict:
    import pyarrow.csv as pacsv

    from vmao_data.paper_table import write_paper_table

    _check("table", st)
    folder = _path(ctx, st.get("evaluation", "evaluation"))
    md, csv = write_paper_table(folder)
    rows = pacsv.read_csv(csv).to_pylist()
    return {"evaluation": str(folder), "table": str(md), "csv": str(csv), "cells": [r["cell"] for r in rows],
            "assets": sorted({r["asset"] for r in rows}), "modes": sorted({r["perception_mode"] for r in rows}),
            "_hash": stage_hash({"md": sha256_file(md), "csv": sha256_file(csv)})}


def _table_there(st: dict, ctx: dict, outputs: dict) -> bool:
    return Path(outputs["table"]).is_file() and Path(outputs["csv"]).is_file()


def _table_summary(o: dict) -> dict:
    return {"made": "Table 1 beside the paper's", "where": o["table"],
            "figure": f"{len(o['cells'])} cells: {', '.join(o['assets'])} ({', '.join(o['modes'])})",
            "open": f"vmao-data table {o['evaluation']}"}


TRAIN_KEYS = ("model", "steps", "batch", "seed", "lr", "out", "model_config", "val_fraction", "rollout_every",
              "rollout_episodes", "rollout_seed", "rollout_perception")
STAGES: dict[str, Stage] = {
    "build-assets": Stage(_build_assets, _assets_there, _assets_summary, ("out", "catalog", "partnet_root", "ids")),
    "explore": Stage(_explore, _dataset_there, _explore_summary, ("dataset", *EXPLORE_KEYS)),
    "tag": Stage(_tag, _tag_there, _tag_summary, ("dataset", "tag", "publish"), _tag_refresh),
    "train": Stage(_train, _train_there, _train_summary, TRAIN_KEYS),
    "evaluate": Stage(_evaluate, _evaluate_there, _evaluate_summary, (*EVALUATE_KEYS, "out")),
    "view": Stage(_view, _view_there, _view_summary, ("episode", "save")),
    "table": Stage(_table, _table_there, _table_summary, ("evaluation",)),
}
