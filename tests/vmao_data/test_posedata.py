"""BOP-format pose data: layout, ground-truth consistency with the images, resuming, bad input."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh
from PIL import Image
from typer.testing import CliRunner

from vmao_data.cli import app
from vmao_data.errors import AssetError
from vmao_data.manifest import sha256_tree
from vmao_data.posedata import PoseDataConfig, PoseDataError, render_pose_data
from vmao_data.scene import SceneConfig

FRAMES = 3


def config(assets, out, asset="laptop_a", n=FRAMES, seed=0, size=(320, 240), **kw):
    return PoseDataConfig(scene=SceneConfig(asset=asset, assets_dir=assets, seed=seed), out=out, n_images=n,
                          width=size[0], height=size[1], **kw)


@pytest.fixture(scope="module")
def bop(catalog_assets, tmp_path_factory):
    out = tmp_path_factory.mktemp("bop")
    result = render_pose_data(config(catalog_assets, out))
    return out, result


def load(path):
    return json.loads(path.read_text())


def test_bop_layout(bop):
    out, result = bop
    assert result.frames == result.rendered == FRAMES and result.resumed_from == 0
    assert result.obj_ids == {"link_1": 1, "link_0": 2}
    cam = load(out / "camera.json")
    assert cam["width"] == 320 and cam["height"] == 240 and cam["depth_scale"] == 0.1
    assert cam["cx"] == 159.5 and cam["fx"] == pytest.approx(120 / np.tan(np.radians(22.5)))
    info = load(out / "models" / "models_info.json")
    assert set(info) == {"1", "2"}
    scene = out / "train_pbr" / "000000"
    for obj_id, m in info.items():
        mesh = trimesh.load(out / "models" / f"obj_{int(obj_id):06d}.ply", process=False)
        v = mesh.vertices
        np.testing.assert_allclose([m["min_x"], m["min_y"], m["min_z"]], v.min(0), atol=1e-3)
        np.testing.assert_allclose([m["size_x"], m["size_y"], m["size_z"]], np.ptp(v, 0), atol=1e-3)
        np.testing.assert_allclose((v.min(0) + v.max(0)) / 2, 0, atol=1e-3)  # origin at the bbox centre
        assert 300 < m["diameter"] < 450  # a 0.34 m laptop, in millimetres
        assert m["diameter"] >= max(m["size_x"], m["size_y"], m["size_z"])
        assert mesh.visual.vertex_colors.shape == (len(v), 4)
    for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"):
        assert sorted(load(scene / name), key=int) == [str(i) for i in range(FRAMES)]
    for i in range(FRAMES):
        assert Image.open(scene / "rgb" / f"{i:06d}.png").size == (320, 240)
        depth = Image.open(scene / "depth" / f"{i:06d}.png")
        assert depth.mode in ("I;16", "I") and np.array(depth).dtype == np.uint16
        for k in range(2):
            for kind in ("mask", "mask_visib"):
                assert set(np.unique(np.array(Image.open(scene / kind / f"{i:06d}_{k:06d}.png")))) <= {0, 255}
    gt = load(scene / "scene_gt.json")["0"]
    assert [g["obj_id"] for g in gt] == [1, 2] and len(gt[0]["cam_R_m2c"]) == 9 and len(gt[0]["cam_t_m2c"]) == 3
    cams = load(scene / "scene_camera.json")["0"]
    assert set(cams) == {"cam_K", "depth_scale", "cam_R_w2c", "cam_t_w2c"}
    assert not list(out.rglob(".*.tmp"))


def test_ground_truth_projects_onto_masks_and_depth(bop):
    """Each part's model points, moved by scene_gt and projected with cam_K, fall inside its mask_visib
    (>= 95 % of the points visible in depth) and agree with the depth image within 5 mm."""
    out, _ = bop
    scene = out / "train_pbr" / "000000"
    cams, gts = load(scene / "scene_camera.json"), load(scene / "scene_gt.json")
    checked = 0
    for im, cam in cams.items():
        K = np.array(cam["cam_K"]).reshape(3, 3)
        depth = np.array(Image.open(scene / "depth" / f"{int(im):06d}.png")).astype(float) * cam["depth_scale"]  # mm
        h, w = depth.shape
        for k, g in enumerate(gts[im]):
            mesh = trimesh.load(out / "models" / f"obj_{g['obj_id']:06d}.ply", process=False)
            pts, _ = trimesh.sample.sample_surface(mesh, 4000, seed=k)
            pc = pts @ np.array(g["cam_R_m2c"]).reshape(3, 3).T + np.array(g["cam_t_m2c"])
            uv = np.round(pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]).astype(int)
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            d = depth[uv[inside, 1], uv[inside, 0]]
            z = pc[inside, 2]
            visible = (d > 0) & (z <= d + 5.0)  # not behind what the depth image sees
            if visible.sum() < 50:
                continue
            mask = np.array(Image.open(scene / "mask_visib" / f"{int(im):06d}_{k:06d}.png")) > 0
            assert mask[uv[inside, 1], uv[inside, 0]][visible].mean() >= 0.95
            assert np.mean(np.abs(d - z)[visible] < 5.0) >= 0.95
            checked += 1
    assert checked >= FRAMES  # at least one part per frame on average


def test_gt_info_matches_the_masks(bop):
    out, _ = bop
    scene = out / "train_pbr" / "000000"
    info = load(scene / "scene_gt_info.json")
    for im, rows in info.items():
        depth = np.array(Image.open(scene / "depth" / f"{int(im):06d}.png"))
        total_visible = 0
        for k, row in enumerate(rows):
            full = np.array(Image.open(scene / "mask" / f"{int(im):06d}_{k:06d}.png")) > 0
            visib = np.array(Image.open(scene / "mask_visib" / f"{int(im):06d}_{k:06d}.png")) > 0
            assert not (visib & ~full).any()  # visible pixels are part of the full silhouette
            assert row["px_count_all"] == full.sum() and row["px_count_visib"] == visib.sum()
            assert row["px_count_valid"] == (full & (depth > 0)).sum()
            assert row["visib_fract"] == pytest.approx(visib.sum() / max(full.sum(), 1), abs=1e-6)
            if full.any():
                ys, xs = np.nonzero(full)
                assert row["bbox_obj"] == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
            total_visible += visib.sum()
        assert total_visible >= 0.002 * depth.size  # the camera was redrawn until the object shows


def test_frames_randomise_pose_joints_light_and_camera(bop):
    out, _ = bop
    scene = out / "train_pbr" / "000000"
    cams, gts = load(scene / "scene_camera.json"), load(scene / "scene_gt.json")
    t_w2c = [tuple(c["cam_t_w2c"]) for c in cams.values()]
    assert len(set(t_w2c)) == FRAMES
    # the relative pose of the two parts changes: joint angles differ
    rel = []
    for im in gts:
        R = [np.array(g["cam_R_m2c"]).reshape(3, 3) for g in gts[im]]
        rel.append(np.degrees(np.arccos(np.clip((np.trace(R[0].T @ R[1]) - 1) / 2, -1, 1))))
    assert np.ptp(rel) > 1.0
    # world poses of the root part differ between frames
    roots = []
    for im in gts:
        Rw = np.array(cams[im]["cam_R_w2c"]).reshape(3, 3)
        tw = np.array(cams[im]["cam_t_w2c"])
        t = np.array(gts[im][0]["cam_t_m2c"])
        roots.append(Rw.T @ (t - tw))
    assert np.ptp(np.array(roots)[:, :2], axis=0).max() > 5.0  # mm


RESUME = dict(asset="pliers_b", n=5, size=(160, 120))


@pytest.fixture(scope="module")
def whole(catalog_assets, tmp_path_factory):
    out = tmp_path_factory.mktemp("whole")
    render_pose_data(config(catalog_assets, out, **RESUME))
    return out


def test_resume_after_interruption_matches_an_uninterrupted_run(catalog_assets, whole, tmp_path):
    broken = tmp_path / "broken"

    class Killed(Exception):
        pass

    def kill_after_two(done, total):
        if done == 2:
            raise Killed

    with pytest.raises(Killed):
        render_pose_data(config(catalog_assets, broken, **RESUME), on_frame=kill_after_two)
    scene = broken / "train_pbr" / "000000"
    before = sha256_tree(scene)
    # what a kill in the middle of frame 2 can leave: temp files and a file of the unfinished frame
    (scene / "rgb" / ".000002.png.tmp").write_bytes(b"partial")
    (scene / ".scene_gt.json.x1y2.tmp").write_bytes(b"{")
    (scene / "rgb" / "000002.png").write_bytes(b"not a png")
    assert sorted(load(scene / "scene_gt.json")) == ["0", "1"]
    result = render_pose_data(config(catalog_assets, broken, **RESUME))
    assert result.resumed_from == 2 and result.rendered == 3 and result.frames == 5
    after = sha256_tree(scene)
    kept = [k for k in before if not k.endswith(".json")]
    assert kept and {k: after[k] for k in kept} == {k: before[k] for k in kept}  # written frames untouched
    assert sha256_tree(broken) == sha256_tree(whole)  # byte-identical to the uninterrupted run
    again = render_pose_data(config(catalog_assets, broken, **RESUME))  # complete: nothing to do
    assert again.rendered == 0 and again.frames == 5


def test_kill_9_then_resume(catalog_assets, whole, tmp_path):
    """A real SIGKILL of the CLI mid-run; the rerun continues and ends byte-identical."""
    out = tmp_path / "killed"
    gt = out / "train_pbr" / "000000" / "scene_gt_info.json"  # the last of the three written per frame
    proc = subprocess.Popen([sys.executable, "-m", "vmao_data.cli", "render-pose-data", "--asset", "pliers_b",
                             "--assets", str(catalog_assets), "--images", "200", "--out", str(out),
                             "--width", "160", "--height", "120"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "MUJOCO_GL": "egl"})
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                if len(json.loads(gt.read_text())) >= 2:
                    break
            except (OSError, ValueError):
                pass
            time.sleep(0.02)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    done = len(load(gt))
    assert 2 <= done < RESUME["n"], done
    result = render_pose_data(config(catalog_assets, out, **RESUME))
    assert result.resumed_from == done and result.frames == RESUME["n"]
    assert sha256_tree(out) == sha256_tree(whole)


def test_scene_folders_split_and_extend(catalog_assets, tmp_path):
    cfg = dict(asset="pliers_a", size=(64, 48), frames_per_scene=2)
    first = render_pose_data(config(catalog_assets, tmp_path, n=3, **cfg))
    assert first.frames == 3
    split = tmp_path / "train_pbr"
    assert sorted(p.name for p in split.iterdir()) == ["000000", "000001"]
    assert sorted(load(split / "000000" / "scene_gt.json")) == ["0", "1"]
    assert sorted(load(split / "000001" / "scene_gt.json")) == ["0"]
    more = render_pose_data(config(catalog_assets, tmp_path, n=4, **cfg))  # asking for more extends
    assert more.resumed_from == 3 and more.rendered == 1
    assert sorted(load(split / "000001" / "scene_gt_info.json")) == ["0", "1"]
    assert (split / "000001" / "mask_visib" / "000001_000001.png").is_file()


def test_bad_input(catalog_assets, tmp_path):
    with pytest.raises(PoseDataError, match="number of images must be at least 1, got 0"):
        render_pose_data(config(catalog_assets, tmp_path / "a", n=0))
    with pytest.raises(AssetError, match="unknown asset 'spoon'"):
        render_pose_data(config(catalog_assets, tmp_path / "b", asset="spoon"))
    (tmp_path / "file").write_text("x")
    with pytest.raises(PoseDataError, match="cannot create output folder"):
        render_pose_data(config(catalog_assets, tmp_path / "file" / "out", asset="pliers_a", n=1, size=(64, 48)))
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(PoseDataError, match="not empty and holds no vmao pose dataset"):
        render_pose_data(config(catalog_assets, tmp_path / "other", asset="pliers_a", n=1, size=(64, 48)))
    render_pose_data(config(catalog_assets, tmp_path / "ds", asset="pliers_a", n=1, size=(64, 48)))
    with pytest.raises(PoseDataError, match=r"holds a different pose dataset \(differs in: seed\)"):
        render_pose_data(config(catalog_assets, tmp_path / "ds", asset="pliers_a", n=1, size=(64, 48), seed=1))


def test_cli(catalog_assets, tmp_path):
    out = tmp_path / "bop"
    result = CliRunner().invoke(app, ["render-pose-data", "--asset", "pliers_a", "--assets", str(catalog_assets),
                                      "--images", "1", "--out", str(out), "--width", "64", "--height", "48", "--json"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    assert info["frames"] == 1 and info["rendered"] == 1 and info["obj_ids"] == {"link_1": 1, "link_0": 2}
    assert (out / "train_pbr" / "000000" / "rgb" / "000000.png").is_file()
    for args, message in [(["--images", "0"], "number of images must be at least 1"),
                          (["--asset", "spoon"], "unknown asset 'spoon'")]:
        result = CliRunner().invoke(app, ["render-pose-data", "--asset", "pliers_a", "--assets", str(catalog_assets),
                                          "--out", str(tmp_path / "x"), *args])
        assert result.exit_code == 2 and message in result.output
