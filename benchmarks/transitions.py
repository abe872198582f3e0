"""Transition benchmark: how smooth and how real each way of joining two clips is (dcmm.transition).

Two sets of seeded pairs (A, B):
- latent pairs: two random latents, A = G(z_A), B = G(z_B) (as `dcmm evaluate`);
- real pairs: two real TEST windows from different files. The searched transition takes its keys from
  the real frames themselves (it needs no latent). The latent paths (paper, eased, path) need z_A and
  z_B: each real window is *encoded by search* (timed keys on all of its frames, method fast), so they
  join G(z_A) and G(z_B), which are near A and B but not equal (the encoding error is reported).
Rows: the source clips, a linear crossfade of A and B over the same frames (weight t / (T - 1)), and
each candidate: paper (linear s_t), eased (smoothstep s_t), path (latent path optimised for low
acceleration), and the search, each of its steps in turn (dcmm.transition's docstring): with the
previous default's keys (leaving A 2 frames before its end) without seam correction, inertialized
(the previous default) and with feet pinned; with the default's keys (3 edge frames further in),
inertialized, then with feet pinned, edges extrapolated, low-pass (0.5, 0.7, 1.0 frames) added, the
default without pinned feet, and the default without the foot-skating refinement; with --precise the
default with the precise search method.
Figures, per row: mean joint jerk (cm/s^3), mean per-clip peak joint acceleration (cm/s^2), foot
sliding (fraction of frames a planted foot skates), realism (distance of the transition window to the
nearest real test window, normalised features; test windows of files no pair uses). For transitions
with seams (search): the same jerk and peak over the motion A[:leave] ++ X ++ B[enter+1:] within 3
frames of the transition, and the share of transitions whose seams (the 4 steps within 2 frames of
each) never change more from frame to frame than the 99th percentile of real motion (root and joint,
cm and degrees; :func:`dcmm.seams.frame_changes`), and that share counting a step between two
of A's or B's own frames as passing (the change there is the clip's, not the seam's: :func:`own_steps`).
Also: `compose` timelines (3 segments) with the default against the previous default and the paper's
crossfaded transitions, the same test on 3 spots of real and of generated clips (its calibration: real
motion itself passes it only so often), and interpolation at t = 0.25 / 0.5 / 0.75 against the source
clips, as generated (raw) and finished by default (dcmm.interpolation: edges, low-pass, feet pinned).

    python benchmarks/transitions.py --data dataset.safetensors [--pairs 50] [--quick]
    python benchmarks/transitions.py --data dataset.safetensors --only interpolation   # that part alone
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from dcmm.provenance import provenance  # noqa: E402
from dcmm.data import MotionDataset  # noqa: E402
from dcmm.interpolation import RAW, FinishConfig, finish_clip, interpolate  # noqa: E402
from dcmm.paths import decode_latents, transition  # noqa: E402
from dcmm.search import Key, method_config, search_keys  # noqa: E402
from dcmm.timeline import compose as compose_paper  # noqa: E402
from dcmm.evaluate import foot_sliding_fraction, joint_motion_stats, nearest_distances  # noqa: E402
from dcmm.generate import sample_latents  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.modelfile import load_model  # noqa: E402
from dcmm.seams import FrameChange, frame_changes, real_change_percentile  # noqa: E402
from dcmm.transition import (TransitionConfig, compose, eased_transition, finish, path_transition,  # noqa: E402
                             resolve, search_transition)

DEFAULT_OUT = Path(__file__).parent / "results" / "transitions.json"
D = TransitionConfig()
BARE = dict(edge=0, smooth=0.0, blend=0.0, pin_feet=False)  # the searched clip as generated
# Searches measured: (name, the search's config: its keys and foot weight; the steps after it, by name)
SEARCHED = [
    ("search, feet 3, leave T-2", TransitionConfig(edge=0), [
        ("no seam correction", TransitionConfig(**BARE)),
        ("inertialized 8 (previous default)", TransitionConfig(**BARE | dict(blend=8.0))),
        ("inertialized 8 + feet pinned", TransitionConfig(**BARE | dict(blend=8.0, pin_feet=True)))]),
    ("search, feet 3, edge 3", D, [
        ("inertialized 8", TransitionConfig(**BARE | dict(blend=8.0))),
        ("inertialized 8 + feet pinned", TransitionConfig(**BARE | dict(blend=8.0, pin_feet=True))),
        ("edges + inertialized 8 + feet pinned", TransitionConfig(smooth=0.0)),
        ("edges + low-pass 0.5 + inertialized 8 + feet pinned", TransitionConfig(smooth=0.5)),
        ("edges + low-pass 0.7 + inertialized 8 + feet pinned", D),
        ("edges + low-pass 1.0 + inertialized 8 + feet pinned", TransitionConfig(smooth=1.0)),
        ("edges + low-pass 0.7 + inertialized 8, feet free", TransitionConfig(pin_feet=False))]),
    ("search, feet 0, edge 3", TransitionConfig(feet=0.0), [
        ("edges + low-pass 0.7 + inertialized 8 + feet pinned", TransitionConfig(feet=0.0))]),
]
SEAM_RADIUS = 2  # a seam at frame s: the steps s-2 -> s-1 .. s+1 -> s+2 (4 steps)
CONTEXT = 3  # frames of A and B around a searched transition in the "whole motion" figures


def sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def split_test(ds: MotionDataset, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Test window ids of two disjoint halves of the test files: (pair windows, reference windows)."""
    a = ds.arrays
    test = ds.window_indices("test")
    files = a["seq_file"][a["win_seq"][test]]
    ids = np.random.default_rng(seed).permutation(np.unique(files))
    pair_files = ids[: len(ids) // 2]
    in_pairs = np.isin(files, pair_files)
    return test[in_pairs], test[~in_pairs]


def real_pairs(ds: MotionDataset, windows: np.ndarray, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` pairs of test windows (A, B) from different files: (n, T, D) each."""
    a = ds.arrays
    files = a["seq_file"][a["win_seq"][windows]]
    rng = np.random.default_rng(seed)
    A, B = [], []
    while len(A) < n:
        i, j = rng.choice(len(windows), 2, replace=False)
        if files[i] != files[j]:
            A.append(windows[i])
            B.append(windows[j])
    return ds.windows(np.array(A)).astype(np.float64), ds.windows(np.array(B)).astype(np.float64)


def encode_by_search(G, spec, x: np.ndarray, seed: int) -> tuple[np.ndarray, float]:
    """(z, mean key error in degrees): the latent whose clip best reproduces window ``x`` (timed keys
    on every frame, method fast)."""
    keys = [Key(pose=p, frame=f, label=f"frame {f}") for f, p in enumerate(x)]
    r = search_keys(G, spec, keys, method_config("fast", seed=seed))
    return r.z, float(np.nanmean(r.key_errors_deg))


def figures(spec, clips: np.ndarray, reference: np.ndarray) -> dict:
    """Jerk, peak acceleration, foot sliding and realism of clips (n, L, D)."""
    _, jerk, peak = joint_motion_stats(spec, clips)
    real = nearest_distances(clips, reference).mean() if clips.shape[1] == reference.shape[1] else float("nan")
    return {"jerk": jerk, "peak_accel": peak, "foot_sliding": foot_sliding_fraction(spec, clips),
            "realism": float(real)}


def seam_ok(spec, motion: np.ndarray, seams: list[int], radius: int, p99: dict) -> tuple[bool, dict]:
    """Whether every step within ``radius`` frames of each seam stays within the real 99th
    percentiles, and the largest change of each kind there."""
    ch = frame_changes(spec, motion)
    steps = sorted({t for s in seams for t in range(s - radius, s + radius) if 0 <= t < len(motion) - 1})
    worst = {f: float(getattr(ch, f)[steps].max()) for f in FrameChange.FIELDS}
    return all(worst[f] <= p99[f] for f in FrameChange.FIELDS), worst


def own_steps(motion: np.ndarray, clips: list[np.ndarray]) -> np.ndarray:
    """(len(motion) - 1,) bool: step t -> t + 1 of the motion is a step of one of ``clips`` itself
    (both frames equal two consecutive frames of it): a change there is the clip's, not a seam's."""
    pairs = {}
    for c in clips:
        for f in range(len(c) - 1):
            pairs.setdefault(c[f].round(9).tobytes(), []).append(c[f + 1])
    follows = lambda t: pairs.get(motion[t].round(9).tobytes(), [])  # noqa: E731  frames after motion[t]'s twins
    return np.array([any(np.allclose(motion[t + 1], nxt, atol=1e-9) for nxt in follows(t))
                     for t in range(len(motion) - 1)])


def seams_ok_but_own(spec, motion: np.ndarray, seams: list[int], radius: int, p99: dict, own: np.ndarray) -> bool:
    """Whether every step near a seam that changes more than the real 99th percentile is a source
    clip's own step (:func:`own_steps`)."""
    ch = frame_changes(spec, motion)
    steps = sorted({t for s in seams for t in range(s - radius, s + radius) if 0 <= t < len(motion) - 1})
    return all(own[t] for t in steps if any(getattr(ch, f)[t] > p99[f] for f in FrameChange.FIELDS))


def searched_rows(G, spec, A, B, reference, p99, name: str, search: TransitionConfig, steps: list,
                  seed: int) -> dict:
    """Rows of one search (its keys and foot weight from ``search``) followed by each of ``steps``
    (name, config: edges, low-pass, inertialization, pinned feet), all from the same searched clips."""
    T = A.shape[1]
    _, leave, enter = resolve(search, T)  # the search's keys; the steps after it are measured below
    trs = [search_transition(G, spec, a, b, replace(search, leave=leave, enter=enter, seed=seed + i, **BARE))
           for i, (a, b) in enumerate(zip(A, B))]
    rows = {}
    for step, cfg in steps:
        label = f"{name}: {step}" + (" [default]" if cfg == D and search == D else "")
        X = np.stack([finish(spec, tr.raw, tr.first, T, a, tr.leave, b, tr.enter, cfg) for tr, a, b in zip(trs, A, B)])
        row = figures(spec, X, reference)
        whole, ok, worst, but_own = [], [], [], []
        for x, a, b, tr in zip(X, A, B, trs):
            lo = tr.leave - CONTEXT
            motion = np.concatenate([a[lo:tr.leave], x, b[tr.enter + 1:tr.enter + 1 + CONTEXT]])
            whole.append(motion)
            seams = [CONTEXT, CONTEXT + len(x)]
            good, w = seam_ok(spec, motion, seams, SEAM_RADIUS, p99)
            ok.append(good)
            worst.append(w)
            but_own.append(seams_ok_but_own(spec, motion, seams, SEAM_RADIUS, p99, own_steps(motion, [a, b])))
        w = figures(spec, np.stack(whole), reference)
        row |= {"whole_jerk": w["jerk"], "whole_peak_accel": w["peak_accel"], "whole_foot_sliding": w["foot_sliding"],
                "seams_within_p99": float(np.mean(ok)), "seams_within_p99_but_own_steps": float(np.mean(but_own)),
                "seam_worst_mean": {f: float(np.mean([x[f] for x in worst])) for f in FrameChange.FIELDS},
                "key_error_deg": float(np.mean([t.key_error_deg for t in trs])),
                "config": asdict(replace(cfg, leave=trs[0].leave, enter=trs[0].enter, feet=search.feet))}
        rows[label] = row
    return rows


def pair_rows(G, spec, A, B, zA, zB, reference, p99, seed: int, precise: bool, path_steps: int) -> dict:
    """Transition rows for pairs of clips A, B with latents zA, zB."""
    T = A.shape[1]
    s = np.linspace(0.0, 1.0, T)[None, :, None]
    rows = {"source clips": figures(spec, np.concatenate([A, B]), reference),
            "linear crossfade": figures(spec, (1 - s) * A + s * B, reference)}
    t0 = time.perf_counter()
    rows["paper (linear s_t)"] = figures(spec, np.stack([transition(G, a, b) for a, b in zip(zA, zB)]), reference)
    rows["eased (smoothstep s_t)"] = figures(spec, np.stack([eased_transition(G, a, b) for a, b in zip(zA, zB)]),
                                             reference)
    rows["path (low acceleration)"] = figures(
        spec, np.stack([path_transition(G, a, b, steps=path_steps) for a, b in zip(zA, zB)]), reference)
    print(f"  latent paths: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    precise = [("search precise, feet 3, edge 3", replace(D, method="precise"),
                [("default steps", replace(D, method="precise"))])] * precise
    for name, search, steps in SEARCHED + precise:
        t0 = time.perf_counter()
        rows |= searched_rows(G, spec, A, B, reference, p99, name, search, steps, seed)
        print(f"  {name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return rows


def interpolation_rows(G, spec, A, B, zA, zB, reference) -> dict:
    """Interpolation at t = 0.25 / 0.5 / 0.75 between latents zA, zB against the source clips A, B:
    the clip as generated (raw) and finished by default (dcmm.interpolation: edges, low-pass, feet)."""
    rows = {"source clips": figures(spec, np.concatenate([A, B]), reference)}
    for t in (0.25, 0.5, 0.75):
        raw = np.stack([interpolate(G, spec, a, b, t, cfg=RAW) for a, b in zip(zA, zB)])
        rows[f"interpolate t={t}, raw"] = figures(spec, raw, reference)
        rows[f"interpolate t={t} [default]"] = figures(spec, np.stack([finish_clip(spec, x) for x in raw]), reference)
    return rows


def compose_rows(G, spec, n: int, seed: int, p99: dict) -> dict:
    """3-segment timelines (hold, pass, hold): the default's seams against the paper's crossfaded ones."""
    T, overlap = G.cfg.frames, 4
    z = sample_latents(3 * n, G.cfg.latent_dim, seed + 23).numpy().astype(np.float64)
    hold = [True, False, True]
    out = {}
    searched = {"search (default)": D, "search (previous default: leave T-2, inertialized 8, feet free)":
                TransitionConfig(**BARE | dict(blend=8.0))}
    for name in (*searched, "paper (crossfaded, overlap 4)"):
        ok, worst, but_own = [], [], []
        for i in range(n):
            zs = list(z[3 * i:3 * i + 3])
            if name in searched:
                x, seams = compose(G, spec, zs, hold, cfg=replace(searched[name], seed=seed + i))
            else:
                x = compose_paper(G, zs, hold, overlap=overlap)
                # seams: start and end of each crossfade (parts: clip, transition, transition, clip)
                lengths = [T] * 4
                at, seams = lengths[0], []
                for L in lengths[1:]:
                    seams += [at - overlap, at]
                    at += L - overlap
            good, w = seam_ok(spec, x, seams, SEAM_RADIUS, p99)
            ok.append(good)
            worst.append(w)
            own = own_steps(x, [decode_latents(G, zz)[0].astype(np.float64) for zz in zs])
            but_own.append(seams_ok_but_own(spec, x, seams, SEAM_RADIUS, p99, own))
        out[name] = {"timelines_within_p99": float(np.mean(ok)),
                     "timelines_within_p99_but_own_steps": float(np.mean(but_own)),
                     "seam_worst_mean": {f: float(np.mean([x[f] for x in worst])) for f in FrameChange.FIELDS},
                     "seam_worst_max": {f: float(np.max([x[f] for x in worst])) for f in FrameChange.FIELDS}}
    return out


def baseline_seams(spec, clips: np.ndarray, p99: dict, seams_per_clip: int = 3) -> dict:
    """The seam test applied to ordinary clips (no seam): ``seams_per_clip`` spots in the middle of
    each clip, the calibration of the test (a share below 100% is what real motion itself does)."""
    T = clips.shape[1]
    spots = [int(T * (i + 1) / (seams_per_clip + 1)) for i in range(seams_per_clip)]
    res = [seam_ok(spec, x, spots, SEAM_RADIUS, p99) for x in clips]
    worst = [w for _, w in res]
    return {"timelines_within_p99": float(np.mean([ok for ok, _ in res])),
            "seam_worst_mean": {f: float(np.mean([x[f] for x in worst])) for f in FrameChange.FIELDS},
            "seam_worst_max": {f: float(np.max([x[f] for x in worst])) for f in FrameChange.FIELDS}}


def format_rows(title: str, rows: dict) -> str:
    lines = [f"\n{title}\n", "| method | jerk cm/s^3 | peak accel cm/s^2 | foot sliding | realism | whole jerk | "
             "whole peak | whole foot sliding | seams within p99 | but A's and B's own steps | key err deg |",
             "|---|" + "---|" * 10]
    f = lambda r, k, spec: "-" if k not in r or r[k] != r[k] else format(r[k], spec)  # noqa: E731
    for name, r in rows.items():
        lines.append(f"| {name} | {r['jerk']:.0f} | {r['peak_accel']:.0f} | {r['foot_sliding']:.3f} | "
                     f"{f(r, 'realism', '.2f')} | {f(r, 'whole_jerk', '.0f')} | {f(r, 'whole_peak_accel', '.0f')} | "
                     f"{f(r, 'whole_foot_sliding', '.3f')} | "
                     f"{f(r, 'seams_within_p99', '.0%')} | {f(r, 'seams_within_p99_but_own_steps', '.0%')} | "
                     f"{f(r, 'key_error_deg', '.2f')} |")
    return "\n".join(lines)


def format_compose(rows: dict, p99: dict) -> str:
    lines = ["\ncompose, 3 segments (hold, pass, hold): worst seam change (mean / max over timelines) against "
             "the real 99th percentile\n",
             "| method | within p99 (all seams of a timeline / clip) | within p99 but the clips' own steps | root cm | "
             "root deg | joint cm | joint deg |",
             "|---|---|---|---|---|---|---|",
             "| real motion, 99th percentile | - | - | " + " | ".join(f"{p99[f]:.2f}" for f in FrameChange.FIELDS)
             + " |"]
    for name, r in rows.items():
        cells = " | ".join(f"{r['seam_worst_mean'][f]:.2f} / {r['seam_worst_max'][f]:.2f}" for f in FrameChange.FIELDS)
        own = r.get("timelines_within_p99_but_own_steps")
        own = "-" if own is None else format(own, ".0%")
        lines.append(f"| {name} | {r['timelines_within_p99']:.0%} | {own} | {cells} |")
    return "\n".join(lines)


PARTS = ("transitions", "compose", "interpolation")


def measured_parts(G, spec, ds, a, path_steps: int) -> tuple[dict, dict]:
    """(results by key, extra provenance) of the parts in ``a.only``."""
    pair_windows, ref_windows = split_test(ds, a.seed)
    reference = ds.windows(ref_windows[::5])
    rng = np.random.default_rng(a.seed + 5)
    p99 = real_change_percentile(spec, ds.windows(np.sort(rng.choice(ref_windows, min(500, len(ref_windows)),
                                                                     replace=False))))
    print(f"{a.pairs} latent + {a.pairs} real pairs; reference {len(reference)} test windows; real p99 frame "
          f"change {p99}", file=sys.stderr, flush=True)
    out, extra = {"real_change_p99": p99}, {}
    z = sample_latents(2 * a.pairs, G.cfg.latent_dim, a.seed + 11).numpy().astype(np.float64)
    zA, zB = z[:a.pairs], z[a.pairs:]
    A, B = decode_latents(G, zA).astype(np.float64), decode_latents(G, zB).astype(np.float64)
    RA, RB = real_pairs(ds, pair_windows, a.pairs, a.seed + 3)
    if "transitions" in a.only or "interpolation" in a.only:
        t0 = time.perf_counter()
        enc = [encode_by_search(G, spec, x, a.seed + i) for i, x in enumerate(np.concatenate([RA, RB]))]
        zRA, zRB = np.stack([e[0] for e in enc[:a.pairs]]), np.stack([e[0] for e in enc[a.pairs:]])
        extra["encoding_error_deg"] = float(np.mean([e[1] for e in enc]))
        print(f"real pairs encoded by search in {time.perf_counter() - t0:.0f} s, mean error "
              f"{extra['encoding_error_deg']:.2f} deg", file=sys.stderr, flush=True)
    if "transitions" in a.only:
        print("latent pairs", file=sys.stderr, flush=True)
        out["latent_pairs"] = pair_rows(G, spec, A, B, zA, zB, reference, p99, a.seed, a.precise, path_steps)
        print("real pairs", file=sys.stderr, flush=True)
        out["real_pairs"] = pair_rows(G, spec, RA, RB, zRA, zRB, reference, p99, a.seed + 1000, a.precise, path_steps)
    if "compose" in a.only:
        t0 = time.perf_counter()
        comp = compose_rows(G, spec, a.timelines, a.seed, p99)
        comp["real test windows (3 spots each, no seam)"] = baseline_seams(spec, RA, p99)
        comp["generated clips (3 spots each, no seam)"] = baseline_seams(spec, A, p99)
        out["compose"] = comp
        print(f"compose: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    if "interpolation" in a.only:
        out["interpolation"] = {"latent_pairs": interpolation_rows(G, spec, A, B, zA, zB, reference),
                                "real_pairs": interpolation_rows(G, spec, RA, RB, zRA, zRB, reference)}
    return out, extra


def print_tables(res: dict, a) -> None:
    err = res.get("encoding_error_deg", float("nan"))
    if "latent_pairs" in res:
        print(format_rows(f"{a.pairs} latent pairs", res["latent_pairs"]))
        print(format_rows(f"{a.pairs} real test pairs (latent paths join their encodings, mean error {err:.2f} deg)",
                          res["real_pairs"]))
    if "compose" in res:
        print(format_compose(res["compose"], res["real_change_p99"]))
    if "interpolation" in res:
        print(format_rows("interpolation, latent pairs", res["interpolation"]["latent_pairs"]))
        print(format_rows(f"interpolation, real pairs (encoded, mean error {err:.2f} deg)",
                          res["interpolation"]["real_pairs"]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default=None, help="model file (default: the shipped model)")
    p.add_argument("--data", required=True, help="dataset file from `dcmm prepare` (its test split)")
    p.add_argument("--pairs", type=int, default=50, help="latent pairs and real pairs (each)")
    p.add_argument("--timelines", type=int, default=10, help="3-segment compose timelines")
    p.add_argument("--seed", type=int, default=0, help="seed of the pairs and searches")
    p.add_argument("--precise", action="store_true", help="also measure the search with the precise method")
    p.add_argument("--quick", action="store_true", help="8 pairs, 3 timelines, 20 path steps (smoke test)")
    p.add_argument("--only", nargs="+", choices=PARTS, default=list(PARTS),
                   help="measure only these parts; the others' results stay as they are in --out (each part "
                        "measured keeps its own run's provenance under runs)")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="JSON results file")
    a = p.parse_args(argv)
    if a.quick:
        a.pairs, a.timelines = 8, 3
    path_steps = 20 if a.quick else TransitionConfig().path_steps
    t_start = time.perf_counter()
    commit = git_commit()  # the code that runs, before anything can change the checkout
    m = load_model(a.model)
    ds = MotionDataset.load(a.data)
    m.spec.check_layout(ds.spec, a.data)
    res, extra = measured_parts(m.net, m.spec, ds, a, path_steps)
    res |= extra
    print_tables(res, a)
    run = {"command": " ".join(sys.argv), "git_commit": commit, "model": str(a.model or "shipped"),
           "model_info": {"steps": m.info.get("steps")}, "data": str(a.data), "data_sha256": sha256(a.data),
           "seed": a.seed, "seeds": {"latent_pairs": a.seed + 11, "real_pairs": a.seed + 3, "searches": a.seed,
                                     "real_searches": a.seed + 1000, "timelines": a.seed + 23},
           "pairs": a.pairs, "timelines": a.timelines, "path_steps": path_steps,
           "cpu_capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads(),
           "default": asdict(TransitionConfig()), "interpolation_default": asdict(FinishConfig()),
           "seconds_total": time.perf_counter() - t_start,
           "provenance": provenance(seeds={"seed": a.seed}, data=[a.data, a.model], started_at_commit=commit)}
    if set(a.only) == set(PARTS):
        result = run | res
    else:  # the earlier run's other parts and provenance stay; this run's is kept for the parts it measured
        result = json.loads(Path(a.out).read_text()) if Path(a.out).exists() else {}
        result |= res
        result["runs"] = result.get("runs", {}) | {"+".join(a.only): run}
    atomic_write_text(a.out, json.dumps(result, indent=1))
    print(f"wrote {a.out} ({run['seconds_total']:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
