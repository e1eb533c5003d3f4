"""`vmao-data view`: episodes to Rerun files (replayed deterministically, robots in 3D, video, plots, the
failure), a dataset overview and the first episodes of a cause; every recording read back with Rerun's
own CLI (`rerun rrd verify`, `rerun rrd print`) and dataframe API."""

import json
import re
import shutil
import subprocess

import mujoco
import numpy as np
import pytest
import rerun as rr
from typer.testing import CliRunner

from vmao_data.cli import app
from vmao_data.dataset import open_dataset
from vmao_data.explore import ExploreConfig, explore
from vmao_data.view import ViewConfig, view

RERUN = shutil.which("rerun")
# The .rrd checks need Rerun's own CLI, which rerun-sdk installs: its absence is a failure, not a skip.
assert RERUN is not None, "the rerun CLI (installed with rerun-sdk) is not on PATH"
EXPECTED = {"/world/scan", "/world/contacts/arm0", "/world/contacts/arm1", "/world/object/link_0",
            "/world/object/link_1", "/world/object/link_0/points", "/world/object/link_0/mesh", "/world/arm0/grip",
            "/world/arm0/path", "/world/arm1/path", "/world/goal/link_0", "/world/table", "/world/cameras/scan0",
            "/world/cameras/scan0/rgb", "/world/cameras/scan0/depth", "/world/cameras/scan3", "/outcome",
            # the robots in 3D: links, gripper, fingers, mount
            "/world/arm0/links/robot0_right_l0", "/world/arm0/links/robot0_right_l6",
            "/world/arm0/links/gripper0_l_finger_tip", "/world/arm1/links/gripper1_r_finger",
            "/world/arm1/links/fixed_mount1_pedestal",
            # what happened, and when
            "/events", "/plots/opening/arm0", "/plots/grip_force/arm0/finger1", "/plots/grip_force/arm1/finger2",
            "/plots/goal_distance/link_0", "/plots/goal_rotation/link_1", "/plots/phase"}
FAST = ["--hz", "5", "--video-fps", "1"]  # fewer samples and frames than the defaults: quicker tests


@pytest.fixture(scope="module")
def tiny(catalog_assets, tmp_path_factory):
    """A two-episode dataset tagged v1 (the seed demos themselves), and the id of its quickest episode."""
    path = tmp_path_factory.mktemp("view") / "ds"
    explore(ExploreConfig(dataset=str(path), asset="pliers_b", assets_dir=catalog_assets, successes=50, max_trials=2,
                          batch_size=2, scan_points=256, scan_width=160, scan_height=120))
    ds = open_dataset(str(path))
    ds.tag("v1")
    ids = [int(i) for i in ds.episode_ids()]
    quickest = min(ids, key=lambda i: ds.read(i).wall_seconds)
    return {"path": str(path), "episode": quickest, "record": ds.read(quickest), "snapshot": ds.snapshot_id,
            "causes": {i: ds.read(i).cause for i in ids}}


def _entities(rrd) -> set[str]:
    out = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return set(re.findall(r" - (/\S+) - columns", out.stdout))


def _verify(rrd) -> None:
    out = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr


def _table(rrd, contents: str, recording=None):
    """The rows of ``contents`` over sim_time (log_time dropped: pyarrow cannot convert it without pandas)."""
    rec = recording or rr.dataframe.load_recording(str(rrd))
    t = rec.view(index="sim_time", contents=contents).select().read_all()
    return t.drop([c for c in ("log_time",) if c in t.column_names])


def _points(table, entity: str) -> list[np.ndarray]:
    """Each row's ``Position3D`` of ``entity`` ([n, 3] f4)."""
    return [np.array(row, np.float32) for row in table.column(f"{entity}:Position3D").to_pylist()]


def _seconds(table) -> np.ndarray:
    """[T] the sim_time column in seconds (read as int64 ns: pyarrow's timedelta wants whole microseconds)."""
    import pyarrow as pa

    return np.array(table.column("sim_time").cast(pa.int64()).to_pylist(), float) / 1e9


def _json(result) -> dict:
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout.strip().splitlines()[-1])


def _tiny_checkpoint(path, snapshot_id):
    """A randomly initialised CVAE small enough for a 256-point scan, in the checkpoint format."""
    import torch

    from vmao_model.checkpoint import FORMAT, FORMAT_VERSION, model_config_to_dict
    from vmao_model.cvae import ContactCVAE, ModelConfig

    cfg = ModelConfig(npoints=(64, 16, 4), sa_radius=(0.05, 0.1, 0.2), sa_nsample=(16, 16, 8),
                      sa_mlps=((16, 32), (32, 64), (64, 64)), up_radius=(0.2, 0.1, 0.05), up_nsample=(4, 8, 8),
                      up_mlps=((64,), (64,), (32,)), up_post_mlps=((64,), (64,), (32,)), head_mlp=(32,),
                      posterior_mlp=(32,), latent_dim=4)
    torch.manual_seed(0)
    model = ContactCVAE(cfg)
    torch.save({"format": FORMAT, "format_version": FORMAT_VERSION, "model": "cvae",
                "model_config": model_config_to_dict(cfg), "model_state": model.state_dict(), "step": 0,
                "dataset": {"location": "x", "ref": "v1", "tag": "v1", "snapshot_id": snapshot_id,
                            "config": {"asset": "pliers_b"}}}, path)  # evaluate checks the trained-on asset
    return path


