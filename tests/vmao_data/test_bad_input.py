"""Bad input to build-assets: one-line error naming the culprit, exit code 2, nothing written."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from vmao_data.catalog import write_catalog
from vmao_data.cli import app


@pytest.fixture
def partnet(tmp_path) -> Path:
    """A PartNet-Mobility root holding one catalog object (a laptop) under id 9001, to break."""
    root = tmp_path / "partnet"
    write_catalog(root, ["laptop_a"])
    (root / "laptop_a").rename(root / "9001")
    return root


def build(partnet: Path, out: Path, *extra: str):
    result = CliRunner().invoke(app, ["build-assets", "--partnet-root", str(partnet), "--ids", "9001",
                                      "--out", str(out), *extra])
    return result


def assert_refused(result, out: Path, pattern: str):
    assert result.exit_code == 2, result.output
    message = result.output.strip()
    assert len(message.splitlines()) == 1, message
    assert re.search(pattern, message), message
    assert not out.exists() or list(out.iterdir()) == []  # nothing half-written, no temporaries


def edit(path: Path, old: str, new: str, count: int = 1) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, count))


def test_missing_mesh_file(partnet, tmp_path):
    (partnet / "9001/textured_objs/original-3.obj").unlink()
    assert_refused(build(partnet, tmp_path / "out"), tmp_path / "out",
                   r"mobility.urdf: link 'link_0' visual 'screen-3': mesh file textured_objs/original-3.obj not found")


def test_unparseable_urdf(partnet, tmp_path):
    urdf = partnet / "9001/mobility.urdf"
    urdf.write_text(urdf.read_text()[:-40])
    assert_refused(build(partnet, tmp_path / "out"), tmp_path / "out", r"9001/mobility.urdf: not valid XML")


def test_non_numeric_value(partnet, tmp_path):
    edit(partnet / "9001/mobility.urdf", '<origin xyz="0.0 0.05 -0.35"/>', '<origin xyz="0.0 0.05 -0.3x5"/>')
    assert_refused(build(partnet, tmp_path / "out"), tmp_path / "out",
                   r"mobility.urdf: joint 'joint_0' <origin xyz>: value '0.0 0.05 -0.3x5' is not 3 numbers")


def test_non_numeric_limit_without_annotation_to_repair_it(partnet, tmp_path):
    edit(partnet / "9001/mobility.urdf", 'upper="1.658062789"', 'upper="1.6z"')
    edit(partnet / "9001/mobility_v2.json", '"b":95.0,', "")
    assert_refused(build(partnet, tmp_path / "out"), tmp_path / "out",
                   r"joint 'joint_0' <limit upper>: value '1.6z' is not a number and mobility_v2.json gives no value")


def test_non_numeric_limit_is_repaired_from_the_annotation(partnet, tmp_path):
    edit(partnet / "9001/mobility.urdf", 'upper="1.658062789"', 'upper="-z1.658062789"')
    result = build(partnet, tmp_path / "out", "--json")
    assert result.exit_code == 0, result.output
    man = (tmp_path / "out/9001/manifest.json").read_text()
    assert '"found": "-z1.658062789"' in man and "jointData.limit.b" in man


def test_empty_mesh(partnet, tmp_path):
    obj = partnet / "9001/textured_objs/original-2.obj"
    obj.write_text("\n".join(l for l in obj.read_text().splitlines() if not l.startswith("f ")) + "\n")
    assert_refused(build(partnet, tmp_path / "out"), tmp_path / "out", r"original-2.obj: empty mesh \(no faces\)")


def test_zero_volume_mesh(partnet, tmp_path):
    obj = partnet / "9001/textured_objs/original-1.obj"
    lines = []
    for line in obj.read_text().splitlines():
        if line.startswith("v "):
            x, _, z = line.split()[1:]
            line = f"v {x} 0.0 {z}"
        lines.append(line)
    obj.write_text("\n".join(lines) + "\n")
    assert_refused(build(partnet, tmp_path / "out"), tmp_path / "out",
                   r"original-1.obj \(link_1 base_shell-1\): zero-volume mesh")


def test_joint_cycle(partnet, tmp_path):
    edit(partnet / "9001/mobility.urdf", "</robot>",
         '\t<joint name="joint_back" type="fixed">\n\t\t<child link="base"/>\n\t\t<parent link="link_0"/>\n'
         "\t</joint>\n</robot>")
    assert_refused(build(partnet, tmp_path / "out"), tmp_path / "out",
                   r"mobility.urdf: joint cycle joint_\w+ -> joint_\w+ -> joint_\w+ -> joint_\w+")


def test_unknown_id(partnet, tmp_path):
    result = CliRunner().invoke(app, ["build-assets", "--partnet-root", str(partnet), "--ids", "424242",
                                      "--out", str(tmp_path / "out")])
    assert_refused(result, tmp_path / "out", r"unknown PartNet-Mobility id '424242': no folder .*424242")


def test_unknown_catalog_object(tmp_path):
    result = CliRunner().invoke(app, ["build-assets", "--catalog", "spoon", "--out", str(tmp_path / "out")])
    assert_refused(result, tmp_path / "out", r"unknown catalog object 'spoon'")


def test_output_folder_with_a_different_build(partnet, tmp_path):
    out = tmp_path / "out"
    assert build(partnet, out).exit_code == 0
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    edit(partnet / "9001/mobility.urdf", 'upper="1.658062789"', 'upper="1.5"')
    result = build(partnet, out)
    assert result.exit_code == 2
    assert re.search(r"out/9001 already holds a different build of '9001'", result.output)
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before


def test_exit_code_of_the_installed_command(partnet, tmp_path):
    shutil.rmtree(partnet / "9001/textured_objs")
    proc = subprocess.run([sys.executable, "-m", "vmao_data.cli", "build-assets", "--partnet-root", str(partnet),
                           "--ids", "9001", "--out", str(tmp_path / "out")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert "mesh file textured_objs/original-1.obj not found" in proc.stderr
