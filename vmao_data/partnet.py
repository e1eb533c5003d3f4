"""Read a PartNet-Mobility object folder into typed links and joints, repairing what real data breaks.

Real PartNet-Mobility folders have quirks that synthetic data never shows (see
``shared/realdata/partnet-mobility/README.md``): limit values that are not numbers, helper links
without geometry, joints and links interleaved, continuous joints that the annotation says are
limited, ``#`` inside OBJ object names, double-sided triangles, material names that clash across
files. Each repair is recorded as a :class:`Repair`; what cannot be repaired raises
:class:`AssetError` naming the file, the element and the value.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
from lxml import etree

from vmao_data.errors import AssetError


@dataclasses.dataclass(frozen=True)
class Repair:
    """One value changed while reading; goes into the asset manifest."""

    file: str
    element: str
    attribute: str
    found: str
    used: str
    source: str


@dataclasses.dataclass
class MeshRef:
    """A ``<visual>`` or ``<collision>`` of a link: mesh file and its origin in the link frame."""

    link: str
    name: str
    path: Path
    origin: np.ndarray  # [4, 4] link-frame transform of the mesh (unscaled OBJ units)


@dataclasses.dataclass
class UrdfLink:
    name: str
    visuals: list[MeshRef]
    collisions: list[MeshRef]

    @property
    def has_geometry(self) -> bool:
        return bool(self.visuals or self.collisions)


@dataclasses.dataclass
class UrdfJoint:
    name: str
    type: str  # fixed | revolute | continuous | prismatic
    parent: str
    child: str
    origin: np.ndarray  # [4, 4] parent-link frame -> joint (= child-link) frame
    axis: np.ndarray  # [3] unit axis in the child frame
    lower: float | None  # None: unlimited
    upper: float | None


@dataclasses.dataclass
class PartNetObject:
    folder: Path
    robot_name: str
    meta: dict
    category: str
    links: dict[str, UrdfLink]
    joints: list[UrdfJoint]
    mobility: list[dict]
    semantics: dict[str, tuple[str, str]]  # link -> (joint word, semantic name)
    repairs: list[Repair]
    notes: list[str]
    input_files: list[Path]  # every file read, for the manifest


REQUIRED_FILES = ("mobility.urdf", "meta.json", "mobility_v2.json", "semantics.txt")


def rpy_matrix(r: float, p: float, y: float) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(y) Ry(p) Rx(r)."""
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _floats(text: str | None, n: int, where: str, default: str) -> list[float]:
    text = default if text is None else text
    parts = text.split()
    try:
        values = [float(v) for v in parts]
    except ValueError:
        raise AssetError(f"{where}: value {text!r} is not {n} numbers") from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise AssetError(f"{where}: value {text!r} is not {n} finite numbers")
    return values


def _origin(elem, where: str) -> np.ndarray:
    T = np.eye(4)
    o = elem.find("origin")
    if o is not None:
        T[:3, 3] = _floats(o.get("xyz"), 3, f"{where} <origin xyz>", "0 0 0")
        T[:3, :3] = rpy_matrix(*_floats(o.get("rpy"), 3, f"{where} <origin rpy>", "0 0 0"))
    return T


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise AssetError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None


def _mobility_entry(mobility: list[dict], joint: UrdfJoint | None, child: str) -> dict | None:
    """The mobility_v2.json entry that annotates the joint above ``child`` (``link_N`` or ``link_N_helper``)."""
    stem = child.removesuffix("_helper")
    if not stem.startswith("link_"):
        return None
    try:
        link_id = int(stem[len("link_"):])
    except ValueError:
        return None
    return next((e for e in mobility if e.get("id") == link_id), None)


