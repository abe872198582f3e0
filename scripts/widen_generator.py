"""Write a training checkpoint whose generator (and its EMA copy) is twice as wide as the given
checkpoint's and makes the same motion: a run continues with the capacity of a wider generator
from the quality it has reached, instead of starting over (Chen et al. 2016, Net2WiderNet).

    python scripts/widen_generator.py runs/wide-d2x/checkpoint.safetensors runs/wide-g2x/checkpoint.safetensors
    dcmm train --data data/bandai.safetensors --out runs/wide-g2x --resume --steps 300000 --threads 1

Every channel of stages 1-5 is copied once: a copy has the same incoming weights and bias, and the
next layer's weights on both halve. The doubled feature map has the same pixel norm (the mean of
squares over channels is unchanged when every channel appears twice), so the wider generator computes
the same function. Copies would get the same gradients and stay copies for ever, so ``--noise`` adds
that fraction of each weight tensor's std to the copies' incoming weights (the same draw for the
EMA generator). The discriminator, its Adam moments, the RNG states, the step and the loss history are
kept; the generator's Adam moments start fresh (its parameters are new). The checkpoint records
``widened_from``. The resumed run keeps the new widths (``--g-widths`` on resume is still refused).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from dcmm.checkpoint import checkpoint_meta
from dcmm.errors import InputError
from dcmm.io.files import atomic_path


def widened_state(sd: dict[str, torch.Tensor], noise: float, gen: torch.Generator) -> tuple[dict, list[torch.Tensor]]:
    """A generator state dict (:class:`dcmm.models.Generator`'s keys) with every stage's channels
    doubled, and the noise drawn for each copied weight (unit std: scale it by the tensor's std).
    ``noise`` 0: the same function."""
    convs = sorted(int(k.split(".")[1]) for k in sd if k.startswith("convs.") and k.endswith(".weight"))
    draws: list[torch.Tensor] = []

    def copies(w: torch.Tensor, dim: int) -> torch.Tensor:  # the copies of w's output channels, jittered
        draws.append(torch.randn(w.shape, generator=gen, dtype=w.dtype))
        return torch.cat([w, w + noise * w.std() * draws[-1]], dim=dim)

    out = {"stage1.weight": copies(sd["stage1.weight"], 1),  # ConvTranspose1d: (N, C_out, K)
           "stage1.bias": sd["stage1.bias"].repeat(2)}
    for i in convs:
        w = torch.cat([sd[f"convs.{i}.weight"]] * 2, dim=1) / 2  # (O, 2I, K): doubled inputs, each half the weight
        last = i == convs[-1]  # stage 6 makes the pose channels: not doubled
        out[f"convs.{i}.weight"] = w if last else copies(w, 0)
        out[f"convs.{i}.bias"] = sd[f"convs.{i}.bias"] if last else sd[f"convs.{i}.bias"].repeat(2)
    if set(out) != set(sd):
        raise InputError(f"not a DCMM generator's weights: {sorted(set(sd) ^ set(out))}")
    return out, draws


def widen_checkpoint(src: Path, dst: Path, noise: float, seed: int) -> dict:
    """Write ``dst``: ``src`` with G and EMA doubled (:func:`widened_state`), G's Adam moments fresh."""
    meta = checkpoint_meta(src)
    with safe_open(str(src), framework="pt") as f:
        t = {k: f.get_tensor(k) for k in f.keys()}
    nets = {}
    for prefix in ("G", "E"):  # the generator and its EMA copy: the same draws
        sd = {k[2:]: v for k, v in t.items() if k.startswith(prefix + ".")}
        nets[prefix] = widened_state(sd, noise, torch.Generator().manual_seed(seed))[0]
    keep = {k: v for k, v in t.items() if not k.startswith(("G.", "E.", "optG."))}
    tensors = keep | {f"{p}.{k}": v.contiguous() for p, sd in nets.items() for k, v in sd.items()}
    widths = [2 * w for w in meta["config"]["g_widths"]]
    meta = meta | {"config": meta["config"] | {"g_widths": widths},
                   "optG": {"param_groups": meta["optG"]["param_groups"], "keys": {}},
                   "widened_from": {"checkpoint": str(src), "step": meta["step"], "g_widths": meta["config"]["g_widths"],
                                    "noise": noise, "seed": seed}}
    with atomic_path(dst) as tmp:
        save_file(tensors, str(tmp), metadata={"dcmm_checkpoint": json.dumps(meta)})
    return meta


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", help="a training checkpoint (checkpoint.safetensors)")
    p.add_argument("out", help="the checkpoint to write (a new run folder's checkpoint.safetensors)")
    p.add_argument("--noise", type=float, default=0.01, help="jitter of the copies, a fraction of each weight's std")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if not 0 <= a.noise < 1:
        p.error(f"--noise must be 0 or more and below 1, not {a.noise}")
    out = Path(a.out)
    if out.exists():
        p.error(f"{out} exists: widen into a new run folder")
    try:
        meta = widen_checkpoint(Path(a.checkpoint), out, a.noise, a.seed)
    except InputError as e:
        p.error(str(e))
    print(f"wrote {out}: step {meta['step']}, G widths {meta['widened_from']['g_widths']} -> {meta['config']['g_widths']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
