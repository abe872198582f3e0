"""Motion retrieval: the baseline a user would otherwise pick for key poses.

What a motion-matching database returns: the training window minimising the same objective as the
key-pose search, ``sum_k min_f ||W (x_f - P_k)||``, found exhaustively. Generation earns its place
where it meets the keys better than this does.
"""
from __future__ import annotations

import time

import numpy as np
import torch

from dcmm.data import MotionDataset


class Retrieval:
    """Exhaustive search over the TRAIN windows of a dataset.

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
