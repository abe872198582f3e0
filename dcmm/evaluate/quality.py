"""Sample quality: one row of figures per set of clips (generated, real test windows, Gaussian noise,
baselines), each against real windows. The figures are described in :mod:`dcmm.evaluate`; window
distances are Euclidean over whole windows (T x D) in the normalised feature space."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from tqdm import tqdm

from dcmm import metrics
from dcmm.cleanup import clean_foot_contacts, sliding_frames
from dcmm.data import MotionDataset
from dcmm.encoder import embed
from dcmm.errors import InputError
from dcmm.evaluate.config import FootConfig
from dcmm.features import FeatureSpec, decode_normalised
from dcmm.generate import generate, sample_latents
from dcmm.positions import clip_positions


# ---- measures of a set of clips ----------------------------------------------------------------


def nearest_distances(a: np.ndarray, b: np.ndarray, exclude_self: bool = False, chunk: int = 512) -> np.ndarray:
    """(len(a),) distance from each row of ``a`` (N, ...) to its nearest row of ``b`` (M, ...)."""
    A = torch.as_tensor(a.reshape(len(a), -1), dtype=torch.float32)
    B = torch.as_tensor(b.reshape(len(b), -1), dtype=torch.float32)
    out = []
    for i in range(0, len(A), chunk):
        d = torch.cdist(A[i:i + chunk], B)  # (c, M)
        if exclude_self:
            idx = torch.arange(i, min(i + chunk, len(A)))
            d[torch.arange(len(idx)), idx] = float("inf")
        out.append(d.min(dim=1).values)
    return torch.cat(out).numpy()


def foot_sliding_fraction(spec: FeatureSpec, clips: np.ndarray, cfg: FootConfig | None = None,
                          cleanup: bool = False) -> float:
    """Fraction of frames (over all clips) in which a planted foot skates.

    A foot is planted where its planted point (ankle, or toe when the heel is lifted) is low and
    slow (:func:`dcmm.cleanup.detect_contacts`); it skates when that point still moves faster than
    ``cfg.slide_speed``. ``cleanup``: measure after :func:`dcmm.cleanup.clean_foot_contacts`.
    """
    cfg = cfg if cfg is not None else FootConfig()
    sliding, total = 0, 0
    for x in clips:
        lrot, lpos = decode_normalised(spec, x)
        if cleanup:
            lrot, lpos = clean_foot_contacts(spec.skeleton, lrot, lpos, spec.fps)
        mask = sliding_frames(spec.skeleton, lrot, lpos, spec.fps, cfg.slide_speed, cfg.contact)
        if mask.shape[1] == 0:
            return float("nan")
        sliding += int(mask.any(axis=1).sum())
        total += len(mask)
    return sliding / max(total, 1)


def joint_motion_stats(spec: FeatureSpec, clips: np.ndarray) -> tuple[float, float, float]:
    """(mean joint speed cm/s, mean joint jerk cm/s^3, mean per-clip peak joint acceleration cm/s^2)."""
    speed, jerk, peak = [], [], []
    for x in clips:
        p = clip_positions(spec, x)  # (T, J, 3)
        speed.append(np.linalg.norm(np.diff(p, axis=0), axis=-1).mean() * spec.fps)
        jerk.append(np.linalg.norm(np.diff(p, n=3, axis=0), axis=-1).mean() * spec.fps ** 3)
        peak.append(np.linalg.norm(np.diff(p, n=2, axis=0), axis=-1).max() * spec.fps ** 2)
    return float(np.mean(speed)), float(np.mean(jerk)), float(np.mean(peak))


def std_ratio(clips: np.ndarray, real: np.ndarray) -> float:
    """Mean over channels that move in ``real`` of the per-channel std of ``clips`` over real's."""
    a, b = clips.reshape(-1, clips.shape[-1]).std(0), real.reshape(-1, real.shape[-1]).std(0)
    moving = b > 1e-8
    return float((a[moving] / b[moving]).mean())


def covered(clips: np.ndarray, real: np.ndarray) -> np.ndarray:
    """(len(real),) bool: the reference windows ``real`` with a clip nearer than the reference set's own
    median nearest-neighbour distance."""
    threshold = np.median(nearest_distances(real, real, exclude_self=True))
    return nearest_distances(real, clips) < threshold


def coverage(clips: np.ndarray, real: np.ndarray) -> float:
    """Fraction of reference windows ``real`` that ``clips`` cover (:func:`covered`; another sample of
    real windows scores about 0.5)."""
    return float(covered(clips, real).mean())


CEILING_SET = "real training windows (other takes)"  # the row of RealSets.ceiling


# ---- the rows ----------------------------------------------------------------------------------


class RealSets(NamedTuple):
    """The real windows every set is measured against, and the noise baseline (all (N, T, D))."""
    train: np.ndarray  # every ``train_subsample``-th training window: the memorisation reference
    test: np.ndarray  # the "real test windows" row: the floor
    ref: np.ndarray  # disjoint real test windows: reference for std, coverage, FD
    noise: np.ndarray  # per-channel Gaussian noise with the training mean/std, clipped to [-1, 1]
    ref_ids: np.ndarray | None = None  # the dataset's window index of each ``ref`` window
    ceiling: np.ndarray | None = None  # real training windows of other takes (training_sample): the ceiling row


