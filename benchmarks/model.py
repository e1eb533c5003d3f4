"""Contact-model speed at 8192 points: training samples/s, FLOP/s, per-layer time, inference, memory.

Registered as ``model_train``; CPU always, CUDA too when present. The scene is synthetic (a 1 m
table with a box on it) because only speed is measured here. Every figure has its reference
measured in the same process:

- ``train_samples_per_s``: forward, loss, backward and an Adam step on an in-memory batch whose
  geometry comes from the per-scan cache (as :func:`vmao_model.train.train` runs, on CPU under its
  :func:`~vmao_model.train.deterministic_algorithms`; reading the cache is part of the ``train``
  benchmark's data time). Reference: the implementation before the cache
  (FPS and ball queries with the PyTorch kernels inside every step, textbook gather-then-MLP
  layers: :func:`vmao_model.cvae.use_reference_layers`) with the architecture it had
  (``REFERENCE_CONFIG``: 32 neighbours per ball at every level, a set upconv as the last decoder
  layer); ``ratio`` = ours / reference (a speed-up). ``details.previous_config_step_s``: our layers
  and cache on ``REFERENCE_CONFIG``, which splits the speed-up into kernels and architecture.
- ``train_samples_per_s_bfloat16``: ours with the forward pass under bfloat16 autocast (the opt-in
  ``TrainConfig(precision="bfloat16")``), against the same float32 reference. Only where bfloat16
  matmuls are at least ``BF16_MIN_SHARE`` as fast as float32 ones on a small probe
  (``matmul_flops_per_s_bfloat16/.../N256`` records the probe either way): a CPU without native
  bfloat16 (this 2-core AVX2 machine: ~1 GFLOP/s, a 4096 x 4096 product takes minutes) would spend
  most of an hour on rows that only say "do not use bfloat16 here".
- ``flops_share_of_matmul``: floating-point operations of one training step (counted by
  ``torch.utils.flop_counter.FlopCounterMode``; matmuls only, as that counter does) per second of
  the step, as a share of what ``torch.matmul`` reaches on 4096 x 4096 float32 matrices in the same
  run. ``details.reference_flops_share`` counts the textbook layers' operations on our architecture
  over our time instead (the work of the textbook layers, done in our time).
- ``matmul_floor_samples_per_s``: samples/s of a step that did nothing but its matrix products,
  each timed alone on its shape (:func:`matmul_floor_s`): the ceiling of any fusion of the other
  operations with these matmul kernels; its ``floor_flops_per_s`` says how fast the step's skinny
  products run against the 4096-square ``torch.matmul``.
- ``layer_ms/...``: forward + backward of each layer on its recorded inputs
  (:mod:`benchmarks.model_layers`), ours against the reference layers; ``geometry_ms``: FPS, ball
  queries and k-NN of a batch, ours (numba, CPU) against the PyTorch kernels.
- ``inference_ms``: one scene, eval mode, geometry included, decoding one latent code from the
  prior; ``sample_contacts_ms``: :func:`vmao_model.sampling.sample_contact_tuples` with K = 5 codes.
- ``peak_rss_gib`` (CPU) / ``peak_gib`` (CUDA): peak memory of training steps at the batch sizes
  the paper pipelines use (8) and twice that, each in a fresh process on CPU.
- ``fps_ms``, ``ball_query_ms``: the index operations against fpsample and the sort-based
  pure-PyTorch ball query most PointNet++ re-implementations use.

Times are medians over repeats after a warm-up. ``details.load`` is ``os.getloadavg()`` before
the row was measured: the machine is shared, so read the figures with it. On a loaded machine
run with ``OMP_WAIT_POLICY=PASSIVE``: with the default (spinning) OpenMP threads a 2-thread step
waits for a preempted thread and the wall time -- and CPU time -- of every row inflates several
fold (seen here at load 4-6: 0.35 instead of 4.8 samples/s). Like training, the
benchmark keeps freed large blocks in the heap (:mod:`vmao_model.memory`), for ours and the
reference alike.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import os
import statistics
import time

import numpy as np
import torch

from benchmarks import Result, register
from vmao_model import ContactCVAE, ModelConfig, Top1Baseline, contact_labels_batch
from vmao_model.cvae import use_reference_layers
from vmao_model.geometry import compute_geometry
from vmao_model.memory import keep_large_allocations
from vmao_model.pointnet2 import ball_query, farthest_point_sample, index_points
from vmao_model.train import deterministic_algorithms

N_POINTS = 8192
CPU_BATCHES = (2, 8)
CUDA_BATCHES = (8, 32)
MEMORY_BATCHES = (8, 16)
WARMUP, REPEATS, TRAIN_STEPS = 1, 3, 3
MATMUL_N = 4096
BF16_PROBE_N = 256  # the bfloat16 probe: 34 MFLOP, well under a second even at ~1 GFLOP/s
BF16_MIN_SHARE = 0.25  # bfloat16 rows only where its matmul reaches this share of float32's
MODELS = (ContactCVAE, Top1Baseline)
# the architecture before the defaults took FlowNet3D's neighbour counts and 3-NN last layer
REFERENCE_CONFIG = dataclasses.replace(ModelConfig(), sa_nsample=(32, 32, 32), final_layer="upconv")


def synthetic_batch(batch: int, n: int = N_POINTS, seed: int = 0, device: str = "cpu"):
    """``xyz [B, n, 3]``, ``rgb [B, n, 3]``, ``labels [B, n, 2]``: a table at z = 0 and a box."""
    rng = np.random.default_rng(seed)
    n_box = n // 4
    xyz = np.empty((batch, n, 3))
    xyz[:, n_box:, :2] = rng.uniform(-0.5, 0.5, size=(batch, n - n_box, 2))
    xyz[:, n_box:, 2] = 0.0
    box = rng.uniform(-1, 1, size=(batch, n_box, 3))
    face = rng.integers(0, 3, size=(batch, n_box))
    np.put_along_axis(box, face[..., None], rng.choice([-1.0, 1.0], size=(batch, n_box, 1)), axis=-1)
    xyz[:, :n_box] = box * [0.05, 0.1, 0.05] + [0.0, 0.0, 0.05]
    rgb = np.where(np.arange(n)[None, :, None] < n_box, [0.8, 0.1, 0.1], [0.5, 0.5, 0.5])
    rgb = rgb + rng.normal(0, 0.02, size=(batch, n, 3))
    xyz_t = torch.tensor(xyz, dtype=torch.float32, device=device)
    fingers = torch.tensor([[-0.05, 0.0, 0.05], [0.05, 0.0, 0.05]], device=device).expand(batch, 2, 3)
    return (xyz_t, torch.tensor(rgb, dtype=torch.float32, device=device),
            contact_labels_batch(xyz_t, fingers, 0.02))


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def timed(fn, device: str, repeats: int = REPEATS, warmup: int = WARMUP) -> tuple[float, float]:
    """Median wall seconds and median process CPU seconds of ``fn`` (all threads). On a shared
    machine CPU / wall below the thread count says how much of the cores the run actually got."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        _sync(device)
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        _sync(device)
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return statistics.median(wall), statistics.median(cpu)


