"""Quality over training steps: FD, coverage, jerk and foot sliding of saved generator snapshots,
each over several evaluation seeds, next to real test windows (the reference's own takes: the floor) and
real training windows (other takes: what a generator that reproduced its training data would score, the
ceiling); a plot of FD and coverage over steps.

    python benchmarks/fd_curve.py --data data/bandai.safetensors \
        --models runs/wide-snapshots/*.safetensors dcmm/pretrained/dcmm-bandai-10fps.safetensors

Each model is one row per seed (``dcmm.evaluate.quality_report``, the figures of `dcmm evaluate`);
the table gives mean and spread (max - min) over the seeds, so a difference between two models
counts only where it is larger than both spreads.
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from dcmm import metrics  # noqa: E402
from dcmm.data import MotionDataset  # noqa: E402
from dcmm.encoder import embed  # noqa: E402
from dcmm.evaluate import quality_rows, real_sets, training_sample  # noqa: E402
from dcmm.evaluate.quality import coverage, nearest_distances  # noqa: E402
from dcmm.evaluate.support import shift_threshold  # noqa: E402
from dcmm.generate import generate, sample_latents  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.modelfile import DEFAULT_ENCODER, DEFAULT_MODEL, load_model, read_metadata  # noqa: E402
from dcmm.models import DiscriminatorConfig  # noqa: E402
from dcmm.provenance import provenance  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ("fd", "coverage", "joint_jerk", "foot_sliding", "nn_train", "std_ratio", "near_duplicates")


def summarise(rows: list[dict]) -> dict:
    """Mean and spread (max - min) over seeds of each figure."""
    out = {}
    for f in FIGURES:
        v = np.array([r[f] for r in rows], dtype=float)
        out[f] = {"mean": float(v.mean()), "spread": float(v.max() - v.min())}
    return out


def run_position(m) -> tuple[int, str]:
    """(generator steps, architecture label) of a model file: a run started ``--init-from`` another
    model counts that model's steps too (when its file is still there), and the label names the
    discriminator's widths (and the foot-skating weight, minibatch-std groups, the IMLE pull and its
    kept pool, D's own rate and output smoothing where set), so that one plot line is one training run."""
    cfg = m.info.get("train_config") or {}
    steps = int(m.info.get("steps") or 0)
    start = cfg.get("init_from")
    if start and Path(start).is_file():
        steps += int(read_metadata(start)["info"].get("steps") or 0)  # the header only, not the weights
    d = cfg.get("d_widths") or DiscriminatorConfig.widths
    label = f"G {'/'.join(map(str, m.net.cfg.widths))}, D {'/'.join(map(str, d))}"
    if cfg.get("foot_weight"):
        label += f", foot {cfg['foot_weight']:g}"
    if cfg.get("diversity_weight"):
        label += f", mode-seeking {cfg['diversity_weight']:g}"
    if cfg.get("mbstd_group"):
        label += f", minibatch-std groups of {cfg['mbstd_group']}"
    if cfg.get("imle_weight"):
        label += f", IMLE {cfg['imle_weight']:g}"
        if cfg.get("imle_refresh"):  # a kept pool (dcmm.losses.LatentPool): a run of its own
            label += f" (pool {cfg.get('imle_pool', 256)} kept, {cfg['imle_refresh']} redrawn)"
    if cfg.get("lr_d"):
        label += f", D lr {cfg['lr_d']:g} (G {cfg['lr']:g})"
    if getattr(m.net.cfg, "smooth", 0):
        label += f", sigma {m.net.cfg.smooth:g}"
    return steps, label


def training_coverage(ds: MotionDataset, n: int, seed: int) -> float:
    """Coverage that ``n`` random real training windows reach of the seed's reference windows: other
    takes than the reference's (the split is by file), what a generator that reproduced its training
    data exactly would score; the real test windows' figure shares the reference's takes."""
    ref = real_sets(ds, n, seed, train_subsample=len(ds.window_indices("train"))).ref
    return coverage(training_sample(ds, n, seed), ref)


def training_fd(ds: MotionDataset, n: int, seed: int, features) -> float:
    """FD of the same ``n`` training windows (:func:`training_coverage`'s) to the seed's reference, in
    the encoder's ``features``: the FD a generator that reproduced its training data exactly would score."""
    ref = real_sets(ds, n, seed, train_subsample=len(ds.window_indices("train"))).ref
    return metrics.frechet_distance(features(training_sample(ds, n, seed)), features(ref))


def near_duplicate_share(clips: np.ndarray, threshold: float) -> float:
    """Share of ``clips`` with another one nearer than ``threshold`` (the birthday test's near-duplicate:
    the median distance of a real window to the same motion one source frame later)."""
    return float((nearest_distances(clips, clips, exclude_self=True) < threshold).mean())


def plot(results: list[dict], real: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(14, 5.2))  # wide enough for two columns of long run labels
    for ax, f, label in ((axes[0], "fd", "Frechet distance (lower is better)"),
                         (axes[1], "coverage", "coverage of real test windows")):
        colours = plt.get_cmap("tab20").colors  # more runs than the default cycle's 10 colours
        for i, arch in enumerate(sorted({r["arch"] for r in results})):
            pts = sorted((r["steps"], r["summary"][f]["mean"], r["summary"][f]["spread"])
                         for r in results if r["arch"] == arch)
            s, m, e = (np.array(c) for c in zip(*pts))
            ax.errorbar(s / 1000, m, yerr=e / 2, marker="os^D"[i % 4], capsize=3, label=arch,
                        color=colours[i % len(colours)])
        ax.axhline(real[f]["mean"], color="gray", ls="--", label="real test windows")
        if f"train_{f}" in real:
            ax.axhline(real[f"train_{f}"]["mean"], color="gray", ls=":",
                       label="real training windows (other takes: the ceiling)")
        if f == "fd":
            ax.set_yscale("log")
        ax.set_xlabel("generator steps (thousands)")
        ax.set_title(label, fontsize=9)
    legend = {}  # one legend under both plots (many runs fit), with the coverage plot's own lines
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(lab, h)
    handles, labels = list(legend.values()), list(legend)
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.08 + 0.035 * ((len(labels) + 1) // 2), 1, 1))
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)


