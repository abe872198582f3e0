"""Average the generator weights of saved model files of one run (a longer horizon than the training's
EMA: Polyak averaging over snapshots). The files must share their architecture; the first one's
metadata (spec, widths, training info) is kept, with the averaged files named in it.

    python scripts/average_models.py OUT.safetensors runs/wide-d2x-snap/model-24000.safetensors ...

The generator has no spectral norm or other buffers, so the averaged weights are a model file like
any other (``dcmm sample --model OUT``, ``benchmarks/fd_curve.py --models OUT``).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save

from dcmm.io.files import atomic_write_bytes


def average(files: list[str]) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Mean of the tensors of ``files`` (float64 accumulation) and the first file's metadata."""
    total, meta, names = None, None, None
    for f in files:
        with safe_open(f, "pt") as h:
            tensors = {k: h.get_tensor(k).double() for k in h.keys()}
            meta = meta if meta is not None else dict(h.metadata() or {})
        if names is not None and (tensors.keys() != names or any(tensors[k].shape != total[k].shape for k in names)):
            raise SystemExit(f"{f}: other tensors or shapes than {files[0]}: average files of one architecture")
        names = tensors.keys()
        total = tensors if total is None else {k: total[k] + tensors[k] for k in names}
    return {k: (v / len(files)).float().contiguous() for k, v in total.items()}, meta


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out", help="model file to write")
    p.add_argument("models", nargs="+", help="model files of one run")
    a = p.parse_args(argv)
    tensors, meta = average(a.models)
    if "dcmm" in meta:
        info = json.loads(meta["dcmm"])
        info["averaged_from"] = [Path(m).name for m in a.models]
        meta["dcmm"] = json.dumps(info)
    atomic_write_bytes(a.out, save(tensors, metadata=meta))
    print(f"averaged {len(a.models)} models -> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