def test_view_dataset_episode_replays_and_writes_a_valid_rrd(tiny, catalog_assets, tmp_path):
    rrd = tmp_path / "episode.rrd"
    ckpt = _tiny_checkpoint(tmp_path / "tiny.pt", tiny["snapshot"])
    out = _json(CliRunner().invoke(app, ["view", "--dataset", f"{tiny['path']}@v1", "--episode", str(tiny["episode"]),
                                         "--assets", str(catalog_assets), "--checkpoint", str(ckpt), "--samples", "3",
                                         "--save", str(rrd), "--json", *FAST]))
    assert out["rrd"] == str(rrd) and out["source"] == "dataset"
    assert out["episode"]["episode_id"] == tiny["episode"] and out["episode"]["ref"] == "v1"
    # the replay is the stored episode: same cause, same final poses, contacts recovered exactly
    assert out["stored_cause"] == tiny["record"].cause
    assert out["replayed_cause"] == out["stored_cause"] and out["cause_matches"] is True
    assert out["replayed"]["final_pose_deviation_m"] < 1e-6
    assert out["contacts_snapped"] == 4 and out["scan_reproduced"] is True
    # one scan per grasp group (sequential, 2 parts): the second re-taken when group 1 starts, after
    # group 0 lifted its part; both are the stored ones bit for bit, the model's map and samples on each
    rec = tiny["record"]
    assert rec.scans_taken == 2 and rec.contact_scan.tolist() == [0, 1]
    assert [(s["group"], s["stored"], s["reproduced"]) for s in out["scans"]] == [(0, True, True), (1, True, True)]
    t1 = out["scans"][1]["sim_time"]
    sim = out["replayed"]["sim_seconds"]
    assert out["scans"][0]["sim_time"] == 0 and min(e["time"] for e in out["replayed"]["events"]
                                                    if e["phase"] == "lift") < t1 < sim
    assert out["probability"]["checkpoint"]["samples"] == [3, 3]
    # 5 samples per simulated second (and the end state), 1 video frame per second (and t = 0)
    assert abs(out["replayed"]["samples"] - (5 * sim + 2)) <= 2, out["replayed"]
    assert abs(out["replayed"]["video_frames"] - (sim + 1)) <= 1, out["replayed"]
    phases = [e["phase"] for e in out["replayed"]["events"]]
    assert phases[0] == "transit" and phases[-1] == "end"
    _verify(rrd)
    logged = _entities(rrd)
    want = EXPECTED | {"/world/probability/finger1", "/world/probability/finger2", "/world/probability/samples",
                       "/video/front", "/video/top"}
    assert want <= logged, sorted(want - logged)
    assert {f"/{e}" for e in out["entities"]} <= logged
    assert not list(tmp_path.glob(".*.tmp"))  # written atomically
    # the meshes are MuJoCo's visual geoms with their colours: Sawyer's links are red, its fingers black
    recording = rr.dataframe.load_recording(str(rrd))
    colors = _table(rrd, "/world/arm0/links/robot0_right_l2", recording).column(
        "/world/arm0/links/robot0_right_l2:Color").to_pylist()[0]
    rgba = np.array(colors, np.uint32)
    red = ((rgba >> 24) & 255).astype(int) - ((rgba >> 8) & 255).astype(int)  # packed 0xRRGGBBAA: R - B
    assert (red > 100).mean() > 0.3, "no red Sawyer link among the logged colours"
    # video frames decode as 320 x 240 JPEG images over sim_time
    frames = _table(rrd, "/video/front", recording)
    blob = next(c for c in frames.column_names if c.endswith(":Blob"))
    jpeg = bytes([b for b in frames.column(blob).to_pylist() if b][0][0])
    assert jpeg[:2] == b"\xff\xd8"
    # world/scan holds scan g from the start of group g: sim_time 0 and t1, timeline `scan` 0 and 1
    scans = _table(rrd, "/world/scan", recording)
    np.testing.assert_allclose(_seconds(scans), [0.0, t1], atol=1e-6)
    assert recording.view(index="scan", contents="/world/scan").select().read_all().column("scan").to_pylist() == [0, 1]
    for g, xyz in enumerate(_points(scans, "/world/scan")):
        np.testing.assert_array_equal(xyz, rec.scan_xyz[g])
    assert np.abs(rec.scan_xyz[1] - rec.scan_xyz[0]).max() > 0.01  # the lifted part moved between the scans
    for k in range(2):  # each arm's contacts from the start of its scan's group, where the dataset stored them
        table = _table(rrd, f"/world/contacts/arm{k}", recording)
        np.testing.assert_allclose(_seconds(table), [[0.0, t1][rec.contact_scan[k]]], atol=1e-6)
        np.testing.assert_allclose(_points(table, f"/world/contacts/arm{k}")[0], rec.contact_points[k], atol=1e-6)
    for entity in ("/world/probability/finger1", "/world/probability/samples"):
        np.testing.assert_allclose(_seconds(_table(rrd, entity, recording)), [0.0, t1], atol=1e-6, err_msg=entity)