def median_seconds(fn, device: str, repeats: int = REPEATS, warmup: int = WARMUP) -> float:
    return timed(fn, device, repeats, warmup)[0]


def matmul_flops(device: str, n: int = MATMUL_N, dtype=torch.float32) -> float:
    """FLOP/s of ``torch.matmul`` on two ``n x n`` matrices of ``dtype``."""
    g = torch.Generator().manual_seed(0)
    a, b = (torch.randn(n, n, generator=g).to(device, dtype) for _ in range(2))
    return 2 * n**3 / median_seconds(lambda: torch.matmul(a, b), device, repeats=5)


def bf16_probe(device: str, info: dict) -> tuple[Result, bool]:
    """bfloat16 against float32 matmul FLOP/s on ``BF16_PROBE_N`` matrices: the row, and whether
    bfloat16 is fast enough here for its training rows to be worth measuring."""
    bf16, f32 = (matmul_flops(device, BF16_PROBE_N, dtype) for dtype in (torch.bfloat16, torch.float32))
    useful = bf16 >= BF16_MIN_SHARE * f32
    what = (f"torch.matmul, two {BF16_PROBE_N} x {BF16_PROBE_N} bfloat16 matrices; reference: float32, same size. "
            + ("bfloat16 training rows measured" if useful else
               f"bfloat16 training rows not measured: under {BF16_MIN_SHARE:.0%} of float32 (no native bfloat16 "
               "on this device; TrainConfig(precision='bfloat16') would be slower than float32 here)"))
    return Result(f"model_train/matmul_flops_per_s_bfloat16/{device}/N{BF16_PROBE_N}", bf16, "FLOP/s", reference=f32,
                  details=dict(info, what=what, bfloat16_rows=useful, load=_load())), useful


