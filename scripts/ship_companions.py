"""Ship the Motion Manifold baseline and the evaluation's motion encoder beside the default model.

    python scripts/ship_companions.py --data data/bandai.safetensors \
        [--mm runs/mm-bandai] [--encoder runs/encoder-bandai]

Measures what each card reports (baseline: reconstruction error on test windows; encoder: held-out
accuracy, already in its model file), copies both into dcmm/pretrained/ and writes their cards.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from dcmm.data import MotionDataset
from dcmm.io.files import atomic_write_text
from dcmm.modelfile import DEFAULT_BASELINE, DEFAULT_ENCODER, load_model, save_model

ROOT = Path(__file__).resolve().parents[1]
ATTRIBUTION = ("Kobayashi et al., \"Motion Capture Dataset for Practical Use of AI-based Motion Editing and "
               "Stylization\", arXiv:2306.08861, 2023 (Bandai Namco Research Inc.)")


def wall_seconds(log: Path) -> float:
    lines = [json.loads(x) for x in log.read_text().splitlines() if x.strip()]
    return lines[-1]["time"] - lines[0]["time"] if len(lines) > 1 else 0.0


@torch.no_grad()
def reconstruction(mm, ds: MotionDataset, n: int = 5000) -> dict:
    ids = ds.window_indices("test")
    ids = np.sort(np.random.default_rng(0).permutation(ids)[:n])
    x = torch.from_numpy(ds.windows(ids))
    y = mm.eval()(x)
    err = (y - x).numpy()
    scale = ds.spec.channel_scale()
    angle = np.array([ds.spec.is_angle(c) for c in ds.spec.names])
    return {"test_windows": int(len(ids)), "mse": float((err ** 2).mean()),
            "mean_abs_deg": float(np.abs(err[..., angle] * scale[angle]).mean())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="the dataset file both were trained on")
    p.add_argument("--mm", default=str(ROOT / "runs/mm-bandai"))
    p.add_argument("--encoder", default=str(ROOT / "runs/encoder-bandai"))
    a = p.parse_args()
    torch.set_num_threads(1)
    ds = MotionDataset.load(a.data)

    mm_run = Path(a.mm)
    mm = load_model(mm_run / "model.safetensors")
    params = sum(t.numel() for t in mm.net.parameters())
    rec = reconstruction(mm.net, ds)
    info = dict(mm.info) | {"params": params, "reconstruction": rec, "wall_seconds": round(wall_seconds(mm_run / "train.log")),
                            "licence": "CC BY-NC 4.0", "data": "Bandai-Namco-Research-Motiondataset-2"}
    save_model(DEFAULT_BASELINE, "motion-manifold", mm.net, mm.spec, info)
    cfg = mm.info["train_config"]
    H, L = mm.net.code_shape
    atomic_write_text(DEFAULT_BASELINE.parent / "MOTION_MANIFOLD_CARD.md", f"""# Baseline model: `{DEFAULT_BASELINE.name}`

The Motion Manifold convolutional autoencoder of Holden et al. 2016 (SIGGRAPH Asia technical brief
"Learning Motion Manifolds with Convolutional Autoencoders"), the DCMM paper's baseline, trained by this
project's own code (`dcmm train --model motion-manifold`) on the same train split and features as the
default DCMM model. It is here to reproduce the paper's comparison (`benchmarks/dcmm_vs_motion_manifold.py`)
and as a baseline row of `dcmm evaluate`; it is not meant for animation work.

| fact | value |
|---|---|
| network | dropout 0.25, Conv1d({mm.spec.dim} -> {H}, width 25, same), ReLU, max-pool 2 / un-pool x2, dropout, Conv1d({H} -> {mm.spec.dim}, width 25), linear output |
| parameters | {params:,} |
| code | {H} channels x {L} frames = {H * L} dims per 3-second window |
| loss | mean squared reconstruction error + 0.01 mean abs(W) (published) |
| training | Adam lr {cfg['lr']}, batch {cfg['batch']}, {cfg['steps']:,} updates ({rec['test_windows']} test windows measured); published: lr 1e-5, batch 1, 100 epochs. Width-25 convolutions cost 0.34 s per batch of 64 on one core of the project's CPU, so we trained with batch 16 for minutes, not days |
| wall time | {info['wall_seconds'] / 60:.0f} min on one CPU core (AMD EPYC, AVX2), shared with other work |
| reconstruction (test) | MSE {rec['mse']:.4f} (normalised features), mean joint-angle error {rec['mean_abs_deg']:.2f} deg |
| data / split | Bandai-Namco-Research-Motiondataset-2, same train/test split as the default model |
| licence | CC BY-NC 4.0 (inherited from the data): non-commercial use, attribution required |

Attribution: {ATTRIBUTION}.

Sampling for the evaluation: a per-dimension Gaussian fitted to the codes of 4,000 training windows,
decoded (the autoencoder has no prior of its own). Key poses are searched in the {H * L}-dim code with
the same CMA-ES code as DCMM (`dcmm keypose --model {DEFAULT_BASELINE.name} --method paper --diagonal`).

Regenerate: `dcmm train --model motion-manifold --data data/bandai.safetensors --out runs/mm-bandai`, then
`python scripts/ship_companions.py --data data/bandai.safetensors`.
""")
    print(f"baseline: {params:,} params, test MSE {rec['mse']:.4f}, {rec['mean_abs_deg']:.2f} deg")

    enc_run = Path(a.encoder)
    enc = load_model(enc_run / "model.safetensors")
    acc = enc.info["test_accuracy"]
    params = sum(t.numel() for t in enc.net.parameters())
    save_model(DEFAULT_ENCODER, "motion-encoder", enc.net, enc.spec, dict(enc.info) | {"params": params})
    atomic_write_text(DEFAULT_ENCODER.parent / "MOTION_ENCODER_CARD.md", f"""# Evaluation model: `{DEFAULT_ENCODER.name}`

The feature extractor of `dcmm evaluate`'s Frechet distance: a small 1-D convolutional classifier
({params:,} parameters, `dcmm.models.MotionEncoder`) trained by `dcmm train --model motion-encoder` on
real TRAIN windows only, to tell the {len(enc.info['contents'])} contents ({', '.join(enc.info['contents'])})
and {len(enc.info['styles'])} styles ({', '.join(enc.info['styles'])}) of the shared dataset apart (labels
from the file names). Its 64-d penultimate layer is the feature space, as FID uses an image classifier's
and motion-generation work an action classifier's. It never saw a generated clip and is independent of
every model it judges.

| fact | value |
|---|---|
| training | {enc.info['steps']:,} Adam steps (lr 1e-3, batch 64, cross-entropy on both heads), {enc.info['seconds']:.0f} s on one CPU core |
| held-out accuracy (test split, {acc['windows']} windows) | content {acc['content']:.1%}, style {acc['style']:.1%} |
| train accuracy | content {enc.info['train_accuracy']['content']:.1%}, style {enc.info['train_accuracy']['style']:.1%} |
| licence | CC BY-NC 4.0 (trained on the data): non-commercial use, attribution required |

Attribution: {ATTRIBUTION}.

For another dataset layout,
`dcmm evaluate` trains a fresh encoder on that dataset's train split and says so in its report.
""")
    print(f"encoder: {params:,} params, test accuracy content {acc['content']:.3f} style {acc['style']:.3f}")


if __name__ == "__main__":
    main()
