"""Minibatches of training windows as torch tensors: the data layer's hand-off to training loops
(:mod:`dcmm.train` for the GAN, :mod:`dcmm.baselines` for the Motion Manifold autoencoder)."""
from __future__ import annotations

import numpy as np
import torch

from dcmm.data import MotionDataset
from dcmm.errors import InputError


class WindowSampler:
    """Draws minibatches of training windows ``(B, T, D)`` with an explicit torch.Generator."""

    def __init__(self, ds: MotionDataset, batch: int, split: str = "train", device: torch.device | str = "cpu"):
        self.frames = torch.from_numpy(np.ascontiguousarray(ds.frames)).to(device)  # (N, D), on the device
        ids = ds.window_indices(split)
        if not len(ids):
            raise InputError(f"the dataset has no {split} windows ({ds.summary.get('files')} files, all shorter than "
                             f"one {ds.config.window}-frame window or held out): give longer takes, or prepare with "
                             "--split none")
        self.first = torch.from_numpy(ds.frame_index(ids)[:, 0])  # (W,)
        self.offsets = torch.arange(ds.config.window)
        self.batch = batch

    def __call__(self, gen: torch.Generator) -> torch.Tensor:
        pick = torch.randint(len(self.first), (self.batch,), generator=gen)  # drawn on the CPU generator
        rows = (self.first[pick][:, None] + self.offsets).to(self.frames.device)  # (B, T)
        return self.frames[rows]  # (B, T, D)
