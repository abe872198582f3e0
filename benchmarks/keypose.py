"""Key-pose search benchmark: how well, how fast and how realistically each search method meets key poses.

Queries (seeded): a random window of the TEST split and 1 or 3 of its frames as key poses, free to
land at any frame of the generated clip. Methods (dcmm.search.search_keys):
  paper      one CMA-ES run (population 10, sigma 1, tolerance 0.01; capped at --max-iter)
  restarts   4 CMA-ES runs evaluated as one generator batch, the best wins
  refine     CMA-ES, then 100 Adam steps of gradient refinement on z
  gradient   Adam alone from 4 random latents, 300 steps
  fast       512 random latents screened in one batch, then 100 Adam steps from the 4 best
  precise    fast with 60 Adam steps on z, then 60 Adam steps on a stage-4 detail code (dcmm.search)
  retrieval  no generator: the TRAIN window minimising the same objective (exhaustive)
Key kinds (``--keys``): ``free`` (the paper's: any frame), ``timed`` (each key at its own frame of the
query window), ``partial`` (upper-body joints only; the error counts those), ``position`` (world
positions of both hands and feet at each key frame, timed; error in cm). Retrieval answers free keys.
Per method and number of keys: success rate at the objective tolerance, success at a mean joint-angle
error of at most 1 and 2 degrees, time and iterations (median, 90th percentile), mean objective, mean
key error in degrees, and realism: the distance (whole window, normalised features) of the result to
its nearest training window (every 10th), and smoothness: the clip's peak joint acceleration (cm/s^2,
world space) and mean jerk (cm/s^3), each next to the same figure for the query windows themselves.

Exact keys (dcmm.search.warp): every result is also warped so that its keys hold exactly (at the model's
rate); per method, before and after: the key error (mean rotation angle of the pinned joints against
the key pose, degrees), the warp size (largest offset per key, mean, and the largest anywhere),
the jerk the warp adds (%) and realism, peak acceleration and jerk after it. Retrieval plus the same
warp is the baseline a motion-matching user could build. ``--edit 10 20 40`` runs every query once per
angle with edited keys: each key pose with 2-4 seeded joints turned by that many degrees about a
seeded axis (an animator's edit: poses the model never saw).

    python benchmarks/keypose.py --data dataset.safetensors [--model model.safetensors] [--queries 100]
        [--methods precise fast retrieval] [--set detail_weight=1000 --label w1000] [--edit 10 20 40]
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from dcmm.data import MotionDataset  # noqa: E402
from dcmm.evaluate import (clip_positions, joint_motion_stats, key_errors_deg, keypose_queries,  # noqa: E402
                           nearest_distances, summarise_search)
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.modelfile import load_model  # noqa: E402
from dcmm.provenance import provenance  # noqa: E402
from dcmm.retrieval import Retrieval  # noqa: E402
from dcmm.search import METHODS, Key, SearchConfig, channel_weights, search_keys  # noqa: E402
from dcmm.search.warp import KERNELS, WarpConfig  # noqa: E402

DEFAULT_OUT = Path(__file__).parent / "results" / "keypose.json"
KEY_KINDS = ("free", "timed", "partial", "position")
UPPER_BODY = ("Spine", "Chest", "Neck", "Head", "Shoulder_L", "UpperArm_L", "LowerArm_L", "Hand_L",
              "Shoulder_R", "UpperArm_R", "LowerArm_R", "Hand_R")
END_EFFECTORS = ("Hand_L", "Hand_R", "Foot_L", "Foot_R")


def make_keys(kind: str, spec, ds: MotionDataset, q: dict, poses: np.ndarray) -> list[Key]:
    """The query's keys of one kind (``KEY_KINDS``); joints this skeleton lacks are left out."""
    labels = [f"w{w}:{f}" for w, f in zip(q["windows"], q["frames"])]
    if kind == "free":
        return [Key(pose=p, label=lab) for p, lab in zip(poses, labels)]
    if kind == "timed":
        return [Key(pose=p, frame=f, label=lab) for p, f, lab in zip(poses, q["frames"], labels)]
    if kind == "partial":
        mask = spec.joint_mask([j for j in UPPER_BODY if j in spec.skeleton.names])
        return [Key(pose=p, mask=mask, label=lab) for p, lab in zip(poses, labels)]
    joints = [j for j in END_EFFECTORS if j in spec.skeleton.names]
    keys = []
    for w, f in zip(q["windows"], q["frames"]):
        pos = clip_positions(spec, ds.windows(np.array([w]))[0].astype(np.float64))[f]  # (J, 3), the window's own frame
        keys += [Key(pose=None, joint=j, position=pos[spec.skeleton.index(j)], frame=f, label=f"{j}@w{w}:{f}")
                 for j in joints]
    return keys


