"""`vmao-data run` and `vmao-data dataset verify-record`: the quickstart CI profile regenerated
against its recorded hash, then run to the end as a user would (a subprocess); stage skipping that
notices settings, upstream and code; published records that a run compares with and never rewrites."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from vmao_data.cli import app
from vmao_data.dataset import open_dataset

REPO = Path(__file__).resolve().parents[2]
CI_RECORD = REPO / "datasets" / "quickstart-ci" / "versions.json"
NOISE = re.compile(r"robosuite|numcodecs|crc32c|mink|DeprecationWarning", re.IGNORECASE)


def vmao(*args, cwd=REPO) -> subprocess.CompletedProcess:
    """The CLI in a subprocess, as a user runs it (stderr is not a terminal: no bars, stage lines only)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-m", "vmao_data.cli", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=1500)


@pytest.fixture(scope="module")
def quickstart(tmp_path_factory):
    """verify-record regenerates the CI profile's v1 and compares it with the recorded hash; the main
    job then runs on in that work folder (the regenerated stages are skipped, the rest run)."""
    root = tmp_path_factory.mktemp("pipeline")
    record_before = {p.name: p.read_bytes() for p in CI_RECORD.parent.iterdir()}
    verify = vmao("dataset", "verify-record", CI_RECORD, "--workdir", root / "verify", "--json")
    run = vmao("run", REPO / "pipelines" / "quickstart-ci.toml", "--workdir", root / "verify" / "v1")
    again = vmao("run", REPO / "pipelines" / "quickstart-ci.toml", "--workdir", root / "verify" / "v1", "--json")
    assert {p.name: p.read_bytes() for p in CI_RECORD.parent.iterdir()} == record_before  # never rewritten
    return verify, run, again


def test_ci_profile_regenerates_its_recorded_hash(quickstart):
    verify, _, _ = quickstart
    assert verify.returncode == 0, verify.stdout[-3000:] + verify.stderr[-3000:]
    (rec,) = json.loads(verify.stdout)["records"]
    recorded = json.loads(CI_RECORD.read_text())[0]
    assert rec["tag"] == "v1" and rec["status"] == "match", rec["differences"]
    assert recorded["content_hash"][:12] in rec["summary"] and not rec["written"]


def test_main_job_reads_clean_and_ends_with_a_table_of_every_artifact(quickstart):
    _, run, again = quickstart
    assert run.returncode == 0, run.stderr[-3000:]
    noise = [line for line in run.stderr.splitlines() if NOISE.search(line)]
    assert not noise, noise
    assert re.findall(r"^stage (\d) (\S+): (ran|skipped)", run.stderr, re.M) == [
        ("0", "build-assets", "skipped"), ("1", "explore", "skipped"), ("2", "tag", "skipped"),
        ("3", "train", "ran"), ("4", "evaluate", "ran"), ("5", "view", "ran")]
    assert "unchanged" in run.stderr and "first run" in run.stderr
    assert not run.stdout.lstrip().startswith("{")  # a table, JSON only with --json
    report = json.loads(again.stdout)
    out = {s["kind"]: s["outputs"] for s in report["stages"]}
    artifacts = [out["build-assets"]["assets_dir"], out["explore"]["dataset"], f"{out['tag']['dataset']}@v1",
                 out["train"]["checkpoint"], out["evaluate"]["table"], out["view"]["rrd"], f"rerun {out['view']['rrd']}",
                 f"rerun {out['train']['rrd']}"]
    for a in artifacts:
        assert a in run.stdout, (a, run.stdout)
    assert re.search(r"final loss \d\.\d{4}", run.stdout) and re.search(r"\d/1 = \d+\.\d % \[", run.stdout)
    assert "record: match" in run.stdout


def test_every_artifact_is_there(quickstart):
    _, _, again = quickstart
    report = json.loads(again.stdout)
    assert [s["status"] for s in report["stages"]] == ["skipped"] * 6
    assert all(s["reason"].startswith("settings, upstream outputs and code unchanged") for s in report["stages"])
    out = {s["kind"]: s["outputs"] for s in report["stages"]}
    assert (Path(out["build-assets"]["assets_dir"]) / "pliers_b" / "pliers_b.xml").is_file()
    ds = open_dataset(out["tag"]["dataset"] + "@v1")
    assert len(ds) == out["explore"]["episodes"] > 0 and ds.content_hash() == out["tag"]["content_hash"]
    assert Path(out["train"]["checkpoint"]).is_file() and Path(out["train"]["rrd"]).is_file()
    assert "| sawyer | V-MAO | sequential |" in Path(out["evaluate"]["table"]).read_text()
    assert Path(out["view"]["rrd"]).stat().st_size > 0
    assert out["view"]["replayed_cause"] == out["view"]["stored_cause"]
    assert out["tag"]["record"]["status"] == "match"


# ---------------------------------------------------------------- records, on a tiny pipeline

