"""The ``dcmm`` command line. Flags live here only; every command calls the public API."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _cmd_prepare(a: argparse.Namespace) -> None:
    from dcmm.data import PrepareConfig, format_summary, prepare

    cfg = PrepareConfig(fps=a.fps, window=a.window, stride=a.stride, source_stride=a.source_stride,
                        rotation=a.rotation)
    ds = prepare(a.sources, cfg, progress=not a.quiet, workers=a.workers)
    ds.save(a.out)
    print(format_summary(ds))
    print(f"wrote {a.out}")


def _cmd_view(a: argparse.Namespace) -> None:
    from dcmm.viewer import write_viewer_page_from_files

    write_viewer_page_from_files(a.bvh, a.out)
    print(f"wrote {a.out}")


def _cmd_train(a: argparse.Namespace) -> None:
    import torch

    from dcmm.data import MotionDataset
    from dcmm.train import TrainConfig, checkpoint_config, train

    torch.set_num_threads(a.threads)
    ds = MotionDataset.load(a.data)
    if a.model == "motion-manifold":
        from dcmm.baselines import MMTrainConfig, train_motion_manifold

        train_motion_manifold(ds, a.out, MMTrainConfig(steps=a.steps or 20_000, seed=a.seed), resume=a.resume)
        return
    ckpt = Path(a.out) / "checkpoint.safetensors"
    if a.resume and ckpt.exists():
        cfg = checkpoint_config(ckpt)  # continue exactly with the settings the run started with
        if a.steps:
            cfg.steps = a.steps
    else:
        cfg = TrainConfig(loss=a.loss, steps=a.steps or 100_000, batch=a.batch, lr=a.lr, seed=a.seed,
                          bf16=a.bf16, ema=a.ema, ckpt_every=a.ckpt_every, preview_every=a.preview_every,
                          r1_weight=a.r1)
    if a.dry_run:
        cfg.steps, cfg.ckpt_every, cfg.preview_every, cfg.log_every = 4, 2, 4, 1
    train(ds, a.out, cfg, resume=a.resume)
    print(f"model: {Path(a.out) / 'model.safetensors'}")


def _cmd_sample(a: argparse.Namespace) -> None:
    from dcmm.generate import generate, sample_latents, write_clips
    from dcmm.modelfile import load_model

    m = load_model(a.model)
    z = sample_latents(a.n, m.latent_dim, a.seed)
    paths = write_clips(m.spec, generate(m.net, z), a.out, prefix="sample", latents=z.numpy())
    print(f"wrote {len(paths)} BVH clips and {Path(a.out) / 'index.html'}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dcmm", description="Generate and edit motion through a compact GAN latent space.")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("prepare", help="BVH folders/files/zips -> one dataset file of training windows")
    s.add_argument("sources", nargs="+", help="BVH files, folders (searched recursively) or .zip archives")
    s.add_argument("--out", required=True, help="dataset file to write (.safetensors)")
    s.add_argument("--fps", type=float, default=10.0, help="target frame rate (paper: 10)")
    s.add_argument("--window", type=int, default=30, help="frames per window (paper: 30 = 3 s)")
    s.add_argument("--stride", type=int, default=10, help="window stride in target frames (paper: 10)")
    s.add_argument("--source-stride", type=int, default=None,
                   help="dense windows: stride in source frames, using every sampling phase (1 = all)")
    s.add_argument("--rotation", choices=["euler", "6d"], default="euler", help="joint rotation features")
    s.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(fn=_cmd_prepare)

    s = sub.add_parser("view", help="write a self-contained HTML page that plays BVH clips side by side")
    s.add_argument("bvh", nargs="+", help="BVH files")
    s.add_argument("--out", required=True, help="HTML page to write")
    s.set_defaults(fn=_cmd_view)

    s = sub.add_parser("train", help="train a DCMM GAN (or the Motion Manifold baseline) on a prepared dataset")
    s.add_argument("--data", required=True, help="dataset file from `dcmm prepare`")
    s.add_argument("--out", required=True, help="run folder (checkpoint, model, log, previews)")
    s.add_argument("--model", choices=["dcmm", "motion-manifold"], default="dcmm", help="what to train")
    s.add_argument("--loss", choices=["sn", "wgan-gp"], default="sn",
                   help="sn: paper's loss, 1 D step per G step; wgan-gp: 5 D steps, gradient penalty")
    s.add_argument("--steps", type=int, default=None, help="generator steps (default 100000)")
    s.add_argument("--batch", type=int, default=64, help="minibatch size (paper: 64)")
    s.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate (paper: 1e-4)")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--bf16", action="store_true", help="bf16 autocast (fast with AMX or CUDA, slow on AVX2)")
    s.add_argument("--ema", type=float, default=0.999, help="EMA decay of generator weights (0 = off)")
    s.add_argument("--r1", type=float, default=0.0, help="R1 penalty weight (0 = off)")
    s.add_argument("--ckpt-every", type=int, default=2000, help="steps between checkpoints")
    s.add_argument("--preview-every", type=int, default=10_000, help="steps between previews (0 = off)")
    s.add_argument("--threads", type=int, default=1, help="torch threads (leave a core free for other work)")
    s.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.safetensors")
    s.add_argument("--dry-run", action="store_true", help="4 steps with checkpoints and a preview (smoke test)")
    s.set_defaults(fn=_cmd_train)

    s = sub.add_parser("sample", help="write N generated clips (BVH + latents) and a viewer page")
    s.add_argument("--model", default=None, help="model file (default: the shipped model)")
    s.add_argument("--n", type=int, default=8, help="number of clips")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--seed", type=int, default=0, help="random seed (same seed, same clips)")
    s.set_defaults(fn=_cmd_sample)
    return p


def main(argv: list[str] | None = None) -> int:
    from dcmm.features import SkeletonMismatchError
    from dcmm.io.bvh import BVHError
    from dcmm.modelfile import ModelFileError

    args = build_parser().parse_args(argv)
    try:
        args.fn(args)
    except (BVHError, ModelFileError, SkeletonMismatchError, FileNotFoundError, ValueError) as e:
        print(f"dcmm {args.command}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