def merged_results(files: list[str], seeds: list[int], n: int, skip: set[str]) -> list[dict]:
    """The model rows of earlier results files, later files winning for a model measured twice and
    models in ``skip`` (measured again now) left out. SystemExit when a file used other seeds or n:
    FD is deterministic per model only for the same evaluation seeds and sample count."""
    rows: dict[str, dict] = {}
    for f in files:
        d = json.loads(Path(f).read_text())
        used = d.get("provenance", {}).get("seeds", {})
        if used and (used.get("seeds") != list(seeds) or used.get("n") != n):
            raise SystemExit(f"{f}: measured with seeds {used.get('seeds')} and n {used.get('n')}, not {list(seeds)} "
                             f"and {n}: its figures do not compare with this run's")
        rows |= {r["model"]: r for r in d["results"] if r["model"] not in skip}
    return list(rows.values())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--models", nargs="+", default=[str(DEFAULT_MODEL)])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="evaluation seeds")
    p.add_argument("--n", type=int, default=1000, help="clips per set")
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/fd_curve.json"))
    p.add_argument("--plot", default=str(ROOT / "docs/fd_curve.png"))
    p.add_argument("--merge", nargs="+", default=[], metavar="JSON",
                   help="results files of earlier runs of this script (same seeds and n) to table and plot with "
                        "these models: one curve over several sessions; a model measured again here replaces its row")
    a = p.parse_args(argv)
    earlier = merged_results(a.merge, a.seeds, a.n, skip={str(m) for m in a.models})
    ds = MotionDataset.load(a.data)
    enc = load_model(DEFAULT_ENCODER)
    results, real_rows = [], []
    threshold = shift_threshold(ds)
    for path in a.models:
        m = load_model(path)
        rows = []
        for seed in a.seeds:
            # quality_report's steps, kept apart so that the near-duplicate share uses the same clips and sets
            real = real_sets(ds, a.n, seed, train_subsample=10)._replace(ceiling=None)  # the ceiling: once, below
            clips = generate(m.net, sample_latents(a.n, m.latent_dim, seed))
            report = quality_rows(clips, real, ds.spec, encoder=enc)
            rows.append(next(r for r in report if r["set"] == "generated")
                        | {"near_duplicates": near_duplicate_share(clips, threshold)})
            if len(real_rows) < len(a.seeds):
                real_rows.append(next(r for r in report if r["set"] == "real test windows")
                                 | {"near_duplicates": near_duplicate_share(real.test, threshold)})
        steps, arch = run_position(m)
        res = {"model": str(path), "steps": steps, "arch": arch, "rows": rows, "summary": summarise(rows)}
        results.append(res)
        s = res["summary"]
        print(f"{Path(path).name} ({res['steps']} steps): FD {s['fd']['mean']:.1f} +/- {s['fd']['spread'] / 2:.1f}, "
              f"coverage {s['coverage']['mean']:.3f}, near-duplicates {s['near_duplicates']['mean']:.3f}", flush=True)
    real = summarise(real_rows)
    ceiling = [training_coverage(ds, a.n, seed) for seed in a.seeds]
    real["train_coverage"] = {"mean": float(np.mean(ceiling)), "spread": float(np.ptp(ceiling))}
    feats = lambda x: embed(enc.net, x)  # noqa: E731
    fds = [training_fd(ds, a.n, seed, feats) for seed in a.seeds]
    real["train_fd"] = {"mean": float(np.mean(fds)), "spread": float(np.ptp(fds)), "seeds": fds}
    real["train_coverage"]["seeds"] = ceiling
    print(f"real training windows (other takes), the ceiling: coverage {real['train_coverage']['mean']:.3f}, "
          f"FD {real['train_fd']['mean']:.1f} ({' / '.join(f'{v:.1f}' for v in fds)})", flush=True)
    results = earlier + results
    print("\n| model | steps | " + " | ".join(FIGURES) + " |\n|" + "---|" * (len(FIGURES) + 2))
    ceiling_row = {"model": "real training windows (other takes)", "steps": "-",
                   "summary": {"fd": real["train_fd"], "coverage": real["train_coverage"]}}
    for r in sorted(results, key=lambda r: (r["arch"], r["steps"])) + [{"model": "real test windows", "steps": "-",
                                                                       "summary": real}, ceiling_row]:
        cells = [f"{r['summary'][f]['mean']:.4g} (+/-{r['summary'][f]['spread'] / 2:.2g})" if f in r["summary"] else "-"
                 for f in FIGURES]
        print(f"| {Path(r['model']).name} | {r['steps']} | " + " | ".join(cells) + " |")
    if a.plot:
        plot(results, real, Path(a.plot))
    atomic_write_text(a.out, json.dumps({"results": results, "real": {"rows": real_rows, "summary": real},
                                         "merged": a.merge,
                                         "provenance": provenance(seeds={"seeds": a.seeds, "n": a.n},
                                                                  data=[a.data, *a.models])}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
