"""Key-pose search: seeded queries (a random test window and one or three of its frames as key
poses), searched with each model's method and with retrieval from the training windows; success
rates, times, iterations, key errors and realism (distance to the nearest training window)."""
from __future__ import annotations

import numpy as np
from tqdm import tqdm

from dcmm.data import MotionDataset
from dcmm.evaluate.quality import nearest_distances
from dcmm.features import FeatureSpec
from dcmm.models import ModelKind
from dcmm.retrieval import Retrieval
from dcmm.search import DEFAULT_METHOD, Key, SearchConfig, channel_weights, method_config, pose_error_deg, search_keys


def keypose_queries(ds: MotionDataset, n: int, seed: int, keys: tuple[int, ...] = (1, 3)) -> list[dict]:
    """``n`` seeded queries per number of keys: a random TEST window and that many distinct random
    frames of it as key poses (free to land at any frame). Alternates the key counts."""
    rng = np.random.default_rng(seed)
    test = ds.window_indices("test")
    T = ds.config.window
    out = []
    for q in range(n * len(keys)):
        k = keys[q % len(keys)]
        w = int(rng.choice(test))
        frames = sorted(int(f) for f in rng.choice(T, k, replace=False))
        out.append({"query": q, "window": w, "frames": frames, "n_keys": k})
    return out


def key_errors_deg(spec: FeatureSpec, clip: np.ndarray, poses: np.ndarray, frames: list[int]) -> list[float]:
    """Per key: mean over angle channels of |difference| in degrees (as search results report it)."""
    return [pose_error_deg(spec, clip[f], p) for p, f in zip(poses, frames)]


def summarise_search(rows: list[dict], tol: float) -> dict:
    """Success rates, times, iterations, errors and realism of a list of search records."""
    err = np.array([r["error"] for r in rows])
    deg = np.array([np.nanmean(r["key_errors_deg"]) if np.isfinite(r["key_errors_deg"]).any() else np.nan
                    for r in rows])  # NaN: joint-position keys only
    angles = deg[np.isfinite(deg)]
    cm = [np.nanmean(r["key_errors_cm"]) for r in rows if np.isfinite(r.get("key_errors_cm", [np.nan])).any()]
    sec = np.array([r["seconds"] for r in rows])
    its = np.array([r["iterations"] for r in rows], float)
    evals = np.array([r["evaluations"] for r in rows], float)
    return {
        "n": len(rows),
        "success_tol": float(np.mean(err < tol)),
        "success_1deg": float(np.mean(angles <= 1.0)) if len(angles) else float("nan"),  # searches with pose keys
        "success_2deg": float(np.mean(angles <= 2.0)) if len(angles) else float("nan"),
        "seconds_median": float(np.median(sec)), "seconds_p90": float(np.percentile(sec, 90)),
        "iterations_median": float(np.median(its)), "iterations_p90": float(np.percentile(its, 90)),
        "evaluations_median": float(np.median(evals)),
        "error_mean": float(err.mean()),
        "key_error_deg_mean": float(np.mean(angles)) if len(angles) else float("nan"),
        "key_error_deg_median": float(np.median(angles)) if len(angles) else float("nan"),
        "key_error_cm_mean": float(np.mean(cm)) if cm else float("nan"),
        "in_order": float(np.mean([np.all(np.diff(r["key_frames"]) > 0) for r in rows])),  # keys land in the order given
        **{f"{k}_mean": float(np.mean([r[k] for r in rows])) if k in rows[0] else float("nan")
           for k in ("realism", "peak_accel", "jerk", "latent_norm_raw")},
    }


def search_config_for(kind: ModelKind | str, method: str | None = None, **overrides):
    """The search settings used for a model kind: DCMM's default method (or ``method``); the Motion
    Manifold's 3840-dim code with the diagonal CMA-ES variant that scales (its prior is off anyway)."""
    if ModelKind(kind) is ModelKind.DCMM:
        return method_config(method or DEFAULT_METHOD, **overrides)
    return method_config("paper", diagonal=True, **overrides)


def keypose_methods(m, baseline=None) -> dict[str, tuple]:
    """``name -> (generator, kind, method or None)`` compared for loaded model ``m``: DCMM's default,
    fast and paper methods (one search for other kinds), and the Motion Manifold ``baseline``."""
    if m.kind is ModelKind.DCMM:
        models = {f"dcmm ({DEFAULT_METHOD}, default)": (m.generator, ModelKind.DCMM, DEFAULT_METHOD),
                  "dcmm (fast, no detail code)": (m.generator, ModelKind.DCMM, "fast"),
                  "dcmm (paper CMA-ES)": (m.generator, ModelKind.DCMM, "paper")}
    else:
        models = {str(m.kind): (m.generator, m.kind, None)}
    if baseline is not None and m.kind is not ModelKind.MOTION_MANIFOLD:
        models["motion manifold (diagonal CMA-ES)"] = (baseline.generator, ModelKind.MOTION_MANIFOLD, None)
    return models


def _search_records(models: dict[str, tuple], ds: MotionDataset, queries: list[dict], reference: np.ndarray,
                    max_iter: int, seed: int, progress: bool, retrieval: bool) -> list[dict]:
    """One record per query and method (the models', then retrieval's), with its realism."""
    spec = ds.spec
    R = Retrieval(ds, channel_weights(spec, "normalised")) if retrieval else None
    records = []
    for q in tqdm(queries, desc="key-pose search", disable=not progress):
        window = ds.windows(np.array([q["window"]]))[0].astype(np.float64)
        poses = window[q["frames"]]
        keys = [Key(pose=p, label=f"w{q['window']}:{f}") for p, f in zip(poses, q["frames"])]
        for name, (G, kind, method) in models.items():
            r = search_keys(G, spec, keys, search_config_for(kind, method, seed=seed * 100_003 + q["query"],
                                                             max_iter=max_iter))
            rec = r.to_json()
            rec["realism"] = float(nearest_distances(r.clip[None], reference)[0])
            records.append({"method": name, **q, **rec})
        if R is not None:
            w, err, frames, sec = R.search(poses)
            clip = ds.windows(np.array([w]))[0]
            records.append({"method": "retrieval", **q, "error": err, "key_frames": frames,
                            "key_errors_deg": key_errors_deg(spec, clip, poses, frames), "iterations": 0,
                            "evaluations": len(R.ids), "seconds": sec, "train_window": w,
                            "realism": float(nearest_distances(clip[None], reference)[0])})
    return records


def keypose_section(models: dict[str, tuple], ds: MotionDataset, queries: list[dict], reference: np.ndarray,
                    max_iter: int, seed: int, progress: bool = True, retrieval: bool = True) -> dict:
    """Search every query with every model (``name -> (generator, kind, method or None)``) and with
    retrieval. Searches are capped at ``max_iter`` CMA-ES generations or Adam steps."""
    records = _search_records(models, ds, queries, reference, max_iter, seed, progress, retrieval)
    tol = SearchConfig().tol
    summary = []
    for name in dict.fromkeys(r["method"] for r in records):
        for k in sorted({q["n_keys"] for q in queries}):
            rows = [r for r in records if r["method"] == name and r["n_keys"] == k]
            summary.append({"method": name, "n_keys": k, **summarise_search(rows, tol)})
    real = nearest_distances(ds.windows(np.array([q["window"] for q in queries])), reference)
    return {"summary": summary, "query_realism": float(real.mean()), "max_iter": max_iter, "tol": tol,
            "records": records}
