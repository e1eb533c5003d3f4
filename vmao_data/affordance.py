"""Affordance regions and seed contact demos (paper 3.4: expert-defined areas and demonstrations).

Both are computed in the *object frame at the home configuration* (Z up, root part at its rest
orientation), from per-part surface points, so the same rules serve catalog and real objects.
Each category has one :class:`AffordanceRule` in :data:`CATEGORY_RULES`; the geometric regions are

- ``handle`` (pliers): the points on the long side of the pivot, far from it — the handles;
- ``far_from_axis`` (laptops, sticks, hinged lids, doors and screens): points far from the joint
  axis — the laptop base's front strip away from the keyboard and the screen's top strip; a stick
  away from the shared hub; the free edge of a lid or door;
- ``whole_part``: the whole part.

A rule may also name *pieces* (the PartNet part names that the URDF's ``<visual name="NAME-N">``
carry, e.g. ``handle``): where a part has such pieces, they are its region. A rule may limit its
geometric region to some *parts* (by their semantics.txt name, e.g. ``lid``); other parts of the
object then get the whole part.

Seed demos are antipodal finger pairs: a finger-1 point whose normal is along the closing axis and
the finger-2 point where a ray through the part exits, as wide as a parallel gripper of either
robot can close on (:data:`BOTH_GRIPPERS`), each contact inside the surface's edges.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
import trimesh


@dataclasses.dataclass(frozen=True)
class GraspWidth:
    """Finger separations a seed demo may have (m); how far inside the part's surface each contact
    must be (so the finger pad does not slip off an edge); and the free space a finger needs behind
    its contact. ``clearance`` 0: the legacy search (finger 2 where the ray first leaves the part)."""

    min: float
    max: float
    edge_margin: float = 0.0
    clearance: float = 0.0


# Inner-face separation of the two finger pads of robosuite 1.5.2's grippers (Sawyer: Rethink, Panda)
# at their joint limits as the scene fits them (Rethink fingers in their narrowest slot, see
# scene._narrow_rethink_fingers), the pads' half-size across the closing axis and their thickness
# along it (measured from the compiled models; tests/vmao_data/test_affordance.py re-measures them).
GRIPPER_OPENINGS = {
    "RethinkGripper": {"closed": 0.0042, "open": 0.0788, "pad_half": (0.0035, 0.0165), "pad_thickness": 0.008},
    "PandaGripper": {"closed": 0.0, "open": 0.0790, "pad_half": (0.008, 0.008), "pad_thickness": 0.008},
}
# What both close on: wider than the Rethink gripper's closed gap (+2 mm of squeeze), 1 cm narrower
# than either's full opening (room to approach), contacts 2 mm inside the surface's edges, a pad's
# thickness of free space behind each contact.
BOTH_GRIPPERS = GraspWidth(
    min=max(g["closed"] for g in GRIPPER_OPENINGS.values()) + 0.002,
    max=min(g["open"] for g in GRIPPER_OPENINGS.values()) - 0.010,
    edge_margin=0.002,
    clearance=max(g["pad_thickness"] for g in GRIPPER_OPENINGS.values()))
# The paper objects' demos as first built (pliers, laptops, sticks); kept so catalog assets and the
# datasets made from them keep their values. Issue 10 revises these rules.
LEGACY_GRASP = GraspWidth(min=0.005, max=0.04)
MAX_GRASP_WIDTH = LEGACY_GRASP.max
MIN_GRASP_WIDTH = LEGACY_GRASP.min
DEMOS_PER_PART = 3
# Laptops: the seed demos pinch the part's far edge, the base's front (which overhangs the table
# edge in the paper's environment, paper 4.3: "the first grasp of the laptop is almost always
# grasping the base horizontally") and the screen's top. The pinch points lie this far (m) in from
# the edge: on the base close to it, so that fingers reaching under the overhang stay clear of the
# table's side; on the screen deep enough for the whole pad to hold the lid, which carries half
# the laptop's weight through its hinge once lifted. (root part band, other parts' band)
EDGE_PINCH_BAND = {"Laptop": ((0.003, 0.007), (0.012, 0.025))}
# Other categories: seed demos keep this far (m) in from the part's far end (distance from the
# joint axis), so that both pads lie on the part — a pinch at a plier handle's rounded tip
# squeezes the handle out of the fingers when it is lifted.
END_MARGIN = 0.015
HULL_TOLERANCE = 0.002  # m: a finger point farther than this outside the part's collision hulls is off the part


@dataclasses.dataclass(frozen=True)
class AffordanceRule:
    """How one category's affordance region and seed demos are found on each part."""

    region: str = "whole_part"  # handle | far_from_axis | whole_part
    fraction: float = 0.0  # handle / far_from_axis: share of the part's reach below which points are left out
    closing: str = "horizontal_across"  # closing axis: horizontal_across | thinnest
    pieces: tuple[str, ...] = ()  # piece names that are the region on a part that has them
    parts: tuple[str, ...] = ()  # semantics words the geometric region is for (substring); () = every part
    grasp: GraspWidth = BOTH_GRIPPERS

    def describe(self) -> dict:
        """What asset.json records; the fields beyond rule and fraction only where they are set."""
        out: dict = {"rule": self.region, "fraction": self.fraction}
        if self.pieces:
            out["pieces"] = list(self.pieces)
        if self.parts:
            out["parts"] = list(self.parts)
        if self.grasp != LEGACY_GRASP:
            out["grasp_width"] = [round(self.grasp.min, 6), round(self.grasp.max, 6)]
        return out


