"""Training checkpoints: what they hold, atomic writes, loading, and sampling from them.

A checkpoint is one ``torch.save`` dict (loaded with ``weights_only=True``: tensors and plain
Python values only) holding the model and optimizer state, RNG states, the step, the train and
model configs, the code version, the scene split, the loss history so far, the dataset
version it was trained on (location, ref, tag, snapshot id, content hash) and the numerics it was
trained with (:func:`training_numerics`: torch's CPU kernel level, BLAS, threads, CUDA/cuDNN, plus
numpy's BLAS kernel and SIMD level). Training from a seed repeats bit for bit only with the same
numerics (same machine kind, thread count and device); across machines it is not guaranteed.

A checkpoint pairs with exactly one dataset snapshot: :func:`load_checkpoint` with
``dataset=`` refuses any other, naming both snapshot ids.
"""

from __future__ import annotations

import dataclasses
import io
import os
import re
import tempfile
from pathlib import Path

import numpy as np
import torch

from vmao_data.dataset import Dataset, open_dataset

from .cvae import ContactCVAE, ModelConfig, Top1Baseline
from .data import TrainError, rgb_to_float
from .sampling import sample_contact_tuples

FORMAT = "vmao.contact-checkpoint"
FORMAT_VERSION = 1
MODELS = {"cvae": ContactCVAE, "top1": Top1Baseline}
LAST = "last.pt"


class CheckpointError(TrainError):
    """A checkpoint file that cannot be read, or a dataset version it does not pair with."""


def training_numerics(device: torch.device) -> dict:
    """What the weights were computed with: torch's ATen CPU kernel level (``AVX512``, ``AVX2``, ...),
    its BLAS (``BLAS_INFO`` of the build), intra-op threads, deterministic-algorithms flag and, on
    CUDA, the device, CUDA and cuDNN versions; with :func:`vmao_data.numerics.numerics_info`."""
    from vmao_data.numerics import numerics_info

    build = dict(re.findall(r"\b(BLAS_INFO|LAPACK_INFO)=([^,\s]+)", torch.__config__.show()))
    t = {"version": str(torch.__version__), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
         "blas": build.get("BLAS_INFO"), "lapack": build.get("LAPACK_INFO"), "threads": torch.get_num_threads(),
         "deterministic_algorithms": torch.are_deterministic_algorithms_enabled(), "device": str(device)}
    if device.type == "cuda":
        t.update(cuda_device=torch.cuda.get_device_name(device), cuda=torch.version.cuda,
                 cudnn=torch.backends.cudnn.version())
    return {"torch": t, **numerics_info()}


def checkpoint_name(step: int) -> str:
    return f"ckpt_{step:06d}.pt"


def model_config_to_dict(cfg: ModelConfig) -> dict:
    """JSON-able: tuples become lists."""
    return {k: _lists(v) for k, v in dataclasses.asdict(cfg).items()}


# ModelConfig fields added after checkpoints were first written, with the value that reproduces the
# network and loss of a checkpoint that lacks them (not today's defaults).
LEGACY_MODEL_CONFIG = {"free_bits": 0.0, "latent_inject": "coarsest", "contact_centroids": False,
                       "xyz_features": False}


def stored_model_config(d: dict) -> dict:
    """A checkpoint's stored model config with the fields it predates filled in as it was trained."""
    return {**LEGACY_MODEL_CONFIG, **d}


