"""Table 1 in the paper's layout, our success rates beside the paper's.

- ``PAPER``: the success rates (%) printed in the paper's Table 1 (Sawyer and Panda, two-part
  objects) and in its appendix table (three Sawyer arms, the three-stick object), keyed by
  (robot, method, grasp order, object): robot and method as the toolkit names them (``sawyer``,
  ``panda``; ``Top-1 Point``, ``V-MAO``), the object by its PartNet-Mobility id (the appendix's
  object, which has none: ``three_sticks``). The paper averages 50 runs per cell.
- ``STAND_INS``: catalog object -> the paper's id it stands in for (from the catalog itself);
  :func:`paper_id` also maps an asset built from real data, named by its id, to that id.
- :func:`write_paper_table`: ``table1.md`` and ``table1.csv`` in an evaluation folder, counted from
  the per-run rows of its current cells (:func:`vmao_data.evaluate.read_cells`, the rows
  ``table.md`` is counted from; stale cells are left out and named under the table). Rows: robot,
  method, grasp order in the paper's order; one column per evaluated object; one block per
  perception mode (modes are never merged).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pyarrow as pa
import pyarrow.csv as pacsv

from vmao_data.errors import VmaoError
from vmao_data.evaluate import PERCEPTION_NOTE, read_cells, wilson_interval

PAPER_OBJECTS = ("100144", "100182", "102285", "10213", "10356", "11778")  # Table 1's columns
THREE_STICKS = "three_sticks"
ROBOTS = ("sawyer", "panda")
METHODS = ("Top-1 Point", "V-MAO")
ORDERS = ("parallel", "sequential-parallel", "sequential")  # the paper's row order

_TABLE1 = {  # (robot, method, order): the printed row, one rate per object of PAPER_OBJECTS
    ("sawyer", "Top-1 Point", "parallel"): (90.0, 92.0, 86.0, 96.0, 88.0, 90.0),
    ("sawyer", "Top-1 Point", "sequential"): (82.0, 78.0, 88.0, 92.0, 84.0, 86.0),
    ("sawyer", "V-MAO", "parallel"): (94.0, 90.0, 90.0, 96.0, 90.0, 94.0),
    ("sawyer", "V-MAO", "sequential"): (92.0, 86.0, 92.0, 96.0, 88.0, 90.0),
    ("panda", "Top-1 Point", "parallel"): (50.0, 20.0, 48.0, 90.0, 92.0, 88.0),
    ("panda", "Top-1 Point", "sequential"): (62.0, 42.0, 70.0, 78.0, 82.0, 70.0),
    ("panda", "V-MAO", "parallel"): (52.0, 36.0, 64.0, 90.0, 84.0, 88.0),
    ("panda", "V-MAO", "sequential"): (72.0, 76.0, 78.0, 88.0, 86.0, 86.0),
}
_THREE_STICKS = {  # the appendix's table: (robot, method, order) -> rate
    ("sawyer", "Top-1 Point", "parallel"): 80.0,
    ("sawyer", "Top-1 Point", "sequential-parallel"): 86.0,
    ("sawyer", "Top-1 Point", "sequential"): 90.0,
    ("sawyer", "V-MAO", "parallel"): 86.0,
    ("sawyer", "V-MAO", "sequential-parallel"): 86.0,
    ("sawyer", "V-MAO", "sequential"): 92.0,
}
PAPER: dict[tuple[str, str, str, str], float] = {
    **{(*row, obj): rate for row, rates in _TABLE1.items() for obj, rate in zip(PAPER_OBJECTS, rates)},
    **{(*row, THREE_STICKS): rate for row, rate in _THREE_STICKS.items()},
}


def _stand_ins() -> dict[str, str]:
    from vmao_data.catalog import catalog_objects

    return {name: obj.stand_in_for for name, (obj, _) in catalog_objects().items() if obj.stand_in_for}


STAND_INS = _stand_ins()  # e.g. "pliers_b" -> "100182"


def paper_id(asset: str) -> str | None:
    """The paper's object an asset is or stands in for: a catalog stand-in's id, the id of an asset
    built from PartNet-Mobility data (named by its id, e.g. ``100182``), ``three_sticks``; else None."""
    if asset in STAND_INS:
        return STAND_INS[asset]
    return asset if asset.isdigit() or asset == THREE_STICKS else None


def paper_rate(robot: str, method: str, order: str, asset: str) -> float | None:
    """The paper's rate (%) for an evaluated asset's cell, None where the paper has none."""
    return PAPER.get((robot, method, order, paper_id(asset) or ""))


@dataclasses.dataclass(frozen=True)
class Cell:
    """One evaluated cell of an evaluation folder, counted from its per-run rows."""

    name: str  # cells/NAME.parquet
    robot: str
    method: str
    order: str
    mode: str  # perception mode
    asset: str
    runs: int
    successes: int
    checkpoint_sha256: str

    @property
    def row(self) -> tuple[str, str, str]:
        return (self.robot, self.method, self.order)

    @property
    def paper(self) -> float | None:
        return paper_rate(*self.row, self.asset)


def current_cells(evaluation_dir: Path) -> tuple[list[Cell], list[tuple[str, str]]]:
    """The current cells of an evaluation folder and (name, reason) of its stale ones."""
    folder = Path(evaluation_dir)
    if not folder.is_dir():
        raise VmaoError(f"{folder}: no such evaluation folder")
    current, stale = read_cells(folder)
    if not current and not stale:
        raise VmaoError(f"{folder}: holds no evaluated cells (cells/*.parquet); run `vmao-data evaluate --out "
                        f"{folder}` or an evaluate stage into it first")
    cells = [Cell(name, r[0]["robot"], r[0]["method"], r[0]["order"], r[0]["perception_mode"], r[0]["asset"],
                  len(r), sum(bool(x["success"]) for x in r), r[0]["checkpoint_sha256"]) for name, r in current.items()]
    return cells, stale


def _rank(value: str, known: tuple[str, ...]) -> tuple:
    return (known.index(value) if value in known else len(known), value)


def _column_key(asset: str) -> tuple:
    return (*_rank(paper_id(asset) or "", (*PAPER_OBJECTS, THREE_STICKS)), asset)


def _heading(asset: str) -> str:
    pid = paper_id(asset)
    return asset if pid in (None, asset) else f"{asset} ({pid})"


def _pct(rate: float | None) -> str:
    return "–" if rate is None else f"{rate:.1f}"


def _entry(cell: Cell | None, paper: float | None) -> str:
    """``ours % [low, high] (runs) · paper %``; ``–`` for what is missing."""
    if cell is None:
        return "–" if paper is None else f"– · {_pct(paper)}"
    lo, hi = wilson_interval(cell.successes, cell.runs)
    return (f"{100 * cell.successes / cell.runs:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] ({cell.runs}) · "
            f"{_pct(paper)}")


def _row_key(row: tuple[str, str, str]) -> tuple:
    robot, method, order = row
    return (_rank(robot, ROBOTS), _rank(method, METHODS), _rank(order, ORDERS))


def _block(mode: str, cells: list[Cell]) -> list[str]:
    """One perception mode's table: a row per (robot, method, order), a column per object."""
    assets = sorted({c.asset for c in cells}, key=_column_key)
    by = {(*c.row, c.asset): c for c in cells}
    rows = sorted({c.row for c in cells}, key=_row_key)
    header = "| robot | method | grasp order | " + " | ".join(map(_heading, assets)) + " |"
    lines = [f"## Perception: {mode}", "", header, "|" + "---|" * (3 + len(assets))]
    for robot, method, order in rows:
        entries = [_entry(by.get((robot, method, order, a)), paper_rate(robot, method, order, a)) for a in assets]
        lines.append(f"| {robot.capitalize()} | {method} | {order} | " + " | ".join(entries) + " |")
    return lines


