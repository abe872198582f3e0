"""The evaluation suite's motion feature extractor: a classifier of the dataset's content and style.

The Frechet distance needs a feature space that knows what motions look like and is independent of
the model being judged (FID uses an ImageNet classifier; motion generation work uses an action
classifier). :class:`dcmm.models.MotionEncoder` is trained here, on real TRAIN windows only, to
predict each window's content (walk, run, wave-left-hand, ...) and style (normal, elderly, ...)
from the file-name labels (``dcmm.data.parse_name``); its 64-d penultimate layer is the feature.
Cross-entropy on both heads, Adam 1e-3, batch 64; held-out accuracy on the test split is stored in
the model file so that the report can show how well the features separate motions.

    dcmm train --model motion-encoder --data dataset.safetensors --out runs/encoder
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from dcmm.data import MotionDataset, parse_name
from dcmm.io.files import atomic_write_text
from dcmm.modelfile import save_model
from dcmm.models import ModelKind, MotionEncoder, MotionEncoderConfig


@dataclass
class EncoderTrainConfig:
    steps: int = 3_000  # minibatch updates
    batch: int = 64
    lr: float = 1e-3
    seed: int = 0
    log_every: int = 100


def window_labels(ds: MotionDataset) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
    """(content id per window, style id per window, content names, style names)."""
    names = [parse_name(f) for f in ds.files]
    contents = sorted({c for c, _ in names})
    styles = sorted({s for _, s in names})
    file_of_window = ds.arrays["seq_file"][ds.arrays["win_seq"]]
    c = np.array([contents.index(names[f][0]) for f in range(len(names))])[file_of_window]
    s = np.array([styles.index(names[f][1]) for f in range(len(names))])[file_of_window]
    return c, s, contents, styles


@torch.no_grad()
def embed(enc: MotionEncoder, clips: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """(N, embed) features of normalised clips (N, T, D)."""
    enc.eval()
    x = torch.as_tensor(np.asarray(clips), dtype=torch.float32)
    return torch.cat([enc.features(x[i:i + chunk]) for i in range(0, len(x), chunk)]).numpy()


@torch.no_grad()
def accuracy(enc: MotionEncoder, ds: MotionDataset, split: str, limit: int = 5000, seed: int = 0) -> dict:
    c, s, _, _ = window_labels(ds)
    ids = ds.window_indices(split)
    ids = np.sort(np.random.default_rng(seed).permutation(ids)[:limit])
    enc.eval()
    pc, ps = enc(torch.from_numpy(ds.windows(ids)))
    return {"content": float((pc.argmax(1).numpy() == c[ids]).mean()),
            "style": float((ps.argmax(1).numpy() == s[ids]).mean()), "windows": int(len(ids))}


def train_motion_encoder(ds: MotionDataset, out: str | os.PathLike, cfg: EncoderTrainConfig | None = None,
                         progress: bool = True) -> MotionEncoder:
    """Train on the train split; writes OUT/model.safetensors (with test accuracy) and OUT/train.log."""
    cfg = EncoderTrainConfig() if cfg is None else cfg
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    content, style, contents, styles = window_labels(ds)
    enc = MotionEncoder(MotionEncoderConfig(frames=ds.config.window, pose_dim=ds.spec.dim,
                                            n_content=len(contents), n_style=len(styles)))
    opt = torch.optim.Adam(enc.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    train_ids = torch.from_numpy(ds.window_indices("train"))
    frames = torch.from_numpy(np.ascontiguousarray(ds.frames))
    first = torch.from_numpy(ds.frame_index(train_ids.numpy())[:, 0])
    offsets = torch.arange(ds.config.window)
    yc, ys = torch.from_numpy(content), torch.from_numpy(style)
    t0 = time.time()
    enc.train()
    with (out / "train.log").open("a") as log:
        for step in tqdm(range(1, cfg.steps + 1), desc="train motion-encoder", unit="step", disable=not progress):
            pick = torch.randint(len(train_ids), (cfg.batch,), generator=gen)
            x = frames[first[pick][:, None] + offsets]  # (B, T, D)
            w = train_ids[pick]
            lc, ls = enc(x)
            loss = F.cross_entropy(lc, yc[w]) + F.cross_entropy(ls, ys[w])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if step % cfg.log_every == 0:
                log.write(json.dumps({"step": step, "loss": loss.item(), "time": time.time()}) + "\n")
    enc.eval()
    info = {"steps": cfg.steps, "train_config": asdict(cfg), "contents": contents, "styles": styles,
            "test_accuracy": accuracy(enc, ds, "test"), "train_accuracy": accuracy(enc, ds, "train"),
            "seconds": time.time() - t0}
    save_model(out / "model.safetensors", ModelKind.MOTION_ENCODER, enc, ds.spec, info)
    atomic_write_text(out / "accuracy.json", json.dumps(info, indent=1))
    return enc
