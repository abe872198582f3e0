"""The discriminator's own learning rate (``dcmm train --lr-d``, two time-scale updates): the paper's
single rate by default, the given one in D's optimiser, switched by a resume and kept after it."""
from __future__ import annotations

import pytest
import torch

from dcmm.train import TrainConfig, _start_state, build_state, checkpoint_config
from tests.tinydata import tiny_dataset


def _rates(st) -> tuple[float, float]:
    return st.opt_g.param_groups[0]["lr"], st.opt_d.param_groups[0]["lr"]


def test_by_default_both_networks_learn_at_one_rate():
    cfg = TrainConfig(lr=3e-4).updated({"g_widths": (8, 8, 8, 8, 8), "d_widths": (8, 8)}).resolved()
    assert cfg.lr_d is None
    assert _rates(build_state(cfg, 6, 30, 0, torch.device("cpu"))) == (3e-4, 3e-4)
    assert _rates(build_state(TrainConfig(lr=3e-4, lr_d=1.2e-3).updated({"d_widths": (8, 8)}).resolved(),
                              6, 30, 0, torch.device("cpu"))) == (3e-4, 1.2e-3)


def test_a_resume_switches_the_rate_and_keeps_it(tmp_path):
    from dcmm.cli import main

    ds = tiny_dataset(tmp_path)
    data = tmp_path / "ds.safetensors"
    ds.save(data)
    run = tmp_path / "run"
    base = ["train", "--data", str(data), "--out", str(run), "--preview-every", "0"]
    small = ["--g-widths", "16", "16", "8", "8", "8", "--d-widths", "8", "8"]
    assert main(base + ["--steps", "2", "--lr", "2e-4", *small]) == 0
    ckpt = run / "checkpoint.safetensors"
    assert checkpoint_config(ckpt).lr_d is None
    assert main(base + ["--resume", "--steps", "4", "--lr-d", "8e-4"]) == 0
    cfg = checkpoint_config(ckpt)
    assert (cfg.lr, cfg.lr_d) == (2e-4, 8e-4)
    st = _start_state(ds, cfg.resolved(), ckpt, resume=True, starting=False, rank=0, dev=torch.device("cpu"))
    assert _rates(st) == (2e-4, 8e-4)  # the resumed optimisers run at the checkpoint's two rates
    assert main(base + ["--resume", "--steps", "6"]) == 0  # left out: the run keeps its rate
    assert checkpoint_config(ckpt).lr_d == 8e-4


@pytest.mark.parametrize("bad", ["0", "-1e-4", "nan", "fast"])
def test_a_meaningless_rate_is_refused_by_the_parser(bad, tmp_path, capsys):
    from dcmm.cli import main

    with pytest.raises(SystemExit):
        main(["train", "--data", str(tmp_path / "none.safetensors"), "--out", str(tmp_path / "r"), "--lr-d", bad])
    assert "--lr-d" in capsys.readouterr().err
