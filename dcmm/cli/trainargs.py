"""How `dcmm train`'s flags become a run's settings: the dry run, the from-scratch and fine-tuning defaults,
a resume's checks (what it keeps, refuses and switches), and the flags the baselines do not take."""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from dcmm.checkpoint import checkpoint_step
from dcmm.data import MotionDataset
from dcmm.errors import InputError
from dcmm.models import ModelKind
from dcmm.train import (FINETUNE_LR, FINETUNE_STEPS, TrainConfig, check_init_config, check_resume_config,
                        checkpoint_config)

# --dry-run: each trainer's smoke test, DRY_RUN_STEPS steps (after a resumed checkpoint's) with every
# output it has written on a short schedule (checkpoints, a preview, the model file).
DRY_RUN_STEPS = 4
DRY_RUN = {ModelKind.DCMM: dict(ckpt_every=2, preview_every=4, log_every=1),
           ModelKind.MOTION_MANIFOLD: dict(ckpt_every=2, log_every=1),
           ModelKind.MOTION_ENCODER: dict(log_every=1)}


def dry_run(kind: ModelKind, cfg, done: int = 0):
    """``cfg`` (a TrainConfig, MMTrainConfig or EncoderTrainConfig) as the dry run of ``kind``."""
    return replace(cfg, steps=done + DRY_RUN_STEPS, **DRY_RUN[kind])


def _train_defaults(a: argparse.Namespace) -> tuple[int, float]:
    """Steps and learning rate: the flags, else the from-scratch or the fine-tuning defaults."""
    if a.init_from:
        return a.steps or FINETUNE_STEPS, a.lr or FINETUNE_LR
    return a.steps or TrainConfig.steps, a.lr or TrainConfig.lr


def _architecture(a: argparse.Namespace) -> dict:
    """The network shapes the user gave (None for those left out), by their flat names."""
    return {"g_widths": a.g_widths, "g_kernel": a.g_kernel, "d_widths": a.d_widths, "mbstd_group": a.mbstd_group}


def _dcmm_config(a: argparse.Namespace, ds: MotionDataset, ckpt: Path) -> TrainConfig:
    """The run's TrainConfig: a resumed checkpoint's own (checked against the flags), else the flags'."""
    arch = _architecture(a)
    if a.resume and ckpt.exists():
        cfg = checkpoint_config(ckpt)  # continue exactly with the settings the run started with
        check_resume_config(ckpt, cfg, arch | {"bf16": True if a.bf16 else None, "loss": a.loss, "batch": a.batch,
                                               "seed": a.seed, "ema": a.ema, "r1_weight": a.r1})
        # --lr on a resume is a step decay of both optimisers (D keeps its ratio to G unless --lr-d is given):
        # the run continues at that rate, and its checkpoints say so
        lr_d = cfg.lr_d * a.lr / cfg.lr if a.lr and a.lr_d is None and cfg.lr_d is not None else a.lr_d
        cfg = replace(cfg, steps=a.steps or cfg.steps, lr=a.lr or cfg.lr)
        # the loss terms and the minibatch-std groups given: switched from here on; the checkpoints record them
        switched = {"foot_weight": a.foot_weight, "diversity_weight": a.diversity_weight, "mbstd_group": a.mbstd_group,
                    "lr_d": lr_d, "imle_weight": a.imle_weight, "imle_pool": a.imle_pool,
                    "imle_refresh": a.imle_refresh, "ckpt_every": a.ckpt_every, "preview_every": a.preview_every}
        cfg = cfg.updated({k: v for k, v in switched.items() if v is not None})
    else:
        if a.init_from:
            check_init_config(a.init_from, ds, arch)
        steps, lr = _train_defaults(a)
        d = TrainConfig()
        cfg = TrainConfig(loss=a.loss or d.loss, steps=steps, batch=a.batch or d.batch, lr=lr, lr_d=a.lr_d,
                          seed=d.seed if a.seed is None else a.seed, bf16=a.bf16, ema=d.ema if a.ema is None else a.ema,
                          ckpt_every=a.ckpt_every or d.ckpt_every,
                          preview_every=d.preview_every if a.preview_every is None else a.preview_every,
                          r1_weight=d.r1_weight if a.r1 is None else a.r1, foot_weight=a.foot_weight or 0.0,
                          diversity_weight=a.diversity_weight or 0.0,
                          imle_weight=a.imle_weight or 0.0, imle_pool=a.imle_pool or TrainConfig.imle_pool,
                          imle_refresh=a.imle_refresh or 0,
                          init_from=a.init_from)
        cfg = cfg.updated({k: v for k, v in arch.items() if v is not None})
    if a.dry_run:  # the model file named at the end is written even when resuming past 4 steps
        cfg = dry_run(ModelKind.DCMM, cfg, checkpoint_step(ckpt) if a.resume and ckpt.exists() else 0)
    return cfg


GAN_ONLY = ("loss", "lr", "lr_d", "init_from", "g_widths", "g_kernel", "d_widths", "mbstd_group", "ema", "r1",
            "foot_weight", "diversity_weight", "imle_weight", "imle_pool", "imle_refresh", "preview_every")


def _check_baseline_flags(a: argparse.Namespace, kind: ModelKind) -> None:
    """The baseline and the encoder train with settings of their own: a GAN flag given would be ignored."""
    given = [f"--{n.replace('_', '-')}" for n in GAN_ONLY if getattr(a, n) is not None] + (["--bf16"] if a.bf16 else [])
    if a.device != "cpu":
        given.append("--device")
    if kind is ModelKind.MOTION_ENCODER and a.resume:
        given.append("--resume (the encoder trains in minutes, without checkpoints)")
    if given:
        raise InputError(f"--model {kind.value} does not take {', '.join(given)}: those set the GAN's training")