def edited_keys(spec, window: np.ndarray, frames: list[int], degrees: float, rng: np.random.Generator,
                labels: list[str]) -> tuple[list[Key], np.ndarray]:
    """Keys at ``frames`` of a normalised window (T, D) with 2-4 joints of each pose turned by ``degrees``
    about random axes (exact local targets for the warp), and their normalised poses (K, D)."""
    from scipy.spatial.transform import Rotation

    from dcmm.features import decode, encode

    lrot, lpos = decode(spec, window.astype(np.float64))
    for f in frames:
        for j in rng.choice(spec.joints, int(rng.integers(2, 5)), replace=False):
            axis = rng.normal(size=3)
            turn = Rotation.from_rotvec(np.radians(degrees) * axis / np.linalg.norm(axis))
            lrot[f, j] = (turn * Rotation.from_quat(lrot[f, j])).as_quat()
    x = encode(spec, lrot, lpos)[0]
    keys = [Key(pose=x[f], label=lab, local_rot=lrot[f], local_pos=lpos[f]) for f, lab in zip(frames, labels)]
    return keys, x[frames]


def warp_record(spec, clip: np.ndarray, keys: list[Key], frames: list[int], reference: np.ndarray, cfg=None) -> dict:
    """Before/after figures of the exact-key warp of one result (at the model's rate)."""
    from dcmm.features import decode, encode
    from dcmm.search.warp import WarpConfig, pins_from_keys, warp_to_pins

    lrot, lpos = decode(spec, clip)
    pins = pins_from_keys(spec, keys, frames, spec.fps, len(clip))
    w_rot, w_pos, rep = warp_to_pins(spec, lrot, lpos, spec.fps, pins, cfg or WarpConfig())
    warped = encode(spec, w_rot, w_pos)[0]
    _, jerk, peak = joint_motion_stats(spec, warped[None])
    pose = [k for k in rep.keys if np.isfinite(k.error_before_deg)]
    return {"warp_key_error_before_deg": float(np.mean([k.error_before_deg for k in pose])),
            "warp_key_error_after_deg": float(np.max([k.max_error_after_deg for k in pose])),
            "warp_size_mean_deg": float(np.mean([k.max_offset_deg for k in rep.keys])),
            "warp_size_max_deg": rep.max_offset_deg, "warp_jerk_added_pct": rep.jerk_added_pct,
            "warp_realism": float(nearest_distances(warped[None], reference)[0]),
            "warp_jerk": jerk, "warp_peak_accel": peak}


WARP_FIELDS = ("warp_key_error_before_deg", "warp_key_error_after_deg", "warp_size_mean_deg", "warp_size_max_deg",
               "warp_jerk_added_pct", "realism", "warp_realism", "peak_accel", "warp_peak_accel", "jerk", "warp_jerk")


def format_warp_table(rows: dict) -> str:
    head = ("| method | keys | edit deg | n | key err before | key err after (max) | warp mean deg | warp max deg "
            "| jerk added % | realism before / after | peak accel before / after | jerk before / after |")
    lines = [head, "|" + "---|" * 12]
    for (name, k, e), s in rows.items():
        lines.append(f"| {name} | {k} | {e:g} | {s['n']} | {s['warp_key_error_before_deg']:.2f} | "
                     f"{s['warp_key_error_after_deg']:.4f} | {s['warp_size_mean_deg']:.1f} | {s['warp_size_max_deg']:.1f} | "
                     f"{s['warp_jerk_added_pct']:+.1f} | {s['realism']:.2f} / {s['warp_realism']:.2f} | "
                     f"{s['peak_accel']:.0f} / {s['warp_peak_accel']:.0f} | {s['jerk']:.0f} / {s['warp_jerk']:.0f} |")
    return "\n".join(lines)


def methods(max_iter: int) -> dict[str, dict]:
    """SearchConfig settings per method (dcmm.search.METHODS, CMA-ES capped at ``max_iter`` generations; seed
    added per query)."""
    return {name: METHODS[name] | ({"generations": max_iter} if not METHODS[name].get("gradient_steps") else {})
            for name in ("paper", "restarts", "refine", "gradient", "fast", "precise")}


def mixed_queries(ds: MotionDataset, n: int, seed: int, start: int = 0) -> list[dict]:
    """Queries of 3 keys, one random frame from each of 3 test windows of 3 different files, in
    increasing frame order: a combination that no single recorded window holds."""
    rng = np.random.default_rng(seed)
    test = ds.window_indices("test")
    file_of = ds.arrays["seq_file"][ds.arrays["win_seq"]]
    out = []
    for q in range(n):
        ws: list[int] = []
        while len(ws) < 3:
            w = int(rng.choice(test))
            if all(file_of[w] != file_of[v] for v in ws):
                ws.append(w)
        frames = sorted(int(f) for f in rng.choice(ds.config.window, 3, replace=False))
        out.append({"query": start + q, "window": ws[0], "windows": ws, "frames": frames, "n_keys": "3 mixed"})
    return out


