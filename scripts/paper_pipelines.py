"""Write pipelines/paper/ROBOT_ASSET.toml, the paper's 14 experiments (Table 1, appendix D), and
pipelines/paper-small.toml, a reduced run of two of them into one table beside the paper's numbers.

Each grasp order that is evaluated is also explored: the labels of an order come from episodes
executed in that order (a sequential grasp meets a part hanging from a lifted one, a parallel
grasp meets the object at rest), so each order has its own dataset, frozen version, V-MAO and
Top-1 checkpoints, and evaluations. Run: ``python scripts/paper_pipelines.py`` (rewrites the files).
"""

from __future__ import annotations

import json
from pathlib import Path

from vmao_data.paper_table import STAND_INS

SCAN = 'scan_points = 8192\nscan_width = 640\nscan_height = 480\n'
SMALL_SCAN = 'scan_points = 2048\n'
SMALL_ASSETS = ("pliers_b", "laptop_c")


def _explore(dataset: str, asset: str, robot: str, arms: int, order: str, budget: str, scan: str) -> str:
    return (f'[[stage]]\nkind = "explore"\ndataset = "{dataset}"\nasset = "{asset}"\nrobot = "{robot}"\n'
            f'arms = {arms}\norder = "{order}"\n{budget}workers = 2\n{scan}seed = 0\n')


def _train_and_evaluate(asset: str, robot: str, arms: int, order: str, runs_dir: str, training: str,
                        scan: str) -> list[str]:
    """Train V-MAO (cvae) and the Top-1 baseline on the last frozen version, evaluating each in ``order``."""
    out = []
    for model in ("cvae", "top1"):
        out.append(f'[[stage]]\nkind = "train"\nmodel = "{model}"\n{training}out = "{runs_dir}/{model}"\n')
        out.append(f'[[stage]]\nkind = "evaluate"\nasset = "{asset}"\nrobot = "{robot}"\narms = {arms}\n'
                   f'order = "{order}"\nruns = 50\nworkers = 2\n{scan}')
    return out


def pipeline(robot: str, asset: str) -> str:
    sticks = asset == "three_sticks"
    arms = 3 if sticks else 2
    orders = ("sequential", "sequential-parallel", "parallel") if sticks else ("sequential", "parallel")
    name = f"{robot}_{asset}"
    what = asset if sticks else f"{asset} (stand-in for PartNet-Mobility {STAND_INS[asset]})"
    table = "Table 1 and appendix D" if sticks else "Table 1"
    out = [f"# The paper's experiment for {what} with {arms} x {robot}: per grasp order,\n"
           "# explore contact labels in that order, freeze, train V-MAO (CVAE) and the Top-1 baseline, and\n"
           f"# evaluate both in that order on 50 seeded runs (paper: {table}). Not run in CI: days on 2 cores.\n"
           "# Written by scripts/paper_pipelines.py.\n",
           f'[pipeline]\nname = "{name}"\nworkdir = "out/paper/{name}"\n',
           f'[[stage]]\nkind = "build-assets"\ncatalog = ["{asset}"]\n']
    for order in orders:
        slug = order.replace("-", "_")
        dataset = f"datasets/{asset}_{robot}_{slug}"
        out.append(_explore(dataset, asset, robot, arms, order,
                            'successes = 500\nmax_trials = 10000\nbatch_size = 16\n', SCAN))
        out.append(f'[[stage]]\nkind = "tag"\ndataset = "{dataset}"\ntag = "paper-v1"\n'
                   f'publish = "datasets/paper_{name}_{slug}"\n')
        out += _train_and_evaluate(asset, robot, arms, order, f"runs/{slug}", 'steps = 20000\nbatch = 8\n', SCAN)
    return "\n".join(out)


def small() -> str:
    """pipelines/paper-small.toml: Sawyer, pliers_b and laptop_c, both orders, both methods, one table."""
    out = ["# A small run of the paper's Table 1: 2 x Sawyer, pliers_b (stand-in for PartNet-Mobility 100182) and\n"
           "# laptop_c (stand-in for 11778); per object and grasp order (sequential, parallel): explore 40 successes\n"
           "# in that order, freeze as small-v1, train V-MAO (CVAE) and the Top-1 baseline (1200 steps), evaluate\n"
           "# each on 50 seeded runs (estimated perception) into one evaluation folder, and write table1.md there:\n"
           "# our rates beside the paper's (`vmao-data table out/paper-small/evaluation`).\n"
           "# Time on 2 cores: 1 h 10 min (c5e305b, 2026-12-25, a niced test run beside it for its first 10 min).\n"
           "# Not run in CI.\n"
           "# The paper's real objects instead: in build-assets, partnet_root = a PartNet-Mobility folder (DIR/ID/;\n"
           "# here \"../shared/realdata/partnet-mobility\" from the repository root) and\n"
           f"# ids = {json.dumps([STAND_INS[a] for a in SMALL_ASSETS])} in place of catalog, and asset = \"ID\" in the "
           "explore and evaluate\n# stages: the table maps an asset named by its id to itself.\n"
           "# Written by scripts/paper_pipelines.py.\n",
           '[pipeline]\nname = "paper-small"\nworkdir = "out/paper-small"\n',
           f'[[stage]]\nkind = "build-assets"\ncatalog = {json.dumps(list(SMALL_ASSETS))}\n']
    for asset in SMALL_ASSETS:
        for order in ("sequential", "parallel"):
            dataset = f"datasets/{asset}_sawyer_{order}"
            out.append(_explore(dataset, asset, "sawyer", 2, order,
                                'successes = 40\nmax_trials = 200\nbatch_size = 8\n', SMALL_SCAN))
            out.append(f'[[stage]]\nkind = "tag"\ndataset = "{dataset}"\ntag = "small-v1"\n')
            out += _train_and_evaluate(asset, "sawyer", 2, order, f"runs/{asset}/{order}",
                                       'steps = 1200\nbatch = 2\n', SMALL_SCAN)
    out.append('[[stage]]\nkind = "table"\nevaluation = "evaluation"\n')
    return "\n".join(out)


def main() -> None:
    root = Path(__file__).resolve().parent.parent / "pipelines"
    for robot in ("sawyer", "panda"):
        for asset in (*STAND_INS, "three_sticks"):
            (root / "paper" / f"{robot}_{asset}.toml").write_text(pipeline(robot, asset))
    (root / "paper-small.toml").write_text(small())


if __name__ == "__main__":
    main()
