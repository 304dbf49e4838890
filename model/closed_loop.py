"""Shipped planner artifacts as closed-loop planners for the world simulator (`lap-sim eval`).

One cycle is what the vehicle runtime does between the tracker and the smoother, on the
simulator's ground-truth scene: Observation -> SceneSnapshot -> features -> TorchScript artifact
(K proposals) -> PDM-style proposal selection -> the selected ego plan in the map frame, tracked by the simulator's controller like
every other planner's (the expert's too), as in the paper's protocol. The runtime's ruckig
smoother is not applied here: it is the vehicle's, and the rig (`lap-rig`) scores it.
Only the runtime's loader is used (`torch.jit.load` through `load_planner`), so a score here is
a score of the file that ships, not of the training code.

    lap-sim eval --planner lap --set smoke          # model/artifacts/lap.pt
    lap-sim eval --planner dp --set smoke           # model/artifacts/dp.pt
    LAP_ARTIFACT_DIR=checkpoints/ablation lap-sim eval --planner lap-o1s1 --set test

Names: `lap` is `lap.pt` whatever its sampler; `lap-o1s1`, `lap-o1s2`, ... name a sampler and
use `lap-<sampler>.pt` from the artifact directory, or `lap.pt` when its metadata says it was
exported with that sampler; `dp` is `dp.pt`. Any of them with `-refine` (`lap-refine`,
`dp-refine`) plans with the same file and refines its proposals as the runtime does by default
(`lap_vehicle/runtime/refine.py`, the paper's "w/ refine." rows); without it, the best proposal
is only picked (`selection.py`), which is the learned planner alone.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import torch

from firmware_sim.world import planners
from firmware_sim.world.sim import Observation, Plan, build_snapshot
from lap_vehicle.features import LaneCache, build_features
from lap_vehicle.planner_artifact import ArtifactError, load_planner, read_metadata
from lap_vehicle.runtime.refine import RoutePath, lane_signals, refine
from lap_vehicle.runtime.selection import DrivableIndex, select_proposal

ARTIFACT_DIR = Path(__file__).resolve().parent / "artifacts"
PLAN_DT = 0.1  # [s] waypoint spacing of every artifact
REFINE_SUFFIX = "-refine"  # lap-refine, dp-refine, lap-o1s1-refine: the artifact's plans, refined
# lap-refine-lite: the best proposal picked, then refined alone (with the route's lane): what the
# runtime does in a cycle too late for the whole refinement (LoopConfig.refine_lite)
LITE_SUFFIX = "-refine-lite"


def artifact_dir() -> Path:
    return Path(os.environ.get("LAP_ARTIFACT_DIR", ARTIFACT_DIR))


def sampler_tag(meta: dict) -> str:
    """'o1s2' style tag of an artifact's sampler, from its metadata."""
    s = meta.get("sampler", {})
    return f"o{s.get('order')}s{s.get('steps')}"


def resolve(name: str, directory: Path | None = None) -> Path:
    """Artifact file for a planner name (see the module docstring)."""
    directory = directory or artifact_dir()
    if name in ("lap", "dp"):
        return directory / f"{name}.pt"
    m = re.fullmatch(r"lap-(o\ds\d+)", name)
    if not m:
        raise ArtifactError(f"planner {name!r}: expected lap, dp or lap-o<order>s<steps>")
    own = directory / f"{name}.pt"
    if own.is_file():
        return own
    default = directory / "lap.pt"
    if default.is_file() and sampler_tag(read_metadata(default)) == m.group(1):
        return default
    raise ArtifactError(f"planner {name!r}: neither {own} nor a {m.group(1)} lap.pt in {directory}; "
                        f"export one with `lap-model export --only lap --lap-order {m.group(1)[1]} "
                        f"--lap-steps {m.group(1)[3:]} --lap-name {name} --artifacts {directory}`")


def ego_to_map(xy_heading: np.ndarray, ego_x: float, ego_y: float, ego_heading: float) -> np.ndarray:
    """[T, 3] ego-frame (x, y, heading) -> map frame."""
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    x, y, h = xy_heading[:, 0], xy_heading[:, 1], xy_heading[:, 2]
    return np.stack([ego_x + c * x - s * y, ego_y + s * x + c * y, h + ego_heading], axis=1)


