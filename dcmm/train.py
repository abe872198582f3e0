"""GAN training (paper Algorithm 1) with exact resume, EMA, bf16 autocast and DDP, on CPU or CUDA.

Reads top to bottom: config -> data -> models -> optimisers -> loop. Each block of the loop is
labelled with the objective it optimises. Checkpoints (:mod:`dcmm.checkpoint`) are safetensors
(weights, Adam moments, RNG states) plus JSON metadata, written atomically; ``resume=True``
continues bit-exactly.

The device is a run-time choice, not part of the configuration (:mod:`dcmm.devices`): a checkpoint
written on the CPU resumes on CUDA and back. All randomness (minibatch picks, latents, penalty
mixes) is drawn from one CPU ``torch.Generator`` and moved to the device, so a run's random stream
is the same on every device.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from dcmm.checkpoint import (DeferredInterrupt, check_init_layout, checkpoint_meta, load_checkpoint, load_init, read_init,
                             save_checkpoint)
from dcmm.data import MotionDataset
from dcmm.devices import rank_and_world, rank_device
from dcmm.errors import DCMMError, InputError
from dcmm.footskate import FootSkating
from dcmm.losses import LatentPool, gradient_penalty, mode_seeking_loss, nearest_sample_loss, r1_penalty
from dcmm.modelfile import save_model
from dcmm.models import Discriminator, DiscriminatorConfig, Generator, GeneratorConfig, ModelKind
from dcmm.runsummary import data_summary, write_preview
from dcmm.windows import WindowSampler  # lives in the data layer; still importable from here

# The networks' shapes by the flat names that the CLI flags and every stored run config (a
# checkpoint's, a model file's ``train_config``) use: name -> (part of TrainConfig, field of its config).
ARCHITECTURE = {"latent_dim": ("generator", "latent_dim"), "g_widths": ("generator", "widths"),
                "g_kernel": ("generator", "kernel"), "d_widths": ("discriminator", "widths"),
                "minibatch_std": ("discriminator", "minibatch_std"), "mbstd_group": ("discriminator", "mbstd_group"),
                "g_smooth": ("generator", "smooth")}  # the output low-pass: a fine-tuned model keeps the shipped one's
MAX_IMLE_POOL = 8192  # latents per IMLE search: the pool is rendered in one forward, its memory grows with it
SWITCHABLE = ("mbstd_group",)  # stored with the shapes but changes no weight: a resumed run may switch it
G_FIELDS = tuple(k for k, (part, _) in ARCHITECTURE.items() if part == "generator")  # the generator's shape
D_FIELDS = tuple(k for k, (part, _) in ARCHITECTURE.items() if part == "discriminator" and k not in SWITCHABLE)
ARCHITECTURE_FIELDS = (*G_FIELDS, *D_FIELDS)  # fixed for a run
_PARTS = ("generator", "discriminator")


@dataclass
class TrainConfig:
    loss: str = "sn"  # "sn": paper's loss with spectral-norm D; "wgan-gp": Gulrajani et al. 2017
    steps: int = 100_000  # generator updates (paper: 1M)
    batch: int = 64  # minibatch M (paper), split across DDP ranks
    lr: float = 1e-4  # Adam learning rate (paper)
    lr_d: float | None = None  # the discriminator's rate; None: ``lr`` (paper). Heusel et al. 2017 (TTUR): higher
    betas: tuple[float, float] | None = None  # None: (0.5, 0.999) for sn, (0.0, 0.9) for wgan-gp
    d_steps: int | None = None  # D updates per G update; None: 1 for sn, 5 for wgan-gp
    gp_weight: float = 10.0  # WGAN-GP gradient penalty lambda
    r1_weight: float = 0.0  # optional R1 penalty on real data (Mescheder et al. 2018); 0 = off
    foot_weight: float = 0.0  # weight of the foot-skating penalty on G's clips (dcmm.footskate); 0 = off (paper)
    diversity_weight: float = 0.0  # weight of the mode-seeking term (dcmm.losses.mode_seeking_loss); 0 = off (paper)
    imle_weight: float = 0.0  # weight of the nearest-sample pull (dcmm.losses.nearest_sample_loss); 0 = off (paper)
    imle_pool: int = 256  # latents searched per G update for each real window's nearest clip (with imle_weight)
    imle_refresh: int = 0  # of those, drawn afresh per update (dcmm.losses.LatentPool); 0: all (a fresh pool)
    ema: float = 0.999  # EMA decay of the generator weights; 0 = off
    bf16: bool = False  # bf16 autocast, only when asked for: 22x slower than fp32 on AVX2 without AMX (measured)
    seed: int = 0  # seeds weights, minibatches and latents
    log_every: int = 100  # steps between log lines
    ckpt_every: int = 2000  # steps between checkpoints
    preview_every: int = 10_000  # steps between BVH/viewer previews and loss plots; 0 = off
    # The networks' shapes (ARCHITECTURE names their fields; the wide run: G widths 256 256 128 128 64,
    # kernel 5). Their frames and pose_dim are the dataset's: build_state fills them in.
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    discriminator: DiscriminatorConfig = field(default_factory=DiscriminatorConfig)
    max_loss: float = 1e4  # a loss above this (or NaN) stops training: diverged
    init_from: str | None = None  # model file (G, EMA; fresh D) or checkpoint (G, D, EMA) to start from: fine-tuning

    def resolved(self) -> "TrainConfig":
        c = self.updated({})
        wgan = self.loss == "wgan-gp"
        if self.loss not in ("sn", "wgan-gp"):
            raise InputError(f"loss must be 'sn' or 'wgan-gp', not {self.loss!r}")
        c.betas = tuple(self.betas) if self.betas else ((0.0, 0.9) if wgan else (0.5, 0.999))
        c.d_steps = self.d_steps or (5 if wgan else 1)
        if c.discriminator.mbstd_group == 1 or c.discriminator.mbstd_group < 0:
            raise InputError(f"mbstd_group must be 0 (the whole batch) or at least 2, not {c.discriminator.mbstd_group}")
        for name in ("steps", "batch", "log_every", "ckpt_every", "imle_pool"):
            if getattr(c, name) < 1:
                raise InputError(f"{name} must be at least 1, not {getattr(c, name)}")
        if c.imle_pool > MAX_IMLE_POOL:  # the pool is rendered in one forward: memory grows with it
            raise InputError(f"imle_pool must be at most {MAX_IMLE_POOL}, not {c.imle_pool}")
        if not 0 <= c.imle_refresh <= c.imle_pool:
            raise InputError(f"imle_refresh must be between 0 (all) and imle_pool ({c.imle_pool}), not {c.imle_refresh}")
        return c

    def flat(self) -> dict:
        """Every setting by its flat name (the networks' shapes as ARCHITECTURE names them), in field order."""
        d = {}
        for f in fields(self):
            value = getattr(self, f.name)
            d |= ({k: getattr(value, name) for k, (part, name) in ARCHITECTURE.items() if part == f.name}
                  if f.name in _PARTS else {f.name: value})
        return d

    def to_dict(self) -> dict:
        """The flat layout checkpoints and model files store (tuples as lists, as JSON has them)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.flat().items()}

    def updated(self, settings: dict) -> "TrainConfig":
        """A copy with ``settings`` (flat names, lists or tuples) on top; names it does not know are ignored
        (settings of older versions in stored configs)."""
        own = {f.name for f in fields(self)} - set(_PARTS)
        settings = {k: tuple(v) if isinstance(v, list) else v for k, v in settings.items()}
        parts = {p: {name: settings[k] for k, (part, name) in ARCHITECTURE.items() if part == p and k in settings}
                 for p in _PARTS}
        return replace(self, **{k: v for k, v in settings.items() if k in own},
                       **{part: replace(getattr(self, part), **parts[part]) for part in _PARTS})

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """The config of a stored flat layout (:meth:`to_dict`; a checkpoint's ``config``)."""
        return cls().updated(d)


class TrainingDiverged(DCMMError, RuntimeError):
    pass


@dataclass
class State:
    G: Generator
    D: Discriminator
    G_ema: Generator
    opt_g: torch.optim.Adam
    opt_d: torch.optim.Adam
    gen: torch.Generator  # minibatch and latent randomness
    step: int = 0
    history: list = field(default_factory=list)  # (step, loss_d, loss_g)
    foot: torch.nn.Module | None = None  # the foot-skating penalty when cfg.foot_weight > 0
    last_foot: torch.Tensor | None = None  # its value at the last G update (logged)
    last_diversity: torch.Tensor | None = None  # the mode-seeking term at the last G update (logged)
    last_imle: torch.Tensor | None = None  # the nearest-sample pull at the last G update (logged)
    imle: LatentPool | None = None  # the pull's search pool (kept across updates with cfg.imle_refresh)


def build_state(cfg: TrainConfig, pose_dim: int, frames: int, rank: int = 0,
                device: torch.device | str = "cpu") -> State:
    torch.manual_seed(cfg.seed)  # weights are initialised on the CPU, then moved: the same on every device
    G = Generator(replace(cfg.generator, frames=frames, pose_dim=pose_dim, widths=tuple(cfg.generator.widths)))
    D = Discriminator(replace(cfg.discriminator, frames=frames, pose_dim=pose_dim,
                              widths=tuple(cfg.discriminator.widths)))
    G_ema = Generator(G.cfg)
    G_ema.load_state_dict(G.state_dict())
    G_ema.requires_grad_(False)
    G, D, G_ema = G.to(device), D.to(device), G_ema.to(device)
    gen = torch.Generator().manual_seed(cfg.seed * 1000 + rank)
    return State(G, D, G_ema, torch.optim.Adam(G.parameters(), cfg.lr, betas=cfg.betas),
                 torch.optim.Adam(D.parameters(), cfg.lr_d or cfg.lr, betas=cfg.betas), gen)


def checkpoint_config(path: str | os.PathLike) -> TrainConfig:
    """The TrainConfig a checkpoint was written with (to resume with identical settings)."""
    return TrainConfig.from_dict(checkpoint_meta(path)["config"])


def check_resume_config(ckpt: Path, stored: TrainConfig, asked: dict) -> None:
    """Refuse a resume whose requested architecture or precision differs from the checkpoint's.

    ``asked``: the settings the user gave explicitly (None for those left out)."""
    have_all = stored.flat()
    for name in (*ARCHITECTURE_FIELDS, "bf16", "loss", "batch", "seed", "ema", "r1_weight"):
        want, have = asked.get(name), have_all[name]
        if want is None:
            continue
        if (tuple(want) if isinstance(want, (list, tuple)) else want) != (tuple(have) if isinstance(have, (list, tuple)) else have):
            raise InputError(f"{ckpt} was trained with {name}={have!r}, not {want!r}: a run keeps its architecture, "
                             "precision, loss, batch, seed, EMA and R1; leave the option out to resume, or start a new "
                             "run folder")


# ---- starting from trained weights (fine-tuning) ----------------------------------------------

FINETUNE_STEPS = 3000  # default steps with --init-from: a few minutes of one core (README, "Fine-tuning")
FINETUNE_LR = 5e-5  # default rate with --init-from: half the paper's, so a small set nudges the weights


def _init_shapes(path: str | os.PathLike, ds: MotionDataset) -> tuple[str, dict]:
    """(kind, shapes) of the networks whose weights ``path`` brings: G's from a model file (D starts
    fresh, so its shape is the run's own), G's and D's from a checkpoint."""
    kind, meta = read_init(path)
    check_init_layout(path, kind, meta, ds)
    if kind == "checkpoint":
        src, keys = meta["config"], ARCHITECTURE_FIELDS
    else:  # a model file stores the generator's own GeneratorConfig
        g = meta["config"]
        src = {k: g[name] for k, (part, name) in ARCHITECTURE.items() if part == "generator" and name in g}
        keys = G_FIELDS
    return kind, {k: tuple(src[k]) if isinstance(src[k], list) else src[k] for k in keys if k in src}


def init_config(cfg: TrainConfig, path: str | os.PathLike, ds: MotionDataset) -> TrainConfig:
    """``cfg`` with the shapes of the networks whose weights ``path`` brings (checked against ``ds``):
    G's from a model file, G's and D's from a checkpoint."""
    _, shapes = _init_shapes(path, ds)
    return cfg.updated(shapes).resolved()


def check_init_config(path: str | os.PathLike, ds: MotionDataset, asked: dict) -> None:
    """Refuse stated shapes that the weights in ``path`` contradict (they would be overridden).

    ``asked``: the settings the user gave explicitly (None for those left out). A checkpoint brings its
    discriminator; a fresh one of other widths starts from the model file instead."""
    kind, shapes = _init_shapes(path, ds)
    for name, have in shapes.items():
        want = asked.get(name)
        want = tuple(want) if isinstance(want, list) else want
        if want is None or want == have:
            continue
        hint = ("start from the run's model.safetensors instead (G and EMA from it, a fresh D of the widths "
                "you ask for)" if name in D_FIELDS else "leave the option out: the weights fix the generator's shape")
        raise InputError(f"--init-from {path}: its {'discriminator' if name in D_FIELDS else 'generator'} has "
                         f"{name}={have!r}, not {want!r}; {hint}")


# ---- the step (Algorithm 1) ------------------------------------------------------------------


def train_step(st: State, cfg: TrainConfig, batch_fn, G=None, D=None) -> tuple[torch.Tensor, torch.Tensor]:
    """One generator update and ``cfg.d_steps`` discriminator updates. Returns (loss_d, loss_g) as
    0-d tensors on the models' device (the caller reads them when it needs the numbers)."""
    G, D = G or st.G, D or st.D
    B = batch_fn.batch
    device = next(st.G.parameters()).device
    amp = torch.autocast(device.type, dtype=torch.bfloat16) if cfg.bf16 else contextlib.nullcontext()
    for _ in range(cfg.d_steps):
        # (1) Update D: maximise log D(x) + log(1 - D(G(z)))   [wgan-gp: maximise D(x) - D(G(z)) - GP]
        real = batch_fn(st.gen)
        z = torch.randn(B, cfg.generator.latent_dim, generator=st.gen).to(device)
        with amp:
            with torch.no_grad():
                fake = G(z)
            d_real, d_fake = D(real).float(), D(fake).float()
        if cfg.loss == "sn":
            loss_d = F.softplus(-d_real).mean() + F.softplus(d_fake).mean()  # -log D(x) - log(1 - D(G(z)))
        else:
            loss_d = d_fake.mean() - d_real.mean() + cfg.gp_weight * gradient_penalty(D, real, fake.float(), st.gen)
        if cfg.r1_weight:
            loss_d = loss_d + 0.5 * cfg.r1_weight * r1_penalty(D, real)
        st.opt_d.zero_grad(set_to_none=True)
        loss_d.backward()
        st.opt_d.step()
    # (2) Update G: minimise -log D(G(z))   [wgan-gp: minimise -D(G(z))]
    z = torch.randn(B, cfg.generator.latent_dim, generator=st.gen).to(device)
    z_all = z
    if cfg.imle_weight:  # and pull each of a fresh batch of real windows' nearest clips toward it (IMLE)
        real = batch_fn(st.gen)
        refresh = cfg.imle_refresh or cfg.imle_pool
        if st.imle is None or (st.imle.size, st.imle.refresh) != (cfg.imle_pool, refresh):
            st.imle = LatentPool(cfg.imle_pool, refresh, cfg.generator.latent_dim)
        with amp:
            st.imle.update(st.G, st.gen, device)
        z_all = torch.cat([z, st.imle.nearest(real)])  # one forward below, as DDP wants
    with amp:
        out = G(z_all)
        clips = out[:B]
        d_gen = D(clips).float()
    loss_g = F.softplus(-d_gen).mean() if cfg.loss == "sn" else -d_gen.mean()
    total = loss_g
    if cfg.foot_weight:
        if st.foot is None:
            raise ValueError("cfg.foot_weight is set but the state has no foot-skating penalty (State.foot)")
        foot = st.foot(clips.float())
        total = total + cfg.foot_weight * foot
        st.last_foot = foot.detach()
    if cfg.diversity_weight:
        div = mode_seeking_loss(z, clips.float())
        total = total + cfg.diversity_weight * div
        st.last_diversity = div.detach()
    if cfg.imle_weight:
        pull = nearest_sample_loss(out[B:].float(), real)
        total = total + cfg.imle_weight * pull
        st.last_imle = pull.detach()
    st.opt_g.zero_grad(set_to_none=True)
    total.backward()
    st.opt_g.step()
    # (3) EMA of the generator weights
    if cfg.ema:
        with torch.no_grad():
            for pe, p in zip(st.G_ema.parameters(), st.G.parameters()):
                pe.lerp_(p.detach(), 1.0 - cfg.ema)
    return loss_d.detach(), loss_g.detach()


# ---- the loop ----------------------------------------------------------------------------------


def _start_state(ds: MotionDataset, cfg: TrainConfig, ckpt: Path, resume: bool, starting: bool, rank: int,
                 dev: torch.device) -> State:
    """Fresh networks, then the weights the run starts from (``--init-from``) or continues (its checkpoint)."""
    st = build_state(cfg, ds.spec.dim, ds.config.window, rank, dev)
    if starting:
        load_init(st, cfg.init_from)
    if resume and ckpt.exists():
        meta = checkpoint_meta(ckpt)  # its names, and its spec's scaling where it holds one (a same-named other set)
        theirs = ds.spec.from_dict(meta["spec"]) if meta.get("spec") else ds.spec  # a FeatureSpec, as ds.spec is
        if meta.get("layout", _layout(ds)) != _layout(ds) or not theirs.same_layout(ds.spec):
            raise InputError(f"{ckpt} was trained on another skeleton, channel layout or scaling than this dataset "
                             f"({len(ds.spec.names)} channels of {ds.spec.skeleton.names[:3]}...); resume with the "
                             "dataset the run was started on")
        load_checkpoint(ckpt, st)
        for opt, lr in ((st.opt_g, cfg.lr), (st.opt_d, cfg.lr_d or cfg.lr)):  # the config's rates (--lr on resume)
            for group in opt.param_groups:
                group["lr"] = lr
    elif resume:
        raise FileNotFoundError(f"--resume: no checkpoint at {ckpt}")
    return st


def _layout(ds: MotionDataset) -> dict:
    return {"skeleton": list(ds.spec.skeleton.names), "channels": ds.spec.names}


def _parallel(st: State, world: int, dev: torch.device) -> tuple:
    """G and D as the loop calls them: DDP-wrapped across ranks, else the state's own modules."""
    if world == 1:
        return st.G, st.D
    from torch.nn.parallel import DistributedDataParallel as DDP

    ids = [dev.index] if dev.type == "cuda" else None
    return DDP(st.G, device_ids=ids), DDP(st.D, broadcast_buffers=False, device_ids=ids)


class _RunFolder:
    """What rank 0 writes into the run folder: the checkpoint, the model file, train.log and previews."""

    def __init__(self, out: Path, ds: MotionDataset, cfg: TrainConfig, st: State, rank: int, extra: dict):
        self.out, self.ds, self.cfg, self.st, self.rank, self.extra = out, ds, cfg, st, rank, extra
        self.ckpt = out / "checkpoint.safetensors"
        self.log = (out / "train.log").open("a") if rank == 0 else None

    def save(self) -> None:
        st, cfg = self.st, self.cfg
        if self.rank == 0:
            save_checkpoint(self.ckpt, st, cfg, self.extra)
            save_model(self.out / "model.safetensors", ModelKind.DCMM, st.G_ema if cfg.ema else st.G, self.ds.spec,
                       {"steps": st.step, "train_config": cfg.to_dict(), "data_summary": data_summary(self.ds),
                        "ema": bool(cfg.ema)})

    def log_line(self, ld: float, lg: float, rate: float, dev: torch.device) -> None:
        if self.log:
            terms = {name: float(v) for name, v in (("loss_foot", self.st.last_foot),
                                                     ("loss_diversity", self.st.last_diversity),
                                                     ("loss_imle", self.st.last_imle)) if v is not None}
            self.log.write(json.dumps({"step": self.st.step, "loss_d": ld, "loss_g": lg, **terms, "steps_per_s": rate,
                                       "time": time.time(), "device": str(dev)}) + "\n")
            self.log.flush()

    def preview(self) -> None:
        if self.rank == 0 and self.cfg.preview_every and self.st.step % self.cfg.preview_every == 0:
            write_preview(self.out, self.st, self.ds)

    def close(self) -> None:
        if self.log:
            self.log.close()


def train(ds: MotionDataset, out: str | os.PathLike, cfg: TrainConfig, resume: bool = False,
          progress: bool = True, on_step=None, device: str = "cpu") -> State:
    """Train a DCMM GAN on ``ds`` into ``out`` (checkpoint.safetensors, model.safetensors, train.log)
    on ``device`` (``cpu``, ``cuda`` or ``auto``; under torchrun each rank takes its own GPU)."""
    cfg = cfg.resolved()
    ckpt = Path(out) / "checkpoint.safetensors"
    starting = cfg.init_from and not (resume and ckpt.exists())
    if starting:
        cfg = init_config(cfg, cfg.init_from, ds)  # the networks' shapes come from the weights
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rank, world = rank_and_world()
    if cfg.batch % world:
        raise InputError(f"batch {cfg.batch} does not split evenly over {world} ranks")
    if cfg.diversity_weight and cfg.batch // world < 2:
        raise InputError(f"the mode-seeking term compares pairs of clips: it needs at least 2 per rank, not "
                         f"batch {cfg.batch} over {world} ranks")
    dev = rank_device(device)
    if dev.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed shapes: let cuDNN pick its fastest kernels
    st = _start_state(ds, cfg, ckpt, resume, starting, rank, dev)
    if cfg.foot_weight:
        st.foot = FootSkating(ds.spec).to(dev)
    G, D = _parallel(st, world, dev)
    sampler = WindowSampler(ds, cfg.batch // world, device=dev)
    extra = {"data": ds.summary.get("files"), "windows_train": int(len(sampler.first)), "world": world,
             "layout": _layout(ds), "spec": ds.spec.to_dict()}  # the spec: a later --init-from checks the scaling
    folder = _RunFolder(out, ds, cfg, st, rank, extra)
    bar = tqdm(total=cfg.steps, initial=st.step, desc=f"train {cfg.loss}", disable=not progress or rank, unit="step")
    torch.set_flush_denormal(True)  # denormals made steps crawl on this CPU; undone in `finally`
    try:
        _loop(st, cfg, lambda: train_step(st, cfg, sampler, G, D), folder, bar, on_step, dev)
    finally:
        bar.close()
        folder.close()
        torch.set_flush_denormal(False)  # process-wide CPU state: give it back (hypothesis etc. need it)
    return st


def _kept(folder: _RunFolder) -> str:  # what an interrupted or diverged run leaves
    return f"the last checkpoint ({folder.ckpt}) is kept" if Path(folder.ckpt).exists() else "no checkpoint was written yet (--ckpt-every)"


def _loop(st: State, cfg: TrainConfig, step, folder: _RunFolder, bar, on_step, dev: torch.device) -> None:
    """Steps until ``cfg.steps``, logging, saving and previewing on their schedules; Ctrl-C saves at a
    step boundary (:class:`DeferredInterrupt`)."""
    t0, s0 = time.time(), st.step
    interrupt = DeferredInterrupt()
    in_step = False  # True while a step may have updated part of the state
    try:
        with interrupt:
            while st.step < cfg.steps:
                in_step = True
                ld, lg = (float(v) for v in step())
                st.step += 1
                in_step = False
                if not (math.isfinite(ld) and math.isfinite(lg)) or max(abs(ld), abs(lg)) > cfg.max_loss:
                    raise TrainingDiverged(f"step {st.step}: loss_d={ld:.4g}, loss_g={lg:.4g} is not finite or above "
                                           f"{cfg.max_loss:g}; {_kept(folder)}. "
                                           "Lower --lr or try --loss wgan-gp.")
                bar.update(1)
                if st.step % cfg.log_every == 0:
                    rate = (st.step - s0) / max(time.time() - t0, 1e-9)
                    st.history.append([st.step, ld, lg])
                    bar.set_postfix(loss_d=f"{ld:.3f}", loss_g=f"{lg:.3f}", steps_s=f"{rate:.1f}")
                    folder.log_line(ld, lg, rate, dev)
                if st.step % cfg.ckpt_every == 0 or st.step == cfg.steps:
                    folder.save()
                folder.preview()
                if on_step:
                    on_step(st)
                if interrupt.requested:
                    raise KeyboardInterrupt
    except KeyboardInterrupt:
        if in_step:  # a second Ctrl-C inside a step: the state is half-updated, keep the last checkpoint
            bar.write(f"interrupted inside step {st.step + 1}: not saved; {_kept(folder)}")
        else:
            folder.save()
            bar.write(f"interrupted at step {st.step}: checkpoint saved to {folder.ckpt}; continue with --resume")
