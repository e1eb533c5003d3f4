"""Evaluation stage: closed-loop success rates in the layout of the paper's Table 1.

``evaluate(EvaluateConfig) -> EvaluateResult``. For each seeded run r: build the scene (seed from
``(seed, r)``), scan it, estimate the part poses from the scan, sample contact tuples for each part
from the model (inside that part's affordance region of the scan, two points the gripper can close
on: the width range of the asset's seed demos), convert them into the part frames with the
*estimated* poses, turn each pair to close along its faces' normals (the part model's; a pair of
scan points on the two sides of a handle is rarely straight across it), and execute.

Perception (``EvaluateConfig.perception``, ``--perception``), what the run knows of the object:

- ``estimated`` (default): part poses from ICP (``pose_estimation.ICPEstimator``) on each scan's
  camera points, the object-mesh points merged into the scan at those estimated poses; the object's
  qpos (root pose, joint values from the relative part poses, ``control.perception``) and its part
  poses by forward kinematics from it. The controller uses them (:class:`ScanPerception`): a fresh
  scan and estimate before each group plans, before each move, before each corrective move, and
  as an approach to a part that does not rest on the table starts (and every ``track_period`` s
  during it, when set: off by default — on pliers_b, Sawyer, sequential, seeds 0-7, rescans at
  4 Hz during the approach added 6 scans per episode, +55 % CPU, and changed no outcome).
  The sampling mask is the affordance of the posed part models (``scan.model_labels``: each point
  takes the part and affordance of the nearest canonical point within 5 mm), not the renderer's
  segmentation. A scan whose parts cannot be registered ends the run as ``perception_failed``.
  What the estimate still takes from the renderer: ICP's input points are split by part with the
  rendered segmentation (standing in for a segmentation network), and the scan's crop box is
  placed around the true object (10 cm margin).
- ``oracle``: the simulator's truth everywhere (poses recorded in the scan, mesh points at the
  true poses, the renderer's segmentation for the mask, the controller reading the simulation).

``depth_noise`` (``--depth-noise``, metres): Gaussian noise on every rendered depth (``ScanConfig``),
seeded by the scene; 0 keeps the scans bit for bit as without it.

Each grasp group draws from the scene it meets (paper 3.2): before a later group plans, the scene
is scanned again (the earlier groups' parts lifted), poses are estimated on that scan, and the
group's tuples are drawn on it. Sampling gives many options and motion planning picks among
them (paper, section 1): the first scan gives ``SCREEN_DRAWS x attempts`` draws per part; their
combinations are tried in the way a person picks seed demos (``control.demo_contacts``): by the
room they leave between the hands (``control.HandRoom``), those the grasp planner can realise
(first group grasped, the later arms left room once it has lifted; planning only, nothing moves)
first. A run whose first grasp still cannot be planned (IK failed or no path, before any arm
moved) executes the next combination, up to ``attempts``; a later group executes, of its
``SCREEN_DRAWS x attempts`` draws on its own scan ranked by the room they leave the held hands,
the first the planner can plan there (``control.plannable``, planning only), and a planning
failure there, after the first group has grasped and moved, ends the run as a failure. A pair's fingers
are given the order of its part's seed demos (a parallel gripper's fingers are alike; the order
sets the wrist's turn). Every number in the table comes from executed episodes.

Outputs under ``out/`` (cells accumulate, so several evaluations fill one table). ``MODE`` is the
perception mode, with the depth noise when there is some: ``estimated``, ``oracle``,
``estimated-depth2mm`` (:func:`perception_mode`):
- ``cells/ROBOT__METHOD__ORDER__ASSET__MODE.parquet``  one row per run (seed, success, cause,
  attempts, perception, depth_noise_m, pose estimate errors, ...)
- ``episodes/ROBOT__METHOD__ORDER__ASSET__MODE/run_XXXX.json``  per run: asset, robot, arms, order,
  seed, perception, contacts (part frame, and the scan each was drawn on), scans taken, every pose
  estimate the controller made with its error against the truth, outcome; ``run_XXXX.npz``: the S
  scans the contacts were drawn on in the executed attempt (``xyz [S, N, 3]``, ``rgb``, ``part`` and
  ``affordance``: the renderer's; ``sampled_part``, ``sampled_affordance``: the labels the sampling
  mask used) and the model's probabilities on each (``probability [S, N, 2]``)
- ``table.md``, ``table.csv``  success rate with its 95 % Wilson interval per (robot, method, order,
  perception mode) x object: cells of different perception modes are separate rows, never merged;
  from every *current* cell: a cell whose checkpoint file is gone or no longer holds the bytes it
  was evaluated with (sha256 recorded per row), that evaluated an asset other than the one its
  checkpoint was trained on, or that records no perception mode (an older vmao), is left out and
  listed under the table as stale
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from vmao_data.errors import VmaoError
from vmao_data.manifest import code_version, save_npz

METHODS = {"cvae": "V-MAO", "top1": "Top-1 Point"}
PERCEPTIONS = ("estimated", "oracle")
PERCEPTION_NOTE = ("estimated: part poses and joint values from ICP on fresh scans, the sampling mask from the posed "
                   "part models; oracle: the simulator's poses and the renderer's segmentation; "
                   "-depthXmm: Gaussian depth noise of X mm on the scans")  # what a table's perception modes mean
MASK_WITHIN = 0.005  # m: a scan point farther from every posed part model is not on the object
# Draws per part the planner screens, per executable attempt. laptop_c parallel, 50 runs estimated,
# one checkpoint: with 1 (5 draws a part) 5 runs ended `no_path` after 5 attempts, 39 succeeded;
# with 3, 44 (no `no_path`); sequential (with the later group's screen) 43 -> 46.
SCREEN_DRAWS = 3
# Latent codes drawn per kept draw of the CVAE: the draws are the codes with the most probability on
# the part (vmao_model.sampling.sample_contact_tuples, code_pool).
CODE_POOL = 4


def perception_mode(perception: str, depth_noise: float) -> str:
    """The mode's name in cell names and the table: ``estimated``, ``oracle``, ``estimated-depth2mm``."""
    return perception + (f"-depth{depth_noise * 1000:g}mm" if depth_noise > 0 else "")


