"""GAN training (paper Algorithm 1) with exact resume, EMA, bf16 autocast and DDP, on CPU or CUDA.

Reads top to bottom: config -> data -> models -> optimisers -> loop. Each block of the loop is
labelled with the objective it optimises. Checkpoints are safetensors (weights, Adam moments,
RNG states) plus JSON metadata, written atomically; ``resume=True`` continues bit-exactly.

The device is a run-time choice, not part of the configuration: a checkpoint written on the CPU
resumes on CUDA and back. All randomness (minibatch picks, latents, penalty mixes) is drawn from one
CPU ``torch.Generator`` and moved to the device, so a run's random stream is the same on every device.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import save_file
from tqdm import tqdm

from dcmm.data import MotionDataset
from dcmm.errors import DCMMError, InputError
from dcmm.io.files import atomic_path
from dcmm.modelfile import save_model
from dcmm.models import Discriminator, DiscriminatorConfig, Generator, GeneratorConfig, ModelKind, config_to_dict
from dcmm.windows import WindowSampler  # lives in the data layer; still importable from here


@dataclass
class TrainConfig:
    loss: str = "sn"  # "sn": paper's loss with spectral-norm D; "wgan-gp": Gulrajani et al. 2017
    steps: int = 100_000  # generator updates (paper: 1M)
    batch: int = 64  # minibatch M (paper), split across DDP ranks
    lr: float = 1e-4  # Adam learning rate (paper)
    betas: tuple[float, float] | None = None  # None: (0.5, 0.999) for sn, (0.0, 0.9) for wgan-gp
    d_steps: int | None = None  # D updates per G update; None: 1 for sn, 5 for wgan-gp
    gp_weight: float = 10.0  # WGAN-GP gradient penalty lambda
    r1_weight: float = 0.0  # optional R1 penalty on real data (Mescheder et al. 2018); 0 = off
    ema: float = 0.999  # EMA decay of the generator weights; 0 = off
    bf16: bool = False  # bf16 autocast, only when asked for: 22x slower than fp32 on AVX2 without AMX (measured)
    seed: int = 0  # seeds weights, minibatches and latents
    log_every: int = 100  # steps between log lines
    ckpt_every: int = 2000  # steps between checkpoints
    preview_every: int = 10_000  # steps between BVH/viewer previews and loss plots; 0 = off
    latent_dim: int = 50
    g_widths: tuple[int, ...] = (128, 128, 96, 96, 64)  # stages 1-5 (--g-widths); the wide run: 256 256 128 128 64
    g_kernel: int = 3  # temporal kernel of generator stages 2-6 (--g-kernel; the wide run: 5)
    d_widths: tuple[int, ...] = (64, 128, 128)  # discriminator stages (--d-widths)
    minibatch_std: bool = True
    max_loss: float = 1e4  # a loss above this (or NaN) stops training: diverged
    init_from: str | None = None  # model file (G, EMA; fresh D) or checkpoint (G, D, EMA) to start from: fine-tuning

    def resolved(self) -> "TrainConfig":
        c = TrainConfig(**asdict(self))
        wgan = self.loss == "wgan-gp"
        if self.loss not in ("sn", "wgan-gp"):
            raise InputError(f"loss must be 'sn' or 'wgan-gp', not {self.loss!r}")
        c.betas = tuple(self.betas) if self.betas else ((0.0, 0.9) if wgan else (0.5, 0.999))
        c.d_steps = self.d_steps or (5 if wgan else 1)
        for name in ("steps", "batch", "log_every", "ckpt_every"):
            if getattr(c, name) < 1:
                raise InputError(f"{name} must be at least 1, not {getattr(c, name)}")
        return c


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


G_FIELDS = ("latent_dim", "g_widths", "g_kernel")  # the generator's shape
D_FIELDS = ("d_widths", "minibatch_std")  # the discriminator's shape
ARCHITECTURE_FIELDS = (*G_FIELDS, *D_FIELDS)  # fixed for a run


def resolve_device(device: str = "cpu") -> torch.device:
    """``cpu``, ``cuda`` (``cuda:N``) or ``auto`` (CUDA when available) as a torch.device."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)  # raises for a name torch does not know
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r}: this machine has no CUDA device (or this torch build has no CUDA); "
                         "use --device cpu or auto")
    return dev