def test_view_replays_a_perturbed_episode_exactly(catalog_assets, tmp_path):
    """Trial 3 perturbs a seed demo (pliers_b has 3 demo tuples): one finger of each pair on a
    canonical point, the other at a 1 um-rounded offset from it; both come back exactly from the
    stored float32 points, so the replay ends where the explorer's episode ended, bit for bit."""
    path = tmp_path / "ds"
    explore(ExploreConfig(dataset=str(path), asset="pliers_b", assets_dir=catalog_assets, successes=50, max_trials=4,
                          batch_size=4, scan_points=256, scan_width=160, scan_height=120))
    out = view(ViewConfig(dataset=str(path), episode=3, assets_dir=catalog_assets, save=tmp_path / "p.rrd", hz=5,
                          video_fps=0, cameras=False))
    assert out.contacts_snapped == 4 and out.cause_matches is True
    assert out.replayed["final_pose_deviation_m"] == 0.0


def test_view_version1_dataset_episode(tiny, catalog_assets, tmp_path):
    """A version-1 dataset (one scan, of the initial state; contacts there): read as G = 1, the replay is the
    episode, the stored scan is reproduced and the replay's scan before group 1 is logged as the viewer's own."""
    import dataclasses

    from vmao_data.dataset import create_dataset

    rec = tiny["record"]
    exact = view(ViewConfig(dataset=tiny["path"], episode=tiny["episode"], assets_dir=catalog_assets,
                            save=tmp_path / "quick.rrd", replay=False, cameras=False))
    old = dataclasses.replace(rec, scan_xyz=rec.scan_xyz[0], scan_rgb=rec.scan_rgb[0], scan_part=rec.scan_part[0],
                              contact_points=np.array(exact.contacts_world, np.float32))  # at the initial state
    path = tmp_path / "v1"
    create_dataset(path, open_dataset(tiny["path"]).config, schema_version=1).append([old])
    assert open_dataset(str(path)).schema_version == 1
    out = view(ViewConfig(dataset=str(path), episode=tiny["episode"], assets_dir=catalog_assets,
                          save=tmp_path / "v1.rrd", hz=5, video_fps=0, cameras=False))
    assert out.cause_matches is True and out.contacts_snapped == 4 and out.scan_reproduced is True
    assert [(s["stored"], s["reproduced"]) for s in out.scans] == [(True, True), (False, None)]
    _verify(tmp_path / "v1.rrd")
    scans = _table(tmp_path / "v1.rrd", "/world/scan")
    np.testing.assert_array_equal(_points(scans, "/world/scan")[1], rec.scan_xyz[1])  # the same scan v2 stores


COLLIDE = {"arm_clearance": -0.1}  # the planner lets the arms come 10 cm into each other


def _collision_run_file(folder, catalog_assets):
    """A run file (the evaluator's format) whose episode drives the arms into each other: the seed demos'
    first tuple in the scene of exploration trial 0 (seed 0), in arm order as the explorer assigns it, both
    arms at once (parallel) with the planner told to let the arms come 10 cm into each other
    (``arm_clearance`` -0.1, an episode override the run file carries): the grippers' bases meet."""
    from vmao_data.control import ContactTuple, assign_arms
    from vmao_data.explore import demo_pool, trial_seed
    from vmao_data.scene import SceneConfig, build_scene

    seed = trial_seed(0, 0)
    scene = build_scene(SceneConfig(asset="pliers_b", assets_dir=catalog_assets, robot="sawyer", seed=seed))
    tuple_ = demo_pool(scene.asset)[0]
    contacts = assign_arms(scene, [ContactTuple(p, f1, f2) for p, (f1, f2) in enumerate(tuple_)])
    cell = folder / "episodes" / "sawyer__demo__sequential__pliers_b"
    cell.mkdir(parents=True)
    run = {"asset": "pliers_b", "robot": "sawyer", "arms": 2, "order": "parallel", "seed": seed,
           "episode": COLLIDE,
           "contacts": [{"part": scene.part_names[c.part], "finger1": c.finger1.tolist(),
                         "finger2": c.finger2.tolist()} for c in contacts],
           "outcome": {"success": False, "cause": "arms_collided", "detail": "built to collide"},
           "scan": {"width": 160, "height": 120, "n_points": 256}}
    (cell / "run_0000.json").write_text(json.dumps(run))
    return scene, contacts