@dataclasses.dataclass(frozen=True)
class EvaluateConfig:
    checkpoint: Path
    asset: str
    out: Path
    assets_dir: Path = Path("out/assets")
    robot: str = "sawyer"
    arms: int = 2
    order: str = "sequential"
    runs: int = 50
    seed: int = 1000  # disjoint from exploration seeds by default
    attempts: int = 5  # executions per run while the first grasp cannot be planned (SCREEN_DRAWS x as many draws)
    perception: str = "estimated"  # estimated | oracle (see the module docstring)
    depth_noise: float = 0.0  # m, Gaussian noise on each rendered depth of the scans (0: none)
    track_period: float = 0.0  # s between rescans while approaching a hanging part (0: at its start only)
    workers: int = 1
    scan_points: int = 2048
    scan_width: int = 320
    scan_height: int = 240


@dataclasses.dataclass
class EvaluateResult:
    cell: str
    runs: int
    successes: int
    rate: float
    interval: tuple[float, float]
    causes: dict[str, int]
    table_md: Path
    table_csv: Path
    cell_parquet: Path
    stale_cells: tuple[str, ...] = ()  # cells in ``out`` left out of the table (see write_table)


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


MOTION_PHASES = ("transit", "approach", "close", "lift", "raise", "lower", "move", "correction", "hold")


def moved_before_failure(outcome) -> bool:
    """Whether any arm moved (an episode phase began) before the episode ended: then a planning
    failure of a later group is a failure of this run, not a reason to sample again."""
    return any(phase in MOTION_PHASES for _, phase, _ in outcome.events)


def _run(cfg: EvaluateConfig, r: int, cell_dir: Path) -> dict:
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        return _run_one(cfg, r, cell_dir)


# Parts whose affordance rule closes "horizontal_across" (pliers, sticks) lie flat on the table and
# are pinched across: a sampled pair may tilt its closing axis by at most 30 degrees out of the
# horizontal until the object is lifted (the appendix: after lifting, vertical grasps are feasible).
HORIZONTAL_RISE = 0.5  # sin 30 deg


def on_table_rise(asset: dict) -> float | None:
    """The largest sine of a sampled closing axis above the horizontal while the object rests on
    the table (None: no limit; laptops are pinched top and bottom at the overhanging base)."""
    from vmao_data.affordance import rule_for

    return HORIZONTAL_RISE if rule_for(asset.get("category", "")).closing == "horizontal_across" else None


@dataclasses.dataclass
class Observation:
    """One scan and what the run estimated on it."""

    scan: object  # scan.Scan
    time: float  # s, the simulated time it was taken at
    reason: str
    poses: np.ndarray  # [P, 4, 4] the part poses the run believes (estimated: forward kinematics of qpos)
    qpos: np.ndarray  # [7 + J] the object's qpos the run believes
    part: np.ndarray  # [N] i2 the part labels the sampling mask uses
    affordance: np.ndarray  # [N] bool the affordance labels the sampling mask uses

    def errors(self, part_names, cloud) -> dict:
        """Per part the translation (m, of the body origin), rotation (deg) and ADD (m, mean distance
        of the canonical ``cloud``'s points) error, per joint |error| (rad or m), against the truth
        recorded in the scan."""
        from vmao_data.pose_estimation import pose_errors

        truth = {n: self.scan.part_poses[i] for i, n in enumerate(part_names)}
        e = pose_errors({n: self.poses[i] for i, n in enumerate(part_names)}, truth, cloud, tuple(part_names))
        joints = np.abs(self.qpos[7:] - np.asarray(self.scan.joints, float))
        return {"time": self.time, "reason": self.reason,
                "translation_m": [e[n]["translation_m"] for n in part_names],
                "rotation_deg": [e[n]["rotation_deg"] for n in part_names],
                "add_m": [e[n]["add_m"] for n in part_names],
                "joint_error": [float(v) for v in joints]}


class PerceptionFailed(VmaoError):
    """A scan on which the run's perception found no estimate (or no affordance region)."""


