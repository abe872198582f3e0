"""Why a generator's coverage is low: too few samples, or samples that no real window is near?
Coverage with more samples than the evaluation's, and where the distance from each real reference
window to its nearest sample sits (per body part, per-clip static offset, high frequencies, the
channels that carry the static offset), next to real test windows measured the same way, and to
real training windows: other takes than the reference's, what a generator that reproduced its
training data exactly would score. Then the same coverage per content label and per style label of
the reference windows (which motions the generator misses), with each label's share of the training
windows, and whether the sets turn and run as often as the reference does.

    python benchmarks/coverage_diagnosis.py --data data/bandai.safetensors --models A.safetensors B.safetensors
    python benchmarks/coverage_diagnosis.py --data data/bandai.safetensors --mirrored-data data/bandai-mirror.safetensors

Coverage (``dcmm.evaluate.coverage``): the fraction of real reference windows with a sample nearer
than real windows' own median nearest-neighbour distance, Euclidean over whole normalised windows.
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy.ndimage import gaussian_filter1d  # noqa: E402

torch.set_num_threads(1)

from dcmm.data import MotionDataset, parse_name  # noqa: E402
from dcmm.evaluate import real_sets  # noqa: E402
from dcmm.evaluate.quality import coverage, covered, nearest_distances  # noqa: E402
from dcmm.generate import generate, sample_latents  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.mirror import MIRRORED  # noqa: E402
from dcmm.modelfile import load_model  # noqa: E402
from dcmm.provenance import provenance  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def body_part(name: str) -> str:
    """Channel name -> root / legs / arms / spine and head (by the joint's name)."""
    if name.startswith("root."):
        return "root"
    joint = name.split(".")[0].lower()
    if any(k in joint for k in ("leg", "foot", "toe")):
        return "legs"
    if any(k in joint for k in ("arm", "hand", "shoulder")):
        return "arms"
    return "spine and head"


def nearest_residuals(ref: np.ndarray, clips: np.ndarray) -> np.ndarray:
    """(N, T, D): each reference window minus its nearest clip."""
    d = torch.cdist(torch.as_tensor(ref.reshape(len(ref), -1)), torch.as_tensor(clips.reshape(len(clips), -1)))
    return ref - clips[d.argmin(1).numpy()]


def decompose(ref: np.ndarray, clips: np.ndarray, names: list[str]) -> dict:
    """Where the squared distance from each reference window to its nearest clip sits (shares of it,
    averaged over reference windows), and the channels with the largest static-offset energy."""
    diff = nearest_residuals(ref, clips)
    total = (diff ** 2).sum((1, 2))  # (N,)
    static = diff.mean(1, keepdims=True)  # per-clip constant offset of each channel
    high = diff - gaussian_filter1d(diff, 1.0, axis=1, mode="nearest")  # above a 1-frame low-pass
    parts = {}
    for k, name in enumerate(names):
        parts.setdefault(body_part(name), []).append(k)
    per_channel = (static[:, 0] ** 2).mean(0) * diff.shape[1]  # (D,) static energy per channel
    worst = np.argsort(-per_channel)[:6]
    return {"mean_sq_distance": float(total.mean()),
            "static_offset_sq": float((static[:, 0] ** 2).sum(1).mean() * diff.shape[1]),
            "share_static_offset": float(((static[:, 0] ** 2).sum(1) * diff.shape[1] / total).mean()),
            "share_above_1_frame_lowpass": float(((high ** 2).sum((1, 2)) / total).mean()),
            "share_by_part": {p: float(((diff[..., idx] ** 2).sum((1, 2)) / total).mean()) for p, idx in parts.items()},
            "static_offset_channels": {names[k]: float(per_channel[k]) for k in worst}}


LABELS = {"content": 0, "style": 1}  # which half of ``dcmm.data.parse_name``'s (content, style)


def labels_of(ds: MotionDataset, ids: np.ndarray, part: str = "content") -> np.ndarray:
    """(len(ids),) the content ("walk", "wave-left-hand", ...) or style ("elderly", "active", ...) label
    (``dcmm.data.parse_name``) of each window's take."""
    return np.array([parse_name(ds.window_source(int(w))[0])[LABELS[part]] for w in ids])


def by_label(ds: MotionDataset, real, ref_labels: np.ndarray, sets: dict[str, np.ndarray],
             part: str = "content", hit: dict[str, np.ndarray] | None = None) -> list[dict]:
    """Per label (``part``: content or style) of the reference windows (``ref_labels``): its share of them
    and of the training windows (what the generator is trained on), and the coverage of each set restricted
    to that label's references (``hit``: each set's :func:`covered`, when the caller has it already)."""
    hit = hit or {name: covered(clips, real.ref) for name, clips in sets.items()}
    train_ids = ds.window_indices("train")
    train_labels = labels_of(ds, train_ids[::max(1, len(train_ids) // 20000)], part)  # a share needs no more
    rows = []
    for c in sorted(set(ref_labels), key=lambda c: -(ref_labels == c).sum()):
        m = ref_labels == c
        rows.append({part: c, "ref_share": float(m.mean()), "train_share": float((train_labels == c).mean()),
                     "coverage": {name: float(h[m].mean()) for name, h in hit.items()}})
    return rows


def root_modes(ds: MotionDataset, real, content: np.ndarray, sets: dict[str, np.ndarray]) -> list[dict]:
    """Whether each set has the root motions whose references go uncovered: the share of clips that turn
    more than the lower quartile of the reference's turning takes ("walk-turn-*": total yaw over the clip)
    or move faster than the lower quartile of its running takes, and the turning's median and 90th centile
    (``content``: the reference windows' labels)."""
    names, lo, hi = ds.spec.names, np.asarray(ds.spec.lo), np.asarray(ds.spec.hi)
    iy, ix, iz = (names.index(f"root.{c}") for c in ("yaw_rate", "vel_x", "vel_z"))

    def turn_speed(x):
        x = (x + 1) / 2 * (hi - lo) + lo  # the features' [-1, 1] scaling undone
        return np.degrees(np.abs(x[:, :, iy].sum(1))), np.hypot(x[:, :, ix], x[:, :, iz]).mean(1)

    turn, speed = turn_speed(real.ref)
    turning, running = np.char.startswith(content, "walk-turn"), content == "run"
    if not turning.any() or not running.any():
        return []
    turn_at, speed_at = np.percentile(turn[turning], 25), np.percentile(speed[running], 25)
    rows = []
    for name, clips in {"reference (real test windows)": real.ref, **sets}.items():
        t, v = turn_speed(clips)
        rows.append({"set": name, "turn_threshold_deg": float(turn_at), "speed_threshold": float(speed_at),
                     "share_turning": float((t > turn_at).mean()), "share_fast": float((v > speed_at).mean()),
                     "turn_median_deg": float(np.median(t)), "turn_p90_deg": float(np.percentile(t, 90))})
    return rows


def mirror_images(mirrored: MotionDataset, ds: MotionDataset, n: int, seed: int) -> np.ndarray:
    """Up to ``n`` random training windows of ``mirrored``'s mirror-image takes; refused unless its test
    split is ``ds``'s (the same takes and feature spec, so the reference windows are the same)."""
    a, b = ds.window_indices("test"), mirrored.window_indices("test")
    same = mirrored.spec.names == ds.spec.names and len(a) == len(b)
    if not same or not np.array_equal(ds.windows(a), mirrored.windows(b)):
        raise SystemExit(f"--mirrored-data: its test windows are not those of --data; prepare the same takes with "
                         "`dcmm prepare --mirror --spec-from` the model")
    ids = mirrored.window_indices("train")
    image = np.char.endswith(np.array(mirrored.files), MIRRORED)  # (F,) the files that are mirror images
    ids = ids[image[mirrored.arrays["seq_file"][mirrored.arrays["win_seq"][ids]]]]
    rng = np.random.default_rng(seed)
    w = mirrored.windows(np.sort(rng.permutation(ids)[:n]))
    return w[rng.permutation(len(w))]  # [:k] a random subset, as the training windows' set


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--models", nargs="+", default=[None], help="model files (default: the shipped model)")
    p.add_argument("--n", type=int, default=1000, help="reference windows, and samples for the evaluation's coverage")
    p.add_argument("--more", type=int, default=5000, help="samples for the coverage with more samples")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mirrored-data", default=None,
                   help="the same takes prepared with `dcmm prepare --mirror` (and --spec-from the model): adds "
                        "the mirror images of the training takes as a set, what mirrored training data offers")
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/coverage_diagnosis.json"))
    a = p.parse_args(argv)
    ds = MotionDataset.load(a.data)
    real = real_sets(ds, a.n, a.seed, 10)
    rows = [{"set": "real test windows", "coverage": coverage(real.test, real.ref),
             "nn_train": float(nearest_distances(real.test, real.train).mean()),
             **decompose(real.ref, real.test, ds.spec.names)}]
    # what a generator that reproduced its training data exactly would score: training windows are
    # real motion of other takes than the reference's (the split is by file)
    ids = np.random.default_rng(a.seed + 1).permutation(ds.window_indices("train"))[:a.more]
    more = ds.windows(np.sort(ids))[np.random.default_rng(a.seed + 2).permutation(len(ids))]  # [:n] a random subset
    rows.append({"set": "real training windows (other takes)", "coverage": coverage(more[:a.n], real.ref),
                 f"coverage_{a.more}": coverage(more, real.ref),
                 "nn_train": None, **decompose(real.ref, more[:a.n], ds.spec.names)})
    sets = {"real training windows": more[:a.n]}
    if a.mirrored_data:
        mirrored = mirror_images(MotionDataset.load(a.mirrored_data), ds, a.more, a.seed + 3)
        sets["mirror images of training takes"] = mirrored[:a.n]
        rows.append({"set": "mirror images of training takes", "coverage": coverage(mirrored[:a.n], real.ref),
                     f"coverage_{a.more}": coverage(mirrored, real.ref), "nn_train": None,
                     **decompose(real.ref, mirrored[:a.n], ds.spec.names)})
    for path in a.models:
        m = load_model(path)
        more = generate(m.net, sample_latents(a.more, m.latent_dim, a.seed))
        clips = more[:a.n]
        sets[Path(path).name if path else "shipped"] = clips
        rows.append({"set": f"{Path(path).name if path else 'shipped'} ({m.info.get('steps')} steps)",
                     "coverage": coverage(clips, real.ref), f"coverage_{a.more}": coverage(more, real.ref),
                     "nn_train": float(nearest_distances(clips, real.train).mean()),
                     **decompose(real.ref, clips, ds.spec.names)})
    print(f"| set | coverage | coverage, {a.more} samples | nearest training window | mean squared distance to "
          "nearest | of it: static offset | above 1-frame low-pass | legs | arms | spine and head | root |")
    print("|" + "---|" * 11)
    for r in rows:
        sh = r["share_by_part"]
        more = r.get(f"coverage_{a.more}")
        nn = "-" if r["nn_train"] is None else f"{r['nn_train']:.2f}"
        print(f"| {r['set']} | {r['coverage']:.3f} | {'-' if more is None else f'{more:.3f}'} | {nn} | "
              f"{r['mean_sq_distance']:.2f} | {r['share_static_offset']:.2f} | {r['share_above_1_frame_lowpass']:.2f} | "
              + " | ".join(f"{sh.get(k, 0):.2f}" for k in ("legs", "arms", "spine and head", "root")) + " |")
    for r in rows:
        print(f"{r['set']}: largest static offsets (energy per channel) "
              + ", ".join(f"{k} {v:.2f}" for k, v in r["static_offset_channels"].items()))
    labels = {part: labels_of(ds, real.ref_ids, part) for part in LABELS}
    hit = {name: covered(clips, real.ref) for name, clips in sets.items()}  # once for both tables
    tables = {part: by_label(ds, real, labels[part], sets, part, hit) for part in LABELS}
    for part, rows_ in tables.items():
        print(f"\nCoverage by the reference window's {part} (the take's label), with its share of the reference "
              "and of the training windows:\n")
        print(f"| {part} | share of reference | share of training windows | " + " | ".join(sets) + " |")
        print("|" + "---|" * (3 + len(sets)))
        for r in rows_:
            print(f"| {r[part]} | {r['ref_share']:.3f} | {r['train_share']:.3f} | "
                  + " | ".join(f"{v:.3f}" for v in r["coverage"].values()) + " |")
    modes = root_modes(ds, real, labels["content"], sets)
    if modes:
        print(f"\nRoot motion: clips turning more than {modes[0]['turn_threshold_deg']:.0f} deg over the window, "
              f"or faster than {modes[0]['speed_threshold']:.1f} cm per frame (lower quartiles of the reference's "
              "turning and running takes):\n")
        print("| set | share turning | share fast | turn median (deg) | turn 90th centile (deg) |")
        print("|---|---|---|---|---|")
        for r in modes:
            print(f"| {r['set']} | {r['share_turning']:.3f} | {r['share_fast']:.3f} | {r['turn_median_deg']:.1f} | "
                  f"{r['turn_p90_deg']:.1f} |")
    atomic_write_text(a.out, json.dumps({"rows": rows, "by_content": tables["content"], "by_style": tables["style"],
                                         "root_modes": modes,
                                         "provenance": provenance(seeds={"seed": a.seed},
                                                                  data=[a.data, *[m for m in a.models if m]])},
                                        indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
