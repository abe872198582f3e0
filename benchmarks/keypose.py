"""Key-pose search benchmark: how well, how fast and how realistically each search method meets key poses.

Queries (seeded): a random window of the TEST split and 1 or 3 of its frames as key poses, free to
land at any frame of the generated clip. Methods (dcmm.edit.search_keys):
  paper      one CMA-ES run (SearchConfig defaults: population 10, sigma 1, tolerance 0.01)
  restarts4  4 CMA-ES runs evaluated as one generator batch, the best wins
  refine100  CMA-ES, then 100 Adam steps of gradient refinement on z
  grad300x4  Adam alone from 4 random latents, 300 steps
  retrieval  no generator: the TRAIN window minimising the same objective (exhaustive)
Per method and number of keys: success rate at the objective tolerance, success at a mean joint-angle
error of at most 1 and 2 degrees, time and iterations (median, 90th percentile), mean objective, mean
key error in degrees, and realism: the distance (whole window, normalised features) of the result to
its nearest training window (every 10th), next to the same figure for the query windows themselves.

    python benchmarks/keypose.py --data dataset.safetensors [--model model.safetensors] [--queries 100]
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
from dcmm.edit import Key, SearchConfig, channel_weights, search_keys  # noqa: E402
from dcmm.evaluate import nearest_distances  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.modelfile import load_model  # noqa: E402

DEFAULT_OUT = Path(__file__).parent / "results" / "keypose.json"


def methods(max_iter: int, refine_steps: int, grad_steps: int) -> dict[str, dict]:
    """SearchConfig overrides per method (seed added per query)."""
    return {
        "paper": dict(max_iter=max_iter),
        "restarts4": dict(max_iter=max_iter, restarts=4),
        "refine100": dict(max_iter=max_iter, refine_steps=refine_steps),
        "grad300x4": dict(gradient_only=grad_steps, restarts=4),
    }


def make_queries(ds: MotionDataset, n: int, seed: int) -> list[dict]:
    """Alternately 1 and 3 keys, each from a random test window at distinct random frames."""
    rng = np.random.default_rng(seed)
    test = ds.window_indices("test")
    T = ds.config.window
    out = []
    for q in range(n):
        k = 1 if q % 2 == 0 else 3
        w = int(rng.choice(test))
        frames = sorted(int(f) for f in rng.choice(T, k, replace=False))
        out.append({"query": q, "window": w, "frames": frames, "n_keys": k})
    return out


class Retrieval:
    """The training window minimising sum_k min_f ||W (x_f - P_k)|| (the search objective), exhaustively.

    Dense windows overlap, so the distance of every frame to every key is computed once (in chunks of
    frames) and each window takes the minimum over its own frames (in chunks of windows).
    """

    def __init__(self, ds: MotionDataset, weights: np.ndarray, chunk: int = 16384):
        self.chunk = chunk
        self.ids = ds.window_indices("train")
        self.index = torch.from_numpy(ds.frame_index(self.ids))  # (W, T) rows of ds.frames
        self.frames = torch.from_numpy(np.ascontiguousarray(ds.frames, dtype=np.float32))
        self.W = torch.tensor(weights, dtype=torch.float32)

    @torch.no_grad()
    def search(self, poses: np.ndarray) -> tuple[int, float, list[int], float]:
        """(window id, objective, landed frame per key, seconds) for key poses (K, D)."""
        t0 = time.perf_counter()
        P = torch.tensor(poses, dtype=torch.float32) * self.W  # (K, D)
        d = torch.cat([(self.frames[i:i + self.chunk, None] * self.W - P[None]).pow(2).sum(-1)
                       for i in range(0, len(self.frames), self.chunk)]).clamp_min(1e-12).sqrt()  # (F, K)
        best = (np.inf, -1, None)
        for i in range(0, len(self.ids), self.chunk):
            per_frame = d[self.index[i:i + self.chunk]]  # (C, T, K)
            per_key, where = per_frame.min(dim=1)  # (C, K)
            err = per_key.sum(-1)
            j = int(torch.argmin(err))
            if float(err[j]) < best[0]:
                best = (float(err[j]), int(self.ids[i + j]), where[j].tolist())
        return best[1], best[0], best[2], time.perf_counter() - t0


def key_errors_deg(spec, clip: np.ndarray, poses: np.ndarray, frames: list[int]) -> list[float]:
    """Per key: mean over angle channels of |difference| in degrees (as dcmm.edit._result)."""
    scale = spec.channel_scale()
    angle = np.array([spec.is_angle(n) for n in spec.names])
    return [float(np.mean(np.abs(clip[f] - p)[angle] * scale[angle])) for p, f in zip(poses, frames)]


def summarise(rows: list[dict], tol: float) -> dict:
    err = np.array([r["error"] for r in rows])
    deg = np.array([np.mean(r["key_errors_deg"]) for r in rows])
    sec = np.array([r["seconds"] for r in rows])
    its = np.array([r["iterations"] for r in rows], float)
    evals = np.array([r["evaluations"] for r in rows], float)
    return {
        "n": len(rows),
        "success_tol": float(np.mean(err < tol)),
        "success_1deg": float(np.mean(deg <= 1.0)),
        "success_2deg": float(np.mean(deg <= 2.0)),
        "seconds_median": float(np.median(sec)), "seconds_p90": float(np.percentile(sec, 90)),
        "iterations_median": float(np.median(its)), "iterations_p90": float(np.percentile(its, 90)),
        "evaluations_median": float(np.median(evals)),
        "error_mean": float(err.mean()),
        "key_error_deg_mean": float(deg.mean()),
        "realism_mean": float(np.mean([r["realism"] for r in rows])),
    }


def format_table(summary: dict, real: dict) -> str:
    head = ("| method | keys | n | ok@tol | <=1 deg | <=2 deg | s median | s p90 | iters median | iters p90 "
            "| evals median | error | key err deg | realism (nn train) |")
    lines = [head, "|" + "---|" * 14]
    for (name, k), s in summary.items():
        lines.append(f"| {name} | {k} | {s['n']} | {s['success_tol']:.0%} | {s['success_1deg']:.0%} | "
                     f"{s['success_2deg']:.0%} | {s['seconds_median']:.2f} | {s['seconds_p90']:.2f} | "
                     f"{s['iterations_median']:.0f} | {s['iterations_p90']:.0f} | {s['evaluations_median']:.0f} | "
                     f"{s['error_mean']:.3f} | "
                     f"{s['key_error_deg_mean']:.2f} | {s['realism_mean']:.2f} |")
    lines.append(f"\nrealism of the query windows themselves (real test motion): {real['mean']:.2f} "
                 f"(median {real['median']:.2f})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default=None, help="model file (default: the shipped model)")
    p.add_argument("--data", required=True, help="dataset file from `dcmm prepare` (the model's training data)")
    p.add_argument("--queries", type=int, default=100, help="number of queries (half 1-key, half 3-key)")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="JSON results file")
    p.add_argument("--seed", type=int, default=0, help="seed of the queries and of the searches")
    p.add_argument("--max-iter", type=int, default=1000, help="CMA-ES iteration cap (paper: 1000)")
    p.add_argument("--refine-steps", type=int, default=100, help="Adam steps of the refine method")
    p.add_argument("--grad-steps", type=int, default=300, help="Adam steps of the gradient-only method")
    p.add_argument("--methods", nargs="+", default=None, help="subset of methods to run (default: all)")
    a = p.parse_args(argv)

    m = load_model(a.model)
    ds = MotionDataset.load(a.data)
    if m.spec.names != ds.spec.names or not (np.allclose(m.spec.lo, ds.spec.lo) and np.allclose(m.spec.hi, ds.spec.hi)):
        raise SystemExit(f"{a.data}: its feature layout or scaling differs from the model's; use the model's dataset")
    G, spec = m.net, m.spec
    tol = SearchConfig().tol
    todo = methods(a.max_iter, a.refine_steps, a.grad_steps)
    names = a.methods or [*todo, "retrieval"]
    unknown = set(names) - {*todo, "retrieval"}
    if unknown:
        raise SystemExit(f"unknown methods {sorted(unknown)}; choose from {[*todo, 'retrieval']}")

    train_ids = ds.window_indices("train")
    reference = ds.windows(train_ids[::10])  # realism reference set (dense windows overlap heavily)
    retrieval = Retrieval(ds, channel_weights(spec, "normalised")) if "retrieval" in names else None
    queries = make_queries(ds, a.queries, a.seed)
    real_nn = nearest_distances(ds.windows(np.array([q["window"] for q in queries])), reference)
    print(f"{len(queries)} queries, model {a.model or 'shipped'} ({m.info.get('steps')} steps), "
          f"{len(train_ids)} train windows; methods {names}", file=sys.stderr)

    records = []
    t_start = time.perf_counter()
    for q in queries:
        window = ds.windows(np.array([q["window"]]))[0].astype(np.float64)
        poses = window[q["frames"]]
        keys = [Key(pose=pp, label=f"w{q['window']}:{f}") for pp, f in zip(poses, q["frames"])]
        for name in names:
            if name == "retrieval":
                w, err, frames, sec = retrieval.search(poses)
                clip = ds.windows(np.array([w]))[0]
                rec = {"error": err, "key_frames": frames, "key_errors_deg": key_errors_deg(spec, clip, poses, frames),
                       "iterations": 0, "evaluations": len(retrieval.ids), "seconds": sec, "train_window": w}
            else:
                r = search_keys(G, spec, keys, SearchConfig(seed=a.seed * 100_003 + q["query"], **todo[name]))
                clip = r.clip
                rec = r.to_json()
            rec["realism"] = float(nearest_distances(clip[None], reference)[0])
            records.append({"method": name, **q, **rec})
        done = [r for r in records if r["query"] == q["query"]]
        print(f"query {q['query'] + 1}/{len(queries)} ({q['n_keys']} keys, {time.perf_counter() - t_start:.0f} s): "
              + ", ".join(f"{r['method']} {r['error']:.3f}/{np.mean(r['key_errors_deg']):.2f}deg" for r in done),
              file=sys.stderr, flush=True)

    summary = {}
    for name in names:
        for k in sorted({q["n_keys"] for q in queries}):
            rows = [r for r in records if r["method"] == name and r["n_keys"] == k]
            summary[(name, k)] = summarise(rows, tol)
    real = {"mean": float(real_nn.mean()), "median": float(np.median(real_nn))}
    print(format_table(summary, real))
    result = {
        "command": " ".join(sys.argv),
        "model": str(a.model or "shipped"), "model_info": {"steps": m.info.get("steps")},
        "data": str(a.data), "queries": a.queries, "seed": a.seed, "max_iter": a.max_iter,
        "refine_steps": a.refine_steps, "grad_steps": a.grad_steps, "tol": tol,
        "methods": {k: v for k, v in todo.items() if k in names},
        "summary": [{"method": n, "n_keys": k, **s} for (n, k), s in summary.items()],
        "query_realism": real,
        "records": records,
        "seconds_total": time.perf_counter() - t_start,
    }
    atomic_write_text(a.out, json.dumps(result, indent=1))
    print(f"wrote {a.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