class _Poses:
    """An episode observer: MuJoCo's own body poses (mj_forward on a copy of the state) after every period."""

    def __init__(self, m):
        self.m, self.copy, self.poses = m, mujoco.MjData(m), {}

    def on_period(self, sim):
        self.copy.qpos[:], self.copy.qvel[:] = sim.d.qpos, sim.d.qvel
        mujoco.mj_forward(self.m, self.copy)
        self.poses[sim.d.time] = (self.copy.xpos.copy(), self.copy.xquat.copy())

    def at(self, t: float):
        """The poses logged nearest to ``t`` (recordings keep times in whole nanoseconds)."""
        key = min(self.poses, key=lambda x: abs(x - t))
        assert abs(key - t) < 1e-6, (key, t)
        return self.poses[key]

    def on_event(self, time, phase, detail):
        pass


def test_view_collision_shows_the_links_that_touched_and_when(catalog_assets, tmp_path):
    """An episode built to collide: the recording's arm link transforms are MuJoCo's body poses at the logged
    times, the colliding geom pair is logged at the time of the collision, and the outcome names it."""
    from vmao_data.control import EpisodeConfig, run_episode

    folder = tmp_path / "eval"
    scene, contacts = _collision_run_file(folder, catalog_assets)
    rrd = tmp_path / "collision.rrd"
    out = _json(CliRunner().invoke(app, ["view", "--evaluation", str(folder), "--run", "0", "--assets",
                                         str(catalog_assets), "--save", str(rrd), "--json", "--video-fps", "0",
                                         "--mesh-voxel", "0"]))
    assert out["replayed_cause"] == "arms_collided", out["replayed"]["detail"]
    failure = out["replayed"]["failure_contacts"]
    assert failure, "an arms_collided outcome without the contacts behind it"
    t_fail, pair = failure[0]["time"], {failure[0]["geom1"], failure[0]["geom2"]}
    m = scene.model
    owners = {name: int(m.geom_bodyid[m.geom(name).id]) for name in pair}
    arms = {name: next(k for k, a in enumerate(scene.arms) if name.startswith((a.prefix, f"gripper{k}_",
                                                                                 f"fixed_mount{k}_")))
            for name in pair}
    assert sorted(arms.values()) == [0, 1], f"the colliding pair {pair} is not one geom of each arm"
    _verify(rrd)
    recording = rr.dataframe.load_recording(str(rrd))

    # 1. arm link transforms = MuJoCo's body poses at the logged times
    reference = _Poses(m)
    again = run_episode(scene, contacts, EpisodeConfig(order="parallel", seed=json.loads(
        next(folder.glob("episodes/*/run_0000.json")).read_text())["seed"], **COLLIDE), observer=reference)
    assert again.cause == "arms_collided"
    checked = 0
    for k in range(2):
        table = _table(rrd, f"/world/arm{k}/links/**", recording)
        times = _seconds(table)
        for col in (c for c in table.column_names if c.endswith(":Translation3D")):
            body = m.body(col.split("/")[-1].split(":")[0]).id
            if m.body_weldid[body] == 0:
                continue  # welded to the world: one static pose
            quats = table.column(col.replace("Translation3D", "RotationQuat")).to_pylist()
            for t, xyz, q in zip(times, table.column(col).to_pylist(), quats):
                if xyz is None or t == 0:
                    continue  # t = 0: the initial state, before the first period
                xpos, xquat = reference.at(t)
                np.testing.assert_allclose(xyz[0], xpos[body], atol=1e-6)
                q = np.array(q[0])[[3, 0, 1, 2]]  # xyzw -> MuJoCo's wxyz
                assert min(np.abs(q - xquat[body]).max(), np.abs(q + xquat[body]).max()) < 1e-6
                checked += 1
    assert checked > 500, checked  # links x logged times
    assert np.abs(times - t_fail).min() < 1e-6  # the state at the failure is logged

    # ... and each link's mesh is its MuJoCo visual geoms (exact with --mesh-voxel 0), in the body frame
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    for body_name in ("robot0_right_l4", "gripper1_gripper_base", "gripper0_l_finger_tip"):
        body = m.body(body_name).id
        k = 0 if body_name.startswith(("robot0", "gripper0")) else 1
        logged = recording.view(index="log_tick", contents=f"/world/arm{k}/links/{body_name}").select_static() \
            .read_all().to_pydict()
        V = np.array(logged[f"/world/arm{k}/links/{body_name}:Position3D"][0])
        F = np.array(logged[f"/world/arm{k}/links/{body_name}:TriangleIndices"][0])
        geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body and m.geom_group[g] == 1]
        assert len(F) == sum(int(m.mesh_facenum[m.geom_dataid[g]]) for g in geoms), body_name
        ref = np.concatenate([Rotation.from_quat(m.geom_quat[g], scalar_first=True).apply(
            m.mesh_vert[m.mesh_vertadr[m.geom_dataid[g]]:][:m.mesh_vertnum[m.geom_dataid[g]]]) + m.geom_pos[g]
            for g in geoms])
        assert cKDTree(ref).query(V)[0].max() < 1e-6 and cKDTree(V).query(ref)[0].max() < 1e-6, body_name

    # 2. the colliding geom pair, where and when it touched
    table = _table(rrd, "/world/failure/contacts", recording)
    np.testing.assert_allclose(_seconds(table), [t_fail], atol=1e-6)
    fc = table.drop(["sim_time"]).to_pydict()
    assert {fc["/world/failure/contacts:geom1"][0][0], fc["/world/failure/contacts:geom2"][0][0]} == pair
    np.testing.assert_allclose(fc["/world/failure/contacts:Position3D"][0][0], failure[0]["pos"], atol=1e-6)
    assert fc["/world/failure/contacts:penetration_m"][0][0] == pytest.approx(-failure[0]["dist"])
    for name, body in owners.items():  # the two collision geoms drawn under their bodies, at that time
        entity = f"/world/arm{arms[name]}/links/{m.body(body).name}/collision/{name}"
        np.testing.assert_allclose(_seconds(_table(rrd, entity, recording))[:1], [t_fail], atol=1e-6, err_msg=entity)
    table = _table(rrd, "/events", recording)
    events = table.drop(["sim_time"]).to_pydict()
    errors = [(t, x[0]) for t, x, lv in zip(_seconds(table), events["/events:Text"], events["/events:TextLogLevel"])
              if lv[0] == "ERROR"]
    assert any(abs(t - t_fail) < 1e-6 and all(g in x for g in pair) for t, x in errors), errors
    # 3. the outcome says which and when
    text = recording.view(index="log_tick", contents="/outcome").select_static().read_all() \
        .column("/outcome:Text").to_pylist()[0][0]
    assert "Failure: `arms_collided`" in text and f"t = {t_fail:.3f} s" in text
    assert all(f"`{g}`" in text for g in pair)