def build_state(cfg: TrainConfig, pose_dim: int, frames: int, rank: int = 0,
                device: torch.device | str = "cpu") -> State:
    torch.manual_seed(cfg.seed)  # weights are initialised on the CPU, then moved: the same on every device
    G = Generator(GeneratorConfig(latent_dim=cfg.latent_dim, frames=frames, pose_dim=pose_dim, widths=tuple(cfg.g_widths),
                                  kernel=cfg.g_kernel))
    D = Discriminator(DiscriminatorConfig(frames=frames, pose_dim=pose_dim, widths=tuple(cfg.d_widths),
                                          minibatch_std=cfg.minibatch_std))
    G_ema = Generator(G.cfg)
    G_ema.load_state_dict(G.state_dict())
    G_ema.requires_grad_(False)
    G, D, G_ema = G.to(device), D.to(device), G_ema.to(device)
    gen = torch.Generator().manual_seed(cfg.seed * 1000 + rank)
    return State(G, D, G_ema, torch.optim.Adam(G.parameters(), cfg.lr, betas=cfg.betas),
                 torch.optim.Adam(D.parameters(), cfg.lr, betas=cfg.betas), gen)


# ---- checkpoints -------------------------------------------------------------------------------


def _flat_opt(prefix: str, opt: torch.optim.Optimizer) -> tuple[dict, dict]:
    sd = opt.state_dict()
    tensors = {f"{prefix}.{i}.{k}": v for i, s in sd["state"].items() for k, v in s.items()}
    return tensors, {"param_groups": sd["param_groups"], "keys": {str(i): list(s) for i, s in sd["state"].items()}}


def _unflat_opt(prefix: str, tensors: dict, meta: dict) -> dict:
    state = {int(i): {k: tensors[f"{prefix}.{i}.{k}"] for k in keys} for i, keys in meta["keys"].items()}
    return {"state": state, "param_groups": meta["param_groups"]}


def save_checkpoint(path: Path, st: State, cfg: TrainConfig, extra: dict) -> None:
    tensors = {f"G.{k}": v for k, v in st.G.state_dict().items()}
    tensors |= {f"D.{k}": v for k, v in st.D.state_dict().items()}
    tensors |= {f"E.{k}": v for k, v in st.G_ema.state_dict().items()}
    og, og_meta = _flat_opt("optG", st.opt_g)
    od, od_meta = _flat_opt("optD", st.opt_d)
    tensors |= og | od
    tensors["rng.gen"] = st.gen.get_state()
    tensors["rng.torch"] = torch.get_rng_state()
    meta = {"step": st.step, "config": config_to_dict(cfg), "optG": og_meta, "optD": od_meta,
            "history": st.history, **extra}
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"dcmm_checkpoint": json.dumps(meta)})


def _checkpoint_meta(path: Path) -> dict:
    try:
        with safe_open(str(path), framework="pt") as f:
            return json.loads(f.metadata()["dcmm_checkpoint"])
    except Exception as e:  # safetensors raises several types for damaged files
        raise InputError(f"{path}: damaged or not a DCMM training checkpoint ({e})") from e


def checkpoint_step(path: str | os.PathLike) -> int:
    """The generator step a checkpoint was written at."""
    return int(_checkpoint_meta(Path(path))["step"])


def checkpoint_config(path: Path) -> TrainConfig:
    """The TrainConfig a checkpoint was written with (to resume with identical settings)."""
    meta = _checkpoint_meta(path)
    fields = TrainConfig.__dataclass_fields__
    return TrainConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in meta["config"].items() if k in fields})


def load_checkpoint(path: Path, st: State) -> dict:
    with safe_open(str(path), framework="pt") as f:
        meta = json.loads(f.metadata()["dcmm_checkpoint"])
        t = {k: f.get_tensor(k) for k in f.keys()}
    for prefix, net in (("G", st.G), ("D", st.D), ("E", st.G_ema)):
        net.load_state_dict({k[len(prefix) + 1:]: v for k, v in t.items() if k.startswith(prefix + ".")})
    st.opt_g.load_state_dict(_unflat_opt("optG", t, meta["optG"]))
    st.opt_d.load_state_dict(_unflat_opt("optD", t, meta["optD"]))
    st.gen.set_state(t["rng.gen"])
    torch.set_rng_state(t["rng.torch"])
    st.step, st.history = meta["step"], meta["history"]
    return meta


# ---- starting from trained weights (fine-tuning) ----------------------------------------------

FINETUNE_STEPS = 3000  # default steps with --init-from: a few minutes of one core (README, "Fine-tuning")
FINETUNE_LR = 5e-5  # default rate with --init-from: half the paper's, so a small set nudges the weights


