"""Quantitative quality evidence for a generator (the paper showed videos only).

All distances are Euclidean over whole windows (T x D) in the normalised feature space, the space
the model is trained in. Each generated figure is reported next to the same figure for real test
windows (the floor) and per-channel Gaussian noise with the training mean/std (a naive baseline):
- ``nn_train``: distance of each clip to its nearest training window. Far above the test windows'
  figure = unrealistic; far below = copying (memorisation);
- ``nn_other``: distance of each clip to its nearest other clip of the same set (diversity; mode
  collapse shows as a small figure next to real data's);
- ``std_ratio``: per-channel standard deviation over the set divided by real data's (1 = matched);
- ``foot_sliding``: fraction of frames in which a planted foot skates (see
  :func:`foot_sliding_fraction`); ``foot_sliding_clean`` after foot-contact clean-up.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from dcmm.data import MotionDataset
from dcmm.features import FeatureSpec, decode
from dcmm.cleanup import CleanupConfig, clean_foot_contacts, sliding_frames
from dcmm.kinematics import forward_kinematics


@dataclass
class FootConfig:
    slide_speed: float = 15.0  # cm/s: a planted foot moving faster than this is skating
    contact: CleanupConfig = field(default_factory=CleanupConfig)  # how contacts are detected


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


def clip_positions(spec: FeatureSpec, x: np.ndarray) -> np.ndarray:
    """(T, J, 3) world joint positions of a normalised clip."""
    lrot, lpos = decode(spec, x)
    return forward_kinematics(spec.skeleton.parents, lrot, lpos)[1]


def foot_sliding_fraction(spec: FeatureSpec, clips: np.ndarray, cfg: FootConfig = FootConfig(),
                          cleanup: bool = False) -> float:
    """Fraction of frames (over all clips) in which a planted foot skates.

    A foot is planted where its planted point (ankle, or toe when the heel is lifted) is low and
    slow (:func:`dcmm.cleanup.detect_contacts`); it skates when that point still moves faster than
    ``cfg.slide_speed``. ``cleanup``: measure after :func:`dcmm.cleanup.clean_foot_contacts`.
    """
    sliding, total = 0, 0
    for x in clips:
        lrot, lpos = decode(spec, x)
        if cleanup:
            lrot, lpos = clean_foot_contacts(spec.skeleton, lrot, lpos, spec.fps)
        mask = sliding_frames(spec.skeleton, lrot, lpos, spec.fps, cfg.slide_speed, cfg.contact)
        if mask.shape[1] == 0:
            return float("nan")
        sliding += int(mask.any(axis=1).sum())
        total += len(mask)
    return sliding / max(total, 1)


def coverage(clips: np.ndarray, real: np.ndarray) -> float:
    """Fraction of reference windows ``real`` with a clip nearer than the reference set's own median
    nearest-neighbour distance (another sample of real windows scores about 0.5)."""
    threshold = np.median(nearest_distances(real, real, exclude_self=True))
    return float((nearest_distances(real, clips) < threshold).mean())


def _set_stats(name: str, clips: np.ndarray, train: np.ndarray, real: np.ndarray, spec: FeatureSpec, feet: bool) -> dict:
    return {
        "set": name,
        "nn_train": float(nearest_distances(clips, train).mean()),
        "nn_other": float(nearest_distances(clips, clips, exclude_self=True).mean()),
        "std_ratio": float((clips.reshape(-1, clips.shape[-1]).std(0) / real.reshape(-1, real.shape[-1]).std(0)).mean()),
        "velocity": float(np.abs(np.diff(clips, axis=1)).mean()),  # mean |x_{t+1} - x_t|
        "acceleration": float(np.abs(np.diff(clips, n=2, axis=1)).mean()),  # mean |x_{t+2} - 2 x_{t+1} + x_t|
        "coverage": coverage(clips, real),
        "foot_sliding": foot_sliding_fraction(spec, clips[:200]) if feet else float("nan"),
        "foot_sliding_clean": foot_sliding_fraction(spec, clips[:200], cleanup=True) if feet else float("nan"),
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
    test_ids = rng.permutation(ds.window_indices("test"))
    k = min(n, len(test_ids) // 2)
    if k < 2:
        raise ValueError(f"the dataset's test split has {len(test_ids)} windows; evaluation needs at least 4")
    test = ds.windows(np.sort(test_ids[:k]))  # the "real test windows" row: the floor
    ref = ds.windows(np.sort(test_ids[k:2 * k]))  # disjoint real windows: reference for std and coverage
    fake = generate(G, sample_latents(n, G.cfg.latent_dim, seed))
    flat = train.reshape(-1, train.shape[-1])
    noise = (rng.standard_normal((n,) + train.shape[1:]) * flat.std(0) + flat.mean(0)).astype(np.float32)
    sets = {"generated": fake, "real test windows": test, "gaussian noise": np.clip(noise, -1, 1)}
    sets |= extra or {}
    return [_set_stats(k, v, train, ref, ds.spec, feet=k != "gaussian noise") for k, v in sets.items()]


def format_rows(rows: list[dict]) -> str:
    head = (f"| {'set':24s} | nn_train | nn_other | std_ratio | coverage | velocity | accel | foot_sliding | "
            "after clean-up |\n|---|---|---|---|---|---|---|---|---|")
    body = [f"| {r['set']:24s} | {r['nn_train']:8.3f} | {r['nn_other']:8.3f} | {r['std_ratio']:9.3f} | "
            f"{r['coverage']:8.3f} | {r['velocity']:8.4f} | {r['acceleration']:6.4f} | {r['foot_sliding']:12.3f} | "
            f"{r['foot_sliding_clean']:14.3f} |" for r in rows]
    return "\n".join([head] + body)


def write_report(rows: list[dict], out: str, model_info: dict, n: int) -> None:
    """report.md, metrics.json and a plot of the per-set figures into ``out``."""
    import json
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dcmm.io.files import atomic_path, atomic_write_text

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "metrics.json", json.dumps({"rows": rows, "model": model_info, "n": n}, indent=1))
    keys = ["nn_train", "nn_other", "std_ratio", "coverage", "foot_sliding"]
    fig, axes = plt.subplots(1, len(keys), figsize=(3 * len(keys), 3.2))
    for ax, k in zip(axes, keys):
        ax.bar(range(len(rows)), [r[k] for r in rows], color=["C0", "C1", "C2", "C3"][: len(rows)])
        ax.set_title(k)
        ax.set_xticks(range(len(rows)), [r["set"][:12] for r in rows], rotation=45, ha="right", fontsize=7)
    fig.tight_layout()
    with atomic_path(out_dir / "metrics.png") as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    text = (f"# DCMM evaluation\n\nModel: {model_info.get('steps', '?')} training steps; {n} clips per set.\n\n"
            + format_rows(rows) + "\n\n" + __doc__.split("\n\n", 1)[1] + "\n![metrics](metrics.png)\n")
    atomic_write_text(out_dir / "report.md", text)
