"""benchmarks/fitted_prior.py: sampling from latents fitted to training windows."""
from __future__ import annotations

import math

import numpy as np
import torch

from benchmarks.fitted_prior import fitted_anchors, prior_latents
from dcmm.generate import generate, sample_latents
from dcmm.models import Generator, GeneratorConfig, project_latent


def test_tau_zero_draws_the_anchors_and_negative_tau_is_the_uniform_prior():
    anchors = project_latent(torch.randn(5, 8))
    z = prior_latents(anchors, 40, 0.0, seed=3, latent_dim=8)
    assert torch.allclose(z.norm(dim=1), torch.full((40,), math.sqrt(8)), atol=1e-5)
    assert all(torch.isclose(anchors, row, atol=1e-5).all(dim=1).any() for row in z)  # every latent is an anchor
    assert torch.equal(prior_latents(anchors, 7, -1.0, seed=3, latent_dim=8), sample_latents(7, 8, 3))
    noisy = prior_latents(anchors, 40, 0.5, seed=3, latent_dim=8)
    assert not any(torch.isclose(anchors, row, atol=1e-3).all(dim=1).any() for row in noisy)
    assert torch.allclose(noisy.norm(dim=1), torch.full((40,), math.sqrt(8)), atol=1e-5)
    assert torch.equal(noisy, prior_latents(anchors, 40, 0.5, seed=3, latent_dim=8))  # reproducible


def test_fitting_brings_each_anchor_nearer_its_window():
    torch.manual_seed(0)
    G = Generator(GeneratorConfig(latent_dim=6, pose_dim=5, widths=(16, 16, 8, 8, 8))).eval().requires_grad_(False)
    windows = generate(G, sample_latents(4, 6, 11)) + 0.01 * np.random.default_rng(0).standard_normal((4, 30, 5)).astype(np.float32)
    z, start, fitted = fitted_anchors(G, windows, samples=50, steps=200, lr=0.05, seed=1)
    assert z.shape == (4, 6) and (fitted <= start + 1e-6).all() and fitted.mean() < start.mean()
