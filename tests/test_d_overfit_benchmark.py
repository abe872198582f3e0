"""benchmarks/d_overfit.py: the discriminator's logit statistics."""
from __future__ import annotations

import numpy as np
import torch

from benchmarks.d_overfit import logit_stats


class _MeanD(torch.nn.Module):
    """A stand-in discriminator: the logit is the clip's mean value."""

    def forward(self, x):
        return x.mean(dim=(1, 2))


def test_statistics_over_chunks_equal_those_of_the_whole_set():
    clips = np.random.default_rng(0).standard_normal((1001, 4, 3)).astype(np.float32)
    d = clips.mean(axis=(1, 2))
    s = logit_stats(_MeanD(), clips, chunk=100)  # eleven chunks, the last of one clip
    assert np.isclose(s["mean"], d.mean(), atol=1e-6) and np.isclose(s["std"], d.std(), atol=1e-6)
    assert s["r"] == np.sign(d).mean()


def test_r_is_one_where_every_clip_is_called_real():
    clips = np.full((10, 4, 3), 0.5, np.float32)
    assert logit_stats(_MeanD(), clips)["r"] == 1.0
    assert logit_stats(_MeanD(), -clips)["r"] == -1.0
