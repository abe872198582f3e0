"""Quantitative evaluation of a generator (the paper showed videos only): ``dcmm evaluate``.

Every figure for generated clips stands next to the same figure for real test windows (the floor)
and simple baselines: per-channel Gaussian noise with the training mean/std, and the Motion Manifold
decoder (Holden et al. 2016) fed Gaussian codes fitted to its encoding of the training windows.
Window distances are Euclidean over whole windows (T x D) in the normalised feature space.

Sample quality (one row per set):
- ``fd``: Frechet distance to real test windows in the feature space of an independent motion
  classifier (:mod:`dcmm.encoder`: trained on real train windows to tell content and style apart;
  never the model being judged). The real row compares two disjoint samples of test windows;
- ``nn_train``: distance of each clip to its nearest training window (memorisation: far below the
  test windows' figure = copying; far above = unrealistic);
- ``nn_other`` and ``diversity``: distance to the nearest other clip of the set, and the mean
  pairwise distance (mode collapse shows as small figures next to real data's);
- ``coverage``: fraction of real windows with a clip nearer than the real windows' own median
  nearest-neighbour distance (another real sample scores about 0.5);
- ``std_ratio``: per-channel standard deviation over real data's (1 = matched);
- ``velocity``/``acceleration``: mean absolute first/second frame differences (features);
  ``joint_speed`` (cm/s) and ``joint_jerk`` (cm/s^3): mean world-space joint speed and jerk;
- ``foot_sliding``: fraction of frames in which a planted foot skates (:func:`foot_sliding_fraction`);
  ``foot_sliding_clean`` after foot-contact clean-up.
Support (birthday paradox, Arora et al. 2018): duplicate rate against batch size, a near-duplicate
being a pair nearer than the median distance between a real window and the same motion 1/30 s later.
Key-pose search, in-betweening (LAFAN1 scores) and transition quality: see their functions.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dcmm.cleanup import CleanupConfig, clean_foot_contacts, sliding_frames
from dcmm.data import MotionDataset
from dcmm.errors import InputError
from dcmm.features import FeatureSpec, decode_normalised
from dcmm.kinematics import forward_kinematics
from dcmm.models import ModelKind
from dcmm import metrics


@dataclass
class FootConfig:
    slide_speed: float = 15.0  # cm/s: a planted foot moving faster than this is skating
    contact: CleanupConfig = field(default_factory=CleanupConfig)  # how contacts are detected


@dataclass
class EvalConfig:
    n: int = 1000  # clips per set
    seed: int = 0
    train_subsample: int = 10  # every k-th training window is the reference (dense windows overlap)
    world_clips: int = 200  # clips per set for foot sliding and world-space speed/jerk
    birthday_sizes: tuple[int, ...] = (25, 50, 100, 200, 400, 800)
    birthday_trials: int = 20
    keypose_queries: int = 10  # per number of keys (1 and 3)
    keypose_max_iter: int = 300  # CMA-ES iteration cap of the search figures
    inbetween_windows: int = 12  # test windows per gap
    gaps: tuple[int, ...] = (5, 10, 15, 29)  # frames between in-betweening keys
    transitions: int = 50  # latent pairs for the transition figures


# ---- world-space helpers -----------------------------------------------------------------------


def nearest_distances(a: np.ndarray, b: np.ndarray, exclude_self: bool = False, chunk: int = 512) -> np.ndarray:
    """(len(a),) distance from each row of ``a`` (N, ...) to its nearest row of ``b`` (M, ...)."""
    A = torch.as_tensor(a.reshape(len(a), -1), dtype=torch.float32)
    B = torch.as_tensor(b.reshape(len(b), -1), dtype=torch.float32)
    out = []
    for i in range(0, len(A), chunk):
        d = torch.cdist(A[i:i + chunk], B)  # (c, M)
        if exclude_self:
            idx = torch.arange(i, min(i + chunk, len(A)))
            d[torch.arange(len(idx)), idx] = float("inf")
        out.append(d.min(dim=1).values)
    return torch.cat(out).numpy()


def clip_positions(spec: FeatureSpec, x: np.ndarray) -> np.ndarray:
    """(T, J, 3) world joint positions of a normalised clip."""
    return clip_globals(spec, x)[1]


def clip_globals(spec: FeatureSpec, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, J, 4) global quaternions and (T, J, 3) world positions of a normalised clip."""
    lrot, lpos = decode_normalised(spec, x)
    return forward_kinematics(spec.skeleton.parents, lrot, lpos)