def format_table(summary: dict, real: dict) -> str:
    head = ("| method | keys | n | ok@tol | <=1 deg | <=2 deg | s median | s p90 | iters median | iters p90 "
            "| evals median | error | key err deg | key err cm | realism (nn train) | peak accel cm/s^2 | jerk cm/s^3 "
            "| raw abs(z) |")
    lines = [head, "|" + "---|" * 18]
    for (name, k), s in summary.items():
        lines.append(f"| {name} | {k} | {s['n']} | {s['success_tol']:.0%} | {s['success_1deg']:.0%} | "
                     f"{s['success_2deg']:.0%} | {s['seconds_median']:.2f} | {s['seconds_p90']:.2f} | "
                     f"{s['iterations_median']:.0f} | {s['iterations_p90']:.0f} | {s['evaluations_median']:.0f} | "
                     f"{s['error_mean']:.3f} | "
                     f"{s['key_error_deg_mean']:.2f} | {s['key_error_cm_mean']:.2f} | {s['realism_mean']:.2f} | "
                     f"{s['peak_accel_mean']:.0f} | {s['jerk_mean']:.0f} | {s['latent_norm_raw_mean']:.1f} |")
    lines.append(f"\nthe query windows themselves (real test motion): realism {real['mean']:.2f} "
                 f"(median {real['median']:.2f}), peak accel {real['peak_accel']:.0f}, jerk {real['jerk']:.0f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default=None, help="model file (default: the shipped model)")
    p.add_argument("--data", required=True, help="dataset file from `dcmm prepare` (the model's training data)")
    p.add_argument("--queries", type=int, default=100, help="queries per number of keys (1 and 3)")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="JSON results file")
    p.add_argument("--seed", type=int, default=0, help="seed of the queries and of the searches")
    p.add_argument("--max-iter", type=int, default=1000, help="CMA-ES iteration cap (paper: 1000)")
    p.add_argument("--methods", nargs="+", default=None, help="subset of methods to run (default: all)")
    p.add_argument("--set", nargs="+", default=[], metavar="FIELD=VALUE",
                   help="SearchConfig fields set for every searched method (an ablation), e.g. detail_accel=0")
    p.add_argument("--label", default="", help="suffix of the method names in the table (with --set)")
    p.add_argument("--keys", choices=KEY_KINDS, default="free", help="kind of keys (see above)")
    p.add_argument("--mixed", type=int, default=0,
                   help="extra queries whose 3 keys come from 3 different test files (no window holds them all)")
    p.add_argument("--edit", type=float, nargs="+", default=[0.0],
                   help="edited keys: run each query once per angle, 2-4 joints of each key pose turned by it (0 = as recorded)")
    p.add_argument("--warp-kernel", choices=KERNELS, default=WarpConfig.kernel, help="offset blending kernel of the warp")
    p.add_argument("--warp-fade", type=float, default=WarpConfig.fade, help="seconds the warp fades out beyond the keys")
    a = p.parse_args(argv)
    warp_cfg = WarpConfig(fade=a.warp_fade, kernel=a.warp_kernel)

    m = load_model(a.model)
    ds = MotionDataset.load(a.data)
    m.spec.check_layout(ds.spec, a.data)
    G, spec = m.net, m.spec
    tol = SearchConfig().tol
    todo = methods(a.max_iter)
    overrides = {}
    for item in a.set:
        field_name, _, value = item.partition("=")
        if field_name not in {f.name for f in dataclasses.fields(SearchConfig)} or not value:
            raise SystemExit(f"--set {item!r}: give FIELD=VALUE with a SearchConfig field")
        kind = type(getattr(SearchConfig(), field_name))
        overrides[field_name] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
    todo = {k: v | overrides for k, v in todo.items()}
    names = a.methods or [*todo, "retrieval"]
    if a.keys != "free" and "retrieval" in names:
        names.remove("retrieval")
        print(f"retrieval answers free keys only: left out for --keys {a.keys}", file=sys.stderr)
    unknown = set(names) - {*todo, "retrieval"}
    if unknown:
        raise SystemExit(f"unknown methods {sorted(unknown)}; choose from {[*todo, 'retrieval']}")

    train_ids = ds.window_indices("train")
    reference = ds.windows(train_ids[::10])  # realism reference set (dense windows overlap heavily)
    weighting = overrides.get("weighting", SearchConfig().weighting)  # retrieval minimises the same objective
    retrieval = Retrieval(ds, channel_weights(spec, weighting)) if "retrieval" in names else None
    queries = keypose_queries(ds, a.queries, a.seed)
    for q in queries:
        q["windows"] = [q["window"]] * q["n_keys"]
    queries += mixed_queries(ds, a.mixed, a.seed + 1, start=len(queries))
    query_windows = ds.windows(np.array([q["window"] for q in queries]))
    real_nn = nearest_distances(query_windows, reference)
    _, real_jerk, real_peak = joint_motion_stats(spec, query_windows)
    print(f"{len(queries)} queries, model {a.model or 'shipped'} ({m.info.get('steps')} steps), "
          f"{len(train_ids)} train windows; methods {names}", file=sys.stderr)

    records = []
    t_start = time.perf_counter()
    for q, edit in [(q, e) for e in a.edit for q in queries]:
        poses = np.stack([ds.windows(np.array([w]))[0][f] for w, f in zip(q["windows"], q["frames"])]).astype(np.float64)
        keys = make_keys(a.keys, spec, ds, q, poses)
        if edit:
            if a.keys != "free" or len(set(q["windows"])) > 1:
                raise SystemExit("--edit applies to free keys of one window (no --mixed, --keys free)")
            rng = np.random.default_rng([a.seed, q["query"], int(edit * 1000)])
            keys, poses = edited_keys(spec, ds.windows(np.array([q["window"]]))[0], q["frames"], edit, rng,
                                      [k.label for k in keys])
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
            _, rec["jerk"], rec["peak_accel"] = joint_motion_stats(spec, clip[None])
            if a.keys in ("free", "timed", "partial"):
                rec |= warp_record(spec, clip.astype(np.float64), keys, rec["key_frames"], reference, warp_cfg)
            records.append({"method": name + (f" {a.label}" if a.label and name != "retrieval" else ""),
                            "key_kind": a.keys, "edit_deg": edit, **q, **rec})
        done = [r for r in records if r["query"] == q["query"] and r["edit_deg"] == edit]
        print(f"query {q['query'] + 1}/{len(queries)} ({q['n_keys']} keys, {time.perf_counter() - t_start:.0f} s): "
              + ", ".join(f"{r['method']} {r['error']:.3f}" for r in done),
              file=sys.stderr, flush=True)

    summary, warp = {}, {}
    for name in dict.fromkeys(r["method"] for r in records):
        for k in dict.fromkeys(q["n_keys"] for q in queries):
            for e in a.edit:
                rows = [r for r in records if r["method"] == name and r["n_keys"] == k and r["edit_deg"] == e]
                label = name if len(a.edit) == 1 and not e else f"{name} edit {e:g}"
                summary[(label, k)] = summarise_search(rows, tol)
                if "warp_realism" in rows[0]:
                    warp[(name, k, e)] = {"n": len(rows), **{f: float(np.mean([r[f] for r in rows])) for f in WARP_FIELDS}}
                    warp[(name, k, e)]["warp_key_error_after_deg"] = float(np.max([r["warp_key_error_after_deg"] for r in rows]))
                    warp[(name, k, e)]["warp_size_max_deg"] = float(np.max([r["warp_size_max_deg"] for r in rows]))
    real = {"mean": float(real_nn.mean()), "median": float(np.median(real_nn)), "jerk": real_jerk,
            "peak_accel": real_peak}
    print(format_table(summary, real))
    if warp:
        print("\nexact keys (dcmm.search.warp, at the model's rate): before / after the warp\n" + format_warp_table(warp))
    result = {
        "command": " ".join(sys.argv),
        "model": str(a.model or "shipped"), "model_info": {"steps": m.info.get("steps")},
        "data": str(a.data), "queries": a.queries, "keys": a.keys, "seed": a.seed, "max_iter": a.max_iter,
        "tol": tol,
        "methods": {k: v for k, v in todo.items() if k in names}, "overrides": overrides,
        "summary": [{"method": n, "n_keys": k, **s} for (n, k), s in summary.items()],
        "edit_deg": a.edit, "warp_config": dataclasses.asdict(warp_cfg),
        "warp": [{"method": n, "n_keys": k, "edit_deg": e, **s} for (n, k, e), s in warp.items()],
        "query_realism": real,
        "records": records,
        "seconds_total": time.perf_counter() - t_start,
        "provenance": provenance(seeds={"seed": a.seed}, data=[a.data, a.model]),
    }
    atomic_write_text(a.out, json.dumps(result, indent=1))
    print(f"wrote {a.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
