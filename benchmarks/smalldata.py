"""Small data and fine-tuning: what minutes of one core give from 1, 5, 50 files, a style, a new rig.

The sets: the 1, 5 and 50 longest training files of one style of the shared data, all of that
style's training files, and one generated take on a rig unlike the shipped one.

Every set of the shared data is a subset of the prepared shared dataset (so every run shares the
shipped model's feature spec, as `dcmm prepare --spec-from` gives), split as the whole dataset is:
the held-out files of the chosen style are the test windows of every such row, and none of them was
seen by the shipped model either. Each run trains for a wall-clock budget on one thread, from
scratch or from the shipped model (`--init-from`: G and EMA, fresh D, lr 5e-5), and is scored by
``dcmm.evaluate.quality_report`` (FD with the shipped motion encoder, coverage, nearest training
window, diversity) against that style's held-out windows.

The ``rig`` set is one generated take (``tests.synthetic``: 23 joints, XYZ channel order, 120 fps)
written as BVH and prepared as a user's own take is (`dcmm prepare`: a time split inside the one
file, dense windows); it trains from scratch only (the shipped model is for the shipped skeleton)
and is scored against its own windows (its training part and its held-out last 10 %), without FD:
the shipped motion encoder reads only the shipped skeleton.

Prints a table and writes JSON; rows already in ``--out`` that this run does not redo are kept, and
each row records its budget and the command that measured it.

    python benchmarks/smalldata.py --data data/bandai.safetensors --minutes 4 --out out/smalldata.json
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's dcmm, and tests.synthetic for the generated rig

from dcmm.data import MotionDataset, PrepareConfig, parse_name, prepare  # noqa: E402
from dcmm.evaluate import quality_report  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.modelfile import DEFAULT_ENCODER, DEFAULT_MODEL, load_model  # noqa: E402
from dcmm.provenance import provenance  # noqa: E402
from dcmm.train import FINETUNE_LR, TrainConfig, train  # noqa: E402
from tests.synthetic import make_bvh_text  # noqa: E402

FILE_SETS = {"1": 1, "5": 5, "50": 50}  # the N longest training files of the style: most windows first
SMALL_SETS = ("1", "5")  # trained for --small-minutes; every other set for --minutes
RUNS = ["shipped", "style-ft", "style-scratch", "1-scratch", "1-ft", "5-scratch", "50-scratch", "50-ft",
        "rig-scratch"]
RIG = {"num_joints": 23, "orders": "XYZ", "fps": 120.0, "seed": 11, "motion_seed": 4}  # as tests/test_smalldata.py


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
    """Quality of ``G``'s samples and of the real test windows (FD: None without ``encoder``)."""
    rows = {r["set"]: r for r in quality_report(G, ds, n=n, world_clips=20, encoder=encoder)}
    keys = ("fd", "coverage", "nn_train", "diversity")
    return {"generated": {k: rows["generated"].get(k) for k in keys},
            "real": {k: rows["real test windows"].get(k) for k in keys}}


def rig_take(seconds: float) -> MotionDataset:
    """One generated ``seconds`` take on the ``RIG`` skeleton, prepared as `dcmm prepare take.bvh` does."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rig_take.bvh"
        path.write_text(make_bvh_text(RIG["num_joints"], frames=round(seconds * RIG["fps"]), frame_time=1 / RIG["fps"],
                                      orders=RIG["orders"], seed=RIG["seed"], motion_seed=RIG["motion_seed"]))
        return prepare([path], PrepareConfig(), progress=False, workers=1)  # auto: time split, dense windows


def style_sets(data: str, style: str) -> tuple[MotionDataset, dict[str, list[int]], list[int], dict[int, int]]:
    """The shared dataset, the training files of each set of ``style``, the style's held-out files and
    each file's length in frames."""
    full = MotionDataset.load(data)
    files = [i for i, f in enumerate(full.files) if parse_name(f)[1] == style]
    test = [i for i in files if full.arrays["file_test"][i]]
    train_files = [i for i in files if not full.arrays["file_test"][i]]
    seq0 = full.arrays["seq_phase"] == 0
    length = {int(f): int(n) for f, n in zip(full.arrays["seq_file"][seq0], full.arrays["seq_len"][seq0])}
    longest = sorted(train_files, key=lambda i: -length[i])  # the longest takes first: most windows
    chosen = {"style": train_files} | {k: longest[:n] for k, n in FILE_SETS.items()}
    return full, chosen, test, length


