"""Training data: shards of build_features + build_targets samples, split by scenario seed.

A shard is an `.npz` file holding every key of FEATURE_SHAPES and TARGET_SHAPES stacked along a
leading sample axis, plus `scenario_seed` [N] int64 or `scenario_id` [N] str (what `lap-sim
gen-data` writes) naming the scenario each sample came from. Extra keys are ignored. The split is
by a hash of the scenario, so no scenario has samples in both train and validation; with a
separate validation directory (`--val-data`, e.g. gen-data's own val split) that one is used whole.

Loading is sharded: rank r of W reads shards r, r+W, ... (DDP), one or two shards in memory at a
time, rows shuffled within a small pool of shards. Nothing is held for the whole data set.
"""
from __future__ import annotations

import zlib
from pathlib import Path
from typing import Dict, Iterator, List

import numpy as np
import torch

from lap_vehicle.features.builder import FEATURE_SHAPES, TARGET_SHAPES

KEYS = tuple(FEATURE_SHAPES) + tuple(TARGET_SHAPES)
VAL_PERCENT = 10


def is_validation_seed(seed: np.ndarray, percent: int = VAL_PERCENT) -> np.ndarray:
    """Deterministic seed hash (splitmix64 finaliser) -> True for ~percent % of seeds."""
    z = (np.asarray(seed, dtype=np.uint64) + np.uint64(0x9E3779B97F4A7C15))
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z % np.uint64(100)) < np.uint64(percent)


def shard_files(root: str | Path) -> List[Path]:
    root = Path(root)
    files = sorted(p for p in root.rglob("*.npz") if p.is_file())
    if not files:
        raise FileNotFoundError(f"no .npz shards under {root}")
    return files


def load_shard(path: Path, split: str) -> Dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        missing = [k for k in KEYS if k not in z.files]
        if missing:
            raise KeyError(f"{path}: shard lacks {missing}")
        n = z["target"].shape[0]
        if split == "all":
            keep = np.ones(n, dtype=bool)
        else:
            if "scenario_seed" in z.files:
                seeds = z["scenario_seed"].reshape(-1)
            elif "scenario_id" in z.files:  # lap-sim gen-data: "<type>-<seed>" per sample
                seeds = np.array([zlib.crc32(str(s).encode()) for s in z["scenario_id"]], dtype=np.int64)
            else:  # no per-sample id: split whole shards by a hash of the file name
                seeds = np.full(n, zlib.crc32(path.name.encode()), dtype=np.int64)
            val = is_validation_seed(seeds)
            keep = val if split == "val" else ~val
        return {k: z[k][keep] for k in KEYS}


def to_torch(batch: Dict[str, np.ndarray]) -> Dict[str, torch.Tensor]:
    out = {}
    for k, v in batch.items():
        t = torch.from_numpy(np.ascontiguousarray(v))
        out[k] = t.float() if t.is_floating_point() else t
    return out


class ShardLoader:
    """Endless shuffled batches from this rank's shards (train) or a fixed list of batches (val)."""

    def __init__(self, root: str | Path, batch_size: int, split: str = "train", rank: int = 0,
                 world_size: int = 1, seed: int = 0, pool: int = 2, refresh: bool = False):
        self.root, self.rank, self.world_size, self.refresh = Path(root), rank, world_size, refresh
        self._scan()
        self.batch_size = batch_size
        self.split = split
        self.seed = seed + 1000 * rank
        self.pool = pool

    def _scan(self) -> None:
        self.files = shard_files(self.root)
        self.mine = self.files[self.rank :: self.world_size] or self.files  # fewer shards than ranks: share

    def __iter__(self) -> Iterator[Dict[str, torch.Tensor]]:
        rng = np.random.default_rng(self.seed)
        epoch = 0
        while True:
            if self.refresh and epoch > 0:  # pick up shards a running generator has added since
                self._scan()
            order = rng.permutation(len(self.mine))
            produced = False
            for i in range(0, len(order), self.pool):
                parts = [load_shard(self.mine[j], self.split) for j in order[i : i + self.pool]]
                data = {k: np.concatenate([p[k] for p in parts]) for k in KEYS}
                n = data["target"].shape[0]
                perm = rng.permutation(n)
                for s in range(0, n - self.batch_size + 1, self.batch_size):
                    idx = perm[s : s + self.batch_size]
                    produced = True
                    yield to_torch({k: v[idx] for k, v in data.items()})
            if not produced:
                raise RuntimeError(f"no {self.split} samples for batch size {self.batch_size} in {len(self.mine)} shards")
            epoch += 1

    def fixed_batches(self, n_batches: int) -> List[Dict[str, torch.Tensor]]:
        """n deterministic batches spread over all shards (validation: every scenario counts)."""
        want = n_batches * self.batch_size
        per_file = max(1, -(-want // len(self.files)))
        buf: Dict[str, list] = {k: [] for k in KEYS}
        for f in self.files:
            part = load_shard(f, self.split)
            n = part["target"].shape[0]
            if n == 0:
                continue
            idx = np.linspace(0, n - 1, min(n, per_file)).round().astype(int)
            for k in KEYS:
                buf[k].append(part[k][idx])
        if not buf["target"]:
            return []
        data = {k: np.concatenate(v)[:want] for k, v in buf.items()}
        n = data["target"].shape[0]
        return [to_torch({k: v[s : s + self.batch_size] for k, v in data.items()})
                for s in range(0, n - self.batch_size + 1, self.batch_size)] or [to_torch(data)]

    def count(self) -> int:
        return sum(load_shard(f, self.split)["target"].shape[0] for f in self.files)


def write_shard(path: str | Path, samples: List[Dict[str, np.ndarray]], seeds: List[int]) -> Path:
    """Stack samples (build_features + build_targets dicts) into one shard (used by tests/tools)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.stack([s[k] for s in samples]) for k in KEYS}
    arrays["scenario_seed"] = np.asarray(seeds, dtype=np.int64)
    np.savez(path, **arrays)
    return path
