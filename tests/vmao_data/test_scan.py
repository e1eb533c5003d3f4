"""RGB-D scans: metric depth, camera models, fusion and labels, determinism, the CLI and Rerun output."""

import json

import mujoco
import numpy as np
import pytest
from typer.testing import CliRunner

from vmao_data.cli import app
from vmao_data.rendering import RGBDRenderer, cam_to_world, project
from vmao_data.scan import CanonicalCloud, Scan, ScanConfig, ScanError, scan_scene
from vmao_data.scene import SceneConfig, build_scene

SMALL = ScanConfig(width=160, height=120, n_points=2048, keep_images=True)


@pytest.fixture(scope="module")
def scene(catalog_assets):
    return build_scene(SceneConfig(asset="laptop_b", assets_dir=catalog_assets, seed=2))


@pytest.fixture(scope="module")
def scan(scene):
    return scan_scene(scene, SMALL)


def test_depth_is_metric_and_matches_mujoco_renderer(scene):
    m, d = scene.model, scene.data
    W, H = 160, 120
    with RGBDRenderer(m, W, H) as r:
        ref = mujoco.Renderer(m, H, W)
        try:
            for cam in scene.camera_names[:2]:
                f = r.render(d, cam)
                ref.update_scene(d, cam, r.option)
                ref.enable_depth_rendering()
                depth = ref.render()
                ref.enable_segmentation_rendering()
                seg = ref.render()
                ok = f.depth > 0
                assert ok.mean() > 0.5
                np.testing.assert_array_equal(f.depth[ok], depth[ok])  # mujoco.Renderer's metric depth
                geom = np.where(seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, seg[..., 0], -1)
                np.testing.assert_array_equal(f.geom, geom)
        finally:
            ref.close()
        # metres along the optical axis: a ray through pixel (u, v) hits at depth * |K^-1 [u v 1]|
        cam = m.camera(scene.camera_names[0]).id
        K, T = r.K(cam), cam_to_world(d, cam)
        f = r.render(d, cam)
        rng = np.random.default_rng(0)
        hits = 0
        for u, v in zip(rng.integers(0, W, 200), rng.integers(0, H, 200)):
            ray = T[:3, :3] @ np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
            gid = np.zeros(1, np.int32)
            dist = mujoco.mj_ray(m, d, T[:3, 3], ray / np.linalg.norm(ray), r.option.geomgroup, 1, -1, gid)
            if dist > 0 and f.depth[v, u] > 0 and 0 < u < W - 1 and 0 < v < H - 1:
                # within 0.1 mm, plus half a pixel's change of depth where the surface is slanted
                # (the renderer samples pixel centres half a pixel from where K puts them)
                grad = max(abs(f.depth[v, u + 1] - f.depth[v, u - 1]), abs(f.depth[v + 1, u] - f.depth[v - 1, u])) / 2
                assert dist / np.linalg.norm(ray) == pytest.approx(f.depth[v, u], abs=1e-4 + 0.6 * grad)
                assert gid[0] == f.geom[v, u]
                hits += 1
        assert hits > 100


def test_scan_arrays_and_labels(scene, scan):
    n = SMALL.n_points
    assert scan.xyz.shape == (n, 3) and scan.xyz.dtype == np.float32
    assert scan.rgb.shape == (n, 3) and scan.rgb.dtype == np.uint8
    assert scan.part.dtype == np.int16 and scan.affordance.dtype == bool and scan.from_mesh.dtype == bool
    assert set(np.unique(scan.part)) == {-1, 0, 1}
    assert np.all(scan.xyz >= scan.crop[0] - 1e-6) and np.all(scan.xyz <= scan.crop[1] + 1e-6)
    assert not scan.affordance[scan.part < 0].any()
    assert np.all(scan.part[scan.from_mesh] >= 0)
    for p in (0, 1):  # each part seen by the cameras and present as mesh points
        assert ((scan.part == p) & ~scan.from_mesh).sum() > 30 and ((scan.part == p) & scan.from_mesh).sum() > 30
    assert scan.K.shape == (4, 3, 3) and scan.world_to_cam.shape == (4, 4, 4)
    np.testing.assert_allclose(scan.K[0], [[144.85, 0, 79.5], [0, 144.85, 59.5], [0, 0, 1]], atol=0.01)  # fovy 45
    np.testing.assert_allclose(scan.part_poses, scene.initial.part_poses)
    # camera points on the object lie on its surface (exact point-to-mesh distance)
    from vmao_data.pose_estimation import PartModel
    for p, name in enumerate(scan.part_names):
        sel = (scan.part == p) & ~scan.from_mesh
        T = scan.part_poses[p]
        local = (scan.xyz[sel].astype(np.float64) - T[:3, 3]) @ T[:3, :3]
        dist = PartModel.load(scene.asset, name, 100).distance(local)
        assert np.quantile(dist, 0.99) < 1e-3
        # affordance labels of camera points come from the nearest canonical point: both kinds occur
        assert 0.05 < scan.affordance[sel].mean() < 0.95
    # background points: the table top (z = table height) dominates
    bg = scan.xyz[scan.part < 0]
    assert np.mean(np.abs(bg[:, 2] - scene.table_top_z) < 2e-3) > 0.5


