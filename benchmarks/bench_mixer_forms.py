"""The scene encoder's MLP-Mixer block in three equivalent forms, and its elementwise parts, timed.

    python benchmarks/bench_mixer_forms.py [--iters 300] [--json FILE]

A LAP plan spends most of its time in the scene encoder's polyline mixers (lanes [1, 70, 20, 64],
neighbours [1, 32, 21, 64], route [1, 25, 20, 64] with the shipped `small` config). Their token
mixing transposes the activations twice per block (`model.layers.MixerBlock`). Forms, all scripted,
the same weights, one thread, round robin after a warm-up:
- `transpose`: the block as shipped (`MixerBlock`);
- `left_matmul`: the token MLP as W @ x, no transposes (a batch of small matmuls);
- `one_gemm`: all polylines' token mixing as one [P, N * C] matmul (one copy in, one out).
Each form's output is checked against the eager block first. Then the elementwise operations of
the lane block alone (exact GELU, layer norm, an add) beside one of its linear layers: they say how
much of a block no matmul form can move.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import List

import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from lap_bench import quiet_torchscript  # noqa: E402
from model.layers import MixerBlock  # noqa: E402


class LeftMatmul(nn.Module):
    def __init__(self, src: MixerBlock):
        super().__init__()
        self.norm1, self.token_mlp, self.norm2, self.channel_mlp = src.norm1, src.token_mlp, src.norm2, src.channel_mlp

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        t = self.token_mlp
        h = F.gelu(torch.matmul(t.fc1.weight, self.norm1(x)) + t.fc1.bias.unsqueeze(-1))
        x = x + torch.matmul(t.fc2.weight, h) + t.fc2.bias.unsqueeze(-1)
        return x + self.channel_mlp(self.norm2(x))


class OneGemm(nn.Module):
    def __init__(self, src: MixerBlock):
        super().__init__()
        self.norm1, self.token_mlp, self.norm2, self.channel_mlp = src.norm1, src.token_mlp, src.norm2, src.channel_mlp

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape: List[int] = x.shape
        points, channels = shape[-2], shape[-1]
        y = self.norm1(x).reshape(-1, points, channels).transpose(0, 1).reshape(points, -1)  # [P, N*C]
        t = self.token_mlp
        h = F.gelu(torch.addmm(t.fc1.bias.unsqueeze(-1), t.fc1.weight, y))
        o = torch.addmm(t.fc2.bias.unsqueeze(-1), t.fc2.weight, h)
        x = x + o.reshape(points, -1, channels).transpose(0, 1).reshape(shape)
        return x + self.channel_mlp(self.norm2(x))


def median_us(fn, iters: int) -> float:
    for _ in range(30):
        fn()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2] * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out: dict = {"blocks": {}, "lane_block_parts_us": {}}
    with torch.no_grad():
        for name, (n, p, c) in {"lanes": (70, 20, 64), "neighbours": (32, 21, 64), "route": (25, 20, 64)}.items():
            torch.manual_seed(0)
            block = MixerBlock(p, c, 2 * p, 2 * c).eval()
            with quiet_torchscript():
                forms = {"transpose": torch.jit.script(block), "left_matmul": torch.jit.script(LeftMatmul(block)),
                         "one_gemm": torch.jit.script(OneGemm(block))}
            x = torch.randn(1, n, p, c)
            ref = block(x)
            diffs = {k: float((m(x) - ref).abs().max()) for k, m in forms.items()}
            times: dict[str, list[float]] = {k: [] for k in forms}
            for _ in range(30):
                for m in forms.values():
                    m(x)
            for it in range(args.iters):
                for k in list(forms)[it % 3:] + list(forms)[:it % 3]:
                    t0 = time.perf_counter()
                    forms[k](x)
                    times[k].append(time.perf_counter() - t0)
            med = {k: sorted(v)[len(v) // 2] * 1e6 for k, v in times.items()}
            out["blocks"][name] = {"shape": [1, n, p, c], "p50_us": med, "max_abs_diff": diffs}
            print(f"{name:10s} {[1, n, p, c]}: " + ", ".join(f"{k} {v:.0f} us (diff {diffs[k]:.1e})" for k, v in med.items()))
        hidden, act = torch.randn(1, 70, 20, 128), torch.randn(1, 70, 20, 64)
        norm, w, b = nn.LayerNorm(64), torch.randn(128, 64), torch.randn(128)
        parts = {"gelu_exact [1,70,20,128]": lambda: F.gelu(hidden), "layer_norm [1,70,20,64]": lambda: norm(act),
                 "add [1,70,20,64]": lambda: act + act, "linear 64->128 on [1,70,20,64]": lambda: F.linear(act, w, b)}
        for k, fn in parts.items():
            out["lane_block_parts_us"][k] = median_us(fn, args.iters)
            print(f"  {k}: {out['lane_block_parts_us'][k]:.0f} us")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
