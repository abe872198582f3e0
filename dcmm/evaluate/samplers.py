"""``sample(n, seed) -> (n, T, D)`` clips of the model being judged and of the Motion Manifold
baseline (Holden et al. 2016), for the quality and support sections."""
from __future__ import annotations

import numpy as np
import torch

from dcmm.data import MotionDataset
from dcmm.errors import InputError
from dcmm.generate import generate, sample_latents
from dcmm.models import ModelKind


def manifold_sampler(mm, ds: MotionDataset, fit_windows: int = 4000, seed: int = 0):
    """Sampling from the Motion Manifold baseline: a per-dimension Gaussian fitted to its codes of
    training windows, decoded. Returns ``sample(n, seed) -> (n, T, D)`` clipped to [-1, 1]."""
    ids = ds.window_indices("train")
    ids = np.sort(np.random.default_rng(seed).permutation(ids)[:fit_windows])
    with torch.no_grad():
        codes = mm.eval().encode(torch.from_numpy(ds.windows(ids)))  # (W, H, L)
    mean, std = codes.mean(0), codes.std(0)

    def sample(n: int, s: int) -> np.ndarray:
        g = torch.Generator().manual_seed(int(s))
        c = (mean + std * torch.randn((n,) + tuple(mean.shape), generator=g)).clamp_min(0.0)  # codes are ReLU'd
        with torch.no_grad():
            return mm.decode_code(c).clamp(-1.0, 1.0).numpy()

    return sample


def model_sampler(m, ds: MotionDataset):
    """``sample(n, seed) -> clips`` for a loaded model of any kind that generates."""
    if m.kind is ModelKind.DCMM:
        return lambda n, s: generate(m.net, sample_latents(n, m.latent_dim, s))
    if m.kind is ModelKind.MOTION_MANIFOLD:
        return manifold_sampler(m.net, ds)
    raise InputError(f"a {m.kind} model does not generate motion")