def real_sets(ds: MotionDataset, n: int, seed: int, train_subsample: int) -> RealSets:
    """The real sets of up to ``n`` windows each (test and ref disjoint; the ceiling's training windows
    drawn apart, :func:`training_sample`), and ``n`` noise windows."""
    rng = np.random.default_rng(seed)
    train = ds.windows(ds.window_indices("train")[::train_subsample])
    test_ids = rng.permutation(ds.window_indices("test"))
    k = min(n, len(test_ids) // 2)
    if k < 2:
        raise InputError(f"the dataset's test split has {len(test_ids)} windows; evaluation needs at least 4")
    test = ds.windows(np.sort(test_ids[:k]))
    ref_ids = np.sort(test_ids[k:2 * k])
    ref = ds.windows(ref_ids)
    flat = train.reshape(-1, train.shape[-1])
    noise = (rng.standard_normal((n,) + train.shape[1:]) * flat.std(0) + flat.mean(0)).astype(np.float32)
    return RealSets(train, test, ref, np.clip(noise, -1, 1), ref_ids, training_sample(ds, n, seed))


def training_sample(ds: MotionDataset, n: int, seed: int) -> np.ndarray:
    """``n`` random real training windows (N, T, D), drawn with ``seed + 1000``: other takes than the
    test split's (the split is by file), what a generator that reproduced its training data exactly
    would sample; its figures against the reference are the ceiling a generator is measured by."""
    ids = np.random.default_rng(seed + 1000).permutation(ds.window_indices("train"))[:n]
    return ds.windows(np.sort(ids))


def set_stats(name: str, clips: np.ndarray, train: np.ndarray, real: np.ndarray, spec: FeatureSpec, world: int,
              features=None, real_features=None) -> dict:
    """One row of figures for ``clips``; foot sliding and world-space figures over its first
    ``world`` clips (none for noise, which has no feet to speak of); FD with ``features``."""
    feet = name != "gaussian noise"
    row = {
        "set": name,  # the ceiling's windows are training windows: their nearest one is themselves
        "nn_train": float(nearest_distances(clips, train).mean()) if name != CEILING_SET else float("nan"),
        "nn_other": float(nearest_distances(clips, clips, exclude_self=True).mean()),
        "diversity": metrics.mean_pairwise_distance(clips),
        "std_ratio": std_ratio(clips, real),
        "velocity": float(np.abs(np.diff(clips, axis=1)).mean()),  # mean |x_{t+1} - x_t|
        "acceleration": float(np.abs(np.diff(clips, n=2, axis=1)).mean()),  # mean |x_{t+2} - 2 x_{t+1} + x_t|
        "coverage": coverage(clips, real),
        "foot_sliding": foot_sliding_fraction(spec, clips[:world]) if feet else float("nan"),
        "foot_sliding_clean": foot_sliding_fraction(spec, clips[:world], cleanup=True) if feet else float("nan"),
    }
    row["joint_speed"], row["joint_jerk"], _ = joint_motion_stats(spec, clips[:world])
    if features is not None:
        row["fd"] = metrics.frechet_distance(features(clips), real_features)
    return row


def quality_rows(generated: np.ndarray, real: RealSets, spec: FeatureSpec, extra: dict[str, np.ndarray] | None = None,
                 world_clips: int = 200, encoder=None, progress: bool = False) -> list[dict]:
    """Rows for the generated clips, real test windows (the floor: the reference's own takes), real
    training windows of other takes (the ceiling: what a generator that reproduced its training data
    would score; without ``real.ceiling``, none), Gaussian noise and the ``extra`` sets, in that order;
    the Frechet distance only with a loaded motion-``encoder`` model."""
    ceiling = {CEILING_SET: real.ceiling} if real.ceiling is not None else {}
    sets = {"generated": generated, "real test windows": real.test} | ceiling | {"gaussian noise": real.noise}
    sets |= extra or {}
    features = real_features = None
    if encoder is not None:
        features = lambda x: embed(encoder.net, x)  # noqa: E731
        real_features = features(real.ref)
    return [set_stats(k, v, real.train, real.ref, spec, world_clips, features, real_features)
            for k, v in tqdm(sets.items(), desc="sample quality", disable=not progress)]


def quality_report(G: torch.nn.Module, ds: MotionDataset, n: int = 1000, seed: int = 0, train_subsample: int = 10,
                   extra: dict[str, np.ndarray] | None = None, world_clips: int = 200, encoder=None) -> list[dict]:
    """Rows of quality figures for generated clips, real test windows and Gaussian noise (and
    ``extra`` sets), as in the model card and ``dcmm evaluate``; the Frechet distance only with a
    loaded ``encoder``."""
    real = real_sets(ds, n, seed, train_subsample)
    generated = generate(G, sample_latents(n, G.cfg.latent_dim, seed))
    return quality_rows(generated, real, ds.spec, extra, world_clips, encoder)
