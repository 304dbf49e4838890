"""Load an exported planner artifact (TorchScript + metadata) on the vehicle side.

Uses torch.jit.load only and imports no training code: the artifact carries the networks, the
normalisation and the sampler. The metadata is checked against this runtime's feature spec; an
artifact built for another feature version is refused with a message that says what to do.

    art = load_planner("model/artifacts/lap.pt")
    out = art.plan(build_features(snapshot))   # {"trajectories": [K, 1+M, 80, 4], "agent_mask": [1+M]}
"""
from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from lap_vehicle.features import FEATURE_SHAPES, FEATURE_SPEC_VERSION

METADATA_FILE = "metadata.json"
SUPPORTED_FORMATS = (1,)


class ArtifactError(RuntimeError):
    """The artifact cannot be used by this runtime (missing metadata, wrong version, wrong shapes)."""


@dataclass
class PlannerArtifact:
    module: torch.jit.ScriptModule
    metadata: dict
    path: Path

    @property
    def num_proposals(self) -> int:
        return int(self.metadata["num_proposals"])

    def plan(self, features: Mapping[str, np.ndarray], noise: torch.Tensor | None = None) -> dict[str, np.ndarray]:
        """One scene (build_features output, no batch dim) -> numpy outputs without the batch dim."""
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


def load_planner(path: str | Path, device: str = "cpu", expected_feature_version: str = FEATURE_SPEC_VERSION) -> PlannerArtifact:
    """Load and check an artifact; raises ArtifactError when it does not fit this runtime."""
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
    return PlannerArtifact(module, meta, path)
