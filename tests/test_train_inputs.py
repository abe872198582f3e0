"""`dcmm train` and `dcmm evaluate` under a demanding user's settings: values refused at parse time, a
run folder never replaced without --resume, a resume that refuses the settings it would ignore, and
fine-tuning that keeps the model's output low-pass (tiny runs on the tiny data set)."""
from __future__ import annotations

import json

import pytest
import torch
from safetensors import safe_open

from dcmm import cli
from dcmm.errors import InputError
from tests.tinydata import tiny_dataset

NETS = ["--g-widths", "16", "16", "8", "8", "8", "--d-widths", "8", "8", "8", "--preview-every", "0", "--threads", "1"]
TINY = NETS + ["--batch", "8"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("train_inputs")
    path = tmp / "ds.safetensors"
    tiny_dataset(tmp).save(path)
    return path


def _config(run) -> dict:
    with safe_open(str(run / "checkpoint.safetensors"), "np") as f:
        return json.loads(f.metadata()["dcmm_checkpoint"])["config"]


@pytest.mark.parametrize("flag, value, says", [
    ("--ema", "1", "< 1"), ("--ema", "nan", "finite"), ("--ema", "-0.1", ">= 0"), ("--r1", "-100", ">= 0"),
    ("--steps", "0", ">= 1"), ("--batch", "0", ">= 1"), ("--batch", "100000000", "<= 65536"), ("--lr", "0", "> 0"),
    ("--lr", "nan", "finite"), ("--g-kernel", "4", "must be odd"), ("--g-kernel", "0", ">= 1"),
    ("--ckpt-every", "0", ">= 1"), ("--preview-every", "-1", ">= 0"), ("--device", "meta", "give cpu, cuda"),
    ("--device", "foo", "give cpu, cuda"),
])
def test_settings_that_break_a_run_are_refused_at_parse_time(flag, value, says, capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        cli.main(["train", "--data", "d.safetensors", "--out", str(tmp_path / "r"), flag, value])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}" in err and says in err, err
    for widths in (["0", "0", "0", "0", "0"], ["-4", "8", "8", "8", "8"]):
        with pytest.raises(SystemExit):
            cli.main(["train", "--data", "d", "--out", "o", "--g-widths", *widths])


def test_a_new_run_never_replaces_the_one_in_its_folder(data, tmp_path, capsys):
    run = tmp_path / "run"
    assert cli.main(["train", "--data", str(data), "--out", str(run), "--steps", "4", "--ckpt-every", "2", *TINY]) == 0
    before = (run / "checkpoint.safetensors").read_bytes()
    capsys.readouterr()
    for extra in ([], ["--dry-run"]):
        assert cli.main(["train", "--data", str(data), "--out", str(run), "--steps", "2", *TINY, *extra]) == 2
        assert "holds a run (checkpoint.safetensors, model.safetensors): --resume continues it" in capsys.readouterr().err
    assert (run / "checkpoint.safetensors").read_bytes() == before


def test_a_resume_refuses_what_it_would_ignore_and_switches_what_it_can(data, tmp_path, capsys):
    run = tmp_path / "run"
    assert cli.main(["train", "--data", str(data), "--out", str(run), "--steps", "4", "--ckpt-every", "2",
                     "--lr", "1e-4", "--lr-d", "4e-4", *TINY]) == 0
    capsys.readouterr()
    for flag, value in (("--loss", "wgan-gp"), ("--batch", "32"), ("--seed", "7"), ("--ema", "0"), ("--r1", "5")):
        args = NETS if flag == "--batch" else TINY
        assert cli.main(["train", "--data", str(data), "--out", str(run), "--resume", "--steps", "6", *args,
                         flag, value]) == 2, flag
        assert "was trained with" in capsys.readouterr().err
    assert cli.main(["train", "--data", str(data), "--out", str(run), "--resume", "--steps", "6", "--lr", "1e-5",
                     "--ckpt-every", "1", *TINY]) == 0
    cfg = _config(run)
    assert cfg["lr"] == pytest.approx(1e-5) and cfg["lr_d"] == pytest.approx(4e-5)  # a decay of both: D keeps 4x
    assert cfg["ckpt_every"] == 1


def test_fine_tuning_keeps_the_models_output_low_pass(data, tmp_path):
    from dcmm.modelfile import load_model, save_model
    from dcmm.models import Generator, GeneratorConfig

    spec = load_model_spec(data)
    G = Generator(GeneratorConfig(latent_dim=8, frames=30, pose_dim=spec.dim, widths=(16, 16, 8, 8, 8), smooth=0.45))
    base = tmp_path / "base.safetensors"
    save_model(base, "dcmm", G, spec, {"steps": 0})
    run = tmp_path / "ft"
    assert cli.main(["train", "--data", str(data), "--out", str(run), "--steps", "2", "--init-from", str(base),
                     "--batch", "8", "--preview-every", "0", "--threads", "1"]) == 0
    assert load_model(run / "model.safetensors").net.cfg.smooth == 0.45


def load_model_spec(data):
    from dcmm.data import MotionDataset

    return MotionDataset.load(data).spec


def test_a_model_of_nan_weights_is_refused_when_loaded(data, tmp_path):
    from dcmm.modelfile import ModelFileError, load_model, save_model
    from dcmm.models import Generator, GeneratorConfig

    spec = load_model_spec(data)
    G = Generator(GeneratorConfig(latent_dim=8, frames=30, pose_dim=spec.dim, widths=(16, 16, 8, 8, 8)))
    with torch.no_grad():
        next(G.parameters()).fill_(float("nan"))
    path = tmp_path / "nan.safetensors"
    save_model(path, "dcmm", G, spec, {"steps": 0})
    with pytest.raises(ModelFileError, match="holds NaN or infinity: the run that wrote it diverged"):
        load_model(path)


def test_evaluate_refuses_data_it_cannot_measure_before_training_an_encoder(data, tmp_path, capsys):
    from dcmm.data import MotionDataset

    ds = MotionDataset.load(data)
    ds.files = [f"take_{k:03d}.bvh" for k in range(len(ds.files))]  # no content or style in the names
    one = tmp_path / "one.safetensors"
    ds.save(one)
    run = tmp_path / "run"
    assert cli.main(["train", "--data", str(one), "--out", str(run), "--steps", "2", *TINY]) == 0
    capsys.readouterr()
    assert cli.main(["evaluate", "--model", str(run / "model.safetensors"), "--data", str(one), "--out",
                     str(tmp_path / "ev"), "--n", "8", "--quick"]) == 2
    assert "one content and style label" in capsys.readouterr().err
    assert not (tmp_path / "ev" / "encoder").exists()


def test_the_baselines_refuse_the_gans_flags(data, tmp_path, capsys):
    """`--model motion-manifold --lr 5 --bf16 --g-widths 1 1 1 1 1` trained, ignoring them all; an encoder
    --resume wrote over the folder's baseline model."""
    base = ["train", "--data", str(data), "--out", str(tmp_path / "r"), "--steps", "2", "--threads", "1"]
    assert cli.main(base + ["--model", "motion-manifold", "--lr", "5", "--bf16", "--g-widths", "1", "1", "1", "1", "1"]) == 2
    err = capsys.readouterr().err
    assert "--model motion-manifold does not take --lr, --g-widths, --bf16" in err, err
    assert cli.main(base + ["--model", "motion-encoder", "--resume"]) == 2
    assert "--resume (the encoder trains in minutes" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_a_resume_refuses_a_dataset_of_the_same_channels_and_other_scaling(data, tmp_path, capsys):
    from dcmm.data import MotionDataset

    run = tmp_path / "run"
    assert cli.main(["train", "--data", str(data), "--out", str(run), "--steps", "2", "--ckpt-every", "2", *TINY]) == 0
    ds = MotionDataset.load(data)
    ds.spec.hi = ds.spec.hi * 3  # the same names, another scaling: its windows mean other poses
    other = tmp_path / "scaled.safetensors"
    ds.save(other)
    capsys.readouterr()
    assert cli.main(["train", "--data", str(other), "--out", str(run), "--resume", "--steps", "4", *TINY]) == 2
    assert "another skeleton, channel layout or scaling" in capsys.readouterr().err
