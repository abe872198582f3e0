"""The training's foot-skating penalty: zero for planted feet, grows with the glide, agrees with the
evaluation's sliding frames, and its gradient slows a gliding foot (``dcmm train --foot-weight``: its
logging and resume switch are in tests/test_mode_seeking.py, with the mode-seeking term's)."""
from __future__ import annotations

import pytest
import torch

from dcmm.cleanup import sliding_frames
from dcmm.features import decode_normalised
from dcmm.footskate import FootSkating
from dcmm.train import TrainConfig, checkpoint_config, train, train_step
from dcmm.windows import WindowSampler
from tests.test_train import SMALL
from tests.tinydata import tiny_dataset


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("tiny"))


def _standing(ds, glide_cm_s: float) -> torch.Tensor:
    """(1, T, D): one pose of a training window held still, its root gliding forward at ``glide_cm_s``."""
    x = torch.as_tensor(ds.windows(ds.window_indices("train")[:1])).clone()
    x[:] = x[:, :1]  # the same pose every frame
    spec = ds.spec
    for name, value in (("vel_x", 0.0), ("vel_z", glide_cm_s / spec.fps), ("yaw_rate", 0.0)):
        k = spec.channel(f"root.{name}")
        x[..., k] = float((value - spec.lo[k]) / (spec.hi[k] - spec.lo[k]) * 2 - 1)
    return x


def test_still_feet_cost_nothing_and_gliding_feet_cost_more_the_faster_they_glide(ds):
    fs = FootSkating(ds.spec)
    costs = [float(fs(_standing(ds, v))) for v in (0.0, 10.0, 30.0, 45.0)]
    assert costs[0] == costs[1] == 0.0  # below the metric's 15 cm/s
    assert 0 < costs[2] < costs[3]


def test_the_penalty_is_positive_where_the_evaluation_sees_sliding(ds):
    x = _standing(ds, 30.0)
    lrot, lpos = decode_normalised(ds.spec, x[0].numpy())
    assert sliding_frames(ds.spec.skeleton, lrot, lpos, ds.spec.fps, 15.0).any()
    assert float(FootSkating(ds.spec)(x)) > 0


def test_its_gradient_slows_the_glide_with_the_legs_not_by_slowing_the_root(ds):
    fs = FootSkating(ds.spec)
    x = _standing(ds, 30.0).requires_grad_(True)
    before = fs(x)
    before.backward()
    for name in ("vel_x", "vel_z", "yaw_rate"):
        assert torch.all(x.grad[..., ds.spec.channel(f"root.{name}")] == 0)
    assert x.grad.abs().sum() > 0
    with torch.no_grad():
        after = fs(x - 0.05 * x.grad / x.grad.abs().max())
    assert float(after) < float(before.detach())


def test_a_step_with_foot_weight_needs_the_penalty(ds, tmp_path):
    st = train(ds, tmp_path / "run", TrainConfig(steps=1, **SMALL), progress=False)
    sampler = WindowSampler(ds, 4)
    with pytest.raises(ValueError, match="foot-skating"):
        train_step(st, TrainConfig(steps=2, foot_weight=1.0, **SMALL).resolved(), sampler)
