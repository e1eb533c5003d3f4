"""What ``vmao-data view`` is asked for, and what it reports."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from vmao_data.errors import VmaoError

DEFAULT_ASSETS = Path("out/assets")


class ViewError(VmaoError):
    """An episode or dataset that cannot be found, read or viewed."""


@dataclasses.dataclass(frozen=True)
class ViewConfig:
    """One source: ``dataset`` + ``episode`` (one episode), ``dataset`` alone (the overview),
    ``dataset`` + ``cause`` (its first ``first`` episodes of that cause), or ``evaluation`` + ``run``."""

    dataset: str | None = None  # PATH[@TAG]
    episode: int | None = None
    evaluation: Path | None = None  # an evaluation folder (DIR/episodes/CELL/run_XXXX.json), or a cell folder
    run: int | None = None
    cell: str | None = None  # ROBOT__METHOD__ORDER__ASSET__MODE, when several cells hold the run
    cause: str | None = None  # with dataset: record the first `first` episodes of this cause
    first: int = 4
    checkpoint: Path | None = None  # a .pt file or run folder: log its probability map on the scan
    save: Path | None = None  # an .rrd file; None: spawn the viewer
    assets_dir: Path | None = None  # default: the run file's assets_dir, else out/assets
    hz: float = 10.0  # scene samples (body poses, plots) per second of simulated time
    video_fps: float = 2.0  # video frames per second of simulated time (0: no video)
    video_views: tuple[str, ...] = ("front", "top")  # see vmao_data.view.video.VIEWS
    video_size: tuple[int, int] = (320, 240)  # width, height
    mesh_voxel: float = 0.005  # m: large visual meshes simplified by vertex clustering (0: exact MuJoCo meshes)
    replay: bool = True  # run the episode again (trajectory and replayed cause)
    cameras: bool = True  # render the scan cameras at the initial state
    samples: int = 8  # contact tuples sampled from the checkpoint's model
    device: str = "cpu"  # for the checkpoint's model


@dataclasses.dataclass
class ViewResult:
    rrd: str | None  # the written file, None when a viewer was spawned
    source: str  # "dataset" | "evaluation"
    episode: dict  # where it came from: location/ref or file, id, seed, asset, robot, arms, order
    stored: dict  # success, cause, detail (evaluation only)
    replayed: dict | None  # success, cause, detail, sim_seconds, samples, frames, events, failure, pose deviation
    cause_matches: bool | None  # None without a replay
    contacts: list[dict]  # the replayed tuples, arm order: {part, finger1, finger2}, part frame (run-file format)
    contacts_snapped: int  # contact points snapped back onto seed demo / canonical cloud points (dataset)
    scan_reproduced: bool | None  # every stored scan is re-taken bit for bit (None: none stored)
    probability: dict | None  # which maps were logged
    entities: list[str]
    notes: list[str]
    seconds: dict = dataclasses.field(default_factory=dict)  # wall time: replay, logging (recorder + write)
    contacts_world: list | None = None  # the same tuples at the initial state, world frame: [A][2][3]
    scans: list[dict] | None = None  # per logged scan g: group, sim_time (None: unknown), points, stored, reproduced

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["stored_cause"] = self.stored["cause"]
        d["replayed_cause"] = self.replayed["cause"] if self.replayed else None
        return d


@dataclasses.dataclass
class OverviewResult:
    rrd: str | None
    dataset: dict  # location, ref, snapshot_id, asset, robot, arms
    episodes: int  # executed tuples (one point per finger and arm each in the recording)
    causes: dict[str, int]  # cause -> episodes, in the dataset's vocabulary order
    perturbation: list[dict]  # per distance bin: lo_mm, hi_mm, episodes, successes, rate
    entities: list[str]
    notes: list[str]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass
class CauseResult:
    rrd: str | None
    cause: str
    episodes: list[int]  # the ids recorded, one Rerun recording each
    results: list[ViewResult]
    notes: list[str]

    def to_dict(self) -> dict:
        return {"rrd": self.rrd, "cause": self.cause, "episodes": self.episodes, "notes": self.notes,
                "results": [r.to_dict() for r in self.results]}