WHOLE = AffordanceRule()
HANDLES = AffordanceRule(pieces=("handle",))
# Lids, doors, screens, flaps: the free edge, pinched across the panel; a handle piece where there is one.
HINGED_PANEL = AffordanceRule("far_from_axis", 0.6, "thinnest", pieces=("handle",),
                              parts=("lid", "door", "screen", "flap", "cover", "window", "seat"))

CATEGORY_RULES: dict[str, AffordanceRule] = {
    # The paper's objects (issue 10 changes these three entries).
    "Pliers": AffordanceRule("handle", 0.55, "horizontal_across", grasp=LEGACY_GRASP),
    "Laptop": AffordanceRule("far_from_axis", 0.6, "thinnest", grasp=LEGACY_GRASP),
    "Sticks": AffordanceRule("far_from_axis", 0.3, "horizontal_across", grasp=LEGACY_GRASP),
    # Handles are the region wherever a part has handle pieces.
    "Scissors": HANDLES, "Bucket": HANDLES, "Kettle": HINGED_PANEL, "KitchenPot": HINGED_PANEL,
    "Suitcase": HANDLES, "Cart": HANDLES, "Faucet": HANDLES, "Knife": HANDLES,
    # Hinged lids, doors and screens: their free edge.
    "Box": HINGED_PANEL, "TrashCan": HINGED_PANEL, "Toilet": HINGED_PANEL, "Stapler": HINGED_PANEL,
    "Lighter": HINGED_PANEL,
    "Door": HINGED_PANEL, "Window": HINGED_PANEL, "Refrigerator": HINGED_PANEL, "Microwave": HINGED_PANEL,
    "Oven": HINGED_PANEL, "Dishwasher": HINGED_PANEL, "WashingMachine": HINGED_PANEL, "Safe": HINGED_PANEL,
    "StorageFurniture": HINGED_PANEL, "Table": HINGED_PANEL, "Printer": HINGED_PANEL,
    "CoffeeMachine": HINGED_PANEL, "Dispenser": HINGED_PANEL, "Display": HINGED_PANEL, "Phone": HINGED_PANEL,
    "Camera": HINGED_PANEL, "Toaster": HINGED_PANEL,
    # No part the semantics single out: the whole part.
    "Chair": WHOLE, "FoldingChair": WHOLE, "Clock": WHOLE, "Eyeglasses": WHOLE, "Fan": WHOLE, "Globe": WHOLE,
    "Keyboard": WHOLE, "Lamp": WHOLE, "Mouse": WHOLE, "Remote": WHOLE, "Switch": WHOLE,
    # Caps and lids that screw or slide off: grasped across, anywhere on the part.
    "Bottle": WHOLE, "Pen": WHOLE, "USB": WHOLE,
}
DEFAULT_RULE = WHOLE


def rule_for(category: str) -> AffordanceRule:
    return CATEGORY_RULES.get(category, DEFAULT_RULE)


