"""A model worth sampling from (issue 12, part 3): trained a few hundred steps on a tiny explored
dataset, its sampled contacts, executed in closed loop on known scenes, succeed no less often than
the seed demos on the same scenes.

Everything is real and small: exploration (Algorithm 1) of the catalog pliers at 1024 points (240 x
180 scans), a tiny CVAE trained 300 steps on the frozen version, the evaluation's own runs (oracle
perception, the scenes ``trial_seed(1000, r)``), and the seed demos (``control.demo_contacts``, as
exploration's first rounds execute them) on those same scenes. About two and a half minutes on 2
cores. At 256 points (160 x 120) the same check fails: the model 1 of 4 (2 ``grasp_missed``), the
demos 4 of 4 -- a handle is a point or two wide there.
"""

import json

import pyarrow.parquet as pq
import pytest

from vmao_data.control import EpisodeConfig, demo_contacts, run_episode
from vmao_data.dataset import open_dataset
from vmao_data.evaluate import EvaluateConfig, evaluate
from vmao_data.explore import ExploreConfig, explore, trial_seed
from vmao_data.scene import SceneConfig, build_scene
from vmao_model.train import TrainConfig, train

from test_evaluate import TINY

ASSET, ORDER, N, SCENES = "pliers_b", "sequential", 1024, 4
SCAN = dict(scan_points=N, scan_width=240, scan_height=180)


@pytest.fixture(scope="module")
def explored_checkpoint(catalog_assets, tmp_path_factory):
    root = tmp_path_factory.mktemp("learned")
    path = str(root / "explored")
    r = explore(ExploreConfig(dataset=path, asset=ASSET, assets_dir=catalog_assets, order=ORDER, successes=6,
                              max_trials=8, batch_size=4, **SCAN))
    assert r.successes >= 3, r.causes  # something to learn from
    open_dataset(path).tag("v1")
    result = train(TrainConfig(dataset=f"{path}@v1", out=root / "run", model="cvae", steps=300, batch=2, lr=3e-3,
                               val_fraction=0.2, val_every=100, checkpoint_every=300, model_config=TINY, rerun=False))
    return result.checkpoint, r


def test_sampled_contacts_succeed_no_less_than_the_seed_demos_on_the_same_scenes(catalog_assets, explored_checkpoint,
                                                                                 tmp_path):
    checkpoint, explored = explored_checkpoint
    out = tmp_path / "evaluation"
    r = evaluate(EvaluateConfig(checkpoint=checkpoint, asset=ASSET, out=out, assets_dir=catalog_assets, order=ORDER,
                                runs=SCENES, perception="oracle", **SCAN))
    rows = pq.read_table(r.cell_parquet).to_pylist()
    model = [row["success"] for row in rows]
    demos = []
    for row in rows:  # the seed demos on the very scenes the model's runs met
        assert row["seed"] == trial_seed(1000, row["run"])
        scene = build_scene(SceneConfig(asset=ASSET, assets_dir=catalog_assets, seed=row["seed"]))
        contacts = demo_contacts(scene, row["seed"], ORDER)
        demos.append(run_episode(scene, contacts, EpisodeConfig(order=ORDER, seed=row["seed"])).success)
    causes = [json.loads(p.read_text())["outcome"]["cause"]
              for p in sorted((out / "episodes" / r.cell).glob("run_*.json"))]
    assert sum(demos) >= 1, f"the seed demos fail every scene: the comparison would say nothing ({causes})"
    assert sum(model) >= sum(demos), (f"model {sum(model)} of {SCENES} ({causes}), demos {sum(demos)} of "
                                      f"{SCENES}; trained on {explored.successes} successes of {explored.episodes}")