class ArtifactPlanner:
    """A fresh one per run (`planners.make`): it keeps the scenario's drivable index."""

    def __init__(self, path: str | Path, seed: int = 0, threads: int | None = 1, refined: bool = False,
                 lite: bool = False):
        self.refined = refined  # the paper's "w/ refine." row: lap_vehicle/runtime/refine.py
        self.lite = lite  # with `refined`: only the picked proposal (LITE_SUFFIX)
        self._last_refined = None
        if threads:
            torch.set_num_threads(threads)  # the runtime's default; evaluation jobs run side by side
        self.artifact = load_planner(path)
        self.generator = torch.Generator().manual_seed(seed)
        self._drivable: tuple[int, DrivableIndex] | None = None
        self._route: RoutePath | None = None  # the scenario's route lanes, for the refinement
        self._lanes = LaneCache()  # the scenario's lanes, cut once per run

    def _noise(self) -> torch.Tensor | None:
        shape = self.artifact.metadata.get("noise", {}).get("shape")
        if not shape:
            return None
        # Seeded per run, so a score is reproducible; one draw per cycle, as on the vehicle.
        return torch.randn([1, *shape[1:]], generator=self.generator)

    def drivable(self, obs: Observation) -> DrivableIndex:
        key = id(obs.scenario)
        if self._drivable is None or self._drivable[0] != key:
            from lap_vehicle.features.snapshot import LanePolyline

            lanes = [LanePolyline(id=ln.id, centerline=ln.centerline, left_boundary=ln.left_boundary,
                                  right_boundary=ln.right_boundary, speed_limit=ln.speed_limit)
                     for ln in obs.scenario.map.lanes]
            self._drivable = (key, DrivableIndex(lanes, [a.polygon for a in obs.scenario.map.areas]))
            self._route = RoutePath(lanes, list(obs.scenario.route))
        return self._drivable[1]

    def __call__(self, obs: Observation) -> Plan:
        snapshot = build_snapshot(obs)
        out = self.artifact.plan(build_features(snapshot, self._lanes), self._noise())
        ego_plans = out["trajectories"][:, 0]  # [K, 80, 4] (x, y, cos, sin), ego frame
        poses = [np.concatenate([p[:, :2], np.arctan2(p[:, 3], p[:, 2])[:, None]], axis=1) for p in ego_plans]
        in_map = [ego_to_map(p, obs.ego_x, obs.ego_y, obs.ego_hd) for p in poses]
        if self.refined:
            drivable = self.drivable(obs)
            candidates = ego_plans
            if self.lite:
                picked = select_proposal(ego_plans, snapshot.agents, drivable, (obs.ego_x, obs.ego_y), obs.ego_hd,
                                         static_objects=snapshot.static_objects).index
                candidates = ego_plans[picked:picked + 1]
            choice = refine(candidates, snapshot.agents, drivable, (obs.ego_x, obs.ego_y), obs.ego_hd,
                            obs.ego_v, obs.ego_a, previous=self._last_refined,
                            static_objects=snapshot.static_objects, route=self._route,
                            signals=lane_signals(snapshot.lanes))
            self._last_refined = choice
            chosen = ego_to_map(choice.trajectory, obs.ego_x, obs.ego_y, obs.ego_hd)
            return Plan(trajectory=chosen, proposals=in_map, info={"refine": choice.describe()})
        choice = select_proposal(ego_plans, snapshot.agents, self.drivable(obs), (obs.ego_x, obs.ego_y), obs.ego_hd,
                                  static_objects=snapshot.static_objects)
        return Plan(trajectory=in_map[choice.index], proposals=in_map,
                    info={"choice": choice.index, "scores": choice.scores.tolist()})


def artifact_name(name: str) -> str:
    """The artifact planner a name plans with: `lap-refine` and `lap-refine-lite` plan with `lap`."""
    for suffix in (LITE_SUFFIX, REFINE_SUFFIX):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


def factory(name: str):
    """Zero-argument factory for `firmware_sim.world.planners.register`; `<name>-refine` refines,
    `<name>-refine-lite` refines the picked proposal alone."""
    lite = name.endswith(LITE_SUFFIX)
    refined = lite or name.endswith(REFINE_SUFFIX)
    artifact = artifact_name(name)

    def make() -> ArtifactPlanner:
        # lap-sim eval --noise-seed
        return ArtifactPlanner(resolve(artifact), seed=planners.noise_seed(), refined=refined, lite=lite)

    make.__doc__ = f"closed-loop planner from the {name} artifact"
    return make
