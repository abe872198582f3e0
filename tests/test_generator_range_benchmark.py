"""benchmarks/generator_range.py: fitting one latent per target window."""
from __future__ import annotations

import numpy as np
import torch

from benchmarks.generator_range import fit_latents


class _Linear(torch.nn.Module):
    """A stand-in generator: a fixed linear map from 3 latent dimensions to (2, 2) windows."""

    def __init__(self):
        super().__init__()
        self.W = torch.nn.Parameter(torch.tensor(np.random.default_rng(1).standard_normal((3, 4)), dtype=torch.float32),
                                    requires_grad=False)

    def forward(self, z):
        return (z @ self.W).reshape(len(z), 2, 2)


def test_windows_inside_the_range_are_fitted_and_the_best_latent_is_returned():
    G = _Linear()
    z_true = torch.tensor([[1.0, -0.5, 0.25], [0.0, 2.0, -1.0]])
    targets = G(z_true).numpy()
    best, z, seen = fit_latents(G, targets, np.zeros((2, 3), np.float32), steps=3000, lr=0.05, report=(10, 3000))
    assert best.max() < 1e-2 and np.allclose(z, z_true.numpy(), atol=2e-2)
    assert (seen[3000] <= seen[10]).all()  # best so far never grows
    with torch.no_grad():  # the returned distance is that of the returned latent
        np.testing.assert_allclose(np.sqrt(((G(torch.as_tensor(z)).numpy() - targets) ** 2).sum(axis=(1, 2))), best, atol=1e-5)


def test_a_window_outside_the_range_keeps_its_distance_to_the_range():
    G = _Linear()
    # the range of a 3-dim latent in 4 dims misses one direction: the orthogonal complement
    W = G.W.detach().numpy()
    normal = np.linalg.svd(W.T)[0][:, -1]
    target = (3.0 * normal).reshape(1, 2, 2).astype(np.float32)
    best, _, _ = fit_latents(G, target, np.zeros((1, 3), np.float32), steps=2000, lr=0.05)
    assert abs(best[0] - 3.0) < 1e-3
