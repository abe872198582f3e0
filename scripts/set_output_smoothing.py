"""Write a copy of a DCMM model file whose generator low-passes its output along time
(``GeneratorConfig.smooth``: the sigma of a fixed Gaussian in frames; 0 turns it off). The weights
are unchanged; the model's identity changes with its config, so latent files of the original are
refused by the copy.

    python scripts/set_output_smoothing.py MODEL.safetensors OUT.safetensors --sigma 0.5
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace

from dcmm.errors import InputError
from dcmm.modelfile import load_model, save_model
from dcmm.models import Generator, ModelKind


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("model", help="DCMM model file")
    p.add_argument("out", help="model file to write")
    p.add_argument("--sigma", type=float, required=True, help="Gaussian sigma in frames (0 = off)")
    a = p.parse_args(argv)
    m = load_model(a.model)
    if m.kind is not ModelKind.DCMM:
        p.error(f"{a.model}: a {m.kind} model; output smoothing belongs to DCMM generators")
    try:
        G = Generator(replace(m.net.cfg, smooth=a.sigma))
    except InputError as e:  # the generator's own range check (NaN, negative, longer than the window)
        p.error(f"--sigma: {e}")
    G.load_state_dict(m.net.state_dict())
    save_model(a.out, m.kind, G, m.spec, m.info | {"output_smooth_from": str(a.model)})
    print(f"wrote {a.out}: output low-pass sigma {a.sigma} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