def parse_runs(text: str) -> list[str]:
    runs = [r.strip() for r in text.split(",") if r.strip()]
    bad = [r for r in runs if r not in RUNS]
    if bad:
        raise SystemExit(f"--runs: unknown row(s) {', '.join(bad)}; choose from {', '.join(RUNS)}")
    return runs


def previous_rows(out: Path, style: str) -> dict:
    """The JSON already at ``out`` (its rows are kept unless rerun), or an empty one."""
    if not out.exists():
        return {"style": style, "threads": 1, "results": {}, "provenance": {}}
    old = json.loads(out.read_text())
    if old.get("style") != style:
        raise SystemExit(f"{out} holds rows of style {old.get('style')!r}, not {style!r}: give another --out")
    return old | {"provenance": old.get("provenance") or {}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="data/bandai.safetensors", help="the prepared shared dataset")
    p.add_argument("--style", default="elderly", help="the style whose files train and whose held-out files test")
    p.add_argument("--minutes", type=float, default=4.0,
                   help="training budget of the one-style, 50-file and generated-rig runs")
    p.add_argument("--small-minutes", type=float, default=2.5, help="training budget of the 1- and 5-file runs")
    p.add_argument("--rig-seconds", type=float, default=60.0, help="length of the generated take (120 fps)")
    p.add_argument("--n", type=int, default=300, help="generated clips per score")
    p.add_argument("--runs", default=",".join(RUNS), help=f"comma-separated rows to run, of {', '.join(RUNS)}")
    p.add_argument("--work", default="out/smalldata", help="folder for the runs")
    p.add_argument("--out", default="out/smalldata.json",
                   help="JSON to write; rows already in it that this run does not redo are kept")
    a = p.parse_args()
    runs = parse_runs(a.runs)
    torch.set_num_threads(1)
    out = Path(a.out)
    record = previous_rows(out, a.style)
    prov = provenance(data=[a.data] if any(r != "rig-scratch" for r in runs) else [],
                      seeds={"train": 0, "score": 0}, rig=RIG | {"seconds": a.rig_seconds})
    record["provenance"][prov["command"]] = prov
    encoder = load_model(DEFAULT_ENCODER)
    full = chosen = test = length = None
    sets: dict[str, MotionDataset] = {}
    for run in runs:
        what, _, how = run.partition("-")
        key = "style" if what == "shipped" else what
        if key == "rig":
            if key not in sets:
                sets[key] = rig_take(a.rig_seconds)
            ds = sets[key]
            row = {"files_train": 1, "minutes_of_motion": round(a.rig_seconds / 60, 2),
                   "rig": f"generated, {RIG['num_joints']} joints, {RIG['orders']} channel order, {RIG['fps']:g} fps; "
                          "the last 10 % of the take is its test split; no FD (the shipped motion encoder reads "
                          "only the shipped skeleton)"}
        else:
            if full is None:
                full, chosen, test, length = style_sets(a.data, a.style)
            if key not in sets:
                sets[key] = subset(full, chosen[key] + test)
            ds = sets[key]
            row = {"files_train": len(chosen[key]),
                   "minutes_of_motion": round(sum(length[i] for i in chosen[key]) / full.config.fps / 60, 2)}
        row |= {"windows_train": ds.summary["windows_train"], "windows_test": ds.summary["windows_test"]}
        if what == "shipped":
            G = load_model(DEFAULT_MODEL).net
            row |= {"budget_minutes": 0, "steps": 0, "seconds": 0}
        else:
            minutes = a.small_minutes if what in SMALL_SETS else a.minutes
            row |= {"budget_minutes": minutes} | train_for(ds, Path(a.work) / run, 60 * minutes, init=how == "ft", seed=0)
            G = load_model(Path(a.work) / run / "model.safetensors").net
        row |= {"n": a.n, "command": prov["command"]} | score(G, ds, None if key == "rig" else encoder, a.n)
        record["results"][run] = row
        print(format_row(run, row), flush=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out, json.dumps(record, indent=1))


def format_row(run: str, row: dict) -> str:
    g, r = row["generated"], row["real"]
    fd = lambda v: "    n/a" if v is None else f"{v:7.2f}"  # noqa: E731  (no FD on another rig)
    return (f"{run:14s} files {row['files_train']:4d} ({row['minutes_of_motion']:5.2f} min) windows "
            f"{row['windows_train']:6d} steps {row['steps']:6d}  FD {fd(g['fd'])} cov {g['coverage']:.3f} "
            f"nn {g['nn_train']:.3f} div {g['diversity']:.3f} | real: FD {fd(r['fd'])} cov {r['coverage']:.3f} "
            f"nn {r['nn_train']:.3f} div {r['diversity']:.3f}")


if __name__ == "__main__":
    main()
