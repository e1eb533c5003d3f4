"""One episode in the Rerun viewer: rebuilt, replayed with a recorder on, and logged.

``view(ViewConfig) -> ViewResult``. The episode is *replayed*: its scene is rebuilt from the
stored seed, its contact tuples are taken back into the part frames (:mod:`.sources`), and the
episode runner runs again with an :class:`~vmao_data.view.recorder.EpisodeRecorder` as its
observer. Episodes are deterministic in (scene seed, contacts, episode config), so the replay is
the stored episode, in full; the replayed cause is compared with the stored one and a mismatch is
reported (``cause_matches: false`` in the result, a warning in the recording's ``outcome``),
never hidden.

Recording
---------
Entities as in :mod:`vmao_data.audit`, world frame, timeline ``sim_time`` (seconds simulated):

- the scene in 3D: every body with visual geometry as its MuJoCo mesh (:mod:`.bodies`) —
  ``world/arm{k}/links/BODY`` (links, gripper, fingers, mount), ``world/object/PART/mesh``,
  ``world/table`` — under its pose, ``hz`` samples per simulated second (default 10) and the
  state the episode ended in; ``world/arm{k}/grip`` and ``path`` (grip site), ``world/arm{k}/base``;
- ``world/object/PART/points`` (canonical cloud), ``world/goal/PART`` (the goal ghost),
  ``world/cameras/scanK`` (each scan camera at the initial state: Pinhole, RGB image, depth image);
- the scans, one per grasp group reached (scan g is taken right before group g plans, the earlier
  groups' parts lifted): scan g is logged on the one entity ``world/scan`` at the time group g
  starts, so scrubbing ``sim_time`` shows the scan the current group met; every scan is also on
  the sequence timeline ``scan`` (= g), the only one it is on when the start time is unknown (no
  replay, or a stored scan the replay did not reach). Logged: the stored scans (a dataset's
  ``scan_xyz[:scans_taken]``, an evaluation's npz), then the viewer's own past them (all of them
  when none is stored; past the first for a version-1 dataset or a one-scan evaluation file). The
  replay scans the simulated state again before each later group (``run_episode(...,
  before_group=...)``, the first scan's settings); ``scan_reproduced`` says whether every stored
  scan was re-taken bit for bit (``scans`` in the result: each scan's time, origin and check). An
  evaluation run made with ``perception = estimated`` is replayed with it (the evaluator's scans,
  ICP estimates and their depth noise, for the controller and for the scans logged), others with
  the oracle.
  With each scan g, at the same times: ``world/contacts/arm{k}`` (finger 1 red, finger 2 blue) for
  the arms whose contacts index scan g (``contact_scan``), at the parts' poses of that scan;
  ``world/probability/...`` (a stored map, and/or, with ``--checkpoint``, the model's map decoded on
  scan g — the CVAE at ``z = 0``, the prior mean; Top-1 as is — plus ``samples`` contact tuples from
  ``sample_contacts`` inside its affordance region; when both exist the model's goes under
  ``world/probability/checkpoint``);
- ``video/{front,top}``: offscreen frames, ``video_fps`` per simulated second (:mod:`.video`);
- ``plots/opening/arm{k}`` (mm between the finger pads), ``plots/grip_force/arm{k}/finger{1,2}``
  (N, normal force on the object), ``plots/slip/arm{k}`` (mm, the runner's slip measure while the
  arm holds its part), ``plots/goal_distance/PART`` (cm) and ``plots/goal_rotation/PART`` (deg),
  ``plots/phase`` (a marker at each phase start);
- ``events``: each phase as it started (transit, approach, close, lift, move, correction, hold)
  and the end; a failure as an error line with its cause, detail and, for ``arms_collided``, each
  touching geom pair with its position and penetration;
- ``world/failure/contacts``: the contacts behind the failure at the time they happened (labels
  ``geom1 / geom2 (penetration)``), with the two collision geoms drawn in red under their bodies
  (``.../collision/GEOM``); ``world/failure/arm_contacts``: every arm contact at the end of a
  failed episode;
- ``outcome``: stored and replayed cause, detail, when and what failed, part errors, notes.

A default blueprint lays it out: the 3D scene and the video on the left, the plots, the event log
and the outcome on the right.

``save``: write an ``.rrd`` file (atomically: a temporary file renamed into place, nothing left
on error); without it, spawn the Rerun viewer (the default).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
from pathlib import Path

import numpy as np

from vmao_data.view.config import ViewConfig, ViewError, ViewResult
from vmao_data.view.sources import (Episode, StoredScan, episode_config, from_dataset, from_evaluation,
                                    replay_contacts)

APPLICATION = "vmao-view"
SCAN_TIMELINE = "scan"  # sequence: scan g, taken before grasp group g planned


# ---------------------------------------------------------------- the model's map


def _load_model(cfg: ViewConfig, ep: Episode):
    """(the checkpoint's model, info dict)."""
    from vmao_model.checkpoint import load_checkpoint
    from vmao_model.cvae import ContactCVAE

    ckpt = load_checkpoint(cfg.checkpoint)
    model = ckpt.model(cfg.device)
    info = {"checkpoint": str(ckpt.path), "model": ckpt.model_kind, "step": ckpt.step,
            "trained_on": ckpt.snapshot_id,
            "map": "cvae decoded at z = 0 (prior mean)" if isinstance(model, ContactCVAE) else "top1"}
    if ep.snapshot_id is not None and ep.snapshot_id != ckpt.snapshot_id:
        ep.notes.append(f"checkpoint was trained on snapshot {ckpt.snapshot_id}, the episode is from "
                        f"{ep.snapshot_id}")
    return model, info


def _model_map(cfg: ViewConfig, model, xyz: np.ndarray, rgb: np.ndarray, mask: np.ndarray, ep: Episode, g: int):
    """The model on scan ``g`` (``xyz [N, 3]``, ``rgb [N, 3]``, affordance ``mask [N]``):
    (probability [N, 2], sampled tuples [K, 2, 3] or None)."""
    import torch

    from vmao_model.checkpoint import sample_contacts
    from vmao_model.cvae import ContactCVAE
    from vmao_model.data import rgb_to_float

    x = torch.from_numpy(np.ascontiguousarray(xyz, np.float32))[None].to(cfg.device)
    c = rgb_to_float(rgb)[None].to(cfg.device)
    try:
        with torch.no_grad():
            if isinstance(model, ContactCVAE):
                logits = model(x, c, z=torch.zeros(1, model.latent_dim, device=x.device)).logits[0]
            else:
                logits = model(x, c).logits[0]
    except ValueError as e:
        raise ViewError(f"checkpoint {cfg.checkpoint} cannot run on scan {g}: {e}") from None
    probs = torch.sigmoid(logits).cpu().numpy()
    samples = None
    if cfg.samples > 0:
        try:
            _, samples = sample_contacts(model, xyz, rgb, mask, cfg.samples, seed=0)
        except ValueError as e:
            ep.notes.append(f"no contact samples on scan {g}: {e}")
    return probs, samples


# ---------------------------------------------------------------- recordings


class Tracked:
    """A recording stream that remembers the entity paths logged to it; ``prefix`` (e.g.
    ``"rollouts/step_000100/run0/"``) is put before every path, to log an episode into a subtree
    of another recording."""

    def __init__(self, rec, prefix: str = ""):
        self._rec, self.prefix = rec, prefix
        self.entities: set[str] = set()

    def log(self, entity: str, *args, **kwargs):
        entity = self.prefix + entity
        self.entities.add(entity)
        return self._rec.log(entity, *args, **kwargs)

    def send_columns(self, entity: str, *args, **kwargs):
        entity = self.prefix + entity
        self.entities.add(entity)
        return self._rec.send_columns(entity, *args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._rec, name)


def check_save(path: Path) -> None:
    parent = Path(path).parent
    if not parent.is_dir():
        raise ViewError(f"cannot write {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise ViewError(f"cannot write {path}: folder {parent} is not writable")
    if Path(path).is_dir():
        raise ViewError(f"cannot write {path}: it is a folder")


@contextlib.contextmanager
def open_recording(save: Path | None, blueprint=None, recording_id: str | None = None, name: str | None = None):
    """A :class:`Tracked` recording: to ``save`` through a temporary file renamed into place when the
    block succeeds (removed when it fails), or to a spawned viewer when ``save`` is None."""
    from vmao_data import audit

    tmp = None if save is None else Path(save).parent / f".{Path(save).name}.{os.getpid()}.tmp"
    try:
        raw = audit.recording(APPLICATION, tmp, blueprint, recording_id, name)
    except Exception as e:  # rerun's own error types
        raise ViewError(f"cannot open a Rerun recording ({'spawn' if tmp is None else save}): {e}") from None
    try:
        yield Tracked(raw)
        raw.flush(blocking=True)
        if tmp is not None:
            raw.disconnect()
            os.replace(tmp, save)
    except BaseException:
        if tmp is not None:
            try:
                raw.disconnect()
            finally:
                Path(tmp).unlink(missing_ok=True)
        raise


def blueprint(views: tuple[str, ...]):
    """The viewer's layout: scene and video left; plots, events and outcome right."""
    import rerun.blueprint as rrb

    left = [rrb.Spatial3DView(origin="world", name="scene")]
    if views:
        left.append(rrb.Horizontal(*[rrb.Spatial2DView(origin=f"video/{v}", name=f"video {v}") for v in views]))
    plots = [rrb.TimeSeriesView(origin=f"plots/{p}", name=n) for p, n in (
        ("opening", "gripper opening [mm]"), ("grip_force", "grip force [N]"), ("slip", "slip [mm]"),
        ("goal_distance", "distance to goal [cm]"), ("goal_rotation", "rotation to goal [deg]"),
        ("phase", "phase"))]
    right = plots + [rrb.Tabs(rrb.TextLogView(origin="events", name="events"),
                              rrb.TextDocumentView(origin="outcome", name="outcome"))]
    return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*left, row_shares=[3, 1][:len(left)]), rrb.Vertical(*right),
                                        column_shares=[3, 2]), collapse_panels=False)