def test_view_evaluation_run_with_probability_map(tiny, catalog_assets, tmp_path):
    """A run file as the evaluator writes it: contacts in the part frame, outcome, probability npz. Its
    stored cause is deliberately wrong: the difference is reported, not hidden."""
    rec = tiny["record"]
    # the dataset episode's exact part-frame contacts, as `view` recovers them (no replay: quick)
    exact = view(ViewConfig(dataset=tiny["path"], episode=tiny["episode"], assets_dir=catalog_assets,
                            save=tmp_path / "quick.rrd", replay=False, cameras=False))
    assert exact.replayed is None and exact.cause_matches is None and exact.contacts_snapped == 4
    # without a replay the stored scans are still logged; only the first can be compared, and group 1's start
    # is unknown: its scan is on the timeline `scan` alone
    assert [(s["sim_time"], s["reproduced"]) for s in exact.scans] == [(0.0, True), (None, None)]
    assert exact.scan_reproduced is True
    _verify(tmp_path / "quick.rrd")
    quick = rr.dataframe.load_recording(str(tmp_path / "quick.rrd"))
    assert quick.view(index="scan", contents="/world/scan").select().read_all().column("scan").to_pylist() == [0, 1]
    np.testing.assert_allclose(_seconds(_table(None, "/world/scan", quick)), [0.0])
    folder = tmp_path / "eval"
    cell = folder / "episodes" / "sawyer__cvae__sequential__pliers_b"  # the evaluator's layout
    cell.mkdir(parents=True)
    # the evaluator's npz: one scan per group reached, [G, N, ...]; each contact names the scan it was drawn on
    G, N = int(rec.scans_taken), rec.scan_xyz.shape[1]
    probs = np.random.default_rng(0).uniform(size=(G, N, 2)).astype(np.float32)
    np.savez(cell / "run_0003.npz", probability=probs, xyz=rec.scan_xyz[:G], rgb=rec.scan_rgb[:G])
    wrong = "timeout" if rec.cause != "timeout" else "no_path"
    run = {"asset": "pliers_b", "robot": "sawyer", "arms": 2, "order": "sequential", "seed": int(rec.seed),
           "contacts": [{**c, "scan": int(g)} for c, g in zip(exact.contacts, rec.contact_scan)],
           "outcome": {"success": False, "cause": wrong, "detail": "x"},
           "probability": "run_0003.npz", "scan": {"width": 160, "height": 120, "n_points": 256}}
    (cell / "run_0003.json").write_text(json.dumps(run))
    rrd = tmp_path / "run.rrd"
    ckpt = _tiny_checkpoint(tmp_path / "tiny.pt", tiny["snapshot"])
    out = _json(CliRunner().invoke(app, ["view", "--evaluation", str(folder), "--run", "3", "--assets",
                                         str(catalog_assets), "--checkpoint", str(ckpt), "--save", str(rrd), "--json",
                                         "--video-fps", "0"]))
    assert out["source"] == "evaluation" and out["episode"]["file"] == str(cell / "run_0003.json")
    assert out["stored_cause"] == wrong and out["replayed_cause"] == rec.cause and out["cause_matches"] is False
    assert any("REPLAY DIFFERS" in n for n in out["notes"])
    assert out["scan_reproduced"] is True and [s["reproduced"] for s in out["scans"]] == [True, True]
    # the stored map, and the checkpoint's beside it, on each scan
    assert out["probability"]["stored"]["entity"] == "world/probability"
    assert out["probability"]["checkpoint"]["entity"] == "world/probability/checkpoint"
    assert out["probability"]["checkpoint"]["samples"] == [8, 8]
    _verify(rrd)
    want = EXPECTED | {"/world/probability/finger1", "/world/probability/finger2",
                       "/world/probability/checkpoint/finger1", "/world/probability/checkpoint/samples"}
    assert want <= _entities(rrd)
    recording = rr.dataframe.load_recording(str(rrd))
    maps = _table(rrd, "/world/probability/finger1", recording)
    np.testing.assert_allclose(_seconds(maps), [0.0, out["scans"][1]["sim_time"]], atol=1e-6)
    for g, (xyz, p) in enumerate(zip(_points(maps, "/world/probability/finger1"),
                                     maps.column("/world/probability/finger1:probability").to_pylist())):
        np.testing.assert_array_equal(xyz, rec.scan_xyz[g])
        np.testing.assert_array_equal(np.array(p, np.float32), probs[g, :, 0])
    text = recording.view(index="log_tick", contents="/outcome").select_static() \
        .read_all().column("/outcome:Text").to_pylist()[0][0]
    assert "the replay differs" in text and wrong in text

    # one scan without the G axis ([N, 3], as evaluate.py wrote before): G = 1, arms on their group's scan
    np.savez(cell / "run_0006.npz", probability=probs[0], xyz=rec.scan_xyz[0], rgb=rec.scan_rgb[0])
    (cell / "run_0006.json").write_text(json.dumps({**run, "contacts": exact.contacts, "probability": "run_0006.npz"}))
    one = view(ViewConfig(evaluation=folder, run=6, assets_dir=catalog_assets, save=tmp_path / "one.rrd",
                          replay=False, cameras=False))
    assert [(s["sim_time"], s["reproduced"]) for s in one.scans] == [(0.0, True)] and one.scan_reproduced is True
    np.savez(cell / "run_0007.npz", probability=probs[0], xyz=rec.scan_xyz[:G], rgb=rec.scan_rgb[:G])
    (cell / "run_0007.json").write_text(json.dumps({**run, "probability": "run_0007.npz"}))
    # a later group's tuple drawn on its own scan: the replay starts from the one anticipated on the first
    # scan and swaps the drawn one in before that group plans; what is reported is what was executed
    later = int(np.flatnonzero(np.asarray(rec.contact_scan) == 1)[0])
    moved = [dict(c) for c in run["contacts"]]
    moved[later]["anticipated"] = {k: [v + 0.003 for v in moved[later][k]] for k in ("finger1", "finger2")}
    (cell / "run_0008.json").write_text(json.dumps({**run, "contacts": moved}))
    swapped = view(ViewConfig(evaluation=folder, run=8, assets_dir=catalog_assets, save=tmp_path / "swap.rrd",
                              cameras=False, video_fps=0.0))
    assert swapped.contacts[later] == exact.contacts[later] and swapped.replayed["cause"] == rec.cause
    moved[later]["anticipated"] = {"finger1": [0.0, 1.0]}
    (cell / "run_0010.json").write_text(json.dumps({**run, "contacts": moved}))

    # a run that is not there, a malformed run file, a run in two cells: exit 2, one line, no recording
    (cell / "run_0004.json").write_text("{not json")
    (cell / "run_0005.json").write_text(json.dumps({**run, "contacts": run["contacts"][:1]}))
    other = folder / "episodes" / "panda__cvae__sequential__pliers_b"
    other.mkdir()
    (other / "run_0003.json").write_text(json.dumps(run))
    for args, message in ((["--run", "9"], "no run 9 in evaluation"), (["--run", "4"], "not valid JSON"),
                          (["--run", "3"], "pick one with --cell"),
                          (["--run", "5"], "1 contact tuples for 2 arms"),
                          (["--run", "7"], "expected probability [G, N, 2]"),
                          (["--run", "10"], f"contacts[{later}].anticipated needs 'finger1', 'finger2'"),
                          (["--run", "3", "--cell", "nope"], "no run 3 in cell 'nope'")):
        bad = tmp_path / "bad.rrd"
        r = CliRunner().invoke(app, ["view", "--evaluation", str(folder), *args, "--save", str(bad),
                                     "--assets", str(catalog_assets)])
        assert r.exit_code == 2 and message in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1 and not bad.exists()
    r = CliRunner().invoke(app, ["view", "--evaluation", str(cell), "--run", "4"])  # DIR may be the cell itself
    assert r.exit_code == 2 and f"{cell / 'run_0004.json'}: not valid JSON" in r.output, r.output


