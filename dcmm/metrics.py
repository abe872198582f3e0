"""Metric functions of the evaluation suite: pure numpy/scipy, no models, each tested on golden cases.

- :func:`frechet_distance`: Frechet distance between Gaussians fitted to two feature sets
  (Heusel et al. 2017), ``|mu_a - mu_b|^2 + Tr(S_a + S_b - 2 (S_a S_b)^(1/2))``;
- :func:`mean_pairwise_distance`: diversity of a set;
- :func:`duplicate_rate` / :func:`support_estimate`: the birthday-paradox support test (Arora,
  Risteski & Zhang, ICLR 2018): if batches of ``s`` samples contain a near-duplicate pair with
  probability >= 1/2, the distribution's support is about ``s^2``;
- :func:`l2q`, :func:`l2p`, :func:`npss`: the in-betweening scores of the LAFAN1 benchmark (Harvey et
  al. 2020), computed as its reference code does: per frame, the L2 norm over all joints of global
  quaternion (L2Q) or normalised global position (L2P) differences, averaged over frames and
  sequences; NPSS (Gopalakrishnan et al. 2019) on flattened global quaternions, the power-weighted
  earth mover's distance between normalised power spectra;
- :func:`slerp_inbetween` / :func:`zero_velocity_inbetween`: the benchmark's two naive baselines.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg
from scipy.spatial.transform import Rotation, Slerp


def frechet_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Frechet distance between Gaussians fitted to feature sets ``a`` (N, F) and ``b`` (M, F)."""
    return sum(frechet_terms(a, b))