@torch.no_grad()
def ball_query_sort_reference(radius: float, nsample: int, xyz: torch.Tensor, new_xyz: torch.Tensor) -> torch.Tensor:
    """The common pure-PyTorch ball query: full distance matrix, full sort. ``[B, S, nsample]``."""
    B, N, _ = xyz.shape
    S = new_xyz.shape[1]
    d2 = torch.cdist(new_xyz, xyz) ** 2
    idx = torch.arange(N, device=xyz.device).expand(B, S, N).clone()
    idx[d2 >= radius * radius] = N
    idx = idx.sort(dim=-1).values[:, :, :nsample]
    first = idx[:, :, :1].expand_as(idx)
    return torch.where(idx == N, first, idx)


def make_model(model_cls, cfg: ModelConfig, device: str, reference: bool = False):
    torch.manual_seed(0)
    model = model_cls(cfg).to(device).train()
    return use_reference_layers(model) if reference else model


def train_step_fn(model, xyz, rgb, labels, reference: bool, bf16: bool = False):
    """One training step: ours reads precomputed geometry, the reference computes it in the step.
    ``bf16``: the forward pass under bfloat16 autocast, as ``TrainConfig(precision="bfloat16")``."""
    cfg = model.cfg
    geometry = None if reference else compute_geometry(xyz, cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    device = xyz.device.type

    # as train() runs on CPU: deterministic algorithms (without NaN-filling fresh memory)
    determinism = deterministic_algorithms if device == "cpu" else contextlib.nullcontext

    def step():
        with determinism():
            g = compute_geometry(xyz, cfg, kernel="torch") if reference else geometry
            with torch.autocast(device, dtype=torch.bfloat16, enabled=bf16):
                out = model(xyz, rgb, labels, geometry=g)
            terms = model.loss(out, labels)
            opt.zero_grad(set_to_none=True)
            terms.total.backward()
            opt.step()

    return step


def step_flops(model, xyz, rgb, labels) -> int:
    """Floating-point operations (FlopCounterMode: matmuls) of one forward + backward."""
    from torch.utils.flop_counter import FlopCounterMode

    geometry = compute_geometry(xyz, model.cfg)
    counter = FlopCounterMode(display=False)
    with counter:
        model.loss(model(xyz, rgb, labels, geometry=geometry), labels).total.backward()
    model.zero_grad(set_to_none=True)
    return counter.get_total_flops()


def matmul_floor_s(model, xyz, rgb, labels, device: str) -> tuple[float, int]:
    """(seconds, count) of one training step's matrix products alone: every ``aten::mm`` / ``addmm``
    of a forward + backward (shapes recorded by ``torch.profiler``) timed by itself on fresh
    contiguous operands of its shape, median of 3. What the step would take if everything but the
    products were free -- the bound no fusion of the other operations can beat."""
    from torch.profiler import ProfilerActivity, profile

    geometry = compute_geometry(xyz, model.cfg)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        model.loss(model(xyz, rgb, labels, geometry=geometry), labels).total.backward()
    model.zero_grad(set_to_none=True)
    # operands: mm (a, b); addmm (bias, a, b, beta, alpha)
    shapes = [e.input_shapes[1:3] if e.name == "aten::addmm" else e.input_shapes[:2]
              for e in prof.events() if e.name in ("aten::mm", "aten::addmm")]
    g = torch.Generator().manual_seed(0)
    total = 0.0
    for shape in shapes:
        x, y = (torch.randn(*dims, generator=g).to(device) for dims in shape)
        total += median_seconds(lambda: torch.mm(x, y), device)
    return total, len(shapes)


def _vm_hwm_gib() -> float:
    """This process's peak resident memory (``VmHWM``; unlike ``ru_maxrss`` it restarts at exec,
    so a spawned child does not inherit its parent's peak)."""
    with open("/proc/self/status") as f:
        kib = next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
    return kib / 2**20


def _peak_rss_child(model_name: str, batch: int, steps: int, queue) -> None:
    """In a fresh process: peak RSS (GiB) before and after ``steps`` training steps."""
    keep_large_allocations()
    xyz, rgb, labels = synthetic_batch(batch)
    model = make_model({m.__name__: m for m in MODELS}[model_name], ModelConfig(), "cpu")
    step = train_step_fn(model, xyz, rgb, labels, reference=False)
    before = _vm_hwm_gib()
    for _ in range(steps):
        step()
    queue.put((before, _vm_hwm_gib()))


def peak_rss_gib(model_cls, batch: int, steps: int = 2) -> tuple[float, float]:
    """(peak RSS after set-up, peak RSS after ``steps`` steps) in GiB, measured in a spawned process."""
    import queue as queues

    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_peak_rss_child, args=(model_cls.__name__, batch, steps, queue))
    proc.start()
    while True:
        try:
            result = queue.get(timeout=5)
            break
        except queues.Empty:
            if not proc.is_alive():
                raise RuntimeError(f"peak-memory process for {model_cls.__name__} B={batch} died "
                                   f"(exit code {proc.exitcode})") from None
    proc.join()
    return result


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def train_rows(device: str, batches, info: dict, matmul: float, matmul_bf16: float | None = None) -> list[Result]:
    """Training samples/s, ours against the reference, with FLOP counts, per model and batch; with
    ``matmul_bf16`` also ours under bfloat16 autocast (opt-in precision)."""
    cfg = ModelConfig()
    rows = []
    for batch in batches:
        xyz, rgb, labels = synthetic_batch(batch, device=device)
        tag = f"{device}/B{batch}/N{N_POINTS}"
        for model_cls in MODELS:
            load = _load()
            if device == "cuda":
                torch.cuda.reset_peak_memory_stats()
            ours, ours_cpu = timed(train_step_fn(make_model(model_cls, cfg, device), xyz, rgb, labels, False),
                                   device, repeats=TRAIN_STEPS)
            peak = torch.cuda.max_memory_allocated() / 2**30 if device == "cuda" else None
            ref, ref_cpu = timed(train_step_fn(make_model(model_cls, REFERENCE_CONFIG, device, True), xyz, rgb,
                                               labels, True), device, repeats=TRAIN_STEPS)
            previous, _ = timed(train_step_fn(make_model(model_cls, REFERENCE_CONFIG, device), xyz, rgb, labels,
                                              False), device, repeats=TRAIN_STEPS)
            flops = step_flops(make_model(model_cls, cfg, device), xyz, rgb, labels)
            ref_flops = step_flops(make_model(model_cls, REFERENCE_CONFIG, device, True), xyz, rgb, labels)
            textbook_flops = step_flops(make_model(model_cls, cfg, device, True), xyz, rgb, labels)
            floor, products = matmul_floor_s(make_model(model_cls, cfg, device), xyz, rgb, labels, device)
            details = dict(info, batch=batch, steps=TRAIN_STEPS, warmup=WARMUP, load=load,
                           step_s=ours, reference_step_s=ref, step_cpu_s=ours_cpu, reference_step_cpu_s=ref_cpu,
                           previous_config_step_s=previous,
                           flops_per_step=flops,
                           reference_flops_per_step=ref_flops, matmul_flops_per_s=matmul,
                           reference=("FPS + ball queries (PyTorch kernels) in the step, textbook layers, "
                                      "REFERENCE_CONFIG (nsample 32, 32, 32; last layer upconv)"))
            if peak is not None:
                details["peak_gib"] = peak
            name = model_cls.__name__
            rows.append(Result(f"model_train/{name}/train_samples_per_s/{tag}", batch / ours, "samples/s",
                               reference=batch / ref, ratio=ref / ours, details=details))
            rows.append(Result(f"model_train/{name}/matmul_floor_samples_per_s/{tag}", batch / floor, "samples/s",
                               details=dict(details, matmul_floor_step_s=floor, products=products,
                                            floor_flops_per_s=flops / floor, what=(
                                                "samples/s if the step took only its matrix products, each "
                                                "timed alone (matmul_floor_s): an upper bound for this network "
                                                "with these kernels"))))
            rows.append(Result(f"model_train/{name}/flops_share_of_matmul/{tag}", flops / ours / matmul, "fraction",
                               details=dict(details, achieved_flops_per_s=flops / ours,
                                            reference_flops_share=textbook_flops / ours / matmul)))
            if matmul_bf16 is not None:
                bf16, bf16_cpu = timed(train_step_fn(make_model(model_cls, cfg, device), xyz, rgb, labels, False, True),
                                       device, repeats=TRAIN_STEPS)
                rows.append(Result(f"model_train/{name}/train_samples_per_s_bfloat16/{tag}", batch / bf16, "samples/s",
                                   reference=batch / ref, ratio=ref / bf16, details=dict(
                                       details, step_s=bf16, step_cpu_s=bf16_cpu, float32_step_s=ours, load=_load(),
                                       flops_share_of_bf16_matmul=flops / bf16 / matmul_bf16,
                                       bf16_matmul_flops_per_s=matmul_bf16,
                                       what="forward under torch.autocast(bfloat16); reference as above (float32)")))
    return rows


