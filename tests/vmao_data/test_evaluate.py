"""Closed-loop evaluation: every table number comes from executed, recorded episodes."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from vmao_data.cli import app
from vmao_data.evaluate import EvaluateConfig, evaluate, wilson_interval
from demo_dataset import demo_dataset
from vmao_model.cvae import ModelConfig
from vmao_model.train import TrainConfig, train

TINY = ModelConfig(npoints=(64, 16, 4), sa_radius=(0.1, 0.25, 0.6), sa_nsample=(16, 16, 8),
                   sa_mlps=((16, 32), (32, 64), (64, 64)), up_radius=(0.6, 0.25, 0.1), up_nsample=(4, 8, 8),
                   up_mlps=((64,), (64,), (32,)), up_post_mlps=((64,), (64,), (32,)), head_mlp=(32,),
                   posterior_mlp=(32,), latent_dim=4)
N = 256


@pytest.fixture(scope="module")
def checkpoint(catalog_assets, tmp_path_factory):
    """A tiny model trained on real scans labelled with the seed demos (Algorithm 1's T <- D)."""
    root = tmp_path_factory.mktemp("eval")
    dataset = demo_dataset(root / "demos", catalog_assets, n=N)
    result = train(TrainConfig(dataset=dataset, out=root / "run", model="cvae", steps=10,
                               batch=2, model_config=TINY, rerun=False, val_fraction=0.25))
    return result.checkpoint


def test_wilson_interval():
    lo, hi = wilson_interval(45, 50)
    assert lo == pytest.approx(0.7864, abs=1e-3) and hi == pytest.approx(0.9565, abs=1e-3)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)


def test_table_counts_match_recorded_outcomes(catalog_assets, checkpoint, tmp_path):
    out = tmp_path / "evaluation"
    r = evaluate(EvaluateConfig(checkpoint=checkpoint, asset="pliers_b", out=out, assets_dir=catalog_assets,
                                runs=2, attempts=2, perception="oracle", scan_points=N, scan_width=160,
                                scan_height=120))
    rows = pq.read_table(r.cell_parquet).to_pylist()
    episodes = sorted((out / "episodes" / r.cell).glob("run_*.json"))
    assert len(rows) == len(episodes) == 2
    recorded = [json.loads(p.read_text())["outcome"] for p in episodes]
    assert [row["cause"] for row in rows] == [e["cause"] for e in recorded]
    assert r.successes == sum(e["success"] for e in recorded) == sum(row["success"] for row in rows)
    assert sum(r.causes.values()) == 2
    assert r.cell == "sawyer__cvae__sequential__pliers_b__oracle"
    assert {row["perception"] for row in rows} == {"oracle"} and {row["max_pose_estimate_error_m"] for row in rows} == {0.0}
    table = (out / "table.md").read_text()
    assert "| sawyer | V-MAO | sequential | oracle |" in table and "Perception: oracle (" in table
    assert f"{100 * r.successes / 2:.1f} [" in table and "(n=2)" in table
    first = json.loads(episodes[0].read_text())
    assert len(first["contacts"]) == 2 and first["attempts"] >= 1
    z = np.load(out / "episodes" / r.cell / first["probability"])
    s = first["scans"]  # one per grasp group the run reached (sequential: 1 or 2)
    assert s in (1, 2) and z["xyz"].shape == (s, N, 3) and z["part"].shape == (s, N)
    assert z["probability"].shape == (s, N, 2) and ((0 <= z["probability"]) & (z["probability"] <= 1)).all()
    assert sorted(c["scan"] for c in first["contacts"]) == list(range(s)) + [0] * (2 - s)


def test_evaluate_cli_bad_input(catalog_assets, checkpoint, tmp_path):
    res = CliRunner().invoke(app, ["evaluate", "--checkpoint", str(checkpoint), "--asset", "pliers_b", "--runs", "0",
                                   "--out", str(tmp_path / "e"), "--assets", str(catalog_assets)])
    assert res.exit_code == 2 and "--runs must be at least 1" in res.output
    res = CliRunner().invoke(app, ["evaluate", "--checkpoint", str(tmp_path / "nope.pt"), "--asset", "pliers_b",
                                   "--out", str(tmp_path / "e"), "--assets", str(catalog_assets)])
    assert res.exit_code == 2 and "nope.pt" in res.output


