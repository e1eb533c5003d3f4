"""One exploration trial (the body of Algorithm 1's loop) and the worker state that makes it cheap.

``TrialRunner().run(TrialConfig, i, pool) -> TrialOutput``: trial i places its scene, picks and
perturbs a pool tuple, scans, executes and records (an :class:`EpisodeRecord`); before each later
grasp group the episode stops to be scanned again (the scene that group meets, paper 3.2), and
each arm's contacts are located in its group's scan. Everything trial i
draws comes from ``(seed, i)`` alone (:func:`trial_seed`), so the record does not depend on which
worker ran it, or on what that worker ran before.

A runner keeps, per scene configuration (asset, robot, arms, profile, ...), a compiled
:class:`~vmao_data.scene.SceneTemplate` and an offscreen renderer open on its model, so a trial
costs its placement (milliseconds), its scan, planning and physics. ``TrialConfig.reuse_model =
False`` composes and compiles the whole MJCF and opens a renderer for every trial instead (the way
trials ran before templates; the same bytes, kept as the reference the tests and the benchmark
compare against).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from vmao_data.control import ContactTuple, EpisodeConfig, Outcome, assign_arms, grasp_groups, run_episode
from vmao_data.control.linalg import quat
from vmao_data.dataset import EpisodeRecord
from vmao_data.errors import VmaoError

PartTuple = list[tuple[np.ndarray, np.ndarray]]  # per part, in part order: (finger 1, finger 2), part frame
SAME_FACE_COS = np.cos(np.radians(45.0))
PHASES = ("compile", "build", "scan", "plan", "simulate", "other")  # TrialOutput.phases keys


@dataclasses.dataclass(frozen=True)
class TrialConfig:
    """What a trial needs of the exploration config (``ExploreConfig.trial()``)."""

    asset: str
    assets_dir: Path
    robot: str
    arms: int
    order: str
    radius: float
    seed: int
    scan_points: int
    scan_width: int
    scan_height: int
    reuse_model: bool = True


@dataclasses.dataclass
class TrialOutput:
    """A trial's record, and where its wall time went (seconds, keys ``PHASES``): ``compile`` the
    scene template and renderer (a worker's first trial of a scene configuration only), ``build``
    the scene of this seed, ``scan``, ``plan`` (grasp planning), ``simulate`` (the rest of the
    episode: stepping and control), ``other`` (tuple choice, contact indices, the record)."""

    record: EpisodeRecord
    phases: dict[str, float]


def trial_seed(seed: int, i: int) -> int:
    """The scene/episode seed of trial i: a function of (seed, i) alone."""
    return int(np.random.SeedSequence([seed, i]).generate_state(1, dtype=np.uint32)[0])


def perturb_contacts(rng: np.random.Generator, tuple_: PartTuple, cloud: dict, radius: float) -> PartTuple:
    """Algorithm 1's inner loop, per part: finger 1 moves to a random point of its part's canonical
    cloud within ``radius`` inside the affordance region, on its face (:func:`pinch_face`; the
    nearest such point if none is that close); finger 2 follows it, keeping the pair's offset
    (:func:`follower_offset`). Always finger 1: a replay then knows which stored point is the
    canonical one (:func:`vmao_data.view.sources.replay_contacts`). ``cloud``: ``points.npz`` arrays
    (part-frame xyz, normal, part, affordance). So a perturbed pinch is a seed demo's, moved.

    Two refinements of the paper's wording, both about keeping a pinch a pinch:

    - the neighbourhood is taken on the face the finger touches: on a 12 mm plier handle a 1 cm
      ball also reaches the top face, where a finger pair stops being a grasp;
    - the fingers do not move independently: on a 10 mm laptop lid two fingers moved up to 1 cm
      each along the faces close along a line tilted by up to 63 degrees, and the gripper, which
      closes straight, misses (laptop_c, 1 cm: 2 successes in 200 trials, both seed demos). Nor
      can the other finger take the canonical point across: a laptop's affordance region holds a
      point per ~13 mm of face.
    """
    out = []
    for part, (f1, f2) in enumerate(tuple_):
        idx = np.flatnonzero((cloud["part"] == part) & cloud["affordance"])
        pts = cloud["xyz"][idx].astype(np.float64)
        nrm = cloud["normal"][idx].astype(np.float64)
        d = np.linalg.norm(pts - f1, axis=1)
        face = pinch_face(nrm, f1 - f2)
        if not face.any():  # no point faces the way this finger presses: its nearest points then
            face[:] = True
        near = np.flatnonzero((d < radius) & face)
        j = int(rng.choice(near)) if len(near) else int(np.argmin(np.where(face, d, np.inf)))
        out.append((pts[j], pts[j] + follower_offset(f2 - f1)))
    return out


def follower_offset(offset: np.ndarray) -> np.ndarray:
    """The offset [3] (part frame, m) at which finger 2 follows finger 1: the pair's, rounded to
    1 um, so that a replay recovers it exactly from the float32 points a dataset stores
    (:func:`vmao_data.view.sources.replay_contacts`)."""
    return np.round(offset, 6)


def pinch_face(nrm: np.ndarray, outward: np.ndarray) -> np.ndarray:
    """[M] bool: the points (outward normals ``nrm`` [M, 3]) of the face a finger of a pinch
    touches, ``outward`` [3] pointing from the other finger to it: normals within 45 degrees of it.
    Taken from the pair, not from the nearest cloud point: a seed demo sits at a plate's edge,
    where the nearest point may lie on the rim, not on the face the finger presses."""
    u = outward / max(float(np.sqrt((outward * outward).sum())), 1e-12)
    return (nrm * u).sum(1) > SAME_FACE_COS  # not a BLAS gemv


def demo_pool(asset: dict) -> list[PartTuple]:
    """Algorithm 1's initial set D: seed demos combined part by part (demo k of every part)."""
    names = [p["name"] for p in asset["parts"]]
    per_part = [[(np.array(d["finger1"]), np.array(d["finger2"])) for d in asset["seed_demos"] if d["part"] == n]
                for n in names]
    if any(not demos for demos in per_part):
        raise VmaoError(f"asset {asset['name']!r} lacks seed demos on some part; cannot explore")
    return [[demos[k % len(demos)] for demos in per_part] for k in range(max(len(d) for d in per_part))]


class TrialRunner:
    """A worker's state across trials and rounds: per scene configuration a compiled scene template
    and a renderer open on its model, per asset its canonical cloud. ``close()`` frees the renderers.

    BLAS runs single-threaded in a trial: OpenBLAS takes other code paths with other thread counts
    (Ray workers get OMP_NUM_THREADS=1), and the controller's small solves must give the same bits
    in every worker, or the physics — and the dataset — would depend on the backend."""

    def __init__(self):
        self._templates: dict = {}  # SceneConfig (seed 0) -> (SceneTemplate, RGBDRenderer)
        self._clouds: dict[str, dict] = {}  # asset dir -> points.npz arrays

    def run(self, cfg: TrialConfig, i: int, pool: list[PartTuple]) -> TrialOutput:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1):
            return self._run(cfg, i, pool)

    def _run(self, cfg: TrialConfig, i: int, pool: list[PartTuple]) -> TrialOutput:
        from vmao_data.scan import ScanConfig, scan_scene
        from vmao_data.scene import SceneConfig, build_scene

        t0 = time.perf_counter()
        s = trial_seed(cfg.seed, i)
        rng = np.random.default_rng([cfg.seed, i])
        scene_cfg = SceneConfig(asset=cfg.asset, assets_dir=cfg.assets_dir, robot=cfg.robot, n_arms=cfg.arms, seed=s)
        compile_s = 0.0
        if cfg.reuse_model:
            template, renderer, compile_s = self._template(scene_cfg, cfg.scan_width, cfg.scan_height)
            scene = template.place(s)
        else:
            scene, renderer = build_scene(scene_cfg), None  # scan_scene opens (and closes) its own renderer
        t1 = time.perf_counter()
        cloud = self._cloud(scene.asset)
        n_demos = len(demo_pool(scene.asset))
        if i < n_demos:  # the first trials execute the seed demos themselves (D is verified, not assumed)
            tuple_ = pool[i]
        else:
            tuple_ = perturb_contacts(rng, pool[int(rng.integers(len(pool)))], cloud, cfg.radius)
        contacts = assign_arms(scene, [ContactTuple(p, f1, f2) for p, (f1, f2) in enumerate(tuple_)])
        t2 = time.perf_counter()
        scan_cfg = ScanConfig(width=cfg.scan_width, height=cfg.scan_height, n_points=cfg.scan_points)
        scans = [scan_scene(scene, scan_cfg, renderer=renderer)]
        t3 = time.perf_counter()
        later_scan_s = 0.0

        def scan_before_group(sim, g, group):
            """Scan the scene the group meets (the earlier groups' parts lifted); contacts stay."""
            nonlocal later_scan_s
            t = time.perf_counter()
            scans.append(scan_scene(scene, scan_cfg, data=sim.d, renderer=renderer))
            later_scan_s += time.perf_counter() - t

        outcome = run_episode(scene, contacts, EpisodeConfig(order=cfg.order, seed=s), before_group=scan_before_group)
        t4 = time.perf_counter()
        record = _record(i, s, scans, contacts, scene, cfg.order, outcome, time.perf_counter() - t0)
        t5 = time.perf_counter()
        phases = {"compile": compile_s, "build": t1 - t0 - compile_s, "scan": t3 - t2 + later_scan_s,
                  "plan": outcome.plan_seconds, "simulate": t4 - t3 - outcome.plan_seconds - later_scan_s,
                  "other": (t2 - t1) + (t5 - t4)}
        return TrialOutput(record, phases)

    def _template(self, scene_cfg, width: int, height: int):
        """(template, renderer, seconds spent compiling them now) for ``scene_cfg`` at this image size."""
        from vmao_data.rendering import RGBDRenderer
        from vmao_data.scene import SceneTemplate

        key = (dataclasses.replace(scene_cfg, seed=0), width, height)
        if key in self._templates:
            return (*self._templates[key], 0.0)
        t = time.perf_counter()
        template = SceneTemplate(key[0])
        self._templates[key] = (template, RGBDRenderer(template.model, width, height))
        return (*self._templates[key], time.perf_counter() - t)

    def _cloud(self, asset: dict) -> dict:
        if asset["dir"] not in self._clouds:
            self._clouds[asset["dir"]] = dict(np.load(Path(asset["dir"]) / asset["points"]))
        return self._clouds[asset["dir"]]

    @property
    def templates(self) -> int:
        """How many scene templates this runner compiled."""
        return len(self._templates)

    def close(self) -> None:
        for _, renderer in self._templates.values():
            renderer.close()
        self._templates.clear()


