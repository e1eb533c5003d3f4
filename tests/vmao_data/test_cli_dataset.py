"""`vmao-data dataset info|log|tags|tag|diff|verify|index|export|import --json` and their bad inputs."""

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from test_dataset import make_config, make_records
from vmao_data.cli import app
from vmao_data.dataset import create_dataset


def run(*args):
    result = CliRunner().invoke(app, ["dataset", *map(str, args)])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def fails(*args) -> str:
    result = CliRunner().invoke(app, ["dataset", *map(str, args)])
    assert result.exit_code == 2, result.output
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    return result.stderr


@pytest.fixture
def path(tmp_path) -> Path:
    ds = create_dataset(tmp_path / "ds", make_config())
    ds.append(make_records(range(8)), provenance={"pipeline": "pipelines/test.yaml"})
    return tmp_path / "ds"


def test_info_tag_log_tags(path):
    info = run("info", path, "--json")
    assert info["episodes"] == 8 and info["successes"] == 1 and info["schema_version"] == 2
    assert len(info["content_hash"]) == 64 and info["config"]["asset"] == "pliers_a" and info["ref"] == "main"
    tagged = run("tag", path, "v1", "--json")
    assert tagged["tag"] == "v1" and tagged["snapshot_id"] == info["snapshot_id"]
    assert run("tags", path, "--json")["tags"] == [{"name": "v1", "snapshot_id": info["snapshot_id"]}]
    log = run("log", path, "--json")["commits"]
    assert log[0]["snapshot_id"] == info["snapshot_id"] and log[0]["metadata"]["provenance"]["pipeline"]
    frozen = run("info", f"{path}@v1", "--json")
    assert frozen["ref"] == "v1" and frozen["tags"] == ["v1"] and frozen["content_hash"] == info["content_hash"]
    assert "tag 'v1' already exists" in fails("tag", path, "v1", "--json")
    assert "unknown tag 'nope'" in fails("info", f"{path}@nope", "--json")


def test_diff_verify_index(path, tmp_path):
    run("tag", path, "a", "--json")
    create_dataset(path, make_config(), exist_ok=True).append(make_records([8, 9]))
    run("tag", path, "b", "--json")
    d = run("diff", f"{path}@a", f"{path}@b", "--json")
    assert d["added"] == [8, 9] and d["removed"] == [] and d["changed"] == []
    v = run("verify", f"{path}@a", "--json")
    assert v["ok"] and v["episodes"] == 8 and v["problems"] == []
    idx = run("index", path, "--out", tmp_path / "t.parquet", "--json")
    assert idx["rows"] == 10 and pq.read_table(tmp_path / "t.parquet").num_rows == 10
    chunk = max((path / "chunks").iterdir(), key=lambda p: p.stat().st_size)
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x10
    chunk.write_bytes(bytes(data))
    result = CliRunner().invoke(app, ["dataset", "verify", str(path), "--json"])
    assert result.exit_code == 2 and "corrupt chunk: array 'scan_xyz' episode" in result.stderr
    assert json.loads(result.stdout)["ok"] is False


def test_export_import(path, tmp_path):
    run("tag", path, "v1", "--json")
    exported = run("export", f"{path}@v1", tmp_path / "v1.tar", "--json")
    imported = run("import", tmp_path / "v1.tar", tmp_path / "copy", "--json")
    assert imported["content_hash"] == exported["content_hash"] and imported["tags"] == ["v1"]
    assert "export needs a frozen version" in fails("export", path, tmp_path / "x.tar")
    (tmp_path / "junk.tar").write_bytes(b"\0" * 10)
    assert "not a vmao dataset bundle" in fails("import", tmp_path / "junk.tar", tmp_path / "y")
    assert not (tmp_path / "y").exists()


def test_bad_inputs(tmp_path):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "a.txt").write_text("x")
    assert "holds something else" in fails("info", tmp_path / "junk", "--json")
    assert "no dataset at" in fails("log", tmp_path / "missing")
    assert "no bundle file" in fails("import", tmp_path / "missing.tar", tmp_path / "z")