def test_evaluate_refuses_zero_attempts_and_another_asset(catalog_assets, checkpoint, tmp_path):
    res = CliRunner().invoke(app, ["evaluate", "--checkpoint", str(checkpoint), "--asset", "pliers_b", "--attempts",
                                   "0", "--out", str(tmp_path / "e"), "--assets", str(catalog_assets)])
    assert res.exit_code == 2 and "--attempts must be at least 1" in res.output
    res = CliRunner().invoke(app, ["evaluate", "--checkpoint", str(checkpoint), "--asset", "laptop_c", "--runs", "1",
                                   "--out", str(tmp_path / "e"), "--assets", str(catalog_assets)])
    assert res.exit_code == 2 and "trained on asset 'pliers_b'" in res.output and "'laptop_c'" in res.output
    assert not (tmp_path / "e" / "cells").exists()  # refused before any run


def _cell(out, name, checkpoint, sha, asset="pliers_b", trained_on="pliers_b", method="V-MAO", wins=(True, False),
          mode="estimated", order="sequential", robot="sawyer"):
    import pyarrow as pa

    (out / "cells").mkdir(parents=True, exist_ok=True)
    perception = {} if mode is None else {"perception": mode.split("-")[0], "perception_mode": mode,
                                          "depth_noise_m": 0.002 if "depth" in mode else 0.0}
    rows = [{"run": i, "success": w, "cause": "success" if w else "no_path", "robot": robot, "method": method,
             "order": order, "asset": asset, "checkpoint": str(checkpoint), "checkpoint_step": 10,
             "trained_on": trained_on, "snapshot_id": "SNAP", **perception,
             **({} if sha is None else {"checkpoint_sha256": sha})}
            for i, w in enumerate(wins)]
    pq.write_table(pa.Table.from_pylist(rows), out / "cells" / f"{name}.parquet")


def test_write_table_leaves_out_stale_cells_and_names_them(tmp_path):
    from vmao_data.evaluate import write_table
    from vmao_data.manifest import sha256_file

    out = tmp_path / "evaluation"
    current, retrained, other = tmp_path / "cvae.pt", tmp_path / "retrained.pt", tmp_path / "top1.pt"
    for p in (current, retrained, other):
        p.write_bytes(p.name.encode())
    _cell(out, "sawyer__cvae__sequential__pliers_b", current, sha256_file(current), wins=(True, True, False))
    _cell(out, "sawyer__top1__sequential__pliers_b", other, sha256_file(other), method="Top-1 Point", wins=(False,))
    old_sha = sha256_file(retrained)
    retrained.write_bytes(b"weights of a later training run")
    _cell(out, "sawyer__cvae__sequential__laptop_c", retrained, old_sha, asset="laptop_c", trained_on="laptop_c")
    _cell(out, "sawyer__cvae__parallel__pliers_b", tmp_path / "gone.pt", "0" * 64)
    _cell(out, "sawyer__cvae__sequential__pliers_a", current, sha256_file(current), asset="pliers_a")
    _cell(out, "sawyer__cvae__parallel__pliers_a", current, None, asset="pliers_a", trained_on="pliers_a")
    _cell(out, "sawyer__cvae__sequential__pliers_b__oracle", current, sha256_file(current), wins=(True,), mode="oracle")
    _cell(out, "sawyer__cvae__sequential__pliers_b__estimated-depth2mm", current, sha256_file(current), wins=(False,),
          mode="estimated-depth2mm")
    _cell(out, "sawyer__top1__parallel__pliers_b__old", other, sha256_file(other), mode=None)
    md, csv, stale = write_table(out)
    assert sorted(stale) == ["sawyer__cvae__parallel__pliers_a", "sawyer__cvae__parallel__pliers_b",
                             "sawyer__cvae__sequential__laptop_c", "sawyer__cvae__sequential__pliers_a",
                             "sawyer__top1__parallel__pliers_b__old"]
    table = md.read_text()
    header = next(line for line in table.splitlines() if line.startswith("| robot"))
    assert header == "| robot | method | grasp order | perception | pliers_b |"  # no column for stale-only assets
    assert "Perception: estimated, estimated-depth2mm, oracle (" in table
    # each perception mode its own row, never merged into another's
    assert "| sawyer | V-MAO | sequential | estimated | 66.7 [" in table and "(n=3)" in table
    assert "| sawyer | V-MAO | sequential | oracle | 100.0 [" in table
    assert "| sawyer | V-MAO | sequential | estimated-depth2mm | 0.0 [" in table
    assert "| sawyer | Top-1 Point | sequential | estimated | 0.0 [" in table
    assert "parallel |" not in table.split("Checkpoints")[0]
    assert "has changed since it was evaluated" in table and "no longer exists" in table
    assert "trained on 'pliers_b', not on 'pliers_a'" in table and "no checkpoint hash recorded" in table
    assert "no perception mode recorded" in table
    rows = pacsv_rows(csv)
    assert [(r["method"], r["perception_mode"], r["runs"], r["successes"], r["checkpoint"]) for r in rows] == [
        ("Top-1 Point", "estimated", 1, 0, str(other)), ("V-MAO", "estimated", 3, 2, str(current)),
        ("V-MAO", "estimated-depth2mm", 1, 0, str(current)), ("V-MAO", "oracle", 1, 1, str(current))]


