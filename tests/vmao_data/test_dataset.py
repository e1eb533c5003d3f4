"""The dataset storage layer on tiny synthetic episodes (N=64 points, A=2 arms, P=2 parts, J=1 joint,
G=1 scan: parallel order)."""

import tarfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from vmao_data.dataset import (CAUSES, FIELD_NAMES, CorruptDatasetError, DatasetConfig, DatasetError, EpisodeRecord,
                               create_dataset, diff_datasets, open_dataset)
from vmao_data.dataset_bundle import BundleError, export_bundle, import_bundle, write_index

N, A, P, J = 64, 2, 2, 1
G = 1  # scans per episode: one grasp group (parallel order)


def make_config(**kw) -> DatasetConfig:
    base = dict(asset="pliers_a", robot="Panda", arms=A, parts=P, joints=J, scan_points=N, order="parallel",
                radius=0.02, seed=7, extra={"trials": 100})
    return DatasetConfig(**{**base, **kw})


def make_record(i: int, seed: int = 7, jitter: bool = False) -> EpisodeRecord:
    """Episode ``i``: every value drawn from (seed, i) alone; ``jitter`` makes the wall-clock timings random,
    as they are in real runs."""
    rng = np.random.default_rng([seed, i])
    clock = np.random.default_rng() if jitter else rng
    cause = CAUSES[i % len(CAUSES)]
    poses = rng.normal(size=(3, P, 7))
    return EpisodeRecord(
        episode_id=i, seed=seed,
        scan_xyz=rng.normal(size=(G, N, 3)).astype(np.float32),
        scan_rgb=rng.integers(0, 256, (G, N, 3), dtype=np.uint8),
        scan_part=rng.integers(-1, P, (G, N)).astype(np.int16),
        contact_points=rng.normal(size=(A, 2, 3)).astype(np.float32),
        contact_index=rng.integers(0, N, (A, 2)).astype(np.int32),
        contact_part=rng.integers(0, P, A).astype(np.int16),
        contact_scan=np.zeros(A, np.int16), scan_part_poses=rng.normal(size=(G, P, 7)), scans_taken=G,
        success=cause == "success", cause=cause,
        initial_part_poses=poses[0], goal_part_poses=poses[1], final_part_poses=poses[2],
        initial_joints=rng.normal(size=J), goal_joints=rng.normal(size=J), final_joints=rng.normal(size=J),
        part_errors=np.abs(rng.normal(size=(P, 2))),
        sim_steps=int(rng.integers(100, 1000)), sim_seconds=float(clock.random()),
        plan_seconds=float(clock.random()), wall_seconds=float(clock.random()))


def make_records(ids, seed: int = 7, jitter: bool = False) -> list[EpisodeRecord]:
    return [make_record(i, seed, jitter) for i in ids]


def assert_same(a: EpisodeRecord, b: EpisodeRecord) -> None:
    for name in FIELD_NAMES:
        va, vb = getattr(a, name), getattr(b, name)
        if isinstance(va, np.ndarray):
            assert va.dtype == vb.dtype and va.shape == vb.shape and np.array_equal(va, vb), name
        else:
            assert va == vb and type(va) is type(vb), name


@pytest.fixture
def ds(tmp_path):
    d = create_dataset(tmp_path / "ds", make_config())
    d.append(make_records(range(0, 6)), provenance={"assets": {"pliers_a": "ab" * 32}})
    d.append(make_records(range(6, 10)))
    return d


def test_round_trip_every_field(ds):
    again = open_dataset(ds.location)
    assert len(again) == 10 and again.episode_ids().tolist() == list(range(10))
    assert again.config == make_config() and again.schema_version == 2
    for i in range(10):
        assert_same(again.read(i), make_record(i))
    r = again.read(3)
    assert r.scan_xyz.dtype == np.float32 and r.scan_rgb.dtype == np.uint8 and r.scan_part.dtype == np.int16
    assert r.contact_index.dtype == np.int32 and r.initial_part_poses.shape == (P, 7) and r.final_joints.shape == (J,)
    with pytest.raises(DatasetError, match="episode 99 is not in dataset"):
        again.read(99)