class _GroupSampler:
    """Contact tuples for one run, each grasp group's drawn from the scan it meets (paper 3.2:
    P(g1 | p(0)) P(g2 | p(1)) ...): the first group's from the scan of the initial scene
    (``SCREEN_DRAWS x attempts`` draws per part, up to ``attempts`` executed in turn while nothing has
    moved), a later group's from a fresh scan taken by :func:`run_episode`'s ``before_group`` hook
    once the earlier groups have lifted their parts (as many draws, the first the planner can plan
    executed; a failure after physical execution is the run's result). Poses come from the run's
    perception on the same scan; the tuples are stored in the part frames of those poses. Every scan
    the run takes (also the controller's, :class:`ScanPerception`) is an :class:`Observation`."""

    def __init__(self, cfg: EvaluateConfig, scene, model, seed: int):
        from vmao_data.affordance import grasp_width_of
        from vmao_data.control.perception import ObjectGeometry
        from vmao_data.pose_estimation import ICPEstimator, OracleEstimator
        from vmao_data.rendering import RGBDRenderer
        from vmao_data.scan import CanonicalCloud, ScanConfig

        self.cfg, self.scene, self.model, self.seed = cfg, scene, model, seed
        self.estimated = cfg.perception == "estimated"
        self.scan_cfg = ScanConfig(width=cfg.scan_width, height=cfg.scan_height, n_points=cfg.scan_points,
                                   depth_noise=cfg.depth_noise)
        self.estimator = ICPEstimator() if self.estimated else OracleEstimator()
        self.geometry = ObjectGeometry(scene)
        self.cloud = CanonicalCloud.load(scene.asset)  # the mask's posed models; the estimates' ADD
        self.width = [grasp_width_of(scene.asset, name) for name in scene.part_names]  # per part
        self._part_trees: dict[int, tuple] = {}  # part -> (cKDTree of its canonical points, their normals)
        self.demo_closing = demo_closing_axes(scene)
        self.room = None  # control.HandRoom, made on first use (a fresh MjData at the initial state)
        self.max_rise = on_table_rise(scene.asset)
        self.renderer = RGBDRenderer(scene.model, cfg.scan_width, cfg.scan_height)
        self.scans, self.observed, self.maps = [], [], []  # per scan drawn on in the current attempt
        self.drawn: dict[int, tuple] = {}  # arm -> (ContactTuple, scan index) drawn by the hook
        self.screens: list[dict] = []  # per later group reached: which of its draws could be planned
        self.observations: list[Observation] = []  # every scan of the run, all attempts
        self._last: tuple | None = None  # (data, time, Observation) of the latest scan

    @property
    def estimates(self) -> list[np.ndarray]:
        """[P, 4, 4] believed part poses per scan drawn on."""
        return [o.poses for o in self.observed]

    def restart(self) -> None:
        """A new attempt: keep the first scan only, forget the later groups' draws."""
        self.scans, self.observed, self.maps = self.scans[:1], self.observed[:1], self.maps[:1]
        self.drawn, self.screens = {}, []

    def executed(self, contacts) -> list[tuple]:
        """(ContactTuple, scan index) per arm as executed: a later group's tuple drawn on its own
        scan where the episode got that far, else the one anticipated on the first scan."""
        return [self.drawn.get(k, (c, 0)) for k, c in enumerate(contacts)]

    def close(self) -> None:
        self.renderer.close()

    def observe(self, data=None, reason: str = "draw") -> Observation:
        """Scan ``data`` (the initial state by default) and estimate the object on it; a second call
        for the same data at the same simulated time returns the same observation. Raises
        :class:`PerceptionFailed` when the estimate cannot be made."""
        from vmao_data.pose_estimation import PoseEstimationError
        from vmao_data.scan import ScanError, model_labels, scan_scene

        data = self.scene.data if data is None else data
        if self._last is not None and self._last[0] is data and self._last[1] == float(data.time):
            return self._last[2]
        believed = {}

        # the run's previous estimate initialises ICP beside its PCA starts (pose_estimation: the
        # grippers' occlusion flips the PCA fits of a grasped plier)
        prior = (None if not self.observations else
                 dict(zip(self.scene.part_names, self.observations[-1].poses)))

        def estimate(camera_scan) -> np.ndarray:
            est = np.stack([T for T in map(self.estimator.estimate(camera_scan, self.scene.asset, prior).get,
                                            self.scene.part_names)])
            q = self.geometry.qpos(est)
            # estimated: the poses of the kinematic model at the estimated qpos (what the controller
            # sees); the oracle: the recorded truth itself
            believed["qpos"], believed["poses"] = q, self.geometry.part_poses(q) if self.estimated else est
            return believed["poses"]

        try:
            if self.estimated:
                scan = scan_scene(self.scene, self.scan_cfg, data=data, renderer=self.renderer, mesh_poses=estimate)
                part, affordance = model_labels(scan.xyz, believed["poses"], self.cloud, MASK_WITHIN)
            else:
                scan = scan_scene(self.scene, self.scan_cfg, data=data, renderer=self.renderer)
                estimate(scan)  # the oracle: the truth recorded in the scan
                part, affordance = scan.part, scan.affordance
        except (PoseEstimationError, ScanError) as e:
            raise PerceptionFailed(f"scan at t = {float(data.time):.3f} s ({reason}): {e}") from None
        obs = Observation(scan, float(data.time), reason, believed["poses"], believed["qpos"], part, affordance)
        self.observations.append(obs)
        self._last = (data, float(data.time), obs)
        return obs

    def scan(self, data=None, reason: str = "draw"):
        """Observe ``data`` and keep it as a scan to draw on (with the model's map)."""
        obs = self.observe(data, reason)
        self.scans.append(obs.scan)
        self.observed.append(obs)
        self.maps.append(self._probability_map(obs.scan))
        return obs.scan

    def draws(self, scan, parts: list[int], k: int, stream: int, on_table: bool
              ) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per part: ``k`` tuples inside its affordance region of ``scan`` (the labels of the latest
        observation drawn on: the renderer's with the oracle, the posed models' when estimated),
        each a pair of points the gripper can close on (the width range of the part's own seed
        demos; while the parts lie on the table, the closing axis of :func:`on_table_rise`):
        (indices [k, 2], points [k, 2, 3],
        the antipodal rule's normals at them [k, 2, 3], world)."""
        import torch

        from vmao_model.data import rgb_to_float
        from vmao_data.scan import model_normals
        from vmao_model.sampling import sample_contact_tuples

        obs = self.observed[-1]
        assert obs.scan is scan
        xyz, rgb = torch.as_tensor(scan.xyz, dtype=torch.float32), rgb_to_float(scan.rgb)
        gen = torch.Generator().manual_seed(int(np.random.SeedSequence([self.seed, stream]).generate_state(1)[0]))
        # the antipodal rule's normals: the registered part models' (exact on their faces)
        normals = torch.as_tensor(model_normals(scan.xyz, obs.poses, self.cloud))
        out = {}
        for i in parts:
            mask = torch.as_tensor(obs.affordance & (obs.part == i))
            if not bool(mask.any()):
                msg = (f"seed {self.seed}: part {self.scene.part_names[i]!r} has no affordance points "
                       f"in scan {len(self.scans) - 1}")
                raise PerceptionFailed(msg) if self.estimated else VmaoError(msg)
            idx, pts = sample_contact_tuples(self.model, xyz, rgb, mask, k, generator=gen, width=self.width[i],
                                             code_pool=CODE_POOL,
                                             max_rise=self.max_rise if on_table else None, normals=normals)
            out[i] = (idx.numpy(), pts.numpy(), normals.numpy()[idx.numpy()])
        return out

    def contact(self, part: int, draw: tuple[np.ndarray, np.ndarray], a: int):
        """Draw ``a`` as a :class:`ContactTuple` in the part frame of the latest scan's estimate,
        turned to close along its faces' normals (:meth:`antipodal`); its indices are the drawn scan
        points'."""
        from vmao_data.control import ContactTuple

        T = self.observed[-1].poses[part]
        idx, pts, normals = draw
        f1, f2 = (T[:3, :3].T @ (pts[a, k].astype(np.float64) - T[:3, 3]) for k in (0, 1))
        f1, f2 = self.antipodal(part, f1, f2, *(T[:3, :3].T @ normals[a, k].astype(np.float64) for k in (0, 1)))
        i1, i2 = int(idx[a, 0]), int(idx[a, 1])
        axis = self.demo_closing.get(part)
        if axis is not None and float(((f2 - f1) * axis).sum()) < 0.0:  # the fingers of a parallel gripper
            f1, f2, i1, i2 = f2, f1, i2, i1  # are alike: close the way the part's demos close (the wrist's turn)
        return ContactTuple(part, f1, f2, i1, i2)

    def hand_room(self):
        """The run's :class:`control.HandRoom` (hand extents measured once per run)."""
        from vmao_data.control import HandRoom

        if self.room is None:
            self.room = HandRoom(self.scene)
        return self.room

    def by_room(self, candidates: list[list], held: list = ()) -> list[tuple[int, ...]]:
        """Every combination of ``candidates`` (per part, its ContactTuples in draw order; a
        combination: one index per part), best first, as seed demos are ranked
        (:func:`control.demo_contacts`): by the room it leaves the hands (:class:`control.HandRoom`),
        also against the ``held`` grasps (ContactTuples of arms already holding); then near the
        object's centre of mass (:func:`control.off_centre`, held grasps included) or not — within
        ``OFF_CENTRE_SLACK`` of the nearest combination; ties: the more probable draws (lower
        indices). All at the latest estimate.

        Why the centre of mass: the CVAE puts much of a laptop base's mass at its front corners;
        lifted there, the base tilts in the fingers and the lid's hand meets it askew (paper-small at
        3edc14f, laptop_c sequential: 15 of the 24 runs that pinched the base within 5 cm of a
        front corner succeeded, 23 of the other 26)."""
        import itertools

        from vmao_data.control import off_centre
        from vmao_data.control.episode import OFF_CENTRE_SLACK

        obs = self.observed[-1]
        room = self.hand_room()
        com = self.geometry.com(obs.qpos)
        held_world = [(c.part, c.world(obs.poses[c.part])) for c in held]
        combos = list(itertools.product(*[range(len(c)) for c in candidates]))
        grasps = {combo: held_world + [(candidates[p][i].part, candidates[p][i].world(obs.poses[candidates[p][i].part]))
                                       for p, i in enumerate(combo)] for combo in combos}
        off = {combo: off_centre(g, com) for combo, g in grasps.items()}
        nearest = min(off.values(), default=0.0)

        def key(combo):
            return (*room.key(*room.spread([g for _, g in grasps[combo]])),
                    off[combo] > nearest + OFF_CENTRE_SLACK, sum(combo))

        return sorted(combos, key=key)  # stable

    def antipodal(self, part: int, f1: np.ndarray, f2: np.ndarray, n1: np.ndarray | None = None,
                  n2: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The pair (part frame, [3] each) turned to close along its faces' normals: about its
        midpoint, along the mean of finger 2's outward normal and the reverse of finger 1's, as far
        apart along that axis as the points were. The normals: ``n1``, ``n2`` (part frame) where
        given — the draws pass those the antipodal rule judged the pair by (the sampled scan
        points'); else the part model's at the nearest canonical points. Near a laptop lid's rim
        (6 mm between canonical points) the pair's points, moved into the part frame by an estimate,
        can find a rim point's normal there, and the turn then tilts a pair the rule found straight.
        Why turn at all: scan points are ~1 cm apart on a 2048-point scan, so a sampled pair on the
        two sides of a handle is rarely straight across it; a gripper closing along the tilted line
        yaws, one pad lands off the handle and the hands come closer to each other."""
        from scipy.spatial import cKDTree

        if part not in self._part_trees:
            mine = self.cloud.part == part
            self._part_trees[part] = (cKDTree(self.cloud.xyz[mine].astype(np.float64)),
                                      self.cloud.normal[mine].astype(np.float64))
        tree, normals = self._part_trees[part]
        if n1 is None or n2 is None:
            n1, n2 = normals[tree.query(np.stack([f1, f2]))[1]]
        axis = n2 - n1
        length = float(np.sqrt((axis * axis).sum()))
        if length < 1e-6:  # normals the same way: not a pinch across faces; keep the pair as drawn
            return f1, f2
        axis = axis / length
        mid, half = (f1 + f2) / 2, float(((f2 - f1) * axis).sum()) / 2
        return mid - half * axis, mid + half * axis

    def before_group(self, contacts_of_arm):
        """The ``before_group`` hook: a fresh scan of ``sim.d`` (the controller's own when it has just
        perceived) and ``SCREEN_DRAWS x attempts`` draws per arm of the group; the group executes
        the first combination, by the room it leaves the hands, that the grasp planner can plan in
        the scene as it is (``control.plannable``: planning only; sampling gives the planner options
        to choose from, paper section 1), else the first by room (the episode then fails with its planner's cause or plans
        after moving the object, ``control.episode.grasp_with_repositioning``). Each screening is
        kept in ``screens``."""
        from vmao_data.control import EpisodeFailure, plannable

        def hook(sim, g, group):
            try:
                scan = self.scan(sim.d, f"group {g}")
                parts = [contacts_of_arm[k].part for k in group]
                # an earlier group lifted the object: no closing-axis limit
                draws = self.draws(scan, parts, self.cfg.attempts * SCREEN_DRAWS, stream=g, on_table=False)
            except PerceptionFailed as e:  # the run's outcome, not a crash of the evaluation
                raise EpisodeFailure("perception_failed", f"scan before group {g}: {e}") from None
            candidates = [[self.contact(p, draws[p], a) for a in range(len(draws[p][0]))] for p in parts]
            held = [c for k, c in enumerate(contacts_of_arm) if k not in group]
            upcoming = [k for k in range(len(contacts_of_arm)) if k not in group and k not in sim.held]
            ranked = self.by_room(candidates, held)[:self.cfg.attempts * SCREEN_DRAWS]
            chosen, causes = None, []
            for s, combo in enumerate(ranked):
                trial = list(contacts_of_arm)
                for j, k in enumerate(group):
                    trial[k] = candidates[j][combo[j]]
                failure = plannable(sim, group, trial, upcoming, stream=s)
                if failure is None:
                    chosen = s
                    break
                causes.append(failure.cause)
            self.screens.append({"group": g, "tried": len(causes) + (chosen is not None), "chosen": chosen,
                                 "failed": causes})
            pick = ranked[chosen or 0]
            new = {k: candidates[j][pick[j]] for j, k in enumerate(group)}
            self.drawn.update({k: (c, len(self.scans) - 1) for k, c in new.items()})
            return new
        return hook

    def _probability_map(self, scan) -> np.ndarray:
        """[N, 2] the map to audit: the CVAE at the prior mean z = 0, or Top-1's prediction."""
        import torch

        from vmao_model.cvae import ContactCVAE
        from vmao_model.data import rgb_to_float

        xyz, rgb = torch.as_tensor(scan.xyz, dtype=torch.float32), rgb_to_float(scan.rgb)
        with torch.no_grad():
            latent = self.model.cfg.latent_dim if isinstance(self.model, ContactCVAE) else 0
            out = (self.model(xyz[None], rgb[None], z=torch.zeros(1, latent)) if latent
                   else self.model(xyz[None], rgb[None]))
        return torch.sigmoid(out.logits[0]).numpy().astype(np.float32)


class ScanPerception:
    """The controller's perception in ``estimated`` mode (``control.perception.Perception``): a fresh
    scan of the simulation (never changed) and the run's ICP estimate on it."""

    live = False

    def __init__(self, sampler: _GroupSampler):
        self.sampler = sampler
        self.track_period = sampler.cfg.track_period or None

    def object_qpos(self, sim, reason: str) -> np.ndarray:
        from vmao_data.control import EpisodeFailure

        try:
            return self.sampler.observe(sim.d, reason).qpos.copy()
        except PerceptionFailed as e:
            raise EpisodeFailure("perception_failed", str(e)) from None


def demo_closing_axes(scene) -> dict[int, np.ndarray]:
    """Per part with seed demos, the mean direction [3] (part frame) from their finger 1 to finger 2."""
    out = {}
    for part, name in enumerate(scene.part_names):
        d = [np.subtract(dm["finger2"], dm["finger1"]) for dm in scene.asset.get("seed_demos", []) if dm["part"] == name]
        if d:
            out[part] = np.mean([v / max(float(np.sqrt((v * v).sum())), 1e-12) for v in d], axis=0)
    return out


def _attempt_order(sampler: "_GroupSampler", candidates: list[list], first_group: set[int],
                   planner=None, arms_of=None, limit: int | None = None) -> list[tuple[int, ...]]:
    """The draw combinations a run tries in turn (``limit`` of them; default: as many as a part has
    draws), as a person picks seed demos (:func:`control.demo_contacts`): ranked by the room they leave the hands
    (:class:`control.HandRoom`, at the first scan's estimate; ties: the more probable draws); with
    a ``planner`` (``GraspPlanner.feasible``, planning only, nothing moves), those whose first group
    can be grasped leaving the later arms room once it has lifted come first. One combination per
    choice of the first group's draws. ``arms_of(combo)``: its contact tuples in arm order and
    (first group's arms, later arms)."""
    P = len(candidates)
    limit = max(len(c) for c in candidates) if limit is None else limit

    def first_of(combo):
        return tuple(combo[p] for p in range(P) if p in first_group)

    ranked = sampler.by_room(candidates)
    if planner is not None:
        cache: dict = {}
        feasible, firsts = set(), set()
        for combo in ranked:
            if first_of(combo) in firsts:
                continue
            contacts, (group, later) = arms_of(combo)
            if planner.feasible(group, contacts, later, cache):
                feasible.add(combo)
                firsts.add(first_of(combo))
                if len(firsts) >= limit:
                    break
        ranked = [c for c in ranked if c in feasible] + [c for c in ranked if c not in feasible]
    order, seen = [], set()
    for combo in ranked:
        if first_of(combo) not in seen:
            seen.add(first_of(combo))
            order.append(combo)
    return order[:limit]


def _run_one(cfg: EvaluateConfig, r: int, cell_dir: Path) -> dict:
    import torch

    from vmao_data.control import EpisodeConfig, Outcome, assign_arms, run_episode
    from vmao_data.control.grasp_planning import GraspPlanner
    from vmao_data.control.sim import EpisodeSim
    from vmao_data.explore import trial_seed
    from vmao_data.orders import grasp_groups
    from vmao_data.scene import SceneConfig, build_scene
    from vmao_model.checkpoint import load_model

    torch.set_num_threads(1)
    seed = trial_seed(cfg.seed, r)
    scene = build_scene(SceneConfig(asset=cfg.asset, assets_dir=cfg.assets_dir, robot=cfg.robot, n_arms=cfg.arms,
                                    seed=seed))
    sampler = _GroupSampler(cfg, scene, load_model(cfg.checkpoint), seed)
    perception = ScanPerception(sampler) if sampler.estimated else None  # None: the oracle, the sim itself
    outcome, attempts, contacts = None, 0, []
    try:
        try:
            first = sampler.scan()
            parts = list(range(len(scene.part_names)))
            # Every part drawn on the first scan: the first group grasps its draws; a later group's are
            # what the planner anticipates for it (room to leave) until its own scan replaces them.
            draws = sampler.draws(first, parts, cfg.attempts * SCREEN_DRAWS, stream=0, on_table=True)
        except PerceptionFailed as e:  # nothing to execute: the run fails on perception
            P = len(scene.part_names)
            outcome = Outcome(False, "perception_failed", str(e), np.full((P, 2), np.nan),
                              np.full(len(scene.asset["joints"]), np.nan), scene.initial.part_poses,
                              scene.initial.joints, 0, 0.0, 0.0, 0.0, {})
        if outcome is None:
            first_group = set(grasp_groups(cfg.order, len(parts))[0])
            believed = sampler.estimates[0] if sampler.estimated else None  # oracle: the initial truth
            candidates = [[sampler.contact(i, draws[i], a) for a in range(len(draws[i][0]))] for i in parts]
            groups = grasp_groups(cfg.order, len(parts))

            def arms_of(combo):
                contacts = assign_arms(scene, [candidates[i][combo[i]] for i in parts], believed)
                arm_of_part = {c.part: k for k, c in enumerate(contacts)}
                return contacts, ([arm_of_part[p] for p in groups[0]], [arm_of_part[p] for g in groups[1:] for p in g])

            # the planner reads the run's perception, as the episode's own will
            plan_sim = EpisodeSim(scene, EpisodeConfig(order=cfg.order, seed=seed), perception=perception)
            plan_sim.perceive("plan")
            planner = GraspPlanner(plan_sim)
            for a, combo in enumerate(_attempt_order(sampler, candidates, first_group, planner, arms_of,
                                                     limit=cfg.attempts)):
                attempts = a + 1
                sampler.restart()
                contacts = assign_arms(scene, [candidates[i][combo[i]] for i in parts], believed)
                outcome = run_episode(scene, contacts, EpisodeConfig(order=cfg.order, seed=seed),
                                      before_group=sampler.before_group(contacts), perception=perception)
                if outcome.cause not in ("ik_failed", "no_path") or moved_before_failure(outcome):
                    break  # resample only while nothing has moved: a failure after execution is the run's result
    finally:
        sampler.close()
    scans = sampler.scans
    anticipated, contacts = contacts, sampler.executed(contacts)
    errors = [o.errors(scene.part_names, sampler.cloud) for o in sampler.observations]
    translation = [e for o in errors for e in o["translation_m"]]
    add = [e for o in errors for e in o["add_m"]]
    stem = cell_dir / f"run_{r:04d}"
    N = cfg.scan_points

    def stacked(items, shape, dtype):  # [S, ...]; no scan (the first one failed): [0, ...]
        return np.stack(items) if items else np.zeros((0, *shape), dtype)

    save_npz(stem.with_suffix(".npz"), xyz=stacked([s.xyz for s in scans], (N, 3), np.float32),
             rgb=stacked([s.rgb for s in scans], (N, 3), np.uint8), part=stacked([s.part for s in scans], (N,), np.int16),
             affordance=stacked([s.affordance for s in scans], (N,), bool),
             sampled_part=stacked([o.part for o in sampler.observed], (N,), np.int16),
             sampled_affordance=stacked([o.affordance for o in sampler.observed], (N,), bool),
             probability=stacked(sampler.maps, (N, 2), np.float32))
    (stem.with_suffix(".json")).write_text(json.dumps({
        "asset": cfg.asset, "robot": cfg.robot, "arms": cfg.arms, "order": cfg.order, "seed": seed, "run": r,
        "perception": cfg.perception, "depth_noise_m": cfg.depth_noise, "track_period_s": cfg.track_period,
        "contacts": [{"part": scene.part_names[c.part], "finger1": list(map(float, c.finger1)),
                      "finger2": list(map(float, c.finger2)), "scan": g,
                      # what the planner anticipated for this arm until its own scan (the earlier
                      # groups planned around it): a replay starts from it to be exact
                      **({"anticipated": {"finger1": list(map(float, a.finger1)),
                                          "finger2": list(map(float, a.finger2))}} if a is not c else {})}
                     for (c, g), a in zip(contacts, anticipated)],
        "scans": len(scans),
        "outcome": {"success": outcome.success, "cause": outcome.cause, "detail": outcome.detail},
        "attempts": attempts, "later_groups": sampler.screens, "pose_estimate_error_m": errors[0]["translation_m"] if errors else [],
        "pose_estimates": errors, "probability": stem.with_suffix(".npz").name,
    }, indent=2, sort_keys=True))
    return {"run": r, "seed": seed, "success": outcome.success, "cause": outcome.cause, "attempts": attempts,
            "scans": len(scans), "perception_scans": len(sampler.observations),
            "max_part_error_m": float(outcome.part_errors[:, 0].max()),
            "max_pose_estimate_error_m": max(translation, default=float("nan")),
            "mean_pose_estimate_error_m": float(np.mean(translation)) if translation else float("nan"),
            "max_pose_estimate_add_m": max(add, default=float("nan")),
            "sim_seconds": outcome.sim_seconds, "wall_seconds": outcome.wall_seconds}


def evaluate(cfg: EvaluateConfig, on_run: Callable[[int, int], None] | None = None) -> EvaluateResult:
    """Run the seeded runs of one cell; ``on_run(done, total)`` reports progress."""
    from vmao_model.checkpoint import load_checkpoint

    from vmao_data.manifest import sha256_file
    from vmao_model.checkpoint import resolve_checkpoint

    if cfg.runs < 1:
        raise VmaoError(f"--runs must be at least 1, got {cfg.runs}")
    if cfg.attempts < 1:
        raise VmaoError(f"--attempts must be at least 1 (contact samples per run), got {cfg.attempts}")
    if cfg.perception not in PERCEPTIONS:
        raise VmaoError(f"unknown --perception {cfg.perception!r}; one of {', '.join(PERCEPTIONS)}")
    if not (cfg.track_period >= 0.0 and math.isfinite(cfg.track_period)):
        raise VmaoError(f"track_period must be >= 0 seconds (0: no rescans during an approach), got {cfg.track_period}")
    if not (cfg.depth_noise >= 0.0 and math.isfinite(cfg.depth_noise)):
        raise VmaoError(f"--depth-noise must be a standard deviation >= 0 in metres, got {cfg.depth_noise}")
    ckpt = load_checkpoint(cfg.checkpoint)
    method = METHODS.get(ckpt.model_kind, ckpt.model_kind)
    trained_on = ckpt.dataset.get("config", {}).get("asset")
    if trained_on != cfg.asset:
        raise VmaoError(f"checkpoint {ckpt.path} was trained on asset {trained_on!r} (dataset "
                        f"{ckpt.dataset.get('location')}), not on --asset {cfg.asset!r}: evaluate it on the "
                        f"asset it was trained for")
    ckpt_path = resolve_checkpoint(cfg.checkpoint).resolve()
    ckpt_sha = sha256_file(ckpt_path)
    mode = perception_mode(cfg.perception, cfg.depth_noise)
    cell = f"{cfg.robot}__{ckpt.model_kind}__{cfg.order}__{cfg.asset}__{mode}"
    cell_dir = Path(cfg.out) / "episodes" / cell
    cell_dir.mkdir(parents=True, exist_ok=True)
    (Path(cfg.out) / "cells").mkdir(parents=True, exist_ok=True)
    if cfg.workers > 1:
        from vmao_data.workers import process_pool

        with process_pool(cfg.workers) as ex:
            rows = []
            for row in ex.map(_run, [cfg] * cfg.runs, range(cfg.runs), [cell_dir] * cfg.runs):
                rows.append(row)
                if on_run:
                    on_run(len(rows), cfg.runs)
    else:
        rows = []
        for r in range(cfg.runs):
            rows.append(_run(cfg, r, cell_dir))
            if on_run:
                on_run(len(rows), cfg.runs)
    table = pa.Table.from_pylist([{**row, "robot": cfg.robot, "method": method, "order": cfg.order,
                                   "asset": cfg.asset, "perception": cfg.perception, "depth_noise_m": cfg.depth_noise,
                                   "perception_mode": mode, "checkpoint": str(ckpt_path), "checkpoint_sha256": ckpt_sha,
                                   "checkpoint_step": ckpt.step, "trained_on": trained_on,
                                   "snapshot_id": ckpt.snapshot_id}
                                  for row in rows])
    cell_path = Path(cfg.out) / "cells" / f"{cell}.parquet"
    tmp = cell_path.with_suffix(".tmp")
    pq.write_table(table, tmp)
    tmp.replace(cell_path)
    (Path(cfg.out) / "manifest.json").write_text(json.dumps({"stage": "evaluate", "code": code_version(),
                                                             "last_cell": cell, "config": {k: str(v) for k, v in
                                                                                           dataclasses.asdict(cfg).items()}},
                                                            indent=2, sort_keys=True))
    md, csv, stale = write_table(Path(cfg.out))
    wins = sum(r["success"] for r in rows)
    causes: dict[str, int] = {}
    for r in rows:
        causes[r["cause"]] = causes.get(r["cause"], 0) + 1
    return EvaluateResult(cell, len(rows), wins, wins / len(rows), wilson_interval(wins, len(rows)), causes, md, csv,
                          cell_path, tuple(stale))


def _stale_reason(rows: list[dict], hashes: dict[str, str]) -> str | None:
    """Why a cell's rows may not enter the table (None: they may). ``hashes`` memoises sha256 per path."""
    from vmao_data.manifest import sha256_file

    first = rows[0]
    if first.get("checkpoint_sha256") is None:
        return "no checkpoint hash recorded (evaluated by an older vmao); evaluate it again"
    if len({(r["checkpoint"], r["checkpoint_sha256"]) for r in rows}) > 1:
        return "its rows come from more than one checkpoint"
    path = first["checkpoint"]
    if not Path(path).is_file():
        return f"its checkpoint {path} no longer exists"
    if path not in hashes:
        hashes[path] = sha256_file(Path(path))
    if hashes[path] != first["checkpoint_sha256"]:
        return f"its checkpoint {path} has changed since it was evaluated (retrained?)"
    if first.get("trained_on") != first["asset"]:
        return f"its checkpoint was trained on {first.get('trained_on')!r}, not on {first['asset']!r}"
    if first.get("perception_mode") is None:
        return "no perception mode recorded (evaluated by an older vmao); evaluate it again"
    if len({r["perception_mode"] for r in rows}) > 1:
        return "its rows come from more than one perception mode"
    return None


def read_cells(out: Path) -> tuple[dict[str, list[dict]], list[tuple[str, str]]]:
    """The per-run rows of each current cell in ``out/cells`` by name; (name, reason) of each stale one."""
    current, stale, hashes = {}, [], {}
    for c in sorted((out / "cells").glob("*.parquet")):
        rows = pq.read_table(c).to_pylist()
        reason = _stale_reason(rows, hashes) if rows else None
        if reason is not None:
            stale.append((c.stem, reason))
        elif rows:
            current[c.stem] = rows
    return current, stale


def write_table(out: Path) -> tuple[Path, Path, list[str]]:
    """Table 1 (robot x method x grasp order x perception mode rows, one column per object) from the
    current cells in ``out``. Cells of different perception modes are different rows; the caption
    names the modes the table holds.

    Cells accumulate, so a folder can hold cells of checkpoints that have since been retrained or
    removed; those (and cells whose checkpoint was trained on another asset) are left out and named,
    with the reason, under the table. Returns the Markdown and CSV paths and the stale cell names.
    """
    groups: dict[tuple, dict[str, list[bool]]] = {}
    sources: dict[tuple, dict] = {}
    assets: list[str] = []
    current, stale = read_cells(out)
    for rows in current.values():
        for r in rows:
            groups.setdefault((r["robot"], r["method"], r["order"], r["perception_mode"]), {}).setdefault(
                r["asset"], []).append(r["success"])
        first = rows[0]
        sources[(first["robot"], first["method"], first["order"], first["perception_mode"], first["asset"])] = {
            k: first[k] for k in ("perception", "depth_noise_m", "checkpoint", "checkpoint_sha256", "checkpoint_step",
                                  "snapshot_id")}
        if first["asset"] not in assets:
            assets.append(first["asset"])
    assets.sort()
    modes = sorted({key[3] for key in groups})
    header = "| robot | method | grasp order | perception | " + " | ".join(assets) + " |"
    lines = ["# Success rate of manipulation (%, 95 % Wilson interval, runs)", "",
             f"Perception: {', '.join(modes) if modes else 'none'} ({PERCEPTION_NOTE})", "", header,
             "|" + "---|" * (4 + len(assets))]
    csv_rows = []
    for (robot, method, order, mode) in sorted(groups):
        cells_txt = []
        for a in assets:
            res = groups[(robot, method, order, mode)].get(a)
            if not res:
                cells_txt.append("")
                continue
            k, n = sum(res), len(res)
            lo, hi = wilson_interval(k, n)
            cells_txt.append(f"{100 * k / n:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] (n={n})")
            csv_rows.append({"robot": robot, "method": method, "order": order, "perception_mode": mode, "asset": a,
                             "runs": n, "successes": k, "rate": k / n, "wilson_low": lo, "wilson_high": hi,
                             **sources[(robot, method, order, mode, a)]})
        lines.append(f"| {robot} | {method} | {order} | {mode} | " + " | ".join(cells_txt) + " |")
    if csv_rows:
        lines += ["", "Checkpoints:", ""]
        lines += [f"- {r['robot']} / {r['method']} / {r['order']} / {r['perception_mode']} / {r['asset']}: "
                  f"{r['checkpoint']} (step "
                  f"{r['checkpoint_step']}, sha256 {r['checkpoint_sha256'][:12]}, snapshot {r['snapshot_id']})"
                  for r in csv_rows]
    if stale:
        lines += ["", "Left out (stale cells in this folder):", ""]
        lines += [f"- {name}: {reason}" for name, reason in stale]
    md = out / "table.md"
    md.write_text("\n".join(lines) + "\n")
    csv = out / "table.csv"
    pacsv.write_csv(pa.Table.from_pylist(csv_rows) if csv_rows else pa.table({"robot": pa.array([], pa.string())}),
                    csv)
    return md, csv, [name for name, _ in stale]