# ---------------------------------------------------------------- view


def check_config(cfg: ViewConfig) -> None:
    """Refuse a config that cannot be recorded before anything runs."""
    from vmao_data.view.video import VIEWS

    if cfg.hz <= 0:
        raise ViewError(f"--hz must be positive, got {cfg.hz}")
    if cfg.video_fps < 0:
        raise ViewError(f"--video-fps must be >= 0, got {cfg.video_fps}")
    if cfg.mesh_voxel < 0:
        raise ViewError(f"--mesh-voxel must be >= 0, got {cfg.mesh_voxel}")
    unknown = [v for v in cfg.video_views if v not in VIEWS]
    if unknown:
        raise ViewError(f"unknown video view {unknown[0]!r}; known: {', '.join(VIEWS)}")
    if cfg.save is not None:
        check_save(cfg.save)
    if cfg.checkpoint is not None:
        from vmao_model.checkpoint import resolve_checkpoint

        resolve_checkpoint(cfg.checkpoint)  # fail before the replay


def view(cfg: ViewConfig) -> ViewResult:
    """Log one episode to Rerun (see the module docstring); returns what was logged and the replay check."""
    if (cfg.dataset is None) == (cfg.evaluation is None):
        raise ViewError("give exactly one source: --dataset PATH[@TAG] --episode I, or --evaluation DIR --run I")
    check_config(cfg)
    ep = from_dataset(cfg) if cfg.dataset is not None else from_evaluation(cfg)
    return view_episode(cfg, ep)