def test_one_commit_per_batch_with_provenance(ds):
    log = ds.log()
    # newest first: two appends, the create commit, icechunk's initial snapshot
    assert [c.metadata.get("action") for c in log[:3]] == ["append", "append", "create"] and len(log) == 4
    meta = log[1].metadata
    assert meta["episodes"] == 6 and meta["episode_ids"] == [[0, 5]] and meta["seeds"] == [7]
    assert meta["config"] == make_config().to_dict() and meta["provenance"]["assets"]["pliers_a"] == "ab" * 32
    assert meta["code"]["package"] == "vmao" and meta["libraries"]["zarr"] and meta["libraries"]["icechunk"]
    assert meta["host"]["python"]
    from threadpoolctl import threadpool_info

    kernel = next(i["architecture"] for i in threadpool_info() if i["internal_api"] == "openblas")
    for m in (meta, log[2].metadata):  # the numerics of every commit: BLAS kernel, numpy SIMD, MuJoCo
        assert kernel in [b["kernel"] for b in m["numerics"]["blas"]]
        assert m["numerics"]["numpy"]["simd_baseline"] and m["numerics"]["mujoco"]
    ds.append(make_records([10]))
    assert len(ds.log()) == 5


def test_content_hash_ignores_batches_and_timings(tmp_path):
    one = create_dataset(tmp_path / "one", make_config())
    one.append(make_records(range(9)))
    three = create_dataset(tmp_path / "three", make_config())
    for ids in ([6, 7, 8], [0, 1, 2, 3], [5, 4]):  # out-of-order batches, as two workers deliver them
        three.append(make_records(ids, jitter=True))  # wall-clock timings differ and are not hashed
    assert three.episode_ids().tolist() == list(range(9))
    assert one.content_hash() == three.content_hash()
    changed = create_dataset(tmp_path / "changed", make_config())
    recs = make_records(range(9))
    recs[4].final_part_poses[1, 2] += 1e-9
    changed.append(recs)
    assert changed.content_hash() != one.content_hash()
    other_cfg = create_dataset(tmp_path / "cfg", make_config(radius=0.03))
    other_cfg.append(make_records(range(9)))
    assert other_cfg.content_hash() != one.content_hash()


def test_tags_are_immutable_and_frozen(ds):
    before = ds.content_hash()
    sid = ds.tag("v1")
    assert ds.tags() == {"v1": sid}
    with pytest.raises(DatasetError, match="tag 'v1' already exists"):
        ds.tag("v1")
    ds.append(make_records(range(10, 14)))
    frozen = open_dataset(f"{ds.location}@v1")
    assert len(frozen) == 10 and frozen.snapshot_id == sid and frozen.content_hash() == before
    assert len(open_dataset(ds.location)) == 14
    assert len(open_dataset(f"{ds.location}@{sid}")) == 10  # a snapshot id works too
    with pytest.raises(DatasetError, match="frozen version"):
        frozen.append(make_records([20]))
    with pytest.raises(DatasetError, match=r"unknown tag 'nope' in dataset .* \(tags: v1\)"):
        open_dataset(f"{ds.location}@nope")


def test_diff_lists_added_and_changed(ds):
    ds.tag("a")
    ds.append(make_records(range(10, 13)))
    ds.tag("b")
    d = ds.diff("a", "b")
    assert d.added == [10, 11, 12] and d.removed == [] and d.changed == [] and d.config_changes == []
    assert ds.diff("b", "a").removed == [10, 11, 12]
    other = create_dataset(Path(ds.location).parent / "other", make_config())
    recs = make_records(range(10))
    recs[2].contact_part[0] = 1 - recs[2].contact_part[0]
    other.append(recs)
    assert diff_datasets(open_dataset(f"{ds.location}@a"), other).changed == [2]


def chunk_files(root: Path) -> list[Path]:
    return sorted((root / "chunks").iterdir(), key=lambda p: p.stat().st_size)


def test_verify_detects_flipped_byte(ds):
    report = ds.verify()
    assert report.ok and report.checked == 10 * len(FIELD_NAMES) and report.content_hash == ds.content_hash()
    target = chunk_files(Path(ds.location))[-1]  # the largest chunk file: scan_xyz (random floats)
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0x40
    target.write_bytes(bytes(data))
    bad = open_dataset(ds.location).verify()
    assert not bad.ok and {p.array for p in bad.problems} == {"scan_xyz"}
    assert all(p.episode_id in range(10) for p in bad.problems)
    assert "scan_xyz" in bad.summary() and "episode" in bad.summary()
    with pytest.raises(CorruptDatasetError, match="scan_xyz"):
        open_dataset(ds.location).content_hash()


