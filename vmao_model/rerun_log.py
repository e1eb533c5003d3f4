"""Training recordings for the Rerun viewer (rerun-sdk 0.23): loss curves, contact maps, rollouts.

Entities, on the ``step`` timeline:

- ``loss/total``, ``loss/recon``, ``loss/kl``: every training step;
  ``loss/val/total``, ``loss/val/recon``, ``loss/val/kl``: every validation.
- ``val/scene{i}/rgb``: the scan of fixed validation sample ``i`` in its colours;
  ``val/scene{i}/label/finger{1,2}``: its target map; ``val/scene{i}/contacts``: the two
  finger contact points.
- ``val/scene{i}/z{j}/finger{1,2}`` (CVAE): the map decoded from fixed latent code ``j``
  (``z0 = 0``, the prior mean; the others fixed prior draws) at each validation, coloured by
  probability (viridis: dark = 0, yellow = 1); ``val/scene{i}/posterior/finger{1,2}``: the map
  from the posterior mean of the true contact map (the reconstruction). Top-1 logs
  ``val/scene{i}/top1/finger{1,2}`` instead.
- ``val/z_spread_m`` (CVAE): at each validation, the mean distance between the fixed codes' most
  probable contact points over the logged scenes (:func:`vmao_model.sampling.argmax_spread`): 0
  when every code decodes to the same contacts (the latent is ignored). In the recording only.

Rollouts (:mod:`vmao_model.rollout`), on the ``step`` timeline at each rollout step:

- ``rollout/success_rate`` (0..1) and ``rollout/causes/CAUSE`` (episodes ending so; every cause
  seen in an earlier rollout of the run is logged, 0 when absent);
- ``rollouts/scene{r}/scan`` (static): held-out scene ``r``'s scan; ``rollouts/scene{r}/contacts``:
  the grasp executed at this step (finger 1 red, finger 2 blue, a line per arm, labels ``armK``);
  ``rollouts/scene{r}/probability/finger{1,2}``: the model's map on that scan (viridis), beside it;
  ``rollouts/scene{r}/outcome``: the episode's cause as a text log line;
- ``rollouts/step_{step:06d}/run{r}/...``: the whole episode replayed, as ``vmao-data view`` logs it
  (``world/...``, ``plots/...``, ``events``, ``outcome``) on the ``sim_time`` timeline.

Positions are logged once (static); each validation logs only new colours. The maps are laid out
in one 3D view as a grid: one column per map kind (rgb, label, z0, z1, ...), rows per scene and
finger, each cell offset by a static ``Transform3D``. Every segment of a resumed run writes its own
file under one recording id (see :func:`vmao_model.train._open_recording`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

# viridis at 0, 1/8, ..., 1
_VIRIDIS = np.array([[68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
                     [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37]], np.float64)


def colormap(p: np.ndarray) -> np.ndarray:
    """Probabilities ``[N]`` in [0, 1] -> uint8 colours ``[N, 3]`` (viridis)."""
    x = np.clip(np.asarray(p, np.float64), 0.0, 1.0) * (len(_VIRIDIS) - 1)
    lo = np.minimum(np.floor(x).astype(int), len(_VIRIDIS) - 2)
    t = (x - lo)[:, None]
    return np.round(_VIRIDIS[lo] * (1 - t) + _VIRIDIS[lo + 1] * t).astype(np.uint8)


class TrainRecording:
    """One ``.rrd`` file of a training run; ``recording_id`` ties resumed segments together."""

    def __init__(self, path: Path, recording_id: str, point_radius: float = 0.004):
        import rerun as rr

        self.rr, self.path, self.radius = rr, Path(path), point_radius
        self.rec = rr.RecordingStream("vmao-train", recording_id=recording_id)
        self.rec.save(str(self.path))
        self.rec.log("val", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._columns: dict[str, int] = {"rgb": 0, "label": 1}
        self._cell = 1.0
        self._known: set[str] = set()

    def scalars(self, step: int, values: dict[str, float]) -> None:
        """``{"loss/total": v, ...}`` at ``step``."""
        self.rec.set_time("step", sequence=int(step))
        for path, v in values.items():
            self.rec.log(path, self.rr.Scalars(float(v)))

    def scenes(self, xyz: list[np.ndarray], rgb: list[np.ndarray], labels: list[np.ndarray],
               fingers: list[np.ndarray], map_names: list[str]) -> None:
        """Static parts of the fixed validation scenes: ``xyz [N, 3]``, ``rgb [N, 3]`` u1,
        ``labels [N, 2]``, ``fingers [2, 3]`` per scene; ``map_names`` are the columns to come."""
        rr = self.rr
        extent = max(float(np.ptp(x[:, :2], axis=0).max()) for x in xyz) if xyz else 1.0
        self._cell = 1.15 * max(extent, 1e-3)
        self._columns.update({name: 2 + k for k, name in enumerate(map_names)})
        self.xyz = xyz
        for i, (x, c, lab, f) in enumerate(zip(xyz, rgb, labels, fingers)):
            base = f"val/scene{i}"
            self._place(f"{base}/rgb", "rgb", 2 * i)
            self.rec.log(f"{base}/rgb", rr.Points3D(x, colors=c, radii=self.radius), static=True)
            self._place(f"{base}/contacts", "rgb", 2 * i)
            self.rec.log(f"{base}/contacts", rr.Points3D(f, colors=[(255, 0, 0), (0, 120, 255)],
                                                         radii=2.5 * self.radius,
                                                         labels=["finger 1", "finger 2"]), static=True)
            for k in range(2):
                path = f"{base}/label/finger{k + 1}"
                self._place(path, "label", 2 * i + k)
                self.rec.log(path, rr.Points3D(x, colors=colormap(lab[:, k]), radii=self.radius), static=True)

    def _place(self, path: str, column: str, row: int) -> None:
        self.rec.log(path, self.rr.Transform3D(translation=[self._columns[column] * self._cell,
                                                            -row * self._cell, 0.0]), static=True)

    def maps(self, step: int, scene: int, name: str, probs: np.ndarray) -> None:
        """Probability map ``probs [N, 2]`` of column ``name`` for validation scene ``scene``."""
        rr = self.rr
        self.rec.set_time("step", sequence=int(step))
        for k in range(2):
            path = f"val/scene{scene}/{name}/finger{k + 1}"
            if path not in self._known:
                self._place(path, name, 2 * scene + k)
                self.rec.log(path, rr.Points3D.from_fields(positions=self.xyz[scene], radii=self.radius),
                             static=True)
                self._known.add(path)
            self.rec.log(path, rr.Points3D.from_fields(colors=colormap(probs[:, k])))

    def rollout_scalars(self, step: int, entry: dict) -> None:
        """Success rate and episodes per cause of one rollout (``entry`` as in ``metrics.json``)."""
        self._rollout_causes = getattr(self, "_rollout_causes", set()) | set(entry["causes"])
        values = {"rollout/success_rate": entry["success_rate"]}
        values.update({f"rollout/causes/{c}": entry["causes"].get(c, 0) for c in sorted(self._rollout_causes)})
        self.scalars(step, values)

    def rollout_scene(self, step: int, r: int, xyz: np.ndarray, rgb: np.ndarray, probs: np.ndarray | None,
                      contacts: np.ndarray, run: dict) -> None:
        """Held-out scene ``r`` at rollout ``step``: ``contacts [A, 2, 3]`` (world), map ``probs [N, 2]``."""
        rr, base = self.rr, f"rollouts/scene{r}"
        known = getattr(self, "_rollout_scenes", {})
        self._rollout_scenes = known
        if r not in known:  # the scene (a fixed seed) is the same at every step: its points once
            cell = 1.15 * max(float(np.ptp(xyz[:, :2], axis=0).max()), 1e-3)
            known[r] = cell
            self.rec.log("rollouts", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            self.rec.log(base, rr.Transform3D(translation=[0.0, -r * cell, 0.0]), static=True)
            self.rec.log(f"{base}/scan", rr.Points3D(xyz, colors=rgb, radii=self.radius / 2), static=True)
            for k in range(2):
                path = f"{base}/probability/finger{k + 1}"
                self.rec.log(path, rr.Transform3D(translation=[(k + 1) * cell, 0.0, 0.0]), static=True)
                self.rec.log(path, rr.Points3D.from_fields(positions=xyz, radii=self.radius / 2), static=True)
        self.rec.set_time("step", sequence=int(step))
        if probs is not None:
            for k in range(2):
                self.rec.log(f"{base}/probability/finger{k + 1}", rr.Points3D.from_fields(colors=colormap(probs[:, k])))
        pts = np.asarray(contacts, np.float64).reshape(-1, 2, 3)
        self.rec.log(f"{base}/contacts", rr.Points3D(pts.reshape(-1, 3), colors=[(255, 0, 0), (0, 120, 255)] * len(pts),
                                                     radii=2.5 * self.radius,
                                                     labels=[f"arm{a}" for a in range(len(pts)) for _ in (0, 1)]))
        self.rec.log(f"{base}/contacts/pairs", rr.LineStrips3D(pts, colors=(250, 200, 40)))
        text = "success" if run["success"] else run["cause"]
        self.rec.log(f"{base}/outcome", rr.TextLog(f"step {step}: {text} (seed {run['seed']}, attempts "
                                                   f"{run['attempts']})", level="INFO" if run["success"] else "WARN"))

    def close(self) -> None:
        self.rec.flush(blocking=True)
        self.rec.disconnect()
