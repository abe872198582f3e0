"""The training's nearest-sample pull (IMLE, ``dcmm train --imle-weight``): its search finds the latent
whose clip is nearest to each real window, its gradient draws that clip toward the window, and a
short run with it leaves the real windows nearer to the generator's clips than the same run without."""
from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from dcmm.errors import InputError
from dcmm.losses import nearest_latents, nearest_sample_loss
from dcmm.train import MAX_IMLE_POOL, TrainConfig, build_state, train_step
from dcmm.windows import WindowSampler
from tests.test_train import SMALL
from tests.tinydata import tiny_dataset


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("tiny"))


def test_the_search_returns_each_windows_own_latent():
    g = torch.Generator().manual_seed(0)
    W = torch.randn(6, 30 * 4, generator=g)
    G = lambda z: (z @ W).reshape(-1, 30, 4)  # noqa: E731 - a generator whose clips are far apart
    pool = torch.randn(64, 6, generator=g)
    picks = torch.tensor([5, 17, 17, 40, 63])
    real = G(pool[picks]) + 0.01 * torch.randn(5, 30, 4, generator=g)
    assert torch.equal(nearest_latents(G, real, pool), pool[picks])


def test_the_pull_draws_the_clip_toward_its_window():
    g = torch.Generator().manual_seed(1)
    real, near = torch.rand(3, 30, 4, generator=g), torch.rand(3, 30, 4, generator=g).requires_grad_(True)
    loss = nearest_sample_loss(near, real)
    assert loss.item() == pytest.approx(float((near.detach() - real).pow(2).mean()))
    loss.backward()
    with torch.no_grad():
        assert (near - 10 * near.grad - real).norm() < (near - real).norm()


def _nearest_distance(st, sampler, cfg, n_real=64, n_clips=512) -> float:
    """Mean distance from real windows to their nearest clip of the generator's (fixed draws)."""
    g = torch.Generator().manual_seed(123)
    real = torch.cat([sampler(g) for _ in range(n_real // sampler.batch)])
    with torch.no_grad():
        clips = st.G(torch.randn(n_clips, cfg.generator.latent_dim, generator=g))
    return float(torch.cdist(real.flatten(1), clips.flatten(1)).min(1).values.mean())


def test_a_run_with_the_pull_covers_the_real_windows_better(ds):
    torch.manual_seed(0)
    base = TrainConfig(steps=40, batch=16, lr=1e-3, imle_pool=64, **SMALL).resolved()
    distances = {}
    for weight in (0.0, 50.0):
        cfg = replace(base, imle_weight=weight)
        st = build_state(cfg, ds.spec.dim, ds.config.window)
        sampler = WindowSampler(ds, cfg.batch)
        for _ in range(cfg.steps):
            train_step(st, cfg, sampler)
        distances[weight] = _nearest_distance(st, sampler, cfg)
        assert (st.last_imle is not None) == bool(weight)  # the term is computed only when asked for
    assert distances[50.0] < 0.92 * distances[0.0]  # measured 0.83-0.86 over seeds 0-2


@pytest.mark.parametrize("pool", [0, MAX_IMLE_POOL + 1])
def test_an_empty_or_oversized_pool_is_refused(pool):
    with pytest.raises(InputError, match="imle_pool"):
        TrainConfig(imle_weight=1.0, imle_pool=pool).resolved()