def foot_sliding_fraction(spec: FeatureSpec, clips: np.ndarray, cfg: FootConfig = FootConfig(),
                          cleanup: bool = False) -> float:
    """Fraction of frames (over all clips) in which a planted foot skates.

    A foot is planted where its planted point (ankle, or toe when the heel is lifted) is low and
    slow (:func:`dcmm.cleanup.detect_contacts`); it skates when that point still moves faster than
    ``cfg.slide_speed``. ``cleanup``: measure after :func:`dcmm.cleanup.clean_foot_contacts`.
    """
    sliding, total = 0, 0
    for x in clips:
        lrot, lpos = decode_normalised(spec, x)
        if cleanup:
            lrot, lpos = clean_foot_contacts(spec.skeleton, lrot, lpos, spec.fps)
        mask = sliding_frames(spec.skeleton, lrot, lpos, spec.fps, cfg.slide_speed, cfg.contact)
        if mask.shape[1] == 0:
            return float("nan")
        sliding += int(mask.any(axis=1).sum())
        total += len(mask)
    return sliding / max(total, 1)


def joint_motion_stats(spec: FeatureSpec, clips: np.ndarray) -> tuple[float, float, float]:
    """(mean joint speed cm/s, mean joint jerk cm/s^3, mean per-clip peak joint acceleration cm/s^2)."""
    speed, jerk, peak = [], [], []
    for x in clips:
        p = clip_positions(spec, x)  # (T, J, 3)
        speed.append(np.linalg.norm(np.diff(p, axis=0), axis=-1).mean() * spec.fps)
        jerk.append(np.linalg.norm(np.diff(p, n=3, axis=0), axis=-1).mean() * spec.fps ** 3)
        peak.append(np.linalg.norm(np.diff(p, n=2, axis=0), axis=-1).max() * spec.fps ** 2)
    return float(np.mean(speed)), float(np.mean(jerk)), float(np.mean(peak))


def std_ratio(clips: np.ndarray, real: np.ndarray) -> float:
    """Mean over channels that move in ``real`` of the per-channel std of ``clips`` over real's."""
    a, b = clips.reshape(-1, clips.shape[-1]).std(0), real.reshape(-1, real.shape[-1]).std(0)
    moving = b > 1e-8
    return float((a[moving] / b[moving]).mean())


def coverage(clips: np.ndarray, real: np.ndarray) -> float:
    """Fraction of reference windows ``real`` with a clip nearer than the reference set's own median
    nearest-neighbour distance (another sample of real windows scores about 0.5)."""
    threshold = np.median(nearest_distances(real, real, exclude_self=True))
    return float((nearest_distances(real, clips) < threshold).mean())


# ---- samplers ----------------------------------------------------------------------------------


def manifold_sampler(mm, ds: MotionDataset, fit_windows: int = 4000, seed: int = 0):
    """Sampling from the Motion Manifold baseline: a per-dimension Gaussian fitted to its codes of
    training windows, decoded. Returns ``sample(n, seed) -> (n, T, D)`` clipped to [-1, 1]."""
    ids = ds.window_indices("train")
    ids = np.sort(np.random.default_rng(seed).permutation(ids)[:fit_windows])
    with torch.no_grad():
        codes = mm.eval().encode(torch.from_numpy(ds.windows(ids)))  # (W, H, L)
    mean, std = codes.mean(0), codes.std(0)

    def sample(n: int, s: int) -> np.ndarray:
        g = torch.Generator().manual_seed(int(s))
        c = (mean + std * torch.randn((n,) + tuple(mean.shape), generator=g)).clamp_min(0.0)  # codes are ReLU'd
        with torch.no_grad():
            return mm.decode_code(c).clamp(-1.0, 1.0).numpy()

    return sample


def model_sampler(m, ds: MotionDataset):
    """``sample(n, seed) -> clips`` for a loaded model of any kind that generates."""
    from dcmm.generate import generate, sample_latents

    if m.kind is ModelKind.DCMM:
        return lambda n, s: generate(m.net, sample_latents(n, m.latent_dim, s))
    if m.kind is ModelKind.MOTION_MANIFOLD:
        return manifold_sampler(m.net, ds)
    raise InputError(f"a {m.kind} model does not generate motion")


# ---- sample quality ----------------------------------------------------------------------------


def _set_stats(name: str, clips: np.ndarray, train: np.ndarray, real: np.ndarray, spec: FeatureSpec, world: int,
               features=None, real_features=None) -> dict:
    feet = name != "gaussian noise"
    row = {
        "set": name,
        "nn_train": float(nearest_distances(clips, train).mean()),
        "nn_other": float(nearest_distances(clips, clips, exclude_self=True).mean()),
        "diversity": metrics.mean_pairwise_distance(clips),
        "std_ratio": std_ratio(clips, real),
        "velocity": float(np.abs(np.diff(clips, axis=1)).mean()),  # mean |x_{t+1} - x_t|
        "acceleration": float(np.abs(np.diff(clips, n=2, axis=1)).mean()),  # mean |x_{t+2} - 2 x_{t+1} + x_t|
        "coverage": coverage(clips, real),
        "foot_sliding": foot_sliding_fraction(spec, clips[:world]) if feet else float("nan"),
        "foot_sliding_clean": foot_sliding_fraction(spec, clips[:world], cleanup=True) if feet else float("nan"),
    }
    row["joint_speed"], row["joint_jerk"], _ = joint_motion_stats(spec, clips[:world])
    if features is not None:
        row["fd"] = metrics.frechet_distance(features(clips), real_features)
    return row


