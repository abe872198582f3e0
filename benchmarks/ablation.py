"""Training ablation: which setting buys what, on the same step budget.

Trains one variant of the shipped settings per run (same data, seed and number of generator steps)
and measures the quality figures of dcmm.evaluate on each run's EMA and raw generators:

  shipped        the default TrainConfig (SN discriminator with minibatch std, EMA 0.999)
  no-mbstd       the discriminator without the minibatch standard-deviation feature
  r1             plus an R1 penalty (weight 1) on real data
  wide           the prototype's wider generator: widths 256/256/128/128/64, kernel 5
Steps/s are as measured in each run: compare them only between runs that shared the CPU alike.

    python benchmarks/ablation.py --data dataset.safetensors --steps 6000 [--variants shipped no-mbstd]

Variants can be run in separate processes (one per core) and merged with --merge A.json B.json.
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

torch.set_num_threads(1)

from dcmm.checkpoint import load_checkpoint  # noqa: E402
from dcmm.data import MotionDataset  # noqa: E402
from dcmm.evaluate import quality_report  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.provenance import provenance  # noqa: E402
from dcmm.train import TrainConfig, build_state, train  # noqa: E402

VARIANTS = {
    "shipped": {},
    "no-mbstd": {"minibatch_std": False},
    "r1": {"r1_weight": 1.0},
    "wide": {"g_widths": (256, 256, 128, 128, 64), "g_kernel": 5},
}
DEFAULT_OUT = Path(__file__).parent / "results" / "ablation.json"
KEYS = ("nn_train", "nn_other", "diversity", "std_ratio", "coverage", "acceleration", "foot_sliding")


def table(rows: list[dict]) -> str:
    lines = ["| variant | generator | steps | steps/s | " + " | ".join(KEYS) + " |", "|" + "---|" * (4 + len(KEYS))]
    for r in rows:
        lines.append(f"| {r['variant']} | {r['set']} | {r['steps']} | {r['steps_per_s']:.1f} | "
                     + " | ".join(f"{r[k]:.3f}" for k in KEYS) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", help="dataset file from `dcmm prepare`")
    p.add_argument("--steps", type=int, default=6000, help="generator steps per variant")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--n", type=int, default=500, help="samples per quality figure")
    p.add_argument("--runs", default="runs/ablation", help="folder for the runs")
    p.add_argument("--out", default=str(DEFAULT_OUT))
    p.add_argument("--merge", nargs="+", default=None, help="merge result files of earlier runs instead")
    a = p.parse_args(argv)
    if a.merge:
        rows, seen = [], set()
        for f in a.merge:  # every run ends with the same real-data row: keep one
            for r in json.loads(Path(f).read_text())["rows"]:
                if (r["variant"], r["set"]) not in seen:
                    seen.add((r["variant"], r["set"]))
                    rows.append(r)
        rows.sort(key=lambda r: r["variant"] == "real test windows")
        print(table(rows))
        atomic_write_text(a.out, json.dumps({"rows": rows, "merged": a.merge, "table": table(rows),
                                             "provenance": provenance(data=a.merge)}, indent=1))
        return 0
    ds = MotionDataset.load(a.data)
    rows = []
    for name in a.variants:
        cfg = TrainConfig(steps=a.steps, preview_every=0, ckpt_every=a.steps).updated(VARIANTS[name])
        out = Path(a.runs) / name
        t = time.perf_counter()
        train(ds, out, cfg, resume=(out / "checkpoint.safetensors").exists(), progress=False)
        rate = a.steps / (time.perf_counter() - t)
        st = build_state(cfg.resolved(), ds.spec.dim, ds.config.window)
        load_checkpoint(out / "checkpoint.safetensors", st)
        for which, G in (("EMA", st.G_ema), ("raw", st.G)):
            G.eval()
            row = quality_report(G, ds, n=a.n, world_clips=100)[0]
            rows.append({**row, "variant": name, "set": which, "steps": a.steps, "steps_per_s": rate})
        print(f"{name}: {rate:.1f} steps/s", file=sys.stderr, flush=True)
    real = quality_report(st.G_ema, ds, n=a.n, world_clips=100)[1]
    rows.append({**real, "variant": "real test windows", "set": "-", "steps": 0, "steps_per_s": 0.0})
    print(table(rows))
    atomic_write_text(a.out, json.dumps({"command": " ".join(sys.argv), "rows": rows, "table": table(rows),
                                         "provenance": provenance(seeds={"train_seed": TrainConfig().seed},
                                                                  data=[a.data], steps=a.steps, n=a.n)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