def _init_kind(path: str | os.PathLike) -> tuple[str, dict]:
    """("model", model metadata) or ("checkpoint", checkpoint metadata) of an --init-from file."""
    from dcmm.modelfile import read_metadata

    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
    except Exception as e:  # safetensors raises several types for damaged files
        raise InputError(f"--init-from {path}: not readable as a model file or training checkpoint ({e})") from e
    if "dcmm_checkpoint" in header:
        return "checkpoint", json.loads(header["dcmm_checkpoint"])
    meta = read_metadata(path)
    if meta["kind"] != ModelKind.DCMM:
        raise InputError(f"--init-from {path}: a {meta['kind']} model; fine-tuning starts from a DCMM generator")
    return "model", meta


def _check_init_layout(path, kind: str, meta: dict, ds: MotionDataset) -> None:
    """Refuse weights made for another skeleton, channel layout, scaling or window length."""
    from dcmm.features import FeatureSpec, SkeletonMismatchError

    fix = f"prepare the data with `dcmm prepare ... --spec-from {path}` (its skeleton, channels and scaling)"
    spec = meta.get("spec")
    if spec is None:  # checkpoints written before they held their spec: names only
        layout = meta.get("layout", {})
        if layout.get("skeleton") != list(ds.spec.skeleton.names) or layout.get("channels") != ds.spec.names:
            raise SkeletonMismatchError(f"--init-from {path}: trained on another skeleton or channel layout than "
                                        f"this dataset ({ds.spec.dim} channels); {fix}")
    else:
        theirs = FeatureSpec.from_dict(spec)
        theirs.check_skeleton(ds.spec.skeleton, "the dataset")
        if not theirs.same_layout(ds.spec):
            raise SkeletonMismatchError(f"--init-from {path}: same skeleton, but the dataset's channels or scaling "
                                        f"differ ({ds.spec.dim} vs {theirs.dim} channels); {fix}")
    frames = meta["config"]["frames"] if kind == "model" else ds.config.window
    if frames != ds.config.window:
        raise InputError(f"--init-from {path}: the model makes {frames}-frame windows, the dataset has "
                         f"{ds.config.window}; {fix}")


def _init_shapes(path: str | os.PathLike, ds: MotionDataset) -> tuple[str, dict]:
    """(kind, shapes) of the networks whose weights ``path`` brings: G's from a model file (D starts
    fresh, so its shape is the run's own), G's and D's from a checkpoint."""
    kind, meta = _init_kind(path)
    _check_init_layout(path, kind, meta, ds)
    if kind == "checkpoint":
        src, keys = meta["config"], (*G_FIELDS, *D_FIELDS)
    else:
        g = meta["config"]
        src, keys = dict(latent_dim=g["latent_dim"], g_widths=g["widths"], g_kernel=g["kernel"]), G_FIELDS
    return kind, {k: tuple(src[k]) if isinstance(src[k], list) else src[k] for k in keys if k in src}


def init_config(cfg: TrainConfig, path: str | os.PathLike, ds: MotionDataset) -> TrainConfig:
    """``cfg`` with the shapes of the networks whose weights ``path`` brings (checked against ``ds``):
    G's from a model file, G's and D's from a checkpoint."""
    _, shapes = _init_shapes(path, ds)
    return TrainConfig(**(asdict(cfg) | shapes)).resolved()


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


def load_init(st: State, path: str | os.PathLike) -> None:
    """Weights from ``path`` into ``st``: a model file gives G and its EMA copy (D stays fresh), a
    checkpoint G, D and EMA. Optimiser moments and the step count start fresh."""
    kind, _ = _init_kind(path)
    with safe_open(str(path), framework="pt") as f:
        t = {k: f.get_tensor(k) for k in f.keys()}
    if kind == "model":
        st.G.load_state_dict(t)
        st.G_ema.load_state_dict(t)
        return
    for prefix, net in (("G", st.G), ("D", st.D), ("E", st.G_ema)):
        net.load_state_dict({k[len(prefix) + 1:]: v for k, v in t.items() if k.startswith(prefix + ".")})


# ---- losses (Algorithm 1) ----------------------------------------------------------------------


def _gradient_penalty(D, real, fake, gen):
    eps = torch.rand(real.shape[0], 1, 1, generator=gen).to(real.device)
    mix = (eps * real + (1 - eps) * fake).requires_grad_(True)
    (grad,) = torch.autograd.grad(D(mix).sum(), mix, create_graph=True)
    return ((grad.flatten(1).norm(dim=1) - 1) ** 2).mean()