@dataclasses.dataclass
class SeedDemo:
    """One finger-1 / finger-2 contact pair on a part, in that part's body frame (metres)."""

    part: str
    finger1: np.ndarray  # [3]
    finger2: np.ndarray  # [3]
    index1: int  # nearest point of the part's canonical cloud
    index2: int


def _horizontal_long_axis(points: np.ndarray) -> np.ndarray:
    xy = points[:, :2] - points[:, :2].mean(0)
    _, _, vt = np.linalg.svd(xy, full_matrices=False)
    return np.array([vt[0, 0], vt[0, 1], 0.0])


def _distance_to_line(points: np.ndarray, anchor: np.ndarray, axis: np.ndarray) -> np.ndarray:
    d = points - anchor
    return np.linalg.norm(d - np.outer(d @ axis, axis), axis=1)


def affordance_mask(category: str, points: np.ndarray, anchor: np.ndarray | None,
                    axis: np.ndarray | None, *, semantic: str = "", pieces: np.ndarray | None = None,
                    hinged: bool = True) -> np.ndarray:
    """[P] bool for one part's points [P, 3] (object frame); anchor/axis: its joint to a neighbour.

    ``semantic``: the part's semantics.txt name; ``pieces`` [P]: each point's piece name;
    ``hinged``: whether that joint turns (a slide has no "far from the axis")."""
    rule = rule_for(category)
    if pieces is not None and rule.pieces:
        named = np.isin(pieces, rule.pieces)
        if named.sum() >= max(8, 0.01 * len(points)):
            return named
    region = rule.region
    if rule.parts and not any(word in semantic for word in rule.parts):
        region = "whole_part"
    if region == "whole_part" or anchor is None or (region == "far_from_axis" and not hinged):
        return np.ones(len(points), bool)
    if region == "far_from_axis":
        dist = _distance_to_line(points, anchor, axis)
        return dist > rule.fraction * dist.max()
    # handle: along the part's long horizontal axis, the side that reaches farther from the pivot.
    u = _horizontal_long_axis(points)
    s = (points - anchor) @ u
    side = 1.0 if s.max() > -s.min() else -1.0
    s = s * side
    return s > rule.fraction * s.max()


def closing_axis(category: str, points: np.ndarray) -> np.ndarray:
    """Unit closing direction [3] for a part's affordance points [P, 3] (object frame)."""
    if rule_for(category).closing == "thinnest":
        c = points - points.mean(0)
        return np.linalg.svd(c, full_matrices=False)[2][-1]
    u = _horizontal_long_axis(points)
    return np.array([-u[1], u[0], 0.0])


