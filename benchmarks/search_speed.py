"""Speed of the default key-pose search with the exact-key warp against the search as it was before
(torch.optim.Adam, no warp), in one run: per search and per ``dcmm keypose`` process.

Per search (in this process, one thread, both variants warmed up first, alternating query by query):
- reference: the default method with ``torch.optim.Adam`` (what the search used before
  ``dcmm.search.adam``), the raw result, no warp;
- default: the default method as shipped (``dcmm.search.adam``) plus the pins and the warp that
  ``dcmm keypose`` adds (at the model's rate), so the ratio is what a user pays for exact keys.
Both give the same latent bit for bit (checked). Queries: a random TEST-split window and 3 of its
frames as free keys (seeded). Per process: ``dcmm keypose`` with 3 keys from a 30 fps test file,
default against the reference (``--no-exact`` with ``torch.optim.Adam`` patched in), alternating;
CPU seconds are the figure to compare on a shared machine (wall time there is mostly waiting).

    python benchmarks/search_speed.py --data data/bandai.safetensors [--queries 20] [--process-runs 3]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import dcmm.search.optimise as optimise
from dcmm.data import MotionDataset
from dcmm.features import decode_normalised
from dcmm.io.files import atomic_write_text
from dcmm.modelfile import DEFAULT_MODEL, load_model
from dcmm.provenance import provenance
from dcmm.search import Key, method_config, search_keys
from dcmm.search.adam import Adam
from dcmm.search.warp import WarpConfig, pins_from_keys, warp_to_pins

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from keypose import keypose_args, keypose_take, time_processes  # noqa: E402  (the process timing keypose.py reports)

REFERENCE_PROCESS = ("import sys, torch, dcmm.search.optimise as o; o.Adam = torch.optim.Adam; "
                     "from dcmm.cli import main; sys.argv[0] = 'dcmm'; main()")


def queries(ds: MotionDataset, n: int, seed: int) -> list[list[Key]]:
    rng = np.random.default_rng(seed)
    wins = rng.choice(ds.window_indices("test"), size=n, replace=False)
    out = []
    for w, x in zip(wins, ds.windows(wins)):
        frames = np.sort(rng.choice(np.arange(1, x.shape[0] - 1), size=3, replace=False))
        lrot, lpos = decode_normalised(ds.spec, x)
        out.append([Key(pose=x[f], local_rot=lrot[f], local_pos=lpos[f], label=f"w{w}:{f}") for f in frames])
    return out


def timed(fn) -> tuple[object, float, float]:
    w, c = time.perf_counter(), time.process_time()
    r = fn()
    return r, time.perf_counter() - w, time.process_time() - c


def per_search(m, keys_list: list[list[Key]], method: str) -> list[dict]:
    cfg = method_config(method)

    def reference(keys):
        optimise.Adam = torch.optim.Adam
        try:
            return search_keys(m.net, m.spec, keys, cfg)
        finally:
            optimise.Adam = Adam

    def default(keys):
        r = search_keys(m.net, m.spec, keys, cfg)
        lrot, lpos = decode_normalised(m.spec, r.clip)
        pins = pins_from_keys(m.spec, keys, list(r.key_frames), m.spec.fps, len(r.clip))
        warp_to_pins(m.spec, lrot, lpos, m.spec.fps, pins, WarpConfig())
        return r

    reference(keys_list[0]), default(keys_list[0])  # warm-up: imports, first-call allocations
    rows = []
    for i, keys in enumerate(keys_list):
        order = [("reference", reference), ("default", default)][::1 if i % 2 == 0 else -1]
        row = {"query": i}
        results = {}
        for name, fn in order:
            results[name], row[f"{name}_s"], row[f"{name}_cpu_s"] = timed(lambda: fn(keys))
        row["same_latent"] = bool(np.array_equal(results["reference"].z, results["default"].z))
        rows.append(row)
    return rows


def per_process(ds: MotionDataset, data: str, runs: int, seed: int) -> dict:
    name, text = keypose_take(ds, data, seed)  # a test file's BVH, from the dataset's own zip
    with tempfile.TemporaryDirectory() as tmp:
        bvh = Path(tmp) / "keys.bvh"
        bvh.write_text(text)
        args = keypose_args(bvh, Path(tmp) / "out.bvh", seed)
        out = time_processes({"default": [sys.executable, "-m", "dcmm.cli", *args],
                              "reference": [sys.executable, "-c", REFERENCE_PROCESS, *args, "--no-exact"]},
                             runs, alternate=True)
    out = {"source": name.split("::")[-1], "runs": runs} | out
    out["default_over_reference_cpu"] = out["default_cpu_median"] / out["reference_cpu_median"]
    out["default_over_reference"] = out["default_median"] / out["reference_median"]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="dataset file from `dcmm prepare` (the test split gives the keys)")
    p.add_argument("--model", default=str(DEFAULT_MODEL))
    p.add_argument("--method", default=None, help="search method (default: the default method)")
    p.add_argument("--queries", type=int, default=20)
    p.add_argument("--process-runs", type=int, default=3, help="runs of each `dcmm keypose` process (0 = none)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/search_speed.json"))
    a = p.parse_args()
    torch.set_num_threads(1)
    from dcmm.search.config import DEFAULT_METHOD

    method = a.method or DEFAULT_METHOD
    m, ds = load_model(a.model), MotionDataset.load(a.data)
    rows = per_search(m, queries(ds, a.queries, a.seed), method)
    ratio = [r["default_cpu_s"] / r["reference_cpu_s"] for r in rows]
    summary = {k: float(np.median([r[k] for r in rows])) for k in ("reference_s", "default_s", "reference_cpu_s",
                                                                  "default_cpu_s")}
    summary |= {"default_over_reference_cpu_median": float(np.median(ratio)),
                "default_over_reference_cpu_max": float(np.max(ratio)),
                "same_latent": all(r["same_latent"] for r in rows)}
    proc = per_process(ds, a.data, a.process_runs, a.seed) if a.process_runs else None
    cpu = torch.backends.cpu.get_cpu_capability()
    print(f"key-pose search speed ({method}, {len(rows)} queries of 3 keys, CPU {cpu})")
    print("| what | reference (torch.optim.Adam, no warp) | default (+ warp) | ratio |")
    print("|---|---|---|---|")
    print(f"| one search, CPU s (median) | {summary['reference_cpu_s']:.3f} | {summary['default_cpu_s']:.3f} | "
          f"{summary['default_over_reference_cpu_median']:.3f} (max {summary['default_over_reference_cpu_max']:.3f}) |")
    if proc:
        print(f"| `dcmm keypose` process, CPU s (median of {proc['runs']}) | {proc['reference_cpu_median']:.2f} | "
              f"{proc['default_cpu_median']:.2f} | {proc['default_over_reference_cpu']:.3f} |")
    print(f"same latent in every query: {summary['same_latent']}")
    cmd = " ".join(["python", "benchmarks/search_speed.py", *sys.argv[1:]])
    atomic_write_text(a.out, json.dumps({"command": cmd, "method": method, "summary": summary, "process": proc,
                                         "rows": rows, "provenance": provenance(seeds={"queries": a.seed},
                                                                                data=[a.data, a.model])}, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