CSV_SCHEMA = pa.schema([("cell", pa.string()), ("robot", pa.string()), ("method", pa.string()),
                        ("order", pa.string()), ("perception_mode", pa.string()), ("asset", pa.string()),
                        ("paper_id", pa.string()), ("runs", pa.int64()), ("successes", pa.int64()),
                        ("rate", pa.float64()), ("wilson_low", pa.float64()), ("wilson_high", pa.float64()),
                        ("paper_rate", pa.float64()), ("checkpoint_sha256", pa.string())])


def write_paper_table(evaluation_dir: Path) -> tuple[Path, Path]:
    """Write ``table1.md`` and ``table1.csv`` into ``evaluation_dir`` (see the module docstring).

    CSV: one row per current cell; ``rate``, ``wilson_low``, ``wilson_high`` and ``paper_rate`` are
    fractions (``paper_rate`` empty where the paper has no number). Raises VmaoError for a missing
    folder or one without cells.
    """
    folder = Path(evaluation_dir)
    cells, stale = current_cells(folder)
    cells.sort(key=lambda c: (c.mode, _row_key(c.row), _column_key(c.asset)))
    modes = sorted({c.mode for c in cells})
    lines = ["# Table 1: success rate of manipulation, ours beside the paper's", "",
             "Each cell: our success rate in % [95 % Wilson interval] (runs) · the paper's % (its Table 1; "
             "three_sticks: its appendix table; 50 runs a cell there). –: not evaluated here, or no number in "
             "the paper. A catalog stand-in is headed with the paper's object id it stands in for.", "",
             f"Perception: {', '.join(modes) if modes else 'none (no current cells)'} ({PERCEPTION_NOTE}).", ""]
    for mode in modes:
        lines += _block(mode, [c for c in cells if c.mode == mode]) + [""]
    if stale:
        lines += ["Left out (stale cells in this folder):", ""] + [f"- {name}: {reason}" for name, reason in stale]
    md = folder / "table1.md"
    md.write_text("\n".join(lines).rstrip() + "\n")
    rows = []
    for c in cells:
        lo, hi = wilson_interval(c.successes, c.runs)
        rows.append({"cell": c.name, "robot": c.robot, "method": c.method, "order": c.order, "perception_mode": c.mode,
                     "asset": c.asset, "paper_id": paper_id(c.asset), "runs": c.runs, "successes": c.successes,
                     "rate": c.successes / c.runs, "wilson_low": lo, "wilson_high": hi,
                     "paper_rate": None if c.paper is None else c.paper / 100,
                     "checkpoint_sha256": c.checkpoint_sha256})
    csv = folder / "table1.csv"
    pacsv.write_csv(pa.Table.from_pylist(rows, schema=CSV_SCHEMA), csv)
    return md, csv
