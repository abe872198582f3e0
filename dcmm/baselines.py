"""The Motion Manifold baseline (Holden et al. 2016, the paper's comparison): training and a search view.

The autoencoder (:class:`dcmm.models.MotionManifold`) is trained on the same windows and features as
DCMM with the published loss, mean squared reconstruction error + 0.01 mean |W|. Their setting was
Adam lr 1e-5, batch 1, 100 epochs; on a CPU we use batch 16, lr 1e-3 and 6,000 updates
(``MMTrainConfig``): its width-25 convolutions make an update of 64 windows cost 0.34 s on one core
(batch 16: 0.08 s), so the run takes minutes, not days. Its 3840-dim hidden code (256 channels x 15
frames for a 30-frame window) is searched for key poses with the same CMA-ES code as DCMM through
:class:`ManifoldDecoder`, which looks like a generator: code (B, 3840) -> clip (B, T, D).
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from dcmm.data import MotionDataset
from dcmm.io.files import atomic_write_text
from dcmm.modelfile import save_model
from dcmm.models import ModelKind, MotionManifold, MotionManifoldConfig
from dcmm.windows import WindowSampler


@dataclass
class MMTrainConfig:
    steps: int = 6_000  # minibatch updates (about 96k windows; the loss has flattened by then)
    batch: int = 16  # windows per update (the published model used 1); 12 updates/s on one core
    lr: float = 1e-3  # Adam learning rate (published: 1e-5 with batch 1)
    seed: int = 0
    log_every: int = 100
    ckpt_every: int = 1000


def train_motion_manifold(ds: MotionDataset, out: str | os.PathLike, cfg: MMTrainConfig | None = None,
                          resume: bool = False, progress: bool = True) -> MotionManifold:
    """Train the autoencoder on the train split; writes OUT/model.safetensors and OUT/train.log."""
    cfg = MMTrainConfig() if cfg is None else cfg
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    net = MotionManifold(MotionManifoldConfig(frames=ds.config.window, pose_dim=ds.spec.dim))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    step = 0
    model_path = out / "model.safetensors"
    if resume and not model_path.exists():
        raise FileNotFoundError(f"--resume: no model at {model_path}")
    if resume:
        from dcmm.modelfile import load_model

        net.load_state_dict(load_model(model_path).net.state_dict())
        step = int(json.loads((out / "state.json").read_text())["step"])
        gen.manual_seed(cfg.seed + step)  # a fresh, reproducible stream after resuming
    sampler = WindowSampler(ds, cfg.batch)
    net.train()
    bar = tqdm(total=cfg.steps, initial=step, desc="train motion-manifold", unit="step", disable=not progress)
    with (out / "train.log").open("a") as log:
        while step < cfg.steps:
            x = sampler(gen)  # (B, T, D)
            loss_rec = (net(x) - x).pow(2).mean()  # mean squared reconstruction error
            loss = loss_rec + net.l1_penalty()  # + 0.01 mean |W| (published loss)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            bar.update(1)
            if step % cfg.log_every == 0:
                log.write(json.dumps({"step": step, "mse": loss_rec.item(), "loss": loss.item(), "time": time.time()}) + "\n")
                bar.set_postfix(mse=f"{loss_rec.item():.4f}")
            if step % cfg.ckpt_every == 0 or step == cfg.steps:
                _save(net, ds, out, step, cfg)
    bar.close()
    return net.eval()


def _save(net: MotionManifold, ds: MotionDataset, out: Path, step: int, cfg: MMTrainConfig) -> None:
    was = net.training
    net.eval()
    save_model(out / "model.safetensors", ModelKind.MOTION_MANIFOLD, net, ds.spec, {"steps": step, "train_config": asdict(cfg)})
    atomic_write_text(out / "state.json", json.dumps({"step": step}))
    net.train(was)