def read_partnet_folder(folder: Path) -> PartNetObject:
    """Parse and validate a PartNet-Mobility folder. Raises :class:`AssetError` on bad input."""
    folder = Path(folder)
    if not folder.is_dir():
        raise AssetError(f"{folder}: no such PartNet-Mobility object folder")
    for name in REQUIRED_FILES:
        if not (folder / name).is_file():
            raise AssetError(f"{folder / name}: required file is missing")
    urdf_path = folder / "mobility.urdf"
    repairs: list[Repair] = []
    notes: list[str] = []
    meta = _read_json(folder / "meta.json")
    mobility = _read_json(folder / "mobility_v2.json")
    if not isinstance(mobility, list):
        raise AssetError(f"{folder / 'mobility_v2.json'}: expected a list of parts")
    semantics = {}
    for lineno, line in enumerate((folder / "semantics.txt").read_text().splitlines(), 1):
        if line.strip():
            words = line.split()
            if len(words) != 3:
                raise AssetError(f"{folder / 'semantics.txt'} line {lineno}: expected 'link joint name', got {line!r}")
            semantics[words[0]] = (words[1], words[2])
    try:
        root = etree.parse(str(urdf_path), etree.XMLParser(remove_comments=True)).getroot()
    except etree.XMLSyntaxError as e:
        raise AssetError(f"{urdf_path}: not valid XML ({e.msg})") from None
    if root.tag != "robot":
        raise AssetError(f"{urdf_path}: root element is <{root.tag}>, expected <robot>")

    links: dict[str, UrdfLink] = {}
    input_files = [folder / n for n in REQUIRED_FILES] + [p for p in (folder / "bounding_box.json",) if p.is_file()]
    for el in root.findall("link"):
        name = el.get("name")
        if not name:
            raise AssetError(f"{urdf_path}: a <link> has no name")
        if name in links:
            raise AssetError(f"{urdf_path}: link {name!r} is defined twice")
        refs: dict[str, list[MeshRef]] = {"visual": [], "collision": []}
        for tag in refs:
            for i, v in enumerate(el.findall(tag)):
                vname = v.get("name") or f"{tag}_{i}"
                where = f"{urdf_path.name}: link {name!r} {tag} {vname!r}"
                mesh = v.find("geometry/mesh")
                if mesh is None or not mesh.get("filename"):
                    raise AssetError(f"{where}: only <mesh filename=...> geometry is supported")
                fname = mesh.get("filename").removeprefix("package://")
                path = folder / fname
                if not path.is_file():
                    raise AssetError(f"{where}: mesh file {fname} not found")
                if mesh.get("scale"):
                    raise AssetError(f"{where}: <mesh scale> is not supported")
                refs[tag].append(MeshRef(name, vname, path, _origin(v, where)))
                if path not in input_files:
                    input_files.append(path)
                    input_files += [m for m in _material_libraries(path) if m not in input_files]
        links[name] = UrdfLink(name, refs["visual"], refs["collision"])
        if refs["visual"] and not refs["collision"]:
            notes.append(f"link {name!r} has no <collision>: its visual meshes are decomposed for collision")
        if not refs["visual"] and not refs["collision"]:
            notes.append(f"link {name!r} has no geometry (helper link): merged into its child body")
    if el_inertial := root.findall("link/inertial"):
        notes.append(f"{len(el_inertial)} <inertial> elements ignored: inertia is computed from the collision meshes")
    else:
        notes.append("no <inertial> elements: inertia is computed from the collision meshes")

    joints: list[UrdfJoint] = []
    for el in root.findall("joint"):
        name, jtype = el.get("name"), el.get("type")
        where = f"{urdf_path.name}: joint {name!r}"
        if jtype not in ("fixed", "revolute", "continuous", "prismatic"):
            raise AssetError(f"{where}: joint type {jtype!r} is not supported")
        parent, child = el.find("parent"), el.find("child")
        if parent is None or child is None:
            raise AssetError(f"{where}: needs <parent> and <child>")
        parent, child = parent.get("link"), child.get("link")
        for link in (parent, child):
            if link not in links:
                raise AssetError(f"{where}: refers to link {link!r}, which is not defined")
        axis = np.array(_floats(el.find("axis").get("xyz") if el.find("axis") is not None else None, 3,
                                f"{where} <axis xyz>", "1 0 0"))
        if jtype != "fixed":
            if np.linalg.norm(axis) < 1e-9:
                raise AssetError(f"{where} <axis xyz>: zero-length axis")
            axis = axis / np.linalg.norm(axis)
        lower = upper = None
        entry = _mobility_entry(mobility, None, child)
        if jtype in ("revolute", "prismatic"):
            lim = el.find("limit")
            if lim is None:
                raise AssetError(f"{where}: a {jtype} joint needs <limit lower upper>")
            vals = []
            for attr, key in (("lower", "a"), ("upper", "b")):
                text = lim.get(attr)
                try:
                    v = float(text)
                    if not math.isfinite(v):
                        raise ValueError
                except (TypeError, ValueError):
                    v = _repair_limit(entry, jtype, key)
                    if v is None:
                        raise AssetError(f"{where} <limit {attr}>: value {text!r} is not a number "
                                         f"and mobility_v2.json gives no value to repair it") from None
                    repairs.append(Repair(urdf_path.name, f"joint {name!r} <limit>", attr, str(text), repr(v),
                                          f"mobility_v2.json id {entry['id']} jointData.limit.{key}"))
                vals.append(v)
            lower, upper = vals
            if lower > upper:
                raise AssetError(f"{where} <limit>: lower {lower} > upper {upper}")
            missing = [a for a in ("effort", "velocity") if lim.get(a) is None]
            if missing:
                notes.append(f"joint {name!r} <limit> lacks {', '.join(missing)} (URDF requires them); not used")
        elif jtype == "continuous" and entry is not None:
            lim = entry.get("jointData", {}).get("limit", {})
            if lim.get("rotates") and lim.get("noRotationLimit") is False and "rotationLimit" in lim:
                lower, upper = 0.0, math.radians(float(lim["rotationLimit"]))
                repairs.append(Repair(urdf_path.name, f"joint {name!r}", "type", "continuous (unlimited)",
                                      f"limited [0, {lim['rotationLimit']} deg]",
                                      f"mobility_v2.json id {entry['id']} rotationLimit"))
        joints.append(UrdfJoint(name, jtype, parent, child, _origin(el, where), axis, lower, upper))

    category = str(meta.get("model_cat", "")).strip()
    if not category:
        raise AssetError(f"{folder / 'meta.json'}: no model_cat (category)")
    return PartNetObject(folder, root.get("name", folder.name), meta, category, links, joints, mobility,
                         semantics, repairs, notes, input_files)


def _material_libraries(obj_path: Path) -> list[Path]:
    """The .mtl files an OBJ names (existence is checked when the OBJ is read)."""
    libs = []
    for line in obj_path.read_text().splitlines():
        if line.startswith("mtllib"):
            lib = obj_path.parent / line[len("mtllib"):].strip()
            if lib.is_file():
                libs.append(lib)
    return libs


def _repair_limit(entry: dict | None, jtype: str, key: str) -> float | None:
    """The intended limit from mobility_v2.json: slider limits in OBJ units, hinge limits in degrees."""
    if entry is None:
        return None
    lim = entry.get("jointData", {}).get("limit", {})
    try:
        v = float(lim[key])
    except (KeyError, TypeError, ValueError):
        return None
    if jtype == "prismatic" and entry.get("joint") == "slider":
        return v
    if jtype == "revolute" and entry.get("joint") == "hinge":
        return math.radians(v)
    return None
