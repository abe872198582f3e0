"""Latent files name the model that made them; another model refuses them with a clear message."""
import json

import numpy as np
import torch

from dcmm.cli import main
from dcmm.generate import LatentModelMismatch, load_code, save_latent
from dcmm.modelfile import load_model, save_model
from dcmm.models import Generator, GeneratorConfig
from tests.tinydata import tiny_dataset

import pytest


@pytest.fixture(scope="module")
def two_models(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("latent-models")
    ds = tiny_dataset(tmp)
    paths = []
    for seed in (0, 1):
        torch.manual_seed(seed)
        G = Generator(GeneratorConfig(latent_dim=12, pose_dim=ds.spec.dim, widths=(32, 32, 16, 16, 16)))
        save_model(tmp / f"m{seed}.safetensors", "dcmm", G, ds.spec, {"steps": 10 * (seed + 1)})
        paths.append(tmp / f"m{seed}.safetensors")
    return paths


def test_identity_is_stable_and_tells_weights_apart(two_models):
    a, a_again, b = load_model(two_models[0]), load_model(two_models[0]), load_model(two_models[1])
    assert a.identity == a_again.identity and len(a.identity["id"]) == 16
    assert a.identity["id"] != b.identity["id"]  # same architecture, other weights
    assert a.identity["config"]["widths"] == [32, 32, 16, 16, 16] and a.identity["steps"] == 10


def test_latent_file_records_its_model_and_is_refused_by_another(two_models, tmp_path):
    a, b = load_model(two_models[0]), load_model(two_models[1])
    path = tmp_path / "z.latent.json"
    save_latent(path, np.ones(12), model=a)
    assert json.loads(path.read_text())["model"]["id"] == a.identity["id"]
    z, _ = load_code(path, 12, model=a)
    assert np.array_equal(z, np.ones(12))
    with pytest.raises(LatentModelMismatch, match=f"id {a.identity['id']}.*not by this one .id {b.identity['id']}"):
        load_code(path, 12, model=b)
    old = tmp_path / "old.latent.json"  # written before latent files named their model: still read
    old.write_text(json.dumps({"z": [0.5] * 12, "latent_dim": 12}))
    assert load_code(old, 12, model=b)[0][0] == 0.5


def test_cli_refuses_another_models_latent(two_models, tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["sample", "--model", str(two_models[0]), "--n", "2", "--out", str(out)]) == 0
    pair = [str(out / "sample_000.latent.json"), str(out / "sample_001.latent.json")]
    assert main(["interpolate", *pair, "--t", "0.5", "--model", str(two_models[0]), "--out", str(tmp_path / "ok.bvh")]) == 0
    capsys.readouterr()
    assert main(["interpolate", *pair, "--t", "0.5", "--model", str(two_models[1]), "--out", str(tmp_path / "no.bvh")]) == 2
    err = capsys.readouterr().err
    assert "made by another model" in err and "sample_000.latent.json" in err
    assert not (tmp_path / "no.bvh").exists()
    ok = json.loads((tmp_path / "ok.latent.json").read_text())
    assert ok["model"]["id"] == load_model(two_models[0]).identity["id"]  # an edit's latent names its model too
