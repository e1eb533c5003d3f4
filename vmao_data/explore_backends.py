"""Where exploration trials run: in this process, in a local process pool, or on a Ray cluster.

``trial_backend(...) -> Backend``: submit trials, wait for them, read their :class:`TrialOutput`.
Workers live for the whole exploration (all rounds), each with its own :class:`TrialRunner`, so a
worker compiles a scene configuration and opens its renderer once.

Ray: ``ray_address`` joins a running cluster (``ray start --head`` / ``ray start --address``); none
starts a local one with ``workers`` CPUs. A node needs nothing but the package installed: the
built asset (its ``manifest.json`` and the outputs it lists) travels in Ray's object store, and a
node unpacks it once into its own cache folder (``$TMPDIR/vmao-ray-assets/MANIFEST_SHA256``),
checking every file's sha256 against the manifest. Trials on a node that dies are retried on
others (``RAY_TASK_RETRIES``): a trial's record depends on ``(seed, i)`` alone, so a retried trial
gives the same bytes, and the dataset is written by the driver only.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from vmao_data.errors import VmaoError
from vmao_data.trial import PartTuple, TrialConfig, TrialOutput, TrialRunner

RAY_TASK_RETRIES = 5  # retries of a trial whose worker or node died (not of a trial that raised)
ASSET_CACHE = "vmao-ray-assets"
# Mesa's llvmpipe renders on threads of its own (as many as the machine has cores) unless told
# otherwise: with one worker per core they would oversubscribe the cores, so pool and Ray workers
# render in their own thread (a worker is one core). The images are the same bytes either way.
WORKER_ENV = {"LP_NUM_THREADS": "0"}

# The runner of a pool or Ray worker process: created by its first trial, kept until the process
# ends (that is what keeps the compiled scene and the renderer across trials and rounds).
_WORKER_RUNNER: TrialRunner | None = None


class Backend:
    """Runs trials: ``submit(i, pool, key)`` queues trial i with ``pool`` (``key`` names that pool
    version) and returns a handle; ``result(handle)`` waits for its :class:`TrialOutput` (or raises
    what the trial raised); ``cancel(handles)`` drops queued trials whose results are not wanted;
    ``workers`` is how many trials run at once; ``close()`` ends the workers."""

    workers = 1
    concurrent = True  # trials run while the driver waits (so the next round can be queued ahead)

    def submit(self, i: int, pool: list[PartTuple], key) -> object:
        raise NotImplementedError

    def result(self, handle) -> TrialOutput:
        return handle.result()

    def cancel(self, handles: list) -> None:
        for handle in handles:
            handle.cancel()  # a queued future is dropped; a running one finishes and is ignored

    def close(self) -> None:
        pass


class InProcess(Backend):
    """One worker: this process; a trial runs when submitted."""

    concurrent = False

    def __init__(self, trial: TrialConfig):
        self.trial, self.runner = trial, TrialRunner()

    def submit(self, i, pool, key):
        f = concurrent.futures.Future()
        try:
            f.set_result(self.runner.run(self.trial, i, pool))
        except Exception as e:  # kept for result(), as a pool worker's would be
            f.set_exception(e)
        return f

    def close(self):
        self.runner.close()


class LocalPool(Backend):
    """``workers`` spawned processes, alive for the whole exploration."""

    def __init__(self, trial: TrialConfig, workers: int):
        from vmao_data.workers import process_pool

        self.trial, self.workers = trial, workers
        self.ex = process_pool(workers, initializer=_init_worker)

    def submit(self, i, pool, key):
        return self.ex.submit(_worker_trial, self.trial, i, pool)

    def close(self):
        self.ex.shutdown(cancel_futures=True)


def trial_backend(backend: str, trial: TrialConfig, workers: int, ray_address: str | None = None) -> Backend:
    if backend == "ray":
        return RayCluster(trial, workers, ray_address)
    if backend != "local":
        raise VmaoError(f"unknown backend {backend!r}; one of local, ray")
    return InProcess(trial) if workers <= 1 else LocalPool(trial, workers)


def _init_worker() -> None:
    for key, value in WORKER_ENV.items():
        os.environ.setdefault(key, value)


def _worker_trial(trial: TrialConfig, i: int, pool: list[PartTuple]) -> TrialOutput:
    global _WORKER_RUNNER
    if _WORKER_RUNNER is None:
        _WORKER_RUNNER = TrialRunner()
    return _WORKER_RUNNER.run(trial, i, pool)


# ----------------------------------------------------------------------------------------------- Ray


class RayCluster(Backend):
    """One Ray task per trial on a running cluster (``address``) or a local one (``workers`` CPUs)."""

    def __init__(self, trial: TrialConfig, workers: int, address: str | None):
        import ray

        self.own = not ray.is_initialized()  # joined here (and left on close), or the caller's connection
        try:
            if self.own and address:
                ray.init(address=address, log_to_driver=False)
            elif self.own:
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        except ConnectionError as e:
            raise VmaoError(f"cannot join the Ray cluster at {address}: {e}") from None
        self.ray, self.trial = ray, trial
        asset = pack_asset(Path(trial.assets_dir) / trial.asset)
        self.shipped = (asset["sha256"], [ray.put(asset)])  # a nested ref: fetched only by nodes that lack it
        # Workers render offscreen: the same GL backend as here (a node's own environment otherwise).
        env = {"env_vars": {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
                            **{k: os.environ.get(k, v) for k, v in WORKER_ENV.items()}}}
        self.remote = ray.remote(num_cpus=1, max_retries=RAY_TASK_RETRIES, retry_exceptions=False,
                                 runtime_env=env)(_ray_trial)
        self.workers = int(ray.cluster_resources().get("CPU", 1))
        self._pools: dict = {}  # pool key -> object ref (the versions of the rounds in flight)

    def submit(self, i, pool, key):
        if key not in self._pools:
            if len(self._pools) > 4:
                self._pools.pop(next(iter(self._pools)))
            self._pools[key] = self.ray.put(pool)
        return self.remote.remote(self.trial, i, self._pools[key], self.shipped)

    def cancel(self, handles):
        for ref in handles:
            self.ray.cancel(ref)

    def result(self, handle):
        try:
            return self.ray.get(handle)
        except self.ray.exceptions.RayTaskError as e:  # a trial raised: a VmaoError as the worker raised it
            if isinstance(e.cause, VmaoError):
                raise e.cause from None
            raise

    def close(self):
        if self.own:
            self.ray.shutdown()


def _ray_trial(trial: TrialConfig, i: int, pool: list[PartTuple], shipped: tuple) -> TrialOutput:
    sha, (ref,) = shipped
    folder = _node_asset(sha, ref, trial.asset)
    return _worker_trial(dataclasses.replace(trial, assets_dir=folder), i, pool)


def pack_asset(folder: Path) -> dict:
    """A built asset as ``{"name", "sha256" (of manifest.json), "files": {relative path: bytes}}``:
    ``manifest.json`` and every output it lists."""
    folder = Path(folder)
    try:
        manifest = (folder / "manifest.json").read_bytes()
        outputs = json.loads(manifest)["outputs"]
        files = {rel: (folder / rel).read_bytes() for rel in sorted(outputs)}
    except (OSError, KeyError, ValueError) as e:
        raise VmaoError(f"cannot ship asset {folder}: {e}") from None
    files["manifest.json"] = manifest
    return {"name": folder.name, "sha256": hashlib.sha256(manifest).hexdigest(), "files": files}


def unpack_asset(asset: dict, root: Path) -> Path:
    """Write a packed asset under ``root/SHA256/NAME`` (once: atomically, by renaming a finished
    folder into place), checking every file against the manifest; returns ``root/SHA256``, the
    assets folder to load it from."""
    target = Path(root) / asset["sha256"]
    if (target / asset["name"] / "manifest.json").is_file():
        return target
    outputs = json.loads(asset["files"]["manifest.json"])["outputs"]
    Path(root).mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{asset['sha256'][:12]}.", dir=root))
    try:
        for rel, data in asset["files"].items():
            if rel != "manifest.json" and hashlib.sha256(data).hexdigest() != outputs.get(rel):
                raise VmaoError(f"shipped asset {asset['name']!r}: {rel} does not match its manifest")
            path = tmp / asset["name"] / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
        try:
            os.rename(tmp, target)
        except OSError:  # another worker on this node unpacked it first
            if not (target / asset["name"] / "manifest.json").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def _node_asset(sha: str, ref, name: str) -> Path:
    """The assets folder holding the shipped asset on this node (unpacked on first use)."""
    root = Path(tempfile.gettempdir()) / ASSET_CACHE
    if (root / sha / name / "manifest.json").is_file():
        return root / sha
    import ray

    return unpack_asset(ray.get(ref), root)
