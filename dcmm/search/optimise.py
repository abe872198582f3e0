"""The optimisers of the key-pose search, each on a :class:`~dcmm.search.objective.KeyObjective`:

- :func:`screen_starts`: the K best of many random latents, evaluated as one generator batch;
- :func:`cma_search`: K CMA-ES runs (Hansen & Ostermeier 1996, the ``cma`` package) whose
  populations go through the generator as one batch per generation (the paper's optimiser, K = 1);
- :func:`adam_on_latent`: Adam on z through the differentiable generator, from one or more starts;
- :func:`adam_on_detail`: with z found, Adam on an offset ``d`` of the generator's stage-4 feature
  map (``Generator.forward(z, detail=d)``), minimising the objective plus ``detail_weight * mean(d^2)``
  plus ``detail_accel`` times the mean squared change of the clip's acceleration against G(z). The
  50-dim latent fixes the motion; the detail code (96 x 30 with the defaults) lets the last two stages
  meet the keys more closely than any z can, and the penalty keeps it small.

``callback(iteration, best_error) -> bool`` is called after every generation or Adam step; True stops
the optimiser with the best found so far.
"""
from __future__ import annotations

import contextlib
import math

import numpy as np
import torch

from dcmm.models import project_latent
from dcmm.search.adam import Adam
from dcmm.search.config import SearchConfig
from dcmm.search.objective import KeyObjective


def screen_starts(obj: KeyObjective, screen: int, starts: int, rng: np.random.Generator) -> np.ndarray:
    """(K, N) starting latents: the K = ``starts`` best of ``screen`` random latents (one batch), or K
    random latents when screening is off (``screen`` = 0)."""
    z = torch.tensor(rng.standard_normal((max(screen, starts), obj.N)), dtype=torch.float32)
    if obj.G.spherical:  # DCMM latents live on the sphere; baseline codes do not
        z = project_latent(z)
    if screen:
        with torch.no_grad():
            total = obj(z)[1]
        z = z[torch.argsort(total)[:starts]]
    return z[:starts].numpy().astype(np.float64)


def cma_search(obj: KeyObjective, cfg: SearchConfig, rng: np.random.Generator, callback=None):
    """``cfg.cma_runs`` CMA-ES runs whose populations go through the generator as one batch.
    Returns the best latent (N,), the generations run, the latents evaluated and the best error after
    each generation."""
    import cma  # here: importing it (and scipy.stats with it) costs ~1.5 s that the default method never needs

    K = cfg.cma_runs
    starts = screen_starts(obj, cfg.screen, K, rng) if cfg.screen else [rng.standard_normal(obj.N) for _ in range(K)]
    es = [cma.CMAEvolutionStrategy(x0, cfg.sigma,
                                   {"popsize": cfg.popsize, "maxiter": cfg.generations,
                                    "seed": int(rng.integers(1, 2**31)), "verbose": -9, "CMA_diagonal": cfg.diagonal})
          for x0 in starts]
    best = (math.inf, None)
    history, it, evals = [], 0, cfg.screen
    while it < cfg.generations:
        live = [e for e in es if not e.stop()]
        if not live:
            break
        asked = [np.asarray(e.ask()) for e in live]  # K x (P, N)
        z = torch.tensor(np.concatenate(asked), dtype=torch.float32)  # (K * P, N)
        with torch.no_grad():
            err, total, _, _ = obj(z)
        err, total = err.numpy(), total.numpy()
        evals += len(z)
        for i, (e, X) in enumerate(zip(live, asked)):
            e.tell(list(X), total[i * cfg.popsize:(i + 1) * cfg.popsize].tolist())
        j = int(np.argmin(err))
        if err[j] < best[0]:
            best = (float(err[j]), z[j].numpy().astype(np.float64))
        history.append(best[0])
        it += 1
        if best[0] < cfg.tol or (callback is not None and callback(it, best[0])) or stagnated(history, cfg):
            break
    return best[1], it, evals, history


def stagnated(history: list[float], cfg: SearchConfig) -> bool:
    """True once the best error improved by less than ``min_improvement`` (relative) over the last
    ``patience`` iterations: the search has converged even though the tolerance was not reached."""
    if not cfg.patience or len(history) <= cfg.patience:
        return False
    return history[-1] > (1.0 - cfg.min_improvement) * history[-1 - cfg.patience]


@contextlib.contextmanager
def weights_frozen(G):
    """Gradients w.r.t. the search variables only: skipping weight gradients makes an Adam step ~30 %
    cheaper. The weights' ``requires_grad`` is given back afterwards."""
    params = [p for p in G.parameters() if p.requires_grad] if isinstance(G, torch.nn.Module) else []
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


def adam_on_latent(obj: KeyObjective, z0: np.ndarray, steps: int, lr: float, tol: float, callback=None,
                   it0: int = 0):
    """Adam on z through the differentiable generator (hard min over frames, as the objective).

    ``z0`` (N,) or (B, N): B starts optimised together. Returns the best latent (N,), its error
    and the number of steps taken (each one evaluation of all B latents).
    """
    z = torch.tensor(np.atleast_2d(z0), dtype=torch.float32, requires_grad=True)  # (B, N)
    opt = Adam([z], lr=lr)
    best_err, best_z = math.inf, None
    taken = 0
    with weights_frozen(obj.G):
        for taken in range(1, steps + 1):
            err, total, _, _ = obj(z)
            e = err.detach()
            j = int(torch.argmin(e))
            if float(e[j]) < best_err:
                best_err, best_z = float(e[j]), z[j].detach().numpy().astype(np.float64)
            if best_err < tol or (callback is not None and callback(it0 + taken, best_err)):
                break
            opt.zero_grad()
            total.sum().backward()
            opt.step()
    return best_z, best_err, taken


def adam_on_detail(obj: KeyObjective, z: np.ndarray, cfg: SearchConfig, callback=None, it0: int = 0):
    """Adam on a detail code d (C, T) for the fixed latent ``z``: the objective of G(z, detail=d)
    plus ``detail_weight * mean(d^2)`` plus ``detail_accel`` times the mean squared change of the
    clip's frame-to-frame acceleration against G(z) (so that meeting a key does not add a jolt).
    Returns the best code by that whole loss (None when that is the zero code: z alone was best),
    its key objective and the steps taken."""
    G = obj.G
    zt = torch.tensor(z[None], dtype=torch.float32)  # (1, N)
    d = torch.zeros(1, *G.detail_shape, requires_grad=True)  # (1, C, T)
    opt = Adam([d], lr=cfg.detail_lr)
    with torch.no_grad():
        acc0 = torch.diff(G(zt), n=2, dim=1)  # (1, T - 2, D)
    best_loss, best_err, best_d, taken = math.inf, math.inf, None, 0
    with weights_frozen(G):
        for taken in range(1, cfg.detail_steps + 1):
            err, _, clips, _ = obj(zt, detail=d)
            loss = err[0] + cfg.detail_weight * d.pow(2).mean()
            if cfg.detail_accel:
                loss = loss + cfg.detail_accel * (torch.diff(clips, n=2, dim=1) - acc0).pow(2).mean()
            if float(loss.detach()) < best_loss:  # the best by the whole objective, penalties included
                best_loss, best_err, best_d = float(loss.detach()), float(err[0].detach()), d.detach()[0].numpy().copy()
            if best_err < cfg.tol or (callback is not None and callback(it0 + taken, best_err)):
                break
            opt.zero_grad()
            loss.backward()
            opt.step()
    return (best_d if np.any(best_d) else None), best_err, taken
