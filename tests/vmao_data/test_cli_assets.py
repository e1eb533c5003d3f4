"""`vmao-data build-assets --json`, `assets list --json`, `assets show NAME --json`."""

import json

from typer.testing import CliRunner

from vmao_data.cli import app
from vmao_data.manifest import sha256_file


def run(*args):
    result = CliRunner().invoke(app, list(args))
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_build_assets_json_then_unchanged(tmp_path):
    out = tmp_path / "assets"
    first = run("build-assets", "--catalog", "pliers_b,three_sticks", "--out", str(out), "--json")
    assert [(a["name"], a["status"]) for a in first["assets"]] == [("pliers_b", "built"), ("three_sticks", "built")]
    second = run("build-assets", "--catalog", "pliers_b", "--catalog", "three_sticks", "--out", str(out), "--json")
    assert [a["status"] for a in second["assets"]] == ["unchanged", "unchanged"]
    assert [a["build_id"] for a in second["assets"]] == [a["build_id"] for a in first["assets"]]


def test_assets_list_and_show(catalog_assets):
    listing = run("assets", "list", "--assets", str(catalog_assets), "--json")
    names = [a["name"] for a in listing["assets"]]
    assert names == sorted(["pliers_a", "pliers_b", "pliers_c", "laptop_a", "laptop_b", "laptop_c", "three_sticks"])
    sticks = next(a for a in listing["assets"] if a["name"] == "three_sticks")
    assert sticks["category"] == "Sticks" and len(sticks["parts"]) == 3 and len(sticks["joints"]) == 2

    show = run("assets", "show", "laptop_c", "--assets", str(catalog_assets), "--json")
    assert show["category"] == "Laptop" and show["stand_in_for"] == "11778"
    assert [j["type"] for j in show["joints"]] == ["hinge"]
    lo, hi = show["joints"][0]["range"]
    assert lo < 0 < hi
    assert show["hashes"]["mjcf"] == sha256_file(catalog_assets / "laptop_c" / "laptop_c.xml")
    assert show["hashes"]["points"] == sha256_file(catalog_assets / "laptop_c" / "points.npz")
    assert all(p["affordance_points"] > 0 for p in show["parts"])
    assert len(show["seed_demos"]) >= 2 and {d["part"] for d in show["seed_demos"]} == {"link_0", "link_1"}
    assert show["scale"] > 0 and 0.30 <= show["real_size_m"] <= 0.40


def test_assets_show_unknown(catalog_assets):
    result = CliRunner().invoke(app, ["assets", "show", "spoon", "--assets", str(catalog_assets), "--json"])
    assert result.exit_code == 2 and "unknown asset 'spoon'" in result.output
