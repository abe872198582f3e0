"""The generator's optional output low-pass (GeneratorConfig.smooth) and the script that sets it."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter1d

from dcmm.modelfile import load_model, save_model
from dcmm.models import Generator, GeneratorConfig, gaussian_lowpass
from tests.tinydata import tiny_dataset

CFG = GeneratorConfig(latent_dim=12, pose_dim=10, widths=(32, 32, 16, 16, 16))


@pytest.mark.parametrize("sigma", [0.35, 0.5, 1.0, 2.5])
def test_lowpass_is_scipys_gaussian_filter_with_nearest_edges(sigma):
    x = torch.randn(3, 5, 30, dtype=torch.float64)
    ref = gaussian_filter1d(x.numpy(), sigma, axis=-1, mode="nearest")
    assert np.abs(gaussian_lowpass(x, sigma).numpy() - ref).max() < 1e-12


def test_smoothing_filters_the_output_and_off_leaves_it_unchanged():
    torch.manual_seed(0)
    plain = Generator(CFG)
    smooth = Generator(GeneratorConfig(**{**CFG.__dict__, "smooth": 0.5}))
    smooth.load_state_dict(plain.state_dict())  # no weights of its own: the same state dict loads
    z = torch.randn(6, 12)
    with torch.no_grad():
        a, b = plain(z).numpy(), smooth(z).numpy()
    assert np.abs(b - gaussian_filter1d(a, 0.5, axis=1, mode="nearest")).max() < 1e-6
    jerk = lambda y: np.abs(np.diff(y, n=3, axis=1)).mean()
    assert jerk(b) < 0.8 * jerk(a)
    z.requires_grad_(True)
    smooth(z).sum().backward()  # differentiable: searches optimise through it
    assert torch.isfinite(z.grad).all() and z.grad.abs().sum() > 0


def test_script_writes_a_smoothing_model_with_its_own_identity(tmp_path):
    import subprocess
    import sys

    ds = tiny_dataset(tmp_path)
    torch.manual_seed(0)
    G = Generator(GeneratorConfig(latent_dim=12, pose_dim=ds.spec.dim, widths=(32, 32, 16, 16, 16)))
    save_model(tmp_path / "m.safetensors", "dcmm", G, ds.spec, {"steps": 7})
    r = subprocess.run([sys.executable, "scripts/set_output_smoothing.py", str(tmp_path / "m.safetensors"),
                        str(tmp_path / "s.safetensors"), "--sigma", "0.5"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    a, b = load_model(tmp_path / "m.safetensors"), load_model(tmp_path / "s.safetensors")
    assert (a.net.cfg.smooth, b.net.cfg.smooth) == (0.0, 0.5)
    assert a.identity["id"] != b.identity["id"]  # latent files of one are refused by the other
    assert b.info["steps"] == 7
    z = torch.randn(4, 12)
    with torch.no_grad():
        assert np.abs(b.net(z).numpy() - gaussian_filter1d(a.net(z).numpy(), 0.5, axis=1, mode="nearest")).max() < 1e-6
    bad = subprocess.run([sys.executable, "scripts/set_output_smoothing.py", str(tmp_path / "m.safetensors"),
                          str(tmp_path / "x.safetensors"), "--sigma", "-1"], capture_output=True, text=True)
    assert bad.returncode == 2 and "0 or more" in bad.stderr and not (tmp_path / "x.safetensors").exists()


@pytest.mark.parametrize("bad", [float("nan"), -0.5, 1e9, "0.5"])
def test_a_model_file_with_a_smoothing_out_of_range_is_refused_by_name(tmp_path, bad):
    import json

    from safetensors import safe_open
    from safetensors.torch import save_file

    from dcmm.modelfile import ModelFileError

    ds = tiny_dataset(tmp_path)
    save_model(tmp_path / "m.safetensors", "dcmm", Generator(GeneratorConfig(latent_dim=12, pose_dim=ds.spec.dim,
                                                                               widths=(32, 32, 16, 16, 16))),
               ds.spec, {"steps": 0})
    with safe_open(str(tmp_path / "m.safetensors"), "pt") as f:
        tensors, meta = {k: f.get_tensor(k) for k in f.keys()}, json.loads(f.metadata()["dcmm"])
    meta["config"]["smooth"] = bad  # a hand-edited or hostile file: no huge filter, no crash deep inside
    save_file(tensors, str(tmp_path / "bad.safetensors"), metadata={"dcmm": json.dumps(meta)})
    with pytest.raises(ModelFileError, match="bad.safetensors: output smoothing sigma must be 0 or more"):
        load_model(tmp_path / "bad.safetensors")
