import json

import pytest

from vmao_data.catalog import CATALOG_NAMES, write_catalog
from vmao_data.errors import AssetError
from vmao_data.manifest import sha256_tree

PARTNET_FILES = {"mobility.urdf", "meta.json", "semantics.txt", "mobility_v2.json", "bounding_box.json"}


def test_catalog_has_the_papers_objects():
    assert CATALOG_NAMES == ("pliers_a", "pliers_b", "pliers_c", "laptop_a", "laptop_b", "laptop_c", "three_sticks")


def test_catalog_writes_partnet_layout(tmp_path):
    folders = write_catalog(tmp_path)
    stand_ins = set()
    for name, folder in folders.items():
        assert PARTNET_FILES <= {p.name for p in folder.iterdir()}
        objs = sorted(p.name for p in (folder / "textured_objs").iterdir())
        assert objs and all(o.endswith((".obj", ".mtl")) for o in objs)
        mobility = json.loads((folder / "mobility_v2.json").read_text())
        meta = json.loads((folder / "meta.json").read_text())
        stand_ins.add(meta["anno_id"])
        roots = [e for e in mobility if e["parent"] == -1]
        assert len(roots) == 1 and roots[0]["jointData"] == {}
        n_parts = 3 if name == "three_sticks" else 2
        assert len(mobility) == n_parts
        assert all(e["joint"] == "hinge" for e in mobility if e["parent"] != -1)
    assert {"100144", "100182", "102285", "10213", "10356", "11778"} <= stand_ins


def test_catalog_is_deterministic_from_its_seed(tmp_path):
    write_catalog(tmp_path / "a", ["pliers_b"], seed=3)
    write_catalog(tmp_path / "b", ["pliers_b"], seed=3)
    write_catalog(tmp_path / "c", ["pliers_b"], seed=4)
    a, b, c = (sha256_tree(tmp_path / k / "pliers_b") for k in "abc")
    assert a == b
    assert a != c


def test_catalog_objects_differ_in_proportions(tmp_path):
    write_catalog(tmp_path)
    boxes = {n: json.loads((tmp_path / n / "bounding_box.json").read_text()) for n in CATALOG_NAMES}
    ratios = set()
    for n in CATALOG_NAMES[:6]:
        ext = [hi - lo for lo, hi in zip(boxes[n]["min"], boxes[n]["max"])]
        ratios.add(round(max(ext) / sorted(ext)[1], 3))
    assert len(ratios) == 6


def test_unknown_catalog_name(tmp_path):
    with pytest.raises(AssetError, match="unknown catalog object 'spoon'"):
        write_catalog(tmp_path, ["spoon"])
