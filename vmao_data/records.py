"""Published dataset versions: ``datasets/NAME/versions.json``, per-episode digests and the card.

A *record* says: this pipeline file, run with this code on a machine with these numerics, made
version TAG with this content hash. The repository keeps the records of shared versions. A run
compares with them (:func:`check_record`) and never writes them unless asked: ``vmao-data run
--record`` writes a missing record, ``--replace-record`` replaces a different one, ``vmao-data
dataset verify-record FILE --replace`` re-records after regenerating (:func:`write_record`).

Files in a record folder:

- ``versions.json``: a list of records, one per tag: ``tag``, ``content_hash``, ``episodes``,
  ``successes``, ``causes``, ``config``, ``snapshot_id`` (of the run that recorded it; a
  regeneration makes another), ``pipeline`` (path from the repository root) and its ``sha256``,
  ``code`` (version, source sha256), ``numerics`` (BLAS kernel, numpy SIMD, MuJoCo) and
  ``digests`` (the file below);
- ``TAG.episodes.json``: per episode its id, cause, sim_steps, part_errors, final_part_poses and
  an 8-hex-digit prefix of each hashed field's sha256, so that a check names which episodes and
  fields differ, and by how much, without the data itself;
- ``README.md``: the dataset card, made from ``versions.json``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from vmao_data.dataset import CAUSES, Dataset, DatasetError
from vmao_data.manifest import dumps_canonical

DIGEST_HEX = 8
OUTCOME = ("sim_steps", "part_errors", "final_part_poses")  # stored with their values: "by how much"
SHOW_EPISODES = 10  # differing episodes described one by one


class RecordError(DatasetError):
    """A record that cannot be read, or a write that would replace a different record."""


@dataclasses.dataclass
class RecordCheck:
    """A candidate version against the record for its tag: ``match``, ``mismatch`` or ``absent``."""

    status: str
    tag: str
    file: str
    content_hash: str
    recorded_hash: str | None
    first_episode: int | None  # the lowest episode id that differs (mismatch only)
    differences: list[str]  # one line each, most telling first

    def summary(self) -> str:
        if self.status == "match":
            return f"{self.file} {self.tag}: match (content {self.content_hash[:12]})"
        if self.status == "absent":
            return f"{self.file}: no record for tag {self.tag!r} (content {self.content_hash[:12]})"
        first = "" if self.first_episode is None else f"; first differing episode {self.first_episode}"
        return (f"{self.file} {self.tag}: MISMATCH: content {self.content_hash[:12]} here, "
                f"{self.recorded_hash[:12]} recorded{first}")


def describe_version(ds: Dataset, pipeline: str, pipeline_sha256: str, code: dict, numerics: dict
                     ) -> tuple[dict, dict]:
    """(record, episode digests) of a frozen version ``ds`` (its content hash is verified)."""
    content = ds.content_hash()
    n = len(ds)
    block = ds.read_block(0, n, ("episode_id", "cause", "checksum", *OUTCOME))
    cols = [i for i, f in enumerate(ds.fields) if f.hashed]
    episodes = [{"id": int(block["episode_id"][j]), "cause": CAUSES[int(block["cause"][j])],
                 "sim_steps": int(block["sim_steps"][j]),
                 "part_errors": block["part_errors"][j].tolist(),
                 "final_part_poses": block["final_part_poses"][j].tolist(),
                 "digests": " ".join(bytes(block["checksum"][j, k]).hex()[:DIGEST_HEX] for k in cols)}
                for j in range(n)]
    causes = {c: int((block["cause"] == k).sum()) for k, c in enumerate(CAUSES)}
    tag = ds.tag_name or ds.ref
    record = {"tag": tag, "content_hash": content, "episodes": n, "successes": causes["success"],
              "causes": {c: v for c, v in causes.items() if v}, "config": ds.config.to_dict(),
              "snapshot_id": ds.snapshot_id, "pipeline": pipeline, "pipeline_sha256": pipeline_sha256,
              "code": {k: code[k] for k in ("version", "source_sha256") if k in code}, "numerics": numerics,
              "digests": f"{tag}.episodes.json"}
    digests = {"format": "vmao.episode-digests", "tag": tag, "content_hash": content, "fields": [f.name for f in ds.fields if f.hashed],
               "episodes": episodes}
    return record, digests


def read_records(folder: Path) -> list[dict]:
    path = Path(folder) / "versions.json"
    if not path.is_file():
        return []
    try:
        versions = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise RecordError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(versions, list) or not all(isinstance(v, dict) and "tag" in v for v in versions):
        raise RecordError(f"{path}: expected a list of records with a 'tag' each")
    return versions


def find_record(folder: Path, tag: str) -> dict | None:
    return next((v for v in read_records(folder) if v["tag"] == tag), None)


def read_digests(folder: Path, record: dict) -> dict | None:
    """The record's per-episode digests, or None when it has none (records from before them)."""
    name = record.get("digests")
    path = Path(folder) / name if name else None
    if path is None or not path.is_file():
        return None
    return json.loads(path.read_text())


