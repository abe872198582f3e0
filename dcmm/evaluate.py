"""Quantitative quality evidence for a generator (the paper showed videos only).

All distances are Euclidean over whole windows (T x D) in the normalised feature space, the space
the model is trained in. Each generated figure is reported next to the same figure for real test
windows (the floor) and per-channel Gaussian noise with the training mean/std (a naive baseline):
- ``nn_train``: distance of each clip to its nearest training window. Far above the test windows'
  figure = unrealistic; far below = copying (memorisation);
- ``nn_other``: distance of each clip to its nearest other clip of the same set (diversity; mode
  collapse shows as a small figure next to real data's);
- ``std_ratio``: per-channel standard deviation over the set divided by real data's (1 = matched);
- ``foot_sliding``: fraction of frames in which a foot in ground contact slides (see
  :func:`foot_sliding_fraction`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dcmm.data import MotionDataset
from dcmm.features import FeatureSpec, decode
from dcmm.kinematics import end_site_positions, forward_kinematics


@dataclass
class FootConfig:
    contact_height: float = 5.0  # cm above the floor: a foot (toe or ankle) this low is in contact
    slide_speed: float = 15.0  # cm/s of horizontal speed above which a contact foot slides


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


def foot_joints(spec: FeatureSpec) -> list[int]:
    names = spec.skeleton.names
    return [j for j, n in enumerate(names) if "toe" in n.lower() or "foot" in n.lower()]


def clip_positions(spec: FeatureSpec, x: np.ndarray) -> np.ndarray:
    """(T, J, 3) world joint positions of a normalised clip."""
    lrot, lpos = decode(spec, x)
    return forward_kinematics(spec.skeleton.parents, lrot, lpos)[1]


def foot_sliding_fraction(spec: FeatureSpec, clips: np.ndarray, cfg: FootConfig = FootConfig()) -> float:
    """Fraction of frames (over all clips) in which any foot joint is low and moving horizontally.

    A foot joint (names containing "foot" or "toe") is in contact when its height is below
    ``contact_height`` above the clip's floor (its lowest foot height); it slides when its horizontal
    speed between consecutive frames exceeds ``slide_speed``.
    """
    feet = foot_joints(spec)
    if not feet:
        return float("nan")
    sliding, total = 0, 0
    for x in clips:
        p = clip_positions(spec, x)[:, feet]  # (T, F, 3)
        floor = p[..., 1].min()
        contact = p[:-1, :, 1] < floor + cfg.contact_height  # (T-1, F)
        speed = np.linalg.norm(np.diff(p[..., [0, 2]], axis=0), axis=-1) * spec.fps  # (T-1, F) cm/s
        sliding += int((contact & (speed > cfg.slide_speed)).any(axis=1).sum())
        total += len(contact)
    return sliding / max(total, 1)


def _set_stats(name: str, clips: np.ndarray, train: np.ndarray, real: np.ndarray, spec: FeatureSpec, feet: bool) -> dict:
    return {
        "set": name,
        "nn_train": float(nearest_distances(clips, train).mean()),
        "nn_other": float(nearest_distances(clips, clips, exclude_self=True).mean()),
        "std_ratio": float((clips.reshape(-1, clips.shape[-1]).std(0) / real.reshape(-1, real.shape[-1]).std(0)).mean()),
        "foot_sliding": foot_sliding_fraction(spec, clips[:200]) if feet else float("nan"),
    }


def quality_report(G: torch.nn.Module, ds: MotionDataset, n: int = 1000, seed: int = 0, train_subsample: int = 10,
                   extra: dict[str, np.ndarray] | None = None) -> list[dict]:
    """Rows of quality figures for generated clips, real test windows and Gaussian noise.

    ``train_subsample``: every k-th training window is the reference set (dense windows overlap,
    so this keeps the nearest-window search fast without changing what it measures much).
    """
    from dcmm.generate import generate, sample_latents

    rng = np.random.default_rng(seed)
    train = ds.windows(ds.window_indices("train")[::train_subsample])
    test_ids = ds.window_indices("test")
    test = ds.windows(rng.choice(test_ids, min(n, len(test_ids)), replace=False))
    fake = generate(G, sample_latents(n, G.cfg.latent_dim, seed))
    flat = train.reshape(-1, train.shape[-1])
    noise = (rng.standard_normal((n,) + train.shape[1:]) * flat.std(0) + flat.mean(0)).astype(np.float32)
    sets = {"generated": fake, "real test windows": test, "gaussian noise": np.clip(noise, -1, 1)}
    sets |= extra or {}
    return [_set_stats(k, v, train, test, ds.spec, feet=k != "gaussian noise") for k, v in sets.items()]


def format_rows(rows: list[dict]) -> str:
    head = f"| {'set':22s} | nn_train | nn_other | std_ratio | foot_sliding |\n|---|---|---|---|---|"
    body = [f"| {r['set']:22s} | {r['nn_train']:8.3f} | {r['nn_other']:8.3f} | {r['std_ratio']:9.3f} | "
            f"{r['foot_sliding']:12.3f} |" for r in rows]
    return "\n".join([head] + body)
