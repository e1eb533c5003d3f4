"""Table 1 in the paper's layout: the paper's numbers as printed, counts from the recorded runs, the
``table`` stage and command, and pipelines/paper-small.toml."""

import json
import re
import sys
from pathlib import Path

import pyarrow.csv as pacsv
import pytest
from typer.testing import CliRunner

from test_evaluate import N, _cell, checkpoint  # noqa: F401  (checkpoint: the tiny trained model fixture)
from vmao_data.cli import app
from vmao_data.errors import VmaoError
from vmao_data.evaluate import PERCEPTION_NOTE, EvaluateConfig, evaluate, wilson_interval
from vmao_data.manifest import sha256_file
from vmao_data.paper_table import CSV_SCHEMA, PAPER, STAND_INS, THREE_STICKS, paper_id, write_paper_table

REPO = Path(__file__).resolve().parents[2]
TEX = REPO.parent / "shared" / "paper" / "v-mao.tex"


def tex_success_tables(text: str) -> dict:
    """{(robot, method, order, object): rate} from every tabular of the tex headed robot & method & grasp order."""
    found = {}
    for block in re.findall(r"\\begin\{tabular\}\{[^}]*\}(.*?)\\end\{tabular\}", text, re.S):
        segments = [re.sub(r"\\hline|\\cline\{[^}]*\}", "", s) for s in block.split("\\\\")]
        segments = [re.sub(r"\\multirow\{\d+\}\{\*\}\{([^{}]*)\}", r"\1", re.sub(r"\\text(bf|tt)\{([^{}]*)\}", r"\2", s))
                    for s in segments]
        rows = [[c.strip() for c in s.split("&")] for s in segments if "&" in s]
        if rows[0][:3] != ["robot", "method", "grasp order"]:
            continue
        objects = [THREE_STICKS if c == "success rate" else c for c in rows[0][3:]]
        robot = method = None
        for row in rows[1:]:
            robot = row[0].lower() or robot
            method = {"Top-1 Point": "Top-1 Point", "V-MAO (Ours)": "V-MAO", "": method}[row[1]]
            for obj, rate in zip(objects, row[3:], strict=True):
                found[(robot, method, row[2], obj)] = float(rate)
    return found


def test_the_paper_numbers_are_those_printed_in_the_paper():
    assert TEX.is_file(), f"the paper's source is expected at {TEX} (shared/ beside the repo)"
    printed = tex_success_tables(TEX.read_text())
    assert len(printed) == 8 * 6 + 6  # Table 1 and the appendix's three-sticks table
    assert printed == PAPER
    assert PAPER[("panda", "Top-1 Point", "parallel", "100182")] == 20.0
    assert PAPER[("sawyer", "V-MAO", "sequential-parallel", THREE_STICKS)] == 86.0


def test_stand_ins_and_paper_ids():
    assert STAND_INS == {"pliers_a": "100144", "pliers_b": "100182", "pliers_c": "102285", "laptop_a": "10213",
                         "laptop_b": "10356", "laptop_c": "11778"}
    assert paper_id("pliers_b") == "100182" and paper_id("100182") == "100182"  # built from the real object
    assert paper_id("three_sticks") == THREE_STICKS and paper_id("9968") == "9968" and paper_id("box_x") is None


def read_csv(path: Path) -> list[dict]:
    return pacsv.read_csv(path, convert_options=pacsv.ConvertOptions(column_types=CSV_SCHEMA)).to_pylist()


# ---------------------------------------------------------------- counts from executed runs


def test_the_paper_small_table_counts_equal_the_recorded_per_run_outcomes(catalog_assets, checkpoint, tmp_path):
    out = tmp_path / "evaluation"
    for order in ("sequential", "parallel"):
        evaluate(EvaluateConfig(checkpoint=checkpoint, asset="pliers_b", out=out, assets_dir=catalog_assets, order=order,
                                runs=2, attempts=2, perception="oracle", scan_points=N, scan_width=160, scan_height=120))
    md, csv = write_paper_table(out)
    rows = read_csv(csv)
    assert [r["cell"] for r in rows] == ["sawyer__cvae__parallel__pliers_b__oracle",
                                         "sawyer__cvae__sequential__pliers_b__oracle"]
    table = md.read_text()
    for r in rows:
        outcomes = [json.loads(p.read_text())["outcome"] for p in sorted((out / "episodes" / r["cell"]).glob("run_*.json"))]
        assert r["runs"] == len(outcomes) == 2
        assert r["successes"] == sum(o["success"] for o in outcomes)
        assert r["paper_id"] == "100182" and r["paper_rate"] == PAPER[("sawyer", "V-MAO", r["order"], "100182")] / 100
        assert r["checkpoint_sha256"] == sha256_file(checkpoint)
        lo, hi = wilson_interval(r["successes"], 2)
        assert f"| Sawyer | V-MAO | {r['order']} | {50 * r['successes']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] (2) · " \
               f"{PAPER[('sawyer', 'V-MAO', r['order'], '100182')]:.1f} |" in table
    assert "| robot | method | grasp order | pliers_b (100182) |" in table and "## Perception: oracle" in table


