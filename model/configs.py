"""Named configurations: `paper` (the paper's table, SOTA width 192/6), `small` (128/4, the paper's
ablation width, trains on 2 CPU cores) and `tiny` (unit tests only)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from lap_vehicle.features.builder import FUTURE_STEPS

from .dit import DiTConfig
from .lap import LAPConfig
from .scene_encoder import SceneEncoderConfig
from .vae import VAEConfig
from .waypoint_planner import WaypointPlannerConfig


@dataclass
class TrainConfig:
    batch_size: int = 64
    lr: float = 5e-4
    weight_decay: float = 1e-2
    warmup_steps: int = 200
    steps: int = 2000  # per stage
    grad_clip: float = 5.0
    ema: float = 0.999
    val_every: int = 250
    val_batches: int = 8
    ckpt_every: int = 250
    seed: int = 0
    num_threads: int = 1
    vae_steps: int = 0  # 0 = `steps`
    teacher_steps: int = 0
    lap_steps: int = 0
    # "bf16": matmuls under torch.autocast in bfloat16 (weights, optimiser and losses stay fp32).
    # 1.38x faster teacher steps on an avx512_bf16 CPU (docs/performance.md), but several times
    # slower on a CPU without bf16 instructions (AVX2 only; train_stage warns there); off for
    # the VAE by default, whose 0.2 m target is finer than bf16's 3 significant digits.
    amp: str = ""
    # Share of the moving training samples whose ego starts from a perturbed state and recovers to
    # the logged future (model/augment.py; Diffusion Planner's augmentation, which the LAP paper
    # uses), in every stage: the VAE must encode the recovery curves that LAP learns the latents
    # of. 0 = off. Validation is never perturbed.
    state_perturbation: float = 0.0
    # VAE stage only: train the decoder and keep the encoder (and so the latent space) as it is.
    # A warm start (`--init-from`) is then required; a latent planner trained on that encoder's
    # latents stays valid, and decodes them with the refined decoder.
    vae_decoder_only: bool = False
    vae_encoder_only: bool = False  # fit the encoder to a trained VAE's frozen decoder (model/from_artifact.py)
    keep_latent_std: bool = False  # LAP warm start: keep its latent scale (the decoder, which defines the space, is the same)


@dataclass
class Config:
    name: str
    vae: VAEConfig
    teacher: WaypointPlannerConfig
    lap: LAPConfig
    train: TrainConfig = field(default_factory=TrainConfig)


def _make(name: str, d: int, heads: int, layers: int, mixer: int, mixer_layers: int, vae: VAEConfig,
          train: TrainConfig) -> Config:
    enc = SceneEncoderConfig(n_embd=d, n_head=heads, n_layer=layers, mixer_dim=mixer, mixer_layers=mixer_layers,
                             route_layers=max(1, mixer_layers - 1))
    teacher = WaypointPlannerConfig(
        encoder=enc, dit=DiTConfig(n_embd=d, n_head=heads, n_layer=layers, token_dim=(1 + FUTURE_STEPS) * 4, isi_dim=7),
        feature_layer=min(3, layers),
    )
    lap = LAPConfig(
        encoder=dataclasses.replace(enc),
        dit=DiTConfig(n_embd=d, n_head=heads, n_layer=layers, token_dim=vae.latent_dim, isi_dim=7),
        latent_dim=vae.latent_dim, teacher_dim=d, align_layer=min(3, layers),
    )
    return Config(name, vae, teacher, lap, train)


def get_config(name: str) -> Config:
    if name == "paper":
        return _make("paper", 192, 6, 3, 192, 3, VAEConfig(frame="agent", per_step=True), TrainConfig(batch_size=1024, steps=200_000, warmup_steps=5000,
                                                                                                         state_perturbation=0.5))
    if name == "small":
        # VAE: the paper's 3 blocks x 128 x 4 heads, but 4 waypoints per token (20 tokens, not 80)
        # so it trains on 2 CPU cores; the paper config keeps one token per waypoint.
        # VAE in each agent's frame with per-waypoint statistics: the shipped planners' VAE
        # (model/README.md). The 0.101 m recipe (--no-vae-per-step --vae-heading-norm 2
        # --vae-linear-skip --vae-whiten) is a candidate that does not ship yet (model/README.md, step 13).
        return _make("small", 128, 4, 3, 64, 2, VAEConfig(patch=4, frame="agent", per_step=True), TrainConfig(
            batch_size=32, steps=1000, vae_steps=1500, teacher_steps=1000, lap_steps=700, warmup_steps=50,
            val_every=100, ckpt_every=100, lr=1e-3, state_perturbation=0.5))
    if name == "tiny":
        return _make("tiny", 32, 2, 2, 16, 1, VAEConfig(n_embd=32, n_head=2, n_layer=1, patch=4), TrainConfig(
            batch_size=8, steps=4, warmup_steps=1, val_every=2, val_batches=1, ckpt_every=2))
    raise KeyError(f"unknown config {name!r}: paper, small, tiny")


def config_to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


def config_from_dict(d: dict) -> Config:
    enc = lambda e: SceneEncoderConfig(**e)  # noqa: E731
    t = d["teacher"]
    teacher = WaypointPlannerConfig(**{**t, "encoder": enc(t["encoder"]), "dit": DiTConfig(**t["dit"])})
    l_ = d["lap"]
    lap = LAPConfig(**{**l_, "encoder": enc(l_["encoder"]), "dit": DiTConfig(**l_["dit"])})
    return Config(d["name"], VAEConfig(**d["vae"]), teacher, lap, TrainConfig(**d["train"]))