def test_view_dataset_overview_holds_one_point_per_executed_tuple(tiny, catalog_assets, tmp_path):
    from vmao_data.dataset import CAUSES

    rrd = tmp_path / "overview.rrd"
    out = _json(CliRunner().invoke(app, ["view", "--dataset", f"{tiny['path']}@v1", "--assets", str(catalog_assets),
                                         "--save", str(rrd), "--json"]))
    causes = tiny["causes"]
    assert out["episodes"] == len(causes) and out["rrd"] == str(rrd)
    assert out["causes"] == {c: sum(v == c for v in causes.values()) for c in CAUSES}
    # both trials execute the seed demos themselves: no perturbation
    assert out["perturbation"] == [{"lo_mm": 0.0, "hi_mm": 5.0, "episodes": 2,
                                    "successes": sum(v == "success" for v in causes.values()),
                                    "rate": round(sum(v == "success" for v in causes.values()) / 2, 4)}]
    _verify(rrd)
    recording = rr.dataframe.load_recording(str(rrd))

    def static(entity, component):
        return recording.view(index="log_tick", contents=entity).select_static().read_all() \
            .column(f"{entity}:{component}").to_pylist()[0]

    from scipy.spatial.transform import Rotation

    from vmao_data.assets import load_asset
    from vmao_data.scan import CanonicalCloud
    from vmao_data.view.overview import canonical_part_poses

    ds = open_dataset(f"{tiny['path']}@v1")
    info = load_asset(catalog_assets, "pliers_b")
    canon = canonical_part_poses(info)  # [P, 4, 4] object frame, home joints
    cloud = CanonicalCloud.load(info).world(canon)
    for arm in range(2):
        for finger in (1, 2):
            entity = f"/overview/contacts/arm{arm}/finger{finger}"
            points = np.array(static(entity, "Position3D"))
            assert len(points) == len(causes), entity  # one point per executed tuple
            assert static(entity, "episode_id") == sorted(causes)
            assert static(entity, "cause") == [causes[i] for i in sorted(causes)]
            for j, i in enumerate(sorted(causes)):  # the stored world point, through its part at its scan,
                r = ds.read(i)                      # onto the object
                part = int(r.contact_part[arm])
                pose = r.scan_part_poses[r.contact_scan[arm], part]
                local = Rotation.from_quat(pose[3:], scalar_first=True).inv().apply(
                    r.contact_points[arm, finger - 1].astype(np.float64) - pose[:3])
                np.testing.assert_allclose(points[j], canon[part, :3, :3] @ local + canon[part, :3, 3], atol=1e-6)
            # on the object's canonical cloud (the seed demos sit on the collision hulls, ~1 mm off it)
            assert np.linalg.norm(cloud[None] - points[:, None], axis=2).min(axis=1).max() < 0.003
        assert len(static(f"/overview/contacts/arm{arm}/pairs", "LineStrip3D")) == len(causes)
    assert static("/overview/causes", "TensorData") is not None