TINY = """[pipeline]
name = "tiny"

[[stage]]
kind = "build-assets"
catalog = ["pliers_b"]

[[stage]]
kind = "explore"
dataset = "datasets/d"
asset = "pliers_b"
successes = 2
max_trials = 3
batch_size = 3
scan_points = 64
scan_width = 64
scan_height = 48
seed = SEED

[[stage]]
kind = "tag"
dataset = "datasets/d"
tag = "v1"
publish = "records/tiny"
"""


def cli(*args):
    return CliRunner().invoke(app, [*map(str, args)])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A repository of its own (pyproject.toml marks its root) with a tiny pipeline, run once (seed 0)."""
    root = tmp_path_factory.mktemp("repo")
    (root / "pyproject.toml").write_text("")
    (root / "tiny.toml").write_text(TINY.replace("SEED", "0"))
    first = cli("run", root / "tiny.toml", "--workdir", root / "w0", "--json")
    assert first.exit_code == 0, first.output[-3000:]
    return root, json.loads(first.stdout)


def test_a_run_compares_with_records_and_writes_only_when_asked(tiny):
    root, first = tiny
    rec = first["stages"][2]["outputs"]["record"]
    assert rec["status"] == "absent" and not rec["written"] and not (root / "records").exists()
    r = cli("run", root / "tiny.toml", "--workdir", root / "w0", "--record", "--json")
    assert r.exit_code == 0, r.output[-2000:]
    stages = json.loads(r.stdout)["stages"]
    assert [s["status"] for s in stages] == ["skipped"] * 3 and stages[2]["outputs"]["record"]["written"]
    versions = json.loads((root / "records" / "tiny" / "versions.json").read_text())
    assert [v["tag"] for v in versions] == ["v1"]
    assert versions[0]["content_hash"] == first["stages"][2]["outputs"]["content_hash"]
    assert versions[0]["pipeline"] == "tiny.toml" and versions[0]["numerics"]["blas"]
    card = (root / "records" / "tiny" / "README.md").read_text()
    assert versions[0]["content_hash"] in card and "verify-record records/tiny/versions.json" in card
    again = cli("run", root / "tiny.toml", "--workdir", root / "w0", "--json")
    assert json.loads(again.stdout)["stages"][2]["outputs"]["record"]["status"] == "match"


def test_another_seed_reports_a_mismatch_and_leaves_the_record(tiny):
    root, _ = tiny
    folder = root / "records" / "tiny"
    if not folder.exists():
        assert cli("run", root / "tiny.toml", "--workdir", root / "w0", "--record").exit_code == 0
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    (root / "tiny1.toml").write_text(TINY.replace("SEED", "1"))
    r = cli("run", root / "tiny1.toml", "--workdir", root / "w1", "--json")
    assert r.exit_code == 0, r.output[-2000:]
    rec = json.loads(r.stdout)["stages"][2]["outputs"]["record"]
    assert rec["status"] == "mismatch" and rec["first_differing_episode"] == 0 and not rec["written"]
    assert any(d.startswith("config seed: recorded 0, here 1") for d in rec["differences"])
    assert any(d.startswith("episode 0: ") for d in rec["differences"])
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    text = cli("run", root / "tiny1.toml", "--workdir", root / "w1")
    assert "MISMATCH" in text.stdout and "first differing episode 0" in text.stdout
    refused = cli("run", root / "tiny1.toml", "--workdir", root / "w1", "--record")
    assert refused.exit_code == 2 and "not replacing it" in refused.stderr
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before


def test_verify_record_names_the_first_differing_episode(tiny, tmp_path):
    root, _ = tiny
    folder = root / "records" / "tiny"
    if not folder.exists():
        assert cli("run", root / "tiny.toml", "--workdir", root / "w0", "--record").exit_code == 0
    ok = cli("dataset", "verify-record", folder / "versions.json", "--workdir", tmp_path / "v", "--json")
    assert ok.exit_code == 0, ok.output[-3000:]
    assert json.loads(ok.stdout)["records"][0]["status"] == "match"
    # tamper: episode 1's scan and the content hash
    versions = json.loads((folder / "versions.json").read_text())
    digests = json.loads((folder / "v1.episodes.json").read_text())
    k = digests["fields"].index("scan_xyz")
    d = digests["episodes"][1]["digests"].split()
    d[k] = "00000000"
    digests["episodes"][1]["digests"] = " ".join(d)
    versions[0]["content_hash"] = "0" * 64
    (folder / "v1.episodes.json").write_text(json.dumps(digests))
    (folder / "versions.json").write_text(json.dumps(versions))
    bad = cli("dataset", "verify-record", folder / "versions.json", "--workdir", tmp_path / "v")
    assert bad.exit_code == 1
    assert "MISMATCH" in bad.stdout and "first differing episode 1" in bad.stdout
    assert "episode 1: cause" in bad.stdout and "differing fields: scan_xyz" in bad.stdout
    # re-recording is one command
    fixed = cli("dataset", "verify-record", folder / "versions.json", "--workdir", tmp_path / "v", "--replace")
    assert fixed.exit_code == 0, fixed.output[-2000:]
    assert json.loads((folder / "versions.json").read_text())[0]["content_hash"] != "0" * 64
    # a record made with seed 1, claiming the seed-0 pipeline file
    other = tmp_path / "other"
    (other / "records").mkdir(parents=True)
    (other / "pyproject.toml").write_text("")
    (other / "tiny.toml").write_text(TINY.replace("SEED", "1"))
    assert cli("run", other / "tiny.toml", "--workdir", root / "w1", "--record").exit_code == 0
    seeded = json.loads((other / "records" / "tiny" / "versions.json").read_text())
    seeded[0]["pipeline_sha256"] = json.loads((folder / "versions.json").read_text())[0]["pipeline_sha256"]
    (folder / "versions.json").write_text(json.dumps(seeded))
    (folder / "v1.episodes.json").write_bytes((other / "records" / "tiny" / "v1.episodes.json").read_bytes())
    bad = cli("dataset", "verify-record", folder / "versions.json", "--workdir", tmp_path / "v", "--json")
    assert bad.exit_code == 1
    (rec,) = json.loads(bad.stdout)["records"]
    assert rec["status"] == "mismatch" and rec["first_differing_episode"] == 0
    assert "config seed: recorded 1, here 0" in rec["differences"]
    assert cli("dataset", "verify-record", folder / "versions.json", "--workdir", tmp_path / "v", "--replace").exit_code == 0


def test_force_recomputes_explore_and_keeps_an_identical_dataset(tiny):
    root, first = tiny
    snapshot = first["stages"][1]["outputs"]["snapshot_id"]
    r = cli("run", root / "tiny.toml", "--workdir", root / "w0", "--force", "--json")
    assert r.exit_code == 0, r.output[-2000:]
    explore = json.loads(r.stdout)["stages"][1]
    trials = first["stages"][1]["outputs"]["episodes"]  # the same trials again, however many it took
    assert explore["status"] == "ran" and explore["reason"].startswith(f"forced (--force); {trials} trials run")
    assert "recomputed: identical to the stored dataset" in explore["reason"]
    assert explore["outputs"]["snapshot_id"] == snapshot  # kept: its tags stay valid
    assert not (root / "w0" / "datasets" / "d.recomputing").exists()


def test_a_code_change_reruns_stages(tiny, monkeypatch):
    import vmao_data.pipeline as pipeline
    from vmao_data.manifest import source_state

    root, _ = tiny
    monkeypatch.setattr(pipeline, "source_state", lambda: {**source_state(), "source_sha256": "f" * 64})
    reports = pipeline.run_pipeline(pipeline.PipelineConfig(file=root / "tiny.toml", workdir=root / "w0",
                                                            stop_after=0))
    assert reports[0].status == "ran" and reports[0].reason.startswith("the code changed (vmao source ")
    assert "-> ffffffffffff)" in reports[0].reason


def test_each_stage_gets_its_own_bar():
    from rich.progress import Progress

    from vmao_data.cli import _stage_progress

    with Progress(disable=True) as bar:
        p = _stage_progress(bar)
        p.stage(0, "explore", "start", "")
        p.advance(0, 16)
        p.advance(8, 16)
        p.stage(0, "explore", "ran", "first run")
        p.stage(1, "train", "start", "")
        p.advance(3, 60)
    explore, train = bar.tasks
    assert (explore.total, explore.completed, explore.description) == (16, 16, "stage 0 explore: ran")
    assert (train.total, train.completed) == (60, 3)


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
    r = CliRunner().invoke(app, ["dataset", "verify-record", str(tmp_path / "versions.json")])
    assert r.exit_code == 2 and "no record file" in r.output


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
            # each order is explored in that order: an evaluation's checkpoint was trained on the
            # last frozen dataset before it, explored in the order it evaluates, by both methods
            explored, trained = None, []
            for s in stages:
                if s["kind"] == "explore":
                    explored, trained = s["order"], []
                elif s["kind"] == "train":
                    trained.append(s["model"])
                elif s["kind"] == "evaluate":
                    assert s["order"] == explored, (f.name, s["order"], explored)
            assert trained == ["cvae", "top1"]


def test_paper_pipelines_are_what_their_generator_writes():
    sys.path.insert(0, str(REPO / "scripts"))
    try:
        import paper_pipelines
    finally:
        sys.path.remove(str(REPO / "scripts"))
    for robot in ("sawyer", "panda"):
        for asset in ("pliers_a", "pliers_b", "pliers_c", "laptop_a", "laptop_b", "laptop_c", "three_sticks"):
            shipped = (REPO / "pipelines" / "paper" / f"{robot}_{asset}.toml").read_text()
            assert shipped == paper_pipelines.pipeline(robot, asset), f"{robot}_{asset}.toml: run scripts/paper_pipelines.py"
