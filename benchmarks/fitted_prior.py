"""Would a better latent distribution lift coverage? Latents fitted to real training windows
(the nearest of many random samples, then Adam on z: ``generator_range.nearest_then_fitted``) used as the
prior: a sample is a random fitted latent plus Gaussian noise of ``tau`` per dimension, projected
onto the sphere; ``tau`` -1 is the model's own uniform prior. The figures of ``fd_curve.py``
(three seeds x 1,000 clips) for each.

    python benchmarks/fitted_prior.py --data data/bandai.safetensors --model dcmm/pretrained/dcmm-bandai-10fps.safetensors

If the fitted prior covered far more real test windows than the uniform one at a similar FD and
distance to the training data, the generator would make the motion and the prior would rarely ask
for it (a sampling problem, fixed by shipping the prior); if it covers little more, the bound is
what the generator makes of the training windows (its range), and the lever is the generator.
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the sibling benchmarks this one reuses

from benchmarks.fd_curve import FIGURES, near_duplicate_share, summarise  # noqa: E402
from benchmarks.generator_range import nearest_then_fitted  # noqa: E402
from dcmm.data import MotionDataset  # noqa: E402
from dcmm.evaluate import quality_rows, real_sets  # noqa: E402
from dcmm.evaluate.support import shift_threshold  # noqa: E402
from dcmm.generate import generate, sample_latents  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.modelfile import DEFAULT_ENCODER, DEFAULT_MODEL, load_model  # noqa: E402
from dcmm.models import project_latent  # noqa: E402
from dcmm.provenance import provenance  # noqa: E402


def fitted_anchors(G: torch.nn.Module, windows: np.ndarray, samples: int, steps: int, lr: float,
                   seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(latent per window, its distance at the nearest random sample, after fitting)."""
    start, fitted, z, _ = nearest_then_fitted(G, windows, samples, seed, steps, lr)
    return z, start, fitted


def prior_latents(anchors: torch.Tensor, n: int, tau: float, seed: int, latent_dim: int) -> torch.Tensor:
    """``n`` latents: the uniform prior (``tau`` < 0), else random anchors plus N(0, tau^2) noise, projected."""
    if tau < 0:
        return sample_latents(n, latent_dim, seed)
    g = torch.Generator().manual_seed(int(seed))
    idx = torch.randint(len(anchors), (n,), generator=g)
    return project_latent(anchors[idx] + tau * torch.randn(n, anchors.shape[1], generator=g))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--model", default=str(DEFAULT_MODEL))
    p.add_argument("--anchors", type=int, default=2000, help="training windows to fit (a random subset)")
    p.add_argument("--samples", type=int, default=5000, help="random samples to start each fit from")
    p.add_argument("--steps", type=int, default=300, help="Adam steps on the latents")
    p.add_argument("--lr", type=float, default=0.01)
    p.add_argument("--taus", type=float, nargs="+", default=[-1.0, 0.0, 0.3, 0.6])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="evaluation seeds")
    p.add_argument("--n", type=int, default=1000, help="clips per set")
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/fitted_prior.json"))
    a = p.parse_args(argv)
    ds = MotionDataset.load(a.data)
    m, enc = load_model(a.model), load_model(DEFAULT_ENCODER)
    G = m.net.eval().requires_grad_(False)
    ids = np.sort(np.random.default_rng(123).choice(ds.window_indices("train"), a.anchors, replace=False))
    t0 = time.perf_counter()
    z, start, fitted = fitted_anchors(G, ds.windows(ids), a.samples, a.steps, a.lr, seed=99)
    fit_s = time.perf_counter() - t0
    anchors, threshold, rows = torch.as_tensor(z), shift_threshold(ds), []
    for tau in a.taus:
        per_seed = []
        for seed in a.seeds:
            clips = generate(G, prior_latents(anchors, a.n, tau, seed, m.latent_dim))
            report = quality_rows(clips, real_sets(ds, a.n, seed, train_subsample=10), ds.spec, encoder=enc)
            per_seed.append(next(r for r in report if r["set"] == "generated")
                            | {"near_duplicates": near_duplicate_share(clips, threshold)})
        rows.append({"tau": tau, "rows": per_seed, "summary": summarise(per_seed)})
    print(f"\n{a.anchors} training windows fitted in {fit_s:.0f} s: median distance {np.median(start):.2f} (nearest of "
          f"{a.samples} samples) -> {np.median(fitted):.2f} ({a.steps} Adam steps)\n")
    print("| prior | " + " | ".join(FIGURES) + " |\n|" + "---|" * (len(FIGURES) + 1))
    for r in rows:
        name = "uniform (the model's)" if r["tau"] < 0 else f"fitted, tau {r['tau']:g}"
        print(f"| {name} | " + " | ".join(f"{r['summary'][f]['mean']:.4g} (+/-{r['summary'][f]['spread'] / 2:.2g})"
                                          for f in FIGURES) + " |")
    atomic_write_text(a.out, json.dumps({"results": rows, "fit": {"seconds": fit_s, "median_start": float(np.median(start)),
                                                                  "median_fitted": float(np.median(fitted))},
                                         "provenance": provenance(seeds={"seeds": a.seeds, "n": a.n, "anchors": a.anchors,
                                                                         "samples": a.samples, "steps": a.steps,
                                                                         "lr": a.lr, "taus": a.taus},
                                                                  data=[a.data, a.model])}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