def _real_sets(ds: MotionDataset, n: int, seed: int, train_subsample: int):
    rng = np.random.default_rng(seed)
    train = ds.windows(ds.window_indices("train")[::train_subsample])
    test_ids = rng.permutation(ds.window_indices("test"))
    k = min(n, len(test_ids) // 2)
    if k < 2:
        raise InputError(f"the dataset's test split has {len(test_ids)} windows; evaluation needs at least 4")
    test = ds.windows(np.sort(test_ids[:k]))  # the "real test windows" row: the floor
    ref = ds.windows(np.sort(test_ids[k:2 * k]))  # disjoint real windows: reference for std, coverage, FD
    flat = train.reshape(-1, train.shape[-1])
    noise = (rng.standard_normal((n,) + train.shape[1:]) * flat.std(0) + flat.mean(0)).astype(np.float32)
    return train, test, ref, np.clip(noise, -1, 1)


def quality_report(G: torch.nn.Module, ds: MotionDataset, n: int = 1000, seed: int = 0, train_subsample: int = 10,
                   extra: dict[str, np.ndarray] | None = None, world_clips: int = 200, encoder=None) -> list[dict]:
    """Rows of quality figures for generated clips, real test windows and Gaussian noise (and
    ``extra`` sets), as in the model card; the Frechet distance only with a loaded ``encoder``."""
    from dcmm.encoder import embed
    from dcmm.generate import generate, sample_latents

    train, test, ref, noise = _real_sets(ds, n, seed, train_subsample)
    sets = {"generated": generate(G, sample_latents(n, G.cfg.latent_dim, seed)), "real test windows": test,
            "gaussian noise": noise} | (extra or {})
    features = (lambda x: embed(encoder.net, x)) if encoder is not None else None  # noqa: E731
    real_features = features(ref) if features else None
    return [_set_stats(k, v, train, ref, ds.spec, world_clips, features, real_features) for k, v in sets.items()]


# ---- support: the birthday paradox test --------------------------------------------------------


def shift_threshold(ds: MotionDataset, pairs: int = 500, seed: int = 0) -> float:
    """Median distance between a real test window and the same motion one SOURCE frame later (1/30 s
    for the shared data, whose dense windows hold every 30 fps phase): two windows nearer than this
    are near-duplicates, visually the same motion. Without such pairs (data that was not prepared
    densely), one frame later at the model's rate."""
    a = ds.arrays
    test = ds.window_indices("test")
    file_of = a["seq_file"][a["win_seq"][test]]
    start = a["win_source_frame"][test]
    where = {(int(f), int(s)): int(w) for f, s, w in zip(file_of, start, test)}
    pairs_src = [(w, where[(f, s + 1)]) for (f, s), w in where.items() if (f, s + 1) in where]
    rng = np.random.default_rng(seed)
    if pairs_src:
        pick = [pairs_src[i] for i in rng.choice(len(pairs_src), min(pairs, len(pairs_src)), replace=False)]
        x, y = ds.windows(np.array([p[0] for p in pick])), ds.windows(np.array([p[1] for p in pick]))
    else:
        idx = ds.frame_index(test)  # (W, T)
        seq = a["win_seq"][test]
        ok = idx[:, -1] + 1 < a["seq_start"][seq] + a["seq_len"][seq]  # the shifted window stays in its sequence
        if not ok.any():
            raise InputError("no test window has a frame after it; cannot calibrate the duplicate threshold")
        rows = idx[ok][rng.choice(int(ok.sum()), min(pairs, int(ok.sum())), replace=False)]
        x, y = ds.frames[rows], ds.frames[rows + 1]
    return float(np.median(np.linalg.norm((x - y).reshape(len(x), -1), axis=1)))


def real_support_pool(ds: MotionDataset, stride: int = 10) -> np.ndarray:
    """Test windows one second apart (one sampling phase, offsets a multiple of ``stride``), so that
    overlapping dense windows do not count as duplicates of real motion."""
    a = ds.arrays
    test = ds.window_indices("test")
    phase0 = a["seq_phase"][a["win_seq"][test]] == 0
    keep = test[phase0 & (a["win_offset"][test] % stride == 0)]
    return ds.windows(keep)


def birthday_test(pools: dict[str, np.ndarray], threshold: float, sizes: tuple[int, ...], trials: int,
                  seed: int = 0) -> dict:
    """Duplicate rate per batch size and support estimate for each pool."""
    out = {"threshold": threshold, "sizes": list(sizes), "sets": {}}
    for name, pool in pools.items():
        rng = np.random.default_rng(seed)
        rates = {s: metrics.duplicate_rate(pool, s, threshold, trials, rng) for s in sizes if s <= len(pool) // 2}
        if not rates:
            continue
        support, exact = metrics.support_estimate(rates)
        out["sets"][name] = {"rates": {str(s): r for s, r in rates.items()}, "support": support, "exact": exact,
                             "pool": len(pool)}
    return out


# ---- key-pose search ---------------------------------------------------------------------------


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
    from dcmm.search import pose_error_deg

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
    from dcmm.search import DEFAULT_METHOD, method_config

    if ModelKind(kind) is ModelKind.DCMM:
        return method_config(method or DEFAULT_METHOD, **overrides)
    return method_config("paper", diagonal=True, **overrides)


def keypose_section(models: dict[str, tuple], ds: MotionDataset, queries: list[dict], reference: np.ndarray,
                    max_iter: int, seed: int, progress: bool = True, retrieval: bool = True) -> dict:
    """Search every query with every model (``name -> (generator, kind, method or None)``) and with
    retrieval. Searches are capped at ``max_iter`` CMA-ES generations or Adam steps."""
    from dcmm.search import Key, channel_weights, search_keys
    from dcmm.retrieval import Retrieval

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
    from dcmm.search import SearchConfig

    tol = SearchConfig().tol
    summary = []
    for name in dict.fromkeys(r["method"] for r in records):
        for k in sorted({q["n_keys"] for q in queries}):
            rows = [r for r in records if r["method"] == name and r["n_keys"] == k]
            summary.append({"method": name, "n_keys": k, **summarise_search(rows, tol)})
    real = nearest_distances(ds.windows(np.array([q["window"] for q in queries])), reference)
    return {"summary": summary, "query_realism": float(real.mean()), "max_iter": max_iter, "tol": tol,
            "records": records}


# ---- in-betweening (LAFAN1 scores) -------------------------------------------------------------


def inbetween_keyframes(T: int, gap: int) -> list[int]:
    """Key frames 0, gap, 2 gap, ... and the last frame: the frames in between are to be filled."""
    return sorted(set(range(0, T, gap)) | {T - 1})


def position_stats(ds: MotionDataset, windows: int = 1000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(J, 3) mean and std of world joint positions over training windows (L2P normalisation)."""
    ids = ds.window_indices("train")
    ids = np.sort(np.random.default_rng(seed).permutation(ids)[:windows])
    pos = np.stack([clip_positions(ds.spec, x) for x in ds.windows(ids)])  # (W, T, J, 3)
    flat = pos.reshape(-1, *pos.shape[2:])
    return flat.mean(0), flat.std(0) + 1e-6


def _score(gq: np.ndarray, gp: np.ndarray, Q: np.ndarray, P: np.ndarray, mean: np.ndarray, std: np.ndarray) -> dict:
    """L2Q, L2P and NPSS of predicted global quaternions / positions (B, F, J, 4) / (B, F, J, 3)
    against the truth (``gq`` made continuous along time first)."""
    Qh = metrics.positive_hemisphere(Q, gq)
    return {"l2q": metrics.l2q(gq, Q), "l2p": metrics.l2p(gp, P, mean, std),
            "npss": metrics.npss(gq.reshape(len(gq), gq.shape[1], -1), Qh.reshape(len(Qh), Qh.shape[1], -1))}


def inbetween_section(G: torch.nn.Module | None, kind: ModelKind | str, ds: MotionDataset, cfg: EvalConfig,
                      progress: bool = True) -> dict:
    """LAFAN1-style in-betweening on test windows: keys at fixed frames (every ``gap`` frames and
    the last), the frames in between filled by DCMM's timed-key search (full-pose keys plus the
    root's world position at each key frame), by the same result warped so that every key holds
    exactly (:func:`dcmm.posekeys.exact_pose_keys`: every joint's rotation, the root's heading and
    position; the default of ``dcmm keypose``), by SLERP interpolation and by zero velocity. L2Q, L2P
    and NPSS on the filled frames; L2Q and L2P on the key frames too (``*_keys``: 0 where keys are met)."""
    from dcmm.search import Key, search_keys
    from dcmm.posekeys import PoseKey, exact_pose_keys

    spec = ds.spec
    T = ds.config.window
    root = spec.skeleton.names[spec.root]
    own = str(kind)  # the rows' name of the model's own method
    warped = f"{own} + warp"
    mean, std = position_stats(ds, seed=cfg.seed)
    rng = np.random.default_rng(cfg.seed + 7)
    test = ds.window_indices("test")
    windows = np.sort(rng.choice(test, min(cfg.inbetween_windows, len(test)), replace=False))
    clips = ds.windows(windows).astype(np.float64)
    out = {"gaps": {}, "windows": [int(w) for w in windows]}
    bar = tqdm(total=len(cfg.gaps) * len(clips), desc="in-betweening", disable=not progress)
    for gap in cfg.gaps:
        keyf = inbetween_keyframes(T, gap)
        fill = [t for t in range(T) if t not in keyf]
        res = {m: ([], []) for m in ((own, warped) if G is not None else ()) + ("slerp", "zero-velocity")}
        gt_q, gt_p = [], []
        seconds, warp_deg, warp_jerk = [], [], []
        for i, x in enumerate(clips):
            lrot, lpos = decode_normalised(spec, x)
            q, p = forward_kinematics(spec.skeleton.parents, lrot, lpos)
            gt_q.append(q)
            gt_p.append(p)
            for name, fn in (("slerp", metrics.slerp_inbetween), ("zero-velocity", metrics.zero_velocity_inbetween)):
                r2, rp = fn(lrot, lpos[:, spec.root], keyf)
                lp = lpos.copy()
                lp[:, spec.root] = rp
                bq, bp = forward_kinematics(spec.skeleton.parents, r2, lp)
                res[name][0].append(bq)
                res[name][1].append(bp)
            if G is not None:
                keys = [Key(pose=x[f], frame=f, label=f"key {f}") for f in keyf]
                keys += [Key(pose=None, joint=root, position=p[f, spec.root], frame=f, label=f"root {f}") for f in keyf]
                r = search_keys(G, spec, keys, search_config_for(kind, seed=cfg.seed * 1000 + gap * 100 + i,
                                                                 max_iter=cfg.keypose_max_iter))
                seconds.append(r.seconds)
                dq, dp = clip_globals(spec, r.clip)
                res[own][0].append(dq)
                res[own][1].append(dp)
                # The keys as a DCC sends them (every joint's local rotation, the root's world position),
                # met exactly at the model's rate: the clip placed at the first key and warped through all.
                pose_keys = [PoseKey(time=f / spec.fps, lrot=lrot[f], root_pos=p[f, spec.root], label=f"key {f}")
                             for f in keyf]
                w_rot, w_pos, _, report = exact_pose_keys(spec, r.clip, pose_keys, spec.fps)
                wq, wp = forward_kinematics(spec.skeleton.parents, w_rot, w_pos)
                res[warped][0].append(wq)
                res[warped][1].append(wp)
                warp_deg.append(report.max_offset_deg)
                warp_jerk.append(report.jerk_added_pct)
            bar.update(1)
        gq, gp = metrics.remove_quat_discontinuities(np.stack(gt_q)), np.stack(gt_p)  # (B, T, J, 4), (B, T, J, 3)
        scores = {}
        for name, (qs, ps) in res.items():
            Q, P = np.stack(qs), np.stack(ps)  # (B, T, J, 4), (B, T, J, 3)
            scores[name] = _score(gq[:, fill], gp[:, fill], Q[:, fill], P[:, fill], mean, std)
            at_keys = _score(gq[:, keyf], gp[:, keyf], Q[:, keyf], P[:, keyf], mean, std)
            scores[name] |= {"l2q_keys": at_keys["l2q"], "l2p_keys": at_keys["l2p"]}
        if seconds:
            scores[own]["seconds_median"] = float(np.median(seconds))
            scores[warped] |= {"warp_max_deg_mean": float(np.mean(warp_deg)), "warp_max_deg": float(np.max(warp_deg)),
                               "warp_jerk_added_pct": float(np.mean(warp_jerk))}
        out["gaps"][str(gap)] = {"key_frames": keyf, "filled_frames": len(fill), "scores": scores}
    bar.close()
    return out


# ---- transitions -------------------------------------------------------------------------------


def transition_section(G: torch.nn.Module, spec: FeatureSpec, n: int, seed: int, world: int = 200,
                       reference: np.ndarray | None = None) -> dict:
    """Transitions between two random latents: the default (a searched clip, seams inertialized:
    :mod:`dcmm.transition`) and the paper's (frame t of G(z(s_t))), against a linear crossfade of the
    same two clips over the same frames (feature space, weight s_t = (t - 1) / (T - 1)): foot sliding,
    peak joint acceleration, jerk and realism (distance to the nearest of the given real windows) over
    the transition, next to the source clips themselves."""
    from dcmm.paths import transition
    from dcmm.generate import generate, sample_latents
    from dcmm.transition import DEFAULT_VIA, TransitionConfig, search_transition

    z = sample_latents(2 * n, G.cfg.latent_dim, seed + 11).numpy()
    z0, z1 = z[:n], z[n:]
    a, b = generate(G, z0), generate(G, z1)
    T = a.shape[1]
    s = np.linspace(0.0, 1.0, T)[None, :, None]
    fade = (1.0 - s) * a + s * b
    paper = np.stack([transition(G, p, q) for p, q in zip(z0, z1)])
    searched = np.stack([search_transition(G, spec, p.astype(np.float64), q.astype(np.float64),
                                           TransitionConfig(seed=seed + i)).clip for i, (p, q) in enumerate(zip(a, b))])
    rows = {}
    for name, clips in ((f"dcmm transition ({DEFAULT_VIA}, default)", searched), ("dcmm transition (paper)", paper),
                        ("linear crossfade", fade), ("source clips", np.concatenate([a, b]))):
        speed, jerk, peak = joint_motion_stats(spec, clips[:world])
        rows[name] = {"foot_sliding": foot_sliding_fraction(spec, clips[:world]), "peak_acceleration": peak,
                      "joint_jerk": jerk, "acceleration": float(np.abs(np.diff(clips, n=2, axis=1)).mean()),
                      "realism": float("nan") if reference is None else float(nearest_distances(clips, reference).mean())}
    return {"pairs": n, "rows": rows}


# ---- the whole suite ---------------------------------------------------------------------------


def run_evaluation(m, ds: MotionDataset, cfg: EvalConfig = EvalConfig(), encoder=None, baseline=None,
                   progress: bool = True, log=print) -> dict:
    """All sections for loaded model ``m`` on dataset ``ds``. ``encoder``: a loaded motion-encoder
    model for the Frechet distance (None: no FD); ``baseline``: a loaded Motion Manifold model for
    the baseline rows (None: none)."""
    from dcmm.encoder import embed

    m.spec.check_skeleton(ds.spec.skeleton, "dataset")
    t0 = time.perf_counter()
    timings = {}
    train, test, ref, noise = _real_sets(ds, cfg.n, cfg.seed, cfg.train_subsample)
    sample = model_sampler(m, ds)
    sets = {"generated": sample(cfg.n, cfg.seed), "real test windows": test, "gaussian noise": noise}
    base_sample = None
    if baseline is not None and m.kind is not ModelKind.MOTION_MANIFOLD:
        base_sample = manifold_sampler(baseline.net, ds)
        sets["motion manifold (decoded)"] = base_sample(cfg.n, cfg.seed)
    features = real_features = None
    if encoder is not None:
        features = lambda x: embed(encoder.net, x)  # noqa: E731
        real_features = features(ref)
    rows = [_set_stats(k, v, train, ref, ds.spec, cfg.world_clips, features, real_features)
            for k, v in tqdm(sets.items(), desc="sample quality", disable=not progress)]
    timings["quality"] = time.perf_counter() - t0
    log(f"sample quality: {timings['quality']:.0f} s")

    t = time.perf_counter()
    threshold = shift_threshold(ds, seed=cfg.seed)
    big = max(cfg.birthday_sizes) * 4
    pools = {"generated": sample(big, cfg.seed + 1), "real test windows": real_support_pool(ds)}
    if base_sample is not None:
        pools["motion manifold (decoded)"] = base_sample(big, cfg.seed + 1)
    birthday = birthday_test(pools, threshold, cfg.birthday_sizes, cfg.birthday_trials, cfg.seed)
    timings["birthday"] = time.perf_counter() - t
    log(f"birthday test: {timings['birthday']:.0f} s")

    t = time.perf_counter()
    if m.kind is ModelKind.DCMM:
        from dcmm.search import DEFAULT_METHOD

        models = {f"dcmm ({DEFAULT_METHOD}, default)": (m.generator, ModelKind.DCMM, DEFAULT_METHOD),
                  "dcmm (fast, no detail code)": (m.generator, ModelKind.DCMM, "fast"),
                  "dcmm (paper CMA-ES)": (m.generator, ModelKind.DCMM, "paper")}
    else:
        models = {str(m.kind): (m.generator, m.kind, None)}
    if baseline is not None and m.kind is not ModelKind.MOTION_MANIFOLD:
        models["motion manifold (diagonal CMA-ES)"] = (baseline.generator, ModelKind.MOTION_MANIFOLD, None)
    queries = keypose_queries(ds, cfg.keypose_queries, cfg.seed)
    keypose = keypose_section(models, ds, queries, train, cfg.keypose_max_iter, cfg.seed, progress)
    timings["keypose"] = time.perf_counter() - t
    log(f"key-pose search: {timings['keypose']:.0f} s")

    t = time.perf_counter()
    inbetween = inbetween_section(m.generator, m.kind, ds, cfg, progress)
    timings["inbetween"] = time.perf_counter() - t
    log(f"in-betweening: {timings['inbetween']:.0f} s")

    t = time.perf_counter()
    trans = (transition_section(m.net, ds.spec, cfg.transitions, cfg.seed, cfg.world_clips, reference=ref)
             if m.kind is ModelKind.DCMM else None)
    timings["transition"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    enc_info = None
    if encoder is not None:
        enc_info = {k: encoder.info.get(k) for k in ("steps", "test_accuracy", "train_accuracy", "contents", "styles")}
    return {"config": asdict(cfg), "model": {"kind": m.kind.value, **{k: m.info.get(k) for k in ("steps", "wall_hours")}},
            "rows": rows, "birthday": birthday, "keypose": keypose, "inbetween": inbetween, "transition": trans,
            "encoder": enc_info, "seconds": timings}


# ---- report ------------------------------------------------------------------------------------


def _fmt(v, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def format_rows(rows: list[dict]) -> str:
    head = ("| set | FD | nn_train | nn_other | diversity | coverage | std_ratio | accel | joint speed cm/s | "
            "jerk cm/s^3 | foot sliding | after clean-up |\n|---|---|---|---|---|---|---|---|---|---|---|---|")
    body = [f"| {r['set']} | {_fmt(r.get('fd'), '.2f')} | {r['nn_train']:.3f} | {r['nn_other']:.3f} | "
            f"{r.get('diversity', float('nan')):.2f} | {r['coverage']:.3f} | {r['std_ratio']:.3f} | "
            f"{r['acceleration']:.4f} | {_fmt(r.get('joint_speed'), '.1f')} | {_fmt(r.get('joint_jerk'), '.0f')} | "
            f"{_fmt(r['foot_sliding'], '.3f')} | {_fmt(r['foot_sliding_clean'], '.3f')} |" for r in rows]
    return "\n".join([head] + body)


def format_birthday(b: dict) -> str:
    sizes = b["sizes"]
    lines = [f"Near-duplicate threshold {b['threshold']:.3f} (median distance of a real window to the same "
             "motion one source frame later).\n", "| set | " + " | ".join(f"s={s}" for s in sizes) + " | support estimate |",
             "|---|" + "---|" * (len(sizes) + 1)]
    for name, r in b["sets"].items():
        rates = [_fmt(r["rates"].get(str(s)), ".2f") for s in sizes]
        est = f"~{r['support']:,}" if r["exact"] else f"> {r['support']:,}"
        lines.append(f"| {name} | " + " | ".join(rates) + f" | {est} (pool {r['pool']}) |")
    return "\n".join(lines)


def format_keypose(k: dict) -> str:
    lines = ["| method | keys | n | ok@tol | <=1 deg | <=2 deg | s median | s p90 | iters median | error | "
             "key err deg | realism (nn train) |", "|" + "---|" * 12]
    for s in k["summary"]:
        lines.append(f"| {s['method']} | {s['n_keys']} | {s['n']} | {s['success_tol']:.0%} | {s['success_1deg']:.0%} | "
                     f"{s['success_2deg']:.0%} | {s['seconds_median']:.2f} | {s['seconds_p90']:.2f} | "
                     f"{s['iterations_median']:.0f} | {s['error_mean']:.3f} | {s['key_error_deg_mean']:.2f} | "
                     f"{s['realism_mean']:.2f} |")
    lines.append(f"\nRealism of the query windows themselves: {k['query_realism']:.2f}; CMA-ES cap {k['max_iter']} "
                 f"iterations, tolerance {k['tol']}.")
    return "\n".join(lines)


def format_inbetween(ib: dict) -> str:
    gaps = list(ib["gaps"])
    methods = list(next(iter(ib["gaps"].values()))["scores"])
    lines = []
    for metric, title in (("l2q", "L2Q"), ("l2p", "L2P"), ("npss", "NPSS"), ("l2q_keys", "L2Q at the key frames")):
        lines += [f"\n{title} (lower is better)\n", "| method | " + " | ".join(f"gap {g}" for g in gaps) + " |",
                  "|---|" + "---|" * len(gaps)]
        for mth in methods:
            vals = [ib["gaps"][g]["scores"][mth][metric] for g in gaps]
            lines.append(f"| {mth} | " + " | ".join(f"{v:.4f}" if metric == "npss" else f"{v:.3f}" for v in vals) + " |")
    warped = [m for m in methods if m.endswith("+ warp")]
    for mth in warped:
        sizes = " / ".join(f"{ib['gaps'][g]['scores'][mth]['warp_max_deg_mean']:.1f}" for g in gaps)
        jerk = " / ".join(f"{ib['gaps'][g]['scores'][mth]['warp_jerk_added_pct']:+.1f}" for g in gaps)
        lines.append(f"\n{mth}: largest offset per window {sizes} deg (mean), jerk added {jerk} % (gaps {' / '.join(gaps)}).")
    return "\n".join(lines)


def format_transition(tr: dict) -> str:
    lines = ["| clip | foot sliding | peak joint accel cm/s^2 | jerk cm/s^3 | feature accel | realism (nn test) |",
             "|---|---|---|---|---|---|"]
    for name, r in tr["rows"].items():
        lines.append(f"| {name} | {r['foot_sliding']:.3f} | {r['peak_acceleration']:.0f} | {r['joint_jerk']:.0f} | "
                     f"{r['acceleration']:.4f} | {_fmt(r.get('realism'), '.2f')} |")
    return "\n".join(lines)


def format_report(res: dict) -> str:
    enc = res.get("encoder")
    enc_text = ("no encoder: Frechet distance not computed" if not enc else
                f"motion encoder trained {enc['steps']} steps on real train windows; held-out accuracy "
                f"content {enc['test_accuracy']['content']:.0%}, style {enc['test_accuracy']['style']:.0%}")
    parts = [f"# DCMM evaluation\n\nModel: {res['model']['kind']}, {res['model'].get('steps', '?')} training steps; "
             f"{res['config']['n']} clips per set; {res['seconds']['total']:.0f} s.\nFrechet features: {enc_text}.\n",
             "## Sample quality\n", format_rows(res["rows"]),
             "\n## Support (birthday paradox test)\n", format_birthday(res["birthday"]),
             "\n## Key-pose search\n", format_keypose(res["keypose"]),
             f"\n## In-betweening (LAFAN1 scores, {len(res['inbetween']['windows'])} test windows per gap)\n",
             format_inbetween(res["inbetween"])]
    if res.get("transition"):
        parts += [f"\n## Transitions ({res['transition']['pairs']} latent pairs)\n", format_transition(res["transition"])]
    parts += ["\n## What the figures mean\n", __doc__.split("\n\n", 1)[1],
              "\n![quality](quality.png)\n![support](support.png)\n![in-betweening](inbetween.png)\n"]
    return "\n".join(parts)


def _plots(res: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dcmm.io.files import atomic_path

    def save(fig, name):
        fig.tight_layout()
        with atomic_path(out / name) as tmp:
            fig.savefig(tmp, format="png", dpi=100)
        plt.close(fig)

    rows = res["rows"]
    keys = [k for k in ("fd", "nn_train", "diversity", "coverage", "std_ratio", "foot_sliding") if k in rows[0]]
    fig, axes = plt.subplots(1, len(keys), figsize=(3 * len(keys), 3.4))
    for ax, k in zip(np.atleast_1d(axes), keys):
        ax.bar(range(len(rows)), [np.nan_to_num(r[k]) for r in rows], color=[f"C{i}" for i in range(len(rows))])
        ax.set_title(k + (" (log scale)" if k == "fd" else ""))
        if k == "fd":
            ax.set_yscale("log")
        ax.set_xticks(range(len(rows)), [r["set"][:14] for r in rows], rotation=45, ha="right", fontsize=7)
    save(fig, "quality.png")

    b = res["birthday"]
    fig, ax = plt.subplots(figsize=(5, 3.4))
    for name, r in b["sets"].items():
        s = [int(k) for k in r["rates"]]
        ax.plot(s, list(r["rates"].values()), marker="o", label=name)
    ax.axhline(0.5, color="grey", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_xticks(b["sizes"], [str(s) for s in b["sizes"]])
    ax.minorticks_off()
    ax.set_xlabel("batch size s")
    ax.set_ylabel("P(near-duplicate in batch)")
    ax.legend(fontsize=7)
    save(fig, "support.png")

    ib = res["inbetween"]
    gaps = [int(g) for g in ib["gaps"]]
    fig, axes = plt.subplots(1, 3, figsize=(10, 3.2))
    for ax, metric in zip(axes, ("l2q", "l2p", "npss")):
        for mth in next(iter(ib["gaps"].values()))["scores"]:
            ax.plot(gaps, [ib["gaps"][str(g)]["scores"][mth][metric] for g in gaps], marker="o", label=mth)
        ax.set_title(metric.upper())
        ax.set_xlabel("gap (frames)")
    axes[0].legend(fontsize=7)
    save(fig, "inbetween.png")


def write_report(res: dict, out: str) -> str:
    """report.md, metrics.json and PNG plots into ``out``; returns the report text."""
    import json

    from dcmm.io.files import atomic_write_text

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "metrics.json", json.dumps(res, indent=1, default=float))
    _plots(res, out_dir)
    text = format_report(res)
    atomic_write_text(out_dir / "report.md", text)
    return text
