"""Is coverage bounded by where the generator puts its samples, or by what it can make at all? For
real reference windows, the nearest of many random samples, then the latent fitted to each window
(Adam on z from that nearest sample): the coverage that the generator's range reaches with the best
latent per window, next to that of random samples and of real training windows (other takes).

    python benchmarks/generator_range.py --data data/bandai.safetensors --models A.safetensors B.safetensors

Coverage is that of ``dcmm evaluate`` (a reference window is covered when a clip is nearer than the
reference set's median nearest-neighbour distance). If fitted latents cover far more than random
samples, the generator can make the motion and the prior rarely asks for it (a sampling problem); if
they cover little more, the motion is outside what the generator can make (capacity or precision).
The generator projects every latent onto its sphere (``dcmm.models.project_latent``), where the prior
is uniform, so a fitted latent is always one the prior can draw.
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from dcmm.data import MotionDataset  # noqa: E402
from dcmm.evaluate import real_sets  # noqa: E402
from dcmm.evaluate.quality import nearest_distances  # noqa: E402
from dcmm.generate import generate, sample_latents  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.modelfile import DEFAULT_MODEL, load_model  # noqa: E402
from dcmm.provenance import provenance  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def fit_latents(G: torch.nn.Module, targets: np.ndarray, z0: np.ndarray, steps: int, lr: float,
                report: tuple[int, ...] = ()) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]:
    """Adam on one latent per target window (Euclidean distance over the normalised window), from
    ``z0``. Returns (best distance per target, its latent, {step: best distances so far} at ``report``)."""
    x = torch.as_tensor(targets, dtype=torch.float32)
    z = torch.as_tensor(z0, dtype=torch.float32).clone().requires_grad_(True)
    opt = torch.optim.Adam([z], lr=lr)
    best, best_z, seen = torch.full((len(x),), float("inf")), z.detach().clone(), {}
    for step in range(1, steps + 1):
        measured = z.detach().clone()
        dist = (G(z) - x).pow(2).sum(dim=(1, 2)).sqrt()
        opt.zero_grad(set_to_none=True)
        dist.pow(2).sum().backward()
        opt.step()
        with torch.no_grad():
            better = dist.detach() < best
            best = torch.where(better, dist.detach(), best)
            best_z[better] = measured[better]  # the latent before this step's update: the one measured
        if step in report:
            seen[step] = best.numpy().copy()
    return best.numpy(), best_z.numpy(), seen


def nearest_then_fitted(G: torch.nn.Module, targets: np.ndarray, samples: int, seed: int, steps: int, lr: float,
                        report: tuple[int, ...] = ()) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[int, np.ndarray]]:
    """Each target's nearest of ``samples`` random clips, then :func:`fit_latents` from its latent. Returns
    (distance to the nearest sample, best fitted distance, its latent, {step: best distances} at ``report``)."""
    zs = sample_latents(samples, G.cfg.latent_dim, seed)
    clips = generate(G, zs)
    dist = torch.cdist(torch.as_tensor(targets.reshape(len(targets), -1)), torch.as_tensor(clips.reshape(samples, -1)))
    best, z, seen = fit_latents(G, targets, zs[dist.argmin(dim=1)].numpy(), steps, lr, report)
    return dist.min(dim=1).values.numpy(), best, z, seen


def model_row(path: str, targets: np.ndarray, threshold: float, a) -> dict:
    G = load_model(path).net.eval().requires_grad_(False)
    report = tuple(s for s in (a.steps // 4, a.steps // 2, a.steps) if s > 0)
    d, best, _, seen = nearest_then_fitted(G, targets, a.samples, a.seed, a.steps, a.lr, report)
    return {"model": str(path), "random_covered": float((d < threshold).mean()),
            "fitted_covered": float((best < threshold).mean()),
            "fitted_covered_by_step": {str(s): float((v < threshold).mean()) for s, v in seen.items()},
            "random_median_distance": float(np.median(d)), "fitted_median_distance": float(np.median(best))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--models", nargs="+", default=[str(DEFAULT_MODEL)])
    p.add_argument("--n", type=int, default=1000, help="reference windows (the threshold's set)")
    p.add_argument("--targets", type=int, default=300, help="reference windows to fit (a random subset)")
    p.add_argument("--samples", type=int, default=5000, help="random samples to start from")
    p.add_argument("--steps", type=int, default=1000, help="Adam steps on the latents")
    p.add_argument("--lr", type=float, default=0.01)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/generator_range.json"))
    a = p.parse_args(argv)
    ds = MotionDataset.load(a.data)
    ref = real_sets(ds, a.n, a.seed, train_subsample=10).ref
    threshold = float(np.median(nearest_distances(ref, ref, exclude_self=True)))
    pick = np.sort(np.random.default_rng(a.seed).choice(len(ref), min(a.targets, len(ref)), replace=False))
    targets = ref[pick]
    train = nearest_distances(targets, ds.windows(ds.window_indices("train")))
    rows = [model_row(m, targets, threshold, a) for m in a.models]
    print(f"\n{len(targets)} reference windows, threshold {threshold:.2f} (coverage of dcmm evaluate); "
          f"{a.samples} random samples, then {a.steps} Adam steps on each window's latent\n")
    print("| set | covered: random samples | covered: fitted latents (1/4, 1/2, all steps) | median distance: random / fitted "
          "|\n|---|---|---|---|")
    for r in rows:
        steps = " / ".join(f"{v:.3f}" for v in r["fitted_covered_by_step"].values())
        print(f"| {Path(r['model']).name} | {r['random_covered']:.3f} | {steps} | {r['random_median_distance']:.2f} / "
              f"{r['fitted_median_distance']:.2f} |")
    print(f"| real training windows (all {len(ds.window_indices('train'))}, other takes) | {(train < threshold).mean():.3f} "
          f"| - | {np.median(train):.2f} |")
    atomic_write_text(a.out, json.dumps({"results": rows, "threshold": threshold,
                                         "training_windows": {"covered": float((train < threshold).mean()),
                                                              "median_distance": float(np.median(train))},
                                         "provenance": provenance(seeds={"seed": a.seed, "n": a.n, "targets": len(targets),
                                                                         "samples": a.samples, "steps": a.steps, "lr": a.lr},
                                                                  data=[a.data, *a.models])}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