def _pose7(T: np.ndarray) -> np.ndarray:
    return np.concatenate([T[:3, 3], quat(T[:3, :3])])


def _record(i, s, scans, contacts, scene, order: str, outcome: Outcome, wall: float) -> EpisodeRecord:
    """The trial's record: scan g is the one group g saw (fewer when the episode ended early: the
    missing ones are zeros, and their arms' contacts are located in the last scan taken)."""
    from vmao_data.orders import group_of_part

    n_groups = len(grasp_groups(order, len(scene.part_names)))
    group = group_of_part(order, len(scene.part_names))
    scan_of_arm = np.array([min(group[c.part], len(scans) - 1) for c in contacts], np.int16)
    world = np.array([c.world(scans[g].part_poses[c.part]) for c, g in zip(contacts, scan_of_arm)])  # [A, 2, 3]
    index = np.array([[int(np.argmin(np.linalg.norm(scans[g].xyz - p, axis=1))) for p in arm]
                      for arm, g in zip(world, scan_of_arm)])

    def stacked(get, dtype):
        a = [np.asarray(get(sc), dtype) for sc in scans]
        return np.stack(a + [np.zeros_like(a[0])] * (n_groups - len(a)))

    return EpisodeRecord(
        episode_id=i, seed=s, scan_xyz=stacked(lambda sc: sc.xyz, np.float32),
        scan_rgb=stacked(lambda sc: sc.rgb, np.uint8), scan_part=stacked(lambda sc: sc.part, np.int16),
        contact_points=world.astype(np.float32), contact_index=index.astype(np.int32),
        contact_part=np.array([c.part for c in contacts], np.int16), contact_scan=scan_of_arm,
        scan_part_poses=stacked(lambda sc: [_pose7(T) for T in sc.part_poses], np.float64), scans_taken=len(scans),
        success=outcome.success, cause=outcome.cause,
        initial_part_poses=np.stack([_pose7(T) for T in scene.initial.part_poses]),
        goal_part_poses=np.stack([_pose7(T) for T in scene.goal.part_poses]),
        final_part_poses=np.stack([_pose7(T) for T in outcome.final_part_poses]),
        initial_joints=scene.initial.joints.astype(np.float64), goal_joints=scene.goal.joints.astype(np.float64),
        final_joints=outcome.final_joints.astype(np.float64), part_errors=outcome.part_errors.astype(np.float64),
        sim_steps=outcome.sim_steps, sim_seconds=outcome.sim_seconds, plan_seconds=outcome.plan_seconds,
        wall_seconds=wall)
