"""Load an exported planner artifact (TorchScript + metadata) on the vehicle side.

Uses torch.jit.load only and imports no training code: the artifact carries the networks, the
normalisation and the sampler. The metadata is checked against this runtime's feature spec; an
artifact built for another feature version is refused with a message that says what to do.

    art = load_planner("model/artifacts/lap.pt")
    out = art.plan(build_features(snapshot))   # {"trajectories": [K, 1+M, 80, 4], "agent_mask": [1+M]}

Trailing padding: `plan` slices each slot group's trailing padded slots off before inference
(lap_vehicle/features/padding.py), which saves their compute (LAP o1s2 -17 %, the baseline -11 %
per plan on the smoke scenes, `lap-bench latency --compare-padding`; docs/performance.md). It does so only for an artifact that passed a
check at load: one synthetic scene planned at full and at cut shapes, same noise, outputs within
PADDING_CHECK_TOL_M. An artifact whose network depends on the slot count (or one traced at fixed
shapes) fails the check and is run at the full shapes; `padding_check` says which and why.
"""
from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from lap_vehicle.features import FEATURE_SHAPES, FEATURE_SPEC_VERSION, NUM_PREDICTED, cut_trailing_padding

METADATA_FILE = "metadata.json"
SUPPORTED_FORMATS = (1,)
# [m] the most the cut may move any output of the check scene. Float32 rounding of the shorter
# sums moves positions tens of metres out by up to about 1e-4 m (1.3e-4 m on 145 validation scenes,
# the baseline's 10 steps); a network that reads the slot count moves them by metres.
PADDING_CHECK_TOL_M = 1e-3


class ArtifactError(RuntimeError):
    """The artifact cannot be used by this runtime (missing metadata, wrong version, wrong shapes)."""


@dataclass
class PlannerArtifact:
    module: torch.jit.ScriptModule
    metadata: dict
    path: Path
    # {"cut": bool, "why": str, "max_abs_diff_m": float | None}: whether plan() cuts trailing padding
    padding_check: dict = field(default_factory=lambda: {"cut": False, "why": "not checked", "max_abs_diff_m": None})

    @property
    def num_proposals(self) -> int:
        return int(self.metadata["num_proposals"])

    @property
    def cuts_padding(self) -> bool:
        return bool(self.padding_check["cut"])

    @property
    def predicted_neighbors(self) -> int:
        """M: the neighbour slots the planner predicts (its outputs hold 1 + M agents)."""
        shape = self.metadata.get("outputs", {}).get("agent_mask", {}).get("shape")
        return int(shape[1]) - 1 if shape else NUM_PREDICTED

    def model_inputs(self, features: Mapping[str, np.ndarray]) -> Mapping[str, np.ndarray]:
        """The features as `plan` feeds them to the module: trailing padding cut where it may be."""
        return cut_trailing_padding(features, self.predicted_neighbors) if self.cuts_padding else features

    def plan(self, features: Mapping[str, np.ndarray], noise: torch.Tensor | None = None) -> dict[str, np.ndarray]:
        """One scene (build_features output, no batch dim) -> numpy outputs without the batch dim."""
        return self._run(self.model_inputs(features), noise)

    def _run(self, features: Mapping[str, np.ndarray], noise: torch.Tensor | None) -> dict[str, np.ndarray]:
        inputs = {k: torch.from_numpy(np.ascontiguousarray(features[k]))[None] for k in FEATURE_SHAPES}
        with torch.inference_mode():
            out = self.module(inputs, noise)
        return {k: v[0].numpy() for k, v in out.items()}


def _check(meta: dict, path: Path, expected_version: str) -> None:
    fmt = meta.get("artifact_format")
    if fmt not in SUPPORTED_FORMATS:
        raise ArtifactError(f"{path}: artifact format {fmt!r} is not supported (this runtime reads {SUPPORTED_FORMATS})")
    got = meta.get("feature_spec_version")
    if got != expected_version:
        raise ArtifactError(
            f"{path}: artifact was built for feature spec {got!r}, but this runtime builds features "
            f"{expected_version!r}. Its inputs would be misread. Re-export the artifact with the current "
            f"lap_vehicle.features (lap-model export), or run the lap_vehicle version it was built with."
        )
    inputs = meta.get("inputs", {})
    for name, (shape, dtype) in FEATURE_SHAPES.items():
        spec = inputs.get(name)
        if spec is None or list(spec["shape"][1:]) != list(shape) or spec["dtype"] != dtype:
            raise ArtifactError(f"{path}: input {name!r} is {spec} in the artifact, the runtime provides {list(shape)} {dtype}")


def read_metadata(path: str | Path) -> dict:
    """The metadata of an artifact, without checking it."""
    files = {METADATA_FILE: ""}
    _load(Path(path), files, "cpu")
    return json.loads(files[METADATA_FILE]) if files[METADATA_FILE] else {}


