"""Training speed: steps/s for the paper's SN loss and WGAN-GP, fp32 and bf16 autocast, on CPU
(training has no device option yet), with the time per 1M generator steps next to the paper's GTX 1080 figures
(17 h for SN, 67 h for WGAN-GP). Uses the default network widths (TrainConfig) on random windows of
the right shape, so no dataset is needed. Prints a table and writes JSON.

    python benchmarks/train_speed.py [--steps 30] [--threads 1]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from dcmm.io.files import atomic_write_text
from dcmm.provenance import provenance
from dcmm.train import TrainConfig, build_state, train_step

ROOT = Path(__file__).resolve().parents[1]
PAPER_HOURS = {"sn": 17.0, "wgan-gp": 67.0}  # per 1M steps on a GTX 1080 (paper)


class RandomWindows:
    """Stand-in for WindowSampler: random windows (B, T, D) in [-1, 1]."""

    def __init__(self, batch: int, frames: int, dim: int, device: str):
        self.batch, self.shape, self.device = batch, (batch, frames, dim), device

    def __call__(self, gen: torch.Generator) -> torch.Tensor:
        return torch.rand(self.shape, generator=gen).mul(2).sub(1).to(self.device)


def sync(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()  # CUDA steps run asynchronously: time the work, not the launches


def measure(loss: str, bf16: bool, steps: int, device: str, dim: int = 62, frames: int = 30, **arch) -> float:
    cfg = TrainConfig(loss=loss, bf16=bf16).updated(arch).resolved()
    st = build_state(cfg, dim, frames, device=device)
    sampler = RandomWindows(cfg.batch, frames, dim, device)
    for _ in range(2):  # warm-up
        train_step(st, cfg, sampler)
    sync(device)
    t = time.perf_counter()
    for _ in range(steps):
        train_step(st, cfg, sampler)
    sync(device)
    return steps / (time.perf_counter() - t)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=30, help="timed steps per setting (bf16 on AVX2 uses a fifth)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/train_speed.json"))
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.set_flush_denormal(True)
    rows = []
    for loss in ("sn", "wgan-gp"):
        for bf16 in (False, True):
            n = max(3, a.steps // 5) if bf16 else a.steps
            rate = measure(loss, bf16, n, "cpu")
            rows.append({"device": f"cpu x{a.threads}", "loss": loss, "precision": "bf16" if bf16 else "fp32",
                         "steps_per_s": round(rate, 2), "hours_per_1M": round(1e6 / rate / 3600, 1),
                         "paper_hours_per_1M": PAPER_HOURS[loss]})
    print("| device | loss | precision | steps/s | h per 1M steps | paper (GTX 1080) |\n|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['device']} | {r['loss']} | {r['precision']} | {r['steps_per_s']} | {r['hours_per_1M']} | "
              f"{r['paper_hours_per_1M']} h |")
    fp32 = {r["loss"]: r["steps_per_s"] for r in rows if r["precision"] == "fp32"}
    bf = {r["loss"]: r["steps_per_s"] for r in rows if r["precision"] == "bf16"}
    print(f"bf16 / fp32 speed: sn {bf['sn'] / fp32['sn']:.2f}x, wgan-gp {bf['wgan-gp'] / fp32['wgan-gp']:.2f}x; "
          f"wgan-gp / sn: {fp32['wgan-gp'] / fp32['sn']:.2f}x (paper: ~0.25x)")
    atomic_write_text(a.out, json.dumps({"rows": rows, "torch": torch.__version__,
                                         "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                                         "provenance": provenance(seeds={"seed": TrainConfig().seed})}, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