def test_index_parquet(ds, tmp_path):
    out = tmp_path / "index" / "episodes.parquet"
    write_index(ds, out)
    t = pq.read_table(out)
    assert t.num_rows == 10 and t.column("episode_id").to_pylist() == list(range(10))
    for i in (0, 7):
        r, row = make_record(i), {k: v[0] for k, v in t.slice(i, 1).to_pydict().items()}
        assert row["seed"] == 7 and row["success"] == r.success and row["cause"] == r.cause
        assert row["contact_part_arm1"] == r.contact_part[1]
        assert row["contact_index_arm0_f2"] == r.contact_index[0, 1]
        assert row["contact_arm1_f2_z"] == pytest.approx(float(r.contact_points[1, 1, 2]))
        assert row["pos_error_part1"] == r.part_errors[1, 0] and row["rot_error_part0"] == r.part_errors[0, 1]
        assert row["max_pos_error"] == r.part_errors[:, 0].max() and row["sim_steps"] == r.sim_steps
        assert row["wall_seconds"] == ds.read(i).wall_seconds
    assert b"vmao" in t.schema.metadata and ds.snapshot_id.encode() in t.schema.metadata[b"vmao"]


def test_export_import_round_trip(ds, tmp_path):
    ds.tag("v1")
    ds.append(make_records([10, 11]))  # after the tag: not exported
    info = export_bundle(ds, "v1", tmp_path / "v1.tar")
    assert info["episodes"] == 10 and len(info["sha256"]) == 64
    imported = import_bundle(tmp_path / "v1.tar", tmp_path / "imported")
    frozen = open_dataset(f"{ds.location}@v1")
    assert imported.content_hash() == frozen.content_hash() == info["content_hash"]
    assert list(imported.tags()) == ["v1"] and imported.verify().ok
    assert imported.log()[0].metadata["history"][0]["snapshot_id"] == frozen.snapshot_id
    assert_same(imported.read(4), make_record(4))
    with pytest.raises(DatasetError, match="already exists"):
        import_bundle(tmp_path / "v1.tar", tmp_path / "imported")
    with pytest.raises(DatasetError, match="unknown tag 'nope'"):
        export_bundle(ds, "nope", tmp_path / "nope.tar")


def test_tampered_bundle_fails_and_writes_nothing(ds, tmp_path):
    ds.tag("v1")
    bundle = tmp_path / "v1.tar"
    export_bundle(ds, "v1", bundle)
    with tarfile.open(bundle) as tar:
        member = max((m for m in tar.getmembers() if m.name.startswith("repo/chunks/")), key=lambda m: m.size)
    data = bytearray(bundle.read_bytes())
    data[member.offset_data + member.size // 2] ^= 0x01
    bundle.write_bytes(bytes(data))
    with pytest.raises(BundleError, match=f"tampered bundle .*{member.name}"):
        import_bundle(bundle, tmp_path / "imported")
    assert not (tmp_path / "imported").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "v1.tar"]  # no temporary folders left
    (tmp_path / "junk.tar").write_bytes(b"not a tar at all" * 100)
    with pytest.raises(BundleError, match="not a vmao dataset bundle"):
        import_bundle(tmp_path / "junk.tar", tmp_path / "imported")


