"""Where an episode comes from: a dataset version or an evaluation run, read back into what it
takes to rebuild, replay and draw it (:class:`Episode`), and its contact tuples recovered exactly.

Sources
-------
Dataset version (``--dataset PATH[@TAG] --episode I``): the record of episode I. The scene is
``SceneConfig(asset, robot, n_arms=arms, seed=record.seed)`` (the dataset's config); the scans are
the stored ones that were taken (``scan_xyz[:scans_taken]``, ``scan_rgb``, ``scan_part``, with
``scan_part_poses``: scan g was taken before grasp group g planned; a version-1 dataset holds
one); the episode config is the dataset's ``extra["episode"]`` with ``seed = record.seed`` (as
the explorer ran it). Contacts: arm a's stored world points (at scan ``contact_scan[a]``) go back
into their part's frame through the part's stored pose at that scan, then are snapped back onto
the exact values the explorer executed (the stored float32 world points are ~1e-8 m off them): in
the first trials (the explorer executes the seed demos themselves, :func:`vmao_data.trial.demo_pool`)
an arm's pair onto the trial's seed demo pair of its part when both fingers lie within
``SNAP_TOLERANCE`` of it; else finger 1 onto the nearest canonical cloud point within
``SNAP_TOLERANCE`` (a perturbation moves finger 1 to a canonical point), and finger 2 onto
finger 1 plus their offset rounded to 1 um (it follows finger 1 so,
:func:`vmao_data.trial.follower_offset`; the stored points give that offset back exactly). That makes
the replay bit-exact; a point that matches neither is used as converted, and a note says so.

Evaluation run (``--evaluation DIR --run I [--cell CELL]``): the run file the evaluator
(:mod:`vmao_data.evaluate`) writes, ``DIR/episodes/CELL/run_{I:04d}.json`` with CELL =
``ROBOT__METHOD__ORDER__ASSET__MODE`` (``--cell`` only when several cells hold run I; also accepted:
``DIR/episodes/run_{I:04d}.json``, and DIR being a cell folder itself)::

    {
      "asset": "pliers_b", "robot": "sawyer", "arms": 2, "order": "sequential",
      "seed": 123,                       # the scene seed (SceneConfig.seed); also the episode seed
      "contacts": [                      # the executed tuple, one entry per arm, IN ARM ORDER,
        {"part": "link_0",               #   part name (or index into asset.json's parts)
         "finger1": [x, y, z],           #   part frame, metres (as execute's contacts file)
         "finger2": [x, y, z],
         "scan": 0,                      #   optional: the scan it was drawn on (default: its group's)
         "anticipated": {"finger1": [x, y, z], "finger2": [x, y, z]}}, ...],  # optional, see below
      "outcome": {"success": false, "cause": "no_path", "detail": "..."},
      "probability": "run_0003.npz",     # optional: relative to the run file's folder, or to DIR
      "perception": "estimated",         # optional (default oracle): the controller's perception, replayed
      "depth_noise_m": 0.0,              # optional (default 0): the scans' depth noise
      "track_period_s": 0.0,             # optional (default 0): the estimating perception's rescan period
      # optional (other keys, e.g. "run", "attempts", are ignored):
      "episode": {"seed": 7, ...},       # EpisodeConfig overrides (default: order and seed above)
      "scan": {"width": 320, "height": 240, "n_points": 2048},  # how the scan was made
      "assets_dir": "out/assets"         # used when --assets is not given
    }

The probability npz holds the scans the model saw, one per grasp group reached, ``xyz [G, N, 3]``
(world, metres), ``rgb [G, N, 3]`` (uint8) and ``probability [G, N, 2]`` (per point, finger 1 and
finger 2, in [0, 1]); optionally ``part [G, N]`` and ``affordance [G, N]``. One scan may also be
stored without the G axis (``xyz [N, 3]``, ...: G = 1). Without the npz the scene is scanned again
(before each group, in the replay) and those scans are logged. Scan settings (for the camera
images and the ``scan_reproduced`` check): the run file's ``scan``, else ``DIR/manifest.json``'s
config when its last cell is this run's, else the evaluator's defaults, with ``n_points`` from the
npz. The replay runs the *final* tuple of the run (the evaluator's earlier attempts, refused at
planning, are not replayed); every ``run_episode`` starts from the scene's initial state, so that
is the run's episode. A later group's tuple drawn on its own scan comes with the one the evaluator
anticipated on the first scan (``anticipated``), which the earlier groups planned around: the
replay starts from that one and swaps the drawn one in before the group plans, as the run did. A
run file without it executes the drawn tuple from the start, and such a replay can differ (the
check of the cause says so).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from vmao_data.view.config import DEFAULT_ASSETS, ViewConfig, ViewError

SNAP_TOLERANCE = 1e-5  # m: a stored contact this close to a seed demo / canonical cloud point is that point


@dataclasses.dataclass
class StoredScan:
    """One stored scan of an episode: scan g was taken before grasp group g planned."""

    xyz: np.ndarray  # [N, 3] f4, world
    rgb: np.ndarray  # [N, 3] u1
    part: np.ndarray | None = None  # [N] i2, -1 background
    affordance: np.ndarray | None = None  # [N] bool
    probability: np.ndarray | None = None  # [N, 2] a stored map (evaluation)
    part_poses: np.ndarray | None = None  # [P, 4, 4] the parts' poses when it was taken (dataset)


@dataclasses.dataclass
class Episode:
    """One episode, whatever its source: what it takes to rebuild, replay and draw it."""

    source: str
    info: dict
    asset: str
    robot: str
    arms: int
    order: str
    scene_seed: int
    episode_overrides: dict
    scan_settings: dict  # ScanConfig fields
    assets_dir: Path
    stored: dict
    contacts_part: list | None = None  # [(part, f1, f2)] part frame, arm order (evaluation)
    # [(f1, f2) or None] per arm: the tuple a later group's arm had until its own scan replaced it
    contacts_anticipated: list | None = None
    contacts_world: np.ndarray | None = None  # [A, 2, 3] world, at each arm's scan (dataset)
    contact_part: np.ndarray | None = None  # [A]
    contact_scan: np.ndarray | None = None  # [A] the scan each arm's contacts were chosen on (None: its group's)
    initial_poses: np.ndarray | None = None  # [P, 4, 4] stored
    goal_poses: np.ndarray | None = None
    final_poses: np.ndarray | None = None
    sim_seconds: float | None = None
    scans: list[StoredScan] = dataclasses.field(default_factory=list)  # [G] taken, group order; [] none stored
    snapshot_id: str | None = None
    asset_manifest: str | None = None  # sha256 of the asset manifest the episode was made with
    perception: str = "oracle"  # the controller's perception (evaluation runs: estimated | oracle)
    depth_noise: float = 0.0  # m, the scans' depth noise
    track_period: float = 0.0  # s between the estimating perception's rescans during an approach (0: at its start)
    notes: list = dataclasses.field(default_factory=list)

    # The first scan's arrays (None without a stored scan), for callers that draw one scan.
    @property
    def scan_xyz(self) -> np.ndarray | None:  # [N, 3]
        return self.scans[0].xyz if self.scans else None

    @property
    def scan_rgb(self) -> np.ndarray | None:  # [N, 3]
        return self.scans[0].rgb if self.scans else None

    @property
    def probability(self) -> np.ndarray | None:  # [N, 2]
        return self.scans[0].probability if self.scans else None


# ---------------------------------------------------------------- sources


def _pose(p7: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(np.asarray(p7[3:], float), scalar_first=True).as_matrix()
    T[:3, 3] = p7[:3]
    return T


def from_dataset(cfg: ViewConfig, ds=None) -> Episode:
    """Episode ``cfg.episode`` of ``cfg.dataset`` (or of the already open dataset ``ds``)."""
    from vmao_data.dataset import open_dataset
    from vmao_data.explore import trial_seed

    if cfg.episode is None:
        raise ViewError("--dataset needs --episode I (an episode id)")
    ds = open_dataset(cfg.dataset) if ds is None else ds
    rec = ds.read(int(cfg.episode))
    c = ds.config
    extra = c.extra or {}
    notes = []
    if int(rec.seed) != trial_seed(c.seed, int(rec.episode_id)):
        notes.append(f"stored seed {rec.seed} is not trial_seed({c.seed}, {rec.episode_id}); replaying the stored seed")
    episode = dict(extra.get("episode") or {"order": c.order})
    episode["seed"] = int(rec.seed)
    scans = [StoredScan(rec.scan_xyz[g], rec.scan_rgb[g], rec.scan_part[g],
                        part_poses=np.stack([_pose(p) for p in rec.scan_part_poses[g]]))
             for g in range(int(rec.scans_taken))]
    if not scans or int(np.max(rec.contact_scan)) >= len(scans):
        raise ViewError(f"episode {rec.episode_id}: contact_scan {rec.contact_scan.tolist()} points past the "
                        f"{len(scans)} scan(s) taken")
    info = {"dataset": ds.location, "ref": ds.ref, "snapshot_id": ds.snapshot_id,
            "episode_id": int(rec.episode_id), "seed": int(rec.seed), "asset": c.asset, "robot": c.robot,
            "arms": c.arms, "order": c.order}
    return Episode(
        source="dataset", info=info, asset=c.asset, robot=c.robot, arms=c.arms, order=c.order,
        scene_seed=int(rec.seed), episode_overrides=episode,
        scan_settings={"width": int(extra.get("scan_width", 320)), "height": int(extra.get("scan_height", 240)),
                       "n_points": int(c.scan_points)},
        assets_dir=Path(cfg.assets_dir or DEFAULT_ASSETS),
        stored={"success": bool(rec.success), "cause": rec.cause, "detail": None},
        contacts_world=np.asarray(rec.contact_points, np.float64), contact_part=np.asarray(rec.contact_part, int),
        contact_scan=np.asarray(rec.contact_scan, int),
        initial_poses=np.stack([_pose(p) for p in rec.initial_part_poses]),
        goal_poses=np.stack([_pose(p) for p in rec.goal_part_poses]),
        final_poses=np.stack([_pose(p) for p in rec.final_part_poses]), sim_seconds=float(rec.sim_seconds),
        scans=scans, snapshot_id=ds.snapshot_id,
        asset_manifest=extra.get("asset_manifest_sha256"), notes=notes)


def run_file(evaluation: Path, run: int, cell: str | None = None) -> Path:
    """The run file of run ``run``: ``DIR/episodes/CELL/run_XXXX.json`` (the evaluator's layout, CELL =
    ``ROBOT__METHOD__ORDER__ASSET__MODE``; found by itself when only one cell holds that run), or
    ``DIR/episodes/run_XXXX.json``, or ``DIR/run_XXXX.json`` (DIR is a cell folder)."""
    folder = Path(evaluation)
    if not folder.is_dir():
        raise ViewError(f"no evaluation folder {evaluation}")
    name = f"run_{int(run):04d}.json"
    if cell is not None:
        path = folder / "episodes" / cell / name
        if not path.is_file():
            cells = sorted(p.name for p in (folder / "episodes").glob("*") if p.is_dir())
            raise ViewError(f"no run {run} in cell {cell!r} of evaluation {evaluation} ({path} not found; "
                            f"cells: {', '.join(cells) or 'none'})")
        return path
    found = [p for p in (folder / name, folder / "episodes" / name) if p.is_file()]
    found += sorted((folder / "episodes").glob(f"*/{name}"))
    if len(found) == 1:
        return found[0]
    if len(found) > 1:
        cells = ", ".join(p.parent.name for p in found)
        raise ViewError(f"run {run} is in several cells of evaluation {evaluation} ({cells}); pick one with --cell")
    runs = sorted({p.stem[4:] for pattern in ("run_*.json", "episodes/run_*.json", "episodes/*/run_*.json")
                   for p in folder.glob(pattern)})
    known = f"runs {runs[0]}..{runs[-1]}" if runs else "no run files"
    raise ViewError(f"no run {run} in evaluation {evaluation} (no {name} under it or its episodes/ folder; {known})")


def _scan_defaults(run_path: Path, folder: Path, d: dict, n_points: int | None) -> dict:
    """How the evaluator scanned: the run file's ``scan``, else the evaluation manifest's config
    (when its last cell is this run's), else the evaluator's defaults; ``n_points`` from the npz."""
    from vmao_data.evaluate import EvaluateConfig

    e = {f.name: f.default for f in dataclasses.fields(EvaluateConfig)}
    scan = {"width": e.get("scan_width", 320), "height": e.get("scan_height", 240),
            "n_points": n_points or e.get("scan_points", 2048)}
    manifest = folder / "manifest.json"
    if manifest.is_file():
        try:
            m = json.loads(manifest.read_text())
            if m.get("last_cell") in (None, run_path.parent.name):
                c = m.get("config", {})
                scan.update({k: int(c[f"scan_{v}"]) for k, v in (("width", "width"), ("height", "height"),
                                                                  ("n_points", "points")) if f"scan_{v}" in c})
        except (ValueError, TypeError, AttributeError):
            pass
    if n_points:
        scan["n_points"] = n_points
    return {**scan, **(d.get("scan") or {})}


def from_evaluation(cfg: ViewConfig) -> Episode:
    """Run ``cfg.run`` of the evaluation folder ``cfg.evaluation`` (see the module docstring)."""
    if cfg.run is None:
        raise ViewError("--evaluation needs --run I (a run index)")
    path = run_file(cfg.evaluation, cfg.run, cfg.cell)
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ViewError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(d, dict):
        raise ViewError(f"{path}: expected a JSON object")
    for key in ("asset", "robot", "arms", "order", "seed", "contacts", "outcome"):
        if key not in d:
            raise ViewError(f"{path}: missing key {key!r}")
    out = d["outcome"]
    if not isinstance(out, dict) or "cause" not in out:
        raise ViewError(f"{path}: 'outcome' must be an object with 'success', 'cause' and 'detail'")
    if not isinstance(d["contacts"], list) or not d["contacts"]:
        raise ViewError(f"{path}: 'contacts' must be a list of {{part, finger1, finger2}}, one per arm")
    contacts, contact_scan, anticipated = [], [], []
    for i, e in enumerate(d["contacts"]):
        try:
            f1, f2 = (np.asarray(e[k], float) for k in ("finger1", "finger2"))
            part = e["part"]
        except (KeyError, TypeError, ValueError):
            raise ViewError(f"{path}: contacts[{i}] needs 'part' and 'finger1', 'finger2' as [x, y, z]") from None
        if f1.shape != (3,) or f2.shape != (3,) or not (np.isfinite(f1).all() and np.isfinite(f2).all()):
            raise ViewError(f"{path}: contacts[{i}]: finger points must be 3 finite numbers")
        g = e.get("scan", 0)
        if not isinstance(g, int) or isinstance(g, bool) or g < 0:
            raise ViewError(f"{path}: contacts[{i}]: 'scan' must be a scan index >= 0, got {g!r}")
        contacts.append((part, f1, f2))
        contact_scan.append(g if "scan" in e else None)
        a = e.get("anticipated")
        try:
            a = None if a is None else tuple(np.asarray(a[k], float).reshape(3) for k in ("finger1", "finger2"))
        except (KeyError, TypeError, ValueError):
            raise ViewError(f"{path}: contacts[{i}].anticipated needs 'finger1', 'finger2' as [x, y, z]") from None
        anticipated.append(a)
    try:
        seed, arms = int(d["seed"]), int(d["arms"])
    except (TypeError, ValueError):
        raise ViewError(f"{path}: 'seed' and 'arms' must be integers") from None
    if not isinstance(d.get("scan") or {}, dict) or not isinstance(d.get("episode") or {}, dict):
        raise ViewError(f"{path}: 'scan' and 'episode' must be JSON objects")
    episode = {"order": d["order"], "seed": seed, **(d.get("episode") or {})}
    perception, noise = d.get("perception", "oracle"), d.get("depth_noise_m", 0.0)
    if perception not in ("estimated", "oracle"):
        raise ViewError(f"{path}: 'perception' must be 'estimated' or 'oracle', got {perception!r}")
    if not isinstance(noise, (int, float)) or isinstance(noise, bool) or not noise >= 0:
        raise ViewError(f"{path}: 'depth_noise_m' must be a number >= 0, got {noise!r}")
    ev = Episode(
        perception=perception, depth_noise=float(noise), track_period=float(d.get("track_period_s") or 0.0),
        source="evaluation",
        info={"evaluation": str(cfg.evaluation), "run": int(cfg.run), "file": str(path), "seed": seed,
              "asset": d["asset"], "robot": d["robot"], "arms": arms, "order": d["order"]},
        asset=str(d["asset"]), robot=str(d["robot"]), arms=arms, order=str(d["order"]), scene_seed=seed,
        episode_overrides=episode, scan_settings={},
        assets_dir=Path(cfg.assets_dir or d.get("assets_dir") or DEFAULT_ASSETS),
        stored={"success": bool(out.get("success", out["cause"] == "success")), "cause": str(out["cause"]),
                "detail": out.get("detail")},
        contacts_part=contacts, contacts_anticipated=anticipated if any(a is not None for a in anticipated) else None,
        contact_scan=None if None in contact_scan else np.array(contact_scan, int))
    if d.get("probability"):
        ev.scans = _load_probability(path, Path(cfg.evaluation), d["probability"])
        ev.info["probability"] = str(d["probability"])
        if ev.contact_scan is not None and ev.contact_scan.max() >= len(ev.scans):
            raise ViewError(f"{path}: a contact's 'scan' is {ev.contact_scan.max()}; the probability file holds "
                            f"{len(ev.scans)} scan(s)")
    ev.scan_settings = _scan_defaults(path, Path(cfg.evaluation), d, len(ev.scan_xyz) if ev.scans else None)
    return ev


def _load_probability(run_path: Path, folder: Path, name: str) -> list[StoredScan]:
    """The G scans of the npz: ``probability [G, N, 2]``, ``xyz [G, N, 3]``, ``rgb [G, N, 3]``
    (float in [0, 1] or u1), optionally ``part [G, N]`` and ``affordance [G, N]``; or one scan
    without the G axis (G = 1)."""
    p = Path(name)
    if not p.is_absolute():
        p = next((q for q in (run_path.parent / p, folder / p) if q.is_file()), run_path.parent / p)
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise ViewError(f"{run_path}: cannot read probability file {p}: {e}") from None

    def get(*names):
        for n in names:
            if n in arrays:
                return arrays[n]
        raise ViewError(f"{p}: no array {names[0]!r} (has: {', '.join(sorted(arrays)) or 'none'})")

    prob = np.asarray(get("probability", "probabilities", "prob"), np.float32)
    xyz = np.asarray(get("xyz", "scan_xyz"), np.float32)
    rgb = get("rgb", "scan_rgb")
    rgb = np.asarray(np.clip(rgb * 255 if rgb.dtype.kind == "f" else rgb, 0, 255), np.uint8)
    part, aff = arrays.get("part"), arrays.get("affordance")
    if xyz.ndim == 2:  # one scan, no G axis
        xyz, prob, rgb = xyz[None], prob[None], rgb[None]
        part, aff = (None if a is None else np.asarray(a)[None] for a in (part, aff))
    g, n = xyz.shape[:2] if xyz.ndim == 3 else (0, 0)
    if xyz.shape != (g, n, 3) or prob.shape != (g, n, 2) or rgb.shape != (g, n, 3) or g < 1:
        raise ViewError(f"{p}: expected probability [G, N, 2], xyz [G, N, 3], rgb [G, N, 3] (or each without G); "
                        f"got {list(prob.shape)}, {list(xyz.shape)}, {list(rgb.shape)}")
    part = np.asarray(part, np.int16) if part is not None and np.shape(part) == (g, n) else [None] * g
    aff = np.asarray(aff, bool) if aff is not None and np.shape(aff) == (g, n) else [None] * g
    return [StoredScan(xyz[i], rgb[i], part[i], aff[i], prob[i]) for i in range(g)]


# ---------------------------------------------------------------- replay


def _snap(points: np.ndarray, part: int, cloud: dict) -> tuple[np.ndarray, bool]:
    sel = np.flatnonzero(cloud["part"] == part)
    d = np.linalg.norm(cloud["xyz"][sel].astype(np.float64) - points, axis=1)
    j = int(np.argmin(d))
    if d[j] <= SNAP_TOLERANCE:
        return cloud["xyz"][sel[j]].astype(np.float64), True
    return points, False


def replay_contacts(ep: Episode, scene, cloud: dict) -> tuple[list, int]:
    """Contact tuples (part frame) in arm order, and how many finger points were snapped back onto
    the exact values they were made from (a seed demo pair, else a canonical cloud point and the
    finger that followed it; a pair counts 2 or 0)."""
    from vmao_data.control import ContactTuple
    from vmao_data.trial import demo_pool, follower_offset

    names = list(scene.part_names)
    out, snapped = [], 0
    if ep.contacts_part is not None:
        if len(ep.contacts_part) != len(scene.arms):
            raise ViewError(f"{ep.info['file']}: {len(ep.contacts_part)} contact tuples for {len(scene.arms)} arms")
        for i, (part, f1, f2) in enumerate(ep.contacts_part):
            if isinstance(part, str) and part in names:
                k = names.index(part)
            elif isinstance(part, int) and 0 <= part < len(names):
                k = part
            else:
                raise ViewError(f"{ep.info['file']}: contacts[{i}]: unknown part {part!r} (parts: {', '.join(names)})")
            out.append(ContactTuple(k, f1, f2))
    else:
        # The explorer's first trials execute the seed demos, as it reads them (asset.json floats);
        # a later trial's perturbation may land within SNAP_TOLERANCE of a demo without being it.
        pool = demo_pool(scene.asset) if scene.asset.get("seed_demos") else []
        trial = ep.info.get("episode_id")
        demos = pool[trial] if isinstance(trial, int) and trial < len(pool) else None
        for arm, part in enumerate(ep.contact_part):
            part = int(part)
            T = ep.scans[int(ep.contact_scan[arm])].part_poses[part] if ep.scans else ep.initial_poses[part]
            local = [T[:3, :3].T @ (f - T[:3, 3]) for f in ep.contacts_world[arm]]
            demo = demos[part] if demos is not None and all(
                np.linalg.norm(q - x) <= SNAP_TOLERANCE for q, x in zip(demos[part], local)) else None
            if demo is not None:
                pts, snapped = [demo[0].astype(np.float64), demo[1].astype(np.float64)], snapped + 2
            else:
                f1, ok = _snap(local[0], part, cloud)
                if ok:  # finger 2 followed finger 1 (trial.perturb_contacts)
                    pts, snapped = [f1, f1 + follower_offset(local[1] - f1)], snapped + 2
                else:
                    pts = [f1, local[1]]
            out.append(ContactTuple(part, pts[0], pts[1]))
        n = 2 * len(out)
        if snapped < n:
            ep.notes.append(f"{n - snapped} of {n} contact points match no seed demo or canonical point: replayed "
                            "from the stored float32 world points (the replay may drift slightly)")
    if sorted(c.part for c in out) != list(range(len(names))):
        raise ViewError(f"episode contacts must grasp each part once, got parts {[c.part for c in out]}")
    return out, snapped


def episode_config(ep: Episode):
    """The episode's :class:`EpisodeConfig` (its stored overrides; no trajectory: the recorder samples)."""
    from vmao_data.control import ORDERS, EpisodeConfig

    order = ep.episode_overrides.get("order", ep.order)
    if order not in ORDERS:
        raise ViewError(f"unknown grasp order {order!r}; one of {', '.join(ORDERS)}")
    known = {f.name for f in dataclasses.fields(EpisodeConfig)}
    unknown = sorted(set(ep.episode_overrides) - known)
    if unknown:
        raise ViewError(f"episode config: unknown key {unknown[0]!r}")
    return EpisodeConfig(**{**ep.episode_overrides, "record_every": 0})
