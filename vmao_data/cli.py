"""The ``vmao-data`` command line: parses options, builds a stage config, calls the stage.

Errors from bad input (:class:`VmaoError`) print one line on stderr and exit with code 2.
``--json`` prints one JSON object on stdout; progress goes to stderr.
"""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from vmao_data.errors import VmaoError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="vmao: V-MAO datasets and pipeline toolkit.")
assets_app = typer.Typer(no_args_is_help=True, help="Inspect built assets.")
app.add_typer(assets_app, name="assets")
err = Console(stderr=True)

DEFAULT_ASSETS = Path("out/assets")


def cli_errors(fn):
    """Turn VmaoError into a one-line message and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except VmaoError as e:
            err.print(f"[red]error:[/red] {e}", highlight=False, markup=True, soft_wrap=True)
            raise typer.Exit(2)

    return wrapper


def emit(obj: dict, as_json: bool, text: str | None = None) -> None:
    if as_json:
        sys.stdout.write(json.dumps(obj, sort_keys=True) + "\n")
    elif text is not None:
        typer.echo(text)


def progress() -> Progress:
    """A rich progress bar on stderr, shown when stderr is a terminal (logs and --json stay clean)."""
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    console=err, transient=False, disable=not err.is_terminal)


def _check_order(order: str) -> None:
    from vmao_data.control import ORDERS

    if order not in ORDERS:
        raise VmaoError(f"unknown grasp order {order!r}; one of {', '.join(ORDERS)}")


def _split(values: list[str] | None) -> tuple[str, ...]:
    return tuple(v for item in (values or []) for v in item.split(",") if v)


@app.command("build-assets")
@cli_errors
def build_assets_cmd(
    out: Path = typer.Option(DEFAULT_ASSETS, help="Output folder; one subfolder per object."),
    partnet_root: Optional[Path] = typer.Option(None, help="Folder of PartNet-Mobility objects (DIR/ID/); "
                                                "without --ids: every object folder in it."),
    ids: Optional[list[str]] = typer.Option(None, help="PartNet-Mobility ids (repeat or comma-separate)."),
    catalog: Optional[list[str]] = typer.Option(None, help="Built-in catalog objects (default: all)."),
    points_per_part: int = typer.Option(2048, min=16, help="Canonical cloud points per part."),
    real_size: Optional[float] = typer.Option(None, min=0.001, help="Longest extent in metres (override)."),
    seed: int = typer.Option(0, help="Seed for point sampling and decomposition."),
    force: bool = typer.Option(False, help="Replace an existing different build."),
    workers: int = typer.Option(1, min=1, help="Objects built side by side (processes)."),
    fast: bool = typer.Option(False, help="Reduced convex decomposition (previews, CI): coarser hulls, faster."),
    check: bool = typer.Option(True, help="Run the simulation check on each built object."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object (the summary)."),
):
    """PartNet-Mobility folders (or the built-in catalog) -> MuJoCo assets with manifests.

    One bad object never stops the batch; the summary lists built, unchanged and refused objects
    (with each refusal's reason) and failed simulation checks. Exit code 2 when any object was
    refused, 1 when any failed its simulation check, else 0."""
    from vmao_data.assets import AssetsConfig, build_batch, jobs
    from vmao_data.meshes import FAST_DECOMPOSITION, DecompositionParams

    cfg = AssetsConfig(out=out, partnet_root=partnet_root, ids=_split(ids), catalog=_split(catalog),
                       points_per_part=points_per_part, real_size_m=real_size, seed=seed, force=force,
                       workers=workers, check=check,
                       decomposition=FAST_DECOMPOSITION if fast else DecompositionParams())
    total = len(jobs(cfg))
    with progress() as bar:
        task = bar.add_task("build-assets", total=total)

        def on_done(r) -> None:
            bar.update(task, advance=1, description=f"build-assets {r.name} {r.status}")

        summary = build_batch(cfg, on_done=on_done)
        bar.update(task, description="build-assets")
    if as_json:
        emit(summary.to_dict(), True)
    else:
        _print_summary(summary)
    if summary.refused:
        raise typer.Exit(2)
    if summary.check_failures:
        raise typer.Exit(1)


def _print_summary(summary) -> None:
    """One line per object on stdout, each refusal as an error line on stderr, then the counts."""
    for r in summary.records:
        if r.status == "refused":
            err.print(f"[red]error:[/red] {r.reason}", highlight=False, markup=True, soft_wrap=True)
            continue
        c = r.check
        verdict = ("" if c is None else "  check ok" if c["ok"] else f"  CHECK FAILED: {'; '.join(c['failures'])}")
        cov = "" if c is None or "coverage" not in c else f"  hull coverage {c['coverage']['share']:.3f}"
        typer.echo(f"{r.status:9s} {r.name:14s} {r.path}  ({r.seconds:.1f} s){cov}{verdict}")
    if len(summary.records) > 1 or not summary.refused:
        counts = ", ".join(f"{summary.count(s)} {s}" for s in ("built", "replaced", "unchanged", "refused")
                           if summary.count(s) or s != "replaced")
        failed = f"; {len(summary.check_failures)} failed the simulation check" if summary.check_failures else ""
        n = len(summary.records)
        typer.echo(f"{n} object{'s' if n != 1 else ''}: {counts}{failed}")


def _summary(info: dict, full: bool) -> dict:
    from vmao_data.manifest import sha256_file

    folder = Path(info["dir"])
    s = {"name": info["name"], "category": info["category"], "dir": info["dir"], "scale": info["scale"],
         "real_size_m": info["real_size_m"],
         "parts": [{"name": p["name"], "semantic": p["semantic"], "parent": p["parent"], "mass": p["mass"],
                    "affordance_points": p["affordance_points"], "points": p["points"]} for p in info["parts"]],
         "joints": [{"name": j["name"], "part": j["part"], "type": j["type"], "range": j["range"]}
                    for j in info["joints"]],
         "seed_demos": len(info["seed_demos"])}
    if full:
        manifest = json.loads((folder / "manifest.json").read_text())
        s.update(seed_demos=info["seed_demos"], affordance=info["affordance"], source_id=info["source_id"],
                 stand_in_for=info["stand_in_for"], dependency_tree=info["dependency_tree"],
                 paths={"mjcf": str(folder / info["mjcf"]), "points": str(folder / info["points"]),
                        "manifest": str(folder / "manifest.json")},
                 hashes={"mjcf": sha256_file(folder / info["mjcf"]), "points": sha256_file(folder / info["points"]),
                         "manifest": sha256_file(folder / "manifest.json")},
                 build_id=manifest["build_id"], repairs=manifest["repairs"],
                 check=json.loads((folder / "check.json").read_text()) if (folder / "check.json").is_file() else None)
    return s


@assets_app.command("list")
@cli_errors
def assets_list(assets: Path = typer.Option(DEFAULT_ASSETS, help="Built assets folder."),
                as_json: bool = typer.Option(False, "--json")):
    """List built assets."""
    from vmao_data.assets import list_assets, load_asset

    infos = [_summary(load_asset(assets, n), full=False) for n in list_assets(assets)]
    emit({"assets_dir": str(assets), "assets": infos}, as_json,
         "\n".join(f"{i['name']:14s} {i['category']:8s} parts={len(i['parts'])} joints={len(i['joints'])} "
                   f"demos={i['seed_demos']}" for i in infos) or f"no assets in {assets}")


@assets_app.command("show")
@cli_errors
def assets_show(name: str, assets: Path = typer.Option(DEFAULT_ASSETS, help="Built assets folder."),
                as_json: bool = typer.Option(False, "--json")):
    """Show one built asset: parts, joints, scale, affordances, seed demos, paths and hashes."""
    from vmao_data.assets import load_asset

    s = _summary(load_asset(assets, name), full=True)
    emit(s, as_json, json.dumps(s, indent=2))


# ---------------------------------------------------------------- vmao-data dataset ...

dataset_app = typer.Typer(no_args_is_help=True, help="Versioned contact datasets (Zarr v3 in Icechunk). "
                          "PATH is a folder or s3://bucket/prefix (AWS_* environment variables: endpoint, "
                          "region, keys); PATH@TAG is a frozen version.")
app.add_typer(dataset_app, name="dataset")


@dataset_app.callback()
def _dataset_logs() -> None:
    """Icechunk warns on every open of a local repository that it is single-writer; vmao funnels all
    commits through one writer, so keep stderr to errors (set ICECHUNK_LOG to see everything)."""
    import os

    import icechunk

    if "ICECHUNK_LOG" not in os.environ:
        icechunk.set_logs_filter("error")


def _commit_row(c) -> dict:
    return {"snapshot_id": c.snapshot_id, "parent_id": c.parent_id, "written_at": c.written_at,
            "message": c.message, "metadata": c.metadata}


@dataset_app.command("info")
@cli_errors
def dataset_info(spec: str = typer.Argument(..., metavar="PATH[@TAG]"),
                 as_json: bool = typer.Option(False, "--json")):
    """Episodes, successes, causes, config, schema version, snapshot id and content hash."""
    from vmao_data.dataset import open_dataset

    s = open_dataset(spec).summary(with_hash=True)
    text = (f"{s['location']}@{s['ref']}  snapshot {s['snapshot_id']}  schema {s['schema_version']}\n"
            f"episodes {s['episodes']}  successes {s['successes']}  tags {', '.join(s['tags']) or '-'}\n"
            f"causes   {', '.join(f'{k}={v}' for k, v in s['causes'].items() if v) or '-'}\n"
            f"config   {json.dumps(s['config'], sort_keys=True)}\n"
            f"content  {s['content_hash']}")
    emit(s, as_json, text)


@dataset_app.command("log")
@cli_errors
def dataset_log(spec: str = typer.Argument(..., metavar="PATH[@TAG]"),
                as_json: bool = typer.Option(False, "--json")):
    """Commits, newest first, with their provenance metadata."""
    from vmao_data.dataset import open_dataset

    ds = open_dataset(spec)
    commits = [_commit_row(c) for c in ds.log()]
    emit({"location": ds.location, "ref": ds.ref, "commits": commits}, as_json,
         "\n".join(f"{c['snapshot_id']}  {c['written_at'][:19]}  {c['message']}" for c in commits))


@dataset_app.command("tags")
@cli_errors
def dataset_tags(path: str = typer.Argument(..., metavar="PATH"), as_json: bool = typer.Option(False, "--json")):
    """Tags (frozen versions) and their snapshots."""
    from vmao_data.dataset import open_dataset

    ds = open_dataset(path)
    tags = [{"name": t, "snapshot_id": sid} for t, sid in ds.tags().items()]
    emit({"location": ds.location, "tags": tags}, as_json,
         "\n".join(f"{t['name']:20s} {t['snapshot_id']}" for t in tags) or f"no tags in {ds.location}")


@dataset_app.command("tag")
@cli_errors
def dataset_tag(spec: str = typer.Argument(..., metavar="PATH[@VERSION]"), name: str = typer.Argument(...),
                as_json: bool = typer.Option(False, "--json")):
    """Freeze the current version (or PATH@VERSION) as NAME; tags are immutable."""
    from vmao_data.dataset import open_dataset

    ds = open_dataset(spec)
    sid = ds.tag(name)
    emit({"location": ds.location, "tag": name, "snapshot_id": sid, "episodes": len(ds)}, as_json,
         f"tagged {ds.location}@{name} = snapshot {sid} ({len(ds)} episodes)")


@dataset_app.command("diff")
@cli_errors
def dataset_diff(a: str = typer.Argument(..., metavar="PATH@A"), b: str = typer.Argument(..., metavar="PATH@B"),
                 as_json: bool = typer.Option(False, "--json")):
    """Episodes added, removed and changed from version A to version B."""
    import dataclasses

    from vmao_data.dataset import diff_datasets, open_dataset

    d = dataclasses.asdict(diff_datasets(open_dataset(a), open_dataset(b)))
    emit(d, as_json, f"{d['a']} -> {d['b']}: +{len(d['added'])} -{len(d['removed'])} ~{len(d['changed'])}"
                     + "".join(f"\nconfig {c}" for c in d["config_changes"]))


@dataset_app.command("verify")
@cli_errors
def dataset_verify(spec: str = typer.Argument(..., metavar="PATH[@TAG]"),
                   as_json: bool = typer.Option(False, "--json")):
    """Re-read every chunk and compare with the checksums recorded at write time (exit 2 when corrupt)."""
    import dataclasses

    from vmao_data.dataset import CorruptDatasetError, open_dataset

    ds = open_dataset(spec)
    report = ds.verify()
    out = {"location": ds.location, "ref": ds.ref, "snapshot_id": ds.snapshot_id, **dataclasses.asdict(report)}
    emit(out, as_json, None if not report.ok else f"{ds.location}@{ds.ref}: {report.summary()}")
    if not report.ok:
        raise CorruptDatasetError(f"{ds.location}@{ds.ref}: {report.summary()}")


@dataset_app.command("index")
@cli_errors
def dataset_index(spec: str = typer.Argument(..., metavar="PATH[@TAG]"),
                  out: Path = typer.Option(..., "--out", help="Parquet file to write."),
                  as_json: bool = typer.Option(False, "--json")):
    """The episode table (one row per episode, scalar columns) as Parquet."""
    from vmao_data.dataset import open_dataset
    from vmao_data.dataset_bundle import write_index

    ds = open_dataset(spec)
    table = write_index(ds, out)
    emit({"location": ds.location, "ref": ds.ref, "snapshot_id": ds.snapshot_id, "out": str(out),
          "rows": table.num_rows, "columns": table.column_names}, as_json,
         f"wrote {out} ({table.num_rows} episodes, {table.num_columns} columns)")


@dataset_app.command("export")
@cli_errors
def dataset_export(spec: str = typer.Argument(..., metavar="PATH@TAG"), file: Path = typer.Argument(...),
                   as_json: bool = typer.Option(False, "--json")):
    """One shareable bundle file of a frozen version, with a checksum manifest inside."""
    from vmao_data.dataset import DatasetError, open_dataset, split_ref
    from vmao_data.dataset_bundle import export_bundle

    location, tag = split_ref(spec)
    if tag is None:
        raise DatasetError(f"export needs a frozen version: PATH@TAG, got {spec!r}")
    info = export_bundle(open_dataset(location), tag, file)
    emit(info, as_json, f"wrote {file} ({info['episodes']} episodes, sha256 {info['sha256']})")


@dataset_app.command("import")
@cli_errors
def dataset_import(file: Path = typer.Argument(...), path: str = typer.Argument(..., metavar="PATH"),
                   as_json: bool = typer.Option(False, "--json")):
    """Verify a bundle (every file and chunk), then create the dataset at PATH."""
    from vmao_data.dataset_bundle import import_bundle

    ds = import_bundle(file, path)
    s = ds.summary(with_hash=True)
    emit(s, as_json, f"imported {file} -> {ds.location} ({s['episodes']} episodes, tags {', '.join(s['tags'])}, "
                     f"content {s['content_hash']})")


@dataset_app.command("verify-record")
@cli_errors
def dataset_verify_record(
    versions: Path = typer.Argument(..., metavar="datasets/NAME/versions.json", help="A record file."),
    tag: Optional[str] = typer.Option(None, help="Only this tag (default: every record in the file)."),
    workdir: Optional[Path] = typer.Option(None, help="Regenerate here and keep it (default: a scratch "
                                           "folder, removed afterwards)."),
    replace: bool = typer.Option(False, "--replace", help="Re-record: write the regenerated record over a "
                                 "different one."),
    as_json: bool = typer.Option(False, "--json"),
):
    """Regenerate a published version from its pipeline file and compare with its record, episode by
    episode (exit 1 on a mismatch, naming the episodes and fields that differ and by how much)."""
    import dataclasses

    from vmao_data.pipeline import verify_records

    with progress() as bar:
        results = verify_records(versions, tag=tag, workdir=workdir, replace=replace, progress=_stage_progress(bar))
    lines = []
    for r in results:
        lines.append(f"{r.summary} (regenerated from {r.pipeline} in {r.seconds:.0f} s)")
        lines += [f"  {d}" for d in r.differences]
    emit({"file": str(versions), "records": [dataclasses.asdict(r) for r in results]}, as_json, "\n".join(lines))
    if any(r.status == "mismatch" and not r.written for r in results):
        raise typer.Exit(1)


@app.command("scan")
@cli_errors
def scan_cmd(
    asset: str = typer.Option(..., help="Built asset name, e.g. pliers_a."),
    robot: str = typer.Option("sawyer", help="sawyer | panda."),
    arms: int = typer.Option(2, help="Number of arms: 2, or 3 for the three-part object."),
    seed: int = typer.Option(0, help="Scene seed (object pose, joints, goal)."),
    out: Path = typer.Option(Path("scan.npz"), help="Output npz."),
    rrd: Optional[Path] = typer.Option(None, help="Also write a Rerun recording (cloud and camera images)."),
    assets: Path = typer.Option(DEFAULT_ASSETS, help="Built assets folder."),
    points: int = typer.Option(8192, help="Points after farthest point sampling."),
    cameras: int = typer.Option(4, help="RGB-D cameras around the object."),
    width: int = typer.Option(640, help="Image width."),
    height: int = typer.Option(480, help="Image height."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
):
    """Multi-view RGB-D scan of a scene -> fused, labelled point cloud (npz), optionally a Rerun file."""
    from vmao_data.manifest import sha256_file
    from vmao_data.scan import ScanConfig, check_writable, scan_scene, write_rerun
    from vmao_data.scene import SceneConfig, build_scene

    check_writable(out)
    if rrd is not None:
        check_writable(rrd)
    scene = build_scene(SceneConfig(asset=asset, assets_dir=assets, robot=robot, n_arms=arms, seed=seed,
                                    n_cameras=cameras))
    scan = scan_scene(scene, ScanConfig(width=width, height=height, n_points=points, keep_images=rrd is not None))
    scan.save(out)
    if rrd is not None:
        write_rerun(scan, rrd)
    counts = {n: int((scan.part == i).sum()) for i, n in enumerate(scan.part_names)}
    result = {"out": str(out), "sha256": sha256_file(out), "rrd": str(rrd) if rrd else None, "asset": asset,
              "robot": robot, "arms": arms, "seed": seed, "points": int(len(scan.xyz)), "part_points": counts,
              "background_points": int((scan.part < 0).sum()), "mesh_points": int(scan.from_mesh.sum()),
              "affordance_points": int(scan.affordance.sum()),
              "timings_s": {k: round(v, 4) if isinstance(v, float) else v for k, v in scan.timings.items()}}
    emit(result, as_json, f"scan {asset} seed {seed}: {len(scan.xyz)} points -> {out} "
                          f"({scan.timings['total']:.2f} s: render {scan.timings['render']:.2f}, "
                          f"fuse {scan.timings['fuse']:.2f}, sample {scan.timings['sample']:.2f})")


@app.command("render-pose-data")
@cli_errors
def render_pose_data_cmd(
    asset: str = typer.Option(..., help="Built asset name, e.g. pliers_a."),
    out: Path = typer.Option(..., help="Output folder (BOP layout); rerun to resume."),
    images: int = typer.Option(100, help="Total number of frames."),
    robot: str = typer.Option("sawyer", help="sawyer | panda."),
    arms: int = typer.Option(2, help="Number of arms: 2, or 3 for the three-part object."),
    seed: int = typer.Option(0, help="Dataset seed (each frame draws from [seed, frame])."),
    assets: Path = typer.Option(DEFAULT_ASSETS, help="Built assets folder."),
    width: int = typer.Option(640, help="Image width."),
    height: int = typer.Option(480, help="Image height."),
    rgb_format: Optional[str] = typer.Option(None, help="jpg | png (default jpg: the toolkit's type for train_pbr)."),
    visib_delta: float = typer.Option(15.0, help="Visibility depth-test tolerance in mm (calc_gt_info.py's default)."),
    truncated_fraction: float = typer.Option(0.25, help="Share of views where the image border cuts the object."),
    bop_name: str = typer.Option("vmao", help="Dataset name for the BOP toolkit (dataset_params.py, $BOP_PATH/NAME)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
):
    """DenseFusion training data: RGB, depth, per-part masks and 6D poses in the BOP format."""
    from vmao_data.posedata import PoseDataConfig, render_pose_data
    from vmao_data.scene import SceneConfig

    cfg = PoseDataConfig(scene=SceneConfig(asset=asset, assets_dir=assets, robot=robot, n_arms=arms, seed=seed),
                         out=out, n_images=images, width=width, height=height, rgb_format=rgb_format,
                         visib_delta=visib_delta, truncated_fraction=truncated_fraction, bop_name=bop_name)
    with progress() as bar:
        task = bar.add_task(f"render-pose-data {asset}", total=max(images, 0))

        def on_frame(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        r = render_pose_data(cfg, on_frame=on_frame)
    result = {"out": str(r.out), "frames": r.frames, "rendered": r.rendered, "resumed_from": r.resumed_from,
              "seconds": round(r.seconds, 3), "obj_ids": r.obj_ids, "truncated": r.truncated, "asset": asset,
              "robot": robot, "seed": seed}
    emit(result, as_json, f"{r.rendered} frames rendered (from {r.resumed_from}), {r.frames} on disk in {r.out} "
                          f"({r.seconds:.1f} s; {r.truncated} instances cut by the image border)")


@app.command("train")
@cli_errors
def train_cmd(
    dataset: str = typer.Option(..., "--dataset", metavar="PATH@TAG", help="Frozen dataset version to train on."),
    out: Path = typer.Option(..., help="Run folder (runs/NAME); an existing run with the same config resumes."),
    model: str = typer.Option("cvae", help="cvae | top1."),
    steps: int = typer.Option(2000, help="Total training steps (a resumed run continues up to this)."),
    batch: int = typer.Option(8, help="Samples (episode, arm) per step."),
    seed: int = typer.Option(0, help="Seed for initialisation, batch order, latent noise and the split."),
    lr: float = typer.Option(1e-3, help="Adam learning rate."),
    sigma: float = typer.Option(0.02, help="Width (m) of the Gaussian contact labels."),
    val_fraction: float = typer.Option(0.2, help="Share of scenes held out for validation."),
    val_every: int = typer.Option(100, help="Steps between validations (and logged contact maps)."),
    checkpoint_every: int = typer.Option(100, help="Steps between checkpoints."),
    device: str = typer.Option("auto", help="auto | cpu | cuda."),
    allow_unfrozen: bool = typer.Option(False, "--allow-unfrozen",
                                        help="Allow a plain path or branch (not a tag): the run is not reproducible."),
    rrd: Optional[Path] = typer.Option(None, help="Rerun recording (default OUT/train.rrd)."),
    no_rrd: bool = typer.Option(False, "--no-rrd", help="Write no Rerun recording."),
    model_config: Optional[Path] = typer.Option(None, help="JSON file of ModelConfig fields (default: ModelConfig's; the paper's network read "
                                             "literally: {\"xyz_features\": false, \"contact_centroids\": false, "
                                             "\"latent_inject\": \"coarsest\", \"free_bits\": 0})."),
    rollout_every: int = typer.Option(0, help="Steps between closed-loop rollouts of the checkpoint (and at the "
                                              "end); 0: none."),
    rollout_episodes: int = typer.Option(2, help="Held-out scenes (episodes) per rollout."),
    rollout_seed: int = typer.Option(1000, help="Base seed of the rollout scenes (as evaluate's --seed)."),
    rollout_assets: Path = typer.Option(Path("out/assets"), help="Built assets folder holding the dataset's asset."),
    rollout_perception: str = typer.Option("estimated", help="Perception in rollouts: estimated | oracle "
                                                             "(as evaluate's --perception)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
):
    """Train the contact model (CVAE or Top-1) from a frozen dataset version, with checkpoints, rollouts and a Rerun log."""
    import os

    import icechunk

    from vmao_model.cvae import ModelConfig
    from vmao_model.train import TrainConfig, TrainError, train

    if "ICECHUNK_LOG" not in os.environ:
        icechunk.set_logs_filter("error")
    mc = ModelConfig()
    if model_config is not None:
        from vmao_model.checkpoint import model_config_from_dict

        try:
            mc = model_config_from_dict(json.loads(model_config.read_text()))
        except (OSError, json.JSONDecodeError) as e:
            raise TrainError(f"cannot read model config {model_config}: {e}") from None
    cfg = TrainConfig(dataset=dataset, out=out, model=model, steps=steps, batch=batch, seed=seed, lr=lr, sigma=sigma,
                      val_fraction=val_fraction, val_every=val_every, checkpoint_every=checkpoint_every,
                      allow_unfrozen=allow_unfrozen, device=device, rerun=not no_rrd, rrd=rrd, model_config=mc,
                      rollout_every=rollout_every, rollout_episodes=rollout_episodes, rollout_seed=rollout_seed,
                      rollout_assets=rollout_assets, rollout_perception=rollout_perception)
    with progress() as bar:
        task = bar.add_task(f"train {model}", total=steps)

        def on_step(step: int, total: int, losses: dict) -> None:
            loss = f" loss {losses['total']:.4f}" if losses else ""
            bar.update(task, completed=step, total=total, description=f"train {model}{loss}")

        r = train(cfg, on_step=on_step)
    result = r.to_dict()
    val = f", val {r.val['total']:.4f}" if r.val else ""
    last = r.rollouts[-1] if r.rollouts else None
    rollouts = (f"; rollout at step {last['step']}: {last['successes']}/{last['episodes']} succeeded"
                if last else "")
    emit(result, as_json, f"{r.out}: step {r.step} (from {r.resumed_from}) on {r.device}, loss "
                          f"{r.final.get('total', float('nan')):.4f}{val}{rollouts}; snapshot "
                          f"{r.dataset['snapshot_id']}; checkpoint {r.checkpoint}")


@app.command("evaluate")
@cli_errors
def evaluate_cmd(
    checkpoint: Path = typer.Option(..., help="Checkpoint file or run folder (its last checkpoint)."),
    asset: str = typer.Option(..., help="Built asset name."),
    robot: str = typer.Option("sawyer", help="sawyer | panda"),
    arms: int = typer.Option(2, help="Number of arms (one per part)."),
    order: str = typer.Option("sequential", help="sequential | parallel | sequential-parallel"),
    runs: int = typer.Option(50, help="Seeded runs."),
    seed: int = typer.Option(1000, help="Base seed of the runs."),
    attempts: int = typer.Option(5, help="Contact tuples executed per run while the first grasp cannot be "
                                 "planned (before anything moves); 3x as many draws a part are screened."),
    perception: str = typer.Option("estimated", help="estimated: part poses and joints from ICP on fresh scans, for "
                                                     "sampling and for the controller; oracle: the simulator's truth."),
    depth_noise: float = typer.Option(0.0, help="Gaussian noise on the scans' depth (standard deviation, metres)."),
    workers: int = typer.Option(1, help="Worker processes."),
    scan_points: int = typer.Option(2048, help="Scan points (as the model was trained)."),
    out: Path = typer.Option(Path("out/evaluation"), help="Output folder; cells accumulate into one table."),
    assets: Path = typer.Option(DEFAULT_ASSETS, help="Built assets folder."),
    as_json: bool = typer.Option(False, "--json"),
):
    """Closed-loop evaluation (scan, pose estimate, sample, plan, execute) in the paper's Table 1 layout."""
    import dataclasses

    from vmao_data.evaluate import EvaluateConfig, evaluate

    _check_order(order)
    cfg = EvaluateConfig(checkpoint=checkpoint, asset=asset, out=out, assets_dir=assets, robot=robot, arms=arms,
                         order=order, runs=runs, seed=seed, attempts=attempts, perception=perception,
                         depth_noise=depth_noise, workers=workers,
                         scan_points=scan_points)
    with progress() as bar:
        task = bar.add_task(f"evaluate {asset} {robot} {order}", total=runs)
        r = evaluate(cfg, on_run=lambda done, total: bar.update(task, completed=done))
    d = {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(r).items()}
    emit(d, as_json, f"{r.cell}: {r.successes}/{r.runs} = {100 * r.rate:.1f} % "
         f"[{100 * r.interval[0]:.1f}, {100 * r.interval[1]:.1f}]; table: {r.table_md}")


@app.command("table")
@cli_errors
def table_cmd(
    evaluation: Path = typer.Argument(..., metavar="EVALUATION_DIR", help="An evaluation folder (evaluate --out)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object (the files and the Markdown)."),
):
    """Table 1 in the paper's layout beside the paper's numbers: writes DIR/table1.md and DIR/table1.csv from the
    folder's current cells and prints the Markdown."""
    from vmao_data.paper_table import write_paper_table

    md, csv = write_paper_table(evaluation)
    text = md.read_text()
    emit({"table": str(md), "csv": str(csv), "markdown": text}, as_json, text.rstrip())


@app.command("view")
@cli_errors
def view_cmd(
    dataset: Optional[str] = typer.Option(None, "--dataset", metavar="PATH[@TAG]",
                                          help="Dataset version: with --episode one episode, with --cause the "
                                          "first episodes of a cause, alone the dataset overview."),
    episode: Optional[int] = typer.Option(None, "--episode", help="Episode id in --dataset."),
    cause: Optional[str] = typer.Option(None, "--cause", help="With --dataset: record the first --first episodes "
                                        "of this cause (e.g. arms_collided), one Rerun recording each."),
    first: int = typer.Option(4, "--first", help="How many episodes --cause records."),
    evaluation: Optional[Path] = typer.Option(None, "--evaluation", metavar="DIR",
                                              help="Evaluation folder (reads DIR/episodes/CELL/run_XXXX.json)."),
    run: Optional[int] = typer.Option(None, "--run", help="Run index in --evaluation."),
    cell: Optional[str] = typer.Option(None, "--cell", metavar="ROBOT__METHOD__ORDER__ASSET",
                                       help="Evaluation cell, when several hold the run."),
    checkpoint: Optional[Path] = typer.Option(None, help="Model checkpoint (.pt or run folder): log its "
                                              "per-finger contact probability on the scan."),
    save: Optional[Path] = typer.Option(None, "--save", metavar="FILE.rrd",
                                        help="Write a Rerun recording (default: spawn the Rerun viewer)."),
    assets: Optional[Path] = typer.Option(None, help="Built assets folder (default: the run file's, else "
                                          f"{DEFAULT_ASSETS})."),
    hz: float = typer.Option(10.0, "--hz", help="Scene samples (body poses, plots) per simulated second."),
    video_fps: float = typer.Option(2.0, "--video-fps", help="Video frames per simulated second (0: no video)."),
    video_views: str = typer.Option("front,top", "--video-views", help="Video viewpoints, comma-separated (front, "
                                    "top)."),
    mesh_voxel: float = typer.Option(0.005, "--mesh-voxel", metavar="M", help="Visual meshes above 2,000 triangles "
                                     "merged by vertex clustering at M metres (0: MuJoCo's meshes exact, ~3x larger)."),
    no_replay: bool = typer.Option(False, "--no-replay", help="Do not run the episode again (no trajectory, "
                                   "no replay check)."),
    samples: int = typer.Option(8, help="Contact tuples sampled from --checkpoint's model (0: none)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
):
    """Audit episodes in Rerun: one episode replayed (robots, fingers and parts in 3D, video, phases, plots, the
    failure), the first episodes of a cause, or a dataset overview (contact tuples by outcome, causes)."""
    from vmao_data.view import ViewConfig, overview, view, view_cause

    _dataset_logs()
    cfg = ViewConfig(dataset=dataset, episode=episode, cause=cause, first=first, evaluation=evaluation, run=run,
                     cell=cell, checkpoint=checkpoint, save=save, assets_dir=assets, hz=hz, video_fps=video_fps,
                     video_views=tuple(v.strip() for v in video_views.split(",") if v.strip()), mesh_voxel=mesh_voxel,
                     replay=not no_replay, samples=samples)
    if dataset is not None and evaluation is None and episode is None:
        if cause is None:
            r = overview(cfg)
            emit(r.to_dict(), as_json, f"{r.dataset['location']}@{r.dataset['ref']}: {r.episodes} contact tuples, "
                 + ", ".join(f"{k} {v}" for k, v in r.causes.items() if v) + f" -> {r.rrd or 'Rerun viewer'}")
            return
        with err.status(f"replaying the first {first} {cause} episodes") if err.is_terminal else _nullcontext():
            r = view_cause(cfg)
        emit(r.to_dict(), as_json, f"{cause}: episodes {', '.join(map(str, r.episodes))} -> {r.rrd or 'Rerun viewer'}")
        return
    if cause is not None:
        raise VmaoError("--cause takes --dataset PATH[@TAG] without --episode")
    with err.status("replaying the episode") if err.is_terminal and not no_replay else _nullcontext():
        r = view(cfg)
    out = r.to_dict()
    if r.cause_matches is False:
        err.print(f"warning: the replay differs from the stored episode: stored {r.stored['cause']}, replayed "
                  f"{r.replayed['cause']}", highlight=False)
    where = (f"episode {r.episode['episode_id']} of {r.episode['dataset']}@{r.episode['ref']}" if r.source == "dataset"
             else f"run {r.episode['run']} of {r.episode['evaluation']}")
    replay = "not replayed" if r.replayed is None else \
        f"replayed {r.replayed['cause']} ({'matches' if r.cause_matches else 'DIFFERS'})"
    emit(out, as_json, f"{where}: stored {r.stored['cause']}, {replay} -> {r.rrd or 'Rerun viewer'}")


@app.command("run")
@cli_errors
def run_cmd(
    pipeline: Path = typer.Argument(..., help="Pipeline file (pipelines/NAME.toml)."),
    workdir: Optional[Path] = typer.Option(None, help="Work folder (default: the file's, or out/pipelines/NAME)."),
    force: bool = typer.Option(False, help="Recompute every stage even if its inputs are unchanged."),
    record: bool = typer.Option(False, "--record", help="Write the record of a published version where none "
                                "exists (a run only compares with records otherwise)."),
    replace_record: bool = typer.Option(False, "--replace-record", help="Write the record even over a "
                                        "different one for the same tag."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object (all stage outputs)."),
):
    """Run a staged pipeline file; stages whose inputs (settings, upstream outputs, code) are unchanged are skipped."""
    import dataclasses

    from vmao_data.pipeline import PipelineConfig, run_pipeline

    _dataset_logs()
    mode = "replace" if replace_record else "write" if record else "compare"
    with progress() as bar:
        reports = run_pipeline(PipelineConfig(file=pipeline, workdir=workdir, force=force, record=mode),
                               _stage_progress(bar))
    out = {"pipeline": str(pipeline), "stages": [dataclasses.asdict(r) for r in reports]}
    emit(out, as_json, _stage_table(reports))


def _stage_progress(bar: Progress):
    """A pipeline Progress drawing one bar per stage (its own total), with a line when it ends."""
    from vmao_data.pipeline import Progress as PipelineProgress

    tasks: dict = {}

    def stage(i: int, kind: str, status: str, reason: str) -> None:
        if status == "start":
            tasks["current"] = bar.add_task(f"stage {i} {kind}", total=None)
            if bar.disable:  # no bars (a log, not a terminal): a line when the stage starts too
                bar.console.print(f"stage {i} {kind} ...", highlight=False, markup=False)
            return
        task = tasks.pop("current")
        total = bar.tasks[task].total or 1
        bar.update(task, total=total, completed=total, description=f"stage {i} {kind}: {status}")
        bar.console.print(f"stage {i} {kind}: {status} ({reason})", highlight=False, markup=False, soft_wrap=True)

    def advance(done: int, total: int | None) -> None:
        if "current" in tasks:
            bar.update(tasks["current"], completed=done, total=total)

    return PipelineProgress(stage, advance)


def _stage_table(reports) -> str:
    """The closing table: stage, status, what it made, where, its key figure, how to open it."""
    head = ("stage", "status", "made", "where", "key figure", "open with")
    rows = [(f"{r.index} {r.kind}", r.status, r.summary["made"], r.summary["where"], r.summary["figure"],
             r.summary["open"]) for r in reports]
    widths = [max(len(str(row[k])) for row in [head, *rows]) for k in range(len(head))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(row, widths)).rstrip() for row in [head, *rows]]
    for r in reports:  # a record that does not match is spelled out below the table
        rec = r.outputs.get("record")
        if rec and rec["status"] == "mismatch":
            lines += ["", rec["summary"], *(f"  {d}" for d in rec["differences"])]
    return "\n".join(lines)


@app.command("explore")
@cli_errors
def explore_cmd(
    dataset: str = typer.Option(..., help="Dataset location: a folder, or s3://bucket/prefix (AWS_* env)."),
    asset: str = typer.Option(..., help="Built asset name."),
    robot: str = typer.Option("sawyer", help="sawyer | panda"),
    arms: int = typer.Option(2, help="Number of arms (one per part)."),
    order: str = typer.Option("sequential", help="sequential | parallel | sequential-parallel"),
    successes: int = typer.Option(16, help="Stop after this many explored successes."),
    max_trials: Optional[int] = typer.Option(None, help="Trial budget (default 10 x successes)."),
    radius: float = typer.Option(0.01, help="Algorithm 1's neighbourhood radius r (m)."),
    workers: int = typer.Option(1, help="Worker processes (local), or CPUs of the local Ray cluster."),
    backend: str = typer.Option("local", help="local | ray"),
    ray_address: Optional[str] = typer.Option(None, help="With --backend ray: join this running cluster "
                                              "(HOST:PORT of `ray start --head`, or 'auto'); default: a local one."),
    batch_size: int = typer.Option(8, help="Trials per round = per commit."),
    scan_points: int = typer.Option(2048, help="Points per stored scan."),
    scan_width: int = typer.Option(320, help="Scan camera image width."),
    scan_height: int = typer.Option(240, help="Scan camera image height."),
    seed: int = typer.Option(0),
    resume: bool = typer.Option(False, help="Continue an interrupted run with the same config."),
    assets: Path = typer.Option(DEFAULT_ASSETS, help="Built assets folder."),
    progress_every: float = typer.Option(30.0, min=0.0, help="Seconds between progress lines when stderr is "
                                         "not a terminal (a log); 0: a line per round."),
    as_json: bool = typer.Option(False, "--json"),
):
    """Algorithm 1: explore contact tuples around the seed demos, record every trial in a dataset."""
    from vmao_data.explore import ExploreConfig, explore

    _dataset_logs()
    if ray_address and backend != "ray":
        raise VmaoError("--ray-address needs --backend ray")
    cfg = ExploreConfig(dataset=dataset, asset=asset, assets_dir=assets, robot=robot, arms=arms, order=order,
                        successes=successes, max_trials=max_trials, radius=radius, seed=seed, workers=workers,
                        backend=backend, ray_address=ray_address, batch_size=batch_size, scan_points=scan_points,
                        scan_width=scan_width, scan_height=scan_height, resume=resume)
    with progress() as bar:
        r = explore(cfg, on_round=_explore_progress(bar, progress_every))
    out = dataclasses_asdict(r)
    emit(out, as_json, f"{r.dataset}: {r.episodes} episodes, {r.successes} successes "
         f"({r.trials_run} trials now, {r.wall_seconds:.1f} s; snapshot {r.snapshot_id})")


def _explore_progress(bar: Progress, every: float):
    """on_round for explore: a bar (trials done, successes, rate, ETA) on a terminal; otherwise a line
    at most every ``every`` seconds, and one at the end of the budget or of the wanted successes."""
    import time

    state: dict = {"task": None, "last": -float("inf")}

    def on_round(p) -> None:
        eta = "?" if p.eta_seconds is None else _duration(p.eta_seconds)
        text = (f"explore: {p.trials_done}/{p.budget} trials, {p.successes}/{p.successes_wanted} successes, "
                f"{p.rate * 60:.1f} trials/min, ETA {eta}")
        if state["task"] is None:
            state["task"] = bar.add_task(text, total=p.budget, completed=p.trials_done)
        bar.update(state["task"], completed=p.trials_done, description=text)
        end = p.trials_done >= p.budget or p.successes >= p.successes_wanted
        if bar.disable and p.trials_run and (end or time.monotonic() - state["last"] >= every):
            state["last"] = time.monotonic()
            bar.console.print(text, highlight=False, markup=False, soft_wrap=True)

    return on_round


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def dataclasses_asdict(obj) -> dict:
    import dataclasses

    return dataclasses.asdict(obj)


@app.command("execute")
@cli_errors
def execute_cmd(
    asset: str = typer.Option(..., help="Built asset name."),
    robot: str = typer.Option("sawyer", help="sawyer | panda"),
    arms: int = typer.Option(2, help="Number of arms (one per part)."),
    order: str = typer.Option("sequential", help="sequential | parallel | sequential-parallel"),
    seed: int = typer.Option(0, help="Scene and episode seed."),
    contacts: str = typer.Option("demo", help="'demo' (the asset's seed demos) or a JSON file."),
    demo: Optional[int] = typer.Option(None, help="Which seed demo of each part (default: the seed, cyclically)."),
    assets: Path = typer.Option(DEFAULT_ASSETS, help="Built assets folder."),
    rrd: Optional[Path] = typer.Option(None, help="Write the episode to this Rerun .rrd file."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
):
    """Run one manipulation episode (grasp, OCAO move) and report its outcome."""
    from vmao_data.control import EpisodeConfig
    from vmao_data.execute import ExecuteConfig, execute
    from vmao_data.scene import SceneConfig

    _check_order(order)
    cfg = ExecuteConfig(scene=SceneConfig(asset=asset, assets_dir=assets, robot=robot, n_arms=arms, seed=seed),
                        episode=EpisodeConfig(order=order, seed=seed), contacts=contacts,
                        demo_choice=seed if demo is None else demo, rrd=rrd)
    with err.status(f"executing {asset} with {arms} x {robot}, {order}, seed {seed}") if err.is_terminal \
            else _nullcontext():
        result = execute(cfg)
    s = result.summary()
    if rrd is not None:
        s["rrd"] = str(rrd)
    emit(s, as_json, f"{'success' if s['success'] else s['cause']}: {s['detail'] or 'within tolerance'} "
         f"({s['sim_seconds']} s simulated, {s['wall_seconds']} s wall)")


def _nullcontext():
    import contextlib

    return contextlib.nullcontext()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
