"""`vmao-data run`: the reduced quickstart profile end to end, stage skipping, published versions."""

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from vmao_data.cli import app
from vmao_data.dataset import open_dataset

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def quickstart(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    text = (REPO / "pipelines" / "quickstart-ci.toml").read_text()
    text = text.replace('tag = "v1"\n', 'tag = "v1"\npublish = "datasets/quickstart-ci"\n', 1)
    (root / "quickstart-ci.toml").write_text(text)
    result = CliRunner().invoke(app, ["run", str(root / "quickstart-ci.toml"), "--workdir", str(root / "work"),
                                      "--json"])
    assert result.exit_code == 0, result.output[-3000:]
    return root, json.loads(result.stdout.strip().splitlines()[-1])


def test_quickstart_profile_produces_every_artifact(quickstart):
    root, report = quickstart
    kinds = [s["kind"] for s in report["stages"]]
    assert kinds == ["build-assets", "explore", "tag", "train", "evaluate", "view"]
    assert all(s["status"] == "ran" for s in report["stages"])
    out = {s["kind"]: s["outputs"] for s in report["stages"]}
    assert (Path(out["build-assets"]["assets_dir"]) / "pliers_b" / "pliers_b.xml").is_file()
    ds = open_dataset(out["tag"]["dataset"] + "@v1")
    assert len(ds) == out["explore"]["episodes"] > 0 and ds.content_hash() == out["tag"]["content_hash"]
    assert Path(out["train"]["checkpoint"]).is_file() and Path(out["train"]["rrd"]).is_file()
    assert "| sawyer | V-MAO | sequential |" in Path(out["evaluate"]["table"]).read_text()
    assert Path(out["view"]["rrd"]).stat().st_size > 0
    assert out["view"]["replayed_cause"] == out["view"]["stored_cause"]
    versions = json.loads((root / "datasets" / "quickstart-ci" / "versions.json").read_text())
    assert [v["tag"] for v in versions] == ["v1"] and versions[0]["content_hash"] == out["tag"]["content_hash"]
    assert (root / "datasets" / "quickstart-ci" / "README.md").read_text().count(versions[0]["snapshot_id"]) == 1


def test_rerun_skips_stages_whose_inputs_are_unchanged(quickstart):
    root, first = quickstart
    again = CliRunner().invoke(app, ["run", str(root / "quickstart-ci.toml"), "--workdir", str(root / "work"), "--json"])
    assert again.exit_code == 0, again.output[-2000:]
    report = json.loads(again.stdout.strip().splitlines()[-1])
    assert [s["status"] for s in report["stages"]] == ["skipped"] * 6
    assert [s["output_hash"] for s in report["stages"]] == [s["output_hash"] for s in first["stages"]]


def test_bad_pipeline_files(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[stage]]\nkind = "teleport"\n')
    r = CliRunner().invoke(app, ["run", str(bad)])
    assert r.exit_code == 2 and "stage 0 has kind 'teleport'" in r.output
    r = CliRunner().invoke(app, ["run", str(tmp_path / "missing.toml")])
    assert r.exit_code == 2 and "pipeline file not found" in r.output
    bad.write_text("[[stage]\n")
    r = CliRunner().invoke(app, ["run", str(bad)])
    assert r.exit_code == 2 and "not valid TOML" in r.output


def test_every_shipped_pipeline_file_is_valid():
    from vmao_data.pipeline import load_pipeline

    files = sorted((REPO / "pipelines").rglob("*.toml"))
    assert len(files) >= 16  # quickstart, its CI profile, and the paper's 14 experiments
    paper = [f for f in files if f.parent.name == "paper"]
    assert len(paper) == 14
    for f in files:
        stages = load_pipeline(f)["stage"]
        assert stages[0]["kind"] == "build-assets"
        evaluations = [s for s in stages if s["kind"] == "evaluate"]
        if f in paper:
            assert all(s["runs"] == 50 for s in evaluations)  # the paper's run count
            orders = {s["order"] for s in evaluations}
            sticks = "three_sticks" in f.name
            assert orders == ({"sequential", "sequential-parallel", "parallel"} if sticks else {"sequential", "parallel"})
            assert {s["model"] for s in stages if s["kind"] == "train"} == {"cvae", "top1"}