def pacsv_rows(path):
    import pyarrow.csv as pacsv

    return pacsv.read_csv(path).to_pylist()


def test_a_failure_after_execution_is_not_retried(catalog_assets, checkpoint, tmp_path, monkeypatch):
    """Resampling happens only while nothing has moved: a run whose episode executed motion before
    ending in a planning failure is that run's result (one attempt), while a planning failure
    before any motion samples again."""
    import vmao_data.control as control
    from vmao_data.evaluate import moved_before_failure

    real = control.run_episode
    calls = []

    def later_group_fails(scene, contacts, cfg, observer=None, before_group=None, perception=None):
        # the real episode (its arms move), reported as if its last group found no path afterwards
        out = real(scene, contacts, cfg, observer, before_group, perception)
        calls.append(moved_before_failure(out))
        out.cause, out.success = "no_path", False
        return out

    monkeypatch.setattr(control, "run_episode", later_group_fails)
    r = evaluate(EvaluateConfig(checkpoint=checkpoint, asset="pliers_b", out=tmp_path / "e", assets_dir=catalog_assets,
                                runs=1, attempts=3, perception="oracle", scan_points=N, scan_width=160,
                                scan_height=120))
    row = pq.read_table(r.cell_parquet).to_pylist()[0]
    assert calls == [True] and row["attempts"] == 1 and row["cause"] == "no_path" and r.successes == 0

    class Unplanned:  # an episode that ended before its first arm moved
        events = [(0.0, "end", "no_path")]

    assert not moved_before_failure(Unplanned())


