"""A dataset at a glance, and the first episodes of one cause side by side.

``overview(ViewConfig) -> OverviewResult`` (``vmao-data view --dataset PATH@TAG``), entities:

- ``overview/object``: the object's canonical cloud, every part at its home joint values
  (``asset.json`` joints' ``home``), in the object frame;
- ``overview/contacts/arm{k}/finger{1,2}``: one point per executed contact tuple (episode) each —
  the stored world contact points taken into their part's frame through the part's stored pose at
  the scan the arm's contacts index (``contact_scan``, ``scan_part_poses``), then onto the
  canonical cloud — coloured by outcome (``CAUSE_COLORS``: success green, each
  failure cause its own colour, listed in the summary), with the episode id, cause and perturbation
  distance as values (hovering shows them); ``overview/contacts/arm{k}/pairs`` a line per tuple;
- ``overview/causes``: the cause histogram (a bar per cause, in the dataset's cause order) and
  ``overview/summary``, the same as a table with the perturbation bins;
- ``overview/success_vs_perturbation/CAUSE``: 1 (success) or 0 (failure) against the tuple's
  perturbation distance from the seed demos, on the timeline ``perturbation_um`` (so that the
  viewer plots it with an axis), and ``overview/success_rate``, the success rate per distance bin.

The perturbation distance of a tuple: per arm, the distance (in the part frame) from its finger
pair to the nearest seed demo pair of the same part, the farther finger counting; the largest over
the arms. Seed-demo trials are at 0; Algorithm 1 perturbs the demos and the successes found so
far, so distances grow beyond the radius as exploration goes on.

``view_cause(ViewConfig) -> CauseResult`` (``--cause CAUSE --first N``): the first N episodes (by
id) whose cause is CAUSE, each replayed and recorded as in :mod:`.episode` into its own Rerun
recording (recording id ``episode-ID``, named after the dataset and episode), and the recordings
merged into one file with ``rerun rrd merge`` (Rerun's own tool: the viewer lists them side by
side). Without ``--save`` each is sent to one spawned viewer.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from vmao_data.view.config import DEFAULT_ASSETS, CauseResult, OverviewResult, ViewConfig, ViewError
from vmao_data.view.episode import check_config, check_save, open_recording, view_episode
from vmao_data.view.sources import from_dataset

CAUSE_COLORS = {"success": (40, 190, 70), "ik_failed": (150, 150, 150), "no_path": (140, 80, 200),
                "grasp_missed": (250, 150, 30), "slipped": (240, 220, 40), "arms_collided": (230, 30, 30),
                "goal_not_reached": (50, 120, 230), "diverged": (230, 60, 200), "timeout": (120, 80, 40),
                "perception_failed": (90, 200, 200)}
BIN_MM = 5.0  # width of the perturbation-distance bins


def _open(cfg: ViewConfig):
    from vmao_data.dataset import open_dataset

    if cfg.dataset is None:
        raise ViewError("the dataset overview and --cause need --dataset PATH[@TAG]")
    if cfg.save is not None:
        check_save(cfg.save)
    return open_dataset(cfg.dataset)


def _causes(ds) -> tuple[str, ...]:
    """The dataset's cause vocabulary (code = index)."""
    from vmao_data.dataset import CAUSES

    return tuple(CAUSES)


def canonical_part_poses(info: dict) -> np.ndarray:
    """[P, 4, 4] each part's pose in the object frame with every joint at its home value."""
    from vmao_data.scene import ObjectKinematics

    kin = ObjectKinematics.from_asset(info)
    return kin.configuration(np.eye(4), np.array([j["home"] for j in info["joints"]], float)).part_poses


def part_frame_contacts(block: dict) -> np.ndarray:
    """[E, A, 2, 3] the stored world contact points ``contact_points [E, A, 2, 3]`` in their part's frame,
    through the part's pose at the arm's scan: ``scan_part_poses [E, G, P, 7]`` (xyz + quaternion wxyz)
    at scan ``contact_scan [E, A]``."""
    pts = np.asarray(block["contact_points"], np.float64)
    poses = np.asarray(block["scan_part_poses"], np.float64)
    part = np.asarray(block["contact_part"], int)  # [E, A]
    E, A = part.shape
    pose = poses[np.arange(E)[:, None], np.asarray(block["contact_scan"], int), part]  # [E, A, 7]
    R = Rotation.from_quat(pose[..., 3:].reshape(-1, 4), scalar_first=True).as_matrix().reshape(E, A, 3, 3)
    rel = pts - pose[..., None, :3]
    return np.einsum("eaji,eafj->eafi", R, rel)  # R^T (p - t)


