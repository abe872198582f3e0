"""Editing in the latent space (paper section 4): key-pose search, interpolation, transition.

Key-pose generation (paper eq. in 4.2):
    z* = argmin_z  sum_k  min_f || W (G_f(z) - P_k) ||
searched with CMA-ES (Hansen & Ostermeier 1996, the ``cma`` package). ``W`` weights channels:
``weighting="normalised"`` is the paper's plain norm in the [-1, 1] feature space;
``weighting="degrees"`` scales each channel by its degrees per normalised unit, so that the error is
an RMS joint-angle error in degrees, the same for a channel that moves 3 degrees or 240.
Beyond the paper: timed keys (key k at frame f_k), partial keys (a channel mask), batched restarts
(K CMA-ES runs evaluated as one generator batch), gradient refinement of z, a prior term
``prior * (|z| - sqrt(N))^2`` that keeps z near the sphere where the generator was trained, and
detail refinement: with z found, Adam on an offset ``d`` of the generator's stage-4 feature map
(``Generator.forward(z, detail=d)``), minimising the objective plus ``detail_weight * mean(d^2)``
plus ``detail_accel`` times the mean squared change of the clip's acceleration against G(z).
The 50-dim latent fixes the motion; the detail code (96 x 30 with the defaults) lets the last two
stages meet the keys more closely than any z can, and the penalty keeps it small (the README and
benchmarks/keypose.py measure key error, realism and smoothness with and without it).

Interpolation and transition (paper 4.3): spherical interpolation of latents,
    z(s) = sin((1 - s) theta) / sin(theta) z0 + sin(s theta) / sin(theta) z1,  s = (t - 1) / (T - 1).
"""
from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from dcmm.errors import InputError
from dcmm.features import FeatureSpec
from dcmm.models import project_latent


@dataclass
class Key:
    """One key: a pose (normalised pose vector, channels that count) or a joint position, and an
    optional frame. A joint-position key has ``pose=None``, ``joint`` and ``position`` (cm, in the
    generated clip's own frame: root starting at x = z = 0 facing heading 0)."""

    pose: np.ndarray | None  # (D,) normalised pose vector; None for a joint-position key
    mask: np.ndarray | None = None  # (D,) 0/1 or weights: partial keys; None = all channels
    frame: int | None = None  # timed key: must appear at this frame of the clip; None = any frame
    label: str = ""
    joint: str | None = None  # joint-position key: the joint's name
    position: np.ndarray | None = None  # joint-position key: target world position (3,)
    joints: list[str] | None = None  # partial key: the joints it pins (None: all, or those of ``mask``)
    local_rot: np.ndarray | None = None  # (J, 4) the source frame's local quaternions: the exact target of
    #                                      the warp (dcmm.warp), dropped channels included; None: decode ``pose``
    local_pos: np.ndarray | None = None  # (J, 3) the source frame's local translations (root height)
    group: str | None = None  # keys of one group (one source frame) may land on one frame when ordered


@dataclass
class SearchConfig:
    popsize: int = 10  # CMA-ES population (paper: 10)
    sigma: float = 1.0  # initial step size (paper: 1.0)
    max_iter: int = 1000  # iteration cap (paper: 1000): CMA-ES generations, Adam steps with gradient_only, detail steps
    patience: int = 0  # > 0: stop when the best error improved < min_improvement over this many iterations
    min_improvement: float = 0.01  # relative improvement that counts as progress (with patience)
    tol: float = 0.01  # stop once the objective falls below this (paper: about 0.01)
    restarts: int = 1  # K independent CMA-ES runs evaluated as one batch; the best wins
    refine_steps: int = 0  # Adam steps of gradient refinement on z after CMA-ES (0 = off)
    refine_lr: float = 0.02
    gradient_only: int = 0  # > 0: skip CMA-ES, run this many Adam steps from K starts
    detail_steps: int = 0  # > 0: Adam steps on a stage-4 detail code after z is found (0 = off)
    detail_weight: float = 200.0  # weight of mean(detail^2): larger keeps the result closer to G(z)
    detail_lr: float = 0.05
    detail_accel: float = 100.0  # weight of mean((accel(G(z, d)) - accel(G(z)))^2): keeps the edit as smooth as G(z)
    screen: int = 0  # > 0: draw this many random latents as one batch; the K best are the starts
    diagonal: bool = False  # CMA-ES with a diagonal covariance (scales to the 3840-dim baseline code)
    weighting: str = "normalised"  # "normalised" (paper) or "degrees"
    prior: float = 1e-3  # weight of (|z| - sqrt(N))^2
    position_weight: float = 0.05  # objective units per cm of a joint-position key (20 cm ~ 1)
    ordered: bool = True  # free keys land at non-decreasing frames in the order given (False: the paper's any frames)
    seed: int = 0
    threads: int = 1  # torch threads during the search (default threading measured 5x slower)

    @property
    def budget(self) -> int:
        """The most iterations a search with these settings reports (CMA-ES generations or Adam steps
        on z, then refinement and detail steps)."""
        first = min(self.gradient_only, self.max_iter) if self.gradient_only else self.max_iter + self.refine_steps
        return first + min(self.detail_steps, self.max_iter)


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


