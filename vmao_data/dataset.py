"""Versioned contact-episode datasets: Zarr v3 arrays in one Icechunk repository per dataset.

Every write is one Icechunk commit whose metadata records provenance; a frozen version is an
immutable tag; ``PATH@TAG`` (or ``PATH@SNAPSHOT_ID``) opens that version read-only.

On-disk schema (``schema_version`` 2; the full table is in ``datasets/README.md``). Root group
attributes: ``format`` ("vmao.contact-episodes"), ``schema_version``, ``config``
(:class:`DatasetConfig`), ``causes`` (the cause vocabulary, code = index), ``fields`` and
``created_with``. One array per :class:`EpisodeRecord` field (shapes there and in ``FIELDS``), with
a leading ``episode`` dimension and rows in episode_id order, plus ``checksum [E,K+1,32] u1``: the
sha256 of each of the K fields' value per episode, then a sha256 sealing those K digests.

Version 2 stores one scan per grasp group (paper 3.2: the i-th grasp is drawn from the scene it
meets, after the earlier groups have grasped and lifted their parts): ``scan_* [G, N, ...]`` with G
the number of groups of the dataset's order, and ``contact_scan [A]``, the scan each arm's
``contact_index`` points into. Version 1 (one scan, taken before anything moved) stays readable:
``read``/``read_block`` present it in version 2's shapes (G = 1, ``contact_scan`` all 0);
verification and content hashes use its own stored fields.

Chunking: along ``episode`` each array holds as many episodes per chunk as fit in
``CHUNK_TARGET_BYTES`` (a power of two, 1 .. 1024): a scan of 8,192 points is one episode per
chunk, small per-episode arrays pack up to 1024. Reading one episode touches one chunk per array.
Manifests are split every ``MANIFEST_SPLIT`` chunks along ``episode`` so a commit rewrites only
the last split, not the whole history.

The content hash is sha256 over a canonical JSON header (format, schema version, config, causes,
hashed fields) followed, field by field in schema order, by the sha256 of each episode's value
bytes (little-endian, C order). It ignores chunking, compression and commit boundaries. The
timing fields ``sim_seconds``, ``plan_seconds`` and ``wall_seconds`` are wall-clock measurements and
are excluded from it (``sim_steps`` is a count and included); they are still checksummed.

Concurrency: Icechunk's local storage is not safe for concurrent commits from several processes.
All commits to one dataset go through one writer (the explorer's parent process); workers send it
records. ``append`` refuses when the branch moved since this handle last saw it. Batches may
arrive out of id order (they are merged in), but that rewrites the stored tail: buffer and commit
in id order where possible.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import platform
import re
import shutil
import tempfile
from pathlib import Path

import icechunk as ic
import numpy as np
import zarr

from vmao_data.errors import VmaoError
from vmao_data.numerics import numerics_info
from vmao_data.orders import grasp_groups

FORMAT = "vmao.contact-episodes"
SCHEMA_VERSION = 2
READABLE_SCHEMAS = (1, 2)
CAUSES = ("success", "ik_failed", "no_path", "grasp_missed", "slipped", "arms_collided", "goal_not_reached",
          "timeout", "diverged", "perception_failed")  # new causes go at the end: stored datasets keep their meaning
CHUNK_TARGET_BYTES = 16 * 1024
MAX_EPISODES_PER_CHUNK = 1024
MANIFEST_SPLIT = 256
COPY_BLOCK = 256  # episodes per read/write when copying a version
BRANCH = "main"
LIBRARIES = ("numpy", "zarr", "icechunk", "numcodecs", "pyarrow", "mujoco", "robosuite", "torch")
STORAGE_OPTIONS = ("endpoint_url", "region", "allow_http", "force_path_style", "access_key_id",
                   "secret_access_key", "session_token", "anonymous")
_TAG_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


class DatasetError(VmaoError):
    """A dataset path, version, tag or record that cannot be used."""


class CorruptDatasetError(DatasetError):
    """Stored bytes do not match the checksums recorded when they were written."""


@dataclasses.dataclass(frozen=True)
class Field:
    """One stored array: per-episode shape in symbols G, N, A, P, J (scans, i.e. grasp groups; scan
    points; arms; parts; joints)."""

    name: str
    dtype: str
    shape: tuple
    dims: tuple[str, ...]
    hashed: bool = True


FIELDS: tuple[Field, ...] = (
    Field("episode_id", "<i8", (), ()),
    Field("seed", "<i8", (), ()),
    Field("scan_xyz", "<f4", ("G", "N", 3), ("scan", "point", "xyz")),
    Field("scan_rgb", "|u1", ("G", "N", 3), ("scan", "point", "rgb")),
    Field("scan_part", "<i2", ("G", "N"), ("scan", "point")),
    Field("contact_points", "<f4", ("A", 2, 3), ("arm", "finger", "xyz")),
    Field("contact_index", "<i4", ("A", 2), ("arm", "finger")),
    Field("contact_part", "<i2", ("A",), ("arm",)),
    Field("contact_scan", "<i2", ("A",), ("arm",)),
    Field("scan_part_poses", "<f8", ("G", "P", 7), ("scan", "part", "pose")),
    Field("scans_taken", "<i2", (), ()),
    Field("success", "|b1", (), ()),
    Field("cause", "|i1", (), ()),
    Field("initial_part_poses", "<f8", ("P", 7), ("part", "pose")),
    Field("goal_part_poses", "<f8", ("P", 7), ("part", "pose")),
    Field("final_part_poses", "<f8", ("P", 7), ("part", "pose")),
    Field("initial_joints", "<f8", ("J",), ("joint",)),
    Field("goal_joints", "<f8", ("J",), ("joint",)),
    Field("final_joints", "<f8", ("J",), ("joint",)),
    Field("part_errors", "<f8", ("P", 2), ("part", "error")),
    Field("sim_steps", "<i8", (), ()),
    Field("sim_seconds", "<f8", (), (), hashed=False),
    Field("plan_seconds", "<f8", (), (), hashed=False),
    Field("wall_seconds", "<f8", (), (), hashed=False),
)
FIELD_NAMES = tuple(f.name for f in FIELDS)
_SCAN_FIELDS = ("scan_xyz", "scan_rgb", "scan_part")
_NEW_IN_V2 = ("contact_scan", "scan_part_poses", "scans_taken")
# Version 1: one scan per episode, no contact_scan.
FIELDS_V1: tuple[Field, ...] = tuple(
    Field(f.name, f.dtype, f.shape[1:], f.dims[1:]) if f.name in _SCAN_FIELDS else f
    for f in FIELDS if f.name not in _NEW_IN_V2)


def fields_of(schema_version: int) -> tuple[Field, ...]:
    """The stored fields of a schema version."""
    if schema_version not in READABLE_SCHEMAS:
        raise DatasetError(f"schema_version {schema_version!r}; this vmao reads {', '.join(map(str, READABLE_SCHEMAS))}")
    return FIELDS if schema_version == 2 else FIELDS_V1


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """What the episodes were made from; fixed per dataset (``--resume`` requires an equal config).

    ``extra`` holds any further JSON-able exploration parameters (trial count, goal sampling, ...).
    """

    asset: str
    robot: str
    arms: int
    parts: int
    joints: int
    scan_points: int
    order: str = "sequential"
    radius: float = 0.0
    seed: int = 0
    extra: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        for name in ("arms", "parts", "scan_points"):
            if int(getattr(self, name)) < 1:
                raise DatasetError(f"dataset config: {name} must be >= 1, got {getattr(self, name)!r}")
        if int(self.joints) < 0:
            raise DatasetError(f"dataset config: joints must be >= 0, got {self.joints!r}")
        try:
            object.__setattr__(self, "extra", json.loads(json.dumps(self.extra, allow_nan=False)))
        except (TypeError, ValueError) as e:
            raise DatasetError(f"dataset config: extra is not plain JSON: {e}") from None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "DatasetConfig":
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise DatasetError(f"dataset config: unknown key {unknown[0]!r}")
        return cls(**d)

    def differences(self, other: "DatasetConfig") -> list[str]:
        """``key: mine != theirs`` for every differing key (empty when equal)."""
        a, b = self.to_dict(), other.to_dict()
        return [f"{k}: {a[k]!r} != {b[k]!r}" for k in a if a[k] != b[k]]

    @property
    def scans(self) -> int:
        """G: scans per episode, one before each grasp group of ``order``."""
        try:
            return len(grasp_groups(self.order, self.parts))
        except ValueError as e:
            raise DatasetError(f"dataset config: {e}") from None

    def shape(self, field: Field) -> tuple[int, ...]:
        sym = {"N": self.scan_points, "A": self.arms, "P": self.parts, "J": self.joints}
        if "G" in field.shape:
            sym["G"] = self.scans
        return tuple(sym[s] if isinstance(s, str) else s for s in field.shape)


@dataclasses.dataclass(eq=False)
class EpisodeRecord:
    """One executed contact trial. Shapes: G scans (one before each grasp group), N scan points,
    A arms, P parts, J object joints."""

    episode_id: int
    seed: int
    scan_xyz: np.ndarray            # [G,N,3] f4, world frame; scan g taken before group g plans
    scan_rgb: np.ndarray            # [G,N,3] u1
    scan_part: np.ndarray           # [G,N] i2, -1 background
    contact_points: np.ndarray      # [A,2,3] f4, finger 1 / finger 2 per arm, world frame at its scan
    contact_index: np.ndarray       # [A,2] i4, into scan contact_scan[a]
    contact_part: np.ndarray        # [A] i2
    contact_scan: np.ndarray        # [A] i2, the scan (grasp group) each arm's contacts were chosen on
    scan_part_poses: np.ndarray     # [G,P,7] f8, the parts' poses when each scan was taken
    scans_taken: int                # scans 0 .. scans_taken-1 exist; an episode that ended before
    #                                 group g has zeros in scan g (its arms index the last scan taken)
    success: bool
    cause: str                      # one of CAUSES
    initial_part_poses: np.ndarray  # [P,7] f8, xyz + quaternion wxyz
    goal_part_poses: np.ndarray     # [P,7] f8
    final_part_poses: np.ndarray    # [P,7] f8
    initial_joints: np.ndarray      # [J] f8
    goal_joints: np.ndarray         # [J] f8
    final_joints: np.ndarray        # [J] f8
    part_errors: np.ndarray         # [P,2] f8, position m, rotation rad
    sim_steps: int = 0
    sim_seconds: float = 0.0        # wall time, not hashed
    plan_seconds: float = 0.0       # wall time, not hashed
    wall_seconds: float = 0.0       # wall time, not hashed


@dataclasses.dataclass(frozen=True)
class Commit:
    snapshot_id: str
    parent_id: str | None
    written_at: str
    message: str
    metadata: dict


@dataclasses.dataclass
class Problem:
    """One unreadable or mismatching (array, episode)."""

    array: str
    episode_id: int | None
    position: int
    detail: str


@dataclasses.dataclass
class VerifyReport:
    ok: bool
    episodes: int
    arrays: int
    checked: int
    problems: list[Problem]
    content_hash: str | None

    def summary(self) -> str:
        if self.ok:
            return f"ok: {self.episodes} episodes, {self.checked} checksums match"
        p = self.problems[0]
        more = f" (and {len(self.problems) - 1} more)" if len(self.problems) > 1 else ""
        return f"corrupt chunk: array {p.array!r} episode {p.episode_id} (row {p.position}): {p.detail}{more}"


@dataclasses.dataclass
class DatasetDiff:
    a: str
    b: str
    added: list[int]
    removed: list[int]
    changed: list[int]
    config_changes: list[str]


# ---------------------------------------------------------------- storage and opening


def split_ref(spec: str | os.PathLike) -> tuple[str, str | None]:
    """``PATH[@REF]`` -> (PATH, REF). A local folder whose own name holds '@' is taken whole."""
    s = os.fspath(spec)
    if "@" in s and not ("://" not in s and Path(s).exists()):
        loc, ref = s.rsplit("@", 1)
        if "/" not in ref:
            if not ref:
                raise DatasetError(f"empty version after '@' in {s!r}")
            return loc, ref
    return s, None


def _storage(location: str, options: dict | None) -> ic.Storage:
    """Local folder, or ``s3://bucket/prefix``: options override AWS_* environment variables."""
    opts = dict(options or {})
    unknown = sorted(set(opts) - set(STORAGE_OPTIONS))
    if unknown:
        raise DatasetError(f"unknown storage option {unknown[0]!r} (known: {', '.join(STORAGE_OPTIONS)})")
    if location.startswith("s3://"):
        bucket, _, prefix = location[5:].partition("/")
        if not bucket:
            raise DatasetError(f"no bucket in {location!r} (expected s3://bucket/prefix)")
        env = os.environ.get
        endpoint = opts.get("endpoint_url") or env("AWS_ENDPOINT_URL_S3") or env("AWS_ENDPOINT_URL")
        keys = {k: opts.get(k) or env(f"AWS_{k.upper()}") for k in ("access_key_id", "secret_access_key",
                                                                      "session_token")}
        creds = dict(anonymous=True) if opts.get("anonymous") else \
            (keys if keys["access_key_id"] else dict(from_env=True))
        return ic.s3_storage(bucket=bucket, prefix=prefix.strip("/") or None,
                             region=opts.get("region") or env("AWS_REGION") or env("AWS_DEFAULT_REGION"),
                             endpoint_url=endpoint,
                             allow_http=bool(opts.get("allow_http", bool(endpoint and endpoint.startswith("http:")))),
                             force_path_style=bool(opts.get("force_path_style", endpoint is not None)), **creds)
    if "://" in location:
        raise DatasetError(f"unsupported dataset location {location!r} (a folder or s3://bucket/prefix)")
    return ic.local_filesystem_storage(str(Path(location).resolve()))