def _load(path: Path, files: dict, device: str):
    with warnings.catch_warnings():
        # TorchScript is deprecated upstream in favour of torch.export; we ship TorchScript on
        # purpose. Hide exactly that notice.
        warnings.filterwarnings("ignore", message=r"`torch\.jit\.\w+` is deprecated", category=FutureWarning)
        load = getattr(torch.jit, "load", None)
        if load is None:  # torch 2.16 dropped TorchScript from torch.jit
            raise ArtifactError(f"{path}: torch {torch.__version__} cannot load TorchScript artifacts "
                                "(torch.jit.load was removed in torch 2.16); install torch<2.16, "
                                "as pyproject.toml pins it (bash scripts/bootstrap.sh)")
        return load(str(path), map_location=device, _extra_files=files)


def padding_check_scene(seed: int = 0) -> dict[str, np.ndarray]:
    """A synthetic scene with trailing padding in every slot group: 3 neighbours (one with a short
    history), 2 static objects, 6 lanes, 2 route lanes; values of the features' own scale."""
    rng = np.random.default_rng(seed)
    f = {k: np.zeros(shape, dtype=dtype) for k, (shape, dtype) in FEATURE_SHAPES.items()}
    f["ego_current_state"][:] = [0, 0, 1, 0, 8.0, 0, 0.3, 0, 0, 0]  # at the origin, 8 m/s, 0.3 m/s^2
    f["neighbor_agents_past"][:3] = rng.normal(0.0, 1.0, f["neighbor_agents_past"][:3].shape) * 5.0
    f["neighbor_agents_mask"][:3] = True
    f["neighbor_agents_mask"][2, :10] = False  # a younger track
    f["static_objects"][:2] = rng.normal(0.0, 1.0, f["static_objects"][:2].shape) * 3.0
    f["static_objects_mask"][:2] = True
    f["lanes"][:6] = rng.normal(0.0, 1.0, f["lanes"][:6].shape) * 5.0
    f["lanes_mask"][:6] = True
    f["lanes_speed_limit"][:6] = 13.9  # [m/s]
    f["lanes_has_speed_limit"][:4] = True
    f["route_lanes"][:2] = f["lanes"][:2]
    f["route_lanes_mask"][:2] = True
    return f


def check_padding_cut(artifact: PlannerArtifact) -> dict:
    """Plan padding_check_scene() at full and at cut shapes with the same noise: may plan() cut?"""
    scene = padding_check_scene()
    spec = artifact.metadata.get("noise", {}).get("shape")
    if not spec:
        return {"cut": False, "why": "the metadata gives no noise shape, so the check cannot fix the noise",
                "max_abs_diff_m": None}
    noise = torch.randn([1, *spec[1:]], generator=torch.Generator().manual_seed(0))
    try:
        full = artifact._run(scene, noise)
        cut = artifact._run(cut_trailing_padding(scene, artifact.predicted_neighbors), noise)
        diff = max(float(np.abs(full[k].astype(np.float64) - cut[k]).max()) for k in full if full[k].dtype != bool)
    except (RuntimeError, torch.jit.Error, KeyError, ValueError) as exc:  # e.g. a module traced at fixed shapes
        # a TorchScript error's message ends with the module's own ("RuntimeError: ...")
        last = ([line.strip() for line in str(exc).splitlines() if line.strip()] or [type(exc).__name__])[-1]
        return {"cut": False, "why": f"the module does not run at cut shapes: {last[:200]}",
                "max_abs_diff_m": None}
    if not diff <= PADDING_CHECK_TOL_M:
        return {"cut": False, "why": f"cutting the padding moves its outputs by {diff:.3g} > {PADDING_CHECK_TOL_M} "
                                     "(the network depends on the slot count)", "max_abs_diff_m": diff}
    return {"cut": True, "why": f"outputs at cut shapes within {diff:.2g} of full shapes", "max_abs_diff_m": diff}


def load_planner(path: str | Path, device: str = "cpu", expected_feature_version: str = FEATURE_SPEC_VERSION,
                 cut_padding: bool = True) -> PlannerArtifact:
    """Load and check an artifact; raises ArtifactError when it does not fit this runtime.

    cut_padding: run check_padding_cut and let plan() cut trailing padding when it passes;
    False runs every plan at the feature spec's full shapes.
    """
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: no such planner artifact")
    files: dict[str, Any] = {METADATA_FILE: ""}
    module = _load(path, files, device)
    raw = files[METADATA_FILE]
    if not raw:
        raise ArtifactError(f"{path}: no {METADATA_FILE} inside; not a lap-model export")
    meta = json.loads(raw)
    _check(meta, path, expected_feature_version)
    module.eval()
    artifact = PlannerArtifact(module, meta, path)
    if cut_padding:
        artifact.padding_check = check_padding_cut(artifact)
    else:
        artifact.padding_check = {"cut": False, "why": "turned off", "max_abs_diff_m": None}
    return artifact
