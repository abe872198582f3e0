"""What a training run shows of itself: previews while it trains, and the end-of-training summary.

Every ``preview_every`` steps, ``OUT/losses.png`` and fixed-seed samples of the EMA generator
(``OUT/preview/stepNNNNNNN``: BVH and a viewer page).

Written after ``dcmm train``: the steps and time, a page of samples (``OUT/samples/index.html``),
and quick quality figures of the run's model file (``dcmm.evaluate.quality_report``: nearest
training window, diversity, coverage, and the Frechet distance where the shipped motion encoder
fits the data's layout) next to the real test windows, the floor the model is measured against.
The figures also go to ``OUT/summary.json``.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from dcmm.data import MotionDataset
from dcmm.io.files import atomic_path, atomic_write_text, json_safe

QUICK_CLIPS = 200  # clips per set: seconds on one core; the full `dcmm evaluate` uses 1000
SAMPLES = 8  # clips on the samples page
FIGURES = ("nn_train", "diversity", "coverage", "fd")


def _quality(model, ds: MotionDataset, n: int) -> list[dict] | None:
    """Quality rows of the model against the data's own test split; None when it has too few windows."""
    from dcmm.evaluate import quality_report
    from dcmm.modelfile import load_companion

    if len(ds.window_indices("test")) < 4:
        return None
    encoder = load_companion(None, "motion-encoder", ds.spec)  # the shipped encoder, if the layout is its own
    rows = quality_report(model.net, ds, n=n, world_clips=min(n, 20), encoder=encoder)
    return [{k: r[k] for k in ("set",) + FIGURES if k in r} for r in rows]


def _table(rows: list[dict]) -> list[str]:
    cols = [c for c in FIGURES if c in rows[0]]
    lines = [f"  {'set':20s}" + "".join(f"{c:>11s}" for c in cols)]
    for r in rows:
        lines.append(f"  {r['set']:20s}" + "".join(f"{r[c]:11.3f}" for c in cols))
    return lines


def run_summary(st, ds: MotionDataset, out: str | os.PathLike, seconds: float, quick: bool = False) -> str:
    """Write the samples page and summary.json of a finished run in ``out``; return the text to print.
    ``st``: the final training state; ``quick``: tiny figures (smoke tests)."""
    from dcmm.generate import generate, sample_latents, write_clips
    from dcmm.modelfile import load_model

    out = Path(out)
    model = load_model(out / "model.safetensors")
    z = sample_latents(SAMPLES, model.latent_dim, seed=0)
    write_clips(ds.spec, generate(model.net, z), out / "samples", prefix="sample", latents=z.numpy())
    rows = _quality(model, ds, 16 if quick else QUICK_CLIPS)
    facts = {"steps": st.step, "seconds": round(seconds, 1), "windows_train": ds.summary.get("windows_train"),
             "windows_test": ds.summary.get("windows_test"), "samples": str(out / "samples" / "index.html"),
             "model": str(out / "model.safetensors"), "quality": rows}
    atomic_write_text(out / "summary.json", json.dumps(json_safe(facts), indent=1, allow_nan=False))
    lines = [f"trained to step {st.step} in {seconds / 60:.1f} min on {facts['windows_train']} training windows",
             f"model: {facts['model']}", f"samples: {facts['samples']}"]
    if rows is None:
        lines.append("quality: no figures (the test split has fewer than 4 windows; prepare with --split time and "
                     "longer takes, or evaluate on another dataset of the same spec)")
        return "\n".join(lines)
    lines.append(f"quality on this data's test split ({facts['windows_test']} windows; {16 if quick else QUICK_CLIPS} "
                 "clips; lower nn_train and fd, higher diversity and coverage are better; `dcmm evaluate` for all):")
    lines += _table(rows)
    gen, real = rows[0], rows[1]
    if gen["nn_train"] < 0.5 * real["nn_train"]:
        lines.append("  the samples lie much nearer the training windows than real test windows do: the model is "
                     "replaying its data (more data, or fewer steps)")
    lines.append(f"figures also in {out / 'summary.json'}")
    return "\n".join(lines)


def data_summary(ds: MotionDataset) -> dict:
    """What a model file keeps of the data it was trained on (counts, the prepare config, the test files)."""
    s = ds.summary
    keys = ("files", "files_test", "windows", "windows_train", "windows_test", "pose_dims", "dropped_channels")
    return {k: s[k] for k in keys if k in s} | {"config": asdict(ds.config), "test_files": s.get("test_files", [])}


def write_preview(out: Path, st, ds: MotionDataset, n: int = 4) -> None:
    """Loss plot and fixed-seed samples of the EMA generator as BVH plus a viewer page."""
    from dcmm.generate import sample_latents, write_clips

    plot_losses(st.history, out / "losses.png")
    z = sample_latents(n, st.G_ema.cfg.latent_dim, seed=1234)
    with torch.no_grad():
        x = st.G_ema(z).numpy()
    write_clips(ds.spec, x, out / "preview" / f"step{st.step:07d}", prefix="sample")


def plot_losses(history: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    h = np.asarray(history)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(h[:, 0], h[:, 1], label="loss D")
    ax.plot(h[:, 0], h[:, 2], label="loss G")
    ax.set_xlabel("generator step")
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
