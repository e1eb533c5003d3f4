"""Episode tables (Parquet) and shareable bundles of one dataset version.

A bundle is an uncompressed tar (chunks are already zstd-compressed) holding

- ``vmao-bundle.json``: format, the exported tag and its source snapshot, content hash, config,
  episode count, and the sha256 of every other member;
- ``repo/``: a fresh Icechunk repository holding only that version (one commit whose metadata
  carries the source's full commit history), tagged with the same name.

Import checks every member against the manifest while extracting into a temporary folder, then
opens the extracted dataset, verifies every chunk and compares the content hash; only then is it
moved (local) or copied (object storage) into place. A bad bundle leaves nothing behind.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import shutil
import tarfile
import tempfile
from pathlib import Path

import numpy as np

from vmao_data.dataset import (BRANCH, CAUSES, FORMAT, SCHEMA_VERSION, CorruptDatasetError, Dataset, DatasetError,
                               create_dataset, id_ranges, open_dataset)
from vmao_data.manifest import dumps_canonical, sha256_tree

BUNDLE_FORMAT = "vmao.dataset-bundle"
BUNDLE_VERSION = 1
MANIFEST = "vmao-bundle.json"


class BundleError(DatasetError):
    """A bundle that is not a vmao bundle, or whose contents do not match its manifest."""


# ---------------------------------------------------------------- episode table


def episode_table(ds: Dataset):
    """One row per episode: ids, outcome, contacts (flattened), final errors, timings."""
    import pyarrow as pa

    b = ds.read_block(0, len(ds), ("episode_id", "seed", "success", "cause", "contact_part", "contact_index",
                                   "contact_scan", "contact_points", "scans_taken", "part_errors", "sim_steps",
                                   "sim_seconds", "plan_seconds", "wall_seconds"))
    cols: dict[str, object] = {"episode_id": b["episode_id"], "seed": b["seed"], "success": b["success"],
                               "cause": pa.array([CAUSES[int(c)] for c in b["cause"]], pa.string()),
                               "cause_code": b["cause"], "scans_taken": b["scans_taken"]}
    cfg = ds.config
    for a in range(cfg.arms):
        cols[f"contact_part_arm{a}"] = b["contact_part"][:, a]
        cols[f"contact_scan_arm{a}"] = b["contact_scan"][:, a]  # the scan its contact indices point into
        for f in range(2):
            cols[f"contact_index_arm{a}_f{f + 1}"] = b["contact_index"][:, a, f]
            for x, axis in enumerate("xyz"):
                cols[f"contact_arm{a}_f{f + 1}_{axis}"] = b["contact_points"][:, a, f, x]
    for p in range(cfg.parts):
        cols[f"pos_error_part{p}"] = b["part_errors"][:, p, 0]
        cols[f"rot_error_part{p}"] = b["part_errors"][:, p, 1]
    errors = b["part_errors"].reshape(len(ds), cfg.parts, 2)
    cols["max_pos_error"] = errors[:, :, 0].max(axis=1) if len(ds) else np.zeros(0)
    cols["max_rot_error"] = errors[:, :, 1].max(axis=1) if len(ds) else np.zeros(0)
    for name in ("sim_steps", "sim_seconds", "plan_seconds", "wall_seconds"):
        cols[name] = b[name]
    table = pa.table({k: v if isinstance(v, pa.Array) else pa.array(np.asarray(v)) for k, v in cols.items()})
    meta = {"location": ds.location, "ref": ds.ref, "snapshot_id": ds.snapshot_id, "format": FORMAT,
            "schema_version": SCHEMA_VERSION, "config": ds.config.to_dict(), "causes": list(CAUSES)}
    return table.replace_schema_metadata({"vmao": json.dumps(meta, sort_keys=True)})


def write_index(ds: Dataset, out: str | os.PathLike):
    """Write :func:`episode_table` to a Parquet file (atomically); returns the table."""
    import pyarrow.parquet as pq

    out = Path(out)
    table = episode_table(ds)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        pq.write_table(table, tmp)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return table


# ---------------------------------------------------------------- export


def export_bundle(ds: Dataset, tag: str, file: str | os.PathLike) -> dict:
    """Write version ``tag`` of ``ds`` into one bundle file; refuses an existing file or a corrupt source."""
    file = Path(file)
    if tag not in ds.tags():
        raise DatasetError(f"unknown tag {tag!r} in dataset {ds.location} (tags: {', '.join(ds.tags()) or 'none'}); "
                           f"export shares frozen versions only")
    if file.exists():
        raise BundleError(f"{file} already exists")
    src = ds.at(tag)
    report = src.verify()
    if not report.ok:
        raise CorruptDatasetError(f"dataset {ds.location}@{tag}: {report.summary()}")
    history = [dataclasses.asdict(c) for c in src.log()]
    file.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{file.name}.", dir=file.parent) as tmp:
        repo = Path(tmp) / "repo"
        dst = create_dataset(repo, src.config)
        dst.copy_version(src, f"export {ds.location}@{tag} ({len(src)} episodes)",
                      {"action": "export", "source": {"location": ds.location, "tag": tag,
                                                      "snapshot_id": src.snapshot_id},
                       "content_hash": report.content_hash, "episodes": len(src),
                       "episode_ids": id_ranges(src.episode_ids()), "history": history})
        dst.tag(tag)
        files = {f"repo/{k}": v for k, v in sha256_tree(repo).items()}
        manifest = {"format": BUNDLE_FORMAT, "bundle_version": BUNDLE_VERSION, "schema_version": SCHEMA_VERSION,
                    "tag": tag, "source": {"location": ds.location, "snapshot_id": src.snapshot_id},
                    "snapshot_id": dst.snapshot_id, "content_hash": report.content_hash, "episodes": len(src),
                    "config": src.config.to_dict(), "files": files}
        part = Path(tmp) / "bundle.tar"
        with tarfile.open(part, "w", format=tarfile.PAX_FORMAT) as tar:
            _add(tar, MANIFEST, dumps_canonical(manifest).encode())
            for name in sorted(files):
                _add(tar, name, (Path(tmp) / name).read_bytes())
        os.replace(part, file)
    h = hashlib.sha256(file.read_bytes()).hexdigest()
    return {"file": str(file), "sha256": h, "tag": tag, "snapshot_id": src.snapshot_id,
            "content_hash": report.content_hash, "episodes": len(src), "files": len(files)}


def _add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = len(data), 0, 0o644
    tar.addfile(info, io.BytesIO(data))


# ---------------------------------------------------------------- import


def _read_manifest(tar: tarfile.TarFile, file: Path) -> dict:
    try:
        member = tar.getmember(MANIFEST)
        manifest = json.loads(tar.extractfile(member).read())
    except (KeyError, AttributeError, ValueError):
        raise BundleError(f"{file} is not a vmao dataset bundle (no readable {MANIFEST})") from None
    if manifest.get("format") != BUNDLE_FORMAT or not isinstance(manifest.get("files"), dict):
        raise BundleError(f"{file} is not a vmao dataset bundle ({MANIFEST} has format {manifest.get('format')!r})")
    if manifest.get("bundle_version") != BUNDLE_VERSION:
        raise BundleError(f"{file}: bundle_version {manifest.get('bundle_version')} is not supported")
    return manifest


def _extract_checked(tar: tarfile.TarFile, manifest: dict, root: Path, file: Path) -> None:
    """Extract ``repo/`` members into ``root`` while checking each against the manifest."""
    expected, seen = manifest["files"], set()
    for m in tar.getmembers():
        if m.name == MANIFEST:
            continue
        parts = Path(m.name).parts
        if not m.isfile() or m.name.startswith("/") or ".." in parts or parts[:1] != ("repo",):
            raise BundleError(f"tampered bundle {file}: unexpected member {m.name!r}")
        if m.name not in expected:
            raise BundleError(f"tampered bundle {file}: member {m.name!r} is not in its manifest")
        data = tar.extractfile(m).read()
        if hashlib.sha256(data).hexdigest() != expected[m.name]:
            raise BundleError(f"tampered bundle {file}: {m.name} does not match its sha256 in {MANIFEST}")
        out = root / m.name
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(data)
        seen.add(m.name)
    missing = sorted(set(expected) - seen)
    if missing:
        raise BundleError(f"tampered bundle {file}: {missing[0]} is missing ({len(missing)} files missing)")


def import_bundle(file: str | os.PathLike, location: str | os.PathLike, storage_options: dict | None = None) -> Dataset:
    """Verify ``file`` completely, then create the dataset at ``location`` (nothing written on failure)."""
    file, location = Path(file), os.fspath(location)
    if not file.is_file():
        raise BundleError(f"no bundle file {file}")
    local = "://" not in location
    target = Path(location)
    if local and target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise DatasetError(f"{location} already exists and is not empty; import into a new path")
    if local:
        target.parent.mkdir(parents=True, exist_ok=True)
    try:
        tar = tarfile.open(file, "r:")
    except (tarfile.TarError, OSError) as e:
        raise BundleError(f"{file} is not a vmao dataset bundle: {e}") from None
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".importing", dir=target.parent if local else None))
    try:
        with tar:
            manifest = _read_manifest(tar, file)
            _extract_checked(tar, manifest, tmp, file)
        tag = manifest["tag"]
        ds = open_dataset(f"{tmp / 'repo'}@{tag}")
        report = ds.verify()
        if not report.ok:
            raise BundleError(f"tampered bundle {file}: {report.summary()}")
        if report.content_hash != manifest["content_hash"]:
            raise BundleError(f"tampered bundle {file}: content hash {report.content_hash} != "
                              f"{manifest['content_hash']} in {MANIFEST}")
        if local:
            if target.exists():
                target.rmdir()
            os.rename(tmp / "repo", target)
            return open_dataset(location)
        dst = create_dataset(location, ds.config, storage_options)  # refuses an existing dataset
        src_log = ds.at(BRANCH).log()[0]
        dst.copy_version(ds, src_log.message, src_log.metadata)
        dst.tag(tag)
        return dst
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