def test_view_first_episodes_of_a_cause_one_recording_each(tiny, catalog_assets, tmp_path):
    cause = tiny["causes"][max(tiny["causes"])]  # the cause of the last episode
    ids = [i for i, c in sorted(tiny["causes"].items()) if c == cause]
    rrd = tmp_path / "cause.rrd"
    out = _json(CliRunner().invoke(app, ["view", "--dataset", f"{tiny['path']}@v1", "--cause", cause, "--first", "1",
                                         "--assets", str(catalog_assets), "--save", str(rrd), "--json",
                                         "--video-fps", "0", "--hz", "5"]))
    assert out["episodes"] == ids[:1] and out["cause"] == cause
    assert [r["replayed_cause"] for r in out["results"]] == [cause]
    _verify(rrd)
    archive = rr.dataframe.load_archive(str(rrd))
    assert [r.recording_id() for r in archive.all_recordings()] == [f"episode-{i}" for i in ids[:1]]
    assert not list(tmp_path.glob(".*"))  # parts and the temporary file are gone
    for args, message in ((["--cause", "nope"], "unknown cause 'nope'"),
                          (["--cause", "timeout"], "no episode of cause 'timeout'"),
                          (["--cause", cause, "--first", "0"], "--first must be >= 1"),
                          (["--cause", cause, "--episode", "0"], "--cause takes --dataset")):
        bad = tmp_path / "bad.rrd"
        r = CliRunner().invoke(app, ["view", "--dataset", f"{tiny['path']}@v1", *args, "--save", str(bad),
                                     "--assets", str(catalog_assets)])
        assert r.exit_code == 2 and message in r.output, r.output
        assert not bad.exists()


