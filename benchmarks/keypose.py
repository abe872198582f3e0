"""Key-pose search benchmark: how well, how fast and how realistically each search method meets key poses.

Queries (seeded): a random window of the TEST split and 1 or 3 of its frames as key poses, free to
land at any frame of the generated clip. Methods (dcmm.search.search_keys):
  paper      one CMA-ES run (population 10, sigma 1, tolerance 0.01; capped at --max-iter)
  restarts   4 CMA-ES runs evaluated as one generator batch, the best wins
  refine     CMA-ES, then 100 Adam steps of gradient refinement on z
  gradient   Adam alone from 4 random latents, 300 steps
  fast       512 random latents screened in one batch, then 100 Adam steps from the 4 best
  precise    fast with 60 Adam steps on z, then 60 Adam steps on a stage-4 detail code (dcmm.search)
  retrieval  no generator: the TRAIN window minimising the same objective (exhaustive), keys landing
             in the order given (as the searches' default; ``--retrieval-any-order``: frame-wise minima)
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
the jerk the warp adds (%) and realism, peak acceleration and jerk after it. Realism here is measured
against the TEST split: the distance to the nearest test window (every ``--test-every``-th) of a file
that none of the query's keys comes from (the nearest training window favours retrieval, whose answers
are training windows). Retrieval lands the keys in the order given, as the searches do (their default),
and retrieval plus the same warp is the baseline a motion-matching user could build. ``--edit 10 20 40``
runs every one-window query once per angle with edited keys: each key pose with 2-4 seeded joints
turned by that many degrees about a seeded axis (an animator's edit: poses the model never saw);
``--mixed`` queries run unedited. Speed: per method the search and the warp (pins and warp, as
``dcmm keypose`` runs them) are timed per query, and ``--process-runs N`` times the whole
``dcmm keypose`` process (imports, model load, search, warp at ``--fps 30``, writing) N times with the
warp and N times with ``--no-exact``, alternating, on 3 keys from one test file of the dataset's zip.

    python benchmarks/keypose.py --data dataset.safetensors [--model model.safetensors] [--queries 100]
        [--methods precise fast retrieval] [--set detail_weight=1000 --label w1000] [--edit 10 20 40]
        [--mixed 20] [--process-runs 5]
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
from dcmm.evaluate import (joint_motion_stats, key_errors_deg, keypose_queries, nearest_distances,  # noqa: E402
                           summarise_search)
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.modelfile import load_model  # noqa: E402
from dcmm.positions import clip_positions  # noqa: E402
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
                labels: list[str]) -> tuple[list[Key], np.ndarray, np.ndarray]:
    """Keys at ``frames`` of a normalised window (T, D) with 2-4 joints of each pose turned by ``degrees``
    about random axes (exact local targets for the warp), their normalised poses (K, D) and the edited
    window (T, D)."""
    from scipy.spatial.transform import Rotation

    from dcmm.features import decode_normalised, encode

    lrot, lpos = decode_normalised(spec, window.astype(np.float64))
    for f in frames:
        for j in rng.choice(spec.joints, int(rng.integers(2, 5)), replace=False):
            axis = rng.normal(size=3)
            turn = Rotation.from_rotvec(np.radians(degrees) * axis / np.linalg.norm(axis))
            lrot[f, j] = (turn * Rotation.from_quat(lrot[f, j])).as_quat()
    x = encode(spec, lrot, lpos)[0]
    keys = [Key(pose=x[f], label=lab, local_rot=lrot[f], local_pos=lpos[f]) for f, lab in zip(frames, labels)]
    return keys, x[frames], x


def ordered_retrieval(R: Retrieval, poses: np.ndarray) -> tuple[int, float, list[int], float]:
    """As :meth:`Retrieval.search`, with the keys landing at increasing frames in the order given (the
    searches' default, :func:`dcmm.search.ordered_landing`): (window id, objective, frames, seconds)."""
    from dcmm.search import ordered_landing

    t0 = time.perf_counter()
    with torch.no_grad():
        P = torch.tensor(poses, dtype=torch.float32) * R.W  # (K, D)
        d = torch.cat([(R.frames[i:i + R.chunk, None] * R.W - P[None]).pow(2).sum(-1)
                       for i in range(0, len(R.frames), R.chunk)]).clamp_min(1e-12).sqrt()  # (F, K)
        best = (np.inf, -1, None)
        for i in range(0, len(R.ids), R.chunk):
            per_frame = d[R.index[i:i + R.chunk]].permute(0, 2, 1)  # (C, K, T)
            per_key, where = ordered_landing(per_frame)  # (C, K), (C, K)
            err = per_key.sum(-1)
            j = int(torch.argmin(err))
            if float(err[j]) < best[0]:
                best = (float(err[j]), int(R.ids[i + j]), where[j].tolist())
    return best[1], best[0], best[2], time.perf_counter() - t0


class HeldOutRealism:
    """Distance of clips to the nearest TEST window (every ``every``-th) of a file other than the
    query's: real motion the model never trained on, and never the query's own recording."""

    def __init__(self, ds: MotionDataset, every: int):
        ids = ds.window_indices("test")[::every]
        self.windows = torch.as_tensor(ds.windows(ids).reshape(len(ids), -1), dtype=torch.float32)  # (M, T * D)
        self.file_of = ds.arrays["seq_file"][ds.arrays["win_seq"]]  # (all windows,) file index
        self.files = self.file_of[ids]  # (M,)

    def __call__(self, clips: np.ndarray, query_windows: list[int]) -> np.ndarray:
        """(N,) distances of clips (N, T, D), leaving out the files of ``query_windows``."""
        d = torch.cdist(torch.as_tensor(clips.reshape(len(clips), -1), dtype=torch.float32), self.windows)  # (N, M)
        d[:, np.isin(self.files, self.file_of[np.asarray(query_windows)])] = float("inf")
        return d.min(dim=1).values.numpy()


def warp_record(spec, clip: np.ndarray, keys: list[Key], frames: list[int], realism, cfg=None) -> dict:
    """Before/after figures of the exact-key warp of one result (at the model's rate); ``realism``:
    clips (N, T, D) -> (N,) distances."""
    from dcmm.features import decode_normalised, encode
    from dcmm.search.warp import WarpConfig, pins_from_keys, warp_to_pins

    lrot, lpos = decode_normalised(spec, clip)
    t0 = time.perf_counter()  # what `dcmm keypose` adds to the search: the pins and the warp
    pins = pins_from_keys(spec, keys, frames, spec.fps, len(clip))
    w_rot, w_pos, rep = warp_to_pins(spec, lrot, lpos, spec.fps, pins, cfg or WarpConfig())
    seconds = time.perf_counter() - t0
    warped = encode(spec, w_rot, w_pos)[0]
    _, jerk, peak = joint_motion_stats(spec, warped[None])
    pose = [k for k in rep.keys if np.isfinite(k.error_before_deg)]
    return {"warp_key_error_before_deg": float(np.mean([k.error_before_deg for k in pose])),
            "warp_key_error_after_deg": float(np.max([k.max_error_after_deg for k in pose])),
            "warp_size_mean_deg": float(np.mean([k.max_offset_deg for k in rep.keys])),
            "warp_size_max_deg": rep.max_offset_deg, "warp_jerk_added_pct": rep.jerk_added_pct,
            "warp_realism_test": float(realism(warped[None])[0]),
            "warp_jerk": jerk, "warp_peak_accel": peak, "warp_seconds": seconds}


WARP_FIELDS = ("warp_key_error_before_deg", "warp_key_error_after_deg", "warp_size_mean_deg", "warp_size_max_deg",
               "warp_jerk_added_pct", "realism_test", "warp_realism_test", "peak_accel", "warp_peak_accel", "jerk",
               "warp_jerk")


def summarise_warp(rows: list[dict]) -> dict:
    """Means over a group's records; the largest error left after the warp and the largest offset;
    search and warp seconds (medians) and their ratio."""
    out = {"n": len(rows), **{f: float(np.mean([r[f] for r in rows])) for f in WARP_FIELDS}}
    out["warp_key_error_after_deg"] = float(np.max([r["warp_key_error_after_deg"] for r in rows]))
    out["warp_size_max_deg"] = float(np.max([r["warp_size_max_deg"] for r in rows]))
    out["key_error_after_over_01deg"] = float(np.mean([r["warp_key_error_after_deg"] > 0.01 for r in rows]))
    search, warp = np.array([r["seconds"] for r in rows]), np.array([r["warp_seconds"] for r in rows])
    out |= {"search_seconds_median": float(np.median(search)), "warp_seconds_median": float(np.median(warp)),
            "with_warp_over_search": float(np.median(search + warp) / np.median(search))}
    return out


def format_warp_table(rows: dict, real: dict) -> str:
    head = ("| method | keys | n | key err before deg | after (max) | warp mean / max deg | jerk added % "
            "| jerk before / after | peak accel before / after | realism (nn test) before / after | s search / warp |")
    lines = [head, "|" + "---|" * 11]
    for (name, group), s in rows.items():
        lines.append(f"| {name} | {group} | {s['n']} | {s['warp_key_error_before_deg']:.2f} | "
                     f"{s['warp_key_error_after_deg']:.4f} | {s['warp_size_mean_deg']:.1f} / {s['warp_size_max_deg']:.1f} | "
                     f"{s['warp_jerk_added_pct']:+.1f} | {s['jerk']:.0f} / {s['warp_jerk']:.0f} | "
                     f"{s['peak_accel']:.0f} / {s['warp_peak_accel']:.0f} | "
                     f"{s['realism_test']:.2f} / {s['warp_realism_test']:.2f} | "
                     f"{s['search_seconds_median']:.2f} / {s['warp_seconds_median']:.3f} |")
    for g, f in real["groups"].items():
        lines.append(f"| query windows (real{', keys edited' if 'edit' in g else ''}) | {g} | | | | | | "
                     f"{f['jerk']:.0f} | {f['peak_accel']:.0f} | {f['realism_test']:.2f} | |")
    return "\n".join(lines)


def group_of(q: dict, edit: float) -> str:
    """A query's row label: its number of keys, and the edit angle of edited keys."""
    return f"{q['n_keys']}" + (f" edit {edit:g}" if edit else "")


def source_path(name: str, data: str) -> str:
    """A dataset's source name (``a.zip::member``, relative to where it was prepared) found from here:
    as written, or relative to the dataset file's folder or the folder above it."""
    archive, sep, member = name.partition("::")
    for base in (Path.cwd(), Path(data).resolve().parent, Path(data).resolve().parent.parent):
        if (base / archive).is_file():
            return str(base / archive) + sep + member
    raise SystemExit(f"--process-runs: the dataset's source {archive!r} is not found from here, next to {data} "
                     "or above it; run from the folder the dataset was prepared in")


def keypose_take(ds: MotionDataset, data: str, seed: int) -> tuple[str, str]:
    """(source name, BVH text) of a random test file long enough for 3 keys 1 s apart at 30 fps
    (frames 30, 60, 90): what the process timings key from."""
    from dcmm.io.bvh import parse_bvh
    from dcmm.io.files import read_source_text

    rng = np.random.default_rng(seed)
    while True:
        name, _ = ds.window_source(int(rng.choice(ds.window_indices("test"))))
        text = read_source_text(source_path(name, data))
        if len(parse_bvh(text, name).values) > 90:
            return name, text


def time_processes(cmds: dict[str, list[str]], runs: int, alternate: bool = False) -> dict:
    """Wall and CPU (user + system) seconds of ``runs`` runs of each command (``name -> argv``), one of
    each per round, in the order given (reversed every other round with ``alternate``); with each
    one's medians. On a shared machine the CPU seconds are the figure to compare: wall time there is
    mostly waiting for a core."""
    import resource
    import subprocess

    names = list(cmds)
    out: dict = {k: [] for n in names for k in (n, f"{n}_cpu")}
    for r in range(runs):
        for name in (names[::-1] if alternate and r % 2 else names):
            t0, c0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
            subprocess.run(cmds[name], check=True, capture_output=True, cwd=Path(__file__).resolve().parents[1])
            c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            out[name].append(time.perf_counter() - t0)
            out[f"{name}_cpu"].append((c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime))
    return out | {f"{k}_median": float(np.median(v)) for k, v in list(out.items())}


def keypose_args(bvh: Path, out: Path, seed: int) -> list[str]:
    """``dcmm keypose`` with 3 keys of ``bvh`` (frames 30, 60, 90) written at 30 fps."""
    return ["keypose", *(f"--key={bvh}:{k}" for k in (30, 60, 90)), "--fps", "30", "--out", str(out),
            "--seed", str(seed)]


def time_process(data: str, model: str | None, ds: MotionDataset, runs: int, seed: int) -> dict:
    """Wall and CPU seconds of whole `dcmm keypose` processes (3 keys from one test file at 30 fps,
    ``--fps 30``), ``runs`` with the warp (the default) and ``runs`` with ``--no-exact``, alternating
    (:func:`time_processes`)."""
    import tempfile

    name, text = keypose_take(ds, data, seed)
    with tempfile.TemporaryDirectory() as tmp:
        bvh = Path(tmp) / "keys.bvh"
        bvh.write_text(text)
        base = [sys.executable, "-m", "dcmm.cli", *keypose_args(bvh, Path(tmp) / "out.bvh", seed)]
        base += ["--model", model] if model else []
        out = time_processes({"exact": base, "no_exact": base + ["--no-exact"]}, runs)
    out = {"source": name.split("::")[-1], "runs": runs} | out
    out["exact_over_no_exact"] = out["exact_median"] / out["no_exact_median"]
    out["exact_over_no_exact_cpu"] = out["exact_cpu_median"] / out["no_exact_cpu_median"]
    return out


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
    p.add_argument("--test-every", type=int, default=5,
                   help="every k-th test window is the realism reference (dense windows overlap heavily)")
    p.add_argument("--retrieval-any-order", action="store_true",
                   help="retrieval lands each key at its best frame of the window, in any order (the paper's objective)")
    p.add_argument("--paper-queries", type=int, default=0,
                   help="the paper's method runs on the first N queries of each group only (its CMA-ES takes most "
                        "of the time; 0 = all)")
    p.add_argument("--process-runs", type=int, default=0,
                   help="also time N whole `dcmm keypose` processes with the warp and N with --no-exact (alternating)")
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
    if any(a.edit) and a.keys != "free":
        raise SystemExit("--edit applies to free keys (--keys free)")

    train_ids = ds.window_indices("train")
    reference = ds.windows(train_ids[::10])  # realism reference set (dense windows overlap heavily)
    test_realism = HeldOutRealism(ds, a.test_every)
    weighting = overrides.get("weighting", SearchConfig().weighting)  # retrieval minimises the same objective
    retrieval = Retrieval(ds, channel_weights(spec, weighting)) if "retrieval" in names else None
    retrieve = (lambda P: retrieval.search(P)) if a.retrieval_any_order else (lambda P: ordered_retrieval(retrieval, P))
    queries = keypose_queries(ds, a.queries, a.seed)
    for q in queries:
        q["windows"] = [q["window"]] * q["n_keys"]
    mixed = mixed_queries(ds, a.mixed, a.seed + 1, start=len(queries))
    jobs = [(q, e) for e in a.edit for q in queries] + [(q, 0.0) for q in mixed]  # mixed keys run unedited
    queries += mixed
    query_windows = ds.windows(np.array([q["window"] for q in queries]))
    real_nn = nearest_distances(query_windows, reference)
    real_test = np.array([test_realism(x[None], q["windows"])[0] for x, q in zip(query_windows, queries)])
    _, real_jerk, real_peak = joint_motion_stats(spec, query_windows)
    print(f"{len(jobs)} searches per method ({len(queries)} queries), model {a.model or 'shipped'} "
          f"({m.info.get('steps')} steps), {len(train_ids)} train windows; methods {names}", file=sys.stderr)

    records, floors = [], []  # floors: the (edited) query window's own figures per search
    t_start = time.perf_counter()
    for i, (q, edit) in enumerate(jobs):
        poses = np.stack([ds.windows(np.array([w]))[0][f] for w, f in zip(q["windows"], q["frames"])]).astype(np.float64)
        keys = make_keys(a.keys, spec, ds, q, poses)
        if edit:
            rng = np.random.default_rng([a.seed, q["query"], int(edit * 1000)])
            keys, poses, window = edited_keys(spec, ds.windows(np.array([q["window"]]))[0], q["frames"], edit, rng,
                                              [k.label for k in keys])
        else:
            window = ds.windows(np.array([q["window"]]))[0]
        _, jerk, peak = joint_motion_stats(spec, window[None])
        floors.append({"group": group_of(q, edit), "realism_test": float(test_realism(window[None], q["windows"])[0]),
                       "jerk": jerk, "peak_accel": peak})
        first = [j for j, (q2, e2) in enumerate(jobs) if group_of(q2, e2) == group_of(q, edit)]
        for name in names:
            if name == "paper" and a.paper_queries and first.index(i) >= a.paper_queries:
                continue
            if name == "retrieval":
                w, err, frames, sec = retrieve(poses)
                clip = ds.windows(np.array([w]))[0]
                rec = {"error": err, "key_frames": frames, "key_errors_deg": key_errors_deg(spec, clip, poses, frames),
                       "iterations": 0, "evaluations": len(retrieval.ids), "seconds": sec, "train_window": w}
            else:
                r = search_keys(G, spec, keys, SearchConfig(seed=a.seed * 100_003 + q["query"], **todo[name]))
                clip = r.clip
                rec = r.to_json()
            rec["realism"] = float(nearest_distances(clip[None], reference)[0])
            rec["realism_test"] = float(test_realism(clip[None], q["windows"])[0])
            _, rec["jerk"], rec["peak_accel"] = joint_motion_stats(spec, clip[None])
            if a.keys in ("free", "timed", "partial"):
                rec |= warp_record(spec, clip.astype(np.float64), keys, rec["key_frames"],
                                   lambda x, ws=q["windows"]: test_realism(x, ws), warp_cfg)
            records.append({"method": name + (f" {a.label}" if a.label and name != "retrieval" else ""),
                            "key_kind": a.keys, "edit_deg": edit, "job": i, **q, **rec})
        done = [r for r in records if r["job"] == i]
        print(f"search {i + 1}/{len(jobs)} ({group_of(q, edit)} keys, {time.perf_counter() - t_start:.0f} s): "
              + ", ".join(f"{r['method']} {r['error']:.3f}" for r in done),
              file=sys.stderr, flush=True)

    summary, warp = {}, {}
    groups = list(dict.fromkeys(group_of(q, e) for q, e in jobs))
    for name in dict.fromkeys(r["method"] for r in records):
        for g in groups:
            rows = [r for r in records if r["method"] == name and group_of(r, r["edit_deg"]) == g]
            summary[(name, g)] = summarise_search(rows, tol)
            if "warp_realism_test" in rows[0]:
                warp[(name, g)] = summarise_warp(rows)
    paper_jobs = {r["job"] for r in records if r["method"].startswith("paper")}
    subset = {}  # every method on the paper's queries alone (a like-for-like comparison with --paper-queries)
    if a.paper_queries and paper_jobs:
        for name in dict.fromkeys(r["method"] for r in records):
            for g in groups:
                rows = [r for r in records if r["method"] == name and r["job"] in paper_jobs
                        and group_of(r, r["edit_deg"]) == g and "warp_realism_test" in r]
                if rows:
                    subset[(name, g)] = summarise_warp(rows)
    real = {"mean": float(real_nn.mean()), "median": float(np.median(real_nn)), "jerk": real_jerk,
            "peak_accel": real_peak, "test_mean": float(real_test.mean()),
            "groups": {g: {k: float(np.mean([f[k] for f in floors if f["group"] == g]))
                           for k in ("realism_test", "jerk", "peak_accel")} for g in groups}}
    print(format_table(summary, real))
    if warp:
        print("\nexact keys (dcmm.search.warp, at the model's rate): before / after the warp\n" + format_warp_table(warp, real))
    result = {
        "command": " ".join(sys.argv),
        "model": str(a.model or "shipped"), "model_info": {"steps": m.info.get("steps")},
        "data": str(a.data), "queries": a.queries, "mixed": a.mixed, "keys": a.keys, "seed": a.seed,
        "max_iter": a.max_iter, "tol": tol, "test_every": a.test_every, "paper_queries": a.paper_queries,
        "retrieval": "any order" if a.retrieval_any_order else "keys in the order given",
        "methods": {k: v for k, v in todo.items() if k in names}, "overrides": overrides,
        "summary": [{"method": n, "n_keys": g, **s} for (n, g), s in summary.items()],
        "edit_deg": a.edit, "warp_config": dataclasses.asdict(warp_cfg),
        "warp": [{"method": n, "group": g, **s} for (n, g), s in warp.items()],
        "query_realism": real,
        "warp_on_paper_queries": [{"method": n, "group": g, **s} for (n, g), s in subset.items()],
        "process": None,  # --process-runs: filled in below
        "records": records,
        "seconds_total": time.perf_counter() - t_start,
        "provenance": provenance(seeds={"seed": a.seed}, data=[a.data, a.model]),
    }
    atomic_write_text(a.out, json.dumps(result, indent=1))
    print(f"wrote {a.out}", file=sys.stderr)
    if a.process_runs:  # after the searches' results are safe on disk
        process = result["process"] = time_process(a.data, a.model, ds, a.process_runs, a.seed)
        print(f"\nwhole `dcmm keypose` process (3 keys, --fps 30, {a.process_runs} runs each), medians: "
              f"CPU {process['exact_cpu_median']:.2f} s with the warp, {process['no_exact_cpu_median']:.2f} s with "
              f"--no-exact ({process['exact_over_no_exact_cpu']:.2f}x); wall {process['exact_median']:.2f} s / "
              f"{process['no_exact_median']:.2f} s ({process['exact_over_no_exact']:.2f}x)")
        atomic_write_text(a.out, json.dumps(result, indent=1))
        print(f"wrote {a.out} (with the process times)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
