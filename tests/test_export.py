"""ONNX export: parity with PyTorch at several batch sizes, and the CLI."""
import subprocess
import sys

import numpy as np
import pytest
import torch

from dcmm.export import export_onnx, onnx_session, run_onnx
from dcmm.modelfile import load_model, save_model
from dcmm.models import Generator, GeneratorConfig
from tests.tinydata import tiny_dataset


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("onnx")
    ds = tiny_dataset(tmp)
    torch.manual_seed(0)
    G = Generator(GeneratorConfig(latent_dim=12, pose_dim=ds.spec.dim, widths=(32, 32, 16, 16, 16)))
    save_model(tmp / "m.safetensors", "dcmm", G, ds.spec, {"steps": 0})
    return tmp / "m.safetensors"


def test_parity_dynamic_batch(model_file, tmp_path):
    m = load_model(model_file)
    path = export_onnx(m, tmp_path / "g.onnx")
    sess = onnx_session(path)
    rng = np.random.default_rng(0)
    for b in (1, 10, 80):
        z = rng.standard_normal((b, 12)).astype(np.float32) * 3
        with torch.no_grad():
            ref = m.net(torch.from_numpy(z)).numpy()
        out = run_onnx(sess, z)
        assert out.shape == (b, 30, m.spec.dim)
        assert np.abs(out - ref).max() <= 1e-4


def test_cli(model_file, tmp_path):
    r = subprocess.run([sys.executable, "-m", "dcmm.cli", "export-onnx", "--model", str(model_file),
                        "--out", str(tmp_path / "g.onnx")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "g.onnx").stat().st_size > 1000 and (tmp_path / "g.json").exists()


def test_onnx_backend_search_matches_torch(model_file):
    from dcmm.edit import Key, SearchConfig, search_keys
    from dcmm.export import OnnxGenerator
    m = load_model(model_file)
    with torch.no_grad():
        target = m.net(torch.randn(1, 12))[0, 7].numpy()
    cfg = SearchConfig(max_iter=25, seed=3)
    r_t = search_keys(m.net, m.spec, [Key(pose=target)], cfg)
    r_o = search_keys(OnnxGenerator(m), m.spec, [Key(pose=target)], cfg)
    assert r_o.iterations == r_t.iterations and abs(r_o.error - r_t.error) < 1e-3
    with pytest.raises(ValueError, match="no gradients"):
        search_keys(OnnxGenerator(m), m.spec, [Key(pose=target)], SearchConfig(gradient_only=2))


def test_cli_onnx_backend_needs_a_gradient_free_method(model_file, tmp_path, capsys):
    from dcmm.cli import main
    from dcmm.generate import write_motion

    m = load_model(model_file)
    with torch.no_grad():
        clip = m.net(torch.randn(1, 12))[0].numpy()
    write_motion(tmp_path / "k.bvh", m.spec, clip)
    args = ["keypose", "--model", str(model_file), "--key", f"{tmp_path / 'k.bvh'}:6", "--backend", "onnx"]
    assert main(args + ["--out", str(tmp_path / "a.bvh")]) == 2  # the default method uses gradients
    assert "--method paper" in capsys.readouterr().err and not (tmp_path / "a.bvh").exists()
    assert main(args + ["--method", "paper", "--max-iter", "5", "--out", str(tmp_path / "b.bvh")]) == 0
    assert "method paper" in capsys.readouterr().out and (tmp_path / "b.bvh").exists()
