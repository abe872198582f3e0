"""Why a generator's Frechet distance is high: jitter or content? FD of its samples raw and after a
temporal low-pass, next to real test windows treated the same way, and the channels whose
statistics differ most from real motion's.

    python benchmarks/fd_diagnosis.py --data data/bandai.safetensors --models A.safetensors B.safetensors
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
from scipy.ndimage import gaussian_filter1d  # noqa: E402

torch.set_num_threads(1)

from dcmm import metrics  # noqa: E402
from dcmm.data import MotionDataset  # noqa: E402
from dcmm.encoder import embed, window_labels  # noqa: E402
from dcmm.evaluate import real_sets  # noqa: E402
from dcmm.generate import generate, sample_latents  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.modelfile import DEFAULT_ENCODER, load_model  # noqa: E402
from dcmm.provenance import provenance  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--models", nargs="+", default=[None], help="model files (default: the shipped model)")
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--sigmas", type=float, nargs="+", default=[0.7, 1.0, 1.5], help="low-pass widths in frames")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/fd_diagnosis.json"))
    a = p.parse_args(argv)
    ds = MotionDataset.load(a.data)
    enc = load_model(DEFAULT_ENCODER).net
    _, test, ref, _ = real_sets(ds, a.n, a.seed, 10)
    ref_f = embed(enc, ref)
    fd = lambda x: metrics.frechet_distance(embed(enc, x.astype(np.float32)), ref_f)  # noqa: E731
    smooth = lambda x, s: gaussian_filter1d(x, s, axis=1, mode="nearest")  # noqa: E731
    _, _, contents, styles = window_labels(ds)
    sets = {"real test windows": test}
    for path in a.models:
        m = load_model(path)
        sets[f"{Path(path).name if path else 'shipped'} ({m.info.get('steps')} steps)"] = generate(
            m.net, sample_latents(a.n, m.latent_dim, a.seed))
    rows = []
    for name, x in sets.items():
        row = {"set": name, "fd_raw": fd(x), **{f"fd_lowpass_{s:g}": fd(smooth(x, s)) for s in a.sigmas},
               "accel": float(np.abs(np.diff(x, n=2, axis=1)).mean())}
        dm = np.abs(x.reshape(-1, x.shape[-1]).mean(0) - ref.reshape(-1, ref.shape[-1]).mean(0))
        worst = np.argsort(dm)[::-1][:5]
        row["mean_offset_channels"] = {ds.spec.names[i]: float(dm[i]) for i in worst}
        with torch.no_grad():  # which contents and styles the encoder sees in the set: mode coverage
            pc, ps = enc(torch.as_tensor(x, dtype=torch.float32))
        for head, logits, labels in (("content", pc, contents), ("style", ps, styles)):
            share = np.bincount(logits.argmax(1).numpy(), minlength=len(labels)) / len(x)
            row[f"{head}_share"] = {lab: round(float(v), 3) for lab, v in zip(labels, share)}
        rows.append(row)
        print(f"{name}: FD raw {row['fd_raw']:.1f}, " + ", ".join(f"low-pass {s:g}: {row[f'fd_lowpass_{s:g}']:.1f}"
                                                              for s in a.sigmas)
              + f"; accel {row['accel']:.4f}; largest mean offsets {row['mean_offset_channels']}", flush=True)
    cols = ["fd_raw"] + [f"fd_lowpass_{s:g}" for s in a.sigmas] + ["accel"]
    print("| set | " + " | ".join(cols) + " |\n|" + "---|" * (len(cols) + 1))
    for r in rows:
        print(f"| {r['set']} | " + " | ".join(f"{r[c]:.4g}" for c in cols) + " |")
    for head in ("content", "style"):
        labels = list(rows[0][f"{head}_share"])
        print(f"\n| {head} share | " + " | ".join(labels) + " |\n|" + "---|" * (len(labels) + 1))
        for r in rows:
            print(f"| {r['set']} | " + " | ".join(f"{r[f'{head}_share'][k]:.2f}" for k in labels) + " |")
    atomic_write_text(a.out, json.dumps({"rows": rows, "provenance": provenance(
        seeds={"seed": a.seed}, data=[a.data, *[m for m in a.models if m]])}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