def layer_rows(device: str, batch: int, info: dict) -> list[Result]:
    """Per-layer forward + backward ms of the CVAE, ours against the reference layers, and the geometry."""
    from benchmarks.model_layers import layer_ms

    cfg = ModelConfig()
    xyz, rgb, labels = synthetic_batch(batch, device=device)
    geometry = compute_geometry(xyz, cfg)
    load = _load()
    ours = layer_ms(make_model(ContactCVAE, cfg, device), xyz, rgb, labels, geometry)
    ref = layer_ms(make_model(ContactCVAE, cfg, device, True), xyz, rgb, labels, geometry)
    tag = f"{device}/B{batch}/N{N_POINTS}"
    rows = [Result(f"model_train/ContactCVAE/layer_ms/{name}/{tag}", ours[name], "ms/batch", reference=ref[name],
                   ratio=ours[name] / ref[name], details=dict(info, batch=batch, load=load, what="forward + backward"))
            for name in ours]
    g_ours = median_seconds(lambda: compute_geometry(xyz, cfg), device)
    g_ref = median_seconds(lambda: compute_geometry(xyz, cfg, kernel="torch"), device)
    rows.append(Result(f"model_train/geometry_ms/{tag}", g_ours * 1e3, "ms/batch", reference=g_ref * 1e3,
                       ratio=g_ours / g_ref, details=dict(info, batch=batch, load=load, what=(
                           "FPS, ball queries and k-NN of every level; training reads it from the cache instead, "
                           "the reference computed it in every step"))))
    return rows