def test_sampling_is_uniform(scan):
    """FPS: no two points closer than a fraction of the typical spacing (unlike the raw fused cloud)."""
    from scipy.spatial import cKDTree
    d, _ = cKDTree(scan.xyz).query(scan.xyz, k=2)
    nn = d[:, 1]
    assert nn.min() > 0.2 * np.median(nn)


def test_cameras_project_the_object_onto_its_segmentation(scene, scan):
    """K and world_to_cam (OpenCV) put unoccluded object-mesh points on pixels of the same part."""
    cloud = CanonicalCloud.load(scene.asset)
    pts = cloud.world(scan.part_poses).astype(np.float64)
    for i in range(len(scan.camera_names)):
        pc = pts @ scan.world_to_cam[i][:3, :3].T + scan.world_to_cam[i][:3, 3]
        uv = np.round(project(pc, scan.K[i])).astype(int)
        w, h = scan.image_size
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        depth = scan.frames[i].depth[uv[inside, 1], uv[inside, 0]]
        visible = (depth > 0) & (pc[inside, 2] <= depth + 0.004)
        labels = scan.part_images[i][uv[inside, 1], uv[inside, 0]][visible]
        assert visible.sum() > 100
        assert np.mean(labels == cloud.part[inside][visible]) > 0.9


def test_same_seed_same_scan_other_seed_differs(catalog_assets, scene, scan, tmp_path):
    again = scan_scene(build_scene(SceneConfig(asset="laptop_b", assets_dir=catalog_assets, seed=2)), SMALL)
    for k, v in scan.arrays().items():
        np.testing.assert_array_equal(again.arrays()[k], v, err_msg=k)
    scan.save(tmp_path / "a.npz")
    again.save(tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    other = scan_scene(build_scene(SceneConfig(asset="laptop_b", assets_dir=catalog_assets, seed=5)), SMALL)
    assert not np.array_equal(other.xyz, scan.xyz)
    assert other.seed == 5 and scan.seed == 2


def test_save_and_load_round_trip(scan, tmp_path):
    scan.save(tmp_path / "s.npz")
    back = Scan.load(tmp_path / "s.npz")
    for k, v in scan.arrays().items():
        np.testing.assert_array_equal(back.arrays()[k], v, err_msg=k)
    with np.load(tmp_path / "s.npz") as z:
        assert {"xyz", "rgb", "part", "affordance", "K", "world_to_cam", "seed"} <= set(z.files)
        assert z["xyz"].dtype == np.float32 and z["rgb"].dtype == np.uint8 and z["part"].dtype == np.int16
    assert not list(tmp_path.glob(".*.tmp"))


def test_too_few_points_is_a_clear_error(scene):
    with pytest.raises(ScanError, match="fewer than n_points=100000"):
        scan_scene(scene, ScanConfig(width=64, height=48, n_points=100000))


def test_cli_scan_json_and_rerun(catalog_assets, tmp_path):
    out, rrd = tmp_path / "scan.npz", tmp_path / "scan.rrd"
    result = CliRunner().invoke(app, ["scan", "--asset", "pliers_a", "--robot", "panda", "--arms", "2", "--seed", "1",
                                      "--out", str(out), "--rrd", str(rrd), "--assets", str(catalog_assets),
                                      "--width", "160", "--height", "120", "--points", "1024", "--json"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    assert info["points"] == 1024 and info["seed"] == 1 and info["robot"] == "panda"
    assert set(info["part_points"]) == {"link_0", "link_1"} and min(info["part_points"].values()) > 0
    assert set(info["timings_s"]) >= {"render", "fuse", "sample", "total"}
    with np.load(out) as z:
        assert z["xyz"].shape == (1024, 3) and int(z["seed"][0]) == 1
    import rerun as rr

    rec = rr.dataframe.load_recording(str(rrd))
    entities = {str(c.entity_path) for c in rec.schema().component_columns()}
    assert {"/world/scan/rgb", "/world/scan/parts", "/world/cameras/scan0", "/world/cameras/scan0/rgb",
            "/world/cameras/scan0/depth"} <= entities


@pytest.mark.parametrize("args,message", [
    (["--asset", "spoon"], "unknown asset 'spoon'"),
    (["--asset", "pliers_a", "--robot", "ur5"], "unknown robot 'ur5'"),
    (["--asset", "pliers_a", "--out", "{file}/scan.npz"], "does not exist"),
])
def test_cli_scan_bad_input(catalog_assets, tmp_path, args, message):
    (tmp_path / "file").write_text("not a folder")
    args = [a.replace("{file}", str(tmp_path / "file")) for a in args]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "scan.npz")]
    result = CliRunner().invoke(app, ["scan", "--assets", str(catalog_assets), *args])
    assert result.exit_code == 2
    assert message in result.output and result.output.strip().count("\n") == 0
    assert not (tmp_path / "scan.npz").exists()


# ---------------------------------------------------------------- bits independent of the CPU


def scene_for_probe(assets_dir):
    return build_scene(SceneConfig(asset="pliers_b", assets_dir=assets_dir, seed=3))


def scan_digest(scene) -> str:
    """sha256 of every array a scan stores (what lands in a dataset)."""
    import hashlib

    s = scan_scene(scene, ScanConfig(width=160, height=120, n_points=512))
    arrays = (s.xyz, s.rgb, s.part, s.affordance, s.from_mesh, s.K, s.world_to_cam, s.crop, s.part_poses)
    return hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in arrays)).hexdigest()


