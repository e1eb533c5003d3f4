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
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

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
    return Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    TimeElapsedColumn(), console=err, transient=False, disable=not err.is_terminal)


def _split(values: list[str] | None) -> tuple[str, ...]:
    return tuple(v for item in (values or []) for v in item.split(",") if v)


@app.command("build-assets")
@cli_errors
def build_assets_cmd(
    out: Path = typer.Option(DEFAULT_ASSETS, help="Output folder; one subfolder per object."),
    partnet_root: Optional[Path] = typer.Option(None, help="Folder of PartNet-Mobility objects (DIR/ID/)."),
    ids: Optional[list[str]] = typer.Option(None, help="PartNet-Mobility ids (repeat or comma-separate)."),
    catalog: Optional[list[str]] = typer.Option(None, help="Built-in catalog objects (default: all)."),
    points_per_part: int = typer.Option(2048, min=16, help="Canonical cloud points per part."),
    real_size: Optional[float] = typer.Option(None, min=0.001, help="Longest extent in metres (override)."),
    seed: int = typer.Option(0, help="Seed for point sampling and decomposition."),
    force: bool = typer.Option(False, help="Replace an existing different build."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
):
    """PartNet-Mobility folders (or the built-in catalog) -> MuJoCo assets with manifests."""
    from vmao_data.assets import AssetsConfig, build_assets
    from vmao_data.catalog import CATALOG_NAMES

    cfg = AssetsConfig(out=out, partnet_root=partnet_root, ids=_split(ids), catalog=_split(catalog),
                       points_per_part=points_per_part, real_size_m=real_size, seed=seed, force=force)
    total = len(cfg.ids) if cfg.ids else len(cfg.catalog or CATALOG_NAMES)
    with progress() as bar:
        task = bar.add_task("build-assets", total=total)
        started = []

        def on_object(name: str) -> None:
            if started:
                bar.advance(task)
            started.append(name)
            bar.update(task, description=f"build-assets {name}")

        records = build_assets(cfg, on_object=on_object)
        bar.update(task, completed=total, description="build-assets")
    result = {"out": str(out), "assets": [
        {"name": r.name, "path": str(r.path), "status": r.status, "build_id": r.build_id,
         "seconds": round(r.seconds, 3), "decomposition_seconds": round(r.decomposition_seconds, 3)}
        for r in records]}
    emit(result, as_json, "\n".join(f"{r.status:9s} {r.name:14s} {r.path}  ({r.seconds:.1f} s)" for r in records))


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
                 build_id=manifest["build_id"], repairs=manifest["repairs"])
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


def main() -> None:
    app()


if __name__ == "__main__":
    main()
