"""Algorithm 1 into a dataset: determinism across workers and backends, kill -9 and resume, bad input."""

import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from vmao_data.cli import app
from vmao_data.dataset import open_dataset
from vmao_data.errors import VmaoError
from vmao_data.explore import ExploreConfig, demo_pool, explore, perturb_contacts, pool_entry, trial_seed
from vmao_data.explore_backends import pack_asset, unpack_asset
from vmao_data.manifest import sha256_tree

SMALL = dict(asset="pliers_b", successes=50, max_trials=4, batch_size=2, scan_points=256, scan_width=160,
             scan_height=120)


def test_perturbation_moves_a_pinch_within_radius_on_its_faces(catalog_assets):
    """Finger 1 moves to an affordance point of its part within r; finger 2 keeps the pair's offset."""
    asset = json.loads((catalog_assets / "pliers_b" / "asset.json").read_text())
    asset["dir"] = str(catalog_assets / "pliers_b")
    cloud = dict(np.load(catalog_assets / "pliers_b" / "points.npz"))
    base = demo_pool(asset)[0]
    rng = np.random.default_rng(0)
    moves = []
    for _ in range(20):
        moved = perturb_contacts(rng, base, cloud, 0.01)
        for part, ((f1, f2), (g1, g2)) in enumerate(zip(base, moved)):
            moves.append(np.linalg.norm(g1 - f1))
            assert moves[-1] < 0.01
            hit = np.flatnonzero((np.abs(cloud["xyz"] - g1).max(axis=1) < 1e-6))
            assert len(hit) and cloud["affordance"][hit].all() and (cloud["part"][hit] == part).all()
            # finger 2 keeps the seed pair's offset (to 1 um): the pinch is moved, not tilted
            np.testing.assert_allclose(g2 - g1, f2 - f1, atol=6e-7)
    assert np.median(moves) > 0.003  # it does move


def test_perturbation_keeps_a_laptop_lid_pinch_straight_across():
    """A pinch across a 10 mm plate whose pinched bottom face is sparse: the old independent moves
    tilted it; now both fingers move together, and the leading one stays on its own face."""
    grid = np.stack(np.meshgrid(np.arange(0, 0.1, 0.004), np.arange(0, 0.1, 0.004)), -1).reshape(-1, 2)
    top = np.c_[grid[:, 0], grid[:, 1], np.full(len(grid), 0.01)]
    bottom = np.c_[grid[::7, 0], grid[::7, 1], np.zeros(len(grid[::7]))]  # ~1 point per 13 mm
    rim = np.c_[np.full(25, 0.1), np.linspace(0, 0.1, 25), np.full(25, 0.005)]
    xyz = np.concatenate([top, bottom, rim])
    normal = np.concatenate([np.tile([0, 0, 1.0], (len(top), 1)), np.tile([0, 0, -1.0], (len(bottom), 1)),
                             np.tile([1.0, 0, 0], (len(rim), 1))])
    cloud = {"xyz": xyz.astype(np.float32), "normal": normal.astype(np.float32),
             "part": np.zeros(len(xyz), np.int16), "affordance": np.ones(len(xyz), bool)}
    pinch = [(np.array([0.098, 0.05, 0.01]), np.array([0.098, 0.05, 0.0]))]  # at the rim, like a seed demo
    rng = np.random.default_rng(1)
    for _ in range(30):
        (f1, f2), = perturb_contacts(rng, pinch, cloud, 0.01)
        np.testing.assert_allclose(f2 - f1, [0, 0, -0.01], atol=1e-9)
        assert f1[2] == pytest.approx(0.01)  # finger 1 on its face
        assert not np.isclose(f1[0], 0.1) and not np.isclose(f2[0], 0.1)  # never on the rim


def test_trial_seed_depends_on_seed_and_index_only():
    assert trial_seed(3, 7) == trial_seed(3, 7)
    assert len({trial_seed(3, i) for i in range(50)}) == 50 and trial_seed(3, 7) != trial_seed(4, 7)