# Named search methods (benchmarks/keypose.py measures each; README has the table). "precise" is the
# default: in under a second it meets keys closer than retrieval from the training set, with realism
# and smoothness of "fast" (which met them better than the paper's single CMA-ES run in 1/7 its time).
METHODS: dict[str, dict] = {
    "fast": dict(screen=512, gradient_only=100, restarts=4, refine_lr=0.05),  # screened starts + Adam
    "paper": dict(),  # one CMA-ES run: population 10, sigma 1, up to 1000 iterations
    "restarts": dict(restarts=4),  # 4 CMA-ES runs, one generator batch per generation
    "refine": dict(refine_steps=100),  # CMA-ES, then 100 Adam steps
    "gradient": dict(gradient_only=300, restarts=4),  # Adam alone from 4 random starts
    "precise": dict(screen=512, gradient_only=60, restarts=4, refine_lr=0.05, detail_steps=60),  # fast + detail
}
DEFAULT_METHOD = "precise"


def method_config(method: str = DEFAULT_METHOD, **overrides) -> "SearchConfig":
    """The SearchConfig of a named method, with explicit settings on top."""
    if method not in METHODS:
        raise InputError(f"unknown search method {method!r}; choose from {sorted(METHODS)}")
    return SearchConfig(**(METHODS[method] | overrides))


def channel_weights(spec: FeatureSpec, weighting: str) -> np.ndarray:
    """(D,) weights W of the objective."""
    if weighting == "normalised":
        return np.ones(spec.dim)
    if weighting == "degrees":
        # Degrees (angles) or cm (root velocity, height) per normalised unit; / sqrt(D) makes the
        # norm an RMS over channels, so the objective reads as an RMS error in degrees.
        return spec.channel_scale() / math.sqrt(spec.dim)
    raise InputError(f"weighting must be 'normalised' or 'degrees', not {weighting!r}")


