"""Write pipelines/paper/ROBOT_ASSET.toml, the paper's 14 experiments (Table 1, appendix D).

Each grasp order that is evaluated is also explored: the labels of an order come from episodes
executed in that order (a sequential grasp meets a part hanging from a lifted one, a parallel
grasp meets the object at rest), so each order has its own dataset, frozen version, V-MAO and
Top-1 checkpoints, and evaluations. Run: ``python scripts/paper_pipelines.py`` (rewrites the files).
"""

from __future__ import annotations

from pathlib import Path

STAND_INS = {"laptop_a": "10213", "laptop_b": "10356", "laptop_c": "11778", "pliers_a": "100144",
             "pliers_b": "100182", "pliers_c": "102285"}
SCAN = 'scan_points = 8192\nscan_width = 640\nscan_height = 480\n'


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
        out.append(f'[[stage]]\nkind = "explore"\ndataset = "{dataset}"\nasset = "{asset}"\nrobot = "{robot}"\n'
                   f'arms = {arms}\norder = "{order}"\nsuccesses = 500\nmax_trials = 10000\nbatch_size = 16\n'
                   f'workers = 2\n{SCAN}seed = 0\n')
        out.append(f'[[stage]]\nkind = "tag"\ndataset = "{dataset}"\ntag = "paper-v1"\n'
                   f'publish = "datasets/paper_{name}_{slug}"\n')
        for model in ("cvae", "top1"):
            out.append(f'[[stage]]\nkind = "train"\nmodel = "{model}"\nsteps = 20000\nbatch = 8\n'
                       f'out = "runs/{slug}/{model}"\n')
            out.append(f'[[stage]]\nkind = "evaluate"\nasset = "{asset}"\nrobot = "{robot}"\narms = {arms}\n'
                       f'order = "{order}"\nruns = 50\nworkers = 2\n{SCAN}')
    return "\n".join(out)


def main() -> None:
    folder = Path(__file__).resolve().parent.parent / "pipelines" / "paper"
    for robot in ("sawyer", "panda"):
        for asset in (*STAND_INS, "three_sticks"):
            (folder / f"{robot}_{asset}.toml").write_text(pipeline(robot, asset))


if __name__ == "__main__":
    main()
