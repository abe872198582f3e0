"""In-betweening benchmark: the LAFAN1 scores of ``dcmm evaluate`` on many test windows, alone.

The same code as the evaluation's in-betweening section (:func:`dcmm.evaluate.inbetween_section`):
seeded test windows, keys every 5, 10, 15 or 29 frames (and the last frame), the frames in between
filled by DCMM's timed-key search (the default method), by that result warped so that every key holds
exactly (the default of ``dcmm keypose``), by SLERP and by zero velocity; L2Q, L2P and NPSS on the
filled frames, L2Q and L2P on the key frames, the warp's size and the jerk it adds. ``dcmm evaluate
--inbetween-windows N`` gives the same figures inside the whole report; this script skips the other
sections so that 100 windows per gap fit in a run.

    python benchmarks/inbetween.py --data dataset.safetensors [--model model.safetensors] [--windows 100]
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

torch.set_num_threads(1)

from dcmm.data import MotionDataset  # noqa: E402
from dcmm.evaluate import EvalConfig, format_inbetween, inbetween_section  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.modelfile import load_model  # noqa: E402
from dcmm.provenance import provenance  # noqa: E402

DEFAULT_OUT = Path(__file__).parent / "results" / "inbetween.json"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default=None, help="model file (default: the shipped model)")
    p.add_argument("--data", required=True, help="dataset file from `dcmm prepare` (its test split is scored)")
    p.add_argument("--windows", type=int, default=100, help="test windows per gap")
    p.add_argument("--seed", type=int, default=0, help="seed of the windows and of the searches")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="JSON results file")
    a = p.parse_args(argv)

    m = load_model(a.model)
    ds = MotionDataset.load(a.data)
    m.spec.check_layout(ds.spec, a.data)
    cfg = EvalConfig(seed=a.seed, inbetween_windows=a.windows)
    t0 = time.perf_counter()
    res = {"gaps": {}}
    for gap in cfg.gaps:  # one gap at a time, written as it completes (same windows and seeds as one call)
        part = inbetween_section(m.generator, m.kind, ds, dataclasses.replace(cfg, gaps=(gap,)))
        res = {"gaps": res["gaps"] | part["gaps"], "windows": part["windows"]}
        seconds = time.perf_counter() - t0
        result = {"command": " ".join(sys.argv), "model": str(a.model or "shipped"),
                  "model_info": {"kind": m.kind, "steps": m.info.get("steps")}, "data": str(a.data),
                  "config": dataclasses.asdict(cfg), "gaps_done": list(res["gaps"]), "inbetween": res,
                  "seconds": seconds, "provenance": provenance(seeds={"seed": a.seed}, data=[a.data, a.model])}
        atomic_write_text(a.out, json.dumps(result, indent=1))
        print(f"gap {gap} done ({seconds:.0f} s); wrote {a.out}", file=sys.stderr, flush=True)
    print(f"In-betweening, {len(res['windows'])} test windows per gap, {seconds:.0f} s")
    print(format_inbetween(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