def perturbation_mm(local: np.ndarray, part: np.ndarray, info: dict) -> np.ndarray:
    """[E] each tuple's distance (mm) from the seed demos (see the module docstring); ``local [E, A, 2, 3]``
    part-frame contacts, ``part [E, A]``."""
    names = [p["name"] for p in info["parts"]]
    demos = {k: np.array([[d["finger1"], d["finger2"]] for d in info["seed_demos"] if d["part"] == n], float)
             for k, n in enumerate(names)}
    E, A = part.shape
    out = np.zeros(E)
    for e in range(E):
        worst = 0.0
        for a in range(A):
            D = demos.get(int(part[e, a]))
            if D is None or not len(D):
                continue
            gap = np.linalg.norm(D - local[e, a][None], axis=2).max(axis=1)  # [demos]: the farther finger
            worst = max(worst, float(gap.min()))
        out[e] = 1000 * worst
    return out


def overview(cfg: ViewConfig) -> OverviewResult:
    """Log the dataset overview (see the module docstring)."""
    import rerun as rr

    from vmao_data import audit
    from vmao_data.assets import load_asset
    from vmao_data.scan import CanonicalCloud

    ds = _open(cfg)
    n = len(ds)
    where = f"{ds.location}@{ds.ref}"
    if n == 0:
        raise ViewError(f"dataset {where} holds no episodes")
    c = ds.config
    info = load_asset(Path(cfg.assets_dir or DEFAULT_ASSETS), c.asset)
    causes = _causes(ds)
    block = ds.read_block(0, n, ("episode_id", "success", "cause", "contact_points", "contact_part",
                                 "contact_scan", "scan_part_poses"))
    ids = np.asarray(block["episode_id"], np.int64)
    code = np.asarray(block["cause"], int)
    part = np.asarray(block["contact_part"], int)
    local = part_frame_contacts(block)  # [E, A, 2, 3]
    canon = canonical_part_poses(info)  # [P, 4, 4]
    pose = canon[part]  # [E, A, 4, 4]
    world = np.einsum("eaij,eafj->eafi", pose[..., :3, :3], local) + pose[..., None, :3, 3]
    cloud = CanonicalCloud.load(info)
    dist = perturbation_mm(local, part, info)
    counts = {name: int((code == k).sum()) for k, name in enumerate(causes)}
    success = code == causes.index("success")
    bins = []
    if n:
        top = BIN_MM * (np.floor(dist.max() / BIN_MM) + 1)
        for lo in np.arange(0.0, top, BIN_MM):
            sel = (dist >= lo) & (dist < lo + BIN_MM)
            if sel.any():
                bins.append({"lo_mm": float(lo), "hi_mm": float(lo + BIN_MM), "episodes": int(sel.sum()),
                             "successes": int(success[sel].sum()), "rate": round(float(success[sel].mean()), 4)})
    notes = []
    import rerun.blueprint as rrb

    layout = rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial3DView(origin="overview", name="contact tuples by outcome",
                          contents=["overview/object", "overview/contacts/**"]),
        rrb.Vertical(rrb.BarChartView(origin="overview/causes", name="causes (bar k = cause k)"),
                     rrb.TimeSeriesView(origin="overview/success_vs_perturbation", name="success vs perturbation"),
                     rrb.TextDocumentView(origin="overview/summary", name="summary")), column_shares=[3, 2]))
    with open_recording(cfg.save, layout, recording_id=f"overview-{ds.snapshot_id}", name=f"{where} overview") as rec:
        rec.log("overview", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        # Colours per point, not an AnnotationContext: rerun-sdk 0.23 cannot encode class ids under numpy < 2.
        rgb = np.array([CAUSE_COLORS.get(name, (200, 200, 200)) for name in causes], np.uint8)[code]
        audit.log_cloud(rec, "overview/object", cloud.world(canon), (cloud.rgb * 0.5 + 100).astype(np.uint8))
        for a in range(part.shape[1]):
            for f in range(2):
                rec.log(f"overview/contacts/arm{a}/finger{f + 1}",
                        rr.Points3D(world[:, a, f], colors=rgb, radii=0.0025),
                        rr.AnyValues(episode_id=ids, cause=[causes[k] for k in code],
                                     perturbation_mm=dist), static=True)
            rec.log(f"overview/contacts/arm{a}/pairs", rr.LineStrips3D(world[:, a], colors=rgb, radii=0.0006),
                    static=True)
        rec.log("overview/causes", rr.BarChart([counts[name] for name in causes]), static=True)
        order = np.argsort(dist, kind="stable")
        for k, name in enumerate(causes):
            sel = order[code[order] == k]
            if len(sel):
                entity = f"overview/success_vs_perturbation/{name}"
                rec.send_columns(entity, indexes=[rr.TimeColumn("perturbation_um", sequence=np.round(
                    1000 * dist[sel]).astype(np.int64))], columns=rr.Scalars.columns(
                    scalars=success[sel].astype(np.float64)))
                rec.log(entity, rr.SeriesPoints(names=name, colors=CAUSE_COLORS.get(name), marker_sizes=4.0),
                        static=True)
        if bins:
            entity = "overview/success_vs_perturbation/rate"
            rec.send_columns(entity, indexes=[rr.TimeColumn("perturbation_um", sequence=[
                int(1000 * (b["lo_mm"] + BIN_MM / 2)) for b in bins])], columns=rr.Scalars.columns(
                scalars=[b["rate"] for b in bins]))
            rec.log(entity, rr.SeriesLines(names=f"success rate per {BIN_MM:g} mm", colors=(20, 20, 20)),
                    static=True)
        rec.log("overview/summary", rr.TextDocument(_summary(where, c, n, counts, bins, ids[code != causes.index(
            "success")]), media_type=rr.MediaType.MARKDOWN), static=True)
    return OverviewResult(rrd=str(cfg.save) if cfg.save is not None else None,
                          dataset={"location": ds.location, "ref": ds.ref, "snapshot_id": ds.snapshot_id,
                                   "asset": c.asset, "robot": c.robot, "arms": c.arms},
                          episodes=n, causes=counts, perturbation=bins, entities=sorted(rec.entities), notes=notes)


def _summary(where: str, c, n: int, counts: dict, bins: list[dict], failed: np.ndarray) -> str:
    lines = [f"## {where}", "", f"{c.asset}, {c.arms} x {c.robot}, {c.order}, radius {c.radius} m: {n} executed "
             "contact tuples", "", "| cause | colour (r, g, b) | episodes | share |", "|---|---|---|---|"]
    lines += [f"| {k} | {CAUSE_COLORS.get(k)} | {v} | {100 * v / n:.1f} % |" for k, v in counts.items() if v]
    lines += ["", "| perturbation from the seed demos (mm) | episodes | successes | rate |", "|---|---|---|---|"]
    lines += [f"| {b['lo_mm']:g}-{b['hi_mm']:g} | {b['episodes']} | {b['successes']} | {100 * b['rate']:.0f} % |"
              for b in bins]
    if len(failed):
        lines += ["", f"first failed episodes: {', '.join(str(int(i)) for i in failed[:10])} "
                  "(`vmao-data view --dataset ... --episode I`, or `--cause CAUSE --first N`)"]
    return "\n".join(lines)


def view_cause(cfg: ViewConfig) -> CauseResult:
    """Record the first ``cfg.first`` episodes of cause ``cfg.cause`` (see the module docstring)."""
    ds = _open(cfg)
    causes = _causes(ds)
    if cfg.cause not in causes:
        raise ViewError(f"unknown cause {cfg.cause!r}; one of {', '.join(causes)}")
    if cfg.first < 1:
        raise ViewError(f"--first must be >= 1, got {cfg.first}")
    check_config(cfg)
    n = len(ds)
    block = ds.read_block(0, n, ("episode_id", "cause")) if n else {"episode_id": [], "cause": []}
    code = np.asarray(block["cause"], int)
    ids = [int(i) for i in np.asarray(block["episode_id"])[code == causes.index(cfg.cause)][:cfg.first]]
    where = f"{ds.location}@{ds.ref}"
    if not ids:
        present = [causes[k] for k in sorted(set(code.tolist()))]
        raise ViewError(f"no episode of cause {cfg.cause!r} in dataset {where} (causes there: "
                        f"{', '.join(present) or 'none'})")
    notes = [] if len(ids) == cfg.first else [f"only {len(ids)} episodes of cause {cfg.cause!r} in {where}"]
    results = []
    with tempfile.TemporaryDirectory(dir=None if cfg.save is None else Path(cfg.save).parent,
                                     prefix=".vmao-view-") as tmp:
        parts = []
        for i in ids:
            path = None if cfg.save is None else Path(tmp) / f"episode-{i}.rrd"
            one = dataclasses.replace(cfg, episode=i, cause=None, save=path)
            results.append(view_episode(one, from_dataset(one, ds), recording_id=f"episode-{i}",
                                        name=f"{where} episode {i} ({cfg.cause})"))
            parts.append(path)
        if cfg.save is not None:
            _merge(parts, Path(cfg.save))
    return CauseResult(rrd=str(cfg.save) if cfg.save is not None else None, cause=cfg.cause, episodes=ids,
                       results=results, notes=notes)


def _merge(parts: list[Path], out: Path) -> None:
    """``rerun rrd merge PARTS > OUT``: one file holding each recording (written atomically)."""
    tmp = out.parent / f".{out.name}.{os.getpid()}.tmp"
    try:
        with open(tmp, "wb") as f:
            r = subprocess.run([sys.executable, "-m", "rerun", "rrd", "merge", *map(str, parts)], stdout=f,
                               stderr=subprocess.PIPE, text=False, timeout=600)
        if r.returncode != 0:
            raise ViewError(f"rerun rrd merge failed: {r.stderr.decode(errors='replace').strip()[-300:]}")
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
