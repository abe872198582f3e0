"""Is the discriminator overfitting its training windows? Its logits on real training windows, on
held-out test windows and on the generator's clips (raw and EMA), from a training checkpoint.

    python benchmarks/d_overfit.py --data data/bandai.safetensors --checkpoint runs/wide-d2x/checkpoint.safetensors

A discriminator that memorises its training data scores training windows far above test windows
(the overfitting heuristic of Karras et al. 2020, ADA: r = E[sign D(real)] rising towards 1), which
starves the generator of variety; then augmentation or more data is the lever, not more steps. The
gap between real and generated clips is how much D still tells them apart.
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

from dcmm.checkpoint import checkpoint_step, load_checkpoint  # noqa: E402
from dcmm.data import MotionDataset  # noqa: E402
from dcmm.generate import generate, sample_latents  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.provenance import provenance  # noqa: E402
from dcmm.train import build_state, checkpoint_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@torch.no_grad()
def logit_stats(D: torch.nn.Module, clips: np.ndarray, chunk: int = 500) -> dict:
    """Mean and std of D's logits on ``clips`` (N, T, F), and r = E[sign D(x)]."""
    d = torch.cat([D(torch.as_tensor(clips[i:i + chunk])).float().flatten()
                   for i in range(0, len(clips), chunk)]).numpy()
    return {"mean": float(d.mean()), "std": float(d.std()), "r": float(np.sign(d).mean())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--n", type=int, default=4000, help="windows or clips per set")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/d_overfit.json"))
    a = p.parse_args(argv)
    ds = MotionDataset.load(a.data)
    cfg = checkpoint_config(a.checkpoint)
    st = build_state(cfg, ds.spec.dim, ds.config.window)
    load_checkpoint(Path(a.checkpoint), st)
    rng = np.random.default_rng(a.seed)
    sets = {split: ds.windows(np.sort(rng.choice(ds.window_indices(split), a.n, replace=False)))
            for split in ("train", "test")}
    z = sample_latents(a.n, cfg.generator.latent_dim, a.seed + 1)
    sets |= {f"generated ({name})": generate(G, z) for name, G in (("raw", st.G), ("EMA", st.G_ema))}
    rows = {name: logit_stats(st.D, x) for name, x in sets.items()}
    step = checkpoint_step(a.checkpoint)
    print(f"\nD's logits at {step} steps, {a.n} clips per set\n\n| set | mean | std | r = E[sign] |\n|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['mean']:+.3f} | {r['std']:.3f} | {r['r']:+.3f} |")
    gap = rows["train"]["mean"] - rows["test"]["mean"]
    real_fake = rows["test"]["mean"] - rows["generated (EMA)"]["mean"]
    print(f"\ntraining - test windows: {gap:+.3f}; test windows - EMA clips: {real_fake:+.3f}")
    atomic_write_text(a.out, json.dumps({"step": step, "rows": rows, "train_minus_test": gap,
                                         "test_minus_generated": real_fake,
                                         "provenance": provenance(seeds={"seed": a.seed, "n": a.n},
                                                                  data=[a.data, a.checkpoint])}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