# ---------------------------------------------------------------- the layout, on hand-made cells


def hand_made(tmp_path: Path) -> tuple[Path, Path]:
    """Cells of two methods, two orders, two robots and two perception modes, and one stale cell."""
    out = tmp_path / "evaluation"
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"weights")
    sha = sha256_file(ckpt)
    _cell(out, "sawyer__cvae__sequential__pliers_b__estimated", ckpt, sha, wins=(True, True, False))
    _cell(out, "sawyer__cvae__parallel__pliers_b__estimated", ckpt, sha, order="parallel")
    _cell(out, "sawyer__top1__sequential__pliers_b__estimated", ckpt, sha, method="Top-1 Point", wins=(False,))
    _cell(out, "sawyer__top1__parallel__laptop_c__estimated", ckpt, sha, method="Top-1 Point", order="parallel",
          asset="laptop_c", trained_on="laptop_c", wins=(True, True))
    _cell(out, "panda__cvae__sequential__11778__estimated", ckpt, sha, robot="panda", asset="11778",
          trained_on="11778", wins=(False,))
    _cell(out, "sawyer__cvae__sequential__pliers_b__oracle", ckpt, sha, wins=(True,), mode="oracle")
    _cell(out, "sawyer__top1__parallel__pliers_b__estimated", tmp_path / "gone.pt", "0" * 64, method="Top-1 Point",
          order="parallel")
    return out, ckpt


def test_the_paper_layout_beside_the_papers_numbers(tmp_path):
    out, ckpt = hand_made(tmp_path)
    md, csv = write_paper_table(out)
    assert md == out / "table1.md" and csv == out / "table1.csv"
    assert md.read_text() == f"""# Table 1: success rate of manipulation, ours beside the paper's

Each cell: our success rate in % [95 % Wilson interval] (runs) · the paper's % (its Table 1; three_sticks: its \
appendix table; 50 runs a cell there). –: not evaluated here, or no number in the paper. A catalog stand-in is headed \
with the paper's object id it stands in for.

Perception: estimated, oracle ({PERCEPTION_NOTE}).

## Perception: estimated

| robot | method | grasp order | pliers_b (100182) | 11778 | laptop_c (11778) |
|---|---|---|---|---|---|
| Sawyer | Top-1 Point | parallel | – · 92.0 | – · 90.0 | 100.0 [34.2, 100.0] (2) · 90.0 |
| Sawyer | Top-1 Point | sequential | 0.0 [0.0, 79.3] (1) · 78.0 | – · 86.0 | – · 86.0 |
| Sawyer | V-MAO | parallel | 50.0 [9.5, 90.5] (2) · 90.0 | – · 94.0 | – · 94.0 |
| Sawyer | V-MAO | sequential | 66.7 [20.8, 93.9] (3) · 86.0 | – · 90.0 | – · 90.0 |
| Panda | V-MAO | sequential | – · 76.0 | 0.0 [0.0, 79.3] (1) · 86.0 | – · 86.0 |

## Perception: oracle

| robot | method | grasp order | pliers_b (100182) |
|---|---|---|---|
| Sawyer | V-MAO | sequential | 100.0 [20.7, 100.0] (1) · 86.0 |

Left out (stale cells in this folder):

- sawyer__top1__parallel__pliers_b__estimated: its checkpoint {tmp_path / 'gone.pt'} no longer exists
"""
    sha = sha256_file(ckpt)

    def row(cell, k, n, paper):
        robot, model, order, asset, mode = cell.split("__")
        lo, hi = wilson_interval(k, n)
        return {"cell": cell, "robot": robot, "method": {"cvae": "V-MAO", "top1": "Top-1 Point"}[model],
                "order": order, "perception_mode": mode, "asset": asset, "paper_id": paper_id(asset), "runs": n,
                "successes": k, "rate": k / n, "wilson_low": lo, "wilson_high": hi, "paper_rate": paper,
                "checkpoint_sha256": sha}

    assert read_csv(csv) == [row("sawyer__top1__parallel__laptop_c__estimated", 2, 2, 0.90),
                             row("sawyer__top1__sequential__pliers_b__estimated", 0, 1, 0.78),
                             row("sawyer__cvae__parallel__pliers_b__estimated", 1, 2, 0.90),
                             row("sawyer__cvae__sequential__pliers_b__estimated", 2, 3, 0.86),
                             row("panda__cvae__sequential__11778__estimated", 0, 1, 0.86),
                             row("sawyer__cvae__sequential__pliers_b__oracle", 1, 1, 0.86)]


def test_an_object_the_paper_does_not_have_has_no_paper_number(tmp_path):
    out = tmp_path / "evaluation"
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"weights")
    _cell(out, "sawyer__cvae__sequential__9968__estimated", ckpt, sha256_file(ckpt), asset="9968", trained_on="9968")
    md, csv = write_paper_table(out)
    assert "| Sawyer | V-MAO | sequential | 50.0 [9.5, 90.5] (2) · – |" in md.read_text()
    (r,) = read_csv(csv)
    assert r["paper_id"] == "9968" and r["paper_rate"] is None


# ---------------------------------------------------------------- the table stage and command