def test_a_later_group_draws_on_a_fresh_scan_of_the_scene_it_meets(catalog_assets, checkpoint, tmp_path, monkeypatch):
    """Paper 3.2's factorisation: the second group's contacts come from a scan taken once the first
    group has lifted its part; that scan differs from the first where the part moved. The first group
    grasps a seed demo here (the tiny model's draws rarely hold), so the episode gets that far.
    The group executes the first of its draws (by room) the planner can plan: here the planner's
    verdict on the first two is reported as no path, and the third is executed."""
    import vmao_data.control as control
    from vmao_data.control import EpisodeConfig, EpisodeFailure, demo_contacts, run_episode
    from vmao_data.evaluate import _GroupSampler
    from vmao_data.explore import trial_seed
    from vmao_data.scene import SceneConfig, build_scene
    from vmao_model.checkpoint import load_model

    cfg = EvaluateConfig(checkpoint=checkpoint, asset="pliers_b", out=tmp_path, assets_dir=catalog_assets,
                         perception="oracle", scan_points=N, scan_width=160, scan_height=120)
    seed = trial_seed(1000, 0)
    scene = build_scene(SceneConfig(asset="pliers_b", assets_dir=catalog_assets, seed=seed))
    sampler = _GroupSampler(cfg, scene, load_model(checkpoint), seed)
    real, screened = control.plannable, []

    def first_two_unplannable(sim, group, trial, upcoming, stream=0):
        screened.append((stream, [trial[k] for k in group], real(sim, group, trial, upcoming, stream)))
        return EpisodeFailure("no_path", "reported") if stream < 2 else None

    monkeypatch.setattr(control, "plannable", first_two_unplannable)
    try:
        first = sampler.scan()
        contacts = demo_contacts(scene, 0, "sequential")
        out = run_episode(scene, contacts, EpisodeConfig(order="sequential", seed=seed),
                          before_group=sampler.before_group(contacts))
    finally:
        sampler.close()
    assert [s for s, _, _ in screened] == [0, 1, 2]
    assert sampler.screens == [{"group": 1, "tried": 3, "chosen": 2, "failed": ["no_path", "no_path"]}]
    assert all(f is None or f.cause in ("no_path", "ik_failed") for _, _, f in screened)  # the real verdicts
    assert [p for _, p, _ in out.events][:5] == ["transit", "approach", "close", "lift", "hold"]
    assert len(sampler.scans) == 2
    second = sampler.scans[1]
    root = scene.part_names.index(scene.asset["root"])
    lifted = second.part_poses[root][2, 3] - first.part_poses[root][2, 3]
    assert lifted > 0.02  # the first group lifted the root part before the second scan
    # the root's observed points rose with it; the table's stayed where they were
    assert np.median(second.xyz[second.part == root][:, 2]) - np.median(first.xyz[first.part == root][:, 2]) > 0.02
    table = lambda s: s.xyz[s.part < 0][:, 2].min()  # noqa: E731
    assert abs(table(second) - table(first)) < 0.01
    (arm, (contact, scan_index)), = sampler.drawn.items()
    assert scan_index == 1 and contact.part != root and contacts[arm].part == contact.part
    assert screened[2][1] == [contact]  # the third screened draw is the one executed
    assert second.part[contact.index1] == contact.part and second.part[contact.index2] == contact.part


def test_estimated_perception_closed_loop(catalog_assets, checkpoint, tmp_path):
    """The default perception: poses and joints from ICP on fresh scans for sampling and for the
    controller, the sampling mask from the posed models; the cell and the table name the mode."""
    out = tmp_path / "evaluation"
    r = evaluate(EvaluateConfig(checkpoint=checkpoint, asset="pliers_b", out=out, assets_dir=catalog_assets,
                                runs=2, attempts=2, scan_points=512, scan_width=240, scan_height=180))
    assert EvaluateConfig(checkpoint=checkpoint, asset="a", out=out).perception == "estimated"
    assert r.cell == "sawyer__cvae__sequential__pliers_b__estimated"
    assert (out / "cells" / f"{r.cell}.parquet").is_file() and (out / "episodes" / r.cell).is_dir()
    rows = pq.read_table(r.cell_parquet).to_pylist()
    assert [row["perception_mode"] for row in rows] == ["estimated"] * 2 and r.runs == 2
    table = (out / "table.md").read_text()
    assert "| sawyer | V-MAO | sequential | estimated |" in table and "Perception: estimated (" in table
    for row, p in zip(rows, sorted((out / "episodes" / r.cell).glob("run_*.json"))):
        run = json.loads(p.read_text())
        assert run["perception"] == "estimated" and run["outcome"]["cause"] == row["cause"]
        if row["cause"] == "perception_failed":
            continue
        # the controller estimated the object afresh at phase boundaries, beyond the scans drawn on
        assert row["perception_scans"] > row["scans"] >= 1
        reasons = [e["reason"] for e in run["pose_estimates"]]
        assert reasons[0] == "draw" and "group 0" in reasons
        translation = [t for e in run["pose_estimates"] for t in e["translation_m"]]
        assert 0 < max(translation) < 0.01  # an estimate (never the truth), within a centimetre
        assert row["max_pose_estimate_error_m"] == pytest.approx(max(translation))
        z = np.load(out / "episodes" / r.cell / run["probability"])
        on_object = z["part"] >= 0
        agree = (z["sampled_part"][on_object] == z["part"][on_object]).mean()
        assert agree > 0.9 and z["sampled_part"].shape == z["part"].shape  # the mask's labels: not the renderer's