def check_record(folder: Path, record: dict, digests: dict) -> RecordCheck:
    """Compare a candidate (record, digests) with the stored record for its tag."""
    file = str(Path(folder) / "versions.json")
    stored = find_record(folder, record["tag"])
    if stored is None:
        return RecordCheck("absent", record["tag"], file, record["content_hash"], None, None, [])
    if stored["content_hash"] == record["content_hash"]:
        return RecordCheck("match", record["tag"], file, record["content_hash"], stored["content_hash"], None, [])
    lines, first = episode_differences(read_digests(folder, stored), digests)
    lines = _record_differences(stored, record) + lines
    return RecordCheck("mismatch", record["tag"], file, record["content_hash"], stored["content_hash"], first, lines)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _record_differences(stored: dict, record: dict) -> list[str]:
    """Config, pipeline file, code and numerics: what tells a different input from a different machine."""
    lines = []
    a, b = _flat(stored.get("config", {})), _flat(record["config"])
    lines += [f"config {k}: recorded {a.get(k)!r}, here {b.get(k)!r}" for k in sorted(set(a) | set(b))
              if a.get(k) != b.get(k) and stored.get("config") is not None]
    if stored.get("pipeline_sha256") and stored["pipeline_sha256"] != record["pipeline_sha256"]:
        lines.append(f"pipeline file {record['pipeline']} changed since the record (sha256 "
                     f"{stored['pipeline_sha256'][:12]} recorded, {record['pipeline_sha256'][:12]} here)")
    sa, sb = stored.get("code", {}).get("source_sha256"), record["code"].get("source_sha256")
    if sa and sa != sb:
        lines.append(f"code: vmao {stored['code'].get('version')} source {sa[:12]} recorded, "
                     f"{record['code'].get('version')} source {sb[:12]} here (different code: a different "
                     f"result is expected)")
    na, nb = _flat(stored.get("numerics", {})), _flat(record["numerics"])
    for k in sorted(set(na) | set(nb)):
        if stored.get("numerics") and na.get(k) != nb.get(k) and not k.endswith("threading_layer"):
            lines.append(f"numerics {k}: recorded {na.get(k)!r}, here {nb.get(k)!r}")
    if stored.get("episodes") != record["episodes"] or stored.get("causes") != record["causes"]:
        lines.append(f"outcomes: recorded {stored.get('episodes')} episodes {stored.get('causes')}, "
                     f"here {record['episodes']} episodes {record['causes']}")
    return lines


def episode_differences(stored: dict | None, candidate: dict) -> tuple[list[str], int | None]:
    """(lines, first differing episode id): which episodes and fields differ, and by how much."""
    if stored is None:
        return ["the record has no per-episode digests: cannot say which episodes differ"], None
    fields = stored["fields"]
    a = {e["id"]: e for e in stored["episodes"]}
    b = {e["id"]: e for e in candidate["episodes"]}
    lines: list[str] = []
    differing = []
    for i in sorted(set(a) & set(b)):
        da, db = a[i]["digests"].split(), b[i]["digests"].split()
        names = [f for f, x, y in zip(fields, da, db) if x != y] if fields == candidate["fields"] else ["(schema)"]
        if names:
            differing.append((i, names))
    only_a, only_b = sorted(set(a) - set(b)), sorted(set(b) - set(a))
    first = min([i for i, _ in differing] + only_a + only_b, default=None)
    if differing:
        counts: dict[str, int] = {}
        for _, names in differing:
            for f in names:
                counts[f] = counts.get(f, 0) + 1
        lines.append(f"{len(differing)} of {len(set(a) & set(b))} common episodes differ (first: {differing[0][0]}); "
                     f"fields: {', '.join(f'{f} in {n}' for f, n in sorted(counts.items(), key=lambda x: -x[1]))}")
    for i, names in differing[:SHOW_EPISODES]:
        lines.append(f"episode {i}: {_by_how_much(a[i], b[i])}; differing fields: {', '.join(names)}")
    if len(differing) > SHOW_EPISODES:
        lines.append(f"... and {len(differing) - SHOW_EPISODES} more episodes")
    if only_a:
        lines.append(f"episodes only in the record: {_ids(only_a)}")
    if only_b:
        lines.append(f"episodes only here: {_ids(only_b)}")
    return lines, first