def _repo_config() -> ic.RepositoryConfig:
    cfg = ic.RepositoryConfig.default()
    cfg.manifest = ic.ManifestConfig(splitting=ic.ManifestSplittingConfig.from_dict(
        {ic.ManifestSplitCondition.AnyArray(): {ic.ManifestSplitDimCondition.Axis(0): MANIFEST_SPLIT}}))
    return cfg


def _open_repo(location: str, options: dict | None) -> ic.Repository:
    if "://" not in location:
        p = Path(location)
        if not p.exists():
            raise DatasetError(f"no dataset at {location}")
        if not p.is_dir():
            raise DatasetError(f"{location} holds something else: a file, not a dataset folder")
    storage = _storage(location, options)
    try:
        exists = ic.Repository.exists(storage)
    except ic.IcechunkError as e:
        raise DatasetError(f"cannot reach dataset {location}: {_first_line(e)}") from None
    if not exists:
        if "://" not in location and any(Path(location).iterdir()):
            raise DatasetError(f"{location} holds something else: a non-empty folder that is not an "
                               f"Icechunk repository")
        raise DatasetError(f"no dataset at {location}")
    return ic.Repository.open(storage)


def _first_line(e: Exception) -> str:
    lines = [ln.strip(" x|`-") for ln in str(e).splitlines() if ln.strip(" x|`-")]
    return lines[0] if lines else type(e).__name__