def _r1_penalty(D, real):
    real = real.detach().requires_grad_(True)
    (grad,) = torch.autograd.grad(D(real).sum(), real, create_graph=True)
    return grad.pow(2).flatten(1).sum(1).mean()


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
        z = torch.randn(B, cfg.latent_dim, generator=st.gen).to(device)
        with amp:
            with torch.no_grad():
                fake = G(z)
            d_real, d_fake = D(real).float(), D(fake).float()
        if cfg.loss == "sn":
            loss_d = F.softplus(-d_real).mean() + F.softplus(d_fake).mean()  # -log D(x) - log(1 - D(G(z)))
        else:
            loss_d = d_fake.mean() - d_real.mean() + cfg.gp_weight * _gradient_penalty(D, real, fake.float(), st.gen)
        if cfg.r1_weight:
            loss_d = loss_d + 0.5 * cfg.r1_weight * _r1_penalty(D, real)
        st.opt_d.zero_grad(set_to_none=True)
        loss_d.backward()
        st.opt_d.step()
    # (2) Update G: minimise -log D(G(z))   [wgan-gp: minimise -D(G(z))]
    z = torch.randn(B, cfg.latent_dim, generator=st.gen).to(device)
    with amp:
        d_gen = D(G(z)).float()
    loss_g = F.softplus(-d_gen).mean() if cfg.loss == "sn" else -d_gen.mean()
    st.opt_g.zero_grad(set_to_none=True)
    loss_g.backward()
    st.opt_g.step()
    # (3) EMA of the generator weights
    if cfg.ema:
        with torch.no_grad():
            for pe, p in zip(st.G_ema.parameters(), st.G.parameters()):
                pe.lerp_(p.detach(), 1.0 - cfg.ema)
    return loss_d.detach(), loss_g.detach()


# ---- the loop ----------------------------------------------------------------------------------


def init_distributed(device: str = "cpu") -> bool:
    """Join the process group when launched by torchrun: NCCL for CUDA (one GPU per rank, by
    LOCAL_RANK), gloo for the CPU."""
    import torch.distributed as dist

    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or dist.is_initialized():
        return dist.is_available() and dist.is_initialized()
    if resolve_device(device).type == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group(backend="nccl")
    else:
        dist.init_process_group(backend="gloo")
    return True


def rank_device(device: str = "cpu") -> torch.device:
    """This process's device: under torchrun with CUDA, the GPU of its LOCAL_RANK."""
    dev = resolve_device(device)
    if dev.type == "cuda" and dev.index is None and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return dev


def check_resume_config(ckpt: Path, stored: TrainConfig, asked: dict) -> None:
    """Refuse a resume whose requested architecture or precision differs from the checkpoint's.

    ``asked``: the settings the user gave explicitly (None for those left out)."""
    for name in (*ARCHITECTURE_FIELDS, "bf16", "loss"):
        want = asked.get(name)
        if want is None:
            continue
        have = getattr(stored, name)
        if (tuple(want) if isinstance(want, (list, tuple)) else want) != (tuple(have) if isinstance(have, (list, tuple)) else have):
            raise InputError(f"{ckpt} was trained with {name}={have!r}, not {want!r}: a run keeps its architecture "
                             "and precision; leave the option out to resume, or start a new run folder")


def _dist():
    import torch.distributed as dist

    return (dist.get_rank(), dist.get_world_size()) if dist.is_available() and dist.is_initialized() else (0, 1)


