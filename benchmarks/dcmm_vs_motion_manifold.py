"""The paper's comparison, reproduced: key-pose search in DCMM's 50-dim latent space against the
3840-dim code of the Motion Manifold autoencoder (Holden et al. 2016), with the same CMA-ES code.

Same queries for every method: a random TEST window and 3 of its frames as key poses. Methods:
  dcmm paper        DCMM, one CMA-ES run (population 10, sigma 1), up to 1000 iterations
  dcmm fast         DCMM, the default method (screened starts + Adam), for reference
  mm full           Motion Manifold code, full-covariance CMA-ES, up to 10,000 iterations
  mm diagonal       Motion Manifold code, diagonal CMA-ES (the variant that scales), up to 10,000
Every run also stops at the wall-clock cap (``--cap`` seconds; stated in the output). Reported per
method: latent dims, iterations and seconds until the error first fell below the tolerance (0.01, the
paper's) or 1 / 2 degrees of mean key error, final error, fraction converged, and realism of the
result: the distance of the whole window to its nearest training window (normalised features) and its
mean world-space joint jerk, with the query windows' own figures printed beside them.
The paper: DCMM converged within 1000 iterations (~10 s); the Motion Manifold had not converged after
10,000 iterations (~40 min) and produced abnormal motion.

    python benchmarks/dcmm_vs_motion_manifold.py --data dataset.safetensors [--queries 4] [--cap 90]
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from dcmm.data import MotionDataset  # noqa: E402
from dcmm.search import Key, method_config, search_keys  # noqa: E402
from dcmm.evaluate import joint_motion_stats, keypose_queries, nearest_distances  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.provenance import provenance  # noqa: E402
from dcmm.modelfile import DEFAULT_BASELINE, load_model  # noqa: E402

DEFAULT_OUT = Path(__file__).parent / "results" / "dcmm_vs_motion_manifold.json"


def run(G, spec, keys, cfg, cap: float) -> dict:
    """One search with a wall-clock cap; records when the error first fell below the tolerance."""
    t0 = time.perf_counter()
    first = {}

    def callback(it: int, best: float) -> bool:
        if best < cfg.tol and "tol" not in first:
            first["tol"] = (it, time.perf_counter() - t0)
        return time.perf_counter() - t0 > cap

    r = search_keys(G, spec, keys, cfg, callback=callback)
    deg = float(np.mean(r.key_errors_deg))
    return {"error": r.error, "key_error_deg": deg, "iterations": r.iterations, "seconds": r.seconds,
            "capped": r.seconds > cap, "tol_iteration": first.get("tol", (None, None))[0],
            "tol_seconds": first.get("tol", (None, None))[1], "clip": r.clip}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="dataset file from `dcmm prepare` (the models' training data)")
    p.add_argument("--model", default=None, help="DCMM model (default: the shipped one)")
    p.add_argument("--baseline", default=str(DEFAULT_BASELINE), help="Motion Manifold model (default: shipped)")
    p.add_argument("--queries", type=int, default=4, help="3-key queries from test windows")
    p.add_argument("--cap", type=float, default=90.0, help="wall-clock cap per search, seconds")
    p.add_argument("--mm-iter", type=int, default=10_000, help="iteration budget of the baseline (paper: 10,000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(DEFAULT_OUT), help="JSON results file")
    a = p.parse_args(argv)

    dcmm, mm = load_model(a.model), load_model(a.baseline)
    ds = MotionDataset.load(a.data)
    dcmm.spec.check_layout(ds.spec, a.data)
    mm.spec.check_layout(ds.spec, a.baseline)
    spec = ds.spec
    methods = {
        "dcmm paper": (dcmm.generator, method_config("paper")),
        "dcmm fast": (dcmm.generator, method_config("fast")),
        "mm full": (mm.generator, method_config("paper", max_iter=a.mm_iter, prior=0.0)),
        "mm diagonal": (mm.generator, method_config("paper", max_iter=a.mm_iter, prior=0.0, diagonal=True)),
    }
    dims = {"dcmm paper": dcmm.latent_dim, "dcmm fast": dcmm.latent_dim, "mm full": mm.latent_dim,
            "mm diagonal": mm.latent_dim}
    reference = ds.windows(ds.window_indices("train")[::10])
    queries = keypose_queries(ds, a.queries, a.seed, keys=(3,))
    print(f"{len(queries)} queries of 3 keys; wall-clock cap {a.cap:.0f} s per search; baseline budget "
          f"{a.mm_iter} iterations", file=sys.stderr)
    records = []
    t_start = time.perf_counter()
    for q in queries:
        window = ds.windows(np.array([q["window"]]))[0].astype(np.float64)
        keys = [Key(pose=window[f]) for f in q["frames"]]
        _, jerk_q, _ = joint_motion_stats(spec, window[None])
        for name, (G, cfg) in methods.items():
            cfg.seed = a.seed * 100_003 + q["query"]
            rec = run(G, spec, keys, cfg, a.cap)
            clip = np.clip(rec.pop("clip"), -1.0, 1.0)
            rec["realism"] = float(nearest_distances(clip[None], reference)[0])
            rec["query_realism"] = float(nearest_distances(window[None], reference)[0])
            rec["jerk"], rec["query_jerk"] = joint_motion_stats(spec, clip[None])[1], jerk_q
            records.append({"method": name, **q, **rec})
            print(f"query {q['query'] + 1}/{len(queries)} {name}: error {rec['error']:.3f} "
                  f"({rec['key_error_deg']:.2f} deg) after {rec['iterations']} iterations, {rec['seconds']:.1f} s"
                  f"{' (capped)' if rec['capped'] else ''} [{time.perf_counter() - t_start:.0f} s]",
                  file=sys.stderr, flush=True)

    summary = []
    for name in methods:
        rows = [r for r in records if r["method"] == name]
        tol_hits = [r for r in rows if r["tol_iteration"] is not None]
        summary.append({
            "method": name, "latent_dims": dims[name], "n": len(rows),
            "converged_tol": len(tol_hits) / len(rows),
            "within_1deg": float(np.mean([r["key_error_deg"] <= 1 for r in rows])),
            "within_2deg": float(np.mean([r["key_error_deg"] <= 2 for r in rows])),
            "iterations_median": float(np.median([r["iterations"] for r in rows])),
            "seconds_median": float(np.median([r["seconds"] for r in rows])),
            "tol_iterations_median": float(np.median([r["tol_iteration"] for r in tol_hits])) if tol_hits else None,
            "error_mean": float(np.mean([r["error"] for r in rows])),
            "key_error_deg_mean": float(np.mean([r["key_error_deg"] for r in rows])),
            "realism_mean": float(np.mean([r["realism"] for r in rows])),
            "jerk_mean": float(np.mean([r["jerk"] for r in rows])),
            "capped": int(sum(r["capped"] for r in rows)),
        })
    q_real = float(np.mean([r["query_realism"] for r in records]))
    lines = [f"wall-clock cap: {a.cap:.0f} s per search; tolerance {method_config().tol}; {len(queries)} queries of 3 keys",
             "| method | latent dims | converged @tol | <=1 deg | <=2 deg | iterations (median) | seconds (median) | "
             "capped | error | key err deg | realism (nn train) | jerk cm/s^3 |", "|" + "---|" * 12]
    for s in summary:
        lines.append(f"| {s['method']} | {s['latent_dims']} | {s['converged_tol']:.0%} | {s['within_1deg']:.0%} | "
                     f"{s['within_2deg']:.0%} | {s['iterations_median']:.0f} | {s['seconds_median']:.1f} | "
                     f"{s['capped']}/{s['n']} | {s['error_mean']:.3f} | {s['key_error_deg_mean']:.2f} | "
                     f"{s['realism_mean']:.2f} | {s['jerk_mean']:.0f} |")
    q_jerk = float(np.mean([r["query_jerk"] for r in records]))
    lines.append(f"\nthe query windows themselves (real test motion): realism {q_real:.2f}, jerk {q_jerk:.0f} cm/s^3")
    print("\n".join(lines))
    atomic_write_text(a.out, json.dumps({
        "command": " ".join(sys.argv), "cap_seconds": a.cap, "mm_iter": a.mm_iter, "queries": a.queries,
        "dcmm_model": {"path": str(a.model or "shipped"), "steps": dcmm.info.get("steps")},
        "baseline": {"path": a.baseline, "steps": mm.info.get("steps")},
        "summary": summary, "query_realism": q_real, "query_jerk": q_jerk, "records": records,
        "seconds_total": time.perf_counter() - t_start, "table": "\n".join(lines),
        "provenance": provenance(seeds={"seed": a.seed}, data=[a.data, a.model, a.baseline])}, indent=1))
    print(f"wrote {a.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
