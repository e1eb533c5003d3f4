"""Staged pipeline files: ``vmao-data run pipelines/NAME.toml``.

A pipeline is a list of stages (``[[stage]]`` tables, each with a ``kind``) run in order inside a
work folder. Each stage's *input hash* is the sha256 of its own settings, the output hashes of the
stages before it and the code (package version and the sha256 of its source files,
:func:`vmao_data.manifest.source_state`). A stage whose input hash matches the one recorded after
its last successful run, and whose outputs are still there, is skipped, and the report says so;
otherwise the report says why it ran (first run, settings, upstream outputs or code changed,
outputs gone, ``--force``). State lives in ``WORKDIR/pipeline-state.json``.

A stage that must run again over its own earlier outputs recomputes them; only a run interrupted
with the same inputs resumes. Explore recomputes into a scratch dataset and compares: identical
content keeps the stored dataset (its snapshots and tags stay valid); different content becomes a
new commit on it (older tags keep their versions). Train's run folder is replaced.

Stage kinds and their settings: :mod:`vmao_data.stages`.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
import tomllib
from pathlib import Path
from typing import Callable

from vmao_data.errors import VmaoError
from vmao_data.manifest import dumps_canonical, sha256_file, source_state
from vmao_data.stages import STAGES, relative, stage_hash, unknown_setting

RECORD_MODES = ("compare", "write", "replace")


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    file: Path
    workdir: Path | None = None  # default: the [pipeline] workdir, else out/pipelines/NAME
    force: bool = False  # rerun every stage (recomputing its outputs)
    record: str = "compare"  # publish records: compare only | write a missing one | replace a different one
    stop_after: int | None = None  # run stages 0..stop_after only


@dataclasses.dataclass
class StageReport:
    index: int
    kind: str
    status: str  # ran | skipped
    reason: str  # why it ran, or why it was skipped
    input_hash: str
    output_hash: str
    outputs: dict
    summary: dict  # made, where, figure, open: one row of the closing table
    seconds: float


@dataclasses.dataclass
class Progress:
    """Callbacks of a run: ``stage(index, kind, status, reason)`` at each stage's start (status
    "start") and end; ``advance(done, total)`` as a long stage advances (total None: unknown)."""

    stage: Callable[[int, str, str, str], None] = lambda i, kind, status, reason: None
    advance: Callable[[int, int | None], None] = lambda done, total: None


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
        if (why := unknown_setting(st["kind"], st)) is not None:
            raise VmaoError(f"{path}: stage {i}: {why}")
    return doc


def _why(prev: dict | None, parts: dict, input_hash: str, force: bool, there: Callable[[], bool]) -> str | None:
    """Why a stage must run (None: it can be skipped)."""
    if force:
        return "forced (--force)"
    if prev is None:
        return "first run"
    if prev["input_hash"] == input_hash:
        return None if there() else "its outputs are gone"
    old = prev.get("parts", {})
    if old.get("settings") != parts["settings"]:
        return "its settings changed"
    if old.get("upstream") != parts["upstream"]:
        return "an upstream stage's output changed"
    if old.get("code") != parts["code"]:
        was = (old.get("code") or {}).get("source_sha256", "unknown")[:12]
        return f"the code changed (vmao source {was} -> {parts['code']['source_sha256'][:12]})"
    return "its inputs changed"


def run_pipeline(cfg: PipelineConfig, progress: Progress | None = None) -> list[StageReport]:
    """Run (or skip) every stage (up to ``stop_after``); see the module docstring."""
    if cfg.record not in RECORD_MODES:
        raise VmaoError(f"record mode {cfg.record!r}; one of {', '.join(RECORD_MODES)}")
    progress = progress or Progress()
    doc = load_pipeline(cfg.file)
    name = doc.get("pipeline", {}).get("name", Path(cfg.file).stem)
    workdir = Path(cfg.workdir or doc.get("pipeline", {}).get("workdir", f"out/pipelines/{name}"))
    workdir.mkdir(parents=True, exist_ok=True)
    state_path = workdir / "pipeline-state.json"
    state = json.loads(state_path.read_text()) if state_path.is_file() else {}
    code = source_state()
    root = _repo_root(Path(cfg.file))
    ctx = {"workdir": workdir, "pipeline_file": Path(cfg.file), "pipeline_sha256": sha256_file(Path(cfg.file)),
           "pipeline_rel": relative(Path(cfg.file), root), "repo_root": root, "outputs": [], "code": code,
           "record": cfg.record, "progress": progress.advance}
    reports = []
    upstream: list[str] = []
    for i, st in enumerate(doc["stage"][:None if cfg.stop_after is None else cfg.stop_after + 1]):
        kind = st["kind"]
        parts = {"settings": stage_hash(st), "upstream": list(upstream),
                 "code": {"version": code["version"], "source_sha256": code["source_sha256"]}}
        input_hash = stage_hash(parts)
        prev = state.get(str(i))
        progress.stage(i, kind, "start", "")
        t = time.perf_counter()
        reason = _why(prev, parts, input_hash, cfg.force, lambda: STAGES[kind].still_there(st, ctx, prev["outputs"]))
        if reason is None:
            status, outputs, output_hash = "skipped", dict(prev["outputs"]), prev["output_hash"]
            reason = "settings, upstream outputs and code unchanged"
            if STAGES[kind].refresh is not None:  # cheap checks that must not be skipped (records)
                outputs.update(STAGES[kind].refresh(st, ctx, outputs))
            note = outputs.pop("note", "")
        else:
            ctx["resuming"] = state.get("running") == {"index": i, "input_hash": input_hash}
            state["running"] = {"index": i, "input_hash": input_hash}
            state_path.write_text(dumps_canonical(state))
            outputs = STAGES[kind].run(st, ctx)
            output_hash, note = outputs.pop("_hash"), outputs.pop("note", "")
            status = "ran"
            state[str(i)] = {"kind": kind, "input_hash": input_hash, "parts": parts, "output_hash": output_hash,
                             "outputs": outputs}
            state.pop("running")
            state_path.write_text(dumps_canonical(state))
        ctx["outputs"].append((kind, outputs))
        upstream.append(output_hash)
        summary = STAGES[kind].summary(outputs)
        reason = f"{reason}; {note}" if note else reason
        reports.append(StageReport(i, kind, status, reason, input_hash, output_hash, outputs, summary,
                                   time.perf_counter() - t))
        progress.stage(i, kind, status, reason)
    return reports


def _repo_root(file: Path) -> Path:
    for p in [file.resolve().parent, *file.resolve().parents]:
        if (p / "pyproject.toml").is_file() or (p / ".git").exists():
            return p
    return file.resolve().parent


# ---------------------------------------------------------------- regenerating a published record


@dataclasses.dataclass
class RecordVerification:
    tag: str
    status: str  # match | mismatch | absent
    summary: str
    first_differing_episode: int | None
    differences: list[str]
    written: bool
    pipeline: str
    workdir: str | None  # kept only when given
    seconds: float


def verify_records(versions: Path, tag: str | None = None, workdir: Path | None = None, replace: bool = False,
                   progress: Progress | None = None) -> list[RecordVerification]:
    """Regenerate each recorded version (or ``tag``) of ``versions`` (``datasets/NAME/versions.json``)
    from its pipeline file, in a scratch work folder, up to the tag stage that publishes it, and compare
    with the record; ``replace`` writes the regenerated record over a different one."""
    import tempfile

    from vmao_data.records import RecordError, read_records

    versions = Path(versions)
    if not versions.is_file():
        raise RecordError(f"{versions}: no record file")
    folder, root = versions.parent, _repo_root(versions)
    records = [r for r in read_records(folder) if tag is None or r["tag"] == tag]
    if not records:
        raise RecordError(f"{versions}: no record for tag {tag!r}" if tag else f"{versions}: no records")
    out = []
    for rec in records:
        file = root / rec["pipeline"]
        index = _publish_stage(load_pipeline(file), rec["tag"], folder, root, file)
        t = time.perf_counter()
        scratch = Path(tempfile.mkdtemp(prefix="vmao-verify-")) if workdir is None else Path(workdir) / rec["tag"]
        try:
            reports = run_pipeline(PipelineConfig(file=file, workdir=scratch, stop_after=index,
                                                  record="replace" if replace else "compare"), progress)
        finally:
            if workdir is None:
                shutil.rmtree(scratch, ignore_errors=True)
        r = reports[index].outputs["record"]
        out.append(RecordVerification(rec["tag"], r["status"], r["summary"], r["first_differing_episode"],
                                      r["differences"], r["written"], rec["pipeline"],
                                      None if workdir is None else str(scratch), time.perf_counter() - t))
    return out


def _publish_stage(doc: dict, tag: str, folder: Path, root: Path, file: Path) -> int:
    for i, st in enumerate(doc["stage"]):
        if st["kind"] == "tag" and st.get("tag") == tag and "publish" in st and \
                (root / st["publish"]).resolve() == folder.resolve():
            return i
    raise VmaoError(f"{file}: no tag stage publishes tag {tag!r} into {folder}")
