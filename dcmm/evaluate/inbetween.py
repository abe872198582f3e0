"""In-betweening with the LAFAN1 scores (Harvey et al. 2020): keys at fixed frames of test windows,
the frames in between filled by DCMM's timed-key search (raw and warped onto the keys), by SLERP and
by zero velocity; L2Q, L2P and NPSS on the filled frames and on the key frames."""
from __future__ import annotations

import numpy as np
import torch
from tqdm import tqdm

from dcmm import metrics
from dcmm.data import MotionDataset
from dcmm.evaluate.config import EvalConfig
from dcmm.evaluate.keypose import search_config_for
from dcmm.features import FeatureSpec, decode_normalised
from dcmm.kinematics import forward_kinematics
from dcmm.models import ModelKind
from dcmm.positions import clip_globals, clip_positions
from dcmm.posekeys import PoseKey, exact_pose_keys
from dcmm.search import Key, search_keys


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


def _fill_scores(gq: np.ndarray, gp: np.ndarray, fills: list[tuple], fill: list[int], keyf: list[int],
                 mean: np.ndarray, std: np.ndarray) -> dict:
    """Scores of one method's per-window (global quaternions, positions) on the filled frames, and
    ``*_keys`` on the key frames; truth ``gq``, ``gp`` (B, T, J, 4), (B, T, J, 3)."""
    Q, P = np.stack([q for q, _ in fills]), np.stack([p for _, p in fills])  # (B, T, J, 4), (B, T, J, 3)
    scores = _score(gq[:, fill], gp[:, fill], Q[:, fill], P[:, fill], mean, std)
    at_keys = _score(gq[:, keyf], gp[:, keyf], Q[:, keyf], P[:, keyf], mean, std)
    return scores | {"l2q_keys": at_keys["l2q"], "l2p_keys": at_keys["l2p"]}


def _interpolated(spec: FeatureSpec, lrot: np.ndarray, lpos: np.ndarray, keyf: list[int]) -> dict[str, tuple]:
    """``name -> (global quaternions, world positions)`` of one window filled by SLERP and by zero
    velocity between its key frames."""
    out = {}
    for name, fn in (("slerp", metrics.slerp_inbetween), ("zero-velocity", metrics.zero_velocity_inbetween)):
        r2, rp = fn(lrot, lpos[:, spec.root], keyf)
        lp = lpos.copy()
        lp[:, spec.root] = rp
        out[name] = forward_kinematics(spec.skeleton.parents, r2, lp)
    return out


def _searched(G: torch.nn.Module, kind: ModelKind | str, spec: FeatureSpec, x: np.ndarray, lrot: np.ndarray,
              gpos: np.ndarray, keyf: list[int], seed: int, max_iter: int):
    """One window (features ``x``, local rotations ``lrot``, world positions ``gpos``) filled by the
    timed-key search (full-pose keys plus the root's world position at each key frame) and by its
    result warped onto the keys: ((Q, P) searched, (Q, P) warped, search seconds, warp report)."""
    root = spec.skeleton.names[spec.root]
    keys = [Key(pose=x[f], frame=f, label=f"key {f}") for f in keyf]
    keys += [Key(pose=None, joint=root, position=gpos[f, spec.root], frame=f, label=f"root {f}") for f in keyf]
    r = search_keys(G, spec, keys, search_config_for(kind, seed=seed, max_iter=max_iter))
    # The keys as a DCC sends them (every joint's local rotation, the root's world position),
    # met exactly at the model's rate: the clip placed at the first key and warped through all.
    pose_keys = [PoseKey(time=f / spec.fps, lrot=lrot[f], root_pos=gpos[f, spec.root], label=f"key {f}")
                 for f in keyf]
    w_rot, w_pos, _, report = exact_pose_keys(spec, r.clip, pose_keys, spec.fps)
    return clip_globals(spec, r.clip), forward_kinematics(spec.skeleton.parents, w_rot, w_pos), r.seconds, report


def inbetween_section(G: torch.nn.Module | None, kind: ModelKind | str, ds: MotionDataset, cfg: EvalConfig,
                      progress: bool = True) -> dict:
    """LAFAN1-style in-betweening on test windows: keys at fixed frames (every ``gap`` frames and
    the last), the frames in between filled by DCMM's timed-key search (full-pose keys plus the
    root's world position at each key frame), by the same result warped so that every key holds
    exactly (:func:`dcmm.posekeys.exact_pose_keys`: every joint's rotation, the root's heading and
    position; the default of ``dcmm keypose``), by SLERP interpolation and by zero velocity. L2Q, L2P
    and NPSS on the filled frames; L2Q and L2P on the key frames too (``*_keys``: 0 where keys are met)."""
    spec = ds.spec
    T = ds.config.window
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
        fills = {m: [] for m in ((own, warped) if G is not None else ()) + ("slerp", "zero-velocity")}
        truth, seconds, reports = [], [], []
        for i, x in enumerate(clips):
            lrot, lpos = decode_normalised(spec, x)
            q, p = forward_kinematics(spec.skeleton.parents, lrot, lpos)
            truth.append((q, p))
            for name, qp in _interpolated(spec, lrot, lpos, keyf).items():
                fills[name].append(qp)
            if G is not None:
                found, warp, sec, report = _searched(G, kind, spec, x, lrot, p, keyf,
                                                     cfg.seed * 1000 + gap * 100 + i, cfg.keypose_max_iter)
                fills[own].append(found)
                fills[warped].append(warp)
                seconds.append(sec)
                reports.append(report)
            bar.update(1)
        gq = metrics.remove_quat_discontinuities(np.stack([q for q, _ in truth]))  # (B, T, J, 4)
        gp = np.stack([p for _, p in truth])  # (B, T, J, 3)
        scores = {name: _fill_scores(gq, gp, f, fill, keyf, mean, std) for name, f in fills.items()}
        if seconds:
            warp_deg = [r.max_offset_deg for r in reports]
            scores[own]["seconds_median"] = float(np.median(seconds))
            scores[warped] |= {"warp_max_deg_mean": float(np.mean(warp_deg)), "warp_max_deg": float(np.max(warp_deg)),
                               "warp_jerk_added_pct": float(np.mean([r.jerk_added_pct for r in reports]))}
        out["gaps"][str(gap)] = {"key_frames": keyf, "filled_frames": len(fill), "scores": scores}
    bar.close()
    return out