def test_evaluate_cli_perception_and_depth_noise_options(catalog_assets, checkpoint, tmp_path):
    res = CliRunner().invoke(app, ["evaluate", "--checkpoint", str(checkpoint), "--asset", "pliers_b", "--perception",
                                   "icp", "--out", str(tmp_path / "e"), "--assets", str(catalog_assets)])
    assert res.exit_code == 2 and "unknown --perception 'icp'" in res.output and "estimated, oracle" in res.output
    res = CliRunner().invoke(app, ["evaluate", "--checkpoint", str(checkpoint), "--asset", "pliers_b",
                                   "--depth-noise", "-0.01", "--out", str(tmp_path / "e"), "--assets",
                                   str(catalog_assets)])
    assert res.exit_code == 2 and "--depth-noise must be" in res.output
    res = CliRunner().invoke(app, ["evaluate", "--checkpoint", str(checkpoint), "--asset", "pliers_b", "--runs", "1",
                                   "--attempts", "1", "--perception", "oracle", "--depth-noise", "0.002",
                                   "--scan-points", str(N), "--out", str(tmp_path / "e"), "--assets",
                                   str(catalog_assets), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["cell"] == "sawyer__cvae__sequential__pliers_b__oracle-depth2mm"
    row = pq.read_table(tmp_path / "e" / "cells" / "sawyer__cvae__sequential__pliers_b__oracle-depth2mm.parquet"
                        ).to_pylist()[0]
    assert row["depth_noise_m"] == 0.002 and row["perception"] == "oracle"
    assert "oracle-depth2mm" in (tmp_path / "e" / "table.md").read_text()


def test_the_evaluate_stage_refuses_an_unknown_setting():
    """A pipeline file's old ``estimator`` key is refused with its new name, not silently ignored."""
    from vmao_data.errors import VmaoError
    from vmao_data.stages import _evaluate

    with pytest.raises(VmaoError, match="unknown setting 'estimator' .renamed: perception"):
        _evaluate({"kind": "evaluate", "estimator": "icp"}, {"outputs": []})


def test_a_scan_icp_cannot_fit_ends_the_run_as_perception_failed(catalog_assets, checkpoint, tmp_path, monkeypatch):
    """No crash and no truth instead: the run is recorded with cause perception_failed."""
    from vmao_data.pose_estimation import ICPEstimator, PoseEstimationError

    def blind(self, scan, asset, prior=None):
        raise PoseEstimationError("root part 'link_0': only 3 observed points in the scan (need 20)")

    monkeypatch.setattr(ICPEstimator, "estimate", blind)
    out = tmp_path / "e"
    r = evaluate(EvaluateConfig(checkpoint=checkpoint, asset="pliers_b", out=out, assets_dir=catalog_assets, runs=1,
                                attempts=2, scan_points=N, scan_width=160, scan_height=120))
    assert r.causes == {"perception_failed": 1} and r.successes == 0
    row = pq.read_table(r.cell_parquet).to_pylist()[0]
    assert row["attempts"] == 0 and row["scans"] == 0 and row["perception_scans"] == 0
    run = json.loads((out / "episodes" / r.cell / "run_0000.json").read_text())
    assert run["outcome"]["cause"] == "perception_failed" and "only 3 observed points" in run["outcome"]["detail"]
    assert np.load(out / "episodes" / r.cell / run["probability"])["xyz"].shape == (0, N, 3)


def _pliers_sampler(assets, checkpoint):
    """A pliers_b scene (seed 3) and an oracle-perception sampler with the tiny model, scanned once."""
    from pathlib import Path

    from vmao_data.evaluate import _GroupSampler
    from vmao_data.scene import SceneConfig, build_scene
    from vmao_model.checkpoint import load_model

    scene = build_scene(SceneConfig(asset="pliers_b", assets_dir=assets, robot="sawyer", seed=3))
    sampler = _GroupSampler(EvaluateConfig(checkpoint=Path("none"), asset="pliers_b", out=Path("."),
                                           perception="oracle", scan_points=N, scan_width=160, scan_height=120),
                            scene, load_model(checkpoint), 3)
    return scene, sampler


def _draw(sampler, indices, world) -> tuple:
    """A draw as ``_GroupSampler.draws`` makes one: indices [k, 2], points [k, 2, 3] and the antipodal
    rule's normals there (the posed part models')."""
    from vmao_data.scan import model_normals

    world = np.asarray(world, np.float32)
    normals = model_normals(world.reshape(-1, 3), sampler.observed[-1].poses, sampler.cloud).reshape(world.shape)
    return np.asarray(indices), world, normals


def test_a_drawn_pair_is_turned_to_close_along_its_faces_normals(catalog_assets, checkpoint):
    """A seed demo's pinch straight across a pliers_b handle, its fingers moved 4 mm along the handle
    either way (a pair of scan points on the two sides, 20 degrees off straight): the contact tuple
    closes straight across again, about the same midpoint, the fingers as far apart along the
    faces' normals as they were."""
    scene, sampler = _pliers_sampler(catalog_assets, checkpoint)
    try:
        sampler.scan()
        T = sampler.observed[-1].poses[1]
        demo = next(d for d in scene.asset["seed_demos"] if d["part"] == scene.part_names[1])
        d1, d2 = np.asarray(demo["finger1"]), np.asarray(demo["finger2"])
        across = (d2 - d1) / np.linalg.norm(d2 - d1)
        along = np.cross(across, [0.0, 1.0, 0.0])  # in the plane of the plier (part y: its thickness)
        along /= np.linalg.norm(along)
        f1, f2 = d1 + 0.004 * along, d2 - 0.004 * along
        world = np.array([[T[:3, :3] @ f + T[:3, 3] for f in (f1, f2)]], np.float32)
        c = sampler.contact(1, _draw(sampler, [[5, 6]], world), 0)
    finally:
        sampler.close()
    got = (c.finger2 - c.finger1) / np.linalg.norm(c.finger2 - c.finger1)
    assert np.degrees(np.arccos(np.clip(got @ across, -1, 1))) < 3.0  # was 19 degrees off
    np.testing.assert_allclose((c.finger1 + c.finger2) / 2, (d1 + d2) / 2, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(c.finger2 - c.finger1), (f2 - f1) @ got, atol=1e-5)
    assert (c.index1, c.index2) == (5, 6)
    # normals given (the draws': those the antipodal rule judged the pair by) are the ones it closes along
    n = np.array([1.0, 0.0, 0.0])
    g1, g2 = sampler.antipodal(1, f1, f2, -n, n)
    np.testing.assert_allclose(np.cross(g2 - g1, n), 0.0, atol=1e-12)
    np.testing.assert_allclose((g1 + g2) / 2, (f1 + f2) / 2, atol=1e-12)


def test_sampled_pairs_close_like_the_demos_and_combinations_leave_the_hands_room(catalog_assets, checkpoint):
    """On a real pliers_b scene (oracle perception): a pair drawn with its fingers the other way
    round from the part's seed demos is turned round (a parallel gripper's fingers are alike; the
    demos fix the wrist's turn), and of two draws for the second part, the one pinched right beside
    the first part's grasp (no room between the hands) is tried after the one 10 cm away."""
    from vmao_data.control import HandRoom
    from vmao_data.evaluate import _attempt_order, demo_closing_axes

    scene, sampler = _pliers_sampler(catalog_assets, checkpoint)
    try:
        sampler.scan()
        axes = demo_closing_axes(scene)
        assert sorted(axes) == [0, 1]
        T = sampler.observed[-1].poses
        demo = next(d for d in scene.asset["seed_demos"] if d["part"] == scene.part_names[0])
        world = [T[0][:3, :3] @ np.asarray(demo[k]) + T[0][:3, 3] for k in ("finger2", "finger1")]  # reversed
        c = sampler.contact(0, _draw(sampler, [[7, 9]], [world]), 0)
        np.testing.assert_allclose(c.finger1, demo["finger1"], atol=1e-6)
        np.testing.assert_allclose(c.finger2, demo["finger2"], atol=1e-6)
        assert (c.index1, c.index2) == (9, 7)

        first = sampler.contact(0, _draw(sampler, [[0, 1]], [world]), 0)
        f1, f2 = first.world(T[0])
        beside, away = (f1 + [0.0, 0.0, 0.0], f2), (f1 + [0.1, 0.1, 0.0], f2 + [0.1, 0.1, 0.0])
        second = [sampler.contact(1, _draw(sampler, [[2, 3]], [g]), 0) for g in (beside, away)]
        room = HandRoom(scene)
        assert room.spread([first.world(T[0]), second[0].world(T[1])])[0] < 0.01  # overlapping hands
        order = _attempt_order(sampler, [[first], second], first_group={0})
        assert order == [(0, 1)]  # one first-group draw: one attempt, with the roomy second grasp
        assert _attempt_order(sampler, [[first, first], second], first_group={0, 1})[0] == (0, 1)
    finally:
        sampler.close()


def test_combinations_near_the_centre_of_mass_come_first_where_the_room_is_the_same(catalog_assets, checkpoint):
    """On a real pliers_b scene (oracle perception), as seed demos are ranked: of two root-part draws
    that leave the hands the same room, the one 15 cm off the object's centre of mass is tried after
    the one 2 cm off it, though it was drawn first; one 3 cm off (within ``OFF_CENTRE_SLACK``) keeps
    its place. The centre of mass is the estimate's (here the truth: MuJoCo's subtree COM)."""
    from vmao_data.control import ContactTuple, off_centre
    from vmao_data.control.episode import object_com

    scene, sampler = _pliers_sampler(catalog_assets, checkpoint)
    try:
        sampler.scan()
        obs = sampler.observed[-1]
        com = sampler.geometry.com(obs.qpos)
        np.testing.assert_allclose(com, object_com(scene, scene.reset()), atol=1e-6)

        def at(part, offset):  # a pinch 2 cm wide across y, its midpoint at com + offset (x, y)
            T = obs.poses[part]
            mid = com + [offset[0], offset[1], 0.0]
            f1, f2 = (T[:3, :3].T @ (mid + [0.0, s, 0.0] - T[:3, 3]) for s in (-0.01, 0.01))
            return ContactTuple(part, f1, f2)

        far, near, slightly, other = at(0, (0.15, 0.0)), at(0, (0.02, 0.0)), at(0, (0.03, 0.0)), at(1, (-0.2, 0.2))
        assert off_centre([(0, far.world(obs.poses[0])), (1, other.world(obs.poses[1]))], com) == \
            pytest.approx(3 * 0.15 + 0.2 * np.sqrt(2), abs=1e-9)
        room = sampler.hand_room()
        keys = {room.key(*room.spread([c.world(obs.poses[0]), other.world(obs.poses[1])])) for c in (far, near)}
        assert len(keys) == 1  # the same room either way
        assert sampler.by_room([[far, near], [other]]) == [(1, 0), (0, 0)]
        assert sampler.by_room([[slightly, near], [other]]) == [(0, 0), (1, 0)]
    finally:
        sampler.close()
