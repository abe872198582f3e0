"""Training: exact resume, divergence guard, interrupt, model files, sampling."""
from __future__ import annotations

import json
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

from dcmm.errors import InputError
from dcmm.generate import generate, sample_latents
from dcmm.modelfile import ModelFileError, load_model, save_model
from dcmm.models import DiscriminatorConfig, Generator, GeneratorConfig, project_latent
from dcmm.train import TrainConfig, TrainingDiverged, checkpoint_config, train
from tests.tinydata import tiny_dataset

G_SMALL = GeneratorConfig(latent_dim=8, widths=(16, 16, 8, 8, 8))
D_SMALL = DiscriminatorConfig(widths=(8, 8, 8))
SMALL = dict(generator=G_SMALL, discriminator=D_SMALL, log_every=5, preview_every=0)


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("tiny"))


def _weights(st):
    return torch.cat([p.detach().flatten() for p in list(st.G.parameters()) + list(st.D.parameters())])


@pytest.mark.parametrize("loss", ["sn", "wgan-gp"])
def test_resume_is_exact(ds, tmp_path, loss):
    cfg = TrainConfig(loss=loss, steps=20, ckpt_every=10, **SMALL)
    straight = train(ds, tmp_path / "a", cfg, progress=False)
    train(ds, tmp_path / "b", TrainConfig(loss=loss, steps=10, ckpt_every=10, **SMALL), progress=False)
    resumed = train(ds, tmp_path / "b", cfg, resume=True, progress=False)
    assert resumed.step == straight.step == 20
    assert torch.equal(_weights(straight), _weights(resumed))
    assert torch.equal(torch.cat([p.flatten() for p in straight.G_ema.parameters()]),
                       torch.cat([p.flatten() for p in resumed.G_ema.parameters()]))
    assert checkpoint_config(tmp_path / "b" / "checkpoint.safetensors").loss == loss


def test_wgan_defaults():
    c = TrainConfig(loss="wgan-gp").resolved()
    assert (c.d_steps, c.betas) == (5, (0.0, 0.9))
    c = TrainConfig().resolved()
    assert (c.d_steps, c.betas, c.batch, c.lr) == (1, (0.5, 0.999), 64, 1e-4)


def test_divergence_stops_and_keeps_checkpoint(ds, tmp_path):
    cfg = TrainConfig(steps=30, ckpt_every=10, **SMALL)
    def poison(st):
        if st.step == 14:
            with torch.no_grad():
                next(st.D.parameters()).fill_(float("nan"))
    with pytest.raises(TrainingDiverged, match="the last checkpoint .* is kept"):
        train(ds, tmp_path, cfg, progress=False, on_step=poison)
    early = TrainConfig(steps=30, ckpt_every=20, **SMALL)  # diverged before its first checkpoint: it says so
    with pytest.raises(TrainingDiverged, match=r"no checkpoint was written yet \(--ckpt-every\)"):
        train(ds, tmp_path / "early", early, progress=False, on_step=poison)
    assert checkpoint_config(tmp_path / "checkpoint.safetensors") is not None
    from safetensors import safe_open
    with safe_open(str(tmp_path / "checkpoint.safetensors"), "pt") as f:
        assert json.loads(f.metadata()["dcmm_checkpoint"])["step"] == 10
        assert all(torch.isfinite(f.get_tensor(k)).all() for k in f.keys() if k.startswith("D."))


def test_interrupt_saves_checkpoint(ds, tmp_path):
    def stop(st):
        if st.step == 7:
            raise KeyboardInterrupt
    st = train(ds, tmp_path, TrainConfig(steps=50, ckpt_every=100, **SMALL), progress=False, on_step=stop)
    assert st.step == 7
    resumed = train(ds, tmp_path, TrainConfig(steps=9, ckpt_every=100, **SMALL), resume=True, progress=False)
    assert resumed.step == 9


