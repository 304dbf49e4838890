"""`lap-bench train`: training samples per second for each stage (vae, teacher, lap).

Each stage runs the training step of model/train.py (the stage's loss, backward, grad clip 5,
AdamW, EMA update; for `lap` also the frozen VAE encoder and teacher that make its targets, as in
training) on freshly initialised networks of the chosen config, `--warmup` steps first, then
`--steps` timed steps, torch threads fixed. samples/s = batch size / median step time (the mean
is reported too). Batches: rows of real shards with `--data DIR`, otherwise synthetic scenes of
model/synthetic.py built on the fly (features and targets of the same shapes: the throughput
does not depend on the values). No checkpoint is read or written.
"""
from __future__ import annotations

import itertools
import time

import numpy as np
import torch

from . import percentiles_ms

STAGES = ("vae", "teacher", "lap")


def batches(cfg_batch: int, data: str | None, count: int, seed: int = 0) -> tuple[list[dict], str]:
    """`count` training batches (dicts of tensors as ShardLoader yields them)."""
    if data:
        from model.data import ShardLoader

        it = iter(ShardLoader(data, cfg_batch, "train", seed=seed))
        return [next(it) for _ in range(count)], f"shards under {data}"
    from model.data import KEYS, to_torch
    from model.synthetic import random_sample

    rng = np.random.default_rng(seed)
    distinct = min(count, 2)  # a couple of different batches, used in turn
    rows = [random_sample(rng) for _ in range(cfg_batch * distinct)]
    out = [to_torch({k: np.stack([r[k] for r in rows[i * cfg_batch:(i + 1) * cfg_batch]]) for k in KEYS})
           for i in range(distinct)]
    return out, "synthetic scenes (model/synthetic.py)"


def stage_step_times(stage: str, cfg, data_batches: list[dict], warmup: int, steps: int, amp: str = "") -> list[float]:
    """Seconds per training step of one stage, after `warmup` untimed steps."""
    import copy

    from model import train as T

    model = T.build_model(stage, cfg)
    ema = copy.deepcopy(model).eval()
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    fn = {"vae": T._vae_loss, "teacher": T._teacher_loss, "lap": T._lap_loss}[stage]
    aux = None
    if stage == "lap":  # frozen networks that make the targets (random weights: the cost is the same)
        aux = T.LatentTargets(T.TrajectoryVAE(cfg.vae), T.WaypointPlanner(cfg.teacher).eval(), 1.0, "cpu")

    def make(b):
        if stage == "vae":
            return T.vae_batch(b, "cpu")
        if stage == "teacher":
            return T.features(b, "cpu"), b["target"], b["target_valid"]
        return aux(b)

    times = []
    source = itertools.cycle(data_batches)
    model.train()
    for step in range(warmup + steps):
        t0 = time.perf_counter()
        batch = make(next(source))  # as lap-model --amp: the frozen targets in fp32, outside autocast
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp == "bf16"):
            loss, _ = fn(model, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
        opt.step()
        T.ema_update(ema, model, step, cfg.train.ema)
        if step >= warmup:
            times.append(time.perf_counter() - t0)
    return times


def run(args) -> dict:
    from model.configs import get_config

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    cfg = get_config(args.config)
    if args.batch_size:
        cfg.train.batch_size = args.batch_size
    bs = cfg.train.batch_size
    data_batches, source = batches(bs, args.data, min(args.warmup + args.steps, 8), args.seed)
    res = {"config": args.config, "batch_size": bs, "threads": args.threads, "warmup_steps": args.warmup,
           "steps": args.steps, "data": source, "stages": {}}
    res["amp"] = args.amp
    for stage in args.stages:
        for amp in ("", "bf16") if args.amp == "both" else (args.amp,):
            times = stage_step_times(stage, cfg, data_batches, args.warmup, args.steps, amp)
            ms = percentiles_ms(times)
            key = stage + ("_bf16" if amp else "")
            res["stages"][key] = {"samples_per_s": bs / (ms["p50"] / 1e3), "samples_per_s_mean": bs / (ms["mean"] / 1e3),
                                  "step_ms": ms, "amp": amp or "fp32"}
            res[f"{key}_samples_per_s"] = res["stages"][key]["samples_per_s"]
    return res


def table(res: dict) -> str:
    lines = [f"lap-bench train: config {res['config']}, amp {res.get('amp') or 'fp32'}, batch {res['batch_size']}, {res['threads']} thread(s), "
             f"{res['steps']} steps after {res['warmup_steps']} warm-up, data: {res['data']}",
             f"{'stage':12s} {'samples/s':>10s} {'(mean)':>8s} {'step p50 ms':>12s} {'p90 ms':>8s} {'max ms':>8s}"]
    for stage, r in res["stages"].items():
        ms = r["step_ms"]
        lines.append(f"{stage:12s} {r['samples_per_s']:10.1f} {r['samples_per_s_mean']:8.1f} {ms['p50']:12.1f} "
                     f"{ms['p90']:8.1f} {ms['max']:8.1f}")
    return "\n".join(lines)


def add_args(p) -> None:
    p.add_argument("--config", default="small", help="paper | small | tiny (default small)")
    p.add_argument("--stages", nargs="+", default=list(STAGES), choices=STAGES)
    p.add_argument("--steps", type=int, default=20, help="timed steps per stage (default 20)")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps first (default 3)")
    p.add_argument("--batch-size", type=int, default=None, help="default: the config's")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as lap-model train)")
    p.add_argument("--data", default=None, metavar="DIR", help="real shards; default: synthetic scenes built on the fly")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--amp", choices=("", "bf16", "both"), default="",
                   help="bf16: autocast as lap-model --amp bf16; both: fp32 and bf16 side by side (default fp32)")