def view_episode(cfg: ViewConfig, ep: Episode, recording_id: str | None = None, name: str | None = None,
                 into=None, prefix: str = "") -> ViewResult:
    """Replay and record ``ep`` to ``cfg.save`` (or a viewer), as Rerun recording ``recording_id``;
    or, with ``into`` (an open ``rerun.RecordingStream``), into that recording under ``prefix``
    (no file, no blueprint: the training run's rollouts, :mod:`vmao_model.rollout`)."""
    from threadpoolctl import threadpool_limits

    # As the explorer: single-threaded BLAS, so the controller's solves give the same bits.
    with threadpool_limits(limits=1):
        return _view(cfg, ep, recording_id, name, into, prefix)


def _view(cfg: ViewConfig, ep: Episode, recording_id: str | None, name: str | None, into=None,
          prefix: str = "") -> ViewResult:
    from vmao_data import audit
    from vmao_data.assets import load_asset
    from vmao_data.control import ContactTuple, run_episode
    from vmao_data.manifest import sha256_file
    from vmao_data.rendering import RGBDRenderer
    from vmao_data.scan import ScanConfig, scan_scene
    from vmao_data.scene import SceneConfig, build_scene
    from vmao_data.view.bodies import scene_bodies
    from vmao_data.view.recorder import EpisodeRecorder
    from vmao_data.view.video import VideoThread

    info = load_asset(ep.assets_dir, ep.asset)
    scene = build_scene(SceneConfig(asset=ep.asset, assets_dir=ep.assets_dir, robot=ep.robot, n_arms=ep.arms,
                                    seed=ep.scene_seed))
    if len(scene.arms) != len(scene.part_names):
        raise ViewError(f"asset {ep.asset!r} has {len(scene.part_names)} parts for {len(scene.arms)} arms")
    cloud = dict(np.load(Path(info["dir"]) / info["points"]))
    contacts, snapped = replay_contacts(ep, scene, cloud)
    # An evaluation run's later groups drew their tuples on their own scans; until then the planner
    # saw the ones anticipated on the first scan. Start from those and swap the drawn ones in.
    drawn = {}
    if ep.contacts_anticipated is not None:
        for k, a in enumerate(ep.contacts_anticipated):
            if a is not None:
                drawn[k] = contacts[k]
                contacts[k] = ContactTuple(contacts[k].part, *a)
    episode_cfg = episode_config(ep)
    if ep.source == "dataset":
        if ep.asset_manifest and ep.asset_manifest != sha256_file(Path(info["dir"]) / "manifest.json"):
            ep.notes.append("the asset's manifest differs from the one the dataset was made with")
        dev = float(np.abs(scene.initial.part_poses - ep.initial_poses).max())
        if dev > 1e-6:
            ep.notes.append(f"rebuilt initial part poses differ from the stored ones by up to {dev:.2e}")

    # scans: the initial state's (and camera images), then, in the replay, one before each later group
    try:
        sc = ScanConfig(**{**ep.scan_settings, "keep_images": cfg.cameras, "depth_noise": ep.depth_noise})
    except TypeError as e:
        raise ViewError(f"scan settings: {e}") from None
    # An evaluation run with estimated perception is replayed with it: the evaluator's scans and ICP
    # estimates (the controller's and the ones the groups drew on), not the simulator's truth.
    sampler = perception = None
    if ep.perception == "estimated":
        from vmao_data.evaluate import EvaluateConfig, ScanPerception, _GroupSampler

        sampler = _GroupSampler(EvaluateConfig(checkpoint=Path("."), asset=ep.asset, out=Path("."),
                                               assets_dir=ep.assets_dir, perception="estimated",
                                               depth_noise=ep.depth_noise, track_period=ep.track_period,
                                               scan_points=sc.n_points,
                                               scan_width=sc.width, scan_height=sc.height), scene, None, ep.scene_seed)
        sampler.scan_cfg = sc
        perception = ScanPerception(sampler)
    initial = scene.initial.part_poses if ep.initial_poses is None else ep.initial_poses
    goal = scene.goal.part_poses if ep.goal_poses is None else ep.goal_poses
    seconds = {"later_scans": 0.0}
    def rescan(data, renderer, reason):
        if sampler is None:
            return scan_scene(scene, sc, data=data, renderer=renderer)
        from vmao_data.control import EpisodeFailure
        from vmao_data.evaluate import PerceptionFailed

        try:
            return sampler.observe(data, reason).scan
        except PerceptionFailed as e:
            if data is None:
                raise ViewError(f"the initial scan cannot be estimated again: {e}") from None
            raise EpisodeFailure("perception_failed", str(e)) from None

    with contextlib.closing(RGBDRenderer(scene.model, sc.width, sc.height)) as renderer, \
            contextlib.closing(sampler or _Nothing()):
        rebuilt, times = [rescan(None, renderer, "draw")], [0.0]  # [G'] scans, sim_time of each

        def before_group(sim, g, group):
            """Scan the scene group ``g`` meets (the earlier groups' parts lifted); contacts stay."""
            t = time.perf_counter()
            times.append(float(sim.d.time))
            rebuilt.append(rescan(sim.d, renderer, f"group {g}"))
            seconds["later_scans"] += time.perf_counter() - t
            return {k: drawn[k] for k in group if k in drawn} or None

        # replay, with the recorder watching
        t0, cpu0 = time.perf_counter(), time.process_time()  # process time: every thread (the video's too)
        bodies = scene_bodies(scene, cfg.mesh_voxel)
        video = None
        if cfg.replay and cfg.video_fps > 0 and cfg.video_views:
            video = VideoThread(scene, tuple(cfg.video_views), *cfg.video_size)
        recorder = EpisodeRecorder(scene, bodies, cfg.hz, video, cfg.video_fps)
        seconds["recorder_setup"] = time.perf_counter() - t0
        replayed, outcome = None, None
        try:
            if cfg.replay:
                outcome = run_episode(scene, contacts, episode_cfg, observer=recorder, before_group=before_group,
                                      perception=perception)
            contacts = [drawn.get(k, c) for k, c in enumerate(contacts)]  # as executed, for what is logged
        finally:
            t0 = time.perf_counter()
            try:
                recorder.finish_video()
            except RuntimeError as e:
                raise ViewError(f"cannot render the episode's video (--video-fps 0 records without it): {e}") from None
            seconds["video_wait"] = time.perf_counter() - t0
    seconds["recorder_hooks"] = recorder.seconds
    if outcome is not None:
        seconds["episode"] = outcome.wall_seconds - recorder.seconds - seconds["later_scans"]
        replayed = {"success": outcome.success, "cause": outcome.cause, "detail": outcome.detail,
                    "sim_seconds": round(float(outcome.sim_seconds), 4), "sim_steps": int(outcome.sim_steps),
                    "samples": len(recorder.samples), "video_frames": len(recorder.frames),
                    "events": [{"time": round(t, 4), "phase": p, "detail": x} for t, p, x in outcome.events],
                    "failure_contacts": outcome.failure_contacts,
                    "part_errors": [{"part": n, "position_m": round(float(e[0]), 5),
                                     "rotation_deg": round(float(np.degrees(e[1])), 3)}
                                    for n, e in zip(scene.part_names, outcome.part_errors)]}
        if ep.final_poses is not None:
            replayed["final_pose_deviation_m"] = float(np.abs(outcome.final_part_poses[:, :3, 3]
                                                              - ep.final_poses[:, :3, 3]).max())
    matches = None if outcome is None else outcome.cause == ep.stored["cause"]
    if matches is False:
        ep.notes.append(f"REPLAY DIFFERS: stored cause {ep.stored['cause']!r}, replayed {outcome.cause!r}")

    scans, scan_info, scan_reproduced = _logged_scans(ep, rebuilt, times, cfg.replay, info)
    model = None if cfg.checkpoint is None else _load_model(cfg, ep)

    # record
    t0 = time.perf_counter()
    layout = blueprint(tuple(cfg.video_views) if video is not None else ())
    target = (contextlib.nullcontext(Tracked(into, prefix)) if into is not None
              else open_recording(cfg.save, layout, recording_id, name))
    with target as rec:
        audit.log_world(rec)
        audit.log_arm_bases(rec, np.array([a.base_pos for a in scene.arms]))
        audit.log_object(rec, info, cloud, goal)
        prob_info = _log_scans(rec, cfg, ep, scans, [d["sim_time"] for d in scan_info], contacts, initial, model)
        if cfg.cameras:
            first = rebuilt[0]
            audit.log_cameras(rec, first.camera_names, first.K, first.world_to_cam, first.image_size, first.frames)
        recorder.log(rec, bodies, outcome)
        if outcome is None and ep.final_poses is not None:  # not replayed: the stored end state
            audit.log_trajectory(rec, list(scene.part_names), [(ep.sim_seconds, ep.final_poses,
                                                                np.zeros((0, 4, 4)))])
        audit.log_outcome(rec, _outcome_text(ep, replayed, matches, snapped, scan_reproduced, scan_info))
    seconds["write"] = time.perf_counter() - t0
    seconds["cpu_replay_and_record"] = time.process_time() - cpu0
    return ViewResult(rrd=str(cfg.save) if cfg.save is not None and into is None else None, source=ep.source,
                      episode=ep.info,
                      stored=ep.stored, replayed=replayed, cause_matches=matches,
                      contacts=[{"part": scene.part_names[c.part], "finger1": [float(v) for v in c.finger1],
                                 "finger2": [float(v) for v in c.finger2]} for c in contacts],
                      contacts_snapped=snapped,
                      contacts_world=[[[float(v) for v in f] for f in c.world(initial[c.part])] for c in contacts],
                      scan_reproduced=scan_reproduced, scans=scan_info, probability=prob_info or None,
                      entities=sorted(rec.entities), notes=ep.notes,
                      seconds={k: round(v, 4) for k, v in seconds.items()})