def test_the_table_stage_writes_table1_and_names_its_cells(tmp_path):
    from vmao_data.pipeline import PipelineConfig, run_pipeline

    out, _ = hand_made(tmp_path)
    file = tmp_path / "table.toml"
    file.write_text(f'[[stage]]\nkind = "table"\nevaluation = "{out.name}"\n')
    (report,) = run_pipeline(PipelineConfig(file=file, workdir=tmp_path))
    assert report.kind == "table" and report.outputs["table"] == str(out / "table1.md")
    assert len(report.outputs["cells"]) == 6 and "sawyer__cvae__sequential__pliers_b__oracle" in report.outputs["cells"]
    assert report.summary["where"] == str(out / "table1.md")
    assert report.summary["figure"] == "6 cells: 11778, laptop_c, pliers_b (estimated, oracle)"
    assert report.summary["open"] == f"vmao-data table {out}"
    (again,) = run_pipeline(PipelineConfig(file=file, workdir=tmp_path))
    assert again.status == "skipped" and again.output_hash == report.output_hash


def test_the_table_stage_refuses_an_unknown_setting_and_a_missing_folder(tmp_path):
    from vmao_data.pipeline import PipelineConfig, load_pipeline, run_pipeline
    from vmao_data.stages import STAGES

    with pytest.raises(VmaoError, match="table stage: unknown setting 'folder'; known: evaluation"):
        STAGES["table"].run({"kind": "table", "folder": "x"}, {"workdir": tmp_path, "outputs": []})
    file = tmp_path / "p.toml"
    file.write_text('[[stage]]\nkind = "table"\nevaluaton = "evaluation"\n')
    with pytest.raises(VmaoError, match="stage 0: table stage: unknown setting 'evaluaton'"):
        load_pipeline(file)
    file.write_text('[[stage]]\nkind = "table"\n')
    with pytest.raises(VmaoError, match=f"{re.escape(str(tmp_path / 'evaluation'))}: no such evaluation folder"):
        run_pipeline(PipelineConfig(file=file, workdir=tmp_path))


def test_the_table_command(tmp_path):
    out, _ = hand_made(tmp_path)
    res = CliRunner().invoke(app, ["table", str(out)])
    assert res.exit_code == 0, res.output
    assert res.output == (out / "table1.md").read_text() and (out / "table1.csv").is_file()
    res = CliRunner().invoke(app, ["table", str(out), "--json"])
    assert json.loads(res.stdout)["table"] == str(out / "table1.md")
    res = CliRunner().invoke(app, ["table", str(tmp_path / "nowhere")])
    assert res.exit_code == 2 and f"{tmp_path / 'nowhere'}: no such evaluation folder" in res.output
    (tmp_path / "empty").mkdir()
    res = CliRunner().invoke(app, ["table", str(tmp_path / "empty")])
    assert res.exit_code == 2 and "holds no evaluated cells" in res.output
    assert not (tmp_path / "empty" / "table1.md").exists()


# ---------------------------------------------------------------- pipelines/paper-small.toml


def test_the_paper_small_pipeline_is_valid_and_fills_one_table():
    from vmao_data.pipeline import load_pipeline

    file = REPO / "pipelines" / "paper-small.toml"
    stages = load_pipeline(file)["stage"]  # every kind and every setting known
    sys.path.insert(0, str(REPO / "scripts"))
    try:
        import paper_pipelines
    finally:
        sys.path.remove(str(REPO / "scripts"))
    assert file.read_text() == paper_pipelines.small(), "pipelines/paper-small.toml: run scripts/paper_pipelines.py"
    kinds = [s["kind"] for s in stages]
    assert kinds[0] == "build-assets" and kinds.count("build-assets") == 1 and kinds[-1] == "table"
    assert stages[0]["catalog"] == ["pliers_b", "laptop_c"]
    evaluations, explored, trained = [], None, []
    for s in stages[1:-1]:
        if s["kind"] == "explore":
            assert {k: s[k] for k in ("successes", "max_trials", "batch_size", "workers", "scan_points", "seed")} == {
                "successes": 40, "max_trials": 200, "batch_size": 8, "workers": 2, "scan_points": 2048, "seed": 0}
            explored, trained = s, []
        elif s["kind"] == "tag":
            assert s["dataset"] == explored["dataset"] and s["tag"] == "small-v1" and "publish" not in s
        elif s["kind"] == "train":
            assert (s["steps"], s["batch"]) == (1200, 2)
            trained.append(s["model"])
        else:
            assert s["kind"] == "evaluate" and "out" not in s and "perception" not in s  # one folder, the default
            assert (s["asset"], s["order"]) == (explored["asset"], explored["order"]) and s["robot"] == "sawyer"
            assert (s["runs"], s["workers"], s["scan_points"]) == (50, 2, 2048)
            evaluations.append((s["asset"], s["order"], trained[-1]))
    assert sorted(evaluations) == sorted((a, o, m) for a in ("pliers_b", "laptop_c") for o in ("sequential", "parallel")
                                         for m in ("cvae", "top1"))
    assert stages[-1]["evaluation"] == "evaluation"  # the evaluate stages' default out
