"""Seed-demo episodes (pliers_b, Sawyer, sequential): oracle vs estimated perception, interleaved per
seed in one process (on a shared machine wall times move with the load; CPU seconds less so).

    PYTHONPATH=. MUJOCO_GL=egl python scripts/perception_seed_demos.py ASSETS_DIR 0,1,2,3 \
        oracle,estimated@none,estimated@none@0.002

A mode: ``oracle``, or ``estimated@TRACK[@NOISE]`` (TRACK: seconds between rescans during the approach
to a hanging part, ``none`` for the evaluation's default; NOISE: depth noise in metres). One JSON line
per episode: outcome, wall and CPU seconds, scans, and the pose estimates' errors against the truth."""
import hashlib, json, sys, time
import numpy as np
from pathlib import Path
from vmao_data.control import EpisodeConfig, demo_contacts, run_episode
from vmao_data.evaluate import EvaluateConfig, ScanPerception, _GroupSampler
from vmao_data.scene import SceneConfig, build_scene

assets = Path(sys.argv[1])
seeds = [int(s) for s in sys.argv[2].split(",")]
modes = sys.argv[3].split(",")  # oracle | estimated@TRACK[@NOISE]
for seed in seeds:
    scene = build_scene(SceneConfig(asset="pliers_b", assets_dir=assets, robot="sawyer", seed=seed))
    contacts = demo_contacts(scene, 0, "sequential")
    for mode in modes:
        name, *opt = mode.split("@")
        t0, c0 = time.perf_counter(), time.process_time()
        sampler = perception = None
        if name == "estimated":
            track = None if opt[0] == "none" else float(opt[0])
            noise = float(opt[1]) if len(opt) > 1 else 0.0
            sampler = _GroupSampler(EvaluateConfig(checkpoint=Path("none"), asset="pliers_b", out=Path("."),
                                                   depth_noise=noise), scene, None, seed)
            perception = ScanPerception(sampler)
            if track is not None:
                perception.track_period = track
        o = run_episode(scene, contacts, EpisodeConfig(order="sequential", seed=seed), perception=perception)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        errs = [obs.errors(scene.part_names, sampler.cloud) for obs in sampler.observations] if sampler else []
        tr = [t for e in errs for t in e["translation_m"]]
        rot = [t for e in errs for t in e["rotation_deg"]]
        jt = [t for e in errs for t in e["joint_error"]]
        add = [t for e in errs for t in e["add_m"]]
        digest = hashlib.sha256(b"".join(obs.qpos.tobytes() for obs in sampler.observations)).hexdigest()[:12] \
            if sampler else ""
        if sampler:
            sampler.close()
        print(json.dumps({"seed": seed, "mode": mode, "success": o.success, "cause": o.cause,
                          "wall_s": round(wall, 2), "cpu_s": round(cpu, 2), "sim_s": round(o.sim_seconds, 2),
                          "scans": len(errs), "max_t_mm": round(1000 * max(tr, default=0), 2),
                          "mean_t_mm": round(1000 * float(np.mean(tr)) if tr else 0, 3),
                          "max_rot_deg": round(max(rot, default=0), 2), "mean_rot_deg": round(float(np.mean(rot)) if rot else 0, 2),
                          "max_joint_deg": round(float(np.degrees(max(jt, default=0))), 2),
                          "max_add_mm": round(1000 * max(add, default=0), 2), "mean_add_mm": round(1000 * float(np.mean(add)) if add else 0, 3),
                          "final_err_mm": round(1000 * float(o.part_errors[:, 0].max()), 1),
                          "estimates_sha256": digest}), flush=True)