# ---------------------------------------------------------------- scans


def _logged_scans(ep: Episode, rebuilt: list, times: list[float], replayed: bool, info: dict):
    """The scans to log, one per group reached: the stored ones, then this viewer's (``rebuilt``,
    taken at ``times``) past them (all of them when none is stored; past one for a version-1 dataset
    or a one-scan evaluation file), each with its affordance mask and part poses filled in where
    known. Also, per scan, ``{group, sim_time, points, stored, reproduced}``, and whether the stored
    scans are reproduced (each one the viewer took again is equal, and a replay missed none; None:
    none stored)."""
    from vmao_data.scan import CanonicalCloud, _nearest_affordance

    stored = ep.scans
    same = [bool(s.xyz.shape == r.xyz.shape and np.array_equal(s.xyz, r.xyz) and np.array_equal(s.rgb, r.rgb))
            for s, r in zip(stored, rebuilt)]
    reproduced = None if not stored else all(same) and not (replayed and len(rebuilt) < len(stored))
    if not stored:
        ep.notes.append("no stored scan: logged the rebuilt scene's scans")
    elif replayed and len(rebuilt) != len(stored):
        ep.notes.append(f"the replay took {len(rebuilt)} scan(s), the episode stored {len(stored)}")
    out, table = [], []
    for g, s in enumerate(stored + [StoredScan(r.xyz, r.rgb, r.part, r.affordance) for r in rebuilt[len(stored):]]):
        r = rebuilt[g] if g < len(rebuilt) else None
        poses = s.part_poses if s.part_poses is not None or r is None else r.part_poses
        # the affordance (the model's samples stay inside it): stored, else the rebuilt scan's when it is
        # the same scan, else that of the nearest canonical point of each point's part
        aff = s.affordance
        if aff is None and g < len(same) and same[g]:
            aff = r.affordance
        elif aff is None and s.part is not None and poses is not None:
            aff = _nearest_affordance(s.xyz, np.asarray(s.part), poses, CanonicalCloud.load(info))
        elif aff is None:
            aff = np.zeros(len(s.xyz), bool)
            ep.notes.append(f"scan {g} is not the rebuilt scene's and has no part labels or poses: no affordance")
        out.append(dataclasses.replace(s, affordance=aff, part_poses=poses))
        table.append({"group": g, "sim_time": times[g] if g < len(times) else None, "points": int(len(s.xyz)),
                      "stored": g < len(stored), "reproduced": same[g] if g < len(same) else None})
    return out, table, reproduced