def inference_rows(device: str, info: dict) -> list[Result]:
    """One scene at a time, eval mode, geometry included."""
    from vmao_model.sampling import sample_contact_tuples

    cfg = ModelConfig()
    xyz, rgb, _ = synthetic_batch(1, device=device)
    rows = []
    for model_cls in MODELS:
        load = _load()
        model, ref_model = (make_model(model_cls, cfg, device, r).eval() for r in (False, True))
        z = torch.zeros(1, cfg.latent_dim, device=device) if model_cls is ContactCVAE else None
        with torch.no_grad():
            ours, ours_cpu = timed(lambda: model(xyz, rgb, z=z), device, repeats=7)
            ref = median_seconds(lambda: ref_model(xyz, rgb, z=z, geometry=compute_geometry(xyz, cfg, kernel="torch")),
                                 device)
        rows.append(Result(f"model_train/{model_cls.__name__}/inference_ms/{device}/B1/N{N_POINTS}", ours * 1e3,
                           "ms/sample", reference=ref * 1e3, ratio=ours / ref,
                           details=dict(info, load=load, cpu_ms=ours_cpu * 1e3,
                                        what="eval forward of one scene, geometry included")))
        mask = torch.zeros(N_POINTS, dtype=torch.bool, device=device)
        mask[: N_POINTS // 4] = True  # the box
        gen = torch.Generator().manual_seed(0)
        t = median_seconds(lambda: sample_contact_tuples(model, xyz[0], rgb[0], mask, k=5, generator=gen), device)
        rows.append(Result(f"model_train/{model_cls.__name__}/sample_contacts_ms/{device}/K5/N{N_POINTS}", t * 1e3,
                           "ms/scene", details=dict(info, load=load, k=5)))
    return rows


def index_rows(device: str, info: dict) -> list[Result]:
    """FPS and ball queries at 8192 points, batch 2, against fpsample / the sort-based PyTorch port."""
    cfg = ModelConfig()
    xyz, _, _ = synthetic_batch(2, device=device)
    tag = f"{device}/B2/N{N_POINTS}"
    fps_s = median_seconds(lambda: farthest_point_sample(xyz, cfg.npoints[0]), device)
    fps_details, fps_ref = dict(info, npoint=cfg.npoints[0], load=_load()), None
    if device == "cpu":
        import fpsample

        clouds = [c.numpy() for c in xyz]
        fps_ref = median_seconds(lambda: [fpsample.fps_sampling(c, cfg.npoints[0], start_idx=0) for c in clouds],
                                 device)
        fps_details.update(reference="fpsample.fps_sampling, one cloud at a time",
                           torch_kernel_ms=1e3 * median_seconds(
                               lambda: farthest_point_sample(xyz, cfg.npoints[0], kernel="torch"), device))
    rows = [Result(f"model_train/fps_ms/{tag}", fps_s * 1e3, "ms/batch",
                   reference=None if fps_ref is None else fps_ref * 1e3,
                   ratio=None if fps_ref is None else fps_s / fps_ref, details=fps_details)]
    centroids = index_points(xyz, farthest_point_sample(xyz, cfg.npoints[0]))
    queries = {  # (name, radius, nsample, points searched, query points)
        "sa1": (cfg.sa_radius[0], cfg.sa_nsample[0], xyz, centroids),
        "upconv_final": (cfg.up_radius[-1], cfg.up_nsample[-1], centroids, xyz),
    }
    for name, (radius, nsample, points, q) in queries.items():
        ours = median_seconds(lambda: ball_query(radius, nsample, points, q), device)
        ref = median_seconds(lambda: ball_query_sort_reference(radius, nsample, points, q), device, repeats=1)
        rows.append(Result(
            f"model_train/ball_query_ms/{name}/{tag}", ours * 1e3, "ms/batch", reference=ref * 1e3,
            ratio=ours / ref, details=dict(info, radius=radius, nsample=nsample, searched=points.shape[1],
                                           queries=q.shape[1], reference="sort-based PyTorch port", load=_load())))
    return rows


def memory_rows(info: dict) -> list[Result]:
    rows = []
    for model_cls in MODELS:
        for batch in MEMORY_BATCHES:
            before, peak = peak_rss_gib(model_cls, batch)
            rows.append(Result(f"model_train/{model_cls.__name__}/peak_rss_gib/cpu/B{batch}/N{N_POINTS}", peak, "GiB",
                               details=dict(info, batch=batch, rss_before_steps_gib=before,
                                            what="peak resident memory of a fresh process over 2 training steps")))
    return rows


def bench_device(device: str, batches) -> list[Result]:
    info = {"device": device, "points": N_POINTS, "threads": torch.get_num_threads(), "torch": torch.__version__}
    if device == "cuda":
        info["gpu"] = torch.cuda.get_device_name()
    matmul = matmul_flops(device)
    probe, bf16_useful = bf16_probe(device, info)
    matmul_bf16 = matmul_flops(device, dtype=torch.bfloat16) if bf16_useful else None
    rows = [Result(f"model_train/matmul_flops_per_s/{device}/N{MATMUL_N}", matmul, "FLOP/s",
                   details=dict(info, what=f"torch.matmul, two {MATMUL_N} x {MATMUL_N} float32 matrices",
                                load=_load(), bfloat16_flops_per_s=matmul_bf16)), probe]
    rows += train_rows(device, batches, info, matmul, matmul_bf16)
    rows += layer_rows(device, batches[0], info)
    rows += inference_rows(device, info)
    rows += index_rows(device, info)
    return rows


@register("model_train")
def model_train() -> list[Result]:
    """CPU figures, and CUDA figures when a GPU is present."""
    keep_large_allocations()  # as vmao_model.train does; the reference runs under the same setting
    rows = bench_device("cpu", CPU_BATCHES)
    rows += memory_rows({"device": "cpu", "threads": torch.get_num_threads()})
    if torch.cuda.is_available():
        rows += bench_device("cuda", CUDA_BATCHES)
    return rows


def as_json_rows(results: list[Result]) -> list[dict]:
    return [dataclasses.asdict(r) for r in results]
