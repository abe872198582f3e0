"""Time `dcmm prepare` on the whole shared zip (goal: under 60 s on the project's 2-core machine).

Prints a table and writes JSON. The baseline in the same run is the BVH reader alone (parsing every
file once, single process), so the ratio shows what features and windowing cost on top of I/O.

    python benchmarks/prepare.py [--zip ../shared/data/bandai-namco-motiondataset-2.zip] [--source-stride 1]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

from dcmm.data import PrepareConfig, prepare
from dcmm.io.bvh import parse_bvh
from dcmm.io.files import atomic_write_text, iter_bvh_sources
from dcmm.provenance import provenance

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--zip", default=str(ROOT.parent / "shared/data/bandai-namco-motiondataset-2.zip"))
    p.add_argument("--source-stride", type=int, default=1, help="dense windows (1) or None-like 0 for stride 10")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/prepare.json"))
    a = p.parse_args()
    if not Path(a.zip).exists():
        raise SystemExit(f"dataset not found: {a.zip}")

    t = time.perf_counter()
    n = sum(parse_bvh(text, name).num_frames > 0 for name, text in iter_bvh_sources([a.zip]))
    t_read = time.perf_counter() - t

    cfg = PrepareConfig(source_stride=a.source_stride or None)
    t = time.perf_counter()
    ds = prepare([a.zip], cfg, progress=False, workers=a.workers)
    t_prep = time.perf_counter() - t

    rows = {"files": n, "windows": ds.summary["windows"], "windows_train": ds.summary["windows_train"],
            "windows_test": ds.summary["windows_test"], "pose_dims": ds.spec.dim,
            "read_only_s": round(t_read, 2), "prepare_s": round(t_prep, 2), "ratio": round(t_prep / t_read, 2),
            "under_60s": t_prep < 60, "cpus": os.cpu_count(), "machine": platform.processor() or platform.machine(),
            "source_stride": cfg.source_stride, "workers": a.workers or min(8, os.cpu_count() or 1)}
    print("| what | value |\n|---|---|")
    for k, v in rows.items():
        print(f"| {k} | {v} |")
    rows["provenance"] = provenance(data=[a.zip])
    atomic_write_text(a.out, json.dumps(rows, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