@pytest.mark.parametrize("args,message", [
    (["--dataset", "{ds}", "--episode", "999"], "episode 999 is not in dataset"),
    (["--dataset", "{ds}@nope", "--episode", "0"], "unknown tag 'nope'"),
    (["--dataset", "{ds}@nope"], "unknown tag 'nope'"),
    (["--dataset", "{ds}", "--episode", "0", "--evaluation", "{tmp}"], "exactly one source"),
    ([], "exactly one source"),
    (["--dataset", "{tmp}/missing", "--episode", "0"], "no dataset at"),
    (["--dataset", "{tmp}/missing"], "no dataset at"),
    (["--dataset", "{ds}", "--episode", "0", "--save", "{tmp}/no/such/dir/x.rrd"], "does not exist"),
    (["--dataset", "{ds}", "--save", "{tmp}/no/such/dir/x.rrd"], "does not exist"),
    (["--dataset", "{ds}", "--episode", "0", "--hz", "0"], "--hz must be positive"),
    (["--dataset", "{ds}", "--episode", "0", "--video-fps", "-1"], "--video-fps must be >= 0"),
    (["--dataset", "{ds}", "--episode", "0", "--video-views", "front,side"], "unknown video view 'side'"),
    (["--dataset", "{ds}", "--episode", "0", "--mesh-voxel", "-0.1"], "--mesh-voxel must be >= 0"),
])
def test_view_bad_input_is_one_line_exit_2(tiny, tmp_path, args, message):
    args = [a.replace("{ds}", tiny["path"]).replace("{tmp}", str(tmp_path)) for a in args]
    rrd = tmp_path / "out.rrd"
    if "--save" not in args:
        args += ["--save", str(rrd)]
    r = CliRunner().invoke(app, ["view", *args])
    assert r.exit_code == 2, r.output
    assert message in r.output and r.output.strip().startswith("error:"), r.output
    assert len(r.output.strip().splitlines()) == 1, r.output
    assert not rrd.exists()


def test_view_replays_a_run_the_evaluator_wrote(tiny, catalog_assets, tmp_path):
    """The real evaluator's run file and npz (format drift between the two is caught here)."""
    from vmao_data.evaluate import EvaluateConfig, evaluate

    ckpt = _tiny_checkpoint(tmp_path / "tiny.pt", tiny["snapshot"])
    out = tmp_path / "evaluation"
    evaluate(EvaluateConfig(checkpoint=ckpt, asset="pliers_b", out=out, assets_dir=catalog_assets, runs=1,
                            attempts=1, perception="oracle", scan_points=256, scan_width=160, scan_height=120))
    stored = json.loads(next((out / "episodes").glob("*/run_0000.json")).read_text())
    rrd = tmp_path / "run0.rrd"
    res = _json(CliRunner().invoke(app, ["view", "--evaluation", str(out), "--run", "0", "--assets",
                                         str(catalog_assets), "--save", str(rrd), "--json", "--video-fps", "0"]))
    assert res["stored_cause"] == stored["outcome"]["cause"]
    assert res["replayed_cause"] == res["stored_cause"] and res["cause_matches"] is True
    assert res["scan_reproduced"] is True  # scan settings recovered from the evaluation's manifest
    assert len(res["scans"]) == stored["scans"]  # every scan the run took, re-taken in the replay
    _verify(rrd)
    assert EXPECTED | {"/world/probability/finger1", "/world/probability/finger2"} <= _entities(rrd)


def test_view_replays_an_estimated_perception_run_with_its_perception(tiny, catalog_assets, tmp_path):
    """A run the controller made on ICP estimates is replayed on the same estimates: the same cause
    and the stored scans (mesh points at the estimated poses) re-taken bit for bit."""
    from vmao_data.evaluate import EvaluateConfig, evaluate

    ckpt = _tiny_checkpoint(tmp_path / "tiny.pt", tiny["snapshot"])
    out = tmp_path / "evaluation"
    evaluate(EvaluateConfig(checkpoint=ckpt, asset="pliers_b", out=out, assets_dir=catalog_assets, runs=1,
                            attempts=1, perception="estimated", scan_points=512, scan_width=240, scan_height=180))
    stored = json.loads(next((out / "episodes").glob("*__estimated/run_0000.json")).read_text())
    assert stored["perception"] == "estimated"
    res = _json(CliRunner().invoke(app, ["view", "--evaluation", str(out), "--run", "0", "--assets",
                                         str(catalog_assets), "--save", str(tmp_path / "run0.rrd"), "--json",
                                         "--video-fps", "0"]))
    assert res["replayed_cause"] == res["stored_cause"] == stored["outcome"]["cause"] and res["cause_matches"]
    assert res["scan_reproduced"] is True and len(res["scans"]) == stored["scans"]
