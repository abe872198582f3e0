"""Where the Frechet distance's seed-to-seed spread comes from: the generated clips or the real
reference windows? Each model's FD for every pair (generated seed, reference seed) and, at equal seeds,
the part of it that is the distance of the means (a reference drawn off the test split's mean), the reference
sets' FD to each other, and FD with more clips per set (same seeds), next to real test windows (the
reference's own takes) and real training windows (other takes, drawn as ``benchmarks/fd_curve.py``
draws them: what a generator that reproduced its training data would score), and those draws'
FD to each other.

    python benchmarks/fd_noise.py --data data/bandai.safetensors --models A.safetensors B.safetensors

An evaluation seed draws both the generated clips and the reference windows (``dcmm evaluate``,
``benchmarks/fd_curve.py``); crossing them separates the two. The spread over generated seeds is
taken at a fixed reference and the spread over references at fixed clips, each averaged over the
other seed.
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
from dcmm.evaluate import real_sets, training_sample  # noqa: E402
from dcmm.generate import generate, sample_latents  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.modelfile import DEFAULT_ENCODER, DEFAULT_MODEL, load_model  # noqa: E402
from dcmm.provenance import provenance  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def spreads(fd: np.ndarray) -> tuple[float, float]:
    """(spread over generated seeds at a fixed reference, spread over references at fixed clips) of an
    (generated seed, reference seed) FD matrix, each the mean over the other seed of max - min."""
    return float(np.ptp(fd, axis=0).mean()), float(np.ptp(fd, axis=1).mean())


def model_row(path: str, feats, refs: list[np.ndarray], seeds: list[int], n: int,
              big_refs: list[np.ndarray]) -> dict:
    m = load_model(path)
    gens = [feats(generate(m.net, sample_latents(n, m.latent_dim, s))) for s in seeds]
    fd = np.array([[metrics.frechet_distance(g, r) for r in refs] for g in gens])
    big = [metrics.frechet_distance(feats(generate(m.net, sample_latents(len(r), m.latent_dim, s))), r)
           for s, r in zip(seeds, big_refs)]
    by_gen, by_ref = spreads(fd)
    return {"model": str(path), "fd": fd.tolist(), "diagonal": np.diag(fd).tolist(), "mean_term": mean_terms(gens, refs),
            "spread_generated": by_gen, "spread_reference": by_ref, "fd_big": big}


def mean_terms(sets: list[np.ndarray], refs: list[np.ndarray]) -> list[float]:
    """The FD's mean term (squared distance of the means) of each set against its own seed's reference."""
    return [metrics.frechet_terms(x, r)[0] for x, r in zip(sets, refs)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--models", nargs="+", default=[str(DEFAULT_MODEL)])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="evaluation seeds")
    p.add_argument("--n", type=int, default=1000, help="clips per set (that of dcmm evaluate)")
    p.add_argument("--big-n", type=int, default=5000, help="clips per set of the larger measurement")
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/fd_noise.json"))
    a = p.parse_args(argv)
    ds = MotionDataset.load(a.data)
    enc = load_model(DEFAULT_ENCODER)
    feats = lambda x: embed(enc.net, x)  # noqa: E731
    sets = [real_sets(ds, a.n, s, train_subsample=10) for s in a.seeds]
    refs = [feats(s.ref) for s in sets]
    tests = [feats(s.test) for s in sets]
    real_fd = np.array([[metrics.frechet_distance(t, r) for r in refs] for t in tests])
    ref_fd = [metrics.frechet_distance(refs[i], refs[j]) for i in range(len(refs)) for j in range(i + 1, len(refs))]
    big = [real_sets(ds, a.big_n, s, train_subsample=10) for s in a.seeds]
    big_refs = [feats(b.ref) for b in big]
    real = {"fd": real_fd.tolist(), "diagonal": np.diag(real_fd).tolist(), "mean_term": mean_terms(tests, refs),
            "spread_generated": spreads(real_fd)[0], "spread_reference": spreads(real_fd)[1],
            "fd_big": [metrics.frechet_distance(feats(b.test), r) for b, r in zip(big, big_refs)],
            "big_n": len(big_refs[0]),
            "reference_vs_reference": ref_fd}
    # the ceiling: real training windows (other takes), the draws of fd_curve's, crossed the same way
    trains = [feats(training_sample(ds, a.n, s)) for s in a.seeds]
    train_fd = np.array([[metrics.frechet_distance(t, r) for r in refs] for t in trains])
    training = {"fd": train_fd.tolist(), "diagonal": np.diag(train_fd).tolist(), "mean_term": mean_terms(trains, refs),
                "spread_generated": spreads(train_fd)[0], "spread_reference": spreads(train_fd)[1],
                "fd_big": [metrics.frechet_distance(feats(training_sample(ds, a.big_n, s)), r)
                           for s, r in zip(a.seeds, big_refs)],
                "training_vs_training": [metrics.frechet_distance(trains[i], trains[j])
                                         for i in range(len(trains)) for j in range(i + 1, len(trains))]}
    rows = [model_row(m, feats, refs, a.seeds, a.n, big_refs) for m in a.models]
    print(f"\nFD per (clips seed, reference seed), {a.n} clips per set; references against each other: "
          + ", ".join(f"{v:.1f}" for v in ref_fd))
    print(f"\n| set | FD, seed = seed (dcmm evaluate) | of which the means' | spread over clips seeds "
          f"| spread over reference seeds | FD, {len(big_refs[0])} clips per set (mean +/- half spread) |"
          "\n|---|---|---|---|---|---|")
    for name, r in ([(Path(r["model"]).name, r) for r in rows]
                    + [("real test windows", real), ("real training windows (other takes)", training)]):
        print(f"| {name} | {' / '.join(f'{v:.1f}' for v in r['diagonal'])} "
              f"| {' / '.join(f'{v:.1f}' for v in r['mean_term'])} | {r['spread_generated']:.1f} "
              f"| {r['spread_reference']:.1f} | {np.mean(r['fd_big']):.1f} +/- {np.ptp(r['fd_big']) / 2:.1f} |")
    print("training windows against each other: " + ", ".join(f"{v:.1f}" for v in training["training_vs_training"]))
    atomic_write_text(a.out, json.dumps({"results": rows, "real": real, "training": training, "provenance": provenance(
        seeds={"seeds": a.seeds, "n": a.n, "big_n": a.big_n}, data=[a.data, *a.models])}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