def _by_how_much(a: dict, b: dict) -> str:
    parts = [f"cause {a['cause']} -> {b['cause']}" if a["cause"] != b["cause"] else f"cause {a['cause']} (same)"]
    if a["sim_steps"] != b["sim_steps"]:
        parts.append(f"sim_steps {a['sim_steps']} -> {b['sim_steps']} ({b['sim_steps'] - a['sim_steps']:+d})")
    for k in ("part_errors", "final_part_poses"):
        x, y = np.asarray(a[k], float), np.asarray(b[k], float)
        if x.shape == y.shape and not np.array_equal(x, y):
            parts.append(f"{k} max |diff| {np.abs(x - y).max():.2e}")
    return ", ".join(parts)


def _ids(ids: list[int]) -> str:
    return ", ".join(map(str, ids[:20])) + (f" ... ({len(ids)} in all)" if len(ids) > 20 else "")


def write_record(folder: Path, record: dict, digests: dict, replace: bool = False, display: str | None = None
                 ) -> RecordCheck:
    """Write (or, with ``replace``, replace) the record for ``record['tag']``, its digests and the card.
    Refuses, naming the difference, when a different record for that tag exists and ``replace`` is off."""
    folder = Path(folder)
    check = check_record(folder, record, digests)
    if check.status == "mismatch" and not replace:
        raise RecordError(f"{check.summary()}; not replacing it (use --replace-record / --replace): "
                          + "; ".join(check.differences[:3]))
    folder.mkdir(parents=True, exist_ok=True)
    versions = [v for v in read_records(folder) if v["tag"] != record["tag"]] + [record]
    (folder / record["digests"]).write_text(_digests_text(digests))
    (folder / "versions.json").write_text(dumps_canonical(versions))
    (folder / "README.md").write_text(dataset_card(versions, display or str(folder)))
    return check


def _digests_text(digests: dict) -> str:
    """Canonical JSON with one episode per line (a diff then shows episodes, not numbers)."""
    head = {k: v for k, v in digests.items() if k != "episodes"}
    rows = ",\n".join("  " + json.dumps(e, sort_keys=True, allow_nan=False) for e in digests["episodes"])
    return json.dumps(head, sort_keys=True)[:-1] + ', "episodes": [\n' + rows + "\n]}\n"


def dataset_card(versions: list[dict], folder: str) -> str:
    """The card: what the versions are, how to check one, what is and is not bit-identical."""
    cfg = versions[-1].get("config", {})
    pipeline = versions[-1]["pipeline"]
    card = [f"# Dataset: {cfg.get('asset')} x {cfg.get('robot')} ({cfg.get('order')})", "",
            "Contact-exploration episodes (V-MAO Algorithm 1) written by vmao. Regenerate a version from its",
            "pipeline file in a scratch folder and compare it with the record below, episode by episode:", "",
            f"    vmao-data dataset verify-record {folder}/versions.json", "",
            f"(`vmao-data run {pipeline}` compares its tag stage with the record too, and never rewrites it.)", "",
            "| tag | content hash | episodes | successes | snapshot (recording run) | vmao source |",
            "|---|---|---|---|---|---|"]
    card += [f"| {v['tag']} | {v['content_hash']} | {v['episodes']} | {v.get('successes', '?')} | "
             f"{v.get('snapshot_id', '?')} | {v.get('code', {}).get('source_sha256', '?')[:12]} |" for v in versions]
    numerics = versions[-1].get("numerics", {})
    kernels = ", ".join(f"{b['library']} {b['kernel']}" for b in numerics.get("blas", [])) or "?"
    card += ["", "## Reproducibility", "",
             "- **Bit-identical across x86-64 machines** (same pinned packages, same vmao source): the episodes",
             "  and so the content hash. By design, what lands in a dataset is computed without OpenBLAS, whose",
             "  kernel depends on the CPU (or on `OPENBLAS_CORETYPE`); the test suite checks the code paths with",
             "  a BLAS probe and regenerates the CI profile's recorded hash.",
             "- **Not part of the hash**: wall-clock timings (`sim_seconds`, `plan_seconds`, `wall_seconds`) and",
             "  snapshot ids (they carry commit times).",
             "- **Not guaranteed**: other vmao source (expect another hash: re-record), other library versions,",
             "  CPUs without AVX (Mesa's llvmpipe then rasterises the scans with other code).",
             "- **Training** from a frozen version and a seed repeats bit for bit on one machine (same thread",
             "  count and device); a checkpoint records the numerics it was trained with (torch CPU kernel level,",
             "  BLAS, threads, CUDA). Across machines it is not guaranteed.", "",
             f"Recorded with: vmao {versions[-1].get('code', {}).get('version', '?')}, BLAS {kernels}, numpy SIMD "
             f"{(numerics.get('numpy', {}).get('simd_dispatch') or ['baseline'])[-1]}, MuJoCo {numerics.get('mujoco', '?')}.",
             "", "Config:", "", "```json", json.dumps(cfg, indent=2, sort_keys=True), "```", ""]
    return "\n".join(card)