def test_same_content_with_one_two_workers_ray_and_a_model_built_per_trial(catalog_assets, tmp_path):
    hashes, results = {}, {}
    for name, kw in {"one": dict(workers=1), "two": dict(workers=2), "ray": dict(workers=2, backend="ray"),
                     "per_trial": dict(workers=1, reuse_model=False)}.items():
        r = results[name] = explore(ExploreConfig(dataset=str(tmp_path / name), assets_dir=catalog_assets, **SMALL,
                                                  **kw))
        assert r.episodes == 4
        hashes[name] = open_dataset(str(tmp_path / name)).content_hash()
    # a reused model (one or two workers, local or Ray) and a model composed and compiled per trial
    assert hashes["one"] == hashes["two"] == hashes["ray"] == hashes["per_trial"]
    # the reused model is compiled once per worker, the per-trial one never ahead of a trial
    assert results["one"].phase_seconds["compile"] > 0 and results["per_trial"].phase_seconds["compile"] == 0
    assert set(results["one"].phase_seconds) == {"compile", "build", "scan", "plan", "simulate", "other", "write"}
    assert results["per_trial"].phase_seconds["build"] > 10 * results["one"].phase_seconds["build"]
    ds = open_dataset(str(tmp_path / "one"))
    assert [int(i) for i in ds.episode_ids()] == [0, 1, 2, 3]
    assert len(ds.log()) >= 2  # one commit per round of 2 (plus the creation)
    rec = ds.read(0)
    assert rec.scan_xyz.shape == (2, 256, 3) and rec.contact_points.shape == (2, 2, 3)  # sequential: 2 scans
    assert rec.cause in ("success", "ik_failed", "no_path", "grasp_missed", "slipped", "arms_collided",
                         "goal_not_reached", "timeout")
    # Scan per grasp group (paper 3.2): in an episode that reached its second group, the second scan
    # shows the root part lifted, and the second arm's contacts index that scan, on its part.
    reached = [ds.read(int(i)) for i in ds.episode_ids() if ds.read(int(i)).scans_taken == 2]
    assert reached, "no episode of the small run reached its second grasp group"
    for rec in reached:
        root = int(rec.contact_part[0]) if rec.contact_scan[0] == 0 else int(rec.contact_part[1])
        second = int(np.flatnonzero(rec.contact_scan == 1)[0])
        assert rec.scan_part_poses[1, root, 2] - rec.scan_part_poses[0, root, 2] > 0.02  # lifted between the scans
        z = [np.median(rec.scan_xyz[g][rec.scan_part[g] == root][:, 2]) for g in (0, 1)]
        assert z[1] - z[0] > 0.02
        on = rec.scan_part[1][rec.contact_index[second]]
        assert (on == rec.contact_part[second]).all()
        for f in (0, 1):  # the nearest point of the second scan to the finger's contact point there
            d = np.linalg.norm(rec.scan_xyz[1] - rec.contact_points[second, f], axis=1)
            assert rec.contact_index[second, f] == np.argmin(d) and d.min() < 0.02


def test_kill_during_exploration_then_resume(catalog_assets, tmp_path):
    path = str(tmp_path / "killed")
    args = [sys.executable, "-m", "vmao_data.cli", "explore", "--dataset", path, "--asset", "pliers_b",
            "--successes", "50", "--max-trials", "6", "--batch-size", "2", "--scan-points", "256",
            "--scan-width", "160", "--scan-height", "120", "--assets", str(catalog_assets)]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        while time.time() < deadline:  # wait for the first committed round, then kill -9
            time.sleep(0.5)
            try:
                if len(open_dataset(path)) >= 2:
                    break
            except VmaoError:
                continue
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    committed = len(open_dataset(path))
    assert 2 <= committed < 6
    done = subprocess.run(args + ["--resume", "--json", "--progress-every", "0"], capture_output=True, text=True,
                          timeout=400)
    assert done.returncode == 0, done.stderr[-2000:]
    # not a terminal: a progress line per round, with trials, successes, rate and ETA
    lines = [ln for ln in done.stderr.splitlines() if ln.startswith("explore: ")]
    assert lines and lines[-1].startswith("explore: 6/6 trials, ") and "trials/min, ETA " in lines[-1]
    assert all(re.fullmatch(r"explore: \d+/6 trials, \d+/50 successes, [\d.]+ trials/min, ETA (\d+m\d\ds|\?)", ln)
               for ln in lines), lines
    ds = open_dataset(path)
    ids = [int(i) for i in ds.episode_ids()]
    assert ids == list(range(6))  # every committed episode kept, no duplicates, final count right
    assert ds.verify().ok
    # the same content as an uninterrupted run
    straight = explore(ExploreConfig(dataset=str(tmp_path / "straight"), assets_dir=catalog_assets,
                                     **{**SMALL, "max_trials": 6}))
    assert straight.episodes == 6
    assert open_dataset(str(tmp_path / "straight")).content_hash() == ds.content_hash()


def test_bad_input(catalog_assets, tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["explore", "--dataset", str(tmp_path / "d"), "--asset", "spoon", "--assets",
                            str(catalog_assets)])
    assert r.exit_code == 2 and "unknown asset 'spoon'" in r.output
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("not a dataset")
    r = runner.invoke(app, ["explore", "--dataset", str(tmp_path / "other"), "--asset", "pliers_b", "--assets",
                            str(catalog_assets)])
    assert r.exit_code == 2 and "other" in r.output
    assert sorted(p.name for p in (tmp_path / "other").iterdir()) == ["notes.txt"]
    # --resume with a different config
    explore(ExploreConfig(dataset=str(tmp_path / "d1"), assets_dir=catalog_assets, **{**SMALL, "max_trials": 2}))
    r = runner.invoke(app, ["explore", "--dataset", str(tmp_path / "d1"), "--asset", "pliers_b", "--successes", "50",
                            "--max-trials", "2", "--batch-size", "2", "--scan-points", "256", "--radius", "0.05",
                            "--resume", "--assets", str(catalog_assets)])
    assert r.exit_code == 2 and "radius" in r.output
    assert len(open_dataset(str(tmp_path / "d1"))) == 2


