"""The discriminator's minibatch-std groups (``dcmm train --mbstd-group``): the whole batch by default
(one statistic, as before), small groups give near-duplicate clips a statistic of their own; a resume
may switch the size, and nonsense sizes are refused."""
from __future__ import annotations

import pytest
import torch

from dcmm.errors import InputError
from dcmm.models import Discriminator, DiscriminatorConfig, MinibatchStd
from dcmm.train import TrainConfig, checkpoint_config
from tests.tinydata import tiny_dataset


def _stat(group: int, x: torch.Tensor) -> torch.Tensor:
    """The appended channel's value per clip."""
    out = MinibatchStd(group)(x)
    assert out.shape == (x.shape[0], x.shape[1] + 1, x.shape[2])
    assert torch.equal(out[:, :-1], x)  # the features pass through
    return out[:, -1, 0]


def test_the_whole_batch_gives_every_clip_one_statistic():
    x = torch.rand(8, 5, 3, generator=torch.Generator().manual_seed(0))
    stat = _stat(0, x)
    assert torch.equal(stat, x.std(dim=0, unbiased=False).mean().expand(8))  # the earlier statistic, bit for bit
    assert torch.equal(_stat(8, x), stat) and torch.equal(_stat(64, x), stat)  # a group of at least the batch


def test_small_groups_show_near_duplicates():
    x = torch.rand(8, 5, 3, generator=torch.Generator().manual_seed(1))
    x[0::2] = x[0] + 1e-4 * torch.rand(4, 5, 3)  # the even clips: nearly one clip; the odd ones differ
    stat = _stat(4, x)  # groups of 4: clips b mod 2
    assert torch.allclose(stat[0::2], stat[0].expand(4)) and torch.allclose(stat[1::2], stat[1].expand(4))
    odd = x[1::2].std(dim=0, unbiased=False).mean()
    assert stat[1] == pytest.approx(float(odd), rel=1e-6)
    assert stat[0] < 0.01 * stat[1]  # the near-duplicates' group stands out
    assert float(_stat(0, x)[0]) > 10 * float(stat[0])  # in the whole batch they do not


def test_a_group_size_that_does_not_divide_the_batch_takes_the_largest_divisor_below_it():
    x = torch.rand(6, 4, 2, generator=torch.Generator().manual_seed(2))
    stat = _stat(4, x)  # 6 clips: groups of 3, clips b mod 2
    assert stat[0] == pytest.approx(float(x[0::2].std(dim=0, unbiased=False).mean()), rel=1e-6)
    prime = torch.rand(5, 4, 2)  # no divisor from 2 to 4 (groups of one clip would give 0): the whole batch
    assert torch.equal(_stat(4, prime), _stat(0, prime))
    d = Discriminator(DiscriminatorConfig(frames=30, pose_dim=6, widths=(8, 8), mbstd_group=4))
    assert d(torch.rand(5, 30, 6)).shape == (5,)


@pytest.mark.parametrize("size", [1, -2])
def test_a_meaningless_group_size_is_refused(size):
    with pytest.raises(InputError, match="mbstd_group must be 0"):
        TrainConfig().updated({"mbstd_group": size}).resolved()


def test_a_resume_switches_the_group_size_and_the_checkpoint_records_it(tmp_path):
    from dcmm.cli import main

    data = tmp_path / "ds.safetensors"
    tiny_dataset(tmp_path).save(data)
    run = tmp_path / "run"
    base = ["train", "--data", str(data), "--out", str(run), "--preview-every", "0"]
    assert main(base + ["--steps", "2", "--g-widths", "16", "16", "8", "8", "8", "--d-widths", "8", "8"]) == 0
    ckpt = run / "checkpoint.safetensors"
    assert checkpoint_config(ckpt).discriminator.mbstd_group == 0
    assert main(base + ["--resume", "--steps", "4", "--mbstd-group", "4"]) == 0
    assert checkpoint_config(ckpt).discriminator.mbstd_group == 4
    assert main(base + ["--resume", "--steps", "6"]) == 0  # left out: the run keeps its size
    assert checkpoint_config(ckpt).discriminator.mbstd_group == 4
    with pytest.raises(SystemExit):
        main(base + ["--resume", "--steps", "8", "--mbstd-group", "two"])