class _Timed:
    """``rec`` logging what :mod:`vmao_data.audit` logs as static at the stream's current time instead."""

    def __init__(self, rec):
        self._rec = rec

    def log(self, entity: str, *args, static: bool = False, **kwargs):
        return self._rec.log(entity, *args, **kwargs)


def _log_scans(rec, cfg: ViewConfig, ep: Episode, scans: list, times: list, contacts: list, initial: np.ndarray,
               model) -> dict:
    """Scan g on ``world/scan`` at timeline ``scan`` = g and, when known, ``sim_time`` = the start
    of group g; on it the stored and the model's maps and the contacts of the arms that chose on it
    (``contact_scan``; default: their group's). Returns what maps were logged."""
    import rerun as rr

    from vmao_data import audit
    from vmao_data.orders import group_of_part

    if ep.contact_scan is not None:
        scan_of_arm = np.asarray(ep.contact_scan, int)
    else:
        group = group_of_part(ep.episode_overrides.get("order", ep.order), len(initial))
        scan_of_arm = np.array([group[c.part] for c in contacts])
    scan_of_arm = np.minimum(scan_of_arm, len(scans) - 1)  # an episode that ended early: its last scan
    stored = any(s.probability is not None for s in scans)
    base = "world/probability/checkpoint" if stored else "world/probability"
    info = {}
    if stored:
        info["stored"] = {"entity": "world/probability", "file": ep.info.get("probability")}
    if model is not None:
        info["checkpoint"] = {"entity": base, **model[1], "samples": []}  # samples: drawn on each scan
    timed = _Timed(rec)
    for g, s in enumerate(scans):
        rec.set_time(SCAN_TIMELINE, sequence=g)
        if times[g] is None:  # not replayed: when group g started is unknown
            rec.disable_timeline(audit.TIMELINE)
        else:
            rec.set_time(audit.TIMELINE, duration=times[g])
        audit.log_cloud(timed, "world/scan", s.xyz, s.rgb)
        poses = initial if s.part_poses is None else s.part_poses
        for k in np.flatnonzero(scan_of_arm == g):
            c = contacts[k]
            rec.log(f"world/contacts/arm{k}", rr.Points3D(np.stack(c.world(poses[c.part])),
                                                          colors=audit.FINGER_COLORS, radii=0.004))
        if s.probability is not None:
            audit.log_probability(timed, s.xyz, s.probability, "world/probability")
        if model is not None:
            probs, samples = _model_map(cfg, model[0], s.xyz, s.rgb, s.affordance, ep, g)
            audit.log_probability(timed, s.xyz, probs, base)
            if samples is not None:
                audit.log_contact_samples(timed, f"{base}/samples", samples)
            info["checkpoint"]["samples"].append(0 if samples is None else int(len(samples)))
    rec.disable_timeline(SCAN_TIMELINE)
    rec.disable_timeline(audit.TIMELINE)
    return info


