"""The training's mode-seeking term (``dcmm train --diversity-weight``): large for near-duplicate
clips of distant latents, its gradient pulls such clips apart; it, the foot-skating term and the
nearest-sample pull (``--imle-weight``, tests/test_imle.py) are logged and switched on and off by a resume."""
from __future__ import annotations

import json

import pytest
import torch

from dcmm.losses import mode_seeking_loss
from dcmm.train import checkpoint_config
from tests.tinydata import tiny_dataset


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("tiny"))


def test_near_duplicates_of_distant_latents_cost_more_than_clips_apart():
    g = torch.Generator().manual_seed(0)
    z = torch.randn(8, 50, generator=g)
    clips = torch.rand(8, 30, 6, generator=g)
    apart = float(mode_seeking_loss(z, clips))
    twins = clips.clone()
    twins[4:] = twins[:4] + 0.001  # each pair (i, i + 4): two latents, nearly one clip
    assert float(mode_seeking_loss(z, twins)) > 50 * apart
    assert float(mode_seeking_loss(z * 2, clips)) == pytest.approx(2 * apart, rel=1e-5)  # per unit of latent distance


def test_its_gradient_pulls_a_near_duplicate_pair_apart():
    g = torch.Generator().manual_seed(1)
    z = torch.randn(4, 50, generator=g)
    clips = torch.rand(4, 30, 6, generator=g)
    clips[2:] = clips[:2] + 0.01
    clips.requires_grad_(True)
    before = (clips[:2] - clips[2:]).abs().mean()
    mode_seeking_loss(z, clips).backward()
    with torch.no_grad():
        after = (clips - 1e-4 * clips.grad)
        assert (after[:2] - after[2:]).abs().mean() > before  # one descent step: the twins move apart


@pytest.mark.parametrize("flag,field,logged", [("--diversity-weight", "diversity_weight", "loss_diversity"),
                                                ("--foot-weight", "foot_weight", "loss_foot"),
                                                ("--imle-weight", "imle_weight", "loss_imle")])
def test_a_generator_loss_term_is_logged_and_a_resume_switches_it_on_and_off(ds, tmp_path, flag, field, logged):
    from dcmm.cli import main

    data = tmp_path / "ds.safetensors"
    ds.save(data)
    run = tmp_path / "run"
    base = ["train", "--data", str(data), "--out", str(run), "--preview-every", "0"]
    assert main(base + ["--steps", "4", "--g-widths", "16", "16", "8", "8", "8", "--d-widths", "8", "8"]) == 0
    assert getattr(checkpoint_config(run / "checkpoint.safetensors"), field) == 0.0  # off unless asked for
    assert logged not in (run / "train.log").read_text()
    assert main(base + ["--resume", "--steps", "200", flag, "0.5"]) == 0
    assert getattr(checkpoint_config(run / "checkpoint.safetensors"), field) == 0.5
    lines = [json.loads(line) for line in (run / "train.log").read_text().splitlines()]
    assert lines and all(line[logged] >= 0 for line in lines)  # the resumed steps' lines carry it
    assert main(base + ["--resume", "--steps", "201"]) == 0  # a later resume keeps it
    assert getattr(checkpoint_config(run / "checkpoint.safetensors"), field) == 0.5
    assert main(base + ["--resume", "--steps", "202", flag, "0"]) == 0  # and one can switch it off
    assert getattr(checkpoint_config(run / "checkpoint.safetensors"), field) == 0.0


def test_a_batch_without_pairs_is_refused_before_training(ds, tmp_path):
    from dcmm.errors import InputError
    from dcmm.train import TrainConfig, train
    from tests.test_train import SMALL

    with pytest.raises(InputError, match="pairs"):
        train(ds, tmp_path / "run", TrainConfig(steps=1, batch=1, diversity_weight=0.1, **SMALL), progress=False)
    assert not (tmp_path / "run" / "checkpoint.safetensors").exists()
