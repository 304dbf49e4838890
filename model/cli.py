"""`lap-model`: train the VAE, the waypoint teacher and LAP; export TorchScript artifacts.

    lap-model train-vae     --config small --data data/ --out checkpoints/small
    lap-model train-teacher --config small --data data/ --out checkpoints/small
    lap-model train         --config small --data data/ --out checkpoints/small
    lap-model train-all     --config small --data data/ --out checkpoints/small   (all three + export)
    lap-model export        --ckpt checkpoints/small --artifacts model/artifacts
    lap-model unpack        --out checkpoints/unpacked   (checkpoints from the shipped artifacts)
    lap-model whiten-vae    --ckpt checkpoints/v6/vae --data data/ --out checkpoints/v6w/vae
    lap-model results       --set test60 --val-data data/val4k   (model/RESULTS.md)

Stages resume from <out>/<stage>.ckpt when it exists. Under `torchrun --nproc_per_node N` the
training commands run DistributedDataParallel (gloo on CPU, nccl with --device cuda).
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEFAULT_OUT = REPO / "checkpoints"


def _train_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="small", help="paper | small | tiny")
    p.add_argument("--data", default=str(REPO / "data"), help="directory of .npz shards")
    p.add_argument("--val-data", default=None, help="separate validation shards (default: a seed-hash split of --data)")
    p.add_argument("--out", default=None, help="checkpoint directory (default checkpoints/<config>)")
    p.add_argument("--steps", type=int, default=None, help="override the stage's step count")
    p.add_argument("--lr", type=float, default=None, help="override the peak learning rate")
    p.add_argument("--vae-frame", choices=("ego", "agent"), default=None,
                   help="VAE trajectories in each agent's own frame (default of small/paper) or in the ego frame")
    p.add_argument("--vae-per-step", action=argparse.BooleanOptionalAction, default=None,
                   help="VAE normalisation statistics per waypoint (default of small/paper) or per channel")
    p.add_argument("--vae-heading-norm", type=float, default=None, metavar="S",
                   help="VAE statistics per channel, x and y on one shared scale, cos and sin divided by S "
                        "(VAEConfig.heading_norm; needs --no-vae-per-step)")
    p.add_argument("--vae-linear-skip", action=argparse.BooleanOptionalAction, default=None,
                   help="a linear path beside the VAE's transformers, both ways, zero at the start "
                        "(VAEConfig.linear_skip)")
    p.add_argument("--vae-whiten", action=argparse.BooleanOptionalAction, default=None,
                   help="after train-vae, latent dimensions to unit variance, as lap-model whiten-vae does "
                        "(VAEConfig.whiten)")
    p.add_argument("--init-from", default=None,
                   help="warm start: a checkpoint directory whose <stage>.pt seeds the weights (inputs may have grown)")
    p.add_argument("--state-dropout", type=float, default=None, metavar="P",
                   help="share of training samples whose ego velocity ISI hides (LAPConfig.p_state_drop, and the "
                        "teacher's; default 0.3)")
    p.add_argument("--state-perturbation", type=float, default=None, metavar="P",
                   help="share of moving samples (every stage, the VAE's included) started off the expert's state "
                        "(model/augment.py)")
    p.add_argument("--vae-decoder-only", action="store_true",
                   help="train-vae: refine the decoder of the --init-from VAE and keep its encoder (its latent "
                        "space, so a LAP trained on it stays valid)")
    p.add_argument("--vae-encoder-only", action="store_true",
                   help="train-vae: fit a new encoder to the --init-from VAE's decoder, which stays as it is (the "
                        "decoder of a shipped artifact, after lap-model unpack)")
    p.add_argument("--keep-latent-std", action="store_true",
                   help="train (LAP) with --init-from: keep the warm start's latent scale instead of measuring it "
                        "on this VAE (right when the decoder is the one the warm start was trained with)")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--threads", type=int, default=None, help="torch threads per process (default 1)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--amp", choices=("", "bf16"), default=None,
                   help="bf16: autocast matmuls in bfloat16 (fp32 weights and losses); default fp32")
    p.add_argument("--no-progress", action="store_true")


def _export_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ckpt", default=None, help="checkpoint directory with vae.pt, teacher.pt, lap.pt")
    p.add_argument("--artifacts", dest="art_out", default=str(REPO / "model" / "artifacts"))
    p.add_argument("--proposals", type=int, default=3, help="K proposals batched per scene")
    p.add_argument("--lap-steps", type=int, default=2)
    p.add_argument("--lap-order", type=int, default=1)
    p.add_argument("--lap-name", default="lap")
    p.add_argument("--lap-decode", type=int, default=1,
                   help="agent slots LAP decodes to waypoints (1 = the ego, what the runtime drives; 0 = all 1+M)")
    p.add_argument("--lap-temperature", type=float, default=None,
                   help="LAP's initial noise scale at sampling (default: the config's, 1.0)")
    p.add_argument("--lap-cfg-scale", type=float, default=None,
                   help="LAP's classifier-free guidance weight omega (default: the config's, 1.0 = the route-"
                        "conditioned branch only; omega != 1 also runs the unconditional branch, twice the DiT)")
    p.add_argument("--dp-steps", type=int, default=10)
    p.add_argument("--dp-name", default="dp")
    p.add_argument("--dp-noise-scale", type=float, default=None,
                   help="the waypoint baseline's initial noise scale at sampling (default: the config's, 0.5 as in "
                        "Diffusion Planner); LAP's counterpart is --lap-temperature")
    p.add_argument("--only", choices=("lap", "dp"), default=None)
    p.add_argument("--note", default="", help="free text stored in the metadata (e.g. how far training got)")


def _cfg(args):
    from .configs import get_config

    cfg = get_config(args.config)
    if args.batch_size:
        cfg.train.batch_size = args.batch_size
    if args.threads:
        cfg.train.num_threads = args.threads
    if args.amp is not None:
        cfg.train.amp = args.amp
    if args.lr:
        cfg.train.lr = args.lr
    if args.vae_frame:
        cfg.vae.frame = args.vae_frame
    if args.vae_per_step is not None:
        cfg.vae.per_step = args.vae_per_step
        if args.vae_per_step and args.vae_heading_norm is None:
            cfg.vae.heading_norm = 0.0  # per-waypoint statistics replace the pooled scale
    if args.vae_heading_norm is not None:
        cfg.vae.heading_norm = args.vae_heading_norm
    if args.vae_linear_skip is not None:
        cfg.vae.linear_skip = args.vae_linear_skip
    if args.vae_whiten is not None:
        cfg.vae.whiten = args.vae_whiten
    if args.state_perturbation is not None:
        cfg.train.state_perturbation = args.state_perturbation
    if getattr(args, "state_dropout", None) is not None:
        if not 0.0 <= args.state_dropout <= 1.0:
            raise SystemExit(f"--state-dropout {args.state_dropout}: a probability, 0 to 1")
        cfg.lap.p_state_drop = args.state_dropout
        cfg.teacher.p_state_drop = args.state_dropout
    if getattr(args, "vae_decoder_only", False):
        cfg.train.vae_decoder_only = True
    if getattr(args, "vae_encoder_only", False):
        cfg.train.vae_encoder_only = True
    if getattr(args, "keep_latent_std", False):
        cfg.train.keep_latent_std = True
    return cfg


def _out(args) -> Path:
    return Path(args.out) if args.out else DEFAULT_OUT / args.config


def _train(stage: str, args) -> dict:
    from .train import train_stage

    t0 = time.time()
    res = train_stage(stage, _cfg(args), args.data, _out(args), steps=args.steps, val_dir=args.val_data,
                      init_from=args.init_from, device=args.device,
                      progress=not args.no_progress)
    res["wall_s"] = round(time.time() - t0, 1)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(res, default=str))
    return res


def export(ckpt_dir: Path, art_dir: Path, proposals: int = 3, lap_steps: int = 2, lap_order: int = 1,
           lap_name: str = "lap", dp_steps: int = 10, dp_name: str = "dp", only: str | None = None,
           note: str = "", lap_decode: int = 1, lap_temperature: float | None = None,
           lap_cfg_scale: float | None = None, dp_noise_scale: float | None = None) -> list[Path]:
    from .dpm_solver import DPMSolver
    from .export import LAPSampler, WaypointSampler, build_metadata, save_artifact, training_weights
    from .train import alignment_head_trained, load_stage

    ckpt_dir = Path(ckpt_dir)
    vae, _, vae_ck = load_stage(ckpt_dir, "vae")
    machine = f"{platform.node()} {platform.machine()} {os.cpu_count()} cpu"
    written = []

    def trained(*cks):
        return {c["stage"]: {"steps": c["step"], "wall_s": round(c.get("wall_s", 0.0), 1), "machine": machine,
                             "final_metrics": c.get("metrics", {})} for c in cks}

    if only in (None, "lap"):
        lap, lap_cfg, lap_ck = load_stage(ckpt_dir, "lap")
        solver = DPMSolver(lap_steps, lap_order)
        config = copy.deepcopy(lap_ck["config"])
        if lap_temperature is not None:
            config["lap"]["temperature"] = lap_cfg.lap.temperature = float(lap_temperature)
        if lap_cfg_scale is not None:
            config["lap"]["cfg_scale"] = lap_cfg.lap.cfg_scale = float(lap_cfg_scale)
        mod = LAPSampler(lap, vae, solver, proposals, lap_cfg.lap.cfg_scale, lap_cfg.lap.temperature, lap_decode)
        meta = build_metadata("lap", mod, config, lap_ck["data_fingerprint"],
                              {"vae": vae_ck.get("metrics", {}), "lap": lap_ck.get("metrics", {})}, trained(vae_ck, lap_ck))
        meta["note"] = note
        # a random alignment head (unpacked from an artifact without one) is not worth shipping
        written.append(save_artifact(mod, art_dir / f"{lap_name}.pt", meta,
                                     training_weights(vae, lap if alignment_head_trained(lap_ck) else None)))
    if only in (None, "dp"):
        dp, dp_cfg, dp_ck = load_stage(ckpt_dir, "teacher")
        solver = DPMSolver(dp_steps, 2, multistep=True)
        config = copy.deepcopy(dp_ck["config"])
        if dp_noise_scale is not None:
            config["teacher"]["noise_scale"] = dp_cfg.teacher.noise_scale = float(dp_noise_scale)
        mod = WaypointSampler(dp, solver, proposals, dp_cfg.teacher.noise_scale)
        meta = build_metadata("diffusion-planner", mod, config, dp_ck["data_fingerprint"],
                              {"teacher": dp_ck.get("metrics", {})}, trained(dp_ck))
        meta["note"] = note
        written.append(save_artifact(mod, art_dir / f"{dp_name}.pt", meta))
    for p in written:
        print(f"wrote {p} ({p.stat().st_size / 1e6:.1f} MB)")
    return written


def export_from_artifact(src: Path, art_dir: Path, args, argv: list[str]) -> Path:
    """`lap-model export --from-artifact FILE`: model/from_artifact.py's derive_artifact."""
    from lap_vehicle.planner_artifact import load_planner

    from .from_artifact import derive_artifact, encoder_weights, is_lap

    artifact = load_planner(src)
    given = lambda flag: any(a == flag or a.startswith(flag + "=") for a in argv)  # noqa: E731
    lap = is_lap(artifact)
    name = args.lap_name if lap else args.dp_name
    out = art_dir / f"{name}.pt"
    steps = (args.lap_steps if given("--lap-steps") else None) if lap else (args.dp_steps if given("--dp-steps") else None)
    order = args.lap_order if (lap and given("--lap-order")) else None
    proposals = args.proposals if given("--proposals") else None
    training = None
    if args.training_from:
        from .train import load_stage

        vae, _, _ = load_stage(Path(args.training_from), "vae")
        try:
            training = encoder_weights(artifact, vae)
        except ValueError as exc:
            raise SystemExit(f"--training-from {args.training_from}: {exc}") from exc
    # re-export in place: read it all before it is overwritten
    target = out.with_name(out.name + ".new") if out.resolve() == src.resolve() else out
    try:
        derive_artifact(artifact, target, steps, order, proposals, args.note, args.lap_temperature, training,
                        args.lap_cfg_scale, args.dp_noise_scale)
    except ValueError as exc:
        raise SystemExit(f"lap-model export --from-artifact {src}: {exc}") from exc
    if target != out:
        target.replace(out)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) from {src}")
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["results"]:  # its own parser (model/results.py)
        from .results import main as results_main

        return results_main(argv[1:])
    ap = argparse.ArgumentParser(prog="lap-model", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name, help_ in (("train-vae", "stage 1: trajectory VAE"), ("train-teacher", "waypoint-space teacher / baseline"),
                        ("train", "stage 2: LAP latent planner (needs vae.pt; aligns to teacher.pt)"),
                        ("train-all", "VAE, teacher, LAP, then export")):
        p = sub.add_parser(name, help=help_)
        _train_args(p)
        if name == "train-all":
            _export_args(p)
    p = sub.add_parser("export", help="write TorchScript artifacts")
    p.add_argument("--config", default="small", help="selects the default --ckpt directory")
    p.add_argument("--from-artifact", default=None, metavar="FILE",
                   help="re-script a shipped artifact's weights (no checkpoints needed) with the current sampler "
                        "code; for LAP with --lap-order/--lap-steps/--proposals when given. Writes --lap-name or "
                        "--dp-name (after the artifact's planner) into --artifacts")
    p.add_argument("--training-from", default=None, metavar="DIR",
                   help="with --from-artifact (LAP): store DIR/vae.pt's encoder as the artifact's training-only "
                        "weights (an encoder fitted with train-vae --vae-encoder-only to this artifact's decoder)")
    _export_args(p)
    p = sub.add_parser("unpack", help="checkpoints (vae.pt, lap.pt, teacher.pt) from shipped artifacts, for --init-from")
    p.add_argument("--lap", default=str(REPO / "model" / "artifacts" / "lap.pt"), help="LAP artifact")
    p.add_argument("--dp", default=str(REPO / "model" / "artifacts" / "dp.pt"),
                   help="waypoint-baseline artifact: the alignment teacher ('' for none)")
    p.add_argument("--out", required=True, help="checkpoint directory to write")
    p = sub.add_parser("validate", help="re-measure DIR/lap.pt's validation metrics with the VAE now in DIR "
                                        "(after a decoder refinement), before export")
    p.add_argument("--ckpt", required=True, help="directory with lap.pt, vae.pt (and teacher.pt)")
    p.add_argument("--val-data", required=True, help="validation shards")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p = sub.add_parser("whiten-vae", help="DIR/vae.pt with unit-variance latent dimensions (same reconstructions), "
                                          "for a LAP trained on its latents")
    p.add_argument("--ckpt", required=True, help="directory with vae.pt")
    p.add_argument("--data", required=True, help="training shards (the statistics)")
    p.add_argument("--out", required=True, help="directory to write vae.pt into")
    sub.add_parser("results", help="model/RESULTS.md from a real closed-loop run (lap-model results --help)")
    args = ap.parse_args(argv)

    if args.cmd == "whiten-vae":
        from .train import whiten_vae

        try:
            stats = whiten_vae(Path(args.ckpt), Path(args.data), Path(args.out))
        except (ValueError, FileNotFoundError) as exc:
            raise SystemExit(f"lap-model whiten-vae: {exc}") from exc
        print("latent std per dimension before: " + " ".join(f"{v:.3f}" for v in stats["std_before"]))
        print("after (other training batches): " + " ".join(f"{v:.3f}" for v in stats["std_after"]))
        print(f"wrote {Path(args.out) / 'vae.pt'}")
        return 0

    if args.cmd == "validate":
        import torch

        from .train import revalidate

        torch.set_num_threads(args.threads)
        try:
            metrics = revalidate(Path(args.ckpt), Path(args.val_data))
        except (ValueError, FileNotFoundError) as exc:
            raise SystemExit(f"lap-model validate: {exc}") from exc
        print(json.dumps({k: round(float(v), 4) for k, v in metrics.items()}))
        print(f"wrote the metrics into {Path(args.ckpt) / 'lap.pt'}")
        return 0

    if args.cmd == "unpack":
        from lap_vehicle.planner_artifact import load_planner

        from .from_artifact import unpack

        report = unpack(load_planner(args.lap), load_planner(args.dp) if args.dp else None, Path(args.out))
        for stage, what in report.items():
            print(f"{Path(args.out) / (stage + '.pt')}: {what}")
        return 0
    if args.cmd == "export" and args.from_artifact:
        export_from_artifact(Path(args.from_artifact), Path(args.art_out), args, argv)
        return 0
    if args.cmd == "export":
        ck = Path(args.ckpt) if args.ckpt else DEFAULT_OUT / args.config
        export(ck, Path(args.art_out), args.proposals, args.lap_steps, args.lap_order, args.lap_name, args.dp_steps,
               args.dp_name, args.only, args.note, args.lap_decode, args.lap_temperature, args.lap_cfg_scale,
               args.dp_noise_scale)
        return 0
    stage = {"train-vae": "vae", "train-teacher": "teacher", "train": "lap"}.get(args.cmd)
    if stage:
        _train(stage, args)
        return 0
    for st in ("vae", "teacher", "lap"):
        _train(st, args)
    if int(os.environ.get("RANK", "0")) == 0:
        export(Path(args.ckpt) if args.ckpt else _out(args), Path(args.art_out), args.proposals, args.lap_steps,
               args.lap_order, args.lap_name, args.dp_steps, args.dp_name, args.only, args.note, args.lap_decode,
               args.lap_temperature, args.lap_cfg_scale, args.dp_noise_scale)
    return 0


if __name__ == "__main__":
    sys.exit(main())