class _DeferredInterrupt:
    """Ctrl-C during a step takes effect after it: the first SIGINT only sets ``requested`` (the loop
    then saves a consistent checkpoint at the step boundary); a second one interrupts at once, and
    the loop then keeps the last checkpoint instead of saving a half-updated state. Outside the main
    thread (where Python delivers no signals) it does nothing."""

    def __init__(self):
        self.requested = False
        self._old = None

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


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
    rank, world = _dist()
    if cfg.batch % world:
        raise InputError(f"batch {cfg.batch} does not split evenly over {world} ranks")
    dev = rank_device(device)
    if dev.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed shapes: let cuDNN pick its fastest kernels
    st = build_state(cfg, ds.spec.dim, ds.config.window, rank, dev)
    if starting:
        load_init(st, cfg.init_from)
    layout = {"skeleton": list(ds.spec.skeleton.names), "channels": ds.spec.names}
    if resume and ckpt.exists():
        if _checkpoint_meta(ckpt).get("layout", layout) != layout:
            raise InputError(f"{ckpt} was trained on another skeleton or channel layout than this dataset "
                             f"({len(ds.spec.names)} channels of {ds.spec.skeleton.names[:3]}...); resume with the "
                             "dataset the run was started on")
        load_checkpoint(ckpt, st)
    elif resume:
        raise FileNotFoundError(f"--resume: no checkpoint at {ckpt}")
    G, D = st.G, st.D
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        ids = [dev.index] if dev.type == "cuda" else None
        G, D = DDP(st.G, device_ids=ids), DDP(st.D, broadcast_buffers=False, device_ids=ids)
    sampler = WindowSampler(ds, cfg.batch // world, device=dev)
    log = (out / "train.log").open("a") if rank == 0 else None
    extra = {"data": ds.summary.get("files"), "windows_train": int(len(sampler.first)), "world": world,
             "layout": layout, "spec": ds.spec.to_dict()}  # the spec: a later --init-from checks the scaling

    def save():
        if rank == 0:
            save_checkpoint(ckpt, st, cfg, extra)
            save_model(out / "model.safetensors", ModelKind.DCMM, st.G_ema if cfg.ema else st.G, ds.spec,
                       {"steps": st.step, "train_config": config_to_dict(cfg), "data_summary": _short_summary(ds),
                        "ema": bool(cfg.ema)})

    bar = tqdm(total=cfg.steps, initial=st.step, desc=f"train {cfg.loss}", disable=not progress or rank, unit="step")
    t0, s0 = time.time(), st.step
    torch.set_flush_denormal(True)  # denormals made steps crawl on this CPU; undone in `finally`
    interrupt = _DeferredInterrupt()
    in_step = False  # True while a step may have updated part of the state
    try:
        with interrupt:
            while st.step < cfg.steps:
                in_step = True
                ld, lg = (float(v) for v in train_step(st, cfg, sampler, G, D))
                st.step += 1
                in_step = False
                if not (math.isfinite(ld) and math.isfinite(lg)) or max(abs(ld), abs(lg)) > cfg.max_loss:
                    raise TrainingDiverged(f"step {st.step}: loss_d={ld:.4g}, loss_g={lg:.4g} is not finite or above "
                                           f"{cfg.max_loss:g}; the last good checkpoint ({ckpt}) is kept. Lower --lr "
                                           "or try --loss wgan-gp.")
                bar.update(1)
                if st.step % cfg.log_every == 0:
                    rate = (st.step - s0) / max(time.time() - t0, 1e-9)
                    st.history.append([st.step, ld, lg])
                    bar.set_postfix(loss_d=f"{ld:.3f}", loss_g=f"{lg:.3f}", steps_s=f"{rate:.1f}")
                    if log:
                        log.write(json.dumps({"step": st.step, "loss_d": ld, "loss_g": lg, "steps_per_s": rate,
                                              "time": time.time(), "device": str(dev)}) + "\n")
                        log.flush()
                if st.step % cfg.ckpt_every == 0 or st.step == cfg.steps:
                    save()
                if rank == 0 and cfg.preview_every and st.step % cfg.preview_every == 0:
                    write_preview(out, st, ds)
                if on_step:
                    on_step(st)
                if interrupt.requested:
                    raise KeyboardInterrupt
    except KeyboardInterrupt:
        if in_step:  # a second Ctrl-C inside a step: the state is half-updated, keep the last checkpoint
            bar.write(f"interrupted inside step {st.step + 1}: not saved; the last checkpoint ({ckpt}) is kept")
        else:
            save()
            bar.write(f"interrupted at step {st.step}: checkpoint saved to {ckpt}; continue with --resume")
    finally:
        bar.close()
        if log:
            log.close()
        torch.set_flush_denormal(False)  # process-wide CPU state: give it back (hypothesis etc. need it)
    return st


def _short_summary(ds: MotionDataset) -> dict:
    s = ds.summary
    keys = ("files", "files_test", "windows", "windows_train", "windows_test", "pose_dims", "dropped_channels")
    return {k: s[k] for k in keys if k in s} | {"config": asdict(ds.config), "test_files": s.get("test_files", [])}


def write_preview(out: Path, st: State, ds: MotionDataset, n: int = 4) -> None:
    """Loss plot and fixed-seed samples of the EMA generator as BVH plus a viewer page."""
    from dcmm.generate import sample_latents, write_clips

    plot_losses(st.history, out / "losses.png")
    z = sample_latents(n, st.G_ema.cfg.latent_dim, seed=1234)
    with torch.no_grad():
        x = st.G_ema(z).numpy()
    write_clips(ds.spec, x, out / "preview" / f"step{st.step:07d}", prefix="sample")


def plot_losses(history: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    h = np.asarray(history)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(h[:, 0], h[:, 1], label="loss D")
    ax.plot(h[:, 0], h[:, 2], label="loss G")
    ax.set_xlabel("generator step")
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
