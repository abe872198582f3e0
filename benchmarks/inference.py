"""Generator latency: onnxruntime vs PyTorch on this CPU for batch 1, 10 (a CMA-ES population)
and 80. Prints a table and writes JSON.

    python benchmarks/inference.py [--model M] [--threads 1] [--reps 200]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from dcmm.export import export_onnx, onnx_session, run_onnx
from dcmm.io.files import atomic_write_text
from dcmm.provenance import provenance
from dcmm.modelfile import load_model

ROOT = Path(__file__).resolve().parents[1]


def timed(fn, reps: int) -> list[float]:
    fn()
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=None)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--reps", type=int, default=200)
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/inference.json"))
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    m = load_model(a.model)
    with tempfile.TemporaryDirectory() as tmp:
        sess = onnx_session(export_onnx(m, Path(tmp) / "g.onnx"), threads=a.threads)
        rows = []
        for b in (1, 10, 80):
            z = np.random.default_rng(0).standard_normal((b, m.latent_dim)).astype(np.float32)
            zt = torch.from_numpy(z)
            with torch.no_grad():
                pt = timed(lambda: m.net(zt), a.reps)
            ox = timed(lambda: run_onnx(sess, z), a.reps)
            with torch.no_grad():
                diff = float(np.abs(m.net(zt).numpy() - run_onnx(sess, z)).max())  # outputs in [-1, 1]
            rows.append({"batch": b, "torch_ms_median": float(np.median(pt)), "onnx_ms_median": float(np.median(ox)),
                         "speedup": float(np.median(pt) / np.median(ox)), "max_abs_diff": diff})
    print("| batch | PyTorch ms | onnxruntime ms | onnx speed-up | max abs difference |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['batch']} | {r['torch_ms_median']:.3f} | {r['onnx_ms_median']:.3f} | {r['speedup']:.2f}x | "
              f"{r['max_abs_diff']:.1e} |")
    atomic_write_text(a.out, json.dumps({"threads": a.threads, "rows": rows,
                                         "provenance": provenance(seeds={"z": 0}, data=[a.model])}, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