def test_shipped_asset_unpacks_as_built_and_is_checked_against_its_manifest(catalog_assets, tmp_path):
    packed = pack_asset(catalog_assets / "pliers_b")
    root = unpack_asset(packed, tmp_path / "cache")
    assert root == tmp_path / "cache" / packed["sha256"]
    shipped = sha256_tree(root / "pliers_b")
    built = sha256_tree(catalog_assets / "pliers_b")
    assert shipped == {k: v for k, v in built.items() if k in shipped} and "points.npz" in shipped
    assert unpack_asset(packed, tmp_path / "cache") == root  # once
    bad = {**packed, "files": {**packed["files"], "points.npz": packed["files"]["points.npz"][:-1] + b"x"}}
    with pytest.raises(VmaoError, match="points.npz does not match its manifest"):
        unpack_asset(bad, tmp_path / "cache2")
    assert list((tmp_path / "cache2").iterdir()) == []  # nothing half-written


class ScriptedBackend:
    """Trials that run when their result is read. A trial's record remembers the pool it was given
    (its length in ``sim_steps``, its key in ``cause``); ``log`` is the order of submits and reads."""

    concurrent, workers = True, 2

    def __init__(self, successes: set[int]):
        self.successes, self.log, self.trials = successes, [], {}

    def submit(self, i, pool, key):
        self.log.append(("submit", i))
        self.trials[i] = (len(pool), key)
        return i

    def result(self, handle):
        from vmao_data.trial import TrialOutput

        self.log.append(("read", handle))
        n, key = self.trials[handle]
        return TrialOutput(fake_record(handle, handle in self.successes, n, key.hex()), {})

    def cancel(self, handles):
        self.log.append(("cancel", tuple(handles)))


def fake_record(i: int, success: bool, pool_size: int, key: str):
    from vmao_data.dataset import EpisodeRecord

    poses = np.tile([0.1 * i, 0.0, 0.8, 1.0, 0.0, 0.0, 0.0], (2, 1))
    z = np.zeros
    return EpisodeRecord(episode_id=i, seed=i, scan_xyz=z((2, 4, 3), np.float32), scan_rgb=z((2, 4, 3), np.uint8),
                         scan_part=z((2, 4), np.int16), contact_points=np.full((2, 2, 3), 0.01 * i, np.float32),
                         contact_index=z((2, 2), np.int32), contact_part=np.array([0, 1], np.int16),
                         contact_scan=np.array([0, 1], np.int16), scan_part_poses=np.stack([poses, poses]),
                         scans_taken=2, success=success,
                         cause=key, initial_part_poses=poses, goal_part_poses=poses, final_part_poses=poses,
                         initial_joints=z(1), goal_joints=z(1), final_joints=z(1), part_errors=z((2, 2)),
                         sim_steps=pool_size)


def test_the_next_round_is_queued_while_one_is_read_and_samples_from_the_pool_two_rounds_back():
    from vmao_data.explore import Pools, _Rounds, pool_entry

    successes = {1, 5, 6}
    backend = ScriptedBackend(successes)
    pools = Pools([None])
    rounds = _Rounds(backend, pools, batch=4, start=0, budget=12)
    seen = []
    for k in range(3):  # what explore() does per round, without a dataset
        outs = list(rounds.run(k))
        seen += outs
        for out in outs:
            if out.record.success:
                pools.add(out.record.episode_id, pool_entry(out.record))
        pools.known = 4 * (k + 1)
    assert rounds.cancel() == 0 and rounds.ids(3) == []
    # trial i of round k ran with the seed pool plus the successes of rounds before k-1
    expected = {i: 1 + sum(1 for s in successes if s < 4 * (i // 4 - 1)) for i in range(12)}
    assert [o.record.episode_id for o in seen] == list(range(12))
    assert {o.record.episode_id: o.record.sim_steps for o in seen} == expected
    # round k+1 is queued before round k's first result is read: the workers never wait for a commit
    log = backend.log
    for k in range(2):
        assert log.index(("submit", 4 * (k + 1))) < log.index(("read", 4 * k))
    with pytest.raises(ValueError, match="not known yet"):
        Pools([None]).before(4)


def explore_for_probe(assets_dir, out) -> str:
    """A small exploration whose first round succeeds, so the second round perturbs grown tuples."""
    explore(ExploreConfig(dataset=out, assets_dir=assets_dir, **{**SMALL, "max_trials": 4}))
    ds = open_dataset(out)
    [pool_entry(ds.read(i)) for i in ds.episode_ids() if ds.read(i).success]
    return ds.content_hash()


def test_exploration_calls_no_blas(catalog_assets, tmp_path):
    """Perturbed tuples, scans, episodes, pool entries and the dataset write: no OpenBLAS routine,
    whose kernel (and summation order) differs by CPU, on the way to a dataset's bytes."""
    from blasprobe import blas_calls

    assert blas_calls(explore_for_probe, assets_dir=catalog_assets, out=str(tmp_path / "probe")) == {}
