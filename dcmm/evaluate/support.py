"""Support of the generator's distribution: the birthday paradox test (Arora et al. 2018). The
duplicate rate against batch size gives a support estimate; a near-duplicate is a pair nearer than
the median distance between a real window and the same motion 1/30 s later."""
from __future__ import annotations

import numpy as np

from dcmm import metrics
from dcmm.data import MotionDataset
from dcmm.errors import InputError
from dcmm.evaluate.config import EvalConfig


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


def support_section(ds: MotionDataset, sample, cfg: EvalConfig, baseline_sample=None) -> dict:
    """The birthday test on pools of generated clips (``sample(n, seed)``), real test windows and,
    given ``baseline_sample``, the baseline's clips; pools are 4x the largest batch size."""
    threshold = shift_threshold(ds, seed=cfg.seed)
    big = max(cfg.birthday_sizes) * 4
    pools = {"generated": sample(big, cfg.seed + 1), "real test windows": real_support_pool(ds)}
    if baseline_sample is not None:
        pools["motion manifold (decoded)"] = baseline_sample(big, cfg.seed + 1)
    return birthday_test(pools, threshold, cfg.birthday_sizes, cfg.birthday_trials, cfg.seed)