def test_bad_inputs(tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("hello")
    with pytest.raises(DatasetError, match="holds something else"):
        create_dataset(other, make_config())
    with pytest.raises(DatasetError, match="holds something else"):
        open_dataset(other)
    with pytest.raises(DatasetError, match="no dataset at"):
        open_dataset(tmp_path / "missing")
    import icechunk as ic
    ic.Repository.create(ic.local_filesystem_storage(str(tmp_path / "plain")))
    with pytest.raises(DatasetError, match="not a vmao dataset"):
        open_dataset(tmp_path / "plain")
    d = create_dataset(tmp_path / "ds", make_config())
    with pytest.raises(DatasetError, match="already exists"):
        create_dataset(tmp_path / "ds", make_config())
    assert create_dataset(tmp_path / "ds", make_config(), exist_ok=True).snapshot_id == d.snapshot_id
    with pytest.raises(DatasetError, match="different config: radius: 0.02 != 0.05"):
        create_dataset(tmp_path / "ds", make_config(radius=0.05), exist_ok=True)
    d.append(make_records([0, 1]))
    with pytest.raises(DatasetError, match="episode 1 is already in dataset"):
        d.append(make_records([1, 2]))
    bad = make_record(5)
    bad.scan_xyz = bad.scan_xyz[:, :10]
    with pytest.raises(DatasetError, match=r"episode 5: scan_xyz has shape \(1, 10, 3\), expected \(1, 64, 3\)"):
        d.append([bad])
    bad = make_record(5)
    bad.cause = "exploded"
    with pytest.raises(DatasetError, match="unknown cause 'exploded'"):
        d.append([bad])
    with pytest.raises(DatasetError, match="bad tag name"):
        d.tag("a/b")
    assert len(open_dataset(d.location)) == 2 and len(d.log()) == 3  # refused appends wrote no commit


def test_failed_commit_leaves_version_unchanged(ds, monkeypatch):
    from vmao_data.dataset import Dataset

    before = (ds.snapshot_id, len(ds))

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(Dataset, "_commit", boom)
    with pytest.raises(RuntimeError):
        ds.append(make_records([10, 11]))
    monkeypatch.undo()
    again = open_dataset(ds.location)
    assert (again.snapshot_id, len(again)) == before and again.verify().ok
    again.append(make_records([10, 11]))
    assert again.episode_ids().tolist() == list(range(12))


def test_kill_9_loses_no_committed_batch(tmp_path):
    """A writer killed mid-run: every committed batch is whole and readable, resume skips exactly those."""
    import os
    import signal
    import subprocess
    import sys
    import time

    create_dataset(tmp_path / "ds", make_config())
    script = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
              "from test_dataset import make_records\nfrom vmao_data.dataset import open_dataset\n"
              f"ds = open_dataset({str(tmp_path / 'ds')!r})\n"
              "for b in range(1000):\n    ds.append(make_records(range(4 * b, 4 * b + 4)))\n    print(b, flush=True)\n")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "ICECHUNK_LOG": "error"})
    for _ in range(3):
        proc.stdout.readline()  # at least three batches committed
    time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    ds = open_dataset(tmp_path / "ds")
    n = len(ds)
    assert n >= 12 and n % 4 == 0 and ds.episode_ids().tolist() == list(range(n)) and ds.verify().ok
    done = set(ds.episode_ids().tolist())
    ds.append(make_records([i for i in range(n + 8) if i not in done]))  # resume
    assert ds.episode_ids().tolist() == list(range(n + 8))


def test_schema_version_1_stays_readable_in_the_current_shapes(tmp_path):
    """A dataset written with version 1 (one scan per episode, taken before anything moved) reads as
    version 2: one scan, every arm's contacts on it, its part poses the initial ones."""
    old = create_dataset(tmp_path / "v1", make_config(order="sequential"), schema_version=1)
    recs = make_records([0, 1])
    for r in recs:  # version 1's shapes: [N, 3] scans, no per-scan fields
        r.scan_xyz, r.scan_rgb, r.scan_part = r.scan_xyz[0], r.scan_rgb[0], r.scan_part[0]
    old.append(recs)
    ds = open_dataset(tmp_path / "v1")
    assert ds.schema_version == 1 and ds.verify().ok and ds.summary(with_hash=False)["schema_version"] == 1
    assert ds.content_hash() == open_dataset(tmp_path / "v1").content_hash()
    got = ds.read(1)
    assert got.scan_xyz.shape == (1, N, 3) and got.scan_part.shape == (1, N) and got.scans_taken == 1
    assert np.array_equal(got.scan_xyz[0], recs[1].scan_xyz) and got.contact_scan.tolist() == [0] * A
    assert np.array_equal(got.scan_part_poses[0], recs[1].initial_part_poses)
    block = ds.read_block(0, 2, ("scan_rgb", "contact_scan", "scans_taken"))
    assert block["scan_rgb"].shape == (2, 1, N, 3) and block["contact_scan"].shape == (2, A)
    with pytest.raises(DatasetError, match="schema_version 1; this vmao writes 2"):
        create_dataset(tmp_path / "v1", make_config(order="sequential"), exist_ok=True)
    new = create_dataset(tmp_path / "v2", make_config(order="sequential"))
    with pytest.raises(DatasetError, match=r"schema_version 1\) into .* \(schema_version 2\)"):
        new.copy_version(ds, "copy", {})
    with pytest.raises(DatasetError, match="this vmao reads 1, 2"):
        create_dataset(tmp_path / "v9", make_config(), schema_version=9)


def test_sequential_episodes_hold_one_scan_per_grasp_group(tmp_path):
    cfg = make_config(order="sequential", parts=2)
    assert cfg.scans == 2 and make_config(order="parallel").scans == 1
    ds = create_dataset(tmp_path / "seq", cfg)
    r = make_record(0)
    with pytest.raises(DatasetError, match=r"scan_xyz has shape \(1, 64, 3\), expected \(2, 64, 3\)"):
        ds.append([r])
