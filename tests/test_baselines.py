"""Motion Manifold baseline: training lowers the reconstruction error; its code is searchable."""
import json

import numpy as np
import pytest
import torch

from dcmm.baselines import MMTrainConfig, train_motion_manifold
from dcmm.models import ManifoldDecoder
from dcmm.search import Key, SearchConfig, load_model_code, search_keys
from dcmm.modelfile import load_model
from tests.tinydata import tiny_dataset


def test_train_and_search(tmp_path):
    ds = tiny_dataset(tmp_path)
    x = torch.from_numpy(ds.windows(ds.window_indices("train")[:32]))
    cfg = MMTrainConfig(steps=60, batch=16, log_every=10, ckpt_every=30)
    net = train_motion_manifold(ds, tmp_path / "mm", cfg, progress=False)
    m = load_model(tmp_path / "mm" / "model.safetensors")
    assert m.kind == "motion-manifold" and m.latent_dim == 256 * 15
    with torch.no_grad():
        fresh = torch.nn.functional.mse_loss(type(net)(net.cfg).eval()(x), x)
        trained = torch.nn.functional.mse_loss(m.net(x), x)
    assert trained < fresh
    dec = ManifoldDecoder(m.net)
    key = Key(pose=x[0, 10].numpy(), label="k")
    r = search_keys(dec, m.spec, [key], SearchConfig(generations=20, diagonal=True, prior=0.0))
    first = search_keys(dec, m.spec, [key], SearchConfig(generations=1, diagonal=True, prior=0.0))
    assert r.z.shape == (3840,) and r.iterations == 20
    assert r.error < 0.9 * first.error  # the search moves towards the key, not only stays finite
    with torch.no_grad():
        assert np.allclose(dec(torch.tensor(r.z[None], dtype=torch.float32))[0].numpy(), r.clip, atol=1e-5)
    # A latent file with a DCMM detail code is refused for this model, with the reason
    from dcmm.generate import save_latent

    path = tmp_path / "code.latent.json"
    save_latent(path, r.z, np.zeros((96, 30)))
    with pytest.raises(ValueError, match="holds a detail code"):
        load_model_code(m, path)
    save_latent(path, r.z)
    assert load_model_code(m, path)[1] is None

    # The default search method's detail code is off for a decoder without one (the CLI says nothing)
    from dcmm.cli import main
    from dcmm.generate import write_motion

    clip = tmp_path / "clip.bvh"
    write_motion(clip, m.spec, x[0].numpy())
    out = tmp_path / "key.bvh"
    assert main(["keypose", "--model", str(tmp_path / "mm" / "model.safetensors"), "--key", f"{clip}:10",
                 "--grad-steps", "3", "--screen", "8", "--out", str(out)]) == 0
    assert out.exists() and "detail" not in json.loads(out.with_suffix(".latent.json").read_text())