def test_model_file_round_trip_and_errors(ds, tmp_path):
    G = Generator(GeneratorConfig(latent_dim=8, pose_dim=ds.spec.dim, widths=(16, 16, 8, 8, 8)))
    save_model(tmp_path / "m.safetensors", "dcmm", G, ds.spec, {"steps": 0})
    m = load_model(tmp_path / "m.safetensors")
    z = sample_latents(3, 8, seed=1)
    assert np.array_equal(generate(m.net, z), generate(G.eval(), z))
    assert m.spec.names == ds.spec.names
    raw = (tmp_path / "m.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ModelFileError, match="damaged"):
        load_model(tmp_path / "cut.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a model")
    with pytest.raises(ModelFileError):
        load_model(tmp_path / "junk.safetensors")
    with pytest.raises(ModelFileError, match="not found"):
        load_model(tmp_path / "missing.safetensors")


def test_other_skeleton_is_rejected(ds):
    from dcmm.features import SkeletonMismatchError
    from tests.tinydata import walking_motion
    m = walking_motion(0)
    m.skeleton.names[1] = "Torso"
    with pytest.raises(SkeletonMismatchError, match="different skeleton"):
        ds.spec.check_skeleton(m.skeleton)


def test_generator_shapes_and_latent_sphere():
    for frames in (30, 24, 45):
        G = Generator(GeneratorConfig(latent_dim=50, frames=frames, pose_dim=17))
        x = G(torch.randn(3, 50))
        assert x.shape == (3, frames, 17) and x.abs().max() <= 1
    z = torch.randn(4, 50) * 5
    assert torch.allclose(project_latent(z).norm(dim=-1), torch.full((4,), 50 ** 0.5))
    G = Generator(GeneratorConfig())
    assert torch.allclose(G(z), G(z * 3), atol=1e-6)  # the latent space is the sphere: scale-free


def test_cli_dry_run_and_sample(ds, tmp_path):
    ds.save(tmp_path / "ds.safetensors")
    run = [sys.executable, "-m", "dcmm.cli"]
    r = subprocess.run(run + ["train", "--data", str(tmp_path / "ds.safetensors"), "--out", str(tmp_path / "run"),
                              "--dry-run"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    for f in ("checkpoint.safetensors", "model.safetensors", "train.log", "losses.png"):
        assert (tmp_path / "run" / f).exists(), f
    assert list((tmp_path / "run" / "preview").glob("*/index.html"))
    outs = []
    for k in range(2):
        r = subprocess.run(run + ["sample", "--model", str(tmp_path / "run" / "model.safetensors"), "--n", "3",
                                  "--seed", "5", "--out", str(tmp_path / f"s{k}")], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        outs.append([p.read_text() for p in sorted((tmp_path / f"s{k}").glob("*.bvh"))])
    assert len(outs[0]) == 3 and outs[0] == outs[1]
    r = subprocess.run(run + ["sample", "--model", str(tmp_path / "nope.safetensors"), "--out", str(tmp_path / "x")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "not found" in r.stderr


def test_resume_refuses_other_layout(ds, tmp_path):
    train(ds, tmp_path, TrainConfig(steps=2, ckpt_every=2, **SMALL), progress=False)
    other = tiny_dataset(tmp_path / "other", rotation="6d")
    with pytest.raises(ValueError, match="another skeleton, channel layout or scaling"):
        train(other, tmp_path, TrainConfig(steps=4, ckpt_every=2, **SMALL), resume=True, progress=False)
    (tmp_path / "checkpoint.safetensors").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="damaged"):
        train(ds, tmp_path, TrainConfig(steps=4, **SMALL), resume=True, progress=False)


# ---- device and architecture options -------------------------------------------------------------


def test_auto_device_picks_cuda_only_when_available(monkeypatch):
    from dcmm.devices import resolve_device

    # Mocked: this machine may have no GPU; the choice is what is under test, not CUDA itself.
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(ValueError, match="no CUDA device"):
        resolve_device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda")
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    assert resolve_device("cpu") == torch.device("cpu")


def test_device_reaches_every_tensor_of_a_step(ds):
    # The `meta` device stands in for CUDA (no GPU needed): any tensor a step left on the CPU would
    # show here, or fail to combine with the meta tensors.
    from dcmm.train import WindowSampler, build_state, train_step

    cfg = TrainConfig(batch=4, **SMALL).resolved()
    st = build_state(cfg, ds.spec.dim, ds.config.window, device="meta")
    sampler = WindowSampler(ds, cfg.batch, device="meta")
    assert sampler(st.gen).device.type == "meta"
    for loss in ("sn", "wgan-gp"):
        ld, lg = train_step(st, TrainConfig(loss=loss, batch=4, r1_weight=1.0, **SMALL).resolved(), sampler)
        assert ld.device.type == lg.device.type == "meta"
    kept = TrainConfig(batch=4, imle_weight=1.0, imle_pool=16, imle_refresh=4, **SMALL).resolved()
    for _ in range(2):  # the pull's pool: filled, then refreshed in part
        train_step(st, kept, sampler)
    assert st.imle.z.device.type == st.imle.clips.device.type == st.last_imle.device.type == "meta"
    nets = (st.G, st.D, st.G_ema)
    assert {t.device.type for n in nets for t in [*n.parameters(), *n.buffers()]} == {"meta"}
    moments = [v for o in (st.opt_g, st.opt_d) for s in o.state.values() for k, v in s.items() if k != "step"]
    assert moments and {v.device.type for v in moments} == {"meta"}  # Adam keeps only its step count on the CPU


def test_widths_are_options_stored_and_kept_on_resume(ds, tmp_path, capsys):
    from dcmm.cli import main

    data = tmp_path / "ds.safetensors"
    ds.save(data)
    run = tmp_path / "run"
    base = ["train", "--data", str(data), "--out", str(run), "--dry-run", "--preview-every", "0"]
    assert main(base + ["--g-widths", "24", "16", "16", "8", "8", "--g-kernel", "5", "--d-widths", "8", "16"]) == 0
    m = load_model(run / "model.safetensors")
    assert m.net.cfg.widths == (24, 16, 16, 8, 8) and m.net.cfg.kernel == 5
    stored = checkpoint_config(run / "checkpoint.safetensors")
    assert (stored.generator.widths, stored.generator.kernel, stored.discriminator.widths) == ((24, 16, 16, 8, 8), 5, (8, 16))
    capsys.readouterr()
    assert main(["train", "--data", str(data), "--out", str(run), "--resume", "--g-kernel", "3"]) == 2
    assert "g_kernel=5, not 3" in capsys.readouterr().err
    assert main(["train", "--data", str(data), "--out", str(run), "--resume", "--bf16"]) == 2
    assert "bf16=False, not True" in capsys.readouterr().err
    assert main(["train", "--data", str(data), "--out", str(run), "--resume", "--g-kernel", "5", "--steps", "6",
                 "--preview-every", "0"]) == 0  # the same settings, stated again, resume
    assert checkpoint_config(run / "checkpoint.safetensors").generator.widths == (24, 16, 16, 8, 8)


def test_lr_on_resume_is_a_step_decay(ds, tmp_path, monkeypatch):
    import dcmm.train
    from dcmm.cli import main

    data = tmp_path / "ds.safetensors"
    ds.save(data)
    run = tmp_path / "run"
    base = ["train", "--data", str(data), "--out", str(run), "--preview-every", "0", "--g-widths", "16", "16", "8",
            "8", "8", "--d-widths", "8", "8"]
    assert main(base + ["--steps", "4", "--lr", "2e-4"]) == 0
    assert checkpoint_config(run / "checkpoint.safetensors").lr == 2e-4
    seen = []
    step = dcmm.train.train_step

    def spy(st, cfg, *a, **k):
        seen.append({g["lr"] for opt in (st.opt_g, st.opt_d) for g in opt.param_groups})
        return step(st, cfg, *a, **k)

    monkeypatch.setattr(dcmm.train, "train_step", spy)
    assert main(["train", "--data", str(data), "--out", str(run), "--resume", "--steps", "6", "--lr", "5e-5",
                 "--preview-every", "0"]) == 0
    assert seen == [{5e-5}, {5e-5}]  # both optimisers, from the first resumed step
    assert checkpoint_config(run / "checkpoint.safetensors").lr == 5e-5  # a later resume keeps the new rate
    seen.clear()
    assert main(["train", "--data", str(data), "--out", str(run), "--resume", "--steps", "7", "--preview-every", "0"]) == 0
    assert seen == [{5e-5}]


def _sigint_inside_steps(monkeypatch, calls_to_interrupt: set[int], sig: int = signal.SIGINT):
    """Send a real SIGINT (or ``sig``) from inside train_step: at these minibatch draws (wgan-gp draws 5 per
    step, so draw 5k + 3 falls between two discriminator updates of step k + 1)."""
    import os

    from dcmm.train import WindowSampler

    draw = WindowSampler.__call__
    count = [0]

    def interrupting(self, gen):
        count[0] += 1
        if count[0] in calls_to_interrupt:
            os.kill(os.getpid(), sig)
        return draw(self, gen)

    monkeypatch.setattr(WindowSampler, "__call__", interrupting)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_inside_a_step_saves_at_the_step_boundary(ds, tmp_path, monkeypatch, sig):
    cfg = TrainConfig(loss="wgan-gp", steps=12, ckpt_every=100, **SMALL)
    straight = train(ds, tmp_path / "a", cfg, progress=False)
    _sigint_inside_steps(monkeypatch, {5 * 6 + 3}, sig)  # inside step 7
    st = train(ds, tmp_path / "b", cfg, progress=False)
    assert st.step == 7  # the step was finished, then saved
    assert checkpoint_config(tmp_path / "b" / "checkpoint.safetensors") is not None
    monkeypatch.undo()
    resumed = train(ds, tmp_path / "b", cfg, resume=True, progress=False)
    assert resumed.step == 12 and torch.equal(_weights(straight), _weights(resumed))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_second_ctrl_c_inside_a_step_keeps_the_last_checkpoint(ds, tmp_path, monkeypatch, sig):
    from dcmm.train import load_checkpoint

    cfg = TrainConfig(loss="wgan-gp", steps=12, ckpt_every=5, **SMALL)
    straight = train(ds, tmp_path / "a", cfg, progress=False)
    _sigint_inside_steps(monkeypatch, {5 * 7 + 2, 5 * 7 + 4}, sig)  # twice inside step 8: stop at once
    st = train(ds, tmp_path / "b", cfg, progress=False)
    assert st.step == 7  # steps 1-7 done, step 8 half done and not saved
    meta = load_checkpoint(tmp_path / "b" / "checkpoint.safetensors", st)
    assert meta["step"] == 5  # the last checkpoint, not the half-updated state
    monkeypatch.undo()
    resumed = train(ds, tmp_path / "b", cfg, resume=True, progress=False)
    assert resumed.step == 12 and torch.equal(_weights(straight), _weights(resumed))


# ------------------------------------------------------------------ starting from trained weights

def _flat(net):
    return torch.cat([p.detach().flatten() for p in net.state_dict().values()])


def test_init_from_model_file_gives_g_and_ema_with_a_fresh_d(ds, tmp_path):
    from dcmm.train import build_state, init_config, load_init

    src = train(ds, tmp_path / "src", TrainConfig(steps=6, ckpt_every=6, **SMALL), progress=False)
    model = tmp_path / "src" / "model.safetensors"
    # the defaults' (larger) G widths give way to the weights' own shapes; D starts fresh at the run's
    cfg = init_config(TrainConfig(init_from=str(model)), model, ds)
    assert (cfg.generator.widths, cfg.generator.latent_dim) == (G_SMALL.widths, 8)
    assert cfg.discriminator.widths == TrainConfig().discriminator.widths
    cfg = init_config(TrainConfig(init_from=str(model), discriminator=DiscriminatorConfig(widths=(4, 12))), model, ds)
    assert cfg.discriminator.widths == (4, 12) and cfg.generator.widths == G_SMALL.widths
    cfg = init_config(TrainConfig(init_from=str(model), discriminator=D_SMALL), model, ds)
    st = build_state(cfg, ds.spec.dim, ds.config.window)
    fresh_d = _flat(st.D)
    load_init(st, model)
    assert torch.equal(_flat(st.G), _flat(src.G_ema)) and torch.equal(_flat(st.G_ema), _flat(src.G_ema))
    assert torch.equal(_flat(st.D), fresh_d) and not torch.equal(_flat(st.D), _flat(src.D))
    # through train(): with lr 0 one step changes nothing, so the run's model is the source's
    run = train(ds, tmp_path / "ft", TrainConfig(steps=1, lr=0.0, init_from=str(model), preview_every=0),
                progress=False)
    assert torch.equal(_flat(run.G_ema), _flat(src.G_ema)) and run.step == 1
    assert checkpoint_config(tmp_path / "ft" / "checkpoint.safetensors").init_from == str(model)


def test_init_from_checkpoint_gives_all_three(ds, tmp_path):
    from dcmm.train import build_state, init_config, load_init

    src = train(ds, tmp_path / "src", TrainConfig(steps=6, ckpt_every=6, ema=0.9, **SMALL), progress=False)
    ckpt = tmp_path / "src" / "checkpoint.safetensors"
    st = build_state(init_config(TrainConfig(), ckpt, ds), ds.spec.dim, ds.config.window)
    load_init(st, ckpt)
    for mine, theirs in ((st.G, src.G), (st.D, src.D), (st.G_ema, src.G_ema)):
        assert torch.equal(_flat(mine), _flat(theirs))
    assert not torch.equal(_flat(src.G), _flat(src.G_ema))  # three different weight sets were compared
    assert st.step == 0 and not st.opt_g.state  # a fresh run: no step count, no Adam moments


def test_init_from_refuses_stated_shapes_that_the_weights_override(ds, tmp_path):
    from dcmm.train import check_init_config

    train(ds, tmp_path / "src", TrainConfig(steps=2, ckpt_every=2, **SMALL), progress=False)
    ckpt, model = tmp_path / "src" / "checkpoint.safetensors", tmp_path / "src" / "model.safetensors"
    same = {"g_widths": list(G_SMALL.widths), "d_widths": list(D_SMALL.widths), "g_kernel": None}
    check_init_config(ckpt, ds, same)  # stating the weights' own shapes is fine
    check_init_config(model, ds, {"d_widths": [4, 12]})  # a model file's D starts fresh: any widths
    with pytest.raises(InputError, match="discriminator has d_widths.*model.safetensors"):
        check_init_config(ckpt, ds, {"d_widths": [4, 12]})
    with pytest.raises(InputError, match="generator has g_widths"):
        check_init_config(model, ds, {"g_widths": [8, 8, 8, 8, 8]})


def test_init_from_refuses_another_layout(ds, tmp_path):
    from dcmm.features import SkeletonMismatchError

    train(ds, tmp_path / "src", TrainConfig(steps=2, ckpt_every=2, **SMALL), progress=False)
    other = tiny_dataset(tmp_path / "other", rotation="6d")
    for f in ("model.safetensors", "checkpoint.safetensors"):
        with pytest.raises(SkeletonMismatchError, match="--spec-from"):
            train(other, tmp_path / f"x{f}", TrainConfig(steps=1, init_from=str(tmp_path / "src" / f)), progress=False)
    longer = tiny_dataset(tmp_path / "long", window=24)
    with pytest.raises(ValueError, match="30-frame windows, the dataset has 24"):
        train(longer, tmp_path / "y", TrainConfig(steps=1, init_from=str(tmp_path / "src" / "model.safetensors")),
              progress=False)
    with pytest.raises(ValueError, match="not readable as a model file or training checkpoint"):
        (tmp_path / "junk.safetensors").write_bytes(b"junk")
        train(ds, tmp_path / "z", TrainConfig(steps=1, init_from=str(tmp_path / "junk.safetensors")), progress=False)


def test_finetune_defaults():
    from dcmm.cli import _train_defaults, build_parser
    from dcmm.train import FINETUNE_LR, FINETUNE_STEPS

    p = build_parser()
    assert _train_defaults(p.parse_args(["train", "--data", "d", "--out", "o"])) == (100_000, 1e-4)
    assert _train_defaults(p.parse_args(["train", "--data", "d", "--out", "o", "--init-from", "m"])) == (
        FINETUNE_STEPS, FINETUNE_LR)
    a = p.parse_args(["train", "--data", "d", "--out", "o", "--init-from", "m", "--steps", "7", "--lr", "0.001"])
    assert _train_defaults(a) == (7, 1e-3)