def _raycaster(mesh: trimesh.Trimesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene


def antipodal_pairs(mesh: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray, mask: np.ndarray,
                    axis: np.ndarray, max_width: float = MAX_GRASP_WIDTH, min_width: float = MIN_GRASP_WIDTH,
                    edge_margin: float = 0.0, clearance: float = 0.0) -> np.ndarray:
    """Candidate pairs [K, 2, 3] (object frame) from the points of ``mask`` whose normal is within
    ~18 degrees of ``axis``: finger 1 there, finger 2 on the far side of the part along the normal.

    ``clearance`` 0 (the paper objects' first rule): finger 2 where the ray leaves the part first.
    Otherwise as a gripper closes (:func:`_closing_pairs`: a ring is pinched across its outer walls,
    a wall thinner than ``min_width`` not at all), and with ``edge_margin`` each contact that far
    inside the surface's edges (:func:`_pads_on_part`)."""
    cand = np.flatnonzero(mask & (np.abs(normals @ axis) > 0.95))
    if len(cand) == 0:
        return np.zeros((0, 2, 3))
    p, n = points[cand], normals[cand]
    scene = _raycaster(mesh)
    if clearance > 0:
        f1, f2 = _closing_pairs(scene, p, n, axis, min_width, max_width, clearance)
    else:
        # Open3D's raycaster gives the first hit: from just inside the surface that is the exit face.
        rays = np.concatenate([p - n * 1e-5, -n], axis=1).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        tri = hit["primitive_ids"].numpy()
        ok = np.isfinite(t) & (t >= min_width) & (t <= max_width)
        ok[ok] &= (mesh.face_normals[tri[ok]] * n[ok]).sum(1) < -0.9  # exit face points the other way
        f1, f2 = p[ok], p[ok] - n[ok] * t[ok, None]
    if edge_margin > 0 and len(f1):
        keep = _pads_on_part(scene, f1, f2, edge_margin, clearance)
        f1, f2 = f1[keep], f2[keep]
    swap = ((f2 - f1) @ axis) < 0  # finger 2 on the +axis side of finger 1
    f1[swap], f2[swap] = f2[swap], f1[swap].copy()
    return np.stack([f1, f2], axis=1)


def _closing_pairs(scene, p: np.ndarray, n: np.ndarray, axis: np.ndarray, min_width: float, max_width: float,
                   clearance: float) -> tuple[np.ndarray, np.ndarray]:
    """Finger pairs for contacts p [K, 3] as a gripper closing along ``axis`` meets them, without
    trusting the meshes' face orientation (real meshes wind both ways): finger 1 at p with
    ``clearance`` of free space on its side of the line (the normal's side first, else the other);
    finger 2 on the first surface along the line at least ``min_width`` away, at most ``max_width``,
    with ``clearance`` free behind it."""
    normal_side = np.where((n @ axis)[:, None] >= 0, axis, -axis)  # [K, 3]
    width = np.full((2, len(p)), np.nan)  # [side, K]: the normal's side, the other
    for j, side in enumerate((normal_side, -normal_side)):
        free = scene.cast_rays(o3d.core.Tensor(np.concatenate([p + side * 1e-5, side], 1).astype(np.float32)))
        ok = free["t_hit"].numpy() >= clearance  # inf where nothing is hit
        hits = scene.list_intersections(o3d.core.Tensor(np.concatenate([p - side * 1e-5, -side], 1).astype(np.float32)))
        t_all, splits = hits["t_hit"].numpy(), hits["ray_splits"].numpy()
        for k in np.flatnonzero(ok):
            t = np.sort(t_all[splits[k]:splits[k + 1]])
            for i in np.flatnonzero((t >= min_width) & (t <= max_width)):
                if i + 1 == len(t) or t[i + 1] - t[i] >= clearance:
                    width[j, k] = t[i]
                    break
    use_other = np.isnan(width[0])
    w = np.where(use_other, width[1], width[0])
    side = np.where(use_other[:, None], -normal_side, normal_side)
    ok = np.isfinite(w)
    return p[ok], p[ok] - side[ok] * w[ok, None]


def _pads_on_part(scene, f1: np.ndarray, f2: np.ndarray, margin: float, clearance: float,
                  n_ring: int = 6, depth: float = 0.003) -> np.ndarray:
    """[K] bool: each finger's contact lies at least ``margin`` inside the part's surface: rays from
    ``clearance`` outside it, shifted by ``margin`` in 6 directions across the closing line, meet the
    part within ``depth`` of the contact."""
    d = (f2 - f1) / np.linalg.norm(f2 - f1, axis=1, keepdims=True)  # [K, 3] finger 1 -> finger 2
    helper = np.where(np.abs(d[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    u = np.cross(d, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(d, u)
    standoff = max(clearance, depth)
    ok = np.ones(len(f1), bool)
    for k in range(n_ring):
        a = 2 * np.pi * k / n_ring
        shift = margin * (np.cos(a) * u + np.sin(a) * v)
        for finger, inward in ((f1, d), (f2, -d)):
            rays = np.concatenate([finger + shift - inward * standoff, inward], axis=1).astype(np.float32)
            t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            ok &= np.abs(t - standoff) <= depth
    return ok


def seed_pairs(category: str, mesh: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray,
               mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Antipodal pairs [K, 2, 3] on a part (object frame) and the closing axis [3] they close along:
    the rule's closing axis first; where it gives none, the region's principal axes, then x, y, z.
    A rule with its own grasp limits that finds nothing anywhere falls back to :data:`BOTH_GRIPPERS`."""
    rule = rule_for(category)
    preferred = closing_axis(category, points[mask])
    c = points[mask] - points[mask].mean(0)
    axes = [preferred] + list(np.linalg.svd(c, full_matrices=False)[2][::-1]) + list(np.eye(3))
    for w in dict.fromkeys((rule.grasp, BOTH_GRIPPERS)):
        for axis in axes:
            pairs = antipodal_pairs(mesh, points, normals, mask, axis, w.max, w.min, w.edge_margin, w.clearance)
            if len(pairs):
                return pairs, axis
    return np.zeros((0, 2, 3)), preferred


DEMO_WIDTH_MARGIN = 0.25  # relative widening of the seed demos' width range for sampled tuples


def grasp_width_of(asset: dict, part: str | None = None) -> tuple[float, float]:
    """(min, max) finger separation (m) a sampled contact tuple must keep to be graspable, from the
    asset's ``asset.json``: ``affordance.grasp_width`` where the category's rule records one; else the
    range of the seed demos' widths (``part``'s own demos where named and it has some) widened by
    ``DEMO_WIDTH_MARGIN`` either way, inside the legacy range. (The legacy range alone, 0.5-4 cm,
    admits two points side by side on one face of a plier handle, 1 cm apart, which a pinch across
    the 2.3 cm handle never touches; and one range for all parts lets a laptop's 1 cm lid be pinched
    2 cm across its rounded rim, because its 1.7 cm base is pinched so.)"""
    w = asset.get("affordance", {}).get("grasp_width")
    if w is not None:
        return float(w[0]), float(w[1])
    demos = asset.get("seed_demos", [])
    if part is not None and any(d["part"] == part for d in demos):
        demos = [d for d in demos if d["part"] == part]
    widths = [float(np.linalg.norm(np.subtract(d["finger2"], d["finger1"]))) for d in demos]
    if not widths:
        return LEGACY_GRASP.min, LEGACY_GRASP.max
    return (max(LEGACY_GRASP.min, min(widths) * (1 - DEMO_WIDTH_MARGIN)),
            min(LEGACY_GRASP.max, max(widths) * (1 + DEMO_WIDTH_MARGIN)))


def demo_pairs(category: str, pairs: np.ndarray, anchor: np.ndarray | None, axis: np.ndarray | None,
               root: bool = False) -> np.ndarray:
    """The antipodal pairs [K, 2, 3] a category's seed demos are drawn from: those whose midpoint
    lies within the category's band in from the part's far end (distance from the joint axis;
    ``EDGE_PINCH_BAND`` for the root part or the others, else at least ``END_MARGIN``), when there
    are any."""
    if anchor is None or len(pairs) == 0:
        return pairs
    bands = EDGE_PINCH_BAND.get(category)
    band = (END_MARGIN, np.inf) if bands is None else bands[0 if root else 1]
    dist = _distance_to_line(pairs.mean(axis=1), anchor, axis)
    inset = dist.max() - dist
    keep = (inset >= band[0]) & (inset <= band[1])
    return pairs[keep] if keep.any() else pairs


def on_hulls(points: np.ndarray, hulls: list[trimesh.Trimesh], tol: float = HULL_TOLERANCE) -> np.ndarray:
    """[N] bool: points [N, 3] within ``tol`` of (or inside) one of the convex ``hulls`` (same frame).

    The fingers close on the collision hulls, not on the visual mesh the demo points are sampled
    from, and a decomposition can fall short of a thin edge (the top centimetre of a laptop lid):
    a demo there closes on air. Distance to a convex hull is bounded below by the largest signed
    distance to its face planes, exact inside and on the faces."""
    inside = np.zeros(len(points), bool)
    for h in hulls:
        n = np.asarray(h.face_normals)
        offset = (n * np.asarray(h.triangles_center)).sum(1)
        inside |= ((points[:, None, :] * n[None]).sum(-1) - offset).max(1) <= tol
    return inside


def spread_pick(midpoints: np.ndarray, k: int) -> list[int]:
    """Farthest-point pick of k indices from [K, 3], starting at the one nearest the centroid."""
    if len(midpoints) == 0:
        return []
    chosen = [int(np.argmin(np.linalg.norm(midpoints - midpoints.mean(0), axis=1)))]
    d = np.linalg.norm(midpoints - midpoints[chosen[0]], axis=1)
    while len(chosen) < min(k, len(midpoints)):
        nxt = int(np.argmax(d))
        if d[nxt] <= 1e-9:
            break
        chosen.append(nxt)
        d = np.minimum(d, np.linalg.norm(midpoints - midpoints[nxt], axis=1))
    return chosen
