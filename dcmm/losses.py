"""The terms of the training losses beyond the paper's adversarial one (``dcmm.train.train_step``):
the WGAN-GP gradient penalty (Gulrajani et al. 2017), the R1 penalty (Mescheder et al. 2018) and the
mode-seeking term (Mao et al. 2019) and the nearest-sample pull of IMLE (Li & Malik 2018). The
foot-skating penalty has its own module (``dcmm.footskate``)."""
from __future__ import annotations

import torch


def gradient_penalty(D, real, fake, gen):
    """WGAN-GP: (|grad D| - 1)^2 at random mixes of real and generated windows."""
    eps = torch.rand(real.shape[0], 1, 1, generator=gen).to(real.device)
    mix = (eps * real + (1 - eps) * fake).requires_grad_(True)
    (grad,) = torch.autograd.grad(D(mix).sum(), mix, create_graph=True)
    return ((grad.flatten(1).norm(dim=1) - 1) ** 2).mean()


def mode_seeking_loss(z: torch.Tensor, clips: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """The mode-seeking term of Mao et al. 2019 (MSGAN), pair by pair: the batch's first half against
    its second, mean over pairs of |z1 - z2| / |G(z1) - G(z2)| (mean absolute differences). It is
    large where two latents far apart give nearly the same clip, so minimising it pulls
    near-duplicates apart (the birthday test's support) more than it spreads the clips already apart."""
    h = z.shape[0] // 2
    d_clip = (clips[:h] - clips[h:2 * h]).abs().flatten(1).mean(1)
    d_z = (z[:h] - z[h:2 * h]).abs().mean(1)
    return (d_z / (d_clip + eps)).mean()


def r1_penalty(D, real):
    """R1: |grad D|^2 at real windows (the caller halves and weights it)."""
    real = real.detach().requires_grad_(True)
    (grad,) = torch.autograd.grad(D(real).sum(), real, create_graph=True)
    return grad.pow(2).flatten(1).sum(1).mean()


@torch.no_grad()
def nearest_latents(G, real: torch.Tensor, z_pool: torch.Tensor) -> torch.Tensor:
    """IMLE (Li & Malik 2018), its search: for each real window, the latent of ``z_pool`` whose clip
    is nearest to it (Euclidean over the whole window, the distance that coverage counts in)."""
    return z_pool[_nearest_index(real, G(z_pool).float().flatten(1))]


def _nearest_index(real: torch.Tensor, clips: torch.Tensor) -> torch.Tensor:
    """(len(real),) index of the row of ``clips`` (M, T * D) nearest to each real window."""
    return torch.cdist(real.flatten(1).float(), clips).argmin(1)


def nearest_sample_loss(near: torch.Tensor, real: torch.Tensor) -> torch.Tensor:
    """IMLE, its pull: mean squared difference between each real window and the clip of its nearest
    latent (:func:`nearest_latents`). Every real window gets a clip drawn toward it, so the generator
    is pushed to cover the windows the adversarial loss lets it drop (mode dropping)."""
    return (near - real).pow(2).mean()


class LatentPool:
    """IMLE's search pool kept across generator updates: ``size`` latents and their clips, of which
    ``refresh`` (the oldest) are drawn afresh and rendered by the current generator at each update
    (:meth:`update`). A large pool finds nearer clips (a real window's nearest of 256 fresh clips lies 4.52
    window units away, of 4,096 kept 3.79; coverage counts within 3.1; ``benchmarks/imle_step.py``) for
    the cost of rendering ``refresh``; the
    clips it picks by were rendered up to ``size / refresh`` updates ago, and the pull re-renders the
    picked latents with the current weights. ``refresh == size``: a fresh pool every update, the
    draws of :func:`nearest_latents` over ``torch.randn(size, ...)``. The pool is not checkpointed: a
    resumed run fills it anew with the weights it resumes with."""

    def __init__(self, size: int, refresh: int, latent_dim: int):
        if not 1 <= refresh <= size:
            raise ValueError(f"refresh must be between 1 and the pool's size {size}, not {refresh}")
        self.size, self.refresh, self.latent_dim = size, refresh, latent_dim
        self.z: torch.Tensor | None = None  # (size, latent_dim)
        self.clips: torch.Tensor | None = None  # (size, T * D), the rendered clips, flattened
        self.next = 0  # the oldest entry: where the next refresh starts

    @torch.no_grad()
    def update(self, G, gen: torch.Generator, device: torch.device | str) -> None:
        """Draw and render the ``refresh`` oldest entries anew (the whole pool, in chunks, when empty)."""
        if self.z is None or self.refresh == self.size:
            self.z = torch.randn(self.size, self.latent_dim, generator=gen).to(device)
            self.clips = torch.cat([G(c).float().flatten(1) for c in self.z.split(self.refresh)])
            return
        idx = (self.next + torch.arange(self.refresh, device=self.z.device)) % self.size
        self.z[idx] = torch.randn(self.refresh, self.latent_dim, generator=gen).to(device)
        self.clips[idx] = G(self.z[idx]).float().flatten(1)
        self.next = (self.next + self.refresh) % self.size

    @torch.no_grad()
    def nearest(self, real: torch.Tensor) -> torch.Tensor:
        """For each real window, the pool's latent whose clip is nearest to it (as :func:`nearest_latents`)."""
        return self.z[_nearest_index(real, self.clips)]
