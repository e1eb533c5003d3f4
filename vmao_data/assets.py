"""Asset stage: PartNet-Mobility object folders (real or the built-in catalog) -> MuJoCo assets.

``build_batch(AssetsConfig) -> BuildSummary`` builds every requested object — the named ``ids``, every
object folder under ``partnet_root`` when no ids are given, or the catalog — in ``workers``
processes. One bad object never stops the batch: it is reported as refused with its one-line
reason. ``build_assets`` is the strict form for library callers: it raises on the first refusal,
after the batch. Per object, ``OUT/NAME/`` holds:

- ``NAME.xml``      MJCF: free root part, jointed child parts, merged visual meshes with materials,
                    CoACD collision hulls (friction 0.65, pyramidal cone), inertia, a ``home`` key;
- ``meshes/``       ``LINK_visual_K.obj`` (one per link and material), ``LINK_collision_K.obj``;
- ``points.npz``    canonical per-part clouds in each part's body frame: ``xyz [P,3] f4``,
                    ``rgb [P,3] u1``, ``normal [P,3] f4``, ``part [P] i2`` (index into
                    ``asset.json`` parts), ``affordance [P] bool``;
- ``asset.json``    parts, joints and ranges, dependency tree, scale, affordance rule, seed demos;
- ``source/``       catalog objects only: the generated PartNet-Mobility folder that was converted;
- ``manifest.json`` sha256 of every input and output, converter version, parameters, repairs;
- ``check.json``    the simulation check (:mod:`vmao_data.asset_check`): measured figures, not hashed.

Each object is built in a temporary folder and moved into place, so a failure leaves nothing.
An object whose inputs, parameters and converter match an intact earlier build is ``unchanged``.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import shutil
import tempfile
import time
from pathlib import Path
from typing import Callable

import mujoco
import trimesh

from vmao_data import __version__
from vmao_data.asset_check import CheckConfig, check_asset
from vmao_data.catalog import write_catalog
from vmao_data.convert import ConvertOptions, convert_object
from vmao_data.errors import AssetError
from vmao_data.manifest import dumps_canonical, sha256_file, sha256_tree, write_json
from vmao_data.meshes import DecompositionParams
from vmao_data.partnet import read_partnet_folder
from vmao_data.workers import process_pool

CONVERTER_VERSION = "9"
NOT_HASHED = ("manifest.json", "check.json")


@dataclasses.dataclass(frozen=True)
class AssetsConfig:
    """What to build and how. No ``ids`` and no ``partnet_root``: the built-in catalog; a
    ``partnet_root`` without ``ids``: every object folder under it."""

    out: Path = Path("out/assets")
    partnet_root: Path | None = None
    ids: tuple[str, ...] = ()
    catalog: tuple[str, ...] = ()  # subset of the catalog (default all)
    catalog_seed: int = 0
    points_per_part: int = 2048
    real_size_m: float | None = None  # override of the longest extent, metres
    decomposition: DecompositionParams = DecompositionParams()
    seed: int = 0
    force: bool = False  # replace an existing, different build
    workers: int = 1  # processes building objects side by side
    check: bool = True  # run the simulation check on every built object


@dataclasses.dataclass
class AssetRecord:
    name: str
    path: Path
    status: str  # built | unchanged | replaced | refused
    build_id: str
    seconds: float
    decomposition_seconds: float
    reason: str = ""  # refused: the one-line error
    stage_seconds: dict = dataclasses.field(default_factory=dict)  # read, decomposition, mjcf, points, check
    check: dict | None = None  # the simulation check (check.json), None when not run

    @property
    def check_failed(self) -> bool:
        return self.check is not None and not self.check["ok"]


@dataclasses.dataclass
class BuildSummary:
    out: Path
    records: list[AssetRecord]

    def count(self, status: str) -> int:
        return sum(r.status == status for r in self.records)

    @property
    def refused(self) -> list[AssetRecord]:
        return [r for r in self.records if r.status == "refused"]

    @property
    def check_failures(self) -> list[AssetRecord]:
        return [r for r in self.records if r.check_failed]

    @property
    def ok(self) -> bool:
        return not self.refused and not self.check_failures

    def to_dict(self) -> dict:
        return {"out": str(self.out), "ok": self.ok,
                "counts": {s: self.count(s) for s in ("built", "replaced", "unchanged", "refused")},
                "check_failed": [r.name for r in self.check_failures],
                "refused": {r.name: r.reason for r in self.refused},
                "assets": [_record_dict(r) for r in self.records]}


def _record_dict(r: AssetRecord) -> dict:
    d = {"name": r.name, "path": str(r.path), "status": r.status, "build_id": r.build_id,
         "seconds": round(r.seconds, 3), "decomposition_seconds": round(r.decomposition_seconds, 3),
         "stage_seconds": {k: round(v, 3) for k, v in r.stage_seconds.items()}}
    if r.reason:
        d["reason"] = r.reason
    if r.check is not None:
        d["check"] = r.check
    return d


def _params(cfg: AssetsConfig) -> dict:
    return {"points_per_part": cfg.points_per_part, "real_size_m": cfg.real_size_m, "seed": cfg.seed,
            "decomposition": dataclasses.asdict(cfg.decomposition), "catalog_seed": cfg.catalog_seed}


def _object_order(name: str) -> tuple:
    return (0, int(name), "") if name.isdigit() else (1, 0, name)


def jobs(cfg: AssetsConfig) -> list[tuple[str, Path | None]]:
    """(name, source folder or None for a catalog object) for every object the config asks for."""
    if cfg.ids and cfg.partnet_root is None:
        raise AssetError("--ids needs --partnet-root")
    if cfg.partnet_root is not None:
        root = Path(cfg.partnet_root)
        if not root.is_dir():
            raise AssetError(f"{root}: no such PartNet-Mobility folder")
        if not cfg.ids:
            names = sorted((p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")),
                           key=_object_order)
            if not names:
                raise AssetError(f"{root}: holds no object folders")
            return [(n, root / n) for n in names]
        for i in cfg.ids:
            if not (root / str(i)).is_dir():
                raise AssetError(f"unknown PartNet-Mobility id {i!r}: no folder {root / str(i)}")
        return [(str(i), root / str(i)) for i in cfg.ids]
    from vmao_data.catalog import CATALOG_NAMES

    names = cfg.catalog or CATALOG_NAMES
    for n in names:
        if n not in CATALOG_NAMES:
            raise AssetError(f"unknown catalog object {n!r}; known: {', '.join(CATALOG_NAMES)}")
    return [(n, None) for n in names]


def build_batch(cfg: AssetsConfig, on_done: Callable[[AssetRecord], None] | None = None) -> BuildSummary:
    """Build every requested object; ``on_done(record)`` is called as each one finishes.
    Raises only for a config that names nothing buildable (an unknown id, a missing root)."""
    todo = jobs(cfg)
    if cfg.workers < 1:
        raise AssetError("--workers must be >= 1")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    done: dict[str, AssetRecord] = {}

    def finish(r: AssetRecord) -> None:
        done[r.name] = r
        if on_done:
            on_done(r)

    if cfg.workers == 1 or len(todo) == 1:
        for name, folder in todo:
            finish(_build_guarded(name, folder, out, cfg))
    else:
        with process_pool(min(cfg.workers, len(todo))) as ex:  # spawn: see vmao_data.workers
            futures = {ex.submit(_build_guarded, name, folder, out, cfg): name for name, folder in todo}
            for fut in concurrent.futures.as_completed(futures):
                try:
                    finish(fut.result())
                except concurrent.futures.process.BrokenProcessPool as e:  # a worker died (native crash)
                    name = futures[fut]
                    finish(AssetRecord(name, out / name, "refused", "", 0.0, 0.0,
                                       reason=f"{name}: the worker process building it died ({e})"))
    return BuildSummary(out, [done[name] for name, _ in todo])


def build_assets(cfg: AssetsConfig, on_done: Callable[[AssetRecord], None] | None = None) -> list[AssetRecord]:
    """Like :func:`build_batch`, but raises :class:`AssetError` with the first refusal's reason."""
    summary = build_batch(cfg, on_done)
    if summary.refused:
        raise AssetError(summary.refused[0].reason)
    return summary.records


