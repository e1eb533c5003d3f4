"""Training from a frozen dataset: labels, scene split, determinism, checkpoints, resume, Rerun log, CLI.

The dataset is built here: 6 successful scenes plus one failed episode, 256 points each: a grey
table with two boxes (part 0 red, part 1 blue); arm k grasps box k at the centres of its -x and
+x faces, which lie on the scan. Sequential order, so two scans per episode: in the second (the
scene arm 1 meets) box 0 is lifted by ``LIFT`` and box 1 by half of it, and arm 1's contacts are
located there.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.utils.deterministic
from typer.testing import CliRunner

from vmao_data.cli import app
from vmao_data.dataset import DatasetConfig, EpisodeRecord, create_dataset, open_dataset
from vmao_model import ContactCVAE, ModelConfig, Top1Baseline
from vmao_model.checkpoint import CheckpointError, load_checkpoint, model_config_to_dict
from vmao_model.data import ContactData, batch_indices, split_scenes, successful_samples
from vmao_model.train import TrainConfig, TrainError, load_model, sample_contacts, train

N, N_BOX = 256, 48
LIFT = 0.1  # m, box 0 in the second scan (box 1: half of it)
HALF = np.array([0.04, 0.06, 0.04])
COLOURS = np.array([[200, 30, 30], [30, 60, 200]], np.uint8)
SCENES, FAILED = 6, 6  # episodes 0..5 succeed, episode 6 fails
# conftest's tiny_config, for the module-scoped run (a function-scoped fixture cannot feed it)
TINY = ModelConfig(npoints=(64, 16, 4), sa_radius=(0.1, 0.25, 0.6), sa_nsample=(16, 16, 8),
                   sa_mlps=((16, 32), (32, 64), (64, 64)), up_radius=(0.6, 0.25, 0.1), up_nsample=(4, 8, 8),
                   up_mlps=((64,), (64,), (32,)), up_post_mlps=((64,), (64,), (32,)), head_mlp=(32,),
                   posterior_mlp=(32,), latent_dim=4)


def make_record(eid: int, success: bool = True) -> EpisodeRecord:
    rng = np.random.default_rng([eid, 7])
    n_table = N - 2 * N_BOX
    pts = [np.c_[rng.uniform(-0.3, 0.3, size=(n_table, 2)), np.zeros(n_table)]]
    rgb, part = [np.full((n_table, 3), 128, np.uint8)], [np.full(n_table, -1)]
    fingers, index = [], []
    centres = [np.r_[rng.uniform(-0.2, -0.05), rng.uniform(-0.15, 0.15), HALF[2]],
               np.r_[rng.uniform(0.05, 0.2), rng.uniform(-0.15, 0.15), HALF[2]]]
    for p, c in enumerate(centres):
        u = rng.uniform(-1, 1, size=(N_BOX, 3))
        u[np.arange(N_BOX), rng.integers(0, 3, size=N_BOX)] = rng.choice([-1.0, 1.0], size=N_BOX)
        u[0], u[1] = (-1, 0, 0), (1, 0, 0)  # the two face centres: the contact points
        index.append([sum(map(len, pts)), sum(map(len, pts)) + 1])
        pts.append(c + u * HALF)
        rgb.append(np.tile(COLOURS[p], (N_BOX, 1)))
        part.append(np.full(N_BOX, p))
        fingers.append(c + np.array([[-1, 0, 0], [1, 0, 0]]) * HALF)
    pose = np.tile([0.0, 0, 0, 1, 0, 0, 0], (2, 1))
    xyz0, part = np.concatenate(pts).astype(np.float32), np.concatenate(part).astype(np.int16)
    lift = np.where(part == 0, LIFT, np.where(part == 1, LIFT / 2, 0.0)).astype(np.float32)
    xyz1 = xyz0 + np.c_[np.zeros((N, 2), np.float32), lift]
    fingers[1] = fingers[1] + [0.0, 0.0, LIFT / 2]  # arm 1's contacts where it met box 1 (scan 1)
    lifted = pose.copy()
    lifted[:, 2] += [LIFT, LIFT / 2]
    return EpisodeRecord(
        episode_id=eid, seed=eid, scan_xyz=np.stack([xyz0, xyz1]), scan_rgb=np.stack([np.concatenate(rgb)] * 2),
        scan_part=np.stack([part, part]), contact_points=np.array(fingers, np.float32),
        contact_index=np.array(index, np.int32), contact_part=np.arange(2, dtype=np.int16),
        contact_scan=np.array([0, 1], np.int16), scan_part_poses=np.stack([pose, lifted]), scans_taken=2,
        success=success,
        cause="success" if success else "slipped", initial_part_poses=pose, goal_part_poses=pose,
        final_part_poses=pose, initial_joints=np.zeros(1), goal_joints=np.zeros(1), final_joints=np.zeros(1),
        part_errors=np.zeros((2, 2)))


def make_dataset(path: Path) -> Path:
    """A dataset of ``SCENES`` successes and one failure, tagged ``v1``."""
    ds = create_dataset(path, DatasetConfig(asset="boxes", robot="sawyer", arms=2, parts=2, joints=1, scan_points=N))
    ds.append([make_record(i) for i in range(SCENES)] + [make_record(FAILED, success=False)])
    ds.tag("v1")
    return path


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("train") / "ds")


def config(path: Path, out: Path, tiny, **kw) -> TrainConfig:
    base = dict(dataset=f"{path}@v1", out=out, model="cvae", steps=4, batch=4, lr=3e-3, val_fraction=0.34,
                val_every=2, checkpoint_every=2, log_scenes=1, log_codes=2, model_config=tiny)
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def overfit_run(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("overfit") / "run"
    cfg = config(dataset, out, TINY, steps=80, lr=1e-2, val_every=40, checkpoint_every=40, log_scenes=2, log_codes=3)
    return cfg, train(cfg)


def states_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# ---------------------------------------------------------------- labels, samples, split


def test_samples_are_successful_episode_arms_with_labels(dataset):
    ds = open_dataset(f"{dataset}@v1")
    s = successful_samples(ds)
    assert len(s) == 2 * SCENES and FAILED not in s.episode_id
    assert s.rows()[:3] == [{"episode_id": 0, "arm": 0, "part": 0}, {"episode_id": 0, "arm": 1, "part": 1},
                            {"episode_id": 1, "arm": 0, "part": 0}]
    b = ContactData(ds, s, sigma=0.02).batch([0, 1, 3])
    assert b.xyz.shape == (3, N, 3) and b.rgb.shape == (3, N, 3) and b.labels.shape == (3, N, 2)
    assert b.rgb.dtype == torch.float32 and 0 <= b.rgb.min() and b.rgb.max() <= 1
    rec = make_record(0)
    assert list(s.scan[:2]) == [0, 1]  # arm 1 of a sequential episode trains on the second scan
    for row, arm in ((0, 0), (1, 1)):
        peak = b.labels[row].argmax(dim=0).numpy()  # per finger, the contact point on the scan is the peak
        assert (peak == rec.contact_index[arm]).all() and torch.allclose(b.labels[row].max(0).values, torch.ones(2))
        assert torch.equal(b.xyz[row], torch.from_numpy(rec.scan_xyz[arm]))  # the scan its grasp saw
    moved = rec.scan_part[0] >= 0  # the scans differ exactly where the boxes moved
    assert (np.abs(rec.scan_xyz[1] - rec.scan_xyz[0]).max(axis=1) > 0).tolist() == moved.tolist()
    wider = ContactData(ds, s, sigma=0.05).batch([0]).labels
    assert wider.sum() > b.labels[0].sum()  # sigma is honoured


def test_split_is_by_scene_seeded_and_recorded(dataset, tmp_path, tiny_config):
    ids = successful_samples(open_dataset(f"{dataset}@v1")).episode_id
    a, b = split_scenes(ids, 0.34, seed=5), split_scenes(ids, 0.34, seed=5)
    assert a == b and not set(a.train_episodes) & set(a.val_episodes)
    assert sorted(a.train_episodes + a.val_episodes) == list(range(SCENES)) and len(a.val_episodes) == 2
    assert len({split_scenes(ids, 0.34, seed=s).val_episodes for s in range(8)}) > 1
    r = train(config(dataset, tmp_path / "run", tiny_config, steps=1, seed=5, rerun=False))
    doc = json.loads(r.split.read_text())
    assert doc["train_episodes"] == list(a.train_episodes) and doc["val_episodes"] == list(a.val_episodes)
    assert doc["seed"] == 5 and doc["unit"] == "scene (episode_id)"
    for row in doc["samples"]:  # both arms of a scene on the same side
        assert (row["episode_id"] in a.val_episodes) == (row["split"] == "val")
    assert load_checkpoint(r.last).payload["split"]["val_episodes"] == list(a.val_episodes)
    assert r.samples == {"train_samples": 8, "val_samples": 4, "train_scenes": 4, "val_scenes": 2}


def test_batch_order_is_a_function_of_seed_and_step():
    first = np.concatenate([batch_indices(10, 4, s, seed=1) for s in range(5)])
    assert sorted(first[:10]) == list(range(10)) and sorted(first[10:20]) == list(range(10))  # epochs
    assert (batch_indices(10, 4, 3, seed=1) == first[12:16]).all()
    assert not (batch_indices(10, 4, 0, seed=2) == first[:4]).all()


# ---------------------------------------------------------------- training


def test_tiny_dataset_overfits_and_kl_is_finite(overfit_run):
    cfg, r = overfit_run
    m = json.loads(r.metrics.read_text())
    total, kl = m["loss"]["total"], m["loss"]["kl"]
    assert len(total) == cfg.steps and m["steps"] == list(range(1, cfg.steps + 1))
    assert np.mean(total[-10:]) <= 0.1 * total[0], (total[0], total[-10:])
    assert all(np.isfinite(kl)) and all(np.isfinite(m["loss"]["recon"]))
    assert [v["step"] for v in m["val"]] == [40, 80] and all(np.isfinite(v["total"]) for v in m["val"])
    assert r.final["total"] == total[-1] and r.val == m["val"][-1] and r.step == cfg.steps


def test_same_seed_gives_bitwise_identical_weights(dataset, tmp_path, tiny_config):
    rng_before, det_before = torch.get_rng_state(), torch.are_deterministic_algorithms_enabled()
    fill_before = torch.utils.deterministic.fill_uninitialized_memory
    runs = [train(config(dataset, tmp_path / name, tiny_config, seed=seed, rerun=False))
            for name, seed in (("a", 3), ("b", 3), ("c", 4))]
    a, b, c = (load_checkpoint(r.last).payload["model_state"] for r in runs)
    assert states_equal(a, b) and not states_equal(a, c)
    assert json.loads(runs[0].metrics.read_text())["loss"] == json.loads(runs[1].metrics.read_text())["loss"]
    # train() leaves the caller's RNG and deterministic-algorithms flags as they were
    assert torch.equal(torch.get_rng_state(), rng_before) and torch.are_deterministic_algorithms_enabled() == det_before
    assert torch.utils.deterministic.fill_uninitialized_memory == fill_before


def test_resume_ends_bitwise_equal_to_an_uninterrupted_run(dataset, tmp_path, tiny_config):
    whole = train(config(dataset, tmp_path / "whole", tiny_config, steps=6, rerun=False))
    part = train(config(dataset, tmp_path / "part", tiny_config, steps=4, rrd=tmp_path / "part.rrd"))
    assert part.step == 4 and part.resumed_from == 0
    resumed = train(config(dataset, tmp_path / "part", tiny_config, steps=6, rrd=tmp_path / "part.rrd"))
    assert resumed.resumed_from == 4 and resumed.steps_run == 2 and resumed.checkpoint.name == "ckpt_000006.pt"
    w, p = load_checkpoint(whole.last).payload, load_checkpoint(resumed.last).payload
    assert states_equal(w["model_state"], p["model_state"])
    assert w["history"] == p["history"] and w["step"] == p["step"] == 6
    assert torch.equal(w["rng"]["torch"], p["rng"]["torch"])
    # the resumed segment's recording re-logs the curve so far: one row per step 1..6
    import rerun as rr

    table = rr.dataframe.load_recording(str(tmp_path / "part.rrd")).view(index="step", contents="/loss/**") \
        .select().read_all()
    assert table.column("step").to_pylist() == list(range(1, 7))
    assert [v[0] for v in table.column("/loss/total:Scalar").to_pylist()] == p["history"]["total"]
    assert (tmp_path / "part.to000004.rrd").is_file()  # the first segment, with its maps, is kept
    # nothing left to do: the finished run is reported, not retrained
    again = train(config(dataset, tmp_path / "part", tiny_config, steps=6, rrd=tmp_path / "part.rrd"))
    assert again.steps_run == 0 and again.final == resumed.final
    with pytest.raises(TrainError, match=r"different config.*lr: 0\.003 \(run\) != 0\.01 \(now\)"):
        train(config(dataset, tmp_path / "part", tiny_config, steps=8, lr=1e-2))
    with pytest.raises(TrainError, match="already at step 6, beyond steps=5"):
        train(config(dataset, tmp_path / "part", tiny_config, steps=5))


def test_geometry_cache_changes_nothing_but_speed_and_is_keyed_to_its_snapshot(dataset, tmp_path, tiny_config):
    """Training reads each scan's geometry from RUN/geometry (computed once per scan) and ends with
    bitwise the weights of computing it in every step; a cache of another snapshot is refused."""
    cached = train(config(dataset, tmp_path / "cached", tiny_config, rerun=False))
    in_step = train(config(dataset, tmp_path / "in_step", tiny_config, rerun=False, cache_geometry=False))
    assert states_equal(load_checkpoint(cached.last).payload["model_state"],
                        load_checkpoint(in_step.last).payload["model_state"])
    entries = sorted(p.name for p in (tmp_path / "cached" / "geometry").glob("*.npz"))
    # train and validation scenes, once per scan: arm 0 trains on scan 0, arm 1 on scan 1
    assert entries == [f"episode{i:08d}_scan{g}.npz" for i in range(SCENES) for g in (0, 1)]
    assert not (tmp_path / "in_step" / "geometry").exists()
    timing = json.loads(cached.metrics.read_text())["timing"]
    assert timing["geometry_computed"] == 2 * SCENES
    manifest = json.loads(cached.manifest.read_text())
    assert manifest["geometry_cache"]["key"]["snapshot_id"] == cached.dataset["snapshot_id"]
    # resuming reads the cache, computes nothing
    resumed = train(config(dataset, tmp_path / "cached", tiny_config, steps=6, rerun=False))
    assert json.loads(resumed.metrics.read_text())["timing"]["geometry_computed"] == 0
    # a Top-1 run on the same snapshot may share the cache; a run on another snapshot may not
    train(config(dataset, tmp_path / "top1", tiny_config, model="top1", steps=1, rerun=False,
                 geometry_cache=tmp_path / "cached" / "geometry"))
    other = make_dataset(tmp_path / "other")
    ds = create_dataset(other, open_dataset(other).config, exist_ok=True)
    ds.append([make_record(9)])
    ds.tag("v1b")
    with pytest.raises(TrainError, match=r"geometry cache .* another dataset snapshot.*snapshot_id"):
        train(config(other, tmp_path / "elsewhere", tiny_config, dataset=f"{other}@v1b", steps=1, rerun=False,
                     geometry_cache=tmp_path / "cached" / "geometry"))


def test_bfloat16_precision_is_reproducible_and_near_float32(dataset, tmp_path, tiny_config):
    runs = [train(config(dataset, tmp_path / name, tiny_config, rerun=False, precision=p))
            for name, p in (("a", "bfloat16"), ("b", "bfloat16"), ("f", "float32"))]
    a, b, f = (load_checkpoint(r.last).payload for r in runs)
    assert states_equal(a["model_state"], b["model_state"]) and not states_equal(a["model_state"], f["model_state"])
    assert all(v.dtype == torch.float32 for v in a["model_state"].values() if v.is_floating_point())
    assert a["history"]["total"][0] == pytest.approx(f["history"]["total"][0], rel=0.02)
    with pytest.raises(TrainError, match=r"precision: 'bfloat16' \(run\) != 'float32' \(now\)"):
        train(config(dataset, tmp_path / "a", tiny_config, steps=6, rerun=False))
    with pytest.raises(TrainError, match="unknown precision"):
        config(dataset, tmp_path / "x", tiny_config, precision="float16")


def test_refuses_an_unfrozen_dataset_without_allow_unfrozen(dataset, tmp_path, tiny_config):
    for spec in (str(dataset), f"{dataset}@main"):
        with pytest.raises(TrainError, match=r"not a frozen version.*tags: v1.*--allow-unfrozen"):
            train(config(dataset, tmp_path / "run", tiny_config, dataset=spec))
    assert not (tmp_path / "run").exists()
    r = train(config(dataset, tmp_path / "run", tiny_config, dataset=str(dataset), allow_unfrozen=True, steps=1,
                     rerun=False))
    assert r.dataset["tag"] is None and r.dataset["ref"] == "main"


def test_checkpoint_records_provenance_and_manifest_hashes(overfit_run, dataset):
    from vmao_data.manifest import sha256_file

    cfg, r = overfit_run
    ds = open_dataset(f"{dataset}@v1")
    p = load_checkpoint(r.checkpoint, dataset=ds).payload
    assert p["dataset"]["location"] == str(dataset) and p["dataset"]["tag"] == "v1"
    assert p["dataset"]["snapshot_id"] == ds.snapshot_id and p["dataset"]["content_hash"] == ds.content_hash()
    assert p["train_config"] == cfg.to_dict() and p["model_config"] == model_config_to_dict(cfg.model_config)
    assert p["code"]["package"] == "vmao" and p["seed"] == cfg.seed and p["step"] == cfg.steps
    assert p["optimizer_state"]["state"] and isinstance(p["rng"]["torch"], torch.Tensor)
    numerics = p["numerics"]  # what the weights were computed with
    assert numerics["torch"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert numerics["torch"]["threads"] == torch.get_num_threads() and numerics["torch"]["device"] == "cpu"
    assert numerics["blas"][0]["kernel"] and numerics["mujoco"] and numerics["numpy"]["simd_baseline"]
    assert sorted(x.name for x in r.out.glob("ckpt_*.pt")) == ["ckpt_000040.pt", "ckpt_000080.pt"]
    assert (r.out / "last.pt").read_bytes() == r.checkpoint.read_bytes() and not (r.out / "last.pt").is_symlink()
    manifest = json.loads(r.manifest.read_text())
    assert manifest["dataset"]["snapshot_id"] == ds.snapshot_id and manifest["last"] == "ckpt_000080.pt"
    assert all(sha256_file(r.out / name) == h for name, h in manifest["files"].items())
    assert not list(r.out.glob("*.tmp"))


def test_a_checkpoint_refuses_another_snapshot(tmp_path, tiny_config):
    path = make_dataset(tmp_path / "ds")
    r = train(config(path, tmp_path / "run", tiny_config, steps=1, rerun=False))
    ds = create_dataset(path, open_dataset(path).config, exist_ok=True)
    ds.append([make_record(i) for i in (7, 8)])
    ds.tag("v2")
    old, new = open_dataset(f"{path}@v1").snapshot_id, open_dataset(f"{path}@v2").snapshot_id
    assert old != new
    load_checkpoint(r.last, dataset=f"{path}@v1")  # its own snapshot pairs
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(r.last, dataset=f"{path}@v2")
    assert old in str(e.value) and new in str(e.value)
    with pytest.raises(CheckpointError, match=f"{old}.*{new}"):
        load_model(r.last, dataset=open_dataset(f"{path}@v2"))
    with pytest.raises(CheckpointError, match=f"trained on snapshot {old}.*is snapshot {new}"):
        train(config(path, tmp_path / "run", tiny_config, steps=2, dataset=f"{path}@v2", rerun=False))


# ---------------------------------------------------------------- Rerun, sampling, CLI


def test_rrd_opens_with_rerun_cli_and_holds_curves_and_maps(overfit_run):
    import rerun as rr

    _, r = overfit_run
    rerun = shutil.which("rerun")
    assert rerun, "the rerun CLI (rerun-sdk) is not on PATH"
    verify = subprocess.run([rerun, "rrd", "verify", str(r.rrd)], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    printed = subprocess.run([rerun, "rrd", "print", str(r.rrd)], capture_output=True, text=True, timeout=120)
    assert printed.returncode == 0, printed.stderr
    entities = {line.split(" - ")[1] for line in printed.stdout.splitlines() if line.startswith("Chunk(")}
    want = {"/loss/total", "/loss/recon", "/loss/kl", "/loss/val/total", "/loss/val/recon", "/loss/val/kl",
            "/val/scene0/rgb", "/val/scene0/contacts", "/val/scene1/label/finger2", "/val/z_spread_m"}
    want |= {f"/val/scene{i}/{m}/finger{k}" for i in (0, 1) for m in ("z0", "z1", "z2", "posterior") for k in (1, 2)}
    assert want <= entities, sorted(want - entities)
    spread = rr.dataframe.load_recording(str(r.rrd)).view(index="step", contents="/val/z_spread_m") \
        .select().read_all()
    values = [v[0] for v in spread.column("/val/z_spread_m:Scalar").to_pylist() if v]
    assert values and all(0.0 <= v < 1.0 for v in values)  # metres between the codes' argmax contacts


def test_top1_logs_its_map(dataset, tmp_path, tiny_config):
    r = train(config(dataset, tmp_path / "run", tiny_config, model="top1", steps=2))
    assert isinstance(load_model(r.out), Top1Baseline)
    printed = subprocess.run(["rerun", "rrd", "print", str(r.rrd)], capture_output=True, text=True, timeout=120)
    assert "/val/scene0/top1/finger1" in printed.stdout and "/loss/total" in printed.stdout


def test_load_model_and_sample_contacts(overfit_run):
    _, r = overfit_run
    model = load_model(r.out)
    assert isinstance(model, ContactCVAE) and not model.training
    rec = make_record(0)
    xyz, rgb = rec.scan_xyz[0], rec.scan_rgb[0]
    mask = rec.scan_part[0] == 0
    idx, pts = sample_contacts(r.checkpoint, xyz, rgb, mask, k=5, seed=1)
    assert idx.shape == (5, 2) and pts.shape == (5, 2, 3) and mask[idx].all()
    assert np.array_equal(pts, xyz[idx])
    again, _ = sample_contacts(model, xyz, rgb, mask, k=5, seed=1)
    assert np.array_equal(idx, again)  # same seed, same tuples; a model or a checkpoint path alike
    with pytest.raises(ValueError, match="affordance_mask is empty"):
        sample_contacts(model, xyz, rgb, np.zeros(N, bool), k=1, seed=0)


def test_cli_train_json(dataset, tmp_path, tiny_config):
    mc = tmp_path / "tiny.json"
    mc.write_text(json.dumps(model_config_to_dict(tiny_config)))
    out = tmp_path / "runs" / "cli"
    args = ["train", "--dataset", f"{dataset}@v1", "--model", "cvae", "--out", out, "--steps", 3, "--batch", 2,
            "--seed", 1, "--lr", 3e-3, "--sigma", 0.03, "--val-every", 3, "--model-config", mc, "--json"]
    result = CliRunner().invoke(app, list(map(str, args)))
    assert result.exit_code == 0, result.output
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1
    doc = json.loads(lines[0])
    assert Path(doc["checkpoint"]) == out / "ckpt_000003.pt" and Path(doc["checkpoint"]).is_file()
    assert doc["dataset"]["snapshot_id"] == open_dataset(f"{dataset}@v1").snapshot_id and doc["dataset"]["tag"] == "v1"
    assert set(doc["final"]) == {"total", "recon", "kl"} and doc["step"] == 3 and doc["rrd"] == str(out / "train.rrd")
    assert load_checkpoint(out).train_config["sigma"] == 0.03
    refused = CliRunner().invoke(app, ["train", "--dataset", str(dataset), "--out", str(tmp_path / "x"), "--json"])
    assert refused.exit_code == 2 and "not a frozen version" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1 and refused.stdout == ""


def test_a_checkpoint_from_before_the_latent_options_loads_as_it_was_trained(dataset, tmp_path, tiny_config):
    """A checkpoint whose stored model config predates free_bits, latent_inject, xyz_features and
    contact_centroids is read with the values it was trained with, not today's defaults."""
    from vmao_model.checkpoint import LEGACY_MODEL_CONFIG

    legacy = dataclasses.replace(tiny_config, **LEGACY_MODEL_CONFIG)
    r = train(config(dataset, tmp_path / "old", legacy, steps=2, rerun=False))
    payload = torch.load(r.last, weights_only=True)
    for key in LEGACY_MODEL_CONFIG:
        del payload["model_config"][key]
        del payload["train_config"]["model_config"][key]
    torch.save(payload, tmp_path / "old.pt")
    old = load_checkpoint(tmp_path / "old.pt")
    assert old.model_config == legacy
    model, same = load_model(tmp_path / "old.pt"), load_model(r.last)
    rec = make_record(0)
    xyz, rgb = torch.as_tensor(rec.scan_xyz[0])[None], torch.as_tensor(rec.scan_rgb[0], dtype=torch.float32)[None] / 255
    z = torch.zeros(1, legacy.latent_dim)
    with torch.no_grad():
        assert torch.equal(model(xyz, rgb, z=z).logits, same(xyz, rgb, z=z).logits)
