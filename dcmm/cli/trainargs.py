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


def _given(a: argparse.Namespace) -> dict:
    """Every TrainConfig setting the user gave but steps and rates, by its flat name (None for those left out)."""
    return {"loss": a.loss, "batch": a.batch, "seed": a.seed, "ema": a.ema, "r1_weight": a.r1,
            "ckpt_every": a.ckpt_every, "preview_every": a.preview_every, "foot_weight": a.foot_weight,
            "diversity_weight": a.diversity_weight, "imle_weight": a.imle_weight, "imle_pool": a.imle_pool,
            "imle_refresh": a.imle_refresh} | _architecture(a)


# What a resumed run takes from the flags from there on (the checkpoints record it); the rest of _given is fixed.
SWITCHED_ON_RESUME = ("foot_weight", "diversity_weight", "mbstd_group", "imle_weight", "imle_pool", "imle_refresh",
                      "ckpt_every", "preview_every")


def _dcmm_config(a: argparse.Namespace, ds: MotionDataset, ckpt: Path) -> TrainConfig:
    """The run's TrainConfig: a resumed checkpoint's own (checked against the flags), else the flags'."""
    given = _given(a)
    if a.resume and ckpt.exists():
        cfg = checkpoint_config(ckpt)  # continue exactly with the settings the run started with
        check_resume_config(ckpt, cfg, given | {"bf16": True if a.bf16 else None})
        # --lr on a resume is a step decay of both optimisers (D keeps its ratio to G unless --lr-d is given):
        # the run continues at that rate, and its checkpoints say so
        lr_d = cfg.lr_d * a.lr / cfg.lr if a.lr and a.lr_d is None and cfg.lr_d is not None else a.lr_d
        cfg = replace(cfg, steps=a.steps or cfg.steps, lr=a.lr or cfg.lr)
        switched = {k: given[k] for k in SWITCHED_ON_RESUME} | {"lr_d": lr_d}
        cfg = cfg.updated({k: v for k, v in switched.items() if v is not None})
    else:
        if a.init_from:
            check_init_config(a.init_from, ds, _architecture(a))
        steps, lr = _train_defaults(a)
        cfg = TrainConfig(steps=steps, lr=lr, lr_d=a.lr_d, bf16=a.bf16, init_from=a.init_from)
        cfg = cfg.updated({k: v for k, v in given.items() if v is not None})  # the rest: TrainConfig's defaults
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