def frechet_terms(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """The Frechet distance's two terms: (squared distance of the means, covariance term)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    mu_a, mu_b = a.mean(0), b.mean(0)
    s_a, s_b = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    covmean = scipy.linalg.sqrtm(s_a @ s_b)
    if not np.isfinite(covmean).all():  # singular product: regularise as common FID code does
        eps = 1e-6 * np.eye(len(s_a))
        covmean = scipy.linalg.sqrtm((s_a + eps) @ (s_b + eps))
    means = float(np.sum((mu_a - mu_b) ** 2))
    return means, max(float(np.trace(s_a + s_b - 2.0 * np.real(covmean))), 0.0)  # rounding: a tiny negative


def _pairwise(x: np.ndarray) -> np.ndarray:
    """(N, N) Euclidean distances between flattened rows of ``x``."""
    import torch

    X = torch.as_tensor(np.asarray(x, np.float32).reshape(len(x), -1))
    return torch.cdist(X, X).numpy()


def mean_pairwise_distance(x: np.ndarray) -> float:
    """Mean distance over all unordered pairs of distinct rows of ``x`` (N, ...)."""
    d = _pairwise(x)
    iu = np.triu_indices(len(x), k=1)
    return float(d[iu].mean())


def duplicate_rate(pool: np.ndarray, size: int, threshold: float, trials: int, rng: np.random.Generator) -> float:
    """Fraction of random batches of ``size`` rows of ``pool`` (drawn without replacement) that hold
    at least one pair nearer than ``threshold``."""
    if size > len(pool):
        raise ValueError(f"batch size {size} exceeds the pool ({len(pool)} rows)")
    hits = 0
    for _ in range(trials):
        d = _pairwise(pool[rng.choice(len(pool), size, replace=False)])
        np.fill_diagonal(d, np.inf)
        hits += bool((d < threshold).any())
    return hits / trials


def support_estimate(rates: dict[int, float]) -> tuple[int, bool]:
    """(support, exact) from {batch size: duplicate rate}: ``s^2`` for the smallest ``s`` whose rate
    reaches 1/2 (exact=True), else ``s_max^2`` as a lower bound (exact=False)."""
    for s in sorted(rates):
        if rates[s] >= 0.5:
            return s * s, True
    return max(rates) ** 2, False


# ---------------------------------------------------------------- in-betweening (LAFAN1 scores)


def positive_hemisphere(q: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``q`` with each quaternion's sign flipped where it points away from ``ref`` (same shape):
    q and -q are one rotation, and a sign flip must not count as an error."""
    sign = np.where(np.sum(q * ref, axis=-1, keepdims=True) < 0.0, -1.0, 1.0)
    return q * sign


def remove_quat_discontinuities(q: np.ndarray) -> np.ndarray:
    """Quaternion sequences (B, T, J, 4) with signs flipped along time so that consecutive frames
    agree (as the LAFAN1 data preparation does before scoring)."""
    q = q.copy()
    for t in range(1, q.shape[1]):
        q[:, t] = positive_hemisphere(q[:, t], q[:, t - 1])
    return q


def l2q(gt_quats: np.ndarray, pred_quats: np.ndarray) -> float:
    """Mean over sequences and frames of the L2 norm over joints of global-quaternion differences.
    Shapes (B, T, J, 4); ``pred`` is first put in ``gt``'s hemisphere."""
    pred = positive_hemisphere(pred_quats, gt_quats)
    return float(np.mean(np.sqrt(np.sum((pred - gt_quats) ** 2, axis=(2, 3)))))


def l2p(gt_pos: np.ndarray, pred_pos: np.ndarray, mean: np.ndarray, std: np.ndarray) -> float:
    """As :func:`l2q` for global positions (B, T, J, 3), each of the J*3 coordinates normalised by
    the training set's ``mean`` and ``std`` (J, 3)."""
    g = (gt_pos - mean) / std
    p = (pred_pos - mean) / std
    return float(np.mean(np.sqrt(np.sum((p - g) ** 2, axis=(2, 3)))))


def npss(gt: np.ndarray, pred: np.ndarray) -> float:
    """Normalised power spectrum similarity of (B, T, F) sequences (lower is better)."""
    gt_power = np.real(np.fft.fft(gt, axis=1)) ** 2
    pred_power = np.real(np.fft.fft(pred, axis=1)) ** 2
    gt_total = gt_power.sum(axis=1)  # (B, F)
    pred_total = pred_power.sum(axis=1)
    # A feature that is 0 throughout (e.g. a quaternion component of a joint that never turns) has no
    # spectrum; it carries zero weight in the average, so it is left out instead of giving 0/0.
    gt_cdf = np.cumsum(np.divide(gt_power, gt_total[:, None, :], out=np.zeros_like(gt_power),
                                 where=gt_total[:, None, :] > 0), axis=1)
    pred_cdf = np.cumsum(np.divide(pred_power, pred_total[:, None, :], out=np.zeros_like(pred_power),
                                   where=pred_total[:, None, :] > 0), axis=1)
    emd = np.abs(pred_cdf - gt_cdf).sum(axis=1)  # (B, F): L1 between cumulative spectra
    return float(np.average(emd, weights=gt_total))


def _segments(key_frames: list[int]) -> list[tuple[int, int]]:
    keys = sorted(key_frames)
    if len(keys) < 2:
        raise ValueError("in-betweening needs at least two key frames")
    return list(zip(keys[:-1], keys[1:]))


def slerp_inbetween(lrot: np.ndarray, root_pos: np.ndarray, key_frames: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The SLERP baseline: between consecutive key frames, local joint rotations (T, J, 4, scalar
    last) are slerped and the root position (T, 3) is interpolated linearly. Frames outside the
    first and last key are left as they are."""
    rot, pos = lrot.copy(), root_pos.copy()
    for a, b in _segments(key_frames):
        t = np.arange(a, b + 1)
        s = (t - a) / (b - a)
        for j in range(lrot.shape[1]):
            rot[t, j] = Slerp([0.0, 1.0], Rotation.from_quat(lrot[[a, b], j]))(s).as_quat()
        pos[t] = (1.0 - s)[:, None] * root_pos[a] + s[:, None] * root_pos[b]
    return rot, pos


def zero_velocity_inbetween(lrot: np.ndarray, root_pos: np.ndarray, key_frames: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The zero-velocity baseline: every frame after a key repeats that key's pose and root
    position until the next key."""
    rot, pos = lrot.copy(), root_pos.copy()
    for a, b in _segments(key_frames):
        rot[a:b] = lrot[a]
        pos[a:b] = root_pos[a]
    return rot, pos
