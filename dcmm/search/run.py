"""The key-pose search (paper 4.2, with this package's extensions): :func:`search_keys`, the one entry
point the CLI, the editor, the evaluation and the benchmarks call, and its :class:`SearchResult`.

A search finds a latent z (CMA-ES, or Adam from screened starts; then optionally refined by Adam),
then optionally a detail code for it (:mod:`dcmm.search.optimise`), and reports the clip, where each
key landed and how close it came.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from dcmm.errors import InputError
from dcmm.features import FeatureSpec
from dcmm.models import Decoder, project_latent
from dcmm.search.config import SearchConfig, method_config
from dcmm.search.keys import Key
from dcmm.search.objective import KeyObjective, channel_weights, pose_error_deg
from dcmm.search.optimise import adam_on_detail, adam_on_latent, cma_search, screen_starts


@dataclass
class SearchResult:
    z: np.ndarray  # (N,) projected onto the latent sphere
    clip: np.ndarray  # (T, D) normalised
    error: float  # objective without the prior
    key_frames: list[int]  # frame where each key landed
    key_errors_deg: list[float]  # per pose key: mean absolute joint-angle error in degrees (NaN: position key)
    key_errors_cm: list[float]  # per joint-position key: distance to the target in cm (NaN: pose key)
    iterations: int  # CMA-ES generations plus Adam steps (refinement or gradient-only search)
    evaluations: int  # latents sent through the generator
    seconds: float
    history: list[float] = field(default_factory=list)
    detail: np.ndarray | None = None  # (C, T) stage-4 detail code (detail refinement), else None
    raw_norm: float = float("nan")  # |z| as the search left it, before the projection onto the sphere

    def to_json(self) -> dict:
        return {"error": self.error, "key_frames": self.key_frames, "key_errors_deg": self.key_errors_deg,
                "key_errors_cm": self.key_errors_cm,
                "iterations": self.iterations, "evaluations": self.evaluations, "seconds": self.seconds,
                "latent_norm": float(np.linalg.norm(self.z)), "latent_norm_raw": self.raw_norm,
                "detail_rms": None if self.detail is None else float(np.sqrt(np.mean(self.detail ** 2)))}


class _Stop:
    """The user's ``callback(iteration, best_error) -> bool`` and the time limit (``max_seconds``, 0:
    none), remembered: once either asked to stop, no later stage of the search runs."""

    def __init__(self, callback, max_seconds: float = 0.0):
        self.callback, self.stopped = callback, False
        self.deadline = time.perf_counter() + max_seconds if max_seconds > 0 else math.inf

    def __call__(self, iteration: int, best_error: float) -> bool:
        self.stopped = (self.stopped or time.perf_counter() > self.deadline
                        or (self.callback is not None and bool(self.callback(iteration, best_error))))
        return self.stopped


def search_keys(decoder: Decoder, spec: FeatureSpec, keys: list[Key], config: SearchConfig | None = None,
                callback=None) -> SearchResult:
    """Find the latent whose clip contains the key poses (paper 4.2, with this package's extensions).

    ``config``: the search's settings (default: the default method, :func:`method_config`).
    ``callback(iteration, best_error) -> bool``, if given, is called after every CMA-ES generation
    and Adam step; returning True stops the search early with the best latent found so far (no later
    stage runs after that).

    Threads: the search runs at the process's torch thread count and never changes it. That count is
    process-wide, so a search that set (and restored) it would race with every other search or
    request running in the server's threads; it is set once per process instead: by the command line
    (``--threads``, default 1: torch's default threading measured 5x slower here), by ``dcmm serve``
    before its workers start, or by a library caller (``torch.set_num_threads``).
    """
    cfg = config if config is not None else method_config()
    cfg.check(decoder)
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    obj = KeyObjective(decoder, keys, channel_weights(spec, cfg.weighting), cfg.prior, spec, cfg.position_weight,
                       cfg.ordered)
    stop = _Stop(callback, cfg.max_seconds)
    z, it, evals, history = _find_latent(obj, cfg, rng, stop)
    if z is None:  # every objective value overflowed: no latent was ever better than +inf
        raise InputError("no latent gave a finite key error: the keys' targets or weights are too large to "
                         "measure in float32 (a position of about 1e18 cm, or --position-weight near 1e38)")
    detail = None
    if cfg.detail_steps and not stop.stopped:
        detail, _, steps = adam_on_detail(obj, z, cfg, stop, it)
        it, evals = it + steps, evals + steps
    return _result(obj, spec, keys, z, it, evals, time.perf_counter() - t0, history, detail)


def _find_latent(obj: KeyObjective, cfg: SearchConfig, rng: np.random.Generator, stop: _Stop):
    """z (N,), iterations, evaluations and the CMA-ES history: Adam from screened starts, or CMA-ES
    then (unless stopped or already within the tolerance) Adam refinement, kept where it is better."""
    if cfg.gradient_steps:
        starts = screen_starts(obj, cfg.screen, cfg.gradient_starts, rng)
        z, _, it = adam_on_latent(obj, starts, cfg.gradient_steps, cfg.refine_lr, cfg.tol, stop)
        return z, it, it * cfg.gradient_starts + cfg.screen, []
    z, it, evals, history = cma_search(obj, cfg, rng, stop)
    if cfg.refine_steps and not stop.stopped:
        with torch.no_grad():
            before = float(obj(torch.tensor(z[None], dtype=torch.float32))[0])
        if before >= cfg.tol:
            z2, e2, steps = adam_on_latent(obj, z, cfg.refine_steps, cfg.refine_lr, cfg.tol, stop, it)
            it, evals = it + steps, evals + steps
            if e2 < before:
                z = z2
    return z, it, evals, history


def _result(obj: KeyObjective, spec: FeatureSpec, keys: list[Key], z: np.ndarray, it: int, evals: int,
            seconds: float, history: list[float], detail: np.ndarray | None = None) -> SearchResult:
    zt = torch.tensor(z[None], dtype=torch.float32)  # (1, N)
    with torch.no_grad():
        err, _, clips, d = obj(zt, detail=None if detail is None else torch.tensor(detail))
    frames = obj.landing(d)[1][0].tolist()
    clip = clips[0].numpy()
    key_deg, key_cm = [], []
    for i, (k, f) in enumerate(zip(keys, frames)):
        if k.pose is None:  # joint-position key: d holds position_weight * cm
            key_deg.append(float("nan"))
            key_cm.append(float(d[0, i, f]) / obj.position_weight)
            continue
        key_deg.append(pose_error_deg(spec, clip[f], k.pose, k.mask))
        key_cm.append(float("nan"))
    # DCMM latents live on the sphere |z| = sqrt(N); other decoders (Motion Manifold codes) do not.
    zp = (project_latent(zt) if obj.G.spherical else zt)[0].numpy().astype(np.float64)
    return SearchResult(z=zp, clip=clip, error=float(err[0]), key_frames=frames, key_errors_deg=key_deg,
                        key_errors_cm=key_cm, iterations=it, evaluations=evals, seconds=seconds, history=history,
                        detail=detail, raw_norm=float(np.linalg.norm(z)))
