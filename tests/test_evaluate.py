"""Quality metrics on golden cases, and `dcmm evaluate` end to end on a tiny model."""
import json
import subprocess
import sys

import numpy as np
import torch

from dcmm.evaluate import coverage, foot_sliding_fraction, nearest_distances
from dcmm.modelfile import save_model
from dcmm.models import Generator, GeneratorConfig
from tests.tinydata import tiny_dataset


def test_nearest_distances_golden():
    a = np.random.default_rng(0).standard_normal((20, 5, 3))
    assert np.allclose(nearest_distances(a, a), 0.0, atol=1e-5)
    shifted = a + np.array([3.0, 0, 0])  # every element moved by 3 along one axis: distance 3 * sqrt(5)
    far = nearest_distances(shifted, a)
    assert far.min() > 0
    b = np.stack([a[0], a[0] + 0.5])
    assert np.allclose(nearest_distances(b, b, exclude_self=True), 0.5 * np.sqrt(15), atol=1e-5)


def test_coverage_golden():
    a = np.random.default_rng(1).standard_normal((50, 4))
    assert coverage(a, a) == 1.0  # every window has itself at distance 0
    assert coverage(a + 100.0, a) == 0.0


def test_real_clips_slide_less_than_shuffled(tmp_path):
    ds = tiny_dataset(tmp_path)
    x = ds.windows(ds.window_indices("train")[:6])
    noisy = np.clip(x + np.random.default_rng(0).normal(0, 0.3, x.shape), -1, 1).astype(np.float32)
    assert foot_sliding_fraction(ds.spec, x) <= foot_sliding_fraction(ds.spec, noisy)


def test_cli_evaluate(tmp_path):
    ds = tiny_dataset(tmp_path)
    ds.save(tmp_path / "ds.safetensors")
    torch.manual_seed(0)
    G = Generator(GeneratorConfig(latent_dim=8, pose_dim=ds.spec.dim, widths=(16, 16, 8, 8, 8)))
    save_model(tmp_path / "m.safetensors", "dcmm", G, ds.spec, {"steps": 0})
    r = subprocess.run([sys.executable, "-m", "dcmm.cli", "evaluate", "--model", str(tmp_path / "m.safetensors"),
                        "--data", str(tmp_path / "ds.safetensors"), "--out", str(tmp_path / "ev"), "--n", "20"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rows = json.loads((tmp_path / "ev" / "metrics.json").read_text())["rows"]
    assert [row["set"] for row in rows] == ["generated", "real test windows", "gaussian noise"]
    assert (tmp_path / "ev" / "report.md").read_text().count("|") > 20 and (tmp_path / "ev" / "metrics.png").exists()