# ---------------------------------------------------------------- outcome


def _outcome_text(ep: Episode, replayed: dict | None, matches: bool | None, snapped: int,
                  scan_reproduced: bool | None, scans: list[dict]) -> str:
    i = ep.info
    where = (f"episode {i['episode_id']} of `{i['dataset']}@{i['ref']}`" if ep.source == "dataset"
             else f"run {i['run']} of evaluation `{i['evaluation']}`")
    s = ep.stored
    lines = [f"## {where}", "",
             f"{i['asset']}, {i['arms']} x {i['robot']}, {i['order']}, seed {i['seed']}", "",
             f"- **stored:** {'success' if s['success'] else s['cause']}"
             + (f" — {s['detail']}" if s["detail"] else "")]
    if replayed is None:
        lines.append("- **replayed:** not replayed")
    else:
        lines.append(f"- **replayed:** {'success' if replayed['success'] else replayed['cause']}"
                     + (f" — {replayed['detail']}" if replayed["detail"] else "")
                     + f" ({replayed['sim_seconds']} s simulated)")
        lines.append("- the replayed cause **matches** the stored one" if matches else
                     f"- **WARNING: the replay differs** — stored `{s['cause']}`, replayed `{replayed['cause']}`")
        lines += _failure_lines(replayed)
        lines += ["", "| part | position error (m) | rotation error (deg) |", "|---|---|---|"]
        lines += [f"| {e['part']} | {e['position_m']} | {e['rotation_deg']} |" for e in replayed["part_errors"]]
    if ep.source == "dataset":
        lines += ["", f"contact points snapped to canonical points: {snapped}; scans reproduced: {scan_reproduced}"]
    lines += ["", "| scan (group) | taken at sim_time (s) | points | stored | reproduced |", "|---|---|---|---|---|"]
    lines += [f"| {d['group']} | {'unknown' if d['sim_time'] is None else format(d['sim_time'], '.3f')} | "
              f"{d['points']} | {d['stored']} | {d['reproduced']} |" for d in scans]
    if ep.notes:
        lines += ["", *[f"- {n}" for n in ep.notes]]
    return "\n".join(lines)


def _failure_lines(replayed: dict) -> list[str]:
    """What failed and when: the cause at its time, the contacts behind it; then the phases."""
    out = []
    if not replayed["success"]:
        end = next((e["time"] for e in replayed["events"] if e["phase"] == "end"), replayed["sim_seconds"])
        out += ["", f"### Failure: `{replayed['cause']}` at t = {end:.3f} s", "", replayed["detail"] or ""]
        contacts = replayed["failure_contacts"]
        if contacts:
            out += ["", "| t (s) | geom 1 | geom 2 | position (m) | penetration (mm) |", "|---|---|---|---|---|"]
            out += [f"| {c['time']:.3f} | `{c['geom1']}` | `{c['geom2']}` | "
                    f"{', '.join(f'{v:.3f}' for v in c['pos'])} | {-1000 * c['dist']:.2f} |" for c in contacts]
    out += ["", "| t (s) | phase | |", "|---|---|---|"]
    out += [f"| {e['time']:.2f} | {e['phase']} | {e['detail']} |" for e in replayed["events"]]
    return out


class _Nothing:
    """Nothing to close."""

    def close(self) -> None:
        pass
