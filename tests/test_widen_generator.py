"""scripts/widen_generator.py: a checkpoint with a generator twice as wide that makes the same motion,
and that a run resumes from."""
from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from dcmm.checkpoint import checkpoint_meta, load_checkpoint
from dcmm.models import DiscriminatorConfig, GeneratorConfig
from dcmm.train import TrainConfig, build_state, checkpoint_config, train
from tests.tinydata import tiny_dataset

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from widen_generator import widen_checkpoint, widened_state  # noqa: E402

SMALL = dict(generator=GeneratorConfig(latent_dim=8, widths=(16, 16, 8, 8, 8)),
             discriminator=DiscriminatorConfig(widths=(8, 8, 8)), log_every=5, preview_every=0, foot_weight=0.5)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("widen")
    ds = tiny_dataset(tmp)
    train(ds, tmp / "run", TrainConfig(steps=6, ckpt_every=6, **SMALL), progress=False)
    return ds, tmp / "run" / "checkpoint.safetensors"


def _state(ckpt: Path, ds):
    st = build_state(checkpoint_config(ckpt), ds.spec.dim, ds.config.window)
    load_checkpoint(ckpt, st)
    return st


@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_the_wider_generator_makes_the_same_motion(run, tmp_path, noise):
    ds, src = run
    dst = tmp_path / "w.safetensors"
    widen_checkpoint(src, dst, noise, seed=0)
    a, b = _state(src, ds), _state(dst, ds)
    assert b.G.cfg.widths == (32, 32, 16, 16, 16) and b.G_ema.cfg.widths == b.G.cfg.widths
    z = torch.randn(16, 8)
    with torch.no_grad():
        for old, new in ((a.G, b.G), (a.G_ema, b.G_ema)):
            diff = (old(z) - new(z)).abs().max().item()
            assert diff < 1e-5 if noise == 0 else 1e-5 < diff < 0.2
    # the rest of the run is kept: D, its moments, the step, the history; G's moments start fresh
    for p, q in zip(a.D.parameters(), b.D.parameters()):
        assert torch.equal(p, q)
    assert b.step == a.step and b.history == a.history and len(b.opt_d.state) == len(a.opt_d.state) > 0
    assert not b.opt_g.state
    meta = checkpoint_meta(dst)
    assert meta["widened_from"]["g_widths"] == [16, 16, 8, 8, 8] and meta["config"]["g_widths"] == [32, 32, 16, 16, 16]


def test_copies_drift_apart_and_the_run_resumes(run, tmp_path):
    ds, src = run
    folder = tmp_path / "wide"
    widen_checkpoint(src, folder / "checkpoint.safetensors", 0.01, seed=0)

    def halves(G):  # stage 1's channels and their copies
        w = G.stage1.weight.detach().clone()  # (N, 2C, K)
        return w[:, : w.shape[1] // 2], w[:, w.shape[1] // 2:]

    a0, b0 = halves(_state(folder / "checkpoint.safetensors", ds).G)
    cfg = replace(checkpoint_config(folder / "checkpoint.safetensors"), steps=10)
    st = train(ds, folder, cfg, resume=True, progress=False)
    assert st.step == 10 and st.G.cfg.widths == (32, 32, 16, 16, 16)
    a1, b1 = halves(st.G)
    moved = (a1 - a0).abs().max().item()
    print("moved", moved, "updates differ by", ((a1 - a0) - (b1 - b0)).abs().max().item())
    assert moved > 0 and ((a1 - a0) - (b1 - b0)).abs().max().item() > 1e-3 * moved  # the copies learn apart
    assert _state(folder / "checkpoint.safetensors", ds).step == 10  # and its checkpoint resumes


def test_noise_zero_keeps_the_copies_exact_and_bad_weights_are_refused():
    sd = {"stage1.weight": torch.randn(4, 3, 2), "stage1.bias": torch.randn(3),
          "convs.0.weight": torch.randn(5, 3, 3), "convs.0.bias": torch.randn(5)}
    out, draws = widened_state(sd, 0.0, torch.Generator().manual_seed(0))
    assert torch.equal(out["stage1.weight"][:, :3], out["stage1.weight"][:, 3:])
    assert out["convs.0.weight"].shape == (5, 6, 3) and torch.equal(out["convs.0.bias"], sd["convs.0.bias"])
    assert len(draws) == 1
    with pytest.raises(Exception, match="not a DCMM generator"):
        widened_state(sd | {"extra.weight": torch.zeros(1)}, 0.0, torch.Generator())


def test_script_refuses_an_existing_output_and_bad_noise(run, tmp_path):
    _, src = run
    (tmp_path / "x.safetensors").write_text("keep")
    r = subprocess.run([sys.executable, "scripts/widen_generator.py", str(src), str(tmp_path / "x.safetensors")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "exists" in r.stderr and (tmp_path / "x.safetensors").read_text() == "keep"
    r = subprocess.run([sys.executable, "scripts/widen_generator.py", str(src), str(tmp_path / "y.safetensors"),
                        "--noise", "-1"], capture_output=True, text=True)
    assert r.returncode == 2 and "--noise" in r.stderr and not (tmp_path / "y.safetensors").exists()