def print_scan_digest(assets_dir):
    print(scan_digest(scene_for_probe(assets_dir)))


def test_scan_calls_no_blas(catalog_assets):
    """Render, fuse, merge, sample: no OpenBLAS routine on the way (its kernel differs by CPU)."""
    from blasprobe import blas_calls

    assert blas_calls(scan_digest, setup=scene_for_probe, assets_dir=catalog_assets) == {}


def test_scan_bits_do_not_depend_on_simd_level(catalog_assets):
    """numpy at its SIMD baseline (dispatch targets off) and llvmpipe without AVX-512 give the same
    bits as this CPU's defaults: what an older x86-64 machine would compute."""
    import os
    import subprocess
    import sys

    here = scan_digest(scene_for_probe(catalog_assets))
    from numpy.core._multiarray_umath import __cpu_dispatch__

    env = dict(os.environ, NPY_DISABLE_CPU_FEATURES=" ".join(__cpu_dispatch__), GALLIUM_OVERRIDE_CPU_CAPS="avx",
               PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    r = subprocess.run([sys.executable, "-c", f"import test_scan; test_scan.print_scan_digest({str(catalog_assets)!r})"],
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split()[-1] == here


def test_geoms_outside_the_view_are_skipped_and_no_pixel_changes(catalog_assets):
    from vmao_data.scene import SceneTemplate

    template = SceneTemplate(SceneConfig(asset="pliers_b", assets_dir=catalog_assets, robot="panda", seed=0))
    with RGBDRenderer(template.model, 160, 120) as culled, RGBDRenderer(template.model, 160, 120, cull=False) as full:
        for seed in (0, 5):
            scene = template.place(seed)
            for cam in scene.camera_names:
                a, b = culled.render(scene.data, cam), full.render(scene.data, cam)
                drawn = sum(culled.scene.geoms[i].type != mujoco.mjtGeom.mjGEOM_NONE
                            for i in range(culled.scene.ngeom))
                assert 0 < drawn < culled.scene.ngeom / 2  # most of the robots lie outside a scan view
                assert culled.scene.ngeom == full.scene.ngeom
                np.testing.assert_array_equal(a.rgb, b.rgb)
                np.testing.assert_array_equal(a.depth, b.depth)
                np.testing.assert_array_equal(a.geom, b.geom)


def test_a_window_renders_the_full_views_pixels_and_holds_the_crop_box(scene):
    """The window's pixels are the full view's (depth to float rounding, geom ids but for a few
    silhouette pixels), a culled window draws fewer geoms, and every full-view pixel whose point
    lies in the scan's crop box falls inside :func:`crop_window`."""
    from vmao_data.rendering import backproject_pixels
    from vmao_data.scan import crop_window
    from vmao_data.numerics import transform_points

    W, H = SMALL.width, SMALL.height
    s = scan_scene(scene, SMALL)
    lo, hi = s.crop
    areas = []
    with RGBDRenderer(scene.model, W, H) as r:
        for i, name in enumerate(scene.camera_names):
            full = r.render(scene.data, name)
            drawn_full = sum(r.scene.geoms[j].type != mujoco.mjtGeom.mjGEOM_NONE for j in range(r.scene.ngeom))
            win = crop_window(lo, hi, s.world_to_cam[i], s.K[i], W, H)
            assert win is not None
            areas.append(win[2] * win[3])
            u0, v0, w, h = win
            part = r.render(scene.data, name, window=win)
            drawn = sum(r.scene.geoms[j].type != mujoco.mjtGeom.mjGEOM_NONE for j in range(r.scene.ngeom))
            assert part.window == win and part.depth.shape == (h, w) and part.rgb.shape == (h, w, 3)
            assert drawn <= drawn_full
            ref_geom = full.geom[v0:v0 + h, u0:u0 + w]
            same = part.geom == ref_geom
            assert same.mean() > 0.99
            np.testing.assert_allclose(part.depth[same], full.depth[v0:v0 + h, u0:u0 + w][same], atol=1e-5)
            v, u = np.nonzero(full.depth > 0)
            p = transform_points(cam_to_world(scene.data, scene.model.camera(name).id).astype(np.float32),
                                 backproject_pixels(u, v, full.depth[v, u], s.K[i]))
            inside = np.all((p >= lo) & (p <= hi), axis=1)
            assert inside.sum() > 100
            assert np.all((u[inside] >= u0) & (u[inside] < u0 + w) & (v[inside] >= v0) & (v[inside] < v0 + h))
        assert min(areas) < W * H  # the laptop fills most of a view (84-98 %), pliers a fifth
        with pytest.raises(Exception, match="not inside"):
            r.render(scene.data, scene.camera_names[0], window=(W - 4, 0, 8, 8))
    assert crop_window(lo + 100.0, hi + 100.0, s.world_to_cam[0], s.K[0], W, H) is None  # far out of view
    assert len(s.frames) == len(scene.camera_names) and s.frames[0].depth.shape == (H, W)  # kept images: whole


def test_multisampling_changes_colour_edges_only(scene):
    """The default renderer draws without multisampling (rendering.RGBDRenderer: samples): depth and
    geom ids equal those of the model's 4x multisampled buffer; colour differs on edges only."""
    assert scene.model.vis.quality.offsamples == 4
    with RGBDRenderer(scene.model, 160, 120) as plain, RGBDRenderer(scene.model, 160, 120, samples=4) as msaa:
        assert scene.model.vis.quality.offsamples == 4  # the model is left as it was
        for cam in scene.camera_names[:2]:
            a, b = plain.render(scene.data, cam), msaa.render(scene.data, cam)
            np.testing.assert_array_equal(a.depth, b.depth)
            np.testing.assert_array_equal(a.geom, b.geom)
            differs = np.any(a.rgb != b.rgb, axis=-1)
            assert 0 < differs.mean() < 0.2


def test_model_normals_are_the_posed_models_face_normals():
    """Points 1 mm off the faces of a posed bar model (1.4 x 2 x 10 cm, turned 30 degrees about z and
    moved): each takes its face's outward normal, turned by the pose, to float precision."""
    from vmao_data.scan import CanonicalCloud, model_normals

    rng = np.random.default_rng(0)
    half = np.array([0.007, 0.01, 0.05])
    pts, nrm = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = rng.uniform(-half + 0.003, half - 0.003, size=(300, 3))
            p[:, axis] = sign * half[axis]
            n = np.zeros((300, 3))
            n[:, axis] = sign
            pts.append(p), nrm.append(n)
    xyz, normal = np.concatenate(pts), np.concatenate(nrm)
    cloud = CanonicalCloud(xyz.astype(np.float32), np.zeros((len(xyz), 3), np.uint8), normal.astype(np.float32),
                           np.zeros(len(xyz), np.int16), np.ones(len(xyz), bool))
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [0.3, -0.1, 0.8]
    face = rng.integers(0, len(xyz), 200)
    query = xyz[face] @ T[:3, :3].T + T[:3, 3] + 0.001 * (normal[face] @ T[:3, :3].T)  # 1 mm outside
    got = model_normals(query, T[None], cloud)
    assert got.shape == (200, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, normal[face] @ T[:3, :3].T, atol=1e-6)