class KeyObjective:
    """Batched objective over latents: sum_k min_f || W m_k (G_f(z) - P_k) || (+ prior)."""

    def __init__(self, G: torch.nn.Module, keys: list[Key], weights: np.ndarray, prior: float,
                 spec: FeatureSpec | None = None, position_weight: float = 0.05, ordered: bool = False):
        if not keys:
            raise InputError("give at least one key pose")
        D = len(weights)
        T = G.cfg.frames
        for k in keys:
            if k.pose is None:
                if k.joint is None or np.shape(k.position) != (3,):
                    raise InputError(f"key {k.label!r}: a joint-position key needs a joint and an (x, y, z) position")
                if spec is not None and k.joint not in spec.skeleton.names:
                    raise InputError(f"key {k.label!r}: no joint {k.joint!r}; joints are {spec.skeleton.names}")
            elif np.shape(k.pose) != (D,):
                raise InputError(f"key {k.label!r} has {np.size(k.pose)} values; the model's poses have {D}")
            if k.mask is not None and np.shape(k.mask) != (D,):
                raise InputError(f"key {k.label!r}: its mask has {np.size(k.mask)} values; the model's poses have {D}")
            if k.frame is not None and not 0 <= k.frame < T:
                raise InputError(f"key {k.label!r}: frame {k.frame} is outside the clip (0..{T - 1})")
        # The prior keeps z near DCMM's latent sphere; codes of other decoders (the Motion Manifold
        # baseline) have no sphere, so it does not apply to them.
        self.G, self.N = G, G.cfg.latent_dim
        self.prior = prior if getattr(G, "spherical", True) else 0.0
        self.pose_keys = [i for i, k in enumerate(keys) if k.pose is not None]
        self.pos_keys = [i for i, k in enumerate(keys) if k.pose is None]
        poses = [keys[i].pose for i in self.pose_keys] or [np.zeros(D)]
        self.P = torch.tensor(np.stack(poses), dtype=torch.float32)  # (Kp, D)
        masks = np.stack([np.ones(D) if keys[i].mask is None else keys[i].mask for i in self.pose_keys] or [np.ones(D)])
        self.W = torch.tensor(masks * weights, dtype=torch.float32)  # (Kp, D)
        if self.pos_keys:
            if spec is None:
                raise ValueError("joint-position keys need the model's feature spec")
            from dcmm.features_torch import PositionDecoder

            self.decoder = PositionDecoder(spec)
            self.pos_joints = [spec.skeleton.index(keys[i].joint) for i in self.pos_keys]
            # Timed position keys need forward kinematics at their own frames only (much cheaper).
            pos_frames = [keys[i].frame for i in self.pos_keys]
            self.pos_frames = None if None in pos_frames else sorted(set(pos_frames))
            self.pos_slot = None if self.pos_frames is None else [self.pos_frames.index(f) for f in pos_frames]
            self.targets = torch.tensor(np.stack([keys[i].position for i in self.pos_keys]), dtype=torch.float32)
            self.position_weight = position_weight
        self.timed = [k.frame for k in keys]
        self.frame_mask = torch.zeros(len(keys), T)  # (K, T): +inf where a timed key may not land
        for i, f in enumerate(self.timed):
            if f is not None:
                self.frame_mask[i] = float("inf")
                self.frame_mask[i, f] = 0.0
        # Ordered keys: the free keys land at non-decreasing frames in the order given (equal only for
        # keys of one group, e.g. one source frame); timed keys keep their own frames, exempt.
        self.ordered = ordered
        self.free = [i for i, k in enumerate(keys) if k.frame is None]
        self.tie = free_key_ties(keys)
        if ordered:
            check_key_order(keys, T)

    def landing(self, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, K) distance of each key at its landing frame and (B, K) those frames: the nearest frame
        per key (the paper), or with ``ordered`` the best frames f_1 <= f_2 <= ... of the free keys
        in their order (timed keys at their frames)."""
        if not (self.ordered and len(self.free) > 1):
            best = d.min(dim=-1)
            return best.values, best.indices
        with torch.no_grad():  # the frames are discrete: no autograd graph through the programme (2 ms a step)
            frames = d.argmin(dim=-1)
            free_d, frames[:, self.free] = ordered_landing(d[:, self.free], self.tie)
        per_key = d.gather(2, frames[:, :, None])[:, :, 0]  # (B, K), differentiable
        infeasible = torch.isinf(free_d).any(dim=-1, keepdim=True)
        return torch.where(infeasible, torch.full_like(per_key, float("inf")), per_key), frames

    def distances(self, clips: torch.Tensor) -> torch.Tensor:
        """(B, K, T) weighted distance of every frame to every key (poses, then joint positions)."""
        B, T, _ = clips.shape
        d = clips.new_zeros(B, len(self.timed), T)
        if self.pose_keys:
            diff = clips[:, None, :, :] - self.P[None, :, None, :]  # (B, Kp, T, D)
            d[:, self.pose_keys] = (diff * self.W[None, :, None, :]).pow(2).sum(-1).clamp_min(1e-12).sqrt()
        if self.pos_keys:
            pos = self.decoder(clips, self.pos_frames, self.pos_joints)  # (B, T or F, Kq, 3)
            dist = (pos - self.targets[None, None]).pow(2).sum(-1).clamp_min(1e-12).sqrt()  # (B, T or F, Kq)
            if self.pos_frames is None:
                d[:, self.pos_keys] = self.position_weight * dist.transpose(1, 2)
            else:  # each timed key's distance at its frame (the frame mask makes the other frames +inf)
                at = dist[:, self.pos_slot, torch.arange(len(self.pos_keys))]  # (B, Kq)
                frames = torch.tensor([self.timed[i] for i in self.pos_keys])
                d[:, torch.tensor(self.pos_keys), frames] = self.position_weight * at
        return d + self.frame_mask

    def __call__(self, z: torch.Tensor, detail: torch.Tensor | None = None):
        clips = self.G(z) if detail is None else self.G(z, detail=detail)  # (B, T, D)
        d = self.distances(clips)
        per_key = self.landing(d)[0]  # (B, K)
        err = per_key.sum(-1)  # (B,)
        prior = self.prior * (z.norm(dim=-1) - math.sqrt(self.N)) ** 2
        return err, err + prior, clips, d


def free_key_ties(keys: list[Key]) -> list[bool]:
    """For the free keys (no frame), in order: whether each may land on the previous one's frame
    (both of one group, e.g. one source frame)."""
    free = [k for k in keys if k.frame is None]
    return [m > 0 and k.group is not None and k.group == free[m - 1].group for m, k in enumerate(free)]


def check_key_order(keys: list[Key], frames: int) -> None:
    """InputError unless the free keys can land at increasing frames of 0..frames-1 in the order
    given (keys of one group may share one), as an ordered search needs; timed keys are exempt."""
    free = [k for k in keys if k.frame is None]
    if len(free) > 1 and not torch.isfinite(ordered_landing(torch.zeros(1, len(free), frames),
                                                            free_key_ties(keys))[0].sum()):
        raise InputError(f"ordered keys need {len(free)} increasing frames of 0..{frames - 1} (keys of one "
                         "source frame may share one): these keys cannot appear in the order given; give "
                         "fewer keys or search in any order (--any-order)")


def ordered_landing(d: torch.Tensor, tie: list[bool] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """For distances d (B, K, T) of K keys to T frames: the frames f_1 <= ... <= f_K minimising
    sum_k d[k, f_k] (dynamic programming over prefix minima, exact), where f_{k-1} = f_k is allowed
    only when ``tie[k]`` (key k may share key k-1's frame: one source frame; default: never), as
    (B, K) distances at those frames (+inf everywhere when no such assignment exists) and (B, K) frames."""
    B, K, T = d.shape
    tie = tie or [False] * K
    inf = d.new_full((B, 1), float("inf"))
    acc, back = d[:, 0], []  # acc[b, f]: best total of keys 0..k with key k at frame f
    for k in range(1, K):
        best, where = torch.cummin(acc, dim=-1)  # over frames <= f
        if tie[k]:  # key k may land on key k-1's frame
            back.append(where)
            acc = d[:, k] + best
        else:  # strictly later: over frames < f
            back.append(torch.cat([where.new_zeros(B, 1), where[:, :-1]], dim=-1))
            acc = d[:, k] + torch.cat([inf, best[:, :-1]], dim=-1)
    f = acc.argmin(dim=-1)
    frames = [f]
    for k in range(K - 1, 0, -1):
        f = back[k - 1].gather(1, f[:, None])[:, 0]
        frames.append(f)
    frames = torch.stack(frames[::-1], dim=1)  # (B, K)
    per_key = d.gather(2, frames[:, :, None])[:, :, 0]
    infeasible = ~torch.isfinite(acc.min(dim=-1).values)
    return torch.where(infeasible[:, None], torch.full_like(per_key, float("inf")), per_key), frames


def _screen(obj: KeyObjective, cfg: SearchConfig, rng: np.random.Generator) -> np.ndarray:
    """(K, N) starting latents: the K best of ``cfg.screen`` random latents (one batch), or K
    random latents when screening is off."""
    z = torch.tensor(rng.standard_normal((max(cfg.screen, cfg.restarts), obj.N)), dtype=torch.float32)
    if getattr(obj.G, "spherical", True):  # DCMM latents live on the sphere; baseline codes do not
        z = project_latent(z)
    if cfg.screen:
        with torch.no_grad():
            total = obj(z)[1]
        z = z[torch.argsort(total)[:cfg.restarts]]
    return z[:cfg.restarts].numpy().astype(np.float64)


def _cma_search(obj: KeyObjective, cfg: SearchConfig, rng: np.random.Generator, callback=None):
    """K CMA-ES runs whose populations go through the generator as one batch."""
    import cma  # here: importing it (and scipy.stats with it) costs ~1.5 s that the default method never needs

    starts = _screen(obj, cfg, rng) if cfg.screen else [rng.standard_normal(obj.N) for _ in range(cfg.restarts)]
    es = [cma.CMAEvolutionStrategy(x0, cfg.sigma,
                                   {"popsize": cfg.popsize, "maxiter": cfg.max_iter, "seed": int(rng.integers(1, 2**31)),
                                    "verbose": -9, "CMA_diagonal": cfg.diagonal})
          for x0 in starts]
    best = (math.inf, None)
    history, it, evals = [], 0, cfg.screen
    while it < cfg.max_iter:
        live = [e for e in es if not e.stop()]
        if not live:
            break
        asked = [np.asarray(e.ask()) for e in live]  # K x (P, N)
        z = torch.tensor(np.concatenate(asked), dtype=torch.float32)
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
        if best[0] < cfg.tol or (callback is not None and callback(it, best[0])) or _stagnated(history, cfg):
            break
    return best[1], it, evals, history


def _stagnated(history: list[float], cfg: SearchConfig) -> bool:
    """True once the best error improved by less than ``min_improvement`` (relative) over the last
    ``patience`` iterations: the search has converged even though the tolerance was not reached."""
    if not cfg.patience or len(history) <= cfg.patience:
        return False
    return history[-1] > (1.0 - cfg.min_improvement) * history[-1 - cfg.patience]


@contextlib.contextmanager
def _weights_frozen(G):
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


def _refine(obj: KeyObjective, z0: np.ndarray, steps: int, lr: float, tol: float, callback=None, it0: int = 0):
    """Adam on z through the differentiable generator (hard min over frames, as the objective).

    ``z0`` (N,) or (B, N): B starts optimised together. Returns the best latent (N,), its error
    and the number of steps taken (each one evaluation of all B latents).
    """
    z = torch.tensor(np.atleast_2d(z0), dtype=torch.float32, requires_grad=True)  # (B, N)
    opt = torch.optim.Adam([z], lr=lr)
    best_err, best_z = math.inf, None
    taken = 0
    with _weights_frozen(obj.G):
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


def _refine_detail(obj: KeyObjective, z: np.ndarray, cfg: SearchConfig, callback=None, it0: int = 0):
    """Adam on a detail code d (C, T) for the fixed latent ``z``: the objective of G(z, detail=d)
    plus ``detail_weight * mean(d^2)`` plus ``detail_accel`` times the mean squared change of the
    clip's frame-to-frame acceleration against G(z) (so that meeting a key does not add a jolt).
    Returns the best code by that whole loss (None when that is the zero code: z alone was best),
    its key objective and the steps taken."""
    G = obj.G
    zt = torch.tensor(z[None], dtype=torch.float32)
    d = torch.zeros(1, *G.detail_shape, requires_grad=True)
    opt = torch.optim.Adam([d], lr=cfg.detail_lr)
    with torch.no_grad():
        acc0 = torch.diff(G(zt), n=2, dim=1)
    best_loss, best_err, best_d, taken = math.inf, math.inf, None, 0
    with _weights_frozen(G):
        for taken in range(1, min(cfg.detail_steps, cfg.max_iter) + 1):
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


def search_keys(G: torch.nn.Module, spec: FeatureSpec, keys: list[Key], cfg: SearchConfig = SearchConfig(),
                callback=None) -> SearchResult:
    """Find the latent whose clip contains the key poses (paper 4.2, with this module's extensions).

    ``callback(iteration, best_error) -> bool``, if given, is called after every CMA-ES generation
    and Adam step; returning True stops the search early with the best latent found so far (no later
    stage runs after that).
    """
    if cfg.restarts < 1 or (cfg.max_iter < 1 and not cfg.gradient_only):
        raise InputError(f"restarts and max_iter must be at least 1 (got {cfg.restarts} and {cfg.max_iter})")
    if cfg.detail_steps and not hasattr(G, "detail_shape"):
        raise InputError("detail refinement needs the DCMM generator in PyTorch (this decoder has no detail code): "
                         "set detail_steps=0 (--detail-steps 0) or use --method fast")
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    try:
        rng = np.random.default_rng(cfg.seed)
        obj = KeyObjective(G, keys, channel_weights(spec, cfg.weighting), cfg.prior, spec, cfg.position_weight,
                           cfg.ordered)
        it = evals = 0
        stopped = False  # set once the callback asks to stop: no later stage runs then

        def stop(iteration: int, best_error: float) -> bool:
            nonlocal stopped
            stopped = stopped or (callback is not None and bool(callback(iteration, best_error)))
            return stopped

        history: list[float] = []
        if cfg.gradient_only:
            steps = min(cfg.gradient_only, cfg.max_iter)
            z, _, it = _refine(obj, _screen(obj, cfg, rng), steps, cfg.refine_lr, cfg.tol, stop)
            evals = it * cfg.restarts + cfg.screen
        else:
            z, it, evals, history = _cma_search(obj, cfg, rng, stop)
            if cfg.refine_steps and not stopped:
                with torch.no_grad():
                    before = float(obj(torch.tensor(z[None], dtype=torch.float32))[0])
                if before >= cfg.tol:
                    z2, e2, steps = _refine(obj, z, cfg.refine_steps, cfg.refine_lr, cfg.tol, stop, it)
                    it, evals = it + steps, evals + steps
                    if e2 < before:
                        z = z2
        detail = None
        if cfg.detail_steps and not stopped:
            detail, _, steps = _refine_detail(obj, z, cfg, stop, it)
            it, evals = it + steps, evals + steps
        return _result(obj, spec, keys, z, it, evals, time.perf_counter() - t0, history, detail)
    finally:
        torch.set_num_threads(threads)


def pose_error_deg(spec: FeatureSpec, pose: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean absolute joint-angle difference in degrees between two normalised poses (D,), over the
    angle channels that ``mask`` counts (all when None); 0 when it counts none."""
    m = np.ones(spec.dim, bool) if mask is None else np.asarray(mask) > 0
    m &= np.array([spec.is_angle(n) for n in spec.names])
    return float(np.mean(np.abs(pose - target)[m] * spec.channel_scale()[m])) if m.any() else 0.0


def _result(obj, spec, keys, z, it, evals, seconds, history, detail=None) -> SearchResult:
    zt = torch.tensor(z[None], dtype=torch.float32)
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
    zp = (project_latent(zt) if getattr(obj.G, "spherical", True) else zt)[0].numpy().astype(np.float64)
    return SearchResult(z=zp, clip=clip, error=float(err[0]), key_frames=frames, key_errors_deg=key_deg,
                        key_errors_cm=key_cm, iterations=it, evaluations=evals, seconds=seconds, history=history,
                        detail=detail, raw_norm=float(np.linalg.norm(z)))


def key_from_motion(spec: FeatureSpec, motion, frame: int, joints: list[str] | None = None,
                    target_frame: int | None = None, label: str | None = None) -> Key:
    """The pose at ``frame`` of a BVH motion (counted at the file's own rate) as a key.

    ``joints``: only these joints' channels count (partial key; "root" names the root segment).
    ``target_frame``: the key must appear at this frame of the generated clip (timed key).
    ``label``: how results and errors name the key (default ``SOURCE:FRAME``).
    """
    from dcmm.features import encode
    from dcmm.kinematics import integer_ratio, motion_to_local, resample_local

    spec.check_skeleton(motion.skeleton, motion.source)
    if not 0 <= frame < motion.num_frames:
        raise InputError(f"{motion.source}: frame {frame} is outside 0..{motion.num_frames - 1}")
    lrot, lpos = motion_to_local(motion)
    k = integer_ratio(motion.fps, spec.fps)
    if k:  # exact: the sampling phase that contains the frame
        idx, phase = frame // k, frame % k
    else:
        idx, phase = int(round(frame * spec.fps / motion.fps)), 0
    lr, lp = resample_local(lrot, lpos, motion.fps, spec.fps, phase=phase)
    x, _ = encode(spec, lr, lp)
    mask = spec.joint_mask(joints) if joints else None
    return Key(pose=x[min(idx, len(x) - 1)], mask=mask, frame=target_frame, label=label or f"{motion.source}:{frame}",
               joints=list(joints) if joints else None, local_rot=lrot[frame], local_pos=lpos[frame],
               group=f"{motion.source}:{frame}")


# ---- interpolation and transition (paper 4.3) ---------------------------------------------------


def slerp(z0: np.ndarray, z1: np.ndarray, s: float | np.ndarray) -> np.ndarray:
    """Spherical interpolation z(s) of SPEC 5; ``s`` scalar or (S,) -> (N,) or (S, N).

    theta ~ 0 (parallel latents): sin(theta) -> 0, the formula tends to linear interpolation,
    which we use below theta = 1e-6. theta ~ pi (opposite latents): every great circle joins
    them, so the path is undefined; we keep the formula (it stays finite down to theta = pi - 1e-6)
    and below that bend the path through a fixed direction orthogonal to z0.
    """
    z0, z1 = np.asarray(z0, float), np.asarray(z1, float)
    s_arr = np.atleast_1d(np.asarray(s, float))[:, None]  # (S, 1)
    cos = np.dot(z0, z1) / (np.linalg.norm(z0) * np.linalg.norm(z1))
    theta = math.acos(float(np.clip(cos, -1.0, 1.0)))
    if theta < 1e-6:
        out = (1 - s_arr) * z0 + s_arr * z1
    elif math.pi - theta < 1e-6:
        mid = _orthogonal(z0) * math.sqrt(np.linalg.norm(z0) * np.linalg.norm(z1))
        first = s_arr < 0.5
        out = np.where(first, slerp(z0, mid, np.clip(2 * s_arr[:, 0], 0, 1)), slerp(mid, z1, np.clip(2 * s_arr[:, 0] - 1, 0, 1)))
    else:
        out = (np.sin((1 - s_arr) * theta) * z0 + np.sin(s_arr * theta) * z1) / math.sin(theta)
    return out[0] if np.ndim(s) == 0 else out


def _orthogonal(z: np.ndarray) -> np.ndarray:
    e = np.zeros_like(z)
    e[int(np.argmin(np.abs(z)))] = 1.0
    v = e - np.dot(e, z) / np.dot(z, z) * z
    return v / np.linalg.norm(v)


@torch.no_grad()
def decode(G: torch.nn.Module, z: np.ndarray, detail: np.ndarray | None = None) -> np.ndarray:
    """Clips G(z, detail) for latents (N,) or (B, N) and detail codes (C, T) (one for all),
    (B, C, T) or None: (B, T, D)."""
    zt = torch.tensor(np.atleast_2d(z), dtype=torch.float32)
    if detail is None:
        return G(zt).numpy()
    return G(zt, detail=torch.tensor(np.asarray(detail), dtype=torch.float32)).numpy()


def lerp_details(G: torch.nn.Module, d0: np.ndarray | None, d1: np.ndarray | None, s) -> np.ndarray | None:
    """Detail codes along an interpolation: (1 - s) d0 + s d1 for scalar or (S,) ``s``, a missing
    code counting as zero; None when neither end has one (the clips are then plain G(z))."""
    if d0 is None and d1 is None:
        return None
    zero = np.zeros(G.detail_shape)
    d0, d1 = (zero if d0 is None else np.asarray(d0)), (zero if d1 is None else np.asarray(d1))
    s_arr = np.asarray(s, float)[..., None, None]
    return (1 - s_arr) * d0 + s_arr * d1


def interpolate(G: torch.nn.Module, z0: np.ndarray, z1: np.ndarray, s: float,
                d0: np.ndarray | None = None, d1: np.ndarray | None = None) -> np.ndarray:
    """Whole clip G(z(s)) for one 0 <= s <= 1 (paper: 0 < t_c < T). Detail codes of the ends, if
    any (results of a detail-refined key-pose search), are interpolated linearly alongside."""
    return decode(G, slerp(z0, z1, s), lerp_details(G, d0, d1, s))[0]


def transition(G: torch.nn.Module, z0: np.ndarray, z1: np.ndarray,
               d0: np.ndarray | None = None, d1: np.ndarray | None = None) -> np.ndarray:
    """Transition clip (T, D): frame t is frame t of G(z(s_t)), s_t = (t - 1) / (T - 1) (detail
    codes, if any, interpolated linearly with the same s_t)."""
    T = G.cfg.frames
    s = np.linspace(0.0, 1.0, T)
    clips = decode(G, slerp(z0, z1, s), lerp_details(G, d0, d1, s))  # (T, T, D): clip of every z(s_t)
    return clips[np.arange(T), np.arange(T)]  # frame t of clip t


# ---- long motions -------------------------------------------------------------------------------


def crossfade_concat(parts: list[np.ndarray], overlap: int) -> np.ndarray:
    """Concatenate clips (T_i, D), blending ``overlap`` frames at each seam linearly.

    The root is stored as velocities and yaw rate, so decoding the concatenation integrates one
    continuous root path: position and heading carry across seams with no jump.
    """
    out = parts[0]
    for nxt in parts[1:]:
        k = min(overlap, len(out), len(nxt))
        if k == 0:
            out = np.concatenate([out, nxt])
            continue
        w = np.linspace(0.0, 1.0, k + 2)[1:-1, None]  # (k, 1), excluding the pure ends
        blend = (1 - w) * out[-k:] + w * nxt[:k]
        out = np.concatenate([out[:-k], blend, nxt[k:]])
    return out


def compose(G: torch.nn.Module, latents: list[np.ndarray], hold: list[bool] | None = None,
            overlap: int = 4, details: list[np.ndarray | None] | None = None) -> np.ndarray:
    """One long clip through segment latents z_1..z_n: the paper's transition between each pair.

    Each consecutive pair contributes ``transition(z_i, z_{i+1})`` (T frames, starting like z_i's
    clip and ending like z_{i+1}'s); ``hold[i]`` also plays segment i's whole clip before its
    outgoing transition. Seams are crossfaded over ``overlap`` frames. A single segment gives its clip.
    ``details[i]``: segment i's detail code (or None).
    """
    if not latents:
        raise InputError("a timeline needs at least one segment")
    hold = hold or [False] * len(latents)
    details = details or [None] * len(latents)
    clips = [decode(G, z, d)[0] for z, d in zip(latents, details)]
    if len(latents) == 1:
        return clips[0]
    parts = []
    for i in range(len(latents) - 1):
        if hold[i]:
            parts.append(clips[i])
        parts.append(transition(G, latents[i], latents[i + 1], details[i], details[i + 1]))
    if hold[-1]:
        parts.append(clips[-1])
    return crossfade_concat(parts, overlap)


@dataclass
class Segment:
    """One segment of a continuous timeline: a latent to reach, or key poses to contain."""

    z: np.ndarray | None = None  # (N,) latent: the segment's clip is reached through a transition
    detail: np.ndarray | None = None  # (C, T) the latent's detail code, if it has one
    keys: list[Key] = field(default_factory=list)  # key poses the segment's 3-second clip must contain


def continuity_keys(tail: np.ndarray) -> list[Key]:
    """Timed keys pinning frames 0..k-1 of a new clip to the last k frames ``tail`` (k, D)."""
    return [Key(pose=p, frame=f, label=f"continuity {f}") for f, p in enumerate(tail)]


def compose_continuous(G: torch.nn.Module, spec: FeatureSpec, segments: list[Segment], overlap: int = 4,
                       cfg: SearchConfig | None = None) -> tuple[np.ndarray, list[float]]:
    """A long clip whose segments follow each other with no jump back in time.

    The first segment plays its whole clip. Each later segment starts with a search for a latent whose
    first ``overlap`` frames repeat the motion's last ``overlap`` frames (timed continuity keys):
    - a key segment adds its own keys to that search, so its clip both continues the motion and
      contains the keys;
    - a latent segment is reached by the searched transition of :mod:`dcmm.transition` (its default):
      a clip that leaves the motion ``overlap`` frames before its end and ends at the segment's last
      frame, both seams inertialized.
    A key segment's frames replace the overlap with a crossfade. Returns the clip and the continuity
    error of each seam (normalised units: the search's continuity part; for a latent segment, its
    transition's distance to the motion's frames it is matched to, before inertialization).
    """
    from dcmm.transition import TransitionConfig, search_transition
    if not segments:
        raise InputError("a timeline needs at least one segment")
    cfg = cfg or method_config()
    if not 1 <= overlap < G.cfg.frames:
        raise InputError(f"overlap must be between 1 and {G.cfg.frames - 1} frames, not {overlap}")
    first = segments[0]
    if first.z is not None:
        out = decode(G, first.z, first.detail)[0]
    else:
        out = search_keys(G, spec, first.keys, cfg).clip
    seam_errors = []
    T = G.cfg.frames
    for i, seg in enumerate(segments[1:], start=1):
        if seg.z is not None:  # eq. (1) of dcmm.transition with A = the motion's last T frames
            tcfg = TransitionConfig(leave=T - overlap, enter=T - 1, match=min(2, overlap), seed=cfg.seed + i)
            tr = search_transition(G, spec, out[-T:].astype(np.float64), decode(G, seg.z, seg.detail)[0], tcfg)
            seam_errors.append(float(sum(np.linalg.norm(tr.raw[f] - out[len(out) - overlap + f])
                                         for f in range(tcfg.match))))
            out = np.concatenate([out[:len(out) - overlap], tr.clip])
            continue
        cont = continuity_keys(out[-overlap:])
        r = search_keys(G, spec, cont + seg.keys, replace(cfg, seed=cfg.seed + i))
        seam_errors.append(float(sum(np.linalg.norm(r.clip[f] - k.pose) for f, k in enumerate(cont))))
        out = crossfade_concat([out, r.clip], overlap)
    return out, seam_errors