def model_config_from_dict(d: dict) -> ModelConfig:
    """Inverse of :func:`model_config_to_dict` (lists back to tuples); unknown keys are refused."""
    known = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise TrainError(f"model config: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
    try:
        return ModelConfig(**{k: _tuples(v) for k, v in d.items()})
    except (TypeError, ValueError) as e:
        raise TrainError(f"model config: {e}") from None


def _lists(v):
    return [_lists(x) for x in v] if isinstance(v, (list, tuple)) else v


def _tuples(v):
    return tuple(_tuples(x) for x in v) if isinstance(v, (list, tuple)) else v


def build_model(kind: str, cfg: ModelConfig) -> ContactCVAE | Top1Baseline:
    if kind not in MODELS:
        raise TrainError(f"unknown model {kind!r} (known: {', '.join(MODELS)})")
    return MODELS[kind](cfg)


def atomic_write(path: Path, data: bytes) -> None:
    """Write to a temporary file beside ``path``, fsync, then rename over it."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; these are ordinary output files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_checkpoint(run_dir: Path, payload: dict) -> Path:
    """Write ``run_dir/ckpt_{step:06d}.pt`` and then the same bytes to ``run_dir/last.pt``, each
    atomically (a crash leaves the previous ``last.pt`` intact). Returns the step file's path."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    data = buf.getvalue()
    path = Path(run_dir) / checkpoint_name(int(payload["step"]))
    atomic_write(path, data)
    atomic_write(Path(run_dir) / LAST, data)
    return path


@dataclasses.dataclass
class Checkpoint:
    """A loaded checkpoint; ``payload`` is the saved dict (see the module docstring)."""

    path: Path
    payload: dict

    @property
    def step(self) -> int:
        return int(self.payload["step"])

    @property
    def model_kind(self) -> str:
        return self.payload["model"]

    @property
    def model_config(self) -> ModelConfig:
        return model_config_from_dict(stored_model_config(self.payload["model_config"]))

    @property
    def train_config(self) -> dict:
        return self.payload["train_config"]

    @property
    def dataset(self) -> dict:
        """``location``, ``ref``, ``tag``, ``snapshot_id``, ``content_hash``, ``episodes``, ``config``."""
        return self.payload["dataset"]

    @property
    def snapshot_id(self) -> str:
        return self.payload["dataset"]["snapshot_id"]

    def model(self, device: str | torch.device = "cpu") -> ContactCVAE | Top1Baseline:
        """A fresh model with the saved weights, on ``device``, in eval mode."""
        model = build_model(self.model_kind, self.model_config)
        model.load_state_dict(self.payload["model_state"])
        return model.to(device).eval()


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A ``.pt`` file, or a run folder (its ``last.pt``)."""
    p = Path(path)
    if p.is_dir():
        p = p / LAST
    if not p.is_file():
        raise CheckpointError(f"no checkpoint at {path}" + (" (no last.pt in that folder)" if Path(path).is_dir()
                                                            else ""))
    return p


def check_pairing(ckpt: Checkpoint, ds: Dataset) -> None:
    """Raise :class:`CheckpointError` unless ``ds`` is the snapshot ``ckpt`` was trained on."""
    if ds.snapshot_id != ckpt.snapshot_id:
        d = ckpt.dataset
        made = f"{d['location']}@{d['tag'] or d['ref']}"
        raise CheckpointError(
            f"checkpoint {ckpt.path} was trained on snapshot {ckpt.snapshot_id} ({made}); dataset "
            f"{ds.location}@{ds.ref} is snapshot {ds.snapshot_id}: a checkpoint pairs only with the "
            f"dataset snapshot it was made from")


def _reason(e: Exception) -> str:
    """The telling line of a ``torch.load`` error (its unpickler line when there is one)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return next((ln for ln in lines if "Unpickler error" in ln), lines[0] if lines else type(e).__name__)


def load_checkpoint(path: str | os.PathLike, dataset: Dataset | str | None = None,
                    map_location: str | torch.device = "cpu") -> Checkpoint:
    """Load a checkpoint file (or a run folder's ``last.pt``).

    ``dataset`` (an open :class:`Dataset` or a ``PATH@TAG`` spec) must be the snapshot the
    checkpoint was trained on; another one raises :class:`CheckpointError` naming both ids.
    """
    p = resolve_checkpoint(path)
    try:
        payload = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated file, not a torch file, unsafe pickle
        raise CheckpointError(f"cannot read checkpoint {p}: {_reason(e)}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{p} is not a vmao contact-model checkpoint (no {FORMAT!r} format)")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{p} has checkpoint format_version {payload.get('format_version')}; "
                              f"this vmao reads {FORMAT_VERSION}")
    ckpt = Checkpoint(p, payload)
    if dataset is not None:
        check_pairing(ckpt, open_dataset(dataset) if isinstance(dataset, (str, os.PathLike)) else dataset)
    return ckpt


def load_model(checkpoint: str | os.PathLike | Checkpoint, device: str | torch.device = "cpu",
               dataset: Dataset | str | None = None) -> ContactCVAE | Top1Baseline:
    """The trained model of a checkpoint file, run folder or :class:`Checkpoint`, in eval mode."""
    ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint, dataset)
    if isinstance(checkpoint, Checkpoint) and dataset is not None:
        check_pairing(ckpt, open_dataset(dataset) if isinstance(dataset, (str, os.PathLike)) else dataset)
    return ckpt.model(device)


def sample_contacts(checkpoint_or_model, scan_xyz, scan_rgb, affordance_mask, k: int,
                    seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``k`` contact tuples for one scan, for evaluation.

    ``scan_xyz [N, 3]`` (m), ``scan_rgb [N, 3]`` (uint8 0..255 as stored, or floats in [0, 1]),
    ``affordance_mask [N]`` bool -> ``indices [k, 2]`` i8 (into the scan, inside the mask) and
    ``points [k, 2, 3]`` f4, as numpy. ``checkpoint_or_model`` is a checkpoint path, run folder,
    :class:`Checkpoint` or a loaded model. ``seed`` draws the CVAE's latent codes (see
    :func:`vmao_model.sampling.sample_contact_tuples`); the same seed gives the same tuples.
    """
    model = checkpoint_or_model if isinstance(checkpoint_or_model, torch.nn.Module) else load_model(checkpoint_or_model)
    xyz = torch.as_tensor(np.asarray(scan_xyz, np.float32) if not isinstance(scan_xyz, torch.Tensor) else scan_xyz)
    mask = torch.as_tensor(np.asarray(affordance_mask) if not isinstance(affordance_mask, torch.Tensor)
                           else affordance_mask)
    generator = torch.Generator().manual_seed(int(seed))
    indices, points = sample_contact_tuples(model, xyz.to(torch.float32), rgb_to_float(scan_rgb), mask, k,
                                            generator=generator)
    return indices.cpu().numpy().astype(np.int64), points.cpu().numpy().astype(np.float32)
