"""Small data and fine-tuning: what a few minutes of one core give from 1 file, 5 files, one style.

Every set is a subset of the prepared shared dataset (so every run shares the shipped model's
feature spec, as `dcmm prepare --spec-from` gives), split as the whole dataset is: the held-out
files of the chosen style are the test windows of every row, and none of them was seen by the
shipped model either. Each run trains for the same wall-clock budget on one thread, from scratch
or from the shipped model (`--init-from`: G and EMA, fresh D, lr 5e-5), and is scored by
``dcmm.evaluate.quality_report`` (FD with the shipped motion encoder, coverage, nearest training
window, diversity) against that style's held-out windows. Prints a table, writes JSON.

    python benchmarks/smalldata.py --data data/bandai.safetensors --minutes 4 --out out/smalldata.json
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from dcmm.data import MotionDataset, parse_name
from dcmm.io.files import atomic_write_text
from dcmm.provenance import provenance
from dcmm.evaluate import quality_report
from dcmm.modelfile import DEFAULT_ENCODER, DEFAULT_MODEL, load_model
from dcmm.train import FINETUNE_LR, TrainConfig, train


def subset(ds: MotionDataset, keep: list[int]) -> MotionDataset:
    """The dataset restricted to files ``keep`` (their sequences and windows, split unchanged)."""
    a = ds.arrays
    keep = sorted(keep)
    new_file = {f: i for i, f in enumerate(keep)}
    seqs = np.flatnonzero(np.isin(a["seq_file"], keep))
    new_seq = {int(s): i for i, s in enumerate(seqs)}
    frames = [a["frames"][a["seq_start"][s]:a["seq_start"][s] + a["seq_len"][s]] for s in seqs]
    lens = a["seq_len"][seqs]
    wins = np.flatnonzero(np.isin(a["win_seq"], seqs))
    file_test = a["file_test"][keep]
    arrays = {"frames": np.concatenate(frames), "seq_start": np.concatenate([[0], np.cumsum(lens)[:-1]]),
              "seq_len": lens, "seq_file": np.array([new_file[int(f)] for f in a["seq_file"][seqs]]),
              "seq_phase": a["seq_phase"][seqs], "win_seq": np.array([new_seq[int(s)] for s in a["win_seq"][wins]]),
              "win_offset": a["win_offset"][wins], "win_source_frame": a["win_source_frame"][wins],
              "file_test": file_test}
    arrays["win_test"] = file_test[arrays["seq_file"][arrays["win_seq"]]]
    out = MotionDataset(spec=ds.spec, config=ds.config, files=[ds.files[i] for i in keep], arrays=arrays)
    out.summary = {"files": len(keep), "files_test": int(file_test.sum()),
                   "windows_train": int((~arrays["win_test"]).sum()), "windows_test": int(arrays["win_test"].sum())}
    out.summary["windows"] = out.summary["windows_train"] + out.summary["windows_test"]
    return out


def train_for(ds: MotionDataset, out: Path, seconds: float, init: bool, seed: int) -> dict:
    """Train until ``seconds`` have passed (an interrupt saves the model); returns steps and time."""
    deadline = time.time() + seconds

    def stop(st):
        if time.time() > deadline:
            raise KeyboardInterrupt  # train() saves checkpoint and model on an interrupt

    cfg = TrainConfig(steps=10**9, seed=seed, ckpt_every=10**9, preview_every=0,
                      lr=FINETUNE_LR if init else TrainConfig.lr, init_from=str(DEFAULT_MODEL) if init else None)
    t0 = time.time()
    st = train(ds, out, cfg, progress=False, on_step=stop)
    return {"steps": st.step, "seconds": round(time.time() - t0, 1)}


def score(G, ds: MotionDataset, encoder, n: int) -> dict:
    rows = {r["set"]: r for r in quality_report(G, ds, n=n, world_clips=20, encoder=encoder)}
    keys = ("fd", "coverage", "nn_train", "diversity")
    return {"generated": {k: rows["generated"][k] for k in keys},
            "real": {k: rows["real test windows"][k] for k in keys}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="data/bandai.safetensors", help="the prepared shared dataset")
    p.add_argument("--style", default="elderly", help="the style whose files train and whose held-out files test")
    p.add_argument("--minutes", type=float, default=4.0, help="training budget of the one-style runs")
    p.add_argument("--small-minutes", type=float, default=2.5, help="training budget of the 1- and 5-file runs")
    p.add_argument("--n", type=int, default=300, help="generated clips per score")
    p.add_argument("--runs", default="shipped,style-ft,style-scratch,1-scratch,1-ft,5-scratch",
                   help="comma-separated rows to run")
    p.add_argument("--work", default="out/smalldata", help="folder for the runs")
    p.add_argument("--out", default="out/smalldata.json", help="JSON to write")
    a = p.parse_args()
    torch.set_num_threads(1)
    full = MotionDataset.load(a.data)
    style = [i for i, f in enumerate(full.files) if parse_name(f)[1] == a.style]
    test = [i for i in style if full.arrays["file_test"][i]]
    train_files = [i for i in style if not full.arrays["file_test"][i]]
    seq0 = full.arrays["seq_phase"] == 0
    length = {int(f): int(n) for f, n in zip(full.arrays["seq_file"][seq0], full.arrays["seq_len"][seq0])}
    longest = sorted(train_files, key=lambda i: -length[i])  # the longest takes first: most windows
    chosen = {"style": train_files, "1": longest[:1], "5": longest[:5]}  # training files of each set
    sets = {k: subset(full, v + test) for k, v in chosen.items()}
    encoder = load_model(DEFAULT_ENCODER)
    results = {}
    for run in a.runs.split(","):
        what, _, how = run.partition("-")
        key = "style" if what == "shipped" else what
        ds = sets[key]
        row = {"files_train": len(chosen[key]),
               "minutes_of_motion": round(sum(length[i] for i in chosen[key]) / full.config.fps / 60, 2),
               "windows_train": ds.summary["windows_train"], "windows_test": ds.summary["windows_test"]}
        if what == "shipped":
            G = load_model(DEFAULT_MODEL).net
            row |= {"steps": 0, "seconds": 0}
        else:
            budget = 60 * (a.minutes if what == "style" else a.small_minutes)
            row |= train_for(ds, Path(a.work) / run, budget, init=how == "ft", seed=0)
            G = load_model(Path(a.work) / run / "model.safetensors").net
        row |= score(G, ds, encoder, a.n)
        results[run] = row
        g, r = row["generated"], row["real"]
        print(f"{run:14s} files {row['files_train']:4d} ({row['minutes_of_motion']:5.2f} min) windows "
              f"{row['windows_train']:6d} steps {row['steps']:6d}  FD {g['fd']:7.2f} cov {g['coverage']:.3f} "
              f"nn {g['nn_train']:.3f} div {g['diversity']:.3f} | real: FD {r['fd']:.2f} cov {r['coverage']:.3f} "
              f"nn {r['nn_train']:.3f} div {r['diversity']:.3f}", flush=True)
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(a.out, json.dumps({"style": a.style, "minutes": a.minutes, "small_minutes": a.small_minutes,
                                             "threads": 1, "results": results,
                                             "provenance": provenance(data=[a.data])}, indent=1))


if __name__ == "__main__":
    main()
