"""What a training step costs with the nearest-sample pull (``--imle-weight``, IMLE) at several
pool sizes, fresh each update or kept across updates (``--imle-refresh``), next to the same step
without it, in one run (the ratio survives a noisy machine).

    python benchmarks/imle_step.py --data data/bandai.safetensors --checkpoint checkpoints/wide-d2x/checkpoint.safetensors

Each variant loads the same checkpoint (the run's architecture, rates and terms; the pull's weight and
pool set per row) and times ``--steps`` generator updates after one warm-up step, the variants
interleaved over ``--rounds`` rounds (a kept pool is filled by the warm-up step); the table gives the
median ms per step, its ratio to the step without the pull, and how near the pull's picks are: the
median distance from a batch of real windows to its nearest clip in the pool after the timed steps
(a kept pool's clips as it holds them, rendered up to pool / refresh updates before).
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from dcmm.checkpoint import load_checkpoint  # noqa: E402
from dcmm.data import MotionDataset  # noqa: E402
from dcmm.footskate import FootSkating  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.provenance import provenance  # noqa: E402
from dcmm.train import TrainConfig, build_state, checkpoint_config, train_step  # noqa: E402
from dcmm.windows import WindowSampler  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def step_ms(ds: MotionDataset, cfg: TrainConfig, checkpoint: str | None, steps: int) -> tuple[float, float | None]:
    """(mean wall-clock ms of ``steps`` training steps of ``cfg`` after one warm-up step, median distance
    from a fresh batch of real windows to the nearest clip of the pull's pool then; None without the pull)."""
    st = build_state(cfg, ds.spec.dim, ds.config.window)
    if checkpoint:
        load_checkpoint(checkpoint, st)
    if cfg.foot_weight:
        st.foot = FootSkating(ds.spec)
    sampler = WindowSampler(ds, cfg.batch)
    train_step(st, cfg, sampler)
    t = time.perf_counter()
    for _ in range(steps):
        train_step(st, cfg, sampler)
    ms = (time.perf_counter() - t) / steps * 1000
    if st.imle is None:
        return ms, None
    real = sampler(torch.Generator().manual_seed(0))  # the clips as the pool holds them (a kept pool's: aged)
    return ms, float(torch.cdist(real.flatten(1), st.imle.clips).min(1).values.median())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--checkpoint", default=str(ROOT / "checkpoints/wide-d2x/checkpoint.safetensors"),
                   help="the run whose step is timed (its config and weights); '' for a fresh default config")
    p.add_argument("--pools", type=int, nargs="+", default=[256, 1024])
    p.add_argument("--kept", nargs="*", default=["4096:256"], metavar="POOL:REFRESH",
                   help="pools kept across updates, with the latents redrawn per update")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/imle_step.json"))
    a = p.parse_args(argv)
    ds = MotionDataset.load(a.data)
    base = (checkpoint_config(a.checkpoint) if a.checkpoint else TrainConfig()).resolved()
    pull = lambda **pool: replace(base, imle_weight=base.imle_weight or 10.0, **pool).resolved()  # noqa: E731
    variants = {"without the pull": replace(base, imle_weight=0.0)}
    variants |= {f"IMLE, pool {n}": pull(imle_pool=n) for n in a.pools}
    for kept in a.kept:
        n, r = (int(v) for v in kept.split(":"))
        variants[f"IMLE, pool {n} kept, {r} redrawn per step"] = pull(imle_pool=n, imle_refresh=r)
    times: dict[str, list[float]] = {name: [] for name in variants}
    reach: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(a.rounds):
        for name, cfg in variants.items():
            ms, dist = step_ms(ds, cfg, a.checkpoint or None, a.steps)
            times[name].append(ms)
            if dist is not None:
                reach[name].append(dist)
    ref = float(np.median(times["without the pull"]))
    rows = [{"variant": name, "ms_per_step": float(np.median(t)), "ratio": float(np.median(t)) / ref, "runs": t,
             "nearest_distance": float(np.median(reach[name])) if reach[name] else None}
            for name, t in times.items()]
    print(f"CPU capability {torch.backends.cpu.get_cpu_capability()}, 1 thread, batch {base.batch}, "
          f"G widths {list(base.generator.widths)}\n")
    print("| variant | ms per step (median) | ratio | a real window's nearest clip in the pool (median distance) |\n"
          "|---|---|---|---|")
    for r in rows:
        reach_cell = "-" if r["nearest_distance"] is None else f"{r['nearest_distance']:.2f}"
        print(f"| {r['variant']} | {r['ms_per_step']:.0f} | {r['ratio']:.2f}x | {reach_cell} |")
    atomic_write_text(a.out, json.dumps({"results": rows, "cpu": torch.backends.cpu.get_cpu_capability(),
                                         "provenance": provenance(seeds={"steps": a.steps, "rounds": a.rounds}, data=[a.data])},
                                        indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