def _build_guarded(name: str, source: Path | None, out: Path, cfg: AssetsConfig) -> AssetRecord:
    """:func:`build_one` that turns any error into a refused record (runs in worker processes).
    BLAS runs single-threaded so the bytes do not depend on the worker count."""
    from threadpoolctl import threadpool_limits

    t0 = time.perf_counter()
    try:
        with threadpool_limits(limits=1):
            return build_one(name, source, out, cfg)
    except AssetError as e:
        reason = str(e)
    except Exception as e:  # noqa: BLE001 - a bug or a library failure must not stop the batch either
        reason = f"{name}: unexpected {type(e).__name__} while converting: {e}"
    return AssetRecord(name, out / name, "refused", "", time.perf_counter() - t0, 0.0, reason=reason)


def _build_id(inputs: dict[str, str], params: dict) -> str:
    blob = dumps_canonical({"converter": CONVERTER_VERSION, "inputs": inputs, "params": params})
    return hashlib.sha256(blob.encode()).hexdigest()


def build_one(name: str, source: Path | None, out: Path, cfg: AssetsConfig) -> AssetRecord:
    """Build one object into ``out/name`` atomically. ``source`` None: the catalog object ``name``."""
    t0 = time.perf_counter()
    final = out / name
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-", dir=out))
    try:
        if source is None:
            write_catalog(tmp, [name], seed=cfg.catalog_seed)
            (tmp / name).rename(tmp / "source")
            source = tmp / "source"
        obj = read_partnet_folder(source)
        inputs = {p.relative_to(source).as_posix(): sha256_file(p) for p in sorted(obj.input_files)}
        params = _params(cfg)
        build_id = _build_id(inputs, params)
        status = "built"
        if final.exists():
            old = _read_json(final / "manifest.json")
            if old is not None and old.get("build_id") == build_id and _outputs_intact(final, old):
                shutil.rmtree(tmp)
                check = _read_json(final / "check.json")
                stages = {}
                if check is None and cfg.check:
                    t = time.perf_counter()
                    check = check_asset(final, CheckConfig(seed=cfg.seed))
                    write_json(final / "check.json", check)
                    stages["check"] = time.perf_counter() - t
                return AssetRecord(name, final, "unchanged", build_id, time.perf_counter() - t0, 0.0,
                                   stage_seconds=stages, check=check)
            if not cfg.force:
                raise AssetError(f"{final} already holds a different build of {name!r} "
                                 "(other inputs, parameters or converter); use --force or another --out")
            status = "replaced"
        stages = convert_object(name, obj, tmp, ConvertOptions(cfg.points_per_part, cfg.real_size_m,
                                                               cfg.decomposition, cfg.seed))
        outputs = sha256_tree(tmp, exclude=NOT_HASHED)
        outputs = {k: v for k, v in outputs.items() if not k.startswith("source/")}
        write_json(tmp / "manifest.json", {
            "asset": name,
            "build_id": build_id,
            "converter": {"name": "vmao_data.assets", "version": CONVERTER_VERSION, "package_version": __version__,
                          "mujoco": mujoco.__version__, "trimesh": trimesh.__version__},
            "params": params,
            "source": {"kind": "catalog" if source == tmp / "source" else "partnet", "folder": source.name,
                       "category": obj.category, "anno_id": str(obj.meta.get("anno_id", "")),
                       "model_id": str(obj.meta.get("model_id", ""))},
            "inputs": inputs,
            "outputs": outputs,
            "repairs": [dataclasses.asdict(r) for r in obj.repairs],
            "notes": obj.notes,
        })
        check = None
        if cfg.check:
            t = time.perf_counter()
            check = check_asset(tmp, CheckConfig(seed=cfg.seed))
            write_json(tmp / "check.json", check)
            stages["check"] = time.perf_counter() - t
        if status == "replaced":
            trash = Path(tempfile.mkdtemp(prefix=f".{name}.old-", dir=out))
            final.rename(trash / name)
            tmp.rename(final)
            shutil.rmtree(trash)
        else:
            tmp.rename(final)
        return AssetRecord(name, final, status, build_id, time.perf_counter() - t0, stages["decomposition"],
                           stage_seconds=stages, check=check)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _outputs_intact(folder: Path, manifest: dict) -> bool:
    for rel, sha in manifest.get("outputs", {}).items():
        p = folder / rel
        if not p.is_file() or sha256_file(p) != sha:
            return False
    return True


def load_asset(assets_dir: Path, name: str) -> dict:
    """The ``asset.json`` of a built asset, with ``dir`` added. Raises on an unknown or broken asset."""
    folder = Path(assets_dir) / name
    if not (folder / "asset.json").is_file():
        known = list_assets(assets_dir)
        raise AssetError(f"unknown asset {name!r} in {assets_dir}" + (f"; built: {', '.join(known)}" if known
                                                                       else "; run `vmao-data build-assets`"))
    info = json.loads((folder / "asset.json").read_text())
    info["dir"] = str(folder)
    return info


def list_assets(assets_dir: Path) -> list[str]:
    d = Path(assets_dir)
    # Hidden folders are builds in progress (or left by a killed one), not assets.
    return sorted(p.name for p in d.iterdir() if not p.name.startswith(".") and (p / "asset.json").is_file()) \
        if d.is_dir() else []
