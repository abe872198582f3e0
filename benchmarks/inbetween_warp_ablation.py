"""Which step of the exact-key warp moves the in-betweening scores: the steps of
:func:`dcmm.posekeys.exact_pose_keys` left out one at a time, on seeded test windows, with the share of
L2P that is vertical error (LAFAN1 normalises each coordinate by its training spread).

    python benchmarks/inbetween_warp_ablation.py --data data/bandai.safetensors [--windows 30]
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402
from unittest import mock  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from dcmm import metrics, posekeys  # noqa: E402
from dcmm.data import MotionDataset  # noqa: E402
from dcmm.evaluate.inbetween import inbetween_keyframes, position_stats  # noqa: E402
from dcmm.evaluate.keypose import search_config_for  # noqa: E402
from dcmm.features import decode_normalised  # noqa: E402
from dcmm.io.files import atomic_write_text  # noqa: E402
from dcmm.kinematics import forward_kinematics  # noqa: E402
from dcmm.modelfile import load_model  # noqa: E402
from dcmm.positions import clip_globals  # noqa: E402
from dcmm.posekeys import PoseKey, exact_pose_keys  # noqa: E402
from dcmm.provenance import provenance  # noqa: E402
from dcmm.search import Key, search_keys  # noqa: E402

DEFAULT_OUT = Path(__file__).parent / "results" / "inbetween_warp_ablation.json"


def _shift_only(spec, lrot, lpos, frame, yaw_to, xz_to):
    """_place without the turn: the clip moved so that the root stands on the key, not rotated."""
    yaw, tilt, gpos = posekeys.root_state(spec, lrot, lpos)
    gpos = gpos.copy()
    gpos[:, [0, 2]] += xz_to - gpos[frame, [0, 2]]
    posekeys._set_root(spec, lrot, lpos, yaw, tilt, gpos)


def _skip(*args, **kwargs):
    return None


VARIANTS = {"full warp (default)": {}, "no heading warp": {"_warp_heading": _skip},
            "no ground warp": {"_warp_ground": _skip}, "placed by a shift only": {"_place": _shift_only},
            "joints, tilt and height only": {"_place": _shift_only, "_warp_heading": _skip, "_warp_ground": _skip}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", default=None, help="model file (default: the shipped model)")
    p.add_argument("--data", required=True)
    p.add_argument("--windows", type=int, default=30, help="seeded test windows per gap")
    p.add_argument("--gaps", type=int, nargs="+", default=[10, 15, 29])
    p.add_argument("--out", default=str(DEFAULT_OUT))
    a = p.parse_args(argv)
    m, ds = load_model(a.model), MotionDataset.load(a.data)
    spec, T, par = ds.spec, ds.config.window, ds.spec.skeleton.parents
    mean, std = position_stats(ds)
    test = ds.window_indices("test")
    clips = ds.windows(np.sort(np.random.default_rng(7).choice(test, a.windows, replace=False))).astype(np.float64)
    root = spec.skeleton.names[spec.root]
    out = {}
    for gap in a.gaps:
        keyf = inbetween_keyframes(T, gap)
        fill = [t for t in range(T) if t not in keyf]
        pos = {name: [] for name in ["search, no warp", *VARIANTS]}
        truth = []
        for i, x in enumerate(clips):
            lrot, lpos = decode_normalised(spec, x)
            p_true = forward_kinematics(par, lrot, lpos)[1]
            truth.append(p_true)
            keys = [Key(pose=x[f], frame=f) for f in keyf]
            keys += [Key(pose=None, joint=root, position=p_true[f, spec.root], frame=f) for f in keyf]
            r = search_keys(m.generator, spec, keys, search_config_for(m.kind, seed=i, max_iter=300))
            pos["search, no warp"].append(clip_globals(spec, r.clip)[1])
            pose_keys = [PoseKey(time=f / spec.fps, lrot=lrot[f], root_pos=p_true[f, spec.root]) for f in keyf]
            for name, steps in VARIANTS.items():
                with mock.patch.multiple(posekeys, **steps) if steps else contextlib.nullcontext():
                    w_rot, w_pos, _, _ = exact_pose_keys(spec, r.clip, pose_keys, spec.fps)
                pos[name].append(forward_kinematics(par, w_rot, w_pos)[1])
        P = np.stack(truth)
        rows = {}
        for name, v in pos.items():
            V = np.stack(v)
            sq = (((V[:, fill] - P[:, fill]) / std) ** 2).sum(axis=(0, 1, 2))  # (3,) x, y, z
            per_window = np.sqrt((((V - P) / std) ** 2)[:, fill].sum((2, 3))).mean(1)
            rows[name] = {"l2p": metrics.l2p(P[:, fill], V[:, fill], mean, std), "vertical_share": float(sq[1] / sq.sum()),
                          "l2p_keys": metrics.l2p(P[:, keyf], V[:, keyf], mean, std), "per_window": per_window.tolist()}
        base = np.array(rows["search, no warp"]["per_window"])
        full = np.array(rows["full warp (default)"]["per_window"])
        out[str(gap)] = {"rows": rows, "warp_change_median": float(np.median(full - base)),
                         "warp_change_max": float(np.max(full - base))}
        print(f"\ngap {gap} ({a.windows} windows): the warp changes a window's L2P by {np.median(full - base):+.3f} "
              f"(median), {np.max(full - base):+.3f} (worst)")
        print("| variant | L2P filled | vertical share | L2P at the keys |\n|---|---|---|---|")
        for name, r in rows.items():
            print(f"| {name} | {r['l2p']:.3f} | {r['vertical_share']:.2f} | {r['l2p_keys']:.3f} |")
    atomic_write_text(a.out, json.dumps({"command": " ".join(sys.argv), "gaps": out,
                                         "provenance": provenance(seeds={"windows": 7}, data=[a.data, a.model])}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
