"""The training's nearest-sample pull (IMLE, ``dcmm train --imle-weight``): its search finds the latent
whose clip is nearest to each real window, its gradient draws that clip toward the window, and a
short run with it leaves the real windows nearer to the generator's clips than the same run without.
A pool kept across updates (``--imle-refresh``) redraws only its oldest latents at each update."""
from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from dcmm.errors import InputError
from dcmm.losses import LatentPool, nearest_latents, nearest_sample_loss
from dcmm.train import MAX_IMLE_POOL, TrainConfig, build_state, checkpoint_config, train_step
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


class CountingG:
    """A fixed linear generator that counts the latents it renders."""

    def __init__(self, seed=0, latent=6):
        self.W = torch.randn(latent, 30 * 4, generator=torch.Generator().manual_seed(seed))
        self.rendered = 0

    def __call__(self, z):
        self.rendered += len(z)
        return (z @ self.W).reshape(-1, 30, 4)


def test_a_kept_pool_redraws_its_oldest_latents_and_renders_only_those():
    G, gen = CountingG(), torch.Generator().manual_seed(2)
    pool = LatentPool(64, 16, 6)
    pool.update(G, gen, "cpu")  # empty: filled whole, in chunks
    assert G.rendered == 64
    first = pool.z.clone()
    pool.update(G, gen, "cpu")
    assert G.rendered == 80  # one refresh, not the pool
    changed = (pool.z != first).any(1)
    assert changed[:16].all() and not changed[16:].any()  # the oldest quarter, nothing else
    for _ in range(3):
        pool.update(G, gen, "cpu")
    assert (pool.z != first).any(1).all() and pool.next == 0  # after size / refresh updates: all anew
    assert torch.allclose(pool.clips, G(pool.z).flatten(1))  # each clip is its latent's


def test_a_kept_pool_picks_the_nearest_of_all_its_latents():
    G, gen = CountingG(seed=3), torch.Generator().manual_seed(4)
    pool = LatentPool(256, 32, 6)
    for _ in range(9):
        pool.update(G, gen, "cpu")
    real = G(pool.z[torch.tensor([3, 100, 255])]) + 0.01 * torch.randn(3, 30, 4, generator=gen)
    assert torch.equal(pool.nearest(real), nearest_latents(G, real, pool.z))
    assert torch.equal(pool.nearest(real), pool.z[torch.tensor([3, 100, 255])])


def test_a_pool_refreshed_whole_draws_what_a_fresh_pool_draws():
    G = CountingG(seed=5)
    real = torch.randn(4, 30, 4, generator=torch.Generator().manual_seed(6))
    a, b = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    pool = LatentPool(32, 32, 6)
    for _ in range(2):  # each update: the pool of a fresh draw, as ``--imle-refresh 0`` trains with
        pool.update(G, a, "cpu")
        assert torch.equal(pool.nearest(real), nearest_latents(G, real, torch.randn(32, 6, generator=b)))


def test_a_run_keeps_its_pool_across_updates_and_rebuilds_it_when_its_size_changes(ds):
    cfg = TrainConfig(steps=3, batch=8, imle_weight=1.0, imle_pool=32, imle_refresh=8, **SMALL).resolved()
    st = build_state(cfg, ds.spec.dim, ds.config.window)
    sampler = WindowSampler(ds, cfg.batch)
    train_step(st, cfg, sampler)
    pool = st.imle
    train_step(st, cfg, sampler)
    assert st.imle is pool and pool.next == 8  # kept: the second update refreshed its first eight
    train_step(st, replace(cfg, imle_pool=16), sampler)
    assert st.imle is not pool and st.imle.size == 16 and st.imle.refresh == 8


@pytest.mark.parametrize("refresh", [-1, 33])
def test_a_refresh_beyond_the_pool_is_refused(refresh):
    with pytest.raises(InputError, match="imle_refresh"):
        TrainConfig(imle_weight=1.0, imle_pool=32, imle_refresh=refresh).resolved()


def test_the_cli_records_a_kept_pool_and_a_resume_switches_it(ds, tmp_path):
    from dcmm.cli import main

    data = tmp_path / "ds.safetensors"
    ds.save(data)
    run = tmp_path / "run"
    base = ["train", "--data", str(data), "--out", str(run), "--preview-every", "0", "--imle-weight", "1"]
    small = ["--g-widths", "16", "16", "8", "8", "8", "--d-widths", "8", "8"]
    assert main(base + ["--steps", "3", "--imle-pool", "64", "--imle-refresh", "16"] + small) == 0
    cfg = checkpoint_config(run / "checkpoint.safetensors")
    assert (cfg.imle_pool, cfg.imle_refresh) == (64, 16)
    assert main(base + ["--resume", "--steps", "5", "--imle-refresh", "0"]) == 0  # back to a fresh pool per update
    cfg = checkpoint_config(run / "checkpoint.safetensors")
    assert (cfg.imle_pool, cfg.imle_refresh) == (64, 0)
    assert main(base + ["--resume", "--steps", "6", "--imle-refresh", "65"]) != 0  # beyond the pool: refused
