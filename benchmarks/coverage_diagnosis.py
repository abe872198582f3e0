"""Why a generator's coverage is low: too few samples, or samples that no real window is near?
Coverage with more samples than the evaluation's, and where the distance from each real reference
window to its nearest sample sits (per body part, per-clip static offset, high frequencies, the
channels that carry the static offset), next to real test windows measured the same way, and to
real training windows: other takes than the reference's, what a generator that reproduced its
training data exactly would score.

    python benchmarks/coverage_diagnosis.py --data data/bandai.safetensors --models A.safetensors B.safetensors

Coverage (``dcmm.evaluate.coverage``): the fraction of real reference windows with a sample nearer
than real windows' own median nearest-neighbour distance, Euclidean over whole normalised windows.
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy.ndimage import gaussian_filter1d  # noqa: E402

torch.set_num_threads(1)

from dcmm.data import MotionDataset  # noqa: E402
from dcmm.evaluate import real_sets  # noqa: E402
from dcmm.evaluate.quality import coverage, nearest_distances  # noqa: E402
from dcmm.generate import generate, sample_latents  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.modelfile import load_model  # noqa: E402
from dcmm.provenance import provenance  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def body_part(name: str) -> str:
    """Channel name -> root / legs / arms / spine and head (by the joint's name)."""
    if name.startswith("root."):
        return "root"
    joint = name.split(".")[0].lower()
    if any(k in joint for k in ("leg", "foot", "toe")):
        return "legs"
    if any(k in joint for k in ("arm", "hand", "shoulder")):
        return "arms"
    return "spine and head"


def nearest_residuals(ref: np.ndarray, clips: np.ndarray) -> np.ndarray:
    """(N, T, D): each reference window minus its nearest clip."""
    d = torch.cdist(torch.as_tensor(ref.reshape(len(ref), -1)), torch.as_tensor(clips.reshape(len(clips), -1)))
    return ref - clips[d.argmin(1).numpy()]


def decompose(ref: np.ndarray, clips: np.ndarray, names: list[str]) -> dict:
    """Where the squared distance from each reference window to its nearest clip sits (shares of it,
    averaged over reference windows), and the channels with the largest static-offset energy."""
    diff = nearest_residuals(ref, clips)
    total = (diff ** 2).sum((1, 2))  # (N,)
    static = diff.mean(1, keepdims=True)  # per-clip constant offset of each channel
    high = diff - gaussian_filter1d(diff, 1.0, axis=1, mode="nearest")  # above a 1-frame low-pass
    parts = {}
    for k, name in enumerate(names):
        parts.setdefault(body_part(name), []).append(k)
    per_channel = (static[:, 0] ** 2).mean(0) * diff.shape[1]  # (D,) static energy per channel
    worst = np.argsort(-per_channel)[:6]
    return {"mean_sq_distance": float(total.mean()),
            "static_offset_sq": float((static[:, 0] ** 2).sum(1).mean() * diff.shape[1]),
            "share_static_offset": float(((static[:, 0] ** 2).sum(1) * diff.shape[1] / total).mean()),
            "share_above_1_frame_lowpass": float(((high ** 2).sum((1, 2)) / total).mean()),
            "share_by_part": {p: float(((diff[..., idx] ** 2).sum((1, 2)) / total).mean()) for p, idx in parts.items()},
            "static_offset_channels": {names[k]: float(per_channel[k]) for k in worst}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--models", nargs="+", default=[None], help="model files (default: the shipped model)")
    p.add_argument("--n", type=int, default=1000, help="reference windows, and samples for the evaluation's coverage")
    p.add_argument("--more", type=int, default=5000, help="samples for the coverage with more samples")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/coverage_diagnosis.json"))
    a = p.parse_args(argv)
    ds = MotionDataset.load(a.data)
    real = real_sets(ds, a.n, a.seed, 10)
    rows = [{"set": "real test windows", "coverage": coverage(real.test, real.ref),
             "nn_train": float(nearest_distances(real.test, real.train).mean()),
             **decompose(real.ref, real.test, ds.spec.names)}]
    # what a generator that reproduced its training data exactly would score: training windows are
    # real motion of other takes than the reference's (the split is by file)
    ids = np.random.default_rng(a.seed + 1).permutation(ds.window_indices("train"))[:a.more]
    more = ds.windows(np.sort(ids))[np.random.default_rng(a.seed + 2).permutation(len(ids))]  # [:n] a random subset
    rows.append({"set": "real training windows (other takes)", "coverage": coverage(more[:a.n], real.ref),
                 f"coverage_{a.more}": coverage(more, real.ref),
                 "nn_train": None, **decompose(real.ref, more[:a.n], ds.spec.names)})
    for path in a.models:
        m = load_model(path)
        more = generate(m.net, sample_latents(a.more, m.latent_dim, a.seed))
        clips = more[:a.n]
        rows.append({"set": f"{Path(path).name if path else 'shipped'} ({m.info.get('steps')} steps)",
                     "coverage": coverage(clips, real.ref), f"coverage_{a.more}": coverage(more, real.ref),
                     "nn_train": float(nearest_distances(clips, real.train).mean()),
                     **decompose(real.ref, clips, ds.spec.names)})
    print(f"| set | coverage | coverage, {a.more} samples | nearest training window | mean squared distance to "
          "nearest | of it: static offset | above 1-frame low-pass | legs | arms | spine and head | root |")
    print("|" + "---|" * 11)
    for r in rows:
        sh = r["share_by_part"]
        more = r.get(f"coverage_{a.more}")
        nn = "-" if r["nn_train"] is None else f"{r['nn_train']:.2f}"
        print(f"| {r['set']} | {r['coverage']:.3f} | {'-' if more is None else f'{more:.3f}'} | {nn} | "
              f"{r['mean_sq_distance']:.2f} | {r['share_static_offset']:.2f} | {r['share_above_1_frame_lowpass']:.2f} | "
              + " | ".join(f"{sh.get(k, 0):.2f}" for k in ("legs", "arms", "spine and head", "root")) + " |")
    for r in rows:
        print(f"{r['set']}: largest static offsets (energy per channel) "
              + ", ".join(f"{k} {v:.2f}" for k, v in r["static_offset_channels"].items()))
    atomic_write_text(a.out, json.dumps({"rows": rows, "provenance": provenance(
        seeds={"seed": a.seed}, data=[a.data, *[m for m in a.models if m]])}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
