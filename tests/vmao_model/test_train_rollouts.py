"""Rollouts during training: closed-loop episodes of the current checkpoint on held-out scenes,
in metrics.json, the manifest, the checkpoints and train.rrd; training itself unchanged bit for bit.

The dataset is made of real scans of the catalog pliers (4 scenes, 256 points) labelled with the seed
demos, as the evaluation tests make theirs; one episode per rollout keeps the module near a minute.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest
import rerun as rr
import torch
from typer.testing import CliRunner

from vmao_data.cli import app
from vmao_data.explore import trial_seed
from vmao_data.manifest import sha256_file
from vmao_model.checkpoint import load_checkpoint
from vmao_model.train import TrainConfig, TrainError, train

from demo_dataset import demo_dataset
from test_train import TINY

N, ASSET = 256, "pliers_b"
RERUN = shutil.which("rerun")


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    from vmao_data.assets import AssetsConfig, build_assets

    out = tmp_path_factory.mktemp("assets")
    build_assets(AssetsConfig(out=out, catalog=(ASSET,)))
    return out


@pytest.fixture(scope="module")
def dataset(assets, tmp_path_factory):
    """4 scanned scenes (seeds trial_seed(7, i)) with the seed demos as their contacts, tagged v1."""
    path = tmp_path_factory.mktemp("rollout") / "demos"
    extra = {"scan_width": 160, "scan_height": 120,
             "asset_manifest_sha256": sha256_file(assets / ASSET / "manifest.json")}
    return demo_dataset(path, assets, ASSET, n=N, extra=extra)


def config(dataset, out, assets, **kw) -> TrainConfig:
    base = dict(dataset=dataset, out=out, model="cvae", steps=4, batch=2, lr=3e-3, val_fraction=0.25, val_every=2,
                checkpoint_every=100, log_scenes=1, log_codes=2, model_config=TINY, rollout_every=2,
                rollout_episodes=1, rollout_assets=assets, rollout_perception="oracle")
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def runs(dataset, assets, tmp_path_factory):
    """The same 4 steps three ways: with rollouts every 2 steps; without; with, stopped at 2 and resumed."""
    root = tmp_path_factory.mktemp("runs")
    with_ = train(config(dataset, root / "with", assets))
    without = train(config(dataset, root / "without", assets, rollout_every=0))
    first = train(config(dataset, root / "resumed", assets, steps=2))
    first_entry = json.loads((root / "resumed" / "metrics.json").read_text())["rollouts"]
    resumed = train(config(dataset, root / "resumed", assets))
    return {"with": with_, "without": without, "first": first, "first_entries": first_entry, "resumed": resumed}


def weights(run) -> dict:
    return load_checkpoint(run.last).payload["model_state"]


def test_rollouts_leave_training_bitwise_unchanged(runs):
    a, b, c = weights(runs["with"]), weights(runs["without"]), weights(runs["resumed"])
    assert a.keys() == b.keys() == c.keys()
    assert all(torch.equal(a[k], b[k]) and torch.equal(a[k], c[k]) for k in a)
    assert runs["without"].rollouts == [] and not (runs["without"].out / "rollouts").exists()


def test_metrics_hold_one_rollout_per_due_step(runs, dataset):
    r = runs["with"]
    metrics = json.loads(r.metrics.read_text())
    entries = metrics["rollouts"]
    assert [e["step"] for e in entries] == [2, 4] and r.rollouts == entries
    seed = trial_seed(1000, 0)  # the evaluation's first scene
    for e in entries:
        assert e["episodes"] == 1 and e["successes"] in (0, 1) and e["success_rate"] == e["successes"]
        assert sum(e["causes"].values()) == 1 and e["runs"][0]["seed"] == seed
        assert e["seconds"]["total"] > 0 and e["seconds"]["episodes"] > 0
        ckpt = r.out / e["checkpoint"]
        assert e["checkpoint"] == f"ckpt_{e['step']:06d}.pt" and e["checkpoint_sha256"] == sha256_file(ckpt)
        # the rollout folder is an evaluation of that checkpoint, with that run's outcome recorded
        run = json.loads(next((r.out / e["folder"] / "episodes").glob("*/run_0000.json")).read_text())
        assert run["seed"] == seed and run["outcome"]["cause"] == e["runs"][0]["cause"]
        assert "(n=1)" in (r.out / e["folder"] / "table.md").read_text()
        # the checkpoint names the rollout it is scored with
        assert load_checkpoint(ckpt).payload["rollout"] == {"folder": e["folder"], "scene_seeds": [seed],
                                                             "episodes": 1}
    assert 0 < metrics["timing"]["rollout_share"] < 1
    manifest = json.loads(r.manifest.read_text())
    assert [s["step"] for s in manifest["rollouts"]["steps"]] == [2, 4]
    assert manifest["rollouts"]["plan"]["scene_seeds"] == [seed] and manifest["rollouts"]["plan"]["asset"] == ASSET
    assert "rollouts/step_000004/rollout.json" in manifest["files"]
    # a later checkpoint carries the earlier rollouts in its history (as a resume needs them)
    assert [e["step"] for e in load_checkpoint(r.out / "ckpt_000004.pt").payload["history"]["rollouts"]] == [2]


def test_resume_carries_the_rollout_history(runs):
    first, entries = runs["first"], runs["first_entries"]
    resumed = runs["resumed"]
    assert [e["step"] for e in entries] == [2] and resumed.resumed_from == 2
    got = json.loads(resumed.metrics.read_text())["rollouts"]
    assert [e["step"] for e in got] == [2, 4]
    assert got[0] == entries[0]  # read back from its rollout.json, not run again
    assert [e["runs"][0]["cause"] for e in got] == [e["runs"][0]["cause"] for e in runs["with"].rollouts]
    assert (first.out / "train.to000002.rrd").is_file()


def test_a_rollout_stopped_before_its_end_runs_again_on_resume(runs, dataset, assets, tmp_path):
    src = runs["with"]
    before = src.metrics.read_bytes()
    train(config(dataset, src.out, assets))  # finished, nothing missing: nothing rewritten
    assert src.metrics.read_bytes() == before
    out = tmp_path / "run"
    shutil.copytree(src.out, out)
    (out / "rollouts" / "step_000004" / "rollout.json").unlink()  # as if killed during the last rollout
    again = train(config(dataset, out, assets))
    assert [e["step"] for e in again.rollouts] == [2, 4] and again.rollouts[1]["logged"] is False
    assert again.rollouts[1]["runs"] == src.rollouts[1]["runs"]  # the same seeded episode, the same outcome
    assert json.loads((out / "metrics.json").read_text())["rollouts"] == again.rollouts


def _entities(rrd) -> set[str]:
    out = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return set(re.findall(r" - (/\S+) - columns", out.stdout))


def test_recording_holds_the_rollout_curves_and_episodes(runs):
    assert RERUN, "the rerun CLI (rerun-sdk) is not on PATH"
    r = runs["with"]
    verify = subprocess.run([RERUN, "rrd", "verify", str(r.rrd)], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    entities = _entities(r.rrd)
    want = {"/loss/total", "/rollout/success_rate", "/rollouts/scene0/scan", "/rollouts/scene0/contacts",
            "/rollouts/scene0/probability/finger1", "/rollouts/scene0/outcome"}
    for step in (2, 4):
        base = f"/rollouts/step_{step:06d}/run0"
        want |= {f"{base}/world/scan", f"{base}/world/contacts/arm0", f"{base}/world/object/link_0",
                 f"{base}/world/arm0/links/robot0_right_l0", f"{base}/events", f"{base}/outcome",
                 f"{base}/plots/goal_distance/link_0"}
    want |= {f"/rollout/causes/{c}" for c in runs["with"].rollouts[-1]["causes"]}
    assert want <= entities, sorted(want - entities)
    # the success curve, read back: one value per rollout step, equal to metrics.json's
    rec = rr.dataframe.load_recording(str(r.rrd))
    table = rec.view(index="step", contents="/rollout/success_rate").select().read_all()
    steps = table.column("step").to_pylist()
    col = next(n for n in table.column_names if n.startswith("/rollout/success_rate:"))
    values = [v[0] for v in table.column(col).to_pylist()]
    assert steps == [2, 4] and values == [e["success_rate"] for e in r.rollouts]
    # the resumed run's new segment re-logs the curve of the rollout before the resume
    assert {"/rollout/success_rate", "/rollouts/step_000004/run0/world/scan"} <= _entities(runs["resumed"].rrd)


def test_bad_rollout_input_is_refused_before_anything_is_written(dataset, assets, tmp_path):
    with pytest.raises(TrainError, match="rollout_every must be >= 0"):
        config(dataset, tmp_path / "a", assets, rollout_every=-1)
    with pytest.raises(TrainError, match="rollout_episodes must be >= 1"):
        config(dataset, tmp_path / "a", assets, rollout_episodes=0)
    (tmp_path / "empty").mkdir()
    with pytest.raises(TrainError, match=f"built asset '{ASSET}'.*{tmp_path / 'empty'}"):
        train(config(dataset, tmp_path / "b", tmp_path / "empty"))
    with pytest.raises(TrainError, match="held-out scenes.*--rollout-seed"):  # trial_seed(7, 0) is episode 0's
        train(config(dataset, tmp_path / "c", assets, rollout_seed=7))
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()
    refused = CliRunner().invoke(app, ["train", "--dataset", dataset, "--out", str(tmp_path / "d"),
                                       "--rollout-every", "-1", "--json"])
    assert refused.exit_code == 2 and "rollout_every must be >= 0" in refused.stderr