def _library_versions() -> dict[str, str | None]:
    from importlib import metadata

    out = {}
    for name in LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def _host() -> dict:
    return {"node": platform.node(), "platform": platform.platform(), "python": platform.python_version(),
            "cpus": os.cpu_count()}


def _episodes_per_chunk(cfg: DatasetConfig, f: Field) -> int:
    nbytes = math.prod(cfg.shape(f)) * np.dtype(f.dtype).itemsize
    if nbytes >= CHUNK_TARGET_BYTES:
        return 1
    if nbytes == 0:
        return MAX_EPISODES_PER_CHUNK
    return min(MAX_EPISODES_PER_CHUNK, 2 ** int(math.log2(CHUNK_TARGET_BYTES // nbytes)))


def _init_dataset(repo: ic.Repository, cfg: DatasetConfig, location: str, schema_version: int) -> None:
    """The first vmao commit: root attributes (schema, config) and empty arrays."""
    from vmao_data.manifest import code_version

    session = repo.writable_session(BRANCH)
    fields = fields_of(schema_version)
    attrs = {"format": FORMAT, "schema_version": schema_version, "config": cfg.to_dict(), "causes": list(CAUSES),
             "fields": [{"name": f.name, "dtype": f.dtype, "shape": list(f.shape), "dims": list(f.dims),
                         "hashed": f.hashed} for f in fields],
             "created_with": code_version()}
    root = zarr.group(store=session.store, attributes=attrs)
    for f in fields:
        shape = cfg.shape(f)
        root.create_array(f.name, shape=(0, *shape), dtype=f.dtype, chunks=(_episodes_per_chunk(cfg, f),
                          *(max(1, d) for d in shape)), dimension_names=("episode", *f.dims),
                          fill_value=False if f.dtype == "|b1" else 0,
                          attributes={"causes": list(CAUSES)} if f.name == "cause" else None)
    k = len(fields) + 1
    root.create_array("checksum", shape=(0, k, 32), dtype="|u1",
                      chunks=(max(1, 2 ** int(math.log2(max(1, CHUNK_TARGET_BYTES // (k * 32))))), k, 32),
                      dimension_names=("episode", "field", "sha256"), fill_value=0,
                      attributes={"algorithm": "sha256", "fields": [*(f.name for f in fields), "(row seal)"]})
    session.commit(f"create dataset {Path(location).name or location}",
                   metadata={"action": "create", "schema_version": schema_version, "config": cfg.to_dict(),
                             "code": code_version(), "libraries": _library_versions(),
                             "numerics": numerics_info(), "host": _host()})


def create_dataset(location: str | os.PathLike, config: DatasetConfig, storage_options: dict | None = None,
                   exist_ok: bool = False, schema_version: int = SCHEMA_VERSION) -> "Dataset":
    """A new empty dataset at a folder or ``s3://bucket/prefix``.

    ``exist_ok`` opens an existing dataset instead when its config and schema version are equal
    (the explorer's resume) and refuses one made otherwise. A local dataset is built in a sibling
    temporary folder and moved into place, so a crash leaves nothing half-made. ``schema_version``:
    an older layout, for tests and migrations (its records must have that version's shapes).
    """
    fields_of(schema_version)
    location = os.fspath(location)
    local = "://" not in location
    storage = _storage(location, storage_options)
    target = Path(location)
    if (local and target.exists() and (not target.is_dir() or any(target.iterdir()))) or \
            (not local and ic.Repository.exists(storage)):
        ds = open_dataset(location, storage_options)
        if not exist_ok:
            raise DatasetError(f"dataset {location} already exists")
        diff = ds.config.differences(config)
        if diff:
            raise DatasetError(f"dataset {location} was made with a different config: {'; '.join(diff)}")
        if ds.schema_version != schema_version:
            raise DatasetError(f"dataset {location} has schema_version {ds.schema_version}; this vmao writes "
                               f"{schema_version} (one scan per grasp group): write into a new dataset")
        return ds
    if not local:
        _init_dataset(ic.Repository.create(storage, _repo_config()), config, location, schema_version)
        return open_dataset(location, storage_options)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".creating", dir=target.parent))
    try:
        _init_dataset(ic.Repository.create(ic.local_filesystem_storage(str(tmp)), _repo_config()), config,
                      location, schema_version)
        if target.exists():
            target.rmdir()
        os.rename(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return open_dataset(location)


def open_dataset(spec: str | os.PathLike, storage_options: dict | None = None) -> "Dataset":
    """``PATH``, ``PATH@TAG`` or ``PATH@SNAPSHOT_ID`` (a folder or ``s3://bucket/prefix``)."""
    location, ref = split_ref(spec)
    ds = Dataset(_open_repo(location, storage_options), location, storage_options)
    return ds.at(ref) if ref else ds


# ---------------------------------------------------------------- episodes <-> arrays


def _digests(values: np.ndarray) -> np.ndarray:
    """sha256 of each row's little-endian C-order bytes -> [n,32] u1."""
    out = np.empty((len(values), 32), np.uint8)
    for j, row in enumerate(values):
        out[j] = np.frombuffer(hashlib.sha256(np.ascontiguousarray(row).tobytes()).digest(), np.uint8)
    return out


def _checksum_rows(block: dict[str, np.ndarray], fields: tuple[Field, ...] = FIELDS) -> np.ndarray:
    """[n, K+1, 32]: per-field digests of each episode, then a seal over them."""
    rows = np.stack([_digests(block[f.name]) for f in fields], axis=1)
    return np.concatenate([rows, _digests(rows.reshape(len(rows), -1))[:, None]], axis=1)


def records_to_block(records: list[EpisodeRecord], cfg: DatasetConfig,
                     fields: tuple[Field, ...] = FIELDS) -> dict[str, np.ndarray]:
    """Stack records into one array per field ([n, ...] each), checking shapes, dtypes and causes."""
    block = {}
    for f in fields:
        shape, want = cfg.shape(f), np.dtype(f.dtype)
        rows = []
        for r in records:
            v = getattr(r, f.name)
            if f.name == "cause":
                if v not in CAUSES:
                    raise DatasetError(f"episode {r.episode_id}: unknown cause {v!r} (known: {', '.join(CAUSES)})")
                if bool(r.success) != (v == "success"):
                    raise DatasetError(f"episode {r.episode_id}: success={r.success} contradicts cause {v!r}")
                v = CAUSES.index(v)
            a = np.asarray(v)
            if a.shape != shape:
                raise DatasetError(f"episode {r.episode_id}: {f.name} has shape {a.shape}, expected {shape}")
            if not np.can_cast(a.dtype, want, "same_kind"):
                raise DatasetError(f"episode {r.episode_id}: {f.name} has dtype {a.dtype}, expected {want}")
            rows.append(a.astype(want))
        block[f.name] = np.stack(rows) if rows else np.zeros((0, *shape), want)
    return block


def _record(block: dict[str, np.ndarray], j: int) -> EpisodeRecord:
    kw = {name: block[name][j] for name in FIELD_NAMES}
    for name in ("episode_id", "seed", "sim_steps", "scans_taken"):
        kw[name] = int(kw[name])
    for name in ("sim_seconds", "plan_seconds", "wall_seconds"):
        kw[name] = float(kw[name])
    kw["success"], kw["cause"] = bool(kw["success"]), CAUSES[int(kw["cause"])]
    return EpisodeRecord(**kw)


def id_ranges(ids) -> list[list[int]]:
    """Sorted ids -> [[first, last], ...] runs of consecutive values."""
    out: list[list[int]] = []
    for i in map(int, ids):
        if out and i == out[-1][1] + 1:
            out[-1][1] = i
        else:
            out.append([i, i])
    return out


# ---------------------------------------------------------------- the dataset


class Dataset:
    """One version of a dataset: the head of ``main`` (appendable) or a tag / snapshot (read-only)."""

    def __init__(self, repo: ic.Repository, location: str, storage_options: dict | None = None,
                 ref: str | None = None, tag: str | None = None, snapshot_id: str | None = None):
        self._repo, self.location, self._options = repo, location, storage_options
        self.ref, self.tag_name = ref or BRANCH, tag
        self._frozen = snapshot_id is not None
        self._code: dict | None = None
        self._load(snapshot_id or repo.lookup_branch(BRANCH))

    def _load(self, snapshot_id: str) -> None:
        self.snapshot_id = snapshot_id
        try:
            self._group = zarr.open_group(self._repo.readonly_session(snapshot_id=snapshot_id).store, mode="r",
                                          use_consolidated=False)
            attrs = dict(self._group.attrs)
        except (zarr.errors.GroupNotFoundError, KeyError, FileNotFoundError):
            attrs = {}
        if attrs.get("format") != FORMAT:
            raise DatasetError(f"{self.location} is an Icechunk repository but not a vmao dataset "
                               f"(no {FORMAT!r} format in the root group at {self.ref})")
        if attrs.get("schema_version") not in READABLE_SCHEMAS:
            raise DatasetError(f"{self.location} has schema_version {attrs.get('schema_version')}; "
                               f"this vmao reads schema_version {', '.join(map(str, READABLE_SCHEMAS))}")
        self._schema = int(attrs["schema_version"])
        self._fields = fields_of(self._schema)
        self._names = tuple(f.name for f in self._fields)
        self.config = DatasetConfig.from_dict(attrs["config"])
        self._causes = list(attrs.get("causes", CAUSES))  # the vocabulary it was written with (a prefix of CAUSES)
        self._arrays = {name: self._group[name] for name in (*self._names, "checksum")}
        self._ids = self._read_ids()

    def _read_ids(self) -> np.ndarray:
        """The episode_id array; rows of a chunk that does not decode read as -1 (``verify`` names them)."""
        arr = self._arrays["episode_id"]
        try:
            return np.asarray(arr[:], np.int64)
        except Exception:
            ids, c = np.full(arr.shape[0], -1, np.int64), arr.chunks[0]
            for s in range(0, len(ids), c):
                try:
                    ids[s:s + c] = arr[s:s + c]
                except Exception:
                    pass
            return ids

    @property
    def schema_version(self) -> int:
        return self._schema

    @property
    def fields(self) -> tuple[Field, ...]:
        """The stored fields, in the order of the ``checksum`` array's columns."""
        return self._fields

    @property
    def writable(self) -> bool:
        return not self._frozen

    def __len__(self) -> int:
        return len(self._ids)

    def __repr__(self) -> str:
        return f"Dataset({self.location}@{self.ref}, {len(self)} episodes, snapshot {self.snapshot_id})"

    def at(self, ref: str) -> "Dataset":
        """Another version of this dataset: a tag, a snapshot id, or ``main``."""
        if ref == BRANCH:
            return Dataset(self._repo, self.location, self._options)
        tags = self._repo.list_tags()
        if ref in tags:
            return Dataset(self._repo, self.location, self._options, ref, ref, self._repo.lookup_tag(ref))
        try:
            self._repo.lookup_snapshot(ref)
        except (ic.IcechunkError, ValueError):
            known = ", ".join(sorted(tags)) or "none"
            raise DatasetError(f"unknown tag {ref!r} in dataset {self.location} (tags: {known})") from None
        return Dataset(self._repo, self.location, self._options, ref, None, ref)

    # -- reading

    def episode_ids(self) -> np.ndarray:
        """Stored episode ids, ascending ([E] i8): the explorer skips these on resume."""
        return self._ids.copy()

    def read(self, episode_id: int) -> EpisodeRecord:
        """One episode by its id."""
        pos = int(np.searchsorted(self._ids, episode_id))
        if pos >= len(self._ids) or self._ids[pos] != episode_id:
            raise DatasetError(f"episode {episode_id} is not in dataset {self.location}@{self.ref}")
        return _record(self.read_block(pos, pos + 1), 0)

    def read_block(self, start: int, stop: int, fields: tuple[str, ...] = FIELD_NAMES) -> dict[str, np.ndarray]:
        """Rows ``start:stop`` (positions, episode_id order) of the named arrays, in the current
        schema's shapes (a version-1 dataset: scans ``[n, 1, N, ...]``, ``contact_scan`` 0)."""
        if self._schema == SCHEMA_VERSION:
            return self._read_stored(start, stop, fields)
        want = set(fields) - set(_NEW_IN_V2) | ({"initial_part_poses"} if "scan_part_poses" in fields else set())
        stored = self._read_stored(start, stop, tuple(sorted(want)))
        out = {k: (v[:, None] if k in _SCAN_FIELDS else v) for k, v in stored.items()}
        if "contact_scan" in fields:
            out["contact_scan"] = np.zeros((len(self._ids[start:stop]), self.config.arms), np.int16)
        if "scan_part_poses" in fields:  # version 1 scanned the initial state
            out["scan_part_poses"] = stored["initial_part_poses"][:, None]
        if "scans_taken" in fields:
            out["scans_taken"] = np.ones(len(self._ids[start:stop]), np.int16)
        return {k: out[k] for k in fields}

    def _read_stored(self, start: int, stop: int, fields: tuple[str, ...]) -> dict[str, np.ndarray]:
        """Rows of the arrays as stored (the ``checksum`` array included)."""
        unknown = [f for f in fields if f not in self._arrays]
        if unknown:
            raise DatasetError(f"no array {unknown[0]!r} in dataset {self.location} (schema_version {self._schema})")
        return {name: self._arrays[name][start:stop] for name in fields}

    def summary(self, with_hash: bool = True) -> dict:
        """Counts, config, schema, version and (optionally, a full read) the content hash."""
        cause = self._arrays["cause"][:] if len(self) else np.zeros(0, np.int8)
        tags = sorted(t for t, s in self.tags().items() if s == self.snapshot_id)
        return {"location": self.location, "ref": self.ref, "snapshot_id": self.snapshot_id, "tags": tags,
                "schema_version": self._schema, "format": FORMAT, "config": self.config.to_dict(),
                "episodes": len(self), "successes": int((cause == 0).sum()),
                "causes": {c: int((cause == k).sum()) for k, c in enumerate(CAUSES)},
                "episode_ids": id_ranges(self._ids),
                **({"content_hash": self.content_hash()} if with_hash else {})}

    # -- history and tags

    def log(self) -> list[Commit]:
        """Commits from this version back to the repository's first, newest first."""
        return [Commit(s.id, s.parent_id, s.written_at.isoformat(), s.message, dict(s.metadata or {}))
                for s in self._repo.ancestry(snapshot_id=self.snapshot_id)]

    def tags(self) -> dict[str, str]:
        """Tag name -> snapshot id, sorted by name."""
        return {t: self._repo.lookup_tag(t) for t in sorted(self._repo.list_tags())}

    def tag(self, name: str) -> str:
        """Freeze this version under ``name`` (immutable: an existing name is refused)."""
        if not _TAG_NAME.match(name or "") or name == BRANCH:
            raise DatasetError(f"bad tag name {name!r} (letters, digits, '.', '_', '-'; not {BRANCH!r})")
        if name in self._repo.list_tags():
            raise DatasetError(f"tag {name!r} already exists in dataset {self.location} "
                               f"(snapshot {self._repo.lookup_tag(name)}); tags are immutable")
        try:
            self._repo.create_tag(name, self.snapshot_id)
        except ic.IcechunkError as e:
            raise DatasetError(f"cannot tag {self.location} as {name!r}: {_first_line(e)}") from None
        return self.snapshot_id

    def diff(self, a: str, b: str) -> DatasetDiff:
        """Episodes added / removed / changed from version ``a`` to ``b`` (tags, snapshot ids, main)."""
        return diff_datasets(self.at(a), self.at(b))

    # -- writing

    def append(self, records: list[EpisodeRecord], provenance: dict | None = None) -> str:
        """Add episodes in ONE commit whose metadata records provenance; returns the snapshot id.

        ``provenance`` is caller context (asset manifest hashes, pipeline file, worker count, ...);
        code version, config, seeds, library versions and host are added here. Episodes are kept in
        episode_id order whatever the arrival order; an id already stored is refused.
        """
        if not self.writable:
            raise DatasetError(f"{self.location}@{self.ref} is a frozen version; open {self.location} to append")
        if not records:
            raise DatasetError("append needs at least one episode")
        block = records_to_block(records, self.config, self._fields)
        order = np.argsort(block["episode_id"], kind="stable")
        block = {k: v[order] for k, v in block.items()}
        ids = block["episode_id"]
        dup = np.concatenate([ids[1:][ids[1:] == ids[:-1]], np.intersect1d(ids, self._ids)])
        if len(dup):
            raise DatasetError(f"episode {int(dup[0])} is already in dataset {self.location} (or twice in the batch)")
        block["checksum"] = _checksum_rows(block, self._fields)
        meta = self._metadata("append", ids, block["seed"], provenance)
        session = self._writable_session()
        group = zarr.open_group(session.store, mode="r+", use_consolidated=False)
        pos = int(np.searchsorted(self._ids, ids[0]))
        if pos < len(self._ids):  # out-of-order arrival: merge with the stored tail, keep id order
            tail = {k: group[k][pos:] for k in block}
            order = np.argsort(np.concatenate([tail["episode_id"], ids]), kind="stable")
            block = {k: np.concatenate([tail[k], block[k]])[order] for k in block}
        self._write(group, pos, block)
        n = len(ids)
        sid = self._commit(session, f"append {n} episode{'s' * (n != 1)} ({int(ids[0])}..{int(ids[-1])})", meta)
        self._load(sid)
        return sid

    def _writable_session(self) -> ic.Session:
        session = self._repo.writable_session(BRANCH)
        if session.snapshot_id != self.snapshot_id:
            raise DatasetError(f"dataset {self.location} changed since it was opened (another writer?); all "
                               f"commits must go through one writer: reopen it")
        return session

    @staticmethod
    def _write(group: zarr.Group, pos: int, block: dict[str, np.ndarray]) -> None:
        stop = pos + len(block["episode_id"])
        for name, values in block.items():
            arr = group[name]
            arr.resize((stop, *arr.shape[1:]))
            arr[pos:stop] = values

    def _commit(self, session: ic.Session, message: str, metadata: dict) -> str:
        try:
            return session.commit(message, metadata=metadata)
        except ic.ConflictError as e:
            raise DatasetError(f"dataset {self.location} changed during the commit (another writer?): "
                               f"{_first_line(e)}") from None

    def _metadata(self, action: str, ids: np.ndarray, seeds: np.ndarray, provenance: dict | None) -> dict:
        from vmao_data.manifest import code_version

        try:
            prov = json.loads(json.dumps(provenance or {}, allow_nan=False))
        except (TypeError, ValueError) as e:
            raise DatasetError(f"provenance is not plain JSON: {e}") from None
        if self._code is None:
            self._code = code_version()
        return {"action": action, "schema_version": self._schema, "episodes": int(len(ids)),
                "episode_ids": id_ranges(ids), "seeds": sorted({int(s) for s in seeds}),
                "config": self.config.to_dict(), "code": self._code, "libraries": _library_versions(),
                "numerics": numerics_info(), "host": _host(), "provenance": prov}

    # -- integrity

    def _scan(self) -> tuple[str, list[Problem], int]:
        """Recompute every (field, episode) sha256 from the stored values; compare with the recorded
        ones; fold the hashed fields into the content hash."""
        header = {"format": FORMAT, "schema_version": self._schema, "config": self.config.to_dict(),
                  "causes": self._causes, "fields": [[f.name, f.dtype, list(self.config.shape(f))]
                                                      for f in self._fields if f.hashed]}
        h = hashlib.sha256(json.dumps(header, sort_keys=True, separators=(",", ":")).encode())
        n, problems, checked = len(self), [], 0
        recorded = self._read_safe("checksum", 0, n, problems)
        sealed = (_digests(recorded[:, :-1].reshape(n, len(self._fields) * 32)) == recorded[:, -1]).all(axis=1)
        unreadable = {p.position for p in problems}
        problems += [Problem("checksum", self._id_at(p), int(p), "recorded checksums do not match their seal")
                     for p in np.nonzero(~sealed)[0] if p not in unreadable]
        for k, f in enumerate(self._fields):
            step = max(self._arrays[f.name].chunks[0], 64)
            for start in range(0, n, step):
                stop = min(n, start + step)
                unreadable = len(problems)
                got = _digests(self._read_safe(f.name, start, stop, problems))
                known = {p.position for p in problems[unreadable:]}
                differs = (got != recorded[start:stop, k]).any(axis=1) & sealed[start:stop]
                for j in np.nonzero(differs)[0]:
                    if start + j not in known:
                        problems.append(Problem(f.name, self._id_at(start + j), int(start + j),
                                                "sha256 differs from the one recorded at write time"))
                checked += stop - start
                if f.hashed:
                    h.update(got.tobytes())
        return h.hexdigest(), problems, checked

    def _id_at(self, pos: int) -> int | None:
        return int(self._ids[pos]) if pos < len(self._ids) else None

    def _read_safe(self, name: str, start: int, stop: int, problems: list[Problem]) -> np.ndarray:
        """Rows ``start:stop`` of one array; a chunk that does not decode reads as zeros and is reported."""
        arr = self._arrays[name]
        try:
            return arr[start:stop]
        except Exception:  # localise the bad chunk(s)
            out, c = np.zeros((stop - start, *arr.shape[1:]), arr.dtype), arr.chunks[0]
            for s in range(start - start % c, stop, c):
                lo, hi = max(s, start), min(s + c, stop)
                try:
                    out[lo - start:hi - start] = arr[lo:hi]
                except Exception as e:
                    problems += [Problem(name, self._id_at(p), p, f"unreadable chunk: {_first_line(e)}")
                                 for p in range(lo, hi)]
            return out

    def verify(self) -> VerifyReport:
        """Re-read every stored value and compare its sha256 with the checksum written in the same
        commit; a flipped byte in any chunk file is reported with its array and episode."""
        digest, problems, checked = self._scan()
        return VerifyReport(not problems, len(self), len(self._fields), checked, problems,
                            None if problems else digest)

    def content_hash(self) -> str:
        """sha256 of schema, config and the deterministic arrays (see the module docstring); raises
        :class:`CorruptDatasetError` when stored bytes do not match their recorded checksums."""
        report = self.verify()
        if not report.ok:
            raise CorruptDatasetError(f"dataset {self.location}@{self.ref}: {report.summary()}")
        return report.content_hash

    def copy_version(self, src: "Dataset", message: str, metadata: dict) -> str:
        """Make the head of this dataset a copy of version ``src`` (same config): every array with its
        recorded checksums, in one commit. Bundles copy a frozen version into an empty dataset with it;
        the pipeline commits a recomputed version onto the stored one (tags keep the old versions)."""
        if not self.writable:
            raise DatasetError(f"{self.location}@{self.ref} is a frozen version; open {self.location} to write")
        if src.config != self.config:
            raise DatasetError(f"cannot copy {src.location}@{src.ref} into {self.location}: other config "
                               f"({'; '.join(self.config.differences(src.config)[:3])})")
        if src.schema_version != self._schema:
            raise DatasetError(f"cannot copy {src.location}@{src.ref} (schema_version {src.schema_version}) into "
                               f"{self.location} (schema_version {self._schema})")
        session = self._writable_session()
        group = zarr.open_group(session.store, mode="r+", use_consolidated=False)
        group.attrs.update({"copied_from": metadata.get("source", {})})  # not hashed; makes an empty copy a commit
        n = len(src)
        for name in (*self._names, "checksum"):
            group[name].resize((n, *group[name].shape[1:]))
        for start in range(0, n, COPY_BLOCK):
            self._write(group, start, src._read_stored(start, min(n, start + COPY_BLOCK), self._names + ("checksum",)))
        sid = self._commit(session, message, metadata)
        self._load(sid)
        return sid


def diff_datasets(a: Dataset, b: Dataset) -> DatasetDiff:
    """Episodes in ``b`` not in ``a`` (added), in ``a`` not in ``b`` (removed), and in both with a
    different recorded checksum of a hashed field (changed). Works across datasets too."""
    if a.schema_version != b.schema_version:
        raise DatasetError(f"cannot diff {a.location}@{a.ref} (schema_version {a.schema_version}) against "
                           f"{b.location}@{b.ref} (schema_version {b.schema_version})")
    ia, ib = a.episode_ids(), b.episode_ids()
    common = np.intersect1d(ia, ib)
    hashed = [k for k, f in enumerate(a._fields) if f.hashed]
    ca = a._arrays["checksum"][:][np.searchsorted(ia, common)][:, hashed] if len(common) else np.zeros((0,))
    cb = b._arrays["checksum"][:][np.searchsorted(ib, common)][:, hashed] if len(common) else np.zeros((0,))
    changed = common[(ca != cb).reshape(len(common), -1).any(axis=1)] if len(common) else common
    return DatasetDiff(f"{a.location}@{a.ref}", f"{b.location}@{b.ref}", np.setdiff1d(ib, ia).tolist(),
                       np.setdiff1d(ia, ib).tolist(), changed.tolist(), a.config.differences(b.config))
